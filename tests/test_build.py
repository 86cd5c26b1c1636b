"""The build step (neuroelbow.build): what is derived from (parameters, plant) is kept
on the plant a Model builds, bounded, and nowhere else: a new model starts empty, the
same model reuses what it learned, and the package holds no module-level cache of
derived data (so no test has one to clear)."""

import ast
from pathlib import Path

import numpy as np
import pytest

import neuroelbow as ne
from neuroelbow import feedforward
from neuroelbow.build import Bounded, Derived

ROOT = Path(__file__).resolve().parent.parent
FLEX = dict(speed_deg_s=20, amplitude_deg=70, trials=1, seed=0)


def test_a_model_learns_its_plan_once_and_a_new_model_starts_empty(no_plan_store, monkeypatch):
    learned = []
    orig = feedforward.learn_plan
    monkeypatch.setattr(feedforward, "learn_plan", lambda *a: learned.append(1) or orig(*a))
    m = ne.Model({"controller": {"cocontraction_span_pct": 0.0}})  # one co-contraction level: quick to learn
    assert len(m.plant.derived.plans) == 0
    a = ne.flexion(m, **FLEX)
    assert len(learned) == 1 and len(m.plant.derived.plans) == 1
    b = ne.flexion(m, **FLEX)  # the same plan on the same model: kept
    assert len(learned) == 1
    assert a.per_trial == b.per_trial
    # a model with other muscle parameters shares the plant (and its store: the keys
    # hold the parameters), and learns its own plan
    other = m.replace(muscle={"tau_act_s": 0.05})
    assert other.plant is m.plant
    ne.flexion(other, **FLEX)
    assert len(learned) == 2 and len(m.plant.derived.plans) == 2
    # a new model shares nothing with the others
    fresh = ne.Model({"controller": {"cocontraction_span_pct": 0.0}})
    assert fresh.plant is not m.plant and len(fresh.plant.derived.plans) == 0


def test_study_calls_share_a_build_only_when_asked(no_plan_store, monkeypatch):
    """Each run_study builds its own models (and learns its plans); inside
    study.shared_models() the calls share one build."""
    from neuroelbow import study as S

    learned = []
    orig = feedforward.learn_plan
    monkeypatch.setattr(feedforward, "learn_plan", lambda *a: learned.append(1) or orig(*a))
    st = S.validate_study({"scenario": "flex", "trials": 1, "seed": 0, "amplitude_deg": 30, "window_s": 1.0,
                           "factors": {"speed_deg_s": [20.0]},
                           "param_sets": {"quick": {"controller": {"cocontraction_span_pct": 0.0}}}})
    S.run_study(st)
    S.run_study(st)
    assert len(learned) == 2
    with S.shared_models():
        S.run_study(st)
        S.run_study(st)
    assert len(learned) == 3


def test_the_stores_are_bounded():
    by_count = Bounded(max_items=2)
    for k in range(5):
        by_count.get(k, lambda: k)
    assert len(by_count) == 2 and 4 in by_count and 3 in by_count  # the oldest out first
    store = Derived(plan_bytes=3 * 8 * 100)  # three plans of 100 float64
    for k in range(5):
        store.plans.get(k, lambda: (np.zeros(100), {}))
    assert len(store.plans) == 3 and 0 not in store.plans
    one = Derived(plan_bytes=1)  # a plan larger than the bound is still kept, alone
    one.plans.get("a", lambda: (np.zeros(100), {}))
    assert len(one.plans) == 1


def test_a_plant_travels_without_its_process_address():
    import pickle

    m = ne.Model()
    assert m.plant.mj_step_address > 0
    p = pickle.loads(pickle.dumps(m.plant))
    assert "mj_step_address" not in p.__dict__  # looked up again in the process that uses it
    assert p.mj_step_address == m.plant.mj_step_address  # (the same process here)


