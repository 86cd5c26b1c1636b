"""The compiled loop's inputs and constants: the indices of the constant vector mp (P_*),
the output channels (CH_*), the controller and field kinds, the error codes, pack_params
and unit_constants, and the input groups (PlantIn, MuscleIn, UnitState, ControlIn,
Outputs) with conform.

The compiled kernels (neuroelbow.kernels) read these constants as compile-time values,
and numba's cache checks only the file that defines a cached function: a change here
would leave kernels.py's cached machine code built on the old values.  So kernels.py
records this file's SHA-256 (KERNEL_INPUTS_SHA256) and tests/test_kernels.py fails until
it is updated, which changes kernels.py and so invalidates its cache."""

from __future__ import annotations

import functools
import math
import typing
from typing import NamedTuple

import numpy as np

from .params import ModelParams
from .pool import peak_forces, pulse_area_gains, recruitment_thresholds, tendon_stiffness


# --- indices into the constant vector mp -------------------------------------------------
(P_C, P_TAU_ACT, P_TAU_REL, P_Q0, P_G, P_LAM, P_SLACK, P_LOPT, P_W, P_AREL, P_BREL,
 P_FECC, P_SIGMA, P_FLIN, P_GAIN, P_MFR, P_FRMAX, P_CV, P_REFR) = range(19)
# the common synaptic input (its SD as a fraction of E, the low-pass filter's
# biquad coefficients normalised to unit output variance, the correlation between
# the muscles, the excitation's upper bound) and the drive-dependent ISI CV
(P_CI_SD, P_CI_B0, P_CI_B1, P_CI_B2, P_CI_A1, P_CI_A2, P_CI_RHO, P_EMAX,
 P_CV_MODEL, P_CV_FLOOR, P_CV_EXCESS, P_CV_DECAY) = range(19, 31)
# the resting units' floor (muscle.resting_active_state, docs/model.md#resting-active-state): a unit
# whose active state is at or below mp[P_QREST] holds no force and its CE follows
# l_mtc with the tendon at its slack length; -1 (never: q >= q0 > 0) for "q0", the paper
(P_QREST,) = range(31, 32)
# the stimulation rule (pool.stimulation, docs/model.md#stimulation-pulse): its code
# (STIM_*) and, for "pulse", the rise of gamma at each discharge (mol/l; 0 for "interval")
# before pool.pulse_area's factor, and that factor tabulated on PULSE_GAIN_POINTS evenly
# spaced drives E - RTE from 0 (P_PULSE_DSTEP apart, units of E; held beyond the last)
PULSE_GAIN_POINTS = 33
(P_STIM, P_PULSE_JUMP, P_PULSE_DSTEP, P_PULSE_GAIN) = range(32, 36)
NPARAM = P_PULSE_GAIN + PULSE_GAIN_POINTS
QREST_OFF = -1.0
# "zero": q = (rho gamma)^3 / (1 + (rho gamma)^3); below 1e-9 (gamma < ~2e-8 mol/l, a
# silent unit ~1.2 s after its last discharge, or never recruited: q = 0) the unit is
# force-free.  What the floor leaves out: a force of at most ~1.5e-9 Fmax F_isom, and
# the linear eccentric tangent's q-independent viscosity (~0.003 Fmax N per m/s)
QREST_ZERO = 1e-9
RESTING_ACTIVE_STATES = ("q0", "zero")
CV_CONSTANT, CV_MORITZ2005 = 0, 1  # values of mp[P_CV_MODEL]
CV_MODELS = {"constant": CV_CONSTANT, "moritz2005": CV_MORITZ2005}
STIM_INTERVAL, STIM_PULSE = 0, 1  # values of mp[P_STIM]
STIMULATIONS = {"interval": STIM_INTERVAL, "pulse": STIM_PULSE}
E_MAX = 100.0  # the excitation's bound: E = 100 is the maximal voluntary drive (isometric.MVC_EXCITATION)

