"""Joint impedance from a small torque pulse: the perturbed run against its unperturbed twin.

The experiment (one condition): run the movement twice from the same state with the
same seeds, once with a small smooth torque pulse added to the joint during the
constant-speed phase (``qfrc_applied``) and once without (the twin).  Everything the two
runs share (the plan, the muscles' deterministic forces, the field, and, with the same
seeds, the motor units' noise) cancels in the deviation

    q(t) = theta_perturbed(t) - theta_twin(t),

which is then the joint's response to the pulse alone: muscles, feedback and field
together.  :func:`fit_impedance` fits the second-order model

    I q'' + B q' + K q = tau_pulse(t)                                    (1)

to it, with the inertia I known (``Plant.inertia_kg_m2``, from ``mj_fullM``) and the
stiffness K (N m/rad) and damping B (N m s/rad) fitted.

Model and assumptions
---------------------
* Linear: the pulse is small, so the muscles' force-length and force-velocity
  relations, the field and the feedback respond linearly to the deviation.  Check it
  by fitting a pulse of the opposite sign or twice the amplitude: K and B should not
  change.  Keep the speed deviation (``peak_velocity_deviation_deg_s``) well below the
  movement's speed, or the force-velocity relation (and a ``constant`` field's
  tanh(omega/omega0)) are probed across their knee at zero speed and the fit is not
  of a linear system.
* Time-invariant over the analysis window (the operating point moves slowly at
  constant speed; a 0.5 s window at 5 deg/s spans 2.5 deg).
* Second order: the delayed feedback (60 ms) makes the joint's apparent impedance
  frequency dependent (a delay is no spring or damper), and the muscles' activation
  and tendon dynamics add states of their own.  The fit is the best second-order
  approximation of the response over the window, in the least-squares sense of
  equation (2); ``r2`` and ``r2_deviation`` say how good an approximation it is.

The fit
-------
Differentiating a 1 kHz signal twice amplifies round-off and any spike-train ripple,
so (1) is integrated once from the window's first sample t0:

    I (q'(t) - q'(t0)) + B (q(t) - q(t0)) + K int_t0^t q ds = int_t0^t tau ds     (2)

which holds for any state at t0.  One equation per sample of the window; linear least
squares in (B, K).  q' is the velocity deviation if given (MuJoCo records the joint
velocity), else a central difference of q (``np.gradient``, second order).

Sampling convention (that of ``kernels.simulate`` and of the tests): sample k is the
state at t_k = k dt, and tau[k] is the torque applied during the step from t_k to
t_(k+1) (MuJoCo computes its sensors at the start of ``mj_step``, before it
integrates).  The torque is therefore integrated as a zero-order hold (exact), the
angle by the trapezoidal rule (second order).  The model is the continuous one: it
assumes nothing about the integrator.  Against MuJoCo's semi-implicit Euler at 1 ms
(tests/test_impedance.py): with the recorded velocity, K is exact and B low by
K dt / 2 (MuJoCo's qvel at t_k is the backward difference (q_k - q_(k-1)) / dt, half a
step late; 0.5 % of B when K/B = 10 /s); with the central difference, K and B are
within 0.3 %.

Only numpy and scipy are used here (no rerun, no matplotlib).
"""

from __future__ import annotations

import numpy as np

from .checks import integer, number

# scipy.signal (~1 s to import) is imported in the functions that use it, so that
# importing the package or its command line does not pay for it

__all__ = ["pulse_torque", "analysis_window", "fit_impedance", "impedance_from_twins", "torque_share",
           "DEFAULT_AMPLITUDE_NM", "DEFAULT_DURATION_S", "DEFAULT_WINDOW_S", "DEFAULT_PRE_S"]

