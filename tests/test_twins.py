"""Compiled paths against plain-Python twins: the movement controller
inside kernels.simulate, the fused isometric loop, vertical-plane gravity, determinism
across thread counts and chunking, and the planned flexion profile."""

import dataclasses
import math

import mujoco
import numba
import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow import movement
from neuroelbow import reference as R
from neuroelbow.fields import FIELD_KINDS
from neuroelbow.movement import Field, FlexionPlan
from neuroelbow.params import ModelParams, PlantParams
from neuroelbow.plant import Plant
from roundoff import muscle_force_tolerance

EPS = np.finfo(float).eps

# A short plan that moves early: 0.1 s hold, 0.2 s ramp to 10 deg/s, so a few hundred
# steps cover the hold, the delayed feedback switching on (k >= delay = 60 steps), the
# ramp and the constant speed.
SHORT = FlexionPlan(start_deg=40, amplitude_deg=40, speed_deg_s=10, ramp_s=0.2, hold_before_s=0.1)


def _bilinear(force, lmtc, table, grid):
    """The inverse table at (lmtc, force), written independently of the kernel: the
    same clamping to the table (E saturates at its edges), np.interp along force on
    the two bracketing length rows, then along length."""
    l0, dl, df = grid
    nl, nf = table.shape
    x = min(max((lmtc - l0) / dl, 0.0), nl - 1.000001)
    y = min(max(force / df, 0.0), nf - 1.000001)
    i, j = int(x), int(y)
    rows = [np.interp(y, [j, j + 1], table[r, j:j + 2]) for r in (i, i + 1)]
    return float(np.interp(x, [i, i + 1], rows))


def test_interp_excitation_matches_numpy_bilinear(params, plant):
    """kernels.interp_excitation equals an independent bilinear interpolation at 2000
    random (length, force) points, a tenth of them outside the table (clamped), and
    reproduces the table at its nodes.  Both are convex combinations of four table
    values <= 100 written in different algebraic forms, each with ~3 roundings: we
    allow 4 ulp of the table's maximum (8.9e-14).  Measured: 2.8e-14."""
    table, grid, _ = movement.inverse_table(params, plant)
    l0, dl, df = grid
    nl, nf = table.shape
    rng = np.random.default_rng(0)
    lens = rng.uniform(l0 - 0.05 * nl * dl, l0 + 1.05 * (nl - 1) * dl, 2000)
    forces = rng.uniform(-0.05 * nf * df, 1.05 * (nf - 1) * df, 2000)
    a = np.array([K.interp_excitation(f, lm, table, l0, dl, df) for f, lm in zip(forces, lens)])
    b = np.array([_bilinear(f, lm, table, grid) for f, lm in zip(forces, lens)])
    np.testing.assert_allclose(a, b, rtol=0, atol=4 * EPS * np.abs(table).max())
    for i, j in ((0, 0), (3, 17), (12, 500), (nl - 2, nf - 2)):
        assert K.interp_excitation(j * df, l0 + i * dl, table, l0, dl, df) == pytest.approx(table[i, j], abs=1e-13)


def _static_force_by_root(e, lmtc, params):
    """F_static(E, l_mtc) (docs/model.md#static-force) computed independently of
    kernels.static_force: each unit's rate from docs/model.md#rate-coding, gamma = c
    FR / (2 FR_max), and the equilibrium l_ce where k_se l_se^2 = q(gamma, l_ce) Fmax
    F_isom(l_ce) (reference.active_state, reference.force_length) by a vectorised
    bisection of the docs' bracket, run until the bracket stops shrinking (one ulp).
    e (n,) and lmtc (n,); returns (force (n,), the units' k_se l_se (n, U) at the root)."""
    pool, mus = params.pool, params.muscle
    rte, fmax, kse = (a[0] for a in K.unit_constants(params, 1))
    e = np.asarray(e, float)[:, None]
    lm = np.asarray(lmtc, float)[:, None]
    fr = np.where(e >= rte, np.minimum(pool.rate_gain_pps * (e - rte) + pool.min_rate_pps, pool.max_rate_pps), 0.0)
    gamma = mus.c_mol_l * fr / (2.0 * pool.max_rate_pps)
    hi = np.broadcast_to(lm - mus.lse_slack_m, gamma.shape).copy()
    lo = hi - 2.0 * np.sqrt(fmax / kse)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if np.all((mid == lo) | (mid == hi)):
            break
        lse = lm - mid - mus.lse_slack_m
        res = np.where(lse > 0, kse * lse * lse, 0.0) - R.active_state(gamma, mid, params) * fmax * R.force_length(mid, params)
        lo, hi = np.where(res > 0, mid, lo), np.where(res > 0, hi, mid)
    lse = np.maximum(lm - 0.5 * (lo + hi) - mus.lse_slack_m, 0.0)
    return (kse * lse * lse).sum(axis=1), kse * lse


