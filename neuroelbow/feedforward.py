"""The controller's feed-forward (docs/model.md#feed-forward): the inverse static
force-excitation table, the internal model (the noise-free muscles along the plan),
the iterative learning of a plan's excitations and the co-contraction schedule; the
tables and the learned plans are kept on the plant (plant.derived, neuroelbow.build).

The internal model's runs are independent, so they are learned as a batch: a plan's
levels, and the plans of learn_plans (each in its own thread), hand in each round's
runs together and one compiled call runs them all over the cores
(kernels.run_muscles_along_many, BatchRuns).  Each run keeps its own arithmetic, so
the plans are those of the sequential learning (batch=False) bit for bit."""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from . import kernels as K
from . import plan_store
from .internal_model import (LEARNERS, BatchRuns, InternalModel, ModelRun, SequentialRuns, joint_damping,
                             muscle_forces, noise_free, runs_for)
from .params import ModelParams
from .plant import Plant


class InverseTable(NamedTuple):
    """The inverse static force-excitation relation E(l_mtc, F) on a grid."""

    table: np.ndarray  # (nl, nf) excitations, read-only
    grid: np.ndarray  # (l0 (m), dl (m), df (N)): lengths l0 + i dl, forces j df
    mvc_force_n: float  # the static flexor force at E = 100 and l_mtc_ref (N): the %MVC reference


def inverse_table(params: ModelParams, plant: Plant) -> InverseTable:
    """E(l_mtc, F): inverse of the static force-excitation relation over the lengths the
    joint range allows (an InverseTable; it unpacks as (table, grid, mvc_force_n)).
    Where a force exceeds what a length allows, E saturates at 100.  Built once per
    (parameters, plant) and kept on the plant (plant.derived).  A static force reads
    neither the noise (ISI CV, common input) nor the controller, so the table is built
    from the noise-free muscles and shared by the internal model's noise-free
    parameters and every controller of one parameter set."""
    lo, hi = plant.range_rad
    r = max(plant.moment_arms_m)
    quiet = noise_free(params)
    return plant.derived.inverse.get((quiet.muscle, quiet.pool, quiet.plant, r, lo, hi),
                                     lambda: _inverse_table(quiet, r, lo, hi))


def _inverse_table(params: ModelParams, r: float, lo: float, hi: float, nl: int = 25, nf: int = 1001):
    th_ref = math.radians(params.plant.theta_ref_deg)
    lref = params.muscle.l_mtc_ref_m
    # both muscles' lengths over the whole range: the flexor shortens with flexion,
    # the extensor lengthens, so the span is r times the larger excursion from theta_ref
    span = r * max(hi - th_ref, th_ref - lo)
    lmin = lref - span - 1e-3
    lmax = lref + span + 1e-3
    lens = np.linspace(lmin, lmax, nl)
    egrid = np.concatenate([np.linspace(0, 5, 201)[:-1], np.linspace(5, 100, 381)])
    one = K.muscle_constants(params, None, 1)  # one muscle's, built once for the table
    F = K.static_force(egrid[None, :], lens[:, None], params, one)  # (nl, ne)
    mvc_ref = float(K.static_force(100.0, lref, params, one))
    df = float(F[:, -1].max()) / (nf - 1)
    fgrid = np.arange(nf) * df
    table = np.empty((nl, nf))
    for i in range(nl):
        f = np.maximum.accumulate(F[i])  # monotone by construction; guard round-off
        table[i] = np.interp(fgrid, f, egrid)
    table.setflags(write=False)
    return InverseTable(table, np.array([lmin, lens[1] - lens[0], df]), mvc_ref)


def static_excitation(force, lmtc, table, grid):
    """The static inverse E(l_mtc, F): the excitation (0-100) whose static force at the
    musculotendon length lmtc (m) is force (N), over arrays of one shape, read from the
    inverse table's (table, grid) (inverse_table)."""
    f = np.ascontiguousarray(force, float)
    l = np.ascontiguousarray(np.broadcast_to(lmtc, f.shape), float)
    return K.interp_excitation_many(f.ravel(), l.ravel(), table, *grid).reshape(f.shape)


