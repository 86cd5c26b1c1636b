"""Pool constants and rate coding against the formulas of docs/model.md#motor-unit-pool."""

import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow.pool import firing_rate, peak_forces, recruitment_thresholds


def test_thresholds_and_peak_forces_match_formulas(params):
    pool = params.pool
    i = np.arange(1, 61)
    rte = recruitment_thresholds(pool)
    np.testing.assert_allclose(rte, np.exp(i * np.log(75.0) / 60), rtol=1e-15)
    assert np.all(np.diff(rte) > 0), "recruitment order: unit i+1 is recruited after unit i"
    assert rte[-1] == pytest.approx(75.0)
    fmax = peak_forces(pool)
    assert fmax.sum() == pytest.approx(2000.0, rel=1e-12)
    assert np.all(np.diff(fmax) > 0)
    assert fmax[-1] / fmax[0] == pytest.approx(108.1 ** (59 / 60), rel=1e-12)
    assert 95 < fmax[-1] / fmax[0] < 105  # "a 1:100 ratio"
    # h: the constant of eq. 9
    h = fmax[0] / np.exp(np.log(108.1) / 60)
    np.testing.assert_allclose(fmax, h * np.exp(i * np.log(108.1) / 60), rtol=1e-12)


def test_rate_is_mfr_at_recruitment_and_capped(params):
    pool = params.pool
    rte = recruitment_thresholds(pool)
    fr_at = firing_rate(rte, rte, pool)
    np.testing.assert_allclose(fr_at, 8.0)
    assert np.all(firing_rate(rte - 1e-9, rte, pool) == 0.0)
    assert np.all(firing_rate(100.0, rte, pool) == pytest.approx(41.6))
    # the last unit saturates at E = RTE(60) + (41.6 - 8)/1.36 = 99.7
    assert firing_rate(99.6, rte, pool)[-1] < 41.6
    assert firing_rate(99.8, rte, pool)[-1] == pytest.approx(41.6)


def _isi_samples(params, e, unit, trials, seconds, seed=3):
    """Exact inter-spike intervals (s) of one unit at constant excitation, from the
    kernel: `trials` independent trials (their own streams) stepped together; each
    trial's intervals from its second discharge on (the first discharge's time is the
    drawn start-up phase, not an interval of the process)."""
    keys = engine.trial_keys(seed, 0, np.arange(trials), 2, 60)
    ee = np.tile([[e, 0.0]], (trials, 1))
    lm = np.full((trials, 2), 0.312)
    st, (rte, fmax, kse), mp = engine.build_state(params, keys, ee, lm)
    force = np.zeros((trials, 2))
    times = [[] for _ in range(trials)]
    for k in range(int(seconds * 1000)):
        before = st.tn[:, 0, unit].copy()
        K.step_muscles(k * 1e-3, 1e-3, ee, lm, rte, fmax, kse, keys, mp, st.g, st.l, st.n, st.tn, st.c,
                       st.out_f, st.out_q, st.out_s, force)
        for t in np.flatnonzero(st.out_s[:, 0, unit]):
            times[t].append(before[t])
    return np.concatenate([np.diff(ts)[1:] for ts in times])


def test_isi_cv_is_0p2(params):
    """Empirical ISI CV at constant E.  Unit 10 at E = 20 fires at
    1.36 (20 - RTE10) + 8 = 33.3 pps; 30 trials x 2.5 s give ~2300 ISIs.  The
    sampling SD of a CV estimate is about CV / sqrt(2 N) = 0.003; we allow 4 of those
    (0.012)."""
    isi = _isi_samples(params, 20.0, 9, 30, 2.5)
    rte = recruitment_thresholds(params.pool)[9]
    expected_rate = 1.36 * (20 - rte) + 8
    assert isi.size > 1500
    cv = isi.std() / isi.mean()
    assert cv == pytest.approx(0.2, abs=4 * 0.2 / np.sqrt(2 * isi.size))
    assert 1 / isi.mean() == pytest.approx(expected_rate, rel=4 * 0.2 / np.sqrt(isi.size))


def test_random_draws_are_standard_normal():
    """Counter-based normals: KS test against N(0, 1) at a fixed key."""
    from scipy import stats
    from neuroelbow import reference

    x = reference.std_normal(np.uint64(12345), np.arange(20000, dtype=np.uint64))
    assert stats.kstest(x, "norm").pvalue > 1e-3
    kx = np.array([K.std_normal(np.uint64(12345), np.uint64(c)) for c in range(200)])
    np.testing.assert_allclose(kx, x[:200], rtol=0, atol=1e-14)
