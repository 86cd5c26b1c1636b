"""Resistive fields as components (neuroelbow.fields, neuroelbow.control_kernels):
every kind's compiled torque and its NumPy twin against the formula written here in
its textbook form, and the elastic field, added by following the recipe
(docs/design.md#adding-a-resistive-field), run end to end."""

import math

import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow import control_kernels as CK
from neuroelbow import movement as mv
from neuroelbow.fields import FIELD_KINDS

LEVEL, OMEGA0_DEG_S, START_DEG = 1.7, 2.0, 55.0

# the fields' torques as docs/guide/command-line.md states them (R, B, K: the level)
FORMULAS = {
    "load": lambda th, om: -LEVEL + 0.0 * om,
    "coulomb": lambda th, om: -LEVEL * np.tanh(om / math.radians(OMEGA0_DEG_S)),
    "viscous": lambda th, om: -LEVEL * om,
    "elastic": lambda th, om: -LEVEL * (th - math.radians(START_DEG)),
    "none": lambda th, om: 0.0 * om,
}


def test_every_kind_has_a_formula_a_code_and_a_compiled_branch():
    assert set(FIELD_KINDS) == set(FORMULAS) == set(mv.FIELDS)
    assert sorted(k.code for k in FIELD_KINDS.values()) == sorted(CK.FIELD_KINDS)


@pytest.mark.parametrize("name", sorted(FORMULAS))
def test_compiled_torque_and_twin_follow_the_formula(name):
    """Exact to the last bit or two: the same operations in numba (math.tanh) and
    NumPy (np.tanh) may round differently by an ulp (|torque| <= ~4 N m here: 1e-15
    relative)."""
    rng = np.random.default_rng(3)
    th = rng.uniform(0.3, 2.3, 200)
    om = np.concatenate([rng.normal(0.0, 0.05, 100), rng.normal(0.0, 1.0, 100)])
    kind = FIELD_KINDS[name]
    const = kind.constant(OMEGA0_DEG_S, START_DEG)
    want = FORMULAS[name](th, om)
    compiled = np.array([CK.field_torque_of(kind.code, LEVEL, const, a, b) for a, b in zip(th, om)])
    np.testing.assert_allclose(compiled, want, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(kind.torque(LEVEL, const, th, om), want, rtol=1e-15, atol=1e-15)
    # damping is minus the slope in omega (central difference, h = 1e-6 rad/s: error O(h^2))
    h = 1e-6
    slope = (FORMULAS[name](th, om + h) - FORMULAS[name](th, om - h)) / (2 * h)
    np.testing.assert_allclose(kind.damping(LEVEL, const, th, om), -slope, rtol=1e-6, atol=1e-8)


def test_an_angle_field_asks_for_the_plan_and_says_so():
    with pytest.raises(ne.ParameterError, match="depends on the joint angle"):
        mv.Field("elastic", 1.0).torque(np.zeros(3))


@pytest.fixture(scope="module")
def elastic_run():
    return ne.flexion(ne.Model(), speed_deg_s=10, start_deg=START_DEG, amplitude_deg=50,
                      field=ne.Field("elastic", LEVEL), trials=1, seed=0)


def test_the_loop_applies_the_spring_at_the_angle_it_saw(elastic_run):
    """The recorded resistive torque is -K (theta - theta0), theta0 the start angle,
    at the angle MuJoCo's sensor gave at the start of each step (as the loop read it)."""
    th = elastic_run.raw.channel("angle_rad")[0]
    tres = elastic_run.raw.channel("resistive_torque_nm")[0]
    np.testing.assert_allclose(tres, -LEVEL * (th - math.radians(START_DEG)), rtol=1e-14, atol=1e-14)
    # the spring's torque grows along the movement: 50 deg x 1.7 N m/rad = 1.48 N m at the end
    assert tres[-1] == pytest.approx(-LEVEL * math.radians(50), rel=0.05)


def test_the_feedforward_compensates_the_spring(elastic_run):
    """The plan's torque includes the spring's, so the arm keeps to the plan as against
    the other fields (the same criterion as tests/test_feedforward.py: mean speed
    within 5 %, final angle within 2 deg)."""
    t = elastic_run.per_trial[0]
    assert t["mean_speed_deg_s"] == pytest.approx(10.0, rel=0.05), t
    assert abs(t["final_angle_error_deg"]) < 2.0, t
    assert elastic_run.run["field"] == "elastic"


def test_the_command_line_offers_the_new_field(tmp_path):
    from neuroelbow.cli import main

    out = tmp_path / "e.json"
    assert main(["flex", "--speed", "10", "--amplitude", "40", "--field", "elastic", "--resistance", "1",
                 "--trials", "1", "--json", str(out)]) == 0
    import json

    assert json.loads(out.read_text())["inputs"]["field"] == "elastic"
