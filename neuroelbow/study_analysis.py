"""A flexion study's per-condition analyses: what needs a condition's trials together.

A chunk measures trials one by one; the variance attribution (the same seeds run
without discharge noise, as Hill-only muscles, with one muscle's noise only), the
joint-impedance probe (and its damping decomposition) need all trials of a
condition, or a noise-free twin of it.  So, when a study asks for them
(``attribution = true``, ``impedance = true``, or a list of the parameter sets whose
conditions get them), each such condition is run once more, as
:func:`neuroelbow.flexion` runs it (``movement.run_flexion`` with the study's seed
and trials: the same trials, bit for bit, as the chunks ran), with the analyses on.
Each condition's result is written to ``DIR/parts/analysis-CCCCC.json`` as it
finishes (so ``--resume`` skips it), gathered in ``DIR/analysis.json`` and
flattened into ``DIR/conditions.parquet`` (columns named as :func:`flatten` names
them).  Cost: one more run of every trial, plus 4 (attribution) runs of every trial and
5 single-trial runs (the impedance probe with its damping decomposition,
movement.impedance_and_damping) per condition.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from .study_spec import ANALYSES, condition_model, flex_parts

__all__ = ["ANALYSES", "wants", "asked", "wanted", "condition_analysis", "flatten", "analysis_path"]

# what a condition's analysis keeps of run_flexion's results: the attribution, the
# impedance fit and its damping decomposition, and the condition's mean spectra (the
# per-trial measures and the ensemble split are the chunks' own, in the tables)
KEPT = ("attribution", "impedance", "damping_nms_per_rad", "spectra")


def wants(study, ci: int, name: str) -> bool:
    """Whether condition ci gets analysis name ("attribution" or "impedance")."""
    v = study.get("settings", {}).get(name, False)
    return v is True or (isinstance(v, list) and study["conditions"][ci]["param_set"] in v)


def asked(study, ci: int) -> bool:
    return any(wants(study, ci, k) for k in ANALYSES)


def wanted(study) -> bool:
    """Whether the study asks for any per-condition analysis."""
    return study.get("scenario") == "flex" and any(asked(study, ci) for ci in range(len(study["conditions"])))


def analysis_path(outp: Path, ci: int) -> Path:
    return outp / "parts" / f"analysis-{ci:05d}.json"


def condition_analysis(study: dict, ci: int, numba_threads: int | None = None) -> dict:
    """Condition ci of study run as movement.run_flexion runs it, with the study's
    analyses on.  Returns {"condition": ci, and the KEPT results run_flexion gives
    ("attribution"; "impedance" and "damping_nms_per_rad"; "spectra")}.  A pure function of its arguments (it may run on
    a Dask worker)."""
    import numba

    from . import kernels as K
    from .movement import run_flexion

    if numba_threads:
        K.set_num_threads(max(1, min(int(numba_threads), numba.config.NUMBA_NUM_THREADS)))
    c = study["conditions"][ci]
    s = study["settings"]
    model = condition_model(study, c)
    plan, fld = flex_parts(study, c)
    results, _, _ = run_flexion(model.params, model.plant, plan, fld, trials=study["trials"], seed=study["seed"],
                                window_s=s["window_s"], attribute=wants(study, ci, "attribution"),
                                probe_impedance=wants(study, ci, "impedance"))
    out = {"condition": int(ci)}
    out.update({k: results[k] for k in KEPT if k in results})
    return json.loads(json.dumps(out, default=float))  # plain JSON types (it is written as JSON)


def flatten(analysis: dict, prefix: str = "") -> dict:
    """The numeric leaves of a condition's analysis as flat columns: nested keys
    joined by "_" ({"attribution": {"cv_speed_pct": {"no_isi_noise": {"mean": m}}}}
    -> "attribution_cv_speed_pct_no_isi_noise_mean"; a band "8-12" -> "8_12"); lists (spectra) and strings
    are left out (they stay in analysis.json); None stays None."""
    row = {}
    for k, v in analysis.items():
        if k == "condition" and not prefix:
            continue
        name = f"{prefix}{str(k).replace('-', '_')}"
        if isinstance(v, dict):
            row.update(flatten(v, name + "_"))
        elif v is None or isinstance(v, bool):
            row[name] = None if v is None else float(v)
        elif isinstance(v, (int, float)):
            row[name] = float(v) if math.isfinite(float(v)) else None
    return row
