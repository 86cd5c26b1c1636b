"""The `neuroelbow` command line: parse, call the Python API (:mod:`neuroelbow.scenarios`),
print (:mod:`neuroelbow.report`), write.

argparse parses each flag into its type (and offers the choices in --help); every
range check happens once, in the API, whose ParameterError is printed here in one
line naming the flag, with exit status 2.  Outputs are checked before anything
runs (:mod:`neuroelbow.io`): writable, not read-only, not a device, not the same
file as another output or an input.  SIGTERM is handled like Ctrl-C: a sweep keeps
its finished conditions, no temporary file is left, and the exit status is 143
(130 for Ctrl-C).
"""

from __future__ import annotations

import argparse
import atexit
import math
import signal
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
            raise argparse.ArgumentTypeError(f"{text!r}: {p!r} is not a number") from None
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


def _message(e, flags=FLAGS) -> str:
    """A ParameterError's message, naming the flag where the API named its argument."""
    name = getattr(e, "name", None)
    if name in flags and getattr(e, "what", None):
        from .params import compact

        v = e.value
        shown = f"{v:g}" if isinstance(v, float) and math.isfinite(v) else compact(v)
        return f"{flags[name]} {shown} {e.what}"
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
        raise UsageError(f"--mjcf {mjcf!r}: file does not exist")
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
def cmd_isometric(args) -> int:
    from . import scenarios as api
    from .report import print_result

    if (args.excitation is None) == (args.target_mvc is None):
        raise UsageError("give exactly one of --excitation or --target-mvc")
    if args.compare is not None:
        return _isometric_compare(args)
    out = _check_io(args, {"--json": args.json, "--plot": args.plot, "--rrd": args.rrd}, _model_inputs(args))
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


