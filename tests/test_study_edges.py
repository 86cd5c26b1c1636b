"""The study engine: a study never says "complete" without everything it
owes, a resume trusts nothing by name, resources are bounded before anything runs,
and damaged files are one line naming the file.

The studies here are small isometric ones (0.4 s trials) wherever the scenario does
not matter, so the file stays cheap; comparisons are exact (the trials are keyed by
seed, stream and trial, so a re-run gives the same numbers bit for bit)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import neuroelbow as ne
from neuroelbow import study as S
from neuroelbow.cli import main

ISO = {"scenario": "isometric", "trials": 2, "seed": 1, "duration_s": 0.4, "discard_s": 0.1,
       "factors": {"excitation": [10.0, 40.0]}, "record": {"excitation": 40.0, "trial": 1}}
# the recorded trial (condition 1, trial 1) and its file
REC = "condition-0001-trial-0001.parquet"
ISO_TOML = """scenario = "isometric"
trials = 2
seed = 1
duration_s = 0.4
discard_s = 0.1
record = { excitation = 40, trial = 1 }
[factors]
excitation = [10, 40]
"""
# the flexion study of test_study (8 conditions x 2 trials), recording condition 2's trial 0
FLEX_TOML = """scenario = "flex"
trials = 2
seed = 3
window_s = 1.0
record = { speed_deg_s = 20, resistance_nm = 1, field = "load", trial = 0 }
[factors]
speed_deg_s = [20, 25]
resistance_nm = [0.5, 1]
field = ["load", "viscous"]
[params]
# one co-contraction level per plan (learned 9x faster): the chunks, parts and recordings
# are what is checked, not the feed-forward
controller = { cocontraction_span_pct = 0.0 }
"""


@pytest.fixture(scope="module")
def iso_dir(tmp_path_factory):
    """A complete isometric study (4 chunks of 1 trial) and its in-memory twin."""
    d = tmp_path_factory.mktemp("iso") / "out"
    st = S.validate_study(ISO)
    res = S.run_study(st, d, chunk_trials=1)
    assert (d / "recordings" / REC).is_file()
    return d, res


def copy_of(iso_dir, tmp_path):
    d = tmp_path / "out"
    shutil.copytree(iso_dir[0], d)
    return d


def one_error_line(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("neuroelbow: error: "), err
    assert "Traceback" not in err
    return lines[0]


def no_rerun(monkeypatch):
    """Make any re-run fail loudly: replay must check the recorded files first."""
    def boom(*a, **k):
        raise AssertionError("replay re-ran the study before checking its recorded files")
    monkeypatch.setattr(S, "run_study", boom)


# --------------------------------------------------------------------------------------
# 1. a chunk is done only when its part AND its recordings are written
# --------------------------------------------------------------------------------------
def damaged_recording(iso_dir, tmp_path, damage):
    """A copy of the recorded study with its recording deleted or cut short: (dir, recording)."""
    d = copy_of(iso_dir, tmp_path)
    rec = d / "recordings" / REC
    if damage == "delete":
        rec.unlink()
    else:
        rec.write_bytes(rec.read_bytes()[:200])
    return d, rec


@pytest.mark.parametrize("damage", ["delete", "truncate"])
def test_resume_runs_again_a_chunk_whose_recording_is_missing(iso_dir, tmp_path, damage, capsys):
    """A part whose chunk's recording is missing or cut short is not a done chunk:
    --resume runs it again, and the recording is the uninterrupted run's.  Before,
    --resume said "complete" with recordings/ empty."""
    d, rec = damaged_recording(iso_dir, tmp_path, damage)
    (tmp_path / "s.toml").write_text(ISO_TOML)
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(d), "--resume"]) == 0
    t = pq.read_table(rec)
    assert np.array_equal(t.column("flexor_force_n").to_numpy(), iso_dir[1].recordings[(1, 1)][0])
    meta = json.loads((d / "study.json").read_text())
    assert meta["status"] == "complete" and meta["timings"]["chunks_run"] == 1


@pytest.mark.parametrize("damage", ["delete", "truncate"])
def test_replay_reports_a_missing_or_damaged_recording_before_running(iso_dir, tmp_path, damage, capsys,
                                                                      monkeypatch):
    d, rec = damaged_recording(iso_dir, tmp_path, damage)
    no_rerun(monkeypatch)
    assert main(["replay", str(d)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert REC in line and ("missing" in line if damage == "delete" else "damaged" in line)


def test_replay_compares_the_recordings(iso_dir, tmp_path, capsys):
    """A recording whose numbers differ (a valid file) makes the replay differ; the
    untouched study replays identical, recordings included."""
    d = copy_of(iso_dir, tmp_path)
    assert main(["replay", str(d)]) == 0
    assert "1 recording(s)" in capsys.readouterr().out
    rec = d / "recordings" / REC
    df = pd.read_parquet(rec)
    df.loc[7, "angle_rad"] += 1e-15
    df.to_parquet(rec)
    assert main(["replay", str(d)]) == 1
    assert f"recordings/{REC}.angle_rad[7]" in capsys.readouterr().out


def _cli(*args, **kw):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.Popen([sys.executable, "-m", "neuroelbow.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_interrupted_the_moment_the_recorded_chunks_part_appears(tmp_path, sig, capsys):
    """SIGTERM / SIGKILL as soon as the part of the chunk holding the recorded trial
    exists, then --resume: the recording is there (it is written before the part)
    and replay compares it."""
    (tmp_path / "s.toml").write_text(FLEX_TOML)
    out = tmp_path / "out"
    part = out / "parts" / "chunk-00004.parquet"  # chunks of 1 trial: condition 2, trial 0
    p = _cli("study", "s.toml", "--out", "out", "--chunk-trials", "1", cwd=tmp_path)
    t0 = time.time()
    while not part.exists():
        assert p.poll() is None, p.communicate()
        assert time.time() - t0 < 300, "the part never appeared"
        time.sleep(0.002)
    p.send_signal(sig)
    _, err = p.communicate(timeout=300)
    assert p.returncode == (-9 if sig == signal.SIGKILL else 143), err
    assert not (out / "trials.parquet").exists()
    rec = out / "recordings" / "condition-0002-trial-0000.parquet"
    assert rec.is_file()  # already: the part is written last
    with S.shared_models():  # the resume and the replay share their plans (one process here)
        assert main(["study", str(tmp_path / "s.toml"), "--out", str(out), "--resume"]) == 0
        assert rec.is_file() and json.loads((out / "study.json").read_text())["status"] == "complete"
        capsys.readouterr()
        assert main(["replay", str(out)]) == 0
    assert "1 recording(s)" in capsys.readouterr().out


# --------------------------------------------------------------------------------------
# 2. resume checks the parts against the plan; --resume --chunk-trials is not ignored
# --------------------------------------------------------------------------------------
def _interrupted(tmp_path, after=2, chunk_trials=2):
    """A study of 4 conditions x 2 trials in chunks of 2, stopped after `after` chunks."""
    study = S.validate_study({**ISO, "factors": {"excitation": [10.0, 20.0, 30.0, 40.0]}})
    out = tmp_path / "out"
    n = []

    def stop(cols):
        n.append(1)
        if len(n) == after:
            raise KeyboardInterrupt

    res = S.run_study(study, out, chunk_trials=chunk_trials, on_chunk=stop)
    assert res.interrupted == "SIGINT"
    return study, out


def test_resume_with_study_json_chunking_edited_never_completes_short(tmp_path):
    study, out = _interrupted(tmp_path)
    meta = json.loads((out / "study.json").read_text())
    meta["chunk_trials"] = 4  # the parts are chunks of 2; the plan would say 2 chunks of 4
    meta["n_chunks"], meta["n_trials"] = 2, 8
    (out / "study.json").write_text(json.dumps(meta))
    try:
        res = S.run_study(study, out, resume=True)
    except ne.ParameterError as e:
        assert "chunk-00000.parquet" in str(e) and "\n" not in str(e)
    else:  # if it ran, it ran every trial
        assert len(res.trials) == 8 and sorted(set(res.trials["condition"])) == [0, 1, 2, 3]
    if (out / "trials.parquet").exists():
        assert len(pd.read_parquet(out / "trials.parquet")) == 8


def test_resume_refuses_a_part_holding_other_trials(tmp_path):
    """A part's rows are checked (conditions, trials, seed), not its name."""
    study, out = _interrupted(tmp_path)
    p0, p1 = out / "parts" / "chunk-00000.parquet", out / "parts" / "chunk-00001.parquet"
    shutil.copy(p1, p0)  # chunk 0's name, chunk 1's trials
    with pytest.raises(ne.ParameterError, match="does not hold chunk 0's trials"):
        S.run_study(study, out, resume=True)
    assert not (out / "trials.parquet").exists()


