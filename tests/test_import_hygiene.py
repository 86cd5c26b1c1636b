"""Importing the package has no side effects on other libraries, and installs no
top-level `viz`.

* Importing every module of neuroelbow and of its viewers (neuroelbow.viz) leaves
  matplotlib's backend, the environment's RUST_LOG and numba's threading layer as they
  were (a notebook's inline backend survives `import neuroelbow.viz.plots`).
* numba's threading layer is still the fork-safe one wherever the kernels first run:
  a parallel kernel's first call, or setting numba's thread count first (a Dask
  worker's chunk); a layer the user chose is kept.
* The built package holds the viewers as neuroelbow/viz and no top-level viz, and they
  import from it; a source checkout (PYTHONPATH=the checkout) finds neuroelbow.viz too.

Each check runs in a fresh interpreter (an import happens once per process)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# what a user's environment may or may not hold: none of it, so a change shows
CLEAN = {k: v for k, v in os.environ.items() if k not in ("MPLBACKEND", "RUST_LOG", "NUMBA_THREADING_LAYER")}
CLEAN["RERUN_ANALYTICS"] = "false"


def run_py(code, env=None, cwd=None, timeout=300):
    p = subprocess.run([sys.executable, "-c", code], env=CLEAN if env is None else env, cwd=cwd,
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stdout + p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


IMPORT_ALL = r"""
import importlib, json, os, pkgutil
import matplotlib, numba

def state():
    return {"backend": repr(dict.__getitem__(matplotlib.rcParams, "backend")),  # the raw value: not resolved
            "RUST_LOG": os.environ.get("RUST_LOG"), "threading_layer": numba.config.THREADING_LAYER}

before = state()
import neuroelbow
import neuroelbow.viz
names = set()
for pkg in (neuroelbow, neuroelbow.viz):
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        names.add(m.name)
for name in sorted(names):
    importlib.import_module(name)
print(json.dumps({"before": before, "after": state(), "modules": sorted(names)}))
"""


def test_importing_every_module_changes_no_library_setting(tmp_path):
    r = run_py(IMPORT_ALL, cwd=tmp_path)
    mods = set(r["modules"])
    # every layer was imported: the core, its command line, the viewers' figures and recordings
    assert {"neuroelbow.kernels", "neuroelbow.engine", "neuroelbow.cli", "neuroelbow.study",
            "neuroelbow.viz.plots", "neuroelbow.viz.record", "neuroelbow.viz.display"} <= mods, sorted(mods)
    changed = {k: (v, r["after"][k]) for k, v in r["before"].items() if r["after"][k] != v}
    assert not changed, f"importing changed {changed}"


def test_import_neuroelbow_loads_no_heavy_library(tmp_path):
    """`import neuroelbow` and the command line's parser are cheap: numba, MuJoCo, SciPy's
    signal processing, pandas, pyarrow, Dask, tqdm, rerun and matplotlib are imported
    where they are used (ne.Model, a run, a table, a plot), not by the import."""
    heavy = ("numba", "mujoco", "scipy", "pandas", "pyarrow", "dask", "distributed", "tqdm", "rerun", "matplotlib")
    code = ("import json, sys; import neuroelbow; from neuroelbow.cli import build_parser; "
            "build_parser(lazy=True).parse_args(['params']); "
            f"print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r}))))")
    assert run_py(code, cwd=tmp_path) == []
    # the names stay where they were: ne.X and `from neuroelbow import X`, for all of __all__;
    # ne.isometric is the API's function, also once the module neuroelbow.isometric is imported
    code = ("import json, neuroelbow as ne; import neuroelbow.isometric, neuroelbow.scenarios as s; "
            "from neuroelbow import Model, isometric, FIELDS; "
            "print(json.dumps([n for n in ne.__all__ if getattr(ne, n, None) is None] "
            "+ [Model is ne.Model is s.Model, isometric is ne.isometric is s.isometric, FIELDS is ne.FIELDS, "
            "ne.engine.__name__]))")
    assert run_py(code, cwd=tmp_path) == [True, True, True, "neuroelbow.engine"]


FIRST_RUN = r"""
import json, numba, numpy as np
from neuroelbow import engine, kernels as K
import neuroelbow as ne
before = numba.config.THREADING_LAYER
if MODE == "set_num_threads":  # a Dask worker's chunk sets its thread count before any run
    K.set_num_threads(1)
