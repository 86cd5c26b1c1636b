"""Numerical verification: time-step convergence, the eccentric branch under
fast lengthening, property-based checks, and the run-time guards."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import v_compiled
from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow import reference as R
from neuroelbow.isometric import IsometricProtocol, run_isometric
from neuroelbow.params import ModelParams, MuscleParams, PoolParams
from neuroelbow.plant import Plant, default_mjcf_path
from neuroelbow.pool import firing_rate, peak_forces, recruitment_thresholds
from roundoff import fv_tolerance


def test_halving_the_time_step_barely_changes_isometric_statistics(params):
    """Muscles and MuJoCo together at 0.5 ms instead of 1 ms, same seeds (paired).

    Tolerances, from the error analysis rather than from the result: explicit Euler's
    global error is O(dt).  The slowest-resolved dynamics is Ca2+ (dt / tau_act =
    1.1 % per step), but mean gamma = c * mean nFR is the same in both discretisations
    (the ODE is linear), so the mean force moves only through the q and
    force-velocity nonlinearities: we allow 0.1 %.  The CV also feels the snapping of
    discharge times to the step grid, which shifts each by < dt against an ISI SD of
    >= 4.8 ms: we allow 1 % of the CV (relative).  Measured: 0.01 % and 0.2 %."""
    protocol = IsometricProtocol(trials=20, duration_s=3.0, discard_s=1.0)
    levels = [5.0, 12.8, 37.0]
    outs = []
    for dt in (0.001, 0.0005):
        plant = Plant.load(params.plant, timestep_s=dt)
        outs.append(run_isometric(params, plant, excitations=levels, protocol=protocol, seed=0)[0])
    for a, b in zip(outs[0]["levels"], outs[1]["levels"]):
        assert b["mean_force_n"]["mean"] == pytest.approx(a["mean_force_n"]["mean"], rel=1e-3)
        assert b["cv_force_pct"]["mean"] == pytest.approx(a["cv_force_pct"]["mean"], rel=1e-2)


@pytest.mark.parametrize("e", [0.0, 10.0, 60.0])
def test_fast_imposed_lengthening_exercises_eccentric_branch_without_blowing_up(params, e):
    """l_mtc lengthened at 0.5 m/s (12 rad/s at r = 0.04 m, far beyond any voluntary
    elbow speed) for 40 ms, from rest and from active states: the units go eccentric,
    some beyond the linear condition, and every state and force stays finite and
    below F_ecc Fmax (plus the 1 ms Euler overshoot, bounded here by 2 Fmax)."""
    keys = engine.trial_keys(0, 0, [0], 2, 60)
    ee = np.array([[e, e]])
    lm = np.full((1, 2), 0.312)
    st_, (rte, fmax, kse), mp = engine.build_state(params, keys, ee, lm)
    force = np.zeros((1, 2))
    ecc = lin = 0
    for k in range(200):
        stretch = 0.5 * max(0, min(k - 50, 40)) * 1e-3  # m
        lmk = np.full((1, 2), 0.312) + stretch
        fiso = np.array([[[K.force_length(x, mp) for x in st_.l[0, m]] for m in range(2)]])
        q = np.array([[[K.active_state(g, x, mp) for g, x in zip(st_.g[0, m], st_.l[0, m])] for m in range(2)]])
        lse = np.maximum(lmk[..., None] - st_.l - 0.170, 0)
        f = kse * lse ** 2 / (q * fmax)
        ecc += int((f > fiso).sum())
        lin += int((f > fiso * (1 + 0.95 * 0.5)).sum())
        K.step_muscles(k * 1e-3, 1e-3, ee, lmk, rte, fmax, kse, keys, mp, st_.g, st_.l, st_.n, st_.tn, st_.c,
                       st_.out_f, st_.out_q, st_.out_s, force)
        assert np.isfinite(st_.l).all() and np.isfinite(st_.g).all() and np.isfinite(force).all()
        assert np.all(st_.out_f <= 2.0 * fmax)
    assert ecc > 0 and lin > 0


def _impose_lengthening(params, e, speed_m_s, stretch_m, pre=50, post=100):
    """Both muscles at constant excitation e; l_mtc held at 0.312 m for pre steps,
    lengthened at speed_m_s by stretch_m, then held for post steps (dt = 1 ms).
    Returns the units' tendon forces F (nsteps, M, U) at each step's start, whether
    each unit was eccentric (f > f_iso) at some step of the ramp (M, U), and the
    ramp's steps [k0, k1)."""
    keys = engine.trial_keys(0, 0, [0], 2, 60)
    ee = np.array([[e, e]])
    st_, (rte, fmax, kse), mp = engine.build_state(params, keys, ee, np.full((1, 2), 0.312))
    ramp = int(round(stretch_m / speed_m_s / 1e-3))
    n = pre + ramp + post
    force = np.zeros((1, 2))
    F = np.zeros((n,) + st_.l.shape[1:])
    ecc = np.zeros(st_.l.shape[1:], bool)
    for k in range(n):
        lmk = np.full((1, 2), 0.312 + speed_m_s * max(0, min(k - pre, ramp)) * 1e-3)
        fiso = R.force_length(st_.l[0], params)  # at the step's start, as the kernel sees it
        K.step_muscles(k * 1e-3, 1e-3, ee, lmk, rte, fmax, kse, keys, mp, st_.g, st_.l, st_.n, st_.tn, st_.c,
                       st_.out_f, st_.out_q, st_.out_s, force)
        F[k] = st_.out_f[0]
        if pre <= k < pre + ramp:
            ecc |= st_.out_f[0] / (st_.out_q[0] * fmax) > fiso
    return F, ecc, (pre, pre + ramp)


