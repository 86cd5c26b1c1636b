"""The command line's subcommands (cmd_*: each parses nothing, it is given argparse's
namespace), their shared checks of inputs and outputs, and the argument types the
parser uses.  :mod:`neuroelbow.cli` builds the parser and runs a command."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

from .version import __version__


EXIT_USAGE = 2
EXIT_SIGINT, EXIT_SIGTERM = 130, 143


class UsageError(Exception):
    """A bad value a user typed; printed as one line, exit status 2."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- argparse types: parsing only (ranges are the API's) ----------------------------------
def float_list(text: str) -> list[float]:
    """A comma-separated list of numbers, e.g. 2,5,10."""
    parts = [p.strip() for p in str(text).split(",")]
    if not str(text).strip() or any(p == "" for p in parts):
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers (e.g. 2,5,10)")
    out = []
    for p in parts:
        try:
            out.append(float(p))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{p!r} is not a number" if len(parts) == 1 else
                                             f"{text!r}: {p!r} is not a number") from None
    return out


def number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def on_off(text: str) -> bool:
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"{text!r} must be on or off")
    return text == "on"


# the API's argument names -> the flags a user typed (for one-line errors)
FLAGS = {"excitation": "--excitation", "target_mvc_pct": "--target-mvc", "trials": "--trials",
         "duration_s": "--duration", "discard_s": "--discard", "seed": "--seed", "speed_deg_s": "--speed",
         "resistance_nm": "--resistance", "amplitude_deg": "--amplitude", "start_deg": "--start",
         "cocontraction_pct_mvc": "--cocontraction", "speeds_deg_s": "--speeds", "field": "--field",
         "detail_trial": "--trial", "window_s": "--window", "cv_method": "--cv-method"}
SWEEP_FLAGS = {**FLAGS, "resistance_nm": "--resistances", "resistances_nm": "--resistances", "speed_deg_s": "--speeds"}


def error_message(e, flags=FLAGS) -> str:
    """A ParameterError's message, naming the flag where the API named its argument."""
    name = getattr(e, "name", None)
    if name in flags and getattr(e, "what", None):
        from .params import compact

        v = e.value
        shown = f"{v:g}" if isinstance(v, float) and math.isfinite(v) else compact(v)
        what = e.what
        if name == "detail_trial":  # --trial only names a trial to record: its -1 ("none") is refused there
            what = what.replace(", or -1 for none", "")
        return f"{flags[name]} {shown} {what}"
    return str(e)


# --- outputs and the model -----------------------------------------------------------------
def _check_io(args, outputs: dict, inputs: dict | None = None, labels: dict | None = None) -> dict:
    """Check each output (name -> path or None) and that none is another output or an
    input; returns {name: Path or None}.  labels: {name: how messages call it} where
    "name 'path'" would not read well (demo's files in --out)."""
    from .io import check_distinct, check_output

    labels = labels or {}
    inputs = {k: v for k, v in (inputs or {}).items() if v is not None}
    checked = {k: (check_output(v, k, label=labels.get(k)) if v is not None else None)
               for k, v in outputs.items()}
    check_distinct(checked, inputs, labels)
    return checked


def _model_inputs(args) -> dict:
    return {"--params": getattr(args, "params", None), "--mjcf": getattr(args, "mjcf", None)}


def _load_model(args):
    from .scenarios import Model, load_params

    params = None
    if getattr(args, "params", None):
        try:
            params = load_params(args.params)
        except Exception as e:
            from .params import ParameterError

            if isinstance(e, ParameterError):
                raise UsageError(str(e).replace(f"params file {args.params!r}", f"--params {args.params!r}")) from None
            raise
    mjcf = getattr(args, "mjcf", None)
    if mjcf is not None and not Path(mjcf).is_file():
        raise UsageError(f"--mjcf {mjcf!r}" + (" is a directory, not an MJCF file" if Path(mjcf).is_dir() else
                                               " is not a regular file" if os.path.exists(mjcf) else
                                               ": file does not exist"))
    return Model(params, mjcf=mjcf)