# Defaults for a human elbow (I = 0.075 kg m^2) at low co-contraction, where the joint's
# stiffness is a few to ~10 N m/rad and its damping 0.5-2 N m s/rad:
# * 0.3 N m peak: a few % of the torque the co-contracted muscles carry, and a
#   deviation of 0.15-0.85 deg for K = 2-20 N m/rad, B = 0.5-2 N m s/rad (peak at
#   90-260 ms after onset): small enough to stay linear, large enough to see.
# * 80 ms Hann (raised cosine): no step edges, so no broadband jolt; its spectrum is
#   flat to ~10 Hz, covering the joint's natural frequencies (1-3 Hz) and the
#   feedback delay's first resonances, and its 40 ms half-width is shorter than the
#   60 ms feedback delay, so the early response is the muscles' own and the late one
#   includes the reflex.
# * speed: the pulse's speed deviation is ~15-25 deg/s per N m (peak_velocity_deviation_deg_s
#   reports it).  Keep it well below the movement's speed, or the force-velocity
#   relation and a coulomb field's tanh(omega / 1 deg/s) are probed across zero speed:
#   0.3 N m (4.5-7 deg/s) suits 15-20 deg/s and faster; scale the amplitude down with
#   the speed below that (~0.015 N m per deg/s: 0.075 N m at 5 deg/s).
# * a 0.5 s window from 20 ms before onset: the response has peaked and is decaying
#   (1/(zeta omega_n) = 2 I / B = 0.075-0.3 s), and 0.5 s at 5 deg/s is 2.5 deg of
#   the operating point.
DEFAULT_AMPLITUDE_NM = 0.3
DEFAULT_DURATION_S = 0.08
DEFAULT_WINDOW_S = 0.5
DEFAULT_PRE_S = 0.02


def pulse_torque(nsteps: int, dt: float, t_on_s: float, duration_s: float = DEFAULT_DURATION_S,
                 amplitude_nm: float = DEFAULT_AMPLITUDE_NM) -> np.ndarray:
    """A smooth torque pulse, (nsteps,) in N m, sampled at t_k = k dt.

    Raised cosine (Hann window) of the given duration starting at t_on_s:

        tau(t) = amplitude_nm * sin^2(pi (t - t_on) / duration)   for t_on <= t < t_on + duration,
                 0 elsewhere,

    so it and its slope start and end at zero (no step edges).  Its impulse is
    amplitude * duration / 2 (exactly, as a zero-order hold, when duration is a whole
    number of steps).  A negative amplitude gives an extending pulse.  The pulse must
    lie within the record; tau[k] is the torque to apply during step k
    (``qfrc_applied``).
    """
    nsteps = integer("nsteps", nsteps, lo=1)
    dt = number("dt", dt, lo=0.0, lo_open=True)
    duration_s = number("duration_s", duration_s, lo=0.0, lo_open=True)
    t_on_s = number("t_on_s", t_on_s, lo=0.0)
    amplitude_nm = number("amplitude_nm", amplitude_nm)
    if duration_s < 4 * dt:
        raise ValueError(f"duration_s={duration_s!r} must span at least 4 steps of {dt} s to be smooth")
    if t_on_s + duration_s > nsteps * dt * (1 + 1e-12):
        raise ValueError(f"the pulse ({t_on_s:g} s + {duration_s:g} s) ends after the record's "
                         f"{nsteps * dt:g} s")
    # phase in steps, snapped where it is a whole number up to round-off, so that a
    # pulse of whole steps starts and ends exactly on its samples (0.18 / 0.001 != 180)
    x = (np.arange(nsteps) - t_on_s / dt) / (duration_s / dt)
    x = np.where(np.abs(x - np.round(x)) < 1e-9, np.round(x), x)
    inside = (x >= 0) & (x < 1)
    tau = np.zeros(nsteps)
    tau[inside] = amplitude_nm * np.sin(np.pi * x[inside]) ** 2
    return tau


def analysis_window(t_on_s: float, dt: float, nsteps: int, window_s: float = DEFAULT_WINDOW_S,
                    pre_s: float = DEFAULT_PRE_S) -> tuple[int, int]:
    """(k0, k1): sample indices of the window from pre_s before the pulse's onset to
    window_s after it (clipped to the record), for :func:`fit_impedance`."""
    dt = number("dt", dt, lo=0.0, lo_open=True)
    k0 = max(0, int(round((t_on_s - pre_s) / dt)))
    k1 = min(int(nsteps), int(round((t_on_s + window_s) / dt)) + 1)
    if k1 - k0 < 10:
        raise ValueError(f"the window ({k0}, {k1}) holds fewer than 10 samples")
    return k0, k1


