"""Studies (neuroelbow.study): one batch across conditions, tidy tables, resume, Dask.

Every comparison here is exact (bit for bit): a trial's noise is keyed by (seed,
stream, trial) and the trials of a batch do not interact, so the same trial must
give the same numbers whichever batch, chunk, process or machine runs it.  A
tolerance would hide exactly the bugs these tests are for (a trial keyed by its
position in the study, a plan row read at the wrong offset)."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

import neuroelbow as ne
from neuroelbow import study as S

# short flexions: 20-25 deg/s over 40 deg leave 1.5-1.2 s at constant speed, 1 s CV window;
# one co-contraction level per plan (a plan learns 1 level instead of 9): what is checked
# here is how a study batches, chunks, resumes and distributes trials, not the controller
FLEX_PARAMS = {"controller": {"cocontraction_span_pct": 0.0}}
FLEX = {"scenario": "flex", "trials": 2, "seed": 3, "window_s": 1.0, "amplitude_deg": 40.0, "params": FLEX_PARAMS,
        "factors": {"speed_deg_s": [20.0, 25.0], "resistance_nm": [0.5, 1.0], "field": ["load", "viscous"]}}
TOML = """scenario = "flex"
trials = 2
seed = 3
window_s = 1.0
[factors]
speed_deg_s = [20, 25]
resistance_nm = [0.5, 1]
field = ["load", "viscous"]
[params]
pool = { isi_cv = 0.15 }
controller = { cocontraction_span_pct = 0.0 }
"""


def frames_equal(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """Same columns, same rows, every value identical (NaN where NaN, None where None);
    written here, not taken from the replay's own comparison it checks."""
    def same(u, v):
        return (u is None and v is None) or (u is not None and v is not None and u == v) or (
            isinstance(u, float) and isinstance(v, float) and math.isnan(u) and math.isnan(v))

    return (list(a.columns) == list(b.columns) and len(a) == len(b)
            and all(same(u, v) for c in a.columns for u, v in zip(a[c].tolist(), b[c].tolist())))


@pytest.fixture(scope="module")
def flex_study():
    return S.validate_study(FLEX)


@pytest.fixture(scope="module")
def flex_local(flex_study):
    # chunks of 3 trials: every chunk but one mixes two conditions (of different
    # speeds, so of different lengths, and different fields)
    return S.run_study(flex_study, chunk_trials=3)


def test_mixed_condition_batches_equal_each_flexion_alone(flex_study, flex_local):
    chunks = S.plan_chunks(flex_study, 3)
    assert any(len({c for c, _ in ch}) > 1 for ch in chunks)
    t = flex_local.trials
    assert len(t) == 8 * 2 and list(t["trial"]) == [0, 1] * 8
    model = ne.Model(FLEX_PARAMS)
    for ci, c in enumerate(flex_study["conditions"]):
        fx = ne.flexion(model, speed_deg_s=c["speed_deg_s"], field=ne.Field(c["field"], c["resistance_nm"]),
                        trials=2, seed=3, window_s=1.0)
        alone = pd.DataFrame(fx.per_trial)
        mine = t[t["condition"] == ci].reset_index(drop=True)
        for k in S.FLEX_UNITS:
            assert mine[k].tolist() == alone[k].tolist(), (c, k)
    # the conditions table: the means and sample SDs of the trials, as mean_sd gives them
    row = flex_local.conditions.iloc[3]
    sub = t[t["condition"] == 3]
    from neuroelbow.measures import mean_sd

    m = mean_sd(sub["mean_speed_deg_s"].tolist())
    assert row["mean_speed_deg_s"] == m["mean"] and row["mean_speed_deg_s_sd"] == m["sd"]


