"""The discharge-locked stimulation option, pool.stimulation = "pulse"
(docs/model.md#stimulation-pulse): each discharge raises the unit's Ca2+ by a fixed
step instead of holding nFR over the interval (the paper's "interval" rule, the default,
which tests/test_golden.py keeps bit-identical).

What is checked, on the isometric protocol's flexor (4 trials x 5 s, the first 1 s
dropped; all runs shared by a module fixture):

* the mean force: equal to the interval rule's without ISI noise (the pulse's area is
  derived so that a unit at a steady rate has the interval rule's mean Ca2+), and,
  with the paper's ISI noise, equal to it under pool.pulse_area = "matched" (the
  default, the issue's criterion), while with the noise-free area ("steady") the
  pulse rule's mean is unmoved by the noise and the interval rule's rises: the
  interval rule's own noise bias, which "matched" copies;
* the matched area's factor: its event-driven computation against the kernel's
  recurrence stepped one step at a time;
* the force now ripples at the firing rate: at E = 5 the share of its variance in
  6-20 Hz is at least 3x the interval rule's (the issue's criterion);
* fusion: a unit's relative ripple falls as its rate rises;
* the parameter through the command line (`--params pulse`, a TOML file), and a bad
  value refused in one line with exit 2.
"""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

import neuroelbow as ne
from neuroelbow import engine

ROOT = Path(__file__).resolve().parent.parent
DURATION_S, DISCARD_S, TRIALS = 5.0, 1.0, 4
LEVELS = (5.0, 20.0)


def _run(model, isi_cv, detail_trial=-1):
    """The isometric flexor at E = 5 and E = 20 (TRIALS each, one batch; the
    antagonist at rest), the levels' keys as the isometric protocol draws them."""
    p, plant = model.params, model.plant
    keys = engine.trial_keys(0, engine.STREAM_LEVELS, np.tile(np.arange(TRIALS), len(LEVELS)), 2, p.pool.n_units)
    e = np.zeros((TRIALS * len(LEVELS), 2))
    e[:, 0] = np.repeat(LEVELS, TRIALS)
    res = engine.run(p, plant, keys, int(round(DURATION_S / plant.dt)), excitation=e,
                     isi_cv=(isi_cv, isi_cv), detail_trial=detail_trial)
    k0 = int(round(DISCARD_S / plant.dt))
    f = res.channel("flexor_force_n")[:, k0:]
    return {E: f[i * TRIALS:(i + 1) * TRIALS] for i, E in enumerate(LEVELS)}, res, k0


@pytest.fixture(scope="module")
def runs():
    base = ne.Model()
    pulse = base.replace(pool={"stimulation": "pulse"})
    steady = pulse.replace(pool={"pulse_area": "steady"})
    out = {}
    for name, model in (("interval", base), ("pulse", pulse), ("steady", steady)):
        out[name, 0.2] = _run(model, 0.2)[0]
        # noise-free; the detail trial is the first at E = 20 (units from 8 to 34 pps)
        out[name, 0.0], res, k0 = _run(model, 0.0, detail_trial=TRIALS)
        out[name, "units"] = res.detail, k0
    return out


def _mean(f):
    """The level's mean force (N) and its standard error across trials."""
    m = f.mean(axis=1)
    return m.mean(), m.std(ddof=1) / np.sqrt(m.size)


def _band_share(f, dt, lo, hi):
    """Per trial, the share of the force's variance in [lo, hi] Hz (Welch, 2 s segments)."""
    fr, p = signal.welch(f, fs=1.0 / dt, nperseg=2000, axis=-1)
    band = (fr >= lo) & (fr <= hi)
    return p[:, band].sum(axis=1) / p[:, 1:].sum(axis=1)


@pytest.mark.parametrize("E", LEVELS)
def test_pulse_mean_force_equals_the_interval_rule_without_isi_noise(runs, E):
    """A unit at a steady rate: the pulse's area makes its mean Ca2+ the interval rule's
    c FR / (2 FR_max) exactly (docs/model.md#stimulation-pulse).  What remains is the
    curvature of q(gamma) over the pulse's ripple: for a single unit's periodic
    solution at optimal length, +2.0 % of mean q at 8 pps, -0.9 % to -1.4 % at 10-13
    pps, under 0.5 % from 20 pps up; the pool's force mixes these, so it is within
    2 % (measured +0.35 % at E = 5, +0.15 % at E = 20).  Without ISI noise the trials
    differ only in their discharge phases: the sampling error is ~0.01 %."""
    got, _ = _mean(runs["pulse", 0.0][E])
    want, _ = _mean(runs["interval", 0.0][E])
    assert abs(got / want - 1.0) < 0.02, (got, want)


