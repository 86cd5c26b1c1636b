"""Numerics: every equation of the muscle model, under one JIT policy.

Layout: arrays over motor units are (trial x muscle x unit) = (T, M, U); muscle 0
is the flexor, 1 the extensor.  Per-unit constants are (M, U).  Scalar model
constants travel in one float64 vector ``mp`` indexed by the ``P_*`` names below.

Randomness is counter-based: the k-th draw of a unit is a pure function of that
unit's 64-bit key and k (SplitMix64 finaliser, Box-Muller for normals).  A unit's
noise therefore does not depend on the scheduling of threads or on which other
trials share the batch: batched and one-at-a-time runs are bit-identical.  Keys
come from ``numpy.random.SeedSequence`` (see :mod:`neuroelbow.engine`).

The fused loop :func:`simulate` advances the muscles and calls MuJoCo's own
``mj_step`` (through its C address) for every trial, in parallel over trials, with
no Python inside the 1 ms step loop.  Its inputs travel grouped by meaning, as
named tuples (``typing.NamedTuple``; numba types one of arrays and scalars as a
struct, so compiled code reads its fields by name at no cost, and a call costs
what the 41 flat arguments did, ~0.1 ms of parallel launch per chunk)::

    simulate(k0, k1, dt, plant: PlantIn, muscles: MuscleIn, state: UnitState,
             control: ControlIn, out: Outputs)

``PlantIn`` where MuJoCo and each trial's MjData live, and the joint's geometry;
``MuscleIn`` the per-unit and scalar muscle constants; ``UnitState`` the units'
state (updated in place); ``ControlIn`` the controller and the resistive field;
``Outputs`` what the loop writes besides the units (record, errors, the
controller's delay lines).  :func:`conform` casts each scalar field of an input
group to its annotated type, so every caller compiles (and caches) one
specialisation.  One rule in parallel kernels: bind every array the prange body
*writes* to a local before the prange (``hist = out.hist``), or write it inside a
called, non-inlined @jit function; numba silently drops writes made through a
named tuple's field inside a parallel loop (numba#5872, numba#7135).

Adding a resistive-field type: a ``FIELD_*`` code here, listed in FIELD_KINDS,
and its torque in :func:`field_torque_of` (the kernel branch); in
:mod:`neuroelbow.movement`, its name in ``FIELDS`` and the same torque in
``Field.torque`` (the plan's feed-forward compensates it).  A field needing a
constant besides level and omega0 adds a ``ControlIn`` field (with a default)
here and sets it in ``movement.build_inputs``.

Adding a control law: a ``CTRL_*`` code, listed in CTRL_KINDS; its constants as
``ControlIn`` fields *with defaults* (so other controllers, and the isometric
runs, need not name them); its branch in :func:`simulate` (``elif control.kind ==
CTRL_X:``, which sets the excitations ``e``).  Then the module that plans it (as
:mod:`neuroelbow.movement` does for CTRL_MOVEMENT) builds ``ControlIn(kind=CTRL_X,
...)`` into ``engine.MovementInputs.control``.  :func:`neuroelbow.engine.run` passes
the controller through without reading its fields (only ``delay_steps``, to size
the delay lines).

Several conditions in one batch (:mod:`neuroelbow.study`): ``ControlIn.trial_cond``
gives each trial its condition, whose plan rows start at ``cond_off`` in the
concatenated plan arrays and run for ``cond_nsteps`` steps, against the field
``cond_field_*``; empty (the default) is the one-condition path, unchanged.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import typing
from typing import NamedTuple

import numba
import numpy as np
from llvmlite import ir
from numba import prange
from numba.core import types
from numba.extending import intrinsic

from .params import ModelParams
from .pool import peak_forces, recruitment_thresholds, tendon_stiffness

# Threading layer: a fork-safe one unless the user chose one.  numba's default on
# Linux is GNU OpenMP, which aborts a child process that forks after a parallel run
# ("fork() called from a process already using GNU OpenMP"), as multiprocessing and
# Dask do.  "forksafe" picks TBB where it is installed, else numba's own workqueue.
# workqueue is not thread-safe, so every parallel kernel is entered under one lock
# (PARALLEL_LOCK): calls from several Python threads take turns instead of aborting.
# The layer is chosen where the kernels first run, not at import (importing the
# package changes no library's configuration): numba reads THREADING_LAYER once, when
# it first starts its thread pool -- a parallel kernel's first call (compiling it or
# loading it from the cache) or numba.get/set_num_threads -- so every such entry of
# the package goes through use_threading_layer first: pjit's wrapper, and
# get_num_threads / set_num_threads below (use these, not numba's, before a run).
PARALLEL_LOCK = threading.Lock()
_LAYER_LOCK = threading.Lock()
_LAYER_CHOSEN = False


def use_threading_layer() -> None:
    """Choose numba's threading layer ("forksafe") unless the user chose one (the
    environment variable NUMBA_THREADING_LAYER, or numba.config.THREADING_LAYER set
    to anything but "default"); once per process, before numba's pool starts.  If
    numba's pool already started (a parallel numba function of the user's ran first),
    the layer it started with stays: numba cannot change it."""
    global _LAYER_CHOSEN
    if _LAYER_CHOSEN:
        return
    with _LAYER_LOCK:
        if not _LAYER_CHOSEN:
            if "NUMBA_THREADING_LAYER" not in os.environ and numba.config.THREADING_LAYER == "default":
                numba.config.THREADING_LAYER = "forksafe"
            _LAYER_CHOSEN = True


def get_num_threads() -> int:
    """numba.get_num_threads, after choosing the threading layer (which starts numba's pool)."""
    use_threading_layer()
    return numba.get_num_threads()


def set_num_threads(n: int) -> None:
    """numba.set_num_threads, after choosing the threading layer (which starts numba's pool)."""
    use_threading_layer()
    numba.set_num_threads(n)


# One JIT policy for the package (numba-stats' habit): cached to disk so a second
# process does not recompile, numpy error model (division by zero gives inf/nan
# like NumPy rather than raising), and no GIL so MuJoCo threads may run alongside.
jit = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True)
# inner scalar kernels, inlined at numba IR level into their callers
ijit = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True, inline="always")


