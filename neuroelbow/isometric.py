"""The paper's isometric experiment (Fig. 3; docs/model.md#isometric-protocol).

The joint is held by MuJoCo's `hold` constraint at l_mtc = 0.312 m, the antagonist
at rest.  For each level, N independent trials of T seconds at constant E; the
first `discard_s` are dropped.  Per trial: mean, SD and CV of the flexor force
(the sum of its units' tendon forces).  Reported: each as mean and SD across trials
(sample SD, ddof = 1), %MVC, and MuJoCo's measured joint torque.

Every level also reports the CV of the force above the resting baseline (the same
trials' force at E = 0, which a dynamometer zeroed at rest subtracts), and the CV
is computed over the whole kept window (the paper) or over linearly detrended 1-s
segments (Moritz et al. 2005), IsometricProtocol.cv_method (docs/model.md#decision-resting-baseline,
docs/model.md#decision-cv-method).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import engine
from .checks import checked_by_caller, choice, inputs_checked, integer, number
from .emg import EMG_MODEL
from .kernels import static_force
from .measures import CV_METHODS, defined, mean_sd, segment_stats
from .params import ModelParams, ParameterError, bad_value
from .plant import Plant

__all__ = ["IsometricProtocol", "run_isometric", "MVC_EXCITATION", "MORITZ_2005_CV", "CalibrationError",
           "resting_force_pct", "check_above_rest", "check_protocol"]


class CalibrationError(ParameterError):
    """A %MVC target the calibration could not meet within its tolerance."""

MVC_EXCITATION = 100.0

# Moritz et al. 2005 (first dorsal interosseous), CV of force (%) vs %MVC, read from
# their figure (docs/model.md#comparison-data).
MORITZ_2005_CV = {2: 4.9, 5: 2.6, 15: 1.4, 30: 1.5, 50: 1.75, 70: 1.4, 85: 1.2, 95: 1.1}


@dataclass(frozen=True)
class IsometricProtocol:
    trials: int = 20
    duration_s: float = 3.0
    discard_s: float = 1.0
    antagonist_excitation: float = 0.0
    cv_method: str = "window"  # "window": the whole kept window (the paper); "segments": Moritz et al. 2005
    segment_s: float = 1.0  # cv_method "segments": the length of each linearly detrended segment (s)

    def __post_init__(self):
        choice("cv_method", self.cv_method, CV_METHODS)
        number("segment_s", self.segment_s, lo=0.0, lo_open=True)
        integer("trials", self.trials, lo=1)
        number("duration_s", self.duration_s, lo=0.0, lo_open=True)
        number("discard_s", self.discard_s, lo=0.0)
        number("antagonist_excitation", self.antagonist_excitation, lo=0.0, hi=100.0)
        if self.discard_s >= self.duration_s:
            raise bad_value("discard_s", self.discard_s, f"s must be less than the duration ({self.duration_s:g} s)")

    def validate(self, dt: float) -> None:
        """Checks that need the time step: at least 2 kept samples per trial (an SD
        needs two), and a run that fits in memory."""
        kept = self.nsteps(dt) - self.first_kept(dt)
        if kept < 2:
            raise bad_value("discard_s", self.discard_s,
                            f"s leaves {max(kept, 0)} sample(s) of the {self.duration_s:g} s trial at "
                            f"{dt * 1e3:g} ms per step; at least 2 must be kept (discard <= "
                            f"{(self.nsteps(dt) - 2) * dt:g} s)")
        if self.cv_method == "segments" and kept < int(round(self.segment_s / dt)):
            raise bad_value("cv_method", self.cv_method,
                            f"needs at least one {self.segment_s:g}-s segment in the kept window "
                            f"({kept * dt:g} s = duration - discard)")

    def nsteps(self, dt: float) -> int:
        return int(round(self.duration_s / dt))

    def first_kept(self, dt: float) -> int:
        return int(round(self.discard_s / dt))


def _ratio(a, b):
    """a / b elementwise, NaN where b is 0 (no warning)."""
    return np.divide(a, b, out=np.full(np.broadcast_shapes(np.shape(a), np.shape(b)), np.nan), where=b != 0)


def isometric_trial_measures(res: engine.RunResult, k0: int, protocol: "IsometricProtocol | None" = None):
    """Per trial: mean and SD of the flexor force over the kept window, and its CV by
    the protocol's cv_method ("window": 100 SD / mean over the window, the paper;
    "segments": the mean of 100 SD / mean over linearly detrended segments).
    seg_sd, seg_mean (T, nseg) are what the CV is made of, kept so the CV of the
    force above the resting baseline can follow (cv_zeroed)."""
    f = res.channel("flexor_force_n")[:, k0:]
    mean = f.mean(axis=1)
    sd = f.std(axis=1)
    # a force that is exactly 0 (a muscle at rest without the q0 floor, the `passive`
    # set's resting baseline) has no CV: NaN, without numpy's 0/0 warning
    if protocol is not None and protocol.cv_method == "segments":
        seg_sd, seg_mean = segment_stats(f, 1.0 / res.dt, protocol.segment_s)
        cv = 100.0 * np.mean(_ratio(seg_sd, seg_mean), axis=1)
    else:
        seg_sd, seg_mean = sd[:, None], mean[:, None]
        cv = _ratio(100.0 * sd, mean)
    return {"mean": mean, "sd": sd, "cv_pct": cv, "seg_sd": seg_sd, "seg_mean": seg_mean,
            "torque": res.channel("joint_torque_nm")[:, k0:].mean(axis=1),
            "hold": res.channel("holding_torque_nm")[:, k0:].mean(axis=1),
            "angle_ptp": np.ptp(res.channel("angle_rad"), axis=1), **_emg_measures(res)}


# the flexor's surface-EMG measures of a level's trials (registered in neuroelbow.registry):
# {per-trial key: (level key, EmgResult attribute)}
EMG_KEYS = {"emg_rms": ("emg_rms", "rms"), "emg_mnf": ("emg_mean_frequency_hz", "mnf_hz"),
            "emg_cancellation": ("emg_cancellation_pct", "cancellation_pct")}


def _emg_measures(res: engine.RunResult) -> dict:
    """The flexor's EMG features per trial (engine.run(emg=...) over the kept window),
    NaN where the run synthesised no EMG."""
    T = res.hist.shape[0]
    if res.emg is None:
        return {k: np.full(T, np.nan) for k in EMG_KEYS}
    return {k: np.asarray(getattr(res.emg, attr))[:, 0].copy() for k, (_, attr) in EMG_KEYS.items()}


def _run_batch(params, plant, excitations, stream, protocol, seed, progress=None, detail_trial=-1, emg=True):
    """Run len(excitations) levels x N trials in one batch; per-trial measures per level.
    stream: one stream for all levels, or one per level.  Trial j of every level
    draws from (seed, stream, j): common random numbers across levels.  emg=False: no
    surface EMG (its measures NaN), for runs whose EMG nobody reads (the MVC, the resting
    baseline of a %MVC run); the other measures are the same either way."""
    N = protocol.trials
    L = len(excitations)
    streams = np.broadcast_to(np.asarray(stream), (L,))
    keys = engine.trial_keys(seed, np.repeat(streams, N), np.tile(np.arange(N), L), 2, params.pool.n_units)
    e = np.zeros((L * N, 2))
    e[:, 0] = np.repeat(excitations, N)
    e[:, 1] = protocol.antagonist_excitation
    res = engine.run(params, plant, keys, protocol.nsteps(plant.dt), excitation=e,
                     progress=progress, detail_trial=detail_trial, emg=EMG_MODEL if emg else None,
                     emg_window=(protocol.first_kept(plant.dt), protocol.nsteps(plant.dt)))
    m = isometric_trial_measures(res, protocol.first_kept(plant.dt), protocol)
    per_level = [{k: v[i * N:(i + 1) * N] for k, v in m.items()} for i in range(L)]
    return per_level, res


# the calibration's tolerance on each level's mean force (a fraction of the target)
CALIBRATION_RTOL = 1e-2


def check_above_rest(params: ModelParams, targets_pct, mvc_n: float, rtol: float = CALIBRATION_RTOL,
                     lmtc_m: float | None = None) -> None:
    """Refuse (CalibrationError) the first %MVC target below the resting force (E = 0,
    the floor of the force: no excitation meets it) by more than rtol, against the MVC
    force mvc_n (N): the one refusal, before a run (scenarios.isometric, against the
    static MVC) and in calibrate (against the measured one, at the held length lmtc_m:
    hold_lmtc_m)."""
    targets = np.asarray(targets_pct, float) / 100.0 * mvc_n
    floor_n = resting_force_n(params, lmtc_m)
    low = np.flatnonzero(targets * (1.0 + rtol) < floor_n)
    if low.size:
        i = int(low[0])
        what = (f"lies below the resting force {100 * floor_n / mvc_n:.3g} %MVC (the force at E = 0, from the "
                f"active-state floor muscle.q0); the lowest target that can be met within {100 * rtol:g} % is "
                f"{100 * floor_n / mvc_n / (1 + rtol):.3g} %MVC")
        raise CalibrationError(f"target {targets_pct[i]:g} %MVC {what}", name="target_mvc_pct",
                               value=float(targets_pct[i]), what=what)


# how far the simulated MVC may lie from the noise-free static one: with the paper's
# parameters they differ by 0.3 % (the discharge noise on a saturating q); a
# contraction dynamics that does not settle near its own static equilibrium is broken
MVC_STATIC_RTOL = 0.10


def hold_lmtc_m(params: ModelParams, plant: Plant) -> float:
    """The flexor's musculotendon length (m) with the elbow held at
    plant.hold_angle_deg (l_mtc_ref at the default 90 deg, where it is exactly
    l_mtc_ref): where an isometric trial's static forces are."""
    dth = math.radians(params.plant.hold_angle_deg) - math.radians(params.plant.theta_ref_deg)
    return params.muscle.l_mtc_ref_m - plant.moment_arms_m[0] * dth