def test_inverse_table_inverts_an_independent_static_force(params, plant):
    """The controller's inverse table (movement.inverse_table) against F_static found
    by root-finding (above), at 3 of its lengths and every 8th force node: each node's
    excitation E_j = table[i, j] brackets its force, F(E_j - h) <= f_j <= F(E_j + h),
    where h is the spacing of the E grid the table was built on (0.025 below E = 5,
    0.25 above; docs/model.md#feed-forward), E clamped to [0, 100].

    Derivation: the table interpolates E linearly in F between E-grid nodes E_k, E_k+1
    with F(E_k) <= f_j <= F(E_k+1), so E_j lies in [E_k, E_k+1], within h of both,
    and F is non-decreasing in E (a recruited unit's rate and force only rise with
    E), so F(E_j - h) <= F(E_k) <= f_j <= F(E_k+1) <= F(E_j + h).  Forces below the
    resting force map to E = 0 and above F(100) to 100.  Round-off: the two roots
    differ by at most 2 ulp of l_ce (each bisection ends within one), which moves
    each unit's k_se l_se^2 by 2 k_se l_se 2 ulp; with the sum's (U - 1) eps, that is
    the slack allowed on each side (relative ~1e-13).  Excitations 1 % too high
    fail it (checked below)."""
    inv = movement.inverse_table(params, plant)
    table, (l0, dl, df) = inv.table, inv.grid
    rows, cols = np.array([0, 12, 24]), np.arange(0, table.shape[1], 8)
    i, j = (a.ravel() for a in np.meshgrid(rows, cols, indexing="ij"))
    lm, fj, ej = l0 + i * dl, j * df, table[i, j]

    def bracket(e_node):
        h = np.where(e_node < 4.975, 0.025, 0.25)
        f_lo, kl_lo = _static_force_by_root(np.clip(e_node - h, 0, 100), lm, params)
        f_hi, kl_hi = _static_force_by_root(np.clip(e_node + h, 0, 100), lm, params)
        slack = lambda f, kl: 4 * np.spacing(0.2) * kl.sum(axis=1) + params.pool.n_units * EPS * f  # noqa: E731
        return (f_lo - slack(f_lo, kl_lo) <= fj) & (fj <= f_hi + slack(f_hi, kl_hi))

    f0, f100 = (_static_force_by_root(np.full(lm.size, e), lm, params)[0] for e in (0.0, 100.0))
    # below the resting force: E = 0; beyond F(100): saturated at 100
    ends = ((ej == 0.0) & (fj <= f0)) | ((ej == 100.0) & (fj >= f100))
    assert np.all(bracket(ej) | ends)
    assert (ej == 0).any() and (ej == 100).any() and ((ej > 0) & (ej < 100)).sum() > 150
    assert not np.all(bracket(np.clip(ej * 1.01, 0, 100)) | ends)


def _static_inverse(force, lmtc, cin):
    """F_static^-1(F; l_mtc), the model's inverse static relation as
    docs/model.md#feed-forward defines it: the tabulated inverse (movement.inverse_table,
    25 lengths x 1001 forces) read by bilinear interpolation, here the independent
    NumPy bilinear above.  Why the table and not a root of F_static(E, l_mtc) = F: the
    table is the model's definition of the inverse (the docs specify its grid and its
    interpolation), and its interpolation error (up to ~0.1 of E across a recruitment
    step) is not round-off, so a root-found inverse would make a different controller;
    the table's agreement with F_static, found by root-finding, is checked by
    test_inverse_table_inverts_an_independent_static_force."""
    return _bilinear(force, lmtc, cin.inverse.table, (cin.inverse.l0, cin.inverse.dl, cin.inverse.df))