def pjit(fn):
    """A parallel kernel (prange over trials), entered under PARALLEL_LOCK.  Call it
    from Python only; the compiled dispatcher is ``.dispatcher``."""
    disp = numba.njit(cache=True, error_model="numpy", nogil=True, parallel=True)(fn)

    @functools.wraps(fn)
    def locked(*args):
        if not _LAYER_CHOSEN:
            use_threading_layer()  # before numba compiles or loads it: that starts its pool
        with PARALLEL_LOCK:
            return disp(*args)

    locked.dispatcher = disp
    return locked

# --- indices into the constant vector mp -------------------------------------------------
(P_C, P_TAU_ACT, P_TAU_REL, P_Q0, P_G, P_LAM, P_SLACK, P_LOPT, P_W, P_AREL, P_BREL,
 P_FECC, P_SIGMA, P_FLIN, P_GAIN, P_MFR, P_FRMAX, P_CV, P_REFR) = range(19)
# the common synaptic input (its SD as a fraction of E, the low-pass filter's
# biquad coefficients normalised to unit output variance, the correlation between
# the muscles, the excitation's upper bound) and the drive-dependent ISI CV
(P_CI_SD, P_CI_B0, P_CI_B1, P_CI_B2, P_CI_A1, P_CI_A2, P_CI_RHO, P_EMAX,
 P_CV_MODEL, P_CV_FLOOR, P_CV_EXCESS, P_CV_DECAY) = range(19, 31)
# the resting units' floor (muscle.resting_active_state, docs/model.md §9.1): a unit
# whose active state is at or below mp[P_QREST] holds no force and its CE follows
# l_mtc with the tendon at its slack length; -1 (never: q >= q0 > 0) for "q0", the paper
(P_QREST, NPARAM) = range(31, 33)
QREST_OFF = -1.0
# "zero": q = (rho gamma)^3 / (1 + (rho gamma)^3); below 1e-9 (gamma < ~2e-8 mol/l, a
# silent unit ~1.2 s after its last discharge, or never recruited: q = 0) the unit is
# force-free.  What the floor leaves out: a force of at most ~1.5e-9 Fmax F_isom, and
# the linear eccentric tangent's q-independent viscosity (~0.003 Fmax N per m/s)
QREST_ZERO = 1e-9
RESTING_ACTIVE_STATES = ("q0", "zero")
CV_CONSTANT, CV_MORITZ2005 = 0, 1  # values of mp[P_CV_MODEL]
CV_MODELS = {"constant": CV_CONSTANT, "moritz2005": CV_MORITZ2005}
E_MAX = 100.0  # the excitation's bound: E = 100 is the maximal voluntary drive (isometric.MVC_EXCITATION)

# --- output channels of simulate() ------------------------------------------------------
(CH_F_FLEX, CH_F_EXT, CH_E_FLEX, CH_E_EXT, CH_ANGLE, CH_VEL, CH_TORQUE, CH_HOLD,
 CH_RESIST, NCHANNEL) = range(10)
CHANNELS = ("flexor_force_n", "extensor_force_n", "flexor_excitation", "extensor_excitation",
            "angle_rad", "velocity_rad_s", "joint_torque_nm", "holding_torque_nm",
            "resistive_torque_nm")

# --- controller kinds and field kinds ---------------------------------------------------
CTRL_CONSTANT, CTRL_MOVEMENT = 0, 1
FIELD_NONE, FIELD_COULOMB, FIELD_VISCOUS, FIELD_LOAD = 0, 1, 2, 3
CTRL_KINDS = (CTRL_CONSTANT, CTRL_MOVEMENT)  # those simulate() has a branch for
FIELD_KINDS = (FIELD_NONE, FIELD_COULOMB, FIELD_VISCOUS, FIELD_LOAD)  # those field_torque() has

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
    if p.common_input_sd > 0.0 and dt is not None:
        b, a = common_input_filter(p.common_input_cutoff_hz, dt)
        mp[P_CI_SD], mp[P_CI_RHO] = p.common_input_sd, p.common_input_correlation
        mp[P_CI_B0], mp[P_CI_B1], mp[P_CI_B2] = b
        mp[P_CI_A1], mp[P_CI_A2] = a[1], a[2]
    return mp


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

    mj_step: int  # address of MuJoCo's mj_step (plant.mj_step_address())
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
    out_s: np.ndarray  # uint8: discharged in the step
    ci: np.ndarray = _NO_CI  # (T, M, 2) common-input filter state


# placeholders of ControlIn's arrays for controllers that do not use them (never
# written; writable, so they type like the arrays they stand for: one specialisation)
_NO_E0 = np.zeros((1, 2))
_NO_PLAN = np.zeros(0)
_NO_TABLE = np.zeros((2, 2))
_NO_PLAN_M = np.zeros((2, 0))
_NO_INDEX = np.zeros(0, dtype=np.int64)


