"""A study's specification: the study file's keys, their defaults and units, its
validation (validate_study: every condition checked before anything runs) and the
models its parameter sets build (memoised per process)."""

from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import itertools
import json
import time
from pathlib import Path


from . import registry
from .checks import choice, integer, run_seed
from .inputs import validate_flex_inputs, validate_isometric_inputs
from .params import ModelParams, ParameterError, bad_value, compact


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
# cv_method: how each trial's CV is computed (isometric.IsometricProtocol: "window", the
# paper's, or "segments", detrended 1-s segments as Moritz et al. 2005)
ISO_SETTINGS = {"duration_s": 3.0, "discard_s": 1.0, "cv_method": "window"}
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

# the per-trial columns' units (neuroelbow.registry: name, unit, meaning), and a flexion
# study's per-condition speed variance split (conditions.parquet; from each chunk's sum
# of its trials' speed windows, parts/chunk-*.sums.npz, so a resumed study has them too)
ISO_UNITS = registry.units("isometric", study=True)
FLEX_UNITS = registry.units("flex", study=True)
FLEX_CONDITION_UNITS = registry.units("flex", per="condition", study=True)
FACTOR_UNITS = {"speed_deg_s": "deg/s",
                # each field kind's level unit (neuroelbow.fields; tests/test_study.py checks them all)
                "resistance_nm": "N m (load, coulomb), N m s/rad (viscous) or N m/rad (elastic)",
                "field": "name", "cocontraction_pct_mvc": "% MVC", "param_set": "name", "excitation": "0..100",
                "target_mvc_pct": "% MVC", "condition": "index", "trial": "index within the condition",
                "seed": "run seed", "stream": "engine stream (key = SeedSequence(seed, spawn_key=(stream, trial)))"}


# ======================================================================================
# The study file
# ======================================================================================
# ======================================================================================
# Models and conditions: a study's build
# ======================================================================================
def params_key(study, name) -> str:
    return json.dumps(study["param_sets"][name], sort_keys=True)


class StudyModels:
    """The models a study's conditions run on, each built once: one per parameter set
    (and MJCF), one per (set, co-contraction, feedback) of a flexion study, sharing
    the set's plant, on which the conditions' derived data (inverse tables, learned
    plans, loop inputs: plant.derived) is kept.  run_study, validate_study and
    replay_study each work on a fresh one (:func:`study_models`); a Dask worker,
    which runs many chunks of the studies it is sent, keeps one for its process
    (``WORKER_MODELS``, bounded)."""

    def __init__(self, max_sets: int = 16, max_models: int = 64):
        from .build import Bounded

        self.sets = Bounded(max_items=max_sets)
        self.controllers = Bounded(max_items=max_models)

    def model(self, params_json: str, mjcf_xml: str):
        from .model import Model

        return self.sets.get((params_json, mjcf_xml), lambda: Model(json.loads(params_json), mjcf_xml=mjcf_xml))

    def flex_model(self, params_json: str, mjcf_xml: str, cocontraction_pct_mvc, feedback):
        """A flexion condition's model (its co-contraction and feedback on the set's
        controller): the conditions of a long factor list share it."""
        from .model import with_controller

        return self.controllers.get((params_json, mjcf_xml, cocontraction_pct_mvc, feedback),
                                    lambda: with_controller(self.model(params_json, mjcf_xml),
                                                            cocontraction_pct_mvc, feedback))


# the build of the study being validated or run in this context; None: a Dask
# worker's task, which uses the process's own
_ACTIVE: contextvars.ContextVar = contextvars.ContextVar("neuroelbow_study_models", default=None)
WORKER_MODELS = StudyModels()


def study_models(fn):
    """Decorator: fn runs with a fresh StudyModels unless one is already active (a
    replay's run inside the replay): a study's models (and their learned plans)
    live as long as the call that builds them."""

    @functools.wraps(fn)
    def wrapped(*a, **kw):
        if _ACTIVE.get() is not None:
            return fn(*a, **kw)
        with shared_models():
            return fn(*a, **kw)

    return wrapped


