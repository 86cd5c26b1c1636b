"""The feed-forward learned as a batch (neuroelbow.feedforward.learn_plan / learn_plans,
movement.learn_feedforwards): the internal model's runs of every co-contraction level
of a plan, and of every plan learned together, advance in one compiled call over the
cores per round (kernels.run_muscles_along_many).  Only the scheduling changes, so
the plans must equal the sequential learning (batch=False: each run in its own call,
one plan after another) bit for bit.

Kept short: two short plans and three co-contraction levels (FF_CC_LEVELS, read when
a plan is learned), on a plant of this module's own, so no plan of fewer levels
stays in the session's plant store."""

import numpy as np
import pytest

from neuroelbow import feedforward as ff
from neuroelbow import kernels as K
from neuroelbow import movement as mv
from neuroelbow.flexion_inputs import plan_job
from neuroelbow.params import ModelParams
from neuroelbow.plant import Plant

# two short plans (different speeds, so different lengths and torques), one field
PLANS = (mv.FlexionPlan(speed_deg_s=20.0, amplitude_deg=10.0, start_deg=50.0),
         mv.FlexionPlan(speed_deg_s=10.0, amplitude_deg=6.0, start_deg=60.0))
FIELD = mv.Field("load", 0.5)
LEVELS = 3


@pytest.fixture(scope="module")
def setup():
    params = ModelParams()
    return params, Plant.load(params.plant)


@pytest.fixture
def few_levels(monkeypatch):
    monkeypatch.setattr(ff, "FF_CC_LEVELS", LEVELS)


def job(params, plant, plan, field=FIELD):
    return plan_job(params, plant, plan, field)


@pytest.fixture(scope="module")
def sequential(setup):
    """Each plan learned alone, one run per call (batch=False), with LEVELS levels."""
    params, plant = setup
    with pytest.MonkeyPatch.context() as m:
        m.setattr(ff, "FF_CC_LEVELS", LEVELS)
        return ff.learn_plans([job(params, plant, p) for p in PLANS], batch=False)


@pytest.fixture
def calls(monkeypatch):
    """The runs in each call of the batch kernel: [(runs, their lengths)], but for the
    calls that record the plans' passive runs (their lengths in calls.passive)."""
    seen = Calls()
    real = K.run_muscles_along_many

    def counting(dt, e, lmtc, vmtc, runs, *rest):
        lens = sorted(int(n) for n in runs[:, 2])
        if np.all(runs[:, 4] == K.PASSIVE_RECORD):
            seen.passive.append(lens)
        else:
            # every run follows its plan's passive run where it can, the damping runs too
            assert np.all(runs[:, 4] == K.PASSIVE_READ)
            seen.append((runs.shape[0], lens))
        return real(dt, e, lmtc, vmtc, runs, *rest)

    monkeypatch.setattr(K, "run_muscles_along_many", counting)
    return seen


class Calls(list):
    def __init__(self):
        super().__init__()
        self.passive = []


def same(a, b):
    return np.array_equal(a[0], b[0]) and a[1] == b[1]


def test_a_plans_levels_learned_together_equal_the_sequential_learning(setup, sequential, few_levels, calls):
    params, plant = setup
    j = job(params, plant, PLANS[0])
    bat = ff.learn_plan(*j)
    # the nominal level's FF_ITERATIONS runs, then the other levels' runs together
    # (each of their FF_CC_LEVEL_ITERATIONS iterations in one call, the damping run
    # with the first), then each segment's LEVELS candidates
    it, lit = ff.FF_ITERATIONS, ff.FF_CC_LEVEL_ITERATIONS
    assert [n for n, _ in calls[:it + lit]] == [1] * it + [LEVELS] + [LEVELS - 1] * (lit - 1)
    assert {n for n, _ in calls[it + lit:]} == {LEVELS}
    assert calls.passive == [[j[2].size]]  # the plan's passive run, made once
    assert same(bat, sequential[0]) and bat[1]["cocontraction_levels"] == LEVELS
    # the comparison sees a difference: a plan whose torque differs at its last step
    # alone (every level's learning and the schedule's last segment see it) is another
    tau = j[4].copy()
    tau[-1] += 1e-3
    other = ff.learn_plan(*j[:4], tau, *j[5:])
    assert not np.array_equal(other[0], bat[0])