def _longest_alternation(x):
    """Longest run of consecutive samples that are each a strict local extremum, i.e.
    successive differences alternating in sign (per column of x (n, ...))."""
    s = np.sign(np.diff(x, axis=0))
    alt = s[1:] * s[:-1] < 0
    run = best = np.zeros(alt.shape[1:], int)
    for a in alt:
        run = np.where(a, run + 1, 0)
        best = np.maximum(best, run)
    return best


# Why the fast cases used to fail: explicit Euler's CE update multiplies a deviation by
# 1 - dt |dv/dlce| per step, so it oscillates where dt |dv/dlce| > 1 and is unstable where
# > 2.  The eccentric hyperbola steepens towards its asymptote F_ecc, and its linear
# continuation beyond f_lin (95 % of the way there) keeps the tangent there, ~400x the
# slope at f_iso; with the tendon's stiffness 2 sqrt(f/q) / lse_max per q Fmax this is
# crossed first by low-q (unrecruited) units, from ~0.012-0.015 m/s of l_mtc lengthening
# (17-21 deg/s at r = 0.04 m), and at 0.5 m/s the overshoot even slackened tendons
# (explicit Euler: runs of 34-37 alternations, up to 120 slackened units).  The
# stabilised step (kernels.ce_update, docs/model.md#step-accuracy) has the factor
# 1 / (1 + z + z^2) in (0, 1] instead, for every z = dt |dv/dlce|: every case passes,
# the fast ones included, so none is marked xfail.
@pytest.mark.parametrize("speed_m_s, stretch_m, e", [
    pytest.param(0.005, 0.010, 0.0, id="7deg/s-rest"),
    pytest.param(0.005, 0.010, 10.0, id="7deg/s-E10"),
    pytest.param(0.005, 0.010, 60.0, id="7deg/s-E60"),
    pytest.param(0.020, 0.010, 0.0, id="29deg/s-rest"),
    pytest.param(0.020, 0.010, 10.0, id="29deg/s-E10"),
    pytest.param(0.020, 0.010, 60.0, id="29deg/s-E60"),
    pytest.param(0.5, 0.020, 0.0, id="0.5m/s-rest"),
    pytest.param(0.5, 0.020, 10.0, id="0.5m/s-E10"),
    pytest.param(0.5, 0.020, 60.0, id="0.5m/s-E60"),
])
def test_imposed_lengthening_force_does_not_chatter(params, speed_m_s, stretch_m, e):
    """Imposed lengthening (speed at r = 0.04 m in the id): no unit's force alternates
    step to step, and no taut tendon goes slack.

    Why at most 3 alternations in a row: each unit is a first-order system
    (lce' = v(F(lce, l_mtc) / (q Fmax))) driven by slow inputs: l_mtc, here linear in
    time with two corners, and gamma (so q), whose slope jumps only at the unit's own
    discharges (>= 5 ms apart, the refractory floor).  Between those events the exact
    force is smooth, and sampled every 1 ms its successive differences change sign
    only at its extrema, which those slow inputs set.  A local extremum at each of
    several consecutive samples can only come from coinciding events: at most a smooth
    extremum, a discharge and a ramp corner within 3 samples.  A run of 4 or more is
    the 500 Hz alternation of an unstable explicit update.  Measured with the
    stabilised step: at most 2 in every case (explicit Euler: 34-37 at 29 deg/s-E10
    and 0.5 m/s-E60).

    Why no slack tendon: in the continuous model F -> 0 means f -> 0 < f_iso, where
    the CE shortens (v < 0) while l_mtc lengthens, which stretches the tendon: F > 0
    is invariant, so a taut unit whose force reaches exactly 0 was overshot by the
    step.  The slow cases also check the eccentric branch is exercised (every unit
    has f > f_iso during the ramp), so passing is not vacuous."""
    F, ecc, (k0, k1) = _impose_lengthening(params, e, speed_m_s, stretch_m)
    assert ecc.all()
    runs = _longest_alternation(F[k0:])
    assert runs.max() <= 3, (f"unit force alternates for {runs.max()} steps in a row "
                             f"(muscle, unit) = {np.unravel_index(runs.argmax(), runs.shape)}")
    taut = F[k0] > 0
    assert taut.all()
    went_slack = (F[k0 + 1:k1 + 1] == 0).any(axis=0) & taut
    assert not went_slack.any(), f"{went_slack.sum()} taut units went slack while being lengthened"




