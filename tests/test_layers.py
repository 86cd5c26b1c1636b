"""The package's layers, as a contract (grimp reads every import statement, function-level
ones included): no import cycle between modules, and no module importing one of a
higher layer.  A new module must be placed in LAYERS (the test fails for a module it
does not know), so where it sits is decided, not drifted into."""

import pytest

# top to bottom; a module may import its own layer's modules (the graph stays acyclic)
# and those of any lower layer, never a higher one
LAYERS = [
    # applications: the package facade, the command line, the benchmark, the screenshots
    {"neuroelbow", "neuroelbow.cli", "neuroelbow.viz.screenshots"},
    {"neuroelbow.commands", "neuroelbow.bench"},
    {"neuroelbow.bench_processes"},
    # the viewer layer: recordings, figures (rerun, matplotlib), above the whole core
    {"neuroelbow.viz", "neuroelbow.viz.record", "neuroelbow.viz.plots"},
    {"neuroelbow.viz.viewer", "neuroelbow.viz.kinematics"},
    {"neuroelbow.viz.display"},
    # replay re-runs the scenarios; the scenarios' sweep runs as a study
    {"neuroelbow.replayer"},
    {"neuroelbow.scenarios"},
    {"neuroelbow.study"},
    {"neuroelbow.study_chunks", "neuroelbow.study_resume", "neuroelbow.study_analysis"},
    {"neuroelbow.study_tables"},
    {"neuroelbow.study_spec"},
    # the Python API's parts (the viewer's recording writer is an entry point, not an import)
    {"neuroelbow.results", "neuroelbow.inputs"},
    {"neuroelbow.model"},
    # the slow flexion and the isometric experiment
    {"neuroelbow.movement"},
    {"neuroelbow.flexion_analysis"},
    {"neuroelbow.flexion_inputs", "neuroelbow.flexion_measures"},
    {"neuroelbow.feedforward", "neuroelbow.internal_model", "neuroelbow.flexion_plan", "neuroelbow.isometric",
     "neuroelbow.cluster",
     "neuroelbow.reference"},
    # the engine: the compiled loop, the plant, the pools
    {"neuroelbow.engine", "neuroelbow.impedance", "neuroelbow.fields", "neuroelbow.controllers"},
    {"neuroelbow.plant", "neuroelbow.emg"},
    {"neuroelbow.kernels"},
    {"neuroelbow.ccalls"},
    {"neuroelbow.muscle_kernels"},
    {"neuroelbow.kernel_inputs"},
    {"neuroelbow.control_kernels"},
    {"neuroelbow.pool", "neuroelbow.paramsets", "neuroelbow.jit", "neuroelbow.compile_ahead"},
    # leaves: parameters, plain measures, files, terminal tables, progress, the version
    {"neuroelbow.registry", "neuroelbow.build", "neuroelbow.dask_worker", "neuroelbow.plan_store"},
    {"neuroelbow.params", "neuroelbow.measures", "neuroelbow.io", "neuroelbow.report", "neuroelbow.progress",
     "neuroelbow.version"},
    # the one validation mechanism (and the error it raises), beneath everything that checks a value
    {"neuroelbow.checks"},
]


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    """{module: [the modules it imports]}, of the package as it is laid out installed
    (neuroelbow/viz inside neuroelbow/): a copy of the imported package, with the viewer
    package put inside it where a source checkout or an editable install keeps it
    beside (viz/), read by grimp in a fresh interpreter."""
    import json
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    import neuroelbow
    import neuroelbow.viz

    d = tmp_path_factory.mktemp("layers")
    skip = shutil.ignore_patterns("__pycache__")
    shutil.copytree(Path(neuroelbow.__file__).parent, d / "neuroelbow", ignore=skip)
    if not (d / "neuroelbow" / "viz").exists():
        shutil.copytree(Path(neuroelbow.viz.__file__).parent, d / "neuroelbow" / "viz", ignore=skip)
    code = ("import grimp, json; g = grimp.build_graph('neuroelbow', include_external_packages=False, "
            "cache_dir=None); print(json.dumps({m: sorted(g.find_modules_directly_imported_by(m)) "
            "for m in g.modules}))")
    r = subprocess.run([sys.executable, "-c", code], cwd=d, env={**os.environ, "PYTHONPATH": str(d)},
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    g = json.loads(r.stdout)
    assert "neuroelbow.viz.record" in g and "neuroelbow.cli" in g  # the whole package was read
    return g


def _level():
    return {m: i for i, layer in enumerate(LAYERS) for m in layer}


def test_every_module_has_a_layer(graph):
    missing = sorted(set(graph) - set(_level()))
    assert not missing, f"modules without a layer (add them to LAYERS): {missing}"


def test_no_import_goes_up_a_layer(graph):
    level = _level()
    up = [f"{m} (layer {level[m]}) imports {d} (layer {level[d]})"
          for m in sorted(graph) for d in graph[m] if m in level and d in level and level[d] < level[m]]
    assert not up, "\n".join(up)


def _cycles(graph: dict) -> list[list[str]]:
    """The import cycles of graph {module: [imported]}: its strongly connected
    components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle(graph):
    cycles = _cycles(graph)
    assert not cycles, "\n".join(" <-> ".join(c) for c in cycles)


def test_the_contract_sees_a_violation():
    """The checks see what they look for: a leaf importing the command line is an
    upward import and, with the command line importing the leaf, a cycle."""
    bad = {"neuroelbow.params": ["neuroelbow.cli"], "neuroelbow.cli": ["neuroelbow.params"]}
    level = _level()
    assert level["neuroelbow.params"] > level["neuroelbow.cli"]
    assert _cycles(bad) == [["neuroelbow.cli", "neuroelbow.params"]]
    assert _cycles({"a": ["b"], "b": ["c"], "c": []}) == []


def test_recording_without_the_viewer_installed_is_one_clear_error(monkeypatch):
    """The core finds the viewer's writer as an entry point; where none is installed,
    record() says so in one line instead of importing the viewer."""
    import importlib.metadata

    from neuroelbow import results

    assert results.recording_writer().__module__.endswith("record")  # the installed viewer's
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group=None: [])
    with pytest.raises(RuntimeError, match="no recording writer is installed"):
        results.recording_writer()


def test_no_source_file_over_600_lines():
    """Modules stay cut along their seams: no source file of the package (the viewer
    layer included) over 600 lines."""
    from pathlib import Path

    import neuroelbow
    import neuroelbow.viz

    files = {*Path(neuroelbow.__file__).parent.glob("*.py"), *Path(neuroelbow.viz.__file__).parent.glob("*.py")}
    long = {f.name: n for f in files if (n := len(f.read_text().splitlines())) > 600}
    assert len(files) > 30 and not long, long
