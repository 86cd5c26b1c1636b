"""Remake the viewer screenshots in docs/ (docs/viewer_flex.png, docs/viewer_isometric.png).

    python -m neuroelbow.viz.screenshots [--out docs] [--min-wait 30] [--max-wait 300]

Each screenshot: write a recording with :func:`neuroelbow.viz.record.write_recording`, serve it
with rerun-sdk's own viewer (``rerun --serve-web --web-viewer FILE.rrd`` on free
loopback ports), open the web viewer in headless Chromium (software WebGL:
SwiftShader) through playwright-core, wait until the page has settled (at least
--min-wait s, then until two screenshots 5 s apart are identical, at most --max-wait
s) and keep the last screenshot.

Needs (none are Python dependencies of the project):
* Chromium: ``apt-get install -y chromium`` (Debian; /usr/bin/chromium, or $CHROMIUM);
* Node.js and npm; playwright-core is installed once with npm into
  $NEUROELBOW_PLAYWRIGHT_DIR (default ~/.cache/neuroelbow-screenshots), never into
  the repository, and no browser is downloaded (playwright drives the system Chromium).

The recordings are made by the CLI itself: ``neuroelbow flex --speed 5 --amplitude 40
--rrd FILE`` (10 trials, seed 0, trial 0 at full detail) and ``neuroelbow
isometric --excitation 20 --trials 3 --duration 3 --discard 1 --rrd FILE``; with a CLI
that has no --rrd, the same runs go through the API.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import quote

HERE = Path(__file__).resolve().parent
NODE_SCRIPT = HERE / "screenshot.cjs"
DEFAULT_PLAYWRIGHT_DIR = Path(os.environ.get("NEUROELBOW_PLAYWRIGHT_DIR",
                                             Path.home() / ".cache" / "neuroelbow-screenshots"))
VIEWPORT = (1600, 900)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


def ensure_playwright(dirpath: Path = DEFAULT_PLAYWRIGHT_DIR) -> Path:
    """playwright-core under dirpath/node_modules (npm install once); returns dirpath."""
    if (dirpath / "node_modules" / "playwright-core" / "package.json").is_file():
        return dirpath
    npm = shutil.which("npm")
    if npm is None:
        raise RuntimeError("npm is needed to install playwright-core (apt-get install -y npm)")
    dirpath.mkdir(parents=True, exist_ok=True)
    if not (dirpath / "package.json").exists():
        (dirpath / "package.json").write_text('{"private": true}\n')
    _log(f"installing playwright-core into {dirpath} (npm; no browser download)")
    env = dict(os.environ, PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD="1")
    subprocess.run([npm, "install", "--no-audit", "--no-fund", "--prefix", str(dirpath), "playwright-core"],
                   check=True, env=env)
    return dirpath


def chromium_path() -> str:
    for c in (os.environ.get("CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"),
              shutil.which("chromium-browser")):
        if c and Path(c).is_file():
            return str(c)
    raise RuntimeError("Chromium was not found: apt-get install -y chromium (or set $CHROMIUM)")


def screenshot(rrd: Path, png: Path, *, min_wait_s: float = 30.0, max_wait_s: float = 300.0,
               at_fraction: float | None = None) -> Path:
    """Serve rrd with rerun's web viewer and screenshot it into png (see the module doc).

    One page is captured after min_wait_s, then every 5 s until two captures in a row
    are identical or max_wait_s.  at_fraction: then put the viewer's time cursor at
    this fraction of the recording's time range (a click on the time panel's scrubber)
    and let it settle again."""
    from .viewer import rerun_executable

    pw_dir = ensure_playwright()
    grpc_port, web_port = _free_port(), _free_port()
    while web_port == grpc_port:
        web_port = _free_port()
    # BROWSER=true: --web-viewer must not try to open a browser of its own
    env = dict(os.environ, RERUN_ANALYTICS="false", BROWSER="true")
    cmd = [str(rerun_executable()), "--bind", "127.0.0.1", "--port", str(grpc_port), "--web-viewer-port",
           str(web_port), "--serve-web", "--web-viewer", str(rrd)]
    server_log = tempfile.TemporaryFile(mode="w+")
    server = subprocess.Popen(cmd, env=env, stdout=server_log, stderr=subprocess.STDOUT)
    try:
        if server.poll() is not None:
            raise RuntimeError("the rerun web viewer server exited at once")
        _wait_port(web_port, 60)
        _wait_port(grpc_port, 60)
        data = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        url = f"http://127.0.0.1:{web_port}/?url={quote(data, safe='')}"
        with tempfile.TemporaryDirectory() as td:
            # one browser session, several shots: the node script takes a comma list of waits
            waits = [int(min_wait_s * 1000)]
            while sum(waits) / 1000 + 5 <= max_wait_s:
                waits.append(5000)
            shot = Path(td) / "shot.png"
            _log(f"screenshot of {rrd.name}: {url}")
            log = _snap_series(url, shot, waits, pw_dir, at_fraction)
            png.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(shot, png)
            _log(f"wrote {png} ({log.strip().splitlines()[-1] if log.strip() else ''})")
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        server_log.close()
    return png


def _snap_series(url: str, out: Path, waits: list[int], pw_dir: Path, at: float | None = None) -> str:
    """Capture the page after each wait; the node script saves out once two consecutive
    captures are identical (or after the last wait).  Returns its log."""
    node = shutil.which("node")
    if node is None:
        raise RuntimeError("node (Node.js) is needed for playwright-core")
    env = dict(os.environ, PLAYWRIGHT_CORE_DIR=str(pw_dir))
    total = sum(waits) / 1000
    p = subprocess.run([node, str(NODE_SCRIPT), url, str(out), ",".join(map(str, waits)), str(VIEWPORT[0]),
                        str(VIEWPORT[1]), chromium_path(), *([f"{at:g}"] if at is not None else [])], env=env, capture_output=True, text=True,
                       timeout=total + 300)
    if p.returncode != 0 or not out.is_file():
        raise RuntimeError(f"the screenshot of {url} failed:\n{p.stderr[-3000:]}")
    return p.stdout


FLEX_CLI = ("flex", "--speed", "5", "--amplitude", "40")


def _cli_recording(args, path: Path) -> bool:
    """Let the neuroelbow CLI itself write the recording (`neuroelbow ARGS --rrd path`);
    False when this CLI has no --rrd (then the caller records through the API)."""
    env = dict(os.environ, RERUN_ANALYTICS="false")
    p = subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args, "--rrd", str(path)], env=env,
                       capture_output=True, text=True, timeout=1800, cwd=str(HERE.parent))
    if p.returncode == 0 and path.is_file():
        return True
    _log(f"`neuroelbow {' '.join(args)} --rrd` did not write a recording (exit {p.returncode}: "
         f"{p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ''}); recording through the API")
    return False


def make_flex_recording(path: Path) -> Path:
    """The recording `neuroelbow flex --speed 5 --amplitude 40 --rrd flex.rrd` writes: the
    CLI itself when it has --rrd, else the same run through the API (10 trials, seed 0,
    trial 0 at full detail)."""
    if _cli_recording(FLEX_CLI, path):
        return path
    import neuroelbow as ne

    fx = ne.flexion(ne.Model(), speed_deg_s=5.0, amplitude_deg=40.0, field=ne.Field("load", 0.0), trials=10,
                    seed=0, detail_trial=0)
    return fx.record(path, detail="full")


ISOMETRIC_CLI = ("isometric", "--excitation", "20", "--trials", "3", "--duration", "3", "--discard", "1")


def make_isometric_recording(path: Path) -> Path:
    """`neuroelbow isometric --excitation 20 --trials 3 --duration 3 --discard 1 --rrd path`
    (trial 0, full detail), or the same run through the API."""
    if _cli_recording(ISOMETRIC_CLI, path):
        return path
    import neuroelbow as ne

    iso = ne.isometric(ne.Model(), excitation=[20.0], trials=3, duration_s=3.0, discard_s=1.0, seed=0, detail_trial=0)
    return iso.record(path, detail="full")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m neuroelbow.viz.screenshots", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE.parent / "docs"), help="output directory (default docs/)")
    ap.add_argument("--min-wait", type=float, default=30.0, help="first screenshot after this many s (default 30)")
    ap.add_argument("--max-wait", type=float, default=300.0, help="give up waiting for a settled page after this")
    ap.add_argument("--only", choices=("flex", "isometric"), help="make only this screenshot")
    ap.add_argument("--keep-rrd", action="store_true", help="keep the .rrd files beside the PNGs")
    args = ap.parse_args(argv)
    os.environ.setdefault("RERUN_ANALYTICS", "false")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as td:
        work = out if args.keep_rrd else Path(td)
        jobs = []
        if args.only in (None, "flex"):
            jobs.append(("flex", make_flex_recording, 0.55))  # ~5.8 s of 10.5 s: mid-flexion
        if args.only in (None, "isometric"):
            jobs.append(("isometric", make_isometric_recording, 0.5))
        for name, make, at in jobs:
            rrd = make(work / f"viewer_{name}.rrd")
            _log(f"recorded {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
            screenshot(rrd, out / f"viewer_{name}.png", min_wait_s=args.min_wait, max_wait_s=args.max_wait,
                       at_fraction=at)
    return 0


if __name__ == "__main__":
    sys.exit(main())