# the feed-forward's learning (feedforward_excitation): the excitation error is applied
# FF_LEAD_S earlier (about the activation's rise: tau_act 89 ms less the CE's response),
# at FF_GAIN of it per iteration (0.5: the half-step that converged in every plan we
# tried; 1 oscillated), low-passed zero-phase at FF_CUTOFF_HZ (the "Q filter" that keeps
# learning from chasing what no excitation can give: the force steps where a unit is
# recruited at its minimum rate)
FF_LEAD_S = 0.06
FF_GAIN = 0.5
FF_CUTOFF_HZ = 5.0
# a fixed number of iterations, not a stopping rule: the result must vary smoothly with
# the time step and the plan (a "best iterate" or a tolerance test would switch between
# iterates).  The low-passed force error falls from ~7 N to its floor, the recruitment
# steps' ~1-2 N, within 5 iterations at every plan we tried (5-20 deg/s, 0-8 N m)
FF_ITERATIONS = 8

# The Q filter at the learning's own step (FF_CUTOFF_HZ at FF_LEARN_DT_S), as numbers:
# scipy.signal.butter(2, FF_CUTOFF_HZ, fs=1 / FF_LEARN_DT_S, output="sos") and its
# sosfilt_zi (tests/test_feedforward.py checks them against scipy's), so that a
# learning does not import scipy.signal (0.9 s of a new process: it imports scipy.stats)
_Q_SOS = np.array([[0.00024135904904198078, 0.00048271809808396156, 0.00024135904904198078, 1.0,
                    -1.9555782403150352, 0.9565436765112031]])
_Q_ZI = np.array([[0.9997586409510306, -0.9563023174622306]])


def q_filter(cutoff_hz: float, dt: float):
    """(sos, zi): the learning's zero-phase low-pass (the "Q filter"), a 2nd-order
    Butterworth at cutoff_hz for samples dt (s) apart, as second-order sections and
    sosfilt_zi's initial states (scipy.signal's, which it imports only for a cutoff
    or step other than the learning's own)."""
    if cutoff_hz == FF_CUTOFF_HZ and dt == FF_LEARN_DT_S:
        return _Q_SOS, _Q_ZI
    from scipy import signal

    sos = signal.butter(2, cutoff_hz, fs=1.0 / dt, output="sos")
    return sos, signal.sosfilt_zi(sos)


def zero_phase(sos, zi, x):
    """scipy.signal.sosfiltfilt(sos, x, axis=0) of x (n,) or (n, C), bit for bit: its
    odd extension by 3 x (2 S + 1) samples (less the sections' zero coefficients),
    a forward and a backward pass (kernels.sos_pass, scipy's loop) each started at
    zi times the first sample; zi: sosfilt_zi(sos) (q_filter)."""
    x = np.asarray(x, float)
    col = x.ndim == 1
    x2 = x[:, None] if col else x
    S = sos.shape[0]
    edge = 3 * (2 * S + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum())))
    if x2.shape[0] <= edge:
        raise ValueError(f"The length of the input vector x must be greater than padlen, which is {edge}.")
    ext = np.concatenate((2 * x2[:1] - x2[edge:0:-1], x2, 2 * x2[-1:] - x2[-2:-(edge + 2):-1]), axis=0)
    z3 = zi.reshape(S, 2, 1)

    def run(y):  # one pass, from zi times y's first sample (sosfilt's zi * x_0)
        y = np.array(y, order="C")
        z = np.ascontiguousarray((z3 * y[:1]).transpose(2, 0, 1))
        K.sos_pass(sos, y, z)
        return y

    y = run(ext)
    y = run(y[::-1])[::-1][edge:-edge]
    return y[:, 0] if col else y


