"""The batched engine: all trials of a run advance together in one compiled loop.

Layers (nengo's habit): :mod:`neuroelbow.params` says what the model *is*,
:func:`build_state` *builds* it into (trial x muscle x unit) arrays, and
:func:`run` *runs* it through :func:`neuroelbow.kernels.simulate`.

Randomness: one seed per run.  Trial j in stream s gets
``SeedSequence(seed, spawn_key=(s, j))``, whose words are the 64-bit keys of its
units' counter-based streams.  A trial's draws therefore depend only on (seed, s, j):
not on batch size, order, thread count, or which condition (level, speed, field) it
belongs to.  Trial j of every condition of a scenario draws the same numbers (common
random numbers), so differences between conditions carry no avoidable noise, and a
condition run alone equals the same condition inside any larger run.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import mujoco
import numpy as np

from . import kernels as K
from .checks import checked_by_caller
from .controllers import CONTROLLER_KINDS
from .params import ModelParams, ParameterError, compact
from .plant import Plant
from .pool import firing_rate

__all__ = ["trial_keys", "build_state", "run", "RunResult", "SimulationError", "MovementInputs",
           "ResourceError", "estimate_run_bytes", "check_memory", "available_memory_bytes", "plant_constants"]

# streams: isometric levels (and their calibration, same keys), MVC trials, flexion
STREAM_LEVELS, STREAM_MVC, STREAM_FLEX = 0, 1, 3


class SimulationError(RuntimeError):
    """A trial reached a non-finite state, left the joint's range, or MuJoCo warned."""


class ResourceError(ParameterError):
    """A run that would not fit in this machine's memory; the message names the
    size and what to change."""


# bytes per trial besides the recorded channels: one MjData of the 1-DOF forearm
# (~20 kB, measured with sys.getsizeof-free accounting of its arena) and the
# per-unit state (8 arrays of M x U); rounded up
_PER_TRIAL_BYTES = 64 * 1024


