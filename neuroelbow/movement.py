"""Slow flexion under muscle control (docs/model.md §5): plan, controller, fields, measures.

The controller stands for the nervous system:
(a) feed-forward: an inverse model turns the torque the plan needs (inertia x planned
    acceleration + joint damping x planned speed + the resistive field at the planned
    speed + gravity) into flexor and extensor forces above a co-contraction force,
    and each force into an excitation through the inverse of that muscle's static
    (noise-free) force-excitation relation at its current length;
(b) feedback (optional): delayed PD on angle and speed error, added to the torque.

:func:`build_inputs` hands the compiled loop a ``kernels.ControlIn`` of kind
CTRL_MOVEMENT: the plan (plan_angle, plan_speed, plan_torque), the constants (kp,
kd, f_cc, delay_steps, feedback), the inverse table and its grid, and the field
(field_kind from ``FIELDS``, field_level, field_omega0).  The kernel's branch for
it is in ``kernels.simulate``; the field's torque in ``kernels.field_torque``, whose
twin is ``Field.torque`` here (kernels' module docstring: adding a field or a law).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import engine
from . import kernels as K
from . import measures as M
from .params import ModelParams, ParameterError, bad_value, compact
from .plant import ANGLE_TOL_RAD, Plant

# field name -> the kernel's FIELD_* code (its torque: kernels.field_torque, twin Field.torque)
FIELDS = {"load": K.FIELD_LOAD, "coulomb": K.FIELD_COULOMB, "viscous": K.FIELD_VISCOUS, "none": K.FIELD_NONE}
# the default field: a pure torque, which adds no impedance of its own (see Field)
DEFAULT_FIELD = "load"
# names an earlier version used, for a one-line error that says what they became
RENAMED_FIELDS = {"constant": "coulomb"}


@dataclass(frozen=True)
class FlexionPlan:
    """A planned slow flexion: hold, minimum-jerk ramp to a constant speed, constant
    speed, minimum-jerk ramp down, hold."""

    start_deg: float = 40.0
    amplitude_deg: float = 40.0
    speed_deg_s: float = 5.0
    ramp_s: float = 0.5
    hold_before_s: float = 0.5
    hold_after_s: float = 1.5

    def validate(self, plant: Plant, window_s: float | None = None) -> None:
        """Refuses a plan outside the joint range, and one whose constant-speed phase
        is shorter than 1 s or than the CV window window_s (naming the amplitude it
        needs)."""
        lo, hi = (math.degrees(x) for x in plant.range_rad)
        tol = math.degrees(ANGLE_TOL_RAD)
        for name in ("speed_deg_s", "amplitude_deg", "start_deg", "ramp_s", "hold_before_s", "hold_after_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad_value(name, v, "is not a finite number")
        if not self.speed_deg_s > 0:
            raise bad_value("speed_deg_s", self.speed_deg_s, "must be > 0")
        if not self.amplitude_deg > 0:
            raise bad_value("amplitude_deg", self.amplitude_deg, "must be > 0")
        if not (self.ramp_s > 0 and self.hold_before_s >= 0 and self.hold_after_s >= 0.2):
            raise ParameterError(f"ramp_s must be > 0, hold_before_s >= 0 and hold_after_s >= 0.2 s "
                                 f"(the final angle is measured over its last 0.2 s)")
        if not lo - tol <= self.start_deg <= hi + tol:
            raise ParameterError(f"start {self.start_deg!r} deg is outside the joint range {lo:.0f}..{hi:.0f} deg",
                                 name="start_deg", value=self.start_deg,
                                 what=f"is outside the joint range {lo:.0f}..{hi:.0f} deg")
        if self.start_deg + self.amplitude_deg > hi + tol:
            raise ParameterError(
                f"start {self.start_deg:g} deg + amplitude {self.amplitude_deg:g} deg = "
                f"{self.start_deg + self.amplitude_deg:g} deg leaves the joint range {lo:.0f}..{hi:.0f} deg")
        if self.constant_s < 1.0:
            raise ParameterError(
                f"amplitude {self.amplitude_deg:g} deg at {self.speed_deg_s:g} deg/s leaves "
                f"{self.constant_s:.2f} s at constant speed; at least 1 s is needed "
                f"(amplitude >= {self.speed_deg_s * (1 + self.ramp_s):g} deg)")
        if window_s is not None and self.constant_s < window_s - 1e-9:
            raise ParameterError(
                f"amplitude {self.amplitude_deg:g} deg at {self.speed_deg_s:g} deg/s leaves "
                f"{self.constant_s:.2f} s at constant speed, shorter than the {window_s:g} s CV window; "
                f"it needs amplitude >= {self.speed_deg_s * (window_s + self.ramp_s):g} deg (or a shorter "
                f"window)", name="amplitude_deg", value=self.amplitude_deg,
                what=f"deg at {self.speed_deg_s:g} deg/s leaves {self.constant_s:.2f} s at constant speed, shorter "
                     f"than the {window_s:g} s CV window; it needs amplitude >= "
                     f"{self.speed_deg_s * (window_s + self.ramp_s):g} deg (or a shorter --window)")

    def nsteps(self, dt: float) -> int:
        """Samples of the plan (and of its run) at dt."""
        return int(round(self.duration_s / dt)) + 1

    @property
    def constant_s(self) -> float:
        return (self.amplitude_deg - self.speed_deg_s * self.ramp_s) / self.speed_deg_s

    @property
    def duration_s(self) -> float:
        return self.hold_before_s + 2 * self.ramp_s + self.constant_s + self.hold_after_s

    def constant_window(self) -> tuple[float, float]:
        """(start, end) in s of the constant-speed phase."""
        t0 = self.hold_before_s + self.ramp_s
        return t0, t0 + self.constant_s

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Planned angle (rad), speed (rad/s), acceleration (rad/s^2) at t = k dt."""
        n = self.nsteps(dt)
        t = np.arange(n) * dt
        v = math.radians(self.speed_deg_s)
        tr = self.ramp_s
        t1 = self.hold_before_s
        t2 = t1 + tr
        t3 = t2 + self.constant_s
        t4 = t3 + tr
        s = lambda x: 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5  # minimum-jerk 0 -> 1
        ds = lambda x: (30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4)
        w = np.zeros(n)
        a = np.zeros(n)
        up = (t >= t1) & (t < t2)
        x = (t[up] - t1) / tr
        w[up], a[up] = v * s(x), v * ds(x) / tr
        w[(t >= t2) & (t < t3)] = v
        dn = (t >= t3) & (t < t4)
        x = (t[dn] - t3) / tr
        w[dn], a[dn] = v * (1 - s(x)), -v * ds(x) / tr
        theta = math.radians(self.start_deg) + np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)])
        # the integral of the ramps is exactly v tr / 2 each; rescale the tiny
        # quadrature error so the plan ends at start + amplitude
        th0 = math.radians(self.start_deg)
        theta = th0 + (theta - th0) * math.radians(self.amplitude_deg) / (theta[-1] - th0)
        return theta, w, a




