"""The paper's isometric experiment (Fig. 3): force variability against force level.

The elbow is held at 90 deg and the flexor is driven at constant excitation E, one
level per target force: for each target %MVC, E is solved so that the mean flexor
force hits the target (to 1 %).  Per trial the first `discard_s` are dropped and the
mean, SD and CV of the rest are taken; the figure (neuroelbow.viz.plots.plot_fig3) shows
SD and CV of force against mean force, mean +- SD across trials, with Moritz et al.
2005's CV overlaid.  Writes DIR/fig3.png and DIR/isometric.json (`neuroelbow replay` re-runs it)
and prints the table from `IsometricResult.to_frame()`.

Run (after `pip install .`; from any directory):

    python examples/isometric_fig3.py --out results/        # 2-40 %MVC, 20 trials x 3 s (~10 s)
    python examples/isometric_fig3.py --quick               # 2 levels, 2 trials x 1.5 s
"""

import argparse
from pathlib import Path

import pandas as pd

import neuroelbow as ne
from neuroelbow.viz.plots import plot_fig3

REALISTIC = dict(target_mvc=[2, 5, 10, 20, 40], trials=20, duration_s=3.0, discard_s=1.0)
QUICK = dict(target_mvc=[5, 20], trials=2, duration_s=1.5, discard_s=0.5)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("."), help="output directory (default: the current one)")
    ap.add_argument("--quick", action="store_true", help="tiny settings (2 levels, 2 trials x 1.5 s)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    settings = QUICK if args.quick else REALISTIC

    iso = ne.isometric(ne.Model(), seed=0, **settings)

    df = iso.to_frame()  # one row per level; X_sd = SD across trials of X
    table = pd.DataFrame({
        "target (%MVC)": df["target_mvc_pct"],
        "E (0-100)": df["excitation"],
        "force (%MVC)": df["mean_force_mvc_pct"],
        "mean force (N)": df["mean_force_n"],
        "SD of force (N)": df["sd_force_n"],
        "CV of force (%)": df["cv_force_pct"],
        "+- CV across trials (%)": df["cv_force_pct_sd"],
        "joint torque (N m)": df["joint_torque_nm"],
    })
    kept = iso.run["duration_s"] - iso.run["discard_s"]
    print(f"isometric at 90 deg: {iso.run['trials']} trials x {iso.run['duration_s']:g} s per level "
          f"(last {kept:g} s used), MVC = {iso.mvc_force_n:.1f} N")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))

    fig = args.out / "fig3.png"
    plot_fig3(iso.run, fig)
    js = iso.to_json(args.out / "isometric.json")
    print(f"wrote {fig} and {js} (simulated in {iso.run['wall_time_s']:.1f} s)")


if __name__ == "__main__":
    main()