class ControlIn(NamedTuple):
    """The controller (kind CTRL_*, and each kind's constants) and the resistive
    field.  Every field but kind has a default, so a controller names only its own."""

    kind: int  # CTRL_CONSTANT or CTRL_MOVEMENT
    # CTRL_CONSTANT
    e0: np.ndarray = _NO_E0  # (T, M) excitations held for the whole run
    # CTRL_MOVEMENT (neuroelbow.movement): plan sampled at t = k dt, k = 0..nsteps-1
    plan_angle: np.ndarray = _NO_PLAN  # planned angle (rad)
    plan_speed: np.ndarray = _NO_PLAN  # planned speed (rad/s)
    plan_torque: np.ndarray = _NO_PLAN  # feed-forward torque (N m)
    plan_ext: np.ndarray = _NO_PLAN  # external torque on the joint (N m), e.g. an impedance probe; empty = none
    kp: float = 0.0  # PD feedback on the angle error (N m/rad)
    kd: float = 0.0  # and on the speed error (N m s/rad)
    f_cc: float = 0.0  # co-contraction force of each muscle (N)
    plan_cc: np.ndarray = _NO_PLAN  # per step, replacing f_cc where given (co-contraction rising with load)
    plan_gain: np.ndarray = _NO_PLAN  # per step, a factor on kp and kd where given (gains scaling with activation)
    delay_steps: int = 0  # feedback delay (steps); sizes Outputs' delay lines
    feedback: bool = False  # PD feedback on
    inv_table: np.ndarray = _NO_TABLE  # (NL, NF) excitation at (l_mtc, force), see interp_excitation
    inv_l0: float = 0.0  # its grid: lengths inv_l0 + i inv_dl (m),
    inv_dl: float = 1.0
    inv_df: float = 1.0  # forces j inv_df (N)
    # the feed-forward excitation (M, nsteps; several conditions: concatenated like the
    # other plans) that makes the noise-free muscles deliver
    # the plan's forces along the planned kinematics (movement.feedforward_excitation);
    # empty = the static inverse at the current length.  Feedback adds the difference
    # the inverse table gives between the plan's force and plan + feedback
    plan_e: np.ndarray = _NO_PLAN_M
    # the resistive field (any controller), torque in field_torque
    field_kind: int = FIELD_NONE  # FIELD_*
    field_level: float = 0.0  # N m (load, coulomb) or N m s/rad (viscous)
    field_omega0: float = 1.0  # rad/s: the coulomb field's smoothing speed
    # several conditions in one batch (neuroelbow.study; empty = one condition, the
    # fields above): condition c's plan rows are plan_*[cond_off[c]:cond_off[c] +
    # cond_nsteps[c]] (plans concatenated), trial i runs condition trial_cond[i]
    # for its own cond_nsteps steps, against the field cond_field_* of its condition
    trial_cond: np.ndarray = _NO_INDEX  # (T,) int64
    cond_off: np.ndarray = _NO_INDEX  # (C,) int64 offsets into the plan arrays
    cond_nsteps: np.ndarray = _NO_INDEX  # (C,) int64 steps of each condition's run
    cond_field_kind: np.ndarray = _NO_INDEX  # (C,) int64 FIELD_*
    cond_field_level: np.ndarray = _NO_PLAN  # (C,) N m or N m s/rad
    cond_field_omega0: np.ndarray = _NO_PLAN  # (C,) rad/s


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
    if isinstance(group, ControlIn) and (group.kind not in CTRL_KINDS or group.field_kind not in FIELD_KINDS
                                         or any(int(k) not in FIELD_KINDS for k in group.cond_field_kind)):
        raise ValueError(f"controller kind {group.kind} / field kind {group.field_kind} has no kernel branch "
                         f"(CTRL_KINDS {CTRL_KINDS}, FIELD_KINDS {FIELD_KINDS})")
    return group


# ========================================================================================
# Counter-based random numbers
# ========================================================================================
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_ONE = np.uint64(1)
_TWO = np.uint64(2)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@ijit
def splitmix64(x):
    """SplitMix64 finaliser of a uint64 (Steele et al. 2014)."""
    z = x
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@ijit
def uniform01(key, counter):
    """Uniform on (0, 1], the counter-th draw of stream key."""
    z = splitmix64(key + counter * _GOLDEN)
    return (float(z >> _S11) + 1.0) * _INV53


@ijit
def std_normal(key, counter):
    """Standard normal from draws 2*counter and 2*counter+1 of stream key (Box-Muller).
    The ISI normals: counter < 2**61, so they use draw indices in [0, IDX_PHASE)."""
    u1 = uniform01(key, _TWO * counter)
    u2 = uniform01(key, _TWO * counter + _ONE)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


# Each kind of draw has its own range of draw indices, so no two kinds ever share a
# number: ISI normals use [0, 2**62) (two uniforms each), first-discharge phases
# [2**62, 2**63); the common synaptic input [2**63, 2**64) (of muscle 0's first
# unit's key: both muscles' white samples at step k, draws IDX_COMMON + 2k and + 2k + 1).
IDX_PHASE = np.uint64(1 << 62)
IDX_COMMON = np.uint64(1 << 63)


_SQRT12 = math.sqrt(12.0)


@ijit
def common_pair(key, k):
    """The common input's two white samples at step k, one per muscle: zero-mean,
    unit-variance uniforms sqrt(12) (u - 1/2) on draws IDX_COMMON + 2k and
    IDX_COMMON + 2k + 1 of stream key (muscle 0's first unit's).  Uniform rather
    than normal: the 2.5 Hz low-pass sums ~10^2 of them per correlation time, so its
    output is Gaussian to an excess kurtosis of -1.2 sum h^4 / (sum h^2)^2 ~ -0.01
    (docs/model.md D12-1), at a fraction of Box-Muller's cost."""
    u1 = uniform01(key, IDX_COMMON + _TWO * k)
    u2 = uniform01(key, IDX_COMMON + _TWO * k + _ONE)
    return _SQRT12 * (u1 - 0.5), _SQRT12 * (u2 - 0.5)


@ijit
def common_white(keys, i, m, k, n0, n1, rho):
    """Muscle m's white input at step k, given the pair (n0, n1) = common_pair of
    trial i's muscle-0 key: n0 for muscle 0, rho n0 + sqrt(1 - rho^2) n1 for muscle 1
    (correlation rho; 0 = independent); a further muscle m >= 2 (none in this model)
    uses the first of its own first unit's key's pair (keys: (T, M, U))."""
    if m == 0:
        return n0
    if m == 1:
        return n1 if rho == 0.0 else rho * n0 + math.sqrt(1.0 - rho * rho) * n1
    return common_pair(keys[i, m, 0], k)[0]


@ijit
def biquad_step(x, z, mp):
    """One step of the common input's filter (direct form II transposed), state
    z[0], z[1] updated in place; returns the output."""
    y = mp[P_CI_B0] * x + z[0]
    z[0] = mp[P_CI_B1] * x - mp[P_CI_A1] * y + z[1]
    z[1] = mp[P_CI_B2] * x - mp[P_CI_A2] * y
    return y


@jit
def common_input_series(keys_i, m, k0, nsteps, mp):
    """Muscle m's filtered common input (unit variance once settled, before the
    factor common_input_sd) for steps k0..k0+nsteps-1, the filter starting at rest
    at step 0: the same numbers the kernel adds (for tests and analysis)."""
    out = np.empty(nsteps)
    z = np.zeros(2)
    rho = mp[P_CI_RHO]
    keys = keys_i.reshape((1,) + keys_i.shape)
    for k in range(k0 + nsteps):
        ku = np.uint64(k)
        n0, n1 = common_pair(keys_i[0, 0], ku)
        y = biquad_step(common_white(keys, 0, m, ku, n0, n1, rho), z, mp)
        if k >= k0:
            out[k - k0] = y
    return out


