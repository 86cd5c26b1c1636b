"""A flexion's compiled-loop inputs (kernels.ControlIn of kind CTRL_MOVEMENT) from its
plan, field and params.controller, and the check that the muscles can carry the plan
out."""

from __future__ import annotations

import math

import numpy as np

from . import engine
from . import kernels as K
from .controllers import CONTROLLER_KINDS
from .params import ParameterError, compact
from .flexion_plan import Field, FIELDS, FlexionPlan
from .feedforward import dynamic_plan, inverse_table, learn_plans_on_plants
from .internal_model import lmtc_along, muscle_forces


def plan_forces(params, plant, plan: FlexionPlan, field: Field):
    """The plan sampled at plant.dt and what it asks of the muscles: (theta, w, tau,
    f_cc, load, cc), the planned torque (N m), the co-contraction force (N), the
    agonist's force above it (N) and each muscle's co-contraction along the plan."""
    ctl = params.controller
    theta, w, a = plan.sample(plant.dt)
    fmax_static = inverse_table(params, plant).mvc_force_n
    tau = (plant.inertia_kg_m2 * a + plant.damping_nms * w - field.torque_along(theta, w, plan.start_deg) - plant.gravity_torque_nm(theta)
           - plant.spring_torque_nm(theta))
    f_cc = ctl.cocontraction_pct_mvc / 100.0 * fmax_static
    load = muscle_forces(plant, tau, 0.0).sum(axis=-1)  # the agonist's force above co-contraction
    cc = f_cc + ctl.cocontraction_load_gain * load
    return theta, w, tau, f_cc, load, cc


def check_inputs(params, plant, plan: FlexionPlan, field: Field) -> None:
    """What build_inputs refuses, without learning the feed-forward: a plan whose
    torque either muscle cannot deliver at full excitation (ParameterError)."""
    theta, _, tau, _, _, cc = plan_forces(params, plant, plan, field)
    _check_feasible(params, plant, theta, tau, cc, field)


def _external_damping(plant, plan: FlexionPlan, field: Field, theta, w):
    """The joint's damping besides the muscles' (N m s/rad): passive, and the field's at
    the planned speed (what the co-contraction schedule adds to the muscles')."""
    return plant.damping_nms + field.damping_along(theta, w, plan.start_deg)


def plan_job(params, plant, plan: FlexionPlan, field: Field) -> tuple:
    """The feed-forward's learning job of plan against field: (params, plant, theta,
    w, tau, cc, b_ext), the arguments of feedforward.learn_plan / dynamic_plan."""
    theta, w, tau, _, _, cc = plan_forces(params, plant, plan, field)
    return (params, plant, theta, w, tau, cc, _external_damping(plant, plan, field, theta, w))


def learn_feedforwards(conditions) -> None:
    """Learn the dynamic feed-forward of every (params, plant, plan, field) of
    conditions whose controller.feedforward is "dynamic" and whose plant does not
    hold it yet, all together (feedforward.learn_plans_on_plants: their runs in one
    compiled call over the cores per round), so that build_inputs then finds each
    learned.  A plan the muscles cannot carry is refused first, as build_inputs
    refuses it (ParameterError)."""
    jobs = []
    for params, plant, plan, field in conditions:
        if params.controller.feedforward != "dynamic":
            continue
        job = plan_job(params, plant, plan, field)
        _check_feasible(params, plant, job[2], job[4], job[5], field)
        jobs.append(job)
    learn_plans_on_plants(jobs)