@settings(max_examples=60, deadline=None)
@given(q=st.floats(1e-4, 1.0), lce_rel=st.floats(0.5, 1.5), a_rel=st.floats(0.05, 2.0),
       f_ecc=st.floats(1.05, 3.0), sigma=st.floats(1.0, 5.0), f_lin=st.floats(0.5, 0.99))
def test_force_velocity_properties_over_parameter_ranges(q, lce_rel, a_rel, f_ecc, sigma, f_lin):
    """For any parameters in range: v is finite, v(F_isom) = 0, STRICTLY increasing in f
    (analytically dv/df > 0 on every piece when q > 0; the grid, spacing <= 0.03 f_iso
    plus points 1e-6 f_iso either side of f_iso and f_lin, keeps each step ~1e4 times
    above v's round-off even at q = 1e-4), continuous at F_isom and at the linear
    condition, and the NumPy twin (the textbook form) equals the compiled kernel (common
    denominators) within the sum of the two forms' running-error bounds at each point
    (tests/roundoff.py; they cancel differently, the textbook form near F_isom and
    near the pole f = F_ecc F_isom)."""
    m = dataclasses.replace(MuscleParams(), a_rel=a_rel, f_ecc=f_ecc, sigma=sigma, f_lin_frac=f_lin)
    p = ModelParams(muscle=m)
    mp = K.pack_params(p)
    lce = lce_rel * m.lce_opt_m
    fiso = K.force_length(lce, mp)
    flin = fiso * (1 + f_lin * (f_ecc - 1))
    near = np.array([1 - 1e-6, 1.0, 1 + 1e-6])
    f = np.unique(np.concatenate([np.linspace(0, 3 * f_ecc * fiso, 400), fiso * near, flin * near]))
    # strictness is claimed at resolved separations: drop grid points within 1e-9 f_iso of
    # a probe (e.g. a linspace point 1 ulp from f_iso, where v rounds to 0 on both)
    f = f[np.concatenate([[True], np.diff(f) > 1e-9 * fiso])]
    v = v_compiled(f, q, fiso, lce, mp)
    assert np.isfinite(v).all()
    assert K.ce_velocity(fiso, q, fiso, lce, mp) == 0.0
    assert np.all(np.diff(v) > 0)
    dv = np.abs(R.ce_velocity(f, q, fiso, lce, p) - v)
    assert np.all(dv <= fv_tolerance(f, q, fiso, lce, p)[0]), np.max(dv / fv_tolerance(f, q, fiso, lce, p)[0])
    for x in (fiso, flin):
        h = 1e-9 * max(x, 1e-9)
        lo, hi = K.ce_velocity(x - h, q, fiso, lce, mp), K.ce_velocity(x + h, q, fiso, lce, mp)
        scale = max(abs(K.ce_velocity(2 * x, q, fiso, lce, mp)), 1e-12)
        assert abs(hi - lo) < 1e-5 * scale


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 300), rr=st.floats(1.5, 500), rf=st.floats(1.5, 1000),
       e=st.floats(0, 100), g=st.floats(0.1, 5), mfr=st.floats(1, 20), extra=st.floats(0.1, 80))
