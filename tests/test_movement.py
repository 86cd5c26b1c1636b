"""Slow flexion under muscle control."""

import dataclasses

import numpy as np
import pytest
from scipy import stats

from neuroelbow.movement import Field, FlexionPlan, run_flexion
from neuroelbow.params import ParameterError


def test_noise_free_flexion_follows_plan(params, plant):
    """ISI CV = 0 (regular discharges): at 10 deg/s the mean speed in the constant
    phase is within 5 % of the plan and the final angle within 2 deg."""
    p = dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0))
    plan = FlexionPlan(speed_deg_s=10.0, amplitude_deg=40.0)
    r, per, _ = run_flexion(p, plant, plan, Field(), trials=2, seed=0)
    for t in per:
        assert t["mean_speed_deg_s"] == pytest.approx(10.0, rel=0.05)
        assert abs(t["final_angle_error_deg"]) < 2.0


def test_noisy_flexion_reaches_target_and_isi_noise_raises_speed_cv(params, plant):
    """5 deg/s against 1 N m, 8 trials with the default ISI noise (CV 0.2) and the same
    8 trials (same seed, so the same unit keys) with isi_cv = 0.

    What is true without ISI noise: the run is NOT seed-independent.  Units recruited
    during the movement start at a random first-discharge phase, and a unit adopts a
    new rate only at its next discharge, so trials differ from the first steps on and
    the speed CV is ~22 % (measured 20-25 % per trial, seeds 1-5), from recruitment and
    rate steps, the controller and the plant.  ISI noise roughly doubles it (38-69 %
    per trial).  Two checks that fail if the noise stopped reaching the movement (then
    both runs would be the same, difference 0):
    * paired: mean(CV_noisy - CV_free) > t_{0.999, n-1} SE, a one-sided paired t-test
      at p < 0.001 (measured t = 12.2 against 4.79; 9.8-18.4 over seeds 1-5);
    * every noisy trial above every noise-free one: with per-trial CVs ~N(52, 7) and
      ~N(22, 1.5), P(a noisy trial < 25 %) ~ P(z < -3.9) ~ 5e-5 per trial (measured
      min 38.4 against max 23.9)."""
    plan, field = FlexionPlan(speed_deg_s=5.0), Field("load", 1.0)
    free = dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0))
    n = 8
    _, noisy, _ = run_flexion(params, plant, plan, field, trials=n, seed=1)
    _, quiet, _ = run_flexion(free, plant, plan, field, trials=n, seed=1)
    for t in noisy:
        assert abs(t["final_angle_error_deg"]) < 3.0
        assert t["mean_speed_deg_s"] == pytest.approx(5.0, rel=0.15)
    cv_n = np.array([t["cv_speed_pct"] for t in noisy])
    cv_f = np.array([t["cv_speed_pct"] for t in quiet])
    assert np.isfinite(cv_n).all() and np.isfinite(cv_f).all()
    d = cv_n - cv_f
    se = d.std(ddof=1) / np.sqrt(n)
    assert d.mean() > stats.t.ppf(0.999, n - 1) * se, (cv_n, cv_f)
    assert cv_n.min() > cv_f.max(), (cv_n, cv_f)


def test_flexor_force_rises_with_resistance(params, plant):
    plan = FlexionPlan(speed_deg_s=5.0)
    forces, pct = [], []
    for level in (0.0, 1.0, 2.0, 4.0):
        r, _, _ = run_flexion(params, plant, plan, Field("load", level), trials=3, seed=2)
        forces.append(r["mean_flexor_force_n"]["mean"])
        pct.append(r["mean_flexor_mvc_pct"]["mean"])
    assert np.all(np.diff(forces) > 0) and np.all(np.diff(pct) > 0)
    # 1 N m through r = 0.04 m needs ~25 N more flexor force
    assert forces[1] - forces[0] == pytest.approx(25.0, rel=0.3)


def test_bad_plans_are_rejected(plant):
    with pytest.raises(ParameterError, match="leaves the joint range"):
        FlexionPlan(start_deg=100, amplitude_deg=60).validate(plant)
    with pytest.raises(ParameterError, match="must be > 0"):
        FlexionPlan(speed_deg_s=0).validate(plant)
    with pytest.raises(ParameterError, match="field='spring' must be one of"):
        Field("spring", 1.0).validate()


@pytest.mark.parametrize("kind, level", [("load", 2.0), ("coulomb", 2.0), ("viscous", 0.5), ("none", 0.0)])
def test_field_torques_follow_their_formulas(model, kind, level):
    """The torque the compiled loop applies (recorded with the speed it saw, MuJoCo's
    sensor at the start of each step) is the field's formula: load -R, coulomb
    -R tanh(omega / 1 deg/s), viscous -B omega; and Field.damping_nms_per_rad is
    minus its slope (central difference, step 1e-6 rad/s: error O(h^2) ~ 1e-9)."""
    import math

    import neuroelbow as ne

    fx = ne.flexion(model, speed_deg_s=10, amplitude_deg=40, field=ne.Field(kind, level), trials=1, seed=0)
    om = fx.raw.channel("velocity_rad_s")[0]
    tres = fx.raw.channel("resistive_torque_nm")[0]
    want = {"load": -level + 0 * om, "coulomb": -level * np.tanh(om / math.radians(1.0)),
            "viscous": -level * om, "none": 0 * om}[kind]
    np.testing.assert_allclose(tres, want, rtol=1e-15, atol=1e-15)
    f = ne.Field(kind, level)
    w = np.array([-0.1, -0.01, 0.0, 0.005, 0.02, 0.3])
    h = 1e-6
    slope = (f.torque(w + h) - f.torque(w - h)) / (2 * h)
    np.testing.assert_allclose(f.damping_nms_per_rad(w), -slope, rtol=1e-6, atol=1e-9)