# --- output channels of simulate() ------------------------------------------------------
(CH_F_FLEX, CH_F_EXT, CH_E_FLEX, CH_E_EXT, CH_ANGLE, CH_VEL, CH_TORQUE, CH_HOLD,
 CH_RESIST, NCHANNEL) = range(10)
CHANNELS = ("flexor_force_n", "extensor_force_n", "flexor_excitation", "extensor_excitation",
            "angle_rad", "velocity_rad_s", "joint_torque_nm", "holding_torque_nm",
            "resistive_torque_nm")

# --- controller kinds and field kinds: defined beside their compiled functions ----------
from .control_kernels import (CTRL_CONSTANT, CTRL_KINDS, CTRL_MOVEMENT, FIELD_COULOMB,  # noqa: E402,F401
                              FIELD_ELASTIC, FIELD_KINDS, FIELD_LOAD, FIELD_NONE, FIELD_VISCOUS)

# --- error codes reported by simulate(), and the columns of its error table -------------
ERR_NONE, ERR_NONFINITE, ERR_RANGE, ERR_RESET = 0, 1, 2, 3
E_CODE, E_STEP, E_VALUE, NERR = range(4)  # err[i]: code, step it happened at, offending value


@functools.lru_cache(maxsize=16)
def common_input_filter(cutoff_hz: float, dt: float):
    """(b, a): the common input's low-pass filter, a 2nd-order Butterworth
    (scipy.signal.butter, bilinear transform at the step dt), with b scaled so that
    unit-variance white noise in gives unit variance out (the impulse response's
    energy, summed over 200 time constants of the cutoff, is 1).  Read-only arrays.

    Designed once per (cutoff, dt) per process (lru_cache), not at every
    build_state: the energy's dot product of ~10^4 samples is a multi-threaded
    OpenBLAS call, and OpenBLAS's threads then spin-wait for a while, taking a core
    from the next parallel kernel on a 2-core machine.  Designed per run, that spin
    was what bench (b') measured as the common input's 2-thread cost (+7-20 %; +1 %
    without it)."""
    from scipy import signal

    b, a = signal.butter(2, cutoff_hz, btype="low", fs=1.0 / dt)
    n = int(math.ceil(200.0 / (2.0 * math.pi * cutoff_hz * dt)))
    imp = np.zeros(n)
    imp[0] = 1.0
    h = signal.lfilter(b, a, imp)
    b = b / math.sqrt(float(np.dot(h, h)))
    b.flags.writeable = False
    a.flags.writeable = False
    return b, a


def pack_params(params: ModelParams, dt: float | None = None) -> np.ndarray:
    """The constant vector mp, shape (NPARAM,).  dt (s): the step, needed to design
    the common input's filter; without it (the noise-free static relations) the
    common input is left off (P_CI_SD = 0)."""
    m, p = params.muscle, params.pool
    mp = np.zeros(NPARAM)
    mp[P_C], mp[P_TAU_ACT], mp[P_TAU_REL], mp[P_Q0] = m.c_mol_l, m.tau_act_s, m.tau_rel_s, m.q0
    mp[P_QREST] = QREST_OFF
    if m.resting_active_state == "zero":  # no resting floor: q0 out of eq. 2, silent units force-free
        mp[P_Q0], mp[P_QREST] = 0.0, QREST_ZERO
    mp[P_G], mp[P_LAM], mp[P_SLACK], mp[P_LOPT] = m.G_l_mol, m.lam, m.lse_slack_m, m.lce_opt_m
    mp[P_W], mp[P_AREL], mp[P_BREL] = m.width, m.a_rel, m.b_rel_per_s
    mp[P_FECC], mp[P_SIGMA], mp[P_FLIN] = m.f_ecc, m.sigma, m.f_lin_frac
    mp[P_GAIN], mp[P_MFR], mp[P_FRMAX] = p.rate_gain_pps, p.min_rate_pps, p.max_rate_pps
    mp[P_CV], mp[P_REFR] = p.isi_cv, p.refractory_s
    mp[P_EMAX] = E_MAX
    mp[P_CV_MODEL] = CV_MODELS[p.isi_cv_model]
    mp[P_CV_FLOOR], mp[P_CV_EXCESS], mp[P_CV_DECAY] = p.isi_cv_floor, p.isi_cv_excess, p.isi_cv_decay_e
    mp[P_STIM] = STIMULATIONS[p.stimulation]
    mp[P_PULSE_DSTEP] = 1.0
    mp[P_PULSE_GAIN:] = 1.0
    if p.stimulation == "pulse":
        mp[P_PULSE_JUMP] = pulse_jump_mol_l(params)
        if p.pulse_area == "matched" and dt is not None:  # (without a step no discharge is simulated)
            drives = pulse_gain_drives(p)
            mp[P_PULSE_DSTEP] = drives[1] - drives[0]
            mp[P_PULSE_GAIN:] = pulse_area_gains(p, m, dt, drives)
    if p.common_input_sd > 0.0 and dt is not None:
        b, a = common_input_filter(p.common_input_cutoff_hz, dt)
        mp[P_CI_SD], mp[P_CI_RHO] = p.common_input_sd, p.common_input_correlation
        mp[P_CI_B0], mp[P_CI_B1], mp[P_CI_B2] = b
        mp[P_CI_A1], mp[P_CI_A2] = a[1], a[2]
    return mp


