"""The Python API: a model, the scenarios it runs, and their results.

::

    import neuroelbow as ne
    model = ne.Model()                                   # defaults; or Model("my.toml"), Model({"pool": {...}})
    iso = ne.isometric(model, target_mvc=[2, 5, 10], trials=20, seed=0)
    fx = ne.flexion(model, speed_deg_s=5, field=ne.Field("load", 1.0), trials=10)
    sw = ne.sweep(model, speeds=[5, 10], resistances=[0, 1, 2], trials=20, progress=True)
    iso.summary, iso.per_trial                           # flat rows: one per level / trial
    iso.to_frame(); iso.to_json("iso.json"); iso.run; fx.record("fx.rrd")

Every scenario validates all of its inputs before anything runs (a
:class:`~neuroelbow.params.ParameterError` naming the value, in one line):
numbers may be Python's or NumPy's (``np.int64``, ``np.float64``, ``np.bool_``, a
0-d array is one value), lists any sequence or 1-D array but not a string; a seed
is an integer in 0..2**63 - 1.  It records them as
``run["inputs"]`` together with the parameters, the MJCF's content, the seed and
the version, so :func:`replay` re-runs exactly the same thing.  The command line
(:mod:`neuroelbow.cli`) is a thin layer over these functions: the JSON it writes is
``result.run``.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

from . import __version__
from . import engine
from .io import Terminated, write_json_atomic
from .isometric import IsometricProtocol, resting_force_pct, run_isometric
from .measures import defined
from .movement import (DAMPING_PARTS, DEFAULT_FIELD, DEFAULT_WINDOW_S, FIELDS, Field, FlexionPlan, build_inputs,
                       check_inputs, inverse_table, run_flexion)
from .params import ModelParams, ParameterError, bad_value, compact
from .plant import Plant

__all__ = ["Model", "Field", "FIELDS", "isometric", "flexion", "sweep", "replay", "load_params",
           "IsometricResult", "FlexionResult", "SweepResult", "ReplayResult", "ParameterError"]


# ======================================================================================
# The model: parameters + MJCF, one source of truth for the plant
# ======================================================================================
def _path_arg(name: str, v) -> Path:
    """A file's path as the API was given it (a str or os.PathLike): refused as a
    ParameterError when it is of another type, empty, or too long for the system."""
    text = os.fspath(v) if isinstance(v, os.PathLike) else v
    if not isinstance(text, str):
        raise bad_value(name, v, "must be a file's path (a str or pathlib.Path)")
    if not text.strip():
        raise bad_value(name, text, "is an empty path; give a file's path")
    if "\0" in text:
        raise bad_value(name, text, "is not a path (it holds a NUL character)")
    try:
        os.stat(text)
    except OSError as e:
        if e.errno == errno.ENAMETOOLONG:
            raise bad_value(name, text, f"is too long a path for this system ({len(text)} characters)") from None
    return Path(text)


def load_params(source, base: ModelParams | None = None) -> ModelParams:
    """ModelParams from a TOML file ([pool], [muscle], [plant], [controller] tables),
    a result JSON written by neuroelbow (its "params"), or a dict of the same shape.
    Unknown names and out-of-range values raise ParameterError naming them.
    A string that names a shipped parameter set (neuroelbow.paramsets, e.g.
    "paper", "common-drive") and is not an existing file loads that set."""
    if isinstance(source, ModelParams):
        return source
    if isinstance(source, dict):
        return ModelParams.from_dict(source, base)
    from . import paramsets

    if not isinstance(source, (str, os.PathLike)):
        raise bad_value("params", source, "must be a ModelParams, a dict of overrides by group "
                        "({\"muscle\": {...}}), a shipped set's name or a TOML / result JSON file's path")
    if isinstance(source, str) and source in paramsets.names() and not Path(source).is_file():
        return paramsets.load_named(source, base)
    if isinstance(source, str) and not source.strip():
        raise bad_value("params", source, f"is empty; give a file's path or a shipped parameter set's name "
                        f"({', '.join(paramsets.names())})")
    _path_arg("params", source)
    if isinstance(source, str) and source in paramsets.names() and not Path(source).is_file():
        return paramsets.load_named(source, base)
    p = Path(source)
    where = f"params file {str(source)!r}"
    if not p.is_file():
        from . import paramsets

        raise ParameterError(f"{where}: file does not exist (nor is it a shipped parameter set: "
                             f"{', '.join(paramsets.names())})")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ParameterError(f"{where}: cannot be read ({e.__class__.__name__})") from None
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ParameterError(f"{where}: not valid JSON ({e.msg} at line {e.lineno})") from None
        if isinstance(data, dict) and "params" in data:
            data = data["params"]
    else:
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ParameterError(f"{where}: not valid TOML ({e})") from None
    if not isinstance(data, dict):
        raise ParameterError(f"{where}: expected tables pool / muscle / plant / controller")
    try:
        return ModelParams.from_dict(data, base)
    except ParameterError as e:
        raise ParameterError(f"{where}: {e}") from None


class Model:
    """The model a scenario runs: parameters and the MJCF forearm built from them.

    params: None (defaults), a ModelParams, a dict of overrides by group
    (``{"muscle": {"tau_act_s": 0.05}}``), or the path of a TOML file or result JSON.
    mjcf: the path of a forearm MJCF of your own (default: the packaged one), or
    mjcf_xml its text.  The plant is always built from ``params.plant``, so the two
    cannot disagree; ``replace`` gives a model with other parameters."""

    def __init__(self, params=None, mjcf=None, *, mjcf_xml: str | None = None):
        if mjcf is not None:
            mjcf = _path_arg("mjcf", mjcf)
        if mjcf_xml is not None and not isinstance(mjcf_xml, str):
            raise bad_value("mjcf_xml", mjcf_xml, "must be the MJCF's text (a str)")
        self.params = load_params(params) if params is not None else ModelParams()
        self.mjcf_path = None if mjcf is None else str(mjcf)
        self.plant = Plant.load(self.params.plant, path=mjcf, xml=mjcf_xml)

    def replace(self, **groups) -> "Model":
        """A model with some parameters changed, e.g. ``model.replace(pool={"isi_cv": 0})``."""
        new = object.__new__(Model)
        new.params = ModelParams.from_dict(groups, self.params)
        new.mjcf_path = self.mjcf_path
        new.plant = self.plant if new.params.plant == self.params.plant else Plant.load(
            new.params.plant, path=self.mjcf_path, xml=self.plant.xml)
        return new

    @property
    def mjcf(self) -> dict:
        """{"path" (as given, None = packaged), "sha256", "xml"}: what results record."""
        return self.plant.mjcf_record(self.mjcf_path)

    @property
    def static_mvc_force_n(self) -> float:
        """Noise-free static flexor force at E = 100 and l_mtc_ref (N): the %MVC
        reference of the movement scenarios."""
        return inverse_table(self.params, self.plant)[2]

    def __repr__(self):
        return f"Model(mjcf={self.mjcf_path or 'packaged forearm.xml'}, params={self.params})"


def _model(model) -> Model:
    if model is None:
        return Model()
    if not isinstance(model, Model):
        raise ParameterError(f"model must be a neuroelbow.Model (or None for the defaults), not "
                             f"{type(model).__name__}")
    return model


def _meta(model: Model) -> dict:
    return {"version": __version__, "params": model.params.to_dict(), "mjcf": model.mjcf}


# ======================================================================================
# Validation of the inputs (one place: the CLI, the API and replay all come here)
# ======================================================================================
def _scalar(v):
    """A NumPy scalar or 0-d array as the Python number it holds; anything else unchanged."""
    if isinstance(v, np.generic) or (isinstance(v, np.ndarray) and v.ndim == 0):
        return v.item()
    return v


def _num(name, v, *, lo=None, hi=None, lo_open=False, hi_open=False) -> float:
    v = _scalar(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise bad_value(name, v, "is not a number")
    try:
        v = float(v)
    except OverflowError:  # an int beyond a float's range
        raise bad_value(name, v, "is not a finite number") from None
    if not math.isfinite(v):
        raise bad_value(name, v, "is not a finite number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise bad_value(name, v, f"must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise bad_value(name, v, f"must be {'<' if hi_open else '<='} {hi:g}")
    return v


# a seed is stored as a 64-bit signed integer (the study tables' seed column)
SEED_MAX = 2 ** 63 - 1


def _int(name, v, *, lo: int, hi: int | None = None) -> int:
    v = _scalar(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise bad_value(name, v, "is not an integer")
    if v < lo:
        raise bad_value(name, v, "must be a positive integer" if lo == 1 else f"must be an integer >= {lo}")
    if hi is not None and v > hi:
        raise bad_value(name, v, f"must be an integer in {lo}..{'2**63 - 1' if hi == SEED_MAX else hi}")
    return int(v)


def _seed(v, name: str = "seed") -> int:
    """A run's seed: an integer in 0..2**63 - 1."""
    return _int(name, v, lo=0, hi=SEED_MAX)


