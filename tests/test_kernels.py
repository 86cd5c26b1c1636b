"""Kernels against their NumPy twin, and the muscle law's analytic properties."""

import dataclasses

import numpy as np
import pytest

from conftest import v_compiled
from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow import reference as R
from neuroelbow.params import ModelParams
from roundoff import CE_ULPS, fv_tolerance, unit_force_tolerance


def test_kernels_match_numpy_twin(params):
    """Same initial state and the same (counter-based) noise draws: the numba kernel
    and the NumPy twin (the textbook force-velocity and CE step) give the same
    trajectory, with a moving l_mtc that drives units through concentric and
    eccentric contraction, and an excitation ramp that recruits and de-recruits
    units: the discharges, draw counters and Ca2+ are the same operations (equal),
    the CE lengths within
    CE_ULPS ulp at every step (measured: 1 ulp), and each unit's tendon force within
    what that length difference allows (unit_force_tolerance; measured <= 1.7e-13
    relative, against 1e-12 with a tolerance not derived before).  It can fail: a twin
    whose sigma is 1e-9 higher leaves the force tolerance within the first 300 steps."""
    T, nsteps, dt = 3, 1500, 1e-3
    keys = engine.trial_keys(7, 0, np.arange(T), 2, 60)
    e_of = lambda k: np.array([[10.0 + 30 * np.sin(k / 300.0) ** 2, 3.0],
                               [2.0, 40.0], [60.0 * (k < 700), 5.0]])
    lm_of = lambda k: 0.312 + np.array([[0.004, -0.004]]) * np.sin(2 * np.pi * k / 400.0)
    e0 = e_of(0)
    st, (rte, fmax, kse), mp = engine.build_state(params, keys, e0, np.repeat(lm_of(0), T, 0))
    tw = {k: getattr(st, k).copy() for k in ("g", "l", "n", "tn", "c")}
    twin = R.Twin(params, rte[None], fmax[None], kse[None], keys)
    nudged = dataclasses.replace(params, muscle=dataclasses.replace(params.muscle, sigma=params.muscle.sigma * (1 + 1e-9)))
    twin_n = R.Twin(nudged, rte[None], fmax[None], kse[None], keys)
    tw_n = {k: v.copy() for k, v in tw.items()}
    force = np.zeros((T, 2))
    slack = params.muscle.lse_slack_m
    worst, nudged_out = 0.0, False
    for k in range(nsteps):
        e = np.ascontiguousarray(e_of(k))
        lm = np.ascontiguousarray(np.repeat(lm_of(k), T, 0))
        lce_k, lce_t = st.l.copy(), tw["l"].copy()  # the lengths the step's forces come from
        K.step_muscles(k * dt, dt, e, lm, rte, fmax, kse, keys, mp, st.g, st.l, st.n, st.tn, st.c,
                       st.out_f, st.out_q, st.out_s, force)
        fse, q, spk = twin.step(k * dt, dt, e[..., None], lm[..., None], tw["g"], tw["l"], tw["n"],
                                tw["tn"], tw["c"])
        tol = unit_force_tolerance(lce_k, lce_t, lm[..., None], kse[None], slack)
        assert np.all(np.abs(st.out_f - fse) <= tol), k
        assert np.all(np.abs(st.l - tw["l"]) <= CE_ULPS * np.spacing(st.l)), k
        worst = max(worst, float((np.abs(st.out_f - fse) / np.maximum(fse, 1e-300)).max()))
        if k < 300:
            fse_n = twin_n.step(k * dt, dt, e[..., None], lm[..., None], tw_n["g"], tw_n["l"], tw_n["n"],
                                tw_n["tn"], tw_n["c"])[0]
            nudged_out |= bool(np.any(np.abs(st.out_f - fse_n) > tol))
        np.testing.assert_array_equal(st.out_s, spk)
    np.testing.assert_array_equal(st.g, tw["g"])
    np.testing.assert_array_equal(st.c, tw["c"])
    np.testing.assert_array_equal(st.n, tw["n"])
    assert st.out_s.sum() > 0
    assert worst > 0  # the two forms do differ (the comparison is not of one formula with itself)
    assert nudged_out


