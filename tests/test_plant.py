"""The MJCF and the MuJoCo coupling."""

import ctypes
import math

import mujoco
import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow.plant import NAMES, MJCFError, Plant, default_mjcf_path

from conftest import keys_for


def test_mjcf_compiles_with_names_and_1ms_timestep(plant):
    m = plant.model
    assert m.opt.timestep == 0.001
    for kind, names in NAMES.items():
        for n in names:
            assert mujoco.mj_name2id(m, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), n) >= 0
    # every element is named
    for kind, count in (("BODY", m.nbody), ("JOINT", m.njnt), ("GEOM", m.ngeom), ("ACTUATOR", m.nu),
                        ("SENSOR", m.nsensor), ("EQUALITY", m.neq), ("SITE", m.nsite)):
        for i in range(1 if kind == "BODY" else 0, count):
            assert mujoco.mj_id2name(m, getattr(mujoco.mjtObj, f"mjOBJ_{kind}"), i), (kind, i)
    # anthropometry (docs/model.md#forearm): 1.6 kg, COM 0.17 m, 0.075 kg m^2 about the elbow
    b = m.body("forearm")
    assert b.mass[0] == pytest.approx(1.6)
    assert np.linalg.norm(b.ipos) == pytest.approx(0.17)
    assert plant.inertia_kg_m2 == pytest.approx(0.075, rel=1e-3)
    assert plant.moment_arms_m == (pytest.approx(0.04), pytest.approx(0.04))


def test_isometric_hold_and_torque(params, plant):
    """E = 50 for 3 s with the joint held: it stays within 1e-4 rad, and MuJoCo's
    joint-torque sensor and the constraint's holding torque both equal
    r (F_flexor - F_extensor) within 0.1 %."""
    res = engine.run(params, plant, keys_for(2), 3000, excitation=np.array([[50.0, 0.0]]))
    ang = res.channel("angle_rad")
    assert np.max(np.abs(ang - math.pi / 2)) < 1e-4
    r = plant.moment_arms_m[0]
    expect = r * (res.channel("flexor_force_n") - res.channel("extensor_force_n"))
    np.testing.assert_allclose(res.channel("joint_torque_nm"), expect, rtol=1e-3)
    k = slice(1000, None)  # the hold is a soft constraint: compare the statics
    np.testing.assert_allclose(res.channel("holding_torque_nm")[:, k].mean(1), expect[:, k].mean(1), rtol=1e-3)


def test_free_joint_positive_flexor_force_flexes(plant):
    d = mujoco.MjData(plant.model)
    d.qpos[0] = 1.0
    for _ in range(200):
        d.ctrl[:] = (100.0, 0.0)
        mujoco.mj_step(plant.model, d)
    assert d.qpos[0] > 1.0 + 0.1 and d.qvel[0] > 0
    d2 = mujoco.MjData(plant.model)
    d2.qpos[0] = 1.0
    for _ in range(200):
        d2.ctrl[:] = (0.0, 100.0)
        mujoco.mj_step(plant.model, d2)
    assert d2.qpos[0] < 1.0 - 0.1


def test_bad_mjcf_is_rejected(tmp_path):
    with pytest.raises(MJCFError, match="does not exist"):
        Plant.load(path=tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><joint name='x'/></body></worldbody></mujoco>")
    with pytest.raises(MJCFError):
        Plant.load(path=bad)
    text = default_mjcf_path().read_text().replace('name="flexor"', 'name="biceps"')
    renamed = tmp_path / "renamed.xml"
    renamed.write_text(text)
    with pytest.raises(MJCFError, match="actuator named 'flexor'"):
        Plant.load(path=renamed)


def test_trials_made_by_the_c_api_are_those_mujoco_mjdata_would_be(plant):
    """make_trials' mjData (mj_makeData, fields found by value in the struct) against
    mujoco.MjData (python=True): the address table points at the same fields with the
    same values, isometric or moving, and both step alike under the same controls."""
    sizes = {K.A_QPOS: plant.model.nq, K.A_QVEL: plant.model.nv, K.A_CTRL: plant.model.nu,
             K.A_QFRC_APPLIED: plant.model.nv, K.A_SENSOR: plant.model.nsensordata,
             K.A_QFRC_CONSTRAINT: plant.model.nv}

    def fields(trials, i):
        return {c: np.ctypeslib.as_array((ctypes.c_double * n).from_address(int(trials.addrs[i, c]))).copy()
                for c, n in sizes.items()}

    step = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(plant.mj_step_address)
    for kw in ({"isometric": True}, {"isometric": False, "theta0_rad": 1.0}):
        c, py = plant.make_trials(2, **kw), plant.make_trials(2, python=True, **kw)
        assert len(c.datas) == 2 and c.warnings[0].shape == (int(mujoco.mjtWarning.mjNWARNING), 2)
        for i in range(2):
            before = fields(c, i)
            assert all(np.array_equal(a, b) for a, b in zip(before.values(), fields(py, i).values()))
            for trials in (c, py):
                ctrl = np.ctypeslib.as_array((ctypes.c_double * 2).from_address(int(trials.addrs[i, K.A_CTRL])))
                ctrl[:] = (150.0, 20.0)
                for _ in range(50):
                    step(plant.model._address, int(trials.addrs[i, K.A_DATA]))
            after = fields(c, i), fields(py, i)
            assert all(np.array_equal(a, b) for a, b in zip(after[0].values(), after[1].values()))
            moved = abs(after[0][K.A_QPOS][0] - before[K.A_QPOS][0])
            assert (moved < 1e-3) == kw["isometric"], moved  # the hold constraint is on exactly when isometric
            assert not c.warnings[i][:, 1].any()
    # a warning MuJoCo counts in a C-made trial is read where check_warnings reads it
    c = plant.make_trials(1, isometric=False, theta0_rad=1.0)
    np.ctypeslib.as_array((ctypes.c_double * 2).from_address(int(c.addrs[0, K.A_CTRL])))[:] = (np.nan, 0.0)
    step(plant.model._address, int(c.addrs[0, K.A_DATA]))
    assert c.warnings[0][int(mujoco.mjtWarning.mjWARN_BADCTRL), 1] == 1
    with pytest.raises(engine.SimulationError, match="trial 0: MuJoCo warned mjWARN_BADCTRL"):
        engine.check_warnings(c.warnings, 0, 1, plant.dt, skip=np.zeros(1, bool))


def test_trials_are_mjdata_when_this_mujocos_struct_is_not_recognised(params, plant, monkeypatch):
    """make_trials finds its fields in a probe MjData's struct; if it cannot (another
    MuJoCo's layout), the trials are mujoco.MjData objects and the run is the same."""
    from neuroelbow import plant as P

    keys, e = keys_for(2), np.array([[20.0, 0.0], [40.0, 5.0]])
    ref = engine.run(params, plant, keys, 300, excitation=e)
    monkeypatch.setattr(P, "data_layout", lambda model: None)
    assert all(isinstance(d, mujoco.MjData) for d in plant.make_trials(2, isometric=True).datas)
    again = engine.run(params, plant, keys, 300, excitation=e)
    assert np.array_equal(ref.hist, again.hist)
