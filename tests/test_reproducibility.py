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


SWEEP6 = ["sweep", "--speeds", "5,10", "--resistances", "0,0.5,1", "--amplitude", "20", "--window", "1",
          "--trials", "2"]


def test_a_signal_held_by_an_inner_hold_reaches_the_outer_one():
    """The test below failed about one run in six: the study closed its (absent)
    cluster under a hold of its own (cluster.close) inside the study's and the sweep's,
    and a SIGTERM that landed there was noted by that inner hold and dropped (exit 0,
    nothing said).  An inner hold hands what came to the holder around it; one that is
    not inside another still keeps what came to itself."""
    from neuroelbow.cluster import HeldSignals, signals_held

    outer = HeldSignals().hold()
    try:
        with signals_held() as got:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.01)  # the handler runs at the next bytecode of the main thread
        assert got == [signal.SIGTERM]
        assert outer.got == [signal.SIGTERM]
    finally:
        outer.release()
    before = signal.getsignal(signal.SIGINT)
    with signals_held() as got:  # no outer hold: noted here, the previous handler untouched
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
    assert got == [signal.SIGINT] and signal.getsignal(signal.SIGINT) is before


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_sweep_interrupted_once_its_conditions_are_done_keeps_them_all(tmp_path, sig, status):
    """The sweep through the study engine (no --rrd): a signal the moment stderr says
    "6/6 conditions ... done" lost every condition (the summaries, tables and JSON were
    still to come: no file, "neuroelbow: interrupted").  Now the six are written, marked
    partial, and stderr has one line about the sweep (no study, no --resume).

    The signal must land while the conditions are summed up, ~0.1 s after that line on
    a quiet host: a loaded one let the whole command end first (exit 0, CI saw it).  So
    the command's summing-up waits for the file `go`, made once the signal is sent."""
    env = dict(os.environ, RERUN_ANALYTICS="false")
    (tmp_path / "static.toml").write_text('[controller]\nfeedforward = "static"\n')
    gated = ("import os, sys, time\n"
             "from neuroelbow import movement\n"
             "orig = movement.condition_measures\n"
             "def gated(*a, **k):\n"
             "    t0 = time.time()\n"
             "    while not os.path.exists('go') and time.time() - t0 < 300:\n"
             "        time.sleep(0.01)\n"
             "    return orig(*a, **k)\n"
             "movement.condition_measures = gated\n"
             "sys.argv[0] = 'neuroelbow'\n"
             "from neuroelbow.cli import main\n"
             "sys.exit(main())\n")
    proc = subprocess.Popen([sys.executable, "-c", gated, *SWEEP6, "--params", "static.toml",
                             "--json", "s.json"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline, seen = time.time() + 300, []
    while time.time() < deadline:
        line = proc.stderr.readline()
        seen.append(line)
        if "6/6 conditions" in line or not line:
            break
    assert "6/6 conditions" in seen[-1], "".join(seen)
    proc.send_signal(sig)
    time.sleep(0.2)  # delivered: a signal to a live process arrives at once; the gate only slows the next step
    (tmp_path / "go").write_text("")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == status, err
    d = json.loads((tmp_path / "s.json").read_text())
    assert d["partial"] is True and len(d["conditions"]) == 6
    name = "SIGINT" if sig == signal.SIGINT else "SIGTERM"
    assert err.splitlines() == [f"sweep: interrupted ({name}) after 6 of 6 condition(s) finished; keeping those, "
                                f"marked partial"], err
    assert not [f for f in os.listdir(tmp_path) if f.endswith((".tmp", ".probe"))]


@pytest.mark.parametrize("where, sig, status", [("neuroelbow.movement.condition_measures", signal.SIGINT, 130),
                                                ("neuroelbow.report.print_result", signal.SIGTERM, 143)],
                         ids=["summing-up", "printing"])
def test_sweep_signal_after_its_trials_ran_keeps_every_condition(tmp_path, monkeypatch, capsys, where, sig, status):
    """A real signal while the finished conditions are summed up (their measures and
    spectra) or printed: the result holds all of them, bit for bit those of the
    uninterrupted run, marked partial, and the exit status names the signal."""
    import importlib

    import neuroelbow as ne
    from neuroelbow.cli import main

    mod, name = where.rsplit(".", 1)
    mod = importlib.import_module(mod)
    orig, sent = getattr(mod, name), []

    def signalled(*a, **k):
        if not sent:
            sent.append(1)
            signal.raise_signal(sig)
        return orig(*a, **k)

    monkeypatch.setattr(mod, name, signalled)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main([*SWEEP6[:4], "0,1", *SWEEP6[5:], "--json", "s.json"]) == status
    err = capsys.readouterr().err
    assert sent
    lines = [x for x in err.splitlines() if " done, " not in x]  # all but the progress lines
    assert lines == [f"sweep: interrupted ({sig.name}) after 4 of 4 condition(s) finished; keeping those, "
                     f"marked partial"], err
    d = json.loads((tmp_path / "s.json").read_text())
    assert d["partial"] is True
    monkeypatch.setattr(mod, name, orig)
    whole = ne.sweep(speeds=[5, 10], resistances=[0, 1], amplitude_deg=20, window_s=1, trials=2)
    assert d["conditions"] == json.loads(json.dumps(whole.run["conditions"]))


def test_sweep_interrupted_before_any_condition_finished_writes_nothing(tmp_path, monkeypatch, capsys):
    """Ctrl-C during the sweep's one batch, before any condition finished: it wrote a
    JSON of "conditions": [] (which replay then refused with a puzzling message) and
    said "study: interrupted ...; --resume continues", which a sweep has not.  Now: one
    line about the sweep, no file; replay refuses such a result (from the Python API)
    in one line saying it holds no finished condition."""
    import neuroelbow as ne
    import neuroelbow.study as S
    from neuroelbow.cli import main

    def stopped(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(S, "run_chunk", stopped)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main([*SWEEP6[:4], "0,1", *SWEEP6[5:], "--json", "s.json"]) == 130
    r = capsys.readouterr()
    assert r.err.splitlines() == ["sweep: interrupted (SIGINT) before any of its 4 condition(s) finished; "
                                  "nothing is kept"], r.err
    assert not (tmp_path / "s.json").exists() and r.out == ""
    sw = ne.sweep(speeds=[10], resistances=[0], amplitude_deg=20, window_s=1, trials=2)
    assert sw.partial and sw.interrupted == "SIGINT" and sw.run["conditions"] == []
    with pytest.raises(ne.ParameterError, match="holds no finished condition"):
        ne.replay(sw.run)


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


def test_an_isometric_compare_json_replays_run_by_run(tmp_path, monkeypatch, capsys):
    """`isometric --compare A,B --json F` writes both runs; `replay F` replays each and
    compares every number (it was refused as 'no scenario/inputs/params'), and an edited
    number in one run is a difference named by its run."""
    from neuroelbow.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["isometric", "--excitation", "5", "--trials", "1", "--duration", "0.5", "--discard", "0.1",
                 "--compare", "paper,common-drive", "--json", "cmp.json"]) == 0
    capsys.readouterr()
    assert main(["replay", "cmp.json", "--json", "again.json"]) == 0
    assert "replay identical to cmp.json (2 runs; every number, bit for bit)" in capsys.readouterr().out
    again = json.loads((tmp_path / "again.json").read_text())
    old = json.loads((tmp_path / "cmp.json").read_text())
    assert sorted(again["runs"]) == sorted(old["runs"]) == ["common-drive", "paper"]
    old["runs"]["paper"]["mvc_force_n"] += 1e-9
    (tmp_path / "cmp.json").write_text(json.dumps(old))
    assert main(["replay", "cmp.json"]) == 1
    assert "replay DIFFERS from cmp.json in 1 value(s); first: runs['paper'].mvc_force_n: " in capsys.readouterr().out