class MuscleConstants(NamedTuple):
    """What the muscles' compiled code takes that the parameters (and the step) fix:
    built once per (parameters, step, muscles) by muscle_constants and kept on the
    plant a Model builds (engine.plant_constants, plant.derived.muscles)."""

    rte: np.ndarray  # (M, U) recruitment thresholds (excitation)
    fmax: np.ndarray  # (M, U) peak forces (N)
    kse: np.ndarray  # (M, U) tendon stiffness (N/m^2)
    mp: np.ndarray  # (NPARAM,) the scalar constants (pack_params), the common input's filter included


def muscle_constants(params: ModelParams, dt: float | None = None, n_muscles: int = 2) -> MuscleConstants:
    """The muscles' constants (unit_constants and pack_params) for a step dt (s; None:
    the noise-free static relations, without the common input's filter)."""
    return MuscleConstants(*unit_constants(params, n_muscles), pack_params(params, dt))


def pulse_jump_mol_l(params: ModelParams) -> float:
    """The rise of a unit's Ca2+ concentration gamma at each discharge under
    pool.stimulation = "pulse" (mol/l; docs/model.md#stimulation-pulse):
    c / (2 FR_max tau_rel), a stimulation pulse of area (tau_act / tau_rel) / (2 FR_max)
    nFR s, brief against tau_act, through the rising branch of eq. 1, so that gamma's
    mean at any discharge train is the interval rule's c FR / (2 FR_max)."""
    return params.muscle.c_mol_l / (2.0 * params.pool.max_rate_pps * params.muscle.tau_rel_s)


def pulse_gain_drives(pool) -> np.ndarray:
    """The drives E - RTE (units of E) at which pool.pulse_area = "matched" tabulates its
    factor (PULSE_GAIN_POINTS, evenly from 0): up to where the rate saturates at FR_max
    and, under isi_cv_model "moritz2005", the CV's excess has fallen to e^-8 (3e-4) of
    itself, at most E_MAX; beyond the last the factor is held."""
    hi = (pool.max_rate_pps - pool.min_rate_pps) / pool.rate_gain_pps
    if pool.isi_cv_model == "moritz2005":
        hi = max(hi, 8.0 * pool.isi_cv_decay_e)
    return np.linspace(0.0, min(max(hi, 1e-6), E_MAX), PULSE_GAIN_POINTS)


def unit_constants(params: ModelParams, n_muscles: int = 2):
    """(rte, fmax, kse), each shape (M, U): both muscles share the pool (an equivalent pair)."""
    rte = recruitment_thresholds(params.pool)
    fmax = peak_forces(params.pool)
    kse = tendon_stiffness(fmax, params.muscle)
    tile = lambda a: np.ascontiguousarray(np.broadcast_to(a, (n_muscles, a.size)))
    return tile(rte), tile(fmax), tile(kse)


