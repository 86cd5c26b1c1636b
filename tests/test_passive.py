"""Passive mechanics as a choice (muscle.resting_active_state, plant.passive_*, the
`passive` set) and where the joint's damping comes from (movement.damping_decomposition).
docs/model.md#passive-mechanics."""

import dataclasses
import math

import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow import movement as MV
from neuroelbow.isometric import IsometricProtocol, run_isometric
from neuroelbow.params import ModelParams, ParameterError
from neuroelbow.paramsets import describe_sets, load_named
from neuroelbow.plant import Plant

DT = 0.001


def _zero(p: ModelParams) -> ModelParams:
    return dataclasses.replace(p, muscle=dataclasses.replace(p.muscle, resting_active_state="zero"))


def _resting_forces(params: ModelParams, speed_m_s: float, nsteps: int = 300):
    """A muscle pair at E = 0 (no unit recruited) whose l_mtc changes at speed_m_s
    (> 0 lengthening): the unit kernel's muscle forces (N) and active states, per step."""
    keys = engine.trial_keys(0, 0, [0], 2, params.pool.n_units)
    lm0 = params.muscle.l_mtc_ref_m
    st, (rte, fmax, kse), mp = engine.build_state(params, keys, np.zeros((1, 2)), np.full((1, 2), lm0))
    e = np.zeros((1, 2))
    force = np.zeros((1, 2))
    f, q = np.empty(nsteps), np.empty(nsteps)
    for k in range(nsteps):
        lm = np.full((1, 2), lm0 + speed_m_s * DT * k)
        K.step_muscles(k * DT, DT, e, lm, rte, fmax, kse, keys, mp, st.g, st.l, st.n, st.tn, st.c,
                       st.out_f, st.out_q, st.out_s, force)
        f[k], q[k] = force[0, 0], st.out_q[0, 0].max()
    return f, q


# 0.01 m/s at the 0.04 m moment arm is 14 deg/s of the joint
@pytest.mark.parametrize("speed", [0.01, -0.01, 0.0005])
def test_resting_units_hold_no_force_without_the_floor(speed):
    """With resting_active_state = "zero" a unit that is not recruited has active
    state 0 and its force is 0 however its musculotendon moves: no force-velocity
    brake.  With the paper's q0 floor the same silent units hold ~9.9 N and their
    force rises under lengthening and falls under shortening (the brake the switch
    removes): the contrast shows the test would see a floor left in."""
    f_paper, q_paper = _resting_forces(ModelParams(), speed)
    assert f_paper[0] == pytest.approx(9.9, abs=0.2)  # docs/model.md#active-state: q0 F_total F_isom
    # the brake: lengthening raises the silent units' force, shortening lowers it
    assert (f_paper[-1] - f_paper[0]) * np.sign(speed) > 0.02 * f_paper[0]
    f_zero, q_zero = _resting_forces(_zero(ModelParams()), speed)
    assert np.all(f_zero == 0.0)
    assert np.all(q_zero == 0.0)


def test_resting_active_state_is_checked_and_default_is_the_paper():
    assert ModelParams().muscle.resting_active_state == "q0"
    mp = K.pack_params(ModelParams())
    assert mp[K.P_QREST] < 0 and mp[K.P_Q0] == 0.005  # the floor in, the rest rule never taken
    mpz = K.pack_params(_zero(ModelParams()))
    assert mpz[K.P_Q0] == 0.0 and mpz[K.P_QREST] == K.QREST_ZERO
    with pytest.raises(ParameterError, match="resting_active_state"):
        ModelParams.from_dict({"muscle": {"resting_active_state": "none"}})


def test_passive_joint_is_the_mujoco_joint_and_the_plan_compensates_it():
    """plant.passive_* reach MuJoCo's joint (damping added to the MJCF's 0.1, a spring
    about passive_neutral_deg) and the plan's torque carries the spring and damper."""
    base = Plant.load()
    p = load_named("passive")
    plant = Plant.load(p.plant)
    assert plant.damping_nms == pytest.approx(base.damping_nms + 0.2, abs=1e-12)
    assert plant.stiffness_nm_per_rad == 2.0
    th = np.radians([50.0, 90.0, 120.0])
    assert np.allclose(plant.spring_torque_nm(th), -2.0 * (th - math.pi / 2))
    assert np.all(base.spring_torque_nm(th) == 0.0)
    plan, field = MV.FlexionPlan(start_deg=50, amplitude_deg=70, speed_deg_s=2.0), MV.Field("load", 0.0)
    from neuroelbow.flexion_inputs import plan_forces

    theta, w, tau, *_ = plan_forces(p, plant, plan, field)
    _, _, tau0, *_ = plan_forces(ModelParams(), base, plan, field)
    assert np.allclose(tau - tau0, 0.2 * w + 2.0 * (theta - math.pi / 2), atol=1e-12)


