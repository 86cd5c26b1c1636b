"""The command line, end to end, in a subprocess like a user would run it."""

import json
import os
import subprocess
import sys

import pytest


def run_cli(*args, cwd):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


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
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, needle", [
    (["isometric", "--excitation", "5,,x"], "--excitation"),
    (["isometric", "--excitation", "-1"], "must be >= 0"),
    (["isometric", "--excitation", "nan"], "finite"),
    (["isometric", "--target-mvc", "0"], "--target-mvc"),
    (["isometric", "--target-mvc", "100"], "--target-mvc"),
    (["isometric", "--excitation", "5", "--trials", "0"], "--trials"),
    (["isometric", "--excitation", "5", "--duration", "-1"], "--duration"),
    (["isometric", "--excitation", "5", "--discard", "3"], "--discard"),
    (["isometric", "--excitation", "5", "--seed", "abc"], "--seed"),
    (["isometric", "--excitation", "5", "--json", "/no/such/dir/x.json"], "does not exist"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, args, needle):
    p = run_cli(*args, cwd=tmp_path)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert needle in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