# ========================================================================================
# The compiled loop's inputs, grouped by meaning (see the module docstring)
# ========================================================================================
class PlantIn(NamedTuple):
    """The plant as simulate() sees it (built by engine.run from a plant.Plant)."""

    mj_step: int  # address of MuJoCo's mj_step (Plant.mj_step_address)
    model: int  # address of the mjModel
    addrs: np.ndarray  # (T, NADDR) int64: each trial's MjData and its buffers, columns A_*
    s_angle: int  # sensordata offsets of the joint angle (rad),
    s_velocity: int  # its velocity (rad/s)
    s_torque: int  # and the joint torque (N m)
    r_flex: float  # flexor moment arm (m)
    r_ext: float  # extensor moment arm (m)
    theta_ref: float  # joint angle (rad) at which both l_mtc = lmtc_ref
    lmtc_ref: float  # musculotendon length (m) at theta_ref
    q_lo: float  # range guard (rad): a trial whose angle leaves [q_lo, q_hi] is stopped
    q_hi: float


class MuscleIn(NamedTuple):
    """The muscles' constants: per unit (unit_constants) and scalar (pack_params)."""

    rte: np.ndarray  # (M, U) recruitment thresholds (excitation)
    fmax: np.ndarray  # (M, U) peak forces (N)
    kse: np.ndarray  # (M, U) tendon stiffness (N/m^2)
    keys: np.ndarray  # (T, M, U) uint64 random-stream keys
    mp: np.ndarray  # (NPARAM,) scalar constants, indexed by P_*
    isi_cv: np.ndarray  # (M,) each muscle's ISI CV (pool.isi_cv, or 0 to silence one muscle's noise)
    rate_mode: np.ndarray  # (M,) uint8: 1 = no discharges, each unit held at its mean stimulation


_NO_CI = np.zeros((0, 2, 2))  # UnitState.ci when the common input is off (never touched)
_NO_TS = np.zeros((0, 0, 0))  # UnitState.ts when discharge times are not recorded (never touched)


class UnitState(NamedTuple):
    """Per-unit state, each (T, M, U), updated in place: the first five carry over
    from step to step, out_* are what the last step produced.  ci (T, M, 2): each
    muscle's common-input filter state (two biquad registers); only read and
    written when mp[P_CI_SD] > 0 (engine.build_state always allocates it)."""

    g: np.ndarray  # Ca2+ concentration gamma (mol/l)
    l: np.ndarray  # CE length lce (m)
    n: np.ndarray  # held normalised firing rate nFR
    tn: np.ndarray  # next discharge time (s); inf = not recruited
    c: np.ndarray  # uint64 draw counter of the unit's stream
    out_f: np.ndarray  # tendon force (N)
    out_q: np.ndarray  # active state q
    out_s: np.ndarray  # uint8: the discharges in the step (0 or 1 while dt < pool.refractory_s)
    # the rise of gamma (mol/l) the step's discharges give after its Euler step: written
    # by the step's discharge pass under pool.stimulation "pulse", 0 under "interval"
    out_j: np.ndarray
    ci: np.ndarray = _NO_CI  # (T, M, 2) common-input filter state
    # (T, M, U) the time (s) of the unit's discharge within the last step, where out_s
    # is 1 (the surface EMG's MUAPs start there: neuroelbow.emg); recorded only when
    # its first axis has the trials' size (engine.build_state allocates it)
    ts: np.ndarray = _NO_TS


# placeholders of ControlIn's arrays for controllers that do not use them (never
# written; writable, so they type like the arrays they stand for: one specialisation)
_NO_E0 = np.zeros((1, 2))
_NO_PLAN = np.zeros(0)
_NO_TABLE = np.zeros((2, 2))
_NO_PLAN_M = np.zeros((2, 0))
_NO_INDEX = np.zeros(0, dtype=np.int64)