def test_two_plans_learned_together_equal_each_learned_alone(setup, sequential, few_levels, calls):
    params, plant = setup
    jobs = [job(params, plant, p) for p in PLANS]
    bat = ff.learn_plans(jobs)
    # both plans' levels in one call per learning round (runs of both lengths): the
    # nominal levels', then the others'
    n0, n1 = (j[2].size for j in jobs)
    others = sorted((n0,) * (LEVELS - 1) + (n1,) * (LEVELS - 1))
    assert n0 != n1 and sum(lens == sorted((n0, n1)) for _, lens in calls) == ff.FF_ITERATIONS
    assert sum(lens == others for _, lens in calls) == ff.FF_CC_LEVEL_ITERATIONS - 1
    assert sum(lens == sorted(others + [n0, n1]) for _, lens in calls) == 1  # with the damping runs
    assert calls.passive == [sorted((n0, n1))]  # both plans' passive runs, in one call
    assert same(bat[0], sequential[0]) and same(bat[1], sequential[1])


def test_the_levels_start_from_the_nominal_level_s_learned_excitations(setup, few_levels, monkeypatch):
    """The schedule learns its nominal level from the static inverse, then starts every
    other level from it, moved by the static inverse's difference between the levels'
    forces (feedforward.FF_CC_LEVEL_ITERATIONS)."""
    params, plant = setup
    seen = []
    orig = ff.learn_levels

    def learn(*a, **k):
        out = orig(*a, **k)
        seen.append((a[4], k.get("starts"), k.get("iterations", ff.FF_ITERATIONS), out.levels))
        return out

    monkeypatch.setattr(ff, "learn_levels", learn)
    j = job(params, plant, PLANS[0])
    ff.learn_plan(*j, batch=False)
    ((f_nom,), none, it, (e_nom,)), (f_others, starts, lit, _) = seen
    assert none is None and it == ff.FF_ITERATIONS and lit == ff.FF_CC_LEVEL_ITERATIONS and len(f_others) == 2
    model = ff.InternalModel(params, plant, j[2], j[3], plant.dt)
    table, grid, _ = ff.inverse_table(model.params, plant)
    static = lambda f: ff.static_excitation(f, model.lm, table, grid)  # noqa: E731
    for f, e0 in zip(f_others, starts):
        assert np.array_equal(e0, np.clip(e_nom + (static(f) - static(f_nom)), 0.0, 100.0))
    # the levels are the nominal one's co-contraction -+ the span
    assert np.all(f_others[0][:, 1] < f_nom[:, 1]) and np.all(f_others[1][:, 1] > f_nom[:, 1])


def test_learn_feedforwards_leaves_every_plan_learned_for_build_inputs(setup, sequential, few_levels, calls,
                                                                       monkeypatch):
    params, plant = setup
    learned = []
    orig = ff.learn_plan
    monkeypatch.setattr(ff, "learn_plan", lambda *a: learned.append(1) or orig(*a))
    mv.learn_feedforwards([(params, plant, p, FIELD) for p in PLANS] + [(params, plant, PLANS[0], FIELD)])
    assert len(learned) == 2 and max(n for n, _ in calls) == 2 * LEVELS  # once each, together
    for p, s in zip(PLANS, sequential):
        mvi, _, _ = mv.build_inputs(params, plant, p, FIELD)
        assert np.array_equal(mvi.control.plan.e, s[0]) and mvi.feedforward["cocontraction_levels"] == LEVELS
    assert len(learned) == 2  # build_inputs learned nothing