def _cumtrapz(y: np.ndarray, dt: float) -> np.ndarray:
    out = np.zeros_like(y)
    out[1:] = np.cumsum(0.5 * (y[1:] + y[:-1])) * dt
    return out


def _cumzoh(y: np.ndarray, dt: float) -> np.ndarray:
    """int_t0^t_j of a zero-order hold: y[i] held over [t_i, t_(i+1))."""
    out = np.zeros_like(y)
    out[1:] = np.cumsum(y[:-1]) * dt
    return out


def _simulate(inertia, b, k, tau, q0, w0, dt):
    """The fitted model (1) driven by tau as a zero-order hold, exact at the samples."""
    from scipy import signal

    a = np.array([[0.0, 1.0], [-k / inertia, -b / inertia]])
    bm = np.array([[0.0], [1.0 / inertia]])
    ad, bd, *_ = signal.cont2discrete((a, bm, np.eye(2), np.zeros((2, 1))), dt, method="zoh")
    x = np.array([q0, w0])
    out = np.empty(len(tau))
    for i, u in enumerate(tau):
        out[i] = x[0]
        x = ad @ x + bd[:, 0] * u
    return out


def _r2(y, yhat):
    ss = float(np.sum((y - y.mean()) ** 2))
    return float(1.0 - np.sum((y - yhat) ** 2) / ss) if ss > 0 else float("nan")


def fit_impedance(dtheta_rad, tau_pulse_nm, dt_s: float, inertia_kg_m2: float,
                  window: tuple[int, int] | None = None, domega_rad_s=None) -> dict:
    """Stiffness and damping of the joint from its deviation under a torque pulse.

    dtheta_rad: (n,) angle deviation, perturbed run minus its twin (rad).
    tau_pulse_nm: (n,) the pulse as applied (tau[k] during the step from t_k to t_(k+1)).
    dt_s: sample interval (s).  inertia_kg_m2: the joint's inertia (``Plant.inertia_kg_m2``).
    window: (k0, k1), the samples k0..k1-1 to fit (default: all); start it before the
        pulse (see :func:`analysis_window`).
    domega_rad_s: (n,) velocity deviation, if recorded; else a central difference of
        dtheta_rad.

    Fits equation (2) of the module docstring by linear least squares.  Returns
    {"stiffness_nm_per_rad", "damping_nms_per_rad",
     "r2": fraction of the variance of int tau - I dq' explained (the fitted equation),
     "r2_deviation": fraction of the deviation's variance explained by the fitted
         model simulated from the window's first state (the stricter test),
     "peak_deviation_deg", "peak_velocity_deviation_deg_s": largest |q|, |q'| in
         the window (for the linearity check)}.
    """
    q = np.asarray(dtheta_rad, dtype=float)
    tau = np.asarray(tau_pulse_nm, dtype=float)
    if q.ndim != 1 or tau.shape != q.shape:
        raise ValueError(f"dtheta_rad {q.shape} and tau_pulse_nm {tau.shape} must be 1-D and of one length")
    dt = number("dt_s", dt_s, lo=0.0, lo_open=True)
    inertia = number("inertia_kg_m2", inertia_kg_m2, lo=0.0, lo_open=True)
    n = q.shape[0]
    k0, k1 = (0, n) if window is None else (int(window[0]), int(window[1]))
    if not (0 <= k0 < k1 <= n) or k1 - k0 < 10:
        raise ValueError(f"window ({k0}, {k1}) must satisfy 0 <= k0 < k1 <= {n} with >= 10 samples")
    if domega_rad_s is None:
        w = np.gradient(q, dt, edge_order=2)
    else:
        w = np.asarray(domega_rad_s, dtype=float)
        if w.shape != q.shape:
            raise ValueError(f"domega_rad_s {w.shape} must have the shape of dtheta_rad {q.shape}")
    qs, ws, ts = q[k0:k1], w[k0:k1], tau[k0:k1]
    if not (np.all(np.isfinite(qs)) and np.all(np.isfinite(ws)) and np.all(np.isfinite(ts))):
        raise ValueError("non-finite values in the window")
    if not np.any(ts != 0):
        raise ValueError("the pulse is zero throughout the window: nothing to fit")
    y = _cumzoh(ts, dt) - inertia * (ws - ws[0])
    x = np.column_stack([qs - qs[0], _cumtrapz(qs, dt)])
    scale = np.sqrt(np.sum(x ** 2, axis=0))
    if not np.all(scale > 0):
        raise ValueError("the deviation is zero throughout the window: the runs did not differ")
    coef, *_ = np.linalg.lstsq(x / scale, y, rcond=None)
    b, k = coef / scale
    qhat = _simulate(inertia, b, k, ts, qs[0], ws[0], dt)
    return {
        "stiffness_nm_per_rad": float(k),
        "damping_nms_per_rad": float(b),
        "r2": _r2(y, x @ (coef / scale)),
        "r2_deviation": _r2(qs, qhat),
        "peak_deviation_deg": float(np.degrees(np.max(np.abs(qs)))),
        "peak_velocity_deviation_deg_s": float(np.degrees(np.max(np.abs(ws)))),
    }