@ijit
def isi_cv_moritz(drive, mp):
    """ISI CV at excitation drive = E - RTE above a unit's threshold (Moritz et al.
    2005): floor + excess exp(-drive / decay)."""
    return mp[P_CV_FLOOR] + mp[P_CV_EXCESS] * math.exp(-drive / mp[P_CV_DECAY])


@ijit
def phase_uniform(key, counter):
    """Uniform on (0, 1] for a unit's first-discharge phase: draw IDX_PHASE + counter."""
    return uniform01(key, IDX_PHASE + counter)


# ========================================================================================
# The Hill-type unit (docs/model.md §3)
# ========================================================================================
@ijit
def force_length(lce, mp):
    """F_isom = max(1 - ((lce/lce_opt - 1)/w)^2, 1e-5) (paper eq. 4)."""
    x = (lce / mp[P_LOPT] - 1.0) / mp[P_W]
    return max(1.0 - x * x, 1e-5)


@ijit
def active_state(gamma, lce, mp):
    """q = (q0 + (rho gamma)^3) / (1 + (rho gamma)^3), rho = G lce (lam-1)/(lam lce_opt - lce) (eq. 2)."""
    lam = mp[P_LAM]
    rho = mp[P_G] * lce * (lam - 1.0) / (lam * mp[P_LOPT] - lce)
    rg = rho * gamma
    rg3 = rg * rg * rg
    return (mp[P_Q0] + rg3) / (1.0 + rg3)


@ijit
def force_velocity(f, q, fiso, lce, mp):
    """(v, num, den): the CE velocity v = dlce/dt (m/s, negative = shortening) at
    normalised force f = F_ce / (q Fmax), and its slope dv/df = num / den (num,
    den > 0; m/s per unit of f), analytic on the branch that v is taken from
    (paper eqs. 5-6 as restated in docs/model.md §3.6).

    Eccentric branch: we implement docs/model.md's reading (§3.6) of the paper's eq. 6, with the
    lce_opt factor the printed formula omits and the denominator
    sigma (F_isom + v_shape), so both branches are in m/s, meet at v = 0, and the
    eccentric slope df/dv at v = 0 is sigma times the concentric one.  Beyond
    f_lin = F_isom (1 + f_lin_frac (F_ecc - 1)) the hyperbola continues along its
    tangent (the linear eccentric condition), so v stays finite and C1.

    Slope: concentric vscale lce_opt (F_isom + v_shape) / (f + v_shape)^2;
    eccentric -lce_opt p1 / (f + p2)^2 up to f_lin, the tangent's
    -lce_opt p1 / (f_lin + p2)^2 beyond (continuous at f_lin; it drops by the
    factor sigma across f = F_isom).  A fraction, so the contraction pass divides
    once for the whole CE step (ce_update).

    Both branches are computed and one is selected: branch-free, so the loop over
    units that calls this vectorises (SIMD), which halves the muscles' cost.  Each
    branch is written over a common denominator (below), so v costs one division
    and the slope none here.
    """
    lopt = mp[P_LOPT]
    fecc = mp[P_FECC]
    phi = mp[P_FLIN]
    vscale = min(1.0, 3.333 * q) * mp[P_BREL]
    vshape = mp[P_AREL] * fiso if lce >= lopt else mp[P_AREL]
    # §3.6's formulas over common denominators, so that v and its slope take one
    # division each on either branch.  Concentric: (F_isom + v_shape) / (f + v_shape) - 1
    # = (F_isom - f) / (f + v_shape).  Eccentric, with a = (1 - F_ecc) F_isom = F_isom + p2,
    # e = min(f, f_lin) + p2 and c = vscale / (sigma (F_isom + v_shape)):  p1 = -c a^2,
    # p3 = c a, so p1 / e + p3 = c a (e - a) / e = c a (min(f, f_lin) - F_isom) / e, and
    # f_lin + p2 = (1 - phi) a, so the tangent's slope -p1 / (f_lin + p2)^2 = c / (1 - phi)^2.
    s = f + vshape
    a = (1.0 - fecc) * fiso
    flin = fiso * (1.0 + phi * (fecc - 1.0))
    fh = min(f, flin)  # on the hyperbola up to f_lin, then along its tangent
    e = fh - fecc * fiso  # < 0 on the eccentric side
    g = (1.0 - phi) * (1.0 - phi)
    sd = mp[P_SIGMA] * (fiso + vshape)
    vl = vscale * lopt
    con = f <= fiso
    vn = -vl * (fiso - f) if con else vl * (a * (fh - fiso) * g + e * (f - fh))
    vd = s if con else sd * e * g
    num = vl * (fiso + vshape) if con else vl * a * a
    den = s * s if con else sd * e * e
    return vn / vd, num, den


@ijit
def ce_velocity(f, q, fiso, lce, mp):
    """CE velocity dlce/dt in m/s (negative = shortening) given normalised force
    f = F_ce / (q Fmax): force_velocity's v (docs/model.md §3.6)."""
    return force_velocity(f, q, fiso, lce, mp)[0]


@ijit
def ce_velocity_slope(f, q, fiso, lce, mp):
    """dv/df of ce_velocity (m/s per unit of normalised force; > 0), analytic."""
    _, num, den = force_velocity(f, q, fiso, lce, mp)
    return num / den


