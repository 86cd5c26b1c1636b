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

import signal
import time

import numpy as np

from .checks import inputs_checked, integer, number
from .cluster import HeldSignals
from .io import Terminated
from .isometric import (IsometricProtocol, check_above_rest, check_protocol, hold_lmtc_m, run_isometric,
                        static_mvc_n)
from .inputs import (OPTIONAL_INPUTS, validate_flex_inputs, validate_isometric_inputs,
                     validate_sweep_inputs)
from .model import Model, run_meta, as_model, load_params, with_controller
from .movement import (DEFAULT_FIELD, DEFAULT_WINDOW_S, FIELDS, Field, FlexionPlan, check_condition, check_inputs,
                       learn_feedforwards, run_flexion)
from .params import ParameterError, bad_value, compact
from .progress import Progress
from .results import FlexionResult, IsometricResult, SweepResult

# the API's parts: model (Model, load_params), inputs (the checks), results (the result
# classes), progress (the bar); this module runs the scenarios; replay (above it)
# re-runs a result's file
__all__ = ["Model", "Field", "FIELDS", "isometric", "flexion", "sweep", "load_params",
           "IsometricResult", "FlexionResult", "SweepResult", "ParameterError"]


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
    model = as_model(model)
    inputs = validate_isometric_inputs({"excitation": excitation, "target_mvc_pct": target_mvc, "trials": trials,
                                        "duration_s": duration_s, "discard_s": discard_s, "seed": seed,
                                        "cv_method": cv_method})
    protocol = IsometricProtocol(trials=inputs["trials"], duration_s=inputs["duration_s"],
                                 discard_s=inputs["discard_s"], cv_method=inputs["cv_method"])
    nlev = len(inputs["excitation"] or inputs["target_mvc_pct"])
    detail_trial = _detail_trial(detail_trial, nlev * inputs["trials"])
    check_protocol(model.params, model.plant, protocol, nlev, detail=detail_trial >= 0)
    if inputs["target_mvc_pct"] is not None:
        # refuse targets below the resting force before the MVC trials run; the
        # noise-free static MVC stands in for the measured one here (they differ by
        # ~0.3 %), and calibrate() checks again against the measured MVC.  Both at the
        # held length (plant.hold_angle_deg; l_mtc_ref at the default 90 deg)
        lm = hold_lmtc_m(model.params, model.plant)
        check_above_rest(model.params, inputs["target_mvc_pct"], static_mvc_n(model.params, lm), lmtc_m=lm)
    if log:
        log(f"isometric: {nlev} level(s) x {protocol.trials} trials x {protocol.duration_s:g} s, seed {inputs['seed']}")
    t0 = time.perf_counter()
    with inputs_checked():  # the whole run's inputs and budget, checked above: once per run
        out, res, per_level = run_isometric(model.params, model.plant, excitations=inputs["excitation"],
                                            target_mvc_pct=inputs["target_mvc_pct"], protocol=protocol,
                                            seed=inputs["seed"], log=log, detail_trial=detail_trial)
    out["wall_time_s"] = time.perf_counter() - t0
    out.update(inputs=inputs, **run_meta(model))
    return IsometricResult(run=out, model=model, raw=res, trial_measures=per_level)


def _detail_trial(v, n: int) -> int:
    """The trial whose units are kept: an index < n (the run's trials), or -1 for none
    (the range said as what it means, not as "-1..n-1")."""
    v = integer("detail_trial", v)
    if not -1 <= v < n:
        raise bad_value("detail_trial", v, f"must be in [0, {n}) (the run's trials), or -1 for none")
    return v


def _plan(inputs: dict, speed: float) -> FlexionPlan:
    return FlexionPlan(speed_deg_s=speed, amplitude_deg=inputs["amplitude_deg"], start_deg=inputs["start_deg"])


def _check_condition(model: Model, plan: FlexionPlan, fld: Field, trials: int, window_s: float,
                     detail: bool = False) -> None:
    """Every check a flexion condition needs before it runs (plan, field, CV window,
    memory, what the muscles can carry), without running it; run_flexion then runs
    within checks.inputs_checked() and does not check again."""
    check_condition(model.params, model.plant, plan, fld, trials, window_s, detail=detail)
    check_inputs(model.params, model.plant, plan, fld)