def test_resume_with_another_chunk_trials_is_refused_in_one_line(tmp_path, capsys):
    _, out = _interrupted(tmp_path)
    (tmp_path / "s.toml").write_text(ISO_TOML.replace("excitation = [10, 40]", "excitation = [10, 20, 30, 40]"))
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(out), "--resume", "--chunk-trials", "3"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "--chunk-trials 3" in line and "2 trials per chunk" in line
    assert not (out / "trials.parquet").exists()
    # the same number is no disagreement
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(out), "--resume", "--chunk-trials", "2"]) == 0


# --------------------------------------------------------------------------------------
# 4. stale temporaries of the study's own writes are removed on resume
# --------------------------------------------------------------------------------------
def test_resume_removes_its_own_stale_temporaries(tmp_path):
    study, out = _interrupted(tmp_path)
    (out / "recordings").mkdir(exist_ok=True)
    ours = [out / ".trials.parquet.0123456789ab.tmp", out / ".conditions.parquet.abcdef012345.tmp",
            out / ".study.json.00112233aabb.tmp", out / "parts" / ".chunk-00003.parquet.a1b2c3d4e5f6.tmp",
            out / "recordings" / f".{REC}.ffeeddccbbaa.tmp"]
    theirs = [out / ".notes.txt.0123456789ab.tmp", out / "parts" / "my.tmp", out / "keep.txt"]
    for p in ours + theirs:
        p.write_bytes(b"PAR1 cut short")
    res = S.run_study(study, out, resume=True)
    assert len(res.trials) == 8
    assert not any(p.exists() for p in ours)
    assert all(p.exists() for p in theirs)


