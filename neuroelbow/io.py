"""Safe outputs: the one place every file neuroelbow writes (JSON, PNG, RRD, tables)
goes through.

* :func:`check_output` is called when the command line (or the API) is given a
  path, before anything runs: the directory must exist and accept a new file, an
  existing target must be a regular, writable file (a symlink is followed to the
  file it names), and it names the path as the user gave it.
* :func:`check_distinct` refuses outputs that equal each other or an input.
* :func:`atomic_output` writes through a temporary file beside the (resolved)
  target and renames it into place, so an interrupted run never leaves a truncated
  file, and a failed write leaves no temporary file.  New files get mode 0666 less
  the umask, like any other program's; an overwritten file keeps its mode.
"""

from __future__ import annotations

import json
import math
import os
import stat
import uuid
from contextlib import contextmanager
from pathlib import Path

__all__ = ["Terminated", "OutputError", "NonFiniteResultError", "check_output", "check_distinct", "atomic_output",
           "write_json_atomic", "finite_or_raise"]


class Terminated(KeyboardInterrupt):
    """SIGTERM (a batch scheduler, `docker stop`), raised where Ctrl-C's
    KeyboardInterrupt would be, so both stop a run the same way: finished work is
    kept, temporary files are removed.  The command line installs the handler."""


class OutputError(OSError):
    """An output path that cannot be written; the message names it as given."""

    def __str__(self):
        return self.args[0] if self.args else "output error"


class NonFiniteResultError(ValueError):
    """A result holds NaN or infinity, so it is not written."""


def finite_or_raise(obj, where="result"):
    """Raise NonFiniteResultError naming the first non-finite number in a JSON-like object."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise NonFiniteResultError(f"refusing to write a non-finite number at {where} ({obj!r}); nothing "
                                   f"was written")
    if isinstance(obj, dict):
        for k, v in obj.items():
            finite_or_raise(v, f"{where}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            finite_or_raise(v, f"{where}[{i}]")


def _resolved(path: Path) -> Path:
    """The file a write to path lands in: symlinks followed (also a dangling one)."""
    return Path(os.path.realpath(path))


def check_output(path, name: str = "output") -> Path:
    """Check, before a run, that path can be written; return it as a Path.

    Raises OutputError (one line, naming `name` and the path as given) when the
    directory is missing or refuses new files, or when an existing target is a
    directory, a device or other non-regular file, or is read-only."""
    given = str(path)
    p = Path(path)
    target = _resolved(p)
    if p.is_dir():
        raise OutputError(f"{name} {given!r} is a directory, not a file")
    parent = target.parent
    if not parent.is_dir():
        shown = p.parent if str(p.parent) else Path(".")
        raise OutputError(f"{name} {given!r}: directory {str(shown)!r} does not exist")
    if os.path.lexists(target):
        try:
            st = os.stat(target)
        except OSError as e:
            raise OutputError(f"{name} {given!r} cannot be checked ({e.strerror})") from None
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{name} {given!r} exists and is not a regular file; refusing to replace it")
        if not (st.st_mode & 0o222) or not os.access(target, os.W_OK):
            raise OutputError(f"{name} {given!r} is read-only; refusing to replace it (chmod u+w it, or "
                              f"choose another path)")
    probe = parent / f".{target.name}.{uuid.uuid4().hex[:12]}.probe"
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
        os.close(fd)
    except OSError as e:
        raise OutputError(f"{name} {given!r}: cannot create a file in directory "
                          f"{str(p.parent) if str(p.parent) else '.'!r} ({e.strerror})") from None
    finally:
        if os.path.lexists(probe):
            os.unlink(probe)
    return p


def _same(a: Path, b: Path) -> bool:
    if _resolved(a) == _resolved(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_distinct(outputs: dict, inputs: dict | None = None) -> None:
    """Refuse outputs that are the same file as each other or as an input.

    outputs, inputs: {option name: path or None}.  Raises OutputError naming both."""
    outs = [(k, Path(v)) for k, v in outputs.items() if v is not None]
    ins = [(k, Path(v)) for k, v in (inputs or {}).items() if v is not None]
    for i, (ka, pa) in enumerate(outs):
        for kb, pb in outs[i + 1:]:
            if _same(pa, pb):
                raise OutputError(f"{ka} {str(pa)!r} and {kb} {str(pb)!r} are the same file; give each "
                                  f"output its own path")
        for kb, pb in ins:
            if _same(pa, pb):
                raise OutputError(f"{ka} {str(pa)!r} is the input {kb} {str(pb)!r}; refusing to overwrite an input")


def _new_file_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextmanager
def atomic_output(path, name: str = "output"):
    """Yield a temporary path beside path's (resolved) target; on normal exit it is
    renamed over the target, with the target's old mode or 0666 less the umask.
    On any exception (also KeyboardInterrupt) the temporary file is removed.  An
    OSError while writing becomes an OutputError naming path."""
    given = str(path)
    target = _resolved(Path(path))
    mode = None
    if target.exists():
        st = os.stat(target)
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{name} {given!r} exists and is not a regular file; refusing to replace it")
        mode = stat.S_IMODE(st.st_mode)
    tmp = target.parent / f".{target.name}.{uuid.uuid4().hex[:12]}.tmp"
    try:
        try:
            yield tmp
            if not tmp.exists():
                raise OutputError(f"cannot write {name} {given!r}: the writer produced no file")
            os.chmod(tmp, mode if mode is not None else _new_file_mode())
            os.replace(tmp, target)
        except OutputError:
            raise
        except OSError as e:
            raise OutputError(f"cannot write {name} {given!r}: {e.strerror or e}") from None
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def write_json_atomic(path, data: dict, name: str = "--json") -> Path:
    """Write data as JSON at path atomically; NaN and inf are refused (NonFiniteResultError)."""
    finite_or_raise(data)
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    with atomic_output(path, name) as tmp:
        with open(tmp, "x") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)
