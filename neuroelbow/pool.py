"""The motor-unit pool's constants and rate coding (docs/model.md#motor-unit-pool), in NumPy.

These are the closed-form parts; the discharge process itself (ISI draws, held
stimulation) runs inside the kernels (:mod:`neuroelbow.kernels`) and its NumPy
twin (:mod:`neuroelbow.reference`).
"""

from __future__ import annotations

import numpy as np

from .params import MuscleParams, PoolParams

__all__ = ["recruitment_thresholds", "peak_forces", "tendon_stiffness", "firing_rate"]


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