@dataclass(frozen=True)
class Field:
    """Resistive torque applied in MuJoCo (qfrc_applied), as an exoskeleton would.

    * ``load``: -level N m at every speed, like a weight on a pulley that opposes
      flexion.  A pure torque: it adds no stiffness or damping to the joint (its
      derivative in omega is 0), so all it changes is the force the flexor must
      hold.  The default, because it isolates the question this tool asks: more
      force from the same motor units.
    * ``coulomb``: -level sign(omega), smoothed as -level tanh(omega / omega0),
      omega0 = ``omega0_deg_s`` (default 1 deg/s).  Away from zero speed it is the
      load; within ~omega0 of zero speed it is a damper of level / omega0
      N m s/rad (57 N m s/rad per N m at 1 deg/s), which damps every dip of the
      speed toward 0.
    * ``viscous``: -level omega (level in N m s/rad): adds level to the joint's
      damping at every speed.
    * ``none``: no field.
    """

    kind: str = DEFAULT_FIELD
    level: float = 0.0
    omega0_deg_s: float = 1.0

    def validate(self):
        if self.kind in RENAMED_FIELDS:
            what = (f"is now called {RENAMED_FIELDS[self.kind]!r} (-R tanh(omega / omega0)); "
                    f"'load' is a constant -R")
            raise ParameterError(f"field {self.kind!r} {what}", name="field", value=self.kind, what=what)
        if self.kind not in FIELDS:
            raise ParameterError(f"field {self.kind!r} is unknown; allowed: {', '.join(FIELDS)}",
                                 name="field", value=self.kind, what=f"is unknown; allowed: {', '.join(FIELDS)}")
        if isinstance(self.level, bool) or not isinstance(self.level, (int, float)) or not math.isfinite(self.level):
            raise bad_value("resistance_nm", self.level, "is not a finite number")
        if self.level < 0:
            raise bad_value("resistance_nm", self.level, "must be >= 0")
        if not (isinstance(self.omega0_deg_s, (int, float)) and math.isfinite(self.omega0_deg_s)
                and self.omega0_deg_s > 0):
            raise bad_value("field_omega0_deg_s", self.omega0_deg_s, "must be > 0")

    def torque(self, omega: np.ndarray) -> np.ndarray:
        """The field's torque (N m) at joint speeds omega (rad/s): kernels.field_torque's twin."""
        omega = np.asarray(omega, float)
        if self.kind == "load":
            return np.full_like(omega, -self.level)
        if self.kind == "coulomb":
            return -self.level * np.tanh(omega / math.radians(self.omega0_deg_s))
        if self.kind == "viscous":
            return -self.level * omega
        return np.zeros_like(omega)

    def damping_nms_per_rad(self, omega) -> np.ndarray:
        """What the field adds to the joint's damping at speeds omega (rad/s): -d torque / d omega."""
        omega = np.asarray(omega, float)
        if self.kind == "coulomb":
            w0 = math.radians(self.omega0_deg_s)
            return self.level / w0 / np.cosh(omega / w0) ** 2
        return np.full_like(omega, self.level if self.kind == "viscous" else 0.0)


def inverse_table(params: ModelParams, plant: Plant):
    """E(l_mtc, F): inverse of the static force-excitation relation over the lengths the
    joint range allows.  Returns (table (nl, nf), grid (l0, dl, df), MVC force at
    l_mtc_ref).  Where a force exceeds what a length allows, E saturates at 100."""
    lo, hi = plant.range_rad
    return _inverse_table(params, max(plant.moment_arms_m), lo, hi)


@functools.lru_cache(maxsize=8)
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
    F = K.static_force(egrid[None, :], lens[:, None], params)  # (nl, ne)
    mvc_ref = float(K.static_force(100.0, lref, params))
    df = float(F[:, -1].max()) / (nf - 1)
    fgrid = np.arange(nf) * df
    table = np.empty((nl, nf))
    for i in range(nl):
        f = np.maximum.accumulate(F[i])  # monotone by construction; guard round-off
        table[i] = np.interp(fgrid, f, egrid)
    table.setflags(write=False)
    return table, np.array([lmin, lens[1] - lens[0], df]), mvc_ref


def _einv(force, lmtc, table, grid):
    """The inverse static relation E(l_mtc, F) over arrays of one shape."""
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


def _noise_free(params: ModelParams) -> ModelParams:
    """params without the noise sources the internal model and the impedance probe
    leave out: ISI noise and the common synaptic input."""
    return dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0, common_input_sd=0.0))


def _lmtc(params, plant, theta):
    """(..., 2): the flexor's and extensor's musculotendon lengths (m) at joint angles
    theta (rad): the flexor shortens with flexion, the extensor lengthens."""
    r_f, r_e = plant.moment_arms_m
    d = np.asarray(theta, float) - math.radians(params.plant.theta_ref_deg)
    lref = params.muscle.l_mtc_ref_m
    return np.stack([lref - r_f * d, lref + r_e * d], axis=-1)


def _muscle_forces(plant, tau, cc):
    """(..., 2): the flexor's and extensor's forces (N) for the joint torque tau (N m)
    above the co-contraction cc (N, scalar or like tau): the agonist carries it."""
    r_f, r_e = plant.moment_arms_m
    cc = np.broadcast_to(cc, np.shape(tau))
    return np.stack([cc + np.maximum(tau, 0.0) / r_f, cc + np.maximum(-tau, 0.0) / r_e], axis=-1)


