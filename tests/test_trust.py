"""Trustworthy runs: outputs never destroy data, impossible inputs are refused (the
one-line cases are in test_errors.py), the same trial always draws the same noise,
the JSON carries what a replay needs, and the engine turns MuJoCo's silent
failures into errors."""

import ctypes
import glob
import json
import multiprocessing
import os
import resource
import shutil
import signal
import stat
import subprocess
import sys
import threading

import mujoco
import numba
import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow import reference
from neuroelbow.io import OutputError, Terminated, check_output, write_json_atomic
from neuroelbow.params import PlantParams
from neuroelbow.plant import Plant, default_mjcf_path, find_mj_step_address, warning_counters

QUICK_ISO = dict(trials=2, duration_s=0.3, discard_s=0.1, seed=0)


def cli(*args, cwd, env=None, **kw):
    env = dict(os.environ if env is None else env, RERUN_ANALYTICS="false")
    return subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600, **kw)


# --- 1-4: outputs ------------------------------------------------------------------------------
def test_symlink_target_is_written_through(tmp_path):
    real = tmp_path / "real.json"
    real.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_json_atomic(link, {"a": 1.0})
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert json.loads(real.read_text()) == {"a": 1.0}
    assert sorted(os.listdir(tmp_path)) == ["link.json", "real.json"]


def test_read_only_and_device_targets_are_refused(tmp_path):
    ro = tmp_path / "keep.json"
    ro.write_text("{}")
    ro.chmod(0o444)
    with pytest.raises(OutputError, match="read-only"):
        check_output(ro, "--json")
    with pytest.raises(OutputError, match="not a regular file"):
        check_output("/dev/null", "--json")  # a device; a write would silently vanish
    assert ro.read_text() == "{}"


def test_unwritable_directory_named_as_given(tmp_path):
    with pytest.raises(OutputError) as e:
        check_output("/proc/out.json", "--json")
    assert "'/proc/out.json'" in str(e.value) and ".tmp" not in str(e.value)


@pytest.fixture
def umask022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def test_new_files_follow_the_umask_and_overwrites_keep_their_mode(tmp_path, umask022, model):
    from neuroelbow.viz.plots import plot_fig3
    from neuroelbow.viz.record import write_recording

    iso = ne.isometric(model, excitation=[5.0], detail_trial=0, **QUICK_ISO)
    paths = {"json": tmp_path / "r.json", "png": tmp_path / "r.png", "rrd": tmp_path / "r.rrd"}

    def write_all():
        iso.to_json(paths["json"])
        plot_fig3(iso.run, paths["png"])
        write_recording(paths["rrd"], scenario="isometric", res=iso.raw, trial=0, plant=model.plant,
                        mvc_force_n=iso.mvc_force_n, info=iso.run, detail="summary")

    write_all()
    for p in paths.values():
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p  # 0666 less the umask, as any program's
    for p in paths.values():
        p.chmod(0o600)
    write_all()
    for p in paths.values():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p  # overwriting keeps the file's mode
    assert not [f for f in os.listdir(tmp_path) if f.endswith((".tmp", ".probe"))]


# --- 5: SIGTERM like Ctrl-C (the sweep's case: test_reproducibility) ------------------------------
def test_interrupted_recording_leaves_no_temporary_file(tmp_path, model, monkeypatch):
    import rerun as rr

    iso = ne.isometric(model, excitation=[5.0], detail_trial=0, **QUICK_ISO)
    target = tmp_path / "r.rrd"
    sent = []

    def boom(self, *a, **k):
        sent.append(1)
        raise Terminated()  # SIGTERM arriving in the middle of logging: its first columns

    monkeypatch.setattr(rr.RecordingStream, "send_columns", boom)
    with pytest.raises(Terminated):
        iso.record(target, detail="summary")
    assert sent and os.listdir(tmp_path) == []


# --- 6: recording and output errors become one line --------------------------------------------
def _file_size_limit(n):
    def f():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, like a full disk
        resource.setrlimit(resource.RLIMIT_FSIZE, (n, n))
    return f