# --------------------------------------------------------------------------------------
# 6. a billion trials: refused at once, in bounded memory; the plan itself is lazy
# --------------------------------------------------------------------------------------
def test_a_billion_trials_is_one_line_within_bounded_memory(tmp_path):
    (tmp_path / "big.toml").write_text('scenario = "flex"\ntrials = 1000000000\nseed = 0\n')
    code = ("import resource, sys\n"
            "resource.setrlimit(resource.RLIMIT_AS, (4 * 2**30, 4 * 2**30))\n"  # 4 GB of address space
            "from neuroelbow.cli import main\n"
            "sys.exit(main(['study', 'big.toml', '--out', 'o']))\n")
    env = dict(os.environ, RERUN_ANALYTICS="false")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    line = one_error_line(r.stderr)
    assert "trials=1000000000" in line and "several studies" in line
    assert not (tmp_path / "o").exists()


def _old_plan(study, chunk_trials):  # the former eager plan_chunks, as the reference
    chunks, cur, cur_set = [], [], None
    for ci, c in enumerate(study["conditions"]):
        for j in range(study["trials"]):
            if cur and (len(cur) == chunk_trials or c["param_set"] != cur_set):
                chunks.append(cur)
                cur = []
            cur.append((ci, j))
            cur_set = c["param_set"]
    if cur:
        chunks.append(cur)
    return chunks