def feedforward_excitation(params, plant, theta, w, f_need, *, lead_s=FF_LEAD_S, gain=FF_GAIN,
                           cutoff_hz=FF_CUTOFF_HZ, iterations=FF_ITERATIONS, dt=None):
    """Excitations (nsteps, 2) that make the noise-free muscles deliver the forces
    f_need (nsteps, 2: flexor, extensor, N) along the planned angle theta (rad) and
    speed w (rad/s), sampled at dt (s; default plant.dt).

    The internal model is the muscle model itself without its noise: every unit
    stimulated at its noise-free mean rate (rate mode), its CE and tendon moving
    with the planned l_mtc and its rate.  So force-velocity, the tendon and the
    activation dynamics are all in it: in the steady state of the constant-speed
    phase the excitation is the one that gives F at l_mtc and at the planned muscle
    velocity, and on the ramps it leads the activation.  The inverse is found by
    iterative learning control (Arimoto, Kawamura & Miyazaki 1984; the Q-filtered
    form of Bristow, Tharayil & Alleyne 2006): start from the static inverse
    E(l_mtc, F); run the internal model; add gain x the excitation error (the
    static inverse of the wanted force less that of the force obtained), low-passed
    at cutoff_hz, lead_s earlier; repeat `iterations` times.

    What it cannot remove: a unit is recruited at its minimum rate, so the static
    force jumps at each threshold (0.4 N for the smallest unit, ~9 N at 300 N), and
    a force inside such a step is not held by any steady excitation
    (cocontraction_schedule works around the steps).

    Returns (E, info): info = {"iterations", "residual_force_error_n"} (the largest
    low-passed force error of the internal model with E)."""
    runs, own = runs_for(True)
    try:
        (E,), _, (err,), _ = learn_levels(params, plant, theta, w, [f_need], runs, lead_s=lead_s, gain=gain,
                                          cutoff_hz=cutoff_hz, iterations=iterations, dt=dt)
    finally:
        if own:
            runs.leave()
    return E, {"iterations": iterations, "residual_force_error_n": err}


class Learned(NamedTuple):
    """What learn_levels returns: each level's learned excitations, and what was asked besides."""

    levels: list  # [E (nsteps, 2)]: each level's learned excitations
    forces: list | None  # [the internal model's forces (nsteps, 2) with E] (None without residual)
    residuals: list | None  # [the largest low-passed force error (N)] (None without residual)
    also: list  # the results of the runs handed in with the first round (`also`)


def learn_levels(params, plant, theta, w, f_needs, runs, *, lead_s=FF_LEAD_S, gain=FF_GAIN,
                 cutoff_hz=FF_CUTOFF_HZ, iterations=FF_ITERATIONS, dt=None, residual=True, model=None,
                 targets=None, starts=None, also=()) -> Learned:
    """feedforward_excitation's learning of each of f_needs (its levels) side by side:
    every iteration runs all of them through runs (one compiled call in a batch).
    Without residual, the last run (of the final E, for the residual alone) is not
    made and the forces and residuals are None.  model: the InternalModel of this
    plan at dt, when the caller has one (so its passive run is made once).  targets:
    the static inverse of f_needs (static_excitation), when the caller has it.  starts:
    each level's first excitations (nsteps, 2), instead of the static inverse of its
    forces (the co-contraction schedule's warm start, _schedule).  also: ModelRuns
    that do not depend on this learning, handed in with its first round (the same
    call: one round fewer; Learned.also their results)."""
    dt = plant.dt if dt is None else dt
    # the internal model is noise-free: no common synaptic input either
    if model is None:
        model = InternalModel(params, plant, theta, w, dt)
    table, grid, _ = inverse_table(model.params, plant)
    lm = model.lm
    e_targets = [static_excitation(f, lm, table, grid) for f in f_needs] if targets is None else targets
    Es = [np.array(e, float) for e in (e_targets if starts is None else starts)]
    d = max(1, int(round(lead_s / dt)))
    sos, zi = q_filter(cutoff_hz, dt)
    Fs, also, also_out = None, list(also), []
    for it in range(iterations + 1 if residual else iterations):
        Fs = runs.run([ModelRun(model, E) for E in Es] + (also if it == 0 else []))
        if it == 0 and also:
            Fs, also_out = Fs[:len(Es)], Fs[len(Es):]
        if it == iterations:
            break
        # level by level: all levels side by side, as one (n, 2 x levels) array, held six
        # such temporaries at once (measured: +0.6 kB per plan step, beyond the learning's
        # counted peak, FF_LEARN_BYTES_PER_STEP_LEVEL) to save a few ms of Python per round
        for E, e_target, F in zip(Es, e_targets, Fs):
            dE = zero_phase(sos, zi, e_target - static_excitation(F, lm, table, grid))
            E[:-d] += gain * dE[d:]
            E[-d:] += gain * dE[-1:]
            np.clip(E, 0.0, 100.0, out=E)
    if also and not also_out:  # no round was made
        also_out = runs.run(also)
    if not residual:
        return Learned(Es, None, None, also_out)
    errs = [float(np.abs(zero_phase(sos, zi, f - F)).max()) for f, F in zip(f_needs, Fs)]
    return Learned(Es, Fs, errs, also_out)


