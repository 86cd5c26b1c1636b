"""The MuJoCo forearm: load the MJCF, read the body from it by name, make trials.

The MJCF is the single source of truth for the body: the moment arms are the
actuator gears, the time step is ``option/timestep``, the range of motion is the
joint range, and the inertia comes from the compiled model.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from . import kernels as K
from .build import Derived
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


def find_mj_step_address() -> int:
    """The C address of MuJoCo's ``mj_step``, from the library the mujoco package
    itself loaded.  Its extension module links libmujoco, so a symbol lookup in
    that module's handle finds ``mj_step`` among its dependencies (dlsym searches
    them), whatever the library file is called on this platform; the system's
    libmujoco (ctypes.util.find_library) is the fallback.  Looked up at each call;
    Plant.mj_step_address keeps the answer for its plant."""
    import mujoco._functions as mjf

    cands = [getattr(mjf, "__file__", None), ctypes.util.find_library("mujoco")]
    for c in cands:
        if not c:
            continue
        try:
            fn = ctypes.CDLL(c).mj_step
        except (OSError, AttributeError):
            continue
        return ctypes.cast(fn, ctypes.c_void_p).value
    raise RuntimeError("MuJoCo's mj_step was not found in the mujoco package's libraries")


# angles read back from an MJCF may carry round-off (145 deg -> 144.99999 deg after
# the degree/radian conversion in float): comparisons allow this much (1e-6 rad =
# 5.7e-5 deg, far below any angle a user would state)
ANGLE_TOL_RAD = 1e-6


@dataclass
class Plant:
    """A compiled forearm model plus what the loop needs from it."""

    model: mujoco.MjModel
    path: Path | None
    plant_params: PlantParams
    xml: str = field(default="", repr=False)  # the MJCF's text, as compiled
    # what the scenarios derive from (parameters, this plant) and keep: neuroelbow.build
    derived: Derived = field(default_factory=Derived, repr=False, compare=False)

    @functools.cached_property
    def mj_step_address(self) -> int:
        """The C address of MuJoCo's mj_step the compiled loop calls (find_mj_step_address),
        looked up once for this plant."""
        return find_mj_step_address()

    def __getstate__(self):
        # an address is this process's: a plant sent to another one looks it up there
        state = self.__dict__.copy()
        state.pop("mj_step_address", None)
        return state

    @property
    def mjcf_sha256(self) -> str:
        return hashlib.sha256(self.xml.encode()).hexdigest()

    def mjcf_record(self, given: str | None = None) -> dict:
        """What a result records of the MJCF: the path as given (None = packaged),
        its content and the content's SHA-256, so a replay needs no file."""
        return {"path": given, "sha256": self.mjcf_sha256, "xml": self.xml}

    @classmethod
    def load(cls, plant_params: PlantParams | None = None, path: str | os.PathLike | None = None, *,
             xml: str | None = None, timestep_s: float | None = None) -> "Plant":
        """Compile the MJCF at path (default: the packaged forearm), or the MJCF text
        xml, and check that it can serve as the forearm.

        timestep_s overrides the MJCF's 1 ms step for MuJoCo and, since the muscles
        step with ``plant.dt``, for the muscles too: for convergence checks only."""
        plant_params = plant_params or PlantParams()
        if xml is not None:
            p = Path(path) if path is not None else None
            where = "recorded MJCF" if p is None else f"MJCF {str(p)!r} (recorded content)"
            text = xml
        else:
            p = Path(path) if path is not None else default_mjcf_path()
            where = f"MJCF file {str(p)!r}"
            if not p.is_file():
                raise MJCFError(f"{where} does not exist")
            try:
                text = p.read_text()
            except (OSError, UnicodeDecodeError) as e:
                raise MJCFError(f"{where} cannot be read ({e.__class__.__name__})") from None
        try:
            if xml is not None:
                model = mujoco.MjModel.from_xml_string(text)
            else:
                model = mujoco.MjModel.from_xml_path(str(p))
        except Exception as e:  # mujoco raises ValueError with the parser's message
            why = " ".join(str(e).split())  # MuJoCo's message, on one line
            raise MJCFError(f"{where} does not compile: {why}") from None
        for kind, names in NAMES.items():
            for name in names:
                if mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name) < 0:
                    raise MJCFError(f"{where} has no {kind} named {name!r}")
        if model.nq != 1 or model.nv != 1 or model.njnt != 1:
            raise MJCFError(f"{where} must have exactly one joint, the hinge 'elbow' (nq = nv = 1), "
                            f"has njnt={model.njnt}, nq={model.nq}")
        j = model.joint("elbow")
        if int(j.type[0]) != int(mujoco.mjtJoint.mjJNT_HINGE):
            kind = mujoco.mjtJoint(int(j.type[0])).name.removeprefix("mjJNT_").lower()
            raise MJCFError(f"{where}: joint 'elbow' is a {kind} joint; it must be a hinge")
        if not model.jnt_limited[j.id]:
            raise MJCFError(f"{where}: joint 'elbow' needs a range (limited), e.g. range=\"0 2.53\"")
        lo, hi = (float(x) for x in j.range)
        if not (-ANGLE_TOL_RAD <= lo < hi <= math.pi + ANGLE_TOL_RAD):
            raise MJCFError(f"{where}: joint 'elbow' range {math.degrees(lo):.6g}..{math.degrees(hi):.6g} deg "
                            f"must lie within 0..180 deg (0 = full extension)")
        for name, sign in (("flexor", 1.0), ("extensor", -1.0)):
            a = model.actuator(name)
            if int(a.trntype[0]) != int(mujoco.mjtTrn.mjTRN_JOINT) or int(a.trnid[0]) != j.id:
                raise MJCFError(f"{where}: actuator {name!r} must act on joint 'elbow'")
            gear = float(a.gear[0])
            if not (math.isfinite(gear) and gear * sign > 0):
                want = "positive (it flexes)" if sign > 0 else "negative (it extends)"
                raise MJCFError(f"{where}: actuator {name!r} has gear {gear:g}; its gear is the moment "
                                f"arm in m and must be {want}")
        if timestep_s is not None:
            if not (math.isfinite(timestep_s) and 1e-5 <= timestep_s <= 0.001):
                raise MJCFError(f"timestep_s={timestep_s!r} must be in [1e-5, 1e-3] s")
            model.opt.timestep = timestep_s
        elif abs(model.opt.timestep - 0.001) > 1e-12:
            raise MJCFError(f"{where} has timestep {model.opt.timestep} s; the muscle model needs 0.001 s")
        if int(model.opt.integrator) != int(mujoco.mjtIntegrator.mjINT_EULER):
            raise MJCFError(f"{where}: option integrator must be Euler (the muscles step with explicit "
                            f"Euler at the same dt, and the reset guard relies on it)")
        plant = cls(model=model, path=p, plant_params=plant_params, xml=text)
        lo, hi = plant.range_rad
        for nm in ("theta_ref_deg", "hold_angle_deg"):
            a = math.radians(getattr(plant_params, nm))
            if not lo - ANGLE_TOL_RAD <= a <= hi + ANGLE_TOL_RAD:
                raise MJCFError(f"plant.{nm}={getattr(plant_params, nm)} lies outside the joint range "
                                f"{math.degrees(lo):.1f}..{math.degrees(hi):.1f} deg of the {where}")
        model.eq_data[model.equality("hold").id, 0] = math.radians(plant_params.hold_angle_deg)
        # the relaxed elbow's passive mechanics (plant.passive_*; docs/model.md#passive-joint), as MuJoCo's
        # own joint spring and damper: added to the MJCF's (both 0 in the paper's model, which
        # leaves the compiled model untouched).  MuJoCo's Euler integrator takes the damping
        # implicitly; the hold constraint of the isometric protocol takes the spring's torque
        jid = model.joint("elbow").id
        if plant_params.passive_damping_nms_per_rad:
            model.dof_damping[model.jnt_dofadr[jid]] += plant_params.passive_damping_nms_per_rad
        if plant_params.passive_stiffness_nm_per_rad:
            if model.jnt_stiffness[jid] != 0.0:
                raise MJCFError(f"{where}: joint 'elbow' has a stiffness of its own; plant.passive_stiffness_"
                                f"nm_per_rad cannot be added to it (its spring has its own reference angle)")
            model.jnt_stiffness[jid] = plant_params.passive_stiffness_nm_per_rad
            model.qpos_spring[model.jnt_qposadr[jid]] = math.radians(plant_params.passive_neutral_deg)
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
        """The joint's viscous damping (N m s/rad): the MJCF's plus plant.passive_damping_nms_per_rad."""
        return float(self.model.dof_damping[0])

    @property
    def stiffness_nm_per_rad(self) -> float:
        """The joint's passive spring (N m/rad; 0 = none, the paper's model)."""
        return float(self.model.jnt_stiffness[0])

    def spring_torque_nm(self, theta: np.ndarray) -> np.ndarray:
        """The passive spring's torque on the joint (N m) at angles theta (rad):
        -K (theta - theta_neutral), MuJoCo's joint stiffness about qpos_spring."""
        theta = np.asarray(theta, float)
        k = self.stiffness_nm_per_rad
        if k == 0.0:
            return np.zeros_like(theta)
        return -k * (theta - float(self.model.qpos_spring[0]))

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
    def make_trials(self, n: int, *, isometric: bool, theta0_rad: float | None = None,
                    python: bool = False) -> "Trials":
        """n trials at rest: the forearm at theta0_rad (isometric: the hold angle, the
        hold constraint on), forward-computed.  Each trial is an mjData made by
        MuJoCo's C API (mj_makeData: ~0.1 ms, against ~1 ms for a Python MjData, whose
        wrapper the compiled loop does not use); python=True makes mujoco.MjData
        objects instead (Trials.datas), for code that steps a trial from Python."""
        theta0 = math.radians(self.plant_params.hold_angle_deg) if isometric else theta0_rad
        if theta0 is None:
            raise ValueError("theta0_rad is needed for a moving trial")
        hold = self.model.equality("hold").id
        addrs = np.empty((n, K.NADDR), dtype=np.int64)
        api, m = _c_api(), self.model._address
        layout = None if python else data_layout(self.model)
        # MjData objects when asked for, or when this MuJoCo's mjData was not recognised
        datas = [] if layout is None else _OwnedData(api)
        warnings = []
        for i in range(n):
            if layout is None:
                d = mujoco.MjData(self.model)
                datas.append(d)
                ptr = d._address
                fields = {col: getattr(d, name).ctypes.data for col, name in _ADDR_FIELDS.items()}
                eq, counters = d.eq_active.ctypes.data, warning_counters(d)
            else:
                ptr = api.mj_makeData(m)
                if not ptr:
                    raise MemoryError(f"MuJoCo could not allocate trial {i}'s mjData (mj_makeData)")
                datas.ptrs.append(ptr)
                fields = {col: ctypes.c_uint64.from_address(ptr + 8 * w).value for col, w in layout.pointers.items()}
                eq = ctypes.c_uint64.from_address(ptr + 8 * layout.eq_word).value
                counters = _counters_at(ptr + layout.warning_offset)
            addrs[i, K.A_DATA] = ptr
            for col, a in fields.items():
                addrs[i, col] = a
            ctypes.c_double.from_address(fields[K.A_QPOS]).value = theta0
            ctypes.c_uint8.from_address(eq + hold).value = 1 if isometric else 0
            api.mj_forward(m, ptr)
            warnings.append(counters)
        return Trials(datas=datas, addrs=addrs, warnings=warnings)


