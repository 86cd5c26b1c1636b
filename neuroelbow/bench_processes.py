"""`neuroelbow bench`'s items measured in fresh processes: (i) start-up (the imports,
`--help`, `params`, the isometric protocol as a whole process against the floor, the
import and cache-load times) and (f) the cold starts, and (j) a sweep with the dynamic
feed-forward against the same with the static one (see neuroelbow.bench)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from . import plan_store

BENCH_EXCITATIONS = (5.0, 10.0, 20.0, 40.0, 60.0, 80.0, 100.0)


# (i) start-up, each in a fresh process (python -m neuroelbow.cli is the `neuroelbow` command)
PROTOCOL_ARGS = ("isometric", "--excitation", ",".join(f"{x:g}" for x in BENCH_EXCITATIONS), "--trials", "20",
                 "--duration", "3", "--discard", "1")
COLD_MVC_ARGS = ("isometric", "--target-mvc", "2,5,10,20,40", "--trials", "20", "--duration", "3")
BASE_IMPORT = "import mujoco, numba, numpy"
# what `neuroelbow isometric` imports, then its kernels' first calls (numba's start and
# the cached kernels' load: the first of two identical small runs less the second)
_CACHE_LOAD_SCRIPT = """
import json, sys, time
t0 = time.perf_counter()
import neuroelbow.cli, neuroelbow.commands, neuroelbow.report, neuroelbow.scenarios as api
model = api.Model()
t1 = time.perf_counter()
print("-- imported", file=sys.stderr, flush=True)
kw = dict(excitation=[20.0], trials=2, duration_s=0.05, discard_s=0.0)
api.isometric(model, **kw)
t2 = time.perf_counter()
api.isometric(model, **kw)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_s": t2 - t1, "again_s": t3 - t2}))
"""

# the floor (b) as a whole process: the same imports MuJoCo and the muscle kernel need,
# the cached kernel's load, then MuJoCo alone (mujoco.batch) and the muscle kernel alone
# once each on the protocol's trial-steps (the protocol's trials as _floor_inputs makes them)
_FLOOR_SCRIPT = """
import sys
import numpy as np
from mujoco import batch as mjbatch
from neuroelbow import engine, kernels as K
from neuroelbow.params import ModelParams
from neuroelbow.plant import Plant
levels, trials = [float(x) for x in sys.argv[1].split(",")], int(sys.argv[2])
params = ModelParams()
plant = Plant.load(params.plant)
nsteps = int(round(float(sys.argv[3]) / plant.dt))
n = (len(levels) + 2) * trials
b = mjbatch.Batch(plant.model, n, nthread=K.get_num_threads())
b.bind("eq_active")[:] = 1
b.bind("qpos")[:] = np.pi / 2
b.step(nstep=nsteps)
e = np.zeros((n, 2))
e[:, 0] = np.repeat(levels + [0.0, 100.0], trials)
keys = engine.trial_keys(0, engine.STREAM_LEVELS, np.tile(np.arange(trials), len(levels) + 2), 2,
                         params.pool.n_units)
lm = np.full((n, 2), params.muscle.l_mtc_ref_m)
st, (rte, fmax, kse), mp = engine.build_state(params, keys, e, lm, dt=plant.dt)
K.run_muscles(nsteps, plant.dt, e, lm, K.MuscleIn(rte=rte, fmax=fmax, kse=kse, keys=keys, mp=mp,
                                                  isi_cv=np.full(2, mp[K.P_CV]), rate_mode=np.zeros(2, np.uint8)),
              st, np.zeros((n, 2, nsteps)))
"""


def host_load() -> str:
    """The host's load average over 1, 5 and 15 minutes (os.getloadavg), as text."""
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def _floor_sum(parts) -> float:
    """The floor (s) from one floor_parts(): the faster MuJoCo alone plus the muscle kernel alone."""
    t_loop, t_batch, t_mus = parts
    return min(t_loop, t_batch) + t_mus


