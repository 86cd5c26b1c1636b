"""The `neuroelbow` command line: parse, call the Python API (:mod:`neuroelbow.scenarios`),
print (:mod:`neuroelbow.report`), write.  The subcommands themselves are in
:mod:`neuroelbow.commands`; this module builds the parser and runs one.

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
import signal
import sys
from pathlib import Path

from .commands import (EXIT_SIGINT, EXIT_SIGTERM, EXIT_USAGE, FLAGS, SWEEP_FLAGS, UsageError, error_message, cmd_bench,
                       cmd_demo, cmd_flex, cmd_isometric, cmd_params, cmd_replay, cmd_study, cmd_sweep, cmd_view,
                       float_list, integer, number, on_off)
from .version import __version__


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit status 2), like every other error.

    An option added with ``_fields_option`` gets the resistive fields' names (choices)
    and the default one from :mod:`neuroelbow.movement` when its subcommand is parsed or
    its help printed, not when the parser is built: that import loads numba and MuJoCo
    (~1 s), which ``neuroelbow --help`` and the other subcommands do not need."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._lazy_fields = []

    def _fields_option(self, *flags, role="kind", **kw):
        """An option naming a field kind (role "kind": choices, default and help from
        neuroelbow.fields) or giving a field's level (role "level": its help lists
        each kind's unit), filled in on use."""
        action = self.add_argument(*flags, **kw)
        self._lazy_fields.append((action, role))
        return action

    def _fill_fields(self):
        if self._lazy_fields:
            from .fields import FIELD_KINDS
            from .movement import DEFAULT_FIELD, FIELDS

            for action, role in self._lazy_fields:
                if role == "kind":
                    action.default, action.choices = DEFAULT_FIELD, FIELDS
                    action.help = "resistive field (default %s): " % DEFAULT_FIELD + "; ".join(
                        f"{k.name} = {k.formula}" for k in FIELD_KINDS.values())
                else:
                    action.help = (action.help or "") + " (" + ", ".join(
                        f"{k.level_unit} for {k.name}" for k in FIELD_KINDS.values() if k.name != "none") + ")"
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

    def rrd_opts(sp, trial="which trial to record (default 0)"):
        sp.add_argument("--rrd", help="write a rerun recording of one trial here (open with `neuroelbow view`)")
        sp.add_argument("--spawn", action="store_true", help="stream the recording to a live rerun viewer")
        sp.add_argument("--detail", default="full", choices=("full", "summary"),
                        help="full (every motor unit) or summary (default full)")
        sp.add_argument("--trial", default=0, type=integer, help=trial or argparse.SUPPRESS)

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
    iso.add_argument("--baseline", default=None, choices=("total", "zeroed"),
                     help="--plot the CV of total force (default, the paper) or of the force above the resting "
                          "baseline (E = 0, same seeds: a dynamometer zeroed at rest)")
    iso.add_argument("--compare", help="parameter sets (names or TOML files) to run and draw in one Fig. 3, "
                     "e.g. paper,common-drive")
    model_opts(iso)
    rrd_opts(iso, trial="which trial to record, counted over all levels (default 0)")
    iso.set_defaults(runs_loop=True, compiles=True, func=cmd_isometric, flags=FLAGS)

    def flex_common(sp):
        sp.add_argument("--amplitude", default=40.0, type=number, help="flexion amplitude in deg (default 40)")
        sp.add_argument("--start", default=40.0, type=number, help="start angle in deg of flexion (default 40)")
        sp._fields_option("--field")  # choices, default and help: neuroelbow.fields', filled in on use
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
    flex._fields_option("--resistance", role="level", default=0.0, type=number, help="the field's level")
    flex.add_argument("--plot", help="write the mean spectra of speed and acceleration over the CV window as PNG here")
    flex_common(flex)
    rrd_opts(flex)
    flex.set_defaults(runs_loop=True, compiles=True, func=cmd_flex, flags=FLAGS)

    sweep = sub.add_parser("sweep", help="slow flexion over speeds x resistances")
    sweep.add_argument("--speeds", default=[5.0, 10.0], type=float_list, help="target speeds in deg/s (default 5,10)")
    sweep._fields_option("--resistances", role="level", default=[0.0, 0.5, 1.0, 2.0, 4.0], type=float_list,
                         help="field levels (default 0,0.5,1,2,4)")
    sweep.add_argument("--plot", help="write CV of speed vs resistance as PNG here")
    sweep.add_argument("--spectra-plot", help="write each condition's mean spectra of speed and acceleration "
                                              "over the CV window as PNG here")
    flex_common(sweep)
    rrd_opts(sweep, trial=False)
    sweep.add_argument("--rrd-condition", type=float_list,
                       help="SPEED,RESISTANCE of the condition to record (default: the first)")
    sweep.set_defaults(runs_loop=True, compiles=True, func=cmd_sweep, flags=SWEEP_FLAGS)

    st = sub.add_parser("study", help="a factorial study from a TOML file, in chunks, to Parquet tables")
    st.add_argument("study", help="the study file (TOML: scenario, trials, seed, [factors], [params], ...)")
    st.add_argument("--out", required=True, help="output directory (new or empty; with --resume, the killed study's)")
    st.add_argument("--resume", action="store_true", help="continue the study in --out, skipping its finished chunks")
    st.add_argument("--scheduler", help="run the chunks on Dask: a scheduler's address (tcp://host:8786) or local:N "
                    "(a LocalCluster of N worker processes on this machine)")
    st.add_argument("--chunk-trials", type=integer, help="trials per chunk (default: 16 per core, memory-bounded)")
    st.set_defaults(compiles=True, func=cmd_study, flags={"chunk_trials": "--chunk-trials", "scheduler": "--scheduler"})

    rep = sub.add_parser("replay", help="re-run a result JSON (or a study directory) and check the numbers are identical")
    rep.add_argument("file", help="a JSON written by isometric, flex or sweep --json, or a study's --out directory")
    rep.add_argument("--json", help="write the replay's results here (a study directory's: the replay's report, "
                     "identical or the differences)")
    rep.set_defaults(compiles=True, func=cmd_replay)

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
    demo.set_defaults(runs_loop=True, compiles=True, func=cmd_demo)

    bench = sub.add_parser("bench", help="speed against this machine's floor")
    bench.add_argument("--json", help="write the numbers as JSON here")
    bench.add_argument("--no-cold", action="store_true", help="skip (f), the cold starts (an empty numba cache)")
    bench.add_argument("--startup", action="store_true", help="only the start-up items: (i) import, --help, params "
                       "and the isometric protocol as whole processes, the import and cache-load times, and (f), "
                       "against the floor (b)")
    bench.add_argument("--rounds", default=5, type=integer, help="alternate rounds of (i)'s fresh processes "
                       "(default 5)")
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
    stdout = sys.stdout
    sys.stdout = _ClosedReaderSafe(stdout)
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
        if sys.stdout.__class__ is _ClosedReaderSafe:
            sys.stdout = stdout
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