def _bool(name, v) -> bool:
    """True or False (also NumPy's np.bool_); anything else is refused."""
    v = _scalar(v)
    if not isinstance(v, bool):
        raise bad_value(name, v, "must be true or false")
    return v


def _nums(name, v, **kw) -> list[float]:
    """One number, or a non-empty list of numbers (a list, tuple, range, 1-D array,
    pandas Series...); a string, a mapping or a set is refused, not iterated."""
    v = _scalar(v)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v]
    elif isinstance(v, (str, bytes)):
        raise bad_value(name, v, "must be a number or a list of numbers, not a string")
    elif isinstance(v, np.ndarray):
        if v.ndim != 1:
            raise bad_value(name, v, f"must be a number or a 1-D list of numbers, not a {v.ndim}-D array")
        v = v.tolist()
    elif isinstance(v, (dict, set, frozenset)) or not hasattr(v, "__iter__"):
        raise bad_value(name, v, "must be a non-empty list of numbers")
    else:
        v = list(v)
    if len(v) == 0:
        raise bad_value(name, v, "must be a non-empty list of numbers")
    return [_num(name, x, **kw) for x in v]


# inputs a result may lack (written before they existed), with the value they had
OPTIONAL_INPUTS = {"field_omega0_deg_s": 1.0, "window_s": DEFAULT_WINDOW_S, "attribution": False,
                   "impedance": False}


# the same for the isometric scenario (a result written before the CV methods existed used the whole window)
ISOMETRIC_OPTIONAL = {"cv_method": "window"}


def _require(inputs: dict, keys, scenario: str, optional=OPTIONAL_INPUTS) -> None:
    if not isinstance(inputs, dict):
        raise ParameterError(f"{scenario} inputs must be a table of name = value")
    missing = [k for k in keys if k not in inputs and k not in optional]
    if missing:
        raise ParameterError(f"{scenario} inputs lack {', '.join(missing)}", name=missing[0], value=None,
                             what="is missing")
    unknown = sorted(set(inputs) - set(keys))
    if unknown:
        raise ParameterError(f"{scenario} inputs have unknown name(s) {', '.join(unknown)}")


ISOMETRIC_INPUTS = ("excitation", "target_mvc_pct", "trials", "duration_s", "discard_s", "seed", "cv_method")
FLEX_COMMON = ("amplitude_deg", "start_deg", "field", "field_omega0_deg_s", "cocontraction_pct_mvc", "feedback",
               "trials", "seed", "window_s", "attribution", "impedance")
FLEX_INPUTS = FLEX_COMMON + ("speed_deg_s", "resistance_nm")
SWEEP_INPUTS = FLEX_COMMON + ("speeds_deg_s", "resistances_nm")


def validate_isometric_inputs(inputs: dict) -> dict:
    """The isometric inputs, checked and normalised (plain floats, ints, lists)."""
    _require(inputs, ISOMETRIC_INPUTS, "isometric", ISOMETRIC_OPTIONAL)
    exc, tgt = inputs["excitation"], inputs["target_mvc_pct"]
    if (exc is None) == (tgt is None):
        raise ParameterError("give exactly one of excitation or target_mvc levels")
    out = {**ISOMETRIC_OPTIONAL, **inputs}
    if exc is not None:
        out["excitation"] = _nums("excitation", exc, lo=0.0, hi=100.0)
    else:
        out["target_mvc_pct"] = _nums("target_mvc_pct", tgt, lo=0.0, hi=100.0, lo_open=True, hi_open=True)
    out["trials"] = _int("trials", inputs["trials"], lo=1)
    out["seed"] = _seed(inputs["seed"])
    out["duration_s"] = _num("duration_s", inputs["duration_s"], lo=0.0, lo_open=True)
    out["discard_s"] = _num("discard_s", inputs["discard_s"], lo=0.0)
    # the protocol checks the rest (discard < duration)
    IsometricProtocol(trials=out["trials"], duration_s=out["duration_s"], discard_s=out["discard_s"],
                      cv_method=out["cv_method"])
    return out


def _validate_flex_common(inputs: dict) -> dict:
    out = {**OPTIONAL_INPUTS, **inputs}
    out["field_omega0_deg_s"] = _num("field_omega0_deg_s", out["field_omega0_deg_s"], lo=0.0, lo_open=True)
    out["window_s"] = _num("window_s", out["window_s"], lo=0.1)
    for k in ("attribution", "impedance"):
        out[k] = _bool(k, out[k])
    out["amplitude_deg"] = _num("amplitude_deg", inputs["amplitude_deg"], lo=0.0, lo_open=True)
    out["start_deg"] = _num("start_deg", inputs["start_deg"])
    if inputs["field"] not in FIELDS:
        raise ParameterError(f"field {inputs['field']!r} is unknown; allowed: {', '.join(FIELDS)}",
                             name="field", value=inputs["field"], what=f"is unknown; allowed: {', '.join(FIELDS)}")
    if inputs["cocontraction_pct_mvc"] is not None:
        out["cocontraction_pct_mvc"] = _num("cocontraction_pct_mvc", inputs["cocontraction_pct_mvc"],
                                            lo=0.0, hi=100.0, hi_open=True)
    if inputs["feedback"] is not None:
        out["feedback"] = _bool("feedback", inputs["feedback"])
    out["trials"] = _int("trials", inputs["trials"], lo=1)
    out["seed"] = _seed(inputs["seed"])
    return out


