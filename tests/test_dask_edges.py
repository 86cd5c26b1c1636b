"""Dask, the scheduler's address, interruptions, the viewer: what a hostile new user broke.

* A local cluster takes no fixed port: `study --scheduler local:2` runs, without a
  warning, while 8786 and 8787 are held by another process.
* `local:N` is bounded by this machine (one line, exit 2, nothing started).
* A --scheduler that is not a Dask scheduler (an HTTP server, a proxy answering 400,
  an http:// or inproc:// address) is one line, exit 2, within the connect timeout,
  before --out is created; a real scheduler's address still runs the study.
* Ctrl-C (the whole process group, as a terminal sends it) during the cluster's
  start, SIGTERM twice, Ctrl-C during the start-up imports: one line, exit 130 / 143,
  no traceback, study.json (if any) not left "running", nothing left running.
* SIGKILL of `view --web` takes its rerun server with it.

The commands run as subprocesses (the signals, the exit status and stderr are the
point); every port is the kernel's pick except 8786 and 8787, which are only held.
The machine is shared and loaded: a Dask cluster's start can take tens of seconds, so
the timeouts are generous and nothing depends on timing except where a signal is sent.
"""

import errno
import json
import os
import signal
import socket
import socketserver
import subprocess
import sys
import threading
import time
import http.server
from pathlib import Path

import pytest

import neuroelbow as ne
from conftest import one_error_line, proc_tree
from neuroelbow import study as S

CLI = [sys.executable, "-m", "neuroelbow.cli"]
ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
ENV["RERUN_ANALYTICS"] = "false"
LINUX = sys.platform.startswith("linux") and Path("/proc").is_dir()
TINY = """scenario = "flex"
trials = 1
seed = 0
window_s = 1.0
[factors]
speed_deg_s = [25]
[params]
# one co-contraction level per plan (learned 9x faster): ports, signals and messages are
# what is checked, not the feed-forward
controller = { cocontraction_span_pct = 0.0 }
"""
# one study's subprocess: start-up imports (10+ s on this loaded machine), a local
# cluster's start (10-60 s), one 1.6-s flexion trial
STUDY_TIMEOUT_S = 300
CONNECT_TIMEOUT_S = 20.0  # the scheduler's connect timeout the README promises (neuroelbow.cluster)


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return p


def alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def cmdline(pid):
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace")
    except OSError:
        return ""


def gone_within(pids, seconds):
    t_end = time.monotonic() + seconds
    while any(alive(p) for p in pids):
        if time.monotonic() > t_end:
            return False
        time.sleep(0.1)
    return True


def kill_all(pids):
    for p in pids:
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass


# --- a local cluster takes no fixed port ------------------------------------------------

def hold(port):
    """A listening socket on port (0.0.0.0, else 127.0.0.1), or None when another process
    already holds it (busy either way: that is what the test needs)."""
    for host in ("0.0.0.0", "127.0.0.1"):
        s = socket.socket()
        try:
            s.bind((host, port))
            s.listen(1)
            return s
        except OSError as e:
            s.close()
            if e.errno != errno.EADDRINUSE:
                raise
    return None


def test_local_cluster_starts_with_8786_and_8787_taken(capfd):
    """dashboard_address=None made Dask's HTTP server bind 8787 (then 'Port 8787 is
    already in use' and another port, or a failed start): now every port is a free one
    of 127.0.0.1 and there is no warning.  The cluster that `study --scheduler local:1`
    starts (cluster.start), in this process, and a task run on it; a whole study on a
    local cluster, and its numbers: tests/test_study.py."""
    from urllib.parse import urlparse

    from neuroelbow import cluster as C

    held = [hold(8786), hold(8787)]
    try:
        for port in (8786, 8787):
            with socket.socket() as c:
                c.settimeout(5)
                assert c.connect_ex(("127.0.0.1", port)) == 0, f"port {port} is not busy"
        capfd.readouterr()
        client, cluster, threads = C.start("local:1")
        try:
            addrs = [client.scheduler.address, *client.scheduler_info()["workers"]]
            assert all(urlparse(a).hostname == "127.0.0.1" for a in addrs), addrs
            assert not {urlparse(a).port for a in addrs} & {8786, 8787}, addrs
            assert client.submit(sum, [1, 2]).result(timeout=STUDY_TIMEOUT_S) == 3
        finally:
            C.close(client, cluster)
    finally:
        for s in held:
            if s is not None:
                s.close()
    err = capfd.readouterr().err
    for needle in ("already in use", "Warning", "Traceback", "Port"):
        assert needle not in err, err


