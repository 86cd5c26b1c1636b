"""Safe outputs: the one place every file neuroelbow writes (JSON, PNG, RRD, tables)
goes through.

* :func:`check_output` is called when the command line (or the API) is given a
  path, before anything runs: the directory must exist and accept a new file, an
  existing target must be a regular, writable file (a symlink is followed to the
  file it names), and it names the path as the user gave it.  An empty path, or
  one too long for the system, is refused in one line.
* :func:`check_distinct` refuses outputs that equal each other or an input.
* :func:`check_out_dir` checks a directory a command writes into (``--out``): new
  or empty unless the caller allows a non-empty one (study's ``--resume``, demo's
  ``--overwrite``); a file or a device is refused saying which, and so is a
  directory holding a symlink that leads out of it (:func:`check_within`), so no
  command writes through one to a file elsewhere.
* :func:`atomic_output` writes through a temporary file beside the (resolved)
  target and renames it into place, so an interrupted run never leaves a truncated
  file, and a failed write leaves no temporary file.  New files get mode 0666 less
  the umask, like any other program's; an overwritten file keeps its mode.
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
import uuid
from contextlib import contextmanager
from pathlib import Path

__all__ = ["Terminated", "OutputError", "NonFiniteResultError", "check_output", "check_distinct", "check_out_dir",
           "check_within", "atomic_output", "write_json_atomic", "finite_or_raise"]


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


def _check_path(path, who) -> str:
    """The path as text; OutputError (naming who) when it is no path, empty, or too long."""
    given = os.fspath(path) if isinstance(path, os.PathLike) else path
    if not isinstance(given, str):
        raise OutputError(f"{who} must be a file's path (a str or pathlib.Path), not {type(path).__name__}")
    if not given.strip():
        raise OutputError(f"{who} is an empty path; give a file's path")
    if "\0" in given:
        raise OutputError(f"{who} is not a path (it holds a NUL character)")
    try:
        os.lstat(given)
    except OSError as e:
        if e.errno == errno.ENAMETOOLONG:
            raise OutputError(f"{who} is too long a path for this system ({len(given)} characters)") from None
    return given


def _label(name: str, given: str, label: str | None) -> str:
    """How a message names an output: label if given, else its option and the path as given."""
    if label is not None:
        return label
    shown = given if len(given) <= 200 else given[:100] + "..." + given[-50:]
    return f"{name} {shown!r}"


def _missing_directory(who: str, p: Path, parent: Path) -> str:
    """Why an output's directory is missing, in the words of what the user gave: a
    symlink to a place that does not exist, a file where a directory belongs, or
    simply no such directory."""
    if p.is_symlink():
        return f"{who} is a symlink to {os.readlink(p)!r}, whose directory does not exist"
    shown = p.parent if str(p.parent) else Path(".")
    if os.path.lexists(shown) and not shown.is_dir():
        return f"{who}: {str(shown)!r} is a file, not a directory"
    return f"{who}: directory {str(shown)!r} does not exist"


def check_output(path, name: str = "output", *, label: str | None = None) -> Path:
    """Check, before a run, that path can be written; return it as a Path.

    Raises OutputError (one line, naming `name` and the path as given, or `label`
    instead of both) when the path is empty or too long, the directory is missing
    or refuses new files, or when an existing target is a directory, a device or
    other non-regular file, or is read-only."""
    given = _check_path(path, _label(name, str(path), label) if isinstance(path, (str, os.PathLike)) else name)
    who = _label(name, given, label)
    p = Path(given)
    target = _resolved(p)
    if p.is_dir():
        raise OutputError(f"{who} is a directory, not a file")
    parent = target.parent
    if not parent.is_dir():
        raise OutputError(_missing_directory(who, p, parent))
    if os.path.lexists(target):
        try:
            st = os.stat(target)
        except OSError as e:
            raise OutputError(f"{who} cannot be checked ({e.strerror})") from None
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{who} exists and is not a regular file; refusing to replace it")
        if not (st.st_mode & 0o222) or not os.access(target, os.W_OK):
            raise OutputError(f"{who} is read-only; refusing to replace it (chmod u+w it, or "
                              f"choose another path)")
    probe = parent / f".{target.name}.{uuid.uuid4().hex[:12]}.probe"
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
        os.close(fd)
    except OSError as e:
        raise OutputError(f"{who}: cannot create a file in directory "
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


def check_distinct(outputs: dict, inputs: dict | None = None, labels: dict | None = None) -> None:
    """Refuse outputs that are the same file as each other or as an input.

    outputs, inputs: {option name: path or None}; labels: {option name: how to name
    it} where "option 'path'" would not read well.  Raises OutputError naming both."""
    labels = labels or {}
    outs = [(k, Path(v)) for k, v in outputs.items() if v is not None]
    ins = [(k, Path(v)) for k, v in (inputs or {}).items() if v is not None]

    def who(k, p):
        return _label(k, str(p), labels.get(k))

    for i, (ka, pa) in enumerate(outs):
        for kb, pb in outs[i + 1:]:
            if _same(pa, pb):
                raise OutputError(f"{who(ka, pa)} and {who(kb, pb)} are the same file; give each "
                                  f"output its own path")
        for kb, pb in ins:
            if _same(pa, pb):
                raise OutputError(f"{who(ka, pa)} is an input ({who(kb, pb)}); refusing to overwrite an input")


def check_out_dir(path, name: str = "--out", *, nonempty: str | None = None, allow_nonempty: bool = False) -> Path:
    """Check, before a run, a directory to write into; return it as a Path.

    It may be missing (its parent must exist: it is made later) or an empty
    directory; a non-empty one only with allow_nonempty (nonempty: what the refusal
    tells the user to do).  A file, a device or anything else that is not a
    directory is refused saying what it is; so is a directory holding a symlink
    that leads out of it (a write through it would land elsewhere)."""
    given = _check_path(path, f"{name} {str(path)!r}" if isinstance(path, (str, os.PathLike)) else name)
    who = _label(name, given, None)
    p = Path(given)
    if os.path.lexists(p) and not p.is_dir():
        try:
            st = os.stat(p)
        except OSError:  # a dangling symlink
            raise OutputError(f"{who} is a symlink to {os.readlink(p)!r}, which does not exist; give a "
                              f"directory") from None
        kind = ("a file" if stat.S_ISREG(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "a named pipe" if stat.S_ISFIFO(st.st_mode) else
                "a socket" if stat.S_ISSOCK(st.st_mode) else "not a directory")
        raise OutputError(f"{who} is {kind}, not a directory; give a directory"
                          + ("" if allow_nonempty else " (new or empty)"))
    if p.is_dir():
        try:
            nonempty_dir = any(p.iterdir())
        except OSError as e:
            raise OutputError(f"{who} cannot be read ({e.strerror})") from None
        if nonempty_dir and not allow_nonempty:
            raise OutputError(f"{who} exists and is not empty; " + (nonempty or "give another directory"))
        check_within(p, name)
    else:
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise OutputError(f"{who}: directory {str(parent)!r} does not exist")
    return p


def check_within(directory, name: str = "--out") -> None:
    """Refuse (OutputError) a directory holding a symlink, at any depth, that leads
    out of it: an output written there would land in the file it names."""
    root = Path(directory)
    real_root = _resolved(root)
    for dirpath, dirnames, filenames in os.walk(root):  # does not follow symlinked directories
        for entry in dirnames + filenames:
            q = Path(dirpath) / entry
            if q.is_symlink() and not _resolved(q).is_relative_to(real_root):
                raise OutputError(f"{name} {str(root)!r}: {str(q.relative_to(root))!r} is a symlink to "
                                  f"{os.readlink(q)!r}, outside {name}; refusing to write through it (remove it, "
                                  f"or give another directory)")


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
    given = _check_path(path, f"{name} {str(path)!r}" if isinstance(path, (str, os.PathLike)) else name)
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
