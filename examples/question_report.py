"""The paper's question, from the study examples/question.toml: tables and figures.

    neuroelbow study examples/question.toml --out question    # the study (~8 min on 2 cores)
    python examples/question_report.py question                # writes question/tables.md and the figures
    python examples/question_report.py --quick --out q          # a smoke test: the study at 20 deg/s, 2 trials

Reads DIR/conditions.parquet (one row per condition: the per-trial measures' means
and SDs, the speed variance split, and the per-condition attribution, impedance and
damping decomposition) and DIR/analysis.json (the conditions' mean spectra), and
writes DIR/tables.md (the tables of docs/results/question.md, which includes a copy of it
as docs/results/data/question_tables.md), DIR/question_cv_sd.png (CV and SD of
speed against speed, one line per parameter set and field) and
DIR/question_spectra.png (the mean speed spectra, 8-12 Hz shaded).  --figures DIR2
writes the two figures there instead (the documentation's copies live in docs/); --out DIR2
writes the tables (and figures) there.  --quick first runs a small version of the study
(its 20 deg/s conditions, 2 trials each) into --out and reports on that.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

SETS = {"base": "paper (60 units)", "units120": "120 units", "units240": "240 units", "passive": "passive set",
        "quiet": "no noise (60 units)", "quiet_span0": "no noise, fixed co-contraction",
        "quiet240": "no noise (240 units)"}
NOISY = ("base", "units120", "units240", "passive")


def field_label(row) -> str:
    if row["field"] == "viscous":
        return f"viscous {row['resistance_nm']:g} N m s/rad"
    return "load 0" if row["resistance_nm"] == 0 else "load = B w"


def ms(row, k, fmt="{:.1f}", sd=True):
    """'mean +- sd' of a measure's columns (k, k_sd); '-' where null."""
    m = row.get(k)
    if m is None or m != m:
        return "-"
    s = row.get(f"{k}_sd")
    return fmt.format(m) + (f" +- {fmt.format(s)}" if sd and s is not None and s == s else "")


def num(v, fmt="{:.2f}"):
    return "-" if v is None or v != v else fmt.format(v)


def load(d: Path):
    c = pd.read_parquet(d / "conditions.parquet")
    c.columns = [k.replace("-", "_") for k in c.columns]
    c["fieldset"] = [field_label(r) for _, r in c.iterrows()]
    an = json.loads((d / "analysis.json").read_text())["conditions"]
    return c, {a["condition"]: a for a in an}


