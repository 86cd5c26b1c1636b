"""`neuroelbow bench`: how fast the engine is against this machine's floor, in one run.

(a) the isometric protocol (E = 5..100, 20 trials x 3 s, plus its baseline and MVC
    trials); (a') the same with the common-drive parameter set;
(b) the floor for the same trial-steps: MuJoCo stepping with no muscles (the faster
    of mujoco.batch.Batch and a compiled loop over mj_step) plus the muscle kernel
    alone ((b') the muscle kernel with the common input on, and with the common-drive
    set, side by side with it off; (b'') with pool.stimulation = "pulse" side by side
    with the paper's interval rule); (c) = (a)/(b); (d) the straightforward implementation (Python loop per
    trial and step, NumPy over units, mj_step per step) timed on a subset and scaled;
(e) the real-time factor of one closed-loop 20 s slow flexion, and the time its
    dynamic feed-forward takes to learn (once per plan); (f) cold starts (an empty
    numba cache) of the isometric protocol and of a %MVC-calibrated run, new processes;
(i) start-up, fresh processes in alternate rounds: `import neuroelbow.cli`,
    `neuroelbow --help` and `neuroelbow params` against `import mujoco, numba, numpy`;
    the isometric protocol as a whole process against the floor (b), measured between
    the rounds; the import time (`python -X importtime`) and the cache-load time;
(h) studies (neuroelbow.study): throughput of a flexion study in this process and
    on a Dask LocalCluster of 2 worker processes, against the isometric fused loop
    of (a); peak RSS of a study of 200 and of 2,000 flexion trials of 10 s, each in
    a fresh process; the cost of writing its Parquet tables;
(j) a sweep of 4 speeds x 8 trials in fresh processes with the dynamic feed-forward
    against the same with the static one, and the learning's share of it;
(k) the surface EMG's synthesis for one recorded 20 s slow flexion against the
    simulation's own time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import timeit

import numpy as np

from . import engine
from . import plan_store
from .bench_processes import BENCH_EXCITATIONS, bench_startup, bench_sweep_learning, host_load
from . import kernels as K
from .isometric import IsometricProtocol, run_isometric
from .movement import build_inputs, realtime_flexion_inputs
from .params import ModelParams
from .plant import Plant



@K.pjit
def _mj_steps(fn, model_addr, data_addrs, nsteps):
    for i in K.prange(data_addrs.shape[0]):
        for _ in range(nsteps):
            K.call_mj_step(fn, model_addr, data_addrs[i])


def _best(f, repeat=3):
    """Best wall time of repeat calls (timeit.repeat, one call each)."""
    return min(timeit.repeat(f, number=1, repeat=repeat))


def time_logging(repeat: int = 5) -> dict:
    """(g) Wall time (best of repeat) of simulating one closed-loop 20 s slow flexion
    with per-unit detail, and of logging it at full and at summary detail to an .rrd
    (the viewer layer, neuroelbow.viz.record, imported here only)."""
    from .viz.record import write_recording

    from .scenarios import Field, Model, flexion

    model = Model()
    plan, field = realtime_flexion_inputs()
    kw = dict(speed_deg_s=plan.speed_deg_s, amplitude_deg=plan.amplitude_deg, start_deg=plan.start_deg,
              field=Field(field.kind, field.level), trials=1, seed=0, detail_trial=0)
    fx = flexion(model, **kw)
    out = {"simulate_s": _best(lambda: flexion(model, **kw), repeat),
           "sim_duration_s": fx.raw.hist.shape[2] * fx.raw.dt}
    with tempfile.TemporaryDirectory() as d:
        for detail in ("full", "summary"):
            path = os.path.join(d, f"{detail}.rrd")
            out[f"log_{detail}_s"] = _best(lambda: write_recording(
                path, scenario="flex", res=fx.raw, trial=0, plant=model.plant, mvc_force_n=model.static_mvc_force_n,
                info={}, plan=fx.plan, detail=detail), repeat)
            out[f"rrd_{detail}_mb"] = os.path.getsize(path) / 1e6
    return out


def _side_by_side(muscles, ps, repeat: int) -> list[float]:
    """The muscle kernel (muscles(p)) with each parameter set of ps, timed in turn for
    max(repeat, 7) rounds, best of each (s): a change in the shared host's load falls
    on all alike.  Each is run once first (compiled or loaded)."""
    for p_ in ps:
        muscles(p_)
    return [min(ts) for ts in zip(*([_best(lambda p_=p_: muscles(p_), 1) for p_ in ps]
                                     for _ in range(max(repeat, 7))))]


def _one_thread_cost(muscles, base, other, repeat: int) -> tuple[float, int]:
    """other's cost against base on one thread (the cost per trial-step with a core to
    spare): the median of max(repeat, 9) alternate pairs' ratios, less 1; and the
    number of pairs."""
    nthreads = K.get_num_threads()
    K.set_num_threads(1)
    try:
        pairs = [_best(lambda: muscles(other), 1) / _best(lambda: muscles(base), 1) for _ in range(max(repeat, 9))]
    finally:
        K.set_num_threads(nthreads)
    return float(np.median(pairs)) - 1.0, len(pairs)


def bench_pulse_stimulation(muscles, params: ModelParams, repeat: int = 5, log=print) -> dict:
    """(b'') The muscle kernel alone (muscles(p): run_bench's, the isometric protocol's
    trial-steps) under pool.stimulation = "pulse" side by side with the paper's
    "interval" rule (docs/model.md#stimulation-pulse): both timed in turn, max(repeat, 7)
    rounds, best of each, so a change in the shared host's load falls on both alike;
    and on one thread, the median of max(repeat, 9) alternate pairs."""
    p_pulse = ModelParams.from_dict({"pool": {"stimulation": "pulse"}}, params)
    t_int, t_pulse = _side_by_side(muscles, (params, p_pulse), repeat)
    one, npairs = _one_thread_cost(muscles, params, p_pulse, repeat)
    log(f"(b'') muscle kernel alone: interval stimulation {t_int:.3f} s, pulse {t_pulse:.3f} s "
        f"({100 * (t_pulse / t_int - 1):+.1f} %); one thread, median of {npairs} alternate pairs "
        f"{100 * one:+.1f} %")
    return {"b_muscle_kernel_interval_s": t_int, "b_muscle_kernel_pulse_s": t_pulse,
            "b_pulse_cost": t_pulse / t_int - 1.0, "b_pulse_cost_one_thread": one}


def time_emg(params, plant, mv, nsteps: int, keys, repeat: int = 5) -> dict:
    """(k) The surface EMG's cost (neuroelbow.emg): one recorded 20 s slow flexion
    (per-unit detail kept) simulated without and with its EMG, in alternate pairs
    (best of each), so a change in the shared host's load falls on both alike.  The
    synthesis' cost is the difference, against the simulation's own time (goal <= 1x)."""
    from .emg import EMG_MODEL

    run = lambda emg: engine.run(params, plant, keys, nsteps, movement=mv, detail_trial=0, emg=emg)  # noqa: E731
    run(EMG_MODEL)  # warm
    plain, with_emg = (min(ts) for ts in zip(*([_best(lambda: run(None), 1), _best(lambda: run(EMG_MODEL), 1)]
                                                for _ in range(repeat))))
    return {"k_simulate_s": plain, "k_simulate_with_emg_s": with_emg, "k_emg_synthesis_s": with_emg - plain,
            "k_emg_cost_x_simulation": (with_emg - plain) / plain}


# (h) a flexion of exactly 10 s: 0.5 s hold, 0.5 s ramps, 7 s at 5 deg/s, 1.5 s hold
BENCH_STUDY = {"scenario": "flex", "seed": 0, "amplitude_deg": 37.5, "start_deg": 40.0,
               "factors": {"speed_deg_s": [5.0], "resistance_nm": [0.0, 0.5, 1.0, 2.0]}}
STUDY_RSS_TRIALS = (200, 2000)
_RSS_SCRIPT = """
import json, resource, sys, time
import neuroelbow.study as S
study = S.validate_study(json.loads(sys.argv[1]))
res = S.run_study(study, sys.argv[2])
t = res.run["timings"]
# the peak RSS of this process's own memory (VmHWM): ru_maxrss would include the
# parent's at the fork (Linux carries the old mm's high-water mark across exec)
try:
    hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
except (OSError, StopIteration):
    hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"maxrss_kb": hwm, "wall_s": t["wall_s"],
                  "trial_steps_per_s": t["trial_steps_per_s"], "parquet_parts_s": t["parquet_write_s"],
                  "parquet_tables_s": t["tables_write_s"], "trials": len(res.trials)}))