class PlanIn(NamedTuple):
    """CTRL_MOVEMENT's plan (neuroelbow.flexion_inputs), sampled at t = k dt, k = 0..nsteps-1
    (several conditions: their plans concatenated, see BatchIn)."""

    angle: np.ndarray = _NO_PLAN  # planned angle (rad)
    speed: np.ndarray = _NO_PLAN  # planned speed (rad/s)
    torque: np.ndarray = _NO_PLAN  # feed-forward torque (N m)
    ext: np.ndarray = _NO_PLAN  # external torque on the joint (N m), e.g. an impedance probe; empty = none
    f_cc: float = 0.0  # co-contraction force of each muscle (N)
    cc: np.ndarray = _NO_PLAN  # per step, replacing f_cc where given (co-contraction rising with load)
    gain: np.ndarray = _NO_PLAN  # per step, a factor on kp and kd where given (gains scaling with activation)
    # the feed-forward excitation (M, nsteps) that makes the noise-free muscles deliver
    # the plan's forces along the planned kinematics (feedforward.feedforward_excitation);
    # empty = the static inverse at the current length.  Feedback adds the difference
    # the inverse table gives between the plan's force and plan + feedback
    e: np.ndarray = _NO_PLAN_M


class FeedbackIn(NamedTuple):
    """CTRL_MOVEMENT's delayed PD feedback on the angle and speed errors."""

    on: bool = False  # PD feedback on
    kp: float = 0.0  # on the angle error (N m/rad)
    kd: float = 0.0  # on the speed error (N m s/rad)
    delay_steps: int = 0  # the delay (steps); sizes Outputs' delay lines


class InverseIn(NamedTuple):
    """The inverse static relation: excitation at (l_mtc, force), see interp_excitation."""

    table: np.ndarray = _NO_TABLE  # (NL, NF) excitations
    l0: float = 0.0  # its grid: lengths l0 + i dl (m),
    dl: float = 1.0
    df: float = 1.0  # forces j df (N)


class FieldIn(NamedTuple):
    """The resistive field (any controller): control_kernels.field_torque_of."""

    kind: int = FIELD_NONE  # FIELD_*
    level: float = 0.0  # N m (load, coulomb), N m s/rad (viscous), N m/rad (elastic)
    const: float = 1.0  # the kind's constant (SI): coulomb omega0 (rad/s), elastic theta0 (rad)


class BatchIn(NamedTuple):
    """Several conditions in one batch (neuroelbow.study; empty = one condition, the
    plan and field above): condition c's plan rows are plan.*[cond_off[c]:cond_off[c] +
    cond_nsteps[c]] (plans concatenated), trial i runs condition trial_cond[i] for its
    own cond_nsteps steps, against the field field_*[c] of its condition."""

    trial_cond: np.ndarray = _NO_INDEX  # (T,) int64
    cond_off: np.ndarray = _NO_INDEX  # (C,) int64 offsets into the plan arrays
    cond_nsteps: np.ndarray = _NO_INDEX  # (C,) int64 steps of each condition's run
    field_kind: np.ndarray = _NO_INDEX  # (C,) int64 FIELD_*
    field_level: np.ndarray = _NO_PLAN  # (C,) in each kind's unit
    field_const: np.ndarray = _NO_PLAN  # (C,) the kinds' constants (SI)


class ControlIn(NamedTuple):
    """The controller (kind CTRL_*) with its inputs grouped by meaning, and the
    resistive field.  Every group has defaults, so a controller names only its own."""

    kind: int  # CTRL_CONSTANT or CTRL_MOVEMENT
    e0: np.ndarray = _NO_E0  # CTRL_CONSTANT: (T, M) excitations held for the whole run
    plan: PlanIn = PlanIn()  # CTRL_MOVEMENT
    feedback: FeedbackIn = FeedbackIn()
    inverse: InverseIn = InverseIn()
    field: FieldIn = FieldIn()
    batch: BatchIn = BatchIn()