def _recording(args, outputs):
    """(path, spawn, detail, trial) of the requested recording, or None."""
    path = outputs.get("--rrd")
    spawn = bool(getattr(args, "spawn", False))
    if path is None and not spawn:
        return None
    if spawn:
        from .viz.display import display_available  # no rerun import: cheap, before the run

        if not display_available():
            raise UsageError("--spawn needs a display for rerun's viewer, and this session has none (DISPLAY / "
                             "WAYLAND_DISPLAY unset); write --rrd FILE.rrd and open it with "
                             "`neuroelbow view --web FILE.rrd`")
    if args.trial < 0:
        raise UsageError(f"--trial {args.trial} records no trial, and {'--rrd' if path is not None else '--spawn'} "
                         "records one: give --trial 0 or more (default 0)")
    return path, spawn, args.detail, args.trial


def _recorded(result, rec, **kw):
    path, spawn, detail, _ = rec
    t0 = time.perf_counter()
    result.record(path, detail=detail, spawn=spawn, **kw)
    if path:
        print(f"wrote {path} ({detail} detail, {time.perf_counter() - t0:.1f} s to log); "
              f"open it with: neuroelbow view {path}")


def _write_json(result, path) -> None:
    if path:
        result.to_json(path, name="--json")
        print(f"wrote {path}")


# --- commands -------------------------------------------------------------------------------

def print_result(run: dict) -> None:
    """The result's table on the terminal (a flexion's with its field level's unit)."""
    from .report import print_result as show

    if run["scenario"] == "isometric":
        return show(run)
    from .fields import field_kind

    return show(run, field_kind(run["field"]).level_unit)

def cmd_isometric(args) -> int:
    from . import scenarios as api

    if (args.excitation is None) == (args.target_mvc is None):
        raise UsageError("give exactly one of --excitation or --target-mvc")
    if args.compare is not None:
        return _isometric_compare(args)
    out = _check_io(args, {"--json": args.json, "--plot": args.plot, "--rrd": args.rrd}, _model_inputs(args))
    _baseline_needs_plot(args)
    rec = _recording(args, out)
    model = _load_model(args)
    iso = api.isometric(model, excitation=args.excitation, target_mvc=args.target_mvc, trials=args.trials,
                        duration_s=args.duration, discard_s=args.discard, seed=args.seed,
                        cv_method=args.cv_method, detail_trial=rec[3] if rec else -1, log=_log)
    print_result(iso.run)
    _write_json(iso, out["--json"])
    if rec:
        _recorded(iso, rec, trial=rec[3])
    if out["--plot"]:
        from .viz.plots import plot_fig3

        plot_fig3(iso.run, out["--plot"], baseline=args.baseline)
        print(f"wrote {out['--plot']}")
    return 0


def _baseline_needs_plot(args) -> None:
    """--baseline only chooses what --plot draws: given alone it would do nothing."""
    if args.baseline is not None and not args.plot:
        raise UsageError(f"--baseline {args.baseline} chooses the CV --plot draws: give --plot PATH too "
                         f"(the table and --json hold both CVs)")
    args.baseline = args.baseline or "total"


