"""The rerun recording layer (viz/record.py, neuroelbow.viz.record): recordings read back with rerun's own tools.

Every check reads the .rrd through rerun-sdk (``rerun rrd verify`` and
``rerun.chunk.RrdReader``), never by grepping bytes.
"""

import math
import os
import subprocess
import sys
import time
import warnings

import mujoco
import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow.movement import FlexionPlan, inverse_table

from rerun.chunk import RrdReader

from neuroelbow.viz import record, viewer

ENV = dict(os.environ, RERUN_ANALYTICS="false")


# --- reading recordings back ------------------------------------------------------------

def verify(path):
    """`rerun rrd verify` (footers checked too) on a file: its exit status and output."""
    p = subprocess.run([str(record.rerun_executable()), "rrd", "verify", str(path)], env=ENV,
                       capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout + p.stderr


def entity_paths(path):
    return set(RrdReader(path).store().schema().entity_paths())


def column(path, entity, component):
    """(sim_time in s, values) of one component of one entity, over all its temporal chunks,
    sorted by time; values is a list of per-row lists."""
    times, vals = [], []
    for ch in RrdReader(path).store().stream().filter(content=entity, is_static=False):
        if ch.entity_path != entity:
            continue
        rb = ch.to_record_batch()
        if component not in rb.schema.names:
            continue
        t = rb.column(rb.schema.names.index(record.TIMELINE)).cast("int64").to_numpy()
        times.append(t)
        vals += rb.column(rb.schema.names.index(component)).to_pylist()
    if not times:
        raise KeyError(f"{entity} has no temporal {component}")
    t = np.concatenate(times)
    order = np.argsort(t, kind="stable")
    return t[order] * 1e-9, [vals[i] for i in order]


def static_value(path, entity, component):
    for ch in RrdReader(path).store().stream().filter(content=entity, is_static=True):
        rb = ch.to_record_batch()
        if ch.entity_path == entity and component in rb.schema.names:
            return rb.column(rb.schema.names.index(component)).to_pylist()[0]
    raise KeyError(f"{entity} has no static {component}")


def properties(path, name):
    for ch in RrdReader(path).store().stream().filter(content=f"/__properties/{name}"):
        d = ch.to_record_batch().to_pydict()
        return {k: v[0] for k, v in d.items() if not k.startswith("rerun.")}
    raise KeyError(name)


BASE = {
    "/world", "/world/upper_arm", "/world/upper_arm/forearm", "/world/upper_arm/upper_arm_geom",
    "/world/upper_arm/forearm/forearm_geom", "/world/upper_arm/forearm/hand_geom",
    "/world/upper_arm/forearm/hand_tip", "/world/muscles/flexor", "/world/muscles/extensor",
    "/kinematics/angle_deg/measured", "/kinematics/speed_deg_s/raw", "/kinematics/speed_deg_s/filtered",
    "/kinematics/torque_nm/joint", "/kinematics/torque_nm/resistive",
    "/scenario/info",
} | {f"/muscles/{m}/{q}" for m in ("flexor", "extensor") for q in ("force_n", "excitation", "mvc_pct")}
UNITS = {f"/muscles/{m}/units/{q}" for m in ("flexor", "extensor") for q in ("active_state", "force_n")}
PLAN = {"/kinematics/angle_deg/planned", "/kinematics/speed_deg_s/planned", "/world/planned_forearm"}


# --- runs (short) -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def iso_run(model):
    iso = ne.isometric(model, excitation=[5, 20], trials=2, duration_s=1, discard_s=0.5, seed=0, detail_trial=0)
    return iso.run, iso.raw


@pytest.fixture(scope="module")
def flex_run(model):
    fx = ne.flexion(model, speed_deg_s=10, amplitude_deg=20, field=ne.Field("load", 1.0), trials=2, seed=0, window_s=1.0,
                    detail_trial=0)
    return fx.plan, fx.run, fx.raw


@pytest.fixture(scope="module")
def iso_rrd(iso_run, plant, tmp_path_factory):
    out, res = iso_run
    path = tmp_path_factory.mktemp("iso") / "iso.rrd"
    assert record.write_recording(path, scenario="isometric", res=res, trial=0, plant=plant,
                                  mvc_force_n=out["mvc_force_n"], info=out) == path
    return path


@pytest.fixture(scope="module")
def flex_rrd(flex_run, params, plant, tmp_path_factory):
    plan, info, res = flex_run
    path = tmp_path_factory.mktemp("flex") / "flex.rrd"
    record.write_recording(path, scenario="flex", res=res, trial=0, plant=plant,
                           mvc_force_n=inverse_table(params, plant)[2], info=info, plan=plan)
    return path


# --- the recordings -----------------------------------------------------------------------

def test_isometric_recording_verifies_and_holds_the_layout(iso_rrd, iso_run):
    out, res = iso_run
    rc, msg = verify(iso_rrd)
    assert rc == 0, msg
    paths = entity_paths(iso_rrd)
    missing = (BASE | UNITS | {"/kinematics/torque_nm/holding"}) - paths
    assert not missing, missing
    assert not (PLAN & paths)  # no plan given
    spikes = {p for p in paths if p.startswith("/muscles/flexor/units/spikes/")}
    assert spikes and all(p.rsplit("/", 1)[1].startswith("u") for p in spikes)
    # a blueprint travels in the file, with the views asked for
    r = RrdReader(iso_rrd)
    assert len(r.recordings()) == 1 and len(r.blueprints()) == 1
    origins = set()
    for ch in r.store(store=r.blueprints()[0]).stream():
        rb = ch.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            for v in rb.column(rb.schema.names.index("ViewBlueprint:space_origin")).to_pylist():
                origins |= {"/" + o.lstrip("/") for o in (v if isinstance(v, list) else [v])}
    assert {"/world", "/muscles/flexor/units/spikes", "/kinematics/angle_deg", "/muscles"} <= origins, origins
    # 1 kHz plots on sim_time: sample k at k ms; values as the run has them
    nsteps = res.hist.shape[2]
    t, v = column(iso_rrd, "/muscles/flexor/force_n", "Scalars:scalars")
    assert t.size == nsteps and np.allclose(t, np.arange(nsteps) * res.dt, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(np.array(v)[:, 0], res.channel("flexor_force_n")[0])
    _, pct = column(iso_rrd, "/muscles/flexor/mvc_pct", "Scalars:scalars")
    np.testing.assert_allclose(np.array(pct)[:, 0], 100 * res.channel("flexor_force_n")[0] / out["mvc_force_n"])
    # the 3D view is downsampled to ~60 Hz
    t3, _ = column(iso_rrd, "/world/upper_arm/forearm", "Transform3D:quaternion")
    assert abs(1.0 / np.median(np.diff(t3)) - record.VIEW_RATE_HZ) < 3.0
    assert t3[0] == 0.0 and abs(t3[-1] - (nsteps - 1) * res.dt) < 1e-9
    # per unit: 60 series of q and tendon force; the raster holds the run's discharges
    tq, q = column(iso_rrd, "/muscles/flexor/units/active_state", "Scalars:scalars")
    ku = np.arange(0, nsteps, record.UNIT_DECIMATION)
    assert len(q) == ku.size and all(len(row) == 60 for row in q)
    np.testing.assert_allclose(tq, ku * res.dt, atol=1e-9)
    np.testing.assert_array_equal(np.array(q), res.detail["active_state"][ku, 0, :])
    u = int(np.argmax(res.detail["spikes"][:, 0, :].sum(axis=0)))
    ts, vals = column(iso_rrd, f"/muscles/flexor/units/spikes/u{u:02d}", "Scalars:scalars")
    np.testing.assert_allclose(ts, np.flatnonzero(res.detail["spikes"][:, 0, u]) * res.dt, atol=1e-9)
    assert {row[0] for row in vals} == {float(u)}
    # parameters and results: text and recording properties
    info = properties(iso_rrd, "info")
    assert info["mvc_force_n"] == [pytest.approx(out["mvc_force_n"])]
    assert info["levels.1.excitation"] == [20.0]
    run = properties(iso_rrd, "run")
    assert run["scenario"] == ["isometric"] and run["trial"] == [0.0] and run["detail"] == ["full"]
    text = static_value(iso_rrd, "/scenario/info", "TextDocument:text")[0]
    assert "mvc_force_n" in text and "isometric" in text


def test_flex_recording_verifies_and_holds_the_layout(flex_rrd, flex_run):
    plan, _, res = flex_run
    rc, msg = verify(flex_rrd)
    assert rc == 0, msg
    paths = entity_paths(flex_rrd)
    missing = (BASE | UNITS | PLAN) - paths
    assert not missing, missing
    assert "/kinematics/torque_nm/holding" not in paths  # the joint moves
    theta, omega, _ = plan.sample(res.dt)
    t, v = column(flex_rrd, "/kinematics/angle_deg/planned", "Scalars:scalars")
    np.testing.assert_allclose(np.array(v)[:, 0], np.degrees(theta[:res.hist.shape[2]]))
    _, v = column(flex_rrd, "/kinematics/speed_deg_s/planned", "Scalars:scalars")
    np.testing.assert_allclose(np.array(v)[:, 0], np.degrees(omega[:res.hist.shape[2]]))
    _, raw = column(flex_rrd, "/kinematics/speed_deg_s/raw", "Scalars:scalars")
    _, filt = column(flex_rrd, "/kinematics/speed_deg_s/filtered", "Scalars:scalars")
    raw, filt = np.array(raw)[:, 0], np.array(filt)[:, 0]
    np.testing.assert_allclose(raw, np.degrees(res.channel("velocity_rad_s")[0]))
    assert np.std(np.diff(filt)) < np.std(np.diff(raw))  # low-passed
    # the muscle lines change colour with force
    _, cols = column(flex_rrd, "/world/muscles/flexor", "LineStrips3D:colors")
    assert len({c[0] for c in cols}) > 1


def test_summary_and_other_trials_have_no_units(flex_run, params, plant, tmp_path):
    plan, info, res = flex_run
    mvc = inverse_table(params, plant)[2]
    a = record.write_recording(tmp_path / "summary.rrd", scenario="flex", res=res, trial=0, plant=plant,
                               mvc_force_n=mvc, info=info, plan=plan, detail="summary")
    b = record.write_recording(tmp_path / "trial1.rrd", scenario="flex", res=res, trial=1, plant=plant,
                               mvc_force_n=mvc, info=info, plan=plan, detail="full")  # detail is of trial 0
    for p in (a, b):
        assert verify(p)[0] == 0
        paths = entity_paths(p)
        assert not any("/units/" in x for x in paths)
        assert (BASE | PLAN) <= paths
    assert properties(b, "run")["unit_detail_logged"] == [False]
    # trial 1's own data, not trial 0's
    _, v = column(b, "/muscles/flexor/force_n", "Scalars:scalars")
    np.testing.assert_array_equal(np.array(v)[:, 0], res.channel("flexor_force_n")[1])


def test_write_is_atomic_and_checks_its_arguments(iso_run, plant, tmp_path):
    out, res = iso_run
    kw = dict(scenario="isometric", res=res, trial=0, plant=plant, mvc_force_n=out["mvc_force_n"], info=out)
    dest = tmp_path / "x.rrd"
    dest.write_bytes(b"old")
    record.write_recording(dest, **kw, detail="summary")
    assert verify(dest)[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.rrd"]  # no temporary left beside it
    with pytest.raises(FileNotFoundError, match="no_such_dir"):
        record.write_recording(tmp_path / "no_such_dir" / "y.rrd", **kw)
    with pytest.raises(ValueError, match="trial"):
        record.write_recording(tmp_path / "y.rrd", **{**kw, "trial": res.hist.shape[0]})
    with pytest.raises(ValueError, match="detail"):
        record.write_recording(tmp_path / "y.rrd", **kw, detail="everything")
    with pytest.raises(ValueError, match="spawn"):
        record.write_recording(None, **kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.rrd"]


def test_core_does_not_import_rerun():
    code = ("import sys; import neuroelbow, neuroelbow.engine, neuroelbow.isometric, neuroelbow.movement, "
            "neuroelbow.cli; bad = sorted(m for m in sys.modules if m == 'rerun' or m.startswith('rerun.') "
            "or m.startswith('rerun_')); print(bad); sys.exit(1 if bad else 0)")
    p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr


def test_spawn_streams_to_a_viewer(iso_run, plant, tmp_path, monkeypatch):
    """spawn=True streams the same recording and blueprint over gRPC.  No display here, so
    instead of a native viewer a headless rerun gRPC server (the shipped binary) receives
    it and saves what it gets."""
    import socket

    out, res = iso_run
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    got = tmp_path / "received.rrd"
    server = subprocess.Popen([str(record.rerun_executable()), "--bind", "127.0.0.1", "--serve-grpc", "--port",
                               str(port), "--save", str(got)], env=ENV, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 60
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < t_end, "the gRPC server did not start"
            time.sleep(0.1)
        # the viewer layer's hook for what spawn=True streams to (viewer.spawn_viewer)
        monkeypatch.setattr(viewer, "spawn_viewer", lambda rec: f"rerun+http://127.0.0.1:{port}/proxy")
        assert record.write_recording(None, scenario="isometric", res=res, trial=0, plant=plant,
                                      mvc_force_n=out["mvc_force_n"], info=out, detail="summary",
                                      spawn=True) is None
        size, t_end = -1, time.monotonic() + 30
        while time.monotonic() < t_end:  # until the server has written all it received
            time.sleep(0.5)
            if got.is_file() and got.stat().st_size == size:
                break
            size = got.stat().st_size if got.is_file() else -1
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    with warnings.catch_warnings():  # the server's --save file, stopped by a signal, has no footer
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        r = RrdReader(got)
        assert len(r.recordings()) == 1 and len(r.blueprints()) == 1
        paths = {ch.entity_path for ch in r.stream()}
    assert BASE <= paths, BASE - paths


# --- geometry -------------------------------------------------------------------------------

def test_forearm_end_is_the_hinge_rotation(plant):
    """record's kinematics (MuJoCo's) against plain geometry: the packaged forearm turns
    about z through the origin, so at angle theta the hand_tip is R_z(theta) applied to
    where it is at theta = 0, the forearm's quaternion is the rotation by theta about z,
    and the upper arm does not move."""
    m = plant.model
    j, fa, ua, tip_site = m.joint("elbow"), m.body("forearm"), m.body("upper_arm"), m.site("hand_tip")
    # the geometry the check relies on, read from the model: the elbow hinge is z through
    # the origin, the bodies sit at the origin unrotated, hand_tip is on the forearm's +y axis
    np.testing.assert_array_equal(j.axis, [0, 0, 1])
    np.testing.assert_array_equal(j.pos, 0)
    assert m.qpos0[j.qposadr[0]] == 0 and tip_site.bodyid[0] == fa.id and fa.parentid[0] == ua.id
    for body in (ua, fa):
        np.testing.assert_array_equal(body.pos, 0)
        np.testing.assert_array_equal(body.quat, [1, 0, 0, 0])
    length = float(tip_site.pos[1])
    assert tip_site.pos[0] == tip_site.pos[2] == 0 and length > 0.3
    th = np.radians([0.0, 37.0, 90.0, 140.0, 145.0, -20.0])
    c, s = np.cos(th), np.sin(th)
    rz = np.zeros((th.size, 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0

    tip = record.site_position(m, "hand_tip", th)
    assert tip.shape == (th.size, 3) and record.site_position(m, "hand_tip", th[1]).shape == (1, 3)
    np.testing.assert_allclose(tip[0], [0.0, length, 0.0], atol=1e-12)
    np.testing.assert_allclose(tip, rz @ tip[0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(tip, axis=1), length, atol=1e-12)

    poses = record.body_poses(m, th)
    p, q = poses["forearm"]
    assert p.shape == (th.size, 3) and q.shape == (th.size, 4)
    np.testing.assert_allclose(p, 0, atol=1e-12)
    want = np.stack([0 * th, 0 * th, np.sin(th / 2), np.cos(th / 2)], axis=1)  # x y z w
    np.testing.assert_allclose(np.abs(np.sum(q * want, axis=1)), 1.0, atol=1e-12)
    for body in ("world", "upper_arm"):
        p, q = poses[body]
        np.testing.assert_array_equal(p, np.zeros((th.size, 3)))
        np.testing.assert_array_equal(q, np.tile([0.0, 0.0, 0.0, 1.0], (th.size, 1)))


def _row(v):
    """One recorded value as an array: rows come back as [x, ...] or [[x, ...]]."""
    return np.array(v[0] if isinstance(v[0], list) else v, float)


def _mat(q_xyzw):
    """Rotation matrix of a recorded quaternion (Rerun's x y z w)."""
    q = np.asarray(q_xyzw, float)
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, np.r_[q[3], q[:3]])
    return out.reshape(3, 3)


def test_recorded_forearm_matches_mujoco(flex_rrd, plant):
    """What the recording draws equals MuJoCo (mj_forward) at the angles recorded at each
    3D frame's time: the upper arm's static Transform3D is the MJCF body's pose; the
    forearm's Transform3D at every frame is MuJoCo's pose of the forearm in the upper
    arm's frame; the recorded hand_tip point drawn through both is MuJoCo's site_xpos;
    and the planned forearm runs from MuJoCo's elbow anchor to its hand_tip at the
    planned angle."""
    m = plant.model
    ub, fb, site = m.body("upper_arm").id, m.body("forearm").id, m.site("hand_tip").id
    t3, trans = column(flex_rrd, "/world/upper_arm/forearm", "Transform3D:translation")
    _, quat = column(flex_rrd, "/world/upper_arm/forearm", "Transform3D:quaternion")
    ta, ang = column(flex_rrd, "/kinematics/angle_deg/measured", "Scalars:scalars")
    tl, strips = column(flex_rrd, "/world/planned_forearm", "LineStrips3D:strips")
    tp, planned = column(flex_rrd, "/kinematics/angle_deg/planned", "Scalars:scalars")
    tip_local = np.array(static_value(flex_rrd, "/world/upper_arm/forearm/hand_tip", "Points3D:positions")[0])
    np.testing.assert_allclose(tip_local, m.site("hand_tip").pos)
    ua_p = np.array(static_value(flex_rrd, "/world/upper_arm", "Transform3D:translation")[0])
    ua_r = _mat(static_value(flex_rrd, "/world/upper_arm", "Transform3D:quaternion")[0])
    np.testing.assert_allclose(ua_p, m.body("upper_arm").pos)
    np.testing.assert_allclose(ua_r, _mat(np.r_[m.body("upper_arm").quat[1:], m.body("upper_arm").quat[0]]),
                               atol=1e-7)
    k, kp = np.searchsorted(ta, t3), np.searchsorted(tp, tl)
    assert np.allclose(ta[k], t3) and np.allclose(tp[kp], tl) and len(t3) > 100
    angles = np.radians(np.array([ang[i][0] for i in k]))
    planned = np.radians(np.array([planned[i][0] for i in kp]))
    assert np.ptp(angles) > math.radians(10) and np.ptp(planned) > math.radians(10)  # the arm moved
    d = mujoco.MjData(m)
    for f in range(len(t3)):  # every 3D frame
        d.qpos[0] = angles[f]
        mujoco.mj_forward(m, d)
        ru, rf = d.xmat[ub].reshape(3, 3), d.xmat[fb].reshape(3, 3)
        p, r = _row(trans[f]), _mat(_row(quat[f]))
        np.testing.assert_allclose(p, ru.T @ (d.xpos[fb] - d.xpos[ub]), atol=1e-6)  # float32 storage
        np.testing.assert_allclose(r, ru.T @ rf, atol=1e-6)
        np.testing.assert_allclose(ua_p + ua_r @ (p + r @ tip_local), d.site_xpos[site], atol=1e-6)
    for f in range(len(tl)):
        d.qpos[0] = planned[f]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(np.array(strips[f][0]), [d.xanchor[0], d.site_xpos[site]], atol=1e-6)


# --- opening recordings -------------------------------------------------------------------------

def test_open_recording_errors_name_the_path(tmp_path):
    missing = tmp_path / "nope.rrd"
    with pytest.raises(FileNotFoundError, match="nope.rrd"):
        record.open_recording(missing)
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"this is not a recording at all")
    with pytest.raises(FileNotFoundError, match="junk.rrd.*not a .*Rerun recording"):
        record.open_recording(junk)
    with pytest.raises(FileNotFoundError, match="is not a file"):
        record.open_recording(tmp_path)


def test_open_recording_runs_the_shipped_viewer(iso_rrd, monkeypatch):
    calls = []

    class FakePopen:
        def __init__(self, cmd, **kw):
            calls.append(cmd)

        def wait(self):
            return 0

    monkeypatch.setattr(viewer.subprocess, "Popen", FakePopen)
    monkeypatch.setenv("DISPLAY", ":0")  # the native viewer needs one (web=True: tests/test_view.py)
    record.open_recording(iso_rrd)
    exe = record.rerun_executable()
    assert exe.is_file()
    assert calls == [[str(exe), "--bind", "127.0.0.1", "--port", "0", str(iso_rrd)]]


# --- cost -----------------------------------------------------------------------------------------

def test_a_20s_flexion_at_full_detail_records_and_verifies(model, plant, tmp_path):
    """A 20 s flexion (20 000 steps, 2 x 60 units) written at full detail is a recording
    rerun verifies.  Its cost against the simulation's is `neuroelbow bench` item (g),
    measured, not asserted here.  The static feed-forward: the recording's size and
    layout do not depend on the plan, whose learning would be most of this test's time."""
    static = model.replace(controller={"feedforward": "static"})
    fx = ne.flexion(static, start_deg=30, amplitude_deg=90, speed_deg_s=90 / 17.5, field=ne.Field("load", 1.0),
                    trials=1, seed=0, detail_trial=0)  # 20.0 s
    assert fx.raw.hist.shape[2] == 20_001  # the steps and the start
    path = tmp_path / "flex20.rrd"
    record.write_recording(path, scenario="flex", res=fx.raw, trial=0, plant=plant,
                           mvc_force_n=inverse_table(static.params, plant)[2], info={"results": fx.results},
                           plan=fx.plan)
    assert verify(path)[0] == 0
