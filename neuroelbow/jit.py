"""The package's one JIT policy (jit, ijit, pjit; select, a branch-free choice) and
numba's threading layer, chosen where the kernels first run (use_threading_layer;
get_num_threads / set_num_threads), where numba's CPU target is also loaded without
its BLAS probe (load_target_without_blas_probe)."""

from __future__ import annotations

import functools
import importlib.util
import os
import signal
import sys
import threading

import numba
from numba.core import event, types
from numba.extending import intrinsic


# Threading layer: a fork-safe one unless the user chose one.  numba's default on
# Linux is GNU OpenMP, which aborts a child process that forks after a parallel run
# ("fork() called from a process already using GNU OpenMP"), as multiprocessing and
# Dask do.  "forksafe" picks TBB where it is installed, else numba's own workqueue.
# workqueue is not thread-safe, so every parallel kernel is entered under one lock
# (PARALLEL_LOCK): calls from several Python threads take turns instead of aborting.
# The layer is chosen where the kernels first run, not at import (importing the
# package changes no library's configuration): numba reads THREADING_LAYER once, when
# it first starts its thread pool -- a parallel kernel's first call (compiling it or
# loading it from the cache) or numba.get/set_num_threads -- so every such entry of
# the package goes through use_threading_layer first: pjit's wrapper, and
# get_num_threads / set_num_threads below (use these, not numba's, before a run).
PARALLEL_LOCK = threading.Lock()
_LAYER_LOCK = threading.Lock()
_LAYER_CHOSEN = False


def use_threading_layer() -> None:
    """Choose numba's threading layer ("forksafe") unless the user chose one (the
    environment variable NUMBA_THREADING_LAYER, or numba.config.THREADING_LAYER set
    to anything but "default"); once per process, before numba's pool starts.  If
    numba's pool already started (a parallel numba function of the user's ran first),
    the layer it started with stays: numba cannot change it.  Also loads numba's CPU
    target without its BLAS probe (load_target_without_blas_probe)."""
    global _LAYER_CHOSEN
    if _LAYER_CHOSEN:
        return
    with _LAYER_LOCK:
        if not _LAYER_CHOSEN:
            if "NUMBA_THREADING_LAYER" not in os.environ and numba.config.THREADING_LAYER == "default":
                numba.config.THREADING_LAYER = "forksafe"
            load_target_without_blas_probe()
            _LAYER_CHOSEN = True


def get_num_threads() -> int:
    """numba.get_num_threads, after choosing the threading layer (which starts numba's pool)."""
    use_threading_layer()
    return numba.get_num_threads()


def set_num_threads(n: int) -> None:
    """numba.set_num_threads, after choosing the threading layer (which starts numba's pool)."""
    use_threading_layer()
    numba.set_num_threads(n)


_HOLD_LOCK = threading.Lock()
_HOLD_REGISTERED = False


def hold_signals_while_compiling() -> None:
    """From now on, a Ctrl-C or SIGTERM that comes while this process's main thread
    holds numba's compiler lock (compiling a kernel, or loading one from the cache) is
    held until the lock is released, then acts as it would have (its handler runs
    there: KeyboardInterrupt, or the command line's SIGTERM handler).  Raised
    inside numba's compiler, the exception either broke its state (a later "no
    compiled object yet" RuntimeError and a traceback) or was swallowed by a ctypes
    callback of LLVM's ("Exception ignored on calling ctypes callback function"),
    and the run went on as if it had not come.  A signal then takes effect when the
    function being compiled is done: up to a few seconds on a first run, none on a
    warm one (a kernel's load is milliseconds).  Only in the main thread (where
    Python runs signal handlers; a signal while another thread compiles reaches the
    main thread elsewhere) and only for Python handlers (an ignored or default
    disposition is left alone).  Called by the command line, which owns its
    process's signals; once per process."""
    global _HOLD_REGISTERED
    with _HOLD_LOCK:
        if _HOLD_REGISTERED:
            return
        event.register("numba:compiler_lock", _CompileSignalHold())
        _HOLD_REGISTERED = True