def test_passive_set_is_shipped_and_listed():
    names = dict(describe_sets())
    assert "passive" in names and "zero" in names["passive"]
    p = load_named("passive")
    assert p.muscle.resting_active_state == "zero"
    assert p.plant.passive_stiffness_nm_per_rad > 0 and p.plant.passive_damping_nms_per_rad > 0
    # the paper's feedback gains are kept (the set changes mechanics only)
    assert p.controller == ModelParams().controller


def test_isometric_forces_do_not_see_the_passive_joint():
    """The hold constraint pins the joint at 90 deg (the spring's neutral angle): the
    passive joint changes no muscle force of the isometric protocol."""
    proto = IsometricProtocol(trials=2, duration_s=0.6, discard_s=0.2)
    p = ModelParams()
    pj = dataclasses.replace(p, plant=load_named("passive").plant)
    _, ra, _ = run_isometric(p, Plant.load(p.plant), excitations=[10.0], protocol=proto, seed=3)
    _, rb, _ = run_isometric(pj, Plant.load(pj.plant), excitations=[10.0], protocol=proto, seed=3)
    fa, fb = ra.channel("flexor_force_n"), rb.channel("flexor_force_n")
    assert fa.shape == fb.shape and np.all(np.isfinite(fa))
    # the soft hold constraint lets the joint creep by ~1e-6 rad; the passive damper
    # and spring change that creep, and so l_mtc, by far less than a force's rounding
    assert np.allclose(fa, fb, rtol=1e-6, atol=0)


# the damping decomposition on a short plan: 5 deg/s, 40 -> 65 deg (4.5 s at constant
# speed), the probe 0.2 s into the last 3 s
PLAN5 = MV.FlexionPlan(start_deg=40, amplitude_deg=25, speed_deg_s=5.0)


@pytest.fixture(scope="module")
def decomposition():
    out = {}
    for name in ("paper", "passive"):
        p = load_named(name)
        out[name] = MV.damping_decomposition(p, Plant.load(p.plant), PLAN5, MV.Field("load", 0.0), 3.0)
    return out


def test_damping_parts_sum_to_the_fitted_damping(decomposition):
    """The five parts (each source's share of the probe's torque deviation) sum to the
    probe's kinematic fit.  By Newton's law the shares of all torque sources add up to
    the fit exactly, but for how the fit integrates MuJoCo's step: its B is low by
    K dt / 2 (0.1 % here, tests/test_impedance.py) and MuJoCo takes the joint's damper
    implicitly (a relative dt B_joint / I = 0.1-0.4 %).  So 1 % of the total: a source
    left out (the passive joint is 7 % of the paper's total, the feedback 5 %) or one
    counted with the wrong sign fails.  That is well inside the fit's own error, the
    spread between pulses of opposite sign ("linearity"), and the issue's 10 %.

    The sum holds whatever the joint does; that the fit is a damping at all (a
    linear response, "linearity" under 10 % of it) is checked for the paper's set
    only: on this plan the passive set's loop is negatively damped (total -0.17 N m
    s/rad with the lag-based feed-forward schedule) and its response to opposite
    pulses differs by 0.07, so its fit is no damping, though its parts still sum."""
    for name, d in decomposition.items():
        assert d.get("error") is None, (name, d.get("error"))
        parts = [d[k] for k in MV.DAMPING_PARTS]
        assert all(math.isfinite(x) for x in parts), (name, d)
        assert d["sum_of_parts"] == pytest.approx(sum(parts), abs=1e-12)
        assert abs(d["sum_of_parts"] - d["total"]) <= 0.01 * abs(d["total"]), (name, d)
        if name == "paper":  # the probe is linear enough that its fit is a damping
            assert d["linearity"] < 0.1 * abs(d["total"]), (name, d)
        st = d["stiffness_nm_per_rad"]
        assert abs(st["sum_of_parts"] - st["total"]) <= 0.02 * abs(st["total"]) + 0.01, (name, st)
    # the passive joint's share is its damper, whatever else the joint does
    assert decomposition["paper"]["passive_joint"] == pytest.approx(0.1, rel=0.02)
    assert decomposition["passive"]["passive_joint"] == pytest.approx(0.3, rel=0.02)


def test_the_q0_brake_is_the_paper_models_damping_and_the_passive_set_has_none(decomposition):
    """Under the paper's q0 floor the silent units carry most of the joint's damping
    at 5 deg/s (the issue's estimate: ~4.4 N m s/rad at 0.5 deg/s, ~0.4 at 20 deg/s,
    against ~0.25 from the recruited units); under the passive set exactly none: a
    unit that did not discharge holds no force, so its torque deviation is 0."""
    paper, passive = decomposition["paper"], decomposition["passive"]
    assert paper["unrecruited_units"] > 2 * paper["recruited_units"] > 0
    assert paper["unrecruited_units"] > 0.5 * paper["total"]
    assert passive["unrecruited_units"] == 0.0
    assert passive["recruited_units"] > 0


