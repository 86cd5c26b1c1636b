"""The controller's internal model (docs/model.md#feed-forward): the noise-free
muscles along a plan, every unit stimulated at its noise-free mean rate, and the
runs the feed-forward's learning makes of it, one by one (SequentialRuns) or as a
batch (BatchRuns: each round's runs of every level and plan of a learner in one
compiled call over the cores, kernels.run_muscles_along_many; each run keeps its own
arithmetic, so the batch's results are the sequential runs' bit for bit)."""

from __future__ import annotations

import dataclasses
import math
import threading
from typing import NamedTuple

import numpy as np

from . import engine
from . import kernels as K
from .params import ModelParams

def noise_free(params: ModelParams) -> ModelParams:
    """params without the noise sources the internal model and the impedance probe
    leave out: ISI noise and the common synaptic input."""
    return dataclasses.replace(params, pool=dataclasses.replace(params.pool, isi_cv=0.0, common_input_sd=0.0))


def lmtc_along(params, plant, theta):
    """(..., 2): the flexor's and extensor's musculotendon lengths (m) at joint angles
    theta (rad): the flexor shortens with flexion, the extensor lengthens."""
    r_f, r_e = plant.moment_arms_m
    d = np.asarray(theta, float) - math.radians(params.plant.theta_ref_deg)
    lref = params.muscle.l_mtc_ref_m
    return np.stack([lref - r_f * d, lref + r_e * d], axis=-1)


def muscle_forces(plant, tau, cc):
    """(..., 2): the flexor's and extensor's forces (N) for the joint torque tau (N m)
    above the co-contraction cc (N, scalar or like tau): the agonist carries it."""
    r_f, r_e = plant.moment_arms_m
    cc = np.broadcast_to(cc, np.shape(tau))
    return np.stack([cc + np.maximum(tau, 0.0) / r_f, cc + np.maximum(-tau, 0.0) / r_e], axis=-1)


class InternalModel:
    """The controller's internal model along a plan: the noise-free muscles (no ISI
    noise, no common input), every unit stimulated at its noise-free mean rate (rate
    mode), their CE and tendon moving with the planned l_mtc (m) and its rate (m/s)."""

    def __init__(self, params, plant, theta, w, dt):
        self.params = noise_free(params)
        self.dt = dt
        self.constants = engine.plant_constants(self.params, plant, static=True)  # noise-free: no filter
        r_f, r_e = plant.moment_arms_m
        self.lm = np.ascontiguousarray(lmtc_along(self.params, plant, theta))
        self.vm = np.ascontiguousarray(np.stack([-r_f * w, r_e * w], axis=1))
        # the runs that may share one compiled call: the same muscle constants and step
        self.group = (self.params.muscle, self.params.pool, float(dt))
        # the plan's passive run (every excitation 0), where the batch keeps it:
        # (lengths, forces, first row) in _passive_tables' tables
        self._passive = None
        # the last concatenation of this and other models' plans for a batch (_plans_of)
        self._plans = None
        self._mus = None  # muscle_in()'s constants

    def muscle_in(self, n: int = 1):
        """The MuscleIn of n runs of this model (rate mode, no random keys): start_many's."""
        if self._mus is None:
            rte, fmax, kse, mp = self.constants
            self._mus = K.conform(K.MuscleIn(rte=rte, fmax=fmax, kse=kse, keys=np.zeros((1, 2, rte.shape[1]), np.uint64),
                                             mp=mp, isi_cv=np.zeros(2), rate_mode=np.ones(2, np.uint8)))
        return self._mus._replace(keys=np.zeros((n, 2, self._mus.rte.shape[1]), np.uint64))

    def start(self, e0):
        """A fresh state in equilibrium at excitations e0 (2,) and the plan's first length."""
        return self.start_many(np.asarray(e0, float)[None, :], self.lm[:1])

    def start_many(self, e0, lm0):
        """(MuscleIn, UnitState) of len(e0) fresh runs, run r in equilibrium at
        excitations e0[r] and lengths lm0[r] (each row as start() makes it alone:
        engine.build_state works unit by unit)."""
        mus = self.muscle_in(e0.shape[0])  # rate mode draws nothing: zero keys
        st, _, _ = engine.build_state(self.params, mus.keys, e0, lm0, constants=self.constants)
        return mus, st

    def forces(self, E, run=None, k0=0):
        """(len(E), 2) forces (N) with excitations E (len(E), 2) from step k0 on, from
        run = (mus, st) (a fresh start at E[0] if None; the state advances in place)."""
        mus, st = run if run is not None else self.start(E[0])
        k1 = k0 + E.shape[0]
        F = np.empty((E.shape[0], 2))
        K.run_muscles_along(self.dt, np.ascontiguousarray(E), np.ascontiguousarray(self.lm[k0:k1]),
                            np.ascontiguousarray(self.vm[k0:k1]), mus, st, F)
        return F

    def damping_run(self, E):
        """(forces, damping), each (len(E), 2), of a fresh run with excitations E: each
        muscle's force-velocity damping (N s/m) at each step
        (kernels.run_muscles_along_damping)."""
        mus, st = self.start(E[0])
        F, D = np.empty((E.shape[0], 2)), np.empty((E.shape[0], 2))
        K.run_muscles_along_damping(self.dt, np.ascontiguousarray(E), self.lm, self.vm, mus, st, F, D)
        return F, D

    def muscle_damping(self, plant, E):
        """(len(E),) the muscles' share of the joint's damping (N m s/rad) along a
        fresh run with excitations E: r_f^2 and r_e^2 times each muscle's
        force-velocity damping at each step (kernels.run_muscles_along_damping)."""
        return joint_damping(plant, self.damping_run(E)[1])