# functools caches of pure functions of plain values, which hold no derived model data
PURE_CACHES = {
    ("kernel_inputs.py", "common_input_filter"),  # (cutoff Hz, dt s) -> the filter's coefficients, read-only
    ("kernel_inputs.py", "_casts"),  # an input group's class -> its fields' scalar types
    ("plan_store.py", "_code_identity"),  # the package's sources and libraries: fixed for a process
}


def _module_caches(path: Path):
    tree = ast.parse(path.read_text())
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            for d in node.decorator_list:
                src = ast.unparse(d)
                if "lru_cache" in src or src.endswith("cache"):
                    yield node.name, f"@{src}"
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign) else []
        value = getattr(node, "value", None)
        for t in targets:
            if isinstance(t, ast.Name) and isinstance(value, (ast.Dict, ast.List, ast.Set)) and not (
                    value.elts if hasattr(value, "elts") else value.keys):
                yield t.id, "an empty module-level container"
        if isinstance(node, ast.FunctionDef):
            for sub in ast.walk(node):
                if isinstance(sub, ast.Global):
                    yield node.name, f"global {', '.join(sub.names)}"


# module state that is not derived model data: the imports held lazily, the threading
# layer chosen once per process, the exit status a signal sets
NOT_DERIVED = {
    ("cli.py", "main"),  # global _ENDING: the process is ending (a signal's exit status)
    ("jit.py", "use_threading_layer"),  # numba's threading layer, chosen once per process
    ("jit.py", "hold_signals_while_compiling"),  # a numba event listener, registered once per process
    ("record.py", "_rerun"), ("viewer.py", "_rerun"),  # rerun, imported on first use
    ("fields.py", "FIELD_KINDS"),  # the registry of field kinds, filled by @register at import
    ("controllers.py", "CONTROLLER_KINDS"),  # the registry of controller kinds, likewise
    # this process's MuJoCo library: its C functions and its mjData struct's layout, the
    # same for every model
    ("plant.py", "_c_api"), ("plant.py", "_LAYOUT"),
    # the compile-ahead helper process this process started (one per process), and the
    # units' C function (compiled or loaded from numba's cache once per process)
    ("compile_ahead.py", "start"), ("ccalls.py", "unit_step_cfunc"),
}


def test_no_module_level_cache_of_derived_data():
    """Module-level memos were what tests had to clear (a CI failure came from that
    order dependence): derived data lives on the plant.  What remains at module level
    is listed above with its reason."""
    found = []
    for path in sorted([*(ROOT / "neuroelbow").glob("*.py"), *(ROOT / "viz").glob("*.py")]):
        for name, what in _module_caches(path):
            if (path.name, name) not in PURE_CACHES and (path.name, name) not in NOT_DERIVED:
                found.append(f"{path.name}: {name} ({what})")
    assert not found, "module-level caches (keep derived data on plant.derived):\n" + "\n".join(found)


def test_the_check_sees_a_cache():
    src = "import functools\n_M = {}\n@functools.lru_cache(maxsize=8)\ndef f(x):\n    return x\n" \
          "def g():\n    global _M\n"
    p = Path(pytest.importorskip("tempfile").mkdtemp()) / "m.py"
    p.write_text(src)
    assert {n for n, _ in _module_caches(p)} == {"_M", "f", "g"}


def test_the_muscle_constants_are_built_once_per_model_and_step(monkeypatch):
    """engine.run takes the muscles' constants (unit constants, packed scalars, the
    common input's filter) from the plant: two runs on one model build them once."""
    from neuroelbow import kernels as K

    made = []
    orig = K.muscle_constants
    monkeypatch.setattr(K, "muscle_constants", lambda *a: made.append(a[1:]) or orig(*a))
    m = ne.Model()
    for _ in range(2):
        ne.isometric(m, excitation=[5.0], trials=1, duration_s=0.05, discard_s=0.0)
    assert made.count((m.plant.dt, 2)) == 1, made
    assert len(m.plant.derived.muscles) >= 1
