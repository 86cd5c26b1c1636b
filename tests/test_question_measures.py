"""The measures a reviewer asks for (SD of speed, reversals,
speed and acceleration spectra, active units, peaks of a target-free prominence) and
the speed variance split around the ensemble mean.

Synthetic signals check the measures' definitions exactly; short flexions (10 deg/s
over 40 deg: 4 s at constant speed, the 3 s CV window) check that the runs carry
them and that what the kernel counts is what a recorded trial shows."""

import json

import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow import engine
from neuroelbow import measures as M
from neuroelbow import movement as mv

FS = 1000.0
KW = dict(speed_deg_s=10, amplitude_deg=40, trials=3, seed=2)
NEW_KEYS = ("sd_speed_deg_s", "reversal_fraction", "speed_band_power_pct", "accel_peak_hz", "active_units_flexor",
            "active_units_extensor", "recruited_units_flexor", "recruited_units_extensor", "speed_peaks_per_s_sd",
            "speed_power_above_20_hz_pct")


def _bands_sum(x):
    f, p = M.spectrum(x, FS)
    b = M.band_powers_pct(f, p, x.var())
    above = 100 * p[f >= 20.0].sum() * (f[1] - f[0]) / x.var()
    return b, sum(b.values()) + above


# ---------------------------------------------------------------------------------------
# spectra
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("f_mod", [9.0, 9.17])
def test_a_9_hz_modulation_is_found_at_9_hz(f_mod):
    """A 9 Hz ripple on a 5 deg/s trace, with a little seeded noise, filtered as the
    measures filter speed: its speed and acceleration spectra peak at 9 Hz (the bin
    of the 1/3 Hz resolution nearest it, or a neighbour where it lies midway) and
    the 8-12 Hz band holds most of the variance.  The ripple alone keeps > 95 % of
    its power in the band: on a bin (9.0 Hz) the untapered periodogram holds it in
    one bin (less the filter's edge transients: 99.99 % measured), between bins
    (9.17 Hz) its leakage spreads a little (docs/model.md#measures).  With the noise (unit
    white before the 20 Hz filter: ~7 % of the variance, spread over 0-20 Hz;
    measured 93 % in 8-12 Hz and < 2.5 % in each other band) the band holds > 85 %
    and no other band 5 %.  A wrong sampling rate, band edge or one-sided scaling
    puts it elsewhere."""
    rng = np.random.default_rng(7)
    t = np.arange(3000) / FS
    ripple = M.lowpass_speed(5.0 + np.sin(2 * np.pi * f_mod * t), FS)
    f, p = M.spectrum(ripple, FS)
    assert M.band_powers_pct(f, p, ripple.var())["8-12"] > (99.9 if f_mod == 9.0 else 95.0)
    x = M.lowpass_speed(5.0 + np.sin(2 * np.pi * f_mod * t) + rng.standard_normal(t.size), FS)
    f, p = M.spectrum(x, FS)
    res = f[1] - f[0]
    assert res == pytest.approx(1 / 3)
    assert abs(f[1:][np.argmax(p[1:])] - f_mod) <= res + 1e-9  # the nearest bin, or its neighbour midway
    b = M.band_powers_pct(f, p, x.var())
    assert b["8-12"] > 85.0
    assert max(v for k, v in b.items() if k != "8-12") < 5.0
    fa, pa = M.spectrum(M.acceleration(x, FS), FS)
    assert abs(M.peak_frequency(fa, pa) - f_mod) <= res + 1e-9


def test_band_powers_sum_to_the_variance():
    """Parseval: the five bands and the part above 20 Hz add up to the variance the
    CV's SD squares.  The spectrum is a periodogram of the whole window (one
    untapered segment, its mean removed), whose integral is the window's variance
    exactly, so the only tolerance is rounding (1e-9 of 100 %).  A tapered or
    segmented Welch estimate misses 0-50 % of the model's speed variance (slower
    than a segment), a two-sided or 'spectrum'-scaled one doubles or rescales it.
    Checked on a drifting random trace (the model's speed is mostly below 1 Hz) and
    on a white one; on a long white trace each band holds its width's share."""
    rng = np.random.default_rng(11)
    t = np.arange(3000) / FS
    drift = 5 + 2 * np.sin(2 * np.pi * 0.23 * t) + M.lowpass_speed(rng.standard_normal(t.size), FS, cutoff_hz=3.0)
    white = rng.standard_normal(3000)
    for x in (drift, white):
        b, total = _bands_sum(x)
        assert total == pytest.approx(100.0, abs=1e-9)
    # 300 s of white noise spreads evenly: each band's share is its width over Nyquist (500 Hz),
    # within the periodogram's scatter (a band of B Hz sums 300 B bins, each chi-square(2)/2:
    # relative SD 1/sqrt(300 B), 4.1 % for 2 Hz; 5 SD allowed)
    long = rng.standard_normal(300000)
    b, total = _bands_sum(long)
    assert total == pytest.approx(100.0, abs=1e-9)
    for name, (lo, hi) in M.SPEED_BANDS_HZ.items():
        assert b[name] == pytest.approx(100 * (hi - lo) / 500, rel=5 / np.sqrt(300 * (hi - lo)))


