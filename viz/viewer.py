"""The rerun viewers and recordings read back: the viewer process for --spawn, the web
viewer's server, open_recording (a saved .rrd in the viewer), and the checks of a
recording file.  Every server started here listens on 127.0.0.1 only.  rerun itself is
imported on first use (_rerun), with its Rust core's log off for that import.
(Writing a recording: neuroelbow.viz.record, which uses this module.)"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

from .display import display_available  # no rerun import: the CLI asks it at parse time

rr = rrb = None  # rerun and rerun.blueprint: imported on first use, by _rerun()


def _rerun():
    """Import rerun (~0.7 s) where it is first needed, not when this module is.

    rerun's Rust core logs its own failures (a file writer that died on a full disk) as
    lines of its own; write_recording turns them into one error naming the file, so they
    are off unless the user asks for them with RUST_LOG.  The core reads RUST_LOG once,
    when rerun is imported: it is set to "off" for that import only (when the user has
    not set it), and the environment is then as it was -- the processes this one starts
    do not inherit it.  Imported before (by the user), rerun keeps the user's setting."""
    global rr, rrb
    if rr is None:
        unset = "RUST_LOG" not in os.environ
        if unset:
            os.environ["RUST_LOG"] = "off"
        try:
            import rerun
            import rerun.blueprint
        finally:
            if unset:
                os.environ.pop("RUST_LOG", None)
        rr, rrb = rerun, rerun.blueprint
    return rr


APPLICATION_ID = "neuroelbow"


class RecordingNotFoundError(FileNotFoundError):
    """The .rrd file does not exist or is not a readable Rerun recording."""