def validate_flex_inputs(inputs: dict) -> dict:
    _require(inputs, FLEX_INPUTS, "flex")
    out = _validate_flex_common(inputs)
    out["speed_deg_s"] = _num("speed_deg_s", inputs["speed_deg_s"], lo=0.0, lo_open=True)
    out["resistance_nm"] = _num("resistance_nm", inputs["resistance_nm"], lo=0.0)
    return out


def validate_sweep_inputs(inputs: dict) -> dict:
    _require(inputs, SWEEP_INPUTS, "sweep")
    out = _validate_flex_common(inputs)
    out["speeds_deg_s"] = _nums("speeds_deg_s", inputs["speeds_deg_s"], lo=0.0, lo_open=True)
    out["resistances_nm"] = _nums("resistances_nm", inputs["resistances_nm"], lo=0.0)
    return out


# ======================================================================================
# Results
# ======================================================================================
def _flat_trial(t: dict) -> dict:
    """A per-trial row with its speed bands as flat columns (speed_band_power_pct_<lo>_<hi>,
    as a study's trials table holds them); the JSON keeps the nested table."""
    bands = t.get("speed_band_power_pct")
    if not isinstance(bands, dict):
        return dict(t)
    row = {k: v for k, v in t.items() if k != "speed_band_power_pct"}
    row.update({f"speed_band_power_pct_{b.replace('-', '_')}": v for b, v in bands.items()})
    return row


def _flat(prefix_row: dict, measures: dict) -> dict:
    """{"k": {"mean", "sd"}} -> {"k": mean, "k_sd": sd}, after prefix_row; a flexion's
    attribution becomes cv_speed_pct_<variant>[_sd] and noise_share_of_speed_variance[_sd]
    (and common_input_share_of_speed_variance[_sd] with a common input), and
    speed_variance_{common,trial_to_trial}_<variant>; the speed bands
    speed_band_power_pct_<lo>_<hi>[_sd], the ensemble split speed_variance_<part>;
    the mean spectra are left out (arrays: in the JSON)."""
    row = dict(prefix_row)
    measures = dict(measures)
    att = measures.pop("attribution", None)
    imp = measures.pop("impedance", None)
    measures.pop("spectra", None)  # the mean spectra: arrays, in the JSON only
    bands = measures.pop("speed_band_power_pct", None)
    if bands:  # speed_band_power_pct_<lo>_<hi>[_sd]
        for b, ms in bands.items():
            measures[f"speed_band_power_pct_{b.replace('-', '_')}"] = ms
    split = measures.pop("speed_variance", None)
    if split:  # speed_variance_<part> (deg^2/s^2) and shares
        for k, v in split.items():
            measures[f"speed_variance_{k}"] = v
    parts = measures.pop("damping_nms_per_rad", None)  # the damping decomposition (movement.damping_decomposition)
    if parts:
        for k in (*DAMPING_PARTS, "sum_of_parts", "linearity"):
            measures[f"damping_{k}_nms_per_rad"] = parts.get(k)
    if imp:
        measures["stiffness_nm_per_rad"] = imp["stiffness_nm_per_rad"]
        measures["damping_nms_per_rad"] = imp["damping_nms_per_rad"]
    if att:
        for variant, ms in att["cv_speed_pct"].items():
            measures[f"cv_speed_pct_{variant}"] = ms
        measures["noise_share_of_speed_variance"] = att["noise_share_of_speed_variance"]
        if "noise_share_of_trial_to_trial_variance" in att:
            measures["noise_share_of_trial_to_trial_variance"] = att["noise_share_of_trial_to_trial_variance"]
        for variant, sp in att.get("speed_variance", {}).items():
            for part in ("common", "trial_to_trial"):
                measures[f"speed_variance_{part}_{variant}"] = sp[part]
        if "common_input_share_of_speed_variance" in att:
            measures["common_input_share_of_speed_variance"] = att["common_input_share_of_speed_variance"]
    for k, v in measures.items():
        if isinstance(v, dict) and set(v) == {"mean", "sd"}:
            row[k] = v["mean"]
            row[f"{k}_sd"] = v["sd"]
        else:
            row[k] = v
    return row


@dataclass
class _Result:
    """A scenario's result.

    run: the JSON-ready result (what ``to_json`` and the CLI's ``--json`` write).
    model: the Model it ran.  raw: the run's time series (:class:`engine.RunResult`:
    hist (trials x channels x steps) at raw.dt), kept where the scenario keeps it.
    """

    run: dict
    model: Model = dc_field(repr=False)
    raw: engine.RunResult | None = dc_field(default=None, repr=False)

    @property
    def summary(self) -> list[dict]:
        raise NotImplementedError

    @property
    def per_trial(self) -> list[dict]:
        raise NotImplementedError

    def to_frame(self, which: str = "summary"):
        """A pandas DataFrame of ``summary`` (default) or ``per_trial`` rows; column
        names carry the unit (``_n``, ``_pct``, ``_deg_s``, ...); ``X_sd`` is the SD
        across trials of ``X``."""
        import pandas as pd

        if which not in ("summary", "per_trial"):
            raise ValueError(f"which={which!r} must be 'summary' or 'per_trial'")
        return pd.DataFrame(self.summary if which == "summary" else self.per_trial)

    def to_json(self, path, *, name: str = "json") -> Path:
        """Write ``run`` as JSON (atomically; refuses NaN).  name: how errors call the file."""
        return write_json_atomic(path, self.run, name=name)

    def _record(self, path, *, scenario, trial, detail, spawn, plan=None, info=None, mvc=None):
        from .viz.record import write_recording  # the viewer layer sits above the core

        if self.raw is None:
            raise ValueError("this result kept no time series to record (run it with detail_trial / record)")
        return write_recording(path, scenario=scenario, res=self.raw, trial=trial, plant=self.model.plant,
                               mvc_force_n=mvc, info=info if info is not None else self.run, plan=plan,
                               detail=detail, spawn=spawn)


