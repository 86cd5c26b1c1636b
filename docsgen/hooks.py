"""MkDocs hooks (mkdocs.yml `hooks:`): the documentation pages derived from the code,
written at every build so that none of them can go stale.

* `reference/cli.md`: every subcommand and option of `neuroelbow.cli.build_parser()`,
  walked action by action (usage, choices, defaults, help strings as argparse expands
  them).
* `reference/api.md`: one mkdocstrings block per public name of `neuroelbow.__all__`,
  at the module that defines it (so a lazy `__init__` does not matter).
* `reference/errors.md`: the command line's error messages, made by running every bad
  input of `tests/test_errors.py` (its `CASES`, in the files its `_workdir` makes)
  through `neuroelbow.cli.main` in this process, and the Python API's, made by calling
  the API with the bad arguments of `API_CASES` below.

The functions are importable without MkDocs (tests/test_docs.py uses them).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import inspect
import io
import os
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WIDTH = 100  # usage lines are wrapped at this width, whatever the terminal
DISPLAY_VARS = ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


# --- the command-line reference -----------------------------------------------------------
def _usage(parser: argparse.ArgumentParser) -> str:
    fmt = argparse.HelpFormatter(prog=parser.prog, width=WIDTH)
    fmt.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups)
    return fmt.format_help().strip()


def subcommands(parser: argparse.ArgumentParser):
    """(name, help, subparser) of every subcommand, in the parser's order."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sp in action.choices.items():
                yield name, helps.get(name, ""), sp


def _options(parser: argparse.ArgumentParser) -> list[str]:
    fmt = argparse.HelpFormatter(prog=parser.prog, width=WIDTH)
    rows = []
    for a in parser._actions:
        if a.help == argparse.SUPPRESS or isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        name = ", ".join(f"`{s}`" for s in a.option_strings) or f"`{a.dest}` (positional)"
        if a.nargs == 0:
            value = "(flag)"
        elif a.choices is not None:
            value = " \\| ".join(f"`{c}`" for c in a.choices)
        else:
            value = f"`{a.metavar or a.dest.upper()}`"
        if a.required and a.option_strings:
            value += " (required)"
        unset = a.default is None or a.default is False or a.default == argparse.SUPPRESS  # (0 is a default)
        default = "" if unset or a.nargs == 0 else f"`{a.default}`"
        if isinstance(a.default, list):
            default = "`" + ",".join(f"{x:g}" for x in a.default) + "`"
        rows.append(f"| {name} | {value} | {default} | {_cell(fmt._expand_help(a)) if a.help else ''} |")
    if not rows:
        return []
    return ["| option | value | default | what it does |", "|---|---|---|---|", *rows]


def cli_markdown(parser: argparse.ArgumentParser | None = None) -> str:
    """The command-line reference page, from the parser (default: neuroelbow's)."""
    if parser is None:
        from neuroelbow.cli import build_parser

        parser = build_parser()
    subs = list(subcommands(parser))
    out = ["# Command-line reference", "",
           "Generated from the argument parser (`neuroelbow.cli.build_parser()`) every time this site is "
           "built, so it lists exactly what the installed command accepts. A bad value gets one line "
           "naming it and exit status 2 (see the [error catalogue](errors.md)).", "",
           "```text", _usage(parser), "```", "", parser.description or "", "", *_options(parser), "",
           "| command | what it does |", "|---|---|",
           *[f"| [`neuroelbow {n}`](#{n}) | {_cell(h)} |" for n, h, _ in subs], ""]
    for name, help_, sp in subs:
        out += [f"## neuroelbow {name} {{#{name}}}", "", _cell(help_) + ".", "", "```text", _usage(sp), "```", "",
                *_options(sp), ""]
    return "\n".join(out)