def test_reversals_and_sd_prominence_peaks_on_a_known_trace():
    """reversal_fraction is the share of samples below 0 (a sine of amplitude 2 about
    1 is below 0 for 1/3 of each cycle: arcsin(1/2)); peaks with a prominence of one
    SD count the 3 Hz sine's peaks whatever its mean (here 9 in 3 s), where the
    target-scaled count would need the target."""
    t = np.arange(3000) / FS
    x = 1 + 2 * np.sin(2 * np.pi * 3 * t)
    assert M.reversal_fraction(x) == pytest.approx(1 / 3, abs=2e-3)
    assert M.peaks_per_s(x, FS, prominence=x.std()) == pytest.approx(3.0)
    assert M.peaks_per_s(100 + x, FS, prominence=x.std()) == pytest.approx(3.0)


# ---------------------------------------------------------------------------------------
# the ensemble decomposition
# ---------------------------------------------------------------------------------------
def test_ensemble_parts_sum_to_the_total_and_correct_their_bias():
    """common + trial_to_trial = total (the trials' mean own variance) and + the
    trial means' spread = the pooled variance, to rounding, on arbitrary data.  On
    a deterministic trajectory s(t) plus independent noise of variance 1 across N
    = 4 trials, the raw common part is var(s) + 1/N on average and the corrected
    one var(s): over 400 draws each mean has a standard error of ~0.004 (measured
    SD of one draw ~0.08), so 0.02 separates them (the bias is 0.25)."""
    rng = np.random.default_rng(5)
    x = rng.standard_normal((5, 700)).cumsum(axis=1)
    d = M.ensemble_decomposition(x)
    assert d["common"] + d["trial_to_trial"] == pytest.approx(d["total"], rel=1e-12)
    assert d["total"] + d["between_trial_means"] == pytest.approx(d["pooled"], rel=1e-12)
    assert d["total"] == pytest.approx(x.var(axis=1).mean(), rel=1e-15)
    assert d["common_corrected"] + d["trial_to_trial_corrected"] == pytest.approx(d["total"], rel=1e-12)
    t = np.arange(500) / FS
    s = np.sqrt(2 * 0.5) * np.sin(2 * np.pi * 2 * t)  # var 0.5 over whole cycles
    raw, corr = [], []
    for _ in range(400):
        d = M.ensemble_decomposition(s + rng.standard_normal((4, t.size)))
        raw.append(d["common"])
        corr.append(d["common_corrected"])
    assert np.mean(corr) == pytest.approx(0.5, abs=0.02)
    assert np.mean(raw) == pytest.approx(0.75, abs=0.02)
    same = M.ensemble_decomposition(np.repeat(s[None], 3, axis=0))
    assert same["trial_to_trial"] <= 1e-12 * same["total"] and same["common"] == pytest.approx(same["total"])