def _process(args, env=None, cwd=None) -> tuple[float, subprocess.CompletedProcess]:
    """Wall time (s) of one fresh process, and the process; a failure raises."""
    t0 = time.perf_counter()
    p = subprocess.run(list(args), env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"bench: {' '.join(args)} failed: {p.stderr.strip()[-400:]}")
    return wall, p


def import_time_s(report: str) -> float:
    """The time (s) of the imports in a `python -X importtime` report: the sum of its
    top-level imports' cumulative times (what the interpreter's start imports, site,
    included)."""
    total = 0
    for line in report.splitlines():
        if line.startswith("import time:") and "self [us]" not in line:
            _, cumulative, name = line.split("|", 2)
            if not name.startswith("  "):  # one space after the bar: a top-level import
                total += int(cumulative)
    return total / 1e6


def sources_precompiled() -> bool:
    """Whether a new process loads this package's modules from bytecode: Python may
    write it (the bench's round 0 then does), or every module's is beside it and
    current (a non-editable install writes it; an editable one under
    PYTHONDONTWRITEBYTECODE has none, or stale files, and compiles every module from
    source in every process)."""
    from pathlib import Path

    return not sys.flags.dont_write_bytecode or all(bytecode_current(p) for p in Path(__file__).parent.glob("*.py"))


def bytecode_current(src) -> bool:
    """Whether the source file src has bytecode in its __pycache__ that Python would load
    (its header's magic number, and for a timestamp-checked file the source's mtime and
    size)."""
    import importlib.util

    try:
        with open(importlib.util.cache_from_source(str(src)), "rb") as f:
            head = f.read(16)
    except OSError:
        return False
    st = os.stat(src)
    stamp = (int(st.st_mtime) & 0xFFFFFFFF).to_bytes(4, "little") + (st.st_size & 0xFFFFFFFF).to_bytes(4, "little")
    # the header: magic, flags (0: checked by the source's mtime and size), mtime, size
    return head[:4] == importlib.util.MAGIC_NUMBER and (head[4:8] != bytes(4) or head[8:16] == stamp)