else:
    if MODE == "user":
        numba.config.THREADING_LAYER = "workqueue"
    m = ne.Model()
    keys = engine.trial_keys(0, 0, [0, 1], 2, m.params.pool.n_units)
    engine.run(m.params, m.plant, keys, 20, excitation=np.array([[5.0, 0.0]] * 2))
print(json.dumps([before, numba.config.THREADING_LAYER, numba.threading_layer()]))
"""


@pytest.mark.parametrize("mode", ["run", "set_num_threads"])
def test_the_threading_layer_is_chosen_where_the_kernels_first_run(tmp_path, mode):
    before, config, layer = run_py(f"MODE = {mode!r}\n" + FIRST_RUN, cwd=tmp_path)
    assert before == "default"  # not at import
    # not GNU OpenMP, which aborts a child that forks after a parallel run (multiprocessing, Dask)
    assert config == "forksafe" and layer in ("tbb", "workqueue")


def test_a_threading_layer_the_user_chose_is_kept(tmp_path):
    """Chosen in the environment or in numba.config before the first run, the user's
    layer stays (here workqueue, which numba has everywhere)."""
    env = dict(CLEAN, NUMBA_THREADING_LAYER="workqueue")
    assert run_py("MODE = 'run'\n" + FIRST_RUN, env=env, cwd=tmp_path) == ["workqueue", "workqueue", "workqueue"]
    assert run_py("MODE = 'user'\n" + FIRST_RUN, cwd=tmp_path) == ["default", "workqueue", "workqueue"]


def test_the_viewers_install_as_neuroelbow_viz_not_viz(tmp_path):
    """What an install copies (setuptools' build_py, the files of a wheel) holds the
    viewers as neuroelbow/viz and no top-level viz; they import from there.  (build_py,
    not pip: no network and no `wheel` package needed.)"""
    lib, egg = tmp_path / "lib", tmp_path / "egg"
    egg.mkdir()
    p = subprocess.run([sys.executable, "-c", "import setuptools; setuptools.setup()", "-q", "egg_info",
                        "--egg-base", str(egg), "build_py", "--build-lib", str(lib)],
                       cwd=ROOT, env=CLEAN, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    top = sorted(x.name for x in lib.iterdir())
    assert top == ["neuroelbow"], top
    viz = {x.name for x in (lib / "neuroelbow" / "viz").iterdir()}
    assert {"__init__.py", "display.py", "plots.py", "record.py", "screenshots.py"} <= viz, viz
    code = ("import json, neuroelbow.viz.plots, neuroelbow.viz.record, neuroelbow.viz.display as d; "
            "print(json.dumps(d.__file__))")
    where = run_py(code, env=dict(CLEAN, PYTHONPATH=str(lib)), cwd=tmp_path)
    assert Path(where) == lib / "neuroelbow" / "viz" / "display.py", where


def test_a_source_checkout_finds_neuroelbow_viz(tmp_path):
    """Run from the checkout without installing (PYTHONPATH=the checkout), neuroelbow.viz
    is the checkout's viz/, as in an install."""
    code = ("import json, neuroelbow, neuroelbow.viz.display as d, neuroelbow.viz.plots as p; "
            "print(json.dumps([neuroelbow.__file__, d.__file__, p.__file__]))")
    files = run_py(code, env=dict(CLEAN, PYTHONPATH=str(ROOT)), cwd=tmp_path)
    assert [Path(f) for f in files] == [ROOT / "neuroelbow" / "__init__.py", ROOT / "viz" / "display.py",
                                        ROOT / "viz" / "plots.py"]
