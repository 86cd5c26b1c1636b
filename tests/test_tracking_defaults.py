"""The feed-forward tracks at the default geometry too (docs/model.md#cocontraction-schedule).

Feedback off and no discharge noise (pool.isi_cv = 0): only the feed-forward moves the
arm, and a noise-free trial is the same whatever its seed, so one trial each.  The
criterion is the model's: mean speed over the 3 s window within 5 % of the target, final
angle within 2 deg.  At the default plan (40 -> 80 deg, load field) the earlier schedule
missed at 5 deg/s against 2 N m (-5.0 %): it summed the torque error as an impulse,
although the arm's lag is the error over the joint's damping (~5 N m s/rad at rest,
~2 at 5 deg/s), and it predicted each level's segment from that level's own run, not
from the run's state after a switch (up to 0.6 deg wrong).
"""

import dataclasses

import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow import movement as mv


def _open_loop(params):
    return dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0),
                               controller=dataclasses.replace(params.controller, feedback=False))


# the default geometry's plans that the old schedule came closest to missing (5 deg/s
# 2 N m missed, -5.0 %; 10 deg/s 2 N m -3.2 %), one against 4 N m and the slowest
# speed; the whole 3 x 3 grid is in the report (~2.5 min), these ~4 plans keep the test
# affordable
@pytest.mark.slow
@pytest.mark.parametrize("speed,level", [(5.0, 2.0), (10.0, 2.0), (5.0, 4.0), (2.0, 2.0)])
def test_default_plan_tracks_with_feedforward_alone(params, plant, speed, level):
    plan = mv.FlexionPlan(speed_deg_s=speed)  # the defaults: start 40, amplitude 40
    assert (plan.start_deg, plan.amplitude_deg) == (40.0, 40.0)
    r, per, _ = mv.run_flexion(_open_loop(params), plant, plan, mv.Field("load", level), trials=1, seed=0)
    t = per[0]
    assert t["mean_speed_deg_s"] == pytest.approx(speed, rel=0.05), t
    assert abs(t["final_angle_error_deg"]) < 2.0, t
    # the schedule's own account of the lag, in angle
    assert r["feedforward"]["angle_lag_max_deg"] < 1.0, r["feedforward"]


def test_muscle_damping_is_the_force_velocity_slope(params, plant):
    """kernels.run_muscles_along_damping gives the forces of run_muscles_along bit for
    bit, and its damping is the muscle's steady-state force change per m/s of l_mtc:
    three runs at a fixed excitation, the flexor shortening (the extensor lengthening)
    at 2 mm/s (~5 deg/s at the joint) and 2 +- 0.1 mm/s, all reaching the same lengths
    at the last step, differ there in force by the damping times the speed difference
    (a central difference, exact to O(dv^2); 3 % allows for the CE's history over the
    1.5 s, which the force-velocity slope at one state does not carry)."""
    quiet = _open_loop(params)
    lref = quiet.muscle.l_mtc_ref_m
    dt, n = 1e-3, 1500
    t = (np.arange(n) - (n - 1)) * dt  # 0 at the last step
    keys = np.zeros((1, 2, quiet.pool.n_units), np.uint64)

    def run(v, damping=False):
        lm = np.ascontiguousarray(np.stack([lref - v * t, lref + v * t], axis=1))
        vm = np.ascontiguousarray(np.tile([-v, v], (n, 1)))
        e = np.full((n, 2), 12.0)
        st, (rte, fmax, kse), mp = engine.build_state(quiet, keys, e[:1], lm[:1])
        mus = K.conform(K.MuscleIn(rte=rte, fmax=fmax, kse=kse, keys=keys, mp=mp, isi_cv=np.zeros(2),
                                   rate_mode=np.ones(2, np.uint8)))
        F = np.empty((n, 2))
        if not damping:
            K.run_muscles_along(dt, e, lm, vm, mus, st, F)
            return F
        D = np.empty((n, 2))
        K.run_muscles_along_damping(dt, e, lm, vm, mus, st, F, D)
        return F, D

    v, dv = 2e-3, 1e-4
    F, D = run(v, damping=True)
    np.testing.assert_array_equal(F, run(v))
    hi, lo = run(v + dv), run(v - dv)
    k = n - 1
    # the flexor shortens faster (less force), the extensor lengthens faster (more)
    slope = (hi[k] - lo[k]) / (2 * dv) * np.array([-1.0, 1.0])
    assert np.all(D[k] > 0)
    np.testing.assert_allclose(slope, D[k], rtol=0.03)