@ijit
def ce_update(lce, v, zn, zd, dt, vmtc):
    """The CE length after one step (docs/model.md §7.2):

        lce + dt (v + w vmtc) / D,   D = (1 + z + z^2) / (1 + z),   w = D - 1.

    v = dlce/dt at the step's start (force_velocity).  z = -dt dv/dlce >= 0 is the
    step's stiffness, its tendon part z = dt (dv/df) 2 kse lse / (q Fmax) (the
    length dependence of q and F_isom adds a few % and is left out), 0 where the
    tendon is slack; it comes as zn / zd (zd > 0), so the step divides once.  vmtc
    is dl_mtc/dt (m/s) over the step: simulate passes the joint's speed times the
    moment arm, the isometric kernels 0 (see Accuracy).

    Why this step.  Explicit Euler (lce + dt v) multiplies a deviation by 1 - z per
    step: it alternates for z > 1 and diverges for z > 2, the chatter.  At 1 ms z
    is ~0.2 for recruited units, but for resting ones (q = q0) lengthened at 20 and
    29 deg/s it is 1.5 and 2.9, and beyond f_lin 10-40.  This step is linearly
    implicit Euler, lce + dt v / (1 - dt J_w), with the Jacobian weighted
    J_w = J z / (1 + z) (a W-method: first order with any Jacobian).  It multiplies
    a deviation by 1 / (1 + z + z^2), in (0, 1] for every z: no alternation,
    L-stable.  It stops short of the linearised v = 0 (D >= z), so on the eccentric
    branch, where v is convex in lce, a taut tendon being lengthened cannot go
    slack in one step.  For z << 1 it is explicit Euler (the paper's method) to
    O(z^3) per step.

    Accuracy.  Under lengthening at speed u with l_mtc held over the step
    (vmtc = 0), the step settles where v = u D: the tendon lags by (D - 1) / z =
    z / (1 + z) of one step's l_mtc motion.  That is O(z^2) for z << 1 (recruited
    units at 20 deg/s: 0.07 % of their force at 1 ms, second order in dt) but ~7 %
    for resting units (z grows to ~10 at the lagged state; first order).  Plain linearly implicit
    Euler (D = 1 + z) lags a whole step, O(z): 5-10x more for recruited units.
    Integrating exactly with l_mtc held, which sub-stepping converges to, gives
    D = z / (1 - exp(-z)) = 1 + z/2 + ... (half a step's lag for small z: the held
    l_mtc is a staircase): worse for z < 1, alike beyond; sub-stepping would also need
    ~z/2 sub-steps (~20 beyond f_lin) for the whole pass, or a per-unit count that
    does not vectorise.  With vmtc = u given, w vmtc is Rosenbrock's time-derivative
    term and the steady state v = u is exact for every z.

    Branch-free, one division: lce + dt (v zd (zd + zn) + vmtc zn^2) / (zd^2 + zd zn + zn^2).
    With force_velocity's common denominators the contraction pass takes 8 divisions
    per unit and step (explicit Euler's took 11)."""
    return lce + dt * (v * zd * (zd + zn) + vmtc * zn * zn) / (zd * zd + zd * zn + zn * zn)


@ijit
def apply_common_input(i, k, e, keys, ci, mp):
    """Trial i's excitations e (M,) with the common input for step k (docs/model.md
    D12-1), in place: each muscle's filter (biquad_step, written out on ci's
    elements) advances by one white sample, and e[m] = clip(E_m (1 + sd y_m), 0,
    E_MAX).  Called by the trial loops (run_muscles, simulate) before
    muscles_step_trial, so the unit kernel sees one excitation per muscle either
    way.  Inlined into the trial loop, where no unit loop competes for registers;
    keys and ci are indexed in full rather than sliced (no per-step views).  Its
    cost, bench (b'): ~+0.5 % of the muscle kernel (the filter's design, not this,
    was the earlier 2-thread cost: see common_input_filter)."""
    n0, n1 = common_pair(keys[i, 0, 0], np.uint64(k))
    b0, b1, b2, a1, a2 = mp[P_CI_B0], mp[P_CI_B1], mp[P_CI_B2], mp[P_CI_A1], mp[P_CI_A2]
    sd, rho, emax = mp[P_CI_SD], mp[P_CI_RHO], mp[P_EMAX]
    for m in range(e.shape[0]):
        x = n0 if m == 0 else common_white(keys, i, m, np.uint64(k), n0, n1, rho)
        z0, z1 = ci[i, m, 0], ci[i, m, 1]
        y = b0 * x + z0
        ci[i, m, 0] = b1 * x - a1 * y + z1
        ci[i, m, 1] = b2 * x - a2 * y
        e[m] = min(max(e[m] * (1.0 + sd * y), 0.0), emax)