def rerun_executable() -> Path:
    """The `rerun` viewer/CLI binary shipped with rerun-sdk (in the rerun_cli package),
    else the `rerun` beside this Python, else on PATH."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    cands = []
    if spec is not None and spec.submodule_search_locations:
        for d in spec.submodule_search_locations:
            cands.append(Path(d) / ("rerun.exe" if sys.platform.startswith("win") else "rerun"))
    cands.append(Path(sys.executable).parent / "rerun")
    for c in cands:
        if c.is_file() and os.access(c, os.X_OK):
            return c
    w = shutil.which("rerun")
    if w:
        return Path(w)
    raise FileNotFoundError("the rerun executable was not found (is rerun-sdk installed in this Python?)")


# --- viewers: every server started here listens on 127.0.0.1 only (rerun's default is 0.0.0.0) -----
LOOPBACK = "127.0.0.1"
SPAWN_PORT = 9876  # rerun's default viewer port; --spawn reuses a viewer already listening there
VIEWER_START_S = 30.0  # how long a viewer (or the web viewer's server) may take to listen

NO_DISPLAY = ("no display for rerun's viewer (neither DISPLAY nor WAYLAND_DISPLAY is set); "
              "serve a recording to a browser instead: neuroelbow view --web FILE.rrd")


class ViewerError(OSError):
    """The rerun viewer (or the web viewer's server) could not start, or failed; one line."""


def free_port(avoid=()) -> int:
    """A TCP port nothing listens on at 127.0.0.1 (the kernel's pick), not in avoid.
    Public for tests and embedders that start a viewer or server of their own."""
    import socket

    while True:
        with socket.socket() as s:
            s.bind((LOOPBACK, 0))
            port = s.getsockname()[1]
        if port not in avoid:
            return port


def is_listening(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:port (within 1 s)."""
    import socket

    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex((LOOPBACK, int(port))) == 0


def _die_with_parent():
    """A preexec_fn (Linux): the child gets SIGTERM when the thread that started it ends,
    however it ends (SIGKILL included), so a server started here never outlives it.
    None elsewhere (no prctl)."""
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()
    PR_SET_PDEATHSIG = 1

    def preexec():
        prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


def start_rerun(args, *, detach: bool = False, die_with_parent: bool = False) -> subprocess.Popen:
    """The shipped `rerun` binary with args; stdin and stdout closed, its stderr kept in an
    unlinked temporary file (for the reason if it fails; rerun's INFO lines are off unless
    RUST_LOG says otherwise).  detach=True: a session of its own (POSIX), so the viewer
    outlives this process and a later Ctrl-C in this terminal (as rr.spawn's viewer does).
    die_with_parent=True: it is sent SIGTERM when this process (the thread that started
    it) ends, even by SIGKILL (Linux: PR_SET_PDEATHSIG), so a server cannot be left
    listening.

    The one place this module starts a rerun process, looked up as a module attribute
    at each call: a hook for tests and embedders (wrap it to see, or change, what is
    started)."""
    import tempfile

    env = dict(os.environ, RERUN_APP_ONLY="true")  # as rr.spawn: just the app (no analytics prompt)
    env.setdefault("RUST_LOG", "warn")
    log = tempfile.TemporaryFile(mode="a+b")  # O_APPEND: the child's writes never overwrite
    try:
        kw = {"start_new_session": True} if detach and os.name == "posix" else {}
        if die_with_parent and not detach and _die_with_parent() is not None:
            kw["preexec_fn"] = _die_with_parent()
        proc = subprocess.Popen([str(rerun_executable()), *map(str, args)], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=log, env=env, **kw)
    except BaseException:
        log.close()
        raise
    proc.log_file, proc.url, proc.pusher = log, None, None
    import weakref

    weakref.finalize(proc, log.close)  # closed with the process object, if not before
    return proc


def _rerun_error(proc) -> str:
    """rerun's last error line on stderr (colour codes dropped), or ''."""
    import re

    log = getattr(proc, "log_file", None)
    try:
        log.seek(0, os.SEEK_END)
        log.seek(max(0, log.tell() - 65536))
        text = log.read().decode("utf-8", "replace")
    except (AttributeError, OSError, ValueError):
        return ""
    lines = [ln.strip() for ln in re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", text).splitlines() if ln.strip()]
    for ln in reversed(lines):
        if "error" in ln.lower() or "panicked" in ln:
            return ln[:300]
    return lines[-1][:300] if lines else ""


def stop_rerun(proc, timeout_s: float = 5.0) -> None:
    """Stop a rerun process started here (start_rerun): SIGTERM, then SIGKILL if it is
    still there after timeout_s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _close_log(proc) -> None:
    log = getattr(proc, "log_file", None)
    if log is not None:
        log.close()


def _wait_listening(proc, ports, what: str, *, settle_s: float = 0.0) -> None:
    """Until proc listens on every port of 127.0.0.1 (a Python loop: Ctrl-C and SIGTERM work);
    then, if settle_s, that long more to see it stay up.  ViewerError with rerun's reason if it
    exits first, or if it does not listen within VIEWER_START_S."""
    import time

    t_end, pending, settled = time.monotonic() + VIEWER_START_S, list(ports), None
    while True:
        if proc.poll() is not None:
            why = _rerun_error(proc)
            raise ViewerError(f"{what} exited at once (status {proc.returncode})" + (f": {why}" if why else ""))
        if pending:
            pending = [p for p in pending if not is_listening(p)]
            if pending and time.monotonic() > t_end:
                raise ViewerError(f"{what} did not listen on {LOOPBACK}:{pending[0]} within {VIEWER_START_S:g} s")
        if not pending:
            settled = time.monotonic() + settle_s if settled is None else settled
            if time.monotonic() >= settled:
                return
        time.sleep(0.05)


@contextlib.contextmanager
def _sigterm_raises():
    """While a viewer started here is waited for: SIGTERM raises neuroelbow.io.Terminated (a
    KeyboardInterrupt, as the CLI's own handler does) when nothing else handles it, so the
    viewer is stopped instead of being left behind."""
    import signal
    import threading

    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL):
        yield
        return
    from neuroelbow.io import Terminated

    def raise_terminated(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def spawn_viewer(rec) -> str:
    """A native Rerun viewer for a live stream; returns the gRPC URL to stream to.

    Reuses a viewer already listening on 127.0.0.1:SPAWN_PORT, else starts the binary
    shipped with rerun-sdk itself (rr.spawn cannot choose the bind address and would
    listen on 0.0.0.0): its gRPC server bound to 127.0.0.1:SPAWN_PORT only, in a session
    of its own so that it stays open after the run, as rr.spawn's does.  Waits in Python
    (Ctrl-C and SIGTERM work) until it listens and stays up; ViewerError (nothing left
    running) if there is no display (display_available), if it exits at once or does
    not listen within VIEWER_START_S.  rec (the stream) is connected by the caller.

    What neuroelbow.viz.record.write_recording(spawn=True) calls, as this module's
    attribute: a hook for tests and embedders (replace it to stream to a viewer or gRPC
    server of their own)."""
    url = f"rerun+http://{LOOPBACK}:{SPAWN_PORT}/proxy"
    if not display_available():
        raise ViewerError(NO_DISPLAY)
    if is_listening(SPAWN_PORT):
        return url
    proc = start_rerun(["--bind", LOOPBACK, "--port", SPAWN_PORT, "--expect-data-soon", "--memory-limit", "75%"],
                        detach=True)
    try:
        with _sigterm_raises():
            # a viewer that cannot open its window listens first and quits just after
            _wait_listening(proc, [SPAWN_PORT], "the rerun viewer", settle_s=0.5)
    except BaseException:
        stop_rerun(proc)
        raise
    finally:
        _close_log(proc)  # the detached viewer keeps its own stderr
    return url


def _check_recording(path, *, stores: bool = False):
    """path, if it is a readable Rerun recording (with stores=True: (path, its recordings'
    store ids)); else RecordingNotFoundError naming it."""
    import warnings

    _rerun()
    from rerun.chunk import RrdReader

    p = Path(path)
    if not p.exists():
        raise RecordingNotFoundError(f"recording {str(p)!r} does not exist")
    if not p.is_file():
        raise RecordingNotFoundError(f"recording {str(p)!r} is not a file")
    if not os.access(p, os.R_OK):
        raise RecordingNotFoundError(f"recording {str(p)!r} cannot be read (permission denied)")
    try:
        with warnings.catch_warnings():  # a file without footer (streamed, cut short) is still viewable
            warnings.simplefilter("ignore")
            found = RrdReader(p).recordings()
    except Exception as e:  # the reader's own reason, e.g. 'Not an RRD file: expected FourCC header'
        raise RecordingNotFoundError(f"{str(p)!r} is not a readable Rerun recording (.rrd): {e}") from None
    if not found:
        raise RecordingNotFoundError(f"{str(p)!r} is not a readable Rerun recording (.rrd): it holds no recording")
    return (p, found) if stores else p


def _push_recording(p: Path, store, url: str) -> dict:
    """Stream the .rrd at p into the rerun server at url, from a daemon thread; returns
    {"thread", "error"} (error: None, or one line once it failed).  The stream takes the
    file's own application and recording ids, so the server then holds exactly the file's
    stores (its recording and blueprint), no extra empty recording."""
    import threading

    _rerun()
    state = {"error": None}

    def push():
        try:
            rec = rr.RecordingStream(store.application_id or APPLICATION_ID,
                                     recording_id=store.recording_id or uuid.uuid4(), send_properties=False)
            rec.set_sinks(rr.GrpcSink(url))
            rec.log_file_from_path(p)  # rerun's .rrd importer: every message as it is in the file
            rec.flush()
            rec.disconnect()
        except Exception as e:  # the server stopped (Ctrl-C) or failed
            state["error"] = (str(e).strip().splitlines() or [type(e).__name__])[0]

    state["thread"] = threading.Thread(target=push, name="neuroelbow-view-push", daemon=True)
    state["thread"].start()
    return state


def _serve_web(p: Path, store, port: int | None) -> subprocess.Popen:
    """rerun's web viewer (HTTP) and a gRPC server holding the recording, both on
    127.0.0.1: on free ports, or on port and port + 1.  The file is not named on rerun's
    command line but streamed in from here: rerun 0.41 serving a file it loaded itself
    keeps one CPU core busy for as long as it runs (an idle server streamed to does not)."""
    from urllib.parse import quote

    attempts = 1 if port is not None else 3  # a free port may be taken before rerun binds it
    for attempt in range(attempts):
        if port is not None:
            web_port, grpc_port = int(port), int(port) + 1
            busy = [q for q in (web_port, grpc_port) if is_listening(q)]
            if busy:
                raise ViewerError(f"port {busy[0]} of {LOOPBACK} is in use (the web viewer needs port "
                                  f"{web_port} for HTTP and {grpc_port} for the recording)")
        else:
            grpc_port = free_port()
            web_port = free_port(avoid={grpc_port})
        proc = start_rerun(["--bind", LOOPBACK, "--port", grpc_port, "--web-viewer-port", web_port, "--serve-web"],
                            die_with_parent=True)  # never left listening by a killed `view --web`
        try:
            with _sigterm_raises():
                _wait_listening(proc, [web_port, grpc_port], "rerun's web viewer server")
            break
        except BaseException as e:
            exited = proc.poll() is not None
            stop_rerun(proc)
            _close_log(proc)
            if not (isinstance(e, ViewerError) and exited and attempt + 1 < attempts):
                raise
    grpc_url = f"rerun+http://{LOOPBACK}:{grpc_port}/proxy"
    proc.url = f"http://{LOOPBACK}:{web_port}/?url={quote(grpc_url, safe='')}"
    proc.pusher = _push_recording(p, store, grpc_url)
    return proc


def open_recording(path, *, web: bool = False, wait: bool = False, port: int | None = None) -> subprocess.Popen:
    """Open a saved .rrd in the viewer shipped with rerun-sdk (the `rerun` binary of the
    rerun_cli package).  Every server it starts listens on 127.0.0.1 only, on free ports
    (two viewers never collide).

    web=False: the native viewer; needs a display (ViewerError when display_available()
    is False).  web=True: rerun's web viewer served over HTTP (`rerun --serve-web`; no
    browser is opened, none is needed here), the recording on a gRPC server beside it:
    on free ports, or on port (HTTP) and port + 1 (gRPC).  Returns once both listen, the
    address to open in a browser as ``proc.url`` (the recording streams in meanwhile).

    Raises RecordingNotFoundError (a FileNotFoundError) naming the path when it does not
    exist or is not a readable Rerun recording, ViewerError (an OSError, one line) when
    the viewer cannot start.  Returns the viewer's process; wait=True: waited for with
    :func:`wait_viewer` first (so Ctrl-C or SIGTERM stop it)."""
    p, stores = _check_recording(path, stores=True)
    if web:
        proc = _serve_web(p, stores[0], port)
    else:
        if not display_available():
            raise ViewerError(NO_DISPLAY)
        proc = start_rerun(["--bind", LOOPBACK, "--port", 0, p])  # port 0: a free one
    if wait:
        wait_viewer(proc)
    return proc


def wait_viewer(proc) -> int:
    """Wait for a viewer that open_recording started until it exits; 0 when it exits with
    status 0 (its window closed), ViewerError naming rerun's last error line when it fails
    (or when streaming the recording into the web viewer's server failed).  Ctrl-C and
    SIGTERM stop it (SIGTERM, then SIGKILL after 5 s: nothing is left running) and are
    raised again (KeyboardInterrupt, neuroelbow.io.Terminated; the CLI exits 130 / 143)."""
    import signal

    pusher = getattr(proc, "pusher", None)
    try:
        with _sigterm_raises():
            while True:
                try:
                    rc = proc.wait(timeout=0.2)
                    break
                except subprocess.TimeoutExpired:
                    pass
                if pusher is not None and pusher["error"] is not None:
                    raise ViewerError("could not stream the recording into rerun's web viewer server: "
                                      f"{pusher['error']}")
        if rc == -getattr(signal, "SIGINT", 2):  # Ctrl-C reached the viewer first
            raise KeyboardInterrupt
        if rc != 0:
            why = _rerun_error(proc)
            raise ViewerError(f"the rerun viewer exited with status {rc}" + (f": {why}" if why else ""))
        return 0
    finally:
        stop_rerun(proc)
        if pusher is not None:
            pusher["thread"].join(timeout=5)  # its stream fails at once once the server is gone
        _close_log(proc)