class _InternalModel:
    """The controller's internal model along a plan: the noise-free muscles (no ISI
    noise, no common input), every unit stimulated at its noise-free mean rate (rate
    mode), their CE and tendon moving with the planned l_mtc (m) and its rate (m/s)."""

    def __init__(self, params, plant, theta, w, dt):
        self.params = _noise_free(params)
        self.dt = dt
        r_f, r_e = plant.moment_arms_m
        self.lm = _lmtc(self.params, plant, theta)
        self.vm = np.stack([-r_f * w, r_e * w], axis=1)

    def start(self, e0):
        """A fresh state in equilibrium at excitations e0 (2,) and the plan's first length."""
        keys = np.zeros((1, 2, self.params.pool.n_units), np.uint64)  # rate mode draws nothing
        st, (rte, fmax, kse), mp = engine.build_state(self.params, keys, np.asarray(e0, float)[None, :],
                                                      self.lm[:1])
        mus = K.conform(K.MuscleIn(rte=rte, fmax=fmax, kse=kse, keys=keys, mp=mp, isi_cv=np.zeros(2),
                                   rate_mode=np.ones(2, np.uint8)))
        return mus, st

    def forces(self, E, run=None, k0=0):
        """(len(E), 2) forces (N) with excitations E (len(E), 2) from step k0 on, from
        run = (mus, st) (a fresh start at E[0] if None; the state advances in place)."""
        mus, st = run if run is not None else self.start(E[0])
        k1 = k0 + E.shape[0]
        F = np.empty((E.shape[0], 2))
        K.run_muscles_along(self.dt, np.ascontiguousarray(E), np.ascontiguousarray(self.lm[k0:k1]),
                            np.ascontiguousarray(self.vm[k0:k1]), mus, st, F)
        return F

    def muscle_damping(self, plant, E):
        """(len(E),) the muscles' share of the joint's damping (N m s/rad) along a
        fresh run with excitations E: r_f^2 and r_e^2 times each muscle's
        force-velocity damping at each step (kernels.run_muscles_along_damping)."""
        mus, st = self.start(E[0])
        F, D = np.empty((E.shape[0], 2)), np.empty((E.shape[0], 2))
        K.run_muscles_along_damping(self.dt, np.ascontiguousarray(E), np.ascontiguousarray(self.lm),
                                    np.ascontiguousarray(self.vm), mus, st, F, D)
        r = np.asarray(plant.moment_arms_m, float)
        return D @ (r * r)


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
    E, _, info = _learn_excitation(params, plant, theta, w, f_need, lead_s=lead_s, gain=gain,
                                   cutoff_hz=cutoff_hz, iterations=iterations, dt=dt)
    return E, info


def _learn_excitation(params, plant, theta, w, f_need, *, lead_s=FF_LEAD_S, gain=FF_GAIN,
                      cutoff_hz=FF_CUTOFF_HZ, iterations=FF_ITERATIONS, dt=None):
    """feedforward_excitation's learning: (E, the internal model's forces with E, info)."""
    from scipy import signal

    dt = plant.dt if dt is None else dt
    # the internal model is noise-free: no common synaptic input either
    model = _InternalModel(params, plant, theta, w, dt)
    table, grid, _ = inverse_table(model.params, plant)
    lm = model.lm
    e_target = _einv(f_need, lm, table, grid)
    E = e_target.copy()
    d = max(1, int(round(lead_s / dt)))
    sos = signal.butter(2, cutoff_hz, fs=1.0 / dt, output="sos")
    for it in range(iterations + 1):
        F = model.forces(E)
        if it == iterations:
            break
        dE = signal.sosfiltfilt(sos, e_target - _einv(F, lm, table, grid), axis=0)
        E[:-d] += gain * dE[d:]
        E[-d:] += gain * dE[-1:]
        np.clip(E, 0.0, 100.0, out=E)
    err = float(np.abs(signal.sosfiltfilt(sos, f_need - F, axis=0)).max())
    return E, F, {"iterations": iterations, "residual_force_error_n": err}


# The co-contraction schedule (cocontraction_schedule; docs/model.md §6.3.2).  The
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


