"""Model parameters: frozen dataclasses in SI units, each value with its source.

Sources are the paper ("A Neuromuscular Elbow Model for Analysis of Force and
Movement Variability in Slow Movements") as docs/model.md restates it.  Where the
paper leaves a choice open, the decision is named here and marked DECISION, with
the reason.  Vary a parameter with ``dataclasses.replace``; ``__post_init__``
rejects values outside the range where the equations hold.

The body (mass, inertia, moment arm, time step, range of motion) is not here: it
lives in the MJCF (``neuroelbow/mjcf/forearm.xml``) and is read from the compiled
MuJoCo model, one source of truth (see :mod:`neuroelbow.plant`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

import numpy as np

# the error, its message format and the checks: one mechanism, neuroelbow.checks
from .checks import Choice, Flag, Integer, Number, ParameterError, bad_value, compact

__all__ = [
    "PoolParams",
    "MuscleParams",
    "PlantParams",
    "ControllerParams",
    "ModelParams",
    "ParameterError",
    "bad_value",
    "compact",
    "describe",
]


def _meta(unit: str, source: str, lo: float, hi: float, lo_open=False, hi_open=False, kind=Number):
    """A field's descriptor: its unit, source and allowed range (neuroelbow.checks)."""
    check = Integer(lo, hi, unit, source) if kind is Integer else Number(lo, hi, lo_open, hi_open, unit, source)
    return dict(unit=unit, source=source, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, check=check)


def _named(desc):
    """The metadata of a field whose descriptor is not a range (a Flag, a Choice)."""
    return dict(unit=desc.unit, source=desc.source, check=desc)


STIMULATION_RULES = ("interval", "pulse")
PULSE_AREAS = ("matched", "steady")


class _Validated:
    def __post_init__(self):
        for f in fields(self):
            if "check" in f.metadata:
                f.metadata["check"].check(f.name, getattr(self, f.name))
        self._extra_checks()

    def _extra_checks(self):
        pass