def _isometric_compare(args) -> int:
    """--compare A,B: the same isometric experiment for each named parameter set (or
    TOML file), printed one after the other, drawn in one Fig. 3 (--plot) and
    written as one JSON {"scenario": "isometric_compare", "runs": {name: result}}."""
    from . import scenarios as api

    names = [n.strip() for n in args.compare.split(",")]
    if len(names) < 2 or any(not n for n in names) or len(set(names)) != len(names):
        raise UsageError(f"--compare {args.compare!r} must name two or more distinct parameter sets, e.g. "
                         f"paper,common-drive")
    if args.params or args.rrd or args.spawn:
        raise UsageError("--compare names the parameter sets itself; it takes no --params, --rrd or --spawn")
    out = _check_io(args, {"--json": args.json, "--plot": args.plot}, {"--mjcf": getattr(args, "mjcf", None)})
    _baseline_needs_plot(args)
    models = {}
    for n in names:  # every set is loaded (and refused) before anything runs
        args.params = n
        try:
            models[n] = _load_model(args)
        except UsageError as e:
            raise UsageError(str(e).replace("--params", "--compare", 1)) from None
    args.params = None
    runs = {}
    for n, model in models.items():
        _log(f"--- parameter set {n}")
        iso = api.isometric(model, excitation=args.excitation, target_mvc=args.target_mvc, trials=args.trials,
                            duration_s=args.duration, discard_s=args.discard, seed=args.seed,
                            cv_method=args.cv_method, log=_log)
        print(f"parameter set {n}:")
        print_result(iso.run)
        runs[n] = iso.run
    if out["--json"]:
        from .io import write_json_atomic

        write_json_atomic(out["--json"], {"scenario": "isometric_compare", "version": __version__, "runs": runs},
                          name="--json")
        print(f"wrote {out['--json']}")
    if out["--plot"]:
        from .viz.plots import plot_fig3_compare

        plot_fig3_compare(runs, out["--plot"], baseline=args.baseline)
        print(f"wrote {out['--plot']}")
    return 0


def _flex_kwargs(args) -> dict:
    return dict(amplitude_deg=args.amplitude, start_deg=args.start, field=args.field, window_s=args.window,
                attribution=args.attribution, impedance=args.impedance,
                cocontraction_pct_mvc=args.cocontraction, feedback=args.feedback, trials=args.trials, seed=args.seed,
                log=_log)


def cmd_flex(args) -> int:
    from . import scenarios as api

    out = _check_io(args, {"--json": args.json, "--plot": args.plot, "--rrd": args.rrd}, _model_inputs(args))
    rec = _recording(args, out)
    model = _load_model(args)
    fx = api.flexion(model, speed_deg_s=args.speed, resistance_nm=args.resistance, **_flex_kwargs(args),
                     detail_trial=rec[3] if rec else -1, progress=True)
    print_result(fx.run)
    _write_json(fx, out["--json"])
    if out["--plot"]:
        from .viz.plots import plot_spectra

        plot_spectra(fx.run, out["--plot"])
        print(f"wrote {out['--plot']}")
    if rec:
        _recorded(fx, rec, trial=rec[3])
    return 0


def cmd_sweep(args) -> int:
    from . import scenarios as api

    out = _check_io(args, {"--json": args.json, "--plot": args.plot, "--spectra-plot": args.spectra_plot,
                           "--rrd": args.rrd}, _model_inputs(args))
    rec = _recording(args, out)
    cond = None
    if args.rrd_condition is not None and not rec:
        raise UsageError("--rrd-condition chooses the condition --rrd or --spawn records: give one of them too")
    if rec:
        cond = (args.speeds[0], args.resistances[0])
        if args.rrd_condition is not None:
            cond = tuple(args.rrd_condition)
            if len(cond) != 2 or cond[0] not in args.speeds or cond[1] not in args.resistances:
                raise UsageError(f"--rrd-condition {','.join(f'{x:g}' for x in cond)} must be SPEED,RESISTANCE "
                                 f"from --speeds and --resistances")
        if rec[3] != 0:
            raise UsageError("sweep records trial 0 of the chosen condition; --trial is not used")
    model = _load_model(args)
    sw = api.sweep(model, speeds=args.speeds, resistances=args.resistances, **_flex_kwargs(args), record=cond,
                   progress=True)
    if sw.run["conditions"]:
        _show_and_write_sweep(sw, out["--json"])
    # else: stopped before any condition finished (the sweep's line said so): nothing to write
    if rec and sw.recorded is not None:
        _recorded(sw, rec)
    if out["--plot"] and sw.run["conditions"]:
        from .viz.plots import plot_sweep

        plot_sweep(sw.run, out["--plot"])
        print(f"wrote {out['--plot']}")
    if out["--spectra-plot"] and sw.run["conditions"]:
        from .viz.plots import plot_spectra

        plot_spectra(sw.run, out["--spectra-plot"])
        print(f"wrote {out['--spectra-plot']}")
    if sw.interrupted:
        return EXIT_SIGTERM if sw.interrupted == "SIGTERM" else EXIT_SIGINT
    return 0


