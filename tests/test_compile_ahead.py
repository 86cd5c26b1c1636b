"""Compile-ahead (neuroelbow.compile_ahead): with numba's cache cold, a helper process
compiles the motor-unit kernel while the command does the rest.

* The guess of where numba caches is numba's own (checked against a dispatcher's
  cache path).
* The unit kernel behind its C signature (ccalls.unit_step_c, which the loop calls
  through its address) steps the units exactly as muscles_step_trial does.
* A cold run of the command line starts the helper, the loop then loads the unit
  kernel from the cache (a cache hit, not a second compile) and prints exactly what
  a warm run prints.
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
    from neuroelbow import kernels as K

    assert os.path.abspath(K.closed_loop_block.stats.cache_path) in [str(d) for d in CA.cache_dirs()]


def test_the_cache_directory_under_numba_cache_dir_is_numbas(tmp_path):
    code = ("import json; from neuroelbow import kernels as K, compile_ahead as CA; "
            "print(json.dumps([K.closed_loop_block.stats.cache_path, [str(d) for d in CA.cache_dirs()]]))")
    p = subprocess.run([sys.executable, "-c", code], env=dict(ENV, NUMBA_CACHE_DIR=str(tmp_path / "nc")),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    numba_path, ours = json.loads(p.stdout.strip().splitlines()[-1])
    assert ours == [numba_path]


def _units(seed, excitation):
    """Three trials' units at equilibrium for the excitations (T, 2), their keys from
    seed, at lengths a little apart; with the surface EMG's discharge times recorded
    and the common input's state (so all 18 arrays are full)."""
    import numpy as np

    from neuroelbow import engine, kernels as K

    m = ne.Model()
    keys = engine.trial_keys(seed, engine.STREAM_LEVELS, range(3), 2, m.params.pool.n_units)
    lm = np.full((3, 2), m.params.muscle.l_mtc_ref_m) + np.array([[0.0], [1e-3], [-1e-3]])
    st, (rte, fmax, kse), mp = engine.build_state(m.params, keys, excitation, lm, dt=m.plant.dt)
    mus = K.conform(K.MuscleIn(rte=rte, fmax=fmax, kse=kse, keys=keys, mp=mp, isi_cv=np.full(2, 0.2),
                               rate_mode=np.zeros(2, np.uint8)))
    return mus, st, lm, m.plant.dt


def test_the_unit_kernels_c_form_steps_the_units_as_muscles_step_trial_does():
    """One state stepped 300 steps by muscles_step_trial (called from Python) and a copy
    by unit_step_c (called through its C function, ctypes, over unit_tables): every
    array of the state and every force bit for bit the same, on trials whose units
    discharge (the noise, first phases and refractory floor all taken)."""
    import ctypes

    import numpy as np

    from neuroelbow import ccalls as C, kernels as K

    mus, st, lm, dt = _units(7, np.array([[30.0, 10.0], [60.0, 0.0], [5.0, 90.0]]))
    twin = K.UnitState(*(a.copy() for a in st))
    addrs, dims = C.unit_tables(mus, twin)
    fn = C.unit_step_cfunc().ctypes
    e = np.array([30.0, 10.0])
    vm = np.array([1e-3, -1e-3])
    ptr = lambda a: a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
    spikes = 0
    for k in range(300):
        for i in range(3):
            f_a, f_b = np.zeros(2), np.zeros(2)
            lmi = np.ascontiguousarray(lm[i])
            K.muscles_step_trial(np.int64(i), k * dt, dt, e, lmi, vm, mus, st, f_a)
            fn(i, k * dt, dt, ptr(e), ptr(lmi), ptr(vm), addrs.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
               dims.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)), ptr(f_b))
            assert f_a.tobytes() == f_b.tobytes(), (k, i, f_a, f_b)
        spikes += int(st.out_s.sum())
    assert spikes > 100, spikes
    for name, a, b in zip(K.UnitState._fields, st, twin):
        assert a.tobytes() == b.tobytes(), name


def test_the_unit_arrays_are_the_groups_fields():
    """UNIT_ARRAYS, which unit_step_c rebuilds positionally, has one entry per field of
    MuscleIn and UnitState, of the dtype and dimensions engine.run gives each."""
    import numpy as np

    from neuroelbow import ccalls as C, kernels as K

    mus, st, _, _ = _units(1, np.array([[10.0, 10.0]] * 3))
    assert len(C.UNIT_ARRAYS) == len(K.MuscleIn._fields) + len(K.UnitState._fields)
    codes = {np.dtype(np.float64): "F", np.dtype(np.uint64): "Q", np.dtype(np.uint8): "B"}
    assert [(codes[a.dtype], a.ndim) for a in (*mus, *st)] == list(C.UNIT_ARRAYS)


