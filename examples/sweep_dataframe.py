"""A sweep of slow flexions (speeds x resistances) into pandas, and a plot from it.

Every condition is the flexion of examples/flexion_recording.py (40 deg from 40 deg,
constant resistive field, feedback on) run `trials` times.  `SweepResult.to_frame()`
gives one row per condition (means, `X_sd` = SD across trials), `to_frame("per_trial")`
one row per trial; both are saved as CSV (column names carry the unit: `_pct`, `_deg_s`,
`_nm`, `_n`).  The figure, drawn from the DataFrames alone, is the CV of speed against
resistance, one line per speed (mean +- SD across trials), each trial a faint dot.
Writes DIR/sweep_summary.csv, DIR/sweep_per_trial.csv and DIR/sweep_cv_speed.png.

Run (after `pip install .`; from any directory):

    python examples/sweep_dataframe.py --out results/     # 5, 10 deg/s x 0-4 N m, 20 trials (~10 s)
    python examples/sweep_dataframe.py --quick            # 2 speeds x 2 resistances, 2 trials
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import neuroelbow as ne  # noqa: E402

REALISTIC = dict(speeds=[5, 10], resistances=[0, 0.5, 1, 2, 4], amplitude_deg=40.0, trials=20)
QUICK = dict(speeds=[10, 20], resistances=[0, 1], amplitude_deg=30.0, trials=2, window_s=1.0)  # 1 s window


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("."), help="output directory (default: the current one)")
    ap.add_argument("--quick", action="store_true", help="tiny settings (2 speeds x 2 resistances, 2 trials)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    settings = QUICK if args.quick else REALISTIC

    sw = ne.sweep(ne.Model(), field="load", seed=0, progress=True, **settings)  # progress bar on stderr

    summary = sw.to_frame()                 # one row per (speed, resistance)
    per_trial = sw.to_frame("per_trial")    # one row per trial of every condition
    summary.to_csv(args.out / "sweep_summary.csv", index=False)
    per_trial.to_csv(args.out / "sweep_per_trial.csv", index=False)

    print(f"sweep: {len(summary)} conditions x {sw.run['trials']} trials, {sw.run['field']} field "
          f"(simulated in {sw.run['wall_time_s']:.1f} s)")
    table = summary[["speed_deg_s", "resistance_nm", "cv_speed_pct", "cv_speed_pct_sd", "mean_speed_deg_s",
                     "speed_peaks_per_s", "mean_flexor_force_n", "mean_flexor_mvc_pct"]]
    table.columns = ["speed (deg/s)", "resistance (N m)", "CV of speed (%)", "+- across trials (%)",
                     "mean speed (deg/s)", "peaks (1/s)", "flexor force (N)", "flexor force (%MVC)"]
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    # a pandas summary of the per-trial rows: the median CV of speed at each speed
    med = per_trial.groupby("speed_deg_s")["cv_speed_pct"].median()
    print("median CV of speed over all resistances and trials: "
          + ", ".join(f"{cv:.1f} % at {s:g} deg/s" for s, cv in med.items()))

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for (speed, cond), (_, trials) in zip(summary.groupby("speed_deg_s"), per_trial.groupby("speed_deg_s")):
        line = ax.errorbar(cond["resistance_nm"], cond["cv_speed_pct"], yerr=cond["cv_speed_pct_sd"].fillna(0.0),
                           fmt="o-", capsize=3, label=f"{speed:g} deg/s")
        ax.plot(trials["resistance_nm"], trials["cv_speed_pct"], ".", alpha=0.3, color=line[0].get_color())
    ax.set_xlabel("resistive torque, load field (N m)")
    ax.set_ylabel("CV of speed (%)")
    ax.set_title(f"Speed variability at constant speed ({sw.run['trials']} trials per condition)")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(title="target speed")
    fig.tight_layout()
    png = args.out / "sweep_cv_speed.png"
    fig.savefig(png, dpi=130)
    plt.close(fig)
    print(f"wrote {png}, {args.out / 'sweep_summary.csv'} and {args.out / 'sweep_per_trial.csv'}")


if __name__ == "__main__":
    main()
