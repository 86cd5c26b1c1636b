"""Learned feed-forward plans kept on disk, so that a new process does not learn a
plan again (the way numba keeps compiled kernels).

Learning a plan's dynamic feed-forward (neuroelbow.feedforward) costs about 80 runs
of the internal model along the whole plan, several times the trials' own
simulation; a second `neuroelbow flex` of the same plan, a Dask worker of a study, or
a replay would otherwise pay it again.  A learned plan is a pure function of what its
key holds, so the stored excitations are the learned ones bit for bit:

* the plan's key (feedforward's: the noise-free parameters, the plant's step and
  moment arms, the plan's arrays by their bytes),
* the MJCF's content (its SHA-256) and the joint's range,
* every source file of this package (their SHA-256), and the versions of numpy,
  numba and llvmlite, and this CPU's name and features (what the compiled internal
  model's arithmetic may depend on, as numba's own cache keys it).

Where: ``$NEUROELBOW_CACHE_DIR/plans`` if that variable is set (``off``, ``0``,
``none`` or empty: no disk store), else ``$XDG_CACHE_HOME/neuroelbow/plans``, else
``~/.cache/neuroelbow/plans``.  At most MAX_BYTES are kept, the least recently used
out first.  A file that cannot be read (damaged, another version's) is learned
again and replaced; a store that cannot be written is skipped (the plan is then
learned in each process, as without a store).  Deleting the folder is always safe.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["ENV", "MAX_BYTES", "store_dir", "switched_off", "disk_key", "load", "save"]

ENV = "NEUROELBOW_CACHE_DIR"
_OFF = {"", "0", "off", "none", "false", "no"}
# a 20 s plan is ~0.3 MB (two float64 rows of 20 000 steps): ~800 such plans
MAX_BYTES = 256 * 2 ** 20


def store_dir() -> Path | None:
    """The folder of the stored plans, or None where the disk store is off."""
    given = os.environ.get(ENV)
    if given is not None:
        return None if given.strip().lower() in _OFF else Path(given).expanduser() / "plans"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "neuroelbow" / "plans"


@contextlib.contextmanager
def switched_off():
    """The disk store off within the block, for this process and the processes it
    starts (the benchmark's measures of learning)."""
    before = os.environ.get(ENV)
    os.environ[ENV] = "off"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(ENV, None)
        else:
            os.environ[ENV] = before


@functools.cache
def _code_identity() -> str:
    """What a learned plan's arithmetic may depend on besides its key (see the module's
    doc): fixed for the life of a process."""
    import llvmlite
    import llvmlite.binding as llvm
    import numba

    h = hashlib.sha256()
    here = Path(__file__).parent
    for p in sorted(here.rglob("*.py")):
        h.update(p.relative_to(here).as_posix().encode())
        h.update(p.read_bytes())
    h.update(repr((np.__version__, numba.__version__, llvmlite.__version__, llvm.get_host_cpu_name(),
                   llvm.get_host_cpu_features().flatten())).encode())
    return h.hexdigest()


def disk_key(plan_key, plant) -> str:
    """The file name (a SHA-256) of the plan with feedforward's key plan_key on plant."""
    h = hashlib.sha256()
    h.update(repr(plan_key).encode())
    h.update(repr((plant.mjcf_sha256, tuple(float(x) for x in plant.range_rad))).encode())
    h.update(_code_identity().encode())
    return h.hexdigest()


def load(key: str, nsteps: int):
    """(E, info) stored under key, E (2, nsteps) float64, or None (none stored, the
    store off, or a file that is not such a plan)."""
    d = store_dir()
    if d is None:
        return None
    path = d / f"{key}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            E, info = z["E"], json.loads(str(z["info"]))
        if E.dtype != np.float64 or E.shape != (2, nsteps) or not isinstance(info, dict):
            return None
        os.utime(path)  # used: the least recently used go first
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    return np.ascontiguousarray(E), info


def save(key: str, E: np.ndarray, info: dict) -> None:
    """Store (E, info) under key (atomically: a reader sees the whole file or none),
    then trim the store to MAX_BYTES.  Nothing is raised: a store that cannot be
    written only means the plan is learned again next time."""
    d = store_dir()
    if d is None:
        return
    try:
        text = json.dumps(info)
    except (TypeError, ValueError):
        return
    tmp = None
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, E=np.ascontiguousarray(E, np.float64), info=np.array(text))
        os.replace(tmp, d / f"{key}.npz")
        tmp = None
        _trim(d, MAX_BYTES)
    except OSError:
        pass
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _trim(d: Path, max_bytes: int) -> None:
    """Remove the least recently used plans until at most max_bytes remain, and any
    temporary file a killed writer left (an hour old)."""
    now = time.time()
    for p in d.glob(".*.tmp"):
        try:
            if now - p.stat().st_mtime > 3600:
                p.unlink()
        except OSError:
            continue
    files = []
    for p in d.glob("*.npz"):
        try:
            st = p.stat()
        except OSError:  # removed by another process meanwhile
            continue
        files.append((st.st_mtime, st.st_size, p))
    total = sum(s for _, s, _ in files)
    for _, size, p in sorted(files, key=lambda f: f[0]):
        if total <= max_bytes:
            break
        try:
            p.unlink()
        except OSError:
            continue
        total -= size
