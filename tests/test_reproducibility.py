"""Runs reproduce from their own output; outputs are written safely."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from neuroelbow.io import write_json_atomic


def cli(*args, cwd):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("args", [
    ["isometric", "--target-mvc", "5", "--trials", "2", "--duration", "1", "--discard", "0.5", "--seed", "4"],
    pytest.param(["flex", "--speed", "10", "--amplitude", "20", "--window", "1", "--trials", "2", "--resistance", "0.5",
                  "--seed", "3"], marks=pytest.mark.slow),
])
def test_replay_from_own_json_is_identical(tmp_path, args, capsys):
    """The run as a user starts it (a process of its own); its replay and the run with
    --params taking its JSON through the command line's main in this process (a replay
    in a fresh process from another directory: tests/test_trust.py)."""
    from neuroelbow.cli import main

    (tmp_path / "p.toml").write_text("[muscle]\ntau_act_s = 0.07\n[pool]\nisi_cv = 0.15\n")
    p = cli(*args, "--params", "p.toml", "--json", "run.json", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    d = json.loads((tmp_path / "run.json").read_text())
    assert d["params"]["muscle"]["tau_act_s"] == 0.07 and d["params"]["pool"]["isi_cv"] == 0.15
    assert isinstance(d["seed"], int) and d["version"]
    capsys.readouterr()
    assert main(["replay", str(tmp_path / "run.json"), "--json", str(tmp_path / "again.json")]) == 0
    assert "identical" in capsys.readouterr().out
    a = json.loads((tmp_path / "run.json").read_text())
    b = json.loads((tmp_path / "again.json").read_text())
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b
    # --params taking the result JSON applies the same parameters
    assert main([*args, "--params", str(tmp_path / "run.json"), "--json", str(tmp_path / "third.json")]) == 0
    c = json.loads((tmp_path / "third.json").read_text())
    c.pop("wall_time_s")
    assert c["params"] == a["params"] and c.get("results", c.get("levels")) == a.get("results", a.get("levels"))


def test_replay_detects_a_changed_number(tmp_path, capsys):
    """In this process (the command line's main): the run, a number changed by 1e-9 in
    its JSON, and the replay that must say so."""
    from neuroelbow.cli import main

    run = str(tmp_path / "run.json")
    assert main(["flex", "--speed", "10", "--amplitude", "20", "--window", "1", "--trials", "1", "--json", run]) == 0
    d = json.loads((tmp_path / "run.json").read_text())
    d["results"]["cv_speed_pct"]["mean"] += 1e-9
    (tmp_path / "run.json").write_text(json.dumps(d))
    capsys.readouterr()
    assert main(["replay", run]) == 1
    out = capsys.readouterr().out
    assert "DIFFERS" in out and "cv_speed_pct" in out


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_interrupted_sweep_keeps_finished_conditions(tmp_path, sig, status):
    """Ctrl-C and SIGTERM (a batch scheduler, `docker stop`) alike: the finished
    conditions are written marked partial, the recorded condition's .rrd is complete,
    no temporary file is left, and the exit status says which signal.  The static
    feed-forward: a sweep learns its plans together before its first condition, so the
    dynamic one would only add its learning (~11 s) before the signal.  The 7
    conditions after the first are the signal's margin: 8 trials each make it ~1.8 s
    (measured; ~1.5 s with the dynamic feed-forward and 2 trials, as it was)."""
    env = dict(os.environ, RERUN_ANALYTICS="false")
    (tmp_path / "static.toml").write_text('[controller]\nfeedforward = "static"\n')
    proc = subprocess.Popen([sys.executable, "-m", "neuroelbow.cli", "sweep", "--speeds", "10",
                             "--resistances", "0,0.5,1,2,4,8,16,32", "--amplitude", "20", "--window", "1", "--trials", "8",
                             "--params", "static.toml", "--json", "s.json", "--rrd", "s.rrd"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline:  # wait for the first finished condition
        line = proc.stderr.readline()
        if "conditions" in line and "done" in line:
            break
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == status, err
    d = json.loads((tmp_path / "s.json").read_text())
    assert d["partial"] is True
    assert 1 <= len(d["conditions"]) < 8
    assert (tmp_path / "s.rrd").read_bytes()[:4] == b"RRF2"  # the recorded (first) condition finished
    assert not [f for f in os.listdir(tmp_path) if f.endswith((".tmp", ".probe"))]


def test_json_written_atomically_and_never_with_nan(tmp_path, monkeypatch):
    target = tmp_path / "out.json"
    target.write_text('{"old": true}')
    with pytest.raises(ValueError, match="non-finite"):
        write_json_atomic(target, {"a": {"b": [1.0, float("nan")]}})
    assert json.loads(target.read_text()) == {"old": True}

    def boom(*a, **k):
        raise KeyboardInterrupt  # an interruption in the middle of writing

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        write_json_atomic(target, {"new": 1.0})
    assert json.loads(target.read_text()) == {"old": True}
    assert os.listdir(tmp_path) == ["out.json"]
