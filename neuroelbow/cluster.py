"""Dask for studies: the --scheduler value checked before anything is written, a local
cluster that takes no fixed port, and start-up and shutdown that Ctrl-C or SIGTERM
cannot leave half done.

* ``local:N``: N is bounded by this machine (:func:`max_local_workers`: two worker
  processes per core, and the memory each needs), so a typo cannot start a million
  processes.  The scheduler, its HTTP server (no dashboard) and the workers listen on
  free ports of 127.0.0.1: any number of studies and notebooks can run side by side.
* An address: ``tcp://HOST:PORT`` (or ``HOST:PORT``; port 8786 when omitted), probed
  before anything is written (:func:`probe_scheduler`): something that is not a Dask
  scheduler (an HTTP server, a proxy, a closed port) is one line within
  CONNECT_TIMEOUT_S, never a hang or a multi-exabyte allocation.
* Start-up runs in a thread whose SIGINT is blocked (the cluster's threads and worker
  processes inherit the mask): Ctrl-C in the terminal (which signals the whole process
  group) reaches only this process, which lets the start finish and then stops the
  cluster cleanly.  While a cluster is started or stopped (:func:`signals_held`), a
  further Ctrl-C or SIGTERM is noted, not raised.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import struct
import threading

from .params import ParameterError

__all__ = ["check_scheduler", "max_local_workers", "probe_scheduler", "start", "close", "signals_held", "HeldSignals",
           "CONNECT_TIMEOUT_S", "WORKER_BYTES"]

# the Client's connect timeout, and the probe's for the whole handshake
CONNECT_TIMEOUT_S = 20.0
DEFAULT_PORT = 8786  # Dask's
# memory one local worker process takes: 320 MB resident measured after its first
# flexion trial (numba's compiled kernels, MuJoCo, Dask), plus headroom for a chunk's
# per-trial state (its recorded channels are bounded separately, study.CHUNK_BYTES)
WORKER_BYTES = 512 * 1024 * 1024
WORKERS_PER_CORE = 2  # more only add start-up time and memory: each worker is CPU-bound
# a Dask handshake is a small dict ({"compression", "python", "pickle-protocol"}, ~60 bytes)
_HANDSHAKE_MAX = 64 * 1024
# how long a local cluster's start may take after an interruption before it is given up
_START_WAIT_S = 120.0


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def max_local_workers() -> tuple[int, str]:
    """The most local:N worker processes this machine takes, and why (for the message)."""
    from .engine import fmt_bytes, available_memory_bytes

    cores = _cores()
    n, why = WORKERS_PER_CORE * cores, f"{WORKERS_PER_CORE} per core, {cores} core(s)"
    mem = available_memory_bytes()
    if mem is not None and mem // WORKER_BYTES < n:
        n = max(1, int(mem // WORKER_BYTES))
        why = f"{fmt_bytes(WORKER_BYTES)} each, {fmt_bytes(mem)} of memory available"
    return n, why


def _bad(spec, what: str) -> ParameterError:
    return ParameterError(f"scheduler {spec!r} {what}", name="scheduler", value=spec, what=what)


def _host_port(spec: str, rest: str) -> tuple[str, int]:
    what = "must be a Dask scheduler's address tcp://HOST:PORT (or HOST:PORT) or local:N"
    if not rest or any(ch in rest for ch in "/?#@ \t"):
        raise _bad(spec, what)
    if rest.startswith("["):  # [IPv6]:PORT
        host, close_, tail = rest[1:].partition("]")
        if not close_ or (tail and not tail.startswith(":")):
            raise _bad(spec, what)
        port = tail[1:] if tail else None
    elif rest.count(":") > 1:
        raise _bad(spec, what + " (an IPv6 host in brackets: tcp://[::1]:8786)")
    else:
        host, sep, port = rest.partition(":")
        port = port if sep else None
    if not host:
        raise _bad(spec, what)
    if port is None:
        return host, DEFAULT_PORT
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise _bad(spec, f"has port {port!r}, which must be a number in 1..65535")
    return host, int(port)


def check_scheduler(spec) -> tuple[str, object]:
    """("local", N) or ("tcp", (host, port)) for a --scheduler value; ParameterError (one
    line) for anything else: another scheme (http://, inproc://, ...), a malformed
    address, local:N with N < 1 or more than this machine takes.  No network."""
    if not isinstance(spec, str) or not spec.strip():
        raise bad_scheduler(spec)
    s = spec.strip()
    if s.startswith("local:"):
        text = s.split(":", 1)[1].strip()
        digits = text.isascii() and text.isdigit()
        n = int(text[:18]) if digits else 0  # more than 18 digits: more than any machine takes anyway
        if n < 1:
            raise _bad(spec, "must be local:N with N >= 1 worker processes")
        most, why = max_local_workers()
        if n > most or len(text) > 18:
            shown = f"local:{text}" if len(text) <= 24 else f"local:{text[:8]}... ({len(text)} digits)"
            what = f"is more worker processes than this machine takes: at most local:{most} ({why})"
            raise ParameterError(f"scheduler {shown!r} {what}", name="scheduler", value=shown, what=what)
        return "local", n
    scheme, sep, rest = s.partition("://")
    if not sep:
        scheme, rest = "tcp", s
    if scheme != "tcp":
        raise _bad(spec, f"is not a Dask scheduler's address ({scheme}://): give tcp://HOST:PORT or local:N")
    return "tcp", _host_port(spec, rest)


def bad_scheduler(spec) -> ParameterError:
    from .params import bad_value

    return bad_value("scheduler", spec, "must be a Dask scheduler's address (tcp://host:port) or local:N")


def _handshake_bytes() -> bytes:
    """This process's Dask comm handshake as it goes on the wire (distributed.comm.tcp)."""
    import pickle
    import sys

    from distributed.protocol import dumps
    from distributed.protocol.utils import pack_frames

    body = pack_frames(dumps({"compression": None, "python": tuple(sys.version_info[:3]),
                              "pickle-protocol": pickle.HIGHEST_PROTOCOL}))
    return struct.pack("Q", len(body)) + body


def _recv_exact(sock, n: int, t_end: float) -> bytes:
    """n bytes (fewer if the peer closes); TimeoutError once t_end (time.monotonic) passes."""
    import time

    buf = bytearray()
    while len(buf) < n:
        left = t_end - time.monotonic()
        if left <= 0:
            raise TimeoutError
        sock.settimeout(left)
        b = sock.recv(n - len(buf))
        if not b:
            break
        buf += b
    return bytes(buf)


def probe_scheduler(spec: str, host: str, port: int, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Check that host:port answers as a Dask server does: it sends its comm handshake
    (a length-prefixed msgpack dict) as soon as it accepts.  ParameterError (one line)
    when nothing listens, when it sends nothing within timeout_s (an HTTP server waits
    for a request) or something else (a proxy's 'HTTP/1.1 400'); every length is
    checked before anything is read, so no answer makes this allocate more than a few kB."""
    import time

    t_end = time.monotonic() + timeout_s
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except socket.gaierror as e:
        raise _bad(spec, f"cannot be reached: host {host!r} is unknown ({e.strerror})") from None
    except (TimeoutError, socket.timeout):
        raise _bad(spec, f"cannot be reached: no connection within {timeout_s:g} s") from None
    except OSError as e:
        raise _bad(spec, f"cannot be reached: {e.strerror or e.__class__.__name__}") from None
    what = None
    with sock:
        try:
            sock.settimeout(max(0.1, t_end - time.monotonic()))
            sock.sendall(_handshake_bytes())  # as a Dask client does; its answer comes regardless
            head = _recv_exact(sock, 8, t_end)
            if len(head) < 8:
                what = "closed the connection without a Dask handshake" if not head else None
            if what is None:
                (n,) = struct.unpack("Q", head) if len(head) == 8 else (0,)
                if len(head) < 8 or not 16 <= n <= _HANDSHAKE_MAX:
                    what = f"answered {head!r}, not a Dask handshake"
            if what is None:
                body = _recv_exact(sock, n, t_end)
                if not _is_handshake(body):
                    what = f"answered {(head + body)[:16]!r}..., not a Dask handshake"
        except (TimeoutError, socket.timeout):
            what = f"sent no Dask handshake within {timeout_s:g} s"
        except OSError as e:
            what = f"failed during the Dask handshake ({e.strerror or e.__class__.__name__})"
    if what is not None:
        raise _bad(spec, f"is not a Dask scheduler: it {what}")


def _is_handshake(body: bytes) -> bool:
    """body (the bytes after the length) a Dask handshake: frame count and lengths that
    add up, a msgpack dict naming the peer's pickle protocol."""
    if len(body) < 16:
        return False
    (nf,) = struct.unpack_from("Q", body)
    if not 1 <= nf <= 16 or len(body) < 8 * (1 + nf):
        return False
    lengths = struct.unpack_from(f"{nf}Q", body, 8)
    if 8 * (1 + nf) + sum(lengths) != len(body):
        return False
    try:
        from distributed.protocol.utils import unpack_frames
        from distributed.protocol import loads

        msg = loads(unpack_frames(body), deserialize=False)
    except Exception:
        return False
    return isinstance(msg, dict) and "pickle-protocol" in msg


class HeldSignals:
    """SIGINT and SIGTERM noted, not raised, from hold() to release() (main thread;
    elsewhere a no-op): a second Ctrl-C or SIGTERM cannot cut a cluster's start or stop
    short (which leaves worker processes, semaphores and "Exception ignored in atexit"
    tracebacks behind) nor the write of study.json's final status.  got: the signals
    that came meanwhile.  Held within another hold (a cluster closed while a study and
    its sweep hold them), release() also hands what came to the outer one: a signal
    that lands in the inner hold is not lost to the holder that acts on it."""

    def __init__(self):
        self.got: list[int] = []
        self._previous: dict | None = None
        self._from = 0  # got's first signal of the current hold

    def _note(self, signum, frame):
        self.got.append(signum)

    def hold(self) -> "HeldSignals":
        if self._previous is None and threading.current_thread() is threading.main_thread():
            self._previous = {}
            self._from = len(self.got)
            for s in (signal.SIGINT, signal.SIGTERM):
                self._previous[s] = signal.signal(s, self._note)
        return self

    def release(self) -> None:
        previous, self._previous = self._previous, None
        for s, h in (previous or {}).items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        for s in self.got[self._from:] if previous else ():
            outer = previous.get(s)
            if isinstance(getattr(outer, "__self__", None), HeldSignals) and outer.__func__ is HeldSignals._note:
                outer(s, None)


@contextlib.contextmanager
def signals_held():
    """HeldSignals for the block; yields the list of the signals that came."""
    h = HeldSignals().hold()
    try:
        yield h.got
    finally:
        h.release()


def local_cluster(n: int):
    """(client, cluster): a Dask LocalCluster of n worker processes (one thread each) on
    loopback, every port the kernel's pick, and its client.  start() calls it, as this
    module's attribute, in its start thread: a hook for tests and embedders (replace it
    to time or fake the start)."""
    import logging

    from distributed import Client, LocalCluster

    from .dask_worker import QuietHeartbeat

    # loopback only, every port the kernel's pick: the scheduler's, its HTTP server's
    # (dashboard_address=None would mean 8787; no dashboard is served on it), the
    # workers' and their nannies'; one thread per worker process
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", scheduler_port=0,
                           dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                           worker_dashboard_address=None, silence_logs=logging.ERROR,
                           plugins={QuietHeartbeat()})  # see neuroelbow.dask_worker
    try:
        client = Client(cluster)
    except BaseException:
        cluster.close()
        raise
    return client, cluster


def start(spec: str):
    """(client, cluster or None, numba threads per worker or None) for a checked
    --scheduler value.  Runs in a thread with SIGINT blocked (see the module's doc);
    Ctrl-C or SIGTERM meanwhile: the start is let finish (at most _START_WAIT_S), the
    cluster stopped, and the KeyboardInterrupt (neuroelbow.io.Terminated) raised."""
    kind, where = check_scheduler(spec)
    box: dict = {}
    # the start's end, as an Event: not Thread.join, which a KeyboardInterrupt raised
    # inside it leaves believing the thread has ended (CPython 3.11's
    # _wait_for_tstate_lock marks a thread still running as stopped), so the cluster
    # it went on to start was never closed here and distributed's exit hook closed it
    # with a traceback
    done = threading.Event()

    def run():
        try:
            if hasattr(signal, "pthread_sigmask"):
                # multiprocessing's resource tracker first: starting it unblocks SIGINT in
                # the thread that starts it (CPython's resource_tracker.ensure_running)
                from multiprocessing import resource_tracker

                resource_tracker.ensure_running()
                signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
            if kind == "local":
                box["result"] = local_cluster(where)
            else:
                from distributed import Client

                host, port = where
                addr = f"tcp://[{host}]:{port}" if ":" in host else f"tcp://{host}:{port}"
                box["result"] = (Client(addr, timeout=f"{CONNECT_TIMEOUT_S:g}s"), None)
        except BaseException as e:  # noqa: BLE001  (raised again in the caller's thread)
            box["error"] = e
        finally:
            done.set()

    t = threading.Thread(target=run, name="neuroelbow-dask-start", daemon=True)
    t.start()
    try:
        while not done.wait(0.1):
            pass
    except KeyboardInterrupt:
        with signals_held():
            done.wait(_START_WAIT_S)
            if "result" in box:
                close(*box["result"])
        raise
    if "error" in box:
        e = box["error"]
        if kind == "tcp" and isinstance(e, Exception):  # it answered as Dask, then refused this client
            why = (str(e).strip().splitlines() or [""])[0][:200]
            raise _bad(spec, f"cannot connect ({e.__class__.__name__}: {why})") from None
        raise e
    client, cluster = box["result"]
    threads = max(1, _cores() // where) if kind == "local" else None
    return client, cluster, threads


def close(client, cluster) -> None:
    """Close a client and its local cluster (signals held meanwhile)."""
    with signals_held():
        for obj in (client, cluster):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001  (a cluster already half gone: nothing more to do)
                    pass
