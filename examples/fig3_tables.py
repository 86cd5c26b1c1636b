"""The isometric Fig. 3 tables of the documentation, from runs made here.

Two tables, both seed 0, 20 trials x 3 s (the last 2 s kept), mean +- SD across trials:

* the paper's parameter set at 2, 5, 10, 20 and 40 %MVC (E solved per level), the CV
  of total force over the whole kept window (the paper's measure), beside Moritz et
  al. 2005;
* the whole force range (2-95 %MVC) for the `paper` and `common-drive` sets, each
  measured twice: over the whole window (total force) and as Moritz et al. computed it
  (detrended 1-s segments, of total force and of the force above rest).

Writes DIR/fig3_low.md and DIR/fig3_full.md (the tables) and DIR/fig3_tables.json (every run's result).

    python examples/fig3_tables.py --out docs/results       # 5 isometric runs, ~1-2 min on 2 cores
    python examples/fig3_tables.py --quick --out /tmp/f3     # a smoke test: 2 trials x 1.5 s, 3 levels
"""

import argparse
import json
from pathlib import Path

import neuroelbow as ne

LOW = [2, 5, 10, 20, 40]
FULL = [2, 5, 10, 20, 30, 50, 70, 85, 95]
MORITZ = {2: "4.9", 5: "2.6", 10: "-", 20: "1.4 (15 %)", 30: "1.5", 40: "1.5 (30 %) / 1.75 (50 %)", 50: "1.75",
          70: "1.4", 85: "1.2", 95: "1.1"}  # Moritz et al. 2005, FDI (isometric.MORITZ_2005_CV; nearest level named)


def ms(d, fmt="{:.2f}"):
    return "-" if d["mean"] is None else (fmt.format(d["mean"]) + ("" if d["sd"] is None else " +- " + fmt.format(d["sd"])))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="directory for the tables and fig3_tables.json")
    ap.add_argument("--quick", action="store_true", help="2 trials x 1.5 s, 3 levels (a smoke test)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    low, full = (LOW, FULL) if not a.quick else ([5, 20], [5, 20, 50])
    run = dict(trials=20, duration_s=3.0, discard_s=1.0) if not a.quick else dict(trials=2, duration_s=1.5,
                                                                                    discard_s=0.5)
    runs = {}
    r = ne.isometric(ne.Model("paper"), target_mvc=low, seed=0, **run)
    runs["low_paper_window"] = r.run
    cal = r.run["calibration"]
    md = [f"Measured with `neuroelbow isometric --target-mvc {','.join(map(str, low))} --seed 0` "
          f"({run['trials']} trials x {run['duration_s']:g} s, MVC {r.mvc_force_n:.0f} N; the calibration met every "
          f"target to {cal['max_error_pct']:.2f} % in {cal['iterations']} runs):", "",
          "| target | E | %MVC reached | CV of force (%) | Moritz et al. 2005 |", "|---|---|---|---|---|"]
    for t, lv in zip(low, r.levels):
        md.append(f"| {t:g} %MVC | {lv['excitation']:.2f} | {lv['mean_force_mvc_pct']:.2f} | "
                  f"{ms(lv['cv_force_pct'])} | {MORITZ.get(t, '-')} |")
    (a.out / "fig3_low.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    md = ["| target %MVC | " + " | ".join(f"{t:g}" for t in full) + " |", "|---|" + "---|" * len(full)]
    for name in ("paper", "common-drive"):
        w = ne.isometric(ne.Model(name), target_mvc=full, seed=0, **run)
        s = ne.isometric(ne.Model(name), target_mvc=full, seed=0, cv_method="segments", **run)
        runs[f"full_{name}_window"], runs[f"full_{name}_segments"] = w.run, s.run
        rows = ((f"{name}: %MVC reached", [f"{lv['mean_force_mvc_pct']:.2f}" for lv in w.levels]),
                (f"{name}: CV total, window (%)", [ms(lv["cv_force_pct"]) for lv in w.levels]),
                (f"{name}: CV above rest, segments (%)", [ms(lv["cv_force_zeroed_pct"]) for lv in s.levels]),
                (f"{name}: CV total, segments (%)", [ms(lv["cv_force_pct"]) for lv in s.levels]))
        md += [f"| {label} | " + " | ".join(cells) + " |" for label, cells in rows]
    md.append("| Moritz et al. 2005 (FDI; detrended 1-s segments) | " + " | ".join(MORITZ.get(t, "-") for t in full)
              + " |")
    (a.out / "fig3_full.md").write_text("\n".join(md) + "\n")
    (a.out / "fig3_tables.json").write_text(json.dumps(runs, indent=1))
    print("\n".join(md))


if __name__ == "__main__":
    main()