# The co-contraction schedule (cocontraction_schedule; docs/model.md#cocontraction-schedule).  The
# levels: FF_CC_LEVELS evenly over +-controller.cocontraction_span_pct of the
# co-contraction (9 over +-10 %: steps of 2.5 %, ~1 N at the default 39 N, finer than
# the ~1.6 N rate-coded range between two recruitment steps there).  A level is chosen
# every FF_CC_SEGMENT_S (a sixth of the 3 s CV window, so the accumulated lag is
# corrected several times within any window, and longer than a switch's force
# transient); a switch ramps the excitations over FF_CC_CROSSFADE_S (about the
# activation's rise) and must leave FF_CC_SWITCH_DEG less lag than staying: the old
# 0.001 N m s converted at the ~5 N m s/rad it was chosen at (0.011 deg), a thirtieth
# of the 0.3 deg a 5 % mean-speed error at 2 deg/s accumulates in 3 s; it only keeps
# the schedule from switching for nothing.
FF_CC_LEVELS = 9
FF_CC_SEGMENT_S = 0.5
FF_CC_CROSSFADE_S = 0.1
FF_CC_SWITCH_DEG = 0.01
# The levels' learning (_schedule; docs/model.md#decision-level-warm-start): the nominal
# level (the middle one, at the plan's own co-contraction) is learned from the static
# inverse for FF_ITERATIONS iterations; every other level starts from its result moved
# by the static inverse's difference between the two levels' forces, E_j = E_nom +
# (E_static,j - E_static,nom), and takes FF_CC_LEVEL_ITERATIONS iterations.  The warm
# start begins at the recruitment steps' error floor; two iterations track the default
# plans open loop as 8 from the static inverse do (within 3.1 % against 3.3 %), one does
# not (the 5 deg/s, 4 N m plan 7.2 % fast).  34 runs of the internal model per plan, not 82.
FF_CC_LEVEL_ITERATIONS = 2


def cocontraction_schedule(params, plant, theta, w, tau, cc, span_pct, dt=None, b_ext=0.0):
    """Excitations (nsteps, 2) for the plan's torque tau (N m) above a co-contraction
    that varies within +-span_pct % of cc (N, scalar or per step), so that the
    internal model's predicted lag of the arm behind the plan stays near zero (plan
    sampled at dt, s; default plant.dt).  b_ext: the joint's damping besides the
    muscles' (N m s/rad, scalar or per step: passive, and the field's).

    Why: a unit is recruited at its minimum rate, so each muscle's force steps at
    every recruitment threshold; near the default co-contraction (39 N) a step
    (~2.4 N) is wider than the rate-coded range between two steps (~1.6 N), and no
    steady excitation gives a force inside one.  With a fixed co-contraction the
    internal model's joint torque errs by up to ~0.03 N m for seconds (0.8 N of
    muscle force), and at 2 deg/s, where the co-contracted muscles' force-velocity
    damping is ~5 N m s/rad, the arm's mean speed over a 3 s window by up to 12 %.
    Moving both muscles' forces together moves each across its own steps, and
    somewhere within +-10 % of the co-contraction both are in range.

    How: learn the excitations (feedforward_excitation) at FF_CC_LEVELS levels of
    co-contraction (the nominal level from the static inverse, the others from the
    nominal level's result: FF_CC_LEVEL_ITERATIONS); then run the internal model once more, and every FF_CC_SEGMENT_S
    choose the level that leaves the least lag at the segment's end (error feedback:
    the rule of a delta-sigma modulator, Inose, Yasuda & Murakami 1962).  The lag is
    the integral of the torque error over the joint's damping B(t) (the muscles'
    force-velocity damping along the nominal level's run,
    kernels.run_muscles_along_damping, plus b_ext): the arm is damping-dominated,
    so a torque error e moves it at e / B.  B is ~5 N m s/rad at rest and ~2 at 5
    deg/s, so an impulse (the integral of e alone, the earlier rule) made during the
    hold was cancelled in motion at a third of the damping and overshot.  Each
    candidate is run over the segment from the run's own state, its crossfade
    (FF_CC_CROSSFADE_S) from the current level included: a level's own run from the
    start mispredicts the segment after a switch by up to 0.6 deg.  The first
    segment is chosen alike, each level starting at its own equilibrium.

    Returns (E, info): info = {"iterations", "cocontraction_level_iterations", "cocontraction_levels",
    "cocontraction_switches", "torque_impulse_error_max_nms" (the largest
    accumulated torque error of the internal model's run), "angle_lag_max_deg" (its
    largest predicted lag)}.  Cost: FF_ITERATIONS runs of the nominal level, 8 x
    FF_CC_LEVEL_ITERATIONS of the others, one run for the damping and 9 candidate runs
    per segment: 34 runs of the internal model
    (each round's runs in one compiled call over the cores: learn_plan's batch)."""
    r_f, r_e = plant.moment_arms_m
    dt = plant.dt if dt is None else dt
    ccs = np.broadcast_to(cc, tau.shape)
    model = InternalModel(params, plant, theta, w, dt)
    factors = 1.0 + span_pct / 100.0 * np.linspace(-1.0, 1.0, FF_CC_LEVELS)

    def torque_error(F, k0=0):  # the internal model's joint torque less the plan's (N m), from step k0; F (..., n, 2)
        return r_f * F[..., 0] - r_e * F[..., 1] - tau[k0:k0 + F.shape[-2]]

    runs, own = runs_for(True)
    try:
        return _schedule(params, plant, theta, w, tau, ccs, factors, dt, b_ext, model, runs, torque_error)
    finally:
        if own:
            runs.leave()