def impedance_from_twins(theta_rad, theta_twin_rad, tau_pulse_nm, dt_s: float, inertia_kg_m2: float,
                         window: tuple[int, int] | None = None, omega_rad_s=None,
                         omega_twin_rad_s=None) -> dict:
    """:func:`fit_impedance` on the perturbed run minus its twin (angles, and the
    velocities when both are given)."""
    dq = np.asarray(theta_rad, float) - np.asarray(theta_twin_rad, float)
    dw = None
    if (omega_rad_s is None) != (omega_twin_rad_s is None):
        raise ValueError("give both velocities (perturbed and twin) or neither")
    if omega_rad_s is not None:
        dw = np.asarray(omega_rad_s, float) - np.asarray(omega_twin_rad_s, float)
    return fit_impedance(dq, tau_pulse_nm, dt_s, inertia_kg_m2, window=window, domega_rad_s=dw)


def torque_share(dtheta_rad, dtorque_nm, dt_s: float, window: tuple[int, int]) -> tuple[float, float]:
    """(damping N m s/rad, stiffness N m/rad) of one source of the joint's torque: the
    least-squares fit of equation (2)'s design to that source's share alone,

        -int_t0^t dtau_c ds = B_c (q(t) - q(t0)) + K_c int_t0^t q ds,

    dtau_c (n,) the source's torque deviation (perturbed run minus twin; dtau[k]
    acting over the step from t_k, integrated as a zero-order hold like the pulse),
    dtheta_rad (n,) the angle deviation, window (k0, k1) as fit_impedance's.  By
    Newton's law the sources' -int dtau_c sum to fit_impedance's left side
    int tau - I (q' - q'(t0)), and least squares is linear in it: the shares of all
    the joint's torque sources add up to the fitted B and K, up to how exactly the
    recorded torques reproduce MuJoCo's integration (its implicit damping)."""
    q = np.asarray(dtheta_rad, dtype=float)
    tau = np.asarray(dtorque_nm, dtype=float)
    dt = number("dt_s", dt_s, lo=0.0, lo_open=True)
    k0, k1 = int(window[0]), int(window[1])
    if q.shape != tau.shape or q.ndim != 1 or not (0 <= k0 < k1 <= q.shape[0]) or k1 - k0 < 10:
        raise ValueError(f"dtheta_rad {q.shape} and dtorque_nm {tau.shape} must be 1-D of one length, "
                         f"with window ({k0}, {k1}) inside holding >= 10 samples")
    qs = q[k0:k1]
    x = np.column_stack([qs - qs[0], _cumtrapz(qs, dt)])
    scale = np.sqrt(np.sum(x ** 2, axis=0))
    if not np.all(scale > 0):
        raise ValueError("the deviation is zero throughout the window: the runs did not differ")
    coef, *_ = np.linalg.lstsq(x / scale, -_cumzoh(tau[k0:k1], dt), rcond=None)
    b, k = coef / scale
    return float(b), float(k)
