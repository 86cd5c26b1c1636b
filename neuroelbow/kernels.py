"""Numerics: every equation of the muscle model, under one JIT policy.

Layout: arrays over motor units are (trial x muscle x unit) = (T, M, U); muscle 0
is the flexor, 1 the extensor.  Per-unit constants are (M, U).  Scalar model
constants travel in one float64 vector ``mp`` indexed by the ``P_*`` names below.

Randomness is counter-based: the k-th draw of a unit is a pure function of that
unit's 64-bit key and k (SplitMix64 finaliser, Box-Muller for normals).  A unit's
noise therefore does not depend on the scheduling of threads or on which other
trials share the batch: batched and one-at-a-time runs are bit-identical.  Keys
come from ``numpy.random.SeedSequence`` (see :mod:`neuroelbow.engine`).

The fused loop :func:`simulate` advances the muscles (the units' step
``ccalls.unit_step_c``, a C function of its own) and calls MuJoCo's own ``mj_step``, both
through their C addresses, for every trial, in parallel over trials (one
block of trials per thread, each a GIL-free compiled call), with no Python inside the
1 ms step loop.  Its inputs travel grouped by meaning, as named tuples
(``typing.NamedTuple``; numba types one of arrays and scalars as a struct, so
compiled code reads its fields by name at no cost)::

    simulate(k0, k1, dt, plant: PlantIn, muscles: MuscleIn, state: UnitState,
             control: ControlIn, out: Outputs)

``PlantIn`` where MuJoCo and each trial's MjData live, and the joint's geometry;
``MuscleIn`` the per-unit and scalar muscle constants; ``UnitState`` the units'
state (updated in place); ``ControlIn`` the controller and the resistive field;
``Outputs`` what the loop writes besides the units (record, errors, the
controller's delay lines).  :func:`conform` casts each scalar field of an input
group to its annotated type, so every caller compiles (and caches) one
specialisation.  One rule in numba's parallel kernels: bind every array the prange body
*writes* to a local before the prange (``hist = out.hist``), or write it inside a
called, non-inlined @jit function; numba silently drops writes made through a
named tuple's field inside a parallel loop (numba#5872, numba#7135).

The controller and the resistive field are components: the loop calls
``control_kernels.control_excitations`` (one function per ``CTRL_*`` kind) for the
excitations and ``control_kernels.field_torque_of`` (one function per ``FIELD_*``
kind) for the field's torque; their Python sides are :mod:`neuroelbow.fields` and
the module that plans a controller (:mod:`neuroelbow.flexion_inputs` for
CTRL_MOVEMENT).  How to add a field: docs/design.md#adding-a-resistive-field.  A
control law's constants are ``ControlIn`` fields *with defaults* (so other
controllers, and the isometric runs, need not name them).

Several conditions in one batch (:mod:`neuroelbow.study`): ``ControlIn.batch``
(``BatchIn``) gives each trial its condition, whose plan rows start at ``cond_off`` in
the concatenated plan arrays and run for ``cond_nsteps`` steps, against the field
``field_*`` of its condition; empty (the default) is the one-condition path, unchanged.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import prange

from . import compile_ahead
from .ccalls import call_mj_step, call_unit_step, f64_ptr, unit_step_address, unit_tables
from .params import ModelParams
# the JIT policy and the loop's inputs and constants, re-exported: K.pjit, K.ControlIn, K.P_*, ...
from .jit import *  # noqa: F401,F403
from .kernel_inputs import *  # noqa: F401,F403


# the compiled motor units, re-exported (K.muscles_step_trial, K.force_velocity, ...)
from .muscle_kernels import *  # noqa: E402,F401,F403
# the controllers' and the fields' compiled step functions (K.interp_excitation, K.FIELD_*, ...)
from .control_kernels import *  # noqa: E402,F401,F403
from .control_kernels import control_excitations, field_torque_of  # noqa: E402

# numba's cache checks only this file: the files whose values the compiled code below
# bakes in, by SHA-256 (tests/test_kernels.py keeps it current; updating it changes
# this file, so its cached machine code is rebuilt)
SOURCES_SHA256 = {
    "ccalls.py": "d70425a308ce0fe99fff8f2d40c8e93ef7193d29b89f9f2708e01e24f56af270",
    "jit.py": "d8dafe282fab60b5d33c05295dfaa5c9ef238c23a27e4c426baf21b36985c109",
    "kernel_inputs.py": "419722d3c9593f683ca5dfdab3a9aa40ed756f0890da92d1748c059f91d334dc",
    "muscle_kernels.py": "51d4b075c2d9c58adfd763992567a59da822f5b57dbb98c55f90b71afb3b7804",
    "control_kernels.py": "9bb5fe1b8a5024be0dd937e212200a3d1e6a344cd8db6976c35493429ffac693",
}


# ========================================================================================
# The surface EMG's motor-unit action potentials (docs/model.md#surface-emg)
# ========================================================================================
# the first-order Hermite-Rodriguez MUAP x exp(-x^2), x = (s - W lam) / lam, s the time
# since the unit's discharge: it starts at the discharge and lasts 2 W lam (beyond
# |x| = 3 it is below 0.04 % of its peak); _HR1_PTP its peak-to-peak, 2 exp(-1/2) / sqrt(2),
# divided out so a unit's amplitude is its MUAP's peak-to-peak
MUAP_HALF_WIDTH = 3.0
_HR1_PTP = 2.0 * math.exp(-0.5) / math.sqrt(2.0)


@jit
def add_muaps(i, k0, dt, spk, ts, amp, lam, fs, emg, emg_rect):
    """Trial i's discharges of the last step (spk (T, M, U) uint8, at times ts (s))
    add their units' MUAPs (peak-to-peak amp, time scale lam (s), both (M, U)) to
    emg[i] (M, nbuf) and their rectified MUAPs to emg_rect[i], sampled at fs (Hz)
    from t = k0 dt (the chunk's first step).  The onset is the exact discharge time
    within the step, so the EMG is not quantised to the 1 ms step.  A write beyond
    the buffer (never, when it holds the chunk and one MUAP's length) is dropped."""
    nb = emg.shape[2]
    t0 = k0 * dt
    w = MUAP_HALF_WIDTH
    for m in range(spk.shape[1]):
        for u in range(spk.shape[2]):
            if spk[i, m, u] == 0:
                continue
            lm = lam[m, u]
            a = amp[m, u] / _HR1_PTP
            s0 = (ts[i, m, u] - t0) * fs  # the onset, in samples of the buffer
            j0 = max(int(math.ceil(s0)), 0)
            j1 = min(int(math.floor(s0 + 2.0 * w * lm * fs)), nb - 1)
            dx = 1.0 / (lm * fs)
            # exp(-x^2) along the samples by its recurrence (x steps by dx): g_j+1 = g_j r_j,
            # r_j+1 = r_j exp(-2 dx^2), three exps per MUAP instead of one per sample
            # (rounding: ~1e-14 of the peak over a MUAP's ~80 samples)
            x0 = (j0 - s0) * dx - w
            g = math.exp(-x0 * x0)
            r = math.exp(-dx * (2.0 * x0 + dx))
            c = math.exp(-2.0 * dx * dx)
            for j in range(j0, j1 + 1):
                v = a * (x0 + (j - j0) * dx) * g
                emg[i, m, j] += v
                emg_rect[i, m, j] += abs(v)
                g *= r
                r *= c


# columns of the per-trial address table
A_DATA, A_QPOS, A_QVEL, A_CTRL, A_QFRC_APPLIED, A_SENSOR, A_QFRC_CONSTRAINT, NADDR = range(8)


def simulate(k0, k1, dt, plant, muscles, state, control, out):
    """The closed loop for every trial, steps k0..k1-1 of dt, in parallel over trials.

    plant: PlantIn, muscles: MuscleIn, state: UnitState, control: ControlIn,
    out: Outputs (the named tuples above document each field's shape and unit).

    Each step of each trial: read the joint angle and speed from its MjData; set the
    excitations (control.kind's branch); set l_mtc from the angle; advance the
    2 x U units (their tendon forces at the step's start are the muscle forces);
    write the forces to ctrl (N; the gear is the moment arm) and the resistive
    field to qfrc_applied; call mj_step; record into out.hist (and the units of
    out.det_trial).  A trial with an error code set is skipped; the first bad state
    sets out.err[i] and stops the trial.
    """
    if control.kind == CTRL_CONSTANT and not control.plan.ext.size:
        # constant excitations (the isometric runs): no plan, feedback or inverse model, so
        # numba prunes the movement controller's branches from this specialisation and a
        # cold start of an isometric run compiles only what it runs
        return closed_loop(k0, k1, dt, plant, muscles, state, control.kind, control.e0, None, None, None,
                           control.field, control.batch, out)
    return closed_loop(k0, k1, dt, plant, muscles, state, control.kind, control.e0, control.plan,
                       control.feedback, control.inverse, control.field, control.batch, out)


# closed_loop's blocks per thread (run_blocks): 4 balance a batch's unequal trials to
# within ~1/8 of a thread's share, at ~0.1 ms per block's call
BLOCKS_PER_THREAD = 4


def closed_loop(k0, k1, dt, plant, muscles, state, kind, e0, plan, fb, inv, fld, batch, out):
    """simulate's loop, with ControlIn's groups as arguments of their own.  plan, fb and
    inv None: constant excitations e0 (the branches that test `plan is None` are pruned
    when numba compiles that specialisation, before typing).

    The trials run in parallel as contiguous blocks, BLOCKS_PER_THREAD per thread,
    handed to whichever thread is free (run_blocks), each block one call of the
    compiled, GIL-free closed_loop_block: a batch's trials differ in cost (an
    isometric run's levels in their discharges, and so in their EMG's MUAPs), and one
    block per thread left a thread idle while the other finished the costly levels.  Not a numba parallel loop: its parallel lowering
    compiled the ~100-line body a second time into a gufunc (measured, cold cache:
    9.1 s of the isometric run's 22.7 s for this loop), and each trial's arithmetic is
    the same either way."""
    nt = plant.addrs.shape[0]
    count = out.win_n.shape[0] == nt
    use_emg = out.emg.shape[0] == nt
    nsens = max(plant.s_angle, plant.s_velocity, plant.s_torque) + 1
    use_ci = bool(muscles.mp[P_CI_SD] > 0.0) and state.ci.shape[0] == nt
    unit_addrs, unit_dims = unit_tables(muscles, state)
    args = (k0, k1, dt, plant, muscles, state, kind, e0, plan, fb, inv, fld, batch, out, count, use_emg, use_ci, nsens)
    if compile_ahead.pending():  # a cold cache: a helper compiles the unit kernel (neuroelbow.compile_ahead);
        # meanwhile this compiles the loop, which needs the unit kernel's address only to run
        closed_loop_block.compile(tuple(numba.typeof(a) for a in (np.int64(0), np.int64(nt), *args, 0, unit_addrs,
                                                                   unit_dims)))
        compile_ahead.wait()
    unit_fn = unit_step_address()
    run_blocks(lambda i0, i1: closed_loop_block(i0, i1, *args, unit_fn, unit_addrs, unit_dims),
               nt, per_thread=BLOCKS_PER_THREAD)


@jit
def closed_loop_block(i0, i1, k0, k1, dt, plant, muscles, state, kind, e0, plan, fb, inv, fld, batch, out,
                      count, use_emg, use_ci, nsens, unit_fn, unit_addrs, unit_dims):
    """closed_loop's trials i0..i1-1, one after another (see simulate); the units' step is
    the C function at address unit_fn (unit_step_c) over unit_tables' unit_addrs and
    unit_dims."""
    addrs = plant.addrs
    hist, err, det_trial = out.hist, out.err, out.det_trial
    det_f, det_q, det_s = out.det_f, out.det_q, out.det_s
    buf_th, buf_om = out.buf_angle, out.buf_speed
    win_k, win_n = out.win_k, out.win_n
    emg, emg_rect = out.emg, out.emg_rect
    nm = muscles.rte.shape[0]
    nu = muscles.rte.shape[1]
    ci = state.ci
    for i in range(i0, i1):
        qpos = numba.carray(f64_ptr(addrs[i, A_QPOS]), 1)
        qvel = numba.carray(f64_ptr(addrs[i, A_QVEL]), 1)
        ctrl = numba.carray(f64_ptr(addrs[i, A_CTRL]), 2)
        qfrc = numba.carray(f64_ptr(addrs[i, A_QFRC_APPLIED]), 1)
        sdata = numba.carray(f64_ptr(addrs[i, A_SENSOR]), nsens)
        qcon = numba.carray(f64_ptr(addrs[i, A_QFRC_CONSTRAINT]), 1)
        e = np.empty(nm)
        lm = np.empty(nm)
        vm = np.empty(nm)
        force = np.empty(nm)
        if err[i, E_CODE] != ERR_NONE:
            continue
        # the trial's condition (several in one batch), else the one plan and field
        multi = batch.trial_cond.size > 0
        cnd = batch.trial_cond[i] if multi else 0
        off = batch.cond_off[cnd] if multi else 0
        kend = min(k1, batch.cond_nsteps[cnd]) if multi else k1
        for k in range(k0, kend):
            t = k * dt
            th = qpos[0]
            om = qvel[0]
            lm[0] = plant.lmtc_ref - plant.r_flex * (th - plant.theta_ref)
            lm[1] = plant.lmtc_ref + plant.r_ext * (th - plant.theta_ref)
            # --- the controller (control_kernels: one function per CTRL_* kind) sets e
            if plan is None:
                constant_excitations(i, e0, e)
            else:
                control_excitations(kind, i, k, off, th, om, lm, plant.r_flex, plant.r_ext, e0, plan, fb, inv,
                                    buf_th[i], buf_om[i], e)
            vm[0] = -plant.r_flex * om  # dl_mtc/dt over the step, at the step's joint speed
            vm[1] = plant.r_ext * om
            # the common synaptic input (docs/model.md#decision-common-synaptic-input): e becomes what the units receive
            if use_ci:
                apply_common_input(i, k, e, muscles.keys, ci, muscles.mp)
            call_unit_step(unit_fn, i, t, dt, e, lm, vm, unit_addrs, unit_dims, force)
            if use_emg:  # the surface EMG: this step's discharges add their MUAPs
                add_muaps(i, k0, dt, state.out_s, state.ts, out.emg_amp, out.emg_lam, out.emg_fs, emg, emg_rect)
            # --- the resistive field (control_kernels: one function per FIELD_* kind)
            if multi:
                tres = field_torque_of(batch.field_kind[cnd], batch.field_level[cnd],
                                       batch.field_const[cnd], th, om)
            else:
                tres = field_torque_of(fld.kind, fld.level, fld.const, th, om)
            ctrl[0] = force[0]
            ctrl[1] = force[1]
            qfrc[0] = tres + (plan.ext[off + k] if plan is not None and plan.ext.size else 0.0)
            call_mj_step(plant.mj_step, plant.model, addrs[i, A_DATA])
            hist[i, CH_F_FLEX, k] = force[0]
            hist[i, CH_F_EXT, k] = force[1]
            hist[i, CH_E_FLEX, k] = e[0]  # what the units received, the common input included
            hist[i, CH_E_EXT, k] = e[1]
            hist[i, CH_ANGLE, k] = sdata[plant.s_angle]
            hist[i, CH_VEL, k] = sdata[plant.s_velocity]
            hist[i, CH_TORQUE, k] = sdata[plant.s_torque]
            hist[i, CH_HOLD, k] = -qcon[0]
            hist[i, CH_RESIST, k] = tres
            if i == det_trial:
                for m in range(nm):
                    for u in range(nu):
                        det_f[k, m, u] = state.out_f[i, m, u]
                        det_q[k, m, u] = state.out_q[i, m, u]
                        det_s[k, m, u] = state.out_s[i, m, u]
            if count and win_k[i, 0] <= k < win_k[i, 1]:
                for m in range(nm):
                    for u in range(nu):
                        win_n[i, m, u] += state.out_s[i, m, u]
            # numerical guards: stop this trial at the first bad state
            s = force[0] + force[1] + qpos[0] + qvel[0]
            # MuJoCo's Euler step ends with qpos += dt * qvel (the new qvel); a step
            # that breaks this identity was not integrated: MuJoCo reset the data
            # (as it does on a bad acceleration, mjWARN_BADQACC)
            jump = qpos[0] - (th + dt * qvel[0])
            if math.isfinite(s) and abs(jump) > 1e-9 * (1.0 + abs(th)):
                err[i, E_CODE] = ERR_RESET
                err[i, E_STEP] = k
                err[i, E_VALUE] = th
                break
            if not math.isfinite(s):
                err[i, E_CODE] = ERR_NONFINITE
                err[i, E_STEP] = k
                err[i, E_VALUE] = s
                break
            if qpos[0] < plant.q_lo or qpos[0] > plant.q_hi:
                err[i, E_CODE] = ERR_RANGE
                err[i, E_STEP] = k
                err[i, E_VALUE] = qpos[0]
                break


simulate.dispatcher = closed_loop_block


# ========================================================================================
# Static equilibrium (initial state, and the controller's inverse model)
# ========================================================================================
@jit
def _equilibrium_residual(lce, lmtc, gamma, fmax, kse, mp):
    lse = lmtc - lce - mp[P_SLACK]
    fse = kse * lse * lse if lse > 0.0 else 0.0
    return fse - active_state(gamma, lce, mp) * fmax * force_length(lce, mp)


@jit
def _equilibrium_lce_block(i0, i1, lmtc, gamma, fmax, kse, mp, out):
    for i in range(i0, i1):
        hi = lmtc[i] - mp[P_SLACK]
        lo = hi - 2.0 * math.sqrt(fmax[i] / kse[i]) - 1e-9
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid == lo or mid == hi:
                break
            if _equilibrium_residual(mid, lmtc[i], gamma[i], fmax[i], kse[i], mp) > 0.0:
                lo = mid
            else:
                hi = mid
        out[i] = 0.5 * (lo + hi)


def equilibrium_lce(lmtc, gamma, fmax, kse, mp, out):
    """CE length (m) at which a unit with Ca2+ concentration gamma is in static
    equilibrium (F_se = q Fmax F_isom, so dlce/dt = 0), by bisection to machine
    precision, into out.  All arguments flat arrays of one length (fmax, kse per unit).

    The residual F_se - q Fmax F_isom is negative at lce = l_mtc - lse_slack (slack
    tendon) and positive where the tendon is stretched by more than Fmax can hold,
    so a root lies between.  The elements run as blocks, one per thread (run_blocks:
    a serial compiled loop, which compiles in a fifth of a numba parallel loop's time;
    each element's root is its own, whatever the blocks)."""
    run_blocks(lambda i0, i1: _equilibrium_lce_block(i0, i1, lmtc, gamma, fmax, kse, mp, out), lmtc.shape[0])


def static_force(excitation, lmtc, params: ModelParams, constants: MuscleConstants | None = None) -> np.ndarray:
    """Noise-free static muscle force (N): every recruited unit held at its mean
    stimulation nFR = FR/FR_max/2 and in equilibrium.  excitation and lmtc broadcast;
    returns their broadcast shape.  The movement controller's internal model.
    constants: one muscle's constants without a step (muscle_constants(params, None,
    1); engine.plant_constants(..., 1, static=True)) when the caller holds them."""
    from .pool import firing_rate

    e, lm = np.broadcast_arrays(np.asarray(excitation, float), np.asarray(lmtc, float))
    rte, fmax, kse, mp = constants if constants is not None else muscle_constants(params, None, 1)
    rte, fmax, kse = rte[0], fmax[0], kse[0]
    nu = rte.size
    # each distinct (length, unit, Ca2+) is solved once: a unit below its threshold, or at
    # its maximum rate, has one Ca2+ at every excitation, so over the inverse table's grid
    # ~4x fewer bisections; every element gets the root of exactly its own inputs
    evals, ecode = np.unique(e.ravel(), return_inverse=True)
    lvals, lcode = np.unique(lm.ravel(), return_inverse=True)
    fr = firing_rate(evals[:, None], rte, params.pool)
    gtab = params.muscle.c_mol_l * 0.5 * fr / params.pool.max_rate_pps  # (excitations, units)
    gcode = np.empty(gtab.shape, np.int64)
    for u in range(nu):
        gcode[:, u] = np.unique(gtab[:, u], return_inverse=True)[1]
    key = ((lcode[:, None] * nu + np.arange(nu)) * evals.size + gcode[ecode]).ravel()
    span = lvals.size * nu * evals.size
    if span <= 4 * key.size:  # a dense table of the keys: no sort
        seen = np.zeros(span, bool)
        seen[key] = True
        inv = (np.cumsum(seen) - 1)[key]
    else:
        inv = np.unique(key, return_inverse=True)[1].ravel()
    pick = np.empty(int(inv.max()) + 1 if inv.size else 0, np.int64)
    pick[inv] = np.arange(inv.size)  # any element of a key: they share its inputs
    point, unit = np.divmod(pick, nu)
    root = np.empty(pick.size)
    equilibrium_lce(lm.ravel()[point].copy(), gtab[ecode[point], unit].copy(), fmax[unit].copy(),
                    kse[unit].copy(), mp, root)
    shape = e.shape + (nu,)
    lce = root[inv].reshape(shape)
    lse = np.maximum(lm[..., None] - lce - params.muscle.lse_slack_m, 0.0)
    return (kse * lse * lse).sum(axis=-1)


@jit
def first_uniforms(keys, out):
    """Phase draw 0 of each stream (flat uint64 keys): the first-discharge phases (a
    hash each: serial, microseconds for a run's streams)."""
    for i in range(keys.shape[0]):
        out[i] = phase_uniform(keys[i], np.uint64(0))


@jit
def sos_pass(sos, x, z):
    """scipy.signal.sosfilt's loop, in place: each column of x (n, C) through the
    second-order sections sos (S, 6; a0 = 1) in direct form II transposed, one
    sample after another, from the states z (C, S, 2) (updated).  The same
    operations in the same order as scipy's, so the same numbers
    (feedforward.zero_phase, which the feed-forward's Q filter uses)."""
    for i in range(x.shape[1]):
        for n in range(x.shape[0]):
            x_cur = x[n, i]
            for s in range(sos.shape[0]):
                x_new = sos[s, 0] * x_cur + z[i, s, 0]
                z[i, s, 0] = sos[s, 1] * x_cur - sos[s, 4] * x_new + z[i, s, 1]
                z[i, s, 1] = sos[s, 2] * x_cur - sos[s, 5] * x_new
                x_cur = x_new
            x[n, i] = x_cur


# ========================================================================================
# The controller's internal model: many runs in one parallel call
# ========================================================================================
@ijit
def muscles_step_tabled(i, m, t, dt, em, lm, vm, mus, st, passive_l, passive_f, k, na, smin):
    """muscles_step_trial for muscle m of trial i of a rate-mode run (the controller's
    internal model), its units from na on taken along the plan's passive run; em,
    lm (m), vm (m/s): the muscle's excitation, musculotendon length and its rate
    over the step.  Returns (the muscle's force (N), the new na).

    In rate mode a unit below its threshold (E < RTE) is not stimulated (nFR = 0),
    so a unit that is in the passive run's state (gamma 0, its CE length the passive
    run's) and stays below its threshold moves exactly as it does in the passive run
    (every excitation 0; internal_model._passive_tables): passive_l[k] and
    passive_f[k] (M, U) are that run's CE lengths (m) and tendon forces (N) at this
    step's start.  smin (M, U): each muscle's suffix minima of RTE; the units from
    na on all have RTE above every E so far and are not stepped: their forces are
    read from passive_f, in unit order in the muscle's sum, and a unit that leaves
    takes the passive run's state at this step (gamma +0: a -0 the run may start
    with steps to the same numbers).  finish_tabled writes the others' state after
    the run's last step.  With na = U (no unit taken along) it is
    muscles_step_trial's rate-mode step.  The results are muscles_step_trial's bit
    for bit (the muscles of a rate-mode step are independent of each other); the
    cost falls with the units not recruited (about 60 % of them in the default
    flexion's learning)."""
    rte, fmax, kse, mp = mus.rte, mus.fmax, mus.kse, mus.mp
    nu = rte.shape[1]
    while na < nu and smin[m, na] <= em:  # unit na leaves the passive run, in its state at this step
        st.l[i, m, na] = passive_l[k, m, na]
        st.g[i, m, na] = 0.0
        na += 1
    rate_units(na, em, rte, st, i, m, mp[P_GAIN], mp[P_MFR], mp[P_FRMAX], t + dt, mp[P_STIM] == STIM_PULSE)
    contract_units(na, dt, lm, vm, st, fmax, kse, i, m, mp)
    total = 0.0
    for u in range(na):
        total += st.out_f[i, m, u]
    for u in range(na, nu):
        total += passive_f[k, m, u]
    return total, na


@jit
def finish_tabled(i, m, mus, st, passive_l, passive_f, k_end, na):
    """The state of muscle m's units of trial i still on the passive run (from na on)
    after a tabled run whose last step read row k_end - 1 of the passive run: what
    muscles_step_trial would have left there (gamma 0, so the active state is that
    of gamma 0 at the last step's CE length)."""
    mp = mus.mp
    pulse = mp[P_STIM] == STIM_PULSE
    for u in range(na, mus.rte.shape[1]):
        st.out_q[i, m, u] = active_state(0.0, passive_l[k_end - 1, m, u], mp)
        st.out_f[i, m, u] = passive_f[k_end - 1, m, u]
        st.l[i, m, u] = passive_l[k_end, m, u]
        st.g[i, m, u] = 0.0
        st.n[i, m, u] = 0.0
        st.tn[i, m, u] = np.inf
        st.out_s[i, m, u] = 0
        if pulse:
            st.out_j[i, m, u] = 0.0


# a run of the internal model's batch (run_muscles_along_many) and its plan's passive
# run (every excitation 0; internal_model._passive_tables): read (muscles_step_tabled)
# or this run is it and records it
PASSIVE_READ = 1
PASSIVE_RECORD = 2


@jit
def _along_one(r, m, dt, e, lmtc, vmtc, e0, l0, nsteps, d0, pmode, p0, mus, st, force, damping, passive_l,
               passive_f, smin):
    """Muscle m of run r of run_muscles_along_many: trial r of mus/st for nsteps
    steps, the inputs from row e0 of e and row l0 of lmtc / vmtc, the forces to
    column e0 of force[m], and (d0 >= 0) the damping to column d0 of damping[m].
    Step k's arithmetic is that of run_muscles_along (and, with damping,
    run_muscles_along_damping) at its step k: a rate-mode muscle's step reads
    nothing of the other muscle's.  Row p0 of passive_l / passive_f is the run's
    first step in its plan's passive run: under pmode PASSIVE_RECORD this run is
    the passive run and writes them (CE lengths and tendon forces at each step's
    start, the lengths also after the last step), stepping every unit; under
    PASSIVE_READ the units that are in that run's state at the first step and stay
    below their thresholds are taken along it (muscles_step_tabled: the same
    numbers, fewer operations)."""
    nu = mus.rte.shape[1]
    record = pmode == PASSIVE_RECORD
    na = nu
    if not record and nsteps > 0:  # the units from na on are in the passive run's state
        while (na > 0 and st.l[r, m, na - 1] == passive_l[p0, m, na - 1] and st.g[r, m, na - 1] == 0.0
               and st.out_j[r, m, na - 1] == 0.0):
            na -= 1
    for k in range(nsteps):
        lm = lmtc[l0 + k, m]
        if d0 >= 0:
            damping[m, d0 + k] = tabled_damping(r, m, lm, mus, st, passive_l, p0 + k, na)
        if record:
            for u in range(nu):
                passive_l[p0 + k, m, u] = st.l[r, m, u]
        force[m, e0 + k], na = muscles_step_tabled(r, m, k * dt, dt, e[e0 + k, m], lm, vmtc[l0 + k, m], mus, st,
                                                   passive_l, passive_f, p0 + k, na, smin)
        if record:
            for u in range(nu):
                passive_f[p0 + k, m, u] = st.out_f[r, m, u]
    if record:
        for u in range(nu):
            passive_l[p0 + nsteps, m, u] = st.l[r, m, u]
    elif nsteps > 0:
        finish_tabled(r, m, mus, st, passive_l, passive_f, p0 + nsteps, na)


@jit
def _along_block(q0, q1, parts, dt, e, lmtc, vmtc, runs, mus, st, force, damping, passive_l, passive_f, smin):
    """Parts parts[q0:q1] (run, muscle) of run_muscles_along_many, one after another (one GIL-free call)."""
    for q in range(q0, q1):
        r, m = parts[q, 0], parts[q, 1]
        _along_one(r, m, dt, e, lmtc, vmtc, runs[r, 0], runs[r, 1], runs[r, 2], runs[r, 3], runs[r, 4], runs[r, 5],
                   mus, st, force, damping, passive_l, passive_f, smin)


# run_muscles_along_many's least steps per block: a block is one compiled call, whose
# dispatch from Python (~30 us: its ~25 arrays unboxed) is then ~1/30 of its work
ALONG_BLOCK_STEPS = 2000


def run_muscles_along_many(dt, e, lmtc, vmtc, runs, mus, st, force, damping, passive_l, passive_f, smin):
    """Many runs of the controller's internal model (run_muscles_along) in one call:
    run r is trial r of mus / st (the state, updated in place), its row runs[r] =
    (first row of its excitations e (rows, M), first row of its lmtc / vmtc (rows,
    M), its number of steps, first column of its damping in damping (M, cols) or -1
    for none, its PASSIVE_* mode, the row of its first step in passive_l /
    passive_f); its forces go to force (M, rows) from column runs[r, 0].
    passive_l, passive_f (rows, M, U): the plans' passive runs' CE lengths and
    tendon forces (internal_model._passive_tables); smin (M, U): each muscle's
    suffix minima of its thresholds (_along_one).  The runs are independent, and so
    are a rate-mode run's muscles: each (run, muscle) is a part, the first muscle's
    parts before the second's (so a run's two halves seldom run at once), each
    muscle's the longest first, and consecutive parts of ALONG_BLOCK_STEPS steps or
    more in all are a block of run_blocks, handed to whichever thread is free; each run's
    arithmetic is the one it has alone and only the scheduling differs (feedforward's
    batch learning), and the outputs are per muscle (force[m], damping[m]) so that two
    threads never write one cache line step after step.  Threads calling a compiled
    loop rather than a parallel (prange) kernel: numba's parallel lowering took 7 s
    of a cold compile."""
    order = np.argsort(-runs[:, 2], kind="stable").astype(np.int64)
    M = e.shape[1]
    parts = np.stack([np.tile(order, M), np.repeat(np.arange(M, dtype=np.int64), order.shape[0])], axis=1)
    # the blocks: consecutive parts of at least ALONG_BLOCK_STEPS steps together (a
    # schedule's candidate round is 18 parts of 500 steps), the longer parts one each
    steps = runs[parts[:, 0], 2]
    ends = np.flatnonzero(np.diff(np.cumsum(steps) // ALONG_BLOCK_STEPS, prepend=0)) + 1
    bounds = np.unique(np.concatenate([[0], ends, [parts.shape[0]]])).astype(np.int64)
    nb = bounds.size - 1
    run_blocks(lambda b0, b1: _along_block(bounds[b0], bounds[b1], parts, dt, e, lmtc, vmtc, runs, mus, st, force,
                                           damping, passive_l, passive_f, smin), nb, per_thread=max(1, nb))