def _show_and_write_sweep(sw, path) -> None:
    """A sweep's table and --json, with SIGINT / SIGTERM held: a signal that comes now
    (every condition finished) marks the result partial and interrupted, and the file
    is still written, whole; the sweep's one line says so."""
    from .cluster import HeldSignals
    from .scenarios import sweep_interrupted_line

    held = HeldSignals().hold()
    try:
        print_result(sw.run)
        if held.got and not sw.interrupted:
            sw.run["partial"] = True
        _write_json(sw, path)
    finally:
        held.release()
    if held.got and not sw.interrupted:
        import signal

        sw.interrupted = "SIGINT" if held.got[0] == signal.SIGINT else "SIGTERM"
        n = len(sw.run["conditions"])
        _log(sweep_interrupted_line(sw.interrupted, n, n))


def cmd_study(args) -> int:
    from .params import ParameterError
    from .study import load_study, run_study

    try:
        study = load_study(args.study, log=_log)
    except ParameterError as e:  # named by the study file's key (chunk_trials), not by a flag
        raise UsageError(str(e)) from None
    res = run_study(study, args.out, resume=args.resume, scheduler=args.scheduler, chunk_trials=args.chunk_trials,
                    progress=True, log=_log)
    t = res.run["timings"]
    if res.interrupted:  # run_study's log said so, in one line on stderr
        return EXIT_SIGTERM if res.interrupted == "SIGTERM" else EXIT_SIGINT
    c = res.conditions
    keep = [k for k in c.columns if k in ("condition", "n_trials") or not k.endswith("_sd")][:14]
    print(c[keep].to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    rate = t["trial_steps_per_s"]
    print(f"wrote {args.out}/trials.parquet ({len(res.trials)} trials), {args.out}/conditions.parquet "
          f"({len(res.conditions)} conditions), {args.out}/study.json; {t['chunks_run']} chunk(s) run, "
          f"{t['chunks_resumed']} resumed, {t['wall_s']:.1f} s" + (f", {rate:.3g} trial-steps/s" if rate else ""))
    return 0


def _replay_compare(path, runs: dict, out) -> int:
    """replay of an isometric --compare JSON: each run replayed and compared; --json
    writes the replayed runs in the same form."""
    from .io import write_json_atomic
    from .replayer import replay

    new, diffs = {}, []
    for name, run in runs.items():
        print(f"--- {name}")
        rep = replay(run)
        for n in rep.notes:
            _log(f"replay: note: {name}: {n}")
        print_result(rep.result.run)
        new[name] = rep.result.run
        diffs += [f"runs[{name!r}]{d}" for d in rep.diffs]  # replay's paths: ".key[i].key: old vs new"
    if out["--json"]:
        write_json_atomic(out["--json"], {"scenario": "isometric_compare", "version": __version__, "runs": new},
                          name="--json")
        print(f"wrote {out['--json']}")
    if diffs:
        print(f"replay DIFFERS from {path} in {len(diffs)} value(s); first: {diffs[0]}")
        return 1
    print(f"replay identical to {path} ({len(runs)} runs; every number, bit for bit)")
    return 0


def cmd_replay(args) -> int:
    from .replayer import read_result, replay

    if Path(args.file).is_dir():
        from .params import ParameterError
        from .study import replay_study

        out = _check_io(args, {"--json": args.json}, {"the replayed directory": args.file})
        try:
            new, diffs, notes = replay_study(args.file)
        except ParameterError as e:  # study.json's keys, not command-line flags
            raise UsageError(str(e)) from None
        for n in notes:
            _log(f"replay: note: {n}")
        n_rec = len(new.run["study"].get("record", []))
        if out["--json"]:  # the replay's report: what was compared and what differs
            from .io import write_json_atomic

            write_json_atomic(out["--json"], {"scenario": "study_replay", "version": __version__,
                                              "directory": str(args.file), "identical": not diffs, "diffs": diffs,
                                              "notes": notes, "n_trials": len(new.trials), "recordings": n_rec},
                              name="--json")
            print(f"wrote {out['--json']}")
        if diffs:
            print(f"replay DIFFERS from {args.file} in {len(diffs)} column(s); first: {diffs[0]}")
            return 1
        print(f"replay identical to {args.file}: trials.parquet, conditions.parquet and {n_rec} recording(s), "
              f"every number, bit for bit ({len(new.trials)} trials)")
        return 0

    out = _check_io(args, {"--json": args.json}, {"the replayed file": args.file})
    old, where = read_result(args.file)  # read once: an isometric --compare JSON is replayed run by run
    if isinstance(old, dict) and old.get("scenario") == "isometric_compare" and isinstance(old.get("runs"), dict):
        return _replay_compare(args.file, old["runs"], out)
    rep = replay(old, where=where)
    for n in rep.notes:
        _log(f"replay: note: {n}")
    print_result(rep.result.run)
    _write_json(rep.result, out["--json"])
    if rep.diffs:
        print(f"replay DIFFERS from {args.file} in {len(rep.diffs)} value(s); first: {rep.diffs[0]}")
        return 1
    extra = f" ({len(rep.notes)} note(s) on stderr)" if rep.notes else ""
    print(f"replay identical to {args.file} (every number, bit for bit){extra}")
    return 0


RRD_MAGIC = b"RRF2"


def check_rrd(path: str) -> Path:
    """The path of a readable rerun recording, or a UsageError naming what is wrong."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"view: recording {path!r} does not exist")
    if not p.is_file():
        raise UsageError(f"view: {path!r} is not a file")
    try:
        with p.open("rb") as f:
            head = f.read(4)
    except OSError as e:
        raise UsageError(f"view: recording {path!r} cannot be read ({e.strerror})") from None
    if head != RRD_MAGIC:
        raise UsageError(f"view: {path!r} is not a rerun recording (.rrd files start with {RRD_MAGIC!r})")
    return p


def cmd_view(args) -> int:
    """The native viewer, or with --web rerun's web viewer served on 127.0.0.1 until
    Ctrl-C (exit 130) or SIGTERM (143), which stop it (main prints the one line)."""
    import shlex

    from .viz.display import display_available  # no rerun import

    p = check_rrd(args.file)
    if args.port is not None and not args.web:
        raise UsageError("view: --port is the web viewer's port; give it with --web")
    if args.port is not None and not 1 <= args.port <= 65534:
        raise UsageError(f"view: --port {args.port} must be in 1..65534 (the recording's server takes PORT+1)")
    if not args.web and not display_available():
        raise UsageError("view: no display for rerun's viewer (neither DISPLAY nor WAYLAND_DISPLAY is set); "
                         f"serve it to a browser instead: neuroelbow view --web {shlex.quote(args.file)}")
    from .viz.viewer import open_recording, wait_viewer  # the viewer shipped with the installed rerun-sdk

    proc = open_recording(p, web=args.web, port=args.port)
    if args.web:
        print(f"serving {args.file} in rerun's web viewer at {proc.url}; Ctrl-C to stop", flush=True)
    return wait_viewer(proc)


def cmd_demo(args) -> int:
    from . import scenarios as api

    from .io import check_out_dir

    # the study's policy: a new or empty directory, a non-empty one only when told
    # (--overwrite); never a file, a device, or a directory with a symlink out of it
    outdir = check_out_dir(args.out, "--out", allow_nonempty=args.overwrite,
                           nonempty="give --overwrite to replace the demo's outputs in it, or another directory")
    # the recording is checked before --out is made (a refused run leaves no empty
    # directory), except one inside --out, which is checked with the demo's files below
    inside = args.rrd is not None and Path(args.rrd).resolve().parent == outdir.resolve()
    rec = _recording(args, {"--rrd": Path(args.rrd)} if inside else _check_io(args, {"--rrd": args.rrd}))
    made = not outdir.exists()
    outdir.mkdir(parents=True, exist_ok=True)
    names = {"isometric.json": outdir / "isometric.json", "flex.json": outdir / "flex.json",
             "fig3.png": outdir / "fig3.png"}
    labels = {f"--out/{k}": f"{k} in --out {args.out!r}" for k in names}
    try:
        _check_io(args, {**{f"--out/{k}": v for k, v in names.items()}, "--rrd": args.rrd}, labels=labels)
    except BaseException:
        if made:
            outdir.rmdir()
        raise
    model = api.Model()
    t0 = time.perf_counter()
    print("neuroelbow demo: the paper's isometric experiment at low force (Fig. 3)")
    iso = api.isometric(model, target_mvc=[2.0, 5.0, 10.0, 20.0, 40.0], trials=20, duration_s=3.0, discard_s=1.0,
                        seed=0, log=_log)
    print_result(iso.run)
    iso.to_json(names["isometric.json"], name="--out")
    print("\nslow flexion 40 -> 80 deg at 5 deg/s against a 1 N m load, 10 trials")
    fx = api.flexion(model, speed_deg_s=5.0, amplitude_deg=40.0, start_deg=40.0, field=api.Field("load", 1.0),
                     trials=10, seed=0, detail_trial=0 if rec else -1, progress=True)
    print_result(fx.run)
    fx.to_json(names["flex.json"], name="--out")
    if rec:
        _recorded(fx, rec, trial=0)
    from .viz.plots import plot_fig3

    plot_fig3(iso.run, names["fig3.png"])
    print(f"\ndone in {time.perf_counter() - t0:.1f} s; outputs:")
    for w in names.values():
        print(f"  {w.resolve()}")
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench
    from .io import write_json_atomic

    out = _check_io(args, {"--json": args.json})
    if args.rounds < 1:
        raise UsageError(f"--rounds {args.rounds} must be at least 1")
    res = run_bench(log=print, cold=not args.no_cold, studies=not args.no_studies, only_startup=args.startup,
                    rounds=args.rounds)
    res["version"] = __version__
    if out["--json"]:
        write_json_atomic(out["--json"], res)
        print(f"wrote {out['--json']}")
    return 0


def cmd_params(args) -> int:
    from .params import ModelParams, describe

    if args.list:
        from .paramsets import describe_sets

        sets = describe_sets()
        w = max(len(n) for n, _ in sets)
        for n, d in sets:
            print(f"{n:<{w}}  {d}")
        print("\nUse one with --params NAME (e.g. neuroelbow isometric --target-mvc 30,50 --params common-drive); "
              "`neuroelbow params --params NAME` shows its values")
        return 0
    params = _load_model(args).params if args.params else ModelParams()
    rows = describe(params)
    w = max(len(r[0]) for r in rows)
    print(f"{'name':<{w}}  {'value':>10} {'unit':<16} source")
    for name, value, unit, source in rows:
        print(f"{name:<{w}}  {value!s:>10} {unit:<16} {source}")
    print("\nOverride any of these with --params FILE.toml, e.g.\n  [muscle]\n  tau_act_s = 0.05\n"
          "  [controller]\n  delay_s = 0.15")
    return 0
