"""The learned plans' disk store (neuroelbow.plan_store): a plan learned in one
process is read back in the next one bit for bit, under a key that changes with
everything the learning reads and with nothing else; a damaged, unwritable or
switched-off store only means learning again.

Each test has a store of its own (tmp_path), apart from the session's."""

import os
import time

import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow import feedforward as ff
from neuroelbow import movement as mv
from neuroelbow import plan_store
from neuroelbow.flexion_inputs import plan_job
from neuroelbow.params import ModelParams

# a short plan (0.5 s of flexion): learning it takes about a second
PLAN = mv.FlexionPlan(speed_deg_s=20.0, amplitude_deg=10.0, start_deg=50.0)
FIELD = mv.Field("load", 0.5)


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv(plan_store.ENV, str(tmp_path))
    return tmp_path / "plans"


@pytest.fixture
def learned(monkeypatch):
    """The plans learn_plan learns (a list of 1s), counted."""
    seen = []
    orig = ff.learn_plan
    monkeypatch.setattr(ff, "learn_plan", lambda *a: seen.append(1) or orig(*a))
    return seen


def job(model, plan=PLAN, field=FIELD):
    return plan_job(model.params, model.plant, plan, field)


def test_a_new_process_reads_the_learned_plan_bit_for_bit(store, learned):
    first = ne.Model()  # a new model starts with an empty plant store: as a new process does
    E1, info1 = ff.dynamic_plan(*job(first))
    assert len(learned) == 1 and len(list(store.glob("*.npz"))) == 1
    second = ne.Model()
    E2, info2 = ff.dynamic_plan(*job(second))
    assert len(learned) == 1, "the second model read the plan from the disk store"
    assert E2.tobytes() == E1.tobytes() and info2 == info1
    # and the plan read back is the plan learned without any store
    with pytest.MonkeyPatch.context() as m:
        m.setenv(plan_store.ENV, "off")
        E3, _ = ff.dynamic_plan(*job(ne.Model()))
    assert E3.tobytes() == E1.tobytes() and len(learned) == 2


def test_the_batch_path_of_sweeps_and_studies_uses_the_store(store, learned):
    other = mv.FlexionPlan(speed_deg_s=10.0, amplitude_deg=6.0, start_deg=60.0)
    a = ne.Model()
    ff.learn_plans_on_plants([job(a), job(a, other)])
    assert len(list(store.glob("*.npz"))) == 2
    b = ne.Model()
    ff.learn_plans_on_plants([job(b), job(b, other)])
    n = len(learned)
    for p in (PLAN, other):  # both plans now on b's plant: nothing more is learned
        Ea, _ = ff.dynamic_plan(*job(a, p))
        Eb, _ = ff.dynamic_plan(*job(b, p))
        assert Ea.tobytes() == Eb.tobytes()
    assert len(learned) == n == 2


def test_the_key_follows_what_the_learning_reads():
    model = ne.Model()
    key = ff.plan_key(*job(model))
    base = plan_store.disk_key(key, model.plant)
    assert plan_store.disk_key(ff.plan_key(*job(ne.Model())), ne.Model().plant) == base
    # what the internal model does not read: ISI noise, common input, feedback
    quiet = model.replace(pool={"isi_cv": 0.0, "common_input_sd": 0.02}, controller={"feedback": False})
    assert plan_store.disk_key(ff.plan_key(*job(quiet)), quiet.plant) == base
    # what it reads: the muscles, the plan, the MJCF
    slow = model.replace(muscle={"tau_act_s": 0.1})
    assert plan_store.disk_key(ff.plan_key(*job(slow)), slow.plant) != base
    longer = mv.FlexionPlan(speed_deg_s=20.0, amplitude_deg=12.0, start_deg=50.0)
    assert plan_store.disk_key(ff.plan_key(*job(model, longer)), model.plant) != base
    xml = model.plant.xml.replace("<worldbody>", "<worldbody>\n    <!-- another forearm -->", 1)
    assert xml != model.plant.xml
    mine = ne.Model(mjcf_xml=xml)
    assert plan_store.disk_key(ff.plan_key(*job(mine)), mine.plant) != base


def test_a_damaged_file_is_learned_again_and_replaced(store, learned):
    E1, _ = ff.dynamic_plan(*job(ne.Model()))
    (path,) = store.glob("*.npz")
    path.write_bytes(b"not a plan")
    E2, _ = ff.dynamic_plan(*job(ne.Model()))
    assert len(learned) == 2 and E2.tobytes() == E1.tobytes()
    E3, _ = ff.dynamic_plan(*job(ne.Model()))
    assert len(learned) == 2 and E3.tobytes() == E1.tobytes(), "the damaged file was replaced"


def test_a_plan_of_another_length_is_not_taken(store):
    plan_store.save("k", np.zeros((2, 10)), {"iterations": 8})
    assert plan_store.load("k", 10)[0].shape == (2, 10)
    assert plan_store.load("k", 11) is None
    assert plan_store.load("missing", 10) is None


def test_off_or_unwritable_means_learning_each_time(tmp_path, monkeypatch, learned):
    for value in ("off", "0", "none", ""):
        monkeypatch.setenv(plan_store.ENV, value)
        assert plan_store.store_dir() is None
    ff.dynamic_plan(*job(ne.Model()))
    ff.dynamic_plan(*job(ne.Model()))
    assert len(learned) == 2
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    monkeypatch.setenv(plan_store.ENV, str(blocker))  # plans/ cannot be made under a file
    E, _ = ff.dynamic_plan(*job(ne.Model()))
    assert len(learned) == 3 and E.shape[0] == 2


def test_the_default_place_is_the_users_cache(monkeypatch, tmp_path):
    monkeypatch.delenv(plan_store.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert plan_store.store_dir() == tmp_path / "neuroelbow" / "plans"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert plan_store.store_dir() == tmp_path / ".cache" / "neuroelbow" / "plans"


def test_the_store_keeps_the_most_recently_used_within_its_bound(store, monkeypatch):
    one = np.zeros((2, 1000))  # 16 kB of excitations, ~16.4 kB on disk
    monkeypatch.setattr(plan_store, "MAX_BYTES", 3 * 17_000)
    now = time.time()
    for i, k in enumerate("abc"):  # used 100, 99 and 98 s ago
        plan_store.save(k, one, {})
        os.utime(store / f"{k}.npz", (now - 100 + i, now - 100 + i))
    assert plan_store.load("a", 1000) is not None  # reading a plan is a use: a is now the newest
    plan_store.save("d", one, {})
    assert sorted(p.stem for p in store.glob("*.npz")) == ["a", "c", "d"]
    assert not list(store.glob(".*.tmp")), "no temporary file left behind"
    killed = store / ".left-by-a-killed-writer.tmp"  # a writer killed between its write and its rename
    killed.write_bytes(b"x")
    os.utime(killed, (now - 7200, now - 7200))
    plan_store.save("e", one, {})
    assert not killed.exists()
    assert plan_store.load("d", 1000)[1] == {}