@dataclass
class IsometricResult(_Result):
    """The isometric experiment.  ``summary``: one row per level; ``per_trial``: one
    row per trial (level, trial, mean/SD/CV of the flexor force in the kept window,
    joint and holding torque)."""

    trial_measures: list = dc_field(default_factory=list, repr=False)

    @property
    def levels(self) -> list[dict]:
        return self.run["levels"]

    @property
    def mvc_force_n(self) -> float:
        return self.run["mvc_force_n"]

    @property
    def summary(self) -> list[dict]:
        return [_flat({"level": i}, lv) for i, lv in enumerate(self.run["levels"])]

    @property
    def per_trial(self) -> list[dict]:
        rows = []
        for i, (lv, m) in enumerate(zip(self.run["levels"], self.trial_measures)):
            for j in range(len(m["mean"])):
                rows.append({"level": i, "excitation": lv["excitation"], "target_mvc_pct": lv["target_mvc_pct"],
                             "trial": j, "mean_force_n": float(m["mean"][j]), "sd_force_n": float(m["sd"][j]),
                             "cv_force_pct": defined(m["cv_pct"][j:j + 1])[0],
                             "cv_force_zeroed_pct": defined(m["cv_zeroed_pct"][j:j + 1])[0],
                             "joint_torque_nm": float(m["torque"][j]),
                             "holding_torque_nm": float(m["hold"][j])})
        return rows

    def record(self, path=None, *, trial: int | None = None, detail: str = "full", spawn: bool = False):
        """Write the kept trial (run with detail_trial=K) as a rerun recording."""
        t = self.raw.detail["trial"] if (trial is None and self.raw is not None and self.raw.detail) else (trial or 0)
        return self._record(path, scenario="isometric", trial=t, detail=detail, spawn=spawn,
                            mvc=self.mvc_force_n)


@dataclass
class FlexionResult(_Result):
    """One slow-flexion condition.  ``summary``: one row (means and SDs across
    trials); ``per_trial``: one row per trial."""

    plan: FlexionPlan | None = dc_field(default=None, repr=False)

    @property
    def results(self) -> dict:
        return self.run["results"]

    def _condition(self) -> dict:
        r = self.run
        return {"speed_deg_s": r["speed_deg_s"], "resistance_nm": r["resistance_nm"], "field": r["field"]}

    @property
    def summary(self) -> list[dict]:
        return [_flat(self._condition(), self.run["results"])]

    @property
    def per_trial(self) -> list[dict]:
        return [{**self._condition(), "trial": j, **_flat_trial(t)} for j, t in enumerate(self.run["per_trial"])]

    def record(self, path=None, *, trial: int | None = None, detail: str = "full", spawn: bool = False):
        t = self.raw.detail["trial"] if (trial is None and self.raw is not None and self.raw.detail) else (trial or 0)
        info = {k: v for k, v in self.run.items() if k != "per_trial"}
        if 0 <= t < len(self.run["per_trial"]):
            info["trial_measures"] = self.run["per_trial"][t]  # the recorded trial's own measures
        return self._record(path, scenario="flex", trial=t, detail=detail, spawn=spawn, plan=self.plan,
                            info=info, mvc=self.model.static_mvc_force_n)


@dataclass
class SweepResult(_Result):
    """Slow flexion over speeds x resistances.  ``summary``: one row per condition;
    ``per_trial``: one row per trial of every condition.  ``partial``: the sweep was
    interrupted and holds only its finished conditions.  ``raw`` is the recorded
    condition's run (``record=(speed, resistance)``), if any."""

    condition_trials: list = dc_field(default_factory=list, repr=False)
    recorded: tuple | None = None
    plan: FlexionPlan | None = dc_field(default=None, repr=False)
    interrupted: str | None = None  # "SIGINT" or "SIGTERM" when partial

    @property
    def partial(self) -> bool:
        return bool(self.run["partial"])

    @property
    def summary(self) -> list[dict]:
        f = self.run["field"]
        return [_flat({"speed_deg_s": c["speed_deg_s"], "resistance_nm": c["resistance_nm"], "field": f},
                      c["results"]) for c in self.run["conditions"]]

    @property
    def per_trial(self) -> list[dict]:
        f = self.run["field"]
        return [{"speed_deg_s": c["speed_deg_s"], "resistance_nm": c["resistance_nm"], "field": f, "trial": j,
                 **_flat_trial(t)} for c, per in zip(self.run["conditions"], self.condition_trials)
                for j, t in enumerate(per)]

    def record(self, path=None, *, detail: str = "full", spawn: bool = False):
        """Write trial 0 of the recorded condition as a rerun recording."""
        if self.recorded is None:
            raise ValueError("no condition was kept for recording: run sweep(..., record=(speed, resistance))")
        info = {k: v for k, v in self.run.items() if k != "conditions"}
        info["recorded_condition"] = next(c for c in self.run["conditions"]
                                          if (c["speed_deg_s"], c["resistance_nm"]) == tuple(self.recorded))
        return self._record(path, scenario="sweep", trial=0, detail=detail, spawn=spawn, plan=self.plan,
                            info=info, mvc=self.model.static_mvc_force_n)


# ======================================================================================
# Progress
# ======================================================================================
class _Progress:
    """progress=True: on a terminal, a tqdm bar on stderr (shown only for runs longer
    than 2 s); elsewhere (a batch job's log) one plain line on stderr at most every
    PLAIN_EVERY_S, so logs stay readable.  A callable: called with the fraction
    done.  None/False: silent."""

    PLAIN_EVERY_S = 30.0

    def __init__(self, progress, total: float, desc: str, unit: str = "s"):
        import sys

        self.cb = progress if callable(progress) else None
        self.bar = None
        self.plain = False
        self.desc, self.total, self.done = desc, total, 0.0
        self.t0 = self.last = time.perf_counter()
        if progress is True:
            if sys.stderr.isatty():
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=desc, unit=unit, unit_scale=False, delay=2.0, leave=False,
                                file=sys.stderr, dynamic_ncols=True,
                                bar_format="{desc}: {percentage:3.0f}% |{bar}| {n:.0f}/{total:.0f} {unit} "
                                           "simulated [{elapsed}<{remaining}]")
            else:
                self.plain = True

    def to(self, value: float):
        value = min(value, self.total)
        if self.bar is not None:
            self.bar.update(value - self.done)
        self.done = value
        if self.plain:
            now = time.perf_counter()
            if now - self.last >= self.PLAIN_EVERY_S and 0 < value < self.total:
                import sys

                el = now - self.t0
                print(f"{self.desc}: {100 * value / self.total:.0f} % ({value:.0f} of {self.total:.0f} s simulated), "
                      f"{el:.0f} s elapsed, ~{el / value * (self.total - value):.0f} s left", file=sys.stderr, flush=True)
                self.last = now
        if self.cb is not None:
            self.cb(value / self.total if self.total else 1.0)

    def close(self):
        if self.bar is not None:
            self.bar.close()