def joint_damping(plant, D):
    r = np.asarray(plant.moment_arms_m, float)
    return D @ (r * r)


class ModelRun(NamedTuple):
    """One run of an internal model: excitations E (n, 2) from step k0 of its plan,
    from run = (MuscleIn, UnitState) (advanced in place) or, if None, from a fresh
    start at E[0]; damping: also each muscle's force-velocity damping (a fresh run
    from step 0).  fork: run is left as it is, and the result is (forces, the run
    advanced: a new (MuscleIn, UnitState)) -- the co-contraction schedule's
    candidates, which all start from one state."""

    model: InternalModel
    E: np.ndarray
    run: tuple | None = None
    k0: int = 0
    damping: bool = False
    fork: bool = False


def _run_one(req):
    if req.damping:
        return req.model.damping_run(req.E)
    if req.fork:
        run = req.model.start(req.E[0]) if req.run is None else (
            req.run[0], type(req.run[1])(*(a.copy() for a in req.run[1])))
        return req.model.forces(req.E, run, req.k0), run
    return req.model.forces(req.E, req.run, req.k0)


class SequentialRuns:
    """The internal model's runs one at a time, each in its own compiled call (the
    sequential learning: learn_plan(..., batch=False))."""

    def run(self, reqs):
        """[forces (n, 2)] (with damping, (forces, damping)) of each request, in order."""
        return [_run_one(q) for q in reqs]

    def leave(self):
        pass


class BatchRuns:
    """The internal model's runs of every learner taking part (a plan's levels, the
    plans of learn_plans, each plan in its own thread), gathered into one compiled
    call over the cores (kernels.run_muscles_along_many): run() blocks until every
    live learner has handed in its runs (or left), the last one in runs them all.
    Each run's arithmetic is the one it has alone (the same kernel code, its own
    state row): only the scheduling changes, so the results are those of
    SequentialRuns bit for bit."""

    def __init__(self, learners: int = 1):
        self._cv = threading.Condition()
        self._live = learners
        self._pending: dict = {}
        self._done: dict = {}

    def run(self, reqs):
        ticket = object()
        with self._cv:
            self._pending[ticket] = list(reqs)
            batch = self._take()
        if batch is not None:
            self._execute(batch)
        with self._cv:
            while ticket not in self._done:
                self._cv.wait()
            out = self._done.pop(ticket)
        if isinstance(out, BaseException):
            raise out
        return out

    def leave(self):
        """A learner is done (or failed): the others no longer wait for it."""
        with self._cv:
            self._live -= 1
            batch = self._take()
        if batch is not None:
            self._execute(batch)

    def _take(self):
        if self._pending and len(self._pending) >= self._live:
            batch, self._pending = self._pending, {}
            return batch
        return None

    def _execute(self, batch):
        try:
            flat = [q for reqs in batch.values() for q in reqs]
            res = _run_batch(flat)
            out, i = {}, 0
            for t, reqs in batch.items():
                out[t], i = res[i:i + len(reqs)], i + len(reqs)
        except BaseException as e:  # every learner of the round sees the failure
            out = {t: e for t in batch}
        with self._cv:
            self._done.update(out)
            self._cv.notify_all()


