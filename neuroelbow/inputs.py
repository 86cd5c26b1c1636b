"""The scenarios' recorded inputs and their validation (validate_*_inputs): each value
checked by neuroelbow.checks and refused in one line (ParameterError) before anything runs."""

from __future__ import annotations

from .checks import bad_value, choice, flag, integer, number, numbers, run_seed
from .isometric import IsometricProtocol
from .movement import DEFAULT_WINDOW_S, FIELDS
from .params import ParameterError


# ======================================================================================
# Validation of the inputs (one place: the CLI, the API and replay all come here; each
# value checked by neuroelbow.checks, the one mechanism)
# ======================================================================================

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
        out["excitation"] = numbers("excitation", exc, lo=0.0, hi=100.0)
    else:
        out["target_mvc_pct"] = numbers("target_mvc_pct", tgt, lo=0.0, hi=100.0, lo_open=True, hi_open=True, unit="%MVC")
    out["trials"] = integer("trials", inputs["trials"], lo=1)
    out["seed"] = run_seed(inputs["seed"])
    out["duration_s"] = number("duration_s", inputs["duration_s"], lo=0.0, lo_open=True, unit="s")
    out["discard_s"] = number("discard_s", inputs["discard_s"], lo=0.0, unit="s")
    # the protocol checks the rest (discard < duration)
    IsometricProtocol(trials=out["trials"], duration_s=out["duration_s"], discard_s=out["discard_s"],
                      cv_method=out["cv_method"])
    return out


def _validate_flex_common(inputs: dict) -> dict:
    out = {**OPTIONAL_INPUTS, **inputs}
    out["field_omega0_deg_s"] = number("field_omega0_deg_s", out["field_omega0_deg_s"], lo=0.0, lo_open=True, unit="deg/s")
    out["window_s"] = number("window_s", out["window_s"], lo=0.1, unit="s")
    for k in ("attribution", "impedance"):
        out[k] = flag(k, out[k])
    out["amplitude_deg"] = number("amplitude_deg", inputs["amplitude_deg"], lo=0.0, lo_open=True, unit="deg")
    out["start_deg"] = number("start_deg", inputs["start_deg"])
    choice("field", inputs["field"], FIELDS)
    if inputs["cocontraction_pct_mvc"] is not None:
        out["cocontraction_pct_mvc"] = number("cocontraction_pct_mvc", inputs["cocontraction_pct_mvc"],
                                            lo=0.0, hi=100.0, hi_open=True, unit="%MVC")
    if inputs["feedback"] is not None:
        out["feedback"] = flag("feedback", inputs["feedback"])
    out["trials"] = integer("trials", inputs["trials"], lo=1)
    out["seed"] = run_seed(inputs["seed"])
    return out


def _no_level_without_a_field(name: str, levels, field: str) -> None:
    """Field "none" has no level: a resistance other than 0 with it would be recorded
    and never act (and two conditions that differ only in it are the same run)."""
    for v in levels:
        if field == "none" and v != 0.0:
            raise bad_value(name, v, "is a level of no field (field 'none' has none): give 0, or choose a field")


def validate_flex_inputs(inputs: dict) -> dict:
    _require(inputs, FLEX_INPUTS, "flex")
    out = _validate_flex_common(inputs)
    out["speed_deg_s"] = number("speed_deg_s", inputs["speed_deg_s"], lo=0.0, lo_open=True, unit="deg/s")
    out["resistance_nm"] = number("resistance_nm", inputs["resistance_nm"], lo=0.0)
    _no_level_without_a_field("resistance_nm", [out["resistance_nm"]], out["field"])
    return out


def validate_sweep_inputs(inputs: dict) -> dict:
    """A sweep's inputs; its speeds and resistances each distinct (a repeated one would
    run the same conditions twice, which a study refuses too)."""
    _require(inputs, SWEEP_INPUTS, "sweep")
    out = _validate_flex_common(inputs)
    out["speeds_deg_s"] = _distinct("speeds_deg_s", numbers("speeds_deg_s", inputs["speeds_deg_s"], lo=0.0,
                                                            lo_open=True, unit="deg/s"))
    out["resistances_nm"] = _distinct("resistances_nm", numbers("resistances_nm", inputs["resistances_nm"], lo=0.0))
    _no_level_without_a_field("resistances_nm", out["resistances_nm"], out["field"])
    return out


def _distinct(name: str, xs: list[float]) -> list[float]:
    again = next((x for i, x in enumerate(xs) if x in xs[:i]), None)
    if again is not None:
        raise bad_value(name, again, "is given twice: give each value once (it would run the same conditions "
                        "twice)")
    return xs