@dataclass(frozen=True)
class PoolParams(_Validated):
    """Motor-unit pool: recruitment, rate coding and discharge noise (docs/model.md#motor-unit-pool)."""

    n_units: int = field(default=60, metadata=_meta("", "paper eq. 7: n = 60", 1, 1000, kind=Integer))
    recruitment_range: float = field(default=75.0, metadata=_meta("", "paper eq. 7: RR = 75", 1, 1e4, lo_open=True))
    force_range: float = field(default=108.1, metadata=_meta("", "paper eq. 9: RF = 108.1", 1, 1e5, lo_open=True))
    total_fmax_n: float = field(default=2000.0, metadata=_meta("N", "paper: sum of Fmax = 2000 N", 0, 1e5, lo_open=True))
    rate_gain_pps: float = field(default=1.36, metadata=_meta("pps per unit E", "paper eq. 8: g = 1.36", 0, 100, lo_open=True))
    min_rate_pps: float = field(default=8.0, metadata=_meta("pps", "paper eq. 8: mfr = 8 pps", 0, 100, lo_open=True))
    max_rate_pps: float = field(default=41.6, metadata=_meta("pps", "paper: FR saturates at 41.6 pps", 0, 500, lo_open=True))
    isi_cv: float = field(default=0.2, metadata=_meta("", "paper: Gaussian ISI noise with CV 0.2", 0, 0.5))
    refractory_s: float = field(default=0.005, metadata=_meta(
        "s",
        "DECISION (docs/model.md#decision-isi-refractory-floor): an ISI draw shorter than this "
        "is floored to it. 5 ms is a motoneuron's absolute refractory period order; at "
        "41.6 pps it needs xi < -3.96 (p = 4e-5 per discharge), so the CV stays 0.2.",
        0.0005, 0.02))

    # --- drive-dependent discharge variability (off in the paper's model) ---
    isi_cv_model: str = field(default="constant", metadata=_named(Choice(
        ("constant", "moritz2005"), source="'constant' (the paper: every ISI with CV isi_cv) or 'moritz2005': a unit's ISI CV "
        "falls with its drive above threshold, CV = isi_cv_floor + isi_cv_excess exp(-(E - RTE) / "
        "isi_cv_decay_e) (Moritz, Barry, Pascoe & Enoka 2005, J Neurophysiol 93:2449; the form used by "
        "Nagamori, Laine & Valero-Cuevas 2021, PLoS Comput Biol 17:e1008707); "
        "docs/model.md#decision-drive-dependent-isi-cv")))
    isi_cv_floor: float = field(default=0.10, metadata=_meta(
        "", "moritz2005: the CV reached well above threshold, 10 % (Moritz et al. 2005)", 0, 0.5))
    isi_cv_excess: float = field(default=0.20, metadata=_meta(
        "", "moritz2005: the CV above the floor at recruitment, 20 % (so 30 % at threshold; Moritz et al. 2005)",
        0, 0.5))
    isi_cv_decay_e: float = field(default=2.5, metadata=_meta(
        "units of E", "moritz2005: the drive above threshold over which the excess falls by 1/e, 2.5 % of the "
        "maximal excitation (Moritz et al. 2005)", 0, 100, lo_open=True))
    # --- common synaptic input (off in the paper's model) ---
    common_input_sd: float = field(default=0.0, metadata=_meta(
        "fraction of E", "SD of the low-pass common input shared by all units of a muscle, as a fraction of the "
        "excitation: each unit receives E (1 + sd y(t)), y unit-variance (Negro & Farina 2012; Dideriksen, "
        "Negro, Enoka & Farina 2012, J Neurophysiol 107:3357); 0 = off, the paper; "
        "docs/model.md#decision-common-synaptic-input",
        0, 1))
    common_input_cutoff_hz: float = field(default=2.5, metadata=_meta(
        "Hz", "DECISION (docs/model.md#decision-common-synaptic-input): cutoff of its 2nd-order "
        "Butterworth low-pass; the common drive "
        "that reaches force lies below ~5 Hz (Dideriksen et al. 2012; Negro & Farina 2012); 2.5 Hz is that "
        "band's middle", 0.1, 50))
    common_input_correlation: float = field(default=0.0, metadata=_meta(
        "", "correlation of the two muscles' common inputs (0 = independent, the default)", 0, 1))
    # --- how a discharge stimulates the unit's Ca2+ dynamics (the paper's rule by default) ---
    stimulation: str = field(default="interval", metadata=dict(_named(Choice(
        STIMULATION_RULES, source="'interval' (the paper, docs/model.md#discharge-process): each ISI holds the "
        "stimulation nFR = 1 / (2 FR_max ISI) until the next discharge, so a unit at a steady rate gives a "
        "steady force; 'pulse': each discharge delivers a one-step stimulation pulse of area "
        "(tau_act / tau_rel) / (2 FR_max) nFR s (times pulse_area's factor) into eq. 1 (Hatze's stimulation as "
        "a pulse train), which gives the interval rule's mean Ca2+ concentration at a steady rate and an unfused tetanus that "
        "fuses as the rate rises (docs/model.md#stimulation-pulse)")), recorded="when set"))
    pulse_area: str = field(default="matched", metadata=dict(_named(Choice(
        PULSE_AREAS, source="DECISION (docs/model.md#decision-pulse-area), read under stimulation 'pulse' only: "
        "'matched' scales each pulse's area by the factor (4.6-5.6 % above 1 at CV 0.2) that gives a unit "
        "at a steady drive, with its ISI noise, the interval rule's mean Ca2+ concentration, so the pulse "
        "rule keeps the paper model's mean force and changes only its time course; 'steady' keeps the "
        "noise-free area (tau_act / tau_rel) / (2 FR_max), equal to the interval rule's mean Ca2+ at a "
        "noise-free rate only")), recorded="when set"))

    def _extra_checks(self):
        if self.max_rate_pps < self.min_rate_pps:
            raise ParameterError(
                f"max_rate_pps={self.max_rate_pps!r} must be >= min_rate_pps={self.min_rate_pps!r}")