class Outputs(NamedTuple):
    """What simulate() writes besides the units, kept by the caller so a run may
    be cut into chunks."""

    hist: np.ndarray  # (T, NCHANNEL, nsteps) the record, channels CH_*
    err: np.ndarray  # (T, NERR): E_CODE (ERR_*), E_STEP, E_VALUE; a trial with a code set is skipped
    det_trial: int  # trial whose units are recorded (-1: none)
    det_f: np.ndarray  # (nsteps, M, U) its unit forces (N), or size 0
    det_q: np.ndarray  # (nsteps, M, U) active states, or size 0
    det_s: np.ndarray  # (nsteps, M, U) uint8 discharges, or size 0
    buf_angle: np.ndarray  # (T, delay_steps + 1) the feedback delay lines: angle (rad)
    buf_speed: np.ndarray  # and speed (rad/s), ring buffers indexed k % (delay_steps + 1)
    # discharges per unit counted over a window of each trial's own steps (the CV
    # window: the active-unit count): trial i counts steps win_k[i, 0] <= k <
    # win_k[i, 1] into win_n[i] (M, U); win_n of size 0 counts nothing
    win_k: np.ndarray = np.zeros((0, 2), dtype=np.int64)  # (T, 2) int64
    win_n: np.ndarray = np.zeros((0, 0, 0), dtype=np.int32)  # (T, M, U) int32
    # the surface EMG (neuroelbow.emg), synthesised only when emg's first axis has the
    # trials' size: each discharge adds its unit's MUAP (emg_amp peak-to-peak, a.u.;
    # emg_lam its Hermite-Rodriguez time scale, s; both (M, U)) to emg (T, M, nbuf),
    # and its rectified MUAP to emg_rect, sampled at emg_fs (Hz) from the chunk's first
    # step (sample j at k0 dt + j / emg_fs); the caller takes the finished samples and
    # shifts the tail after each chunk (emg.EmgAccumulator)
    emg: np.ndarray = np.zeros((0, 0, 0))
    emg_rect: np.ndarray = np.zeros((0, 0, 0))
    emg_amp: np.ndarray = np.zeros((0, 0))
    emg_lam: np.ndarray = np.zeros((0, 0))
    emg_fs: float = 0.0


@functools.lru_cache(maxsize=None)
def _casts(cls):
    """Per field of a group class: float, int or bool for a scalar, else None."""
    hints = typing.get_type_hints(cls)  # resolves the string annotations
    return tuple(hints[f] if hints[f] in (float, int, bool) else None for f in cls._fields)


def conform(group):
    """An input group (PlantIn, MuscleIn, ControlIn: arrays may be copied) with each
    scalar field cast to its annotated type and each array made C-contiguous and
    writable.  A float where an int is declared (or a numpy bool, a read-only
    table) would make numba compile, and cache, another specialisation of
    simulate; this keeps one.  An int field refuses a non-integral value."""
    vals = []
    for name, cast, v in zip(group._fields, _casts(type(group)), group):
        if isinstance(v, tuple) and hasattr(v, "_fields"):  # a group within the group
            vals.append(conform(v))
            continue
        if cast is int:
            if v != int(v):
                raise ValueError(f"{type(group).__name__}.{name} must be an integer, not {v!r}")
            v = int(v)
        elif cast is not None:
            v = cast(v)
        elif isinstance(v, np.ndarray) and not (v.flags.c_contiguous and v.flags.writeable):
            v = np.array(v, order="C")
        vals.append(v)
    group = type(group)(*vals)
    if isinstance(group, ControlIn) and (group.kind not in CTRL_KINDS or group.field.kind not in FIELD_KINDS
                                         or any(int(k) not in FIELD_KINDS for k in group.batch.field_kind)):
        raise ValueError(f"controller kind {group.kind} / field kind {group.field.kind} has no kernel branch "
                         f"(CTRL_KINDS {CTRL_KINDS}, FIELD_KINDS {FIELD_KINDS})")
    return group