class _CompileSignalHold(event.Listener):
    """numba:compiler_lock listener of hold_signals_while_compiling: at the start of
    the main thread's outermost hold of the lock it installs recording handlers; at
    its end it puts the previous handlers back and hands the first signal that came
    to its handler (a second one would act at once too, so one is enough)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.depth = 0
        self.saved = {}
        self.came = []

    def notify(self, ev):
        if threading.current_thread() is threading.main_thread():
            super().notify(ev)

    def on_start(self, ev):
        self.depth += 1
        if self.depth == 1:
            self.came, self.saved = [], {}
            for s in self.SIGNALS:
                h = signal.getsignal(s)
                if callable(h):
                    self.saved[s] = h
                    signal.signal(s, self._record)

    def on_end(self, ev):
        if self.depth == 0:
            return
        self.depth -= 1
        if self.depth == 0:
            saved, came = self.saved, self.came
            self.saved, self.came = {}, []
            for s, h in saved.items():
                signal.signal(s, h)
            for s, frame in came[:1]:
                saved[s](s, frame)

    def _record(self, signum, frame):
        self.came.append((signum, frame))


def load_target_without_blas_probe() -> None:
    """Import numba.np.arraymath, the module numba's CPU target loads the first time
    any compiled function runs (compiled, or loaded from the cache), without the BLAS
    probe it makes when imported: that probe imports scipy.linalg, 0.3-0.7 s of every
    new process's start (measured with cProfile: ~25 % of a warm `neuroelbow
    isometric`), only to learn that SciPy is installed.  It is a dependency of this
    package, so the answer (numba.np.arraymath._HAVE_BLAS) is set to whether SciPy can
    be found, which is what the probe finds; the probe itself still runs where numba
    compiles a BLAS call (numba.np.linalg calls ensure_blas there), and no kernel here
    makes one.  Nothing happens if numba's target already loaded, or if numba's
    modules are not laid out as this expects (another numba version): then numba
    probes as usual.  Called where the kernels first run (use_threading_layer), not at
    import; a kernel run before that gets numba's probe, as without this."""
    if "numba.np.arraymath" in sys.modules:
        return
    try:
        import numba.np.linalg as linalg
    except ImportError:
        return
    probe = getattr(linalg, "ensure_blas", None)
    if probe is None:
        return
    linalg.ensure_blas = lambda: None
    try:
        import numba.np.arraymath as arraymath
    except ImportError:
        return
    finally:
        linalg.ensure_blas = probe
    if getattr(arraymath, "ensure_blas", None) is not None:
        arraymath.ensure_blas = probe
    if hasattr(arraymath, "_HAVE_BLAS"):
        arraymath._HAVE_BLAS = importlib.util.find_spec("scipy") is not None


@intrinsic
def select(typingctx, cond, a, b):
    """a if cond else b, as one LLVM select: both values are computed, one is kept,
    and no branch is left in the code.  Written as `a if cond else b`, numba emits a
    branch; LLVM may then sink each value's computation into its side, and a loop
    whose body keeps such a branch is left scalar by LLVM's cost model on some CPUs
    (AMD Zen 3: "vectorization is not beneficial").  The kept value is exactly the
    one the branch would give (a and b are converted to their common numeric type,
    as the branch's phi would be)."""
    if not isinstance(cond, types.Boolean):
        return None
    common = typingctx.unify_pairs(a, b)
    if not isinstance(common, (types.Float, types.Integer)):
        return None

    def codegen(context, builder, sig, args):
        c, x, y = args
        x = context.cast(builder, x, sig.args[1], common)
        y = context.cast(builder, y, sig.args[2], common)
        return builder.select(c, x, y)

    return common(cond, a, b), codegen


# One JIT policy for the package (numba-stats' habit): cached to disk so a second
# process does not recompile, numpy error model (division by zero gives inf/nan
# like NumPy rather than raising), and no GIL so MuJoCo threads may run alongside.
jit = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True)
# inner scalar kernels, inlined at numba IR level into their callers
ijit = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True, inline="always")


def pjit(fn):
    """A parallel kernel (prange over trials), entered under PARALLEL_LOCK.  Call it
    from Python only; the compiled dispatcher is ``.dispatcher``."""
    disp = numba.njit(cache=True, error_model="numpy", nogil=True, parallel=True)(fn)

    @functools.wraps(fn)
    def locked(*args):
        if not _LAYER_CHOSEN:
            use_threading_layer()  # before numba compiles or loads it: that starts its pool
        with PARALLEL_LOCK:
            return disp(*args)

    locked.dispatcher = disp
    return locked


def run_blocks(fn, n: int, per_thread: int = 1) -> None:
    """fn(i0, i1) over contiguous blocks of range(n) in parallel, on get_num_threads()
    threads (at most n); fn a call that releases the GIL (a nogil compiled call, or
    NumPy's loops: emg.EmgAccumulator's fold).  per_thread = 1: one block
    per thread, numba's static schedule (sizes differing by at most one, the larger
    first; the calling thread runs the first).  per_thread > 1: that many blocks per
    thread (at most n in all), handed out in order to whichever thread is free, so
    that trials of unequal cost (an isometric run's levels: its EMG grows with the
    discharges) do not leave a thread idle while another finishes.  Each element's
    arithmetic is the same on any thread, so the schedule changes no result.  Every
    block started ends before this returns: an exception of a block, or a Ctrl-C
    while waiting, stops the handing out and is raised after the last one ended (a
    block is a part of one chunk of a run: within about a second)."""
    k = max(1, min(get_num_threads(), n))
    if k == 1:
        fn(0, n)
        return
    nb = max(k, min(n, k * per_thread))
    q, r = divmod(n, nb)
    bounds = [0]
    for b in range(nb):
        bounds.append(bounds[-1] + q + (b < r))
    errors = []
    handed = iter(range(nb)) if nb > k else None  # next() on a range iterator: atomic under the GIL

    def worker(b):
        try:
            while b is not None and not errors:
                fn(bounds[b], bounds[b + 1])
                b = next(handed, None) if handed is not None else None
        except BaseException as e:  # raised in the caller once every block ended
            errors.append(e)

    if handed is not None:
        for _ in range(k):
            next(handed)  # blocks 0..k-1 go to the k threads, the rest to whichever is free
    threads = [threading.Thread(target=worker, args=(b,), name=f"neuroelbow-block-{b}", daemon=True)
               for b in range(1, k)]
    for t in threads:
        t.start()
    worker(0)
    for t in threads:
        while t.is_alive():
            try:
                t.join()
            except BaseException as e:  # a Ctrl-C while waiting: the other blocks end first
                errors.append(e)
    if errors:
        raise errors[0]


def source_digests(*names: str) -> dict[str, str]:
    """{file name: SHA-256 of its bytes} of this package's source files names: what a
    module of compiled code records of the files whose values it bakes in (numba's
    cache checks only the module's own file; tests/test_kernels.py compares)."""
    import hashlib
    from pathlib import Path

    here = Path(__file__).parent
    return {n: hashlib.sha256((here / n).read_bytes()).hexdigest() for n in names}
