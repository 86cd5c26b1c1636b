"""The slow flexion's plan and resistive fields (docs/model.md#planned-movement,
docs/model.md#resistive-fields): FlexionPlan (hold, minimum-jerk ramps, constant speed, hold) and Field (the torque the field adds, and
its twin of kernels.field_torque)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .checks import choice, number
from .fields import FIELD_KINDS
from .params import ParameterError
from .plant import ANGLE_TOL_RAD, Plant


# field name -> the kernel's FIELD_* code, in the command line's order (the kinds:
# neuroelbow.fields, one class each; their compiled torques: neuroelbow.control_kernels)
FIELDS = {name: kind.code for name, kind in FIELD_KINDS.items()}
# the default field: a pure torque, which adds no impedance of its own (see Field)
DEFAULT_FIELD = "load"
# names an earlier version used, for a one-line error that says what they became
RENAMED_FIELDS = {"constant": "coulomb"}


@dataclass(frozen=True)
class FlexionPlan:
    """A planned slow flexion: hold, minimum-jerk ramp to a constant speed, constant
    speed, minimum-jerk ramp down, hold."""

    start_deg: float = 40.0
    amplitude_deg: float = 40.0
    speed_deg_s: float = 5.0
    ramp_s: float = 0.5
    hold_before_s: float = 0.5
    hold_after_s: float = 1.5

    def validate(self, plant: Plant, window_s: float | None = None) -> None:
        """Refuses a plan outside the joint range, and one whose constant-speed phase
        is shorter than 1 s or than the CV window window_s (naming the amplitude it
        needs)."""
        lo, hi = (math.degrees(x) for x in plant.range_rad)
        tol = math.degrees(ANGLE_TOL_RAD)
        number("speed_deg_s", self.speed_deg_s, lo=0.0, lo_open=True)
        number("amplitude_deg", self.amplitude_deg, lo=0.0, lo_open=True)
        number("start_deg", self.start_deg)
        number("ramp_s", self.ramp_s, lo=0.0, lo_open=True)
        number("hold_before_s", self.hold_before_s, lo=0.0)
        number("hold_after_s", self.hold_after_s, lo=0.2)  # the final angle is measured over its last 0.2 s
        if not lo - tol <= self.start_deg <= hi + tol:
            raise ParameterError(f"start {self.start_deg!r} deg is outside the joint range {lo:.0f}..{hi:.0f} deg",
                                 name="start_deg", value=self.start_deg,
                                 what=f"is outside the joint range {lo:.0f}..{hi:.0f} deg")
        if self.start_deg + self.amplitude_deg > hi + tol:
            raise ParameterError(
                f"start {self.start_deg:g} deg + amplitude {self.amplitude_deg:g} deg = "
                f"{self.start_deg + self.amplitude_deg:g} deg leaves the joint range {lo:.0f}..{hi:.0f} deg")
        if self.constant_s < 1.0:
            raise ParameterError(
                f"amplitude {self.amplitude_deg:g} deg at {self.speed_deg_s:g} deg/s leaves "
                f"{self.constant_s:.2f} s at constant speed; at least 1 s is needed "
                f"(amplitude >= {self.speed_deg_s * (1 + self.ramp_s):g} deg)")
        if window_s is not None and self.constant_s < window_s - 1e-9:
            raise ParameterError(
                f"amplitude {self.amplitude_deg:g} deg at {self.speed_deg_s:g} deg/s leaves "
                f"{self.constant_s:.2f} s at constant speed, shorter than the {window_s:g} s CV window; "
                f"it needs amplitude >= {self.speed_deg_s * (window_s + self.ramp_s):g} deg (or a shorter "
                f"window)", name="amplitude_deg", value=self.amplitude_deg,
                what=f"deg at {self.speed_deg_s:g} deg/s leaves {self.constant_s:.2f} s at constant speed, shorter "
                     f"than the {window_s:g} s CV window; it needs amplitude >= "
                     f"{self.speed_deg_s * (window_s + self.ramp_s):g} deg (or a shorter --window)")

    def nsteps(self, dt: float) -> int:
        """Samples of the plan (and of its run) at dt."""
        return int(round(self.duration_s / dt)) + 1

    @property
    def constant_s(self) -> float:
        return (self.amplitude_deg - self.speed_deg_s * self.ramp_s) / self.speed_deg_s

    @property
    def duration_s(self) -> float:
        return self.hold_before_s + 2 * self.ramp_s + self.constant_s + self.hold_after_s

    def constant_window(self) -> tuple[float, float]:
        """(start, end) in s of the constant-speed phase."""
        t0 = self.hold_before_s + self.ramp_s
        return t0, t0 + self.constant_s

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Planned angle (rad), speed (rad/s), acceleration (rad/s^2) at t = k dt."""
        n = self.nsteps(dt)
        t = np.arange(n) * dt
        v = math.radians(self.speed_deg_s)
        tr = self.ramp_s
        t1 = self.hold_before_s
        t2 = t1 + tr
        t3 = t2 + self.constant_s
        t4 = t3 + tr
        s = lambda x: 10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5  # minimum-jerk 0 -> 1
        ds = lambda x: (30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4)
        w = np.zeros(n)
        a = np.zeros(n)
        up = (t >= t1) & (t < t2)
        x = (t[up] - t1) / tr
        w[up], a[up] = v * s(x), v * ds(x) / tr
        w[(t >= t2) & (t < t3)] = v
        dn = (t >= t3) & (t < t4)
        x = (t[dn] - t3) / tr
        w[dn], a[dn] = v * (1 - s(x)), -v * ds(x) / tr
        theta = math.radians(self.start_deg) + np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * dt)])
        # the integral of the ramps is exactly v tr / 2 each; rescale the tiny
        # quadrature error so the plan ends at start + amplitude
        th0 = math.radians(self.start_deg)
        theta = th0 + (theta - th0) * math.radians(self.amplitude_deg) / (theta[-1] - th0)
        return theta, w, a




