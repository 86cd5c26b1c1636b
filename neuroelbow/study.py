"""Large studies: every condition's trials in one batch, in chunks, with bounded memory.

::

    import neuroelbow as ne
    st = ne.load_study("study.toml")                 # validated up front (ParameterError, one line)
    res = ne.run_study(st, out="results/")           # or scheduler="local:2" / "tcp://host:8786"
    res.trials, res.conditions                       # pandas DataFrames (DIR/trials.parquet, conditions.parquet)

A study names a scenario (``flex`` or ``isometric``), its factors (crossed lists, or
explicit ``[[conditions]]`` rows), trials per condition and the seed.  Its trials
are laid out condition by condition (trial j of condition c; conditions of one
parameter set together) and cut into chunks of ``chunk_trials``; a chunk may hold
many conditions, which :func:`neuroelbow.kernels.simulate` runs in one batch
(``ControlIn.trial_cond``).  A chunk's result is its per-trial measures (one row per
trial) and the time series of the trials asked for as recordings only, so memory
is bounded by the chunk, not by the study.

Trial j of every condition draws from the keys (seed, stream, j) (``engine.trial_keys``:
STREAM_FLEX for flexion, STREAM_LEVELS for isometric levels), exactly as
:func:`neuroelbow.flexion` and :func:`neuroelbow.isometric` draw it: a chunk's result
does not depend on which chunk it is in, where or when it runs, so a resumed study
and one run on a Dask cluster equal an uninterrupted local run bit for bit.

Outputs (``out=DIR``): ``DIR/parts/chunk-NNNNN.parquet`` as chunks finish (atomic;
a flexion chunk's ``chunk-NNNNN.sums.npz`` beside it, its trials' speed windows
summed per condition, for the variance split), ``DIR/trials.parquet`` (one row per
trial), ``DIR/conditions.parquet`` (means and SDs per condition, and a flexion's
speed variance split around the ensemble mean), ``DIR/recordings/`` (the recorded trials' channels) and
``DIR/study.json`` (the study as run, every parameter set, the MJCF content, the
version, timings): enough for :func:`replay_study`.  A chunk's recordings are written
before its part, so a part means the chunk is done; ``resume`` checks each part's
rows against the plan (conditions, trials, seed: a study.json whose chunk_trials was
edited is refused), runs again a chunk whose recording is missing or damaged, and
removes the temporary files of writes a SIGKILL cut short.  Replay reads and checks
the recorded tables and recordings before it re-runs anything, then compares both.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
import os
import re
import signal
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

from . import __version__
from . import engine
from . import kernels as K
from . import study_analysis as A
from .io import OutputError, Terminated, atomic_output, check_out_dir, write_json_atomic
from .params import ModelParams, ParameterError, bad_value

__all__ = ["load_study", "validate_study", "run_study", "replay_study", "StudyResult", "plan_chunks",
           "run_chunk", "STUDY_FORMAT"]

STUDY_FORMAT = 1
# what a study (load_study's result) holds; run_study refuses a dict without them
NORMALISED_KEYS = ("scenario", "trials", "seed", "settings", "conditions", "param_sets", "mjcf", "record")
SCENARIOS = ("flex", "isometric")
FLEX_FACTORS = ("speed_deg_s", "resistance_nm", "field", "cocontraction_pct_mvc", "param_set")
ISO_FACTORS = ("excitation", "target_mvc_pct", "param_set")
FLEX_DEFAULTS = {"speed_deg_s": 5.0, "resistance_nm": 0.0, "field": "load", "cocontraction_pct_mvc": None,
                 "param_set": "base"}
ISO_DEFAULTS = {"excitation": None, "target_mvc_pct": None, "param_set": "base"}
# scenario settings shared by every condition (top-level keys of the study file)
FLEX_SETTINGS = {"amplitude_deg": 40.0, "start_deg": 40.0, "window_s": 3.0, "feedback": None,
                 "field_omega0_deg_s": 1.0,
                 # per-condition analyses (neuroelbow.study_analysis): each condition run once
                 # more with the variance attribution and/or the joint-impedance probe
                 "attribution": False, "impedance": False}
ISO_SETTINGS = {"duration_s": 3.0, "discard_s": 1.0}
TOP_KEYS = {"scenario", "trials", "seed", "factors", "conditions", "params", "param_sets", "record",
            "chunk_trials", "mjcf"}
# an isometric study's MVC (and a %MVC level's calibration) uses at most this many
# trials (of the study's seeds), so its cost does not grow with the study's trials
MVC_TRIALS = 20
# the bytes one chunk's time series may take (engine.estimate_run_bytes)
CHUNK_BYTES = 256 * 1024 * 1024
# trials per chunk per core: enough that every core stays busy while the last trials
# of a chunk finish and that a chunk's fixed costs (its MjData, state, measures, Parquet
# part) are spread over many trials, few enough that progress and resume stay
# fine-grained.  Measured on 2 cores, 64 flexion trials of 10.5 s: 8 trials per chunk
# gave 3.9e5 trial-steps/s, 16: 4.3e5, 32: 4.7e5, 64: 4.7e5, against 5.7e5 for one
# engine.run of all 64 and 5.0e5 for the isometric fused loop at E = 20
TRIALS_PER_CORE = 16

ISO_UNITS = {"mean_force_n": "N", "sd_force_n": "N", "cv_force_pct": "%", "mean_force_mvc_pct": "% MVC",
             "joint_torque_nm": "N m", "holding_torque_nm": "N m", "joint_excursion_rad": "rad"}
FLEX_UNITS = {"cv_speed_pct": "%", "mean_speed_deg_s": "deg/s", "speed_peaks_per_s": "1/s",
              "sparc": "1 (dimensionless)", "ldlj": "1 (dimensionless)", "final_angle_error_deg": "deg",
              "mean_flexor_force_n": "N", "mean_flexor_mvc_pct": "% MVC", "mean_extensor_force_n": "N",
              "mean_extensor_mvc_pct": "% MVC",
              # issue 20 (movement.trial_measures; docs/model.md, measures)
              "sd_speed_deg_s": "deg/s", "reversal_fraction": "1 (share of the CV window)",
              "speed_peaks_per_s_sd": "1/s", "accel_peak_hz": "Hz", "speed_power_above_20_hz_pct": "% of speed variance",
              "active_units_flexor": "units", "active_units_extensor": "units",
              "recruited_units_flexor": "units (mean over the window)",
              "recruited_units_extensor": "units (mean over the window)",
              **{f"speed_band_power_pct_{b.replace('-', '_')}": f"% of speed variance ({b} Hz)"
                 for b in ("0-2", "2-4", "4-8", "8-12", "12-20")}}
# per condition of a flexion study (conditions.parquet; movement.condition_measures):
# the speed variance split around the ensemble mean, from each chunk's sum of its
# trials' speed windows (parts/chunk-*.sums.npz, so a resumed study has them too)
FLEX_CONDITION_UNITS = {f"speed_variance_{k}": "deg^2/s^2" for k in
                        ("total", "common", "trial_to_trial", "common_corrected", "trial_to_trial_corrected")}
FACTOR_UNITS = {"speed_deg_s": "deg/s", "resistance_nm": "N m (load, coulomb) or N m s/rad (viscous)",
                "field": "name", "cocontraction_pct_mvc": "% MVC", "param_set": "name", "excitation": "0..100",
                "target_mvc_pct": "% MVC", "condition": "index", "trial": "index within the condition",
                "seed": "run seed", "stream": "engine stream (key = SeedSequence(seed, spawn_key=(stream, trial)))"}


# ======================================================================================
# The study file
# ======================================================================================
def load_study(path, log=None) -> dict:
    """The study in a TOML file, validated (:func:`validate_study`): ParameterError
    (one line, naming the file and the value) on anything wrong.  log: called with a
    progress line when checking the conditions takes more than a couple of seconds."""
    import tomllib

    p = Path(path)
    where = f"study file {str(path)!r}"
    if not p.is_file():
        raise ParameterError(f"{where}: file does not exist")
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise ParameterError(f"{where}: cannot be read ({e.__class__.__name__})") from None
    except tomllib.TOMLDecodeError as e:
        raise ParameterError(f"{where}: not valid TOML ({e})") from None
    try:
        return validate_study(data, base_dir=p.parent, log=log)
    except ParameterError as e:
        raise ParameterError(f"{where}: {e}", name=getattr(e, "name", None), value=getattr(e, "value", None),
                             what=getattr(e, "what", None)) from None


def _as_list(name, v):
    if isinstance(v, (list, tuple)):
        if not v:
            raise bad_value(name, v, "must be a non-empty list")
        return list(v)
    return [v]


def _mjcf_record(spec, base_dir) -> dict:
    from .plant import Plant

    if isinstance(spec, dict):  # a study.json's record
        xml, sha = spec.get("xml"), spec.get("sha256")
        if not isinstance(xml, str) or hashlib.sha256(xml.encode()).hexdigest() != sha:
            raise ParameterError("mjcf: the recorded MJCF content does not match its sha256")
        return {"path": spec.get("path"), "sha256": sha, "xml": xml}
    if spec is not None:
        if not isinstance(spec, str):
            raise bad_value("mjcf", spec, "must be the path of an MJCF file")
        p = Path(spec) if Path(spec).is_absolute() else Path(base_dir) / spec
        if not p.is_file():
            raise ParameterError(f"mjcf {spec!r}: file does not exist")
        return Plant.load(ModelParams().plant, path=str(p)).mjcf_record(str(spec))
    return Plant.load(ModelParams().plant).mjcf_record(None)


def _param_set(name, v, base: ModelParams, base_dir) -> dict:
    """A named parameter set: a table of overrides (on the study's [params]) or the
    path of a --params file (TOML or result JSON), as full parameters."""
    from .scenarios import load_params

    if isinstance(v, dict):
        try:
            return ModelParams.from_dict(v, base).to_dict()
        except ParameterError as e:
            raise ParameterError(f"param_sets.{name}: {e}") from None
    if isinstance(v, str):
        try:
            return _named_or_file(v, base, base_dir).to_dict()
        except ParameterError as e:
            raise ParameterError(f"param_sets.{name}: {e}") from None
    raise bad_value(f"param_sets.{name}", v, "must be a table of overrides, a shipped set's name or the path of a "
                                             "params file")


def _named_or_file(v: str, base, base_dir) -> ModelParams:
    """A shipped parameter set's name (neuroelbow.paramsets: resolved first, wherever
    the study file is), else a params file, relative to the study file."""
    from . import paramsets
    from .scenarios import load_params

    if v in paramsets.names():
        return paramsets.load_named(v, base)
    p = Path(v) if Path(v).is_absolute() else Path(base_dir) / v
    return load_params(str(p), base)


def validate_study(data: dict, base_dir=".", log=None) -> dict:
    """The study, checked and normalised: every condition explicit (``conditions``, a
    list of {factor: value}), every parameter set as full parameters, the MJCF as
    its content, recordings as (condition, trial) pairs.  Every condition is
    checked as its scenario would check it (scenarios.validate_*_inputs, the plan,
    the field, what the muscles can carry) before anything runs; conditions that
    share a plan share its checks.  log: called with a progress line every couple of
    seconds while the conditions are checked (a list of thousands of values)."""
    from . import scenarios as S

    if not isinstance(data, dict):
        raise ParameterError("a study must be a table of name = value")
    if data.get("format", STUDY_FORMAT) != STUDY_FORMAT:
        raise bad_value("format", data.get("format"), f"must be {STUDY_FORMAT}")
    data = {k: v for k, v in data.items() if k not in ("format",)}
    scenario = data.get("scenario")
    if scenario not in SCENARIOS:
        raise ParameterError(f"scenario {scenario!r} must be one of {', '.join(SCENARIOS)}", name="scenario",
                             value=scenario, what=f"must be one of {', '.join(SCENARIOS)}")
    flex = scenario == "flex"
    settings = FLEX_SETTINGS if flex else ISO_SETTINGS
    unknown = sorted(set(data) - TOP_KEYS - set(settings))
    if unknown:
        raise ParameterError(f"unknown name(s) {', '.join(unknown)} (allowed: "
                             f"{', '.join(sorted(TOP_KEYS | set(settings)))})")
    for k in ("trials", "seed"):
        if k not in data:
            raise ParameterError(f"{k} is missing", name=k, value=None, what="is missing")
    trials = S._int("trials", data["trials"], lo=1)
    seed = S._seed(data["seed"])
    sett = {k: data.get(k, v) for k, v in settings.items()}
    # parameters: [params] overrides the defaults; each named set overrides [params]
    # params: a table of overrides on the defaults, or (like a param_sets value) a
    # shipped set's name or a params file's path
    p_in = data.get("params", {}) or {}
    if not isinstance(p_in, (dict, str)):
        raise bad_value("params", p_in, "must be a table of overrides, a shipped set's name or the path of a "
                                        "params file")
    try:
        base = ModelParams.from_dict(p_in) if isinstance(p_in, dict) else _named_or_file(p_in, None, base_dir)
    except ParameterError as e:
        raise ParameterError(f"params: {e}") from None
    sets_in = data.get("param_sets", {}) or {}
    if not isinstance(sets_in, dict):
        raise bad_value("param_sets", sets_in, "must be a table of name = overrides or path")
    if "base" in sets_in:
        raise ParameterError("param_sets: 'base' is the name of [params] itself; give the set another name")
    param_sets = {"base": base.to_dict()}
    for name, v in sets_in.items():
        param_sets[name] = _param_set(name, v, base, base_dir)
    for k in A.ANALYSES:  # true, false, or the parameter sets whose conditions get it
        if k in sett:
            sett[k] = A.check_option(k, sett[k], param_sets)
    # conditions: crossed factors or explicit rows
    names = FLEX_FACTORS if flex else ISO_FACTORS
    defaults = FLEX_DEFAULTS if flex else ISO_DEFAULTS
    if "factors" in data and "conditions" in data:
        raise ParameterError("give factors (crossed) or conditions (explicit rows), not both")
    if "conditions" in data:
        rows = data["conditions"]
        if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
            raise bad_value("conditions", rows, "must be a non-empty list of tables")
        for r in rows:
            bad = sorted(set(r) - set(names))
            if bad:
                raise ParameterError(f"conditions: unknown factor(s) {', '.join(bad)} (allowed: {', '.join(names)})")
        conds = [{**defaults, **r} for r in rows]
    else:
        fac = data.get("factors", {}) or {}
        if not isinstance(fac, dict):
            raise bad_value("factors", fac, "must be a table of factor = list")
        bad = sorted(set(fac) - set(names))
        if bad:
            raise ParameterError(f"factors: unknown factor(s) {', '.join(bad)} (allowed: {', '.join(names)})")
        # param_set outermost: the conditions of one parameter set are contiguous
        order = ["param_set"] + [n for n in names if n != "param_set"]
        lists = [_as_list(n, fac[n]) if n in fac else [defaults[n]] for n in order]
        conds = [dict(zip(order, combo)) for combo in itertools.product(*lists)]
        conds = [{n: c[n] for n in names} for c in conds]
    for c in conds:
        if c["param_set"] not in param_sets:
            raise ParameterError(f"param_set {c['param_set']!r} is not defined (defined: "
                                 f"{', '.join(param_sets)})", name="param_set", value=c["param_set"],
                                 what="is not defined in [param_sets]")
    order_sets = list(param_sets)
    conds.sort(key=lambda c: order_sets.index(c["param_set"]))  # stable: sets contiguous
    ct = data.get("chunk_trials")
    chunk_trials = None if ct is None else S._int("chunk_trials", ct, lo=1)
    _check_size(trials, len(conds))
    if not flex:
        kinds = {("excitation" if c["excitation"] is not None else "target") for c in conds}
        for c in conds:
            if (c["excitation"] is None) == (c["target_mvc_pct"] is None):
                raise ParameterError("each isometric condition needs exactly one of excitation or target_mvc_pct")
        if len(kinds) > 1:
            raise ParameterError("an isometric study gives its levels all as excitation or all as target_mvc_pct")
    mjcf = _mjcf_record(data.get("mjcf"), base_dir)
    study = {"format": STUDY_FORMAT, "scenario": scenario, "trials": trials, "seed": seed, "settings": sett,
             "conditions": conds, "param_sets": param_sets, "mjcf": mjcf}
    study["conditions"] = _check_conditions(study, conds, log)
    study["record"] = _records(data.get("record", []), study)
    study["chunk_trials"] = chunk_trials
    return study


# a study's trials table (one row per trial, ~25 columns) is assembled in memory when
# the study finishes (and read whole by replay): at ~0.5 kB a row in Arrow and pandas
# together, 10 million trials take ~5 GB.  A larger study is refused up front; split
# it into studies of other seeds.
MAX_STUDY_TRIALS = 10_000_000


def _check_size(trials: int, n_conditions: int) -> None:
    total = trials * n_conditions
    if total > MAX_STUDY_TRIALS:
        raise ParameterError(
            f"trials={trials} x {n_conditions} condition(s) = {total:.3g} trials, more than a study holds "
            f"({MAX_STUDY_TRIALS:,}: its trials table, one row per trial, is assembled in memory when it "
            f"finishes); run it as several studies of fewer trials with different seeds",
            name="trials", value=trials, what=f"x {n_conditions} condition(s) is more than the "
                                               f"{MAX_STUDY_TRIALS:,} trials a study holds")


# checking the conditions prints a progress line (validate_study's log) this often
VALIDATE_PROGRESS_S = 2.0


def _check_conditions(study, conds, log) -> list:
    """Every condition checked (_check_condition) and normalised; two conditions that
    are the same once normalised (excitation = [5, 5.0]) are refused: their trials
    would repeat the same seeds.  Progress goes to log every VALIDATE_PROGRESS_S."""
    out, seen = [], {}
    t0 = last = None
    for ci, c in enumerate(conds):
        n = _check_condition(study, c)
        key = json.dumps(n, sort_keys=True)
        if key in seen:
            shown = ", ".join(f"{k}={v!r}" for k, v in n.items() if v is not None)
            raise ParameterError(f"conditions {seen[key]} and {ci} are the same condition ({shown}): a factor "
                                 f"lists one value twice (e.g. 5 and 5.0) or two rows repeat; remove the "
                                 f"duplicate (its trials would repeat the same seeds)")
        seen[key] = ci
        out.append(n)
        now = time.perf_counter()
        if t0 is None:  # from the end of the first: its cost is the process's warm-up (numba), not the list's
            t0 = last = now
        elif log is not None and now - last >= VALIDATE_PROGRESS_S:
            log(f"study: checked {ci + 1} of {len(conds)} conditions ({now - t0:.0f} s)")
            last = now
    return out


def _check_condition(study, c) -> dict:
    """One condition, validated as its scenario validates it; returns it normalised."""
    from . import scenarios as S

    s = study["settings"]
    if study["scenario"] == "flex":
        i = S.validate_flex_inputs({"amplitude_deg": s["amplitude_deg"], "start_deg": s["start_deg"],
                                    "field": c["field"], "field_omega0_deg_s": s["field_omega0_deg_s"],
                                    "cocontraction_pct_mvc": c["cocontraction_pct_mvc"], "feedback": s["feedback"],
                                    "trials": study["trials"], "seed": study["seed"], "speed_deg_s": c["speed_deg_s"],
                                    "resistance_nm": c["resistance_nm"], "window_s": s["window_s"],
                                    "attribution": False, "impedance": False})
        cc = i["cocontraction_pct_mvc"]
        if cc is None:  # the parameter set's own, recorded so the tables say what ran
            cc = ModelParams.from_dict(study["param_sets"][c["param_set"]]).controller.cocontraction_pct_mvc
        out = {"speed_deg_s": i["speed_deg_s"], "resistance_nm": i["resistance_nm"], "field": i["field"],
               "cocontraction_pct_mvc": float(cc), "param_set": c["param_set"]}
        model = _condition_model(study, out)
        plan, fld = _flex_parts(study, out)
        plan.validate(model.plant, s["window_s"])
        fld.validate()
        from .movement import check_inputs

        check_inputs(model.params, model.plant, plan, fld)  # refuses what the muscles cannot carry
        return out
    i = S.validate_isometric_inputs({"excitation": c["excitation"], "target_mvc_pct": c["target_mvc_pct"],
                                     "trials": study["trials"], "duration_s": s["duration_s"],
                                     "discard_s": s["discard_s"], "seed": study["seed"]})
    from .isometric import IsometricProtocol

    IsometricProtocol(trials=1, duration_s=s["duration_s"], discard_s=s["discard_s"]).validate(
        _model(_params_key(study, c["param_set"]), study["mjcf"]["xml"]).plant.dt)
    if i["excitation"] is not None and len(i["excitation"]) != 1 or \
            i["target_mvc_pct"] is not None and len(i["target_mvc_pct"]) != 1:
        raise ParameterError("an isometric condition has one level: give the levels as a list in [factors]")
    return {"excitation": i["excitation"][0] if i["excitation"] else None,
            "target_mvc_pct": i["target_mvc_pct"][0] if i["target_mvc_pct"] else None,
            "param_set": c["param_set"]}


def _records(rec, study) -> list:
    """record = [{factor = value, ..., trial = j}]: the trials whose time series are
    kept (every condition matching the given factors), as sorted (condition, trial)."""
    rec = [rec] if isinstance(rec, dict) else rec
    if not isinstance(rec, list):
        raise bad_value("record", rec, "must be a table or a list of tables {factor = value, trial = j}")
    out = set()
    for r in rec:
        if isinstance(r, (list, tuple)) and len(r) == 2:  # a study.json's (condition, trial)
            r = {"condition": r[0], "trial": r[1]}
        if not isinstance(r, dict):
            raise bad_value("record", r, "must be a table {factor = value, trial = j}")
        j = r.get("trial", 0)
        if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < study["trials"]:
            raise bad_value("record.trial", j, f"must be an integer in 0..{study['trials'] - 1}")
        want = {k: v for k, v in r.items() if k != "trial"}
        hits = [ci for ci, c in enumerate(study["conditions"])
                if all((ci == v) if k == "condition" else (c.get(k) == v) for k, v in want.items())]
        if not hits:
            raise ParameterError(f"record {r!r} matches no condition of the study")
        out.update((ci, j) for ci in hits)
    return [list(x) for x in sorted(out)]


# ======================================================================================
# Models and conditions (cached per process: a Dask worker builds each once)
# ======================================================================================
def _params_key(study, name) -> str:
    return json.dumps(study["param_sets"][name], sort_keys=True)


@functools.lru_cache(maxsize=16)
def _model(params_json: str, mjcf_xml: str):
    from .scenarios import Model

    return Model(json.loads(params_json), mjcf_xml=mjcf_xml)


def _condition_model(study, c):
    if study["scenario"] == "flex":
        return _flex_model(_params_key(study, c["param_set"]), study["mjcf"]["xml"], c["cocontraction_pct_mvc"],
                           study["settings"]["feedback"])
    return _model(_params_key(study, c["param_set"]), study["mjcf"]["xml"])


@functools.lru_cache(maxsize=64)
def _flex_model(params_json: str, mjcf_xml: str, cocontraction_pct_mvc, feedback):
    """A flexion condition's model (its co-contraction and feedback on the set's
    controller), built once per process: the conditions of a long factor list share it."""
    from .scenarios import _controller_model

    return _controller_model(_model(params_json, mjcf_xml), cocontraction_pct_mvc, feedback)


def _flex_parts(study, c):
    from .movement import Field, FlexionPlan

    s = study["settings"]
    plan = FlexionPlan(speed_deg_s=c["speed_deg_s"], amplitude_deg=s["amplitude_deg"], start_deg=s["start_deg"])
    return plan, Field(c["field"], c["resistance_nm"], omega0_deg_s=s["field_omega0_deg_s"])


def _nsteps(study, c) -> int:
    m = _condition_model(study, c)
    if study["scenario"] == "flex":
        return _flex_parts(study, c)[0].nsteps(m.plant.dt)
    s = study["settings"]
    return int(round(s["duration_s"] / m.plant.dt))


# ======================================================================================
# Chunks
# ======================================================================================
def default_chunk_trials(study, cores: int | None = None) -> int:
    """Trials per chunk: TRIALS_PER_CORE per core of this machine, at most what keeps
    a chunk's time series under CHUNK_BYTES, at least 1."""
    cores = cores or os.cpu_count() or 1
    nmax = max(_nsteps(study, c) for c in study["conditions"])
    n_units = max(ModelParams.from_dict(p).pool.n_units for p in study["param_sets"].values())
    per = engine.estimate_run_bytes(1, nmax, n_units, plan=False)
    return int(max(1, min(TRIALS_PER_CORE * cores, CHUNK_BYTES // per)))


class ChunkPlan:
    """The study's trials, condition by condition (trial j of condition c), cut into
    chunks of at most chunk_trials that never mix parameter sets (a chunk is one
    kernel batch, with one set of muscle constants).  A sequence of chunks, each a
    list of (condition, trial), computed by arithmetic when asked for: its memory
    does not grow with the number of trials."""

    def __init__(self, study, chunk_trials: int):
        self.trials, self.chunk_trials = int(study["trials"]), int(chunk_trials)
        # runs of contiguous conditions of one parameter set: (first condition, count, first chunk)
        self.groups, first, n = [], 0, 0
        conds = study["conditions"]
        for ci in range(1, len(conds) + 1):
            if ci == len(conds) or conds[ci]["param_set"] != conds[first]["param_set"]:
                self.groups.append((first, ci - first, n))
                n += -(-(ci - first) * self.trials // self.chunk_trials)
                first = ci
        self.n = n
        self.n_trials = len(conds) * self.trials

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> list[tuple[int, int]]:
        if not -self.n <= i < self.n:
            raise IndexError(i)
        i %= self.n
        g = max(k for k, (_, _, c0) in enumerate(self.groups) if c0 <= i)
        first, count, c0 = self.groups[g]
        lo = (i - c0) * self.chunk_trials
        hi = min(lo + self.chunk_trials, count * self.trials)
        return [(first + t // self.trials, t % self.trials) for t in range(lo, hi)]

    def __iter__(self):
        return (self[i] for i in range(self.n))

    def index_of(self, c: int, j: int) -> int:
        """The chunk holding trial j of condition c."""
        first, _, c0 = max(g for g in self.groups if g[0] <= c)
        return c0 + ((c - first) * self.trials + j) // self.chunk_trials


def plan_chunks(study, chunk_trials: int) -> ChunkPlan:
    """The study's chunks (:class:`ChunkPlan`, a lazy sequence of [(condition, trial)])."""
    return ChunkPlan(study, chunk_trials)


def _iso_reference(study, name) -> dict:
    """An isometric study's MVC force for parameter set name (E = 100, the first
    min(trials, MVC_TRIALS) trials of the MVC stream) and, for %MVC levels, the
    calibrated excitation of each target (on the same number of the levels' trials)."""
    from .isometric import IsometricProtocol, calibrate, measure_mvc, _check_mvc

    m = _model(_params_key(study, name), study["mjcf"]["xml"])
    s = study["settings"]
    proto = IsometricProtocol(trials=min(study["trials"], MVC_TRIALS), duration_s=s["duration_s"],
                              discard_s=s["discard_s"])
    mvc = measure_mvc(m.params, m.plant, proto, study["seed"])
    _check_mvc(m.params, mvc)
    targets = sorted({c["target_mvc_pct"] for c in study["conditions"]
                      if c["param_set"] == name and c["target_mvc_pct"] is not None})
    exc = {}
    if targets:
        e, _, _ = calibrate(m.params, m.plant, targets, mvc, proto, study["seed"])
        exc = {str(t): float(x) for t, x in zip(targets, e)}
    return {"mvc_force_n": float(mvc), "calibrated_excitation": exc}


def run_chunk(study: dict, trials: list, references: dict | None = None, numba_threads: int | None = None,
              windows: bool = False) -> dict:
    """Run one chunk: trials [(condition, trial)] of study (one parameter set) in one
    kernel batch.  Returns {"columns": {name: list} one entry per trial, "recordings":
    {(c, j): hist (NCHANNEL, nsteps)}, "stats": {...}}.  A pure function of its
    arguments (keys by (seed, stream, trial)): its result does not depend on where
    it runs.  numba_threads: limit this process's numba threads (Dask workers).
    windows: also return "windows" {(c, j): the trial's filtered speed over its CV
    window (movement.speed_windows, deg/s)} of a flexion study (for the conditions'
    spectra and variance split, movement.condition_measures)."""
    import numba

    if numba_threads:
        K.set_num_threads(max(1, min(int(numba_threads), numba.config.NUMBA_NUM_THREADS)))
    t0 = time.perf_counter()
    conds = study["conditions"]
    cis = [c for c, _ in trials]
    js = np.array([j for _, j in trials], dtype=np.int64)
    pset = conds[cis[0]]["param_set"]
    if any(conds[c]["param_set"] != pset for c in cis):
        raise ValueError("a chunk mixes parameter sets")
    base = _model(_params_key(study, pset), study["mjcf"]["xml"])
    params, plant = base.params, base.plant
    U = params.pool.n_units
    T = len(trials)
    rec = {tuple(x) for x in study.get("record", [])}
    det = [t for t, tr in enumerate(trials) if tuple(tr) in rec]
    cols = {"condition": cis, "param_set": [pset] * T}
    names = FLEX_FACTORS if study["scenario"] == "flex" else ISO_FACTORS
    for n in names:
        if n != "param_set":
            cols[n] = [conds[c][n] for c in cis]
    cols["trial"] = js.tolist()
    cols["seed"] = [study["seed"]] * T
    if study["scenario"] == "flex":
        stream = engine.STREAM_FLEX
        hist, measures, nsteps, wins, sums = _flex_chunk(study, trials, params, plant, js, windows)
    else:
        stream = engine.STREAM_LEVELS
        hist, measures, nsteps = _iso_chunk(study, trials, params, plant, js, (references or {})[pset])
        wins, sums = {}, {}
    cols["stream"] = [stream] * T
    cols.update(measures)
    recs = {tuple(trials[t]): hist[t, :, :nsteps[t]].copy() for t in det}
    disp = K.simulate.dispatcher
    stats = {"trials": T, "trial_steps": int(sum(nsteps)), "wall_s": time.perf_counter() - t0,
             "pid": os.getpid(), "numba_threads": numba.get_num_threads(),
             "simulate_cache_misses": int(sum(disp.stats.cache_misses.values()))}
    r = {"columns": cols, "recordings": recs, "stats": stats, "window_sums": sums}
    if windows:
        r["windows"] = wins
    return r


@functools.lru_cache(maxsize=256)
def _flex_inputs(params_json: str, mjcf_xml: str, cond_json: str, settings_json: str):
    """(MovementInputs, nsteps, static MVC force, plan) of one flexion condition, built
    once per process (a worker runs many chunks of the same conditions)."""
    from .movement import build_inputs

    study = {"scenario": "flex", "settings": json.loads(settings_json), "mjcf": {"xml": mjcf_xml}}
    c = json.loads(cond_json)
    study["param_sets"] = {c["param_set"]: json.loads(params_json)}
    m = _condition_model(study, c)
    plan, fld = _flex_parts(study, c)
    mv, n, fmax_static = build_inputs(m.params, m.plant, plan, fld)
    return mv, n, fmax_static, plan


def _flex_chunk(study, trials, params, plant, js, windows=False):
    """One batch of flexion trials of several conditions: their plans concatenated
    (kernels.ControlIn.trial_cond / cond_off / cond_nsteps / cond_field_*)."""
    from .movement import BAND_KEY, band_column, cv_window_steps, speed_windows, trial_measures

    conds = study["conditions"]
    local = sorted({c for c, _ in trials})
    idx = {c: n for n, c in enumerate(local)}
    parts = [_flex_inputs(_params_key(study, conds[c]["param_set"]), study["mjcf"]["xml"],
                          json.dumps(conds[c], sort_keys=True), json.dumps(study["settings"], sort_keys=True))
             for c in local]
    ctl0 = parts[0][0].control
    for mv, *_ in parts[1:]:  # what the batch shares (the parameter set's controller)
        c = mv.control
        if (c.kp, c.kd, c.delay_steps, c.feedback, c.inv_l0, c.inv_dl, c.inv_df) != \
                (ctl0.kp, ctl0.kd, ctl0.delay_steps, ctl0.feedback, ctl0.inv_l0, ctl0.inv_dl, ctl0.inv_df) \
                or not np.array_equal(c.inv_table, ctl0.inv_table) or mv.theta0_rad != parts[0][0].theta0_rad:
            raise ValueError("conditions of one chunk differ in their controller; they cannot share a batch")
    ns = np.array([n for _, n, _, _ in parts], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(ns)[:-1]]).astype(np.int64)
    cat = lambda f: np.concatenate([f(mv.control, n) for mv, n, _, _ in parts])
    any_gain = any(mv.control.plan_gain.size for mv, *_ in parts)
    dynamic = {mv.control.plan_e.shape[1] > 0 for mv, *_ in parts}
    if len(dynamic) != 1:
        raise ValueError("conditions of one chunk differ in their feed-forward model; they cannot share a batch")
    control = ctl0._replace(
        # the dynamic feed-forward's excitations, concatenated like the plans (empty: static)
        plan_e=np.concatenate([mv.control.plan_e for mv, *_ in parts], axis=1),
        plan_angle=cat(lambda c, n: c.plan_angle), plan_speed=cat(lambda c, n: c.plan_speed),
        plan_torque=cat(lambda c, n: c.plan_torque), plan_ext=np.zeros(0),
        # co-contraction per condition: each one's f_cc as a per-step row (the kernel
        # reads plan_cc[k] where given, f_cc else: the same number)
        plan_cc=cat(lambda c, n: c.plan_cc if c.plan_cc.size else np.full(n, c.f_cc)),
        plan_gain=cat(lambda c, n: c.plan_gain if c.plan_gain.size else np.ones(n)) if any_gain else np.zeros(0),
        trial_cond=np.array([idx[c] for c, _ in trials], dtype=np.int64), cond_off=off, cond_nsteps=ns,
        cond_field_kind=np.array([mv.control.field_kind for mv, *_ in parts], dtype=np.int64),
        cond_field_level=np.array([mv.control.field_level for mv, *_ in parts], float),
        cond_field_omega0=np.array([mv.control.field_omega0 for mv, *_ in parts], float))
    e_init = np.stack([parts[idx[c]][0].e_init for c, _ in trials])
    mv = engine.MovementInputs(control=K.conform(control), theta0_rad=parts[0][0].theta0_rad, e_init=e_init)
    keys = engine.trial_keys(study["seed"], engine.STREAM_FLEX, js, 2, params.pool.n_units)
    window = study["settings"]["window_s"]
    # each trial counts its units' discharges in its own condition's CV window
    cw = np.array([cv_window_steps(parts[idx[c]][3], plant.dt, window) for c, _ in trials], dtype=np.int64)
    res = engine.run(params, plant, keys, int(ns.max()), movement=mv, count_window=cw)
    out = {k: [None] * len(trials) for k in FLEX_UNITS}
    nsteps = [0] * len(trials)
    wins, sums = {}, {}
    for c in local:
        rows = [t for t, (cc, _) in enumerate(trials) if cc == c]
        mvp, n, fmax_static, plan = parts[idx[c]]
        sub = engine.RunResult(hist=res.hist[rows, :, :n], dt=res.dt, window_discharges=res.window_discharges[rows],
                               count_window=cw[rows], rte=res.rte)
        for t, m in zip(rows, trial_measures(sub, plan, fmax_static, window)):
            nsteps[t] = n
            m = {**m, **{band_column(b): v for b, v in m[BAND_KEY].items()}}
            for k in FLEX_UNITS:
                out[k][t] = m[k]
        w = speed_windows(sub, plan, window)
        sums[c] = w.sum(axis=0)
        if windows:
            for t, wt in zip(rows, w):
                wins[tuple(trials[t])] = wt
    return res.hist, out, nsteps, wins, sums


def _iso_chunk(study, trials, params, plant, js, ref):
    """One batch of isometric trials of several levels (engine.run's per-trial
    excitations), measured as isometric.run_isometric measures them."""
    from .isometric import IsometricProtocol, _trial_measures
    from .measures import defined

    conds = study["conditions"]
    s = study["settings"]
    proto = IsometricProtocol(trials=1, duration_s=s["duration_s"], discard_s=s["discard_s"])
    exc = [conds[c]["excitation"] if conds[c]["excitation"] is not None
           else ref["calibrated_excitation"][str(conds[c]["target_mvc_pct"])] for c, _ in trials]
    e = np.zeros((len(trials), 2))
    e[:, 0] = exc
    e[:, 1] = proto.antagonist_excitation
    keys = engine.trial_keys(study["seed"], engine.STREAM_LEVELS, js, 2, params.pool.n_units)
    n = proto.nsteps(plant.dt)
    res = engine.run(params, plant, keys, n, excitation=e)
    m = _trial_measures(res, proto.first_kept(plant.dt))
    mvc = ref["mvc_force_n"]
    out = {"excitation_used": [float(x) for x in exc],
           "mean_force_n": m["mean"].tolist(), "sd_force_n": m["sd"].tolist(),
           "cv_force_pct": defined(m["cv_pct"]),
           "mean_force_mvc_pct": (100.0 * m["mean"] / mvc).tolist(), "joint_torque_nm": m["torque"].tolist(),
           "holding_torque_nm": m["hold"].tolist(), "joint_excursion_rad": m["angle_ptp"].tolist()}
    return res.hist, out, [n] * len(trials)


# ======================================================================================
# Tables
# ======================================================================================
def _units(study) -> dict:
    u = dict(FACTOR_UNITS)
    u.update({**FLEX_UNITS, **FLEX_CONDITION_UNITS} if study["scenario"] == "flex" else ISO_UNITS)
    u["excitation_used"] = "0..100 (the calibrated excitation of a %MVC level)"
    return u


def _table(study, cols: dict):
    import pyarrow as pa

    t = pa.table(cols)
    meta = {"neuroelbow.units": json.dumps({k: v for k, v in _units(study).items() if k in cols}),
            "neuroelbow.version": __version__}
    return t.replace_schema_metadata(meta)


def _write_parquet(table, path, name):
    import pyarrow.parquet as pq

    with atomic_output(path, name) as tmp:
        pq.write_table(table, tmp)


def _write_sums(path, sums: dict) -> None:
    """A chunk's {condition: sum over its trials of the speed windows} as .npz."""
    cs = sorted(sums)
    with atomic_output(path, "chunk sums") as tmp, open(tmp, "wb") as f:
        np.savez(f, conditions=np.array(cs, dtype=np.int64),
                 **{f"c{c}": np.asarray(sums[c], float) for c in cs})


def _read_sums(path) -> dict | None:
    if not Path(path).is_file():
        return None  # a chunk written before the sums existed
    with np.load(path) as z:
        return {int(c): z[f"c{c}"] for c in z["conditions"]}


def _add_sums(parts: list) -> dict | None:
    """The chunks' window sums added per condition, in chunk order (so the result
    does not depend on the order chunks finished); None if any chunk lacks them."""
    if any(p is None for p in parts):
        return None
    tot = {}
    for p in parts:
        for c, v in p.items():
            tot[c] = tot[c] + v if c in tot else np.array(v, float)
    return tot


def _variance_split(n: int, wsum, sd) -> dict:
    """movement.condition_measures' split (measures.ensemble_decomposition) from the
    sum of a condition's n speed windows and its trials' SDs: total = mean SD^2,
    common = the variance of the ensemble mean, trial_to_trial = the rest."""
    total = float(np.mean(np.square(sd)))
    common = float((np.asarray(wsum) / n).var())
    tt = total - common
    out = {"total": total, "common": common, "trial_to_trial": tt, "common_corrected": None,
           "trial_to_trial_corrected": None}
    if n > 1:
        out["trial_to_trial_corrected"] = tt * n / (n - 1)
        out["common_corrected"] = total - tt * n / (n - 1)
    return {f"speed_variance_{k}": v for k, v in out.items()}


def _conditions_frame(study, trials_df, sums: dict | None = None):
    """Means and SDs (sample SD, ddof = 1, as measures.mean_sd; NaN for one trial)
    per condition of every measure; null measures (an untracked trial's CV) are
    left out of their condition's mean and SD, as mean_sd leaves them out.  sums (a
    flexion study's {condition: sum of its trials' speed windows}): also the speed
    variance split around the ensemble mean (FLEX_CONDITION_UNITS)."""
    import pandas as pd

    names = FLEX_FACTORS if study["scenario"] == "flex" else ISO_FACTORS
    meas = list(FLEX_UNITS if study["scenario"] == "flex" else ISO_UNITS)
    rows = []
    for ci, g in trials_df.groupby("condition", sort=True):
        r = {"condition": int(ci), **{n: study["conditions"][ci][n] for n in names}, "n_trials": int(len(g))}
        for k in meas:
            v = pd.to_numeric(g[k], errors="coerce").dropna().to_numpy(float)
            r[k] = float(v.mean()) if v.size else None
            r[f"{k}_sd"] = float(v.std(ddof=1)) if v.size > 1 else None
        if sums is not None and int(ci) in sums:
            r.update(_variance_split(len(g), sums[int(ci)], g["sd_speed_deg_s"].to_numpy(float)))
        rows.append(r)
    return pd.DataFrame(rows)


# ======================================================================================
# Running a study
# ======================================================================================
@dataclass
class StudyResult:
    """trials: one row per trial; conditions: means and SDs per condition (pandas
    DataFrames; units in the column names and in study.json's "units").  run: what
    study.json holds.  interrupted: "SIGINT"/"SIGTERM" when stopped (the finished
    chunks are kept; ``--resume`` continues).  recordings: {(condition, trial):
    hist (channels x steps)} of the recorded trials."""

    run: dict
    trials: object = None
    conditions: object = None
    recordings: dict = dc_field(default_factory=dict, repr=False)
    interrupted: str | None = None
    # run_study(keep_windows=True): {(condition, trial): speed over the CV window (deg/s)}
    windows: dict = dc_field(default_factory=dict, repr=False)
    # with attribution / impedance: one dict per condition (neuroelbow.study_analysis)
    analysis: list | None = None
    out: Path | None = None

    @property
    def partial(self) -> bool:
        return self.interrupted is not None


class _Bar:
    """tqdm over trials (on a terminal), with trial-steps/s and time left; a plain
    line at most every 30 s elsewhere; a callable gets the fraction done.  unit: what
    is counted ("trial"; "condition" for the per-condition analyses, without a rate)."""

    def __init__(self, progress, total_trials: int, done: int, desc: str, unit: str = "trial"):
        import sys

        self.unit = unit
        self.cb = progress if callable(progress) else None
        self.bar = None
        self.plain = progress is True and not sys.stderr.isatty()
        self.total, self.done, self.steps = total_trials, done, 0
        self.t0 = self.last = time.perf_counter()
        self.desc = desc
        if progress is True and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total_trials, initial=done, desc=desc, unit=unit, file=sys.stderr,
                            dynamic_ncols=True, leave=False)

    def add(self, trials: int, steps: int):
        import sys

        self.done += trials
        self.steps += steps
        rate = self.steps / max(time.perf_counter() - self.t0, 1e-9)
        speed = f", {rate:.3g} trial-steps/s" if self.unit == "trial" else ""
        if self.bar is not None:
            if speed:
                self.bar.set_postfix_str(speed[2:], refresh=False)
            self.bar.update(trials)
        if self.plain and time.perf_counter() - self.last >= 30.0:
            el = time.perf_counter() - self.t0
            print(f"{self.desc}: {self.done}/{self.total} {self.unit}s{speed}, {el:.0f} s elapsed",
                  file=sys.stderr, flush=True)
            self.last = time.perf_counter()
        if self.cb is not None:
            self.cb(self.done / self.total)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _fingerprint(study) -> str:
    return hashlib.sha256(json.dumps(study, sort_keys=True).encode()).hexdigest()


def _scheduler_spec(spec) -> int | None:
    """N of local:N, None for an address; ParameterError (one line) for anything else
    (neuroelbow.cluster.check_scheduler: the scheme, the address, N within this machine).
    No network."""
    from .cluster import check_scheduler

    kind, where = check_scheduler(spec)
    return where if kind == "local" else None


def _check_scheduler(spec) -> None:
    """spec checked, and an address probed (it must answer as a Dask scheduler, within
    the connect timeout), before anything is written."""
    from .cluster import check_scheduler, probe_scheduler

    kind, where = check_scheduler(spec)
    if kind == "tcp":
        probe_scheduler(spec, *where)


def _scheduler(spec):
    """(client, cluster, numba_threads) for --scheduler ADDRESS or local:N
    (neuroelbow.cluster.start: free loopback ports, no dashboard; Ctrl-C during the
    start stops the cluster cleanly)."""
    from .cluster import start

    return start(spec)


def run_study(study, out=None, *, resume: bool = False, scheduler=None, chunk_trials: int | None = None,
              progress=None, log=None, on_chunk=None, keep_windows: bool = False) -> StudyResult:
    """Run a study (a dict from :func:`load_study`, or the path of a study file).

    out: a directory for the tables (and the parts, so a killed study can be
    resumed); None keeps everything in memory.  resume: continue the study in out,
    skipping its finished chunks (the study must be the one recorded there, cut into
    the same chunks: a chunk_trials other than the recorded one is refused).
    scheduler: None (this process), "local:N" (a Dask LocalCluster of N worker
    processes) or a Dask scheduler's address.  chunk_trials: trials per chunk
    (default: the study's, else default_chunk_trials).  Ctrl-C / SIGTERM stop it
    after the chunks that finished are written; the result is then partial.
    on_chunk: called with each finished chunk's columns ({name: list}), in the order
    they finish.  keep_windows: keep every flexion trial's speed over its CV window
    in memory (StudyResult.windows; not written, so not those of resumed chunks).

    Everything that can be refused is refused before out is created: the chunks'
    memory, an isometric study's MVC and calibration.  A chunk is done when its part
    file is written, and it is written last, after the chunk's recordings; a resume
    checks every part's rows against the plan and every recording a done chunk owes
    (a missing or damaged recording runs its chunk again), and removes the
    temporary files of writes a SIGKILL cut short."""
    from .scenarios import _int

    if isinstance(study, dict):
        lacks = [k for k in NORMALISED_KEYS if k not in study]
        if lacks:
            raise ParameterError(f"run_study: the study lacks {', '.join(lacks)}: give a study file's path, "
                                 f"load_study(path), or validate_study(a dict of the file's tables)")
    elif isinstance(study, (str, os.PathLike)):
        study = load_study(study, log=log)
    else:
        raise bad_value("study", study, "must be a study file's path or load_study's result (a dict)")
    if scheduler is not None:
        _check_scheduler(scheduler)  # refused (or found not to answer) before anything is written
    given = None if chunk_trials is None else _int("chunk_trials", chunk_trials, lo=1)
    outp = Path(out) if out is not None else None
    fp = _fingerprint(study)
    done = {}
    old = None
    if outp is not None:
        meta_path = outp / "study.json"
        # a file, a device or a symlink out of it is refused, a non-empty one unless resuming
        check_out_dir(outp, "--out", allow_nonempty=resume or (outp.is_dir() and _fresh_dir(outp)),
                      nonempty="give --resume to continue the study in it, or another directory")
        if resume:
            if not meta_path.is_file():
                raise ParameterError(f"--resume: {str(outp)!r} holds no study.json of a study to resume")
            old = _read_meta(meta_path, "--resume")
            if old["fingerprint"] != fp:
                raise ParameterError(f"--resume: the study in {str(outp)!r} is not this study (its file, "
                                     f"parameters or MJCF changed); give another --out")
            if given is not None and given != old["chunk_trials"]:
                raise ParameterError(f"--resume: --chunk-trials {given} differs from the {old['chunk_trials']} "
                                     f"trials per chunk the study in {str(outp)!r} was cut into (its parts are "
                                     f"those chunks); resume without --chunk-trials, or start over in another "
                                     f"--out")
        if not outp.parent.is_dir():
            raise OutputError(f"--out {str(outp)!r}: directory {str(outp.parent)!r} does not exist")
    if old is not None:
        chunk_trials, knob = old["chunk_trials"], "study.json's chunk_trials"
    elif given is not None:
        chunk_trials, knob = given, "--chunk-trials"
    elif study.get("chunk_trials"):
        chunk_trials, knob = study["chunk_trials"], "the study file's chunk_trials"
    else:
        chunk_trials, knob = default_chunk_trials(study), None
    chunks = plan_chunks(study, chunk_trials)
    _check_chunk_memory(study, chunks, knob, given is not None and old is None)
    total_trials = chunks.n_trials
    meta = {"neuroelbow_study": STUDY_FORMAT, "version": __version__, "fingerprint": fp, "study": study,
            "chunk_trials": chunk_trials, "n_chunks": len(chunks), "n_trials": total_trials,
            "units": _units(study), "status": "running", "timings": {}}
    t_start = time.perf_counter()
    refs = None
    if study["scenario"] == "isometric":  # the MVC and calibration can fail: before out is created
        refs = {name: _iso_reference(study, name) for name in dict.fromkeys(c["param_set"] for c in study["conditions"])}
        meta["references"] = refs
    if outp is not None:
        (outp / "parts").mkdir(parents=True, exist_ok=True)
        if resume:
            stale = _remove_stale_temporaries(outp)
            if stale and log:
                log(f"study: removed {stale} temporary file(s) of writes an earlier run did not finish")
            done = _done_chunks(outp, study, chunks, old, log)
        write_json_atomic(outp / "study.json", meta, name="study.json")
        if done and log:
            log(f"study: resuming, {len(done)} of {len(chunks)} chunk(s) already done")
    pending = [i for i in range(len(chunks)) if i not in done]
    bar = _Bar(progress, total_trials, sum(len(chunks[i]) for i in done), f"study ({len(study['conditions'])} "
               f"conditions x {study['trials']} trials)")
    tables, recordings, stats, windows, chunk_sums = {}, {}, [], {}, {}
    interrupted = None
    write_s = 0.0

    def finish(i, r):
        nonlocal write_s
        t = _table(study, r["columns"])
        tw = time.perf_counter()
        if outp is not None:
            # the recordings and the variance sums first: the part says the chunk is done, so it comes last
            if r.get("window_sums"):
                _write_sums(outp / "parts" / f"chunk-{i:05d}.sums.npz", r["window_sums"])
            for (c, j), h in r["recordings"].items():
                _write_recording(outp, c, j, h)
            _write_parquet(t, outp / "parts" / _part_name(i), f"chunk {i}")
        else:
            tables[i] = t
        chunk_sums[i] = r.get("window_sums")
        write_s += time.perf_counter() - tw
        recordings.update(r["recordings"])
        windows.update(r.get("windows", {}))
        stats.append(r["stats"])
        bar.add(r["stats"]["trials"], r["stats"]["trial_steps"])
        if on_chunk is not None:
            on_chunk(r["columns"])

    from .cluster import HeldSignals, close as close_cluster

    held = HeldSignals()
    client = cluster = None
    threads = None
    analyses = None
    cluster_s = 0.0
    t_run0 = time.perf_counter()
    t_compute = None
    try:
        if scheduler is None:
            for i in pending:
                finish(i, run_chunk(study, chunks[i], refs, windows=keep_windows))
        else:
            tc = time.perf_counter()
            client, cluster, threads = _scheduler(scheduler)
            from distributed import as_completed

            if pending:  # every worker loads the kernels (numba's cache) and the model once, before the clock
                client.run(run_chunk, study, chunks[pending[0]][:1], refs, threads)
            cluster_s = time.perf_counter() - tc
            t_run0 = time.perf_counter()
            # the study travels with each task (a few kB): scattered data would be lost
            # with the worker holding it, and with it every chunk still to run
            futs = {client.submit(run_chunk, study, chunks[i], refs, threads, keep_windows,
                                  key=f"neuroelbow-chunk-{fp[:8]}-{i}",
                                  pure=False, retries=2): i for i in pending}
            for fut in as_completed(futs):
                finish(futs[fut], fut.result())
        if A.wanted(study):
            analyses = _run_analyses(study, outp, resume, client, threads if client is not None else None,
                                     progress, log)
        t_compute = time.perf_counter() - t_run0
    except KeyboardInterrupt as e:
        held.hold()  # from here until study.json says so, a second Ctrl-C / SIGTERM is only noted
        interrupted = "SIGTERM" if isinstance(e, Terminated) else "SIGINT"
    except BaseException as e:
        held.hold()
        try:
            bar.close()
            close_cluster(client, cluster)
            if isinstance(e, Exception) and outp is not None:
                # the directory stays one --resume continues; study.json says what stopped it
                meta["status"] = f"failed ({e.__class__.__name__}); --resume continues"
                try:
                    write_json_atomic(outp / "study.json", meta, name="study.json")
                except Exception:
                    pass
        finally:
            held.release()
        raise
    held.hold()
    bar.close()
    close_cluster(client, cluster)
    if interrupted is None and held.got:
        # it came while the cluster was stopped: every chunk is written, the tables are not
        interrupted = "SIGINT" if held.got[0] == signal.SIGINT else "SIGTERM"
    if interrupted is None:
        held.release()
    if interrupted is not None and log:
        log(f"study: interrupted ({interrupted}); {len(done) + len(stats)} of {len(chunks)} chunk(s) are "
            f"written; --resume continues")
    elapsed = time.perf_counter() - t_start
    steps = sum(s["trial_steps"] for s in stats)
    run_s = t_compute if t_compute is not None else elapsed - cluster_s
    meta["timings"] = {"wall_s": elapsed,
                       "cluster_start_s": cluster_s,  # with the workers' warm-up
                       "chunks_run": len(stats), "chunks_resumed": len(done), "trial_steps_run": steps,
                       # over the chunks' time (from the first chunk sent to the last one written)
                       "trial_steps_per_s": steps / run_s if run_s > 0 and steps else None,
                       "parquet_write_s": write_s,
                       "workers": len({s["pid"] for s in stats}),
                       "simulate_cache_misses_max": max((s["simulate_cache_misses"] for s in stats), default=0)}
    meta["scheduler"] = scheduler or "this process"
    res = StudyResult(run=meta, recordings=recordings, interrupted=interrupted, out=outp, windows=windows)
    import pyarrow as pa

    if interrupted is not None:
        meta["status"] = f"interrupted ({interrupted})"
        try:
            if outp is not None:
                write_json_atomic(outp / "study.json", meta, name="study.json")
            elif tables:  # in memory: the finished chunks' rows
                tabs = [tables[i] for i in sorted(tables)]
                res.trials = pa.concat_tables(tabs).to_pandas()
        finally:
            held.release()
        return res

    tw = time.perf_counter()
    if outp is not None:
        tabs = [_read_part(outp / "parts" / _part_name(i), "study") for i in range(len(chunks))]
    else:
        tabs = [tables[i] for i in range(len(chunks))]
    trials = pa.concat_tables(tabs).replace_schema_metadata(tabs[0].schema.metadata)
    res.trials = trials.to_pandas()
    sums = None
    if study["scenario"] == "flex":
        sums = _add_sums([chunk_sums[i] if i in chunk_sums else
                          _read_sums(outp / "parts" / f"chunk-{i:05d}.sums.npz") if outp is not None else None
                          for i in range(len(chunks))])
    res.conditions = _conditions_frame(study, res.trials, sums)
    if analyses is not None:
        res.analysis = [analyses[ci] for ci in range(len(study["conditions"]))]
        flat = [A.flatten(a) for a in res.analysis]
        for k in dict.fromkeys(k for f in flat for k in f):
            res.conditions[k] = [f.get(k) for f in flat]
    if outp is not None:
        if analyses is not None:
            write_json_atomic(outp / "analysis.json", {"conditions": res.analysis}, name="analysis.json")
        _write_parquet(trials, outp / "trials.parquet", "trials.parquet")
        ct = pa.Table.from_pandas(res.conditions, preserve_index=False)
        _write_parquet(ct.replace_schema_metadata({**ct.schema.metadata, **tabs[0].schema.metadata}),
                       outp / "conditions.parquet", "conditions.parquet")
    meta["timings"]["tables_write_s"] = time.perf_counter() - tw
    meta["status"] = "complete"
    if outp is not None:
        write_json_atomic(outp / "study.json", meta, name="study.json")
    return res


def _run_analyses(study, outp, resume, client, threads, progress, log) -> dict:
    """Every condition's per-condition analyses (study_analysis.condition_analysis),
    each written to DIR/parts/analysis-CCCCC.json as it finishes; on resume the
    written ones are read back.  Returns {condition: analysis}."""
    n = len(study["conditions"])
    # conditions that ask for nothing get an empty analysis (null columns)
    out = {ci: {"condition": ci} for ci in range(n) if not A.asked(study, ci)}
    if outp is not None and resume:
        for ci in range(n):
            p = A.analysis_path(outp, ci)
            if ci not in out and p.is_file():
                try:  # one a SIGKILL or a full disk damaged is run again
                    a = json.loads(p.read_text())
                except (OSError, ValueError):
                    continue
                if isinstance(a, dict) and a.get("condition") == ci:
                    out[ci] = a
    todo = [ci for ci in range(n) if ci not in out]
    what = " and ".join(k for k in A.ANALYSES if study["settings"].get(k))
    n_asked = sum(A.asked(study, ci) for ci in range(n))
    bar = _Bar(progress, n_asked, n_asked - len(todo), f"study {what}", unit="condition")

    def done(ci, a):
        if outp is not None:
            write_json_atomic(A.analysis_path(outp, ci), a, name=f"analysis of condition {ci}")
        out[ci] = a
        bar.add(1, 0)

    try:
        if client is None:
            for ci in todo:
                done(ci, A.condition_analysis(study, ci))
        else:
            from distributed import as_completed

            fp = _fingerprint(study)[:8]
            futs = {client.submit(A.condition_analysis, study, ci, threads, key=f"neuroelbow-analysis-{fp}-{ci}",
                                  pure=False, retries=2): ci for ci in todo}
            for fut in as_completed(futs):
                done(futs[fut], fut.result())
    finally:
        bar.close()
    if log and todo:
        log(f"study: {what} done for {len(todo)} condition(s)")
    return out


def _write_recording(outp: Path, c: int, j: int, hist: np.ndarray) -> None:
    import pyarrow as pa

    d = outp / "recordings"
    d.mkdir(exist_ok=True)
    cols = {"time_s": np.arange(hist.shape[1]) * 1e-3}
    cols.update({name: hist[k] for k, name in enumerate(K.CHANNELS)})
    _write_parquet(pa.table(cols), d / _recording_name(c, j), "recording")


# ======================================================================================
# The output directory: what a chunk owes, what a resume trusts
# ======================================================================================
def _part_name(i: int) -> str:
    return f"chunk-{i:05d}.parquet"


def _recording_name(c: int, j: int) -> str:
    return f"condition-{c:04d}-trial-{j:04d}.parquet"


def _fresh_dir(outp: Path) -> bool:
    """An empty directory, or one holding nothing but empty parts/ and recordings/
    (what an earlier version left when it refused a study after creating them)."""
    for p in outp.iterdir():
        if not (p.name in ("parts", "recordings") and p.is_dir() and not p.is_symlink() and not any(p.iterdir())):
            return False
    return True


def _read_meta(path: Path, who: str) -> dict:
    """A study directory's study.json, checked: ParameterError (one line naming the
    file and what is wrong) when it cannot be read, is not JSON, or lacks what a
    resume or a replay needs."""
    where = f"{who}: {str(path)!r}"
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ParameterError(f"{where} cannot be read ({e.__class__.__name__})") from None
    try:
        meta = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        at = f" ({e.msg} at line {e.lineno})" if isinstance(e, json.JSONDecodeError) else ""
        raise ParameterError(f"{where} is not valid JSON{at}: damaged or cut short") from None
    if not isinstance(meta, dict) or meta.get("neuroelbow_study") != STUDY_FORMAT:
        raise ParameterError(f"{where} is not the study.json of a neuroelbow study (format {STUDY_FORMAT})")
    for k, typ in (("fingerprint", str), ("study", dict), ("chunk_trials", int), ("n_chunks", int),
                   ("n_trials", int), ("status", str)):
        v = meta.get(k)
        if not isinstance(v, typ) or isinstance(v, bool) or (typ is int and v < 1):
            raise ParameterError(f"{where}: {k!r} is missing or not valid ({v!r}); the file is damaged or was "
                                 f"edited")
    return meta


def _check_chunk_memory(study, chunks, knob, named: bool) -> None:
    """Refuse, before anything is written, chunks whose time series would not fit in
    this machine's available memory (what engine.run would refuse at run time),
    naming what to change: the trial's length if one trial does not fit, else the
    chunk's size (knob)."""
    from .engine import _fmt_bytes

    nmax = max(_nsteps(study, c) for c in study["conditions"])
    n_units = max(ModelParams.from_dict(p).pool.n_units for p in study["param_sets"].values())
    avail = engine.available_memory_bytes()
    if avail is None:
        return
    one = engine.estimate_run_bytes(1, nmax, n_units)
    if one > avail:
        what = "duration_s" if study["scenario"] == "isometric" else "the movement (amplitude_deg / speed_deg_s)"
        raise ParameterError(f"one trial of {nmax} steps needs about {_fmt_bytes(one)} of memory, more than the "
                             f"{_fmt_bytes(avail)} available; shorten {what}")
    biggest = min(chunks.chunk_trials, max(n * chunks.trials for _, n, _ in chunks.groups))
    need = engine.estimate_run_bytes(biggest, nmax, n_units)
    if need > avail:
        fits = max(1, int(avail // one))
        msg = (f"{knob} {chunks.chunk_trials}: a chunk of {biggest} trial(s) x {nmax} steps needs about "
               f"{_fmt_bytes(need)} of memory, more than the {_fmt_bytes(avail)} available; give a smaller "
               f"{knob} (at most about {fits})")
        if named:
            raise ParameterError(msg, name="chunk_trials", value=chunks.chunk_trials,
                                 what=msg.split(": ", 1)[1])
        raise ParameterError(msg)


# the temporary files (io.atomic_output's .NAME.XXXXXXXXXXXX.tmp) of the study's own outputs
_STALE = re.compile(r"^\.(study\.json|trials\.parquet|conditions\.parquet|analysis\.json|chunk-\d{5,}\.parquet|"
                    r"chunk-\d{5,}\.sums\.npz|analysis-\d{5,}\.json|"
                    r"condition-\d{4,}-trial-\d{4,}\.parquet)\.[0-9a-f]{12}\.tmp$")


def _remove_stale_temporaries(outp: Path) -> int:
    """Remove the temporary files (_STALE) of the study's own outputs that a killed
    run left; nothing else.  Returns how many."""
    n = 0
    for d in (outp, outp / "parts", outp / "recordings"):
        if not d.is_dir():
            continue
        for p in d.iterdir():
            if _STALE.match(p.name) and p.is_file() and not p.is_symlink():
                p.unlink()
                n += 1
    return n


def _read_part(p: Path, who: str):
    import pyarrow.parquet as pq

    try:
        return pq.read_table(p)
    except Exception as e:  # ArrowInvalid, OSError: a file cut short or overwritten
        msg = str(e).splitlines()[0] if str(e) else e.__class__.__name__
        raise ParameterError(f"{who}: {str(p)!r} is damaged ({msg[:160]}); delete it and --resume runs its "
                             f"chunk again") from None


def _recording_ok(p: Path, nsteps: int) -> bool:
    import pyarrow.parquet as pq

    try:
        md = pq.read_metadata(p)
        return md.num_rows == nsteps and md.num_columns == 1 + K.NCHANNEL
    except Exception:
        return False


def _done_chunks(outp: Path, study, chunks, old, log) -> dict:
    """The chunks of the plan whose outputs are all written: {index: part path}.
    Every part must hold exactly its chunk's trials (conditions, trials, seed), else
    the resume is refused (the parts were cut otherwise than study.json says, or
    are another study's); a done chunk whose recording is missing or damaged is run
    again."""
    import re

    if old["n_chunks"] != len(chunks) or old["n_trials"] != chunks.n_trials:
        raise ParameterError(f"--resume: {str(outp / 'study.json')!r} says {old['n_chunks']} chunk(s) of "
                             f"{old['n_trials']} trials, but the study cut into chunks of {chunks.chunk_trials} "
                             f"has {len(chunks)} of {chunks.n_trials}; the file was edited or damaged")
    done = {}
    pat = re.compile(r"^chunk-(\d{5,})\.parquet$")
    for p in sorted((outp / "parts").iterdir()):
        m = pat.match(p.name)
        if not m:
            continue
        i = int(m.group(1))
        if p.name != _part_name(i) or i >= len(chunks):
            raise ParameterError(f"--resume: {str(p)!r} is not a chunk of this study ({len(chunks)} chunks of "
                                 f"{chunks.chunk_trials} trials); the parts were cut otherwise or are another "
                                 f"study's")
        t = _read_part(p, "--resume")
        want = chunks[i]
        names = set(t.column_names)
        ok = {"condition", "trial", "seed"} <= names and t.num_rows == len(want)
        if ok:
            ok = (t.column("condition").to_pylist() == [c for c, _ in want]
                  and t.column("trial").to_pylist() == [j for _, j in want]
                  and set(t.column("seed").to_pylist()) == {study["seed"]})
        if not ok:
            raise ParameterError(f"--resume: {str(p)!r} does not hold chunk {i}'s trials of the plan (chunks of "
                                 f"{chunks.chunk_trials} trials, study.json's chunk_trials): the parts were cut "
                                 f"otherwise; restore study.json or start over in another --out")
        done[i] = p
    for c, j in study.get("record", []):
        i = chunks.index_of(c, j)
        if i in done:
            r = outp / "recordings" / _recording_name(c, j)
            if not _recording_ok(r, _nsteps(study, study["conditions"][c])):
                if log:
                    log(f"study: {str(r)!r} is missing or damaged; running chunk {i} again")
                del done[i]
    return done


# ======================================================================================
# Replay
# ======================================================================================
def replay_study(directory, out=None, scheduler=None):
    """Re-run the study recorded in directory (its study.json: the study, every
    parameter set, the MJCF content) and compare its tables and its recordings with
    the recorded ones, every number.  The recorded files are read and checked first
    (ParameterError, one line naming the file, before anything runs).  Returns
    (StudyResult, diffs: list of str, notes); notes say what was compared."""
    import pandas as pd

    d = Path(directory)
    meta_p = d / "study.json"
    if not meta_p.is_file():
        raise ParameterError(f"replay: {str(directory)!r} holds no study.json")
    meta = _read_meta(meta_p, "replay")
    if meta.get("status") != "complete":
        raise ParameterError(f"replay: the study in {str(directory)!r} is not complete (status "
                             f"{meta.get('status')!r}); --resume it first")
    try:
        study = validate_study(_as_input(meta["study"]))
    except ParameterError as e:  # named by study.json's key, not by a command-line flag
        raise ParameterError(f"replay: {str(meta_p)!r}: {e}") from None
    except (KeyError, TypeError, AttributeError, ValueError, IndexError) as e:
        raise ParameterError(f"replay: {str(meta_p)!r}: its study is damaged or was edited ({e.__class__.__name__}: "
                             f"{e})") from None
    if _fingerprint(study) != meta["fingerprint"]:
        raise ParameterError(f"replay: {str(meta_p)!r}: its study does not match its fingerprint (the file was "
                             f"edited); the tables are those of another study")
    # the recorded tables and recordings, read and checked before anything runs
    old_t = _read_table_file(d / "trials.parquet", meta["n_trials"], "trial")
    old_c = _read_table_file(d / "conditions.parquet", len(study["conditions"]), "condition")
    old_r = {}
    for c, j in study.get("record", []):
        old_r[(c, j)] = _read_recording(d / "recordings" / _recording_name(c, j),
                                        _nsteps(study, study["conditions"][c]))
    notes = []
    if meta.get("version") != __version__:
        notes.append(f"the study was run by neuroelbow {meta.get('version')}, this is {__version__}")
    new = run_study(study, out, scheduler=scheduler, chunk_trials=meta["chunk_trials"])
    diffs = _frame_diffs("trials", old_t, new.trials) + _frame_diffs("conditions", old_c, new.conditions)
    for (c, j), arr in old_r.items():
        h = new.recordings.get((c, j))
        name = f"recordings/{_recording_name(c, j)}"
        if h is None or h.shape != arr.shape:
            diffs.append(f"{name}: shape {arr.shape} vs {None if h is None else h.shape}")
            continue
        for k, ch in enumerate(K.CHANNELS):
            if not np.array_equal(arr[k], h[k], equal_nan=True):
                s = int(np.flatnonzero(~((arr[k] == h[k]) | (np.isnan(arr[k]) & np.isnan(h[k]))))[0])
                diffs.append(f"{name}.{ch}[{s}]: {arr[k][s]!r} vs {h[k][s]!r}")
    return new, diffs, notes


def _read_table_file(p: Path, rows: int, what: str):
    """A recorded table, read whole: ParameterError naming the file if it is missing,
    damaged or holds another number of rows than study.json says."""
    import pyarrow.parquet as pq

    if not p.is_file():
        raise ParameterError(f"replay: {str(p)!r} is missing; the study's tables are incomplete (run the study "
                             f"again into a new --out)")
    try:
        t = pq.read_table(p).to_pandas()
    except Exception as e:
        msg = str(e).splitlines()[0] if str(e) else e.__class__.__name__
        raise ParameterError(f"replay: {str(p)!r} is damaged ({msg[:160]})") from None
    if len(t) != rows:
        raise ParameterError(f"replay: {str(p)!r} holds {len(t)} rows, study.json says {rows} ({what}s); the file "
                             f"is damaged or another study's")
    return t


def _read_recording(p: Path, nsteps: int) -> np.ndarray:
    """A recorded trial's channels (NCHANNEL, nsteps), checked like a table."""
    import pyarrow.parquet as pq

    if not p.is_file():
        raise ParameterError(f"replay: recording {str(p)!r} is missing (the study records this trial)")
    try:
        t = pq.read_table(p)
        arr = np.stack([t.column(ch).to_numpy() for ch in K.CHANNELS]).astype(float)
    except Exception as e:
        msg = str(e).splitlines()[0] if str(e) else e.__class__.__name__
        raise ParameterError(f"replay: recording {str(p)!r} is damaged ({msg[:160]})") from None
    if arr.shape[1] != nsteps:
        raise ParameterError(f"replay: recording {str(p)!r} holds {arr.shape[1]} steps, the trial has {nsteps}")
    return arr


def _as_input(study: dict) -> dict:
    """A normalised study (study.json) back as validate_study's input."""
    sets = {k: v for k, v in study["param_sets"].items() if k != "base"}
    d = {"scenario": study["scenario"], "trials": study["trials"], "seed": study["seed"],
         **{k: v for k, v in study["settings"].items()}, "conditions": study["conditions"],
         "params": study["param_sets"]["base"], "param_sets": sets, "mjcf": study["mjcf"],
         "record": [list(x) for x in study.get("record", [])]}
    if study.get("chunk_trials"):
        d["chunk_trials"] = study["chunk_trials"]
    return d


def _frame_diffs(name, a, b) -> list[str]:
    if list(a.columns) != list(b.columns):
        return [f"{name}: columns {list(a.columns)} vs {list(b.columns)}"]
    if len(a) != len(b):
        return [f"{name}: {len(a)} rows vs {len(b)}"]
    out = []
    for col in a.columns:
        x, y = a[col].to_numpy(), b[col].to_numpy()
        same = [(u == v) or (u is None and v is None) or
                (isinstance(u, float) and isinstance(v, float) and math.isnan(u) and math.isnan(v))
                for u, v in zip(x.tolist(), y.tolist())]
        if not all(same):
            k = same.index(False)
            out.append(f"{name}.{col}[{k}]: {x[k]!r} vs {y[k]!r}")
    return out