@pytest.mark.parametrize("E", LEVELS)
def test_isi_noise_moves_the_interval_rules_mean_force_not_the_steady_pulses(runs, E):
    """The control for the matched area: with the noise-free area (pulse_area =
    "steady") and the paper's ISI noise (CV 0.2) the two rules' mean forces differ by
    the interval rule's own noise bias: holding a noisy nFR through eq. 1's asymmetric
    time constants (rising with tau_act, falling with tau_rel = 2 tau_act) raises its
    mean gamma above c <nFR> (4.6-5.6 % for one unit at 8-42 pps), while under the
    pulse rule gamma is linear in the discharge train, so its mean depends on the rate
    alone.  Measured (4 trials x 5 s): interval +5.4 % at E = 5 and +2.2 % at E = 20
    with the noise on, steady pulse -0.3 % and -0.3 %.  Bounds: the pulse's shift
    within 1 % (the noisy mean's standard error is 0.15 %: ~6 SE), the interval rule's
    at least 1.5 % (at E = 20 that is ~5 of its 0.07 % standard errors below the measured 2.2 %)."""
    pulse_noisy, se = _mean(runs["steady", 0.2][E])
    pulse_free, _ = _mean(runs["steady", 0.0][E])
    int_noisy, _ = _mean(runs["interval", 0.2][E])
    int_free, _ = _mean(runs["interval", 0.0][E])
    assert abs(pulse_noisy / pulse_free - 1.0) < 0.01, (pulse_noisy, pulse_free, se)
    assert int_noisy / int_free - 1.0 > 0.015, (int_noisy, int_free)


@pytest.mark.parametrize("E", LEVELS)
def test_matched_pulse_mean_force_is_the_interval_rules_with_isi_noise(runs, E):
    """The issue's criterion, on the defaults (pulse_area = "matched"): with the paper's
    ISI noise the pulse rule's mean force equals the interval rule's (measured +0.10 %
    at E = 5, +0.11 % at E = 20; the steady area gave -5.1 % and -2.3 %).  The factor
    matches the mean Ca2+ unit by unit; what it leaves is the curvature of q(gamma) over
    the two rules' different fluctuations (the noise-free rules differ by 0.35 %).
    Bound 1 %: that residual plus ~4 standard errors of the difference (0.15 % and
    0.13 % at E = 5)."""
    pulse, se_p = _mean(runs["pulse", 0.2][E])
    interval, se_i = _mean(runs["interval", 0.2][E])
    assert abs(pulse / interval - 1.0) < 0.01, (pulse, interval, se_p, se_i)


def test_without_isi_noise_the_matched_area_is_the_steady_one(runs):
    """Without ISI noise there is no bias to match: the factor is exactly 1 (the kernel
    takes 1 for a muscle whose CV is 0), so both areas give the same forces bit for bit."""
    for E in LEVELS:
        np.testing.assert_array_equal(runs["pulse", 0.0][E], runs["steady", 0.0][E])
    assert not np.array_equal(runs["pulse", 0.2][5.0], runs["steady", 0.2][5.0])