@contextlib.contextmanager
def shared_models():
    """A scope whose study calls (run_study, validate_study, replay_study) share one
    StudyModels, and with it the plans they learn: what one long-lived process
    running the same study several times (a run, its --resume, its replay) may
    reuse.  Outside it each call builds its own.  Yields the StudyModels."""
    models = StudyModels()
    token = _ACTIVE.set(models)
    try:
        yield models
    finally:
        _ACTIVE.reset(token)


def active_models() -> StudyModels:
    return _ACTIVE.get() or WORKER_MODELS


def set_model(study, name):
    """The model of parameter set name."""
    return active_models().model(params_key(study, name), study["mjcf"]["xml"])


def condition_model(study, c):
    if study["scenario"] == "flex":
        return active_models().flex_model(params_key(study, c["param_set"]), study["mjcf"]["xml"],
                                          c["cocontraction_pct_mvc"], study["settings"]["feedback"])
    return set_model(study, c["param_set"])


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
    from .model import load_params

    if v in paramsets.names():
        return paramsets.load_named(v, base)
    p = Path(v) if Path(v).is_absolute() else Path(base_dir) / v
    return load_params(str(p), base)


@study_models
def validate_study(data: dict, base_dir=".", log=None) -> dict:
    """The study, checked and normalised: every condition explicit (``conditions``, a
    list of {factor: value}), every parameter set as full parameters, the MJCF as
    its content, recordings as (condition, trial) pairs.  Every condition is
    checked as its scenario would check it (scenarios.validate_*_inputs, the plan,
    the field, what the muscles can carry) before anything runs; conditions that
    share a plan share its checks.  log: called with a progress line every couple of
    seconds while the conditions are checked (a list of thousands of values)."""
    if not isinstance(data, dict):
        raise ParameterError("a study must be a table of name = value")
    if data.get("format", STUDY_FORMAT) != STUDY_FORMAT:
        raise bad_value("format", data.get("format"), f"must be {STUDY_FORMAT}")
    data = {k: v for k, v in data.items() if k not in ("format",)}
    scenario = data.get("scenario")
    choice("scenario", scenario, SCENARIOS)
    flex = scenario == "flex"
    settings = FLEX_SETTINGS if flex else ISO_SETTINGS
    unknown = sorted(set(data) - TOP_KEYS - set(settings))
    if unknown:
        raise ParameterError(f"unknown name(s) {', '.join(unknown)} (allowed: "
                             f"{', '.join(sorted(TOP_KEYS | set(settings)))})")
    for k in ("trials", "seed"):
        if k not in data:
            raise ParameterError(f"{k} is missing", name=k, value=None, what="is missing")
    trials = integer("trials", data["trials"], lo=1)
    seed = run_seed(data["seed"])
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
    for k in ANALYSES:  # true, false, or the parameter sets whose conditions get it
        if k in sett:
            sett[k] = check_analysis_option(k, sett[k], param_sets)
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
    chunk_trials = None if ct is None else integer("chunk_trials", ct, lo=1)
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
    from . import engine

    out, seen = [], {}
    t0 = last = None
    # read once for all the conditions (a read of /proc/meminfo is ~0.2 ms)
    avail = engine.available_memory_bytes() if study["scenario"] == "flex" else None
    for ci, c in enumerate(conds):
        n = _check_condition(study, c, avail)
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