_STATE_ROWS = ("g", "l", "n", "tn", "c", "out_f", "out_q", "out_s", "out_j")


def _run_batch(reqs):
    """_run_one of every request, the requests of one muscle group (the same
    constants and step) in one call of kernels.run_muscles_along_many."""
    out = [None] * len(reqs)
    groups: dict = {}
    for i, q in enumerate(reqs):
        groups.setdefault(q.model.group, []).append(i)
    for idx in groups.values():
        for i, r in zip(idx, _run_group([reqs[i] for i in idx])):
            out[i] = r
    return out


def _run_group(reqs):
    model0 = reqs[0].model
    n = len(reqs)
    # the plans' lengths and rates, each model's once (the same models' concatenation
    # is kept for the next rounds: a learning's rounds hand in runs of the same plans)
    lm, vm, rows = _plans_of([q.model for q in reqs])
    # the passive runs of the models, in one pair of tables
    p_l, p_f, p_row = _passive_tables([q.model for q in reqs])
    # the runs' states: fresh ones in equilibrium (one build for all), the others copied
    # in (the runs that start from one state, a schedule's candidates, at once)
    fresh = [r for r, q in enumerate(reqs) if q.run is None]
    sources: dict = {}
    for r, q in enumerate(reqs):
        if q.run is not None:
            sources.setdefault(id(q.run[1]), (q.run[1], []))[1].append(r)
    mus = model0.muscle_in(n)
    U = mus.rte.shape[1]
    st0 = model0.start_many(np.array([reqs[r].E[0] for r in fresh]),
                            np.array([reqs[r].model.lm[0] for r in fresh]))[1] if fresh else None
    like = st0 if st0 is not None else next(iter(sources.values()))[0]
    st = K.UnitState(*(np.empty((n, 2, U), getattr(like, f).dtype) for f in _STATE_ROWS), ci=np.zeros((n, 2, 2)))
    for f in _STATE_ROWS:
        a = getattr(st, f)
        if fresh:
            a[fresh] = getattr(st0, f)
        for src, idx in sources.values():
            a[idx] = getattr(src, f)[0]
    lens = [q.E.shape[0] for q in reqs]
    e_off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    d_lens = [q.E.shape[0] if q.damping else 0 for q in reqs]
    d_off = np.concatenate([[0], np.cumsum(d_lens)]).astype(np.int64)
    runs = np.array([[e_off[r], rows[id(q.model)] + q.k0, lens[r], d_off[r] if q.damping else -1, PASSIVE_READ,
                      p_row[id(q.model)] + q.k0] for r, q in enumerate(reqs)], dtype=np.int64)
    E = np.ascontiguousarray(np.concatenate([q.E for q in reqs]), float)
    F = np.empty((2, E.shape[0]))
    D = np.empty((2, int(d_off[-1])))
    K.run_muscles_along_many(model0.dt, E, lm, vm, runs, mus, st, F, D, p_l, p_f, _smin(mus))
    F, D = np.ascontiguousarray(F.T), np.ascontiguousarray(D.T)
    # a continued run's state advances in place, as forces() advances it; a fork's is
    # its rows of this batch's state (views: the batch's arrays are this call's own)
    advanced = [r for r, q in enumerate(reqs) if q.run is not None and not q.fork]
    for f in _STATE_ROWS:
        a = getattr(st, f)
        for r in advanced:
            getattr(reqs[r].run[1], f)[0] = a[r]
    out = []
    for r, q in enumerate(reqs):
        Fr = F[e_off[r]:e_off[r + 1]]
        if q.damping:
            out.append((Fr, D[d_off[r]:d_off[r + 1]]))
        elif q.fork:
            row = K.UnitState(*(getattr(st, f)[r:r + 1] for f in _STATE_ROWS), ci=st.ci[r:r + 1])
            out.append((Fr, (model0.muscle_in(1) if q.run is None else q.run[0], row)))
        else:
            out.append(Fr)
    return out


