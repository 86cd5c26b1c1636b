"""One validation mechanism: every value a user gives (a model parameter, a Python API
argument, a command-line option, a study file's entry) is checked here, by a
descriptor that states its type, unit, range and source, and refused with one
message per kind of mistake (one :class:`ParameterError` line, "name=value what"):

* a bool, string, None, ... where a number belongs: ``is not a number``
* NaN or an infinity (or an int beyond a float's range): ``is not a finite number``
* outside a one-sided range: ``must be > 0``, ``must be >= 0``, ``must be < 100``, ...
* outside a two-sided range: ``must be in [0, 100]``, ``must be in (0, 100)``, ...
  (a bracket closed, a parenthesis open, as in mathematics)
* not an integer: ``is not an integer``; below 1 for a count: ``must be a positive
  integer``; else ``must be an integer >= 0`` or ``must be an integer in 1..1000``
* not True/False: ``must be true or false``
* not one of a fixed set of names: ``must be one of a, b, c``

NumPy scalars (np.float64, np.int64, np.bool_, 0-d arrays) count as the Python value
they hold.  The descriptors (:class:`Number`, :class:`Integer`, :class:`Flag`,
:class:`Choice`) are what ``neuroelbow.params`` declares its fields with; the
functions (:func:`number`, :func:`integer`, ...) check one value without a descriptor
object.  This is the only module that tests a value for being a bool, a number or
finite (tests/test_validation.py checks that).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ParameterError", "bad_value", "compact", "Number", "Integer", "Flag", "Choice",
           "number", "integer", "flag", "choice", "numbers", "is_number", "SEED_MAX", "run_seed",
           "inputs_checked", "checked_by_caller"]


class ParameterError(ValueError):
    """A value outside its allowed range, or a set-up the model cannot run; the
    message names it.  ``name`` and ``value`` (when given) let the command line
    name the flag the user typed instead of the API's argument."""

    def __init__(self, message: str, *, name: str | None = None, value=None, what: str | None = None):
        super().__init__(message)
        self.name, self.value, self.what = name, value, what


ParameterError.__module__ = "neuroelbow.params"  # where it has always been imported from


# set while a run whose every input (protocol, plan, field, memory budget) its caller
# has checked runs: each input is checked once, where the user's call enters
_CHECKED = contextvars.ContextVar("neuroelbow_inputs_checked", default=False)


@contextlib.contextmanager
def inputs_checked():
    """Within it, the runs' own checks (an isometric protocol's, a flexion plan's and
    field's, the memory budget's) are skipped: the caller has checked everything run
    within, once (``neuroelbow.isometric`` / ``flexion`` / ``sweep`` do, before the
    first trial; run_isometric and run_flexion called directly check for themselves)."""
    token = _CHECKED.set(True)
    try:
        yield
    finally:
        _CHECKED.reset(token)


def checked_by_caller() -> bool:
    """Whether the current run is inside :func:`inputs_checked`."""
    return _CHECKED.get()


def _scalar(v):
    """A NumPy scalar or 0-d array as the Python value it holds; anything else unchanged."""
    if isinstance(v, np.generic) or (isinstance(v, np.ndarray) and v.ndim == 0):
        return v.item()
    return v


def is_number(v) -> bool:
    """v is an int or float (NumPy's too), not a bool: whether or not it is finite."""
    v = _scalar(v)
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def compact(v, fmt: str | None = None) -> str:
    """A value as a one-line message shows it: a number in a few characters
    (``fmt`` if given and short enough, else its repr; a float longer than 12
    characters, an int longer than 24, in 6 significant digits: never 300 digits),
    a NumPy scalar as the Python number it
    holds, anything else as its repr cut to 60 characters."""
    if hasattr(v, "ndim") and getattr(v, "ndim", None) == 0 and hasattr(v, "item"):
        v = v.item()  # a NumPy scalar (or 0-d array): the number it holds
    if not is_number(v):
        r = repr(v)
        return r if len(r) <= 60 else r[:57] + "..."
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    s = format(v, fmt) if fmt else repr(v)
    if len(s) <= (24 if isinstance(v, int) and not fmt else 12):
        return s
    try:
        return f"{v:.6g}"
    except OverflowError:  # an int beyond a float's range
        return f"a {len(str(abs(v)))}-digit integer"


def bad_value(name: str, value, what: str) -> ParameterError:
    """ParameterError "name=value what", e.g. bad_value("trials", 0, "must be a positive integer");
    the value shown compactly (:func:`compact`)."""
    return ParameterError(f"{name}={compact(value)} {what}", name=name, value=value, what=what)


