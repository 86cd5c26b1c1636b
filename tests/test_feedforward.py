"""The dynamic feed-forward moves the arm by itself (docs/model.md#dynamic-feed-forward).

With feedback off and no discharge noise (pool.isi_cv = 0) the only thing that moves
the arm is the feed-forward: the excitations the internal model (the noise-free
muscles, force-velocity, tendon and activation dynamics included) needs to deliver the
plan's forces along the planned kinematics.  The criteria are the ones the model is
held to: the mean speed over the 3 s window within 5 % of the target and the final
angle within 2 deg.  The plan, 50 -> 120 deg, leaves 20 deg/s its 3 s window; at 30
deg the flexor works on the descending limb of its force-length relation and a loaded
arm with feedback off is statically unstable there (docs/model.md#dynamic-feed-forward).  2 deg/s is
the hard case: there the recruitment steps decide, and only the co-contraction
schedule (docs/model.md#cocontraction-schedule) meets the criterion.
"""

import dataclasses

import numpy as np
import pytest

from neuroelbow import movement as mv


def _open_loop(params, feedforward="dynamic"):
    return dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0),
                               controller=dataclasses.replace(params.controller, feedback=False,
                                                              feedforward=feedforward))


@pytest.mark.parametrize("speed", [pytest.param(2.0, marks=pytest.mark.slow), 20.0])  # 2 deg/s over 70 deg: the longest plans
@pytest.mark.parametrize("field", [mv.Field("load", 4.0), mv.Field("viscous", 4.0)], ids=["load", "viscous"])
def test_feedforward_alone_tracks_the_plan(params, plant, speed, field):
    plan = mv.FlexionPlan(start_deg=50, amplitude_deg=70, speed_deg_s=speed)
    r, per, _ = mv.run_flexion(_open_loop(params), plant, plan, field, trials=1, seed=0)
    t = per[0]
    assert t["mean_speed_deg_s"] == pytest.approx(speed, rel=0.05), t
    assert abs(t["final_angle_error_deg"]) < 2.0, t
    assert r["feedforward"]["model"] == "dynamic"
    assert r["feedforward"]["cocontraction_switches"] > 0, r["feedforward"]


def test_fixed_cocontraction_leaves_the_slowest_plan_behind(params, plant):
    """Without the schedule (controller.cocontraction_span_pct = 0, a fixed
    co-contraction) the 2 deg/s plan against no resistance misses the criterion: the
    learned forces sit on the recruitment steps, the internal model's torque errs by
    ~0.02 N m over the window, and the arm falls behind (measured -12.2 %).  The same
    plan with the schedule tracks within 1.5 % (the README's table)."""
    fixed = dataclasses.replace(params, controller=dataclasses.replace(params.controller, cocontraction_span_pct=0.0))
    plan = mv.FlexionPlan(start_deg=50, amplitude_deg=70, speed_deg_s=2.0)
    r, per, _ = mv.run_flexion(_open_loop(fixed), plant, plan, mv.Field("load", 0.0), trials=1, seed=0)
    assert per[0]["mean_speed_deg_s"] < 0.95 * 2.0, per[0]
    assert "cocontraction_switches" not in r["feedforward"]


def test_static_feedforward_alone_does_not_track(params, plant):
    """The same criterion fails for the static inverse E(l_mtc, F) (no force-velocity,
    no activation lead): the shortening flexor loses force and the arm stays behind."""
    plan = mv.FlexionPlan(start_deg=50, amplitude_deg=70, speed_deg_s=20.0)
    _, per, _ = mv.run_flexion(_open_loop(params, "static"), plant, plan, mv.Field("load", 4.0), trials=1, seed=0)
    assert per[0]["mean_speed_deg_s"] < 0.95 * 20.0, per[0]


def test_learning_cuts_the_static_inverse_force_error(params, plant):
    """The internal model run with the learned excitations gives the wanted forces
    much better than the static inverse E(l_mtc, F) (iteration 0 of the learning):
    the largest low-passed force error falls by more than half (measured 10.6 ->
    4.8 N at 10 deg/s against 4 N m).  What remains is where no excitation can help:
    a unit enters at its minimum rate, so the static force jumps at each recruitment
    threshold (0.4 N for the smallest unit, 4.6 N for the largest one recruited here)
    and a force inside a jump is held by no steady excitation; and the ramps'
    onsets, which the 5 Hz-limited learning rounds off."""
    plan, field = mv.FlexionPlan(start_deg=50, amplitude_deg=70, speed_deg_s=10.0), mv.Field("load", 4.0)
    theta, w, a = plan.sample(plant.dt)
    tau = plant.inertia_kg_m2 * a + plant.damping_nms * w - field.torque(w)
    _, _, mvc = mv.inverse_table(params, plant)
    cc = params.controller.cocontraction_pct_mvc / 100 * mvc
    r_f, r_e = plant.moment_arms_m
    f_need = np.stack([cc + np.maximum(tau, 0) / r_f, cc + np.maximum(-tau, 0) / r_e], axis=1)
    _, learned = mv.feedforward_excitation(params, plant, theta, w, f_need)
    _, static = mv.feedforward_excitation(params, plant, theta, w, f_need, iterations=0)
    assert learned["residual_force_error_n"] < 0.5 * static["residual_force_error_n"], (learned, static)


def test_the_q_filter_is_scipy_s_bit_for_bit():
    """The learning's zero-phase low-pass (feedforward.q_filter, zero_phase) stands in
    for scipy.signal.butter / sosfiltfilt so that a learning does not import
    scipy.signal: its numbers must be scipy's exactly (the learned plans depend on
    every bit), for the learning's own design and for another, on columns and on a
    vector, and scipy's refusal of a too-short input is kept."""
    from scipy import signal

    from neuroelbow import feedforward as ff

    sos, zi = ff.q_filter(ff.FF_CUTOFF_HZ, ff.FF_LEARN_DT_S)
    ref = signal.butter(2, ff.FF_CUTOFF_HZ, fs=1.0 / ff.FF_LEARN_DT_S, output="sos")
    assert np.array_equal(sos, ref) and np.array_equal(zi, signal.sosfilt_zi(ref))
    rng = np.random.default_rng(3)
    for design in ((sos, zi), ff.q_filter(12.0, 2e-3)):
        for x in (rng.normal(size=(5000, 2)).cumsum(axis=0), rng.normal(size=777), rng.normal(size=(16, 3))):
            got = ff.zero_phase(*design, x)
            assert np.array_equal(got, signal.sosfiltfilt(design[0], x, axis=0))
    # the comparison sees a difference: one sample changed changes the output
    x = rng.normal(size=(400, 2))
    y = x.copy()
    y[200, 1] += 1e-9
    assert not np.array_equal(ff.zero_phase(sos, zi, x), ff.zero_phase(sos, zi, y))
    with pytest.raises(ValueError, match="padlen"):
        ff.zero_phase(sos, zi, np.ones(9))
