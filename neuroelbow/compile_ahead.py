"""Compile ahead: with numba's cache cold, a helper process compiles the motor-unit
kernel while the command loads its model and compiles the loop.

A first run spends most of its time compiling, and numba compiles one function after
another in one thread, a function's callees before it, under one lock.  The closed
loop (kernels.closed_loop_block) calls the unit kernel (ccalls.unit_step_c, the
C-callable form of muscle_kernels.muscles_step_trial: ~3 s to compile) through its
address, not as a callee, so the two compile apart, and the unit kernel's types are
fixed (a C signature).  A command that runs the loop starts, before its own imports, a
helper Python process that compiles the unit kernel into numba's cache (the one this
process uses: the environment is inherited); this process meanwhile imports, builds
its trials and compiles the kernels it needs, the loop among them, and waits for the
helper only before it runs the loop (kernels.closed_loop calls wait), then loads the
unit kernel from the cache: the code it would have compiled itself, bit for bit
(numba's cache is keyed by the function's source and types).

Only where the cache looks cold (likely_cold: the unit kernel's cache index is missing
or older than its source); a warm start spawns nothing.  Off with the environment
variable NEUROELBOW_COMPILE_AHEAD=0, and under NUMBA_DISABLE_JIT.  The helper ends
when it has compiled, or when this process ends (its standard input, a pipe from
this process, closes: the "lifeline"), or at stop(); it ignores Ctrl-C (the terminal
sends it to the whole process group; this process handles it).  Whatever goes wrong in
the helper only costs time: the loop's first run then compiles the unit kernel itself.

Measured in docs/performance.md#compile-ahead and by `neuroelbow bench --startup`
(the cold protocol).  This module imports no numba until the helper runs, so the
command line can start the helper before its own imports.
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
# the unit kernel: its source, the name numba caches it under, and what compiles it
# (named, not imported: this module stays beneath the kernels, and numba-free)
UNIT_KERNEL_SOURCE = _PACKAGE / "ccalls.py"
UNIT_KERNEL_NAME = "ccalls.unit_step_c"
UNIT_KERNEL_BUILD = ("neuroelbow.ccalls", "unit_step_address")

_helper: subprocess.Popen | None = None
_lock = threading.Lock()


def enabled() -> bool:
    """Compile-ahead is on: not switched off (NEUROELBOW_COMPILE_AHEAD=0) and numba's JIT
    not disabled (NUMBA_DISABLE_JIT)."""
    return (os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "no", "off")
            and os.environ.get("NUMBA_DISABLE_JIT", "0").strip() in ("", "0"))


def cache_dirs(source: Path = UNIT_KERNEL_SOURCE) -> list[Path]:
    """Where numba's cache may keep the compiled functions of source (a path), in the order of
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
    is 0 once it compiled (or loaded) the unit kernel (ccalls.unit_step_c)."""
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


def _lifeline() -> None:
    try:
        while sys.stdin.buffer.read(4096):
            pass
    except (OSError, ValueError):
        pass
    os._exit(0)


def _helper_main() -> None:
    """The helper process: compile (or load) the unit kernel (ccalls.unit_step_c) into
    numba's cache, then end; end at once when the process that started it ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_lifeline, name="neuroelbow-lifeline", daemon=True).start()
    status = 0
    try:
        import importlib

        module, name = UNIT_KERNEL_BUILD
        getattr(importlib.import_module(module), name)()
    except BaseException:  # noqa: BLE001 - only time is lost: the loop compiles it itself
        status = 1
    os._exit(status)  # no interpreter teardown under the lifeline's blocking read
