"""The golden results: every scenario's numbers, made once and compared exactly afterwards.

    python tests/golden/make.py            # rewrites tests/golden/results.json

tests/test_golden.py runs the same cases and compares every number (floats exactly,
as JSON keeps them: repr round-trips a float) and the SHA-256 of each raw history.
The file was made before the redesign (modules cut along their seams, controllers
and fields as components): the redesign must change no result by a single bit.
Rewrite it only for a change that is meant to change results, and say so in the
commit and in CHANGELOG.md.

The cases are small (the whole set runs in ~30 s on 2 cores, numba's cache warm)
but go through every path a result can take: isometric runs at excitation levels and
at %MVC targets (the MVC measured and the excitations calibrated) under each shipped
parameter set, a flexion with the dynamic feed-forward, the variance attribution and
the impedance probe with its damping decomposition, a flexion under the passive set,
a sweep, and a small flexion study and isometric study with their tables.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path

GOLDEN = Path(__file__).with_name("results.json")

# what differs between two runs of the same inputs (time, versions, the host, paths)
VOLATILE = {"wall_time_s", "wall_s", "elapsed_s", "cluster_start_s", "versions", "version", "created", "host",
            "pid", "platform", "python", "numba_threads", "workers", "trial_steps_per_s", "out", "path",
            "started", "finished", "simulate_cache_misses", "chunks_resumed"}


def plain(x):
    """x as JSON-ready data with the volatile keys dropped: dict keys as strings, NumPy
    numbers and arrays as Python numbers and lists, NaN as the string "nan"."""
    import numpy as np

    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items() if str(k) not in VOLATILE}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else repr(x)
    return x


def digest(a) -> str:
    """SHA-256 of an array's float64 bytes (C order) with its shape."""
    import numpy as np

    a = np.ascontiguousarray(a, dtype=np.float64)
    return hashlib.sha256(repr(a.shape).encode() + a.tobytes()).hexdigest()


def frame(df) -> dict:
    """A pandas table as {column: list}, rows in the table's order."""
    return {c: plain(df[c].tolist()) for c in df.columns}


def cases():
    """{name: a function returning the case's JSON-ready numbers}."""
    import neuroelbow as ne

    def kept(r):  # a result's numbers, its per-trial rows and (trial 1's per-unit traces kept) its raw histories
        raw = {"hist": digest(r.raw.hist)}
        raw.update({k: digest(v) for k, v in sorted(r.raw.detail.items()) if hasattr(v, "shape")})
        return {"run": plain(r.run), "per_trial": plain(r.per_trial), "raw": raw}

    def iso(model, duration_s=1.0, discard_s=0.3, **kw):
        return kept(ne.isometric(model, trials=3, duration_s=duration_s, discard_s=discard_s, seed=11,
                                 detail_trial=1, **kw))

    def flex(model, **kw):
        return kept(ne.flexion(model, trials=3, seed=5, detail_trial=1, **kw))

    def sweep():
        r = ne.sweep(ne.Model(), speeds=[10, 20], resistances=[0, 1], amplitude_deg=30, window_s=1.0, trials=2,
                     seed=3)
        return {"run": plain(r.run), "conditions": frame(r.to_frame()), "per_trial": frame(r.to_frame("per_trial"))}

    def study(spec):
        with tempfile.TemporaryDirectory() as d:
            st = ne.run_study(ne.study.validate_study(spec), out=Path(d) / "s")
            return {"trials": frame(st.trials), "conditions": frame(st.conditions),
                    "analysis": plain(st.analysis), "recordings": {f"{c}-{j}": digest(h)
                                                                  for (c, j), h in sorted(st.recordings.items())}}

    flex_study = {"scenario": "flex", "trials": 3, "seed": 2, "start_deg": 40, "amplitude_deg": 30,
                  "window_s": 1.0, "attribution": ["base"], "impedance": True, "record": [[1, 0]],
                  "conditions": [{"param_set": "base", "speed_deg_s": 10, "field": "load", "resistance_nm": 0},
                                 {"param_set": "base", "speed_deg_s": 10, "field": "viscous", "resistance_nm": 2},
                                 {"param_set": "fixed", "speed_deg_s": 20, "field": "load", "resistance_nm": 0.5}],
                  "param_sets": {"fixed": {"controller": {"cocontraction_span_pct": 0.0}}}}
    iso_study = {"scenario": "isometric", "trials": 3, "seed": 4, "duration_s": 1.0, "discard_s": 0.3,
                 "conditions": [{"param_set": "base", "target_mvc_pct": 5},
                                {"param_set": "base", "target_mvc_pct": 20},
                                {"param_set": "cd", "target_mvc_pct": 10}],
                 "param_sets": {"cd": "common-drive"}}
    return {
        "isometric_excitation_paper": lambda: iso(ne.Model(), excitation=[5, 30, 80]),
        "isometric_mvc_paper": lambda: iso(ne.Model(), target_mvc=[5, 20]),
        "isometric_mvc_common_drive_segments": lambda: iso(ne.Model("common-drive"), target_mvc=[10],
                                                           cv_method="segments",
                                                           duration_s=2.0, discard_s=0.5),
        "isometric_excitation_passive": lambda: iso(ne.Model("passive"), excitation=[10]),
        "flexion_attribution_impedance": lambda: flex(ne.Model(), speed_deg_s=10, amplitude_deg=30,
                                                      field=ne.Field("load", 1.0), window_s=1.0,
                                                      attribution=True, impedance=True),
        "flexion_passive_viscous": lambda: flex(ne.Model("passive"), speed_deg_s=5, amplitude_deg=20,
                                                field=ne.Field("viscous", 2.0), window_s=1.0),
        "flexion_static_feedforward": lambda: flex(ne.Model({"controller": {"feedforward": "static"}}),
                                                   speed_deg_s=20, amplitude_deg=30, window_s=1.0),
        "sweep": sweep,
        "study_flex": lambda: study(flex_study),
        "study_isometric": lambda: study(iso_study),
    }


def main() -> int:
    out = {}
    for name, fn in cases().items():
        print(f"golden: {name}", file=sys.stderr)
        out[name] = fn()
    GOLDEN.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
