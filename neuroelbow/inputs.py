"""The Python API's input checks: numbers (Python or NumPy), integers, seeds, booleans
and lists, each refused in one line (ParameterError) before anything runs; the
scenarios' recorded inputs and their validation (validate_*_inputs)."""

from __future__ import annotations

import math

import numpy as np

from .isometric import IsometricProtocol
from .movement import DEFAULT_WINDOW_S, FIELDS
from .params import ParameterError, bad_value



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
