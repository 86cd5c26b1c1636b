"""Compile-ahead (neuroelbow.compile_ahead): with numba's cache cold, a helper process
compiles the motor-unit kernel while the command does the rest.

* The guess of where numba caches, and of the kernel's argument types, is numba's
  own (checked against the dispatcher's cache path and against a run's loop).
* A cold run of the command line starts the helper, the loop then loads the unit
  kernel from the cache (a cache hit, not a second compile), compiles the EMG's
  kernel once, and prints exactly what a warm run prints.
* A warm cache starts no helper; NEUROELBOW_COMPILE_AHEAD=0 starts none; the helper
  ends when the process that started it ends, even mid-compile, and when a
  command stops before its loop.

Its speed is measured by `neuroelbow bench --startup` (the cold protocol), not here.
"""

import json
import os
import subprocess
import sys
import time

import pytest

import neuroelbow as ne
from neuroelbow import compile_ahead as CA

ENV = dict(os.environ, RERUN_ANALYTICS="false")
ARGV = ["isometric", "--excitation", "10", "--trials", "2", "--duration", "0.05", "--discard", "0"]


def test_the_cache_directories_include_numbas_own():
    from neuroelbow import muscle_kernels as MK

    assert os.path.abspath(MK.muscles_step_trial.stats.cache_path) in [str(d) for d in CA.cache_dirs()]


def test_the_cache_directory_under_numba_cache_dir_is_numbas(tmp_path):
    code = ("import json; from neuroelbow import muscle_kernels as MK, compile_ahead as CA; "
            "print(json.dumps([MK.muscles_step_trial.stats.cache_path, [str(d) for d in CA.cache_dirs()]]))")
    p = subprocess.run([sys.executable, "-c", code], env=dict(ENV, NUMBA_CACHE_DIR=str(tmp_path / "nc")),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    numba_path, ours = json.loads(p.stdout.strip().splitlines()[-1])
    assert ours == [numba_path]


def test_the_unit_kernels_signature_is_the_one_the_loop_calls_it_with():
    """The groups' types in the loop's own signature (a run of this process, compiled
    or loaded) are the example's, and the per-muscle vectors are the arrays np.empty
    makes in the loop; the scalars are what numba types the loop's trial index, t and dt."""
    import numba
    import numpy as np

    from neuroelbow import kernels as K

    ne.isometric(ne.Model(), excitation=[10.0], trials=1, duration_s=0.02, discard_s=0.0)
    sig = CA.unit_kernel_signature()
    loops = K.closed_loop_block.signatures
    assert loops and all(s[6] == sig[6] and s[7] == sig[7] for s in loops), (loops, sig)
    assert sig[:6] + sig[8:] == (numba.int64, numba.float64, numba.float64) + (numba.typeof(np.empty(2)),) * 4


def test_a_warm_cache_starts_no_helper_and_a_cold_one_is_seen(monkeypatch, tmp_path):
    ne.isometric(ne.Model(), excitation=[10.0], trials=1, duration_s=0.02, discard_s=0.0)  # this cache is warm
    assert not CA.likely_cold()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert CA.likely_cold()
    monkeypatch.setenv(CA.ENV, "0")
    assert not CA.enabled()
    monkeypatch.setenv(CA.ENV, "1")
    monkeypatch.setenv("NUMBA_DISABLE_JIT", "1")
    assert not CA.enabled()


RUN = r"""
import contextlib, io, json, sys
from neuroelbow.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    rc = main(ARGV)
from neuroelbow import compile_ahead as CA, kernels as K, muscle_kernels as MK
h = CA.helper()
print(json.dumps({"rc": rc, "out": out.getvalue(), "helper": None if h is None else h.returncode,
                  "unit_hits": sum(MK.muscles_step_trial.stats.cache_hits.values()),
                  "unit_misses": sum(MK.muscles_step_trial.stats.cache_misses.values()),
                  "emg_kernels": len(K.add_muaps.signatures) + sum(K.add_muaps.stats.cache_hits.values())}))
"""


def _run(argv, cache, **env):
    p = subprocess.run([sys.executable, "-c", RUN.replace("ARGV", repr(argv))], capture_output=True, text=True,
                       env=dict(ENV, NUMBA_CACHE_DIR=str(cache), **env), timeout=900)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_cold_run_loads_the_unit_kernel_the_helper_compiled(tmp_path):
    """An empty cache: the helper ran and succeeded, the loop's compile found the unit
    kernel in the cache (a hit, no miss: it did not compile it again) and compiled the
    EMG's kernel once; a second, warm run starts no helper and prints the same."""
    cold = _run(ARGV, tmp_path)
    assert cold["rc"] == 0 and cold["helper"] == 0, cold
    assert (cold["unit_hits"], cold["unit_misses"]) == (1, 0), cold
    assert cold["emg_kernels"] == 1, cold
    warm = _run(ARGV, tmp_path)
    assert warm["rc"] == 0 and warm["helper"] is None, warm
    assert warm["out"] == cold["out"]


def test_switched_off_no_helper_is_started(tmp_path):
    r = _run(["params", "--list"], tmp_path)  # a command without the loop: none either
    assert r["helper"] is None
    r = _run(ARGV[:1] + ["--excitation", "-5"], tmp_path, NEUROELBOW_COMPILE_AHEAD="0")
    assert r["rc"] == 2 and r["helper"] is None, r


def test_a_command_that_stops_before_its_loop_ends_its_helper(tmp_path):
    """Bad input, refused after the helper started (an empty cache): the command
    returns with the helper ended, not left compiling."""
    r = _run(ARGV[:1] + ["--excitation", "-5"], tmp_path)
    assert r["rc"] == 2 and r["helper"] is not None and r["helper"] != 0, r


PARENT = r"""
import os, sys, time
from neuroelbow import compile_ahead as CA
assert CA.start()
print(CA.helper().pid, flush=True)
time.sleep(float(sys.argv[1]))
os._exit(0)
"""


def test_the_helper_ends_with_the_process_that_started_it(tmp_path):
    """The parent ends (here abruptly, os._exit) while its helper compiles into an
    empty cache: the helper sees its lifeline close and ends within a second or so
    (GIL switches every 5 ms even in numba's compiler), not after its compile (~3 s)."""
    p = subprocess.run([sys.executable, "-c", PARENT, "1.0"], env=dict(ENV, NUMBA_CACHE_DIR=str(tmp_path)),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    pid = int(p.stdout.strip())
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"helper {pid} still runs 30 s after its parent ended")
    assert time.monotonic() - t0 < 2.5
    assert not list(tmp_path.rglob("*.nbi")), "it ended before writing the cache"