@pytest.mark.slow
def test_a_study_learns_each_plan_once(no_plan_store, monkeypatch):
    """The up-front check refuses what the muscles cannot carry without learning the
    feed-forward (movement.check_inputs), and the plans outlive the chunks that mix
    conditions (the plant's store of plans, plant.derived.plans, is bounded by bytes, not by a count of 8): each distinct plan
    is learned once.  Before, the example study learned its 10 plans 40 times (47 s of
    its 35 s run on 2 cores, the checks included)."""
    from neuroelbow import feedforward

    learned = []
    orig = feedforward.learn_plan
    monkeypatch.setattr(feedforward, "learn_plan", lambda *a: learned.append(1) or orig(*a))
    study = S.validate_study({**FLEX, "factors": {**FLEX["factors"], "resistance_nm": [0.5, 1.0, 1.5, 2.0, 2.5]}})
    S.run_study(study, chunk_trials=3)
    assert len(learned) == 2 * 5 * 2  # speeds x resistances x fields, every one a different plan


def test_isometric_study_equals_isometric(model):
    st = S.validate_study({"scenario": "isometric", "trials": 3, "seed": 1, "duration_s": 0.4, "discard_s": 0.1,
                           "factors": {"excitation": [10.0, 40.0]}, "record": {"excitation": 40.0, "trial": 2}})
    res = S.run_study(st, chunk_trials=4)
    iso = ne.isometric(model, excitation=[10.0, 40.0], trials=3, duration_s=0.4, discard_s=0.1, seed=1)
    alone = pd.DataFrame(iso.per_trial)
    for k in ("mean_force_n", "sd_force_n", "cv_force_pct", "cv_force_zeroed_pct", "joint_torque_nm",
              "holding_torque_nm"):
        assert res.trials[k].tolist() == alone[k].tolist(), k
    # the study's MVC is the isometric run's (the same min(trials, MVC_TRIALS) = 3 MVC trials),
    # and so is its resting baseline (one E = 0 trial; the isometric run's every trial gives it)
    assert res.run["references"]["base"]["mvc_force_n"] == iso.mvc_force_n
    assert res.run["references"]["base"]["resting_force_n"] == iso.run["resting_force_n"]["mean"]
    assert iso.run["resting_force_n"]["sd"] == 0.0
    # only the asked-for trial keeps its time series, and it is that trial's
    assert list(res.recordings) == [(1, 2)]
    assert res.recordings[(1, 2)].shape == (ne.engine.K.NCHANNEL, 400)
    assert np.array_equal(res.recordings[(1, 2)], iso.raw.hist[3 + 2])


@pytest.fixture
def one_build():
    """The test's study calls share one build (their learned plans), as the calls of
    one long-lived process running the same study may (study.shared_models)."""
    with S.shared_models():
        yield


def test_resistance_unit_names_every_field_kinds_unit():
    """The tables' unit of resistance_nm named load, coulomb and viscous, not the elastic
    field's N m/rad: every field kind with a level has its name and unit there."""
    from neuroelbow.fields import FIELD_KINDS
    from neuroelbow.study_spec import FACTOR_UNITS

    unit = FACTOR_UNITS["resistance_nm"]
    for k in FIELD_KINDS.values():
        if k.name != "none":
            assert k.name in unit and f"{k.level_unit} (" in unit, (k.name, k.level_unit, unit)


def test_tables_are_written_with_units_and_replay_is_identical(tmp_path, flex_study, flex_local, one_build):
    import pyarrow.parquet as pq

    out = tmp_path / "st"
    res = S.run_study(flex_study, out, chunk_trials=3)
    t = pq.read_table(out / "trials.parquet")
    units = json.loads(t.schema.metadata[b"neuroelbow.units"])
    assert units["cv_speed_pct"] == "%" and units["speed_deg_s"] == "deg/s"
    assert frames_equal(t.to_pandas(), flex_local.trials)
    assert frames_equal(pd.read_parquet(out / "conditions.parquet"), flex_local.conditions)
    meta = json.loads((out / "study.json").read_text())
    assert meta["status"] == "complete" and meta["study"]["mjcf"]["xml"] == ne.Model().plant.xml
    assert meta["study"]["param_sets"]["base"] == ne.Model(FLEX_PARAMS).params.to_dict()
    new, diffs, _ = S.replay_study(out)
    assert diffs == [] and frames_equal(new.trials, res.trials)
    # a replay that differs says so: edit one number of the recorded table
    df = res.trials.copy()
    df.loc[5, "sparc"] += 1e-12
    df.to_parquet(out / "trials.parquet")
    _, diffs, _ = S.replay_study(out)
    assert diffs and "sparc[5]" in diffs[0]


