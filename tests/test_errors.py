"""Every bad input a user can type: one line naming the value and what is allowed,
exit status 2, no traceback.  The same cases make the README's "Errors" table:
`python tests/test_errors.py` rewrites it; test_readme_table_is_current checks it."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
START, END = "<!-- errors-table-start -->", "<!-- errors-table-end -->"

FILES = {
    "bad.toml": "[muscle\ntau_act_s = 0.05\n",
    "unknown.toml": "[muscle]\ntau_ac = 0.05\n",
    "range.toml": "[pool]\nisi_cv = 0.9\n",
    "group.toml": "[arm]\nmass = 2\n",
    "bad.xml": "<mujoco><worldbody><body>\n",
    "noflexor.xml": None,  # the packaged MJCF with the flexor renamed (made below)
    "notrrd.rrd": "hello",
    "result.json": '{"scenario": "isometric"}',
}

I = ["isometric", "--excitation", "5"]
CASES = [
    (["isometric"], "give exactly one of --excitation or --target-mvc"),
    (["isometric", "--excitation", "5", "--target-mvc", "5"], "give exactly one"),
    (["isometric", "--excitation", "5,,x"], "not a comma-separated list"),
    (["isometric", "--excitation", ""], "not a comma-separated list"),
    (["isometric", "--excitation", "5,x"], "is not a number"),
    (["isometric", "--excitation", "-1"], "must be >= 0"),
    (["isometric", "--excitation", "101"], "must be <= 100"),
    (["isometric", "--excitation", "nan"], "not a finite number"),
    (["isometric", "--target-mvc", "0"], "must be > 0"),
    (["isometric", "--target-mvc", "100"], "must be < 100"),
    (I + ["--trials", "0"], "must be a positive integer"),
    (I + ["--trials", "2.5"], "is not an integer"),
    (I + ["--duration", "0"], "must be > 0"),
    (I + ["--duration", "-1"], "must be > 0"),
    (I + ["--discard", "3"], "must be less than --duration"),
    (I + ["--discard", "-0.5"], "must be >= 0"),
    (I + ["--seed", "abc"], "not a non-negative integer"),
    (I + ["--seed", "-3"], "must be a non-negative integer"),
    (I + ["--json", "nodir/out.json"], "does not exist"),
    (I + ["--plot", "nodir/fig.png"], "does not exist"),
    (I + ["--json", "."], "is a directory"),
    (I + ["--params", "missing.toml"], "file does not exist"),
    (I + ["--params", "bad.toml"], "not valid TOML"),
    (I + ["--params", "unknown.toml"], "unknown parameter muscle.tau_ac"),
    (I + ["--params", "range.toml"], "isi_cv=0.9 is outside the allowed range"),
    (I + ["--params", "group.toml"], "unknown parameter group 'arm'"),
    (I + ["--mjcf", "missing.xml"], "file does not exist"),
    (I + ["--mjcf", "bad.xml"], "does not compile"),
    (I + ["--mjcf", "noflexor.xml"], "has no actuator named 'flexor'"),
    (["isometric", "--excitation", "5", "--bogus"], "unrecognized arguments: --bogus"),
    (["flex", "--speed", "0"], "must be > 0"),
    (["flex", "--speed", "fast"], "is not a number"),
    (["flex", "--amplitude", "0"], "must be > 0"),
    (["flex", "--start", "120", "--amplitude", "40"], "leaves the joint range"),
    (["flex", "--start", "-10"], "outside the joint range"),
    (["flex", "--speed", "20", "--amplitude", "15"], "at constant speed; at least 1 s is needed"),
    (["flex", "--field", "spring"], "--field 'spring' is unknown; allowed: constant, viscous, none"),
    (["flex", "--resistance", "-1"], "must be >= 0"),
    (["flex", "--cocontraction", "100"], "must be < 100"),
    (["flex", "--feedback", "maybe"], "must be on or off"),
    (["flex", "--trials", "-2"], "must be a positive integer"),
    (["sweep", "--speeds", ""], "not a comma-separated list"),
    (["sweep", "--speeds", "5,,10"], "not a comma-separated list"),
    (["sweep", "--speeds", "5,-1"], "must be > 0"),
    (["sweep", "--resistances", "0,x"], "is not a number"),
    (["replay", "missing.json"], "does not exist"),
    (["replay", "bad.toml"], "is not a neuroelbow result JSON"),
    (["replay", "result.json"], "has no scenario/inputs/params"),
    (["view", "missing.rrd"], "does not exist"),
    (["view", "notrrd.rrd"], "is not a rerun recording"),
    (["view", "."], "is not a file"),
    (["params", "--params", "unknown.toml"], "unknown parameter muscle.tau_ac"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
]


def _workdir(tmp):
    from neuroelbow.plant import default_mjcf_path

    for name, text in FILES.items():
        if text is None:
            text = default_mjcf_path().read_text().replace('name="flexor"', 'name="biceps"')
        (tmp / name).write_text(text)
    return tmp


def run_case(args, cwd):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    cwd = _workdir(tmp_path_factory.mktemp("errors"))
    return [(args, needle, run_case(args, cwd)) for args, needle in CASES]


def test_every_bad_input_is_one_clear_line_with_exit_2(outcomes):
    for args, needle, p in outcomes:
        msg = p.stderr.strip()
        assert p.returncode == 2, (args, p.returncode, p.stderr[-500:])
        assert "Traceback" not in p.stderr, args
        assert len(msg.splitlines()) == 1, (args, msg)
        assert msg.startswith("neuroelbow: error:"), (args, msg)
        assert needle in msg, (args, msg)


def table(outcomes) -> str:
    rows = ["| command | message (stderr, exit status 2) |", "|---|---|"]
    for args, _, p in outcomes:
        cmd = "neuroelbow " + " ".join(a if a and " " not in a else repr(a) for a in args)
        msg = p.stderr.strip().removeprefix("neuroelbow: error: ")
        rows.append(f"| `{cmd}` | {msg.replace('|', '/')} |")
    return "\n".join(rows)


def test_readme_table_is_current(outcomes):
    text = (ROOT / "README.md").read_text()
    block = text.split(START)[1].split(END)[0].strip()
    assert block == table(outcomes), "README errors table is stale: run `python tests/test_errors.py`"


if __name__ == "__main__":  # regenerate the README table
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        cwd = _workdir(Path(d))
        res = [(a, n, run_case(a, cwd)) for a, n in CASES]
    readme = ROOT / "README.md"
    text = readme.read_text()
    new = f"{START}\n{table(res)}\n{END}"
    text = re.sub(re.escape(START) + ".*?" + re.escape(END), new, text, flags=re.S) if START in text \
        else text + f"\n## Errors\n\nEvery bad input ends in one line and exit status 2 (`tests/test_errors.py` " \
                    f"runs them all and keeps this table current):\n\n{new}\n"
    readme.write_text(text)
    print(f"wrote {len(res)} rows into {readme}")