def _v(f, q, fiso, lce, params):
    mp = K.pack_params(params)
    return np.array([K.ce_velocity(x, q, fiso, lce, mp) for x in np.atleast_1d(f)])


@pytest.mark.parametrize("q", [0.005, 0.1, 0.5, 1.0])
@pytest.mark.parametrize("lce", [0.12, 0.136, 0.15])
def test_force_velocity_continuous_at_zero_with_slope_ratio_sigma(params, q, lce):
    mp = K.pack_params(params)
    fiso = K.force_length(lce, mp)
    h = 1e-7 * fiso
    v0 = _v(fiso, q, fiso, lce, params)[0]
    assert v0 == 0.0
    slope_con = (v0 - _v(fiso - h, q, fiso, lce, params)[0]) / h  # dv/df, concentric side
    slope_ecc = (_v(fiso + h, q, fiso, lce, params)[0] - v0) / h
    # df/dv eccentric = sigma * df/dv concentric  <=>  dv/df ratio con/ecc = sigma
    assert slope_con / slope_ecc == pytest.approx(params.muscle.sigma, rel=1e-5)


@pytest.mark.parametrize("q", [0.005, 0.3, 1.0])
def test_force_velocity_finite_and_c1_through_linear_condition(params, q):
    m = params.muscle
    lce = m.lce_opt_m
    fiso = 1.0
    flin = fiso * (1 + m.f_lin_frac * (m.f_ecc - 1))
    h = 1e-7
    below, at, above = _v([flin - h, flin, flin + h], q, fiso, lce, params)
    assert np.isfinite([below, at, above]).all()
    assert abs(above - below) < 1e-4 * abs(at)
    s_left = (at - below) / h
    s_right = (above - at) / h
    assert s_right == pytest.approx(s_left, rel=1e-4)
    # far beyond the asymptote F_ecc of the hyperbola: finite
    big = _v([m.f_ecc * fiso, 10.0, 1e6], q, fiso, lce, params)
    assert np.isfinite(big).all()




@pytest.mark.parametrize("q", [1e-6, 0.005, 0.05, 0.3, 1.0])
@pytest.mark.parametrize("lce", [0.10, 0.136, 0.17])
def test_force_velocity_strictly_monotonic(params, q, lce):
    """v(f) is STRICTLY increasing in the normalised force f wherever q > 0: on both
    sides of f_iso, across the hyperbola and along its linear continuation beyond
    f_lin (lce below, at and above lce_opt, where v_shape switches).  The grid (spacing
    1e-3 f_iso) also holds points 1e-6 f_iso either side of f_iso and of f_lin, where
    the branches meet, so a flat or backwards step at a junction shows.  Analytically
    dv/df > 0 on every piece (vscale > 0 for q > 0); numerically the smallest step,
    at q = 1e-6 (vscale 1.7e-5 /s), is ~1e-12 m/s, i.e. ~1e4 times the ~1e-16 m/s
    round-off of v there, so strict inequality is not fragile.

    The compiled kernel (inlined, as simulate uses it) and the kernel called from
    Python evaluate the same expressions in the same order in IEEE double without FMA
    contraction (numba does not contract without fastmath): we allow 4 ulp of the
    largest |v| on the grid (measured: identical).  The NumPy twin evaluates the
    textbook form, another formula: its tolerance is the sum of the two forms'
    running-error bounds per point (tests/roundoff.py)."""
    m = params.muscle
    mp = K.pack_params(params)
    fiso = K.force_length(lce, mp)
    flin = fiso * (1 + m.f_lin_frac * (m.f_ecc - 1))
    near = np.array([1 - 1e-6, 1.0, 1 + 1e-6])
    f = np.unique(np.concatenate([np.linspace(0, 3 * fiso, 3001), fiso * near, flin * near]))
    # strictness is claimed at resolved separations: drop grid points within 1e-9 f_iso of
    # a probe (e.g. a linspace point 1 ulp from f_iso, where v rounds to 0 on both)
    f = f[np.concatenate([[True], np.diff(f) > 1e-9 * fiso])]
    assert f[0] == 0 and f[-1] > flin  # concentric, eccentric hyperbola and linear part all sampled
    v = v_compiled(f, q, fiso, lce, mp)
    assert np.all(np.diff(v) > 0), (q, lce, f[np.argmin(np.diff(v))])
    assert v[f < fiso].max() < 0 < v[f > fiso].min()  # shortening below f_iso, lengthening above
    tol = 4 * np.finfo(float).eps * np.abs(v).max()
    np.testing.assert_allclose(_v(f, q, fiso, lce, params), v, rtol=0, atol=tol)
    assert np.all(np.abs(R.ce_velocity(f, q, fiso, lce, params) - v) <= fv_tolerance(f, q, fiso, lce, params)[0])