# ======================================================================================
# Scenarios
# ======================================================================================
def isometric(model: Model | None = None, *, excitation=None, target_mvc=None, trials: int = 20,
              duration_s: float = 3.0, discard_s: float = 1.0, seed: int = 0, detail_trial: int = -1,
              cv_method: str = "window", log=None) -> IsometricResult:
    """The paper's isometric experiment (Fig. 3): the elbow held at plant.hold_angle_deg,
    the flexor at constant excitation for each level, trials x duration_s, the first
    discard_s dropped.  Levels as excitations E in [0, 100] (``excitation``) or as
    %MVC targets in (0, 100) (``target_mvc``; E is calibrated on the experiment's own
    seeds to 1 % of the target).  detail_trial: keep that trial's per-unit traces
    (for ``record``).  cv_method: "window" (the CV over the whole kept window, the
    paper) or "segments" (linearly detrended 1-s segments, averaged: Moritz et al.
    2005).  Each level reports the CV of total force (cv_force_pct) and of the force
    above the resting baseline, the same seeds at E = 0 (cv_force_zeroed_pct).
    log: a callable for progress lines."""
    model = _model(model)
    inputs = validate_isometric_inputs({"excitation": excitation, "target_mvc_pct": target_mvc, "trials": trials,
                                        "duration_s": duration_s, "discard_s": discard_s, "seed": seed,
                                        "cv_method": cv_method})
    protocol = IsometricProtocol(trials=inputs["trials"], duration_s=inputs["duration_s"],
                                 discard_s=inputs["discard_s"], cv_method=inputs["cv_method"])
    nlev = len(inputs["excitation"] or inputs["target_mvc_pct"])
    detail_trial = _scalar(detail_trial)  # np.int64 too
    if not (isinstance(detail_trial, int) and not isinstance(detail_trial, bool)
            and -1 <= detail_trial < nlev * inputs["trials"]):
        raise bad_value("detail_trial", detail_trial, f"must be < {nlev * inputs['trials']} (the run's number of trials), or -1 for none")
    protocol.validate(model.plant.dt)
    engine.check_memory((nlev + 2) * protocol.trials, protocol.nsteps(model.plant.dt), model.params.pool.n_units,
                        detail=detail_trial >= 0, knob="lower trials or duration_s (--trials, --duration)")
    if inputs["target_mvc_pct"] is not None:
        # refuse targets below the resting force before the MVC trials run; the
        # noise-free static MVC stands in for the measured one here (they differ by
        # ~0.3 %), and calibrate() checks again against the measured MVC
        floor = resting_force_pct(model.params, model.static_mvc_force_n)
        for t in inputs["target_mvc_pct"]:
            if t < floor:
                raise ParameterError(f"target {t:g} %MVC lies below the resting force {floor:.3g} %MVC",
                                     name="target_mvc_pct", value=t,
                                     what=f"lies below the resting force {floor:.3g} %MVC (the force at E = 0, "
                                          f"from the active-state floor muscle.q0)")
    if log:
        log(f"isometric: {nlev} level(s) x {protocol.trials} trials x {protocol.duration_s:g} s, seed {inputs['seed']}")
    t0 = time.perf_counter()
    out, res, per_level = run_isometric(model.params, model.plant, excitations=inputs["excitation"],
                                        target_mvc_pct=inputs["target_mvc_pct"], protocol=protocol,
                                        seed=inputs["seed"], log=log, detail_trial=detail_trial)
    out["wall_time_s"] = time.perf_counter() - t0
    out.update(inputs=inputs, **_meta(model))
    return IsometricResult(run=out, model=model, raw=res, trial_measures=per_level)


def _controller_model(model: Model, cocontraction_pct_mvc, feedback) -> Model:
    over = {}
    if cocontraction_pct_mvc is not None:
        over["cocontraction_pct_mvc"] = cocontraction_pct_mvc
    if feedback is not None:
        over["feedback"] = feedback
    return model.replace(controller=over) if over else model


def _plan(inputs: dict, speed: float) -> FlexionPlan:
    return FlexionPlan(speed_deg_s=speed, amplitude_deg=inputs["amplitude_deg"], start_deg=inputs["start_deg"])


def _check_condition(model: Model, plan: FlexionPlan, fld: Field, trials: int, window_s: float) -> None:
    """Every check a flexion condition needs before it runs (plan, field, CV window,
    memory, what the muscles can carry), without running it."""
    plan.validate(model.plant, window_s)
    fld.validate()
    engine.check_memory(trials, plan.nsteps(model.plant.dt), model.params.pool.n_units, plan=True,
                        knob="lower trials, or the duration (amplitude / speed: a faster or shorter flexion)")
    check_inputs(model.params, model.plant, plan, fld)


def _warn_untracked(per, plan, fld, log) -> None:
    """One warning line when trials did not track (their CV of speed is null)."""
    bad = sum(t["cv_speed_pct"] is None for t in per)
    if bad:
        from .movement import TRACKING_MIN_FRAC

        msg = (f"warning: {bad} of {len(per)} trial(s) at {plan.speed_deg_s:g} deg/s ({fld.kind} {fld.level:g}) did "
               f"not track: mean speed below {100 * TRACKING_MIN_FRAC:.0f} % of the target over the window; their "
               f"CV of speed is null")
        if log:
            log(msg)
        else:
            import warnings

            warnings.warn(msg, stacklevel=3)


def _flex_out(inputs, plan, fld, ctl, results, per) -> dict:
    return {"scenario": "flex", "seed": inputs["seed"], "trials": inputs["trials"], "window_s": inputs["window_s"],
            "speed_deg_s": plan.speed_deg_s, "amplitude_deg": plan.amplitude_deg, "start_deg": plan.start_deg,
            "resistance_nm": fld.level, "field": fld.kind, "feedback": ctl.feedback,
            "cocontraction_pct_mvc": ctl.cocontraction_pct_mvc, "duration_s": plan.duration_s,
            "results": results, "per_trial": per}


def _field_args(field, resistance_nm):
    """(kind, level, omega0_deg_s) from a Field or a kind and a level."""
    if isinstance(field, Field):
        if resistance_nm is not None and resistance_nm != field.level:
            raise ParameterError("give the resistance either in Field(kind, level) or as resistance_nm, not both")
        return field.kind, field.level, field.omega0_deg_s
    return field, (0.0 if resistance_nm is None else resistance_nm), OPTIONAL_INPUTS["field_omega0_deg_s"]


def _field(inputs: dict, level: float) -> Field:
    return Field(inputs["field"], level, omega0_deg_s=inputs["field_omega0_deg_s"])


