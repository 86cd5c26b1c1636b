"""Large studies: every condition's trials in one batch, in chunks, with bounded memory.

::

    import neuroelbow as ne
    st = ne.load_study("study.toml")                 # validated up front (ParameterError, one line)
    res = ne.run_study(st, out="results/")           # or scheduler="local:2" / "tcp://host:8786"
    res.trials, res.conditions                       # pandas DataFrames (DIR/trials.parquet, conditions.parquet)

A study names a scenario (``flex`` or ``isometric``), its factors (crossed lists, or
explicit ``[[conditions]]`` rows), trials per condition and the seed.  Its trials
are laid out condition by condition (trial j of condition c; conditions of one
parameter set together) and cut into chunks of ``chunk_trials``; a chunk may hold
many conditions, which :func:`neuroelbow.kernels.simulate` runs in one batch
(``ControlIn.batch``).  A chunk's result is its per-trial measures (one row per
trial) and the time series of the trials asked for as recordings only, so memory
is bounded by the chunk, not by the study.

Trial j of every condition draws from the keys (seed, stream, j) (``engine.trial_keys``:
STREAM_FLEX for flexion, STREAM_LEVELS for isometric levels), exactly as
:func:`neuroelbow.flexion` and :func:`neuroelbow.isometric` draw it: a chunk's result
does not depend on which chunk it is in, where or when it runs, so a resumed study
and one run on a Dask cluster equal an uninterrupted local run bit for bit.

Outputs (``out=DIR``): ``DIR/parts/chunk-NNNNN.parquet`` as chunks finish (atomic;
a flexion chunk's ``chunk-NNNNN.sums.npz`` beside it, its trials' speed windows
summed per condition, for the variance split), ``DIR/trials.parquet`` (one row per
trial), ``DIR/conditions.parquet`` (means and SDs per condition, and a flexion's
speed variance split around the ensemble mean), ``DIR/recordings/`` (the recorded trials' channels) and
``DIR/study.json`` (the study as run, every parameter set, the MJCF content, the
version, timings): enough for :func:`replay_study`.  A chunk's recordings are written
before its part, so a part means the chunk is done; ``resume`` checks each part's
rows against the plan (conditions, trials, seed: a study.json whose chunk_trials was
edited is refused), runs again a chunk whose recording is missing or damaged, and
removes the temporary files of writes a SIGKILL cut short.  Replay reads and checks
the recorded tables and recordings before it re-runs anything, then compares both.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path

import numpy as np

from .version import __version__
from . import engine
from . import kernels as K
from . import study_analysis as A
from .io import OutputError, Terminated, check_out_dir, write_json_atomic
from .params import ModelParams, ParameterError, bad_value
from .study_chunks import ChunkPlan, iso_reference, default_chunk_trials, plan_chunks, run_chunk
from .study_resume import done_chunks, read_meta, read_part, remove_stale_temporaries
from .study_spec import (FLEX_UNITS, ISO_UNITS, NORMALISED_KEYS, STUDY_FORMAT,  # noqa: F401
                         check_learning_memory, condition_model, condition_nsteps, flex_parts, load_study, shared_models, study_models, validate_study)
from .study_tables import (add_sums, conditions_frame, fresh_dir, part_name, read_recording, read_sums,
                           read_table_file, recording_name, chunk_table, study_units, write_parquet, write_recording,
                           write_sums)

# the study's parts: study_spec (the file, its validation, its models), study_chunks (the
# chunk plan, one chunk's run), study_tables (tables, sums, recordings), study_resume
# (the --out directory across runs); this module runs a study and replays one
__all__ = ["load_study", "validate_study", "run_study", "replay_study", "StudyResult", "plan_chunks",
           "run_chunk", "ChunkPlan", "default_chunk_trials", "STUDY_FORMAT", "FLEX_UNITS", "ISO_UNITS",
           "shared_models"]


@dataclass
class StudyResult:
    """trials: one row per trial; conditions: means and SDs per condition (pandas
    DataFrames; units in the column names and in study.json's "units").  run: what
    study.json holds.  interrupted: "SIGINT"/"SIGTERM" when stopped (the finished
    chunks are kept; ``--resume`` continues).  recordings: {(condition, trial):
    hist (channels x steps)} of the recorded trials."""

    run: dict
    trials: object = None
    conditions: object = None
    recordings: dict = dc_field(default_factory=dict, repr=False)
    interrupted: str | None = None
    # run_study(keep_windows=True): {(condition, trial): speed over the CV window (deg/s)}
    windows: dict = dc_field(default_factory=dict, repr=False)
    # with attribution / impedance: one dict per condition (neuroelbow.study_analysis)
    analysis: list | None = None
    out: Path | None = None

    @property
    def partial(self) -> bool:
        return self.interrupted is not None


class _Bar:
    """tqdm over trials (on a terminal), with trial-steps/s and time left; a plain
    line at most every 30 s elsewhere; a callable gets the fraction done.  unit: what
    is counted ("trial"; "condition" for the per-condition analyses, without a rate)."""

    def __init__(self, progress, total_trials: int, done: int, desc: str, unit: str = "trial"):
        import sys

        self.unit = unit
        self.cb = progress if callable(progress) else None
        self.bar = None
        self.plain = progress is True and not sys.stderr.isatty()
        self.total, self.done, self.steps = total_trials, done, 0
        self.t0 = self.last = time.perf_counter()
        self.desc = desc
        if progress is True and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total_trials, initial=done, desc=desc, unit=unit, file=sys.stderr,
                            dynamic_ncols=True, leave=False)

    def add(self, trials: int, steps: int):
        import sys

        self.done += trials
        self.steps += steps
        rate = self.steps / max(time.perf_counter() - self.t0, 1e-9)
        speed = f", {rate:.3g} trial-steps/s" if self.unit == "trial" else ""
        if self.bar is not None:
            if speed:
                self.bar.set_postfix_str(speed[2:], refresh=False)
            self.bar.update(trials)
        if self.plain and time.perf_counter() - self.last >= 30.0:
            el = time.perf_counter() - self.t0
            print(f"{self.desc}: {self.done}/{self.total} {self.unit}s{speed}, {el:.0f} s elapsed",
                  file=sys.stderr, flush=True)
            self.last = time.perf_counter()
        if self.cb is not None:
            self.cb(self.done / self.total)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def fingerprint(study) -> str:
    """The identity of a normalised study (validate_study's output): the SHA-256 of its
    canonical JSON, as study.json records it; --resume and replay compare it."""
    return hashlib.sha256(json.dumps(study, sort_keys=True).encode()).hexdigest()


def _scheduler_spec(spec) -> int | None:
    """N of local:N, None for an address; ParameterError (one line) for anything else
    (neuroelbow.cluster.check_scheduler: the scheme, the address, N within this machine).
    No network."""
    from .cluster import check_scheduler

    kind, where = check_scheduler(spec)
    return where if kind == "local" else None


def _check_scheduler(spec) -> None:
    """spec checked, and an address probed (it must answer as a Dask scheduler, within
    the connect timeout), before anything is written."""
    from . import cluster

    kind, where = cluster.check_scheduler(spec)
    if kind == "tcp":
        cluster.probe_scheduler(spec, *where, timeout_s=cluster.CONNECT_TIMEOUT_S)


def _scheduler(spec):
    """(client, cluster, numba_threads) for --scheduler ADDRESS or local:N
    (neuroelbow.cluster.start: free loopback ports, no dashboard; Ctrl-C during the
    start stops the cluster cleanly)."""
    from .cluster import start

    return start(spec)


@study_models
def run_study(study, out=None, *, resume: bool = False, scheduler=None, chunk_trials: int | None = None,
              progress=None, log=None, on_chunk=None, keep_windows: bool = False) -> StudyResult:
    """Run a study (a dict from :func:`load_study`, or the path of a study file).

    out: a directory for the tables (and the parts, so a killed study can be
    resumed); None keeps everything in memory.  resume: continue the study in out,
    skipping its finished chunks (the study must be the one recorded there, cut into
    the same chunks: a chunk_trials other than the recorded one is refused).
    scheduler: None (this process), "local:N" (a Dask LocalCluster of N worker
    processes) or a Dask scheduler's address.  chunk_trials: trials per chunk
    (default: the study's, else default_chunk_trials).  Ctrl-C / SIGTERM stop it
    after the chunks that finished are written; the result is then partial.
    on_chunk: called with each finished chunk's columns ({name: list}), in the order
    they finish.  keep_windows: keep every flexion trial's speed over its CV window
    in memory (StudyResult.windows; not written, so not those of resumed chunks).

    Everything that can be refused is refused before out is created: the chunks'
    memory, an isometric study's MVC and calibration.  A chunk is done when its part
    file is written, and it is written last, after the chunk's recordings; a resume
    checks every part's rows against the plan and every recording a done chunk owes
    (a missing or damaged recording runs its chunk again), and removes the
    temporary files of writes a SIGKILL cut short."""
    from .checks import integer

    if isinstance(study, dict):
        lacks = [k for k in NORMALISED_KEYS if k not in study]
        if lacks:
            raise ParameterError(f"run_study: the study lacks {', '.join(lacks)}: give a study file's path, "
                                 f"load_study(path), or validate_study(a dict of the file's tables)")
    elif isinstance(study, (str, os.PathLike)):
        study = load_study(study, log=log)
    else:
        raise bad_value("study", study, "must be a study file's path or load_study's result (a dict)")
    if scheduler is not None:
        _check_scheduler(scheduler)  # refused (or found not to answer) before anything is written
    given = None if chunk_trials is None else integer("chunk_trials", chunk_trials, lo=1)
    outp = Path(out) if out is not None else None
    fp = fingerprint(study)
    done = {}
    old = None
    if outp is not None:
        meta_path = outp / "study.json"
        # a file, a device or a symlink out of it is refused, a non-empty one unless resuming
        check_out_dir(outp, "--out", allow_nonempty=resume or (outp.is_dir() and fresh_dir(outp)),
                      nonempty="give --resume to continue the study in it, or another directory")
        if resume:
            if not meta_path.is_file():
                raise ParameterError(f"--resume: {str(outp)!r} holds no study.json of a study to resume")
            old = read_meta(meta_path, "--resume")
            if old["fingerprint"] != fp:
                raise ParameterError(f"--resume: the study in {str(outp)!r} is not this study (its file, "
                                     f"parameters or MJCF changed); give another --out")
            if given is not None and given != old["chunk_trials"]:
                raise ParameterError(f"--resume: --chunk-trials {given} differs from the {old['chunk_trials']} "
                                     f"trials per chunk the study in {str(outp)!r} was cut into (its parts are "
                                     f"those chunks); resume without --chunk-trials, or start over in another "
                                     f"--out")
        if not outp.parent.is_dir():
            raise OutputError(f"--out {str(outp)!r}: directory {str(outp.parent)!r} does not exist")
    if old is not None:
        chunk_trials, knob = old["chunk_trials"], "study.json's chunk_trials"
    elif given is not None:
        chunk_trials, knob = given, "--chunk-trials"
    elif study.get("chunk_trials"):
        chunk_trials, knob = study["chunk_trials"], "the study file's chunk_trials"
    else:
        chunk_trials, knob = default_chunk_trials(study), None
    chunks = plan_chunks(study, chunk_trials)
    _check_chunk_memory(study, chunks, knob, given is not None and old is None)
    total_trials = chunks.n_trials
    meta = {"neuroelbow_study": STUDY_FORMAT, "version": __version__, "fingerprint": fp, "study": study,
            "chunk_trials": chunk_trials, "n_chunks": len(chunks), "n_trials": total_trials,
            "units": study_units(study), "status": "running", "timings": {}}
    t_start = time.perf_counter()
    refs = None
    if study["scenario"] == "isometric":  # the MVC and calibration can fail: before out is created
        refs = {name: iso_reference(study, name) for name in dict.fromkeys(c["param_set"] for c in study["conditions"])}
        meta["references"] = refs
    if outp is not None:
        (outp / "parts").mkdir(parents=True, exist_ok=True)
        if resume:
            stale = remove_stale_temporaries(outp)
            if stale and log:
                log(f"study: removed {stale} temporary file(s) of writes an earlier run did not finish")
            done = done_chunks(outp, study, chunks, old, log)
        write_json_atomic(outp / "study.json", meta, name="study.json")
        if done and log:
            log(f"study: resuming, {len(done)} of {len(chunks)} chunk(s) already done")
    pending = [i for i in range(len(chunks)) if i not in done]
    bar = _Bar(progress, total_trials, sum(len(chunks[i]) for i in done), f"study ({len(study['conditions'])} "
               f"conditions x {study['trials']} trials)")
    tables, recordings, stats, windows, chunk_sums = {}, {}, [], {}, {}
    interrupted = None
    write_s = 0.0

    def finish(i, r):
        nonlocal write_s
        t = chunk_table(study, r["columns"])
        tw = time.perf_counter()
        if outp is not None:
            # the recordings and the variance sums first: the part says the chunk is done, so it comes last
            if r.get("window_sums"):
                write_sums(outp / "parts" / f"chunk-{i:05d}.sums.npz", r["window_sums"])
            for (c, j), h in r["recordings"].items():
                write_recording(outp, c, j, h)
            write_parquet(t, outp / "parts" / part_name(i), f"chunk {i}")
        else:
            tables[i] = t
        chunk_sums[i] = r.get("window_sums")
        write_s += time.perf_counter() - tw
        recordings.update(r["recordings"])
        windows.update(r.get("windows", {}))
        stats.append(r["stats"])
        bar.add(r["stats"]["trials"], r["stats"]["trial_steps"])
        if on_chunk is not None:
            on_chunk(r["columns"])

    from .cluster import HeldSignals, close as close_cluster

    held = HeldSignals()
    client = cluster = None
    threads = None
    analyses = None
    cluster_s = 0.0
    t_run0 = time.perf_counter()
    t_compute = None
    try:
        if scheduler is None:
            for i in pending:
                finish(i, run_chunk(study, chunks[i], refs, windows=keep_windows))
        else:
            tc = time.perf_counter()
            client, cluster, threads = _scheduler(scheduler)
            from distributed import as_completed

            if pending:  # every worker loads the kernels (numba's cache) and the model once, before the clock
                client.run(run_chunk, study, chunks[pending[0]][:1], refs, threads)
            cluster_s = time.perf_counter() - tc
            t_run0 = time.perf_counter()
            # the study travels with each task (a few kB): scattered data would be lost
            # with the worker holding it, and with it every chunk still to run
            futs = {client.submit(run_chunk, study, chunks[i], refs, threads, keep_windows,
                                  key=f"neuroelbow-chunk-{fp[:8]}-{i}",
                                  pure=False, retries=2): i for i in pending}
            for fut in as_completed(futs):
                finish(futs[fut], fut.result())
        if A.wanted(study):
            analyses = _run_analyses(study, outp, resume, client, threads if client is not None else None,
                                     progress, log)
        t_compute = time.perf_counter() - t_run0
    except KeyboardInterrupt as e:
        held.hold()  # from here until study.json says so, a second Ctrl-C / SIGTERM is only noted
        interrupted = "SIGTERM" if isinstance(e, Terminated) else "SIGINT"
    except BaseException as e:
        held.hold()
        try:
            bar.close()
            close_cluster(client, cluster)
            if isinstance(e, Exception) and outp is not None:
                # the directory stays one --resume continues; study.json says what stopped it
                meta["status"] = f"failed ({e.__class__.__name__}); --resume continues"
                try:
                    write_json_atomic(outp / "study.json", meta, name="study.json")
                except Exception:
                    pass
        finally:
            held.release()
        raise
    held.hold()
    bar.close()
    close_cluster(client, cluster)
    if interrupted is None and held.got:
        # it came while the cluster was stopped: every chunk is written, the tables are not
        interrupted = "SIGINT" if held.got[0] == signal.SIGINT else "SIGTERM"
    if interrupted is None:
        held.release()
    if interrupted is not None and log:  # the one line an interrupted study says (the command line adds none)
        n_done = len(done) + len(stats)
        log(f"study: interrupted ({interrupted}); {n_done} of {len(chunks)} chunk(s) are written to "
            f"{outp / 'parts'}; --resume continues" if outp is not None else
            f"study: interrupted ({interrupted}) after {n_done} of {len(chunks)} chunk(s); the result holds "
            f"their trials")
    elapsed = time.perf_counter() - t_start
    steps = sum(s["trial_steps"] for s in stats)
    run_s = t_compute if t_compute is not None else elapsed - cluster_s
    meta["timings"] = {"wall_s": elapsed,
                       "cluster_start_s": cluster_s,  # with the workers' warm-up
                       "chunks_run": len(stats), "chunks_resumed": len(done), "trial_steps_run": steps,
                       # over the chunks' time (from the first chunk sent to the last one written)
                       "trial_steps_per_s": steps / run_s if run_s > 0 and steps else None,
                       "parquet_write_s": write_s,
                       "workers": len({s["pid"] for s in stats}),
                       "simulate_cache_misses_max": max((s["simulate_cache_misses"] for s in stats), default=0)}
    meta["scheduler"] = scheduler or "this process"
    res = StudyResult(run=meta, recordings=recordings, interrupted=interrupted, out=outp, windows=windows)
    import pyarrow as pa

    if interrupted is not None:
        meta["status"] = f"interrupted ({interrupted})"
        try:
            if outp is not None:
                write_json_atomic(outp / "study.json", meta, name="study.json")
            elif tables:  # in memory: the finished chunks' rows
                tabs = [tables[i] for i in sorted(tables)]
                res.trials = pa.concat_tables(tabs).to_pandas()
        finally:
            held.release()
        return res

    tw = time.perf_counter()
    if outp is not None:
        tabs = [read_part(outp / "parts" / part_name(i), "study") for i in range(len(chunks))]
    else:
        tabs = [tables[i] for i in range(len(chunks))]
    trials = pa.concat_tables(tabs).replace_schema_metadata(tabs[0].schema.metadata)
    res.trials = trials.to_pandas()
    sums = None
    if study["scenario"] == "flex":
        sums = add_sums([chunk_sums[i] if i in chunk_sums else
                          read_sums(outp / "parts" / f"chunk-{i:05d}.sums.npz") if outp is not None else None
                          for i in range(len(chunks))])
    res.conditions = conditions_frame(study, res.trials, sums)
    if analyses is not None:
        res.analysis = [analyses[ci] for ci in range(len(study["conditions"]))]
        flat = [A.flatten(a) for a in res.analysis]
        for k in dict.fromkeys(k for f in flat for k in f):
            res.conditions[k] = [f.get(k) for f in flat]
    if outp is not None:
        if analyses is not None:
            write_json_atomic(outp / "analysis.json", {"conditions": res.analysis}, name="analysis.json")
        write_parquet(trials, outp / "trials.parquet", "trials.parquet")
        ct = pa.Table.from_pandas(res.conditions, preserve_index=False)
        write_parquet(ct.replace_schema_metadata({**ct.schema.metadata, **tabs[0].schema.metadata}),
                       outp / "conditions.parquet", "conditions.parquet")
    meta["timings"]["tables_write_s"] = time.perf_counter() - tw
    meta["status"] = "complete"
    if outp is not None:
        write_json_atomic(outp / "study.json", meta, name="study.json")
    return res


def _run_analyses(study, outp, resume, client, threads, progress, log) -> dict:
    """Every condition's per-condition analyses (study_analysis.condition_analysis),
    each written to DIR/parts/analysis-CCCCC.json as it finishes; on resume the
    written ones are read back.  Returns {condition: analysis}."""
    n = len(study["conditions"])
    # conditions that ask for nothing get an empty analysis (null columns)
    out = {ci: {"condition": ci} for ci in range(n) if not A.asked(study, ci)}
    if outp is not None and resume:
        for ci in range(n):
            p = A.analysis_path(outp, ci)
            if ci not in out and p.is_file():
                try:  # one a SIGKILL or a full disk damaged is run again
                    a = json.loads(p.read_text())
                except (OSError, ValueError):
                    continue
                if isinstance(a, dict) and a.get("condition") == ci:
                    out[ci] = a
    todo = [ci for ci in range(n) if ci not in out]
    what = " and ".join(k for k in A.ANALYSES if study["settings"].get(k))
    n_asked = sum(A.asked(study, ci) for ci in range(n))
    bar = _Bar(progress, n_asked, n_asked - len(todo), f"study {what}", unit="condition")

    def done(ci, a):
        if outp is not None:
            write_json_atomic(A.analysis_path(outp, ci), a, name=f"analysis of condition {ci}")
        out[ci] = a
        bar.add(1, 0)

    try:
        if client is None:
            for ci in todo:
                done(ci, A.condition_analysis(study, ci))
        else:
            from distributed import as_completed

            fp = fingerprint(study)[:8]
            futs = {client.submit(A.condition_analysis, study, ci, threads, key=f"neuroelbow-analysis-{fp}-{ci}",
                                  pure=False, retries=2): ci for ci in todo}
            for fut in as_completed(futs):
                done(futs[fut], fut.result())
    finally:
        bar.close()
    if log and todo:
        log(f"study: {what} done for {len(todo)} condition(s)")
    return out


def _check_chunk_memory(study, chunks, knob, named: bool) -> None:
    """Refuse, before anything is written, chunks whose time series would not fit in
    this machine's available memory (what engine.run would refuse at run time), or
    whose feed-forward's learning would not (_learning_bytes), naming what to change:
    the plans' length if the learning does not fit, the trial's length if one trial
    does not, else the chunk's size (knob)."""
    from .engine import fmt_bytes

    nmax = max(condition_nsteps(study, c) for c in study["conditions"])
    n_units = max(ModelParams.from_dict(p).pool.n_units for p in study["param_sets"].values())
    avail = engine.available_memory_bytes()
    if avail is None:
        return
    one = engine.estimate_run_bytes(1, nmax, n_units)
    learn, learn_steps = _learning_bytes(study)
    if learn >= one:  # the learning's arrays are freed before the chunk's are made: the larger is the peak
        check_learning_memory(learn, learn_steps)
    if one > avail:
        what = "duration_s" if study["scenario"] == "isometric" else "the movement (amplitude_deg / speed_deg_s)"
        raise ParameterError(f"one trial of {nmax} steps needs about {fmt_bytes(one)} of memory, more than the "
                             f"{fmt_bytes(avail)} available; shorten {what}")
    biggest = min(chunks.chunk_trials, max(n * chunks.trials for _, n, _ in chunks.groups))
    need = engine.estimate_run_bytes(biggest, nmax, n_units)
    if need > avail:
        fits = max(1, int(avail // one))
        msg = (f"{knob} {chunks.chunk_trials}: a chunk of {biggest} trial(s) x {nmax} steps needs about "
               f"{fmt_bytes(need)} of memory, more than the {fmt_bytes(avail)} available; give a smaller "
               f"{knob} (at most about {fits})")
        if named:
            raise ParameterError(msg, name="chunk_trials", value=chunks.chunk_trials,
                                 what=msg.split(": ", 1)[1])
        raise ParameterError(msg)


def _learning_bytes(study) -> tuple[int, int]:
    """(bytes, steps): the peak of learning a flexion study's dynamic feed-forwards
    (feedforward.learning_bytes) as a chunk learns them, together in batches of at
    most FF_BATCH_STEPS plan steps, a longer plan alone (learn_plans_on_plants), and
    its longest plan's steps; (0, 0) for an isometric study or with
    controller.feedforward = "static"."""
    if study["scenario"] != "flex":
        return 0, 0
    from .feedforward import FF_BATCH_STEPS, learning_bytes

    conds = study["conditions"]
    models = [condition_model(study, c) for c in conds]
    steps = [flex_parts(study, c)[0].nsteps(m.plant.dt) for c, m in zip(conds, models)]
    batch = min(FF_BATCH_STEPS, sum(steps))
    return max(learning_bytes(m.params, max(n, batch), m.plant.dt) for m, n in zip(models, steps)), max(steps)


@study_models
def replay_study(directory, out=None, scheduler=None):
    """Re-run the study recorded in directory (its study.json: the study, every
    parameter set, the MJCF content) and compare its tables and its recordings with
    the recorded ones, every number.  The recorded files are read and checked first
    (ParameterError, one line naming the file, before anything runs).  Returns
    (StudyResult, diffs: list of str, notes); notes say what was compared."""

    d = Path(directory)
    meta_p = d / "study.json"
    if not meta_p.is_file():
        raise ParameterError(f"replay: {str(directory)!r} holds no study.json")
    meta = read_meta(meta_p, "replay")
    if meta.get("status") != "complete":
        raise ParameterError(f"replay: the study in {str(directory)!r} is not complete (status "
                             f"{meta.get('status')!r}); --resume it first")
    try:
        study = validate_study(_as_input(meta["study"]))
    except ParameterError as e:  # named by study.json's key, not by a command-line flag
        raise ParameterError(f"replay: {str(meta_p)!r}: {e}") from None
    except (KeyError, TypeError, AttributeError, ValueError, IndexError) as e:
        raise ParameterError(f"replay: {str(meta_p)!r}: its study is damaged or was edited ({e.__class__.__name__}: "
                             f"{e})") from None
    if fingerprint(study) != meta["fingerprint"]:
        raise ParameterError(f"replay: {str(meta_p)!r}: its study does not match its fingerprint (the file was "
                             f"edited); the tables are those of another study")
    # the recorded tables and recordings, read and checked before anything runs
    old_t = read_table_file(d / "trials.parquet", meta["n_trials"], "trial")
    old_c = read_table_file(d / "conditions.parquet", len(study["conditions"]), "condition")
    old_r = {}
    for c, j in study.get("record", []):
        old_r[(c, j)] = read_recording(d / "recordings" / recording_name(c, j),
                                        condition_nsteps(study, study["conditions"][c]))
    notes = []
    if meta.get("version") != __version__:
        notes.append(f"the study was run by neuroelbow {meta.get('version')}, this is {__version__}")
    new = run_study(study, out, scheduler=scheduler, chunk_trials=meta["chunk_trials"])
    diffs = _frame_diffs("trials", old_t, new.trials) + _frame_diffs("conditions", old_c, new.conditions)
    for (c, j), arr in old_r.items():
        h = new.recordings.get((c, j))
        name = f"recordings/{recording_name(c, j)}"
        if h is None or h.shape != arr.shape:
            diffs.append(f"{name}: shape {arr.shape} vs {None if h is None else h.shape}")
            continue
        for k, ch in enumerate(K.CHANNELS):
            if not np.array_equal(arr[k], h[k], equal_nan=True):
                s = int(np.flatnonzero(~((arr[k] == h[k]) | (np.isnan(arr[k]) & np.isnan(h[k]))))[0])
                diffs.append(f"{name}.{ch}[{s}]: {arr[k][s]!r} vs {h[k][s]!r}")
    return new, diffs, notes


def _as_input(study: dict) -> dict:
    """A normalised study (study.json) back as validate_study's input."""
    sets = {k: v for k, v in study["param_sets"].items() if k != "base"}
    d = {"scenario": study["scenario"], "trials": study["trials"], "seed": study["seed"],
         **{k: v for k, v in study["settings"].items()}, "conditions": study["conditions"],
         "params": study["param_sets"]["base"], "param_sets": sets, "mjcf": study["mjcf"],
         "record": [list(x) for x in study.get("record", [])]}
    if study.get("chunk_trials"):
        d["chunk_trials"] = study["chunk_trials"]
    return d


def _frame_diffs(name, a, b) -> list[str]:
    if list(a.columns) != list(b.columns):
        return [f"{name}: columns {list(a.columns)} vs {list(b.columns)}"]
    if len(a) != len(b):
        return [f"{name}: {len(a)} rows vs {len(b)}"]
    out = []
    for col in a.columns:
        x, y = a[col].to_numpy(), b[col].to_numpy()
        same = [(u == v) or (u is None and v is None) or
                (isinstance(u, float) and isinstance(v, float) and math.isnan(u) and math.isnan(v))
                for u, v in zip(x.tolist(), y.tolist())]
        if not all(same):
            k = same.index(False)
            out.append(f"{name}.{col}[{k}]: {x[k]!r} vs {y[k]!r}")
    return out