def bench_startup(log, floor_parts, cold: bool = True, rounds: int = 5) -> dict:
    """(i) start-up and the whole process, in fresh processes, rounds alternate rounds
    (each round runs every item once, then the floor (b) in this process), as medians;
    each ratio is the median of the rounds' ratios.  (f) cold starts: an empty numba
    cache, once each."""
    py = sys.executable
    cli = (py, "-m", "neuroelbow.cli")
    floor_args = (",".join(f"{x:g}" for x in BENCH_EXCITATIONS), "20", "3")  # PROTOCOL_ARGS' trials, duration
    items = {"import_base": (py, "-c", BASE_IMPORT), "import_cli": (py, "-c", "import neuroelbow.cli"),
             "help": (*cli, "--help"), "params": (*cli, "params"), "protocol": (*cli, *PROTOCOL_ARGS),
             "floor_process": (py, "-c", _FLOOR_SCRIPT, *floor_args)}
    timed = {"importtime_base": (py, "-X", "importtime", "-c", BASE_IMPORT),
             "importtime_cli": (py, "-X", "importtime", "-c", "import neuroelbow.cli"),
             "cache_load": (py, "-X", "importtime", "-c", _CACHE_LOAD_SCRIPT)}
    env = dict(os.environ, RERUN_ANALYTICS="false")
    runs = {k: [] for k in (*items, "floor", "importtime_base", "importtime_cli", "importtime_command",
                            "first_call_imports", "cache_load")}
    with tempfile.TemporaryDirectory() as cwd:
        for r in range(rounds + 1):  # round 0 warms the cache (and the page cache): not counted
            order = list(items) if r % 2 else list(items)[::-1]  # alternate the order too
            walls = {k: _process(items[k], env, cwd)[0] for k in order}
            reports = {k: _process(a, env, cwd)[1] for k, a in timed.items()}
            floor = _floor_sum(floor_parts())
            if r == 0:
                continue
            for k, v in walls.items():
                runs[k].append(v)
            runs["floor"].append(floor)
            runs["importtime_base"].append(import_time_s(reports["importtime_base"].stderr))
            runs["importtime_cli"].append(import_time_s(reports["importtime_cli"].stderr))
            before, _, after = reports["cache_load"].stderr.partition("-- imported")
            c = json.loads(reports["cache_load"].stdout.strip().splitlines()[-1])
            runs["importtime_command"].append(import_time_s(before))
            runs["first_call_imports"].append(import_time_s(after))
            runs["cache_load"].append(c["first_s"] - c["again_s"])
    med = {k: float(np.median(v)) for k, v in runs.items()}

    def ratio(a, b):
        return float(np.median(np.array(runs[a]) / np.array(runs[b])))

    out = {f"i_{k}_s": v for k, v in med.items()}
    out.update({"i_rounds": rounds, "i_import_cli_ratio": ratio("import_cli", "import_base"),
                "i_help_ratio": ratio("help", "import_base"), "i_params_ratio": ratio("params", "import_base"),
                "i_protocol_over_floor": ratio("protocol", "floor"),
                "i_protocol_over_floor_process": ratio("protocol", "floor_process"),
                "i_importtime_cli_ratio": ratio("importtime_cli", "importtime_base"),
                "i_importtime_command_ratio": ratio("importtime_command", "importtime_base")})
    log(f"(i) start-up, fresh processes, medians of {rounds} alternate rounds (ratio: median of the rounds' "
        f"ratios); load average {host_load()}")
    if not sources_precompiled():
        log("(i)   note: this package's modules have no bytecode beside them and Python may not write it "
            "(PYTHONDONTWRITEBYTECODE, a read-only tree): every process compiles them from source (~0.2 s "
            "of the protocol); a non-editable install (`pip install .`) has it")
    log(f"(i)   `python -c '{BASE_IMPORT}'` {med['import_base']:.2f} s: the base of the next three")
    log(f"(i)   `python -c 'import neuroelbow.cli'` {med['import_cli']:.2f} s ({out['i_import_cli_ratio']:.2f}x); "
        f"`neuroelbow --help` {med['help']:.2f} s ({out['i_help_ratio']:.2f}x); `neuroelbow params` "
        f"{med['params']:.2f} s ({out['i_params_ratio']:.2f}x)")
    log(f"(i)   `neuroelbow {' '.join(PROTOCOL_ARGS)}` as a whole process {med['protocol']:.2f} s against "
        f"the floor (b) {med['floor']:.2f} s in this process: {out['i_protocol_over_floor']:.2f}x; against "
        f"the floor as a whole process (its imports, its kernel's load, MuJoCo alone and the muscle kernel alone "
        f"once) {med['floor_process']:.2f} s: {out['i_protocol_over_floor_process']:.2f}x")
    log(f"(i)   import time (python -X importtime): {BASE_IMPORT} {med['importtime_base']:.3f} s; "
        f"neuroelbow.cli {med['importtime_cli']:.3f} s ({out['i_importtime_cli_ratio']:.2f}x); what "
        f"`neuroelbow isometric` imports {med['importtime_command']:.3f} s ({out['i_importtime_command_ratio']:.2f}x)")
    log(f"(i)   cache load (the kernels' first calls less the same calls again: numba's start, its own imports "
        f"{med['first_call_imports']:.3f} s, and the cached kernels' load): {med['cache_load']:.2f} s")
    if cold:
        with tempfile.TemporaryDirectory() as cwd:
            for name, args in (("protocol", PROTOCOL_ARGS), ("target_mvc", COLD_MVC_ARGS)):
                with tempfile.TemporaryDirectory() as cache:
                    out[f"f_cold_{name}_s"] = _process((*cli, *args), dict(env, NUMBA_CACHE_DIR=cache), cwd)[0]
        out["f_warm_protocol_s"] = med["protocol"]
        from .compile_ahead import ENV, enabled

        ahead = ("a helper process compiling the unit kernel alongside (neuroelbow.compile_ahead)" if enabled()
                 else f"without the compile-ahead helper ({ENV}=0)")
        log(f"(f) cold start (empty numba cache, compilation included; {ahead}), a new process: `neuroelbow "
            f"{' '.join(PROTOCOL_ARGS)}` {out['f_cold_protocol_s']:.1f} s (warm: {med['protocol']:.1f} s); "
            f"`neuroelbow {' '.join(COLD_MVC_ARGS)}` {out['f_cold_target_mvc_s']:.1f} s")
    return out


