"""The common synaptic input, the Moritz 2005 ISI CV, the resting
baseline, the segment CV, and the named parameter sets (docs/model.md#full-force-range)."""

import math

import numpy as np
import pytest
from scipy import signal, stats

import neuroelbow as ne
from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow.isometric import cv_zeroed, resting_force_n
from neuroelbow.measures import segment_stats
from neuroelbow.params import ModelParams, ParameterError
from neuroelbow import paramsets

from conftest import keys_for

CI = {"common_input_sd": 0.05, "common_input_cutoff_hz": 2.5}


def _iso_run(params, plant, e, nsteps, keys, **kw):
    return engine.run(params, plant, keys, nsteps, excitation=np.column_stack([e, np.zeros_like(e)]), **kw)


def test_amplitude_zero_is_bit_identical_to_the_paper(model, plant):
    """common_input_sd = 0 skips the draw entirely: the other common-input
    parameters then change nothing, bit for bit; a tiny amplitude does change the
    run (so the comparison can fail)."""
    keys = keys_for(3, seed=5)
    e = np.array([10.0, 30.0, 60.0])
    ref = _iso_run(model.params, plant, e, 400, keys).hist
    off = ModelParams.from_dict({"pool": {"common_input_sd": 0.0, "common_input_cutoff_hz": 9.0,
                                          "common_input_correlation": 0.7}})
    assert np.array_equal(_iso_run(off, plant, e, 400, keys).hist, ref)
    assert np.array_equal(_iso_run(paramsets.load_named("paper"), plant, e, 400, keys).hist, ref)
    on = ModelParams.from_dict({"pool": {"common_input_sd": 1e-3}})
    assert not np.array_equal(_iso_run(on, plant, e, 400, keys).hist, ref)


def test_common_input_chunked_and_batched_runs_are_identical(plant):
    """Counter-based: the common input of trial j is the same whether the run is cut
    into chunks of 37 steps or not, and whether trial j runs alone or in a batch."""
    p = ModelParams.from_dict({"pool": {**CI, "common_input_correlation": 0.4, "isi_cv_model": "moritz2005"}})
    keys = keys_for(3, seed=2)
    e = np.array([8.0, 25.0, 50.0])
    whole = _iso_run(p, plant, e, 300, keys).hist
    chunked = _iso_run(p, plant, e, 300, keys, chunk_steps=37).hist
    alone = _iso_run(p, plant, e[1:2], 300, keys[1:2]).hist
    assert np.array_equal(whole, chunked)
    assert np.array_equal(whole[1:2], alone)


def test_kernel_adds_the_documented_common_input(plant):
    """The excitation the units receive (recorded) is E (1 + sd y) with y the
    filter's output on the counter-based normals (kernels.common_input_series),
    clipped to [0, 100]: here E = 99 so the clip is exercised."""
    p = ModelParams.from_dict({"pool": CI})
    keys = keys_for(2, seed=4)
    e = np.array([20.0, 99.0])
    res = _iso_run(p, plant, e, 2000, keys)
    mp = K.pack_params(p, plant.dt)
    for i in range(2):
        y = K.common_input_series(keys[i], 0, 0, 2000, mp)
        want = np.clip(e[i] * (1.0 + CI["common_input_sd"] * y), 0.0, 100.0)
        np.testing.assert_array_equal(res.channel("flexor_excitation")[i], want)
    assert (res.channel("flexor_excitation")[1] == 100.0).any()


def test_filter_is_designed_once_per_process(plant):
    """Building the state again for the same cutoff and dt reuses the filter: its
    design ends in a multi-threaded BLAS dot product, whose spinning worker threads
    took a core from the next parallel kernel when every run designed it again
    (docs/model.md#decision-common-synaptic-input; README, the common input's cost)."""
    p = ModelParams.from_dict({"pool": CI})
    K.pack_params(p, plant.dt)
    before = K.common_input_filter.cache_info()
    keys = keys_for(2, seed=5)
    for _ in range(3):
        engine.build_state(p, keys, np.full((2, 2), 10.0), np.full((2, 2), p.muscle.l_mtc_ref_m), dt=plant.dt)
    after = K.common_input_filter.cache_info()
    assert after.misses == before.misses and after.hits == before.hits + 3
    b, a = K.common_input_filter(p.pool.common_input_cutoff_hz, plant.dt)
    assert not b.flags.writeable and not a.flags.writeable  # shared: no caller may change it