def _schedule(params, plant, theta, w, tau, ccs, factors, dt, b_ext, model, runs, torque_error):
    n = tau.size
    nominal = FF_CC_LEVELS // 2
    # the nominal level learned from the static inverse, then the others warm-started
    # from it (FF_CC_LEVEL_ITERATIONS), side by side: each iteration's runs of every
    # level in one call (runs)
    f_needs = [muscle_forces(plant, tau, fac * ccs) for fac in factors]
    table, grid, _ = inverse_table(model.params, plant)
    static = [static_excitation(f, model.lm, table, grid) for f in f_needs]
    e_nom = learn_levels(params, plant, theta, w, [f_needs[nominal]], runs, dt=dt, residual=False,
                         model=model, targets=[static[nominal]]).levels[0]
    others = [j for j in range(FF_CC_LEVELS) if j != nominal]
    # the joint's damping along the plan (N m s/rad): the muscles' force-velocity
    # damping at the nominal level (the internal model's state) plus b_ext; a torque
    # error e then moves the damping-dominated arm at e / B, so the angle's lag is
    # the integral of e / B, not of e (B is ~5 at rest and ~2 at 5 deg/s).  Its run
    # reads the nominal level alone, so it goes with the other levels' first round
    learned = learn_levels(params, plant, theta, w, [f_needs[j] for j in others], runs, dt=dt, residual=False,
                           model=model, iterations=FF_CC_LEVEL_ITERATIONS, targets=[static[j] for j in others],
                           starts=[np.clip(e_nom + (static[j] - static[nominal]), 0.0, 100.0) for j in others],
                           also=[ModelRun(model, e_nom, damping=True)])
    levels = learned.levels[:nominal] + [e_nom] + learned.levels[nominal:]
    (_, D), = learned.also
    seg = max(1, int(round(FF_CC_SEGMENT_S / dt)))
    xf = max(1, int(round(FF_CC_CROSSFADE_S / dt)))
    starts = np.arange(0, n, seg)
    bj = joint_damping(plant, D) + np.broadcast_to(b_ext, tau.shape)
    if not np.all(np.isfinite(bj)):  # a NaN lag would make every candidate's cost NaN and keep level 0
        raise RuntimeError("the internal model's joint damping is not finite along the plan, so the "
                           "co-contraction schedule cannot weigh its lag (a bug: please report it)")
    E = np.empty((n, 2))
    switch_cost = math.radians(FF_CC_SWITCH_DEG)
    L = np.stack(levels)  # (levels, n, 2)
    J = L.shape[0]
    cur, run, lag, impulse, worst, worst_nms, switches = nominal, None, 0.0, 0.0, 0.0, 0.0, 0
    for s, k0 in enumerate(starts):
        k1 = min(n, k0 + seg)
        # each candidate level run over the segment from the run's own state (its
        # crossfade from the current level included): the lag it would leave; the
        # candidates' runs side by side (one call in a batch), all forks of the run's
        # state (a fresh start at each level's own equilibrium in the first segment)
        C = L[:, k0:k1].copy()
        if s:
            x = min(xf, k1 - k0)
            wgt = ((np.arange(x) + 0.5) / x)[:, None]
            others = np.arange(J) != cur
            C[others, :x] = ((1.0 - wgt) * L[cur, k0:k0 + x] + wgt * L[:, k0:k0 + x])[others]
        out = runs.run([ModelRun(model, C[j], run, k0, fork=True) for j in range(J)])
        F = np.stack([f for f, _ in out])  # (levels, k1 - k0, 2)
        err = torque_error(F, k0)
        acc = lag + np.cumsum(err / bj[k0:k1], axis=1) * dt
        cost = (np.abs(acc[:, -1]) + switch_cost * (others if s else np.zeros(J, bool))).tolist()
        nxt = min(range(J), key=cost.__getitem__)  # the first of the least (ties: the lower level)
        E[k0:k1], run, err, acc = C[nxt], out[nxt][1], err[nxt], acc[nxt]
        switches += s > 0 and nxt != cur
        cur = nxt
        imp = impulse + np.cumsum(err) * dt
        worst = max(worst, float(np.abs(acc).max()))
        worst_nms = max(worst_nms, float(np.abs(imp).max()))
        lag, impulse = float(acc[-1]), float(imp[-1])
    return E, {"iterations": FF_ITERATIONS, "cocontraction_level_iterations": FF_CC_LEVEL_ITERATIONS,
               "cocontraction_levels": FF_CC_LEVELS,
               "cocontraction_switches": switches, "torque_impulse_error_max_nms": worst_nms,
               "angle_lag_max_deg": math.degrees(worst)}