def test_recruitment_properties_over_parameter_ranges(n, rr, rf, e, g, mfr, extra):
    """Thresholds rise from exp(ln RR / n) to RR, forces sum to the total with ratio
    RF^((n-1)/n), and recruited units fire in [mfr, FR_max], larger E never slower."""
    pool = PoolParams(n_units=n, recruitment_range=rr, force_range=rf, rate_gain_pps=g, min_rate_pps=mfr,
                      max_rate_pps=mfr + extra)
    rte = recruitment_thresholds(pool)
    assert np.all(np.diff(rte) > 0) and rte[-1] == pytest.approx(rr)
    fm = peak_forces(pool)
    assert fm.sum() == pytest.approx(pool.total_fmax_n) and fm[-1] / fm[0] == pytest.approx(rf ** ((n - 1) / n))
    fr = firing_rate(e, rte, pool)
    rec = e >= rte
    assert np.all(fr[~rec] == 0)
    assert np.all((fr[rec] >= mfr - 1e-12) & (fr[rec] <= pool.max_rate_pps + 1e-12))
    assert np.all(firing_rate(e + 1.0, rte, pool) >= fr)


def test_joint_leaving_its_range_stops_the_run_with_a_clear_error(params, tmp_path):
    """An MJCF whose joint limit is far too soft to stop a strong flexor (time constant
    1 s): the guard stops the run, naming the trial, the time and the state."""
    xml = default_mjcf_path().read_text().replace('limited="true"', 'limited="true" solreflimit="1 1"')
    assert 'solreflimit="1 1"' in xml
    p = tmp_path / "nolimit.xml"
    p.write_text(xml)
    plant = Plant.load(params.plant, path=p)
    keys = engine.trial_keys(0, 0, [0, 1], 2, 60)
    with pytest.raises(engine.SimulationError, match=r"trial 0 stopped at t = .* s with the joint leaving its range"):
        engine.run(params, plant, keys, 3000, movement=_push(params, plant, 3000))


def _push(params, plant, nsteps):
    from neuroelbow.movement import Field, FlexionPlan, build_inputs

    p = dataclasses.replace(params, controller=dataclasses.replace(params.controller, feedback=False))
    mv, _, _ = build_inputs(p, plant, FlexionPlan(start_deg=100, amplitude_deg=40, speed_deg_s=20), Field())
    # 60 N m of feed-forward flexion torque through the static inverse (no plan_e): nothing holds the arm
    control = mv.control._replace(plan=mv.control.plan._replace(
        angle=np.zeros(nsteps), speed=np.zeros(nsteps), torque=np.full(nsteps, 60.0), e=np.zeros((2, 0))))
    return dataclasses.replace(mv, control=control)


def test_nonfinite_state_stops_the_run_with_a_clear_error(params, plant, monkeypatch):
    """A NaN in one unit's state (injected) stops that trial at once; NaN never reaches
    the results."""
    real = engine.build_state

    def poisoned(*a, **k):
        st_, consts, mp = real(*a, **k)
        st_.l[1, 0, 5] = math.nan
        return st_, consts, mp

    monkeypatch.setattr(engine, "build_state", poisoned)
    keys = engine.trial_keys(0, 0, [0, 1], 2, 60)
    with pytest.raises(engine.SimulationError, match=r"trial 1 stopped at t = 0.000 s with a non-finite state"):
        engine.run(params, plant, keys, 100, excitation=np.array([[10.0, 0.0]]))