"""


def bench_studies(log=print, rss_trials=STUDY_RSS_TRIALS) -> dict:
    """(h): study throughput here vs local:2 (the same study, 64 trials x 10 s, 4 conditions
    in mixed chunks), and peak RSS of rss_trials-trial studies in fresh processes."""
    from . import study as S
    from .study_spec import condition_model, condition_nsteps, shared_models

    # one study build: the repeated runs reuse the plans the first learned, as one
    # long-lived process running the same study would
    with shared_models():
        return _bench_studies(S, condition_model, condition_nsteps, log, rss_trials)


def _bench_studies(S, condition_model, condition_nsteps, log, rss_trials) -> dict:
    out = {}
    st = S.validate_study({**BENCH_STUDY, "trials": 16})
    S.run_study(S.validate_study({**BENCH_STUDY, "trials": 1, "factors": {"speed_deg_s": [5.0]}}))  # warm
    # the isometric fused loop on the same trials x steps (E = 20), side by side
    model = condition_model(st, st["conditions"][0])
    n = condition_nsteps(st, st["conditions"][0])
    T = st["trials"] * len(st["conditions"])
    keys = engine.trial_keys(0, engine.STREAM_LEVELS, np.arange(T), 2, model.params.pool.n_units)
    e = np.zeros((T, 2))
    e[:, 0] = 20.0
    t_iso = _best(lambda: engine.run(model.params, model.plant, keys, n, excitation=e), 3)
    t_loc = _best(lambda: S.run_study(st), 3)
    out["h_isometric_trial_steps_per_s"] = T * n / t_iso
    out["h_study_local_trial_steps_per_s"] = T * n / t_loc
    out["h_study_over_isometric"] = t_iso / t_loc
    r = S.run_study(st, scheduler="local:2")
    out["h_study_local2_trial_steps_per_s"] = r.run["timings"]["trial_steps_per_s"]
    out["h_study_local2_cluster_start_s"] = r.run["timings"]["cluster_start_s"]
    ratio = out["h_study_local2_trial_steps_per_s"] / out["h_study_local_trial_steps_per_s"]
    log(f"(h) flexion study, 4 conditions x 16 trials x 10 s (best of 3): {out['h_study_local_trial_steps_per_s']:.3g} "
        f"trial-steps/s, {out['h_study_over_isometric']:.2f} x the isometric fused loop's "
        f"{out['h_isometric_trial_steps_per_s']:.3g} on the same trials x steps; on local:2 "
        f"{out['h_study_local2_trial_steps_per_s']:.3g} (x{ratio:.2f}; its start and warm-up "
        f"{out['h_study_local2_cluster_start_s']:.1f} s not counted)")
    with tempfile.TemporaryDirectory() as d:
        for n in rss_trials:
            spec = {**BENCH_STUDY, "trials": n // 4}
            p = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, json.dumps(spec), os.path.join(d, f"s{n}")],
                               capture_output=True, text=True, env=dict(os.environ, RERUN_ANALYTICS="false"))
            if p.returncode != 0:
                raise RuntimeError(f"bench: the {n}-trial study failed: {p.stderr.strip()[-400:]}")
            r = json.loads(p.stdout.strip().splitlines()[-1])
            out[f"h_rss_{n}_trials_mb"] = r["maxrss_kb"] / 1024
            out[f"h_study_{n}_trials_wall_s"] = r["wall_s"]
            out[f"h_parquet_{n}_trials_s"] = r["parquet_parts_s"] + r["parquet_tables_s"]
            log(f"(h) {n} flexion trials x 10 s: peak RSS {r['maxrss_kb'] / 1024:.0f} MB, {r['wall_s']:.0f} s "
                f"({r['trial_steps_per_s']:.3g} trial-steps/s); Parquet: parts {r['parquet_parts_s']:.3f} s + "
                f"tables {r['parquet_tables_s']:.3f} s ({100 * (r['parquet_parts_s'] + r['parquet_tables_s']) / r['wall_s']:.2f} % of the run)")
    if len(rss_trials) == 2:
        a, b = rss_trials
        out["h_rss_ratio"] = out[f"h_rss_{b}_trials_mb"] / out[f"h_rss_{a}_trials_mb"]
        log(f"(h) peak RSS {b} / {a} trials: {out['h_rss_ratio']:.2f} (x{b // a} the trials)")
    return out


def _floor_inputs(params, protocol):
    """The floor's muscle inputs: the protocol's trials (its levels, the resting
    baseline E = 0 and the MVC trials at E = 100) as keys and flexor excitations."""
    L = len(BENCH_EXCITATIONS)
    ntrials = (L + 2) * protocol.trials
    e = np.zeros((ntrials, 2))
    e[:, 0] = np.repeat(list(BENCH_EXCITATIONS) + [0.0, 100.0], protocol.trials)
    keys = engine.trial_keys(0, engine.STREAM_LEVELS, np.tile(np.arange(protocol.trials), L + 2), 2,
                             params.pool.n_units)
    return keys, e


def _floor(params, plant, protocol):
    """(b)'s measurements, warmed: floor_parts() times MuJoCo alone once as a compiled
    mj_step loop and once as mujoco.batch, and the muscle kernel alone once (s, s, s);
    muscles(p) runs the muscle kernel with parameters p."""
    from mujoco import batch as mjbatch

    nsteps = protocol.nsteps(plant.dt)
    keys, e = _floor_inputs(params, protocol)
    ntrials = keys.shape[0]
    trials = plant.make_trials(ntrials, isometric=True)
    daddr = np.ascontiguousarray(trials.addrs[:, K.A_DATA])
    _mj_steps(plant.mj_step_address, plant.model._address, daddr, 2)
    b = mjbatch.Batch(plant.model, ntrials, nthread=K.get_num_threads())
    b.bind("eq_active")[:] = 1
    b.bind("qpos")[:] = np.pi / 2
    b.step(nstep=2)
    lm = np.full((ntrials, 2), params.muscle.l_mtc_ref_m)
    fh = np.zeros((ntrials, 2, nsteps))

    built = {}  # each parameter set's constants, built once (a pulse area's table takes ~0.2 s)

    def muscles(p=params):
        if p not in built:
            built[p] = K.muscle_constants(p, plant.dt, 2)
        st, (rte, fmax, kse), mp = engine.build_state(p, keys, e, lm, dt=plant.dt, constants=built[p])
        K.run_muscles(nsteps, plant.dt, e, lm, K.MuscleIn(rte=rte, fmax=fmax, kse=kse, keys=keys, mp=mp,
                                                            isi_cv=np.full(2, mp[K.P_CV]),
                                                            rate_mode=np.zeros(2, np.uint8)), st, fh)

    muscles()

    def floor_parts():
        return (_best(lambda: _mj_steps(plant.mj_step_address, plant.model._address, daddr, nsteps), 1),
                _best(lambda: b.step(nstep=nsteps), 1), _best(muscles, 1))

    floor_parts.trials = trials  # daddr points into these MjData: they live as long as floor_parts
    return floor_parts, muscles


def run_bench(log=print, repeat: int = 5, cold: bool = True, studies: bool = True,
              rss_trials=STUDY_RSS_TRIALS, only_startup: bool = False, rounds: int = 5,
              sweeps: bool = True) -> dict:
    """Every item, or with only_startup the start-up items (i) and (f) and the floor
    (b) they are compared with; rounds: fresh processes of each start-up item.  The
    disk store of learned plans (plan_store) is off throughout, in this process and
    those it starts, so that every learning is measured; (j) times a sweep whose plans
    are in a store of its own besides."""
    with plan_store.switched_off():
        return _run_bench(log, repeat, cold, studies, rss_trials, only_startup, rounds, sweeps)


def _run_bench(log, repeat, cold, studies, rss_trials, only_startup, rounds, sweeps):
    params = ModelParams()
    plant = Plant.load(params.plant)
    protocol = IsometricProtocol(trials=20, duration_s=3.0, discard_s=1.0)
    nsteps = protocol.nsteps(plant.dt)
    L = len(BENCH_EXCITATIONS)
    ntrials = (L + 2) * protocol.trials  # levels + the resting-baseline (E = 0) and MVC trials
    work = ntrials * nsteps
    log(f"bench: {ntrials} trials x {nsteps} steps = {work} trial-steps; {K.get_num_threads()} threads; "
        f"load average {host_load()}")
    if only_startup:
        floor_parts, _ = _floor(params, plant, protocol)
        return bench_startup(log, floor_parts, cold=cold, rounds=rounds)

    # warm everything once (compilation or cache load is measured separately in (f))
    run_isometric(params, plant, excitations=[5.0], protocol=IsometricProtocol(trials=2, duration_s=0.1,
                                                                                discard_s=0.0))
    t_a = _best(lambda: run_isometric(params, plant, excitations=list(BENCH_EXCITATIONS),
                                      protocol=protocol, seed=0), repeat)
    log(f"(a) isometric protocol: {t_a:.3f} s")

    # (b) floor: MuJoCo alone, same model work (joint held), and the muscle kernel alone
    floor_parts, muscles = _floor(params, plant, protocol)
    t_mj_loop, t_mj_batch, _ = (min(ts) for ts in zip(*(floor_parts() for _ in range(repeat))))
    t_mj = min(t_mj_loop, t_mj_batch)
    keys, _ = _floor_inputs(params, protocol)

    # the same kernel with the common input and the Moritz ISI CV on, side by side: the common input
    # alone, and the common-drive set (common input and the Moritz 2005 ISI CV).  The
    # three are timed in turn, repeat times (best of each), so a change in the shared
    # host's load falls on all three alike
    from .paramsets import load_named

    p_cd = load_named("common-drive")
    p_ci = ModelParams.from_dict({"pool": {"common_input_sd": p_cd.pool.common_input_sd}})
    t_mus, t_mus_ci, t_mus_cd = _side_by_side(muscles, (params, p_ci, p_cd), repeat)
    log(f"(b') muscle kernel alone: common input off {t_mus:.3f} s, on {t_mus_ci:.3f} s "
        f"({100 * (t_mus_ci / t_mus - 1):+.1f} %), common-drive set {t_mus_cd:.3f} s "
        f"({100 * (t_mus_cd / t_mus - 1):+.1f} %)")
    # the same ratio on one thread, off and on alternately, as the median of the pairs:
    # the cost per trial-step with a core to spare (on 2 threads, anything else that
    # takes a core of a shared 2-core host, such as a spinning BLAS pool, shows too)
    ci_one_thread, npairs = _one_thread_cost(muscles, params, p_ci, repeat)
    log(f"(b') one thread, common input on against off, median of {npairs} alternate pairs: "
        f"{100 * ci_one_thread:+.1f} %")
    t_a_cd = _best(lambda: run_isometric(p_cd, plant, excitations=list(BENCH_EXCITATIONS),
                                         protocol=protocol, seed=0), repeat)
    log(f"(a') isometric protocol with the common-drive set: {t_a_cd:.3f} s ({100 * (t_a_cd / t_a - 1):+.1f} % "
        f"against (a))")
    floor = t_mj + t_mus
    log(f"(b) floor: MuJoCo alone {t_mj:.3f} s (compiled loop {t_mj_loop:.3f} s, mujoco.batch "
        f"{t_mj_batch:.3f} s) + muscle kernel alone {t_mus:.3f} s = {floor:.3f} s")
    log(f"(c) ratio (a)/(b): {t_a / floor:.2f}")

    # (d) straightforward implementation on a subset, scaled by trial-steps
    from .reference import run_isometric_straightforward

    sub_trials, sub_steps = 2, 300
    sub_keys = keys[:: max(1, ntrials // sub_trials)][:sub_trials]
    t0 = time.perf_counter()
    run_isometric_straightforward(params, plant, sub_keys, np.array([20.0, 0.0]), sub_steps)
    t_sub = time.perf_counter() - t0
    t_straight = t_sub * work / (sub_trials * sub_steps)
    log(f"(d) straightforward: {t_sub:.2f} s for {sub_trials} x {sub_steps} trial-steps -> "
        f"{t_straight:.1f} s scaled; speed-up {t_straight / t_a:.0f}x")

    out = {
        "threads": K.get_num_threads(),
        "trial_steps": work,
        "a_isometric_protocol_s": t_a,
        "b_floor_s": floor,
        "b_mujoco_alone_s": t_mj,
        "b_mujoco_compiled_loop_s": t_mj_loop,
        "b_mujoco_batch_s": t_mj_batch,
        "b_muscle_kernel_alone_s": t_mus,
        "b_muscle_kernel_common_input_s": t_mus_ci,
        "b_muscle_kernel_common_drive_s": t_mus_cd,
        "b_common_input_cost_one_thread": ci_one_thread,
        "a_isometric_protocol_common_drive_s": t_a_cd,
        "c_ratio": t_a / floor,
        "d_straightforward_scaled_s": t_straight,
        "d_speedup": t_straight / t_a,
    }
    out.update(bench_pulse_stimulation(muscles, params, repeat, log))

    # (e) one closed-loop 20 s slow flexion (best of repeat, the same _best as everywhere)
    plan, field = realtime_flexion_inputs()
    mv, n_flex, _ = build_inputs(params, plant, plan, field)
    fkeys = engine.trial_keys(0, engine.STREAM_FLEX, [0], 2, params.pool.n_units)
    engine.run(params, plant, fkeys, 100, movement=mv)  # warm
    wall = _best(lambda: engine.run(params, plant, fkeys, n_flex, movement=mv), repeat)
    sim = n_flex * plant.dt
    out["e_flexion_wall_s"] = wall
    out["e_flexion_sim_s"] = sim
    out["e_realtime_factor"] = sim / wall
    log(f"(e) one 20 s slow flexion: {wall:.3f} s wall -> {sim / wall:.0f}x real time")
    # and what its inputs cost to make, once per plan: the dynamic feed-forward's
    # learning (nine co-contraction levels, movement.cocontraction_schedule), memoised
    # afterwards, so the trials, attribution variants and impedance twins reuse it
    plant.derived.forget_plans()
    t0 = time.perf_counter()
    build_inputs(params, plant, plan, field)
    out["e_feedforward_learn_s"] = time.perf_counter() - t0
    log(f"(e) its inputs, the feed-forward learned once per plan: {out['e_feedforward_learn_s']:.2f} s")

    g = time_logging(repeat=repeat)
    out.update({f"g_{k}": v for k, v in g.items()})
    log(f"(g) one 20 s slow flexion: simulate (with per-unit detail) {g['simulate_s']:.3f} s; log it to .rrd "
        f"at full detail {g['log_full_s']:.3f} s ({g['rrd_full_mb']:.0f} MB), summary {g['log_summary_s']:.3f} s "
        f"({g['rrd_summary_mb']:.0f} MB)")

    i = time_emg(params, plant, mv, n_flex, fkeys, repeat=repeat)
    out.update(i)
    log(f"(k) one recorded 20 s slow flexion: simulate {i['k_simulate_s']:.3f} s, with its surface EMG (both "
        f"muscles, 4 kHz) {i['k_simulate_with_emg_s']:.3f} s: the EMG synthesis {i['k_emg_synthesis_s']:.3f} s = "
        f"{i['k_emg_cost_x_simulation']:.2f}x the simulation's own time (goal <= 1x)")

    if studies:
        out.update(bench_studies(log, rss_trials=rss_trials))

    if sweeps:
        out.update(bench_sweep_learning(log))

    out.update(bench_startup(log, floor_parts, cold=cold, rounds=rounds))
    return out