def test_attribution_with_common_input_names_its_runs(model):
    """With a common synaptic input the attribution also runs the seeds without it:
    no_common_input is exactly a run with common_input_sd = 0 (ISI noise kept),
    no_noise one with neither, and the common input's share is computed against
    no_common_input as the discharge noise's is against no_isi_noise."""
    import neuroelbow as ne

    kw = dict(speed_deg_s=10, amplitude_deg=40, trials=3, seed=4)
    ci = model.replace(pool={"common_input_sd": 0.05})
    att = ne.flexion(ci, attribution=True, **kw).results["attribution"]
    cv = att["cv_speed_pct"]
    assert set(cv) == {"full", "no_isi_noise", "rate_mode", "flexor_noise_only", "extensor_noise_only",
                       "no_common_input", "no_noise"}
    assert cv["no_common_input"] == ne.flexion(model, **kw).results["cv_speed_pct"]
    assert cv["no_noise"] == ne.flexion(model.replace(pool={"isi_cv": 0.0}), **kw).results["cv_speed_pct"]
    assert cv["no_isi_noise"] == ne.flexion(ci.replace(pool={"isi_cv": 0.0}), **kw).results["cv_speed_pct"]
    share = att["common_input_share_of_speed_variance"]
    assert share["mean"] is not None and share["mean"] < 1.0
    # without a common input the variants and the share are not there
    plain = ne.flexion(model, attribution=True, **kw).results["attribution"]
    assert "common_input_share_of_speed_variance" not in plain and "no_common_input" not in plain["cv_speed_pct"]


def test_attribution_variants_are_the_runs_they_name(model):
    """no_isi_noise is exactly a run with pool.isi_cv = 0 (same seeds), and where the
    model has no discharge noise at all the noise's share is exactly 0."""
    import neuroelbow as ne

    kw = dict(speed_deg_s=10, amplitude_deg=40, trials=3, seed=4)
    fx = ne.flexion(model, attribution=True, **kw)
    att = fx.results["attribution"]
    quiet = ne.flexion(model.replace(pool={"isi_cv": 0.0}), **kw)
    assert att["cv_speed_pct"]["no_isi_noise"] == quiet.results["cv_speed_pct"]
    assert att["cv_speed_pct"]["full"] == fx.results["cv_speed_pct"]
    assert set(att["cv_speed_pct"]) == {"full", "no_isi_noise", "rate_mode", "flexor_noise_only", "extensor_noise_only"}
    none = ne.flexion(model.replace(pool={"isi_cv": 0.0}), attribution=True, **kw).results["attribution"]
    assert none["noise_share_of_speed_variance"] == {"mean": 0.0, "sd": 0.0}
    assert none["cv_speed_pct"]["flexor_noise_only"] == none["cv_speed_pct"]["full"]
    row = fx.summary[0]  # flattened for tables
    assert row["cv_speed_pct_rate_mode"] == att["cv_speed_pct"]["rate_mode"]["mean"]
    assert row["noise_share_of_speed_variance"] == att["noise_share_of_speed_variance"]["mean"]


def test_impedance_probe_sees_a_viscous_field(model):
    """The fitted joint damping rises by the viscous field's B: the field is a damper
    of B in parallel with the muscles and feedback, which the probe (noise-free run,
    torque pulse against its twin) must see.  Within 5 %: the fit recovers known
    spring-dampers within 0.5 % (tests/test_impedance.py), and the muscles' own
    response at the two conditions differs a little (their forces differ).  Both
    conditions are ones where the fit holds: at some levels the lightly damped
    joint's response to the pulse shifts a unit's recruitment between the twins (a
    force step of ~1.5 N), the second-order fit is poor and says so.  Which levels
    shift a unit depends on the plan's excitations (the co-contraction schedule,
    docs/model.md#cocontraction-schedule).  Measured with the schedule's lag accounting,
    r2 (damping N m s/rad) at B = 0: 0.952 (0.39), 0.25: 0.75, 0.5: 0.980
    (1.21), 1: 0.65, 3: -2.7, 5: 0.76, and at 2, 4, 6, 8: 0.9987, 0.9992, 0.9994,
    0.9994 (3.02, 4.97, 6.98, 9.02); the pair is two of the latter, 4 apart (the
    earlier schedule's good pair was 0 and 4)."""
    import neuroelbow as ne

    kw = dict(speed_deg_s=10, amplitude_deg=40, trials=1, impedance=True)
    base = ne.flexion(model, field=ne.Field("viscous", 2.0), **kw).results["impedance"]
    damped = ne.flexion(model, field=ne.Field("viscous", 6.0), **kw).results["impedance"]
    assert base["r2"] > 0.95 and damped["r2"] > 0.95
    assert damped["damping_nms_per_rad"] - base["damping_nms_per_rad"] == pytest.approx(4.0, rel=0.05)