def _controller_twin(params, plant, mv, keys, nsteps, delay_error=0):
    """The movement controller and the closed loop, written from the documented
    equations (docs/model.md#movement), as a plain Python loop per trial and per step;
    only the plan's rows (angle, speed, feed-forward torque tau_ff, the learned E_ff)
    and the inverse's table are read from the kernel's inputs, every constant from
    params:

    * l_mtc from the angle (docs/model.md#musculotendon-length):
      l_flex = l_ref - r_f (theta - theta_ref), l_ext = l_ref + r_e (theta - theta_ref);
    * tau_cmd = tau_ff + tau_fb, tau_fb(t) = gain(t) (K_p (theta_plan(t - D) - theta(t - D))
      + K_d (omega_plan(t - D) - omega(t - D))), 0 during the first D
      (docs/model.md#feedback), with the mechanisms' F_cc(t) = F_cc + g_cc F_load(t) and
      gain(t) = ((F_cc(t) + F_load(t)) / F_cc(t))^beta, F_load = max(tau_ff, 0) / r_f +
      max(-tau_ff, 0) / r_e, F_cc = cocontraction_pct_mvc / 100 x F_static(100, l_ref);
    * F_flex,cmd = F_cc + max(tau_cmd, 0) / r_f, F_ext,cmd = F_cc + max(-tau_cmd, 0) / r_e;
    * static feed-forward: E_m = F_static^-1(F_m,cmd; l_m) (docs/model.md#feed-forward);
      dynamic (docs/model.md#dynamic-feed-forward, "In the loop"): E_m = clip(E_ff,m(t) +
      (F_static^-1(F_m,cmd; l_m) - F_static^-1(F_m,plan; l_m)), 0, 100), F_m,plan the
      split of tau_ff alone;
    * the units: reference.Twin (the textbook force-velocity and CE step), given
      dl_mtc/dt = -r_f omega, +r_e omega; the muscle force is the sum of the units'
      tendon forces in unit order (docs/model.md#muscle-force);
    * ctrl = the muscle forces, qfrc_applied = the field's torque at the step's angle
      and speed (its NumPy twin, each kind checked against its formula in
      tests/test_fields.py); mujoco.mj_step; record.

    delay_error shifts the feedback delay, to show the comparison can see a one-step
    slip."""
    T = keys.shape[0]
    ctl = params.controller
    r_f, r_e = plant.moment_arms_m
    th_ref = math.radians(params.plant.theta_ref_deg)
    lref = params.muscle.l_mtc_ref_m
    th0 = mv.theta0_rad
    lm0 = np.array([lref - r_f * (th0 - th_ref), lref + r_e * (th0 - th_ref)])
    st, (rte, fmax, kse), _ = engine.build_state(params, keys, np.broadcast_to(mv.e_init, (T, 2)),
                                                 np.broadcast_to(lm0, (T, 2)))
    trials = plant.make_trials(T, isometric=False, theta0_rad=th0, python=True)
    cin = mv.control
    plan = cin.plan
    f_cc = ctl.cocontraction_pct_mvc / 100.0 * movement.inverse_table(params, plant).mvc_force_n
    delay = round(ctl.delay_s / plant.dt) + delay_error
    dynamic = ctl.feedforward == "dynamic"
    kind, level, const = cin.field.kind, cin.field.level, cin.field.const
    field_spec = next(k for k in FIELD_KINDS.values() if k.code == kind)

    def split(tau, cc):
        return cc + max(tau, 0.0) / r_f, cc + max(-tau, 0.0) / r_e

    out = np.zeros((T, K.NCHANNEL, nsteps))
    for i in range(T):
        twin = R.Twin(params, rte, fmax, kse, keys[i])
        d = trials.datas[i]
        g, l, n, tn, c = st.g[i], st.l[i], st.n[i], st.tn[i], st.c[i]
        ths, oms = [], []
        for k in range(nsteps):
            th, om = float(d.qpos[0]), float(d.qvel[0])
            ths.append(th)
            oms.append(om)
            lm = (lref - r_f * (th - th_ref), lref + r_e * (th - th_ref))
            tau_ff = float(plan.torque[k])
            load = sum(split(tau_ff, 0.0))
            cc = f_cc + ctl.cocontraction_load_gain * load
            tau = tau_ff
            if ctl.feedback and k >= delay:
                gain = ((cc + load) / cc) ** ctl.feedback_gain_scaling
                tau = tau_ff + gain * (ctl.kp_nm_per_rad * (plan.angle[k - delay] - ths[k - delay])
                                       + ctl.kd_nms_per_rad * (plan.speed[k - delay] - oms[k - delay]))
            f_cmd = split(tau, cc)
            if dynamic:
                f_plan = split(tau_ff, cc)
                e = [min(max(plan.e[m, k] + (_static_inverse(f_cmd[m], lm[m], cin)
                                             - _static_inverse(f_plan[m], lm[m], cin)), 0.0), 100.0)
                     for m in range(2)]
            else:
                e = [_static_inverse(f_cmd[m], lm[m], cin) for m in range(2)]
            e = np.array(e)
            vm = np.array([-r_f * om, r_e * om])
            fse, _, _ = twin.step(k * plant.dt, plant.dt, e[:, None], np.array(lm)[:, None], g, l, n, tn, c,
                                  vm[:, None])
            force = [sum(fse[m].tolist()) for m in range(2)]
            tres = float(field_spec.torque(level, const, th, om))
            d.ctrl[:] = force
            d.qfrc_applied[0] = tres
            mujoco.mj_step(plant.model, d)
            out[i, :, k] = (force[0], force[1], e[0], e[1], d.sensor("elbow_angle").data[0],
                            d.sensor("elbow_velocity").data[0], d.sensor("elbow_torque").data[0],
                            -d.qfrc_constraint[0], tres)
    return out


