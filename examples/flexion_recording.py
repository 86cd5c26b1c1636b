"""One slow flexion against a constant resistive torque, recorded for the Rerun viewer.

The forearm flexes from 40 deg at a planned constant speed under muscle control
(feed-forward inverse model plus delayed PD feedback) against a load of
-R tanh(omega / 1 deg/s) N m.  The script prints the condition's measures (mean +- SD
across trials) and each trial's, then writes trial 0 as DIR/flexion.rrd: the 3D
forearm, kinematics, both muscles and, because the run kept trial 0's per-unit traces
(`detail_trial=0`), every motor unit's discharges, active state and tendon force.

Run (after `pip install .`; from any directory):

    python examples/flexion_recording.py --out results/     # 5 deg/s over 40 deg, 10 trials (~5 s)
    python examples/flexion_recording.py --quick            # 10 deg/s over 20 deg, 2 trials
    neuroelbow view results/flexion.rrd                     # open it in rerun's viewer
"""

import argparse
from pathlib import Path

import neuroelbow as ne

REALISTIC = dict(speed_deg_s=5.0, amplitude_deg=40.0, trials=10)
QUICK = dict(speed_deg_s=10.0, amplitude_deg=20.0, trials=2, window_s=1.0)  # a 1.5 s constant phase: a 1 s window

# (column of FlexionResult.summary / per_trial, label with its unit)
MEASURES = [
    ("cv_speed_pct", "CV of speed (%)"),
    ("mean_speed_deg_s", "mean speed (deg/s)"),
    ("speed_peaks_per_s", "speed peaks (1/s)"),
    ("sparc", "SPARC (dimensionless)"),
    ("ldlj", "LDLJ (dimensionless)"),
    ("final_angle_error_deg", "final angle error (deg)"),
    ("mean_flexor_force_n", "mean flexor force (N)"),
    ("mean_flexor_mvc_pct", "mean flexor force (%MVC)"),
    ("mean_extensor_force_n", "mean extensor force (N)"),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("."), help="output directory (default: the current one)")
    ap.add_argument("--quick", action="store_true", help="tiny settings (10 deg/s over 20 deg, 2 trials)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    settings = QUICK if args.quick else REALISTIC

    fx = ne.flexion(ne.Model(), start_deg=40.0, field=ne.Field("load", 1.0), seed=0,
                    detail_trial=0,  # keep trial 0's per-unit traces for the recording
                    **settings)

    r = fx.run
    print(f"flexion {r['start_deg']:g} -> {r['start_deg'] + r['amplitude_deg']:g} deg at {r['speed_deg_s']:g} deg/s "
          f"against a {r['field']} field of {r['resistance_nm']:g} N m: {r['trials']} trials x "
          f"{r['duration_s']:g} s (simulated in {r['wall_time_s']:.2f} s)")
    row = fx.summary[0]
    for key, label in MEASURES:
        sd = row[f"{key}_sd"]
        print(f"  {label:<28} {row[key]:8.3g}" + ("" if sd is None else f" +- {sd:.2g}"))

    per = fx.to_frame("per_trial")[["trial"] + [k for k, _ in MEASURES[:3]]]
    per.columns = ["trial"] + [label for _, label in MEASURES[:3]]
    print(per.to_string(index=False, float_format=lambda v: f"{v:.3g}"))

    rrd = fx.record(args.out / "flexion.rrd")  # trial 0, full detail; fx.record(spawn=True) streams instead
    print(f"wrote {rrd} ({rrd.stat().st_size / 1e6:.1f} MB); open it with:  neuroelbow view {rrd}")


if __name__ == "__main__":
    main()
