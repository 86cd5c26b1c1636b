"""Figures (matplotlib, headless Agg backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from neuroelbow.io import atomic_output  # noqa: E402
from neuroelbow.isometric import MORITZ_2005_CV  # noqa: E402


def _save_atomic(fig, path, name="--plot"):
    """Save as PNG through neuroelbow.io.atomic_output (the one atomic writer)."""
    try:
        with atomic_output(path, name) as tmp:
            fig.savefig(tmp, dpi=130, format="png")
    finally:
        plt.close(fig)


def _err(values):
    """Error bars from SDs that may be undefined (None: a single trial) -> 0."""
    return [0.0 if v is None else v for v in values]


def plot_fig3(result: dict, path) -> None:
    """The paper's Fig. 3: SD (a) and CV (b) of force vs mean force, mean +- SD across
    trials, with Moritz et al. 2005's CV overlaid (docs/model.md §4)."""
    mvc = result["mvc_force_n"]
    lv = result["levels"]
    mean_pct = [x["mean_force_mvc_pct"] for x in lv]
    xerr = [100 * x["mean_force_n"]["sd"] / mvc if x["mean_force_n"]["sd"] is not None else 0.0 for x in lv]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4.2))
    a.errorbar(mean_pct, [x["sd_force_n"]["mean"] for x in lv], yerr=_err([x["sd_force_n"]["sd"] for x in lv]),
               xerr=xerr, fmt="o-", capsize=3, label="model")
    a.set_xlabel("mean force (% MVC)")
    a.set_ylabel("SD of force (N)")
    a.set_title("(a) SD of force")
    b.errorbar(mean_pct, [x["cv_force_pct"]["mean"] for x in lv], yerr=_err([x["cv_force_pct"]["sd"] for x in lv]),
               xerr=xerr, fmt="o-", capsize=3, label="model")
    b.plot(list(MORITZ_2005_CV), list(MORITZ_2005_CV.values()), "s--", color="0.3",
           label="Moritz et al. 2005 (FDI)")
    b.set_xlabel("mean force (% MVC)")
    b.set_ylabel("CV of force (%)")
    b.set_title("(b) CV of force")
    b.legend()
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.set_xlim(left=0)
        ax.set_ylim(bottom=0)
    fig.suptitle(f"Isometric force variability: {result['trials']} trials x {result['duration_s']:g} s, "
                 f"last {result['duration_s'] - result['discard_s']:g} s used; MVC = {mvc:.0f} N")
    fig.tight_layout()
    _save_atomic(fig, path)


def plot_sweep(result: dict, path) -> None:
    """CV of speed against resistive torque, one line per target speed, error bars = SD across trials."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for s in result["speeds_deg_s"]:
        cs = [c for c in result["conditions"] if c["speed_deg_s"] == s]
        ax.errorbar([c["resistance_nm"] for c in cs],
                    [np.nan if c["results"]["cv_speed_pct"]["mean"] is None else c["results"]["cv_speed_pct"]["mean"]
                     for c in cs],
                    yerr=_err([c["results"]["cv_speed_pct"]["sd"] for c in cs]), fmt="o-", capsize=3,
                    label=f"{s:g} deg/s")
    unit = "N m s/rad" if result["field"] == "viscous" else "N m"
    ax.set_xlabel(f"resistance ({result['field']} field, {unit})")
    ax.set_ylabel("CV of speed (%)")
    ax.set_title(f"Speed variability, last {result.get('window_s', 3.0):g} s at constant speed "
                 f"({result['trials']} trials each)")
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
    ax.legend(title="target speed")
    fig.tight_layout()
    _save_atomic(fig, path)