@dataclass(frozen=True)
class MuscleParams(_Validated):
    """Hill-type activation and contraction of each motor unit (docs/model.md#motor-unit)."""

    c_mol_l: float = field(default=1.373e-4, metadata=_meta("mol/l", "paper eq. 1: c = 0.1373e-3", 0, 1, lo_open=True))
    tau_act_s: float = field(default=0.089, metadata=_meta("s", "paper eq. 1: tau_act = 89 ms", 0.002, 10))
    tau_rel_s: float = field(default=0.178, metadata=_meta("s", "paper eq. 1: tau_rel = 178 ms", 0.002, 10))
    q0: float = field(default=0.005, metadata=_meta("", "paper eq. 2: q0 = 0.005", 0, 1, lo_open=True, hi_open=True))
    G_l_mol: float = field(default=52700.0, metadata=_meta("l/mol", "paper eq. 2: G = 52700", 0, 1e9, lo_open=True))
    lam: float = field(default=2.9, metadata=_meta("", "paper eq. 2: lambda = 2.9", 1, 100, lo_open=True))
    lse_slack_m: float = field(default=0.170, metadata=_meta("m", "paper eq. 3: lse_slack = 0.170 m", 0, 10, lo_open=True))
    tendon_strain_at_fmax: float = field(default=0.0333, metadata=_meta(
        "", "paper: kse set at an elongation of 0.0333 lse_slack", 0, 0.5, lo_open=True))
    lce_opt_m: float = field(default=0.136, metadata=_meta("m", "paper eq. 4: lce_opt = 0.136 m", 0, 10, lo_open=True))
    width: float = field(default=0.56, metadata=_meta("", "paper eq. 4: w = 0.56", 0, 5, lo_open=True))
    a_rel: float = field(default=0.41, metadata=_meta("", "paper eq. 5: A_rel = 0.41", 0, 10, lo_open=True))
    b_rel_per_s: float = field(default=5.2, metadata=_meta("1/s", "paper eq. 5: B_rel = 5.2", 0, 100, lo_open=True))
    f_ecc: float = field(default=1.5, metadata=_meta(
        "", "paper eq. 6: F_ecc = 1.5. Allowed (1, 3]: lengthening muscle holds 1.3-2 times its isometric "
        "force (Katz 1939; Lombardi & Piazzesi 1990); beyond 3 the eccentric branch is no muscle's", 1, 3,
        lo_open=True))
    sigma: float = field(default=2.0, metadata=_meta(
        "", "paper eq. 6: sigma = 2, the eccentric slope of force-velocity at v = 0 over the concentric one. "
        "Allowed [1, 100]: the eccentric slope is the steeper one (Katz 1939: ~2-6); below 1 the "
        "lengthening branch flattens toward a singular, force-free lengthening", 1, 100))
    f_lin_frac: float = field(default=0.95, metadata=_meta(
        "",
        "DECISION (docs/model.md#decision-linear-eccentric): beyond F_isom + f_lin_frac "
        "(F_ecc - 1) F_isom the eccentric hyperbola is continued along its tangent, so "
        "velocity stays finite and C1. 0.95 keeps 95 % of the published curve.",
        0, 1, lo_open=True, hi_open=True))
    l_mtc_ref_m: float = field(default=0.312, metadata=_meta(
        "m", "paper eq. 3: l_mtc = 0.312 m (isometric; at theta_ref when moving)", 0, 10, lo_open=True))
    resting_active_state: str = field(default="q0", metadata=_named(Choice(
        ("q0", "zero"), source="DECISION (docs/model.md#resting-active-state): 'q0' (the paper, eq. 2): "
        "every unit holds at least "
        "q0, so a silent unit carries q0 Fmax F_isom and its force-velocity relation brakes the joint "
        "(~1.2 Fmax N per m/s at zero CE speed, over a speed range that scales with q0); 'zero': q0 "
        "leaves eq. 2 (q = (rho gamma)^3 / (1 + (rho gamma)^3)) and a unit whose q is <= 1e-9 (never "
        "recruited, or silent for ~1.2 s) holds no force, its CE following l_mtc with the tendon at "
        "slack; the joint's passive damping is then plant.passive_*'s")))



