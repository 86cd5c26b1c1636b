"""Slow flexion under muscle control."""

import dataclasses

import numpy as np
import pytest

from neuroelbow.movement import Controller, Field, FlexionPlan, run_flexion
from neuroelbow.params import ParameterError


def test_noise_free_flexion_follows_plan(params, plant):
    """ISI CV = 0 (regular discharges): at 10 deg/s the mean speed in the constant
    phase is within 5 % of the plan and the final angle within 2 deg."""
    p = dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0))
    plan = FlexionPlan(speed_deg_s=10.0, amplitude_deg=40.0)
    r, per, _ = run_flexion(p, plant, plan, Controller(), Field(), trials=2, seed=0)
    for t in per:
        assert t["mean_speed_deg_s"] == pytest.approx(10.0, rel=0.05)
        assert abs(t["final_angle_error_deg"]) < 2.0


def test_noisy_flexion_reaches_target_with_positive_cv(params, plant):
    r, per, _ = run_flexion(params, plant, FlexionPlan(speed_deg_s=5.0), Controller(), Field("constant", 1.0),
                            trials=4, seed=1)
    for t in per:
        assert abs(t["final_angle_error_deg"]) < 3.0
        assert np.isfinite(t["cv_speed_pct"]) and t["cv_speed_pct"] > 0
        assert t["mean_speed_deg_s"] == pytest.approx(5.0, rel=0.15)


def test_flexor_force_rises_with_resistance(params, plant):
    plan = FlexionPlan(speed_deg_s=5.0)
    forces, pct = [], []
    for level in (0.0, 1.0, 2.0, 4.0):
        r, _, _ = run_flexion(params, plant, plan, Controller(), Field("constant", level), trials=3, seed=2)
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
    with pytest.raises(ParameterError, match="unknown"):
        Field("spring", 1.0).validate()
