"""The motor-unit pool's constants and rate coding (docs/model.md#motor-unit-pool), in NumPy.

These are the closed-form parts; the discharge process itself (ISI draws, held
stimulation) runs inside the kernels (:mod:`neuroelbow.kernels`) and its NumPy
twin (:mod:`neuroelbow.reference`).
"""

from __future__ import annotations

import numpy as np

from .params import MuscleParams, PoolParams

__all__ = ["recruitment_thresholds", "peak_forces", "tendon_stiffness", "firing_rate", "isi_cv_at",
           "pulse_area_gains"]


def recruitment_thresholds(pool: PoolParams) -> np.ndarray:
    """RTE(i) = exp(i ln(RR) / n), i = 1..n (paper eq. 7). Shape (n,), units of E."""
    i = np.arange(1, pool.n_units + 1)
    return np.exp(i * np.log(pool.recruitment_range) / pool.n_units)


def peak_forces(pool: PoolParams) -> np.ndarray:
    """Fmax(i) = h exp(i ln(RF) / n) with h so that sum(Fmax) = total (paper eq. 9). Shape (n,), N."""
    i = np.arange(1, pool.n_units + 1)
    shape = np.exp(i * np.log(pool.force_range) / pool.n_units)
    return pool.total_fmax_n * shape / shape.sum()


def tendon_stiffness(fmax_n: np.ndarray, muscle: MuscleParams) -> np.ndarray:
    """kse = Fmax / (strain * lse_slack)^2, so each unit's tendon carries Fmax at that
    strain (paper eq. 3). Same shape as fmax_n, N/m^2."""
    return fmax_n / (muscle.tendon_strain_at_fmax * muscle.lse_slack_m) ** 2


def firing_rate(excitation, rte: np.ndarray, pool: PoolParams) -> np.ndarray:
    """Noise-free firing rate in pps (paper eq. 8), 0 where E < RTE, capped at FR_max.

    excitation broadcasts against rte (e.g. shape (..., 1) against (n,))."""
    e = np.asarray(excitation, dtype=float)
    fr = pool.rate_gain_pps * (e - rte) + pool.min_rate_pps
    fr = np.minimum(fr, pool.max_rate_pps)
    return np.where(e >= rte, fr, 0.0)


def isi_cv_at(drive, pool: PoolParams) -> np.ndarray:
    """A unit's ISI CV at drive = E - RTE (units of E): pool.isi_cv under
    pool.isi_cv_model "constant"; under "moritz2005" (and isi_cv > 0)
    isi_cv_floor + isi_cv_excess exp(-drive / isi_cv_decay_e), as the kernel draws it."""
    d = np.asarray(drive, dtype=float)
    if pool.isi_cv_model == "moritz2005" and pool.isi_cv > 0.0:
        return pool.isi_cv_floor + pool.isi_cv_excess * np.exp(-d / pool.isi_cv_decay_e)
    return np.full(d.shape, pool.isi_cv)


# the Monte Carlo behind pulse_area_gains: a build constant, not a run's randomness (its
# own fixed seed; the same normal draws at every drive, so the table is smooth in the
# drive); 96 trains x 1200 intervals per drive leave a standard error of ~0.015 % of
# the gain (measured over the replicate trains), ~1/300 of the ~5 % it corrects
PULSE_GAIN_TRAINS, PULSE_GAIN_INTERVALS, PULSE_GAIN_BURN_IN, PULSE_GAIN_SEED = 96, 1200, 60, 20261217


def pulse_area_gains(pool: PoolParams, muscle: MuscleParams, dt: float, drives: np.ndarray) -> np.ndarray:
    """pool.pulse_area = "matched" (docs/model.md#decision-pulse-area): the factor on
    the pulse's area at each drive = E - RTE (units of E) that gives a unit firing at
    that steady drive, with its ISI noise, the interval rule's mean Ca2+ concentration.

    Under the interval rule a noisy held nFR, taken up with tau_act and released with
    tau_rel = 2 tau_act, raises the mean gamma above c <nFR> (its noise bias; 4.6 % at
    8 pps to 5.6 % at 41.6 pps with CV 0.2 and dt = 1 ms); under the pulse rule gamma
    is linear in the discharge train and its mean is c rate / (2 FR_max) whatever the
    noise.  The gain is the ratio of the two means on the same discharge trains, the
    kernel's discrete dynamics solved interval by interval (gamma's Euler step is a
    geometric sequence while nFR is held):

      interval rule: a level s = 1 / ISI held for the n steps from the discharge's step
        to the next's; the sum of gamma over them is n s + (gamma0 - s)(1 - a^n) / (1 - a),
        a = 1 - dt / tau (tau_act where s >= gamma0, else tau_rel), and gamma ends at
        s + (gamma0 - s) a^n;
      pulse rule: each discharge adds tau_rel / dt jumps' worth to the sum, so its mean
        is the trains' discharge rate (both in units of c / (2 FR_max)).

    ISIs are drawn as the kernel draws them, max((1 + cv xi) / FR, refractory), with
    the unit's FR and CV at the drive (firing_rate's law, isi_cv_at).  Without ISI noise
    every gain is 1 (there is no bias to match).  Returns an array shaped like drives."""
    drives = np.asarray(drives, dtype=float)
    if pool.isi_cv <= 0.0:
        return np.ones(drives.shape)
    fr = np.minimum(pool.rate_gain_pps * drives + pool.min_rate_pps, pool.max_rate_pps).reshape(-1, 1)
    cv = isi_cv_at(drives, pool).reshape(-1, 1)
    n_rep, burn = PULSE_GAIN_TRAINS, PULSE_GAIN_BURN_IN
    xi = np.random.default_rng(PULSE_GAIN_SEED).standard_normal((PULSE_GAIN_INTERVALS + burn, n_rep))
    a_act, a_rel = 1.0 - dt / muscle.tau_act_s, 1.0 - dt / muscle.tau_rel_s
    shape = (fr.shape[0], n_rep)
    t, k = np.zeros(shape), np.zeros(shape)
    g = np.broadcast_to(fr, shape).copy()  # from the noise-free mean (the initial equilibrium's)
    total, steps = np.zeros(shape), np.zeros(shape)
    for j in range(xi.shape[0]):
        isi = np.maximum((1.0 + cv * xi[j]) / fr, pool.refractory_s)
        s = 1.0 / isi
        t = t + isi
        k1 = np.floor(t / dt)
        n = k1 - k
        a = np.where(s >= g, a_act, a_rel)
        an = a ** n
        if j >= burn:
            total += n * s + (g - s) * (1.0 - an) / (1.0 - a)
            steps += n
        g = s + (g - s) * an
        k = k1
    rate = PULSE_GAIN_INTERVALS * n_rep / (steps.sum(axis=1) * dt)  # discharges per second
    return (total.sum(axis=1) / steps.sum(axis=1) / rate).reshape(drives.shape)