def test_a_sweep_learns_each_plan_once(no_plan_store, monkeypatch):
    """A sweep run as a study reads each condition's feed-forward back from the study's
    own build; it used to learn every plan a second time on the sweep's model to
    report it."""
    import neuroelbow as ne

    learned = []
    orig = ff.learn_plan
    monkeypatch.setattr(ff, "learn_plan", lambda *a: learned.append(1) or orig(*a))
    m = ne.Model({"controller": {"cocontraction_span_pct": 0.0}})  # one co-contraction level: quick to learn
    r = ne.sweep(m, speeds=(20.0,), resistances=(0.0, 0.5), amplitude_deg=70.0, trials=1)
    assert len(learned) == 2  # two plans (the resistance changes the torque), each learned once
    assert [c["feedforward"]["model"] for c in r.run["conditions"]] == ["dynamic", "dynamic"]


@pytest.mark.parametrize("overrides", [{"pool": {"stimulation": "interval"}}, {"pool": {"stimulation": "pulse"}},
                                       {"muscle": {"resting_active_state": "zero"}}],
                         ids=["interval", "pulse", "resting-q-zero"])
def test_runs_along_the_passive_run_equal_the_full_kernel(overrides):
    """The batch's runs take the units not yet recruited along the plan's passive run
    (kernels.muscles_step_tabled) and step only the others: forces and every state
    array must equal the full kernel's (SequentialRuns, kernels.run_muscles_along)
    bit for bit (both stimulation modes, and resting units at q = 0, where gamma's
    sign of zero could show), for fresh runs whose excitation recruits units as it rises, falls
    and rises again, for a run continued from another's state (a unit recruited and
    then derecruited is no longer on the passive run), for a run that also sums its
    muscles' damping, and for each muscle alone (the batch runs a run's two muscles as
    two parts)."""
    from neuroelbow import internal_model as im

    params = ModelParams.from_dict(overrides)
    plant = Plant.load(params.plant)
    n = 1500
    t = np.arange(n) * plant.dt
    theta = np.radians(60.0 + 20.0 * np.clip(t - 0.2, 0.0, 1.0))
    model = im.InternalModel(params, plant, theta, np.gradient(theta, plant.dt), plant.dt)
    ramp = np.stack([2.0 + 30.0 * np.sin(np.pi * t / t[-1]) ** 2, 3.0 + 10.0 * t / t[-1]], axis=1)
    hold = np.full((n, 2), 4.0)
    seq, bat = im.SequentialRuns(), im.BatchRuns()
    a = [im.ModelRun(model, E) for E in (ramp, hold, ramp[::-1].copy())]
    fs, fb = seq.run(a), bat.run(a)
    assert all(np.array_equal(x, y) for x, y in zip(fs, fb))
    # a damping run: its units' force-velocity damping, the units still on the passive
    # run read at its lengths (kernels.tabled_damping), against run_muscles_along_damping
    d = [im.ModelRun(model, ramp, damping=True)]
    (ds,), (db,) = seq.run(d), bat.run(d)
    assert np.array_equal(ds[0], db[0]) and np.array_equal(ds[1], db[1])
    assert np.all(np.isfinite(db[1]))  # a resting unit (q = 0: no force) adds no damping
    assert np.array_equal(db[0], fb[0])
    # continued from a state, from step 500 of the plan: the first run's own state
    # at its step 500, in both (each advances its copy in place)
    k0 = 500
    runs = []
    for _ in range(2):
        mus, st = model.start(ramp[0])
        model.forces(ramp[:k0], (mus, st))
        runs.append((mus, st))
    rest = ramp[k0:][::-1].copy()
    (gs,), (gb,) = seq.run([im.ModelRun(model, rest, runs[0], k0)]), bat.run([im.ModelRun(model, rest, runs[1], k0)])
    assert np.array_equal(gs, gb)
    for x, y in zip(runs[0][1], runs[1][1]):
        assert np.array_equal(x, y)
    # the comparison sees a difference: a run whose excitation differs at one step
    other = ramp.copy()
    other[700, 0] += 1e-6
    assert not np.array_equal(bat.run([im.ModelRun(model, other)])[0], fb[0])