class _ClosedReaderSafe:
    """sys.stdout while a command runs: when its reader goes away (`neuroelbow ... | head
    -1`: a broken pipe), the rest of what it prints goes nowhere and the run goes on to
    write its files (--json, --plot, --rrd), instead of ending at the first print
    with them unwritten.  Everything else is the stream's own."""

    def __init__(self, stream):
        self._stream = stream
        self.reader_gone = False

    def write(self, text):
        if not self.reader_gone:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._gone()
        return len(text)

    def flush(self):
        if not self.reader_gone:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._gone()

    def _gone(self):
        self.reader_gone = True
        import os

        try:  # what the stream still buffers, and Python's flush at exit, go to /dev/null
            fd = os.open(os.devnull, os.O_WRONLY)
            os.dup2(fd, self._stream.fileno())
            os.close(fd)
        except (OSError, ValueError, AttributeError):
            pass

    def __getattr__(self, name):
        return getattr(self._stream, name)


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


# the errors of modules that load numba or MuJoCo (seconds), printed in one line like a
# UsageError: looked up only once an exception propagates, and only if their module was
# imported (it was, if it raised one), so that `neuroelbow params` and the other commands
# that need neither do not import them to catch their errors
_HEAVY_ERRORS = (("neuroelbow.engine", "SimulationError"), ("neuroelbow.plant", "MJCFError"))


def _loaded_errors() -> tuple:
    found = (getattr(sys.modules.get(m), name, None) for m, name in _HEAVY_ERRORS)
    return tuple(c for c in found if isinstance(c, type))  # a module half imported may lack it


def _main(argv) -> int:
    parser = build_parser(lazy=True)
    args = parser.parse_args(argv)
    ahead = None
    if getattr(args, "runs_loop", False):  # a cold numba cache: compile the unit kernel alongside
        from . import compile_ahead as ahead

        ahead.start()
    if getattr(args, "compiles", False):  # a signal inside numba's compiler acts once it is done
        from .jit import hold_signals_while_compiling

        hold_signals_while_compiling()
    from .io import NonFiniteResultError, Terminated
    from .params import ParameterError

    try:
        return args.func(args)
    except ParameterError as e:
        print(f"neuroelbow: error: {error_message(e, getattr(args, 'flags', FLAGS))}", file=sys.stderr)
        return EXIT_USAGE
    except (UsageError, NonFiniteResultError, *_loaded_errors()) as e:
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
    finally:
        if ahead is not None:  # a command that ended before its loop
            ahead.stop()


if __name__ == "__main__":
    sys.exit(main())