# (j) the sweep of the dynamic feed-forward's goal: 4 speeds, 50 -> 120 deg, 8 trials each
BENCH_SWEEP = ["sweep", "--speeds", "2,5,10,20", "--resistances", "0", "--start", "50", "--amplitude", "70",
               "--trials", "8"]
_SWEEP_SCRIPT = """
import json, sys, time
from neuroelbow import feedforward
learn = [0.0]
orig = feedforward.learn_plans
def timed(*a, **k):
    t0 = time.perf_counter()
    try:
        return orig(*a, **k)
    finally:
        learn[0] += time.perf_counter() - t0
feedforward.learn_plans = timed
from neuroelbow.cli import main
code = main(sys.argv[1:])
print(json.dumps({"learn_s": learn[0]}))
sys.exit(code)
"""


def bench_sweep_learning(log=print, pairs: int = 2) -> dict:
    """(j) The sweep BENCH_SWEEP in fresh processes with the dynamic feed-forward and
    with controller.feedforward = "static", alternately (rounds of runs: a change in the
    shared host's load falls on all alike): the medians, their ratio (goal <= 1.25)
    and the learning's share of the learned sweep (the time in feedforward.learn_plans,
    every plan of the sweep learned together; goal <= 20 %).  Each round's learned
    sweep starts from an empty disk store of plans (plan_store) and fills it; a second
    process of the same sweep then reads its plans there ("stored")."""

    walls = {"dynamic": [], "stored": [], "static": []}
    learn = []
    with tempfile.TemporaryDirectory() as d:
        static = os.path.join(d, "static.toml")
        with open(static, "w") as f:
            f.write('[controller]\nfeedforward = "static"\n')
        store = os.path.join(d, "store")
        env = dict(os.environ, RERUN_ANALYTICS="false", **{plan_store.ENV: store})
        for _ in range(pairs):
            shutil.rmtree(store, ignore_errors=True)
            for kind, extra in (("dynamic", []), ("stored", []), ("static", ["--params", static])):
                t0 = time.perf_counter()
                p = subprocess.run([sys.executable, "-c", _SWEEP_SCRIPT, *BENCH_SWEEP, *extra], cwd=d, env=env,
                                   capture_output=True, text=True)
                walls[kind].append(time.perf_counter() - t0)
                if p.returncode != 0:
                    raise RuntimeError(f"bench: neuroelbow {' '.join(BENCH_SWEEP + extra)} failed: "
                                       f"{p.stderr.strip()[-400:]}")
                if kind == "dynamic":
                    learn.append(json.loads(p.stdout.strip().splitlines()[-1])["learn_s"])
    dyn, sto, sta, lrn = (float(np.median(v)) for v in (walls["dynamic"], walls["stored"], walls["static"], learn))
    out = {"j_sweep_dynamic_s": dyn, "j_sweep_static_s": sta, "j_sweep_ratio": dyn / sta,
           "j_sweep_learning_s": lrn, "j_sweep_learning_share": lrn / dyn,
           "j_sweep_stored_s": sto, "j_sweep_stored_ratio": sto / sta}
    log(f"(j) `neuroelbow {' '.join(BENCH_SWEEP)}` in fresh processes (median of {pairs} alternate rounds): "
        f"learned feed-forward {dyn:.1f} s, static {sta:.1f} s: {dyn / sta:.2f}x (goal <= 1.25); its "
        f"learning {lrn:.1f} s = {100 * lrn / dyn:.0f} % of the sweep (goal <= 20 %); a second process, "
        f"its plans read from the disk store: {sto:.1f} s, {sto / sta:.2f}x static")
    return out