@dataclass(frozen=True)
class PlantParams(_Validated):
    """How the muscles attach to the MJCF forearm (docs/model.md#musculotendon-length and docs/model.md#plant)."""

    theta_ref_deg: float = field(default=90.0, metadata=_meta(
        "deg",
        "DECISION (docs/model.md#decision-theta-ref): the elbow angle at which l_mtc = l_mtc_ref. 90 deg of "
        "flexion, where the paper's isometric data and most moment-arm data are taken.",
        0, 145))
    hold_angle_deg: float = field(default=90.0, metadata=_meta(
        "deg", "isometric hold angle; 90 deg = theta_ref gives the paper's l_mtc = 0.312 m", 0, 145))
    vertical_plane: bool = field(default=False, metadata=_named(Flag(
        source="docs/model.md#plane-of-movement: horizontal plane by default (gravity does not load "
        "the joint); True points gravity along the forearm's hanging direction")))
    # --- the relaxed elbow's passive mechanics (docs/model.md#passive-joint; 0 = the paper's model) ---
    passive_stiffness_nm_per_rad: float = field(default=0.0, metadata=_meta(
        "N m/rad", "passive joint stiffness, a MuJoCo joint spring about passive_neutral_deg, added to "
        "the MJCF's (none). 0 = the paper's model. The passive set: 2 N m/rad, the relaxed elbow's "
        "mid-range elastic stiffness, of the order Wiegner & Watts 1986 (J Neurol Neurosurg Psychiatry "
        "49:1171, relaxed normal subjects) and Popescu, Hidler & Rymer 2003 (Exp Brain Res 152:17, "
        "relaxed limb: stiffness 'quite small') report; the passive moment's exponential rise near the "
        "range's ends (Lemay & Crago 1996, J Biomech 29:1319) is left out", 0, 1000))
    passive_damping_nms_per_rad: float = field(default=0.0, metadata=_meta(
        "N m s/rad", "passive joint damping, added to the MJCF joint's damping (0.1 N m s/rad). 0 = the "
        "paper's model. The passive set: 0.2, so the joint's passive viscosity is 0.3 N m s/rad, of the "
        "order reported for the relaxed elbow (Popescu, Hidler & Rymer 2003: damping 'always "
        "significant'; Lemay & Crago 1996's elbow model)", 0, 100))
    passive_neutral_deg: float = field(default=90.0, metadata=_meta(
        "deg", "DECISION: the angle at which the passive spring exerts no torque; 90 deg = theta_ref = "
        "the isometric hold angle, so the isometric protocol's holding torque is unchanged", 0, 145))


FEEDFORWARD_MODELS = ("dynamic", "static")


@dataclass(frozen=True)
class ControllerParams(_Validated):
    """The movement controller standing for the nervous system (neuroelbow.movement).

    Defaults and why:
    * cocontraction_pct_mvc = 2: slow unloaded movements are made with low, roughly
      balanced activity of both muscles; 2 %MVC is the low end of the paper's range.
    * cocontraction_span_pct = 10: the dynamic feed-forward varies the co-contraction
      within +-10 % (movement.cocontraction_schedule): at a fixed level the
      recruitment steps leave the open-loop 2 deg/s plans up to 12 % slow; with the
      schedule all 60 plans of the tracking table (docs/results/slow-flexion.md) track within 3.4 %.
    * feedback delay 60 ms: the long-latency (transcortical) stretch response of the
      elbow flexors arrives at ~50-70 ms; visual feedback would be ~150 ms.
    * kp = 6 N m/rad, kd = 0.5 N m s/rad: of the order of the elbow's reflex stiffness
      at low activation (a few to ~10 N m/rad).  Measured (4 trials, 10 deg/s, no ISI
      noise): kp = 1 lets the co-contracted muscles' force-velocity braking drag the
      arm to 5.4 deg/s and 12 deg short; kp = 3 reaches 9.4 deg/s and -1.9 deg; kp = 6
      9.9 deg/s and -0.6 deg, and with noise its speed CV (33 %) is no lower than with
      kp = 3 (35 %) or 10 (36 %): the delayed loop corrects drift but not the motor
      units' fast force fluctuations, so it does not hide them.
    """

    cocontraction_pct_mvc: float = field(default=2.0, metadata=_meta(
        "%MVC", "DECISION: force of each muscle above what the plan's torque needs; low, balanced "
        "activity of slow unloaded movement", 0, 100, hi_open=True))
    cocontraction_span_pct: float = field(default=10.0, metadata=_meta(
        "%", "DECISION: the dynamic feed-forward varies the co-contraction within +- this % of its level, "
        "every 0.5 s choosing the level whose torque error cancels the internal model's accumulated "
        "torque error, so that the recruitment steps (a unit enters at its minimum rate) do not leave "
        "the slow movements short (docs/model.md#cocontraction-schedule); 0 = a fixed co-contraction", 0, 50))
    feedback: bool = field(default=True, metadata=_named(Flag(
        source="DECISION: delayed PD feedback on angle and speed error, on by default")))
    kp_nm_per_rad: float = field(default=6.0, metadata=_meta(
        "N m/rad", "DECISION: ~ elbow reflex stiffness at low activation; tracks 10 deg/s within 1 %", 0, 1000))
    kd_nms_per_rad: float = field(default=0.5, metadata=_meta(
        "N m s/rad", "DECISION: damping of the feedback loop", 0, 100))
    delay_s: float = field(default=0.060, metadata=_meta(
        "s", "DECISION: long-latency stretch response 50-70 ms (visual ~150 ms)", 0, 1))
    cocontraction_load_gain: float = field(default=0.0, metadata=_meta(
        "", "mechanism (a), off in the paper's model: both muscles' co-contraction force rises by this "
        "fraction of the agonist's load force. Pincivero, Polen & Byrd 2019 (J Electromyogr Kinesiol, "
        "doi:10.1016/j.jelekin.2018.12.002): elbow-extensor co-activation rose from 5.4 to 12.0 %MVC as "
        "flexor effort rose from 10 to 90 %MVC, a slope of ~0.083", 0, 1))
    feedback_gain_scaling: float = field(default=0.0, metadata=_meta(
        "", "mechanism (b), off in the paper's model: the feedback gains scale as (agonist force / "
        "co-contraction force)^this; 1 = in proportion to the background force, the stretch reflex's "
        "automatic gain compensation (Matthews 1986, J Physiol 374:73-90)", 0, 1))
    feedforward: str = field(default="dynamic", metadata=_named(Choice(
        FEEDFORWARD_MODELS, source="DECISION: 'dynamic' = the excitation that makes the noise-free muscles (force-"
        "velocity, tendon, activation dynamics) deliver the plan's forces along the planned kinematics, "
        "found by iterative learning on the internal model; 'static' = the inverse static relation "
        "E(l_mtc, F) at the current length (an earlier version's, which leaves the arm to feedback)")))