def _map_cores(fn, items) -> list:
    """[fn(x) for x in items], run in up to os.cpu_count() threads (fn's work must be
    numba code that releases the GIL, and independent per item); the results in
    items' order, so identical to the loop's."""
    items = list(items)
    n = min(len(items), os.cpu_count() or 1)
    if n <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="neuroelbow-ff") as ex:
        return list(ex.map(fn, items))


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
    co-contraction; then run the internal model once more, and every FF_CC_SEGMENT_S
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

    Returns (E, info): info = {"iterations", "cocontraction_levels",
    "cocontraction_switches", "torque_impulse_error_max_nms" (the largest
    accumulated torque error of the internal model's run), "angle_lag_max_deg" (its
    largest predicted lag)}.  Cost: 9 learnings and 9 runs of the internal model."""
    r_f, r_e = plant.moment_arms_m
    dt = plant.dt if dt is None else dt
    n = tau.size
    ccs = np.broadcast_to(cc, tau.shape)
    model = _InternalModel(params, plant, theta, w, dt)
    factors = 1.0 + span_pct / 100.0 * np.linspace(-1.0, 1.0, FF_CC_LEVELS)

    def torque_error(F, k0=0):  # the internal model's joint torque less the plan's (N m), from step k0
        return r_f * F[:, 0] - r_e * F[:, 1] - tau[k0:k0 + F.shape[0]]

    # the levels' learnings are independent (each its own internal-model runs, numba
    # without the GIL): learned side by side on the cores, the same numbers in order
    learned = _map_cores(lambda fac: _learn_excitation(params, plant, theta, w, _muscle_forces(plant, tau, fac * ccs),
                                                       dt=dt), factors)
    levels = [E_j for E_j, _, _ in learned]
    errors = [torque_error(F_j) for _, F_j, _ in learned]
    seg = max(1, int(round(FF_CC_SEGMENT_S / dt)))
    xf = max(1, int(round(FF_CC_CROSSFADE_S / dt)))
    starts = np.arange(0, n, seg)
    nominal = FF_CC_LEVELS // 2
    # the joint's damping along the plan (N m s/rad): the muscles' force-velocity
    # damping at the nominal level (the internal model's state) plus b_ext; a torque
    # error e then moves the damping-dominated arm at e / B, so the angle's lag is
    # the integral of e / B, not of e (B is ~5 at rest and ~2 at 5 deg/s)
    bj = model.muscle_damping(plant, levels[nominal]) + np.broadcast_to(b_ext, tau.shape)
    E = np.empty((n, 2))
    switch_cost = math.radians(FF_CC_SWITCH_DEG)
    cur, run, lag, impulse, worst, worst_nms, switches = nominal, None, 0.0, 0.0, 0.0, 0.0, 0
    for s, k0 in enumerate(starts):
        k1 = min(n, k0 + seg)
        best = None
        # each candidate level run over the segment from the run's own state (its
        # crossfade from the current level included): the lag it would leave
        for j in range(FF_CC_LEVELS):
            Ej = levels[j][k0:k1].copy()
            if s and j != cur:
                x = min(xf, k1 - k0)
                wgt = ((np.arange(x) + 0.5) / x)[:, None]
                Ej[:x] = (1.0 - wgt) * levels[cur][k0:k0 + x] + wgt * levels[j][k0:k0 + x]
            rj = (run[0], type(run[1])(*(a.copy() for a in run[1]))) if s else model.start(levels[j][0])
            err = torque_error(model.forces(Ej, rj, k0), k0)
            acc = lag + np.cumsum(err / bj[k0:k1]) * dt
            cost = abs(float(acc[-1])) + switch_cost * (s > 0 and j != cur)
            if best is None or cost < best[0]:
                best = (cost, j, Ej, rj, err, acc)
        _, nxt, E[k0:k1], run, err, acc = best
        switches += s > 0 and nxt != cur
        cur = nxt
        imp = impulse + np.cumsum(err) * dt
        worst = max(worst, float(np.abs(acc).max()))
        worst_nms = max(worst_nms, float(np.abs(imp).max()))
        lag, impulse = float(acc[-1]), float(imp[-1])
    return E, {"iterations": learned[-1][2]["iterations"], "cocontraction_levels": FF_CC_LEVELS,
               "cocontraction_switches": switches, "torque_impulse_error_max_nms": worst_nms,
               "angle_lag_max_deg": math.degrees(worst)}


_PLAN_MEMO: dict = {}
PLAN_MEMO_BYTES = 64 * 2 ** 20


def _dynamic_plan(params, plant, theta, w, tau, cc, b_ext=0.0):
    """Memoised _learn_plan: the attribution variants, the impedance twins and a
    sweep's repeated cells reuse the feed-forward of the same plan.  The key is
    everything the internal model reads (not the ISI noise or the feedback)."""
    import hashlib

    ident = dataclasses.replace(_noise_free(params), controller=dataclasses.replace(params.controller, feedback=False))
    h = hashlib.sha256()
    for a in (theta, w, tau, np.broadcast_to(cc, tau.shape), np.broadcast_to(b_ext, tau.shape)):
        h.update(np.ascontiguousarray(a, float).tobytes())
    key = (ident, plant.dt, plant.moment_arms_m, h.hexdigest())
    if key not in _PLAN_MEMO:
        _PLAN_MEMO[key] = _learn_plan(params, plant, theta, w, tau, cc, b_ext)
        # oldest out first, beyond PLAN_MEMO_BYTES (a study's chunks mix conditions,
        # so its plans must outlive a chunk; one 37.5 s plan is 0.6 MB)
        while len(_PLAN_MEMO) > 1 and sum(v[0].nbytes for v in _PLAN_MEMO.values()) > PLAN_MEMO_BYTES:
            _PLAN_MEMO.pop(next(iter(_PLAN_MEMO)))
    E, info = _PLAN_MEMO[key]
    return E.copy(), dict(info)


# the feed-forward is learned at this step whatever the plant's (and resampled to it),
# so that a run at another time step gets the same plan: the co-contraction schedule's
# choices are discrete, and the internal model's rounding at another step would move
# them (and the arm's mean speed, within the schedule's ~3 % tracking band)
FF_LEARN_DT_S = 1e-3


def _learn_plan(params, plant, theta, w, tau, cc, b_ext=0.0):
    """controller.feedforward = "dynamic": each muscle's force (its co-contraction
    plus its share of the plan's torque) turned into excitations by the internal
    model, at FF_LEARN_DT_S: along the co-contraction schedule
    (cocontraction_schedule) where controller.cocontraction_span_pct > 0, else at the
    fixed co-contraction (feedforward_excitation).  Returns ((2, nsteps)
    excitations at plant.dt, info)."""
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
        E, info = feedforward_excitation(params, plant, theta, w, _muscle_forces(plant, tau, cc), dt=dt)
    return np.ascontiguousarray(E.T), info


def _plan_forces(params, plant, plan: FlexionPlan, field: Field):
    """The plan sampled at plant.dt and what it asks of the muscles: (theta, w, tau,
    f_cc, load, cc), the planned torque (N m), the co-contraction force (N), the
    agonist's force above it (N) and each muscle's co-contraction along the plan."""
    ctl = params.controller
    theta, w, a = plan.sample(plant.dt)
    _, _, fmax_static = inverse_table(params, plant)
    tau = (plant.inertia_kg_m2 * a + plant.damping_nms * w - field.torque(w) - plant.gravity_torque_nm(theta)
           - plant.spring_torque_nm(theta))
    f_cc = ctl.cocontraction_pct_mvc / 100.0 * fmax_static
    load = _muscle_forces(plant, tau, 0.0).sum(axis=-1)  # the agonist's force above co-contraction
    cc = f_cc + ctl.cocontraction_load_gain * load
    return theta, w, tau, f_cc, load, cc


def check_inputs(params, plant, plan: FlexionPlan, field: Field) -> None:
    """What build_inputs refuses, without learning the feed-forward: a plan whose
    torque either muscle cannot deliver at full excitation (ParameterError)."""
    theta, _, tau, _, _, cc = _plan_forces(params, plant, plan, field)
    _check_feasible(params, plant, theta, tau, cc, field)


def build_inputs(params, plant, plan: FlexionPlan, field: Field, *, ext_torque=None):
    """The controller's inputs for plan against field, with params.controller (the
    one source of the controller's constants).  Refuses a plan the muscles cannot
    carry out: a torque beyond what either muscle delivers at full excitation."""
    ctl = params.controller
    theta, w, tau, f_cc, load, cc = _plan_forces(params, plant, plan, field)
    table, grid, fmax_static = inverse_table(params, plant)
    # the mechanisms, off by default (empty rows: the kernel uses f_cc and gain 1)
    plan_cc = cc if ctl.cocontraction_load_gain > 0 else np.zeros(0)
    plan_gain = np.zeros(0)
    if ctl.feedback_gain_scaling > 0 and f_cc > 0:
        plan_gain = ((cc + load) / cc) ** ctl.feedback_gain_scaling
    _check_feasible(params, plant, theta, tau, cc, field)
    plan_e, ff_info = np.zeros((2, 0)), {}
    if ctl.feedforward == "dynamic":
        # the joint's damping besides the muscles': passive, and the field's at the planned speed
        b_ext = plant.damping_nms + field.damping_nms_per_rad(w)
        plan_e, ff_info = _dynamic_plan(params, plant, theta, w, tau, cc, b_ext)
    control = K.ControlIn(  # K.conform (below) casts the scalars to their declared types
        kind=K.CTRL_MOVEMENT, plan_angle=theta, plan_speed=w, plan_torque=tau,
        plan_ext=np.zeros(0) if ext_torque is None else np.asarray(ext_torque, float),
        kp=ctl.kp_nm_per_rad, kd=ctl.kd_nms_per_rad, f_cc=f_cc, plan_cc=plan_cc, plan_gain=plan_gain,
        delay_steps=round(ctl.delay_s / plant.dt), feedback=ctl.feedback,
        inv_table=table, inv_l0=grid[0], inv_dl=grid[1], inv_df=grid[2],
        field_kind=FIELDS[field.kind], field_level=field.level, field_omega0=math.radians(field.omega0_deg_s),
        plan_e=plan_e)
    f0, l0 = _muscle_forces(plant, tau[0], cc[0]), _lmtc(params, plant, theta[0])
    e_init = np.array([K.interp_excitation(f0[m], l0[m], table, *grid) for m in range(2)])
    if plan_e.shape[1]:
        e_init = plan_e[:, 0].copy()
    mv = engine.MovementInputs(control=K.conform(control), theta0_rad=float(theta[0]), e_init=e_init,
                               feedforward={"model": ctl.feedforward, **ff_info})
    return mv, theta.size, fmax_static


_FULL_FORCE_MEMO: dict = {}


def _full_force(params, lms):
    """Each muscle's static force at full excitation at the MTC lengths lms (n, 2),
    memoised by (parameters, lengths): the conditions of a study that share a plan's
    angles (every resistance, field and co-contraction of one speed) compute it
    once, not once each (a 10,000-value factor list took 254 s to check)."""
    key = (params, lms.tobytes())
    if key not in _FULL_FORCE_MEMO:
        if len(_FULL_FORCE_MEMO) >= 256:  # a few kB each; oldest out first
            _FULL_FORCE_MEMO.pop(next(iter(_FULL_FORCE_MEMO)))
        _FULL_FORCE_MEMO[key] = [K.static_force(100.0, np.ascontiguousarray(lms[:, m]), params) for m in range(2)]
    return _FULL_FORCE_MEMO[key]


def _check_feasible(params, plant, theta, tau, cc, field):
    """Each muscle must deliver its share of the plan's torque (above co-contraction)
    at every angle with E <= 100: else the arm cannot follow the plan at all."""
    r_f, r_e = plant.moment_arms_m
    idx = np.unique(np.linspace(0, theta.size - 1, 201).astype(int))
    th, tq, cck = theta[idx], tau[idx], np.broadcast_to(cc, theta.shape)[idx]
    needs, lms = _muscle_forces(plant, tq, cck), _lmtc(params, plant, th)
    full = _full_force(params, lms)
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


MEASURE_KEYS = ("cv_speed_pct", "mean_speed_deg_s", "speed_peaks_per_s", "sparc", "ldlj",
                "final_angle_error_deg", "mean_flexor_force_n", "mean_flexor_mvc_pct",
                "mean_extensor_force_n", "mean_extensor_mvc_pct",
                # issue 20: the SD beside the CV, the spectra's summaries, the active units
                "sd_speed_deg_s", "reversal_fraction", "speed_peaks_per_s_sd", "accel_peak_hz",
                "speed_power_above_20_hz_pct", "active_units_flexor", "active_units_extensor",
                "recruited_units_flexor", "recruited_units_extensor")
# the per-trial measure that is a table of the speed bands (measures.SPEED_BANDS_HZ):
# {band: % of the speed variance}; flat tables (the study's) hold one column per band
BAND_KEY = "speed_band_power_pct"


def band_column(band: str) -> str:
    """The flat column of one speed band, e.g. "8-12" -> "speed_band_power_pct_8_12"."""
    return f"{BAND_KEY}_{band.replace('-', '_')}"


BAND_COLUMNS = tuple(band_column(b) for b in M.SPEED_BANDS_HZ)


# the CV of speed is reported only where the arm tracked: a trial whose mean speed over
# the window is below this fraction of the target did not move as planned, and a CV
# about a near-zero mean measures nothing (it is null, with a warning)
TRACKING_MIN_FRAC = 0.5
DEFAULT_WINDOW_S = 3.0  # Celik & O'Malley 2014: the last 3 s of the movement


def trial_measures(res: engine.RunResult, plan: FlexionPlan, mvc_n: float,
                   window_s: float = DEFAULT_WINDOW_S) -> list[dict]:
    """Measures per trial: speed (20 Hz zero-phase low-pass) CV over the last
    window_s of the constant-speed phase (null where the mean speed there is below
    TRACKING_MIN_FRAC of the target), mean speed and peaks per second there (peaks
    rising PEAK_PROMINENCE_FRAC of the target speed above their troughs), SPARC and
    LDLJ of the whole movement's speed, final angle error, and the muscles' mean
    force and %MVC in the window.  The plan's constant phase must hold the window
    (FlexionPlan.validate refuses one that does not)."""
    fs = 1.0 / res.dt
    c0, c1 = plan.constant_window()
    if c1 - c0 < window_s - 1e-9:
        raise ParameterError(f"the plan's constant phase ({c1 - c0:.2f} s) is shorter than the window {window_s:g} s")
    w0 = c1 - window_s
    k0, k1 = int(round(w0 * fs)), int(round(c1 * fs))
    m0 = int(round(plan.hold_before_s * fs))
    m1 = int(round((c1 + plan.ramp_s) * fs))
    target = plan.start_deg + plan.amplitude_deg
    out = []
    vel = np.degrees(res.channel("velocity_rad_s"))
    ang = np.degrees(res.channel("angle_rad"))
    ff = res.channel("flexor_force_n")
    fe = res.channel("extensor_force_n")
    units = _active_units(res, k0, k1)
    for i in range(vel.shape[0]):
        v = M.lowpass_speed(vel[i], fs)
        win = v[k0:k1]
        tracked = win.mean() >= TRACKING_MIN_FRAC * plan.speed_deg_s
        sd = float(win.std())  # the CV's SD (population, about the window's mean)
        f, p_v = M.spectrum(win, fs)
        _, p_a = M.spectrum(M.acceleration(win, fs), fs)
        bands = M.band_powers_pct(f, p_v, sd * sd) if sd > 0 else {b: None for b in M.SPEED_BANDS_HZ}
        above = float(100.0 * p_v[f >= 20.0].sum() * (f[1] - f[0]) / (sd * sd)) if sd > 0 else None
        out.append({
            "cv_speed_pct": M.cv_pct(win) if tracked else None,
            "mean_speed_deg_s": float(win.mean()),
            "speed_peaks_per_s": M.peaks_per_s(win, fs, prominence=M.PEAK_PROMINENCE_FRAC * plan.speed_deg_s),
            "sparc": M.sparc(v[m0:m1], fs),
            "ldlj": M.ldlj(v[m0:m1], fs),
            "final_angle_error_deg": float(ang[i, -200:].mean() - target),
            "mean_flexor_force_n": float(ff[i, k0:k1].mean()),
            "mean_flexor_mvc_pct": float(100 * ff[i, k0:k1].mean() / mvc_n),
            "mean_extensor_force_n": float(fe[i, k0:k1].mean()),
            "mean_extensor_mvc_pct": float(100 * fe[i, k0:k1].mean() / mvc_n),
            "sd_speed_deg_s": sd,
            "reversal_fraction": M.reversal_fraction(win),
            # peaks rising one SD of the trial's own speed above their troughs: a
            # prominence that does not scale with the target speed
            "speed_peaks_per_s_sd": M.peaks_per_s(win, fs, prominence=sd) if sd > 0 else None,
            "accel_peak_hz": M.peak_frequency(f, p_a),
            "speed_power_above_20_hz_pct": above,
            BAND_KEY: bands,
            **units[i],
        })
    return out


def _active_units(res: engine.RunResult, k0: int, k1: int) -> list[dict]:
    """Per trial, over the CV window's steps k0 <= k < k1: active_units_* the
    number of the muscle's units that discharged at least once (from the kernel's
    window count, engine.run(count_window=(k0, k1))), recruited_units_* the mean
    over the window's steps of the number of units whose excitation was at or above
    their recruitment threshold (E >= RTE, the kernel's test, on the recorded
    excitation, which is what the units received).  None where the run counted no
    discharges (or counted another window)."""
    T = res.hist.shape[0]
    names = ("flexor", "extensor")
    if res.window_discharges is None or res.rte is None or np.any(res.count_window != (k0, k1)):
        return [{f"{w}_units_{m}": None for w in ("active", "recruited") for m in names} for _ in range(T)]
    out = []
    for i in range(T):
        row = {}
        for m, name in enumerate(names):
            e = res.hist[i, K.CH_E_FLEX if m == 0 else K.CH_E_EXT, k0:k1]
            row[f"active_units_{name}"] = int(np.count_nonzero(res.window_discharges[i, m] > 0))
            row[f"recruited_units_{name}"] = float((e[:, None] >= res.rte[m][None, :]).sum(axis=1).mean())
        out.append(row)
    return out


def cv_window_steps(plan: FlexionPlan, dt: float, window_s: float = DEFAULT_WINDOW_S) -> tuple[int, int]:
    """(k0, k1): the CV window's steps (the last window_s of the constant phase), as
    trial_measures and speed_windows take them."""
    fs = 1.0 / dt
    _, c1 = plan.constant_window()
    return int(round((c1 - window_s) * fs)), int(round(c1 * fs))


def condition_measures(win: np.ndarray, fs_hz: float) -> dict:
    """What a condition's trials give together, from their speed windows win (N, n)
    (speed_windows): "speed_variance", the variance around the ensemble mean
    (measures.ensemble_decomposition, deg^2/s^2), and "spectra", the mean over the
    trials of each trial's Welch spectra of speed and acceleration (measures.spectrum)
    up to measures.SPECTRUM_KEEP_HZ, with their resolution and method."""
    f, p_v = M.spectrum(win, fs_hz)
    _, p_a = M.spectrum(M.acceleration(win, fs_hz), fs_hz)
    keep = f <= M.SPECTRUM_KEEP_HZ
    mv, ma = p_v.mean(axis=0), p_a.mean(axis=0)
    var = float(win.var(axis=1).mean())
    return {
        "speed_variance": M.ensemble_decomposition(win),
        "spectra": {
            "method": M.SPECTRUM_METHOD + "; the mean over the trials",
            "resolution_hz": float(f[1] - f[0]), "n_trials": int(win.shape[0]),
            "frequency_hz": f[keep].tolist(),
            "speed_psd_deg2_s2_per_hz": mv[keep].tolist(),
            "accel_psd_deg2_s4_per_hz": ma[keep].tolist(),
            # the bands of the mean spectrum, % of the trials' mean speed variance
            BAND_KEY: M.band_powers_pct(f, mv, var) if var > 0 else None,
            "accel_peak_hz": M.peak_frequency(f, ma),
        },
    }


def speed_windows(res: engine.RunResult, plan: FlexionPlan, window_s: float = DEFAULT_WINDOW_S) -> np.ndarray:
    """(T, n) the 20 Hz-filtered speed (deg/s) of every trial over the CV window:
    the last window_s of the constant-speed phase (as trial_measures uses it)."""
    fs = 1.0 / res.dt
    k0, k1 = cv_window_steps(plan, res.dt, window_s)
    vel = np.degrees(res.channel("velocity_rad_s"))
    return np.stack([M.lowpass_speed(vel[i], fs)[k0:k1] for i in range(vel.shape[0])])


# The variance attribution's variants, each run with the full run's seeds (so trial j
# of every variant shares its first-discharge phases and, where it has them, its ISI
# draws): discharge noise off in both muscles; no discharges at all (each unit held
# at its noise-free mean stimulation: a Hill-only muscle, the comparison of Selen et
# al. 2005); discharge noise in one muscle only.  Values: engine.run's isi_cv (None =
# pool.isi_cv) and rate_mode per (flexor, extensor).
ATTRIBUTION = {
    "no_isi_noise": dict(isi_cv=(0.0, 0.0)),
    "rate_mode": dict(isi_cv=(0.0, 0.0), rate_mode=(True, True)),
    "flexor_noise_only": dict(isi_cv=("cv", 0.0)),
    "extensor_noise_only": dict(isi_cv=(0.0, "cv")),
}
# and, where the model has a common synaptic input (pool.common_input_sd > 0), the
# same seeds without it: its ISI noise kept, and no noise at all.  The variants above
# keep the common input (rate_mode's Hill-only units still receive it), so there
# noise_share_of_speed_variance is the discharge noise's share on top of the common
# input, and common_input_share_of_speed_variance (1 - var(no_common_input) /
# var(full)) the common input's
ATTRIBUTION_COMMON_INPUT = {
    "no_common_input": dict(),
    "no_noise": dict(isi_cv=(0.0, 0.0)),
}


def attribution(params, plant, mv, keys, nsteps, plan, window_s, full_res) -> dict:
    """Where the speed variability comes from: the condition re-run, with the same
    seeds, as each ATTRIBUTION variant.  Returns {"cv_speed_pct": {variant: {mean,
    sd}} (with "full"), "noise_share_of_speed_variance": {mean, sd}}, where the
    share is 1 - mean var(no_isi_noise) / mean var(full) over the trials (the
    fraction of the speed's variance in the window that discharge noise adds) and
    its SD is that of 1 - var(no_isi_noise)_j / var(full)_j across trial pairs j.
    "speed_variance": each variant's split around its own ensemble mean
    (measures.ensemble_decomposition), and "noise_share_of_trial_to_trial_variance"
    1 - trial_to_trial(no_isi_noise) / trial_to_trial(full).
    It can be negative, where noise breaks up a larger deterministic oscillation.
    With a common synaptic input, also the ATTRIBUTION_COMMON_INPUT variants and
    "common_input_share_of_speed_variance" (the same, against no_common_input)."""
    cv = params.pool.isi_cv

    def cvs(win):
        return M.mean_sd([M.cv_pct(w) if w.mean() >= TRACKING_MIN_FRAC * plan.speed_deg_s else None for w in win])

    full = speed_windows(full_res, plan, window_s)
    out = {"full": cvs(full)}
    var = {"full": full.var(axis=1)}
    split = {"full": M.ensemble_decomposition(full)}
    runs = [(name, params, kw) for name, kw in ATTRIBUTION.items()]
    if params.pool.common_input_sd > 0:
        runs += [(name, dataclasses.replace(params, pool=dataclasses.replace(params.pool, common_input_sd=0.0)), kw)
                 for name, kw in ATTRIBUTION_COMMON_INPUT.items()]
    for name, p, kw in runs:
        kw = {k: tuple(cv if x == "cv" else x for x in v) for k, v in kw.items()}
        res = engine.run(p, plant, keys, nsteps, movement=mv, **kw)
        win = speed_windows(res, plan, window_s)
        out[name] = cvs(win)
        var[name] = win.var(axis=1)
        split[name] = M.ensemble_decomposition(win)

    def share(without):
        share_j = 1.0 - var[without] / var["full"]
        return {"mean": float(1.0 - var[without].mean() / var["full"].mean()),
                "sd": float(share_j.std(ddof=1)) if share_j.size > 1 else None}

    att = {"cv_speed_pct": out, "noise_share_of_speed_variance": share("no_isi_noise"),
           # each variant's speed variance split around its own ensemble mean
           # (measures.ensemble_decomposition): its common and trial-to-trial parts
           "speed_variance": split}
    # the discharge noise's share of the trial-to-trial part (1 - no_isi_noise's / full's):
    # what the noise makes of the variance the trials do not share
    tt = split["full"]["trial_to_trial"]
    att["noise_share_of_trial_to_trial_variance"] = (
        float(1.0 - split["no_isi_noise"]["trial_to_trial"] / tt) if tt > 0 else None)
    if "no_common_input" in var:
        att["common_input_share_of_speed_variance"] = share("no_common_input")
    return att


# the impedance probe: a raised-cosine torque pulse (impedance.pulse_torque) 0.2 s into
# the CV window, 80 ms long (shorter than the 60 ms-delayed feedback's half-period),
# of 0.015 N m per deg/s of target speed, at most 0.3 N m, so the speed deviation
# (~15-25 deg/s per N m) stays well below the movement's own speed: linear response
IMPEDANCE_PULSE_S = 0.08
IMPEDANCE_NM_PER_DEG_S = 0.015
IMPEDANCE_MAX_NM = 0.3


def impedance(params, plant, plan, field, window_s) -> dict:
    """The joint's stiffness and damping during the constant-speed phase (muscles,
    feedback and field together): the noise-free run (isi_cv = 0, no common input) with a small
    torque pulse, fitted (impedance.impedance_from_twins: I q'' + B q' + K q =
    pulse) against its unperturbed twin (same seed).  Returns
    {"stiffness_nm_per_rad", "damping_nms_per_rad", "r2", "pulse_nm", ...}; where a
    noise-free run stops (engine.SimulationError) the three are null and "error"
    says why."""
    return _Probe(params, plant, plan, field, window_s).fits[0]


class _Probe:
    """The impedance probe's runs of one condition: the noise-free twin and one run per
    pulse sign (the twin shared), each fitted (impedance.impedance_from_twins).
    detail: record every unit's force and active state in the twin and in the first
    sign's run (for _torque_sources).  fits: one impedance() dict per sign; where a run
    stops (engine.SimulationError) its dict holds nulls and "error", and error is the
    first such message (hits[s] None)."""

    def __init__(self, params, plant, plan, field, window_s, signs=(1.0,), detail=False):
        from . import impedance as Z

        quiet = _noise_free(params)
        mv, n, _ = build_inputs(quiet, plant, plan, field)
        _, c1 = plan.constant_window()
        self.t_on = t_on = c1 - window_s + 0.2
        amp = min(IMPEDANCE_MAX_NM, IMPEDANCE_NM_PER_DEG_S * plan.speed_deg_s)
        keys = engine.trial_keys(0, engine.STREAM_FLEX, [0], 2, params.pool.n_units)
        self.win = Z.analysis_window(t_on, plant.dt, n)
        self.twin, self.hits, self.fits, self.error = None, [], [], None
        for s, sign in enumerate(signs):
            pulse = Z.pulse_torque(n, plant.dt, t_on, duration_s=IMPEDANCE_PULSE_S, amplitude_nm=sign * amp)
            mvp = dataclasses.replace(mv, control=K.conform(mv.control._replace(plan_ext=pulse)))
            det = 0 if detail and s == 0 else -1
            try:
                if self.twin is None:
                    self.twin = engine.run(quiet, plant, keys, n, movement=mv, detail_trial=0 if detail else -1)
                hit = engine.run(quiet, plant, keys, n, movement=mvp, detail_trial=det)
            except engine.SimulationError as e:  # e.g. an unstable loop the pulse pushes out of the joint's range
                self.error = self.error or str(e)
                self.hits.append(None)
                self.fits.append({"stiffness_nm_per_rad": None, "damping_nms_per_rad": None, "r2": None,
                                  "pulse_nm": float(sign * amp), "pulse_s": IMPEDANCE_PULSE_S,
                                  "peak_deviation_deg": None, "error": str(e)})
                continue
            twin = self.twin
            fit = Z.impedance_from_twins(hit.channel("angle_rad")[0], twin.channel("angle_rad")[0], pulse, plant.dt,
                                         plant.inertia_kg_m2, window=self.win,
                                         omega_rad_s=hit.channel("velocity_rad_s")[0],
                                         omega_twin_rad_s=twin.channel("velocity_rad_s")[0])
            self.hits.append(hit)
            self.fits.append({"stiffness_nm_per_rad": float(fit["stiffness_nm_per_rad"]),
                              "damping_nms_per_rad": float(fit["damping_nms_per_rad"]), "r2": float(fit["r2"]),
                              "pulse_nm": float(sign * amp), "pulse_s": IMPEDANCE_PULSE_S,
                              "peak_deviation_deg": float(fit["peak_deviation_deg"])})


# the damping decomposition's parts (damping_decomposition), in the order they are reported
DAMPING_PARTS = ("recruited_units", "unrecruited_units", "passive_joint", "field", "feedback")


def _torque_sources(params, plant, probe: _Probe):
    """A detailed probe's first pulse run and its twin (units' forces recorded), split
    into the joint's torque sources: {source: (B, K) from impedance.torque_share}.
    Sources: the units at rest in the twin's analysis window ("unrecruited_units": no
    discharge and the active state at its floor throughout), the others
    ("recruited_units"), the joint's passive damper
    and spring ("passive_joint"), the resistive field ("field")."""
    from . import impedance as Z

    twin, hit = probe.twin, probe.hits[0]
    k0, k1 = win = probe.win
    th, om = (hit.channel(c)[0] - twin.channel(c)[0] for c in ("angle_rad", "velocity_rad_s"))
    r_f, r_e = plant.moment_arms_m
    arm = np.array([r_f, -r_e])[:, None]  # (M, 1): the flexor's force flexes, the extensor's extends
    # (M, U): resting = no discharge in the window and the active state at its floor
    # throughout (below 2 q0 with the paper's floor; at most the rest floor, so no
    # force at all, with "zero"): never recruited, or silent long enough to have
    # decayed; every other unit counts as recruited (a unit de-recruited shortly
    # before, its Ca2+ still decaying, included)
    at_floor = 2.0 * params.muscle.q0 if params.muscle.resting_active_state == "q0" else K.QREST_ZERO
    silent = ~twin.detail["spikes"][k0:k1].any(axis=0)
    resting = silent & (twin.detail["active_state"][k0:k1].max(axis=0) <= at_floor)
    recruited = ~resting
    dtau_u = (hit.detail["unit_force_n"] - twin.detail["unit_force_n"]) * arm  # (n, M, U) N m
    sources = {
        "recruited_units": (dtau_u * recruited).sum(axis=(1, 2)),
        "unrecruited_units": (dtau_u * ~recruited).sum(axis=(1, 2)),
        # MuJoCo's joint damper and spring on the deviation (the spring's rest angle cancels)
        "passive_joint": -plant.damping_nms * om - plant.stiffness_nm_per_rad * th,
        "field": hit.channel("resistive_torque_nm")[0] - twin.channel("resistive_torque_nm")[0],
    }
    return {k: Z.torque_share(th, v, plant.dt, win) for k, v in sources.items()}


def damping_decomposition(params, plant, plan, field, window_s) -> dict:
    """Where the joint's damping comes from, in the noise-free twin of one condition
    (docs/model.md §9.3): {part: N m s/rad for part in DAMPING_PARTS, "total",
    "sum_of_parts", "linearity", "stiffness_nm_per_rad": {part: N m/rad, "total"},
    "method"}.  (impedance_and_damping gives it with impedance() from the same runs.)

    The impedance probe (impedance(): a small torque pulse on the noise-free run,
    against its twin) is run with every unit's force recorded, and the torque each
    source adds to the deviation is fitted with the probe's own design
    (impedance.torque_share): the units at rest in the window ("unrecruited_units":
    no discharge and the active state at its floor, below 2 q0, throughout; with the
    paper's q0 floor, their force-velocity brake; with resting_active_state "zero"
    exactly 0), the others ("recruited_units", those de-recruited shortly before
    included),
    MuJoCo's joint damper and spring ("passive_joint") and the resistive field.
    The recruited units' torque includes what the feedback makes them add, so the
    probe is repeated with feedback off: "recruited_units" is their share there (the
    muscles' own), "feedback" the rest of it with feedback on.

    total: the probe's kinematic fit (impedance()'s damping_nms_per_rad).  The parts
    sum to the torque sources' total share, which equals the kinematic fit by
    Newton's law: sum_of_parts against total checks that every source is counted.
    Assumed: the joint responds linearly to the pulse (so shares of one deviation
    add), and the recruited units' own damping is the same with the feedback on as
    off (their operating point is the plan's either way; the feedback changes only
    the deviation's excitation).  "linearity": |B(+pulse) - B(-pulse)| / 2 of the
    kinematic fit, the probe's error from the response's nonlinearity."""
    return impedance_and_damping(params, plant, plan, field, window_s)[1]


def impedance_and_damping(params, plant, plan, field, window_s) -> tuple[dict, dict]:
    """(impedance(), damping_decomposition()) of one condition from one set of runs:
    the twin, the +pulse and -pulse runs with feedback as params say (the +pulse
    fit is impedance()), and a twin and +pulse run with feedback off (5 runs)."""
    out = {k: None for k in DAMPING_PARTS}
    out.update(total=None, sum_of_parts=None, linearity=None, stiffness_nm_per_rad=None, method=(
        "the noise-free impedance probe with every unit's force recorded; each torque source's deviation "
        "fitted with the probe's design (impedance.torque_share): recruited_units = units not at rest in the "
        "window, with feedback off; feedback = their share with feedback on less that; unrecruited_units = "
        "units at rest (no discharge, active state at its floor: below 2 q0, or 0); passive_joint = the "
        "joint's damper; field = the resistive field. total = the kinematic fit. Assumes a linear response "
        "(shares add) and the recruited units' own damping unchanged by the feedback"))
    probe = _Probe(params, plant, plan, field, window_s, signs=(1.0, -1.0), detail=True)
    fit, minus = probe.fits
    if probe.twin is None or probe.hits[0] is None:
        out["error"] = probe.error
        return fit, out
    on = _torque_sources(params, plant, probe)
    if params.controller.feedback:
        ctl_off = dataclasses.replace(params, controller=dataclasses.replace(params.controller, feedback=False))
        probe_off = _Probe(ctl_off, plant, plan, field, window_s, detail=True)
        if probe_off.error is not None:
            out["error"] = probe_off.error
            return fit, out
        off = _torque_sources(ctl_off, plant, probe_off)
    else:
        off = on
    parts = {"recruited_units": off["recruited_units"], "unrecruited_units": on["unrecruited_units"],
             "passive_joint": on["passive_joint"], "field": on["field"],
             "feedback": tuple(a - b for a, b in zip(on["recruited_units"], off["recruited_units"]))}
    for k in DAMPING_PARTS:
        out[k] = parts[k][0]
    out["total"] = fit["damping_nms_per_rad"]
    out["sum_of_parts"] = float(sum(parts[k][0] for k in DAMPING_PARTS))
    out["stiffness_nm_per_rad"] = {**{k: parts[k][1] for k in DAMPING_PARTS},
                                   "total": fit["stiffness_nm_per_rad"],
                                   "sum_of_parts": float(sum(parts[k][1] for k in DAMPING_PARTS))}
    if minus.get("damping_nms_per_rad") is not None:
        out["linearity"] = abs(fit["damping_nms_per_rad"] - minus["damping_nms_per_rad"]) / 2.0
    return fit, out


def summarize(per_trial: list[dict]) -> dict:
    """{measure: {mean, sd}} over the trials, and for the speed bands {band: {mean, sd}}."""
    out = {k: M.mean_sd([t[k] for t in per_trial]) for k in MEASURE_KEYS}
    out[BAND_KEY] = {b: M.mean_sd([t[BAND_KEY][b] for t in per_trial]) for b in M.SPEED_BANDS_HZ}
    return out


def run_flexion(params: ModelParams, plant: Plant, plan: FlexionPlan, field: Field, *,
                trials: int, seed: int, detail_trial: int = -1, progress=None,
                window_s: float = DEFAULT_WINDOW_S, attribute: bool = False, probe_impedance: bool = False):
    """Run one flexion condition with params.controller; returns (results dict,
    per-trial list, RunResult).  Trial j draws from (seed, STREAM_FLEX, j), whatever
    the condition: every condition of a sweep shares its random numbers.
    attribute: also run the variance attribution (results["attribution"])."""
    plan.validate(plant, window_s)
    field.validate()
    if not isinstance(trials, int) or isinstance(trials, bool) or trials < 1:
        raise bad_value("trials", trials, "must be a positive integer")
    engine.check_memory(trials, plan.nsteps(plant.dt), params.pool.n_units, detail=detail_trial >= 0, plan=True,
                        knob="lower trials, or the duration (amplitude / speed: a faster or shorter flexion)")
    mv, nsteps, fmax_static = build_inputs(params, plant, plan, field)
    keys = engine.trial_keys(seed, engine.STREAM_FLEX, np.arange(trials), 2, params.pool.n_units)
    res = engine.run(params, plant, keys, nsteps, movement=mv, detail_trial=detail_trial, progress=progress,
                     count_window=cv_window_steps(plan, plant.dt, window_s))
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