def _heartbeat_filter_verdicts():
    """In a worker: does its logger pass (the heartbeat failure, another ERROR)?"""
    import logging

    def rec(msg):
        return logging.LogRecord("distributed.worker", logging.ERROR, __file__, 1, msg, None, None)

    lg = logging.getLogger("distributed.worker")
    return (bool(lg.filter(rec("Failed to communicate with scheduler during heartbeat."))),
            bool(lg.filter(rec("Compute Failed"))))


def test_a_local_workers_heartbeat_at_shutdown_is_not_printed():
    """CI once failed the test above on a study that completed: under load a worker
    heartbeat while the study closed the scheduler, and the worker printed an ERROR
    with a traceback.  A local cluster's workers now drop exactly that record (the
    scheduler is this process's: its closing is no failure) and keep every other."""
    from neuroelbow import cluster as C

    client, cluster = C.local_cluster(1)
    try:
        verdicts = set(client.run(_heartbeat_filter_verdicts).values())
    finally:
        C.close(client, cluster)
    assert verdicts == {(False, True)}, verdicts


# --- local:N bounded --------------------------------------------------------------------

def test_local_n_is_bounded_by_the_machine(tiny, tmp_path):
    """local:99999999999999999999 grew to 24 GB: refused in one line, before anything
    starts (under a 4 GB address-space limit, so the old behaviour fails fast here)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))

    out = tmp_path / "out"
    t0 = time.monotonic()
    p = subprocess.run([*CLI, "study", str(tiny), "--out", str(out), "--scheduler", "local:99999999999999999999"],
                       env=ENV, capture_output=True, text=True, timeout=STUDY_TIMEOUT_S, preexec_fn=limit)
    line = one_error_line(p)
    most, _ = __import__("neuroelbow.cluster", fromlist=["max_local_workers"]).max_local_workers()
    assert "--scheduler 'local:99999999999999999999'" in line and f"at most local:{most}" in line, line
    assert not out.exists()
    assert time.monotonic() - t0 < 120


def test_local_n_bound_in_the_api():
    most, why = __import__("neuroelbow.cluster", fromlist=["max_local_workers"]).max_local_workers()
    assert most >= 1 and why
    from neuroelbow.cluster import check_scheduler

    assert check_scheduler(f"local:{most}") == ("local", most)
    for spec in (f"local:{most + 1}", "local:" + "9" * 5000):  # 5000 digits: past int()'s limit
        with pytest.raises(ne.ParameterError) as e:
            check_scheduler(spec)
        assert f"at most local:{most}" in str(e.value) and "\n" not in str(e.value) and len(str(e.value)) < 200


# --- a --scheduler that is not a Dask scheduler -------------------------------------------

class _Answer400(socketserver.BaseRequestHandler):
    """A proxy that answers HTTP 400 to whatever it is sent (Dask once read its reply as
    the length of a 3 EiB frame)."""

    def handle(self):
        self.request.settimeout(5)
        try:
            self.request.recv(65536)
        except OSError:
            pass
        self.request.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *a):
        pass


@pytest.fixture(scope="module")
def servers():
    """(HTTP server port, 400-proxy port) on free ports of 127.0.0.1, for the module."""
    web = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Quiet)
    bad = socketserver.ThreadingTCPServer(("127.0.0.1", 0), _Answer400)
    bad.daemon_threads = True
    for srv in (web, bad):
        threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield web.server_address[1], bad.server_address[1]
    for srv in (web, bad):
        srv.shutdown()
        srv.server_close()


def test_a_hung_http_server_as_scheduler_is_one_line_within_the_timeout(servers, tiny, tmp_path, monkeypatch,
                                                                       capsys):
    """An HTTP server (it waits for a request, so it sends no handshake) hung the
    command past 60 s: now `neuroelbow study --scheduler` gives one line, exit 2, once
    the connect timeout has passed, and --out is never created.  In this process
    (cli.main), with the timeout set to 2 s (the README's 20 s the same code path):
    the other kinds below run the command as a user does."""
    from neuroelbow import cluster
    from neuroelbow.cli import main

    web, _ = servers
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2.0)
    spec, out = f"tcp://127.0.0.1:{web}", tmp_path / "out"
    t0 = time.monotonic()
    assert main(["study", str(tiny), "--out", str(out), "--scheduler", spec]) == 2
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"neuroelbow: error: --scheduler {spec!r} "), err
    assert "sent no Dask handshake within 2 s" in err[0], err
    assert not out.exists()
    assert 2.0 <= elapsed < 2.0 + 5.0, elapsed  # 5 s: the study's check on a loaded machine


@pytest.mark.parametrize("kind, needle", [
    ("answers-400", "answered b'HTTP/1.1'"),
    ("http-scheme", "is not a Dask scheduler's address (http://)"),
    ("inproc", "is not a Dask scheduler's address (inproc://)"),
])
def test_a_scheduler_that_is_not_dask_is_one_line(kind, needle, servers, tiny, tmp_path):
    """A 400-answering proxy raised _ArrayMemoryError, http:// and inproc:// ValueError
    tracebacks: now one line, exit 2, within the connect timeout (plus this machine's
    start-up), and --out is never created (the hung HTTP server: the test above)."""
    web, bad = servers
    spec = {"answers-400": f"127.0.0.1:{bad}",
            "http-scheme": f"http://127.0.0.1:{web}", "inproc": "inproc://x"}[kind]
    out = tmp_path / "out"
    t0 = time.monotonic()
    p = subprocess.run([*CLI, "study", str(tiny), "--out", str(out), "--scheduler", spec], env=ENV,
                       capture_output=True, text=True, timeout=180)
    elapsed = time.monotonic() - t0
    line = one_error_line(p)
    assert line.startswith(f"neuroelbow: error: --scheduler {spec!r} ") and needle in line, line
    assert not out.exists()
    assert elapsed < CONNECT_TIMEOUT_S + 90, elapsed  # 90 s: this loaded machine's imports and study check


def test_the_probe_keeps_to_the_connect_timeout(servers):
    from neuroelbow import cluster as C

    web, _ = servers
    t0 = time.monotonic()
    with pytest.raises(ne.ParameterError, match="sent no Dask handshake within 2 s"):
        C.probe_scheduler("x", "127.0.0.1", web, timeout_s=2.0)
    assert time.monotonic() - t0 < 2.0 + 1.0  # 1 s: scheduling slack on a loaded machine
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nothing listens there now
    with pytest.raises(ne.ParameterError, match="cannot be reached"):
        C.probe_scheduler("x", "127.0.0.1", port, timeout_s=2.0)


def test_a_real_scheduler_address_runs_the_study(tiny):
    """The probe accepts a Dask scheduler (its handshake) and the study runs on it, as
    on a local run: tcp://127.0.0.1:PORT of an in-process cluster (one worker thread)."""
    from distributed import LocalCluster

    st = S.load_study(tiny)
    local = S.run_study(st)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://", host="127.0.0.1",
                      scheduler_port=0,
                      dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False}) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        from neuroelbow.cluster import check_scheduler, probe_scheduler

        kind, (host, port) = check_scheduler(addr)
        assert kind == "tcp"
        probe_scheduler(addr, host, port)  # answers as a Dask scheduler
        res = S.run_study(st, scheduler=addr)
    assert res.trials.equals(local.trials)


