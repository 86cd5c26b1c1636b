"""The command line, end to end, in a subprocess like a user would run it."""

import json
import os
import subprocess
import sys

import pytest

from neuroelbow.kernels import static_force
from neuroelbow.params import ModelParams


def run_cli(*args, cwd):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


# one co-contraction level per plan (learned 9x faster than the default 9): the flexion
# tests here check the command line's files and their shapes, not the controller
QUICK_PARAMS = "[controller]\ncocontraction_span_pct = 0.0\n"


def quick_params(d):
    (d / "quick.toml").write_text(QUICK_PARAMS)
    return ("--params", "quick.toml")


def test_isometric_json_shape(tmp_path):
    p = run_cli("isometric", "--excitation", "5,20", "--trials", "3", "--duration", "1", "--discard",
                "0.5", "--json", "out.json", "--plot", "fig.png", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "%MVC" in p.stdout and "CV (%)" in p.stdout
    d = json.loads((tmp_path / "out.json").read_text())
    assert d["scenario"] == "isometric"
    assert isinstance(d["seed"], int) and d["trials"] == 3
    assert d["duration_s"] == 1.0 and d["discard_s"] == 0.5
    assert isinstance(d["mvc_force_n"], float)
    assert len(d["levels"]) == 2
    for lv in d["levels"]:
        assert isinstance(lv["excitation"], float) and lv["target_mvc_pct"] is None
        for k in ("mean_force_n", "sd_force_n", "cv_force_pct", "joint_torque_nm"):
            assert set(lv[k]) >= {"mean", "sd"} and all(isinstance(v, float) for v in lv[k].values())
        assert isinstance(lv["mean_force_mvc_pct"], float)
        # values, against independent facts: %MVC is the mean over the MVC; MuJoCo's
        # joint torque is r (F_flexor - F_extensor) with the extensor at its resting
        # force (E = 0: static, noise-free, so exact to the solver's 1e-12); the CV's
        # mean exceeds SD/mean of the means only by the within-trial spread (> 0)
        assert lv["mean_force_mvc_pct"] == pytest.approx(100 * lv["mean_force_n"]["mean"] / d["mvc_force_n"],
                                                         rel=1e-12)
        rest = float(static_force(0.0, 0.312, ModelParams()))
        assert lv["joint_torque_nm"]["mean"] == pytest.approx(0.04 * (lv["mean_force_n"]["mean"] - rest), rel=1e-6)
        assert lv["cv_force_pct"]["mean"] == pytest.approx(
            100 * lv["sd_force_n"]["mean"] / lv["mean_force_n"]["mean"], rel=0.05)  # 3 trials, SDs within 5 %
        assert 0 < lv["mean_force_n"]["sd"] < 0.05 * lv["mean_force_n"]["mean"]
    assert d["levels"][1]["mean_force_n"]["mean"] > d["levels"][0]["mean_force_n"]["mean"] > rest
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, needle", [
    (["isometric", "--excitation", "5,,x"], "--excitation"),
    (["isometric", "--excitation", "-1"], "must be in [0, 100]"),
    (["isometric", "--excitation", "nan"], "finite"),
    (["isometric", "--target-mvc", "0"], "--target-mvc"),
    (["isometric", "--target-mvc", "100"], "--target-mvc"),
    (["isometric", "--excitation", "5", "--trials", "0"], "--trials"),
    (["isometric", "--excitation", "5", "--duration", "-1"], "--duration"),
    (["isometric", "--excitation", "5", "--discard", "3"], "--discard"),
    (["isometric", "--excitation", "5", "--seed", "abc"], "--seed"),
    (["isometric", "--excitation", "5", "--json", "/no/such/dir/x.json"], "does not exist"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, args, needle, monkeypatch, capsys):
    """Through the command line's main in this process (the same code a user's process
    runs; the first case also as a process of its own: the test below)."""
    code, err = main_in(tmp_path, args, monkeypatch, capsys)
    assert code == 2
    assert "Traceback" not in err
    assert needle in err
    assert len(err.strip().splitlines()) == 1, err


def main_in(cwd, args, monkeypatch, capsys):
    """(exit status, stderr) of neuroelbow.cli.main(args) run in cwd, in this process."""
    from neuroelbow.cli import main

    monkeypatch.chdir(cwd)
    capsys.readouterr()
    try:
        code = main(list(args))
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def test_a_bad_input_is_one_line_exit_2_in_a_process_of_its_own(tmp_path):
    p = run_cli("isometric", "--excitation", "5,,x", cwd=tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--excitation" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


FLEX_KEYS = {"cv_speed_pct", "mean_speed_deg_s", "speed_peaks_per_s", "sparc", "ldlj",
             "final_angle_error_deg", "mean_flexor_force_n", "mean_flexor_mvc_pct"}


@pytest.mark.slow
def test_flex_and_sweep_json_shape(tmp_path, monkeypatch, capsys):
    """Through the command line's main in this process (the JSON is what is checked;
    the commands as processes of their own: test_isometric_json_shape, tests/test_trust.py)."""
    q = quick_params(tmp_path)
    code, err = main_in(tmp_path, ["flex", "--speed", "10", "--amplitude", "20", "--window", "1", "--trials", "2",
                                   "--json", "f.json", *q], monkeypatch, capsys)
    assert code == 0, err
    d = json.loads((tmp_path / "f.json").read_text())
    assert d["scenario"] == "flex" and d["trials"] == 2 and d["speed_deg_s"] == 10.0
    for k in ("seed", "amplitude_deg", "resistance_nm", "field", "feedback", "per_trial"):
        assert k in d
    assert set(d["results"]) >= FLEX_KEYS
    # every per-trial measure is summarised as {mean, sd}; the speed bands per band, and the
    # condition's own spectra and variance split are not per-trial means (tests/test_question_measures.py)
    from neuroelbow.movement import MEASURE_KEYS

    assert all(set(d["results"][k]) == {"mean", "sd"} for k in MEASURE_KEYS)
    assert all(set(v) == {"mean", "sd"} for v in d["results"]["speed_band_power_pct"].values())
    assert set(d["results"]) == set(MEASURE_KEYS) | {"speed_band_power_pct", "spectra", "speed_variance"}
    assert len(d["per_trial"]) == 2
    # each summary is the mean and sample SD of the per-trial values (statistics, not numpy)
    import statistics

    for k in FLEX_KEYS:
        xs = [t[k] for t in d["per_trial"]]
        assert d["results"][k]["mean"] == pytest.approx(statistics.fmean(xs), rel=1e-12, abs=1e-12)
        assert d["results"][k]["sd"] == pytest.approx(statistics.stdev(xs), rel=1e-9, abs=1e-12)
    for t in d["per_trial"]:  # %MVC against the noise-free static MVC (E = 100 at l_mtc_ref)
        mvc = float(static_force(100.0, 0.312, ModelParams()))
        assert t["mean_flexor_mvc_pct"] == pytest.approx(100 * t["mean_flexor_force_n"] / mvc, rel=1e-12)
        assert 0.5 * 10 < t["mean_speed_deg_s"] < 1.5 * 10
    code, err = main_in(tmp_path, ["sweep", "--speeds", "10", "--resistances", "0,1", "--amplitude", "20", "--window",
                                   "1", "--trials", "2", "--json", "s.json", "--plot", "s.png", *q], monkeypatch, capsys)
    assert code == 0, err
    assert "left" in err  # progress with time left
    d = json.loads((tmp_path / "s.json").read_text())
    assert d["scenario"] == "sweep" and len(d["conditions"]) == 2
    for c in d["conditions"]:
        assert {"speed_deg_s", "resistance_nm", "results"} <= set(c) and set(c["results"]) >= FLEX_KEYS
    assert (tmp_path / "s.png").stat().st_size > 1000


def test_sweep_condition_labels_carry_the_fields_unit(tmp_path, monkeypatch, capsys):
    """The terminal's condition labels (progress lines on stderr, the measure lines under
    the table) gave the level without its unit ("10 deg/s, 0.5: ..."); it is the field's."""
    from neuroelbow.cli import main

    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["sweep", "--speeds", "10", "--resistances", "0.5", "--field", "viscous", "--amplitude", "20",
                 "--window", "1", "--trials", "1"]) == 0
    r = capsys.readouterr()
    assert "1/1 conditions (10 deg/s, 0.5 N m s/rad) done" in r.err, r.err
    assert "  10 deg/s, 0.5 N m s/rad: SD of speed" in r.out, r.out


def test_sweep_time_left_is_never_negative():
    """The progress line's time left: a sweep whose conditions were counted past its
    total (a repeated speed, refused now) printed "~-1 s left"; rounding would print "-0"."""
    from neuroelbow.scenarios import time_left

    assert time_left(3.0, 10.0, 5.0) == "0"
    assert time_left(3.0, 10.000000000000002, 10.0) == "0"
    assert time_left(4.0, 2.0, 5.0) == "6" and time_left(1.0, 0.0, 5.0) == "0"


@pytest.mark.parametrize("args, needle", [
    (["flex", "--speed", "0"], "--speed"),
    (["flex", "--speed", "5", "--start", "120", "--amplitude", "40"], "joint range"),
    (["flex", "--field", "spring"], "--field"),
    (["sweep", "--speeds", ""], "--speeds"),
])
def test_bad_flex_input_is_one_line_exit_2(tmp_path, args, needle, monkeypatch, capsys):
    code, err = main_in(tmp_path, args, monkeypatch, capsys)
    assert code == 2 and "Traceback" not in err and needle in err
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
def test_rrd_flags_write_verified_recordings(tmp_path, monkeypatch, capsys):
    """--rrd on isometric, flex and sweep writes a recording that rerun's own verifier
    accepts (the runs through the command line's main in this process, in tmp_path;
    the verifier is rerun's own program)."""
    from neuroelbow.cli import main
    from neuroelbow.viz.record import rerun_executable

    monkeypatch.chdir(tmp_path)

    runs = {
        "iso.rrd": ["isometric", "--excitation", "10", "--trials", "2", "--duration", "0.5", "--discard", "0.1",
                    "--trial", "1", "--detail", "summary"],
        "flex.rrd": ["flex", "--speed", "10", "--amplitude", "20", "--window", "1", "--trials", "1"],
        "sweep.rrd": ["sweep", "--speeds", "10", "--resistances", "0,1", "--amplitude", "20", "--window", "1", "--trials", "1",
                      "--rrd-condition", "10,1"],
    }
    q = quick_params(tmp_path)
    for name, args in runs.items():
        capsys.readouterr()
        assert main([*args, "--rrd", name, *(q if args[0] != "isometric" else ())]) == 0
        assert f"wrote {name}" in capsys.readouterr().out
        v = subprocess.run([str(rerun_executable()), "rrd", "verify", name], cwd=tmp_path, capture_output=True,
                           text=True, env=dict(os.environ, RERUN_ANALYTICS="false"), timeout=300)
        assert v.returncode == 0, v.stdout + v.stderr
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]
    assert main(["flex", "--trial", "5", "--trials", "2", "--rrd", "x.rrd"]) == 2
    err = capsys.readouterr().err
    assert "--trial 5 must be in [0, 2) (the run's trials)" in err and "-1" not in err