def test_identical_trials_have_no_trial_to_trial_part(model):
    """Trials that run the same random numbers (one seed's keys for all three) are the
    same trial: the trial-to-trial part is zero and all the variance is common.
    With pool.isi_cv = 0 alone the trials still differ through their units'
    first-discharge phases (random per trial, docs/model.md#first-discharge): the part is then
    small but not zero (measured 5 % of the variance at 10 deg/s), and the
    Hill-only variant (rate mode: no discharges, so no phases) of the attribution is
    again identical trials."""
    plan = mv.FlexionPlan(start_deg=40, amplitude_deg=40, speed_deg_s=10)
    fld = mv.Field("load", 0.0)
    inp, n, _ = mv.build_inputs(model.params, model.plant, plan, fld)
    keys = np.repeat(engine.trial_keys(2, engine.STREAM_FLEX, [0], 2, model.params.pool.n_units), 3, axis=0)
    res = engine.run(model.params, model.plant, keys, n, movement=inp)
    d = mv.condition_measures(mv.speed_windows(res, plan), FS)["speed_variance"]
    assert d["total"] > 1.0  # the noisy trial does vary
    assert d["trial_to_trial"] <= 1e-20 * d["total"]
    quiet = ne.flexion(model.replace(pool={"isi_cv": 0.0}), attribution=True, **KW)
    qd = quiet.results["speed_variance"]
    full = ne.flexion(model, **KW).results["speed_variance"]
    assert qd["common"] + qd["trial_to_trial"] == pytest.approx(qd["total"], rel=1e-12)
    assert 0 < qd["trial_to_trial"] < 0.5 * full["trial_to_trial"]
    rate = quiet.results["attribution"]["speed_variance"]["rate_mode"]
    assert rate["trial_to_trial"] <= 1e-20 * rate["total"]
    # without ISI noise the no_isi_noise variant is the run itself: the noise makes none of it
    assert quiet.results["attribution"]["noise_share_of_trial_to_trial_variance"] == 0.0
    assert quiet.summary[0]["speed_variance_trial_to_trial_rate_mode"] == rate["trial_to_trial"]


# ---------------------------------------------------------------------------------------
# active units
# ---------------------------------------------------------------------------------------
def test_active_units_are_the_recorded_trials_discharging_units(model):
    """The per-trial active-unit count (the kernel's discharge count over the CV
    window) equals the count made from the recorded trial's own discharges
    (RunResult.detail spikes, the arrays the recording's raster is drawn from) in
    the same window; the recruited count is the mean over the window of E >= RTE on
    the recorded excitation.  Counting must not change the run."""
    fx = ne.flexion(model, detail_trial=1, **KW)
    res, row = fx.raw, fx.run["per_trial"][1]
    k0, k1 = mv.cv_window_steps(fx.plan, res.dt)
    spikes = res.detail["spikes"][k0:k1]  # (steps, M, U)
    assert np.array_equal(res.window_discharges[1], spikes.sum(axis=0))
    rte = res.rte
    for m, name in enumerate(("flexor", "extensor")):
        assert row[f"active_units_{name}"] == int(spikes[:, m, :].any(axis=0).sum())
        e = res.channel(f"{name}_excitation")[1, k0:k1]
        assert row[f"recruited_units_{name}"] == pytest.approx((e[:, None] >= rte[m]).sum(axis=1).mean(), rel=1e-12)
        assert 0 < row[f"active_units_{name}"] <= model.params.pool.n_units
    # a flexor that carries a load recruits more units
    loaded = ne.flexion(model, resistance_nm=2.0, **KW).results["active_units_flexor"]["mean"]
    assert loaded > fx.results["active_units_flexor"]["mean"]
    plain = engine.run(model.params, model.plant, res.keys, res.hist.shape[2],
                       movement=mv.build_inputs(model.params, model.plant, fx.plan, mv.Field("load", 0.0))[0])
    assert np.array_equal(plain.hist, res.hist)