def test_common_input_spectrum_below_its_cutoff():
    """A 2nd-order Butterworth low-pass of white noise puts the fraction
    int_0^fc df / (1 + (f/fc)^4) / int_0^inf ... = 0.7806 of its power below the
    cutoff fc (bilinear warping at fc = 2.5 Hz, fs = 1 kHz: < 1e-4), and 0.47 %
    above 4 fc; its variance is 1 by construction.  Eight independent 120-s series
    (Welch, 20-s segments): the tolerances are 4 standard errors of the mean of
    the eight, from their own spread."""
    p = ModelParams.from_dict({"pool": CI})
    dt = 1e-3
    mp = K.pack_params(p, dt)
    keys = keys_for(8, seed=9)
    fc = CI["common_input_cutoff_hz"]
    below, far, var, kurt = [], [], [], []
    for i in range(8):
        y = K.common_input_series(keys[i], 0, 5000, 120_000, mp)  # 5 s settling of the filter
        f, pxx = signal.welch(y, fs=1 / dt, nperseg=20_000)
        below.append(pxx[f <= fc].sum() / pxx.sum())
        far.append(pxx[f > 4 * fc].sum() / pxx.sum())
        var.append(y.var())
        kurt.append(stats.kurtosis(y))
    total = math.pi / (2 * math.sqrt(2))  # int_0^inf dx / (1 + x^4)
    x = np.linspace(0, 4, 800_001)
    h2 = 1 / (1 + x ** 4)
    want = np.trapezoid(h2[x <= 1], x[x <= 1]) / total
    want_far = 1 - np.trapezoid(h2, x) / total
    se = lambda a: np.std(a, ddof=1) / math.sqrt(len(a))
    assert abs(np.mean(below) - want) < 4 * se(below) + 0.005  # + Welch's bin leakage at fc (one 0.05 Hz bin)
    assert abs(np.mean(far) - want_far) < 4 * se(far) + 0.0005
    assert abs(np.mean(var) - 1.0) < 4 * se(var)
    # Gaussian though its white input is uniform (kernels.common_pair): excess kurtosis
    # -1.2 sum h^4 / (sum h^2)^2 = -0.008 for this filter
    assert abs(np.mean(kurt) + 0.008) < 4 * se(kurt)


def test_common_input_correlation_between_muscles():
    """common_input_correlation rho: the two muscles' white inputs correlate with
    rho (so do the filtered ones, the filter being the same); 0 = independent.
    Tolerance: 4 / sqrt(N_eff) of a correlation estimate, N_eff the filtered series'
    independent samples."""
    keys = keys_for(1, seed=3)[0]
    for rho in (0.0, 0.6):
        p = ModelParams.from_dict({"pool": {**CI, "common_input_correlation": rho}})
        mp = K.pack_params(p, 1e-3)
        y0 = K.common_input_series(keys, 0, 5000, 100_000, mp)
        y1 = K.common_input_series(keys, 1, 5000, 100_000, mp)
        # the filtered series are correlated in time: ~ 1 / (2 fc dt) = 200 steps per independent sample
        n_eff = 100_000 / 200
        assert abs(np.corrcoef(y0, y1)[0, 1] - rho) < 4 / math.sqrt(n_eff)


def test_moritz_isi_cv_reproduces_its_curve_at_three_drives(plant):
    """The measured ISI CV of units at drives E - RTE = 0.4, 2.6 and 12 (one trial,
    60 s at E = 20) equals CV = 0.10 + 0.20 exp(-drive / 2.5) (Moritz et al. 2005):
    0.27, 0.17, 0.10, against the paper's constant 0.2.  ISIs are counted in 1-ms
    steps (quantisation adds 0.4 ms SD to ISI SDs of 4-30 ms: < 1 % of the CV).
    Tolerance: 4 standard errors of a CV from n ISIs, CV sqrt((1/2 + CV^2) / n)."""
    p = ModelParams.from_dict({"pool": {"isi_cv_model": "moritz2005"}})
    rte = K.unit_constants(p, 1)[0][0]
    E = 20.0
    drives = E - rte
    res = _iso_run(p, plant, np.array([E]), 60_000, keys_for(1, seed=8), detail_trial=0)
    spikes = res.detail["spikes"][:, 0, :]
    mp = K.pack_params(p)
    checked = 0
    for target in (0.4, 2.6, 12.0):
        u = int(np.argmin(np.where(drives >= 0, np.abs(drives - target), np.inf)))
        isi = np.diff(np.flatnonzero(spikes[:, u])) * plant.dt
        cv = isi.std() / isi.mean()
        want = mp[K.P_CV_FLOOR] + mp[K.P_CV_EXCESS] * math.exp(-drives[u] / mp[K.P_CV_DECAY])
        se = want * math.sqrt((0.5 + want ** 2) / isi.size)
        assert abs(cv - want) < 4 * se, (u, drives[u], cv, want, isi.size)
        checked += 1
    assert checked == 3