def _warn_untracked(per, plan, fld, log) -> None:
    """One warning line when trials did not track (their CV of speed is null)."""
    bad = sum(t["cv_speed_pct"] is None for t in per)
    if bad:
        from .movement import TRACKING_MIN_FRAC

        from .fields import field_kind
        from .report import level_text

        level = f"{fld.kind} {level_text(fld.level, field_kind(fld.kind).level_unit)}"
        msg = (f"warning: {bad} of {len(per)} trial(s) at {plan.speed_deg_s:g} deg/s ({level}) did "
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
    model = as_model(model)
    kind, level, omega0 = _field_args(field, resistance_nm)
    inputs = validate_flex_inputs({"amplitude_deg": amplitude_deg, "start_deg": start_deg, "field": kind,
                                   "field_omega0_deg_s": omega0,
                                   "cocontraction_pct_mvc": cocontraction_pct_mvc, "feedback": feedback,
                                   "trials": trials, "seed": seed, "speed_deg_s": speed_deg_s,
                                   "resistance_nm": level, "window_s": window_s, "attribution": attribution,
                                   "impedance": impedance})
    detail_trial = _detail_trial(detail_trial, inputs["trials"])
    run_model = with_controller(model, inputs["cocontraction_pct_mvc"], inputs["feedback"])
    plan, fld = _plan(inputs, inputs["speed_deg_s"]), _field(inputs, inputs["resistance_nm"])
    _check_condition(run_model, plan, fld, inputs["trials"], inputs["window_s"], detail=detail_trial >= 0)
    bar = Progress(progress, plan.duration_s, f"flex {plan.speed_deg_s:g} deg/s")
    t0 = time.perf_counter()
    try:
        with inputs_checked():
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
    out.update(inputs=inputs, **run_meta(model))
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
    and ``interrupted`` names the signal, and log gets one line saying so
    (:func:`sweep_interrupted_line`).  A signal that comes once a condition's trials
    have all run keeps that condition: from the moment the last condition's trials
    finish, a signal is only noted until the result is built, so the result then
    holds every condition and is still marked partial.  A sweep stopped before any
    condition finished holds none (``conditions`` is empty; the command line then
    writes no file, and :func:`neuroelbow.replay` refuses such a result).
    record=(speed, resistance) keeps trial 0
    of that condition for ``record``.  conditions: an explicit list of (speed,
    resistance) pairs to run instead of the full cross (replay of a partial sweep).
    progress: True for a bar on stderr, or a callable(fraction); log: a callable for
    one line per finished condition."""
    model = as_model(model)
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
    run_model = with_controller(model, inputs["cocontraction_pct_mvc"], inputs["feedback"])
    parts = {c: (_plan(inputs, c[0]), _field(inputs, c[1])) for c in conds}
    for c, (plan, fld) in parts.items():
        _check_condition(run_model, plan, fld, inputs["trials"], inputs["window_s"], detail=c == record)
    total = sum(p.duration_s for p, _ in parts.values())
    bar = Progress(progress, total, f"sweep ({len(conds)} conditions)")
    done_sim = 0.0
    t0 = time.perf_counter()
    results, per_trials, kept, interrupted = [], [], None, None
    # SIGINT / SIGTERM only noted, not raised, once the results are all in memory and
    # while the result is built from them: a signal then cannot lose finished conditions
    held = HeldSignals()
    try:
        if record is None and not inputs["attribution"] and not inputs["impedance"]:
            # the study engine: every condition's trials in one batch (chunks of trials
            # across conditions), the same trials as run_flexion runs one by one
            results, per_trials, interrupted = _sweep_by_study(model, run_model, inputs, conds, parts, bar, total,
                                                               log, held)
        else:
            try:
                # every condition's feed-forward learned together (one compiled call over the
                # cores per round for all their plans' runs); run_flexion then finds each
                learn_feedforwards([(run_model.params, run_model.plant, *parts[c]) for c in conds])
                for n, c in enumerate(conds):
                    plan, fld = parts[c]
                    keep = record is not None and c == record
                    with inputs_checked():
                        r, per, res = run_flexion(run_model.params, run_model.plant, plan, fld,
                                                  trials=inputs["trials"], seed=inputs["seed"],
                                                  detail_trial=0 if keep else -1, window_s=inputs["window_s"],
                                                  attribute=inputs["attribution"],
                                                  probe_impedance=inputs["impedance"],
                                                  progress=lambda f, d=done_sim, p=plan: bar.to(d + f * p.duration_s))
                    if keep:
                        kept = res
                    ff = r.pop("feedforward")
                    results.append({"speed_deg_s": c[0], "resistance_nm": c[1], "results": r, "feedforward": ff})
                    per_trials.append(per)
                    _warn_untracked(per, plan, fld, log)
                    done_sim += plan.duration_s
                    if log:
                        el = time.perf_counter() - t0
                        log(f"sweep: {n + 1}/{len(conds)} conditions ({condition_label(c, inputs['field'])}) done, "
                            f"{el:.0f} s elapsed, ~{time_left(el, done_sim, total)} s left")
                held.hold()
            except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM through neuroelbow.io.Terminated
                held.hold()
                interrupted = _signal_name(e)
        held.hold()  # (already, unless the study engine ran)
        ctl = run_model.params.controller
        out = {"scenario": "sweep", "seed": inputs["seed"], "trials": inputs["trials"], "speeds_deg_s": speeds,
               "resistances_nm": levels, "field": inputs["field"], "feedback": ctl.feedback,
               "amplitude_deg": inputs["amplitude_deg"], "start_deg": inputs["start_deg"],
               "cocontraction_pct_mvc": ctl.cocontraction_pct_mvc, "window_s": inputs["window_s"],
               "partial": interrupted is not None,
               "conditions": results, "wall_time_s": time.perf_counter() - t0}
        out.update(inputs=inputs, **run_meta(model))
    finally:
        bar.close()
        held.release()
    if interrupted is None and held.got:  # it came while the results were summed up: all are kept
        interrupted = "SIGINT" if held.got[0] == signal.SIGINT else "SIGTERM"
        out["partial"] = True
    if interrupted is not None and log:
        log(sweep_interrupted_line(interrupted, len(results), len(conds)))
    return SweepResult(run=out, model=model, raw=kept, condition_trials=per_trials,
                       recorded=record if kept is not None else None,
                       plan=parts[record][0] if record is not None else None, interrupted=interrupted)


def _signal_name(e: KeyboardInterrupt) -> str:
    return "SIGTERM" if isinstance(e, Terminated) else "SIGINT"


def sweep_interrupted_line(signal_name: str, finished: int, total: int) -> str:
    """The one line an interrupted sweep logs: which signal, and how many of its
    conditions finished (and are kept, marked partial) or that none did (none kept)."""
    if finished == 0:
        return (f"sweep: interrupted ({signal_name}) before any of its {total} condition(s) finished; "
                f"nothing is kept")
    return (f"sweep: interrupted ({signal_name}) after {finished} of {total} condition(s) finished; "
            f"keeping those, marked partial")


def condition_label(c, kind: str) -> str:
    """A sweep condition as the terminal shows it: "10 deg/s, 1 N m", the level in its
    field kind's unit (neuroelbow.fields: N m for load and coulomb, N m s/rad viscous,
    N m/rad elastic)."""
    from .fields import field_kind
    from .report import level_text

    return f"{c[0]:g} deg/s, {level_text(c[1], field_kind(kind).level_unit)}"


def time_left(elapsed: float, done: float, total: float) -> str:
    """The progress line's time left, in whole seconds, never negative (nor "-0")."""
    return f"{max(0.0, elapsed / done * (total - done)) if done > 0 else 0.0:.0f}"


