"""The `slow` marker: registered (an unknown or misspelled marker is an error, so a
`@pytest.mark.slwo` cannot silently mark nothing), carried by the tests that take more
than ~10 s, and selecting nothing away by default: `pytest` (CI's .ci/run) runs every
test; `pytest -m "not slow"` is the quick local run."""

import ast
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PYTEST_INI = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]

# The tests CI's `--durations` listed above ~10 s (a clean-clone .ci/run on 2 cores), and
# test_errors' catalogue and test_ce_update's two-time-step flexion (18 s fixture, both of
# its users) measured so on the same machine.  A name[id] is one parametrized case.
SLOW = [
    "test_examples.py::test_slow_flexion_question",
    "test_examples.py::test_feedforward_tracking",
    "test_examples.py::test_sweep_dataframe",
    "test_dask_edges.py::test_sigkill_of_view_web_takes_its_rerun_server_with_it",
    "test_errors.py::test_catalogue_shows_what_the_command_prints",
    "test_cli.py::test_flex_and_sweep_json_shape",
    "test_cli.py::test_rrd_flags_write_verified_recordings",
    "test_study.py::test_a_dead_worker_loses_only_its_chunk",
    "test_study.py::test_a_study_learns_each_plan_once",
    "test_study.py::test_dask_local2_equals_local",
    "test_ce_update.py::test_flexion_20deg_s_time_step_within_sampling_error",
    "test_ce_update.py::test_flexion_20deg_s_each_trial_converged_at_1ms",
    "test_ce_update.py::test_eccentric_force_converges_with_the_time_step[20]",
    "test_trust.py::test_json_records_the_mjcf_and_replays_from_anywhere",
    "test_reproducibility.py::test_replay_from_own_json_is_identical[flex]",
    "test_movement.py::test_mechanisms_are_off_by_default_and_do_what_they_say",
    "test_readme_python.py::test_guide_python_blocks_run",
    "test_study_edges.py::test_interrupted_the_moment_the_recorded_chunks_part_appears",
    "test_feedforward.py::test_feedforward_alone_tracks_the_plan[2.0]",
    "test_passive.py::test_passive_set_flexion_at_2_deg_s_finishes_and_tracks",
]


def is_slow_mark(node) -> bool:
    """`pytest.mark.slow` (bare or called)."""
    node = node.func if isinstance(node, ast.Call) else node
    return ast.unparse(node) == "pytest.mark.slow"


def slow_params(fn: ast.FunctionDef) -> list[str]:
    """The source of the first argument of every pytest.param(..., marks=pytest.mark.slow)
    in fn's parametrize decorators."""
    out = []
    for dec in fn.decorator_list:
        for node in ast.walk(dec):
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "pytest.param" and any(
                    k.arg == "marks" and is_slow_mark(k.value) for k in node.keywords):
                out.append(ast.unparse(node.args[0]))
    return out


def test_slow_is_registered_and_unknown_markers_are_errors(pytestconfig):
    assert any(m.split(":")[0].strip() == "slow" for m in pytestconfig.getini("markers"))
    assert "--strict-markers" in shlex.split(PYTEST_INI["addopts"])


def test_the_default_run_runs_every_test():
    """Nothing in the configuration deselects: no -m, -k, --deselect or --ignore in
    addopts, and CI runs a bare `pytest`."""
    opts = shlex.split(PYTEST_INI["addopts"])
    assert not [o for o in opts if o.startswith(("-m", "-k", "--deselect", "--ignore"))], opts
    ci = (ROOT / ".ci" / "run").read_text()
    runs = [ln for ln in ci.splitlines() if "pytest" in ln and not ln.lstrip().startswith("#")]
    assert runs and all(ln.rstrip().endswith("&& pytest") for ln in runs), runs


def test_a_misspelled_marker_fails_the_run_under_the_project_config(tmp_path):
    (tmp_path / "test_m.py").write_text("import pytest\n\n\n@pytest.mark.slow\ndef test_ok():\n    pass\n\n\n"
                                        "@pytest.mark.slwo\ndef test_typo():\n    pass\n")
    p = subprocess.run([sys.executable, "-m", "pytest", "-c", str(ROOT / "pyproject.toml"), "--rootdir",
                        str(tmp_path), "-p", "no:cacheprovider", "-n", "0", str(tmp_path / "test_m.py")],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode != 0 and "'slwo' not found in `markers`" in p.stdout + p.stderr, p.stdout + p.stderr


def test_the_slow_tests_are_marked():
    """Each SLOW test has @pytest.mark.slow; a name[x] case, a
    pytest.param(x..., marks=pytest.mark.slow) in its parametrize."""
    unmarked = []
    for entry in SLOW:
        file, name = entry.split("::")
        name, _, case = name.partition("[")
        case = case.rstrip("]")
        tree = ast.parse((ROOT / "tests" / file).read_text())
        fn, = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == name]
        if any(is_slow_mark(d) for d in fn.decorator_list):
            continue
        if case and any(case in src for src in slow_params(fn)):
            continue
        unmarked.append(entry)
    assert not unmarked, f"slow tests without @pytest.mark.slow: {unmarked}"