def test_the_unit_tables_refuse_an_array_of_another_kind():
    import numpy as np

    from neuroelbow import ccalls as C

    mus, st, _, _ = _units(1, np.array([[10.0, 10.0]] * 3))
    with pytest.raises(ValueError, match="UnitState.c: a int64 array"):
        C.unit_tables(mus, st._replace(c=st.c.astype(np.int64)))
    with pytest.raises(ValueError, match="UnitState.g: "):
        C.unit_tables(mus, st._replace(g=np.asfortranarray(st.g)))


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


def test_an_index_older_than_its_source_is_cold(monkeypatch, tmp_path):
    """A cache index of the unit kernel from before its source changed (numba would
    find its stamp stale) counts as cold; one written after it, as warm."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    (d,) = CA.cache_dirs()
    d.mkdir(parents=True)
    tag = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
    index = d / f"{CA.UNIT_KERNEL_NAME}-1.{tag}.nbi"
    index.write_bytes(b"")
    src = CA.UNIT_KERNEL_SOURCE.stat().st_mtime
    os.utime(index, (src - 10, src - 10))
    assert CA.likely_cold()
    os.utime(index, (src + 10, src + 10))
    assert not CA.likely_cold()


RUN = r"""
import contextlib, io, json, sys
from neuroelbow.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    rc = main(ARGV)
from neuroelbow import ccalls as C, compile_ahead as CA, kernels as K
h = CA.helper()
loaded = C.unit_step_cfunc.cache_info().currsize
print(json.dumps({"rc": rc, "out": out.getvalue(), "helper": None if h is None else h.returncode,
                  "unit_hits": C.unit_step_cfunc().cache_hits if loaded else None,
                  "loop_misses": sum(K.closed_loop_block.stats.cache_misses.values())}))
"""


def _run(argv, cache, **env):
    p = subprocess.run([sys.executable, "-c", RUN.replace("ARGV", repr(argv))], capture_output=True, text=True,
                       env=dict(ENV, NUMBA_CACHE_DIR=str(cache), **env), timeout=900)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_a_cold_run_loads_the_unit_kernel_the_helper_compiled(tmp_path):
    """An empty cache: the helper ran and succeeded, and the command, which compiled the
    loop meanwhile, found the unit kernel in the cache (a hit: it did not compile it
    again); a second, warm run starts no helper, loads both and prints the same."""
    cold = _run(ARGV, tmp_path)
    assert cold["rc"] == 0 and cold["helper"] == 0, cold
    assert cold["unit_hits"] == 1 and cold["loop_misses"] == 1, cold
    warm = _run(ARGV, tmp_path)
    assert warm["rc"] == 0 and warm["helper"] is None, warm
    assert warm["unit_hits"] == 1 and warm["loop_misses"] == 0, warm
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


def _running(pid: int) -> bool:
    """pid is a live process: it exists and is not a zombie (an orphan whose exit a
    container's init has not collected yet has ended all the same)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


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
        if not _running(pid):
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"helper {pid} still runs 30 s after its parent ended")
    assert time.monotonic() - t0 < 2.5
    assert not list(tmp_path.rglob("*.nbi")), "it ended before writing the cache"


HOLD = r"""
import os, signal, sys, threading, time
import numba
from neuroelbow.jit import hold_signals_while_compiling
hold_signals_while_compiling()
SIG = getattr(signal, sys.argv[1])
class Stop(BaseException):
    pass
if SIG == signal.SIGTERM:
    def on_term(s, f):
        raise Stop()
    signal.signal(signal.SIGTERM, on_term)
src = "def f(x):\n    s = 0.0\n" + "".join(f"    s += x * {k} - (x / {k + 1}) ** 2\n" for k in range(150)) + "    return s\n"
ns = {}
exec(src, ns)
f = numba.njit(cache=False)(ns["f"])
threading.Timer(0.3, lambda: os.kill(os.getpid(), SIG)).start()
t0 = time.perf_counter()
try:
    f(1.0)
    print("not interrupted")
except (KeyboardInterrupt, Stop) as e:
    # the compile finished before the exception: f is compiled and right
    print(type(e).__name__, len(f.signatures), f(2.0) == ns["f"](2.0), f"{time.perf_counter() - t0:.2f}")
"""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_during_a_compile_acts_once_the_compile_is_done(sig, tmp_path):
    """A signal that comes while the main thread compiles (a function whose compile takes
    ~1-2 s, signalled after 0.3 s) is held until numba's compiler lock is released and
    then raised by its own handler: KeyboardInterrupt, or the program's SIGTERM handler's
    exception, and the function is compiled whole and right (raised inside numba's
    compiler, it broke its state or was swallowed by an LLVM callback)."""
    p = subprocess.run([sys.executable, "-c", HOLD, sig], capture_output=True, text=True, timeout=600,
                       env=dict(ENV, NUMBA_CACHE_DIR=str(tmp_path)))
    assert p.returncode == 0, p.stderr
    name, nsig, right, _ = p.stdout.split()
    assert (name, nsig, right) == ("KeyboardInterrupt" if sig == "SIGINT" else "Stop", "1", "True"), p.stdout