def plan_key(params, plant, theta, w, tau, cc, b_ext=0.0):
    """The key of a learned plan in plant.derived.plans: everything the internal model
    reads (not the ISI noise or the feedback) and the learning's constants (as they
    are when the plan is learned); with the plant's MJCF and the code, the key of its
    file in the disk store (plan_store.disk_key)."""
    import hashlib

    ident = dataclasses.replace(noise_free(params), controller=dataclasses.replace(params.controller, feedback=False))
    h = hashlib.sha256()
    for a in (theta, w, tau, np.broadcast_to(cc, tau.shape), np.broadcast_to(b_ext, tau.shape)):
        h.update(np.ascontiguousarray(a, float).tobytes())
    learning = (FF_LEAD_S, FF_GAIN, FF_CUTOFF_HZ, FF_ITERATIONS, FF_CC_LEVELS, FF_CC_LEVEL_ITERATIONS,
                FF_CC_SEGMENT_S, FF_CC_CROSSFADE_S,
                FF_CC_SWITCH_DEG, FF_LEARN_DT_S)
    return (ident, plant.dt, plant.moment_arms_m, learning, h.hexdigest())


def dynamic_plan(params, plant, theta, w, tau, cc, b_ext=0.0):
    """learn_plan, kept on the plant (plant.derived.plans): the attribution variants,
    the impedance twins and a sweep's repeated cells reuse the feed-forward of the
    same plan (and learn_plans_on_plants, which learns several together, leaves them
    there); and kept on disk (plan_store), so a new process reads it instead of
    learning it again, bit for bit the same."""
    key = plan_key(params, plant, theta, w, tau, cc, b_ext)
    E, info = plant.derived.plans.get(key, lambda: _stored_or_learned(
        plant, key, theta.size, lambda: learn_plan(params, plant, theta, w, tau, cc, b_ext)))
    return E.copy(), dict(info)


def _stored_or_learned(plant, key, nsteps, learn):
    """The plan from the disk store (plan_store), else learn() and store it."""
    dkey = plan_store.disk_key(key, plant)
    got = plan_store.load(dkey, nsteps)
    if got is None:
        got = learn()
        plan_store.save(dkey, *got)
    return got


# a batch of plans learned together (learn_plans_on_plants) holds every level's
# arrays of each at once (~10 (n, 2) arrays of float64 per level) and each plan's
# passive run (learning_bytes: ~3.2 kB per plan step with 9 levels and 60 units);
# plans are batched up to this many steps in all (~320 MB), the rest in further
# batches
FF_BATCH_STEPS = 100_000


