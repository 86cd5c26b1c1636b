"""The isometric experiment's force statistics (docs/model.md#isometric-statistics)."""

import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow.isometric import MORITZ_2005_CV

E_GRID = [4.0, 8.0, 13.0, 21.5, 37.0, 60.0, 80.0, 100.0]


@pytest.fixture(scope="module")
def curve(model):
    """The paper's protocol (20 trials x 3 s, last 2 s) over a grid of excitations
    that spans 2 to 100 %MVC."""
    return ne.isometric(model, excitation=E_GRID, trials=20, duration_s=3.0, discard_s=1.0, seed=11).run


def _col(curve, key):
    return np.array([lv[key]["mean"] for lv in curve["levels"]])


def test_mean_force_rises_with_excitation(curve):
    assert np.all(np.diff(_col(curve, "mean_force_n")) > 0)


def test_force_at_full_excitation_is_saturated(params, curve):
    """At E = 100 every unit fires at FR_max; q then saturates near 1 (rho gamma ~ 3.6,
    q ~ 0.98), so the force is within a few % of the pool's 2000 N (here 3 %) and
    E = 80 -> 100 adds less than 5 %."""
    f = _col(curve, "mean_force_n")
    assert f[-1] == pytest.approx(params.pool.total_fmax_n, rel=0.03)
    assert curve["mvc_force_n"] == pytest.approx(f[-1], rel=0.01)
    assert f[-1] / f[-2] < 1.05


def test_sd_rises_with_mean_force_up_to_half_mvc(curve):
    pct = np.array([lv["mean_force_mvc_pct"] for lv in curve["levels"]])
    sd = _col(curve, "sd_force_n")
    sel = pct <= 50
    assert sel.sum() >= 5
    assert np.all(np.diff(sd[sel]) > 0)


def test_cv_highest_at_lowest_level_and_falls_to_20pct(curve):
    pct = np.array([lv["mean_force_mvc_pct"] for lv in curve["levels"]])
    cv = _col(curve, "cv_force_pct")
    assert np.argmax(cv) == 0
    sel = pct <= 22
    assert np.all(np.diff(cv[sel]) < 0)


def test_cv_at_2_to_5_pct_in_physiological_band(model):
    """The band: a factor of two either side of Moritz et al. 2005 (docs/model.md#comparison-data:
    CV 4.9 % at 2 %MVC, 2.6 % at 5 %MVC).  Why a factor of two: those values are
    read off a figure of another muscle (first dorsal interosseous, not an elbow
    flexor), and between subjects the CV of force at 2-5 %MVC in that literature
    (Moritz 2005; Taylor et al. 2003) spans roughly half to twice its mean.  The
    model's own uncertainty here is small by comparison: the SD across 20 trials of
    the per-trial CV is ~0.5 %, so its mean is known to ~0.12 %."""
    out = ne.isometric(model, target_mvc=[2, 5], seed=0).run
    assert out["calibration"]["converged"] and out["calibration"]["max_error_pct"] <= 1.0
    for lv in out["levels"]:
        ref = MORITZ_2005_CV[int(lv["target_mvc_pct"])]
        assert lv["mean_force_mvc_pct"] == pytest.approx(lv["target_mvc_pct"], rel=0.01)
        assert ref / 2 <= lv["cv_force_pct"]["mean"] <= ref * 2, lv


@pytest.mark.parametrize("hold_deg", [10.0, 145.0])
def test_a_hold_angle_of_the_documented_range_runs_against_its_own_static_forces(hold_deg):
    """plant.hold_angle_deg anywhere in [0, 145]: the MVC check and the %MVC calibration
    compare the trials with the static forces at the held length (hold_lmtc_m), not at
    l_mtc_ref (there the static MVC is 1959 N and the MVC held at 10 deg 830 N, which
    was refused as 'the contraction dynamics do not settle')."""
    from neuroelbow.isometric import MVC_STATIC_RTOL, hold_lmtc_m
    from neuroelbow.kernels import static_force

    m = ne.Model(ne.ModelParams.from_dict({"plant": {"hold_angle_deg": hold_deg}}))
    lm = hold_lmtc_m(m.params, m.plant)
    assert abs(lm - m.params.muscle.l_mtc_ref_m) > 0.01  # far from the reference length: a real test
    run = ne.isometric(m, target_mvc=[5.0], trials=2, duration_s=1.0, discard_s=0.5, seed=1).run
    static = float(static_force(100.0, lm, m.params))
    assert abs(run["mvc_force_n"] - static) <= MVC_STATIC_RTOL * static
    assert abs(run["levels"][0]["mean_force_mvc_pct"] - 5.0) <= 5.0 * 0.05  # calibrated at that length


def test_the_targets_floor_before_the_run_is_the_held_lengths(monkeypatch):
    """At a hold angle of 10 deg the resting force is 0.417 %MVC of that length's MVC,
    at l_mtc_ref 0.508 %MVC.  The check before the run uses the held length: 0.40 %MVC
    is refused before any trial, 0.45 %MVC goes on to the MVC trials (at l_mtc_ref it
    was refused)."""
    import importlib

    I = importlib.import_module("neuroelbow.isometric")  # the module (ne.isometric is the API's function)

    class MvcTrials(Exception):
        pass

    def mvc_trials(*a, **k):
        raise MvcTrials

    monkeypatch.setattr(I, "measure_mvc", mvc_trials)
    m = ne.Model(ne.ModelParams.from_dict({"plant": {"hold_angle_deg": 10.0}}))
    with pytest.raises(ne.ParameterError, match=r"lies below the resting force 0\.417 %MVC"):
        ne.isometric(m, target_mvc=[0.40], trials=1, duration_s=0.5, discard_s=0.1)
    with pytest.raises(MvcTrials):
        ne.isometric(m, target_mvc=[0.45], trials=1, duration_s=0.5, discard_s=0.1)