def test_help_states_the_defaults_the_code_uses(capsys):
    """What --help says a default is, the code uses: the study's chunk size (its trials
    per core, study_spec.TRIALS_PER_CORE) and the recorded trial (--trial; per level
    only where there are levels)."""
    from neuroelbow.cli import build_parser
    from neuroelbow.study_spec import TRIALS_PER_CORE

    parser = build_parser()
    helps = {}
    for name in ("study", "isometric", "flex"):
        with pytest.raises(SystemExit):
            parser.parse_args([name, "--help"])
        helps[name] = " ".join(capsys.readouterr().out.split())
    assert f"trials per chunk (default: {TRIALS_PER_CORE} per core, memory" in helps["study"]
    assert "which trial to record, counted over all levels (default 0)" in helps["isometric"]
    assert "which trial to record (default 0)" in helps["flex"] and "levels" not in helps["flex"].split("--trial")[-1]


def test_a_reader_that_goes_away_leaves_the_files_written(tmp_path):
    """`neuroelbow isometric ... --json F | head -1`: the pipe to the terminal's reader
    breaks at the first print, and the run still writes its --json (exit 0, no
    "Broken pipe" error and no traceback)."""
    cmd = [sys.executable, "-c", "import sys; from neuroelbow.cli import main; sys.exit(main())", "isometric",
           "--excitation", "5", "--trials", "1", "--duration", "0.2", "--discard", "0", "--json", "one.json"]
    with subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          env=dict(os.environ, RERUN_ANALYTICS="false")) as p:
        p.stdout.close()  # the reader is gone before the command prints anything
        err = p.stderr.read()
        assert p.wait(timeout=300) == 0, err
    assert "Broken pipe" not in err and "Traceback" not in err, err
    assert json.loads((tmp_path / "one.json").read_text())["scenario"] == "isometric"
