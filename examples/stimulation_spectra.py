"""The isometric force's spectrum under both stimulation rules (docs/model.md#stimulation-pulse).

The paper's "interval" rule holds each inter-spike interval's stimulation until the
next discharge, so a unit at a steady rate gives a steady force; under "pulse" each
discharge raises the unit's Ca2+ by a step (pool.stimulation = "pulse", the
shipped set `pulse`) and the force ripples at the firing rate.  This runs the
isometric protocol (the flexor at constant excitation, the joint held, seed 0) at
E = 5 and E = 20 under both rules and prints a Markdown table per level and rule:
the mean force, and the share of the force's variance below 1 Hz, in 6-20 Hz and in
8-12 Hz.  Each trial's kept window (duration - discard) gets the project's periodogram
(neuroelbow.measures.spectrum: one untapered segment over the whole window, so the
bands' shares are of the window's variance exactly; bins by their centre, [lo, hi));
the shares are averaged over the trials (+- their SD).  Writes DIR/stimulation_spectra.json.

Run (after `pip install .`; from any directory):

    python examples/stimulation_spectra.py --out results/   # 4 trials x 5 s (the first 1 s dropped), ~30 s
    python examples/stimulation_spectra.py --quick          # 2 trials x 2 s
"""

import argparse
from pathlib import Path

import numpy as np

import neuroelbow as ne
from neuroelbow.io import write_json_atomic
from neuroelbow.measures import spectrum

LEVELS = (5.0, 20.0)
BANDS_HZ = {"below 1 Hz": (0.0, 1.0), "6-20 Hz": (6.0, 20.0), "8-12 Hz": (8.0, 12.0)}
REALISTIC = dict(trials=4, duration_s=5.0, discard_s=1.0)
QUICK = dict(trials=2, duration_s=2.0, discard_s=0.5)


def band_shares(force: np.ndarray, dt: float) -> dict:
    """{band: per-trial share (0-1) of the force's variance}, force (trials, samples)."""
    f, psd = spectrum(force, 1.0 / dt)
    var = psd.sum(axis=-1) * (f[1] - f[0])  # = each trial's variance (Parseval)
    return {name: psd[:, (f >= lo) & (f < hi)].sum(axis=-1) * (f[1] - f[0]) / var
            for name, (lo, hi) in BANDS_HZ.items()}


def measure(cfg: dict, seed: int = 0) -> list[dict]:
    rows = []
    for rule in ("interval", "pulse"):
        model = ne.Model().replace(pool={"stimulation": rule})
        iso = ne.isometric(model, excitation=list(LEVELS), seed=seed, **cfg)
        dt = iso.raw.dt
        k0 = int(round(cfg["discard_s"] / dt))
        force = iso.raw.channel("flexor_force_n")[:, k0:]
        n = cfg["trials"]
        for i, level in enumerate(iso.run["levels"]):
            shares = band_shares(force[i * n:(i + 1) * n], dt)
            rows.append({"stimulation": rule, "excitation": level["excitation"],
                         "mean_force_n": level["mean_force_n"],
                         "cv_force_pct": level["cv_force_pct"],
                         "variance_share": {b: {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if n > 1 else None}
                                            for b, v in shares.items()}})
    return rows


def table(rows: list[dict]) -> str:
    head = "| E | stimulation | mean force (N) | CV (%) | " + " | ".join(f"{b} (%)" for b in BANDS_HZ) + " |"
    lines = [head, "|" + "---|" * (4 + len(BANDS_HZ))]
    for r in sorted(rows, key=lambda r: (r["excitation"], r["stimulation"])):
        sh = " | ".join(f"{100 * s['mean']:.1f} +- {100 * (s['sd'] or 0):.1f}" for s in r["variance_share"].values())
        lines.append(f"| {r['excitation']:g} | {r['stimulation']} | {r['mean_force_n']['mean']:.2f} | "
                     f"{r['cv_force_pct']['mean']:.2f} | {sh} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("."), help="output directory (default: the current one)")
    ap.add_argument("--quick", action="store_true", help="tiny settings (2 trials x 2 s)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = QUICK if args.quick else REALISTIC
    rows = measure(cfg)
    print(table(rows))
    write_json_atomic(args.out / "stimulation_spectra.json", {"config": cfg, "seed": 0, "rows": rows})
    print(f"wrote {args.out / 'stimulation_spectra.json'}")


if __name__ == "__main__":
    main()