def learn_plans(jobs, *, batch: bool = True) -> list:
    """learn_plan of each job (a tuple of learn_plan's arguments: params, plant,
    theta, w, tau, cc[, b_ext]): [(E, info)] in jobs' order.  batch: every plan's
    internal-model runs (each level's, each iteration's, each segment's candidates)
    advance together with the other plans', in one compiled call over the cores per
    round (kernels.run_muscles_along_many); False learns the plans one after
    another, each run in its own call.  The results are the same bit for bit: each
    run's arithmetic is the one it has alone, only the scheduling changes."""
    jobs = [tuple(j) for j in jobs]
    if not batch or len(jobs) <= 1:
        token = getattr(LEARNERS, "runs", None)
        LEARNERS.runs = None if batch else SequentialRuns()
        try:
            return [learn_plan(*j) for j in jobs]
        finally:
            LEARNERS.runs = token
    runs = BatchRuns(learners=len(jobs))  # every learner counted before any starts: no round goes early

    def learn(job):
        LEARNERS.runs = runs
        try:
            return learn_plan(*job)
        finally:
            LEARNERS.runs = None
            runs.leave()

    with ThreadPoolExecutor(max_workers=len(jobs), thread_name_prefix="neuroelbow-ff") as ex:
        return list(ex.map(learn, jobs))


def learn_plans_on_plants(jobs, *, batch: bool = True) -> None:
    """Learn the plans of jobs (learn_plans' jobs) that their plants do not hold yet
    (plant.derived.plans, as dynamic_plan keeps them) and the disk store does not
    (plan_store), together (learn_plans), in batches of at most FF_BATCH_STEPS plan
    steps; a plan given twice is learned once.
    What a sweep, a study's chunk or an attribution calls before building its
    conditions' inputs, so that build_inputs finds every plan learned."""
    todo: dict = {}
    for j in jobs:
        plant = j[1]
        key = plan_key(*j[:6], j[6] if len(j) > 6 else 0.0)
        if key not in plant.derived.plans and (id(plant), key) not in todo:
            dkey = plan_store.disk_key(key, plant)
            got = plan_store.load(dkey, j[2].size)
            if got is not None:
                plant.derived.plans.get(key, lambda g=got: g)
            else:
                todo[(id(plant), key)] = (plant, key, j, dkey)
    items = list(todo.values())
    while items:
        size, group = 0, []
        while items and (not group or size + items[0][2][2].size <= FF_BATCH_STEPS):
            size += items[0][2][2].size
            group.append(items.pop(0))
        for (plant, key, _, dkey), res in zip(group, learn_plans([j for _, _, j, _ in group], batch=batch)):
            plan_store.save(dkey, *res)
            plant.derived.plans.get(key, lambda r=res: r)


# the feed-forward is learned at this step whatever the plant's (and resampled to it),
# so that a run at another time step gets the same plan: the co-contraction schedule's
# choices are discrete, and the internal model's rounding at another step would move
# them (and the arm's mean speed, within the schedule's ~3 % tracking band)
FF_LEARN_DT_S = 1e-3

# The learning's peak memory per plan step (at FF_LEARN_DT_S), what the up-front memory
# check counts (learning_bytes) besides the trials' time series: each level's targets,
# excitations and forces (n, 2) side by side, a batch round's concatenated excitations
# and forces with the previous round's still held, the filtfilt temporaries and the
# internal model's lengths and rates.  Measured before the passive run below was kept
# (peak RSS above the warmed process, NEUROELBOW_CACHE_DIR=off, the default flexion's 9
# levels): 102 / 229 / 406 / 809 MB for plans of 0.10 / 0.20 / 0.40 / 0.80 M steps, 1008
# B per step with no fixed cost (the 0.2 M plan's 1132 B/step: the allocator's mmap
# threshold); with one level (cocontraction_span_pct = 0) 32 / 77 MB for 0.2 / 0.4 M
# steps, 227 B per step: so ~130 B per step shared and ~98 B per level.  Counted with a
# margin of about 30 % (1322 B per step with 9 levels, 298 with one):
FF_LEARN_BYTES_PER_STEP = 170  # the levels' shared arrays
FF_LEARN_BYTES_PER_STEP_LEVEL = 128  # each level's
# and, counted exactly, the plan's passive run (internal_model._passive_tables): its
# units' CE lengths and tendon forces, 2 x 2 muscles x pool.n_units float64 per step
# (1920 B with 60 units).  Measured with it (the default flexion, plans of 0.10 / 0.20
# M steps): 312 / 607 MB, 3044 / 2997 B per step, against 3242 counted.
FF_LEARN_PASSIVE_FLOATS_PER_UNIT = 4
# the plan's own arrays at the plant's step while it is learned (plan_forces: theta,
# w, a, tau, load, cc, b_ext; engine.estimate_run_bytes counts 12 float64 per step for
# a run's plan) and a resampling's copies at another step: float64 per plant step
FF_PLAN_FLOATS_PER_STEP = 17