def _check_condition(study, c, avail: int | None = None) -> dict:
    """One condition, validated as its scenario validates it; returns it normalised.
    avail: the available memory (bytes) its feed-forward's learning must fit in
    (None: read when needed)."""
    s = study["settings"]
    if study["scenario"] == "flex":
        i = validate_flex_inputs({"amplitude_deg": s["amplitude_deg"], "start_deg": s["start_deg"],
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
        model = condition_model(study, out)
        plan, fld = flex_parts(study, out)
        plan.validate(model.plant, s["window_s"])
        fld.validate()
        from .feedforward import learning_bytes
        from .movement import check_inputs

        n = plan.nsteps(model.plant.dt)
        check_learning_memory(learning_bytes(model.params, n, model.plant.dt), n, avail)  # before check_inputs samples it
        check_inputs(model.params, model.plant, plan, fld)  # refuses what the muscles cannot carry
        return out
    i = validate_isometric_inputs({"excitation": c["excitation"], "target_mvc_pct": c["target_mvc_pct"],
                                     "trials": study["trials"], "duration_s": s["duration_s"],
                                     "discard_s": s["discard_s"], "seed": study["seed"],
                                     "cv_method": s["cv_method"]})
    from .isometric import IsometricProtocol

    IsometricProtocol(trials=1, duration_s=s["duration_s"], discard_s=s["discard_s"],
                      cv_method=i["cv_method"]).validate(
        set_model(study, c["param_set"]).plant.dt)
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
        j = integer("record.trial", j, lo=0, hi=study["trials"] - 1)
        want = {k: v for k, v in r.items() if k != "trial"}
        hits = [ci for ci, c in enumerate(study["conditions"])
                if all((ci == v) if k == "condition" else (c.get(k) == v) for k, v in want.items())]
        if not hits:
            raise ParameterError(f"record {r!r} matches no condition of the study")
        out.update((ci, j) for ci in hits)
    return [list(x) for x in sorted(out)]


def flex_parts(study, c):
    from .movement import Field, FlexionPlan

    s = study["settings"]
    plan = FlexionPlan(speed_deg_s=c["speed_deg_s"], amplitude_deg=s["amplitude_deg"], start_deg=s["start_deg"])
    return plan, Field(c["field"], c["resistance_nm"], omega0_deg_s=s["field_omega0_deg_s"])


def check_learning_memory(learn: int, steps: int, avail: int | None = None) -> None:
    """Refuse (engine.ResourceError), in one line, a flexion study whose dynamic
    feed-forward's learning (learn bytes: feedforward.learning_bytes, for plans of up
    to steps) would not fit in the available memory (avail, bytes; None: read now,
    engine.available_memory_bytes); nothing for learn = 0."""
    from . import engine

    if avail is None and learn:
        avail = engine.available_memory_bytes()
    if avail is not None and learn > avail:
        raise engine.ResourceError(
            f"the feed-forward's learning needs about {engine.fmt_bytes(learn)} of memory for this study (plans "
            f"of up to {compact(steps)} steps), more than the {engine.fmt_bytes(avail)} available; give a faster "
            f'speed_deg_s or a smaller amplitude_deg (shorter plans), or controller.feedforward = "static" '
            f"(nothing learned)")


def condition_nsteps(study, c) -> int:
    m = condition_model(study, c)
    if study["scenario"] == "flex":
        return flex_parts(study, c)[0].nsteps(m.plant.dt)
    s = study["settings"]
    return int(round(s["duration_s"] / m.plant.dt))




# the study options (top-level booleans of a flexion study file)
ANALYSES = ("attribution", "impedance")


def check_analysis_option(name: str, value, param_sets: dict):
    """A study's attribution / impedance option: true, false, or a list of the
    parameter sets whose conditions get it (an analysis costs runs: the attribution
    4 more runs of every trial, so a study may ask it of some sets only)."""
    if value is True or value is False:
        return value
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        bad = [v for v in value if v not in param_sets]
        if bad:
            raise ParameterError(f"{name}: parameter set(s) {', '.join(map(repr, bad))} not defined (defined: "
                                 f"{', '.join(param_sets)})")
        return sorted(set(value), key=list(param_sets).index)
    raise bad_value(name, value, "must be true, false or a list of parameter-set names")
