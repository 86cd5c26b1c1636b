"""The MuJoCo forearm: load the MJCF, read the body from it by name, make trials.

The MJCF is the single source of truth for the body: the moment arms are the
actuator gears, the time step is ``option/timestep``, the range of motion is the
joint range, and the inertia comes from the compiled model.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from . import kernels as K
from .params import PlantParams

__all__ = ["Plant", "default_mjcf_path", "MJCFError", "NAMES"]

# Every element the code reads by name; load() checks they exist.
NAMES = {
    "joint": ["elbow"],
    "actuator": ["flexor", "extensor"],
    "equality": ["hold"],
    "sensor": ["elbow_angle", "elbow_velocity", "elbow_torque"],
    "body": ["upper_arm", "forearm"],
    "site": ["hand_tip"],
}


class MJCFError(ValueError):
    """An MJCF file that cannot serve as the forearm; the message says why."""


def default_mjcf_path() -> Path:
    here = Path(__file__).resolve().parent
    # installed: the top-level mjcf/ is packaged as neuroelbow/mjcf; source tree: ../mjcf
    for cand in (here / "mjcf" / "forearm.xml", here.parent / "mjcf" / "forearm.xml"):
        if cand.is_file():
            return cand
    raise FileNotFoundError("neuroelbow's forearm.xml was not found beside the package")


def _mj_step_address() -> int:
    libs = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
    if not libs:
        raise RuntimeError("libmujoco shared library not found in the mujoco package")
    lib = ctypes.CDLL(libs[0])
    return ctypes.cast(lib.mj_step, ctypes.c_void_p).value


@dataclass
class Plant:
    """A compiled forearm model plus what the loop needs from it."""

    model: mujoco.MjModel
    path: Path
    plant_params: PlantParams

    @classmethod
    def load(cls, plant_params: PlantParams | None = None, path: str | os.PathLike | None = None, *,
             timestep_s: float | None = None) -> "Plant":
        """Compile the MJCF at path (default: the packaged forearm) and check it.

        timestep_s overrides the MJCF's 1 ms step for MuJoCo and, since the muscles
        step with ``plant.dt``, for the muscles too: for convergence checks only."""
        plant_params = plant_params or PlantParams()
        p = Path(path) if path is not None else default_mjcf_path()
        if not p.is_file():
            raise MJCFError(f"MJCF file {str(p)!r} does not exist")
        try:
            model = mujoco.MjModel.from_xml_path(str(p))
        except Exception as e:  # mujoco raises ValueError with the parser's message
            why = " ".join(str(e).split())  # MuJoCo's message, on one line
            raise MJCFError(f"MJCF file {str(p)!r} does not compile: {why}") from None
        for kind, names in NAMES.items():
            for name in names:
                if mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name) < 0:
                    raise MJCFError(f"MJCF file {str(p)!r} has no {kind} named {name!r}")
        if model.nq != 1 or model.nv != 1:
            raise MJCFError(f"MJCF file {str(p)!r} must have exactly one hinge (nq = nv = 1), has nq={model.nq}")
        if timestep_s is not None:
            if not (math.isfinite(timestep_s) and 1e-5 <= timestep_s <= 0.001):
                raise MJCFError(f"timestep_s={timestep_s!r} must be in [1e-5, 1e-3] s")
            model.opt.timestep = timestep_s
        elif abs(model.opt.timestep - 0.001) > 1e-12:
            raise MJCFError(f"MJCF file {str(p)!r} has timestep {model.opt.timestep} s; the muscle model needs 0.001 s")
        plant = cls(model=model, path=p, plant_params=plant_params)
        lo, hi = plant.range_rad
        for nm in ("theta_ref_deg", "hold_angle_deg"):
            a = math.radians(getattr(plant_params, nm))
            if not lo <= a <= hi:
                raise MJCFError(f"plant.{nm}={getattr(plant_params, nm)} lies outside the joint range "
                                f"{math.degrees(lo):.1f}..{math.degrees(hi):.1f} deg of {str(p)!r}")
        model.eq_data[model.equality("hold").id, 0] = math.radians(plant_params.hold_angle_deg)
        if plant_params.vertical_plane:
            # the forearm hangs along +y at full extension, so "down" is +y
            model.opt.gravity[:] = (0.0, 9.81, 0.0)
        else:
            model.opt.gravity[:] = (0.0, 0.0, -9.81)  # along the hinge axis: no joint load
        return plant

    # --- body quantities, read from the model ----------------------------------------
    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def moment_arms_m(self) -> tuple[float, float]:
        """(r_flexor, r_extensor) in m, from the actuator gears (flexor positive)."""
        return (float(self.model.actuator("flexor").gear[0]), float(-self.model.actuator("extensor").gear[0]))

    @property
    def range_rad(self) -> tuple[float, float]:
        lo, hi = self.model.joint("elbow").range
        return float(lo), float(hi)

    @property
    def inertia_kg_m2(self) -> float:
        """Moment of inertia of the forearm + hand about the elbow axis (kg m^2)."""
        d = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, d)
        mfull = np.zeros((1, 1))
        mujoco.mj_fullM(self.model, d, mfull)
        return float(mfull[0, 0])

    @property
    def damping_nms(self) -> float:
        return float(self.model.dof_damping[0])

    def gravity_torque_nm(self, theta: np.ndarray) -> np.ndarray:
        """Gravity's torque on the joint (N m) at angles theta (rad)."""
        if not self.plant_params.vertical_plane:
            return np.zeros_like(np.asarray(theta, float))
        b = self.model.body("forearm")
        lc = float(np.linalg.norm(b.ipos))
        return -float(b.mass[0]) * 9.81 * lc * np.sin(theta)

    def sensor_offsets(self) -> np.ndarray:
        return np.array([self.model.sensor(n).adr[0] for n in ("elbow_angle", "elbow_velocity", "elbow_torque")],
                        dtype=np.int64)

    # --- trials ----------------------------------------------------------------------
    def make_trials(self, n: int, *, isometric: bool, theta0_rad: float | None = None) -> "Trials":
        datas = []
        theta0 = math.radians(self.plant_params.hold_angle_deg) if isometric else theta0_rad
        if theta0 is None:
            raise ValueError("theta0_rad is needed for a moving trial")
        for _ in range(n):
            d = mujoco.MjData(self.model)
            d.qpos[0] = theta0
            d.eq_active[self.model.equality("hold").id] = 1 if isometric else 0
            mujoco.mj_forward(self.model, d)
            datas.append(d)
        addrs = np.empty((n, K.NADDR), dtype=np.int64)
        for i, d in enumerate(datas):
            addrs[i, K.A_DATA] = d._address
            addrs[i, K.A_QPOS] = d.qpos.ctypes.data
            addrs[i, K.A_QVEL] = d.qvel.ctypes.data
            addrs[i, K.A_CTRL] = d.ctrl.ctypes.data
            addrs[i, K.A_QFRC_APPLIED] = d.qfrc_applied.ctypes.data
            addrs[i, K.A_SENSOR] = d.sensordata.ctypes.data
            addrs[i, K.A_QFRC_CONSTRAINT] = d.qfrc_constraint.ctypes.data
        return Trials(datas=datas, addrs=addrs)


@dataclass
class Trials:
    """One MjData per trial (kept alive here) and the address table the loop uses."""

    datas: list
    addrs: np.ndarray


MJ_STEP_ADDRESS = None


def mj_step_address() -> int:
    global MJ_STEP_ADDRESS
    if MJ_STEP_ADDRESS is None:
        MJ_STEP_ADDRESS = _mj_step_address()
    return MJ_STEP_ADDRESS
