"""The Python API takes what NumPy users pass and
refuses the rest in one line before anything is simulated; messages name the
option the user gave, once, with compact numbers; `demo --out` follows the study's
policy for a non-empty directory; no command writes through a symlink that leads
out of its --out.

Nothing here simulates: the scenarios' runners are replaced by a sentinel that
raises, so "accepted" means "reached the run" and a refusal must come before it."""

import json
import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow import cli
from neuroelbow import scenarios as S
from neuroelbow import study as ST
from neuroelbow.io import OutputError
from neuroelbow.params import ParameterError
from neuroelbow.scenarios import IsometricResult

LONG = "x" * 5000  # longer than any system's PATH_MAX


class Reached(Exception):
    """The run was reached: everything before it accepted the inputs."""


@pytest.fixture
def no_sim(monkeypatch):
    """Every scenario's run (and the engine's, which a sweep's study engine runs on)
    raises Reached instead of simulating."""
    seen = {}

    def reached(name):
        def f(*a, **k):
            seen[name] = (a, k)
            raise Reached(name)
        return f

    monkeypatch.setattr(S, "run_isometric", reached("isometric"))
    monkeypatch.setattr(S, "run_flexion", reached("flexion"))
    monkeypatch.setattr(ne.engine, "run", reached("engine"))
    return seen


@pytest.fixture(scope="module")
def model():
    return ne.Model()


def one_line(e) -> str:
    msg = str(e.value)
    assert "\n" not in msg and msg, msg
    return msg


def refused(fn, match, exc=ParameterError) -> str:
    with pytest.raises(exc) as e:
        fn()
    msg = one_line(e)
    assert re.search(match, msg), msg
    return msg


# --- what NumPy users pass is accepted ----------------------------------------------
def test_numpy_scalars_in_a_model_params_dict_are_plain_values():
    m = ne.Model({"pool": {"n_units": np.int64(30)}, "muscle": {"lam": np.int64(3), "tau_act_s": np.float64(0.05)},
                  "controller": {"feedback": np.bool_(False)}})
    assert m.params.pool.n_units == 30 and type(m.params.pool.n_units) is int
    assert m.params.muscle.lam == 3.0 and type(m.params.muscle.lam) is float
    assert type(m.params.muscle.tau_act_s) is float
    assert m.params.controller.feedback is False
    json.dumps(m.params.to_dict())  # what results record


def test_numpy_bool_for_feedback_is_accepted(model, no_sim, monkeypatch):
    seen = {}

    def check(params, *a, **k):  # the last check before a flexion condition runs
        seen["params"] = params
        raise Reached("check")

    monkeypatch.setattr(S, "check_inputs", check)
    for v in (np.True_, np.False_):
        with pytest.raises(Reached):
            ne.flexion(model, feedback=v, trials=np.int64(1), seed=np.int64(0))
        assert seen["params"].controller.feedback is bool(v)
    with pytest.raises(Reached):
        ne.flexion(model, attribution=np.False_, impedance=np.False_, trials=1)


def test_a_0d_array_is_one_level(model, no_sim):
    with pytest.raises(Reached):
        ne.isometric(model, excitation=np.array(5), trials=1)
    assert list(no_sim["isometric"][1]["excitations"]) == [5.0]
    refused(lambda: ne.isometric(model, excitation=np.array([[5.0]]), trials=1), "1-D")


def test_numpy_int_for_detail_trial_is_accepted(model, no_sim):
    with pytest.raises(Reached):
        ne.isometric(model, excitation=[5], trials=2, detail_trial=np.int64(1))
    assert no_sim["isometric"][1]["detail_trial"] == 1
    refused(lambda: ne.isometric(model, excitation=[5], trials=2, detail_trial=True), "detail_trial=True is not an integer")


def test_the_largest_seed_is_accepted(model, no_sim):
    with pytest.raises(Reached):
        ne.isometric(model, excitation=[5], trials=1, seed=2 ** 63 - 1)