@dataclass(frozen=True)
class Field:
    """Resistive torque applied in MuJoCo (qfrc_applied), as an exoskeleton would:
    a kind (a name in FIELDS) and its level (the inputs' ``resistance_nm``, in the
    kind's unit).  The kinds (neuroelbow.fields):

    * ``load``: -level N m at every speed, like a weight on a pulley that opposes
      flexion.  A pure torque: it adds no stiffness or damping to the joint (its
      derivative in omega is 0), so all it changes is the force the flexor must
      hold.  The default, because it isolates the question this tool asks: more
      force from the same motor units.
    * ``coulomb``: -level sign(omega), smoothed as -level tanh(omega / omega0),
      omega0 = ``omega0_deg_s`` (default 1 deg/s).  Away from zero speed it is the
      load; within ~omega0 of zero speed it is a damper of level / omega0
      N m s/rad (57 N m s/rad per N m at 1 deg/s), which damps every dip of the
      speed toward 0.
    * ``viscous``: -level omega (level in N m s/rad): adds level to the joint's
      damping at every speed.
    * ``elastic``: -level (theta - theta0) (level in N m/rad), theta0 the plan's
      start angle: a spring relaxed at the start posture, adding level to the
      joint's stiffness.
    * ``none``: no field.
    """

    kind: str = DEFAULT_FIELD
    level: float = 0.0
    omega0_deg_s: float = 1.0

    def validate(self):
        if self.kind in RENAMED_FIELDS:
            what = (f"is now called {RENAMED_FIELDS[self.kind]!r} (-R tanh(omega / omega0)); "
                    f"'load' is a constant -R")
            raise ParameterError(f"field {self.kind!r} {what}", name="field", value=self.kind, what=what)
        choice("field", self.kind, FIELDS)
        number("resistance_nm", self.level, lo=0.0)
        number("field_omega0_deg_s", self.omega0_deg_s, lo=0.0, lo_open=True)

    @property
    def spec(self):
        """The kind (a neuroelbow.fields.FieldKind)."""
        return FIELD_KINDS[self.kind]

    def constant(self, start_deg: float) -> float:
        """The kind's constant (SI) for a plan that starts at start_deg (deg): the
        compiled torque's ``const`` (coulomb: omega0 in rad/s; elastic: theta0 in rad)."""
        return self.spec.constant(self.omega0_deg_s, start_deg)

    def _angle_free(self, what):
        if self.spec.needs_angle:
            raise ParameterError(f"the {what} of a field of kind {self.kind!r} depends on the joint angle: "
                                 f"use Field.torque_along / damping_along with the plan's start angle")

    def torque(self, omega: np.ndarray) -> np.ndarray:
        """The torque (N m) at joint speeds omega (rad/s) of a field that depends on
        speed alone (all kinds but elastic): control_kernels.field_torque_of's twin."""
        self._angle_free("torque")
        return self.torque_along(0.0, omega, 0.0)

    def damping_nms_per_rad(self, omega) -> np.ndarray:
        """What the field adds to the joint's damping at speeds omega (rad/s): -d torque / d omega."""
        self._angle_free("damping")
        return self.damping_along(0.0, omega, 0.0)

    def torque_along(self, theta, omega, start_deg: float) -> np.ndarray:
        """The torque (N m) at joint angles theta (rad) and speeds omega (rad/s), for a
        plan that starts at start_deg (deg)."""
        return self.spec.torque(self.level, self.constant(start_deg), theta, omega)

    def damping_along(self, theta, omega, start_deg: float) -> np.ndarray:
        """-d torque / d omega (N m s/rad) at theta (rad), omega (rad/s), for a plan from start_deg."""
        return self.spec.damping(self.level, self.constant(start_deg), theta, omega)