def _isometric_compare(args) -> int:
    """--compare A,B: the same isometric experiment for each named parameter set (or
    TOML file), printed one after the other, drawn in one Fig. 3 (--plot) and
    written as one JSON {"scenario": "isometric_compare", "runs": {name: result}}."""
    from . import scenarios as api
    from .report import print_result

    names = [n.strip() for n in args.compare.split(",")]
    if len(names) < 2 or any(not n for n in names) or len(set(names)) != len(names):
        raise UsageError(f"--compare {args.compare!r} must name two or more distinct parameter sets, e.g. "
                         f"paper,common-drive")
    if args.params or args.rrd or args.spawn:
        raise UsageError("--compare names the parameter sets itself; it takes no --params, --rrd or --spawn")
    out = _check_io(args, {"--json": args.json, "--plot": args.plot}, {"--mjcf": getattr(args, "mjcf", None)})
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
    from .report import print_result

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
    from .report import print_result

    out = _check_io(args, {"--json": args.json, "--plot": args.plot, "--spectra-plot": args.spectra_plot,
                           "--rrd": args.rrd}, _model_inputs(args))
    rec = _recording(args, out)
    cond = None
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
    print_result(sw.run)
    _write_json(sw, out["--json"])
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
    if res.interrupted:
        print(f"study interrupted ({res.interrupted}): {t['chunks_run'] + t['chunks_resumed']} of "
              f"{res.run['n_chunks']} chunk(s) written to {args.out}/parts; continue with --resume")
        return EXIT_SIGTERM if res.interrupted == "SIGTERM" else EXIT_SIGINT
    c = res.conditions
    keep = [k for k in c.columns if k in ("condition", "n_trials") or not k.endswith("_sd")][:14]
    print(c[keep].to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    rate = t["trial_steps_per_s"]
    print(f"wrote {args.out}/trials.parquet ({len(res.trials)} trials), {args.out}/conditions.parquet "
          f"({len(res.conditions)} conditions), {args.out}/study.json; {t['chunks_run']} chunk(s) run, "
          f"{t['chunks_resumed']} resumed, {t['wall_s']:.1f} s" + (f", {rate:.3g} trial-steps/s" if rate else ""))
    return 0


def cmd_replay(args) -> int:
    from .replayer import replay
    from .report import print_result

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
    rep = replay(args.file)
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
    from .viz.record import open_recording, wait_viewer  # the viewer shipped with the installed rerun-sdk

    proc = open_recording(p, web=args.web, port=args.port)
    if args.web:
        print(f"serving {args.file} in rerun's web viewer at {proc.url}; Ctrl-C to stop", flush=True)
    return wait_viewer(proc)


def cmd_demo(args) -> int:
    from . import scenarios as api
    from .report import print_result

    from .io import check_out_dir

    # the study's policy: a new or empty directory, a non-empty one only when told
    # (--overwrite); never a file, a device, or a directory with a symlink out of it
    outdir = check_out_dir(args.out, "--out", allow_nonempty=args.overwrite,
                           nonempty="give --overwrite to replace the demo's outputs in it, or another directory")
    outdir.mkdir(parents=True, exist_ok=True)
    names = {"isometric.json": outdir / "isometric.json", "flex.json": outdir / "flex.json",
             "fig3.png": outdir / "fig3.png"}
    labels = {f"--out/{k}": f"{k} in --out {args.out!r}" for k in names}
    out = _check_io(args, {**{f"--out/{k}": v for k, v in names.items()}, "--rrd": args.rrd}, labels=labels)
    rec = _recording(args, out)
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
    res = run_bench(log=print, cold=not args.no_cold, studies=not args.no_studies)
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


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit status 2), like every other error.

    An option added with ``_fields_option`` gets the resistive fields' names (choices)
    and the default one from :mod:`neuroelbow.movement` when its subcommand is parsed or
    its help printed, not when the parser is built: that import loads numba and MuJoCo
    (~1 s), which ``neuroelbow --help`` and the other subcommands do not need."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._lazy_fields = []

    def _fields_option(self, *flags, **kw):
        action = self.add_argument(*flags, **kw)
        self._lazy_fields.append(action)
        return action

    def _fill_fields(self):
        if self._lazy_fields:
            from .movement import DEFAULT_FIELD, FIELDS

            for action in self._lazy_fields:
                action.default, action.choices = DEFAULT_FIELD, FIELDS
            self._lazy_fields = []

    def parse_known_args(self, args=None, namespace=None):
        self._fill_fields()
        return super().parse_known_args(args, namespace)

    def format_usage(self):
        self._fill_fields()
        return super().format_usage()

    def format_help(self):
        self._fill_fields()
        return super().format_help()

    def error(self, message):
        self.exit(EXIT_USAGE, f"neuroelbow: error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser(lazy: bool = False) -> argparse.ArgumentParser:
    """The command line's parser.  lazy=True (the command itself): the resistive fields'
    names are looked up when a subcommand that takes --field is parsed or its help is
    printed (see _Parser); lazy=False: at once, for a complete parser to inspect."""
    p = _Parser(prog="neuroelbow", description="neuroelbow: force and movement "
                                "variability of slow elbow movements (motor-unit pools, Hill muscles, MuJoCo)")
    p.add_argument("--version", action="version", version=f"neuroelbow {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def rrd_opts(sp, trial=True):
        sp.add_argument("--rrd", help="write a rerun recording of one trial here (open with `neuroelbow view`)")
        sp.add_argument("--spawn", action="store_true", help="stream the recording to a live rerun viewer")
        sp.add_argument("--detail", default="full", choices=("full", "summary"),
                        help="full (every motor unit) or summary (default full)")
        sp.add_argument("--trial", default=0, type=integer, help=argparse.SUPPRESS if not trial else
                        "which trial to record, counted over all levels (default 0)")

    def model_opts(sp):
        sp.add_argument("--params", help="a shipped parameter set's NAME (`neuroelbow params --list`) or a TOML "
                        "file (or result JSON) overriding model parameters; names as `neuroelbow params` prints them")
        sp.add_argument("--mjcf", help="a forearm MJCF of your own (default: the packaged one)")

    iso = sub.add_parser("isometric", help="the paper's isometric experiment (Fig. 3)")
    iso.add_argument("--excitation", type=float_list, help="levels as excitations E in [0, 100], e.g. 2,5,10")
    iso.add_argument("--target-mvc", type=float_list, help="levels as target %%MVC in (0, 100), e.g. 2,5,10")
    iso.add_argument("--trials", default=20, type=integer, help="trials per level (default 20)")
    iso.add_argument("--duration", default=3.0, type=number, help="trial duration in s (default 3)")
    iso.add_argument("--discard", default=1.0, type=number, help="initial part dropped, in s (default 1)")
    iso.add_argument("--seed", default=0, type=integer, help="the run's seed (default 0)")
    iso.add_argument("--json", help="write results as JSON here")
    iso.add_argument("--plot", help="write the Fig. 3 PNG here")
    iso.add_argument("--cv-method", default="window", choices=("window", "segments"),
                     help="CV over the whole kept window (default, the paper) or over linearly detrended 1-s "
                          "segments, averaged (Moritz et al. 2005)")
    iso.add_argument("--baseline", default="total", choices=("total", "zeroed"),
                     help="--plot the CV of total force (default, the paper) or of the force above the resting "
                          "baseline (E = 0, same seeds: a dynamometer zeroed at rest)")
    iso.add_argument("--compare", help="parameter sets (names or TOML files) to run and draw in one Fig. 3, "
                     "e.g. paper,common-drive")
    model_opts(iso)
    rrd_opts(iso)
    iso.set_defaults(func=cmd_isometric, flags=FLAGS)

    def flex_common(sp):
        sp.add_argument("--amplitude", default=40.0, type=number, help="flexion amplitude in deg (default 40)")
        sp.add_argument("--start", default=40.0, type=number, help="start angle in deg of flexion (default 40)")
        sp._fields_option("--field",  # default and choices: neuroelbow.movement's, filled in on use
                        help="resistive field: load = -R N m at every speed (default), coulomb = "
                             "-R tanh(omega / 1 deg/s) N m, viscous = -B omega (B in N m s/rad), none")
        sp.add_argument("--cocontraction", type=number,
                        help="co-contraction in %%MVC (default: controller.cocontraction_pct_mvc = 2)")
        sp.add_argument("--feedback", type=on_off, help="delayed feedback on|off (default: controller.feedback = on)")
        sp.add_argument("--window", default=3.0, type=number,
                        help="CV window in s: the last WINDOW s of the constant-speed phase (default 3)")
        sp.add_argument("--attribution", action="store_true",
                        help="also run each condition, same seeds, without discharge noise, as Hill-only "
                             "muscles and with one muscle's noise only: where the speed variability comes from")
        sp.add_argument("--impedance", action="store_true",
                        help="also probe the joint's stiffness and damping (noise-free run, small torque pulse "
                             "in the CV window, against its twin)")
        sp.add_argument("--trials", default=10, type=integer, help="trials per condition (default 10)")
        sp.add_argument("--seed", default=0, type=integer, help="the run's seed (default 0)")
        sp.add_argument("--json", help="write results as JSON here")
        model_opts(sp)

    flex = sub.add_parser("flex", help="slow elbow flexion at constant target speed")
    flex.add_argument("--speed", default=5.0, type=number, help="target speed in deg/s (default 5)")
    flex.add_argument("--resistance", default=0.0, type=number,
                      help="field level: N m (constant) or N m s/rad (viscous)")
    flex.add_argument("--plot", help="write the mean spectra of speed and acceleration over the CV window as PNG here")
    flex_common(flex)
    rrd_opts(flex)
    flex.set_defaults(func=cmd_flex, flags=FLAGS)

    sweep = sub.add_parser("sweep", help="slow flexion over speeds x resistances")
    sweep.add_argument("--speeds", default=[5.0, 10.0], type=float_list, help="target speeds in deg/s (default 5,10)")
    sweep.add_argument("--resistances", default=[0.0, 0.5, 1.0, 2.0, 4.0], type=float_list,
                       help="field levels (default 0,0.5,1,2,4)")
    sweep.add_argument("--plot", help="write CV of speed vs resistance as PNG here")
    sweep.add_argument("--spectra-plot", help="write each condition's mean spectra of speed and acceleration "
                                              "over the CV window as PNG here")
    flex_common(sweep)
    rrd_opts(sweep, trial=False)
    sweep.add_argument("--rrd-condition", type=float_list,
                       help="SPEED,RESISTANCE of the condition to record (default: the first)")
    sweep.set_defaults(func=cmd_sweep, flags=SWEEP_FLAGS)

    st = sub.add_parser("study", help="a factorial study from a TOML file, in chunks, to Parquet tables")
    st.add_argument("study", help="the study file (TOML: scenario, trials, seed, [factors], [params], ...)")
    st.add_argument("--out", required=True, help="output directory (new or empty; with --resume, the killed study's)")
    st.add_argument("--resume", action="store_true", help="continue the study in --out, skipping its finished chunks")
    st.add_argument("--scheduler", help="run the chunks on Dask: a scheduler's address (tcp://host:8786) or local:N "
                    "(a LocalCluster of N worker processes on this machine)")
    st.add_argument("--chunk-trials", type=integer, help="trials per chunk (default: 4 per core, memory-bounded)")
    st.set_defaults(func=cmd_study, flags={"chunk_trials": "--chunk-trials", "scheduler": "--scheduler"})

    rep = sub.add_parser("replay", help="re-run a result JSON (or a study directory) and check the numbers are identical")
    rep.add_argument("file", help="a JSON written by isometric, flex or sweep --json, or a study's --out directory")
    rep.add_argument("--json", help="write the replay's results here (a study directory's: the replay's report, "
                     "identical or the differences)")
    rep.set_defaults(func=cmd_replay)

    view = sub.add_parser("view", help="open a saved .rrd recording in rerun's viewer (--web: in a browser)")
    view.add_argument("file", help="a recording written with --rrd")
    view.add_argument("--web", action="store_true", help="serve it to a browser instead, on 127.0.0.1 (no display "
                      "needed): prints the URL, serves until Ctrl-C")
    view.add_argument("--port", type=integer, help="with --web: the web viewer's HTTP port, PORT+1 the recording's "
                      "(default: free ports)")
    view.set_defaults(func=cmd_view)

    demo = sub.add_parser("demo", help="the main job: isometric Fig. 3 and a slow flexion, headless")
    demo.add_argument("--out", default="neuroelbow-demo", help="output directory, new or empty (default "
                      "./neuroelbow-demo)")
    demo.add_argument("--overwrite", action="store_true", help="write into a non-empty --out, replacing the "
                      "demo's outputs there (isometric.json, flex.json, fig3.png)")
    rrd_opts(demo, trial=False)
    demo.set_defaults(func=cmd_demo)

    bench = sub.add_parser("bench", help="speed against this machine's floor")
    bench.add_argument("--json", help="write the numbers as JSON here")
    bench.add_argument("--no-cold", action="store_true", help="skip the cold/warm start subprocesses")
    bench.add_argument("--no-studies", action="store_true", help="skip (h), the studies (their 2,000-trial study "
                       "takes minutes)")
    bench.set_defaults(func=cmd_bench)

    prm = sub.add_parser("params", help="print every default parameter with unit and source")
    prm.add_argument("--params", help="show the values of this parameter set NAME or TOML file")
    prm.add_argument("--list", action="store_true", help="list the shipped parameter sets")
    prm.set_defaults(func=cmd_params)
    if not lazy:
        for sp in sub.choices.values():
            sp._fill_fields()
    return p


def _on_sigterm(signum, frame):
    from .io import Terminated

    raise Terminated()


def started_as_command() -> bool:
    """This process is the `neuroelbow` command (its console script, or python -m
    neuroelbow.cli), not a program that imports the package."""
    argv0 = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    orig = list(getattr(sys, "orig_argv", []))
    return (argv0.removesuffix(".exe") == "neuroelbow"
            or any(orig[k:k + 2] == ["-m", "neuroelbow.cli"] for k in range(len(orig) - 1)))


def interrupted_at_import() -> None:
    """Ctrl-C while the package's imports load (seconds: numba, MuJoCo, SciPy): the
    command ends as after any Ctrl-C, one line and exit status 130, no traceback
    (SystemExit); a program importing the package gets its KeyboardInterrupt as usual."""
    if started_as_command():
        print("neuroelbow: interrupted", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_SIGINT)


def main(argv=None) -> int:
    """The command line; returns its exit status.  Ctrl-C and SIGTERM end it with one
    line (exit status 130 / 143) wherever they come, the start-up imports included."""
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _main(argv)
    except KeyboardInterrupt as e:  # before a command's own handling: parsing, imports
        if e.__class__.__name__ == "Terminated":
            print("neuroelbow: terminated (SIGTERM)", file=sys.stderr)
            return EXIT_SIGTERM
        print("neuroelbow: interrupted", file=sys.stderr)
        return EXIT_SIGINT
    finally:
        signal.signal(signal.SIGTERM, previous)
        if started_as_command() and argv is None:
            # the process ends now: a further Ctrl-C or SIGTERM while Python runs its atexit
            # handlers ends it at once with the status that signal means, and is ignored
            # once they ran (Python then puts back SIG_DFL for handlers of its own): never
            # a traceback or a death by signal (-15) after everything was written
            global _ENDING
            _ENDING = True
            for s in (signal.SIGINT, signal.SIGTERM):
                signal.signal(s, _exit_now)


_ENDING = False


@atexit.register  # registered before Dask's (imported later): runs after them
def _ignore_signals_at_exit():
    if _ENDING:
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)


def _exit_now(signum, frame):
    import os

    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (OSError, ValueError):
            pass
    os._exit(EXIT_SIGTERM if signum == signal.SIGTERM else EXIT_SIGINT)


def _main(argv) -> int:
    parser = build_parser(lazy=True)
    args = parser.parse_args(argv)
    from .engine import SimulationError
    from .io import NonFiniteResultError, Terminated
    from .params import ParameterError
    from .plant import MJCFError

    try:
        return args.func(args)
    except ParameterError as e:
        print(f"neuroelbow: error: {_message(e, getattr(args, 'flags', FLAGS))}", file=sys.stderr)
        return EXIT_USAGE
    except (UsageError, MJCFError, SimulationError, NonFiniteResultError) as e:
        print(f"neuroelbow: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:  # a file or directory the user named (permissions, full disk, ...)
        if e.__class__.__name__ == "OutputError" or not getattr(e, "strerror", None):
            msg = str(e)
        else:
            where = f" {e.filename!r}:" if getattr(e, "filename", None) else ""
            msg = f"{where.strip()} {e.strerror}".strip()
        print(f"neuroelbow: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except Terminated:
        print("neuroelbow: terminated (SIGTERM)", file=sys.stderr)
        return EXIT_SIGTERM
    except KeyboardInterrupt:
        print("neuroelbow: interrupted", file=sys.stderr)
        return EXIT_SIGINT


if __name__ == "__main__":
    sys.exit(main())