def _plans_of(models):
    """(lm, vm, {id(model): first row}): the lengths and rates of models' plans (each
    model's once, in order of first appearance) concatenated; the last concatenation
    is kept on the first model, with the models (so their ids stay theirs), and
    returned again for the same models."""
    seen = {}
    for m in models:
        seen.setdefault(id(m), m)
    key = tuple(seen)
    got = getattr(models[0], "_plans", None)
    if got is not None and got[0] == key:
        return got[2], got[3], got[4]
    rows, at = {}, 0
    for i, m in seen.items():
        rows[i] = at
        at += m.lm.shape[0]
    lm = np.concatenate([m.lm for m in seen.values()])
    vm = np.concatenate([m.vm for m in seen.values()])
    models[0]._plans = (key, list(seen.values()), lm, vm, rows)
    return lm, vm, rows


PASSIVE_READ, PASSIVE_RECORD = K.PASSIVE_READ, K.PASSIVE_RECORD


def _smin(mus):
    """(M, U): each muscle's suffix minima of its recruitment thresholds
    (kernels.muscles_step_tabled)."""
    return np.ascontiguousarray(np.minimum.accumulate(mus.rte[:, ::-1], axis=1)[:, ::-1])


def _passive_tables(models):
    """(lengths, forces, {id(model): first row}): the passive runs (every excitation
    0, from a fresh start at the plan's first length) of models, in one pair of
    tables ((rows, 2, U) each; a model's n + 1 rows: its units' CE lengths (m) and
    tendon forces (N) at each step's start, the lengths also after the last step).
    The batch's runs take every unit that is in that run's state and below its
    threshold along it (kernels.muscles_step_tabled): a unit is stepped only once
    it has been recruited.  A model's run is made once, in one compiled call with
    the other models' (kernels._along_one's PASSIVE_RECORD runs), and the model
    keeps its rows; models whose rows are in different tables are copied into new
    ones together (the learners of a batch hand in their runs together, so that is
    rare)."""
    seen = {}
    for m in models:
        seen.setdefault(id(m), m)
    models = list(seen.values())
    if not models:
        return np.empty((0, 2, 0)), np.empty((0, 2, 0)), {}
    homes = {id(m._passive[0]) if m._passive is not None else None for m in models}
    if len(homes) == 1 and None not in homes:
        return models[0]._passive[0], models[0]._passive[1], {id(m): m._passive[2] for m in models}
    model0 = models[0]
    U = model0.params.pool.n_units
    rows = sum(m.lm.shape[0] + 1 for m in models)
    lengths, forces = np.zeros((rows, 2, U)), np.zeros((rows, 2, U))
    at, todo, row = {}, [], 0
    for m in models:
        n = m.lm.shape[0]
        if m._passive is not None:
            old_l, old_f, r0 = m._passive
            lengths[row:row + n + 1] = old_l[r0:r0 + n + 1]
            forces[row:row + n + 1] = old_f[r0:r0 + n + 1]
        else:
            todo.append((m, row))
        m._passive = (lengths, forces, row)
        at[id(m)] = row
        row += n + 1
    if todo:
        mus, st = model0.start_many(np.zeros((len(todo), 2)), np.array([m.lm[0] for m, _ in todo]))
        mus = mus._replace(keys=np.zeros((len(todo), 2, U), np.uint64))
        lm = np.concatenate([m.lm for m, _ in todo])
        vm = np.concatenate([m.vm for m, _ in todo])
        lens = [m.lm.shape[0] for m, _ in todo]
        off = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        runs = np.array([[off[i], off[i], lens[i], -1, PASSIVE_RECORD, r0] for i, (_, r0) in enumerate(todo)],
                        dtype=np.int64)
        E = np.zeros((int(off[-1]), 2))
        K.run_muscles_along_many(model0.dt, E, lm, vm, runs, mus, st, np.empty((2, E.shape[0])),
                                 np.empty((2, 0)), lengths, forces, _smin(mus))
    return lengths, forces, at


# the runs of the learners of learn_plans: each plan's thread takes part in the batch
# its caller set up (thread-local: learn_plan's signature stays the plan's alone)
LEARNERS = threading.local()


def runs_for(batch: bool):
    """(runs, own): the batch this thread's learner takes part in, else a new one of
    its own (a batch of one learner, or the sequential runs)."""
    runs = getattr(LEARNERS, "runs", None)
    if runs is not None:
        return runs, False
    return (BatchRuns() if batch else SequentialRuns()), True