@jit
def muscles_step_trial(i, t, dt, e, lmtc, vmtc, mus, st, force):
    """Trial i's muscles by one step dt from time t (s).

    e, lmtc, vmtc, force: (M,) excitation, musculotendon length (m) and its rate over
    the step (m/s; 0 where it is held), muscle force (N, the sum of the units'
    tendon forces at the step's start).  mus: MuscleIn; st:
    UnitState, whose (T, M, U) arrays are updated in place at [i].

    Discharge process (docs/model.md §2): while E >= RTE the unit fires at
    FR = min(g (E - RTE) + mfr, FR_max); at each discharge the next ISI is
    (1/FR)(1 + cv xi) (cv: the muscle's isi_cv, or with pool.isi_cv_model
    "moritz2005" isi_cv_moritz of the unit's drive E - RTE, docs/model.md D12-2),
    floored at the refractory period, and the halved normalised
    rate nFR = (1/ISI)/FR_max/2 is held until the next discharge.  Discharges whose
    time falls in [t, t + dt) act within this step.
    DECISION (docs/model.md §2 first-discharge phase): a unit recruited during a run has
    nFR = 0 until its first discharge, which falls at a uniformly random phase of
    its first ISI, so units never start in lockstep.

    Common input (docs/model.md D12-1, when mp[P_CI_SD] > 0): the callers have
    already replaced each muscle's E by E (1 + sd y) (apply_common_input).

    Contraction (docs/model.md §3): Ca2+ gamma by explicit Euler with
    tau_act/tau_rel, active state q(gamma, lce), tendon force from lse, CE velocity
    from the force-velocity relation at f = F_se / (q Fmax), and the CE length by
    the stabilised step of ce_update (docs/model.md §7.2).

    Two passes over the units: the discharges (scalar; a unit fires every ~25-125
    steps, so the branch is rarely taken), then the contraction, which is
    branch-free and vectorises; the force sum is a third, ordered loop so its
    rounding does not depend on vector width.
    """
    rte, fmax, kse, keys, mp = mus.rte, mus.fmax, mus.kse, mus.keys, mus.mp
    n, tn, c, out_s = st.n, st.tn, st.c, st.out_s
    g, l, out_f, out_q = st.g, st.l, st.out_f, st.out_q
    gain, mfr, frmax, refr = mp[P_GAIN], mp[P_MFR], mp[P_FRMAX], mp[P_REFR]
    slack, cmax, t_act, t_rel = mp[P_SLACK], mp[P_C], mp[P_TAU_ACT], mp[P_TAU_REL]
    qrest = mp[P_QREST]
    t_end = t + dt
    nu = rte.shape[1]
    moritz = mp[P_CV_MODEL] == CV_MORITZ2005
    for m in range(rte.shape[0]):
        em = e[m]
        lm = lmtc[m]
        rv, kv, nv, tv, cnt, sv = rte[m], keys[i, m], n[i, m], tn[i, m], c[i, m], out_s[i, m]
        cv = mus.isi_cv[m]
        rate = mus.rate_mode[m] != 0
        for u in range(nu):
            spiked = 0
            r = rv[u]
            if rate:  # a Hill-only muscle: continuous stimulation at the noise-free mean rate
                if em >= r:
                    nv[u] = 0.5 * min(gain * (em - r) + mfr, frmax) / frmax
                    tv[u] = t_end
                else:
                    tv[u] = np.inf
                    nv[u] = 0.0
            elif em >= r:
                tnu = tv[u]
                if tnu < t_end or tnu == np.inf:
                    fr = min(gain * (em - r) + mfr, frmax)
                    if tnu == np.inf:  # newly recruited: random first phase
                        tnu = t + phase_uniform(kv[u], cnt[u]) / fr
                        cnt[u] += _ONE
                        nv[u] = 0.0
                    cvu = isi_cv_moritz(em - r, mp) if (moritz and cv > 0.0) else cv
                    while tnu < t_end:
                        xi = std_normal(kv[u], cnt[u])
                        cnt[u] += _ONE
                        isi = max((1.0 + cvu * xi) / fr, refr)
                        nv[u] = 0.5 / (isi * frmax)
                        tnu += isi
                        spiked = 1
                    tv[u] = tnu
            else:
                tv[u] = np.inf
                nv[u] = 0.0
            sv[u] = spiked
        gv, lv, fv, qv, fm, ks = g[i, m], l[i, m], out_f[i, m], out_q[i, m], fmax[m], kse[m]
        vm = vmtc[m]
        for u in range(nu):
            lce = lv[u]
            gamma = gv[u]
            lse = lm - lce - slack
            fse = ks[u] * lse * lse
            fse = 0.0 if lse <= 0.0 else fse  # written so a NaN length stays NaN (the guard sees it)
            fiso = force_length(lce, mp)
            q = active_state(gamma, lce, mp)
            fq = q * fm[u]
            f = fse / fq
            v, num, den = force_velocity(f, q, fiso, lce, mp)
            # the step's stiffness z = zn / zd = -dt dv/dlce = dt (dv/df) 2 kse lse / (q Fmax),
            # 0 where the tendon is slack (again so a NaN length stays NaN)
            zn = dt * num * (2.0 * ks[u] * lse)
            zn = 0.0 if lse <= 0.0 else zn
            zd = den * fq
            cn = cmax * nv[u]
            tau = t_act if cn >= gamma else t_rel
            gv[u] = gamma + dt * (cn - gamma) / tau
            # a resting unit (q <= qrest; never with the paper's q0 floor, qrest = -1):
            # no force, and its CE follows l_mtc with the tendon at slack (f, v above
            # are 0/0 there and discarded by the select, which keeps the loop SIMD)
            rest = q <= qrest
            lnew = ce_update(lce, v, zn, zd, dt, vm)
            lv[u] = lm + dt * vm - slack if rest else lnew
            qv[u] = q
            fv[u] = 0.0 if rest else fse
        total = 0.0
        for u in range(nu):
            total += fv[u]
        force[m] = total


@pjit
def step_muscles(t, dt, e, lmtc, rte, fmax, kse, keys, mp, g, l, n, tn, c,
                 out_f, out_q, out_s, force):
    """All trials' muscles by one step, in parallel over trials (the unit kernel on
    its own, for tests; the arrays are MuscleIn's and UnitState's, in their order;
    without the common input, which needs its filter state across steps).

    e, lmtc, force: (T, M); keys, g (gamma, mol/l), l (lce, m), n (nFR), tn (next
    discharge time, s; inf = not recruited), c (draw counter, uint64),
    out_f (tendon force, N), out_q (active state), out_s (discharged, uint8): (T, M, U)."""
    mus = MuscleIn(rte, fmax, kse, keys, mp, np.full(rte.shape[0], mp[P_CV]), np.zeros(rte.shape[0], np.uint8))
    st = UnitState(g, l, n, tn, c, out_f, out_q, out_s, np.zeros((0, e.shape[1], 2)))  # no common input here
    for i in prange(e.shape[0]):
        muscles_step_trial(i, t, dt, e[i], lmtc[i], np.zeros(e.shape[1]), mus, st, force[i])


@pjit
def run_muscles(nsteps, dt, e, lmtc, mus, st, force_hist):
    """The muscle kernel alone for nsteps at constant e and lmtc (T, M): the
    muscles' share of the cost floor.  mus: MuscleIn; st: UnitState (updated in
    place); force_hist: (T, M, nsteps)."""
    nt = e.shape[0]
    ci = st.ci
    use_ci = mus.mp[P_CI_SD] > 0.0 and ci.shape[0] == nt
    for i in prange(nt):
        force = np.empty(e.shape[1])
        vzero = np.zeros(e.shape[1])
        ei = np.empty(e.shape[1])
        for k in range(nsteps):
            for m in range(e.shape[1]):
                ei[m] = e[i, m]
            if use_ci:
                apply_common_input(i, k, ei, mus.keys, ci, mus.mp)
            muscles_step_trial(i, k * dt, dt, ei, lmtc[i], vzero, mus, st, force)
            for m in range(e.shape[1]):
                force_hist[i, m, k] = force[m]


@jit
def run_muscles_along(dt, e, lmtc, vmtc, mus, st, force):
    """Trial 0 of mus/st along given inputs, for the controller's internal model:
    e, lmtc (m), vmtc (m/s) and the output force (N) are (nsteps, M); step k uses
    row k and writes the force at its start."""
    f = np.empty(e.shape[1])
    for k in range(e.shape[0]):
        muscles_step_trial(0, k * dt, dt, e[k], lmtc[k], vmtc[k], mus, st, f)
        for m in range(e.shape[1]):
            force[k, m] = f[m]