# the last two cases run what the defaults leave out: both mechanisms of
# docs/model.md#feedback (co-contraction rising with load, feedback gain scaling with
# the background force), with the dynamic feed-forward (its feedback difference taken
# at the rising co-contraction) and with the static one, against the spring field
MECHANISMS = {"cocontraction_load_gain": 0.083, "feedback_gain_scaling": 1.0}


@pytest.mark.parametrize("vertical, field, controller", [
    pytest.param(False, Field("load", 1.0), {}, id="horizontal-load-field"),
    pytest.param(False, Field("coulomb", 1.0), {}, id="horizontal-coulomb-field"),
    pytest.param(True, Field("viscous", 0.5), MECHANISMS, id="vertical-viscous-field-mechanisms"),
    pytest.param(False, Field("elastic", 2.0), {**MECHANISMS, "feedforward": "static"},
                 id="static-ff-mechanisms-elastic-field"),
])
def test_movement_controller_matches_python_twin(vertical, field, controller):
    """800 steps of 2 trials of the compiled closed loop (engine.run, movement
    controller) against the plain-Python twin above, written from the documented
    equations, channel by channel.

    Tolerance, from round-off: the designed differences are the formulas: the twin's
    units use the textbook force-velocity and CE step (reference.Twin), whose CE
    lengths stay within 1 ulp (2.8e-17 m) of the kernel's (measured, 1500 steps,
    tests/test_kernels.py), the bilinear's algebraic form (a few ulp of E), and the
    order in which the twin adds the feedback's difference to E_ff.  The muscle force
    is ill-conditioned in the lengths: l_se = l_mtc - l_ce - slack is ~1-3 mm of
    312 mm, so one ulp of l_ce moves a unit's force by 2 ulp / l_se, 2e-14 to 6e-14 of
    it, and one ulp of l_mtc (5.5e-17 m, the angle 1 ulp apart) twice that.  The loop
    is dissipative (force-velocity, joint damping, PD feedback), so these add up over a
    few ulp rather than grow: we allow 1e-12 of each channel's largest |value|
    (~20 ulp of l_mtc for the forces); torques, differences of the muscles' moments,
    are scaled by the moments' size r_f max F_f + r_e max F_e.  This is an estimate of
    the accumulation, not a rigorous bound (a nearly slack unit's CE is not contracted
    by the step, so a worst case grows with the steps).  Measured (800 steps), with the
    textbook twin: forces <= 1.3e-13 (the extensor, at co-contraction, has the shorter
    tendons), velocity <= 1.1e-13 (static feed-forward), excitations <= 4.4e-15,
    torques <= 7.3e-14 of that scale; the kernel-transcribing twin this replaced gave
    <= 8.3e-14.  A one-step slip of the feedback delay changes the flexor force by
    6e-4 to 2e-3 of its size (checked below at 1e-6, for the dynamic and for the
    static feed-forward): six orders above the tolerance."""
    params = ModelParams(plant=PlantParams(vertical_plane=vertical))
    params = dataclasses.replace(params, controller=dataclasses.replace(params.controller, **controller))
    plant = Plant.load(params.plant)
    mv, _, _ = movement.build_inputs(params, plant, SHORT, field)
    nsteps = 800
    keys = engine.trial_keys(4, engine.STREAM_FLEX, np.arange(2), 2, params.pool.n_units)
    hist = engine.run(params, plant, keys, nsteps, movement=mv).hist
    twin = _controller_twin(params, plant, mv, keys, nsteps)
    assert np.ptp(hist[:, K.CH_ANGLE]) > math.radians(1.0)  # it moved
    assert np.abs(hist[:, K.CH_RESIST]).max() > 0.01  # the field acted
    r_f, r_e = plant.moment_arms_m
    moments = r_f * np.abs(hist[:, K.CH_F_FLEX]).max() + r_e * np.abs(hist[:, K.CH_F_EXT]).max()
    for ch, name in enumerate(K.CHANNELS):
        torque = ch in (K.CH_TORQUE, K.CH_HOLD, K.CH_RESIST)
        scale = moments if torque else np.abs(hist[:, ch]).max()
        np.testing.assert_allclose(hist[:, ch], twin[:, ch], rtol=0, atol=1e-12 * scale, err_msg=name)
    if field.kind in ("load", "elastic"):  # once per controller path: a twin run costs seconds
        slipped = _controller_twin(params, plant, mv, keys, nsteps, delay_error=1)
        assert np.abs(slipped[:, K.CH_F_FLEX] - hist[:, K.CH_F_FLEX]).max() > 1e-6 * np.abs(hist[:, K.CH_F_FLEX]).max()