def flexion(model: Model | None = None, *, speed_deg_s: float = 5.0, amplitude_deg: float = 40.0,
            start_deg: float = 40.0, field: Field | str = DEFAULT_FIELD, resistance_nm: float | None = None,
            cocontraction_pct_mvc: float | None = None, feedback: bool | None = None, trials: int = 10,
            seed: int = 0, detail_trial: int = -1, window_s: float = DEFAULT_WINDOW_S, attribution: bool = False,
            impedance: bool = False, progress=None, log=None) -> FlexionResult:
    """One slow-flexion condition: start_deg -> start_deg + amplitude_deg at
    speed_deg_s (minimum-jerk ramps of 0.5 s, holds of 0.5 and 1.5 s) against a
    resistive field (``Field(kind, level)``, or a kind and resistance_nm), under the
    model's controller (cocontraction_pct_mvc / feedback override it).  Trial j
    draws the noise of trial j of every other condition (common random numbers).
    window_s: the CV window, the last window_s of the constant-speed phase (a plan
    whose constant phase is shorter is refused, naming the amplitude it needs).
    attribution: also run the condition, with the same seeds, without discharge
    noise, as Hill-only muscles (rate mode) and with one muscle's noise only
    (movement.ATTRIBUTION); results["attribution"] then says how much of the
    speed's variance the discharge noise makes (4 more runs of the condition).
    impedance: also probe the joint's stiffness and damping in the noise-free run
    with a small torque pulse against its twin (movement.impedance; 2 more runs of
    one trial): results["impedance"].
    progress: True for a bar on stderr, or a callable(fraction); log: a callable
    for warning lines (default: warnings to stderr)."""
    model = _model(model)
    kind, level, omega0 = _field_args(field, resistance_nm)
    inputs = validate_flex_inputs({"amplitude_deg": amplitude_deg, "start_deg": start_deg, "field": kind,
                                   "field_omega0_deg_s": omega0,
                                   "cocontraction_pct_mvc": cocontraction_pct_mvc, "feedback": feedback,
                                   "trials": trials, "seed": seed, "speed_deg_s": speed_deg_s,
                                   "resistance_nm": level, "window_s": window_s, "attribution": attribution,
                                   "impedance": impedance})
    detail_trial = _scalar(detail_trial)  # np.int64 too
    if not (isinstance(detail_trial, int) and not isinstance(detail_trial, bool)
            and -1 <= detail_trial < inputs["trials"]):
        raise bad_value("detail_trial", detail_trial, f"must be < {inputs['trials']} (the run's number of trials), or -1 for none")
    run_model = _controller_model(model, inputs["cocontraction_pct_mvc"], inputs["feedback"])
    plan, fld = _plan(inputs, inputs["speed_deg_s"]), _field(inputs, inputs["resistance_nm"])
    _check_condition(run_model, plan, fld, inputs["trials"], inputs["window_s"])
    bar = _Progress(progress, plan.duration_s, f"flex {plan.speed_deg_s:g} deg/s")
    t0 = time.perf_counter()
    try:
        r, per, res = run_flexion(run_model.params, run_model.plant, plan, fld, trials=inputs["trials"],
                                  seed=inputs["seed"], detail_trial=detail_trial, window_s=inputs["window_s"],
                                  attribute=inputs["attribution"], probe_impedance=inputs["impedance"],
                                  progress=lambda f: bar.to(f * plan.duration_s))
    finally:
        bar.close()
    _warn_untracked(per, plan, fld, log)
    ff = r.pop("feedforward")
    out = _flex_out(inputs, plan, fld, run_model.params.controller, r, per)
    out["feedforward"] = ff
    out["wall_time_s"] = time.perf_counter() - t0
    out.update(inputs=inputs, **_meta(model))
    return FlexionResult(run=out, model=model, raw=res, plan=plan)


def sweep(model: Model | None = None, *, speeds=(5.0, 10.0), resistances=(0.0, 0.5, 1.0, 2.0, 4.0),
          field: str | Field = DEFAULT_FIELD, amplitude_deg: float = 40.0, start_deg: float = 40.0,
          cocontraction_pct_mvc: float | None = None, feedback: bool | None = None, trials: int = 10,
          seed: int = 0, record=None, conditions=None, window_s: float = DEFAULT_WINDOW_S,
          attribution: bool = False, impedance: bool = False, progress=None, log=None) -> SweepResult:
    """Slow flexion over speeds (deg/s) x resistances (field level), each condition
    exactly as :func:`flexion` runs it (so a cell equals the same flexion, bit for
    bit).  Without record, attribution and impedance it is a study
    (:func:`neuroelbow.study.run_study`): the trials of all conditions run together in
    chunks; with them, condition by condition.  Every condition is checked before
    the first runs.  Ctrl-C or SIGTERM
    stops it: the result then holds the finished conditions, ``partial`` is true
    and ``interrupted`` names the signal.  record=(speed, resistance) keeps trial 0
    of that condition for ``record``.  conditions: an explicit list of (speed,
    resistance) pairs to run instead of the full cross (replay of a partial sweep).
    progress: True for a bar on stderr, or a callable(fraction); log: a callable for
    one line per finished condition."""
    model = _model(model)
    if isinstance(field, Field):
        if field.level:
            raise ParameterError("a sweep's field levels are its resistances: give Field(kind) without a level")
        kind, omega0 = field.kind, field.omega0_deg_s
    else:
        kind, omega0 = field, OPTIONAL_INPUTS["field_omega0_deg_s"]
    inputs = validate_sweep_inputs({"amplitude_deg": amplitude_deg, "start_deg": start_deg, "field": kind,
                                    "field_omega0_deg_s": omega0, "window_s": window_s, "attribution": attribution,
                                    "impedance": impedance,
                                    "cocontraction_pct_mvc": cocontraction_pct_mvc, "feedback": feedback,
                                    "trials": trials, "seed": seed, "speeds_deg_s": speeds,
                                    "resistances_nm": resistances})
    speeds, levels = inputs["speeds_deg_s"], inputs["resistances_nm"]
    cross = [(s, r) for s in speeds for r in levels]
    conds = cross if conditions is None else _conditions(conditions, cross)
    if record is not None:
        record = _pair("record", record)
        if record not in conds:
            raise ParameterError(f"record={_show_pair(record)} must be (speed, resistance) of one of the sweep's "
                                 f"conditions")
    run_model = _controller_model(model, inputs["cocontraction_pct_mvc"], inputs["feedback"])
    parts = {c: (_plan(inputs, c[0]), _field(inputs, c[1])) for c in conds}
    for c, (plan, fld) in parts.items():
        _check_condition(run_model, plan, fld, inputs["trials"], inputs["window_s"])
    total = sum(p.duration_s for p, _ in parts.values())
    bar = _Progress(progress, total, f"sweep ({len(conds)} conditions)")
    done_sim = 0.0
    t0 = time.perf_counter()
    results, per_trials, kept, interrupted = [], [], None, None
    if record is None and not inputs["attribution"] and not inputs["impedance"]:
        # the study engine: every condition's trials in one batch (chunks of trials
        # across conditions), the same trials as run_flexion runs one by one
        results, per_trials, interrupted = _sweep_by_study(model, run_model, inputs, conds, parts, bar, total, log)
        conds = []  # done
    try:
        for n, c in enumerate(conds):
            plan, fld = parts[c]
            keep = record is not None and c == record
            r, per, res = run_flexion(run_model.params, run_model.plant, plan, fld, trials=inputs["trials"],
                                      seed=inputs["seed"], detail_trial=0 if keep else -1, window_s=inputs["window_s"],
                                      attribute=inputs["attribution"], probe_impedance=inputs["impedance"],
                                      progress=lambda f, d=done_sim, p=plan: bar.to(d + f * p.duration_s))
            _warn_untracked(per, plan, fld, log)
            if keep:
                kept = res
            ff = r.pop("feedforward")
            results.append({"speed_deg_s": c[0], "resistance_nm": c[1], "results": r, "feedforward": ff})
            per_trials.append(per)
            done_sim += plan.duration_s
            if log:
                el = time.perf_counter() - t0
                log(f"sweep: {n + 1}/{len(conds)} conditions ({c[0]:g} deg/s, {c[1]:g}) done, {el:.0f} s elapsed, "
                    f"~{el / done_sim * (total - done_sim):.0f} s left")
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM through neuroelbow.io.Terminated
        interrupted = "SIGTERM" if isinstance(e, Terminated) else "SIGINT"
        if log:
            log(f"sweep: interrupted ({interrupted}) after {len(results)} of {len(conds)} conditions; keeping those")
    finally:
        bar.close()
    ctl = run_model.params.controller
    out = {"scenario": "sweep", "seed": inputs["seed"], "trials": inputs["trials"], "speeds_deg_s": speeds,
           "resistances_nm": levels, "field": inputs["field"], "feedback": ctl.feedback,
           "amplitude_deg": inputs["amplitude_deg"], "start_deg": inputs["start_deg"],
           "cocontraction_pct_mvc": ctl.cocontraction_pct_mvc, "window_s": inputs["window_s"],
           "partial": interrupted is not None,
           "conditions": results, "wall_time_s": time.perf_counter() - t0}
    out.update(inputs=inputs, **_meta(model))
    return SweepResult(run=out, model=model, raw=kept, condition_trials=per_trials,
                       recorded=record if kept is not None else None,
                       plan=parts[record][0] if record is not None else None, interrupted=interrupted)