# the address table's columns (kernels.A_*) and the mjData fields they point to
_ADDR_FIELDS = {K.A_QPOS: "qpos", K.A_QVEL: "qvel", K.A_CTRL: "ctrl", K.A_QFRC_APPLIED: "qfrc_applied",
                K.A_SENSOR: "sensordata", K.A_QFRC_CONSTRAINT: "qfrc_constraint"}
_NWARNING = int(mujoco.mjtWarning.mjNWARNING)


def warning_counters(d: mujoco.MjData) -> np.ndarray:
    """A mujoco.MjData's warning counters as the loop's trials keep them: an
    (mjNWARNING, 2) int32 view, columns lastinfo and number."""
    return _counters_at(d.warning.lastinfo.ctypes.data)


def _counters_at(address: int) -> np.ndarray:
    return np.ctypeslib.as_array((ctypes.c_int32 * (2 * _NWARNING)).from_address(address)).reshape(_NWARNING, 2)


@functools.cache
def _c_api():
    """MuJoCo's mj_makeData, mj_forward and mj_deleteData from the library the mujoco
    package loaded (as find_mj_step_address finds mj_step)."""
    import mujoco._functions as mjf

    lib = ctypes.CDLL(mjf.__file__)
    lib.mj_makeData.restype = ctypes.c_void_p
    lib.mj_makeData.argtypes = [ctypes.c_void_p]
    lib.mj_forward.restype = None
    lib.mj_forward.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.mj_deleteData.restype = None
    lib.mj_deleteData.argtypes = [ctypes.c_void_p]
    return lib


