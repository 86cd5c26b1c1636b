"""Plain-NumPy twin of the kernels, and the straightforward implementation.

The twin re-derives every equation in NumPy, vectorised over units, independently
of :mod:`neuroelbow.kernels`, including the counter-based random numbers; the
tests check that both give the same trajectories.  :func:`run_isometric_straightforward`
is the slow reference of the benchmark: a Python loop per trial and per step,
NumPy over units, and ``mujoco.mj_step`` per step.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .params import ModelParams

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def splitmix64(x: np.ndarray) -> np.ndarray:
    z = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def uniform01(key, counter):
    with np.errstate(over="ignore"):
        z = splitmix64(np.asarray(key, np.uint64) + np.asarray(counter, np.uint64) * _GOLDEN)
    return ((z >> np.uint64(11)).astype(np.float64) + 1.0) * 2.0 ** -53


def std_normal(key, counter):
    c = np.asarray(counter, np.uint64)
    u1 = uniform01(key, np.uint64(2) * c)
    u2 = uniform01(key, np.uint64(2) * c + np.uint64(1))
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


IDX_PHASE = np.uint64(1 << 62)  # first-discharge phases: draw indices [2**62, 2**63)
IDX_COMMON = np.uint64(1 << 63)  # the common synaptic input: [2**63, 2**64), two draws per step
E_MAX = 100.0  # the excitation's bound (the maximal voluntary drive)


def phase_uniform(key, counter):
    with np.errstate(over="ignore"):
        return uniform01(key, IDX_PHASE + np.asarray(counter, np.uint64))


def isi_cv(drive, p: ModelParams):
    """The ISI CV of units driven drive = E - RTE above threshold (docs/model.md#decision-drive-dependent-isi-cv):
    pool.isi_cv for "constant"; for "moritz2005" floor + excess
    exp(-drive / decay), and 0 when pool.isi_cv is 0 (discharge noise off)."""
    pool = p.pool
    if pool.isi_cv_model == "constant" or pool.isi_cv == 0.0:
        return np.full(np.shape(drive), pool.isi_cv)
    return pool.isi_cv_floor + pool.isi_cv_excess * np.exp(-np.asarray(drive, float) / pool.isi_cv_decay_e)


class CommonInput:
    """The common synaptic input of one trial (docs/model.md#decision-common-synaptic-input), step by step:
    2nd-order Butterworth low-pass at pool.common_input_cutoff_hz (scipy.signal.butter
    at dt, b scaled to unit output variance by the impulse response's energy over
    200 time constants), direct form II transposed from rest, fed with sqrt(12) (u -
    1/2) on draws IDX_COMMON + 2k (flexor) and + 2k + 1 (the extensor's, mixed with
    the flexor's by the correlation) of the trial's flexor first-unit key."""

    def __init__(self, p: ModelParams, key, dt: float):
        from scipy import signal

        pool = p.pool
        b, a = signal.butter(2, pool.common_input_cutoff_hz, btype="low", fs=1.0 / dt)
        n = int(math.ceil(200.0 / (2.0 * math.pi * pool.common_input_cutoff_hz * dt)))
        imp = np.zeros(n)
        imp[0] = 1.0
        h = signal.lfilter(b, a, imp)
        self.b, self.a = b / math.sqrt(float(np.dot(h, h))), a
        self.key, self.sd, self.rho = np.uint64(key), pool.common_input_sd, pool.common_input_correlation
        self.z = np.zeros((2, 2))

    def excitation(self, k: int, e):
        """The two muscles' excitations E (1 + sd y) at step k, clipped to [0, E_MAX]."""
        u = uniform01(self.key, IDX_COMMON + np.uint64(2 * k) + np.arange(2, dtype=np.uint64))
        n0, n1 = math.sqrt(12.0) * (u - 0.5)
        x = (n0, n1 if self.rho == 0.0 else self.rho * n0 + math.sqrt(1.0 - self.rho * self.rho) * n1)
        (b0, b1, b2), (_, a1, a2) = self.b, self.a
        out = np.empty(2)
        for m in range(2):
            z0, z1 = self.z[m]
            y = b0 * x[m] + z0
            self.z[m] = b1 * x[m] - a1 * y + z1, b2 * x[m] - a2 * y
            out[m] = min(max(e[m] * (1.0 + self.sd * y), 0.0), E_MAX)
        return out


def force_length(lce, p: ModelParams):
    m = p.muscle
    return np.maximum(1.0 - ((lce / m.lce_opt_m - 1.0) / m.width) ** 2, 1e-5)


def active_state(gamma, lce, p: ModelParams):
    m = p.muscle
    rho = m.G_l_mol * lce * (m.lam - 1.0) / (m.lam * m.lce_opt_m - lce)
    rg = rho * gamma
    rg3 = rg * rg * rg
    return (m.q0 + rg3) / (1.0 + rg3)


def force_velocity(f, q, fiso, lce, p: ModelParams):
    """Force-velocity in the textbook form of docs/model.md#force-velocity, vectorised:
    (v, slope), the CE velocity dl_ce/dt (m/s, negative = shortening) at normalised
    force f and its slope dv/df (m/s per unit of f) on the branch v is taken from.
    Written from the documented equations, not from kernels.force_velocity's
    common-denominator form, so the two share no rounding pattern (and no slip):

    * concentric, f <= F_isom: v = -v_scale l_opt ((F_isom + v_shape) / (f + v_shape) - 1),
      slope = v_scale l_opt (F_isom + v_shape) / (f + v_shape)^2, its derivative;
    * eccentric, F_isom < f <= f_lin: v = l_opt (p1 / (f + p2) + p3) with
      p1 = -v_scale ((1 - F_ecc) F_isom)^2 / (sigma (F_isom + v_shape)), p2 = -F_ecc F_isom,
      p3 = -p1 / (F_isom + p2); slope = -l_opt p1 / (f + p2)^2;
    * beyond f_lin = F_isom (1 + phi (F_ecc - 1)): the hyperbola's tangent at f_lin,
      h(f_lin) + h'(f_lin) (f - f_lin) with h(x) = l_opt (p1 / (x + p2) + p3) and
      h'(x) = -l_opt p1 / (x + p2)^2 (the derivative of h), slope h'(f_lin)."""
    m = p.muscle
    lopt = m.lce_opt_m
    f, q, fiso, lce = np.broadcast_arrays(*(np.asarray(a, float) for a in (f, q, fiso, lce)))
    vscale = np.minimum(1.0, 3.333 * q) * m.b_rel_per_s
    vshape = np.where(lce >= lopt, m.a_rel * fiso, m.a_rel)
    with np.errstate(divide="ignore", invalid="ignore"):
        v_con = -vscale * lopt * ((fiso + vshape) / (f + vshape) - 1.0)
        slope_con = vscale * lopt * (fiso + vshape) / (f + vshape) ** 2
        p1 = -vscale * ((1.0 - m.f_ecc) * fiso) ** 2 / (m.sigma * (fiso + vshape))
        p2 = -m.f_ecc * fiso
        p3 = -p1 / (fiso + p2)
        flin = fiso * (1.0 + m.f_lin_frac * (m.f_ecc - 1.0))
        v_hyp = lopt * (p1 / (f + p2) + p3)
        slope_hyp = -lopt * p1 / (f + p2) ** 2
        slope_lin = -lopt * p1 / (flin + p2) ** 2
        v_lin = lopt * (p1 / (flin + p2) + p3) + slope_lin * (f - flin)
    con, hyp = f <= fiso, f <= flin
    v = np.where(con, v_con, np.where(hyp, v_hyp, v_lin))
    slope = np.where(con, slope_con, np.where(hyp, slope_hyp, slope_lin))
    return v, slope


def ce_velocity(f, q, fiso, lce, p: ModelParams):
    """Force-velocity as docs/model.md#force-velocity states it, vectorised (m/s, negative = shortening)."""
    return force_velocity(f, q, fiso, lce, p)[0]


class Twin:
    """NumPy twin of kernels.muscles_step_trial over arrays of any leading shape."""

    def __init__(self, p: ModelParams, rte, fmax, kse, keys):
        self.p, self.rte, self.fmax, self.kse, self.keys = p, rte, fmax, kse, keys

    def step(self, t, dt, e, lmtc, g, l, n, tn, c, vmtc=0.0):
        """e, lmtc broadcast against the unit arrays (add a trailing unit axis).
        Updates g, l, n, tn, c in place; returns (fse, q, spiked)."""
        p, pool, mus = self.p, self.p.pool, self.p.muscle
        rec = e >= self.rte
        fr = np.where(rec, np.minimum(pool.rate_gain_pps * (e - self.rte) + pool.min_rate_pps,
                                      pool.max_rate_pps), 1.0)
        new = rec & np.isinf(tn)
        if new.any():
            tn[new] = t + phase_uniform(self.keys[new], c[new]) / fr[new]
            c[new] += np.uint64(1)
            n[new] = 0.0
        spiked = np.zeros(tn.shape, dtype=np.uint8)
        while True:
            fire = rec & (tn < t + dt)
            if not fire.any():
                break
            xi = std_normal(self.keys[fire], c[fire])
            c[fire] += np.uint64(1)
            cv = isi_cv(np.broadcast_to(e, fr.shape)[fire] - np.broadcast_to(self.rte, fr.shape)[fire], p)
            isi = np.maximum((1.0 + cv * xi) / fr[fire], pool.refractory_s)
            n[fire] = 0.5 / (isi * pool.max_rate_pps)
            tn[fire] += isi
            spiked[fire] = 1
        tn[~rec] = np.inf
        n[~rec] = 0.0
        lse = lmtc - l - mus.lse_slack_m
        fse = np.where(lse <= 0, 0.0, self.kse * lse * lse)
        fiso = force_length(l, p)
        q = active_state(g, l, p)
        fq = q * self.fmax
        f = fse / fq
        v, slope = force_velocity(f, q, fiso, l, p)
        # the stabilised CE step as docs/model.md#step-accuracy states it:
        # lce + dt (v + w vmtc) / D, D = (1 + z + z^2) / (1 + z), w = D - 1, with the step's
        # stiffness z = dt (dv/df) 2 kse lse / (q Fmax) (0 where the tendon is slack);
        # vmtc: dl_mtc/dt over the step (kernels.ce_update's), broadcast like lmtc
        z = np.where(lse <= 0, 0.0, dt * slope * 2.0 * self.kse * lse / fq)
        D = (1.0 + z + z * z) / (1.0 + z)
        cn = mus.c_mol_l * n
        tau = np.where(cn >= g, mus.tau_act_s, mus.tau_rel_s)
        g += dt * (cn - g) / tau
        l += dt * (v + (D - 1.0) * vmtc) / D
        return fse, q, spiked


def run_isometric_straightforward(params: ModelParams, plant, keys, excitation, nsteps):
    """The slow reference: for each trial, for each step, the NumPy twin over its units
    and one mujoco.mj_step, with the common input (CommonInput) when
    pool.common_input_sd > 0.  Returns the flexor force (T, nsteps) in N."""
    from .engine import build_state

    T = keys.shape[0]
    e_all = np.broadcast_to(np.asarray(excitation, float), (T, 2))
    st, (rte, fmax, kse), _ = build_state(params, keys, e_all, np.full((T, 2), params.muscle.l_mtc_ref_m))
    r_f, r_e = plant.moment_arms_m
    theta_ref = math.radians(params.plant.theta_ref_deg)
    lref = params.muscle.l_mtc_ref_m
    out = np.zeros((T, nsteps))
    trials = plant.make_trials(T, isometric=True, python=True)
    for i in range(T):
        twin = Twin(params, rte, fmax, kse, keys[i])
        d = trials.datas[i]
        g, l, n, tn, c = st.g[i], st.l[i], st.n[i], st.tn[i], st.c[i]
        ci = CommonInput(params, keys[i, 0, 0], plant.dt) if params.pool.common_input_sd > 0 else None
        for k in range(nsteps):
            e = (ci.excitation(k, e_all[i]) if ci is not None else e_all[i])[:, None]
            th = d.qpos[0]
            lm = np.array([[lref - r_f * (th - theta_ref)], [lref + r_e * (th - theta_ref)]])
            om = d.qvel[0]  # the held joint creeps a little: its l_mtc rate, as the kernel passes it
            vm = np.array([[-r_f * om], [r_e * om]])
            fse, _, _ = twin.step(k * plant.dt, plant.dt, e, lm, g, l, n, tn, c, vm)
            d.ctrl[:] = fse.sum(axis=1)
            mujoco.mj_step(plant.model, d)
            out[i, k] = d.ctrl[0]
    return out
