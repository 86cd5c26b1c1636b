"""Slow flexion under muscle control (docs/model.md#movement): plan, controller, fields, measures.

The controller stands for the nervous system:
(a) feed-forward: an inverse model turns the torque the plan needs (inertia x planned
    acceleration + joint damping x planned speed + the resistive field at the planned
    speed + gravity) into flexor and extensor forces above a co-contraction force,
    and each force into an excitation through the inverse of that muscle's static
    (noise-free) force-excitation relation at its current length;
(b) feedback (optional): delayed PD on angle and speed error, added to the torque.

:func:`build_inputs` hands the compiled loop a ``kernels.ControlIn`` of kind
CTRL_MOVEMENT, its inputs grouped: the plan (``PlanIn``: angle, speed, torque, the
co-contraction and the learned excitations), the feedback (``FeedbackIn``), the
inverse table (``InverseIn``) and the field (``FieldIn``).  The controller's and the
field's compiled functions are in :mod:`neuroelbow.control_kernels`; each field
kind's twin is its class in :mod:`neuroelbow.fields` (docs/design.md#adding-a-resistive-field).

This module runs one flexion condition (:func:`run_flexion`); its parts live along
their seams, and their public names are re-exported here:

* ``flexion_plan``: the plan (FlexionPlan) and the resistive fields (Field, FIELDS);
* ``feedforward``: the inverse table, the internal model, the learned feed-forward
  and the co-contraction schedule;
* ``flexion_inputs``: the compiled loop's inputs (build_inputs) and the
  feasibility check;
* ``flexion_measures``: the per-trial and per-condition measures;
* ``flexion_analysis``: the variance attribution and the impedance probe with its
  damping decomposition.
"""

from __future__ import annotations

import numpy as np

from . import engine
from .emg import EMG_MODEL
from . import measures as M
from .checks import checked_by_caller, inputs_checked, integer
from .feedforward import (FF_LEARN_DT_S, cocontraction_schedule, feedforward_excitation,  # noqa: F401
                          inverse_table, learning_bytes, learning_levels, learning_steps)
from .flexion_analysis import (ATTRIBUTION, ATTRIBUTION_COMMON_INPUT, DAMPING_PARTS, attribution,  # noqa: F401
                               damping_decomposition, impedance, impedance_and_damping)
from .flexion_inputs import build_inputs, check_inputs, learn_feedforwards
from .flexion_measures import (BAND_COLUMNS, BAND_KEY, DEFAULT_WINDOW_S, MEASURE_KEYS,  # noqa: F401
                               TRACKING_MIN_FRAC, band_column, condition_measures, cv_window_steps,
                               speed_windows, trial_measures)
from .flexion_plan import DEFAULT_FIELD, FIELDS, RENAMED_FIELDS, Field, FlexionPlan  # noqa: F401
from .params import ModelParams, compact
from .plant import Plant

__all__ = ["run_flexion", "check_condition", "summarize", "realtime_flexion_inputs",
           # re-exported from the parts
           "FlexionPlan", "Field", "FIELDS", "DEFAULT_FIELD", "RENAMED_FIELDS",
           "inverse_table", "feedforward_excitation", "cocontraction_schedule", "FF_LEARN_DT_S",
           "build_inputs", "check_inputs", "learn_feedforwards",
           "MEASURE_KEYS", "BAND_KEY", "BAND_COLUMNS", "band_column", "TRACKING_MIN_FRAC", "DEFAULT_WINDOW_S",
           "trial_measures", "cv_window_steps", "condition_measures", "speed_windows",
           "ATTRIBUTION", "ATTRIBUTION_COMMON_INPUT", "DAMPING_PARTS", "attribution", "impedance",
           "damping_decomposition", "impedance_and_damping"]


def summarize(per_trial: list[dict]) -> dict:
    """{measure: {mean, sd}} over the trials, and for the speed bands {band: {mean, sd}}."""
    out = {k: M.mean_sd([t[k] for t in per_trial]) for k in MEASURE_KEYS}
    out[BAND_KEY] = {b: M.mean_sd([t[BAND_KEY][b] for t in per_trial]) for b in M.SPEED_BANDS_HZ}
    return out


def check_condition(params: ModelParams, plant: Plant, plan: FlexionPlan, field: Field, trials: int,
                    window_s: float = DEFAULT_WINDOW_S, *, detail: bool = False) -> None:
    """What a flexion condition needs before it runs: a plan the joint range and the CV
    window allow, a valid field, and a memory budget for its trials.  Nothing within
    checks.inputs_checked() (the caller checked)."""
    if checked_by_caller():
        return
    plan.validate(plant, window_s)
    field.validate()
    nsteps = plan.nsteps(plant.dt)
    levels = learning_levels(params)
    engine.check_memory(trials, nsteps, params.pool.n_units, detail=detail, plan=True,
                        knob="lower trials, or the duration (amplitude / speed: a faster or shorter flexion)",
                        learn_bytes=learning_bytes(params, nsteps, plant.dt),
                        learn_what=f"{compact(learning_steps(nsteps, plant.dt))} plan steps x {levels} "
                                   f"co-contraction level{'s' if levels > 1 else ''}",
                        learn_knob='give a faster speed or a smaller amplitude (a shorter plan), or '
                                   'controller.feedforward = "static" (nothing learned)')


def run_flexion(params: ModelParams, plant: Plant, plan: FlexionPlan, field: Field, *,
                trials: int, seed: int, detail_trial: int = -1, progress=None,
                window_s: float = DEFAULT_WINDOW_S, attribute: bool = False, probe_impedance: bool = False):
    """Run one flexion condition with params.controller; returns (results dict,
    per-trial list, RunResult).  Trial j draws from (seed, STREAM_FLEX, j), whatever
    the condition: every condition of a sweep shares its random numbers.
    attribute: also run the variance attribution (results["attribution"])."""
    trials = integer("trials", trials, lo=1)
    check_condition(params, plant, plan, field, trials, window_s, detail=detail_trial >= 0)
    mv, nsteps, fmax_static = build_inputs(params, plant, plan, field)
    keys = engine.trial_keys(seed, engine.STREAM_FLEX, np.arange(trials), 2, params.pool.n_units)
    with inputs_checked():  # its budget: checked above
        res = engine.run(params, plant, keys, nsteps, movement=mv, detail_trial=detail_trial, progress=progress,
                         count_window=cv_window_steps(plan, plant.dt, window_s), emg=EMG_MODEL)
    per = trial_measures(res, plan, fmax_static, window_s)
    results = summarize(per)
    results.update(condition_measures(speed_windows(res, plan, window_s), 1.0 / plant.dt))
    results["feedforward"] = mv.feedforward
    if attribute:
        results["attribution"] = attribution(params, plant, mv, keys, nsteps, plan, window_s, res)
    if probe_impedance:
        results["impedance"], results["damping_nms_per_rad"] = impedance_and_damping(params, plant, plan, field,
                                                                                     window_s)
    return results, per, res


def realtime_flexion_inputs():
    """(plan, field) of the benchmark's 20 s slow flexion: 30 -> 120 deg at 5.1 deg/s
    (0.5 + 0.5 + 17 + 0.5 + 1.5 s) against a 1 N m load."""
    plan = FlexionPlan(start_deg=30, amplitude_deg=90, speed_deg_s=90 / 17.5, ramp_s=0.5,
                       hold_before_s=0.5, hold_after_s=1.5)
    return plan, Field("load", 1.0)