# --- the rest is refused, in one line, before anything runs --------------------------
@pytest.mark.parametrize("kw, match", [
    (dict(speeds="5,10"), "speeds_deg_s='5,10' must be a number or a list of numbers, not a string"),
    (dict(speeds="5"), "not a string"),
    (dict(resistances="0,1"), "resistances_nm='0,1' .*not a string"),
    (dict(speeds=[5], resistances=[0], record="20,0"), r"record='20,0' must be \(speed, resistance\)"),
    (dict(speeds=[5], resistances=[0], record=(20, 0)), r"record=\(20.0, 0.0\) must be .*one of the sweep"),
    (dict(conditions=[]), "conditions=.* must be a non-empty list of"),
    (dict(conditions=[(20,)]), r"conditions=\(20,\) must be \(speed, resistance\)"),
    (dict(conditions="5,0"), "conditions=.* must be a non-empty list"),
    (dict(speeds=[5], resistances=[0], conditions=[(10, 0)]), r"\(10.0, 0.0\) is not one of speeds x resistances"),
    (dict(seed=2 ** 64), r"seed=18446744073709551616 must be an integer in 0\.\.2\*\*63 - 1"),
])
def test_sweep_refuses_what_it_cannot_run(model, no_sim, kw, match):
    refused(lambda: ne.sweep(model, trials=1, **kw), match)
    assert not no_sim


def test_seed_beyond_64_bits_is_refused_up_front(model, no_sim):
    for run in (lambda s: ne.isometric(model, excitation=[5], trials=1, seed=s),
                lambda s: ne.flexion(model, trials=1, seed=s)):
        refused(lambda: run(2 ** 64), r"must be an integer in 0\.\.2\*\*63 - 1")
        refused(lambda: run(np.uint64(2 ** 63)), r"seed=9223372036854775808 must be an integer in")
    assert not no_sim