def _cli(*args, **kw):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.Popen([sys.executable, "-m", "neuroelbow.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _wait_for_parts(out, n, proc, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        parts = sorted((out / "parts").glob("chunk-*.parquet")) if (out / "parts").is_dir() else []
        if len(parts) >= n:
            return parts
        if proc.poll() is not None:
            raise AssertionError(f"the study ended before {n} parts: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError("no parts appeared")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_study_resumes_to_the_uninterrupted_tables(tmp_path, sig, one_build):
    """A study killed after some chunks (SIGKILL: nothing more is written; SIGTERM:
    it stops after writing what is done, exit 143) resumes without recomputing its
    finished chunks and gives the uninterrupted run's tables, bit for bit."""
    (tmp_path / "s.toml").write_text(TOML)
    out = tmp_path / "out"
    study = S.load_study(tmp_path / "s.toml")
    whole = S.run_study(study, chunk_trials=1)  # uninterrupted, in memory
    p = _cli("study", "s.toml", "--out", "out", "--chunk-trials", "1", cwd=tmp_path)
    parts = _wait_for_parts(out, 2, p)
    p.send_signal(sig)
    stdout, err = p.communicate(timeout=120)
    assert p.returncode == (-9 if sig == signal.SIGKILL else 143), err
    kept = {q.name: q.stat().st_mtime_ns for q in (out / "parts").glob("chunk-*.parquet")}
    assert 2 <= len(kept) < 16 and not (out / "trials.parquet").exists()
    if sig == signal.SIGTERM:
        assert "interrupted" in json.loads((out / "study.json").read_text())["status"]
        # said once, on stderr (stdout repeated it): how many chunks are written, where, and --resume
        assert "interrupted" not in stdout, stdout
        said = [x for x in err.splitlines() if "interrupted" in x]
        assert said == [f"study: interrupted (SIGTERM); {len(kept)} of 16 chunk(s) are written to "
                        f"{os.path.join('out', 'parts')}; --resume continues"], err
    res = S.run_study(study, out, resume=True)
    assert res.run["timings"]["chunks_resumed"] == len(kept)
    assert res.run["timings"]["chunks_run"] == 16 - len(kept)
    assert all((out / "parts" / n).stat().st_mtime_ns == m for n, m in kept.items())  # not rewritten
    assert frames_equal(pd.read_parquet(out / "trials.parquet"), whole.trials)
    assert frames_equal(pd.read_parquet(out / "conditions.parquet"), whole.conditions)
    del parts


def test_resume_refuses_another_study(tmp_path, flex_study):
    out = tmp_path / "o"
    small = S.validate_study({**FLEX, "factors": {"speed_deg_s": [20.0]}})
    S.run_study(small, out)
    with pytest.raises(ne.ParameterError, match="is not this study"):
        S.run_study(flex_study, out, resume=True)
    with pytest.raises(OSError, match="exists and is not empty"):
        S.run_study(small, out)


@pytest.mark.slow
def test_dask_local2_equals_local(flex_study, flex_local):
    """Chunks sent to a LocalCluster of 2 worker processes (loopback only) give the
    local run's tables; the workers load the compiled kernel from numba's cache
    (the local run above wrote it) instead of compiling it."""
    res = S.run_study(flex_study, chunk_trials=3, scheduler="local:2")
    assert frames_equal(res.trials, flex_local.trials)
    assert frames_equal(res.conditions, flex_local.conditions)
    t = res.run["timings"]
    assert t["workers"] == 2 and t["simulate_cache_misses_max"] == 0


@pytest.mark.parametrize("data, needle", [
    ({"factors": {"speeds": [5]}}, "unknown factor(s) speeds"),
    ({"factors": {"speed_deg_s": [0]}}, "speed_deg_s=0.0 must be > 0"),
    ({"factors": {"field": ["spring"]}}, "field='spring' must be one of"),
    ({"factors": {"param_set": ["other"]}}, "param_set 'other' is not defined"),
    ({"trials": 0}, "must be a positive integer"),
    ({"scenario": "run"}, "scenario='run' must be one of flex, isometric"),
    ({"params": {"pool": {"isi_cv": 0.9}}}, "isi_cv=0.9 must be in [0, 0.5]"),
    ({"factors": {"resistance_nm": [100]}}, "from the flexor at 40 deg"),
    ({"record": {"speed_deg_s": 7, "trial": 0}}, "matches no condition"),
    ({"bogus": 1}, "unknown name(s) bogus"),
])
def test_bad_study_is_refused_up_front(data, needle):
    with pytest.raises(ne.ParameterError) as e:
        S.validate_study({**FLEX, **data})
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.slow
def test_a_dead_worker_loses_only_its_chunk(flex_study, flex_local):
    """SIGKILL one of local:2's worker processes after the first chunk: Dask runs the
    chunks it held again elsewhere (its nanny restarts it), and the tables are the
    local run's."""
    import psutil

    killed = []

    def kill_one(cols):
        if killed:
            return
        me = psutil.Process()
        # the workers: processes the nannies (objects in this process) spawned
        workers = [p for p in me.children(recursive=True) if "spawn_main" in " ".join(p.cmdline())]
        assert workers, "no worker processes found"
        workers[0].kill()
        killed.append(workers[0].pid)

    res = S.run_study(flex_study, chunk_trials=1, scheduler="local:2", on_chunk=kill_one)
    assert killed
    assert frames_equal(res.trials, flex_local.trials)


def test_isometric_mvc_targets_calibrate_as_isometric(model):
    """%MVC levels: each parameter set's MVC and calibrated excitations are the
    isometric scenario's (with trials <= MVC_TRIALS they use the same trials), and
    so are the levels' measures."""
    kw = dict(trials=3, duration_s=1.5, discard_s=0.5, seed=0)
    st = S.validate_study({"scenario": "isometric", **kw, "factors": {"target_mvc_pct": [10.0, 30.0]}})
    res = S.run_study(st)
    iso = ne.isometric(model, target_mvc=[10.0, 30.0], **kw)
    ref = res.run["references"]["base"]
    assert ref["mvc_force_n"] == iso.mvc_force_n
    assert [ref["calibrated_excitation"][k] for k in ("10.0", "30.0")] == [lv["excitation"] for lv in iso.levels]
    assert res.trials["cv_force_pct"].tolist() == pd.DataFrame(iso.per_trial)["cv_force_pct"].tolist()


def test_isometric_study_honours_cv_method():
    """cv_method = "segments" in a study file: each trial's CV (total and zeroed) as
    neuroelbow.isometric computes it with that method (the mean over detrended 1-s
    segments), not the whole window's; an unknown method is refused up front."""
    spec = {"scenario": "isometric", "trials": 2, "seed": 3, "duration_s": 2.2, "discard_s": 0.2,
            "cv_method": "segments", "params": "common-drive", "factors": {"excitation": [30.0]}}
    res = S.run_study(S.validate_study(spec), chunk_trials=2)
    iso = ne.isometric(ne.Model("common-drive"), excitation=[30.0], trials=2, duration_s=2.2, discard_s=0.2,
                       cv_method="segments", seed=3)
    alone = pd.DataFrame(iso.per_trial)
    for k in ("cv_force_pct", "cv_force_zeroed_pct"):
        assert res.trials[k].tolist() == alone[k].tolist(), k
    window = ne.isometric(ne.Model("common-drive"), excitation=[30.0], trials=2, duration_s=2.2, discard_s=0.2,
                          seed=3)
    assert res.trials["cv_force_pct"].tolist() != pd.DataFrame(window.per_trial)["cv_force_pct"].tolist()
    with pytest.raises(ne.ParameterError, match="cv_method"):
        S.validate_study({**spec, "cv_method": "fft"})