def test_twin_force_velocity_matches_kernel(params):
    """reference.force_velocity (the textbook form of docs/model.md#force-velocity and
    its derivative) against kernels.force_velocity (common denominators), v and dv/df,
    on 0..2 F_isom (both branches and the tangent beyond f_lin = 1.475 F_isom).

    Tolerance, from round-off of the two formulas: per point, the sum of their
    running-error bounds (tests/roundoff.py); the textbook's is the larger where it
    cancels: near F_isom the concentric (F_isom + v_shape) / (f + v_shape) - 1 and the
    eccentric p1 / (f + p2) + p3 are differences of terms ~1 and ~|p3|, so its
    absolute error is a few u times l_opt (|p1 / (f + p2)| + |p3|), not u |v|.
    Measured: at most 0.7 of the bound here (0.96 over 300 random parameter sets).
    It can fail: a twin with F_ecc 1e-9 higher (the hyperbola's asymptote) is 1e4 x
    beyond it on the eccentric side."""
    f = np.linspace(0, 2, 101)
    mp = K.pack_params(params)
    nudged = ModelParams(muscle=dataclasses.replace(params.muscle, f_ecc=params.muscle.f_ecc * (1 + 1e-9)))
    for q, lce in ((0.01, 0.13), (0.8, 0.14)):
        fiso = K.force_length(lce, mp)
        kv = np.array([K.force_velocity(x, q, fiso, lce, mp) for x in f])
        v, slope = R.force_velocity(f, q, fiso, lce, params)
        tol_v, tol_s = fv_tolerance(f, q, fiso, lce, params)
        assert np.all(np.abs(v - kv[:, 0]) <= tol_v), np.max(np.abs(v - kv[:, 0]) / tol_v)
        assert np.all(np.abs(slope - kv[:, 1] / kv[:, 2]) <= tol_s)
        v_n, s_n = R.force_velocity(f, q, fiso, lce, nudged)
        assert np.max(np.abs(v_n - kv[:, 0]) / tol_v) > 1e4
        assert np.max(np.abs(s_n - kv[:, 1] / kv[:, 2]) / tol_s) > 1e4


@pytest.mark.parametrize("where", ["grid", "scattered"])
def test_static_force_solves_each_element_as_its_own_equilibrium(params, where):
    """static_force solves each distinct (length, unit, Ca2+) once; the result is bit
    for bit the sum of every element's own equilibrium (equilibrium_lce on each
    element, unit by unit): over a grid like the inverse table's (sub-threshold and
    saturated units repeat) and over scattered points with repeated lengths."""
    from neuroelbow.pool import firing_rate

    rng = np.random.default_rng(7)
    if where == "grid":
        e, lm = np.linspace(0.0, 100.0, 57)[None, :], np.linspace(0.300, 0.330, 6)[:, None]
    else:
        e = np.concatenate([rng.uniform(0.0, 100.0, 30), [0.0, 0.0, 100.0, 100.0, 3.0]])
        lm = rng.choice([0.305, 0.312, 0.318], e.size)
    rte, fmax, kse, mp = K.muscle_constants(params, None, 1)
    eb, lb = np.broadcast_arrays(e, lm)
    g = params.muscle.c_mol_l * 0.5 * firing_rate(eb[..., None], rte[0], params.pool) / params.pool.max_rate_pps
    lmf = np.broadcast_to(lb[..., None], g.shape).ravel().copy()
    lce = np.empty(lmf.size)
    K.equilibrium_lce(lmf, g.ravel().copy(), np.broadcast_to(fmax[0], g.shape).ravel().copy(),
                      np.broadcast_to(kse[0], g.shape).ravel().copy(), mp, lce)
    lse = np.maximum(lmf - lce - params.muscle.lse_slack_m, 0.0).reshape(g.shape)
    each = (kse[0] * lse * lse).sum(axis=-1)
    got = K.static_force(e, lm, params)
    assert got.shape == each.shape and got.tobytes() == each.tobytes()