def learning_levels(params) -> int:
    """The co-contraction levels the dynamic feed-forward learns side by side
    (_learn_plan_at: the schedule's FF_CC_LEVELS where it varies the co-contraction,
    else one)."""
    ctl = params.controller
    varies = ctl.cocontraction_span_pct > 0 and (ctl.cocontraction_pct_mvc > 0 or ctl.cocontraction_load_gain > 0)
    return FF_CC_LEVELS if varies else 1


def learning_steps(nsteps: int, dt: float) -> int:
    """The steps of a plan of nsteps at dt as the feed-forward learns it (at
    FF_LEARN_DT_S, _learn_plan)."""
    if math.isclose(dt, FF_LEARN_DT_S, rel_tol=1e-12):
        return int(nsteps)
    return int(math.floor((int(nsteps) - 1) * dt / FF_LEARN_DT_S + 1e-9)) + 1


def learning_bytes(params, nsteps: int, dt: float) -> int:
    """Peak bytes of learning the feed-forward of a plan of nsteps at dt with
    params.controller (0 for controller.feedforward = "static": nothing is learned),
    the plan's own arrays included; what engine.check_memory weighs against the
    available memory before the learning allocates anything (a run's arrays come after
    the learning's are freed)."""
    if params.controller.feedforward != "dynamic":
        return 0
    per = (FF_LEARN_BYTES_PER_STEP + FF_LEARN_BYTES_PER_STEP_LEVEL * learning_levels(params)
           + 8 * FF_LEARN_PASSIVE_FLOATS_PER_UNIT * params.pool.n_units)
    return int(per * learning_steps(nsteps, dt) + FF_PLAN_FLOATS_PER_STEP * 8 * int(nsteps))


def learn_plan(params, plant, theta, w, tau, cc, b_ext=0.0, *, batch: bool = True):
    """controller.feedforward = "dynamic": each muscle's force (its co-contraction
    plus its share of the plan's torque) turned into excitations by the internal
    model, at FF_LEARN_DT_S: along the co-contraction schedule
    (cocontraction_schedule) where controller.cocontraction_span_pct > 0, else at the
    fixed co-contraction (feedforward_excitation).  Returns ((2, nsteps)
    excitations at plant.dt, info).  batch: the levels' runs advance together, in
    one compiled call over the cores per iteration (and the schedule's candidates
    per segment); False runs them one after another.  The same numbers either way
    (learn_plans: several plans together)."""
    runs, own = runs_for(batch)
    if not own:  # a learner of learn_plans: its batch
        return _learn_plan(params, plant, theta, w, tau, cc, b_ext)
    LEARNERS.runs = runs
    try:
        return _learn_plan(params, plant, theta, w, tau, cc, b_ext)
    finally:
        LEARNERS.runs = None
        runs.leave()


def _learn_plan(params, plant, theta, w, tau, cc, b_ext):
    dt = plant.dt
    if not math.isclose(dt, FF_LEARN_DT_S, rel_tol=1e-12):
        t = np.arange(theta.size) * dt
        t1 = np.arange(int(math.floor(t[-1] / FF_LEARN_DT_S + 1e-9)) + 1) * FF_LEARN_DT_S
        at = lambda x: np.interp(t1, t, np.broadcast_to(x, t.shape))  # noqa: E731
        E1, info = _learn_plan_at(params, plant, at(theta), at(w), at(tau), at(cc), FF_LEARN_DT_S, at(b_ext))
        return np.ascontiguousarray(np.stack([np.interp(t, t1, E1[m]) for m in range(2)])), info
    return _learn_plan_at(params, plant, theta, w, tau, cc, dt, b_ext)


def _learn_plan_at(params, plant, theta, w, tau, cc, dt, b_ext=0.0):
    span = params.controller.cocontraction_span_pct
    if span > 0 and np.any(np.asarray(cc) > 0):
        E, info = cocontraction_schedule(params, plant, theta, w, tau, cc, span, dt=dt, b_ext=b_ext)
    else:
        E, info = feedforward_excitation(params, plant, theta, w, muscle_forces(plant, tau, cc), dt=dt)
    return np.ascontiguousarray(E.T), info
