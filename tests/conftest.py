import os
import shutil
import signal
import tempfile
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "false")

# A shell without job control starts a background command with SIGINT ignored, and the
# xdist workers and every process a test starts inherit that: the Ctrl-C tests then see
# a command that never gets its Ctrl-C (`pytest &` in a script, some CI runners).  The
# tests stand for a user at a terminal, so the session puts Python's own handler back.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# The learned plans' disk store (neuroelbow.plan_store): one fresh, empty store per
# test session, never the user's own.  The controller makes it (a run without xdist
# workers is its own controller); the workers and every subprocess a test starts
# inherit it, so a plan is learned once per session, as a user's second process finds
# it learned.  Tests that count learnings switch it off (the no_plan_store fixture).
SESSION_STORE = None
if "PYTEST_XDIST_WORKER" not in os.environ or "NEUROELBOW_CACHE_DIR" not in os.environ:
    SESSION_STORE = tempfile.mkdtemp(prefix="neuroelbow-test-plans-")
    os.environ["NEUROELBOW_CACHE_DIR"] = SESSION_STORE


def pytest_unconfigure(config):
    if SESSION_STORE is not None:
        shutil.rmtree(SESSION_STORE, ignore_errors=True)

import numba
import numpy as np
import pytest

from neuroelbow import engine
from neuroelbow import kernels as K
from neuroelbow.params import ModelParams
from neuroelbow.plant import Plant


@pytest.fixture
def no_plan_store(monkeypatch):
    """The disk store of learned plans off: a test that counts learnings sees every one."""
    monkeypatch.setenv("NEUROELBOW_CACHE_DIR", "off")


@pytest.fixture(scope="session")
def model():
    import neuroelbow as ne

    return ne.Model()


@pytest.fixture(scope="session")
def params(model):
    return model.params


@pytest.fixture(scope="session")
def plant(model):
    return model.plant


def keys_for(n, seed=0, stream=0, n_units=60):
    return engine.trial_keys(seed, stream, np.arange(n), 2, n_units)


@numba.njit(cache=False)  # not cached: numba would not see a change of the kernel it inlines
def v_compiled(f, q, fiso, lce, mp):
    """kernels.ce_velocity inlined into a numba caller, as the compiled loops use it."""
    out = np.empty(f.size)
    for k in range(f.size):
        out[k] = K.ce_velocity(f[k], q, fiso, lce, mp)
    return out


def proc_tree(pid):
    """pid and every descendant (from /proc)."""
    kids = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return out


def one_error_line(p):
    """The run failed as a usage error: exit 2, nothing on stdout, one line on stderr."""
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("neuroelbow: error: "), p.stderr
    return lines[0]