@jit
def run_muscles_along_damping(dt, e, lmtc, vmtc, mus, st, force, damping):
    """run_muscles_along, also writing each muscle's force-velocity damping (N s/m)
    at each step's start into damping (nsteps, M): the sum over the units whose
    tendon is taut of q Fmax / (dv/df) (force_velocity's slope), the force a unit
    gains per m/s of lengthening at its state.  In the steady state the CE moves
    with l_mtc, so this is -dF/dv_mtc of the muscle at fixed excitation; r^2 times
    it is the muscle's share of the joint's damping (movement.cocontraction_schedule)."""
    f = np.empty(e.shape[1])
    mp = mus.mp
    slack = mp[P_SLACK]
    for k in range(e.shape[0]):
        for m in range(e.shape[1]):
            lm = lmtc[k, m]
            b = 0.0
            for u in range(mus.rte.shape[1]):
                lce = st.l[0, m, u]
                lse = lm - lce - slack
                if lse > 0.0:
                    q = active_state(st.g[0, m, u], lce, mp)
                    fq = q * mus.fmax[m, u]
                    _, num, den = force_velocity(mus.kse[m, u] * lse * lse / fq, q, force_length(lce, mp), lce, mp)
                    b += fq * den / num
            damping[k, m] = b
        muscles_step_trial(0, k * dt, dt, e[k], lmtc[k], vmtc[k], mus, st, f)
        for m in range(e.shape[1]):
            force[k, m] = f[m]

# ========================================================================================
# Calling MuJoCo from compiled code
# ========================================================================================
@intrinsic
def _call_mj_step(typingctx, fn_addr, model_addr, data_addr):
    """Call ``void mj_step(const mjModel*, mjData*)`` given its address.  The address
    is a run-time value, so the compiled loop stays cacheable across processes."""
    sig = types.void(types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        fa, ma, da = args
        vp = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [vp, vp])
        fn = builder.inttoptr(fa, fnty.as_pointer())
        builder.call(fn, [builder.inttoptr(ma, vp), builder.inttoptr(da, vp)])
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _f64_ptr(typingctx, addr):
    """A float64* from an address, for numba.carray over MjData's buffers."""
    sig = types.CPointer(types.float64)(types.int64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], ir.DoubleType().as_pointer())

    return sig, codegen


# columns of the per-trial address table
A_DATA, A_QPOS, A_QVEL, A_CTRL, A_QFRC_APPLIED, A_SENSOR, A_QFRC_CONSTRAINT, NADDR = range(8)


@jit
def interp_excitation(force, lmtc, table, l0, dl, df):
    """Excitation giving mean force `force` (N) at musculotendon length lmtc (m), by
    bilinear interpolation in table (NL, NF): rows are lengths l0 + i dl, columns
    forces j df (the inverse static force-excitation relation)."""
    nl, nf = table.shape
    x = (lmtc - l0) / dl
    x = min(max(x, 0.0), nl - 1.000001)
    i = int(x)
    fx = x - i
    y = force / df
    y = min(max(y, 0.0), nf - 1.000001)
    j = int(y)
    fy = y - j
    a = table[i, j] * (1 - fy) + table[i, j + 1] * fy
    b = table[i + 1, j] * (1 - fy) + table[i + 1, j + 1] * fy
    return a * (1 - fx) + b * fx


@jit
def interp_excitation_many(force, lmtc, table, l0, dl, df):
    """interp_excitation over flat arrays force (N) and lmtc (m), of one length."""
    out = np.empty(force.shape[0])
    for j in range(force.shape[0]):
        out[j] = interp_excitation(force[j], lmtc[j], table, l0, dl, df)
    return out


@ijit
def field_torque(control, om):
    """The resistive field's torque (N m) at joint speed om (rad/s); movement.Field
    is its NumPy twin (the plan's feed-forward compensates it)."""
    return field_torque_of(control.field_kind, control.field_level, control.field_omega0, om)


@ijit
def field_torque_of(kind, level, omega0, om):
    """field_torque for a field given by its kind, level and omega0 (one condition's)."""
    if kind == FIELD_LOAD:
        return -level
    elif kind == FIELD_COULOMB:
        return -level * math.tanh(om / omega0)
    elif kind == FIELD_VISCOUS:
        return -level * om
    return 0.0


