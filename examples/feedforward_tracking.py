"""Does the feed-forward move the arm by itself?  The tracking table of docs/results/slow-flexion.md.

Feedback off and no discharge noise (pool.isi_cv = 0): only the feed-forward moves the
arm.  For each field and speed, one trial of 50 -> 120 deg (--start, --amplitude) against 0, 1, 2, 4 and 8 N m
(N m s/rad for `viscous`): the mean speed over the 3 s window against the target, and
the final angle against the plan's end.  Writes tracking.json and tracking.md to --out.

    python examples/feedforward_tracking.py --out tracking             # ~3 min on 2 cores
    python examples/feedforward_tracking.py --quick --out t             # a smoke test (10 deg/s, 40 deg)
    python examples/feedforward_tracking.py --speeds 2 --span 0 --out fixed       # a fixed co-contraction
    python examples/feedforward_tracking.py --speeds 2 --span 0 --n-units 240 --out t240   # finer recruitment steps
    python examples/feedforward_tracking.py --start 40 --amplitude 40 --speeds 2,5,10 --out tdef  # the default plan
"""

import argparse
import json
from pathlib import Path

import neuroelbow as ne


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="directory for tracking.json and tracking.md")
    ap.add_argument("--quick", action="store_true", help="one speed, two levels, 40 deg (a smoke test)")
    ap.add_argument("--feedforward", choices=("dynamic", "static"), default="dynamic")
    ap.add_argument("--speeds", default="2,5,10,20", help="target speeds in deg/s (default 2,5,10,20)")
    ap.add_argument("--start", type=float, default=50.0, help="start angle in deg (default 50)")
    ap.add_argument("--amplitude", type=float, default=70.0, help="amplitude in deg (default 70)")
    ap.add_argument("--n-units", type=int, default=60, help="motor units per muscle (pool.n_units, default 60)")
    ap.add_argument("--span", type=float, default=None,
                    help="the feed-forward's co-contraction span in %% (controller.cocontraction_span_pct, "
                         "default 10; 0 = a fixed co-contraction)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    speeds = tuple(float(x) for x in a.speeds.split(","))
    speeds, levels = ((10.0,), (0.0, 4.0)) if a.quick else (speeds, (0.0, 1.0, 2.0, 4.0, 8.0))
    if a.quick:
        a.amplitude = min(a.amplitude, 40.0)  # 4 s at 10 deg/s: the 3 s window and the ramps
    controller = {"feedback": False, "feedforward": a.feedforward}
    if a.span is not None:
        controller["cocontraction_span_pct"] = a.span
    model = ne.Model().replace(pool={"isi_cv": 0.0, "n_units": a.n_units}, controller=controller)
    rows, md = [], ["| field | speed (deg/s) | mean-speed error (%) at " + ", ".join(f"{x:g}" for x in levels)
                    + " | final angle error (deg) |", "|---|---|---|---|"]
    for field in ("load", "coulomb", "viscous"):
        for v in speeds:
            errs, finals = [], []
            for level in levels:
                r = ne.flexion(model, speed_deg_s=v, start_deg=a.start, amplitude_deg=a.amplitude, field=ne.Field(field, level),
                               trials=1, seed=0, log=print)
                t = r.run["per_trial"][0]
                e = 100.0 * (t["mean_speed_deg_s"] / v - 1.0)
                rows.append({"field": field, "speed_deg_s": v, "level": level, "mean_speed_deg_s": t["mean_speed_deg_s"],
                             "speed_error_pct": e, "final_angle_error_deg": t["final_angle_error_deg"],
                             "feedforward": r.run["feedforward"]})
                errs.append(e)
                finals.append(t["final_angle_error_deg"])
                print(f"{field} {v:g} deg/s, {level:g}: mean speed {t['mean_speed_deg_s']:.3f} deg/s ({e:+.1f} %), "
                      f"final angle {t['final_angle_error_deg']:+.2f} deg")
            md.append(f"| {field} | {v:g} | " + ", ".join(f"{e:+.1f}" for e in errs) + " | "
                      + ", ".join(f"{f:+.1f}" for f in finals) + " |")
    within = sum(abs(r["speed_error_pct"]) < 5 and abs(r["final_angle_error_deg"]) < 2 for r in rows)
    md.append("")
    md.append(f"{within} of {len(rows)} plans within 5 % of the target speed and 2 deg of the final angle.")
    (a.out / "tracking.json").write_text(json.dumps(rows, indent=1))
    (a.out / "tracking.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
