"""Replay: a result's file (inputs, parameters, MJCF content, seed) run again and
compared number by number (:func:`replay`, :class:`ReplayResult`)."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path


from .version import __version__
from .movement import Field
from .params import ModelParams, ParameterError, bad_value
from .model import Model, path_arg
from .inputs import validate_flex_inputs, validate_isometric_inputs, validate_sweep_inputs
from .results import ScenarioResult
from .scenarios import flexion, isometric, sweep



# ======================================================================================
# Replay
# ======================================================================================
@dataclass
class ReplayResult:
    """A replay: the new result, the differences from the file (empty = identical),
    and notes (version or MJCF changes that did not change a number)."""

    result: ScenarioResult
    diffs: list
    notes: list

    @property
    def identical(self) -> bool:
        return not self.diffs


# keys that legitimately differ between a run and its replay
_VOLATILE = {"wall_time_s", "version"}
# results that a file written before they existed lacks, not a difference
_NEWER = {"cv_force_zeroed_pct", "resting_force_n", "cv_method", "segment_s",
          # the question's measures (movement.MEASURE_KEYS and condition_measures)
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


def read_result(source) -> tuple[dict, str]:
    """(the result's dict, how messages name it) of a result JSON's path or its dict:
    ParameterError, in one line, for a study's directory, a missing or unreadable
    file, or anything else."""
    if isinstance(source, (str, os.PathLike)):
        p = path_arg("replay", source)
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
        return old, repr(str(source))
    if isinstance(source, dict):
        return source, "the result"
    raise bad_value("replay", source, "must be a result JSON's path or its dict (a study's directory: "
                    "neuroelbow.replay_study)")


def replay(source, *, where: str | None = None) -> ReplayResult:
    """Re-run a result (a path to a result JSON, or its dict) with its recorded inputs,
    parameters, MJCF content and seed, validated exactly as a new run, and compare
    every number.  A partial sweep replays only its finished conditions (one that
    holds none, stopped before any finished, is refused: nothing to replay).  A version
    difference alone is a note, not a difference.  where: how messages name a dict
    source (read_result's second item; default "the result")."""
    old, named = read_result(source)
    where = where if where is not None and isinstance(source, dict) else named
    if isinstance(old, dict) and old.get("scenario") == "isometric_compare" and isinstance(old.get("runs"), dict):
        raise ParameterError(f"replay: {where} is an isometric --compare result of {len(old['runs'])} runs: "
                             f"replay each ([replay(run) for run in result['runs'].values()]; `neuroelbow "
                             f"replay` does)")
    if not isinstance(old, dict) or old.get("scenario") not in _RUNNERS or "inputs" not in old or "params" not in old:
        raise ParameterError(f"replay: {where} has no scenario/inputs/params of a neuroelbow isometric, flex or "
                             f"sweep result")
    if old["scenario"] == "sweep" and old.get("partial") and old.get("conditions") == []:
        raise ParameterError(f"replay: {where} is a partial sweep that holds no finished condition (it was "
                             f"interrupted before any finished): nothing to replay")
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