def _isometric_tolerance(params, plant, keys, ex, ref):
    """muscle_force_tolerance (tests/roundoff.py) of the flexor's force ref (T, nsteps),
    with its units' sum of kse and the CE-length span at the held 90 deg."""
    _, (_, _, kse), _ = engine.build_state(params, keys, ex, np.full((keys.shape[0], 2), params.muscle.l_mtc_ref_m))
    return muscle_force_tolerance(ref, kse[0].sum(), params.pool.n_units)


def test_fused_isometric_loop_matches_straightforward(params, plant):
    """engine.run (the fused compiled loop) against reference.run_isometric_straightforward
    (NumPy twin per trial and step, mujoco.mj_step) for 1000 steps of 3 trials at
    different flexor/extensor excitations.  The discharges and Ca2+ are the same
    operations; the CE step is another formula (the twin's textbook force-velocity
    and step), which keeps the CE lengths within CE_ULPS ulp (tests/roundoff.py), and
    the muscle force is summed in another order (sequential vs NumPy's pairwise,
    (U - 1) eps of itself).  The force feeds back only through the held angle (the
    hold constraint keeps it within 3e-5 rad of 90 deg), so it does not accumulate.
    We allow muscle_force_tolerance, what those length differences allow the sum of
    the units' tendon forces: 6e-14 to 3e-13 relative here (the weakest force has the
    largest).  Measured: 1.7e-14 relative, 0.05 of the tolerance (common drive: 1.1e-15,
    0.02); the kernel-transcribing
    twin gave 8.6e-16.  A twin with sigma 1e-9 higher leaves it."""
    keys = engine.trial_keys(2, engine.STREAM_LEVELS, np.arange(3), 2, params.pool.n_units)
    ex = np.array([[20.0, 5.0], [60.0, 0.0], [3.0, 40.0]])
    nsteps = 1000
    fused = engine.run(params, plant, keys, nsteps, excitation=ex).channel("flexor_force_n")
    ref = R.run_isometric_straightforward(params, plant, keys, ex, nsteps)
    assert (ref > 0).all()
    tol = _isometric_tolerance(params, plant, keys, ex, ref)
    assert np.all(np.abs(fused - ref) <= tol), np.max(np.abs(fused - ref) / tol)
    nudged = dataclasses.replace(params, muscle=dataclasses.replace(params.muscle, sigma=params.muscle.sigma * (1 + 1e-9)))
    ref_n = R.run_isometric_straightforward(nudged, plant, keys[:1], ex[:1], 300)
    assert np.any(np.abs(fused[:1, :300] - ref_n) > tol[:1, :300])