def static_mvc_n(params: ModelParams, lmtc_m: float | None = None) -> float:
    """The noise-free static flexor force at E = 100 (N) at lmtc_m (hold_lmtc_m; None:
    l_mtc_ref): what a simulated MVC must come close to."""
    lm = params.muscle.l_mtc_ref_m if lmtc_m is None else lmtc_m
    return float(static_force(MVC_EXCITATION, lm, params))


def check_mvc(params: ModelParams, mvc_n: float, lmtc_m: float | None = None) -> None:
    """Refuse (SimulationError) a simulated MVC force mvc_n (N) more than
    MVC_STATIC_RTOL from the static one at the held length lmtc_m (hold_lmtc_m;
    None: l_mtc_ref)."""
    static = static_mvc_n(params, lmtc_m)
    if not (math.isfinite(mvc_n) and abs(mvc_n - static) <= MVC_STATIC_RTOL * static):
        raise engine.SimulationError(
            f"the simulated MVC force {mvc_n:.4g} N is not the muscle's static MVC {static:.4g} N (E = 100, "
            f"noise-free equilibrium): with these parameters the contraction dynamics do not settle (a "
            f"near-singular force-velocity relation: check muscle.a_rel, b_rel_per_s, f_ecc, sigma)")


def measure_mvc(params: ModelParams, plant: Plant, protocol: IsometricProtocol, seed: int) -> float:
    """MVC force (N): mean flexor force at full excitation E = 100, over the protocol's trials."""
    lv, _ = _run_batch(params, plant, np.array([MVC_EXCITATION]), engine.STREAM_MVC, protocol, seed, emg=False)
    return float(lv[0]["mean"].mean())


