"""Compile ahead: with numba's cache cold, a helper process compiles the motor-unit
kernel while the command loads its model and compiles the rest.

A first run compiles the closed loop (kernels.closed_loop_block) for ~6-7 s of its
~10 s, one function after another in one thread: numba compiles a function's callees
before the function, and holds one lock while it does.  The unit kernel
(muscle_kernels.muscles_step_trial) is ~2-3 s of it and needs nothing the run knows:
its argument types are fixed (unit_kernel_signature).  So a command that runs the loop
starts, before its own imports, a helper Python process that compiles that kernel
into numba's cache (the one this process uses: the environment is inherited); this
process meanwhile imports, builds its trials and compiles the kernels it needs first,
then compiles the surface EMG's kernel (kernels.add_muaps) and waits for the helper
(kernels.closed_loop calls wait) before it compiles the loop, which then loads the
unit kernel from the cache: the code it would have compiled itself, bit for bit
(numba's cache is keyed by the function's source and the argument types).

Only where the cache looks cold (likely_cold: the unit kernel's cache index is missing
or older than its source); a warm start spawns nothing.  Off with the environment
variable NEUROELBOW_COMPILE_AHEAD=0, and under NUMBA_DISABLE_JIT.  The helper ends
when it has compiled, or when this process ends (its standard input, a pipe from
this process, closes: the "lifeline"), or at stop(); it ignores Ctrl-C (the terminal
sends it to the whole process group; this process handles it).  Whatever goes wrong in
the helper only costs time: the loop's compile then compiles the kernel itself.

Measured by `neuroelbow bench --startup` (the cold protocol) and by the comparison in
docs/performance.md#compile-ahead.  This module imports no numba until the helper
runs, so the command line can start the helper before its own imports.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

ENV = "NEUROELBOW_COMPILE_AHEAD"

_PACKAGE = Path(__file__).resolve().parent
UNIT_KERNEL_SOURCE = _PACKAGE / "muscle_kernels.py"
UNIT_KERNEL_NAME = "muscle_kernels.muscles_step_trial"

_helper: subprocess.Popen | None = None
_lock = threading.Lock()


def enabled() -> bool:
    """Compile-ahead is on: not switched off (NEUROELBOW_COMPILE_AHEAD=0) and numba's JIT
    not disabled (NUMBA_DISABLE_JIT)."""
    return (os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "no", "off")
            and os.environ.get("NUMBA_DISABLE_JIT", "0").strip() in ("", "0"))


def cache_dirs(source: Path = UNIT_KERNEL_SOURCE) -> list[Path]:
    """Where numba's cache may keep the compiled functions of source, in the order of
    its cache locators (numba.core.caching): NUMBA_CACHE_DIR when set (a subdirectory
    named after the source's directory and its SHA-1); else the source's __pycache__,
    then the user-wide cache (numba uses the first it can write; both are looked in).
    tests/test_compile_ahead.py checks this against numba's own cache path."""
    src = os.path.abspath(source)
    parent = os.path.dirname(src)
    sub = f"{os.path.basename(parent)}_{hashlib.sha1(parent.encode()).hexdigest()}"
    user = os.environ.get("NUMBA_CACHE_DIR", "")
    if user:
        return [Path(os.path.abspath(user)) / sub]
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return [Path(parent) / "__pycache__", Path(xdg) / "numba" / sub]


def likely_cold() -> bool:
    """The unit kernel is not in numba's cache: no cache index of it in cache_dirs() is
    at least as new as its source.  A guess from file names and times, without
    importing numba (which takes a start-up's first ~0.5 s): a wrong guess costs time,
    never a result (a needless helper loads the kernel from the cache and ends; a
    missed one leaves the loop to compile it)."""
    tag = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
    try:
        src_mtime = UNIT_KERNEL_SOURCE.stat().st_mtime
    except OSError:
        return False
    for d in cache_dirs():
        try:
            for index in d.glob(f"{UNIT_KERNEL_NAME}-*.{tag}.nbi"):
                if index.stat().st_mtime >= src_mtime:
                    return False
        except OSError:
            continue
    return True


def start() -> bool:
    """Start the helper (once per process) if compile-ahead is on and the cache looks
    cold; True if one is running.  Call it before the imports a command makes (the
    command line does, for the commands that run the loop)."""
    global _helper
    with _lock:
        if _helper is not None:
            return _helper.poll() is None
        if not enabled() or not likely_cold():
            return False
        code = (f"import sys; sys.path.insert(0, {str(_PACKAGE.parent)!r}); "
                "from neuroelbow.compile_ahead import _helper_main; _helper_main()")
        try:
            _helper = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        except OSError:
            return False
        return True


def helper() -> subprocess.Popen | None:
    """This process's helper (a subprocess.Popen), if one was started: its returncode
    is 0 once it compiled (or loaded) the unit kernel."""
    return _helper


def pending() -> bool:
    """A helper was started and not yet waited for (it may have finished)."""
    return _helper is not None and _helper.stdin is not None and not _helper.stdin.closed


def wait() -> None:
    """Wait for the helper to end (nothing if none is running): then the unit kernel
    is in numba's cache, unless the helper failed, which only costs the time."""
    h = _helper
    if h is None or h.stdin is None or h.stdin.closed:
        return
    try:
        h.wait()
    except BaseException:  # Ctrl-C / SIGTERM while waiting: the helper ends with us
        stop()
        raise
    _close(h)


def stop() -> None:
    """End the helper if it still runs (a command that ends before its loop)."""
    h = _helper
    if h is None:
        return
    if h.poll() is None:
        h.kill()
        h.wait()
    _close(h)


def _close(h) -> None:
    try:
        h.stdin.close()
    except (OSError, ValueError):
        pass


def unit_kernel_signature() -> tuple:
    """The numba argument types with which the closed loop calls
    muscle_kernels.muscles_step_trial: (trial int64, t and dt float64, e, l_mtc, v_mtc
    (M,) float64, MuscleIn, UnitState, force (M,) float64), built from example groups
    of the dtypes engine.run gives them (their sizes do not enter the types).
    tests/test_compile_ahead.py checks them against a run's."""
    import numba
    import numpy as np

    from .kernel_inputs import MuscleIn, UnitState

    z2, z3, u3 = np.zeros((2, 1)), np.zeros((1, 2, 1)), np.zeros((1, 2, 1), np.uint64)
    mus = MuscleIn(rte=z2, fmax=z2, kse=z2, keys=u3, mp=np.zeros(1), isi_cv=np.zeros(2),
                   rate_mode=np.zeros(2, np.uint8))
    st = UnitState(g=z3, l=z3, n=z3, tn=z3, c=u3, out_f=z3, out_q=z3, out_s=np.zeros((1, 2, 1), np.uint8),
                   out_j=z3, ci=np.zeros((1, 2, 2)), ts=z3)
    v = np.zeros(2)
    return tuple(numba.typeof(a) for a in (np.int64(0), 0.0, 0.0, v, v, v, mus, st, v))


def _lifeline() -> None:
    try:
        while sys.stdin.buffer.read(4096):
            pass
    except (OSError, ValueError):
        pass
    os._exit(0)


def _helper_main() -> None:
    """The helper process: compile (or load) the unit kernel into numba's cache, then
    end; end at once when the process that started it ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_lifeline, name="neuroelbow-lifeline", daemon=True).start()
    status = 0
    try:
        from .muscle_kernels import muscles_step_trial

        muscles_step_trial.compile(unit_kernel_signature())
    except BaseException:  # noqa: BLE001 - only time is lost: the loop compiles it itself
        status = 1
    os._exit(status)  # no interpreter teardown under the lifeline's blocking read