def test_common_drive_isometric_matches_straightforward(plant):
    """The same comparison with the common synaptic input and the Moritz 2005 ISI CV
    on (the common-drive set, its two muscles' inputs correlated 0.5 so the mixing
    path runs too): reference.CommonInput re-derives the filter, the counter-based
    white input and the clip, reference.isi_cv the drive-dependent CV.  Both give
    the units the same excitations, so the bound is the previous test's."""
    from neuroelbow import paramsets

    base = paramsets.load_named("common-drive")
    p = dataclasses.replace(base, pool=dataclasses.replace(base.pool, common_input_correlation=0.5))
    assert p.pool.common_input_sd > 0 and p.pool.isi_cv_model == "moritz2005"
    keys = engine.trial_keys(7, engine.STREAM_LEVELS, np.arange(3), 2, p.pool.n_units)
    ex = np.array([[20.0, 5.0], [60.0, 0.0], [3.0, 40.0]])
    nsteps = 1000
    res = engine.run(p, plant, keys, nsteps, excitation=ex)
    ref = R.run_isometric_straightforward(p, plant, keys, ex, nsteps)
    fused = res.channel("flexor_force_n")
    assert (ref > 0).all()
    # the common input moved the flexor's excitation (else this test would be the previous one)
    assert np.ptp(res.channel("flexor_excitation")[0]) > 0.01
    tol = _isometric_tolerance(p, plant, keys, ex, ref)
    assert np.all(np.abs(fused - ref) <= tol), np.max(np.abs(fused - ref) / tol)
    # and what each muscle's units received, bit for bit
    ci = R.CommonInput(p, keys[0, 0, 0], plant.dt)
    twin_e = np.array([ci.excitation(k, ex[0]) for k in range(nsteps)])
    np.testing.assert_array_equal(res.channel("flexor_excitation")[0], twin_e[:, 0])
    np.testing.assert_array_equal(res.channel("extensor_excitation")[0], twin_e[:, 1])


@pytest.mark.parametrize("vertical", [True, False])
def test_gravity_torque_matches_mujoco(vertical):
    """Plant.gravity_torque_nm against MuJoCo's own gravity: -qfrc_bias after mj_forward
    with qvel = 0 (no Coriolis term), at 13 angles across the joint range and at 90 deg.
    Vertical plane: -m g l_c sin(theta), peak 1.6 x 9.81 x 0.17 = 2.67 N m at 90 deg; horizontal:
    zero (gravity along the hinge axis).  Both evaluate one closed form, MuJoCo
    through the body's rotation and a cross product (~10 roundings of values <= 2.67):
    we allow 1e-13 N m (~40 ulp of the peak).  Any modelling slip (sign, l_c, mass,
    g = 9.80665 instead of 9.81: 9e-4 N m) is orders above.  Measured: 4.4e-16 N m."""
    plant = Plant.load(PlantParams(vertical_plane=vertical))
    lo, hi = plant.range_rad
    thetas = np.append(np.linspace(lo, hi, 13), math.radians(90.0))
    d = mujoco.MjData(plant.model)
    mj = []
    for th in thetas:
        d.qpos[0] = th
        d.qvel[0] = 0.0
        mujoco.mj_forward(plant.model, d)
        mj.append(-d.qfrc_bias[0])
    mj = np.array(mj)
    np.testing.assert_allclose(plant.gravity_torque_nm(thetas), mj, rtol=0, atol=1e-13)
    if vertical:
        assert mj[-1] == pytest.approx(-1.6 * 9.81 * 0.17, rel=1e-12)  # the MJCF's body, at 90 deg
        assert np.all(mj[1:] < 0)  # pulls towards full extension (hanging)
    else:
        assert np.all(mj == 0)