def resting_force_n(params: ModelParams, lmtc_m: float | None = None) -> float:
    """The flexor's force at E = 0 (N): every unit silent, active state at its resting
    floor muscle.q0, in static equilibrium at lmtc_m (default l_mtc_ref; an isometric
    trial's: hold_lmtc_m).  No noise acts at E = 0, so this is exactly the mean force
    of a trial at E = 0 and the floor of the force-excitation curve."""
    lm = params.muscle.l_mtc_ref_m if lmtc_m is None else lmtc_m
    return float(static_force(0.0, lm, params))


def cv_zeroed(m: dict, baseline_n: np.ndarray, method: str) -> np.ndarray:
    """Per trial, the CV (%) of the force above the resting baseline (baseline_n per
    trial, N: the same trial's mean force at E = 0), as a dynamometer zeroed at rest
    reads it: the SD is the total force's, the mean is lowered by the baseline."""
    b = np.asarray(baseline_n, float)
    if method == "window":  # NaN where the level's force is the baseline's (no force above rest)
        return _ratio(100.0 * m["sd"], m["mean"] - b)
    return 100.0 * np.mean(_ratio(m["seg_sd"], m["seg_mean"] - b[:, None]), axis=1)


def resting_force_pct(params: ModelParams, mvc_n: float) -> float:
    """resting_force_n as %MVC."""
    return 100.0 * resting_force_n(params) / mvc_n