# --- the API reference --------------------------------------------------------------------
def api_markdown() -> str:
    import neuroelbow

    out = ["# Python API reference", "",
           "Generated from the docstrings of the public names of `neuroelbow` (its `__all__`) every time "
           "this site is built. Each is documented where it is defined; `import neuroelbow as ne` gives "
           "them all as `ne.NAME`. The [user guide](../guide/python.md) shows them in use.", ""]
    values = []
    for name in neuroelbow.__all__:
        obj = getattr(neuroelbow, name)
        if inspect.isclass(obj) or inspect.isfunction(obj):
            out += [f"## `ne.{name}` {{#{name}}}", "",
                    f"::: {obj.__module__}.{obj.__qualname__}", "    options:", "      show_root_heading: false", ""]
        else:
            values.append(f"| `ne.{name}` | `{obj!r}` |")
    if values:
        out += ["## Constants {#constants}", "", "| name | value |", "|---|---|", *values, ""]
    return "\n".join(out)


# --- the error catalogue ------------------------------------------------------------------
def _load_cli_cases():
    """tests/test_errors.py (its CASES and _workdir), imported from its file."""
    spec = importlib.util.spec_from_file_location("neuroelbow_cli_error_cases", ROOT / "tests" / "test_errors.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@contextlib.contextmanager
def _in(cwd: Path):
    """Work in cwd, with no display (as on a server or in CI), output captured."""
    old, env = os.getcwd(), {v: os.environ.pop(v) for v in DISPLAY_VARS if v in os.environ}
    os.chdir(cwd)
    try:
        yield
    finally:
        os.chdir(old)
        os.environ.update(env)


def run_cli(args, cwd: Path) -> tuple[int, str]:
    """`neuroelbow ARGS` through neuroelbow.cli.main in this process: (exit status, stderr)."""
    from neuroelbow.cli import main

    err, out = io.StringIO(), io.StringIO()
    with _in(cwd), contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = main(list(args))
        except SystemExit as e:  # argparse's usage errors
            code = e.code
    return code, err.getvalue()


def command_line(args) -> str:
    return "neuroelbow " + " ".join(a if a and " " not in a else repr(a) for a in args)


def message(stderr: str) -> str:
    """The error line as the catalogue shows it: without the prefix, the machine's free
    memory (it varies from run to run) replaced by its place."""
    lines = stderr.strip().splitlines()
    msg = lines[-1].removeprefix("neuroelbow: error: ") if lines else ""
    return re.sub(r"more than the [0-9.]+ [kMGTPE]?B available", "more than the N GB available", msg)


def cli_error_rows(mod=None) -> list[tuple[str, int, str]]:
    """(command, exit status, message) of every case of tests/test_errors.py."""
    mod = mod or _load_cli_cases()
    with tempfile.TemporaryDirectory() as d:
        cwd = mod._workdir(Path(d))
        rows = []
        for case in mod.CASES:
            code, err = run_cli(case[0], cwd)
            rows.append((command_line(case[0]), code, message(err)))
    return rows


# Bad API calls: (what a user writes, evaluated with `ne` = neuroelbow and `model` = ne.Model()).
API_CASES = [
    "ne.flexion(model, trials=0)",
    "ne.flexion(model, speed_deg_s=-1)",
    "ne.isometric(model)",
    "ne.isometric(model, excitation=[5], duration_s=3, discard_s=3)",
    "ne.isometric(model, target_mvc=[0])",
    "ne.isometric(model, target_mvc=[0.01])",
    "ne.isometric(model, excitation='5')",
    "ne.isometric(model, excitation=[5], seed=2**63)",
    "ne.flexion(model, field=ne.Field('spring', 1.0))",
    "ne.flexion(model, field='spring')",
    "ne.flexion(model, start_deg=120, amplitude_deg=40)",
    "ne.flexion(model, speed_deg_s=20, amplitude_deg=10)",
    "ne.flexion(model, resistance_nm=100)",
    "ne.Model({'muscle': {'tau_ac': 0.05}})",
    "ne.Model({'pool': {'isi_cv': 0.9}})",
    "ne.Model('missing.toml')",
    "ne.Model(mjcf='missing.xml')",
    "ne.isometric(model, excitation=[5], trials=200000, duration_s=1000)",
    "ne.isometric(ne.Model({'pool': {'n_units': 1}}), target_mvc=[5], trials=2, duration_s=1, discard_s=0.5)",
    "ne.replay('missing.json')",
    "ne.replay_study('missing-dir')",
    "ne.load_study('missing.toml')",
]


def api_error_rows(cases=API_CASES) -> list[tuple[str, str, str]]:
    """(call, exception class, message) of every API case, run in an empty directory."""
    import neuroelbow as ne

    model = ne.Model()
    rows = []
    with tempfile.TemporaryDirectory() as d, _in(Path(d)):
        for call in cases:
            try:
                eval(call, {"ne": ne, "model": model})  # noqa: S307 (the fixed strings above)
            except Exception as e:  # noqa: BLE001 (what the call raises is what is shown)
                rows.append((call, type(e).__name__, message(str(e))))
            else:  # a case that stopped being an error: the catalogue would show nothing
                raise RuntimeError(f"docsgen: the API case {call} raised no error")
    return rows


def _error_classes():
    import neuroelbow

    return [getattr(neuroelbow, n) for n in neuroelbow.__all__
            if inspect.isclass(getattr(neuroelbow, n)) and issubclass(getattr(neuroelbow, n), Exception)]


def errors_markdown() -> str:
    t0 = time.perf_counter()
    cli = cli_error_rows()
    api = api_error_rows()
    out = ["# Error catalogue", "",
           "Every message below was produced while this site was built: the command-line cases are the "
           "bad inputs of `tests/test_errors.py`, run through `neuroelbow.cli.main` in the build's process "
           "(in a temporary directory holding the files they name); the API cases are calls of the Python "
           "API. The tests check the same cases: each is one line, exit status 2, no traceback. The "
           "machine's free memory is shown as `N GB`.", "",
           "## Command line {#command-line}", "",
           "| command | exit status | message (stderr) |", "|---|---|---|",
           *[f"| `{_cell(c)}` | {code} | {_cell(m)} |" for c, code, m in cli], "",
           "## Python API {#python-api}", "",
           "| error class | subclass of | what it is |", "|---|---|---|",
           *[f"| `ne.{c.__name__}` | `{c.__mro__[1].__name__}` | {_cell(' '.join((c.__doc__ or '').strip().split(chr(10) * 2)[0].split()))} |"
             for c in _error_classes()], "",
           "Every refused input raises before anything runs; `except ne.ParameterError` catches all of "
           "them but `SimulationError` (see [what a result holds](../guide/python.md#errors)).", "",
           "| call | raises | message |", "|---|---|---|",
           *[f"| `{_cell(c)}` | `{k}` | {_cell(m)} |" for c, k, m in api], ""]
    print(f"docsgen: error catalogue, {len(cli)} + {len(api)} cases in {time.perf_counter() - t0:.1f} s",
          file=sys.stderr)
    return "\n".join(out)


def measures_markdown() -> str:
    """Every measure a result or a study table holds, from the one registry
    (neuroelbow.registry) the results and the study tables are made from."""
    from neuroelbow import registry

    return "\n".join([
        "# Measures", "",
        "Generated from `neuroelbow.registry` every time this site is built: the results, the study "
        "tables and their units (`study.json`'s \"units\", the Parquet schema's metadata) are made "
        "from the same registry, and `tests/test_registry.py` checks that what the scenarios return is "
        "exactly what it lists. A per-trial measure is summarised per condition (or level) as its mean "
        "and, in `X_sd`, its SD across trials.", "",
        registry.table_markdown(), ""])


PAGES = {"reference/cli.md": cli_markdown, "reference/api.md": api_markdown, "reference/errors.md": errors_markdown,
         "reference/measures.md": measures_markdown}


def on_files(files, config):
    from mkdocs.structure.files import File

    for path, make in PAGES.items():
        files.append(File.generated(config, path, content=make()))
    return files