@pytest.mark.slow
def test_mechanisms_are_off_by_default_and_do_what_they_say(model):
    """(a) co-contraction rising with load: both muscles' co-contraction force is
    f_cc + gain x the agonist's load force (R / r at constant speed), and the
    extensor's force rises; (b) gains scaling with activation: the feedback gain
    factor is ((f_cc + load) / f_cc)^beta, and the joint gets stiffer.  Off (the
    paper's model), neither row exists, so the kernel runs exactly as before."""
    import neuroelbow as ne
    from neuroelbow.movement import Field, FlexionPlan, build_inputs

    plan, field = FlexionPlan(speed_deg_s=5, amplitude_deg=40), Field("load", 4.0)
    off, _, _ = build_inputs(model.params, model.plant, plan, field)
    assert off.control.plan.cc.size == 0 and off.control.plan.gain.size == 0
    a = model.replace(controller={"cocontraction_load_gain": 0.083})
    mv, _, _ = build_inputs(a.params, a.plant, plan, field)
    k = len(mv.control.plan.angle) // 2  # mid constant phase: the plan's torque is the load (+ 0.1 N m s/rad damping)
    load = mv.control.plan.torque[k] / 0.04
    assert mv.control.plan.cc[k] == pytest.approx(off.control.plan.f_cc + 0.083 * load, rel=1e-12)
    b = model.replace(controller={"feedback_gain_scaling": 1.0})
    mv, _, _ = build_inputs(b.params, b.plant, plan, field)
    assert mv.control.plan.gain[k] == pytest.approx((off.control.plan.f_cc + load) / off.control.plan.f_cc, rel=1e-12)
    kw = dict(speed_deg_s=5, amplitude_deg=40, trials=2, field=field)
    paper, with_a = (ne.flexion(m, **kw).results for m in (model, a))
    assert with_a["mean_extensor_force_n"]["mean"] > paper["mean_extensor_force_n"]["mean"] + 5.0
    # (b): the probe at 2 N m, where its second-order fit holds with and without the
    # scaling (r2 >= 0.99; at 4 N m a unit's recruitment shifts between the probe's
    # twins in one or the other, and the fit fails and says so: r2 0.48 or -0.51,
    # depending on the plan's excitations).  The gains rise by (f_cc + load) / f_cc ~
    # 2.3x there; a delayed gain's apparent stiffness in a second-order fit is below kp
    # (the 60 ms delay turns part of it into negative damping: measured +2.1 and +2.7
    # N m/rad for +7.7 of kp, with two plans' excitations; +1.8 and +6.9 for +11.5 at
    # 3 N m), so ask for a fifth of the added kp
    kw = dict(speed_deg_s=5, amplitude_deg=40, trials=1, field=Field("load", 2.0), impedance=True)
    mv, _, _ = build_inputs(b.params, b.plant, plan, kw["field"])
    paper, with_b = (ne.flexion(m, **kw).results["impedance"] for m in (model, b))
    assert paper["r2"] > 0.95 and with_b["r2"] > 0.95, (paper, with_b)
    added_kp = (mv.control.plan.gain[k] - 1.0) * model.params.controller.kp_nm_per_rad
    assert with_b["stiffness_nm_per_rad"] - paper["stiffness_nm_per_rad"] > added_kp / 5, (with_b, paper, added_kp)


def test_impedance_probe_reports_a_run_that_left_the_range(model):
    """Mechanism (b) at 20 deg/s against 4.0 N m: the gains rise ~3.8x with the 60 ms
    delay and the noise-free loop overshoots; the probe's pulse then pushes the arm
    past the joint's range.  The condition's own trials still give their measures,
    and the impedance says it was not measured and why, instead of ending the run.
    The loop is at the edge of its stability there, and which loads tip it over
    depends on the plan's excitations: measured with the co-contraction schedule's
    lag accounting (docs/model.md#cocontraction-schedule), the probe leaves the range at 3.9 and 4.0 N m,
    fits at 4.2 and 4.3 (r2 0.67, 0.82), and trial 0 itself fails at 3.8, 4.1, 4.4
    and 4.5 (the earlier schedule: fits at 4.0-4.1, leaves at 4.2 and 4.4)."""
    import neuroelbow as ne

    b = model.replace(controller={"feedback_gain_scaling": 1.0})
    r = ne.flexion(b, speed_deg_s=20, start_deg=50, amplitude_deg=70, trials=1, field=ne.Field("load", 4.0),
                   impedance=True).results
    z = r["impedance"]
    assert z["stiffness_nm_per_rad"] is None and "leaving its range" in z["error"], z
    assert r["mean_speed_deg_s"]["mean"] is not None