# ---------------------------------------------------------------------------------------
# where the measures appear
# ---------------------------------------------------------------------------------------
def test_flex_json_sweep_and_study_carry_the_new_measures(tmp_path, model):
    """flex --json (results and per-trial rows), the sweep's conditions (equal to the
    flexion's, bit for bit, new keys included) and a study's trials.parquet carry
    the new measures; sd_speed_deg_s is cv x mean speed of each trial; the study's
    conditions.parquet carries the variance split."""
    import pyarrow.parquet as pq

    from neuroelbow import study as S
    from neuroelbow.cli import main

    out = tmp_path / "f.json"
    assert main(["flex", "--speed", "10", "--amplitude", "40", "--trials", "3", "--seed", "2", "--json", str(out),
                 "--plot", str(tmp_path / "f.png")]) == 0
    run = json.loads(out.read_text())
    assert (tmp_path / "f.png").stat().st_size > 0
    for k in NEW_KEYS + ("speed_variance", "spectra"):
        assert k in run["results"], k
    assert set(run["results"]["speed_band_power_pct"]) == set(M.SPEED_BANDS_HZ)
    sp = run["results"]["spectra"]
    assert sp["resolution_hz"] == pytest.approx(1 / 3) and len(sp["frequency_hz"]) == len(sp["speed_psd_deg2_s2_per_hz"])
    for t in run["per_trial"]:
        for k in NEW_KEYS:
            assert k in t, k
        assert t["sd_speed_deg_s"] == pytest.approx(t["cv_speed_pct"] * t["mean_speed_deg_s"] / 100, rel=1e-12)
        assert sum(t["speed_band_power_pct"].values()) + t["speed_power_above_20_hz_pct"] == pytest.approx(100, abs=1e-9)
    sw = ne.sweep(model, speeds=[10], resistances=[0.0], amplitude_deg=40, trials=3, seed=2)
    cell = dict(sw.run["conditions"][0]["results"])
    assert json.loads(json.dumps(cell)) == run["results"]
    assert sw.condition_trials[0][0]["active_units_flexor"] == run["per_trial"][0]["active_units_flexor"]
    # Python per-trial rows hold the bands as the study's flat columns
    assert sw.per_trial[0]["speed_band_power_pct_8_12"] == run["per_trial"][0]["speed_band_power_pct"]["8-12"]
    assert "speed_band_power_pct_8_12" in sw.summary[0] and "speed_variance_trial_to_trial" in sw.summary[0]
    st = S.validate_study({"scenario": "flex", "trials": 2, "seed": 3, "window_s": 1.0, "amplitude_deg": 40.0,
                           "factors": {"speed_deg_s": [20.0], "resistance_nm": [0.5]}})
    S.run_study(st, tmp_path / "st")
    tab = pq.read_table(tmp_path / "st" / "trials.parquet").to_pandas()
    units = json.loads(pq.read_table(tmp_path / "st" / "trials.parquet").schema.metadata[b"neuroelbow.units"])
    for k in [k for k in NEW_KEYS if k != "speed_band_power_pct"] + list(mv.BAND_COLUMNS):
        assert k in tab.columns and k in units, k
    np.testing.assert_allclose(tab["sd_speed_deg_s"], tab["cv_speed_pct"] * tab["mean_speed_deg_s"] / 100, rtol=1e-12)
    conds = pq.read_table(tmp_path / "st" / "conditions.parquet").to_pandas()
    assert "active_units_flexor" in conds.columns and "sd_speed_deg_s_sd" in conds.columns
    # the conditions table's variance split (from the chunks' window sums) is the flexion's, to rounding
    alone = ne.flexion(model, speed_deg_s=20, resistance_nm=0.5, amplitude_deg=40, trials=2, seed=3,
                       window_s=1.0).results["speed_variance"]
    for k in ("total", "common", "trial_to_trial", "trial_to_trial_corrected"):
        assert conds[f"speed_variance_{k}"].iloc[0] == pytest.approx(alone[k], rel=1e-9), k


def test_active_units_match_the_recording(tmp_path, model):
    """The recording of a flexion trial (--rrd, full detail) holds the same counts:
    the units whose raster (muscles/<m>/units/spikes/uNN) has a discharge in the CV
    window number active_units_<m>, and the window's mean of
    muscles/<m>/recruited_units is recruited_units_<m>.  Times are on the 1 ms grid
    (sample k at k ms), so a discharge at step k is in the window when k0 <= k < k1."""
    pytest.importorskip("rerun")
    from test_viz import column, entity_paths

    fx = ne.flexion(model, detail_trial=0, **KW)
    path = fx.record(tmp_path / "f.rrd")
    row = fx.run["per_trial"][0]
    k0, k1 = mv.cv_window_steps(fx.plan, fx.raw.dt)
    paths = entity_paths(path)
    for name in ("flexor", "extensor"):
        n = 0
        for p in (p for p in paths if p.startswith(f"/muscles/{name}/units/spikes/")):
            t, _ = column(path, p, "Scalars:scalars")
            k = np.round(np.asarray(t) / fx.raw.dt).astype(int)
            n += bool(np.any((k >= k0) & (k < k1)))
        assert n == row[f"active_units_{name}"]
        t, v = column(path, f"/muscles/{name}/recruited_units", "Scalars:scalars")
        v = np.array(v)[:, 0]
        assert v.size == fx.raw.hist.shape[2]
        assert v[k0:k1].mean() == pytest.approx(row[f"recruited_units_{name}"], rel=1e-12)