# a target inside one motor unit's recruitment step (the force jumps across it as E
# crosses the unit's threshold: the unit starts at min_rate_pps) cannot be met to
# rtol; the nearest level reached is kept if it is within this fraction of the
# target (docs/model.md#decision-target-in-recruitment-step: 60 units put a 0.9 %MVC step at 30 %MVC, 3 % of it)
STEP_RTOL = 0.05


def calibrate(params, plant, targets_pct, mvc_n, protocol, seed, log=None, rtol=CALIBRATION_RTOL, max_iter=40,
              step_rtol=STEP_RTOL):
    """Excitations whose mean flexor force is targets_pct % of mvc_n, to rtol.

    Mean force rises monotonically with E, so f(E) = target is solved, on the
    experiment's own trials (common random numbers: the same seeds at every E, so
    f(E) is a deterministic monotone function and its root is well defined).  Each
    level keeps a bracket; the next E is the secant (Illinois) point when both ends
    are known, else a Newton step using the slope of the static (noise-free) force
    curve, which also gives the first guess; where a step fails to halve the error
    (a step in the curve, where secants crawl), the next point bisects the bracket.  Levels stop once within rtol of their target; only
    unfinished levels are re-run (3-4 runs with the paper's 60 units).  A level whose bracket narrows below
    1e-4 without meeting rtol sits in a step of the curve (a motor unit's
    recruitment: few units): the nearest level run is kept if it lies within
    step_rtol of the target (listed in the result's "in_recruitment_step"), else
    CalibrationError; one still unmet after max_iter runs did not converge
    (CalibrationError) rather than keep the last guess.

    Targets below the resting force (E = 0, the floor of f) cannot be met and are
    refused before anything runs.
    Returns (excitations, per-level measures of each accepted run,
    {"converged", "iterations", "max_error_pct"})."""
    targets = np.asarray(targets_pct, float) / 100.0 * mvc_n
    L = targets.size
    lm = hold_lmtc_m(params, plant)
    check_above_rest(params, targets_pct, mvc_n, rtol, lm)
    egrid = np.linspace(0.0, 100.0, 4001)
    fstat = static_force(egrid, lm, params, engine.plant_constants(params, plant, 1, static=True))
    if (targets > fstat[-1] * 1.2).any():
        i = int(np.flatnonzero(targets > fstat[-1] * 1.2)[0])
        raise CalibrationError(f"target {targets_pct[i]} %MVC is not reachable with E <= 100")
    slope = np.gradient(fstat, egrid)
    e = np.interp(targets, fstat, egrid)
    lo, hi = np.zeros(L), np.full(L, 100.0)
    flo, fhi = np.full(L, np.nan), np.full(L, np.nan)  # Illinois-scaled residuals at lo, hi
    tlo, thi = np.full(L, np.nan), np.full(L, np.nan)  # true residuals (N) at lo, hi
    side = np.zeros(L)
    accepted = [None] * L
    nearest = [None] * L  # the run of smallest |error| per level
    in_step = []
    kept = np.zeros(L, bool)  # levels kept at the nearest side of a recruitment step
    err = np.full(L, np.inf)
    best = np.full(L, np.inf)  # smallest |error| seen per level
    prev = np.full(L, np.inf)  # |error| of the run before the last, per level
    active = np.arange(L)
    iterations = 0
    for it in range(max_iter):
        iterations = it + 1
        lv, _ = _run_batch(params, plant, e[active], engine.STREAM_LEVELS, protocol, seed)
        for j, i in enumerate(active):
            fe = lv[j]["mean"].mean() - targets[i]
            err[i] = fe / targets[i]
            if abs(err[i]) < best[i]:
                nearest[i] = (e[i], lv[j], err[i])
            best[i] = min(best[i], abs(err[i]))
            accepted[i] = (e[i], lv[j])
            if fe < 0:
                if side[i] == -1 and np.isfinite(fhi[i]):
                    fhi[i] *= 0.5
                lo[i], flo[i], tlo[i], side[i] = e[i], fe, fe, -1
            else:
                if side[i] == 1 and np.isfinite(flo[i]):
                    flo[i] *= 0.5
                hi[i], fhi[i], thi[i], side[i] = e[i], fe, fe, 1
        if log:
            log(f"  calibration {it + 1}: {active.size} level(s), max |error| "
                f"{100 * np.max(np.abs(err[active])):.3f} % of target")
        met = (np.abs(err) <= rtol) | kept
        stuck = ~met & (hi - lo < 1e-4)
        for i in np.flatnonzero(stuck & (best <= step_rtol)):  # the nearest side of a recruitment step
            e[i], lvi, err[i] = nearest[i]
            accepted[i] = (e[i], lvi)
            met[i], stuck[i], kept[i] = True, False, True
            in_step.append({"target_mvc_pct": float(targets_pct[i]), "error_pct": float(100 * err[i]),
                            "step_mvc_pct": [float(100 * (targets[i] + tlo[i]) / mvc_n),
                                             float(100 * (targets[i] + thi[i]) / mvc_n)]})
            if log:
                log(f"  {targets_pct[i]:g} %MVC lies in a motor unit's recruitment step "
                    f"({in_step[-1]['step_mvc_pct'][0]:.3g} -> {in_step[-1]['step_mvc_pct'][1]:.3g} %MVC): kept "
                    f"the nearest level, {100 * err[i]:+.2f} % off the target (allowed {100 * step_rtol:g} % "
                    f"in a step)")
        if stuck.any():
            i = int(np.flatnonzero(stuck)[0])
            raise CalibrationError(
                f"calibration to {targets_pct[i]:g} %MVC did not converge: the force jumps across the target "
                f"at E = {lo[i]:.5g}..{hi[i]:.5g} (a motor unit's recruitment step: "
                f"{100 * (targets[i] + tlo[i]) / mvc_n:.3g} -> {100 * (targets[i] + thi[i]) / mvc_n:.3g} %MVC), "
                f"the nearest mean force is {100 * best[i]:.3g} % off the target (allowed {100 * rtol:g} %); "
                f"choose another target or more units (pool.n_units = {params.pool.n_units})")
        active = np.flatnonzero(~met)
        if active.size == 0:
            break
        for i in active:
            if np.isfinite(flo[i]) and np.isfinite(fhi[i]) and abs(err[i]) > 0.5 * prev[i]:
                e[i] = 0.5 * (lo[i] + hi[i])  # the last step did not halve the error: bisect
            elif np.isfinite(flo[i]) and np.isfinite(fhi[i]):
                e[i] = hi[i] - fhi[i] * (hi[i] - lo[i]) / (fhi[i] - flo[i])
            else:
                fe = err[i] * targets[i]
                cand = e[i] - fe / max(np.interp(e[i], egrid, slope), 1e-6)
                e[i] = min(max(cand, lo[i]), hi[i])
            if not lo[i] < e[i] < hi[i]:
                e[i] = 0.5 * (lo[i] + hi[i])
            prev[i] = abs(err[i])
    if active.size:
        i = int(active[np.argmax(np.abs(err[active]))])
        raise CalibrationError(
            f"calibration to {targets_pct[i]:g} %MVC did not converge in {max_iter} runs: the nearest mean "
            f"force is {100 * best[i]:.3g} % off the target (allowed {100 * rtol:g} %)")
    exc = np.array([a[0] for a in accepted])
    info = {"converged": True, "iterations": iterations, "max_error_pct": float(100 * np.max(np.abs(err))),
            "tolerance_pct": 100 * rtol}
    if in_step:
        info["in_recruitment_step"] = in_step
    return exc, [a[1] for a in accepted], info


