"""Results are bit-identical to the golden file (tests/golden/make.py says how it was made
and when to rewrite it): every number of every case equal exactly, every raw history's
SHA-256 equal.  A refactoring that moves a single rounding fails here."""

import importlib.util
import json
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("golden_make", Path(__file__).parent / "golden" / "make.py")
G = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(G)

GOLDEN = json.loads(G.GOLDEN.read_text())
# outputs added after the golden file was made, each alone (the simulation's numbers
# unchanged, its histories' digests equal): none since its last rewrite (the warm-started
# co-contraction levels, CHANGELOG.md), which took in the surface EMG's measures added before
ADDED: set = set()
CASES = G.cases()


def _diffs(want, got, path="", out=None, limit=20):
    """The first `limit` paths where got differs from want (exactly: no tolerance)."""
    out = [] if out is None else out
    if len(out) >= limit:
        return out
    if isinstance(want, dict) and isinstance(got, dict):
        for k in sorted(set(want) | set(got)):
            if k not in want and k in ADDED:
                continue  # an output added after the file was made changes no result
            if k not in want or k not in got:
                out.append(f"{path}/{k}: {'missing' if k not in got else 'new'}")
            else:
                _diffs(want[k], got[k], f"{path}/{k}", out, limit)
    elif isinstance(want, list) and isinstance(got, list) and len(want) == len(got):
        for i, (a, b) in enumerate(zip(want, got)):
            _diffs(a, b, f"{path}[{i}]", out, limit)
    elif type(want) is not type(got) or want != got:
        out.append(f"{path}: {want!r} -> {got!r}")
    return out


def test_golden_file_covers_every_case():
    assert sorted(GOLDEN) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_results_equal_the_golden_file(name):
    got = json.loads(json.dumps(CASES[name](), sort_keys=True))  # the file's own form
    d = _diffs(GOLDEN[name], got)
    assert not d, "\n".join(d)


def test_the_comparison_sees_one_bit():
    """The comparison is exact: the next float after a golden number is a difference."""
    import math

    want = {"a": [1.0, {"b": 0.1}]}
    got = {"a": [1.0, {"b": math.nextafter(0.1, 1.0)}]}
    assert _diffs(want, got) == ["/a[1]/b: 0.1 -> 0.10000000000000002"]
    assert _diffs(want, json.loads(json.dumps(want))) == []