def variability_table(c) -> list[str]:
    rows = ["| set | field | speed (deg/s) | CV of speed (%) | SD of speed (deg/s) | flexor force (N) "
            "| flexor units discharging / recruited | reversals (% of window) | peaks/s: 10 % of target, 1 SD "
            "| 8-12 Hz (% of variance) | accel. peak (Hz) | trial-to-trial share (%) | noise share (%) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for ps in SETS:
        for fs in ("load 0", "load = B w", "viscous 4 N m s/rad"):
            g = c[(c["param_set"] == ps) & (c["fieldset"] == fs)].sort_values("speed_deg_s")
            for _, r in g.iterrows():
                rows.append(
                    f"| {SETS[ps]} | {fs} | {r['speed_deg_s']:g} | {ms(r, 'cv_speed_pct')} "
                    f"| {ms(r, 'sd_speed_deg_s', '{:.2f}')} | {ms(r, 'mean_flexor_force_n', '{:.1f}', sd=False)} "
                    f"| {num(r['active_units_flexor'], '{:.1f}')} / {num(r['recruited_units_flexor'], '{:.1f}')} "
                    f"| {num(100 * r['reversal_fraction'], '{:.1f}')} "
                    f"| {num(r['speed_peaks_per_s'])}, {num(r['speed_peaks_per_s_sd'])} "
                    f"| {num(r['speed_band_power_pct_8_12'], '{:.1f}')} | {num(r['accel_peak_hz'], '{:.1f}')} "
                    f"| {num(100 * r['speed_variance_trial_to_trial_corrected'] / r['speed_variance_total'], '{:.0f}')} "
                    f"| {num(100 * r['attribution_noise_share_of_speed_variance_mean'], '{:.0f}')} |")
    return rows


def damping_table(c) -> list[str]:
    parts = ("recruited_units", "unrecruited_units", "passive_joint", "field", "feedback")
    rows = ["| set | field | speed (deg/s) | " + " | ".join(p.replace("_", " ") for p in parts)
            + " | sum of parts | fitted total (r2) |", "|---|---|---|" + "---|" * (len(parts) + 2)]
    for ps in NOISY:
        for fs in ("load 0", "viscous 4 N m s/rad"):
            g = c[(c["param_set"] == ps) & (c["fieldset"] == fs)].sort_values("speed_deg_s")
            for _, r in g.iterrows():
                fit = r["impedance_r2"]
                tot = f"{num(r['damping_nms_per_rad_total'])} ({num(fit)})"
                if fit != fit or fit < 0.9:
                    tot = f"*{tot}*"
                rows.append(f"| {SETS[ps]} | {fs} | {r['speed_deg_s']:g} | "
                            + " | ".join(num(r[f"damping_nms_per_rad_{p}"]) for p in parts)
                            + f" | {num(r['damping_nms_per_rad_sum_of_parts'])} | {tot} |")
    return rows


def ratio_table(c) -> list[str]:
    """The slow/fast contrast per set and field: CV and SD at 2 deg/s over 20 deg/s."""
    rows = ["| set | field | CV 2 / CV 20 | SD 2 / SD 20 | flexor units discharging at 2 and 20 deg/s |",
            "|---|---|---|---|---|"]
    for ps in SETS:
        for fs in ("load 0", "load = B w", "viscous 4 N m s/rad"):
            g = c[(c["param_set"] == ps) & (c["fieldset"] == fs)].set_index("speed_deg_s")
            if 2 not in g.index or 20 not in g.index:
                continue
            a, b = g.loc[2], g.loc[20]
            rows.append(f"| {SETS[ps]} | {fs} | {num(a['cv_speed_pct'] / b['cv_speed_pct'])} "
                        f"| {num(a['sd_speed_deg_s'] / b['sd_speed_deg_s'])} "
                        f"| {num(a['active_units_flexor'], '{:.1f}')}, {num(b['active_units_flexor'], '{:.1f}')} |")
    return rows


def figures(c, an, out: Path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax_cv, ax_sd = fig.subplots(1, 2)
    styles = {"load 0": "-", "load = B w": "--", "viscous 4 N m s/rad": ":"}
    colors = dict(zip(SETS, ("k", "tab:blue", "tab:green", "tab:red", "0.5", "tab:orange", "tab:olive")))
    for ps in SETS:
        for fs, ls in styles.items():
            g = c[(c["param_set"] == ps) & (c["fieldset"] == fs)].sort_values("speed_deg_s")
            if g.empty:
                continue
            lab = f"{SETS[ps]}, {fs}"
            ax_cv.errorbar(g["speed_deg_s"], g["cv_speed_pct"], yerr=g["cv_speed_pct_sd"], ls=ls, marker="o",
                           ms=3, color=colors[ps], label=lab, capsize=2)
            ax_sd.errorbar(g["speed_deg_s"], g["sd_speed_deg_s"], yerr=g["sd_speed_deg_s_sd"], ls=ls, marker="o",
                           ms=3, color=colors[ps], capsize=2)
    for ax, lab in ((ax_cv, "CV of speed (%)"), (ax_sd, "SD of speed (deg/s)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks([2, 5, 10, 20], ["2", "5", "10", "20"])
        ax.set_xticks([], minor=True)
        ax.set_xlabel("target speed (deg/s)")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, which="both")
    fig.legend(*ax_cv.get_legend_handles_labels(), loc="outside right", fontsize=7)
    fig.suptitle("Slow flexion 50 -> 120 deg, 10 trials per condition (mean +- SD across trials)")
    fig.savefig(out / "question_cv_sd.png", dpi=110)

    fig = Figure(figsize=(11, 3.6), layout="constrained")
    axs = fig.subplots(1, 4, sharey=True)
    for ax, ps in zip(axs, NOISY):
        for s, col in zip((2, 5, 10, 20), ("tab:purple", "tab:blue", "tab:green", "tab:orange")):
            r = c[(c["param_set"] == ps) & (c["fieldset"] == "load 0") & (c["speed_deg_s"] == s)]
            if r.empty:
                continue
            sp = an[int(r["condition"].iloc[0])]["spectra"]
            f = np.asarray(sp["frequency_hz"])
            p = np.asarray(sp["speed_psd_deg2_s2_per_hz"])
            keep = (f > 0) & (f <= 30)
            ax.plot(f[keep], p[keep], color=col, lw=1, label=f"{s:g} deg/s")
        ax.axvspan(8, 12, color="0.85", zorder=0)
        ax.set_yscale("log")
        ax.set_xlabel("frequency (Hz)")
        ax.set_title(f"{SETS[ps]}, load 0", fontsize=9)
    axs[0].set_ylabel("speed PSD ((deg/s)^2/Hz)")
    axs[0].legend(fontsize=7)
    res = an[int(c["condition"].iloc[0])]["spectra"]["resolution_hz"]
    fig.suptitle(f"Mean speed spectra over the 3 s CV window (periodogram, {res:.2f} Hz resolution; "
                 f"8-12 Hz shaded)", fontsize=10)
    fig.savefig(out / "question_spectra.png", dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=Path, nargs="?", help="the study's --out directory")
    ap.add_argument("--figures", type=Path, default=None, help="where to write the figures (default: --out)")
    ap.add_argument("--out", type=Path, default=None, help="where to write tables.md (default: DIR)")
    ap.add_argument("--quick", action="store_true", help="run the study's 20 deg/s conditions, 2 trials, into --out")
    args = ap.parse_args(argv)
    if args.quick:
        import tomllib

        from neuroelbow.study import run_study, validate_study

        if args.out is None:
            ap.error("--quick needs --out")
        spec = tomllib.loads((Path(__file__).with_name("question.toml")).read_text())
        spec.update(trials=2, conditions=[c for c in spec["conditions"] if c["speed_deg_s"] == 20])
        args.dir = args.out / "study"
        args.out.mkdir(parents=True, exist_ok=True)
        run_study(validate_study(spec), out=args.dir, progress=True)
    if args.dir is None:
        ap.error("give the study's directory (or --quick --out DIR)")
    args.out = args.out or args.dir
    args.figures = args.figures or args.out
    args.out.mkdir(parents=True, exist_ok=True)
    c, an = load(args.dir)
    text = ["## Variability per condition", "", *variability_table(c), "",
            "## Slow against fast", "", *ratio_table(c), "",
            "## Where the joint's damping comes from (N m s/rad; noise-free twin)", "", *damping_table(c), ""]
    (args.out / "tables.md").write_text("\n".join(text))
    figures(c, an, args.figures)
    print(f"wrote {args.out / 'tables.md'} and the figures question_cv_sd.png, question_spectra.png "
          f"in {args.figures}")


if __name__ == "__main__":
    main()