def _show_pair(p) -> str:
    return f"({', '.join(compact(x) for x in p)})"


def _pair(name, v) -> tuple[float, float]:
    """(speed, resistance): two numbers (a tuple, list or 1-D array), not a string."""
    if isinstance(v, np.ndarray):
        v = v.tolist() if v.ndim == 1 else v
    if isinstance(v, (str, bytes)) or not isinstance(v, (tuple, list)) or len(v) != 2:
        raise bad_value(name, v, "must be (speed, resistance): a pair of numbers")
    return number(f"{name} speed", v[0]), number(f"{name} resistance", v[1])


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


def _sweep_by_study(model, run_model, inputs, conds, parts, bar, total, log, held):
    """A sweep's conditions as one study (neuroelbow.study): (results, per-trial lists,
    interrupted), the finished conditions only when interrupted.  held (a
    cluster.HeldSignals) starts holding SIGINT / SIGTERM the moment the last
    condition's trials have run (before its "done" line is logged), or as soon as an
    interrupted study returns, so the summaries of the finished conditions are made
    whatever comes then; the study itself logs nothing (the sweep says what it did)."""
    from . import study as S
    from .movement import BAND_COLUMNS, BAND_KEY, MEASURE_KEYS, condition_measures, summarize
    from .measures import SPEED_BANDS_HZ
    from .study_chunks import condition_inputs
    from .study_spec import params_key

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
        now_done = []
        for ci in cols["condition"]:
            left[ci] -= 1
            if left[ci] == 0:
                now_done.append(ci)
        if not any(left.values()):
            held.hold()  # every trial has run: from here a signal keeps them all
        for ci in now_done:
            c = conds[ci]
            done_sim[0] += parts[c][0].duration_s
            if log:
                el = time.perf_counter() - t0
                n = sum(v == 0 for v in left.values()) - (len(now_done) - 1 - now_done.index(ci))
                log(f"sweep: {n}/{len(conds)} conditions ({condition_label(c, inputs['field'])}) done, "
                    f"{el:.0f} s elapsed, ~{time_left(el, done_sim[0], total)} s left")

    # one build for the run and the summary below: each condition's feed-forward (in
    # its inputs) is read back from the study's models, not learned again on run_model's plant.
    # The study's model of its one parameter set is the sweep's own (the same parameters
    # and MJCF), so its plant's derived data (the inverse table, ~0.45 s; the muscles'
    # constants) is not built a second time
    with S.shared_models() as models:
        models.sets.get((params_key(study, "base"), study["mjcf"]["xml"]), lambda: model)
        res = S.run_study(study, progress=lambda f: bar.to(f * total), on_chunk=finished, keep_windows=True)
        held.hold()  # (already, if every condition finished)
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
            ff = condition_inputs(study, ci)[0].feedforward  # built by the run: no re-learning
            summ = summarize(per)
            win = np.stack([res.windows[(ci, j)] for j in range(inputs["trials"])])  # trial order, as run_flexion
            summ.update(condition_measures(win, 1.0 / run_model.plant.dt))
            results.append({"speed_deg_s": c[0], "resistance_nm": c[1], "results": summ, "feedforward": ff})
            per_trials.append(per)
    return results, per_trials, res.interrupted