def test_decomposition_is_in_the_flexion_result():
    """flex --impedance: results["damping_nms_per_rad"] beside results["impedance"],
    whose damping is its total; a sweep row carries the parts as columns."""
    from neuroelbow.results import flat_row

    p = load_named("passive")
    plant = Plant.load(p.plant)
    res, _, _ = MV.run_flexion(p, plant, PLAN5, MV.Field("load", 0.0), trials=1, seed=0, probe_impedance=True)
    d = res["damping_nms_per_rad"]
    assert d["total"] == res["impedance"]["damping_nms_per_rad"]
    # the flexion's probe shares its runs with the decomposition (movement.impedance_and_damping:
    # the twin recorded in detail, a -pulse run beside it); the stand-alone probe gives the same fit
    assert MV.impedance(p, plant, PLAN5, MV.Field("load", 0.0), 3.0) == res["impedance"]
    assert d["unrecruited_units"] == 0.0
    row = flat_row({}, res)
    assert row["damping_nms_per_rad"] == d["total"]
    for k in MV.DAMPING_PARTS:
        assert row[f"damping_{k}_nms_per_rad"] == d[k]


@pytest.mark.slow
def test_passive_set_flexion_at_2_deg_s_finishes_and_tracks():
    """The passive set's 2 deg/s flexion, 50 -> 120 deg, 4 trials with the paper's
    ISI noise and feedback gains: every trial finishes inside the joint's range (a
    diverging loop leaves it, engine.SimulationError) with a finite CV (its mean speed
    over the window at least half the target) and ends near the target: the loop
    settles in the final hold, where without the plan's spring compensation the 1 N m
    spring at 120 deg would leave it ~10 deg short against kp = 6.  The final error
    is noisy (the ISI noise through the lightly damped loop): 8 trials of seed 0 gave
    |errors| of 0.2-1.0 deg (signed SD 0.5 deg) with the co-contraction schedule
    working (CHANGELOG: until it was fixed it kept one level here), and 0.4-2.3 and
    0.2-3.2 deg (signed SD 0.8 and 1.3 deg) with the broken schedule's plans; so each
    trial within 4 deg (3 SD of the widest, well short of the 10 deg miss) and their
    mean within 2 deg.  The trials' mean speed is within 20 % of the
    target.  Not asserted: a low CV.  The
    joint's damping without the brake is ~0.35 N m s/rad (docs/model.md#damping-decomposition), and
    the speed fluctuates by several deg/s at the loop's 1.6 Hz mode (docs/model.md#passive-set-measured)."""
    p = load_named("passive")
    plant = Plant.load(p.plant)
    plan = MV.FlexionPlan(start_deg=50, amplitude_deg=70, speed_deg_s=2.0)
    res, per, _ = MV.run_flexion(p, plant, plan, MV.Field("load", 0.0), trials=4, seed=0)
    assert len(per) == 4
    for t in per:
        assert t["cv_speed_pct"] is not None and math.isfinite(t["cv_speed_pct"]), t
        assert abs(t["final_angle_error_deg"]) <= 4.0, t
    assert abs(sum(t["final_angle_error_deg"] for t in per) / len(per)) <= 2.0, per
    assert abs(res["mean_speed_deg_s"]["mean"] - 2.0) <= 0.4, res["mean_speed_deg_s"]


def test_a_level_without_force_has_no_cv_and_no_warning():
    """Under the passive set a muscle below its first threshold holds exactly 0 N (no q0
    floor), and so does the resting baseline: a CV (SD / mean) is undefined there.  The
    level's CVs are null (JSON null, "n/a" in the table), the per-trial rows None, the
    level above it unaffected, and numpy's 0/0 warning (an error under this suite's
    filterwarnings) does not leak to the user."""
    import json

    import neuroelbow as ne

    iso = ne.isometric(ne.Model("passive"), excitation=[0.5, 10.0], trials=2, duration_s=0.6, discard_s=0.2, seed=0)
    zero, ten = iso.levels
    assert zero["mean_force_n"]["mean"] == 0.0
    assert zero["cv_force_pct"] == {"mean": None, "sd": None}
    assert zero["cv_force_zeroed_pct"] == {"mean": None, "sd": None}
    assert ten["cv_force_pct"]["mean"] > 0 and ten["cv_force_zeroed_pct"]["mean"] > 0
    rows = iso.per_trial
    assert [r["cv_force_pct"] for r in rows if r["level"] == 0] == [None, None]
    json.dumps(iso.run, allow_nan=False)  # writable: no NaN left