def test_seed_beyond_64_bits_on_the_command_line(capsys, no_sim):
    code = cli.main(["isometric", "--excitation", "5", "--seed", str(2 ** 64)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == ["neuroelbow: error: --seed 18446744073709551616 must be an integer in "
                                 "0..2**63 - 1"], err
    assert not no_sim


@pytest.mark.parametrize("args, kw, match", [
    ((5,), {}, "params=5 must be a ModelParams, a dict"),
    ((), dict(mjcf=5), r"mjcf=5 must be a file's path"),
    ((), dict(mjcf=""), "mjcf='' is an empty path"),
    (("",), {}, "params='' is empty"),
    ((LONG,), {}, r"params='x+\.\.\. is too long a path for this system \(5000 characters\)"),
    ((), dict(mjcf=LONG), r"mjcf='x+\.\.\. is too long a path"),
    ((), dict(mjcf_xml=5), "mjcf_xml=5 must be the MJCF's text"),
])
def test_model_refuses_what_is_not_a_model(args, kw, match):
    msg = refused(lambda: ne.Model(*args, **kw), match)
    assert len(msg) < 300, msg


def test_a_scenario_refuses_what_is_not_a_model(no_sim):
    refused(lambda: ne.isometric("paper", excitation=[5]), "model must be a neuroelbow.Model")


def test_load_params_and_replay_refuse_bad_paths():
    refused(lambda: ne.load_params(LONG), "too long a path")
    refused(lambda: ne.replay(LONG), "too long a path")
    refused(lambda: ne.replay(""), "empty path")
    refused(lambda: ne.replay(5), "must be a result JSON's path or its dict")


def test_run_study_refuses_a_dict_that_is_no_study(no_sim):
    refused(lambda: ne.run_study({}), "run_study: the study lacks scenario, .*load_study")
    refused(lambda: ne.run_study({"scenario": "flex", "trials": 2, "seed": 0}), "lacks settings")
    refused(lambda: ne.run_study(5), "study=5 must be a study file's path")
    assert not no_sim


def test_to_json_refuses_an_empty_or_overlong_path(model, tmp_path):
    r = IsometricResult(run={"scenario": "isometric"}, model=model)
    refused(lambda: r.to_json(""), "json '' is an empty path", OutputError)
    refused(lambda: r.to_json(str(tmp_path / LONG)), r"too long a path for this system", OutputError)
    refused(lambda: r.to_json(5), "must be a file's path", OutputError)
    assert not list(tmp_path.iterdir())


# --- messages ----------------------------------------------------------------------
def test_replay_of_a_study_directory_points_at_the_study_replay(tmp_path):
    (tmp_path / "study.json").write_text("{}")
    msg = refused(lambda: ne.replay(tmp_path), r"is a study's directory; replay a study with "
                                               r"neuroelbow\.replay_study\(.*neuroelbow replay ")
    assert hasattr(ne, "replay_study") and str(tmp_path) in msg
    plain = tmp_path / "plain"
    plain.mkdir()
    refused(lambda: ne.replay(plain), "is a directory, not a result JSON")


LONG_DIGITS = re.compile(r"\d{16}")


def test_messages_show_huge_numbers_compactly(model, no_sim):
    for run in (lambda: ne.flexion(model, resistance_nm=1e300, trials=1),
                lambda: ne.flexion(model, field="viscous", resistance_nm=1e300, trials=1),
                lambda: ne.isometric(model, excitation=[5], trials=1, duration_s=1e300),
                lambda: ne.isometric(model, excitation=[5], trials=10 ** 300),
                lambda: ne.isometric(model, excitation=[5], trials=1, seed=10 ** 300)):
        with pytest.raises((ParameterError, ne.ResourceError)) as e:
            run()
        msg = one_line(e)
        assert not LONG_DIGITS.search(msg) and len(msg) < 400, msg
    # a NumPy value is shown as the number it holds
    msg = refused(lambda: ne.Model({"pool": {"isi_cv": np.float64(0.9)}}), r"isi_cv=0.9 must be in \[0, 0.5\]")
    assert "np." not in msg


def run_cli(argv, capsys):
    code = cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


FLEX_STUDY = 'scenario = "flex"\ntrials = 1\nseed = 0\n[factors]\nspeed_deg_s = [10]\n'


@pytest.fixture
def study_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(FLEX_STUDY)
    return p


@pytest.mark.parametrize("cmd", ["study", "demo"])
def test_out_that_is_a_file_or_a_device_says_so(cmd, study_file, capsys, no_sim):
    head = ["study", str(study_file)] if cmd == "study" else ["demo"]
    code, err = run_cli([*head, "--out", str(study_file)], capsys)
    assert code == 2 and err == [f"neuroelbow: error: --out {str(study_file)!r} is a file, not a directory; give a "
                                 f"directory (new or empty)"], err
    if os.path.exists("/dev/null"):
        code, err = run_cli([*head, "--out", "/dev/null"], capsys)
        assert code == 2 and err == ["neuroelbow: error: --out '/dev/null' is a device, not a directory; give a "
                                     "directory (new or empty)"], err
    assert study_file.read_text() == FLEX_STUDY and not no_sim


def test_demo_names_its_files_once(tmp_path, capsys, no_sim):
    d = tmp_path / "demo_out"
    code, err = run_cli(["demo", "--out", str(d), "--rrd", str(d / "flex.json")], capsys)
    assert code == 2 and err == [f"neuroelbow: error: flex.json in --out {str(d)!r} and --rrd "
                                 f"{str(d / 'flex.json')!r} are the same file; give each output its own path"], err
    assert not d.exists(), "a refused demo leaves no --out directory behind"
    code, err = run_cli(["demo", "--out", str(d), "--rrd", str(tmp_path / "nowhere" / "x.rrd")], capsys)
    assert code == 2 and err == [f"neuroelbow: error: --rrd {str(tmp_path / 'nowhere' / 'x.rrd')!r}: directory "
                                 f"{str(tmp_path / 'nowhere')!r} does not exist"], err
    assert not d.exists(), "the recording is checked before --out is made"
    d.mkdir()
    iso = d / "isometric.json"
    iso.write_text("{}")
    os.chmod(iso, stat.S_IRUSR)
    try:
        code, err = run_cli(["demo", "--out", str(d), "--overwrite"], capsys)
    finally:
        os.chmod(iso, stat.S_IRUSR | stat.S_IWUSR)
    assert code == 2 and len(err) == 1 and err[0].count(str(d)) == 1, err
    assert err[0] == (f"neuroelbow: error: isometric.json in --out {str(d)!r} is read-only; refusing to replace it "
                      f"(chmod u+w it, or choose another path)")
    assert not no_sim


# --- demo's non-empty --out, symlinks out of --out ----------------------------------
def test_demo_refuses_a_non_empty_out_unless_told(tmp_path, capsys, no_sim):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("keep")
    code, err = run_cli(["demo", "--out", str(d)], capsys)
    assert code == 2 and err == [f"neuroelbow: error: --out {str(d)!r} exists and is not empty; give --overwrite "
                                 f"to replace the demo's outputs in it, or another directory"], err
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt"] and not no_sim
    with pytest.raises(Reached):  # told: it runs (here: reaches the run)
        cli.main(["demo", "--out", str(d), "--overwrite"])
    with pytest.raises(Reached):  # an empty directory needs no flag
        cli.main(["demo", "--out", str(tmp_path / "new")])


def test_demo_does_not_write_through_a_symlink_out_of_out(tmp_path, capsys, no_sim):
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text("precious")
    d = tmp_path / "demo"
    d.mkdir()
    (d / "isometric.json").symlink_to(elsewhere)
    code, err = run_cli(["demo", "--out", str(d), "--overwrite"], capsys)
    assert code == 2 and err == [f"neuroelbow: error: --out {str(d)!r}: 'isometric.json' is a symlink to "
                                 f"{str(elsewhere)!r}, outside --out; refusing to write through it (remove it, or "
                                 f"give another directory)"], err
    assert elsewhere.read_text() == "precious" and not no_sim


def test_a_symlink_inside_out_is_fine(tmp_path, no_sim):
    d = tmp_path / "demo"
    d.mkdir()
    (d / "old.json").write_text("{}")
    (d / "isometric.json").symlink_to(d / "old.json")  # stays inside --out
    with pytest.raises(Reached):
        cli.main(["demo", "--out", str(d), "--overwrite"])


def test_study_resume_does_not_write_through_a_symlink_out_of_out(tmp_path, study_file, capsys, no_sim):
    """The study recorded in --out is this one (its fingerprint), but its study.json
    is a symlink to a file elsewhere: the old resume wrote the new study.json there."""
    study = ne.load_study(study_file)
    elsewhere = tmp_path / "elsewhere.json"
    text = json.dumps({"neuroelbow_study": ST.STUDY_FORMAT, "fingerprint": ST.fingerprint(study),
                       "chunk_trials": 1, "status": "running"})
    elsewhere.write_text(text)
    d = tmp_path / "out"
    (d / "parts").mkdir(parents=True)
    (d / "study.json").symlink_to(elsewhere)
    code, err = run_cli(["study", str(study_file), "--out", str(d), "--resume"], capsys)
    assert code == 2 and err == [f"neuroelbow: error: --out {str(d)!r}: 'study.json' is a symlink to "
                                 f"{str(elsewhere)!r}, outside --out; refusing to write through it (remove it, or "
                                 f"give another directory)"], err
    assert elsewhere.read_text() == text and not no_sim
    # the same through the API, and for a symlinked directory below --out
    (d / "study.json").unlink()
    (d / "parts").rmdir()
    (d / "parts").symlink_to(tmp_path, target_is_directory=True)
    refused(lambda: ne.run_study(study, d, resume=True), r"'parts' is a symlink to .*outside --out", OutputError)
    assert not no_sim