@dataclass(frozen=True)
class ModelParams:
    """Everything a run needs besides the MJCF: one pool and one muscle law for both
    muscles (the paper uses an equivalent pair), the plant attachment, and the
    movement controller."""

    pool: PoolParams = PoolParams()
    muscle: MuscleParams = MuscleParams()
    plant: PlantParams = PlantParams()
    controller: ControllerParams = ControllerParams()

    def to_dict(self) -> dict:
        """Every parameter by group, except a parameter marked recorded="when set" at its
        default: the options added after the paper's model (pool.stimulation) appear in
        a result only when a run changes them, so the paper model's results (and a
        study's hash over its parameter sets) stay what they were."""
        out = {}
        for g in GROUPS:
            obj = getattr(self, g)
            d = dataclasses.asdict(obj)
            for f in fields(obj):
                if f.metadata.get("recorded") == "when set" and getattr(obj, f.name) == f.default:
                    del d[f.name]
            out[g] = d
        return out

    @classmethod
    def from_dict(cls, data: dict, base: "ModelParams | None" = None) -> "ModelParams":
        """Overrides by group and name, e.g. ``{"muscle": {"tau_act_s": 0.05}}``.
        Unknown groups or names are rejected by name."""
        base = base or cls()
        groups = {}
        for g, values in data.items():
            if g not in GROUPS:
                raise ParameterError(f"unknown parameter group {g!r}; allowed: {', '.join(GROUPS)}")
            if not isinstance(values, dict):
                raise ParameterError(f"parameter group {g!r} must be a table of name = value")
            cur = getattr(base, g)
            known = {f.name: f for f in fields(cur)}
            plain = {}
            for k, v in values.items():
                if k not in known:
                    raise ParameterError(
                        f"unknown parameter {g}.{k}; run `neuroelbow params` for the names")
                if isinstance(v, np.generic) or (isinstance(v, np.ndarray) and v.ndim == 0):
                    v = v.item()  # what NumPy users pass: np.int64, np.float64, np.bool_
                # the field's descriptor checks the value (dataclasses.replace below); a
                # float field keeps a float (an int from TOML: 1 for 1.0)
                if isinstance(known[k].metadata.get("check"), Number) and type(v) is int:
                    v = float(v)
                plain[k] = v
            values = plain
            try:
                groups[g] = dataclasses.replace(cur, **values)
            except ParameterError as e:
                raise ParameterError(f"{g}.{e}") from None
            except TypeError as e:  # wrong value types reaching arithmetic
                raise ParameterError(f"{g}: {e}") from None
        return dataclasses.replace(base, **groups)


GROUPS = ("pool", "muscle", "plant", "controller")


def describe(params: ModelParams | None = None) -> list[tuple[str, object, str, str]]:
    """Rows (name, value, unit, source) for every parameter, in declaration order."""
    params = params or ModelParams()
    rows = []
    for g in GROUPS:
        obj = getattr(params, g)
        for f in fields(obj):
            rows.append((f"{g}.{f.name}", getattr(obj, f.name), f.metadata.get("unit", ""),
                         f.metadata.get("source", "")))
    return rows
