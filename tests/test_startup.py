"""Start-up: a command imports what it runs, when it runs it.

* `import neuroelbow.cli` (what the `neuroelbow` command imports before it parses)
  loads none of SciPy's signal processing or statistics, pandas, pyarrow, Dask,
  rerun or matplotlib (nor numba or MuJoCo).
* `neuroelbow params` (every parameter with its unit and source) and
  `neuroelbow params --list` print tables of the parameters: they load neither
  numba nor MuJoCo (seconds), which only the runs need.  (`params --params X` builds
  the model, whose plant checks the set's plant parameters against the MJCF: MuJoCo.)
* `neuroelbow isometric` runs the kernels: it loads numba and MuJoCo, and still none
  of the libraries above (spectra, tables, clusters, recordings, plots), nor the
  SciPy linear algebra numba's target would import to probe for BLAS
  (neuroelbow.jit.load_target_without_blas_probe); numba still knows BLAS is there,
  and compiles a call that needs it.

Speed is measured by `neuroelbow bench --startup`, not asserted here.  Each check runs
in a fresh interpreter (an import happens once per process)."""

import json
import os
import subprocess
import sys

import pytest

TABLES_AND_VIEWERS = ("scipy.signal", "scipy.stats", "pandas", "pyarrow", "dask", "distributed", "rerun",
                      "matplotlib", "tqdm")
KERNELS = ("numba", "mujoco")
ENV = dict(os.environ, RERUN_ANALYTICS="false")

# run a command line in this interpreter, then print which of the watched modules it imported
RUN = r"""
import contextlib, io, json, sys
from neuroelbow.cli import main
watched = WATCHED
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    rc = main(ARGV) if ARGV is not None else 0
loaded = sorted(w for w in watched if any(m == w or m.startswith(w + ".") for m in sys.modules))
print(json.dumps([rc, loaded]))
"""


def loaded_by(argv, watched=TABLES_AND_VIEWERS + KERNELS, cwd=None):
    """(exit status, the watched modules imported) of `neuroelbow ARGV` run in a fresh
    interpreter (argv None: `import neuroelbow.cli` alone)."""
    code = RUN.replace("WATCHED", repr(tuple(watched))).replace("ARGV", repr(argv))
    p = subprocess.run([sys.executable, "-c", code], env=ENV, cwd=cwd, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    return tuple(json.loads(p.stdout.strip().splitlines()[-1]))


def test_importing_the_cli_loads_no_heavy_library(tmp_path):
    assert loaded_by(None, cwd=tmp_path) == (0, [])


@pytest.mark.parametrize("argv", [["params"], ["params", "--list"]], ids=" ".join)
def test_params_loads_neither_numba_nor_mujoco(tmp_path, argv):
    """The parameter tables need the parameters (NumPy), not the kernels: the command's
    error handling names the kernels' errors without importing their modules."""
    assert loaded_by(argv, cwd=tmp_path) == (0, [])


def test_an_isometric_run_loads_only_the_kernels(tmp_path):
    rc, loaded = loaded_by(["isometric", "--excitation", "20", "--trials", "2", "--duration", "0.05",
                            "--discard", "0"], watched=TABLES_AND_VIEWERS + KERNELS + ("scipy.linalg",), cwd=tmp_path)
    assert (rc, loaded) == (0, sorted(KERNELS))


def test_numba_without_its_blas_probe_still_compiles_blas_calls():
    """The probe's answer is the one numba's own probe gives with SciPy installed, the
    probe itself is back in place, and a function needing BLAS (np.dot of two vectors)
    compiles and is right.  (The same holds if numba's target loaded with its probe in
    this process, before the package's kernels first ran.)"""
    from neuroelbow import jit

    jit.use_threading_layer()
    import numba
    import numba.np.arraymath as arraymath
    import numba.np.linalg as linalg
    import numpy as np

    assert arraymath._HAVE_BLAS is True and arraymath.ensure_blas is linalg.ensure_blas

    @numba.njit(cache=False)
    def dot(a, b):
        return np.dot(a, b)

    a, b = np.arange(5.0), np.arange(5.0) + 1.0
    assert dot(a, b) == float(a @ b) == 40.0


def test_an_error_of_the_kernels_is_one_line_without_importing_them_first(tmp_path):
    """The errors of MuJoCo's and the loop's modules (an MJCF that does not compile) are
    still caught and printed in one line, exit status 2, now that the command line no
    longer imports their modules before it runs a command."""
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    p = subprocess.run([sys.executable, "-m", "neuroelbow.cli", "isometric", "--excitation", "20", "--trials", "1",
                        "--duration", "0.05", "--discard", "0", "--mjcf", str(bad)], env=ENV, cwd=tmp_path,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 2 and "does not compile" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_the_bench_tells_stale_or_missing_bytecode(tmp_path):
    """bench --startup notes when every process would compile the package from source
    (an editable install under PYTHONDONTWRITEBYTECODE: ~0.2 s of each measured process)."""
    import py_compile

    from neuroelbow.bench_processes import bytecode_current

    src = tmp_path / "m.py"
    src.write_text("x = 1\n")
    assert not bytecode_current(src)  # none yet
    py_compile.compile(str(src))
    assert bytecode_current(src)
    src.write_text("x = 12\n")  # another size: the bytecode is stale
    assert not bytecode_current(src)