@dataclass(frozen=True)
class _Layout:
    """Where the loop's fields are in an mjData struct: pointers {address column: index
    of the 8-byte word that holds the field's address}, eq_active's word, and the byte
    offset of the inline warning counters."""

    pointers: dict
    eq_word: int
    warning_offset: int


# the words data_layout reads after the warning counters, at most: MuJoCo 4.1's
# qfrc_constraint pointer is the 149th, and 83 more pointers follow it in its mjData
# (mujoco.introspect), so 224 words are inside that struct; the search stops at the
# last field found
_SCAN_WORDS = 224
_LAYOUT: list = []  # [the mjData layout, or None if not recognised], read once per process


def data_layout(model: mujoco.MjModel) -> _Layout | None:
    """The layout of this MuJoCo's mjData struct (the same for every model), read once
    off two probe mujoco.MjData of model, or None if it is not recognised (make_trials
    then makes MjData objects).  The warning counters are where the probe's binding
    says they are; each field's pointer is the first word after them that holds the
    field's address, read one word at a time up to the last field found (never past
    it, so never past the struct) and at most _SCAN_WORDS words; the answer is checked
    on the second probe.  No struct definition is assumed."""
    if _LAYOUT:
        return _LAYOUT[0]
    probes = [mujoco.MjData(model) for _ in range(2)]
    want = dict(_ADDR_FIELDS, eq="eq_active")
    p = probes[0]
    warn = p.warning.lastinfo.ctypes.data - p._address
    layout = None
    if (p.warning.number.ctypes.data == p._address + warn + 4 and p.warning.lastinfo.strides == (8,)
            and p.eq_active.itemsize == 1 and all(getattr(p, f).dtype == np.float64 for f in _ADDR_FIELDS.values())):
        targets = {getattr(p, name).ctypes.data: key for key, name in want.items()}
        found: dict = {}
        w0 = (warn + 7) // 8
        for i in range(w0, w0 + _SCAN_WORDS):
            key = targets.get(ctypes.c_uint64.from_address(p._address + 8 * i).value)
            if key is not None:
                found.setdefault(key, i)
                if len(found) == len(want):
                    break
        q = probes[1]
        if len(found) == len(want) and q.warning.lastinfo.ctypes.data - q._address == warn and all(
                ctypes.c_uint64.from_address(q._address + 8 * found[key]).value == getattr(q, name).ctypes.data
                for key, name in want.items()):
            eq = found.pop("eq")
            layout = _Layout(pointers=found, eq_word=eq, warning_offset=warn)
    _LAYOUT.append(layout)
    return layout


class _OwnedData:
    """The mjData a Trials made with mj_makeData (ptrs: their addresses), deleted
    with it (mj_deleteData)."""

    def __init__(self, api):
        self._api = api
        self.ptrs: list[int] = []

    def __len__(self) -> int:
        return len(self.ptrs)

    def __del__(self):
        ptrs, self.ptrs = self.ptrs, []
        for p in ptrs:
            self._api.mj_deleteData(p)


@dataclass
class Trials:
    """The trials' mjData (kept alive here: mjData pointers that are deleted with it,
    or mujoco.MjData objects), the address table the loop uses, and each trial's
    warning counters ((mjNWARNING, 2) int32 views, columns lastinfo and number)."""

    datas: list
    addrs: np.ndarray
    warnings: list