def _show_pair(p) -> str:
    return f"({', '.join(compact(x) for x in p)})"


def _pair(name, v) -> tuple[float, float]:
    """(speed, resistance): two numbers (a tuple, list or 1-D array), not a string."""
    if isinstance(v, np.ndarray):
        v = v.tolist() if v.ndim == 1 else v
    if isinstance(v, (str, bytes)) or not isinstance(v, (tuple, list)) or len(v) != 2:
        raise bad_value(name, v, "must be (speed, resistance): a pair of numbers")
    return _num(f"{name} speed", v[0]), _num(f"{name} resistance", v[1])


def _conditions(conditions, cross) -> list[tuple[float, float]]:
    """A sweep's explicit conditions: a non-empty list of distinct (speed, resistance)
    pairs, each one of speeds x resistances (the sweep records those)."""
    if isinstance(conditions, (str, bytes, dict)) or not isinstance(conditions, (list, tuple)) or not conditions:
        raise bad_value("conditions", conditions, "must be a non-empty list of (speed, resistance) pairs")
    out = []
    for c in conditions:
        c = _pair("conditions", c)
        if c not in cross:
            raise ParameterError(f"conditions: {_show_pair(c)} is not one of speeds x resistances")
        if c in out:
            raise ParameterError(f"conditions: {_show_pair(c)} is given twice")
        out.append(c)
    return out


_INT_MEASURES = ("active_units_flexor", "active_units_extensor")


def _cell(name, v):
    """A per-trial measure read back from a study table: None for a null (NaN), an
    int for the unit counts (as trial_measures gives them), else a float."""
    if v is None or v != v:
        return None
    return int(v) if name in _INT_MEASURES else float(v)


def _sweep_by_study(model, run_model, inputs, conds, parts, bar, total, log):
    """A sweep's conditions as one study (neuroelbow.study): (results, per-trial lists,
    interrupted), the finished conditions only when interrupted."""
    from . import study as S
    from .movement import BAND_COLUMNS, BAND_KEY, MEASURE_KEYS, condition_measures, summarize
    from .measures import SPEED_BANDS_HZ

    cc = run_model.params.controller.cocontraction_pct_mvc
    study = {"format": S.STUDY_FORMAT, "scenario": "flex", "trials": inputs["trials"], "seed": inputs["seed"],
             "settings": {"amplitude_deg": inputs["amplitude_deg"], "start_deg": inputs["start_deg"],
                          "window_s": inputs["window_s"], "feedback": inputs["feedback"],
                          "field_omega0_deg_s": inputs["field_omega0_deg_s"]},
             "conditions": [{"speed_deg_s": float(c[0]), "resistance_nm": float(c[1]), "field": inputs["field"],
                             "cocontraction_pct_mvc": float(cc), "param_set": "base"} for c in conds],
             "param_sets": {"base": model.params.to_dict()}, "mjcf": model.mjcf, "record": [], "chunk_trials": None}
    left = {n: inputs["trials"] for n in range(len(conds))}
    done_sim, t0 = [0.0], time.perf_counter()

    def finished(cols):  # one line per finished condition, as the condition-by-condition sweep logs
        for ci in cols["condition"]:
            left[ci] -= 1
            if left[ci] == 0 and log:
                c = conds[ci]
                done_sim[0] += parts[c][0].duration_s
                el = time.perf_counter() - t0
                n = sum(v == 0 for v in left.values())
                log(f"sweep: {n}/{len(conds)} conditions ({c[0]:g} deg/s, {c[1]:g}) done, {el:.0f} s elapsed, "
                    f"~{el / done_sim[0] * (total - done_sim[0]):.0f} s left")

    res = S.run_study(study, progress=lambda f: bar.to(f * total), log=log, on_chunk=finished, keep_windows=True)
    bar.close()
    results, per_trials = [], []
    t = res.trials
    for ci, c in enumerate(conds):
        rows = t[t["condition"] == ci] if t is not None else t
        if rows is None or len(rows) < inputs["trials"]:
            break  # interrupted: only whole conditions are kept
        per = [{k: _cell(k, v) for k, v in zip(MEASURE_KEYS, vals)}
               for vals in rows[list(MEASURE_KEYS)].itertuples(index=False, name=None)]
        for row, vals in zip(per, rows[list(BAND_COLUMNS)].itertuples(index=False, name=None)):
            row[BAND_KEY] = {b: _cell(b, v) for b, v in zip(SPEED_BANDS_HZ, vals)}
        plan, fld = parts[c]
        _warn_untracked(per, plan, fld, log)
        ff = build_inputs(run_model.params, run_model.plant, plan, fld)[0].feedforward  # memoised: no re-learning
        summ = summarize(per)
        win = np.stack([res.windows[(ci, j)] for j in range(inputs["trials"])])  # trial order, as run_flexion
        summ.update(condition_measures(win, 1.0 / run_model.plant.dt))
        results.append({"speed_deg_s": c[0], "resistance_nm": c[1], "results": summ, "feedforward": ff})
        per_trials.append(per)
    return results, per_trials, res.interrupted


# ======================================================================================
# Replay
# ======================================================================================
@dataclass
class ReplayResult:
    """A replay: the new result, the differences from the file (empty = identical),
    and notes (version or MJCF changes that did not change a number)."""

    result: _Result
    diffs: list
    notes: list

    @property
    def identical(self) -> bool:
        return not self.diffs


