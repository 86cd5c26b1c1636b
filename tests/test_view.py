"""`neuroelbow view` and `--spawn`: no display, the web viewer, loopback only, stopping.

Everything runs here without a display and without a network beyond 127.0.0.1: the
commands are run as subprocesses (DISPLAY / WAYLAND_DISPLAY unset), the web viewer is
fetched over HTTP on 127.0.0.1, its listening sockets are read from /proc/net/tcp{,6},
and what it serves is pulled back with the shipped `rerun` binary and compared with
the file (`rerun rrd compare`).
"""

import os
import select
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlparse

import pytest

from conftest import one_error_line, proc_tree
from neuroelbow.viz import display, viewer

ENV = {k: v for k, v in os.environ.items() if k not in display.DISPLAY_VARS}
ENV["RERUN_ANALYTICS"] = "false"
CLI = [sys.executable, "-m", "neuroelbow.cli"]
LINUX = sys.platform.startswith("linux") and Path("/proc/net/tcp").exists()
NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # 127.0.0.1 directly, whatever http_proxy says


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    """A small recording written by the CLI (0.2 s isometric, summary detail)."""
    path = tmp_path_factory.mktemp("view") / "x.rrd"
    p = subprocess.run([*CLI, "isometric", "--excitation", "20", "--trials", "1", "--duration", "0.2",
                        "--discard", "0", "--rrd", str(path), "--detail", "summary"],
                       env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and path.is_file(), p.stdout + p.stderr
    return path


# --- no display ---------------------------------------------------------------------------------

def test_display_available():
    assert display.display_available({}, "darwin") and display.display_available({}, "win32")
    assert not display.display_available({}, "linux")
    assert not display.display_available({"DISPLAY": "", "WAYLAND_DISPLAY": ""}, "linux")
    assert display.display_available({"DISPLAY": ":0"}, "linux")
    assert display.display_available({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert viewer.display_available is display.display_available
    # cheap: no rerun behind it (the CLI asks it before any run)
    code = ("import sys, neuroelbow.viz.display, neuroelbow.cli; "
            "sys.exit(any(m == 'rerun' or m.startswith(('rerun.', 'rerun_')) for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], env=ENV, timeout=120).returncode == 0


def test_view_without_display_is_one_line(rrd):
    p = subprocess.run([*CLI, "view", str(rrd)], env=ENV, capture_output=True, text=True, timeout=60)
    line = one_error_line(p)
    assert "display" in line and line.endswith(f"neuroelbow view --web {rrd}"), line


@pytest.mark.parametrize("cmd", [
    ["isometric", "--excitation", "20", "--trials", "1000", "--duration", "100"],
    ["flex", "--trials", "1000"],
    ["sweep", "--trials", "1000"],
    ["demo"],
])
def test_spawn_without_display_is_refused_before_the_run(cmd, tmp_path):
    """Each of these would run for minutes: the refusal comes first, in one line."""
    out = tmp_path / "never.rrd"
    extra = ["--out", str(tmp_path / "demo")] if cmd[0] == "demo" else []
    t0 = time.monotonic()
    p = subprocess.run([*CLI, *cmd, *extra, "--spawn", "--rrd", str(out)], env=ENV, capture_output=True,
                       text=True, timeout=60)
    line = one_error_line(p)
    assert "--spawn" in line and "display" in line and "neuroelbow view --web" in line, line
    assert time.monotonic() - t0 < 30 and not out.exists()


def test_spawn_viewer_without_display_starts_nothing(monkeypatch):
    for v in display.DISPLAY_VARS:
        monkeypatch.delenv(v, raising=False)
    monkeypatch.setattr(viewer.subprocess, "Popen", lambda *a, **k: pytest.fail("a process was started"))
    with pytest.raises(viewer.ViewerError, match="no display.*view --web"):
        viewer.spawn_viewer(None)


@pytest.mark.skipif(not LINUX, reason="an X display that is not there: Linux")
def test_spawn_viewer_binds_loopback_and_fails_fast_on_a_dead_display(monkeypatch):
    """DISPLAY names no X server: the shipped viewer (bound to 127.0.0.1) starts, cannot
    open its window and quits; spawn_viewer says why in one line, at once (no hang), and
    leaves nothing running or listening."""
    monkeypatch.setenv("DISPLAY", ":97")
    port = viewer.free_port()
    monkeypatch.setattr(viewer, "SPAWN_PORT", port)
    started, real = [], viewer.start_rerun

    def start(args, **kw):
        started.append((real(args, **kw), args))
        return started[-1][0]

    monkeypatch.setattr(viewer, "start_rerun", start)
    t0 = time.monotonic()
    with pytest.raises(viewer.ViewerError, match="exited at once.*X server"):
        viewer.spawn_viewer(None)
    assert time.monotonic() - t0 < 20
    (proc, args), = started
    assert [str(a) for a in args[:4]] == ["--bind", "127.0.0.1", "--port", str(port)]
    assert proc.poll() is not None and not viewer.is_listening(port)


@pytest.mark.skipif(not LINUX, reason="reads /proc")
def test_spawn_viewer_starts_a_detached_viewer_on_loopback_or_reuses_one(monkeypatch, tmp_path):
    """No display here, so the 'viewer' is the shipped binary as a headless gRPC server
    (a wrapper adding --serve-grpc to the arguments spawn_viewer gives it)."""
    monkeypatch.setenv("DISPLAY", ":97")
    port = viewer.free_port()
    monkeypatch.setattr(viewer, "SPAWN_PORT", port)
    wrapper = tmp_path / "rerun"
    wrapper.write_text(f'#!/bin/sh\nexec "{viewer.rerun_executable()}" --serve-grpc "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setattr(viewer, "rerun_executable", lambda: wrapper)
    started, real = [], viewer.start_rerun

    def start(args, **kw):
        started.append(real(args, **kw))
        return started[-1]

    monkeypatch.setattr(viewer, "start_rerun", start)
    try:
        assert viewer.spawn_viewer(None) == f"rerun+http://127.0.0.1:{port}/proxy"
        (proc,) = started
        assert proc.poll() is None and os.getsid(proc.pid) == proc.pid  # its own session: outlives the run
        assert listening([proc.pid]) == [("127.0.0.1", port)]
        assert viewer.spawn_viewer(None) == f"rerun+http://127.0.0.1:{port}/proxy" and len(started) == 1  # reused
    finally:
        for proc in started:
            viewer.stop_rerun(proc)


@pytest.mark.skipif(not LINUX, reason="an X display that is not there: Linux")
def test_view_on_a_dead_display_is_one_line(rrd):
    p = subprocess.run([*CLI, "view", str(rrd)], env=dict(ENV, DISPLAY=":97"), capture_output=True, text=True,
                       timeout=60)
    assert "exited with status" in one_error_line(p)


# --- the web viewer -----------------------------------------------------------------------------

def listening(pids):
    """(address, port) of every listening TCP socket held by pids (IPv4 and IPv6)."""
    inodes = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                try:
                    link = os.readlink(fd)
                except OSError:
                    continue
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:
            continue
    found = []
    for name, fam in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        try:
            rows = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if f[3] != "0A" or f[9] not in inodes:  # 0A: LISTEN
                continue
            hexaddr, hexport = f[1].split(":")
            raw = bytes.fromhex(hexaddr)
            raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # host-order words
            found.append((socket.inet_ntop(fam, raw), int(hexport, 16)))
    return found


def start_view(rrd, *extra):
    """`neuroelbow view --web` started; (process, URL, web port, gRPC port) once it printed its line."""
    proc = subprocess.Popen([*CLI, "view", "--web", *extra, str(rrd)], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], 60)
    line = proc.stdout.readline() if ready else ""
    if not line:
        proc.kill()
        pytest.fail(f"no URL printed: {proc.communicate()}")
    assert line.startswith(f"serving {rrd} in rerun's web viewer at http://127.0.0.1:") and \
        line.rstrip().endswith("; Ctrl-C to stop"), line
    url = line.split(" at ", 1)[1].split("; Ctrl-C", 1)[0]
    u = urlparse(url)
    data = urlparse(unquote(parse_qs(u.query)["url"][0]))
    assert u.hostname == "127.0.0.1" and data.scheme == "rerun+http" and data.hostname == "127.0.0.1", url
    return proc, url, u.port, data.port


def stop_and_check(proc, sig, status):
    """Send sig; the view exits within a few seconds with status and the one line, and its
    rerun server is gone (not left running as an orphan)."""
    pids = proc_tree(proc.pid)
    assert len(pids) >= 2, "no rerun server under the view"
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        for p in proc_tree(proc.pid):
            os.kill(p, signal.SIGKILL)
        pytest.fail("the view did not stop within 10 s")
    assert proc.returncode == status, (proc.returncode, err)
    assert "Traceback" not in err and err.strip().startswith("neuroelbow: "), err
    t_end = time.monotonic() + 5
    while any(Path(f"/proc/{p}").exists() and "Z" not in state(p) for p in pids[1:]):
        assert time.monotonic() < t_end, f"left running: {pids[1:]}"
        time.sleep(0.1)


def state(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "Z"


def cpu_s(pid):
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not LINUX, reason="reads /proc")
def test_view_web_serves_the_recording_on_loopback_and_stops_on_sigterm(rrd, tmp_path):
    proc, url, web_port, grpc_port = start_view(rrd)
    try:
        with NO_PROXY.open(url, timeout=10) as r:
            assert r.status == 200 and r.headers.get_content_type() == "text/html"
            assert b"rerun" in r.read().lower()
        socks = listening(proc_tree(proc.pid))
        assert {(a, p) for a, p in socks} >= {("127.0.0.1", web_port), ("127.0.0.1", grpc_port)}, socks
        assert all(a == "127.0.0.1" for a, _ in socks), socks  # never 0.0.0.0 / ::
        # what it serves is the recording: pull it back with the shipped binary (itself on loopback)
        pulled = tmp_path / "pulled.rrd"
        puller = subprocess.Popen([str(viewer.rerun_executable()), f"rerun+http://127.0.0.1:{grpc_port}/proxy",
                                   "--save", str(pulled), "--bind", "127.0.0.1", "--port", "0"], env=ENV,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            size, t_end = -1, time.monotonic() + 30
            while time.monotonic() < t_end:
                time.sleep(0.5)
                now = pulled.stat().st_size if pulled.is_file() else -1
                if now > 1000 and now == size:
                    break
                size = now
        finally:
            puller.send_signal(signal.SIGINT)
            puller.wait(timeout=10)
        cmp = subprocess.run([str(viewer.rerun_executable()), "rrd", "compare", str(rrd), str(pulled)], env=ENV,
                             capture_output=True, text=True, timeout=60)
        assert cmp.returncode == 0, cmp.stdout + cmp.stderr
        # and serving it keeps no CPU core busy (rerun 0.41 does, when it loads the file itself)
        server = proc_tree(proc.pid)[1]
        c0 = cpu_s(server)
        time.sleep(1.5)
        assert cpu_s(server) - c0 < 0.5
        stop_and_check(proc, signal.SIGTERM, 143)
    finally:
        if proc.poll() is None:
            for p in proc_tree(proc.pid):
                os.kill(p, signal.SIGKILL)
            proc.wait()


@pytest.mark.skipif(not LINUX, reason="reads /proc")
def test_two_web_views_do_not_collide_and_stop_on_ctrl_c(rrd):
    port = viewer.free_port()
    while viewer.is_listening(port + 1):
        port = viewer.free_port()
    a = start_view(rrd)
    b = start_view(rrd, "--port", str(port))
    try:
        assert b[2:] == (port, port + 1) and not set(a[2:]) & set(b[2:])
        for _, url, _, _ in (a, b):
            with NO_PROXY.open(url, timeout=10) as r:
                assert r.status == 200
        stop_and_check(a[0], signal.SIGINT, 130)
        stop_and_check(b[0], signal.SIGINT, 130)
    finally:
        for proc in (a[0], b[0]):
            if proc.poll() is None:
                for p in proc_tree(proc.pid):
                    os.kill(p, signal.SIGKILL)
                proc.wait()


def test_view_web_port_in_use_is_one_line(rrd):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run([*CLI, "view", "--web", "--port", str(port), str(rrd)], env=ENV, capture_output=True,
                           text=True, timeout=60)
    assert f"port {port} of 127.0.0.1 is in use" in one_error_line(p)


def test_view_port_needs_web(rrd):
    p = subprocess.run([*CLI, "view", "--port", "9000", str(rrd)], env=ENV, capture_output=True, text=True,
                       timeout=60)
    assert "--web" in one_error_line(p)