def test_flexion_bit_identical_across_threads_and_chunks(params, plant):
    """5 trials of 2000 steps of closed-loop flexion: 2 threads with chunks of 1000 steps,
    1 thread with chunks of 137 (not a divisor of anything here, so chunks cut the
    feedback delay line at shifting places) and 2 threads one step per chunk all give
    the same hist, bit for bit: a trial's arithmetic does not depend on scheduling, and
    the delay lines and unit state survive chunk boundaries."""
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("needs numba with >= 2 threads")
    mv, _, _ = movement.build_inputs(params, plant, SHORT, Field("load", 1.0))
    keys = engine.trial_keys(3, engine.STREAM_FLEX, np.arange(5), 2, params.pool.n_units)
    nsteps = 2000
    old = K.get_num_threads()
    try:
        runs = {}
        for threads, chunk in ((2, 1000), (1, 137), (2, 1)):
            K.set_num_threads(threads)
            runs[threads, chunk] = engine.run(params, plant, keys, nsteps, movement=mv, chunk_steps=chunk).hist
    finally:
        K.set_num_threads(old)
    ref = runs[2, 1000]
    assert not np.array_equal(ref[0], ref[1])  # the trials differ: the comparison is not trivial
    for k, h in runs.items():
        np.testing.assert_array_equal(h, ref, err_msg=str(k))


@pytest.mark.parametrize("moving", [False, True], ids=["isometric", "flexion"])
def test_detail_trial_records_its_units(params, plant, moving):
    """The per-unit detail kernels.simulate writes for detail_trial is that trial's:
    its unit forces, summed in unit order as the kernel sums them, equal the recorded
    muscle forces bit for bit, at every step.  Guards the outputs reaching the caller
    (numba drops writes through a named tuple's field inside a parallel loop)."""
    keys = engine.trial_keys(6, engine.STREAM_FLEX, np.arange(3), 2, params.pool.n_units)
    nsteps = 400
    if moving:
        mv, _, _ = movement.build_inputs(params, plant, SHORT, Field("viscous", 0.5))
        res = engine.run(params, plant, keys, nsteps, movement=mv, detail_trial=1, chunk_steps=150)
    else:
        res = engine.run(params, plant, keys, nsteps, excitation=np.array([[30.0, 10.0]]), detail_trial=1,
                         chunk_steps=150)
    det = res.detail
    assert det["trial"] == 1 and det["unit_force_n"].shape == (nsteps, 2, params.pool.n_units)
    for m, ch in ((0, K.CH_F_FLEX), (1, K.CH_F_EXT)):
        sums = np.array([sum(det["unit_force_n"][k, m].tolist()) for k in range(nsteps)])
        np.testing.assert_array_equal(sums, res.hist[1, ch])
        assert not np.array_equal(res.hist[0, ch], res.hist[1, ch])  # another trial's would not match
    assert det["spikes"].sum() > 0
    assert ((det["active_state"] > 0) & (det["active_state"] <= 1)).all()


# --- the planned flexion ------------------------------------------------------------------
def _s(x):
    return 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5  # minimum-jerk 0 -> 1


def _ds(x):
    return 30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4  # its derivative


def _S(x):
    return 2.5 * x ** 4 - 3 * x ** 5 + x ** 6  # its integral from 0


PLANS = [
    pytest.param(FlexionPlan(), id="default"),
    pytest.param(FlexionPlan(start_deg=30, amplitude_deg=90, speed_deg_s=90 / 17.5), id="benchmark"),
    pytest.param(FlexionPlan(start_deg=10, amplitude_deg=37, speed_deg_s=7.3, ramp_s=0.37, hold_before_s=0.23,
                             hold_after_s=0.41), id="off-grid"),
]


