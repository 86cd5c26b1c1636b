"""Every bad input a user can type: one line naming the value and what is allowed,
exit status 2, no traceback.  The same cases (CASES, in the files _workdir makes) make
the documentation's error catalogue: docsgen/hooks.py runs them through
`neuroelbow.cli.main` in the build's process; test_catalogue_shows_what_the_command_prints
checks that it shows what the command prints."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

FILES = {
    "bad.toml": "[muscle\ntau_act_s = 0.05\n",
    "unknown.toml": "[muscle]\ntau_ac = 0.05\n",
    "range.toml": "[pool]\nisi_cv = 0.9\n",
    "group.toml": "[arm]\nmass = 2\n",
    "bad.xml": "<mujoco><worldbody><body>\n",
    "noflexor.xml": None,  # the packaged MJCF with the flexor renamed (made below)
    "notrrd.rrd": "hello",
    "result.json": '{"scenario": "isometric"}',
    # a sweep the Python API returned, stopped before any condition finished (the command line writes none)
    "emptysweep.json": '{"scenario": "sweep", "inputs": {}, "params": {}, "partial": true, "conditions": []}',
    "one.toml": "[pool]\nn_units = 1\n",
    "sing.toml": "[muscle]\nsigma = 1e-9\nf_ecc = 10\n",
    "st_factor.toml": 'scenario = "flex"\ntrials = 2\nseed = 0\n[factors]\nspeeds = [5]\n',
    "st_speed.toml": 'scenario = "flex"\ntrials = 2\nseed = 0\n[factors]\nspeed_deg_s = [5, -1]\n',
    "st_set.toml": 'scenario = "flex"\ntrials = 2\nseed = 0\n[factors]\nparam_set = ["fast"]\n',
    "st_scen.toml": 'scenario = "walk"\ntrials = 2\nseed = 0\n',
    "st_notrials.toml": 'scenario = "isometric"\nseed = 0\n[factors]\nexcitation = [5]\n',
    "st_ok.toml": 'scenario = "isometric"\ntrials = 1\nseed = 0\nduration_s = 0.2\ndiscard_s = 0.1\n'
                  '[factors]\nexcitation = [5]\n',
    "st_params.toml": 'scenario = "flex"\ntrials = 2\nseed = 0\n[params]\npool = { isi_cv = 0.9 }\n',
    "cvmodel.toml": '[pool]\nisi_cv_model = "poisson"\n',
    # made below: a read-only result, a device, a copy of the MJCF and broken variants of
    # it, and recorded results with edited inputs
    "keep.json": None, "arm.xml": None, "gear0.xml": None, "gearsign.xml": None, "slide.xml": None,
    "range.xml": None, "run.json": None, "dur.json": None, "noseed.json": None, "exc500.json": None,
}
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0

I = ["isometric", "--excitation", "5"]
# a case whose error can only show after some of the run (the calibration's own runs):
# its progress lines may precede the one error line; every other case is refused
# before anything runs, so the error is all it prints
MIDRUN = "midrun"
CASES = [
    (["isometric"], "give exactly one of --excitation or --target-mvc"),
    (["isometric", "--excitation", "5", "--target-mvc", "5"], "give exactly one"),
    (["isometric", "--excitation", "5,,x"], "not a comma-separated list"),
    (["isometric", "--excitation", ""], "not a comma-separated list"),
    (["isometric", "--excitation", "5,x"], "is not a number"),
    (["isometric", "--excitation", "-1"], "must be in [0, 100]"),
    (["isometric", "--excitation", "101"], "must be in [0, 100]"),
    (["isometric", "--excitation", "nan"], "not a finite number"),
    (["isometric", "--target-mvc", "0"], "must be in (0, 100)"),
    (["isometric", "--target-mvc", "100"], "must be in (0, 100)"),
    (I + ["--trials", "0"], "must be a positive integer"),
    (I + ["--trials", "2.5"], "is not an integer"),
    (I + ["--duration", "0"], "must be > 0"),
    (I + ["--duration", "-1"], "must be > 0"),
    (I + ["--discard", "3"], "must be less than the duration"),
    (I + ["--discard", "-0.5"], "must be >= 0"),
    (I + ["--seed", "abc"], "'abc' is not an integer"),
    (I + ["--seed", "-3"], "must be an integer in 0..2**63 - 1"),
    (I + ["--json", "nodir/out.json"], "does not exist"),
    (I + ["--plot", "nodir/fig.png"], "does not exist"),
    (I + ["--json", "."], "is a directory"),
    (I + ["--params", "missing.toml"], "file does not exist"),
    (I + ["--params", "bad.toml"], "not valid TOML"),
    (I + ["--params", "unknown.toml"], "unknown parameter muscle.tau_ac"),
    (I + ["--params", "range.toml"], "isi_cv=0.9 must be in [0, 0.5]"),
    (I + ["--params", "group.toml"], "unknown parameter group 'arm'"),
    (I + ["--params", "no-such-set"], "nor is it a shipped parameter set"),
    (I + ["--params", "cvmodel.toml"], "must be one of constant, moritz2005"),
    (I + ["--cv-method", "hourly"], "invalid choice: 'hourly'"),
    (I + ["--duration", "1", "--discard", "0.5", "--cv-method", "segments"], "needs at least one 1-s segment"),
    (I + ["--compare", "paper"], "must name two or more distinct parameter sets"),
    (I + ["--compare", "paper,no-such-set"], "nor is it a shipped parameter set"),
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
    (["flex", "--speed", "10", "--amplitude", "30"], "shorter than the 3 s CV window; it needs amplitude >= 35 deg"),
    (["flex", "--field", "spring"], "invalid choice: 'spring'"),
    (["flex", "--resistance", "-1"], "must be >= 0"),
    (["flex", "--cocontraction", "100"], "must be in [0, 100)"),
    (["flex", "--feedback", "maybe"], "must be on or off"),
    (["flex", "--trials", "-2"], "must be a positive integer"),
    (["sweep", "--speeds", ""], "not a comma-separated list"),
    (["sweep", "--speeds", "5,,10"], "not a comma-separated list"),
    (["sweep", "--speeds", "5,-1"], "must be > 0"),
    (["sweep", "--resistances", "0,x"], "is not a number"),
    (["sweep", "--speeds", "5,5"], "--speeds 5 is given twice"),  # it ran the condition twice, "~-1 s left"
    (["sweep", "--resistances", "0,1,0"], "--resistances 0 is given twice"),
    (["study", "missing.toml", "--out", "o"], "file does not exist"),
    (["study", "bad.toml", "--out", "o"], "not valid TOML"),
    (["study", "st_factor.toml", "--out", "o"], "unknown factor(s) speeds"),
    (["study", "st_speed.toml", "--out", "o"], "speed_deg_s=-1.0 must be > 0"),
    (["study", "st_set.toml", "--out", "o"], "param_set 'fast' is not defined"),
    (["study", "st_scen.toml", "--out", "o"], "scenario='walk' must be one of flex, isometric"),
    (["study", "st_notrials.toml", "--out", "o"], "trials is missing"),
    (["study", "st_params.toml", "--out", "o"], "isi_cv=0.9 must be in [0, 0.5]"),
    (["study", "st_scen.toml"], "the following arguments are required: --out"),
    (["study", "st_ok.toml", "--out", "o", "--scheduler", "local:0"], "must be local:N with N >= 1"),
    (["study", "st_ok.toml", "--out", "o", "--resume"], "holds no study.json of a study to resume"),
    (["study", "st_ok.toml", "--out", "o", "--chunk-trials", "0"], "must be a positive integer"),
    (["replay", "missing.json"], "does not exist"),
    (["replay", "bad.toml"], "is not a neuroelbow result JSON"),
    (["replay", "result.json"], "has no scenario/inputs/params"),
    (["replay", "emptysweep.json"], "is a partial sweep that holds no finished condition"),
    (["view", "missing.rrd"], "does not exist"),
    (["view", "notrrd.rrd"], "is not a rerun recording"),
    (["view", "."], "is not a file"),
    (["params", "--params", "unknown.toml"], "unknown parameter muscle.tau_ac"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    # outputs that would destroy data, refused before the run
    (I + ["--json", "keep.json"], "is read-only; refusing to replace it"),
    (I + ["--json", "r.json", "--plot", "r.json"], "are the same file"),
    (I + ["--mjcf", "arm.xml", "--json", "arm.xml"], "refusing to overwrite an input"),
    (["replay", "run.json", "--json", "run.json"], "refusing to overwrite an input"),
    (I + ["--json", "/proc/out.json"], "cannot create a file in directory '/proc'"),
    # impossible runs
    (I + ["--duration", "3", "--discard", "2.9996"], "at least 2 must be kept"),
    (I + ["--duration", "1e9"], "of memory"),
    (I + ["--trials", "100000"], "of memory"),
    (["flex", "--speed", "1e-6"], "of memory"),
    # an option that only shapes another one, given without it (it would do nothing)
    (I + ["--baseline", "zeroed"], "--baseline zeroed chooses the CV --plot draws: give --plot PATH too"),
    (["sweep", "--speeds", "5", "--resistances", "0", "--rrd-condition", "5,0"],
     "--rrd-condition chooses the condition --rrd or --spawn records"),
    # a resistance with no field: recorded, and acting on nothing
    (["flex", "--field", "none", "--resistance", "1"], "--resistance 1 is a level of no field"),
    (["sweep", "--field", "none", "--speeds", "5", "--resistances", "0,1"], "--resistances 1 is a level of no field"),
    # a recording of no trial (--trial -1: the API's "none"), refused before the run
    (I + ["--trial", "-1", "--rrd", "x.rrd"], "--trial -1 records no trial, and --rrd records one"),
    (["flex", "--trials", "2", "--trial", "-1", "--rrd", "x.rrd"], "--trial -1 records no trial"),
    (["isometric", "--target-mvc", "0.01"], "lies below the resting force"),
    (["flex", "--resistance", "100"], "needs more flexor torque than the muscle delivers"),
    (I + ["--mjcf", "gear0.xml"], "has gear 0"),
    (I + ["--mjcf", "."], "--mjcf '.' is a directory, not an MJCF file"),
    (I + ["--json", "arm.xml/x.json"], "--json 'arm.xml/x.json': 'arm.xml' is a file, not a directory"),
    (I + ["--mjcf", "gearsign.xml"], "must be positive (it flexes)"),
    (I + ["--mjcf", "slide.xml"], "it must be a hinge"),
    (I + ["--mjcf", "range.xml"], "must lie within 0..180 deg"),
    (["isometric", "--target-mvc", "5", "--params", "one.toml", "--trials", "2", "--duration", "1",
      "--discard", "0.5"], "did not converge", MIDRUN),
    (I + ["--params", "sing.toml"], "f_ecc=10.0 must be in (1, 3]"),
    (I + ["--spawn"], "needs a display"),
    # replay validates what it replays like a new run
    (["replay", "dur.json"], "of memory"),
    (["replay", "noseed.json"], "lack seed"),
    (["replay", "exc500.json"], "excitation=500.0 must be in [0, 100]"),
]
if IS_ROOT:  # mknod needs root: a device standing where an output should go
    CASES.append((I + ["--json", "full"], "exists and is not a regular file"))


def _workdir(tmp):
    import json
    import stat

    import neuroelbow as ne
    from neuroelbow.plant import default_mjcf_path

    xml = default_mjcf_path().read_text()
    made = {
        "noflexor.xml": xml.replace('name="flexor"', 'name="biceps"'),
        "arm.xml": xml,
        "gear0.xml": xml.replace('name="flexor" joint="elbow" gear="0.04"', 'name="flexor" joint="elbow" gear="0"'),
        "gearsign.xml": xml.replace('name="flexor" joint="elbow" gear="0.04"',
                                    'name="flexor" joint="elbow" gear="-0.04"'),
        "slide.xml": xml.replace('type="hinge"', 'type="slide"'),
        "range.xml": xml.replace('range="0 2.5307274"', 'range="0 4"'),
        "keep.json": "{}\n",
    }
    for old, new in (("gear0.xml", 'gear="0"'), ("gearsign.xml", 'gear="-0.04"'), ("slide.xml", 'type="slide"'),
                     ("range.xml", 'range="0 4"')):
        assert new in made[old], old  # the packaged MJCF still has what these edits replace
    run = ne.isometric(excitation=[5.0], trials=1, duration_s=0.05, discard_s=0.0).run
    made["run.json"] = json.dumps(run)
    for name, key, value in (("dur.json", "duration_s", 1e9), ("noseed.json", "seed", None),
                             ("exc500.json", "excitation", [500.0])):
        d = json.loads(made["run.json"])
        if value is None:
            del d["inputs"][key]
        else:
            d["inputs"][key] = value
        made[name] = json.dumps(d)
    for name, text in FILES.items():
        (tmp / name).write_text(text if text is not None else made[name])
    (tmp / "keep.json").chmod(0o444)
    if IS_ROOT:
        os.mknod(tmp / "full", 0o666 | stat.S_IFCHR, os.makedev(1, 7))  # a copy of /dev/full
    return tmp


def run_case(args, cwd):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):  # as on a server or in CI
        env.pop(v, None)
    return subprocess.run([sys.executable, "-m", "neuroelbow.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


class _Outcome:
    def __init__(self, returncode, stderr):
        self.returncode, self.stderr = returncode, stderr


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return _workdir(tmp_path_factory.mktemp("errors"))


@pytest.fixture(scope="module")
def outcomes(workdir):
    """Every case through neuroelbow.cli.main in this process (the documentation's
    catalogue runs them so too, docsgen.run_cli); test_catalogue_shows_what_the_command_prints
    checks on a sample of them that a `neuroelbow` process prints the same."""
    hooks = _docsgen()
    return [(c[0], c[1], len(c) > 2, _Outcome(*hooks.run_cli(c[0], workdir))) for c in CASES]


def test_every_bad_input_is_one_clear_line_with_exit_2(outcomes):
    bad = []
    for args, needle, midrun, p in outcomes:
        lines = p.stderr.strip().splitlines()
        msg = lines[-1] if lines else ""
        errors = [ln for ln in lines if ln.startswith("neuroelbow: error:")]
        ok = (p.returncode == 2 and "Traceback" not in p.stderr and errors == [msg] and needle in msg
              and (midrun or len(lines) == 1))
        if not ok:
            bad.append((args, needle, p.returncode, p.stderr[-400:]))
    assert not bad, "\n".join(map(repr, bad))


def _docsgen():
    import importlib.util

    spec = importlib.util.spec_from_file_location("docsgen_hooks", ROOT / "docsgen" / "hooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# the cases also run as `neuroelbow` processes: every SAMPLE-th, the first of each
# subcommand, and every one that shows its error mid-run (a fresh process each, two at
# a time: ~0.7 s apiece)
SAMPLE = 8


@pytest.mark.slow
def test_catalogue_shows_what_the_command_prints(outcomes, workdir):
    """The in-process run (cli.main: this module's cases and the documentation's
    catalogue) is what a user sees: on a sample of the cases (every subcommand among
    them), a `neuroelbow` process exits with the same status and prints the same line."""
    from concurrent.futures import ThreadPoolExecutor

    hooks = _docsgen()
    first = {}
    for i, c in enumerate(CASES):
        first.setdefault(c[0][0] if c[0] else "", i)
    picked = sorted({i for i, c in enumerate(CASES) if i % SAMPLE == 0 or len(c) > 2} | set(first.values()))
    with ThreadPoolExecutor(max_workers=2) as ex:
        procs = list(ex.map(lambda i: run_case(CASES[i][0], workdir), picked))
    for i, p in zip(picked, procs):
        _, _, _, q = outcomes[i]
        assert (q.returncode, hooks.message(q.stderr)) == (p.returncode, hooks.message(p.stderr)), \
            hooks.command_line(CASES[i][0])
        assert "Traceback" not in p.stderr


def test_a_message_says_each_thing_once(workdir, monkeypatch, capsys):
    """A lone bad number is named once ('abc' is not a number, not "'abc': 'abc' ..."),
    and an output that is an input says which input it is."""
    from neuroelbow.cli import main

    monkeypatch.chdir(workdir)
    for args in (["isometric", "--excitation", "abc"], ["isometric", "--excitation", "5,abc"]):
        with pytest.raises(SystemExit) as ex:  # argparse's usage error
            main(args)
        assert ex.value.code == 2
    first, second = capsys.readouterr().err.splitlines()
    assert "'abc' is not a number" in first and first.count("'abc'") == 1, first
    assert "'5,abc': 'abc' is not a number" in second
    assert main(["replay", "run.json", "--json", "run.json"]) == 2
    assert "--json 'run.json' is an input (" in capsys.readouterr().err


# --- the feed-forward's learning counted in the up-front memory check -------------------------
# 40 deg at 0.001 deg/s: a 40 000 s plan, 40 M steps.  Its 2 trials' time series (~11 GB)
# fit in the 16 GB "available" below; the learning of its dynamic feed-forward (9
# co-contraction levels side by side, ~1 kB per plan step: ~50 GB) does not.  Before
# the fix the check passed and the learning died of a MemoryError (or the OOM killer).
SLOW = ["flex", "--speed", "0.001", "--trials", "2"]
FAKE_AVAILABLE = 16 * 10 ** 9


def _nothing_allocated(monkeypatch):
    """The plan is neither sampled nor learned: the refusal comes before either."""
    from neuroelbow import feedforward
    from neuroelbow.flexion_plan import FlexionPlan

    def boom(*a, **k):
        raise AssertionError("the plan was sampled or learned before the memory check refused it")

    monkeypatch.setattr(FlexionPlan, "sample", boom)
    monkeypatch.setattr(feedforward, "learn_plan", boom)


def test_a_flexion_whose_feedforward_learning_would_not_fit_is_refused_up_front(monkeypatch, capsys):
    from neuroelbow import cli, engine

    monkeypatch.setattr(engine, "available_memory_bytes", lambda: FAKE_AVAILABLE)
    _nothing_allocated(monkeypatch)
    assert cli.main(SLOW) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("neuroelbow: error: "), lines
    msg = lines[0]
    assert "feed-forward's learning" in msg and "of memory" in msg and "16 GB available" in msg, msg
    assert "faster speed" in msg and 'controller.feedforward = "static"' in msg, msg


def test_the_learning_is_counted_only_where_a_dynamic_feedforward_is_learned(monkeypatch):
    """The same plan with the static feed-forward (nothing learned) fits the same
    memory; so does the default flexion with its dynamic one."""
    import neuroelbow as ne
    from neuroelbow import engine
    from neuroelbow.movement import Field, FlexionPlan, check_condition

    monkeypatch.setattr(engine, "available_memory_bytes", lambda: FAKE_AVAILABLE)
    _nothing_allocated(monkeypatch)
    static = ne.Model({"controller": {"feedforward": "static"}})
    check_condition(static.params, static.plant, FlexionPlan(speed_deg_s=0.001), Field(), 2)
    dynamic = ne.Model()
    check_condition(dynamic.params, dynamic.plant, FlexionPlan(), Field(), 10)
    with pytest.raises(ne.ResourceError, match="feed-forward's learning"):
        check_condition(dynamic.params, dynamic.plant, FlexionPlan(speed_deg_s=0.001), Field(), 2)


def test_a_flexion_that_fits_with_its_learning_still_runs(monkeypatch):
    import neuroelbow as ne
    from neuroelbow import engine

    monkeypatch.setattr(engine, "available_memory_bytes", lambda: FAKE_AVAILABLE)
    r = ne.flexion(speed_deg_s=20, amplitude_deg=70, trials=1)
    assert r.run["feedforward"]["model"] == "dynamic" and r.run["results"]["mean_speed_deg_s"]["mean"] > 0


def test_the_estimate_s_learning_term_grows_with_the_plan_s_steps():
    import neuroelbow as ne
    from neuroelbow import engine, feedforward

    m = ne.Model()
    dt, U = m.plant.dt, m.params.pool.n_units
    learn = [feedforward.learning_bytes(m.params, n, dt) for n in (10 ** 6, 2 * 10 ** 6, 4 * 10 ** 6)]
    assert 0 < learn[0] < learn[1] < learn[2]
    # linear in the steps, ~3 kB per step (9 levels and the plan's passive run, 1.9 kB
    # of it; measured ~3.0 kB: feedforward.FF_LEARN_BYTES_PER_STEP)
    assert learn[2] - learn[1] == pytest.approx(2 * (learn[1] - learn[0]), rel=1e-6)
    assert 3000 <= (learn[1] - learn[0]) / 10 ** 6 <= 4000
    # one trial of a long plan: the learning dominates the estimate, and it grows with the steps
    est = [engine.estimate_run_bytes(1, n, U, plan=True, learn_bytes=b)
           for n, b in zip((10 ** 6, 2 * 10 ** 6), learn[:2])]
    assert est == learn[:2] and est[0] > engine.estimate_run_bytes(1, 10 ** 6, U, plan=True)
    # many trials: the time series dominate, and the estimate is what it was without the learning
    assert engine.estimate_run_bytes(100, 10 ** 6, U, plan=True, learn_bytes=learn[0]) == \
        engine.estimate_run_bytes(100, 10 ** 6, U, plan=True)
    static = ne.Model({"controller": {"feedforward": "static"}})
    assert feedforward.learning_bytes(static.params, 10 ** 6, dt) == 0


def test_a_dangling_symlink_output_says_where_it_leads(tmp_path, monkeypatch, capsys):
    from neuroelbow.cli import main

    monkeypatch.chdir(tmp_path)
    os.symlink("nothere/x.json", "dangling.json")
    assert main(["isometric", "--excitation", "5", "--json", "dangling.json"]) == 2
    assert capsys.readouterr().err.strip() == ("neuroelbow: error: --json 'dangling.json' is a symlink to "
                                               "'nothere/x.json', whose directory does not exist")