def test_static_equilibrium_without_noise(params):
    """Constant stimulation (ISI CV 0: every ISI = 1/FR, nFR constant), started far
    from equilibrium (at rest, E = 0): the unit settles at F = q Fmax F_isom and its
    CE velocity goes to 0."""
    p = dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0))
    keys = engine.trial_keys(0, 0, [0], 2, 60)
    lm = np.full((1, 2), 0.312)
    st, (rte, fmax, kse), mp = engine.build_state(p, keys, np.zeros((1, 2)), lm)
    e = np.array([[30.0, 0.0]])
    force = np.zeros((1, 2))
    for k in range(6000):
        K.step_muscles(k * 1e-3, 1e-3, e, lm, rte, fmax, kse, keys, mp, st.g, st.l, st.n, st.tn, st.c,
                       st.out_f, st.out_q, st.out_s, force)
    recruited = np.flatnonzero(rte[0] <= 30.0)
    for u in (recruited[0], recruited[-1], 59):
        lce = st.l[0, 0, u]
        q = K.active_state(st.g[0, 0, u], lce, mp)
        fiso = K.force_length(lce, mp)
        lse = 0.312 - lce - 0.170
        fse = kse[0, u] * lse ** 2
        assert fse == pytest.approx(q * fmax[0, u] * fiso, rel=1e-6)
        v = K.ce_velocity(fse / (q * fmax[0, u]), q, fiso, lce, mp)
        assert abs(v) < 1e-7 * 0.136  # < 1e-7 optimal lengths per second
    # recruited units' Ca2+ reached c * nFR
    assert st.g[0, 0, recruited[0]] == pytest.approx(p.muscle.c_mol_l * st.n[0, 0, recruited[0]], rel=1e-6)


def test_initial_state_is_at_equilibrium(params):
    """build_state places each unit where dlce/dt = 0 for its mean stimulation."""
    keys = engine.trial_keys(0, 0, [0, 1], 2, 60)
    lm = np.full((2, 2), 0.312)
    st, (rte, fmax, kse), mp = engine.build_state(params, keys, np.array([[20.0, 0], [60, 5]]), lm)
    for i in range(2):
        for m in range(2):
            for u in (0, 30, 59):
                lce = st.l[i, m, u]
                q = K.active_state(st.g[i, m, u], lce, mp)
                lse = 0.312 - lce - 0.170
                f = kse[m, u] * lse * lse / (q * fmax[m, u])
                assert abs(K.ce_velocity(f, q, K.force_length(lce, mp), lce, mp)) < 1e-9


@pytest.mark.parametrize("module", ["kernels", "ccalls", "muscle_kernels", "control_kernels"])
def test_compiled_modules_record_the_sources_they_bake_in(module):
    """numba's cache checks only the file that defines a cached function, so a module of
    compiled code records the SHA-256 of every file whose values it bakes in (its
    compiled callees, the constants and the JIT policy).  A change in one of those
    files fails here until the digest is updated, which changes the dependent module
    and so rebuilds its cache; otherwise a stale cached kernel would run on new code."""
    import importlib

    from neuroelbow.jit import source_digests

    mod = importlib.import_module(f"neuroelbow.{module}")
    want = source_digests(*mod.SOURCES_SHA256)
    assert mod.SOURCES_SHA256 == want, (
        f"neuroelbow/{module}.py: update SOURCES_SHA256 to {want} (the files it depends on changed)")