@pytest.mark.parametrize("dt", [1e-3, 5e-4])
@pytest.mark.parametrize("plan", PLANS)
def test_flexion_plan_sample(plan, dt):
    """FlexionPlan.sample against the closed-form plan: speed v s(x) on the ramp up,
    v on the constant phase, v (1 - s(y)) on the ramp down (s the minimum-jerk
    polynomial 10x^3 - 15x^4 + 6x^5), acceleration (v / t_r) (30x^2 - 60x^3 + 30x^4) and
    its mirror, angle theta0 + v t_r S(x) + v (t - t2) + v t_r (y - S(y)) (S = integral
    of s).  "off-grid" has phase boundaries between samples."""
    th, w, a = plan.sample(dt)
    t = np.arange(th.size) * dt
    th0 = math.radians(plan.start_deg)
    amp = math.radians(plan.amplitude_deg)
    v = math.radians(plan.speed_deg_s)
    tr = plan.ramp_s
    t1 = plan.hold_before_s
    t2 = t1 + tr
    t3 = t2 + plan.constant_s
    t4 = t3 + tr
    assert t[-1] == pytest.approx(plan.duration_s, abs=dt / 2)
    x = np.clip((t - t1) / tr, 0, 1)
    y = np.clip((t - t3) / tr, 0, 1)

    # ends: starts at start_deg exactly and ends at start + amplitude (its rescale is one
    # multiply, one divide and one add, each correctly rounded: <= 2 ulp; measured 0)
    assert th[0] == th0
    assert abs(th[-1] - (th0 + amp)) <= 2 * np.spacing(th0 + amp)
    hold0, hold1 = t < t1, t >= t4
    assert np.all(th[hold0] == th0) and np.all(th[hold1] == th[-1])
    assert np.all(w[hold0 | hold1] == 0) and np.all(a[hold0 | hold1] == 0)
    assert w[0] == 0 and w[-1] == 0

    # speed and acceleration: the same polynomials at the same x, so equal to a few ulp
    # of their peaks (v; 1.875 v / t_r)
    const = (t >= t2) & (t < t3)
    assert np.all(w[const] == v) and np.all(a[const] == 0)
    np.testing.assert_allclose(w, v * (_s(x) - _s(y)), rtol=0, atol=8 * EPS * v)
    np.testing.assert_allclose(a, v / tr * (_ds(x) - _ds(y)), rtol=0, atol=8 * EPS * 1.875 * v / tr)
    assert w.max() == v and w.min() == 0

    # acceleration is the derivative of speed: the central difference's error is
    # dt^2 / 6 |w'''| <= dt^2 / 6 * 60 v / t_r^3 (|s'''| <= 60; w is C2 across the phase
    # joins, s' = s'' = 0 at both ends, so the bound holds there too), plus round-off
    # 2 eps v / dt.  Measured: 98.8 % of the bound at dt = 1 ms (it is attained next to
    # the joins).
    fd = (w[2:] - w[:-2]) / (2 * dt)
    bound = dt ** 2 / 6 * 60 * v / tr ** 3 + 2 * EPS * v / dt
    assert np.abs(fd - a[1:-1]).max() <= bound

    # the integral of speed is the angle change: the trapezoid rule's error is at most
    # dt^2 / 12 * integral |w''| = dt^2 / 12 * TV(a) = dt^2 / 12 * 4 * 1.875 v / t_r
    # (a rises to its peak and back on each ramp); measured 1e-16 (Euler-Maclaurin: w'
    # vanishes at every join, so the leading term cancels)
    trap_bound = dt ** 2 / 12 * 4 * 1.875 * v / tr
    assert abs(np.sum(0.5 * (w[1:] + w[:-1])) * dt - (th[-1] - th0)) <= trap_bound
    # ... and sample by sample against the exact angle (measured 2.7e-8 rad at 1 ms,
    # bound 1.1e-7 rad); the exact plan ends at start + amplitude
    exact = th0 + v * tr * _S(x) + v * np.clip(t - t2, 0, t3 - t2) + v * tr * (y - _S(y))
    assert exact[-1] == pytest.approx(th0 + amp, abs=4 * np.spacing(th0 + amp))
    assert np.abs(th - exact).max() <= trap_bound