def range_text(lo, hi, lo_open: bool = False, hi_open: bool = False) -> str:
    """What a number must be: "> 0", ">= 0", "< 100", "in [0, 100)" (no bound: "")."""
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return ""


@dataclass(frozen=True)
class Number:
    """A real number (unit, source), within lo..hi (None: unbounded; open or closed)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""
    source: str = ""

    def check(self, name: str, v) -> float:
        """v as a float, or ParameterError naming name."""
        v = _scalar(v)
        if not is_number(v):
            raise bad_value(name, v, "is not a number")
        try:
            x = float(v)
        except OverflowError:  # an int beyond a float's range
            raise bad_value(name, v, "is not a finite number") from None
        if not math.isfinite(x):
            raise bad_value(name, v, "is not a finite number")
        lo, hi = self.lo, self.hi
        if (lo is not None and (x <= lo if self.lo_open else x < lo)) or \
                (hi is not None and (x >= hi if self.hi_open else x > hi)):
            unit = f" {self.unit}" if self.unit not in ("", "-") else ""
            raise bad_value(name, x, "must be " + range_text(lo, hi, self.lo_open, self.hi_open) + unit)
        return x


@dataclass(frozen=True)
class Integer:
    """An integer (unit, source) in lo..hi (closed; None: unbounded)."""

    lo: int | None = None
    hi: int | None = None
    unit: str = ""
    source: str = ""

    def check(self, name: str, v) -> int:
        v = _scalar(v)
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad_value(name, v, "is not an integer")
        lo, hi = self.lo, self.hi
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            if hi is not None:
                top = "2**63 - 1" if hi == SEED_MAX else hi
                raise bad_value(name, v, f"must be an integer in {lo}..{top}")
            raise bad_value(name, v, "must be a positive integer" if lo == 1 else f"must be an integer >= {lo}")
        return int(v)


@dataclass(frozen=True)
class Flag:
    """True or False (np.bool_ too)."""

    unit: str = ""
    source: str = ""

    def check(self, name: str, v) -> bool:
        v = _scalar(v)
        if not isinstance(v, bool):
            raise bad_value(name, v, "must be true or false")
        return v


@dataclass(frozen=True)
class Choice:
    """One of a fixed set of names."""

    allowed: tuple = ()
    unit: str = ""
    source: str = ""

    def check(self, name: str, v):
        if not isinstance(v, str) or v not in self.allowed:
            raise bad_value(name, v, f"must be one of {', '.join(self.allowed)}")
        return v


# a seed is stored as a 64-bit signed integer (the study tables' seed column)
SEED_MAX = 2 ** 63 - 1


def number(name: str, v, *, lo=None, hi=None, lo_open=False, hi_open=False, unit: str = "") -> float:
    """v as a finite float within the range, or ParameterError (see :class:`Number`;
    unit: what a refusal gives after the range, e.g. "must be > 0 s")."""
    return Number(lo, hi, lo_open, hi_open, unit).check(name, v)


def integer(name: str, v, *, lo: int | None = None, hi: int | None = None) -> int:
    """v as an int within lo..hi, or ParameterError (see :class:`Integer`)."""
    return Integer(lo, hi).check(name, v)


def run_seed(v, name: str = "seed") -> int:
    """A run's seed: an integer in 0..2**63 - 1."""
    return integer(name, v, lo=0, hi=SEED_MAX)


def flag(name: str, v) -> bool:
    """True or False (also NumPy's np.bool_); anything else is refused."""
    return Flag().check(name, v)


def choice(name: str, v, allowed) -> str:
    """v if it is one of allowed (names), else ParameterError."""
    return Choice(tuple(allowed)).check(name, v)


def numbers(name: str, v, **kw) -> list[float]:
    """One number, or a non-empty list of numbers (a list, tuple, range, 1-D array,
    pandas Series...), each checked as :func:`number` (kw: its range); a string, a
    mapping or a set is refused, not iterated."""
    v = _scalar(v)
    if is_number(v):
        v = [v]
    elif isinstance(v, (str, bytes)):
        raise bad_value(name, v, "must be a number or a list of numbers, not a string")
    elif isinstance(v, np.ndarray):
        if v.ndim != 1:
            raise bad_value(name, v, f"must be a number or a 1-D list of numbers, not a {v.ndim}-D array")
        v = v.tolist()
    elif isinstance(v, (dict, set, frozenset)) or not hasattr(v, "__iter__"):
        raise bad_value(name, v, "must be a non-empty list of numbers")
    else:
        v = list(v)
    if len(v) == 0:
        raise bad_value(name, v, "must be a non-empty list of numbers")
    d = Number(**kw)
    return [d.check(name, x) for x in v]