def test_the_matched_factor_is_the_kernels_recurrence_stepped():
    """pool.pulse_area_gains solves the kernel's Ca2+ recurrence interval by interval
    (geometric sums).  Here the same recurrence is stepped 1 ms at a time, on trains
    drawn independently (another seed): gamma + dt (s - gamma) / tau under the interval
    rule (s = 1 / ISI held from the discharge's step, tau = tau_act where s >= gamma,
    else tau_rel), and for the pulse rule the discharge rate.  At 8 and 20.6 pps
    (drives 0 and 9.26) with CV 0.2, 64 trains x 40 s, the ratio of the means is the
    table's within 0.2 % (the stepped estimate's standard error, over its trains, is
    ~0.03 %, the table's ~0.015 %; the rest is the ISI draw's discretisation at
    sub-step level, which both share).  And without noise the factor is 1."""
    from neuroelbow.params import ModelParams
    from neuroelbow.pool import pulse_area_gains

    p = ModelParams()
    dt, tau_act, tau_rel = 1e-3, p.muscle.tau_act_s, p.muscle.tau_rel_s
    drives = np.array([0.0, 9.26])
    table = pulse_area_gains(p.pool, p.muscle, dt, drives)
    rng = np.random.default_rng(7)
    fr = np.minimum(p.pool.min_rate_pps + p.pool.rate_gain_pps * drives, p.pool.max_rate_pps)[:, None]
    ntr, nsteps, burn = 64, 40_000, 2_000
    shape = (fr.shape[0], ntr)
    t_next = rng.uniform(0, 1, shape) / fr  # first discharges at random phases
    s = np.broadcast_to(fr, shape).copy()
    g = s.copy()
    total, count = np.zeros(shape), np.zeros(shape)
    for k in range(nsteps):
        t_end = (k + 1) * dt
        fire = t_next < t_end
        while fire.any():  # a discharge in this step: the next interval's level, from this step on
            isi = np.maximum((1.0 + p.pool.isi_cv * rng.standard_normal(shape)) / fr, p.pool.refractory_s)
            s = np.where(fire, 1.0 / isi, s)
            if k >= burn:
                count += fire
            t_next = np.where(fire, t_next + isi, t_next)
            fire = t_next < t_end
        if k >= burn:
            total += g
        g = g + dt * (s - g) / np.where(s >= g, tau_act, tau_rel)
    rate = count.sum(axis=1) / ((nsteps - burn) * dt * ntr)
    stepped = total.sum(axis=1) / ((nsteps - burn) * ntr) / rate
    np.testing.assert_allclose(stepped, table, rtol=2e-3)
    assert np.all(table > 1.03)
    assert np.all(pulse_area_gains(dataclasses.replace(p.pool, isi_cv=0.0), p.muscle, dt, drives) == 1.0)


def test_pulse_force_ripples_at_the_firing_rate(runs):
    """The issue's criterion, at E = 5 with the ISI noise: the share of the force's
    variance in 6-20 Hz (the recruited units fire at 8-13 pps) at least 3x the interval
    rule's.  Measured 0.55 against 0.013 (42x; the trials' shares vary by ~0.02 and
    ~0.005, far inside the factor)."""
    dt = ne.Model().plant.dt
    pulse = _band_share(runs["pulse", 0.2][5.0], dt, 6.0, 20.0).mean()
    interval = _band_share(runs["interval", 0.2][5.0], dt, 6.0, 20.0).mean()
    assert pulse >= 3.0 * interval, (pulse, interval)


def test_a_units_ripple_falls_as_its_rate_rises(runs):
    """Fusion.  At E = 20 without ISI noise every recruited unit fires periodically at
    FR = min(8 + 1.36 (E - RTE), 41.6) pps; under the pulse rule its tendon force
    ripples at that rate, the relative ripple (peak-to-peak / mean over the kept
    window) falling strictly as the rate rises, from the last recruited (slowest) to
    the first (fastest).  Under the interval rule the same units hold a constant force
    (ripple < 1e-6 of it: the initial equilibrium is exact)."""
    p = ne.Model().params.pool
    from neuroelbow.pool import recruitment_thresholds

    rte = recruitment_thresholds(p)
    on = np.flatnonzero(rte <= 20.0)
    rate = np.minimum(p.min_rate_pps + p.rate_gain_pps * (20.0 - rte[on]), p.max_rate_pps)
    assert rate.min() < 10.0 and rate.max() > 30.0 and on.size >= 20

    def ripple(detail, k0):
        f = detail["unit_force_n"][k0:, 0, on]  # (steps, units) of the flexor
        return np.ptp(f, axis=0) / f.mean(axis=0)

    rp = ripple(*runs["pulse", "units"])
    order = np.argsort(rate)
    assert np.all(np.diff(rp[order]) < 0), list(zip(rate[order].round(1), rp[order].round(3)))
    assert rp[order][0] > 10 * rp[order][-1]
    assert np.all(ripple(*runs["interval", "units"]) < 1e-6)