def build_inputs(params, plant, plan: FlexionPlan, field: Field, *, ext_torque=None):
    """The controller's inputs for plan against field, with params.controller (the
    one source of the controller's constants).  Refuses a plan the muscles cannot
    carry out: a torque beyond what either muscle delivers at full excitation."""
    ctl = params.controller
    theta, w, tau, f_cc, load, cc = plan_forces(params, plant, plan, field)
    table, grid, fmax_static = inverse_table(params, plant)
    # the mechanisms, off by default (empty rows: the kernel uses f_cc and gain 1)
    plan_cc = cc if ctl.cocontraction_load_gain > 0 else np.zeros(0)
    plan_gain = np.zeros(0)
    if ctl.feedback_gain_scaling > 0 and f_cc > 0:
        plan_gain = ((cc + load) / cc) ** ctl.feedback_gain_scaling
    _check_feasible(params, plant, theta, tau, cc, field)
    plan_e, ff_info = np.zeros((2, 0)), {}
    if ctl.feedforward == "dynamic":
        b_ext = _external_damping(plant, plan, field, theta, w)
        plan_e, ff_info = dynamic_plan(params, plant, theta, w, tau, cc, b_ext)
    control = CONTROLLER_KINDS["movement"].pack(  # K.conform (below) casts the scalars to their declared types
        plan=K.PlanIn(angle=theta, speed=w, torque=tau,
                      ext=np.zeros(0) if ext_torque is None else np.asarray(ext_torque, float),
                      f_cc=f_cc, cc=plan_cc, gain=plan_gain, e=plan_e),
        feedback=K.FeedbackIn(on=ctl.feedback, kp=ctl.kp_nm_per_rad, kd=ctl.kd_nms_per_rad,
                              delay_steps=round(ctl.delay_s / plant.dt)),
        inverse=K.InverseIn(table=table, l0=grid[0], dl=grid[1], df=grid[2]),
        field=K.FieldIn(kind=FIELDS[field.kind], level=field.level, const=field.constant(plan.start_deg)))
    f0, l0 = muscle_forces(plant, tau[0], cc[0]), lmtc_along(params, plant, theta[0])
    e_init = np.array([K.interp_excitation(f0[m], l0[m], table, *grid) for m in range(2)])
    if plan_e.shape[1]:
        e_init = plan_e[:, 0].copy()
    mv = engine.MovementInputs(control=K.conform(control), theta0_rad=float(theta[0]), e_init=e_init,
                               feedforward={"model": ctl.feedforward, **ff_info})
    return mv, theta.size, fmax_static


def _full_force(params, plant, lms):
    """Each muscle's static force at full excitation at the MTC lengths lms (n, 2),
    kept on the plant (plant.derived.full_force) by (parameters, lengths): the
    conditions of a study that share a plan's angles (every resistance, field and
    co-contraction of one speed) compute it once, not once each (a 10,000-value
    factor list took 254 s to check)."""
    return plant.derived.full_force.get(
        (params, lms.tobytes()),
        lambda: [K.static_force(100.0, np.ascontiguousarray(lms[:, m]), params,
                                engine.plant_constants(params, plant, 1, static=True)) for m in range(2)])


def _check_feasible(params, plant, theta, tau, cc, field):
    """Each muscle must deliver its share of the plan's torque (above co-contraction)
    at every angle with E <= 100: else the arm cannot follow the plan at all."""
    r_f, r_e = plant.moment_arms_m
    idx = np.unique(np.linspace(0, theta.size - 1, 201).astype(int))
    th, tq, cck = theta[idx], tau[idx], np.broadcast_to(cc, theta.shape)[idx]
    needs, lms = muscle_forces(plant, tq, cck), lmtc_along(params, plant, th)
    full = _full_force(params, plant, lms)
    for m, (name, r, sign) in enumerate((("flexor", r_f, 1.0), ("extensor", r_e, -1.0))):
        need = needs[:, m]
        fmax = full[m]
        over = np.flatnonzero(need > fmax)
        if over.size:
            k = int(over[np.argmax((need - fmax)[over])])
            f_cc = cck[k]
            raise ParameterError(
                f"the plan needs {sign * tq[k]:.3g} N m from the {name} at {math.degrees(th[k]):.0f} deg "
                f"({compact(float(need[k]), '.0f')} N with co-contraction), more than its "
                f"{compact(float(fmax[k]), '.0f')} N at full excitation "
                f"({(fmax[k] - f_cc) * r:.3g} N m); lower the resistance ({field.kind} field, level "
                f"{field.level:g}) or the co-contraction",
                name="resistance_nm", value=field.level,
                what=f"needs more {name} torque than the muscle delivers at full excitation "
                     f"({(fmax[k] - f_cc) * r:.3g} N m at {math.degrees(th[k]):.0f} deg)")