def test_the_chunk_plan_is_lazy_and_the_same_plan():
    rng = np.random.default_rng(19)
    for _ in range(300):
        sets = sorted(rng.choice(["a", "b", "c"], size=int(rng.integers(1, 7))))
        st = {"trials": int(rng.integers(1, 6)), "conditions": [{"param_set": s} for s in sets]}
        ct = int(rng.integers(1, 15))
        ref, lazy = _old_plan(st, ct), S.plan_chunks(st, ct)
        assert len(lazy) == len(ref) and list(lazy) == ref
        assert all(lazy.index_of(c, j) == i for i, ch in enumerate(ref) for c, j in ch)
    big = S.plan_chunks({"trials": 10 ** 9, "conditions": [{"param_set": "base"}] * 3}, 7)
    assert len(big) == 3 * -(-10 ** 9 // 7)
    n = 3 * 10 ** 9  # one parameter set: the chunks run across conditions
    assert big[-1] == [(t // 10 ** 9, t % 10 ** 9) for t in range(n - n % 7 if n % 7 else n - 7, n)]
    assert big[len(big) // 2] == [(t // 10 ** 9, t % 10 ** 9) for t in range(len(big) // 2 * 7,
                                                                              len(big) // 2 * 7 + 7)]


# --------------------------------------------------------------------------------------
# 7. a long factor list: each distinct plan checked once, with progress
# --------------------------------------------------------------------------------------
def test_validation_checks_each_plan_once(monkeypatch):
    """60 resistances of one speed share one plan: the full-excitation forces along
    it (the costly part of the feasibility check) are computed once, not 60 times."""
    from neuroelbow import kernels as K

    calls = []
    orig = K.static_force
    # the feasibility check's calls: full excitation along the plan's sampled lengths
    monkeypatch.setattr(K, "static_force", lambda e, lm, *a: (calls.append(e) if np.ndim(e) == 0 and e == 100.0
                                                               and np.ndim(lm) == 1 else None) or orig(e, lm, *a))
    res = [round(0.01 * i, 2) for i in range(60)]
    st = S.validate_study({"scenario": "flex", "trials": 2, "seed": 0, "factors": {"resistance_nm": res}})
    assert len(st["conditions"]) == 60
    assert len(calls) == 2  # flexor and extensor, once for the one plan


def test_a_slow_validation_shows_progress(monkeypatch, tmp_path):
    from neuroelbow import study_spec

    monkeypatch.setattr(study_spec, "VALIDATE_PROGRESS_S", 0.0)
    (tmp_path / "s.toml").write_text(ISO_TOML)
    lines = []
    S.load_study(tmp_path / "s.toml", log=lines.append)
    assert lines and lines[-1].startswith("study: checked 2 of 2 conditions")


# --------------------------------------------------------------------------------------
# 8. / 11. what does not fit or cannot run is refused before --out exists
# --------------------------------------------------------------------------------------
def test_a_chunk_that_cannot_fit_is_refused_naming_chunk_trials(tmp_path, monkeypatch, capsys):
    from neuroelbow import engine

    # one 0.4 s trial needs ~0.22 MB (engine.estimate_run_bytes, its EMG buffers included), a chunk of 4
    # ~0.9 MB; "available": 0.25 MB
    monkeypatch.setattr(engine, "available_memory_bytes", lambda: 250_000)
    (tmp_path / "s.toml").write_text(ISO_TOML)
    out = tmp_path / "out"
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(out), "--chunk-trials", "4"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "--chunk-trials 4" in line and "smaller --chunk-trials" in line
    assert not out.exists()


def test_a_flex_study_whose_feedforward_learning_cannot_fit_is_refused_before_it_samples_a_plan(
        tmp_path, monkeypatch, capsys):
    """40 deg at 0.001 deg/s: 40 M plan steps, whose learning (~50 GB) exceeds the 16 GB
    "available" though one trial's time series (~4 GB) fits: refused while the study
    is checked, before any plan is sampled or learned and before --out exists."""
    from neuroelbow import engine, feedforward
    from neuroelbow.flexion_plan import FlexionPlan

    def boom(*a, **k):
        raise AssertionError("a plan was sampled or learned before the memory check")

    monkeypatch.setattr(engine, "available_memory_bytes", lambda: 16 * 10 ** 9)
    monkeypatch.setattr(FlexionPlan, "sample", boom)
    monkeypatch.setattr(feedforward, "learn_plan", boom)
    (tmp_path / "s.toml").write_text('scenario = "flex"\ntrials = 2\nseed = 0\n[factors]\nspeed_deg_s = [0.001]\n')
    out = tmp_path / "out"
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "feed-forward's learning" in line and "faster speed_deg_s" in line and "static" in line, line
    assert not out.exists()


@pytest.mark.parametrize("extra, needle", [
    ({"duration_s": 1e12}, "shorten duration_s"),
    ({"factors": {"target_mvc_pct": [0.01]}}, ""),
])
def test_a_study_refused_is_refused_before_out_exists(tmp_path, extra, needle, capsys):
    study = {**ISO, **extra}
    study.pop("record")
    lines = [f"{k} = {json.dumps(v)}" for k, v in study.items() if k != "factors"]
    lines += ["[factors]"] + [f"{k} = {json.dumps(v)}" for k, v in study["factors"].items()]
    (tmp_path / "s.toml").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert needle in line
    assert not out.exists()


def test_a_directory_an_earlier_refusal_left_is_accepted(tmp_path, capsys):
    """Earlier versions left --out/parts/ (empty) behind a refusal: not a dead end."""
    (tmp_path / "s.toml").write_text(ISO_TOML)
    out = tmp_path / "out"
    (out / "parts").mkdir(parents=True)
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(out)]) == 0


def test_a_study_that_fails_while_running_can_be_resumed(tmp_path, monkeypatch):
    study = S.validate_study(ISO)
    out = tmp_path / "out"
    orig = S.run_chunk
    n = []

    def flaky(*a, **k):
        n.append(1)
        if len(n) == 2:
            raise ne.SimulationError("a trial left the joint's range")
        return orig(*a, **k)

    monkeypatch.setattr(S, "run_chunk", flaky)
    with pytest.raises(ne.SimulationError):
        S.run_study(study, out, chunk_trials=1)
    assert json.loads((out / "study.json").read_text())["status"].startswith("failed")
    monkeypatch.setattr(S, "run_chunk", orig)
    assert len(S.run_study(study, out, resume=True).trials) == 4


# --------------------------------------------------------------------------------------
# 10. damaged files: one line naming the file, exit 2, replay before re-running
# --------------------------------------------------------------------------------------
def test_a_truncated_part_on_resume(tmp_path, capsys):
    _, out = _interrupted(tmp_path)
    p = out / "parts" / "chunk-00001.parquet"
    p.write_bytes(p.read_bytes()[:300])
    (tmp_path / "s.toml").write_text(ISO_TOML.replace("excitation = [10, 40]", "excitation = [10, 20, 30, 40]"))
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(out), "--resume"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "chunk-00001.parquet" in line and "damaged" in line


@pytest.mark.parametrize("text", ["{\"neuroelbow_study\": 1, \"fingerprint\": \"ab", "[1, 2]", "{}",
                                  '{"neuroelbow_study": 1, "status": "complete"}', "\x00\x01\x02"])
@pytest.mark.parametrize("command", ["resume", "replay"])
def test_a_damaged_study_json(iso_dir, tmp_path, capsys, monkeypatch, text, command):
    d = copy_of(iso_dir, tmp_path)
    (d / "study.json").write_text(text)
    (tmp_path / "s.toml").write_text(ISO_TOML)
    if command == "replay":
        no_rerun(monkeypatch)
        argv = ["replay", str(d)]
    else:
        argv = ["study", str(tmp_path / "s.toml"), "--out", str(d), "--resume"]
    assert main(argv) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "study.json" in line


def test_a_study_json_missing_a_key_of_its_study(iso_dir, tmp_path, capsys, monkeypatch):
    d = copy_of(iso_dir, tmp_path)
    meta = json.loads((d / "study.json").read_text())
    del meta["study"]["settings"]
    (d / "study.json").write_text(json.dumps(meta))
    no_rerun(monkeypatch)
    assert main(["replay", str(d)]) == 2
    assert "study.json" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("name", ["trials.parquet", "conditions.parquet"])
@pytest.mark.parametrize("damage", ["delete", "truncate", "rows"])
def test_a_damaged_table_under_replay(iso_dir, tmp_path, capsys, monkeypatch, name, damage):
    d = copy_of(iso_dir, tmp_path)
    p = d / name
    if damage == "delete":
        p.unlink()
    elif damage == "truncate":
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    else:  # a valid table of other rows
        pd.read_parquet(p).iloc[:1].to_parquet(p)
    no_rerun(monkeypatch)
    assert main(["replay", str(d)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert name in line and {"delete": "missing", "truncate": "damaged", "rows": "holds 1 rows"}[damage] in line


# --------------------------------------------------------------------------------------
# 13. / 14. parameter sets by name
# --------------------------------------------------------------------------------------
def test_top_level_params_may_name_a_shipped_set(tmp_path):
    from neuroelbow import paramsets

    st = S.validate_study({**ISO, "params": "common-drive"}, base_dir=tmp_path)
    assert st["param_sets"]["base"] == paramsets.load_named("common-drive").to_dict()
    with pytest.raises(ne.ParameterError, match="params: ") as e:
        S.validate_study({**ISO, "params": "no-such-set"}, base_dir=tmp_path)
    assert "\n" not in str(e.value)
    with pytest.raises(ne.ParameterError, match="params="):
        S.validate_study({**ISO, "params": 5})


def test_param_sets_names_resolve_to_shipped_sets_from_anywhere(tmp_path, monkeypatch):
    from neuroelbow import paramsets

    sub = tmp_path / "studies"
    sub.mkdir()
    (sub / "mine.toml").write_text("[pool]\nisi_cv = 0.1\n")
    monkeypatch.chdir(tmp_path)  # neither a file "common-drive" here nor beside the study
    (sub / "s.toml").write_text(ISO_TOML.replace("[factors]", '[param_sets]\ncd = "common-drive"\nmine = '
                                                 '"mine.toml"\n[factors]') + 'param_set = ["base", "cd", "mine"]\n')
    st = S.load_study(sub / "s.toml")
    assert st["param_sets"]["cd"] == paramsets.load_named("common-drive").to_dict()
    assert st["param_sets"]["mine"]["pool"]["isi_cv"] == 0.1


# --------------------------------------------------------------------------------------
# 15. errors named by the key the user wrote
# --------------------------------------------------------------------------------------
def test_chunk_trials_in_a_study_file_is_named_as_its_key(tmp_path, capsys):
    (tmp_path / "s.toml").write_text("chunk_trials = -1\n" + ISO_TOML)
    assert main(["study", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "chunk_trials=-1" in line and "--chunk-trials" not in line


def test_a_condition_edited_in_study_json_is_named_by_its_key(iso_dir, tmp_path, capsys, monkeypatch):
    d = copy_of(iso_dir, tmp_path)
    meta = json.loads((d / "study.json").read_text())
    meta["study"]["conditions"][1]["excitation"] = 200.0
    (d / "study.json").write_text(json.dumps(meta))
    no_rerun(monkeypatch)
    assert main(["replay", str(d)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "excitation" in line and "--excitation" not in line and "study.json" in line


# --------------------------------------------------------------------------------------
# 16. replay DIR --json writes the replay's report
# --------------------------------------------------------------------------------------
def test_replay_dir_json_writes_the_report(iso_dir, tmp_path, capsys):
    d = copy_of(iso_dir, tmp_path)
    rep = tmp_path / "replay.json"
    assert main(["replay", str(d), "--json", str(rep)]) == 0
    r = json.loads(rep.read_text())
    assert r["identical"] is True and r["diffs"] == [] and r["n_trials"] == 4 and r["recordings"] == 1
    # an output it cannot write is refused before the replay runs
    assert main(["replay", str(d), "--json", str(tmp_path / "no" / "r.json")]) == 2
    assert "does not exist" in one_error_line(capsys.readouterr().err)


# --------------------------------------------------------------------------------------
# 18. duplicate conditions are refused
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("data", [
    {"factors": {"excitation": [5, 5.0]}},
    {"factors": None, "conditions": [{"excitation": 5}, {"excitation": 10}, {"excitation": 5.0}]},
])
def test_duplicate_conditions_are_refused(data):
    study = {**ISO, **data}
    study.pop("record")
    if study.get("factors") is None:
        study.pop("factors")
    with pytest.raises(ne.ParameterError, match="are the same condition") as e:
        S.validate_study(study)
    assert "\n" not in str(e.value)