def _cli(*args, cwd):
    env = dict(os.environ, RERUN_ANALYTICS="false", MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def test_the_command_line_takes_the_pulse_rule(tmp_path):
    """`--params pulse` (the shipped set; a TOML file's `[pool] stimulation = "pulse"`
    goes the same way, as the refusal below shows) runs it and records it in the
    result; the default's result does not name the parameter at all (results of the
    paper's model are unchanged)."""
    r = _cli("isometric", "--excitation", "5", "--trials", "1", "--duration", "1.2", "--discard", "0.2",
             "--params", "pulse", "--json", "out.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "out.json").read_text())["params"]["pool"]["stimulation"] == "pulse"
    assert ne.load_params("pulse").pool.stimulation == "pulse"
    assert "stimulation" not in ne.Model().params.to_dict()["pool"]


def test_the_command_line_refuses_a_bad_stimulation_in_one_line(tmp_path):
    (tmp_path / "bad.toml").write_text('[pool]\nstimulation = "twitch"\n')
    r = _cli("isometric", "--excitation", "5", "--trials", "1", "--duration", "1.2", "--discard", "0.2",
             "--params", "bad.toml", cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "pool.stimulation='twitch' must be one of interval, pulse" in lines[0], r.stderr


def test_one_units_mean_ca_is_the_interval_rules_at_a_steady_rate():
    """The kernel's pulse, unit by unit (the derivation of docs/model.md#stimulation-pulse):
    a single noise-free unit (a pool of one: its threshold is E = 75) at E = 85 (21.6 pps)
    stepped for 2.5 s by the unit kernel alone (the first 1 s left out of the mean).  Its gamma follows gamma + dt (0 - gamma)
    / tau_rel + jump (discharges in the step), jump = c / (2 FR_max tau_rel), and its
    mean over whole periods (from one discharge's step to a later one's) is the interval
    rule's c FR / (2 FR_max): the recurrence is linear, so over m periods the mean is
    m jump tau_rel / (m T) = c / (2 FR_max T), up to the difference of gamma at the two
    ends' steps (the period is not a whole number of steps: they differ by < 1 step's
    phase, a share ~dt / T / m of the mean, < 0.1 %; bound 0.5 %)."""
    from neuroelbow import kernels as K
    from neuroelbow.kernel_inputs import pulse_jump_mol_l

    params = ne.ModelParams.from_dict({"pool": {"n_units": 1, "isi_cv": 0.0, "stimulation": "pulse"}})
    dt, nsteps, E = 1e-3, 2500, 85.0
    keys = engine.trial_keys(0, engine.STREAM_LEVELS, [0], 2, 1)
    e = np.array([[E, 0.0]])
    lm = np.full((1, 2), params.muscle.l_mtc_ref_m)
    st, (rte, fmax, kse), mp = engine.build_state(params, keys, e, lm, dt=dt)
    fr = params.pool.min_rate_pps + params.pool.rate_gain_pps * (E - rte[0, 0])
    jump, tau = pulse_jump_mol_l(params), params.muscle.tau_rel_s
    force = np.zeros((1, 2))
    g = np.empty(nsteps)
    spikes = []
    for k in range(nsteps):
        g0 = st.g[0, 0, 0]
        K.step_muscles(k * dt, dt, e, lm, rte, fmax, kse, keys, mp, st.g, st.l, st.n, st.tn, st.c,
                       st.out_f, st.out_q, st.out_s, force)
        s = int(st.out_s[0, 0, 0])
        if spikes:  # after the first discharge: the pulses' recurrence
            assert st.g[0, 0, 0] == pytest.approx(g0 + dt * (0.0 - g0) / tau + jump * s, rel=1e-12, abs=0.0)
        if s:
            spikes.append(k)
        g[k] = st.g[0, 0, 0]
    assert len(spikes) >= 50 and spikes[0] < 1.0 / (fr * dt) + 1
    want = params.muscle.c_mol_l * fr / (2.0 * params.pool.max_rate_pps)
    # whole periods after the start's transient: the first pulse lands on the initial
    # equilibrium's gamma (the held mean, above the periodic solution's trough), an
    # excess that decays with tau_rel; 1 s = 5.6 tau_rel leaves 0.4 % of it (~0.03 % of the mean)
    a = next(k for k in spikes if k >= 1000)
    got = g[a:spikes[-1]].mean()
    assert abs(got / want - 1.0) < 0.005, (got, want)