def check_protocol(params: ModelParams, plant: Plant, protocol: IsometricProtocol, nlev: int, *,
                   detail: bool = False) -> None:
    """What an isometric run of nlev levels needs before it runs: a protocol that keeps
    samples at the plant's time step and a memory budget for its largest batch (the
    levels, the resting baseline and the MVC trials).  Nothing within
    checks.inputs_checked() (the caller checked)."""
    if checked_by_caller():
        return
    protocol.validate(plant.dt)
    engine.check_memory((nlev + 2) * protocol.trials, protocol.nsteps(plant.dt), params.pool.n_units,
                        detail=detail, knob="lower trials or duration_s (--trials, --duration)")


def run_isometric(params: ModelParams, plant: Plant, *, excitations=None, target_mvc_pct=None,
                  protocol: IsometricProtocol | None = None, seed: int = 0, log=None,
                  detail_trial: int = -1) -> tuple[dict, engine.RunResult | None, list[dict]]:
    """The isometric experiment; returns (the JSON-ready result dict, the run of the
    levels (None for %MVC levels unless detail_trial is set), the per-trial measures
    of each level: {"mean", "sd", "cv_pct", "torque", "hold", "angle_ptp"} arrays).

    In the run, trial t < len(levels) * trials belongs to level t // trials; with
    excitation levels the resting-baseline (E = 0) trials, then the MVC trials,
    follow them in the same batch."""
    protocol = protocol or IsometricProtocol()
    if (excitations is None) == (target_mvc_pct is None):
        raise ParameterError("give exactly one of excitations or target %MVC levels")
    nlev = len(excitations if excitations is not None else target_mvc_pct)
    check_protocol(params, plant, protocol, nlev, detail=detail_trial >= 0)
    # the budget above covers every batch (none larger than nlev + 2 levels): checked once
    with inputs_checked():
        calibration = None
        if target_mvc_pct is not None:
            mvc = measure_mvc(params, plant, protocol, seed)
            if log:
                log(f"MVC force {mvc:.1f} N (E = 100, {protocol.trials} trials)")
            check_mvc(params, mvc, hold_lmtc_m(params, plant))  # before calibrating against it
            targets = [float(x) for x in target_mvc_pct]
            exc, lv, calibration = calibrate(params, plant, targets, mvc, protocol, seed, log=log)
            res = None
            if detail_trial >= 0:  # re-run the accepted levels (same seeds) to keep the traces
                lv, res = _run_batch(params, plant, exc, engine.STREAM_LEVELS, protocol, seed,
                                     detail_trial=detail_trial)
            # the resting baseline: E = 0 on the levels' own seeds (trial j, same keys)
            rest = _run_batch(params, plant, np.array([0.0]), engine.STREAM_LEVELS, protocol, seed, emg=False)[0][0]
        else:
            # the MVC trials join the levels' batch (same keys as measure_mvc's, so the same
            # numbers), which saves a second pass over MuJoCo set-up and thread start-up
            exc = np.asarray(excitations, float)
            targets = [None] * exc.size
            # and so do the resting-baseline trials (E = 0, the levels' keys)
            lv, res = _run_batch(params, plant, np.append(exc, [0.0, MVC_EXCITATION]),
                                 [engine.STREAM_LEVELS] * (exc.size + 1) + [engine.STREAM_MVC], protocol, seed,
                                 detail_trial=detail_trial)
            mvc = float(lv.pop()["mean"].mean())
            rest = lv.pop()
            if log:
                log(f"MVC force {mvc:.1f} N (E = 100, {protocol.trials} trials, in the same batch)")
            check_mvc(params, mvc, hold_lmtc_m(params, plant))
        base = rest["mean"]  # per trial (N)
        levels = []
        for e, tgt, m in zip(exc, targets, lv):
            m["cv_zeroed_pct"] = cv_zeroed(m, base, protocol.cv_method)
            levels.append({
                "excitation": float(e),
                "target_mvc_pct": tgt,
                "mean_force_n": mean_sd(m["mean"]),
                "sd_force_n": mean_sd(m["sd"]),
                "cv_force_pct": mean_sd(defined(m["cv_pct"])),  # null where the force is 0
                "cv_force_zeroed_pct": mean_sd(defined(m["cv_zeroed_pct"])),
                "mean_force_mvc_pct": float(100.0 * m["mean"].mean() / mvc),
                "joint_torque_nm": mean_sd(m["torque"]),
                "holding_torque_nm": mean_sd(m["hold"]),
                "max_joint_excursion_rad": float(m["angle_ptp"].max()),
                **{name: mean_sd(defined(m[k])) for k, (name, _) in EMG_KEYS.items()},
            })
        out = {
            "scenario": "isometric",
            "seed": int(seed),
            "trials": protocol.trials,
            "duration_s": protocol.duration_s,
            "discard_s": protocol.discard_s,
            "mvc_force_n": mvc,
            "resting_force_n": mean_sd(base),
            "cv_method": protocol.cv_method,
            "segment_s": protocol.segment_s if protocol.cv_method == "segments" else None,
            "antagonist_excitation": protocol.antagonist_excitation,
            "calibration": calibration,
            "levels": levels,
        }
        return out, res, lv
