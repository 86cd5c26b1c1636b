"""The package's layers, as a contract (grimp reads every import statement, function-level
ones included): no import cycle between modules, and no module importing one of a
higher layer.  A new module must be placed in LAYERS (the test fails for a module it
does not know), so where it sits is decided, not drifted into."""

import grimp
import pytest

# top to bottom; a module may import its own layer's modules (the graph stays acyclic)
# and those of any lower layer, never a higher one
LAYERS = [
    # applications: the package facade, the command line, the benchmark, the screenshots
    {"neuroelbow", "neuroelbow.cli", "neuroelbow.bench", "viz.screenshots"},
    # the viewer layer: recordings, figures (rerun, matplotlib), above the whole core
    {"viz", "viz.record", "viz.plots", "viz.display"},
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
    {"neuroelbow.feedforward", "neuroelbow.flexion_plan", "neuroelbow.isometric", "neuroelbow.cluster",
     "neuroelbow.reference"},
    # the engine: the compiled loop, the plant, the pools
    {"neuroelbow.engine", "neuroelbow.impedance"},
    {"neuroelbow.plant"},
    {"neuroelbow.kernels"},
    {"neuroelbow.pool", "neuroelbow.paramsets"},
    # leaves: parameters, plain measures, files, terminal tables, progress, the version
    {"neuroelbow.registry"},
    {"neuroelbow.params", "neuroelbow.measures", "neuroelbow.io", "neuroelbow.report", "neuroelbow.progress",
     "neuroelbow.version"},
]


@pytest.fixture(scope="module")
def graph():
    return grimp.build_graph("neuroelbow", "viz", include_external_packages=False, cache_dir=None)


def _level():
    return {m: i for i, layer in enumerate(LAYERS) for m in layer}


def test_every_module_has_a_layer(graph):
    missing = sorted(set(graph.modules) - set(_level()))
    assert not missing, f"modules without a layer (add them to LAYERS): {missing}"


def test_no_import_goes_up_a_layer(graph):
    level = _level()
    up = [f"{m} (layer {level[m]}) imports {d} (layer {level[d]})"
          for m in sorted(graph.modules) for d in sorted(graph.find_modules_directly_imported_by(m))
          if m in level and d in level and level[d] < level[m]]
    assert not up, "\n".join(up)


def test_no_import_cycle(graph):
    cycles = []
    for m in sorted(graph.modules):
        for d in graph.find_modules_directly_imported_by(m):
            if d != m and graph.find_shortest_chain(importer=d, imported=m):
                cycles.append(" -> ".join(graph.find_shortest_chain(importer=m, imported=d))
                              + " -> ... -> " + m)
    assert not cycles, "\n".join(sorted(set(cycles)))


def test_the_contract_sees_an_upward_import():
    """The checks see a violation: a graph where a leaf imports the command line."""
    g = grimp.ImportGraph()
    for m in ("neuroelbow.params", "neuroelbow.cli"):
        g.add_module(m)
    g.add_import(importer="neuroelbow.params", imported="neuroelbow.cli")
    g.add_import(importer="neuroelbow.cli", imported="neuroelbow.params")
    level = _level()
    assert level["neuroelbow.params"] > level["neuroelbow.cli"]
    assert g.find_shortest_chain(importer="neuroelbow.cli", imported="neuroelbow.params")
    assert g.find_shortest_chain(importer="neuroelbow.params", imported="neuroelbow.cli")


def test_recording_without_the_viewer_installed_is_one_clear_error(monkeypatch):
    """The core finds the viewer's writer as an entry point; where none is installed,
    record() says so in one line instead of importing the viewer."""
    import importlib.metadata

    from neuroelbow import results

    assert results.recording_writer().__module__.endswith("record")  # the installed viewer's
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group=None: [])
    with pytest.raises(RuntimeError, match="no recording writer is installed"):
        results.recording_writer()