def available_memory_bytes() -> int | None:
    """Memory the kernel says a new allocation can have (MemAvailable), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    return f"{n:.3g} EB"


# the steps a run advances per compiled call (its progress, interruption and EMG granularity)
RUN_CHUNK_STEPS = 1000


def estimate_run_bytes(trials: int, nsteps: int, n_units: int, *, detail: bool = False,
                       plan: bool = False, emg: bool = True, dt: float = 1e-3,
                       chunk_steps: int = RUN_CHUNK_STEPS, learn_bytes: int = 0) -> int:
    """Peak bytes of a run of trials x nsteps: the recorded channels (NCHANNEL float64
    per trial-step, plus 30 % for the measures' temporary copies), the per-trial
    MjData and unit state, the one trial's per-unit detail if kept, the movement
    plan (3 arrays plus the plan's own temporaries, ~12 float64 per step), and the
    surface EMG's buffers (emg.accumulator_bytes: every scenario synthesises it; ~0.3
    MB per trial at the 1 ms step in chunks of 1000 steps, and the detail trial's
    whole EMG).  learn_bytes: the peak of learning the run's feed-forward first
    (feedforward.learning_bytes, 0 if nothing is learned); the learning's arrays are
    freed before the run allocates its own, so the run needs the larger of the two."""
    b = 1.3 * trials * nsteps * K.NCHANNEL * 8 + trials * _PER_TRIAL_BYTES
    if detail:
        b += nsteps * 2 * n_units * (8 + 8 + 1)
    if plan:
        b += 12 * nsteps * 8
    if emg:
        from .emg import accumulator_bytes

        b += accumulator_bytes(trials, min(int(chunk_steps), int(nsteps)), dt, detail_steps=nsteps if detail else 0)
    return int(max(b, learn_bytes))


def check_memory(trials: int, nsteps: int, n_units: int, *, knob: str, detail: bool = False,
                 plan: bool = False, emg: bool = True, dt: float = 1e-3, chunk_steps: int = RUN_CHUNK_STEPS,
                 learn_bytes: int = 0, learn_what: str = "", learn_knob: str = "") -> None:
    """Refuse (ResourceError) a run whose arrays would exceed the available memory,
    before anything is allocated.  knob: what the user should change.  learn_bytes:
    the peak of learning its feed-forward first (estimate_run_bytes), learn_what its
    size in words and learn_knob what to change when the learning is what does not
    fit.  Within checks.inputs_checked() (a budget the caller has checked), nothing."""
    if checked_by_caller():
        return
    need = estimate_run_bytes(trials, nsteps, n_units, detail=detail, plan=plan, emg=emg, dt=dt,
                              chunk_steps=chunk_steps, learn_bytes=learn_bytes)
    avail = available_memory_bytes()
    if avail is not None and need > avail and learn_bytes and need == learn_bytes:
        raise ResourceError(
            f"the feed-forward's learning needs about {fmt_bytes(need)} of memory for this run ({learn_what}), "
            f"more than the {fmt_bytes(avail)} available; {learn_knob}")
    if avail is not None and need > avail:
        raise ResourceError(
            f"this run needs about {fmt_bytes(need)} of memory ({compact(trials)} trial(s) x "
            f"{compact(nsteps)} steps x {K.NCHANNEL} channels), more than the {fmt_bytes(avail)} available; {knob}")


def trial_keys(seed: int, stream, trials, n_muscles: int, n_units: int) -> np.ndarray:
    """Unit stream keys (T, M, U) uint64 for trials (streams[t], trials[t]); stream
    broadcasts against trials (1-D)."""
    trials = np.asarray(trials, dtype=np.int64).reshape(-1)
    streams = np.broadcast_to(np.asarray(stream, dtype=np.int64), trials.shape)
    keys = np.empty((trials.size, n_muscles, n_units), dtype=np.uint64)
    for t, (s, j) in enumerate(zip(streams, trials)):
        ss = np.random.SeedSequence(int(seed), spawn_key=(int(s), int(j)))
        keys[t] = ss.generate_state(n_muscles * n_units, dtype=np.uint64).reshape(n_muscles, n_units)
    return keys


# per-unit state, each (T, M, U): the group kernels.simulate updates in place
State = K.UnitState


def plant_constants(params: ModelParams, plant: Plant, n_muscles: int = 2, *, static: bool = False):
    """The muscles' constants (kernels.MuscleConstants) for runs on this plant at its
    step (static: without a step, for the noise-free static relations), built once
    and kept on the plant (plant.derived.muscles)."""
    dt = None if static else plant.dt
    return plant.derived.muscles.get((params, dt, n_muscles), lambda: K.muscle_constants(params, dt, n_muscles))


def build_state(params: ModelParams, keys: np.ndarray, e_init: np.ndarray, lmtc: np.ndarray,
                dt: float | None = None, constants=None):
    """Units at static equilibrium for their initial excitation e_init (T, M) at
    musculotendon lengths lmtc (T, M): gamma at c nFR, nFR at its noise-free mean
    FR/FR_max/2, lce where F_se = q Fmax F_isom (CE velocity zero).  Recruited units'
    first discharge falls at a uniformly random phase of their first ISI.
    Returns (State, (rte, fmax, kse), mp): the state and, unpacked, the muscles'
    constants (kernels.MuscleIn less the keys).  dt (s): the step, which the common
    input's filter needs (pool.common_input_sd > 0); its filter starts at rest.
    constants: the muscles' constants (kernels.MuscleConstants for these parameters,
    dt and M), when the caller holds them (plant_constants); else built here."""
    T, M, U = keys.shape
    rte, fmax, kse, mp = constants if constants is not None else K.muscle_constants(params, dt, M)
    fr = firing_rate(np.asarray(e_init, float)[..., None], rte[None], params.pool)  # (T, M, U)
    n = 0.5 * fr / params.pool.max_rate_pps
    g = params.muscle.c_mol_l * n
    lm = np.broadcast_to(np.asarray(lmtc, float)[..., None], (T, M, U))
    lce = np.empty(T * M * U)
    K.equilibrium_lce(lm.ravel().copy(), g.ravel().copy(),
                      np.broadcast_to(fmax, (T, M, U)).ravel().copy(),
                      np.broadcast_to(kse, (T, M, U)).ravel().copy(), mp, lce)
    u0 = np.empty(T * M * U)
    K.first_uniforms(keys.ravel(), u0)
    with np.errstate(divide="ignore"):
        tn = np.where(fr > 0, u0.reshape(T, M, U) / np.where(fr > 0, fr, 1.0), np.inf)
    c = np.ones((T, M, U), dtype=np.uint64)  # draw 0 was the phase
    st = State(g=g.copy(), l=lce.reshape(T, M, U), n=n.copy(), tn=tn, c=c,
               out_f=np.zeros((T, M, U)), out_q=np.zeros((T, M, U)),
               out_s=np.zeros((T, M, U), dtype=np.uint8), out_j=np.zeros((T, M, U)), ci=np.zeros((T, M, 2)),
               ts=np.zeros((T, M, U)))
    return st, (rte, fmax, kse), mp


@dataclass
class MovementInputs:
    """What a moving run needs (built by :mod:`neuroelbow.movement`): the controller
    and field as the compiled loop takes them, and the initial state."""

    control: K.ControlIn  # kind, plan, constants, inverse table, field (see kernels.ControlIn)
    theta0_rad: float
    e_init: np.ndarray  # (2,) excitations at t = 0
    feedforward: dict = field(default_factory=dict)  # how the feed-forward was made (movement.build_inputs)


@dataclass
class RunResult:
    """hist (T, NCHANNEL, nsteps); detail: per-unit force/q/spikes of one trial."""

    hist: np.ndarray
    dt: float
    detail: dict | None = None
    keys: np.ndarray | None = field(default=None, repr=False)
    # run(count_window=...): each trial's discharges per unit (T, M, U) int32 in the
    # steps count_window[i, 0] <= k < count_window[i, 1] (T, 2), and the units'
    # recruitment thresholds rte (M, U) (a unit is recruited while E >= rte)
    window_discharges: np.ndarray | None = field(default=None, repr=False)
    count_window: np.ndarray | None = field(default=None, repr=False)
    rte: np.ndarray | None = field(default=None, repr=False)
    # run(emg=...): the surface EMG's per-trial features and the recorded trial's EMG
    # (neuroelbow.emg.EmgResult)
    emg: object | None = field(default=None, repr=False)

    def channel(self, name: str) -> np.ndarray:
        """One channel (T, nsteps) by name, one of kernels.CHANNELS."""
        return self.hist[:, K.CHANNELS.index(name), :]

    @property
    def time_s(self) -> np.ndarray:
        return np.arange(self.hist.shape[2]) * self.dt


def run(params: ModelParams, plant: Plant, keys: np.ndarray, nsteps: int, *,
        excitation: np.ndarray | None = None, movement: MovementInputs | None = None,
        detail_trial: int = -1, progress=None, chunk_steps: int = RUN_CHUNK_STEPS,
        isi_cv=None, rate_mode=(False, False), count_window=None, emg=None, emg_window=None) -> RunResult:
    """Run T = len(keys) trials for nsteps of the plant's dt.

    Isometric (the joint held by MuJoCo's `hold` constraint) when excitation (T, 2)
    is given; moving under the movement controller when movement is given.
    progress, if given, is called with the fraction done after each chunk.
    isi_cv: (flexor, extensor) ISI CVs (default: pool.isi_cv for both), e.g. (0.2, 0)
    to leave only the flexor's discharge noise; rate_mode: per muscle, no discharges
    at all, each unit stimulated continuously at its noise-free mean rate (a
    Hill-only muscle).  Both serve the variance attribution (movement.ATTRIBUTION).
    count_window: (k0, k1), or one such pair per trial (T, 2): count each unit's
    discharges in the trial's steps k0 <= k < k1 (RunResult.window_discharges; the
    active-unit measures); the run's other results are the same with or without.
    emg: an emg.EmgModel: synthesise the surface EMG of both muscles
    (RunResult.emg: its features over each trial's emg_window (k0, k1) of steps, or
    one pair per trial; default count_window, else the whole run; and the detail
    trial's whole EMG); the run's other results are the same with or without."""
    if (excitation is None) == (movement is None):
        raise ValueError("give exactly one of excitation (isometric) or movement")
    if plant.plant_params != params.plant:
        # one source of truth: the plant was built from these parameters, or the
        # hold angle and l_mtc reference would disagree between MuJoCo and the muscles
        raise ValueError(f"the plant was loaded with {plant.plant_params}, but the run's parameters say "
                         f"{params.plant}; load the plant from params.plant (neuroelbow.Model does)")
    T = keys.shape[0]
    check_memory(T, int(nsteps), keys.shape[2], detail=0 <= detail_trial < T, emg=emg is not None, dt=plant.dt,
                 chunk_steps=int(chunk_steps), knob="run fewer trials or shorter ones")
    isometric = excitation is not None
    r_f, r_e = plant.moment_arms_m
    theta_ref = math.radians(params.plant.theta_ref_deg)
    lref = params.muscle.l_mtc_ref_m
    if isometric:
        control = CONTROLLER_KINDS["constant"].pack(e0=excitation, trials=T)
        theta0 = math.radians(params.plant.hold_angle_deg)
        e_init = control.e0
    else:
        theta0 = movement.theta0_rad
        e_init = np.broadcast_to(movement.e_init, (T, 2))
        control = movement.control
        if min(control.plan.angle.size, control.plan.speed.size, control.plan.torque.size) < nsteps:
            raise ValueError("the movement plan is shorter than the run")
    control = K.conform(control)
    lmtc0 = np.array([lref - r_f * (theta0 - theta_ref), lref + r_e * (theta0 - theta_ref)])
    st, (rte, fmax, kse), mp = build_state(params, keys, e_init, np.broadcast_to(lmtc0, (T, 2)), dt=plant.dt,
                                           constants=plant_constants(params, plant))
    cvs = np.full(2, params.pool.isi_cv) if isi_cv is None else np.asarray(isi_cv, float).reshape(2)
    if not (np.all(np.isfinite(cvs)) and np.all((cvs >= 0) & (cvs <= 0.5))):
        raise ValueError(f"isi_cv={isi_cv!r} must be two CVs in [0, 0.5]")
    pool = params.pool
    if pool.stimulation == "pulse" and pool.pulse_area == "matched" and np.any((cvs != 0) & (cvs != pool.isi_cv)):
        raise ValueError(f"isi_cv={isi_cv!r}: under pool.pulse_area='matched' each muscle's ISI CV must be 0 or "
                         f"pool.isi_cv={pool.isi_cv!r}, the CV its pulse area is matched at")
    muscles = K.conform(K.MuscleIn(rte=rte, fmax=fmax, kse=kse, keys=keys, mp=mp, isi_cv=cvs,
                                   rate_mode=np.asarray(rate_mode, dtype=np.uint8).reshape(2)))
    trials = plant.make_trials(T, isometric=isometric, theta0_rad=theta0)
    lo, hi = plant.range_rad
    margin = math.radians(5.0)  # the soft joint limit may be pressed a little; beyond this is a fault
    s_angle, s_velocity, s_torque = (int(a) for a in plant.sensor_offsets())
    plant_in = K.conform(K.PlantIn(
        mj_step=plant.mj_step_address, model=plant.model._address, addrs=trials.addrs,
        s_angle=s_angle, s_velocity=s_velocity, s_torque=s_torque, r_flex=r_f, r_ext=r_e,
        theta_ref=theta_ref, lmtc_ref=lref, q_lo=lo - margin, q_hi=hi + margin))
    U = keys.shape[2]
    if not 0 <= detail_trial < T:
        detail_trial = -1
    ndet = nsteps if detail_trial >= 0 else 0
    ndelay = control.feedback.delay_steps + 1
    out = K.Outputs(hist=np.zeros((T, K.NCHANNEL, nsteps)), err=np.zeros((T, K.NERR)),
                    det_trial=detail_trial, det_f=np.zeros((ndet, 2, U)), det_q=np.zeros((ndet, 2, U)),
                    det_s=np.zeros((ndet, 2, U), np.uint8),
                    buf_angle=np.full((T, ndelay), theta0), buf_speed=np.zeros((T, ndelay)))
    if count_window is not None:
        # a writable copy always: a (T, 2) window broadcast is a read-only view, which numba
        # types apart, so the loop would be compiled a second time for it (a study's chunks)
        win_k = np.array(np.broadcast_to(np.asarray(count_window, dtype=np.int64), (T, 2)), order="C")
        out = out._replace(win_k=win_k, win_n=np.zeros((T, keys.shape[1], U), dtype=np.int32))
    acc = None
    if emg is not None:
        from .emg import EmgAccumulator

        acc = EmgAccumulator(emg, params, keys, plant.dt, int(chunk_steps), int(nsteps),
                             window=emg_window if emg_window is not None else count_window,
                             detail_trial=detail_trial)
        out = out._replace(**acc.outputs())
    hist, err = out.hist, out.err
    for k0 in range(0, int(nsteps), int(chunk_steps)):
        k1 = min(int(nsteps), k0 + int(chunk_steps))
        K.simulate(k0, k1, plant.dt, plant_in, muscles, st, control, out)
        if acc is not None:
            acc.consume(k0, k1)
        check_warnings(trials.warnings, k0, k1, plant.dt, skip=err[:, K.E_CODE] != K.ERR_NONE)
        if progress is not None:
            progress(k1 / nsteps)
    bad = np.flatnonzero(err[:, K.E_CODE] != K.ERR_NONE)
    if bad.size:
        i = bad[0]
        k = int(err[i, K.E_STEP])
        code = err[i, K.E_CODE]
        value = err[i, K.E_VALUE]
        if code == K.ERR_NONFINITE:
            what = "a non-finite state (force + angle + speed = %r)" % value
        elif code == K.ERR_RESET:
            what = ("MuJoCo resetting the joint from %.2f deg (a bad acceleration: the step was not "
                    "integrated)" % math.degrees(value))
        else:
            what = ("the joint leaving its range (angle %.2f deg, range %.1f..%.1f deg)"
                    % (math.degrees(value), math.degrees(lo), math.degrees(hi)))
        raise SimulationError(
            f"trial {i} stopped at t = {k * plant.dt:.3f} s with {what}; flexor force "
            f"{hist[i, K.CH_F_FLEX, k]:.4g} N, extensor force {hist[i, K.CH_F_EXT, k]:.4g} N "
            f"({bad.size} of {T} trials failed)")
    detail = None
    if detail_trial >= 0:
        detail = {"trial": detail_trial, "unit_force_n": out.det_f, "active_state": out.det_q,
                  "spikes": out.det_s}
    emg_res = acc.result() if acc is not None else None
    if count_window is not None:
        return RunResult(hist=hist, dt=plant.dt, detail=detail, keys=keys, window_discharges=out.win_n,
                         count_window=out.win_k, rte=rte, emg=emg_res)
    return RunResult(hist=hist, dt=plant.dt, detail=detail, keys=keys, emg=emg_res)


def check_warnings(warnings, k0: int, k1: int, dt: float, skip) -> None:
    """Turn any MuJoCo warning a trial's mjData counted (warnings: each trial's
    counters, Trials.warnings) into a SimulationError naming the trial and the chunk
    (MuJoCo only counts warnings; it does not stop).  Trials the compiled loop
    already stopped (skip) report their own, earlier cause."""
    for i, w in enumerate(warnings):
        if skip[i] or not w[:, 1].any():
            continue
        j = int(np.flatnonzero(w[:, 1])[0])
        raise SimulationError(
            f"trial {i}: MuJoCo warned {mujoco.mjtWarning(j).name} ({int(w[j, 1])} time(s), info {int(w[j, 0])}) "
            f"between t = {k0 * dt:.3f} s and {k1 * dt:.3f} s; the run is not trustworthy")