def test_segment_cv_equals_a_hand_computed_example():
    """x = 1 2 4 | 3 3 6 | 9 at 3 Hz, 1-s segments: the 7th sample is dropped; a
    3-point linear detrend leaves c (1, -2, 1), c = (x0 - 2 x1 + x2) / 6, so SD =
    |c| sqrt(2): sqrt(2)/6 and sqrt(2)/2 over means 7/3 and 4, CV = sqrt(2) 11/112;
    above a baseline of 1 (means 4/3 and 3), sqrt(2) 7/48."""
    x = np.array([[1.0, 2, 4, 3, 3, 6, 9]])
    sd, mean = segment_stats(x, 3.0, 1.0)
    np.testing.assert_allclose(sd, [[math.sqrt(2) / 6, math.sqrt(2) / 2]], rtol=1e-12)
    np.testing.assert_allclose(mean, [[7 / 3, 4.0]], rtol=1e-12)
    m = {"mean": x[:, :6].mean(1), "sd": x[:, :6].std(1), "seg_sd": sd, "seg_mean": mean}
    np.testing.assert_allclose(100 * np.mean(sd / mean, axis=1), [100 * math.sqrt(2) * 11 / 112], rtol=1e-12)
    np.testing.assert_allclose(cv_zeroed(m, np.array([1.0]), "segments"), [100 * math.sqrt(2) * 7 / 48],
                               rtol=1e-12)
    with pytest.raises(ValueError):
        segment_stats(x, 3.0, 5.0)  # no whole segment


def test_zeroed_cv_larger_at_2_nearly_equal_at_40_pct_mvc(model):
    """The resting baseline (E = 0, same seeds) is the static resting force, ~10 N
    (0.5 %MVC), so the CV above it is (mean / (mean - 10 N)) times the total-force
    CV: ~1.5 times at 2 %MVC (E = 4.3), ~1.01 times at 40 %MVC (E = 36.6)."""
    r = ne.isometric(model, excitation=[4.3, 36.6], trials=3, duration_s=1.5, discard_s=0.5, seed=0)
    rest = r.run["resting_force_n"]["mean"]
    assert rest == pytest.approx(resting_force_n(model.params), rel=1e-6)  # noise-free: the static floor
    low, high = r.levels
    assert 1.5 < low["mean_force_mvc_pct"] < 2.5 and 35 < high["mean_force_mvc_pct"] < 45
    ratio_low = low["cv_force_zeroed_pct"]["mean"] / low["cv_force_pct"]["mean"]
    ratio_high = high["cv_force_zeroed_pct"]["mean"] / high["cv_force_pct"]["mean"]
    assert ratio_low > 1.2
    assert 1.0 < ratio_high < 1.03


def test_common_drive_raises_cv_at_30_and_50_pct_mvc():
    """The issue's check of the common-drive set (--params common-drive): at 30 and
    50 %MVC its CV of force exceeds the paper model's (~1.1 and 0.8 % there, against
    Moritz's 1.5-1.75 %).  Levels as excitations E = 29.5 and 44 (30 and 49 %MVC in
    both sets, checked to 2 %MVC) rather than %MVC targets: with a dozen trials the
    calibration can land on a large unit's recruitment step.  12 trials x 3 s (the
    paper's protocol); the difference of the mean CVs must exceed 3 standard errors
    (the per-trial CVs' SDs over sqrt(12), combined)."""
    kw = dict(excitation=[29.5, 44.0], trials=12, duration_s=3.0, discard_s=1.0, seed=3)
    paper = ne.isometric(ne.Model("paper"), **kw)
    cd = ne.isometric(ne.Model("common-drive"), **kw)
    for r in (paper, cd):
        assert [abs(lv["mean_force_mvc_pct"] - t) < 2.0 for lv, t in zip(r.levels, (30, 49))] == [True, True]
    for a, b in zip(paper.trial_measures, cd.trial_measures):
        se = math.sqrt(a["cv_pct"].var(ddof=1) / 12 + b["cv_pct"].var(ddof=1) / 12)
        assert b["cv_pct"].mean() - a["cv_pct"].mean() > 3 * se


def test_named_sets_and_their_errors(tmp_path, monkeypatch):
    assert {"paper", "common-drive"} <= set(paramsets.names())
    assert paramsets.load_named("paper") == ModelParams()
    cd = ne.load_params("common-drive")
    assert cd.pool.isi_cv_model == "moritz2005" and cd.pool.common_input_sd > 0
    monkeypatch.chdir(tmp_path)  # a file of that name wins over the shipped set
    (tmp_path / "common-drive").write_text("[pool]\nisi_cv = 0.1\n")
    assert ne.load_params("common-drive").pool.isi_cv == 0.1
    with pytest.raises(ParameterError, match="shipped parameter set"):
        ne.load_params("no-such-set")
    with pytest.raises(ParameterError, match="isi_cv_model"):
        ModelParams.from_dict({"pool": {"isi_cv_model": "poisson"}})
    with pytest.raises(ParameterError, match="cv_method"):
        ne.isometric(excitation=[10], trials=2, duration_s=0.5, discard_s=0.1, cv_method="segments")
