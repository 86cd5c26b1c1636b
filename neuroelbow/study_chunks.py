"""A study's chunks: how its trials are cut (ChunkPlan), and one chunk run as one kernel
batch (run_chunk, a pure function of its arguments: it may run on a Dask worker)."""

from __future__ import annotations

import json
import os
import time

import numpy as np

from . import engine
from .emg import EMG_MODEL
from . import kernels as K
from .params import ModelParams
from .study_spec import (CHUNK_BYTES, FLEX_FACTORS, FLEX_UNITS, ISO_FACTORS, MVC_TRIALS, TRIALS_PER_CORE,
                         condition_model, flex_parts, condition_nsteps, params_key, set_model)


def default_chunk_trials(study, cores: int | None = None) -> int:
    """Trials per chunk: TRIALS_PER_CORE per core of this machine, at most what keeps
    a chunk's time series under CHUNK_BYTES, at least 1."""
    cores = cores or os.cpu_count() or 1
    nmax = max(condition_nsteps(study, c) for c in study["conditions"])
    n_units = max(ModelParams.from_dict(p).pool.n_units for p in study["param_sets"].values())
    per = engine.estimate_run_bytes(1, nmax, n_units, plan=False)
    return int(max(1, min(TRIALS_PER_CORE * cores, CHUNK_BYTES // per)))


class ChunkPlan:
    """The study's trials, condition by condition (trial j of condition c), cut into
    chunks of at most chunk_trials that never mix parameter sets (a chunk is one
    kernel batch, with one set of muscle constants).  A sequence of chunks, each a
    list of (condition, trial), computed by arithmetic when asked for: its memory
    does not grow with the number of trials."""

    def __init__(self, study, chunk_trials: int):
        self.trials, self.chunk_trials = int(study["trials"]), int(chunk_trials)
        # runs of contiguous conditions of one parameter set: (first condition, count, first chunk)
        self.groups, first, n = [], 0, 0
        conds = study["conditions"]
        for ci in range(1, len(conds) + 1):
            if ci == len(conds) or conds[ci]["param_set"] != conds[first]["param_set"]:
                self.groups.append((first, ci - first, n))
                n += -(-(ci - first) * self.trials // self.chunk_trials)
                first = ci
        self.n = n
        self.n_trials = len(conds) * self.trials

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> list[tuple[int, int]]:
        if not -self.n <= i < self.n:
            raise IndexError(i)
        i %= self.n
        g = max(k for k, (_, _, c0) in enumerate(self.groups) if c0 <= i)
        first, count, c0 = self.groups[g]
        lo = (i - c0) * self.chunk_trials
        hi = min(lo + self.chunk_trials, count * self.trials)
        return [(first + t // self.trials, t % self.trials) for t in range(lo, hi)]

    def __iter__(self):
        return (self[i] for i in range(self.n))

    def index_of(self, c: int, j: int) -> int:
        """The chunk holding trial j of condition c."""
        first, _, c0 = max(g for g in self.groups if g[0] <= c)
        return c0 + ((c - first) * self.trials + j) // self.chunk_trials


def plan_chunks(study, chunk_trials: int) -> ChunkPlan:
    """The study's chunks (:class:`ChunkPlan`, a lazy sequence of [(condition, trial)])."""
    return ChunkPlan(study, chunk_trials)


def iso_reference(study, name) -> dict:
    """An isometric study's MVC force for parameter set name (E = 100, the first
    min(trials, MVC_TRIALS) trials of the MVC stream), for %MVC levels the calibrated
    excitation of each target (on the same number of the levels' trials), and the
    resting baseline (E = 0) of cv_force_zeroed_pct: one trial of the levels' stream.
    At E = 0 no unit is recruited, so nothing is drawn and every trial's baseline is
    the same number (neuroelbow.isometric runs it on every trial's keys and gets an
    SD of 0; tests/test_study.py compares the two)."""
    from .isometric import IsometricProtocol, isometric_trial_measures, calibrate, measure_mvc, check_mvc, hold_lmtc_m

    m = set_model(study, name)
    s = study["settings"]
    proto = IsometricProtocol(trials=min(study["trials"], MVC_TRIALS), duration_s=s["duration_s"],
                              discard_s=s["discard_s"])
    mvc = measure_mvc(m.params, m.plant, proto, study["seed"])
    check_mvc(m.params, mvc, hold_lmtc_m(m.params, m.plant))
    targets = sorted({c["target_mvc_pct"] for c in study["conditions"]
                      if c["param_set"] == name and c["target_mvc_pct"] is not None})
    exc = {}
    if targets:
        e, _, _ = calibrate(m.params, m.plant, targets, mvc, proto, study["seed"])
        exc = {str(t): float(x) for t, x in zip(targets, e)}
    rest_proto = IsometricProtocol(trials=1, duration_s=s["duration_s"], discard_s=s["discard_s"])
    keys = engine.trial_keys(study["seed"], engine.STREAM_LEVELS, np.arange(1), 2, m.params.pool.n_units)
    rest = engine.run(m.params, m.plant, keys, rest_proto.nsteps(m.plant.dt), excitation=np.zeros((1, 2)))
    base = float(isometric_trial_measures(rest, rest_proto.first_kept(m.plant.dt))["mean"][0])
    return {"mvc_force_n": float(mvc), "calibrated_excitation": exc, "resting_force_n": base}


def run_chunk(study: dict, trials: list, references: dict | None = None, numba_threads: int | None = None,
              windows: bool = False) -> dict:
    """Run one chunk: trials [(condition, trial)] of study (one parameter set) in one
    kernel batch.  Returns {"columns": {name: list} one entry per trial, "recordings":
    {(c, j): hist (NCHANNEL, nsteps)}, "stats": {...}}.  A pure function of its
    arguments (keys by (seed, stream, trial)): its result does not depend on where
    it runs.  numba_threads: limit this process's numba threads (Dask workers).
    windows: also return "windows" {(c, j): the trial's filtered speed over its CV
    window (movement.speed_windows, deg/s)} of a flexion study (for the conditions'
    spectra and variance split, movement.condition_measures)."""
    import numba

    if numba_threads:
        K.set_num_threads(max(1, min(int(numba_threads), numba.config.NUMBA_NUM_THREADS)))
    t0 = time.perf_counter()
    conds = study["conditions"]
    cis = [c for c, _ in trials]
    js = np.array([j for _, j in trials], dtype=np.int64)
    pset = conds[cis[0]]["param_set"]
    if any(conds[c]["param_set"] != pset for c in cis):
        raise ValueError("a chunk mixes parameter sets")
    base = set_model(study, pset)
    params, plant = base.params, base.plant
    T = len(trials)
    rec = {tuple(x) for x in study.get("record", [])}
    det = [t for t, tr in enumerate(trials) if tuple(tr) in rec]
    cols = {"condition": cis, "param_set": [pset] * T}
    names = FLEX_FACTORS if study["scenario"] == "flex" else ISO_FACTORS
    for n in names:
        if n != "param_set":
            cols[n] = [conds[c][n] for c in cis]
    cols["trial"] = js.tolist()
    cols["seed"] = [study["seed"]] * T
    if study["scenario"] == "flex":
        stream = engine.STREAM_FLEX
        hist, measures, nsteps, wins, sums = _flex_chunk(study, trials, params, plant, js, windows)
    else:
        stream = engine.STREAM_LEVELS
        hist, measures, nsteps = _iso_chunk(study, trials, params, plant, js, (references or {})[pset])
        wins, sums = {}, {}
    cols["stream"] = [stream] * T
    cols.update(measures)
    recs = {tuple(trials[t]): hist[t, :, :nsteps[t]].copy() for t in det}
    disp = K.simulate.dispatcher
    stats = {"trials": T, "trial_steps": int(sum(nsteps)), "wall_s": time.perf_counter() - t0,
             "pid": os.getpid(), "numba_threads": K.get_num_threads(),
             "simulate_cache_misses": int(sum(disp.stats.cache_misses.values()))}
    r = {"columns": cols, "recordings": recs, "stats": stats, "window_sums": sums}
    if windows:
        r["windows"] = wins
    return r


def _flex_key(study, cond):
    return (params_key(study, cond["param_set"]), json.dumps(cond, sort_keys=True),
            json.dumps(study["settings"], sort_keys=True))


def _learn_flex_plans(study, cs) -> None:
    """The dynamic feed-forward of the flexion conditions cs whose inputs are not built
    yet, learned together (movement.learn_feedforwards: one compiled call over the
    cores per round for all their plans' runs), before condition_inputs builds them."""
    from .movement import learn_feedforwards

    todo = []
    for c in cs:
        cond = study["conditions"][c]
        m = condition_model(study, cond)
        if _flex_key(study, cond) not in m.plant.derived.conditions:
            todo.append((m.params, m.plant, *flex_parts(study, cond)))
    learn_feedforwards(todo)


def condition_inputs(study, c: int):
    """(MovementInputs, nsteps, static MVC force, plan) of one flexion condition, built
    once per study build and kept on its model's plant (plant.derived.conditions): a
    worker runs many chunks of the same conditions."""
    from .movement import build_inputs

    cond = study["conditions"][c]
    m = condition_model(study, cond)
    key = _flex_key(study, cond)

    def make():
        plan, fld = flex_parts(study, cond)
        mv, n, fmax_static = build_inputs(m.params, m.plant, plan, fld)
        return mv, n, fmax_static, plan

    return m.plant.derived.conditions.get(key, make)


def _flex_chunk(study, trials, params, plant, js, windows=False):
    """One batch of flexion trials of several conditions: their plans concatenated
    (kernels.ControlIn.batch: trial_cond, cond_off, cond_nsteps, field_*)."""
    from .movement import BAND_KEY, band_column, cv_window_steps, speed_windows, trial_measures

    local = sorted({c for c, _ in trials})
    idx = {c: n for n, c in enumerate(local)}
    _learn_flex_plans(study, local)
    parts = [condition_inputs(study, c) for c in local]
    ctl0 = parts[0][0].control
    for mv, *_ in parts[1:]:  # what the batch shares (the parameter set's controller)
        c = mv.control
        if (c.feedback, c.inverse[1:]) != (ctl0.feedback, ctl0.inverse[1:]) \
                or not np.array_equal(c.inverse.table, ctl0.inverse.table) or mv.theta0_rad != parts[0][0].theta0_rad:
            raise ValueError("conditions of one chunk differ in their controller; they cannot share a batch")
    ns = np.array([n for _, n, _, _ in parts], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(ns)[:-1]]).astype(np.int64)
    cat = lambda f: np.concatenate([f(mv.control, n) for mv, n, _, _ in parts])
    any_gain = any(mv.control.plan.gain.size for mv, *_ in parts)
    dynamic = {mv.control.plan.e.shape[1] > 0 for mv, *_ in parts}
    if len(dynamic) != 1:
        raise ValueError("conditions of one chunk differ in their feed-forward model; they cannot share a batch")
    control = ctl0._replace(
        plan=ctl0.plan._replace(
            # the dynamic feed-forward's excitations, concatenated like the plans (empty: static)
            e=np.concatenate([mv.control.plan.e for mv, *_ in parts], axis=1),
            angle=cat(lambda c, n: c.plan.angle), speed=cat(lambda c, n: c.plan.speed),
            torque=cat(lambda c, n: c.plan.torque), ext=np.zeros(0),
            # co-contraction per condition: each one's f_cc as a per-step row (the kernel
            # reads plan.cc[k] where given, f_cc else: the same number)
            cc=cat(lambda c, n: c.plan.cc if c.plan.cc.size else np.full(n, c.plan.f_cc)),
            gain=cat(lambda c, n: c.plan.gain if c.plan.gain.size else np.ones(n)) if any_gain else np.zeros(0)),
        batch=K.BatchIn(
            trial_cond=np.array([idx[c] for c, _ in trials], dtype=np.int64), cond_off=off, cond_nsteps=ns,
            field_kind=np.array([mv.control.field.kind for mv, *_ in parts], dtype=np.int64),
            field_level=np.array([mv.control.field.level for mv, *_ in parts], float),
            field_const=np.array([mv.control.field.const for mv, *_ in parts], float)))
    e_init = np.stack([parts[idx[c]][0].e_init for c, _ in trials])
    mv = engine.MovementInputs(control=K.conform(control), theta0_rad=parts[0][0].theta0_rad, e_init=e_init)
    keys = engine.trial_keys(study["seed"], engine.STREAM_FLEX, js, 2, params.pool.n_units)
    window = study["settings"]["window_s"]
    # each trial counts its units' discharges in its own condition's CV window
    cw = np.array([cv_window_steps(parts[idx[c]][3], plant.dt, window) for c, _ in trials], dtype=np.int64)
    res = engine.run(params, plant, keys, int(ns.max()), movement=mv, count_window=cw, emg=EMG_MODEL)
    out = {k: [None] * len(trials) for k in FLEX_UNITS}
    nsteps = [0] * len(trials)
    wins, sums = {}, {}
    for c in local:
        rows = [t for t, (cc, _) in enumerate(trials) if cc == c]
        mvp, n, fmax_static, plan = parts[idx[c]]
        sub = engine.RunResult(hist=res.hist[rows, :, :n], dt=res.dt, window_discharges=res.window_discharges[rows],
                               count_window=cw[rows], rte=res.rte, emg=res.emg.take(rows))
        for t, m in zip(rows, trial_measures(sub, plan, fmax_static, window)):
            nsteps[t] = n
            m = {**m, **{band_column(b): v for b, v in m[BAND_KEY].items()}}
            for k in FLEX_UNITS:
                out[k][t] = m[k]
        w = speed_windows(sub, plan, window)
        sums[c] = w.sum(axis=0)
        if windows:
            for t, wt in zip(rows, w):
                wins[tuple(trials[t])] = wt
    return res.hist, out, nsteps, wins, sums


def _iso_chunk(study, trials, params, plant, js, ref):
    """One batch of isometric trials of several levels (engine.run's per-trial
    excitations), measured as isometric.run_isometric measures them."""
    from .isometric import EMG_KEYS, IsometricProtocol, isometric_trial_measures, cv_zeroed
    from .measures import defined

    conds = study["conditions"]
    s = study["settings"]
    proto = IsometricProtocol(trials=1, duration_s=s["duration_s"], discard_s=s["discard_s"],
                              cv_method=s.get("cv_method", "window"))  # absent in studies before it
    exc = [conds[c]["excitation"] if conds[c]["excitation"] is not None
           else ref["calibrated_excitation"][str(conds[c]["target_mvc_pct"])] for c, _ in trials]
    e = np.zeros((len(trials), 2))
    e[:, 0] = exc
    e[:, 1] = proto.antagonist_excitation
    keys = engine.trial_keys(study["seed"], engine.STREAM_LEVELS, js, 2, params.pool.n_units)
    n = proto.nsteps(plant.dt)
    res = engine.run(params, plant, keys, n, excitation=e, emg=EMG_MODEL, emg_window=(proto.first_kept(plant.dt), n))
    m = isometric_trial_measures(res, proto.first_kept(plant.dt), proto)
    mvc = ref["mvc_force_n"]
    out = {"excitation_used": [float(x) for x in exc],
           "mean_force_n": m["mean"].tolist(), "sd_force_n": m["sd"].tolist(),
           "cv_force_pct": defined(m["cv_pct"]),
           "cv_force_zeroed_pct": defined(cv_zeroed(m, np.full(len(trials), ref["resting_force_n"]),
                                                    proto.cv_method)),
           "mean_force_mvc_pct": (100.0 * m["mean"] / mvc).tolist(), "joint_torque_nm": m["torque"].tolist(),
           "holding_torque_nm": m["hold"].tolist(), "joint_excursion_rad": m["angle_ptp"].tolist(),
           **{name: defined(m[k]) for k, (name, _) in EMG_KEYS.items()}}
    return res.hist, out, [n] * len(trials)