@pytest.mark.parametrize("args, limit, needle", [
    (["flex", "--speed", "10", "--amplitude", "20", "--window", "1", "--trials", "1", "--rrd", "x.rrd"], 300_000,
     "cannot write --rrd 'x.rrd'"),
    (["isometric", "--excitation", "5", "--trials", "1", "--duration", "0.2", "--discard", "0", "--json",
      "x.json"], 1000, "cannot write --json 'x.json'"),
])
def test_a_full_disk_is_one_line_naming_the_file(tmp_path, args, limit, needle):
    p = cli(*args, cwd=tmp_path, preexec_fn=_file_size_limit(limit))
    assert p.returncode == 2, p.stderr
    errors = [ln for ln in p.stderr.splitlines() if "error" in ln.lower()]
    assert len(errors) == 1 and needle in errors[0], p.stderr  # rerun's own log lines are off
    assert "Traceback" not in p.stderr
    assert not [f for f in os.listdir(tmp_path) if f.endswith((".tmp", ".probe"))]
    assert not (tmp_path / args[-1]).exists()


def test_non_finite_result_is_one_line(tmp_path, monkeypatch, capsys):
    from neuroelbow import cli as C
    from neuroelbow import measures

    monkeypatch.setattr(measures, "cv_pct", lambda x: float("nan"))
    rc = C.main(["flex", "--speed", "10", "--amplitude", "20", "--window", "1", "--trials", "1", "--json", str(tmp_path / "f.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("neuroelbow: error: refusing to write a non-finite number")
    assert not (tmp_path / "f.json").exists()


# --- 9: the joint range's round-off -------------------------------------------------------------
def test_range_read_with_round_off_accepts_its_own_end(model):
    lo, hi = model.plant.range_rad
    assert np.degrees(hi) < 145.0  # the MJCF's 2.5307274 rad reads back as 144.99999... deg
    ne.movement.FlexionPlan(start_deg=105, amplitude_deg=40, speed_deg_s=10).validate(model.plant)
    Plant.load(PlantParams(hold_angle_deg=145.0, theta_ref_deg=145.0))
    with pytest.raises(ne.ParameterError, match="leaves the joint range"):
        ne.movement.FlexionPlan(start_deg=105, amplitude_deg=40.01, speed_deg_s=10).validate(model.plant)


# --- 10: calibration -----------------------------------------------------------------------------
def test_calibration_reports_convergence(model):
    run = ne.isometric(model, target_mvc=[5.0], trials=2, duration_s=1.0, discard_s=0.5).run
    cal = run["calibration"]
    assert cal["converged"] is True and 1 <= cal["iterations"] <= 40 and cal["max_error_pct"] <= 1.0
    assert abs(run["levels"][0]["mean_force_mvc_pct"] - 5.0) <= 0.05  # 1 % of the target
    assert ne.isometric(model, excitation=[5.0], **QUICK_ISO).run["calibration"] is None


def test_calibration_that_cannot_converge_fails(model):
    one = model.replace(pool={"n_units": 1})  # one unit: the force jumps from rest to ~30 %MVC at E = 75
    with pytest.raises(ne.CalibrationError, match="did not converge: the force jumps across the target"):
        ne.isometric(one, target_mvc=[5.0], trials=2, duration_s=1.0, discard_s=0.5)


# --- 11: one trial -------------------------------------------------------------------------------
def test_sd_across_one_trial_is_null(model):
    iso = ne.isometric(model, excitation=[5.0, 20.0], trials=1, duration_s=0.3, discard_s=0.1)
    for lv in iso.run["levels"]:
        for k in ("mean_force_n", "sd_force_n", "cv_force_pct"):
            assert lv[k]["sd"] is None and np.isfinite(lv[k]["mean"])
    assert json.loads(json.dumps(iso.run))["levels"][0]["cv_force_pct"]["sd"] is None  # null in JSON
    two = ne.isometric(model, excitation=[5.0], trials=2, duration_s=0.3, discard_s=0.1)
    per = [r["cv_force_pct"] for r in two.per_trial]
    assert two.run["levels"][0]["cv_force_pct"]["sd"] == pytest.approx(np.std(per, ddof=1), rel=1e-12)


# --- 13: replay -----------------------------------------------------------------------------------
def test_replay_partial_sweep_and_version_note(tmp_path, model, monkeypatch, capsys):
    """The replay through the command line's main in this process (a replay in a fresh
    process: test_json_records_the_mjcf_and_replays_from_anywhere)."""
    from neuroelbow.cli import main

    sw = ne.sweep(model, speeds=[10.0, 20.0], resistances=[0.5], amplitude_deg=30, trials=1, seed=3, window_s=1.0)
    d = json.loads(json.dumps(sw.run))
    d["partial"] = True  # as an interrupted sweep writes it: the finished conditions only
    d["conditions"] = d["conditions"][:1]
    d["version"] = "0.0.1"
    (tmp_path / "p.json").write_text(json.dumps(d))
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["replay", "p.json", "--json", "again.json"]) == 0
    r = capsys.readouterr()
    assert "identical" in r.out
    assert "written by neuroelbow 0.0.1" in r.err and "partial sweep: replayed its 1 finished" in r.err
    again = json.loads((tmp_path / "again.json").read_text())
    assert len(again["conditions"]) == 1 and again["conditions"][0] == d["conditions"][0]


# --- 14, 15: noise keyed by trial, disjoint draw ranges -------------------------------------------
def test_a_level_alone_equals_the_same_level_in_a_list(model):
    alone = ne.isometric(model, excitation=[20.0], trials=4, duration_s=0.5, discard_s=0.1)
    among = ne.isometric(model, excitation=[5.0, 20.0, 40.0], trials=4, duration_s=0.5, discard_s=0.1)
    assert alone.run["levels"][0] == among.run["levels"][1]
    assert alone.mvc_force_n == among.mvc_force_n


def test_trial_j_shares_its_noise_across_conditions_but_not_with_the_mvc_stream():
    lv = engine.trial_keys(0, engine.STREAM_LEVELS, [0, 1, 0], 2, 60)
    mvc = engine.trial_keys(0, engine.STREAM_MVC, [0], 2, 60)
    assert np.array_equal(lv[0], lv[2]) and not np.array_equal(lv[0], lv[1])
    assert not np.intersect1d(lv.ravel(), mvc.ravel()).size


def test_a_flexion_equals_the_same_cell_of_any_sweep(model):
    kw = dict(amplitude_deg=30, trials=2, seed=5, window_s=1.0)
    fx = ne.flexion(model, speed_deg_s=10, field=ne.Field("viscous", 0.5), **kw)
    sw = ne.sweep(model, speeds=[20.0, 10.0], resistances=[0.0, 0.5], field="viscous", **kw)
    cell = next(c for c in sw.run["conditions"] if (c["speed_deg_s"], c["resistance_nm"]) == (10.0, 0.5))
    assert cell["results"] == fx.run["results"]


def test_draw_kinds_use_disjoint_index_ranges():
    """ISI normals use draw indices 2c and 2c + 1 for counters c < 2**61, so all of
    [0, 2**62); phases use IDX_PHASE + c = [2**62, 2**63).  Before, a phase at
    counter 7 was the second uniform of normal 3."""
    top_normal = 2 * (2 ** 61 - 1) + 1
    assert top_normal < int(K.IDX_PHASE) and int(K.IDX_PHASE) + 2 ** 61 <= 2 ** 63
    key = np.uint64(0xDEADBEEF12345)
    u = numba.njit(lambda k, c: K.uniform01(k, c))
    ph = numba.njit(lambda k, c: K.phase_uniform(k, c))
    assert ph(key, np.uint64(7)) != u(key, np.uint64(7))  # the old collision
    assert ph(key, np.uint64(7)) == u(key, np.uint64(int(K.IDX_PHASE) + 7))
    assert reference.phase_uniform(key, np.uint64(7)) == ph(key, np.uint64(7))
    # and in a run: phases drawn at recruitment differ from every normal of the same unit
    normals = {u(key, np.uint64(i)) for i in range(64)}
    assert not normals & {ph(key, np.uint64(c)) for c in range(32)}


# --- 16: the MJCF's content -----------------------------------------------------------------------
@pytest.mark.slow
def test_json_records_the_mjcf_and_replays_from_anywhere(tmp_path, model, monkeypatch, capsys):
    """The run and the replay beside a changed arm.xml through the command line's main
    in this process (in its directory); the replay from another directory, where
    arm.xml is not, in a fresh process."""
    from neuroelbow.cli import main

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    shutil.copy(default_mjcf_path(), a / "arm.xml")
    monkeypatch.chdir(a)
    assert main(["flex", "--speed", "10", "--amplitude", "20", "--window", "1", "--trials", "1", "--mjcf", "arm.xml",
                 "--json", "r.json"]) == 0
    d = json.loads((a / "r.json").read_text())
    assert d["mjcf"]["path"] == "arm.xml" and d["mjcf"]["xml"] == default_mjcf_path().read_text()
    r = cli("replay", str(a / "r.json"), cwd=b)  # arm.xml is not there
    assert r.returncode == 0 and "identical" in r.stdout, r.stdout + r.stderr
    assert "is not here; replaying with its recorded content" in r.stderr
    (a / "arm.xml").write_text((a / "arm.xml").read_text().replace('damping="0.1"', 'damping="0.2"'))
    capsys.readouterr()
    assert main(["replay", "r.json"]) == 0
    assert "has changed since the run" in capsys.readouterr().err


# --- 17: one source of truth ----------------------------------------------------------------------
def test_plant_and_params_cannot_disagree(model):
    other = Plant.load(PlantParams(hold_angle_deg=60.0))
    keys = engine.trial_keys(0, 0, [0], 2, 60)
    with pytest.raises(ValueError, match="the plant was loaded with"):
        engine.run(model.params, other, keys, 10, excitation=np.array([[5.0, 0.0]]))


def test_the_controller_comes_from_the_parameters(model):
    said = []
    kw = dict(speed_deg_s=10, amplitude_deg=20, trials=1, seed=1, window_s=1.0, log=said.append)
    static = ne.flexion(model.replace(controller={"feedback": False, "feedforward": "static"}), **kw)
    # the static feed-forward alone does not move the arm at 10 deg/s: its CV is null, said in one line
    assert static.run["results"]["cv_speed_pct"]["mean"] is None and len(said) == 1 and "did not track" in said[0]
    assert "at 10 deg/s (load 0 N m) did not track" in said[0], said  # the level in its field's unit
    assert static.run["feedforward"]["model"] == "static"
    off = ne.flexion(model.replace(controller={"feedback": False}), **kw)
    assert off.run["feedback"] is False and off.run["feedforward"]["model"] == "dynamic"
    assert off.run["results"]["cv_speed_pct"]["mean"] is not None and len(said) == 1  # the dynamic one moves it
    assert off.run["results"] == ne.flexion(model, feedback=False, **kw).run["results"]
    assert off.run["results"] != ne.flexion(model, **kw).run["results"]


# --- 18: MuJoCo's warnings and resets -------------------------------------------------------------
def test_mujoco_reset_on_bad_acceleration_is_an_error(tmp_path):
    """A forearm of 1 mg and 1e-12 kg m^2: a muscle's torque gives an acceleration
    beyond MuJoCo's limit (1e10), MuJoCo warns BADQACC and resets the joint to 0."""
    xml = default_mjcf_path().read_text()
    tiny = xml.replace('mass="1.6" diaginertia="0.02876 0.0016 0.02876"',
                       'mass="1e-6" diaginertia="1e-12 1e-12 1e-12"').replace('pos="0 0.17 0" mass', 'pos="0 0 0" mass')
    assert 'mass="1e-6"' in tiny
    p = tmp_path / "tiny.xml"
    p.write_text(tiny)
    m = ne.Model(mjcf=p)
    keys = engine.trial_keys(0, engine.STREAM_FLEX, [0, 1], 2, 60)
    mv, n, _ = ne.movement.build_inputs(m.params, m.plant, ne.movement.FlexionPlan(speed_deg_s=10, amplitude_deg=20),
                                        ne.Field())
    # the first step starts near equilibrium (the feed-forward's first excitations), so the
    # acceleration blows up within the first hold (0.5 s): at 1 ms with the earlier
    # schedule, at 90 ms since the schedule also chooses its first level (each level from
    # its own equilibrium), which starts the arm closer to rest; either way an error
    # naming the trial, the time and the reset
    with pytest.raises(engine.SimulationError,
                       match=r"trial 0 stopped at t = 0\.[0-4]\d\d s with MuJoCo resetting the joint"):
        engine.run(m.params, m.plant, keys, n, movement=mv)


def test_any_mujoco_warning_stops_the_run(model):
    d, d2 = mujoco.MjData(model.plant.model), mujoco.MjData(model.plant.model)
    d2.warning[int(mujoco.mjtWarning.mjWARN_BADCTRL)].number = 1
    counters = [warning_counters(x) for x in (d, d2)]  # read as the loop's trials are
    with pytest.raises(engine.SimulationError, match="trial 1: MuJoCo warned mjWARN_BADCTRL"):
        engine.check_warnings(counters, 0, 1000, 0.001, skip=np.zeros(2, bool))
    engine.check_warnings(counters, 0, 1000, 0.001, skip=np.array([False, True]))  # stopped trials: own cause


# --- 19: mj_step's address ------------------------------------------------------------------------
def test_mj_step_address_without_globbing_the_library(monkeypatch):
    """Found through the mujoco package's own extension module; the library file is
    looked up here only to cross-check on this platform."""
    import ctypes.util

    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    monkeypatch.setattr(glob, "glob", lambda *a, **k: pytest.fail("globbed for the library"))
    addr = find_mj_step_address()
    monkeypatch.undo()
    libs = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
    if libs:
        assert addr == ctypes.cast(ctypes.CDLL(libs[0]).mj_step, ctypes.c_void_p).value


# --- 20: fork- and thread-safe threading ----------------------------------------------------------
def _child_run(q):
    m = ne.Model()
    keys = engine.trial_keys(0, 0, [0, 1], 2, 60)
    r = engine.run(m.params, m.plant, keys, 50, excitation=np.array([[5.0, 0.0]] * 2))
    q.put(float(r.hist.sum()))


def test_a_process_that_forks_after_a_run_does_not_hang(model):
    keys = engine.trial_keys(0, 0, [0, 1], 2, 60)
    here = engine.run(model.params, model.plant, keys, 50, excitation=np.array([[5.0, 0.0]] * 2))
    assert numba.threading_layer() in ("workqueue", "tbb")  # not GNU OpenMP, which aborts forked children
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_run, args=(q,))
    p.start()
    p.join(120)
    if p.is_alive():
        p.kill()
        pytest.fail("the forked child hung")
    assert p.exitcode == 0
    assert q.get(timeout=5) == float(here.hist.sum())


def test_runs_from_several_threads_take_turns(model):
    kw = dict(excitation=[5.0, 20.0], trials=2, duration_s=0.3, discard_s=0.1)
    want = ne.isometric(model, **kw).run["levels"]
    got, errs = [], []

    def work():
        try:
            got.append(ne.isometric(model, **kw).run["levels"])
        except Exception as e:  # noqa: BLE001 - reported below
            errs.append(e)

    ts = [threading.Thread(target=work) for _ in range(3)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(300)
    assert not errs and got == [want] * 3


def test_long_flexions_print_progress(model, monkeypatch, capsys):
    """progress=True (what the CLI passes): in a log (stderr not a terminal) plain
    lines with the fraction simulated and the time left; every 30 s, here every chunk."""
    from neuroelbow.progress import Progress

    monkeypatch.setattr(Progress, "PLAIN_EVERY_S", 0.0)
    ne.flexion(model, speed_deg_s=10, amplitude_deg=40, trials=1, progress=True)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "s simulated" in ln]
    assert len(lines) >= 3 and all("flex 10 deg/s:" in ln and "s left" in ln for ln in lines)