@pjit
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
    # Every array the loop body writes is bound to a local here, outside the prange:
    # numba (0.68, issues numba#5872, numba#7135) drops writes made through a named
    # tuple's field inside a parallel loop.  Reads through a field are fine, and so
    # are writes inside a called (non-inlined) function such as muscles_step_trial.
    addrs = plant.addrs
    hist, err, det_trial = out.hist, out.err, out.det_trial
    det_f, det_q, det_s = out.det_f, out.det_q, out.det_s
    buf_th, buf_om = out.buf_angle, out.buf_speed
    win_k, win_n = out.win_k, out.win_n
    count = win_n.shape[0] == addrs.shape[0]
    nt = addrs.shape[0]
    nm = muscles.rte.shape[0]
    nu = muscles.rte.shape[1]
    nsens = max(plant.s_angle, plant.s_velocity, plant.s_torque) + 1
    ci = state.ci
    use_ci = muscles.mp[P_CI_SD] > 0.0 and ci.shape[0] == nt
    for i in prange(nt):
        qpos = numba.carray(_f64_ptr(addrs[i, A_QPOS]), 1)
        qvel = numba.carray(_f64_ptr(addrs[i, A_QVEL]), 1)
        ctrl = numba.carray(_f64_ptr(addrs[i, A_CTRL]), 2)
        qfrc = numba.carray(_f64_ptr(addrs[i, A_QFRC_APPLIED]), 1)
        sdata = numba.carray(_f64_ptr(addrs[i, A_SENSOR]), nsens)
        qcon = numba.carray(_f64_ptr(addrs[i, A_QFRC_CONSTRAINT]), 1)
        e = np.empty(nm)
        lm = np.empty(nm)
        vm = np.empty(nm)
        force = np.empty(nm)
        ndelay = buf_th.shape[1]
        if err[i, E_CODE] != ERR_NONE:
            continue
        # the trial's condition (several in one batch), else the one plan and field
        multi = control.trial_cond.size > 0
        cnd = control.trial_cond[i] if multi else 0
        off = control.cond_off[cnd] if multi else 0
        kend = min(k1, control.cond_nsteps[cnd]) if multi else k1
        for k in range(k0, kend):
            t = k * dt
            th = qpos[0]
            om = qvel[0]
            lm[0] = plant.lmtc_ref - plant.r_flex * (th - plant.theta_ref)
            lm[1] = plant.lmtc_ref + plant.r_ext * (th - plant.theta_ref)
            # --- the controller: one branch per CTRL_* kind, each sets e ---------------
            if control.kind == CTRL_CONSTANT:
                for m in range(nm):
                    e[m] = control.e0[i, m]
            elif control.kind == CTRL_MOVEMENT:
                # feed-forward torque plus optional delayed PD feedback on angle and
                # speed error, split into flexor/extensor forces above a
                # co-contraction force, each mapped to excitation through the inverse
                # static relation (docs/model.md §5; built by movement.build_inputs).
                slot = k % ndelay
                buf_th[i, slot] = th
                buf_om[i, slot] = om
                tau = control.plan_torque[off + k]
                if control.feedback and k >= ndelay - 1:
                    kd_ = off + k - (ndelay - 1)
                    old = (k + 1) % ndelay
                    gain = control.plan_gain[off + k] if control.plan_gain.size else 1.0
                    tau += gain * (control.kp * (control.plan_angle[kd_] - buf_th[i, old])
                                   + control.kd * (control.plan_speed[kd_] - buf_om[i, old]))
                f_cc = control.plan_cc[off + k] if control.plan_cc.size else control.f_cc
                ff = f_cc + (tau / plant.r_flex if tau > 0.0 else 0.0)
                fe = f_cc + (-tau / plant.r_ext if tau < 0.0 else 0.0)
                tp = control.plan_torque[off + k]
                if control.plan_e.shape[1] and tau == tp:
                    # the dynamic feed-forward alone (feedback off, or adding nothing yet)
                    e[0] = control.plan_e[0, off + k]
                    e[1] = control.plan_e[1, off + k]
                else:
                    e[0] = interp_excitation(ff, lm[0], control.inv_table, control.inv_l0, control.inv_dl,
                                             control.inv_df)
                    e[1] = interp_excitation(fe, lm[1], control.inv_table, control.inv_l0, control.inv_dl,
                                             control.inv_df)
                    if control.plan_e.shape[1]:
                        # the dynamic feed-forward plus what feedback changes: the table's
                        # excitation at plan + feedback force less that at the plan's force
                        fpf = f_cc + (tp / plant.r_flex if tp > 0.0 else 0.0)
                        fpe = f_cc + (-tp / plant.r_ext if tp < 0.0 else 0.0)
                        e[0] = min(max(control.plan_e[0, off + k] + (e[0] - interp_excitation(
                            fpf, lm[0], control.inv_table, control.inv_l0, control.inv_dl, control.inv_df)), 0.0), 100.0)
                        e[1] = min(max(control.plan_e[1, off + k] + (e[1] - interp_excitation(
                            fpe, lm[1], control.inv_table, control.inv_l0, control.inv_dl, control.inv_df)), 0.0), 100.0)
            vm[0] = -plant.r_flex * om  # dl_mtc/dt over the step, at the step's joint speed
            vm[1] = plant.r_ext * om
            if use_ci:  # the common synaptic input (docs/model.md D12-1): e becomes what the units receive
                apply_common_input(i, k, e, muscles.keys, ci, muscles.mp)
            muscles_step_trial(i, t, dt, e, lm, vm, muscles, state, force)
            if multi:
                tres = field_torque_of(control.cond_field_kind[cnd], control.cond_field_level[cnd],
                                       control.cond_field_omega0[cnd], om)
            else:
                tres = field_torque(control, om)
            ctrl[0] = force[0]
            ctrl[1] = force[1]
            qfrc[0] = tres + (control.plan_ext[off + k] if control.plan_ext.size else 0.0)
            _call_mj_step(plant.mj_step, plant.model, addrs[i, A_DATA])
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


# ========================================================================================
# Static equilibrium (initial state, and the controller's inverse model)
# ========================================================================================
@jit
def _equilibrium_residual(lce, lmtc, gamma, fmax, kse, mp):
    lse = lmtc - lce - mp[P_SLACK]
    fse = kse * lse * lse if lse > 0.0 else 0.0
    return fse - active_state(gamma, lce, mp) * fmax * force_length(lce, mp)


@pjit
def equilibrium_lce(lmtc, gamma, fmax, kse, mp, out):
    """CE length (m) at which a unit with Ca2+ concentration gamma is in static
    equilibrium (F_se = q Fmax F_isom, so dlce/dt = 0), by bisection to machine
    precision.  All arguments flat arrays of one length (fmax, kse per unit).

    The residual F_se - q Fmax F_isom is negative at lce = l_mtc - lse_slack (slack
    tendon) and positive where the tendon is stretched by more than Fmax can hold,
    so a root lies between."""
    for i in prange(lmtc.shape[0]):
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


def static_force(excitation, lmtc, params: ModelParams) -> np.ndarray:
    """Noise-free static muscle force (N): every recruited unit held at its mean
    stimulation nFR = FR/FR_max/2 and in equilibrium.  excitation and lmtc broadcast;
    returns their broadcast shape.  The movement controller's internal model."""
    from .pool import firing_rate

    e, lm = np.broadcast_arrays(np.asarray(excitation, float), np.asarray(lmtc, float))
    rte, fmax, kse = (a[0] for a in unit_constants(params, 1))
    mp = pack_params(params)
    fr = firing_rate(e[..., None], rte, params.pool)
    gamma = params.muscle.c_mol_l * 0.5 * fr / params.pool.max_rate_pps
    shape = gamma.shape
    lmf = np.broadcast_to(lm[..., None], shape).ravel().copy()
    fm = np.broadcast_to(fmax, shape).ravel().copy()
    ks = np.broadcast_to(kse, shape).ravel().copy()
    lce = np.empty(lmf.size)
    equilibrium_lce(lmf, gamma.ravel().copy(), fm, ks, mp, lce)
    lse = np.maximum(lmf - lce - params.muscle.lse_slack_m, 0.0)
    return (ks * lse * lse).reshape(shape).sum(axis=-1)


@pjit
def first_uniforms(keys, out):
    """Phase draw 0 of each stream (flat uint64 keys): the first-discharge phases."""
    for i in prange(keys.shape[0]):
        out[i] = phase_uniform(keys[i], np.uint64(0))