# keys that legitimately differ between a run and its replay
_VOLATILE = {"wall_time_s", "version"}
# results that a file written before they existed lacks, not a difference
_NEWER = {"cv_force_zeroed_pct", "resting_force_n", "cv_method", "segment_s",
          # issue 20's measures (movement.MEASURE_KEYS and condition_measures)
          "sd_speed_deg_s", "reversal_fraction", "speed_peaks_per_s_sd", "accel_peak_hz",
          "speed_power_above_20_hz_pct", "active_units_flexor", "active_units_extensor",
          "recruited_units_flexor", "recruited_units_extensor", "speed_band_power_pct", "speed_variance",
          "spectra", "noise_share_of_trial_to_trial_variance"}


def _diff(a, b, path="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k in _VOLATILE:
                continue
            if k in a and k not in b or k in b and k not in a and k not in _NEWER:
                out.append(f"{path}.{k}: only in {'the file' if k in a else 'the replay'}")
            elif k not in a:
                continue  # a measure added since the file was written
            else:
                out += _diff(a[k], b[k], f"{path}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} entries vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]


def _replay_model(old: dict, notes: list) -> Model:
    params = ModelParams.from_dict(old["params"]) if isinstance(old["params"], dict) else None
    if params is None:
        raise ParameterError("params must be a table of groups")
    mj = old.get("mjcf")
    if isinstance(mj, dict):
        xml, given, sha = mj.get("xml"), mj.get("path"), mj.get("sha256")
        if not isinstance(xml, str) or not isinstance(sha, str):
            raise ParameterError("mjcf must hold the MJCF's xml and sha256")
        if hashlib.sha256(xml.encode()).hexdigest() != sha:
            raise ParameterError("the recorded MJCF content does not match its sha256 (edited?)")
        if given is not None:
            p = Path(given)
            if not p.is_file():
                notes.append(f"the MJCF file {given!r} is not here; replaying with its recorded content")
            elif hashlib.sha256(p.read_bytes()).hexdigest() != sha:
                notes.append(f"the MJCF file {given!r} has changed since the run; replaying with its recorded "
                             f"content")
        model = Model(params, mjcf=given, mjcf_xml=xml)
        if given is None and model.plant.xml != Model(params).plant.xml:
            notes.append("the packaged MJCF has changed since the run; replaying with its recorded content")
        return model
    if mj is not None and not isinstance(mj, str):
        raise ParameterError("mjcf must be a path or the recorded MJCF")
    notes.append("the file records the MJCF by path only (an older neuroelbow); replaying with that file")
    return Model(params, mjcf=mj)


def replay(source) -> ReplayResult:
    """Re-run a result (a path to a result JSON, or its dict) with its recorded inputs,
    parameters, MJCF content and seed, validated exactly as a new run, and compare
    every number.  A partial sweep replays only its finished conditions.  A version
    difference alone is a note, not a difference."""
    if isinstance(source, (str, os.PathLike)):
        p = _path_arg("replay", source)
        if p.is_dir():
            if (p / "study.json").is_file():
                raise ParameterError(f"replay: {str(source)!r} is a study's directory; replay a study with "
                                     f"neuroelbow.replay_study({str(source)!r}) (or `neuroelbow replay "
                                     f"{str(source)}`)")
            raise ParameterError(f"replay: {str(source)!r} is a directory, not a result JSON (a study's "
                                 f"directory holds a study.json: replay it with neuroelbow.replay_study)")
        if not p.is_file():
            raise ParameterError(f"replay: file {str(source)!r} does not exist")
        try:
            old = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ParameterError(f"replay: {str(source)!r} is not a neuroelbow result JSON "
                                 f"({e.__class__.__name__})") from None
        where = repr(str(source))
    elif isinstance(source, dict):
        old, where = source, "the result"
    else:
        raise bad_value("replay", source, "must be a result JSON's path or its dict (a study's directory: "
                        "neuroelbow.replay_study)")
    if not isinstance(old, dict) or old.get("scenario") not in _RUNNERS or "inputs" not in old or "params" not in old:
        raise ParameterError(f"replay: {where} has no scenario/inputs/params of a neuroelbow isometric, flex or "
                             f"sweep result")
    notes = []
    try:
        model = _replay_model(old, notes)
        new = _RUNNERS[old["scenario"]](model, old)
    except ParameterError as e:
        raise ParameterError(f"replay: {where}: recorded {e}") from None
    if old.get("version") != __version__:
        notes.append(f"the file was written by neuroelbow {old.get('version')}, this is {__version__}")
    a, b = json.loads(json.dumps(old)), json.loads(json.dumps(new.run))
    if old["scenario"] == "sweep" and old.get("partial"):
        notes.append(f"the file is a partial sweep: replayed its {len(old.get('conditions', []))} finished "
                     f"condition(s)")
        a.pop("partial", None)
        b.pop("partial", None)
    return ReplayResult(result=new, diffs=_diff(a, b), notes=notes)


def _replay_isometric(model, old):
    i = validate_isometric_inputs(old["inputs"])
    return isometric(model, excitation=i["excitation"], target_mvc=i["target_mvc_pct"], trials=i["trials"],
                     cv_method=i["cv_method"],
                     duration_s=i["duration_s"], discard_s=i["discard_s"], seed=i["seed"])


def _replay_flex(model, old):
    i = validate_flex_inputs(old["inputs"])
    return flexion(model, speed_deg_s=i["speed_deg_s"], amplitude_deg=i["amplitude_deg"], start_deg=i["start_deg"],
                   field=Field(i["field"], i["resistance_nm"], omega0_deg_s=i["field_omega0_deg_s"]),
                   cocontraction_pct_mvc=i["cocontraction_pct_mvc"],
                   feedback=i["feedback"], trials=i["trials"], seed=i["seed"], window_s=i["window_s"],
                   attribution=i["attribution"], impedance=i["impedance"])


def _replay_sweep(model, old):
    i = validate_sweep_inputs(old["inputs"])
    conds = None
    if old.get("partial"):
        cs = old.get("conditions")
        if not isinstance(cs, list):
            raise ParameterError("conditions must be a list")
        conds = [(c["speed_deg_s"], c["resistance_nm"]) for c in cs]
    return sweep(model, speeds=i["speeds_deg_s"], resistances=i["resistances_nm"],
                 field=Field(i["field"], 0.0, omega0_deg_s=i["field_omega0_deg_s"]),
                 amplitude_deg=i["amplitude_deg"], start_deg=i["start_deg"],
                 cocontraction_pct_mvc=i["cocontraction_pct_mvc"], feedback=i["feedback"], trials=i["trials"],
                 seed=i["seed"], conditions=conds, window_s=i["window_s"], attribution=i["attribution"],
                 impedance=i["impedance"])


_RUNNERS = {"isometric": _replay_isometric, "flex": _replay_flex, "sweep": _replay_sweep}