# --- interruptions -----------------------------------------------------------------------

def _start_study(tiny, out, *extra):
    return subprocess.Popen([*CLI, "study", str(tiny), "--out", str(out), "--scheduler", "local:2", *extra],
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _wait_for_workers(proc, out, timeout_s=STUDY_TIMEOUT_S):
    """Until study.json exists (written just before the cluster starts) and a worker
    process is being spawned: the cluster's start-up."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and proc.poll() is None:
        if (out / "study.json").is_file() and any("spawn_main" in cmdline(p) for p in proc_tree(proc.pid)[1:]):
            return
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"no worker process appeared: {proc.communicate()}")


def _finish(proc, timeout_s=120):
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        kill_all(proc_tree(proc.pid))
        pytest.fail("the study did not stop")
    return out, err


@pytest.mark.skipif(not LINUX, reason="reads /proc")
def test_ctrl_c_to_the_group_during_the_cluster_start_is_one_line(tiny, tmp_path):
    """Ctrl-C in a terminal signals the whole process group, the worker processes too:
    there were ~25 lines of 'Exception ignored in atexit callback ... Status.init' and a
    traceback from every worker.  Now: the study's one line, exit 130, study.json
    'interrupted (SIGINT)', no process left."""
    out = tmp_path / "out"
    proc = _start_study(tiny, out)
    _wait_for_workers(proc, out)
    pids = proc_tree(proc.pid)
    time.sleep(0.5)  # the workers are importing
    os.killpg(proc.pid, signal.SIGINT)
    o, err = _finish(proc)
    try:
        assert proc.returncode == 130, (proc.returncode, err)
        assert "Traceback" not in err and "Exception ignored" not in err, err
        assert len(err.splitlines()) <= 2, err  # the study's line (and main's, if any)
        assert json.loads((out / "study.json").read_text())["status"] == "interrupted (SIGINT)"
        assert gone_within(pids, 30), [cmdline(p) for p in pids if alive(p)]
    finally:
        kill_all(pids)


@pytest.mark.skipif(not LINUX, reason="reads /proc")
def test_sigterm_twice_is_one_line_and_a_consistent_study_json(tiny, tmp_path):
    """A second SIGTERM while the cluster was stopped killed the process (-15), leaked
    semaphores and left study.json 'running'.  Now: exit 143, no traceback, study.json
    'interrupted (SIGTERM)', nothing left running."""
    out = tmp_path / "out"
    proc = _start_study(tiny, out)
    _wait_for_workers(proc, out)
    pids = proc_tree(proc.pid)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGTERM)
    time.sleep(0.3)  # the shutdown is under way
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass  # already gone: then the first alone is what is checked
    o, err = _finish(proc)
    try:
        assert proc.returncode == 143, (proc.returncode, err)
        assert "Traceback" not in err and "Exception ignored" not in err and "leaked" not in err, err
        assert json.loads((out / "study.json").read_text())["status"] == "interrupted (SIGTERM)"
        assert gone_within(pids, 30), [cmdline(p) for p in pids if alive(p)]
    finally:
        kill_all(pids)


def test_a_cluster_started_after_ctrl_c_is_closed_by_start(monkeypatch):
    """The cause of the traceback above, seen only under load: a KeyboardInterrupt
    raised inside Thread.join leaves CPython 3.11 believing the thread ended while it
    still ran, so start() found no cluster to close, and the one the thread went on to
    start was closed by distributed's exit hook with a traceback.  Here the start
    takes 1 s and Ctrl-C comes 0.2 s into it: the cluster started must be closed."""
    from neuroelbow import cluster as C

    closed = []

    class Fake:
        def __init__(self, name):
            self.name = name

        def close(self):
            closed.append(self.name)

    def slow_start(n):
        time.sleep(1.0)
        return Fake("client"), Fake("cluster")

    monkeypatch.setattr(C, "local_cluster", slow_start)  # the start's public hook
    timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT))  # Ctrl-C
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            C.start("local:1")
    finally:
        timer.cancel()
    assert closed == ["client", "cluster"]


INTERRUPT_AT_IMPORT = """
import os, signal, sys

class _Interrupt:
    # Ctrl-C arrives the moment MuJoCo starts importing: inside the package's imports
    def find_spec(self, name, path=None, target=None):
        if name == "mujoco":
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, _Interrupt())
"""


@pytest.mark.parametrize("how", ["module", "console-script"])
def test_ctrl_c_during_the_start_up_imports_is_one_line(how, tmp_path):
    """The package's imports take seconds (numba, MuJoCo, SciPy); Ctrl-C meanwhile printed
    a KeyboardInterrupt traceback.  The signal is sent by an import hook
    (sitecustomize) the moment MuJoCo's import starts: deterministic, whatever the load.
    (`flex --help` imports it: the fields' names come from neuroelbow.movement.)"""
    (tmp_path / "sitecustomize.py").write_text(INTERRUPT_AT_IMPORT)
    env = dict(ENV, PYTHONPATH=os.pathsep.join([str(tmp_path), *filter(None, [ENV.get("PYTHONPATH")])]))
    if how == "module":
        cmd = [*CLI, "flex", "--help"]
    else:  # what pip's console script runs
        cmd = [sys.executable, "-c", "import sys; sys.argv[0] = 'neuroelbow'; from neuroelbow.cli import main; "
               "sys.exit(main())", "flex", "--help"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=STUDY_TIMEOUT_S)
    assert p.returncode == 130, (p.returncode, p.stderr)
    assert p.stderr.strip() == "neuroelbow: interrupted", p.stderr


def test_ctrl_c_while_a_program_imports_the_package_is_still_its_keyboardinterrupt(tmp_path):
    """Only the command turns it into one line: a program importing neuroelbow gets its
    KeyboardInterrupt as from any import (MuJoCo's, when ne.Model is first used)."""
    (tmp_path / "sitecustomize.py").write_text(INTERRUPT_AT_IMPORT)
    env = dict(ENV, PYTHONPATH=os.pathsep.join([str(tmp_path), *filter(None, [ENV.get("PYTHONPATH")])]))
    p = subprocess.run([sys.executable, "-c", "import neuroelbow as ne\nne.Model\nprint('imported')"], env=env,
                       capture_output=True, text=True, timeout=STUDY_TIMEOUT_S)
    assert "imported" not in p.stdout and "KeyboardInterrupt" in p.stderr, (p.stdout, p.stderr)


# --- SIGKILL of view --web ---------------------------------------------------------------

@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    """A small recording written by the CLI (0.2 s isometric, summary detail)."""
    path = tmp_path_factory.mktemp("view") / "x.rrd"
    p = subprocess.run([*CLI, "isometric", "--excitation", "20", "--trials", "1", "--duration", "0.2",
                        "--discard", "0", "--rrd", str(path), "--detail", "summary"],
                       env=ENV, capture_output=True, text=True, timeout=STUDY_TIMEOUT_S)
    assert p.returncode == 0 and path.is_file(), p.stdout + p.stderr
    return path


@pytest.mark.slow
@pytest.mark.skipif(not LINUX, reason="reads /proc; PR_SET_PDEATHSIG is Linux's")
def test_sigkill_of_view_web_takes_its_rerun_server_with_it(rrd):
    """SIGKILL (no handler runs) of `view --web` left `rerun --serve-web` listening on
    both ports; now the server gets SIGTERM when its parent dies."""
    import select

    proc = subprocess.Popen([*CLI, "view", "--web", str(rrd)], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    pids = []
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 120)
        line = proc.stdout.readline() if ready else ""
        assert line.startswith(f"serving {rrd} in rerun's web viewer at http://127.0.0.1:"), \
            (line, proc.poll())
        pids = proc_tree(proc.pid)
        servers = [p for p in pids[1:] if "--serve-web" in cmdline(p)]
        assert servers, [cmdline(p) for p in pids]
        proc.kill()
        proc.wait(timeout=10)
        assert gone_within(servers, 10), [cmdline(p) for p in servers if alive(p)]
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(pids)
        proc.communicate()
