"""neuroelbow.impedance: the pulse, and the fit against a joint of known impedance.

The known joint is the packaged forearm with MuJoCo's own joint spring and damper on
the elbow (stiffness K about springref at the operating angle, damping B) and the
muscles silent (ctrl = 0).  Two MjData's are stepped with plain-Python mj_step loops
from the same state, one with the pulse in qfrc_applied and one without (the twin);
the fit of the deviation must give K and B within 5 %.

Why 5 % (the tracker item's tolerance) and what the fit actually gets: the fit is of
the continuous model I q'' + B q' + K q = tau, but the data are MuJoCo's semi-implicit
Euler at 1 ms (damping implicit, stiffness explicit, qpos advanced with the new qvel),
whose discrete equation differs from the continuous one by O(dt) terms.  Summing
MuJoCo's update gives exactly I dv + B dq + K sum_left(q) dt = sum(tau) dt; the fit's
trapezoidal integral of q exceeds the left sum by dt (q - q0) / 2, so with the recorded
velocity the fit returns K exactly and B - K dt / 2: -0.50 % of B for both cases here
(K/B = 10 /s).  With the velocity from a central difference: K -0.10 / -0.06 %,
B +0.11 / -0.10 % (K = 5 / 20).  Seen another way, MuJoCo's trajectory is that of a
continuous joint whose K and B are 0.3 / 1.3 % low (from the discrete eigenvalues).
Discretisation thus costs ~1 % at most, well inside 5 %; the bias grows as K dt / 2B and
reaches 5 % only for K/B = 100 /s, far stiffer than an elbow at low activation.  For
scale (measured, K = 5, B = 0.5): misaligning the pulse by one step moves B by < 1 %;
an inertia 10 % wrong moves K by 3.6 % and B by 5.5-6.5 %.
"""

import math
import re

import mujoco
import numpy as np
import pytest

from neuroelbow import impedance as Z
from neuroelbow.plant import Plant, default_mjcf_path

DT = 0.001
Q_OP = 1.2  # rad, the operating angle (69 deg), mid-range of the 0-145 deg joint
T_ON = 0.1
NSTEPS = 800  # 0.8 s: 0.1 s before the pulse, the 0.5 s window, spare
TOL = 0.05


def known_joint(k: float, b: float, springref: float = Q_OP) -> mujoco.MjModel:
    """The packaged forearm with the elbow's spring/damper set to (k, b)."""
    xml = default_mjcf_path().read_text()
    m = re.search(r'<joint\s+name="elbow"[^>]*?/>', xml)
    assert m, "the packaged MJCF has no <joint name=\"elbow\" .../>"
    tag = re.sub(r'\s(damping|stiffness|springref)="[^"]*"', "", m.group(0))
    tag = tag[:-2].rstrip() + f' stiffness="{k!r}" springref="{springref!r}" damping="{b!r}"/>'
    model = mujoco.MjModel.from_xml_string(xml[:m.start()] + tag + xml[m.end():])
    assert model.opt.timestep == DT and model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert model.jnt_stiffness[0] == k and model.dof_damping[0] == b and model.qpos_spring[0] == springref
    return model


def inertia(model: mujoco.MjModel) -> float:
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    full = np.zeros((1, 1))
    mujoco.mj_fullM(model, d, full)
    return float(full[0, 0])


def run(model, tau, q0=Q_OP, v0=0.0, extra=None):
    """Step from (q0, v0) with ctrl = 0 (muscles silent) and qfrc_applied = tau (+ extra,
    shared by both twins); record the state at the start of each step, as the engine's
    sensors do.  Returns (angle, velocity), each (n,)."""
    d = mujoco.MjData(model)
    d.qpos[0], d.qvel[0] = q0, v0
    d.ctrl[:] = 0.0
    n = len(tau)
    q, w = np.empty(n), np.empty(n)
    for k in range(n):
        q[k], w[k] = d.qpos[0], d.qvel[0]
        d.qfrc_applied[0] = tau[k] + (0.0 if extra is None else extra[k])
        mujoco.mj_step(model, d)
        assert d.qfrc_constraint[0] == 0.0  # never at the joint limits
    return q, w


def twins(model, tau, **kw):
    qp, wp = run(model, tau, **kw)
    qt, wt = run(model, np.zeros_like(tau), **kw)
    return qp, wp, qt, wt


def fit(model, tau, qp, wp, qt, wt, velocity=True):
    win = Z.analysis_window(T_ON, DT, len(tau))
    return Z.impedance_from_twins(qp, qt, tau, DT, inertia(model), window=win,
                                  omega_rad_s=wp if velocity else None,
                                  omega_twin_rad_s=wt if velocity else None)


def rel(a, b):
    return a / b - 1.0


# --- the pulse ---------------------------------------------------------------------------

def test_pulse_is_a_smooth_hann_of_the_given_impulse():
    tau = Z.pulse_torque(NSTEPS, DT, T_ON, 0.08, 0.3)
    on = np.flatnonzero(tau)
    assert on[0] == 101 and on[-1] == 179  # sin^2 is 0 at t_on (k = 100) and at t_on + 80 ms
    assert tau.max() == pytest.approx(0.3) and tau.argmax() == 140
    assert tau.sum() * DT == pytest.approx(0.3 * 0.08 / 2, rel=1e-12)  # impulse A D / 2
    assert np.abs(np.diff(tau)).max() < 0.3 * math.pi * DT / 0.08 * 1.0001  # slope bounded: no step edge
    assert np.all(Z.pulse_torque(NSTEPS, DT, T_ON, 0.08, -0.3) == -tau)
    for bad in (dict(t_on_s=0.75), dict(duration_s=0.002), dict(amplitude_nm=math.nan), dict(t_on_s=-1)):
        kw = dict(t_on_s=T_ON, duration_s=0.08, amplitude_nm=0.3) | bad
        with pytest.raises(ValueError):
            Z.pulse_torque(NSTEPS, DT, **kw)


def test_analysis_window():
    assert Z.analysis_window(T_ON, DT, NSTEPS) == (80, 601)
    assert Z.analysis_window(0.01, DT, 300) == (0, 300)  # clipped to the record


# --- the known joint ----------------------------------------------------------------------

def test_inertia_is_mj_fullM_and_the_plants():
    """The inertia the fit is given: mj_fullM of the modified model, equal to the
    plant's (the joint's spring and damper add none) and to the MJCF's 0.075 kg m^2."""
    i_known = inertia(known_joint(20.0, 2.0))
    assert i_known == pytest.approx(Plant.load().inertia_kg_m2, rel=1e-12)
    assert i_known == pytest.approx(0.02876 + 1.6 * 0.17 ** 2, rel=1e-9)


@pytest.mark.parametrize("k,b", [(5.0, 0.5), (20.0, 2.0)])
@pytest.mark.parametrize("velocity", [True, False], ids=["recorded-velocity", "central-difference"])
def test_fit_recovers_a_known_spring_damper(k, b, velocity):
    """Measured: recorded velocity K exact, B -0.50 % (= -K dt / 2B); central
    difference K -0.10 / -0.06 %, B +0.11 / -0.10 % (K = 5 / 20)."""
    model = known_joint(k, b)
    tau = Z.pulse_torque(NSTEPS, DT, T_ON)
    f = fit(model, tau, *twins(model, tau), velocity=velocity)
    assert abs(rel(f["stiffness_nm_per_rad"], k)) < TOL
    assert abs(rel(f["damping_nms_per_rad"], b)) < TOL
    if velocity:  # the discretisation bias of module docstring, to round-off
        assert f["stiffness_nm_per_rad"] == pytest.approx(k, rel=1e-8)
        assert f["damping_nms_per_rad"] == pytest.approx(b - k * DT / 2, rel=1e-8)
    else:
        assert abs(rel(f["stiffness_nm_per_rad"], k)) < 0.005 and abs(rel(f["damping_nms_per_rad"], b)) < 0.005
    assert f["r2"] > 0.9999 and f["r2_deviation"] > 0.9999
    # the default pulse's deviation: 0.67 deg (K = 5) and 0.23 deg (K = 20)
    assert 0.1 < f["peak_deviation_deg"] < 1.0


def test_fit_holds_when_the_twin_moves_at_constant_speed():
    """The deviation is what is fitted, not the motion: both twins move at 20 deg/s,
    a feed-forward torque (B v + K (q_plan - springref)) holding the speed against the
    spring and the damper; the fit is as good as at rest.  With no spring (K = 0, a
    pure damper) K comes out ~0 and B within 5 %."""
    v = math.radians(20.0)
    tau = Z.pulse_torque(NSTEPS, DT, T_ON)
    t = np.arange(NSTEPS) * DT
    for k, b in ((5.0, 0.5), (0.0, 0.5)):
        model = known_joint(k, b)
        ff = b * v + k * (Q_OP + v * t - Q_OP)
        qp, wp, qt, wt = twins(model, tau, v0=v, extra=ff)
        assert np.ptp(wt) < 1e-9 * v  # the twin moves at exactly constant speed
        assert qt[-1] - qt[0] > math.radians(15)  # ... through 16 deg
        for velocity in (True, False):
            f = fit(model, tau, qp, wp, qt, wt, velocity=velocity)
            assert abs(rel(f["damping_nms_per_rad"], b)) < TOL
            if k:
                assert abs(rel(f["stiffness_nm_per_rad"], k)) < TOL
            else:  # K = 0: ~0 in absolute terms (measured 0 and -0.004 N m/rad)
                assert abs(f["stiffness_nm_per_rad"]) < 0.05
            assert f["r2_deviation"] > 0.9999


def test_shared_noise_cancels():
    """Identical pseudo-random torque noise in both runs (0.5 N m SD per 1 ms step, the
    stand-in for the motor units' noise with the same seeds) cancels in the deviation:
    the fit is unchanged to round-off.  Without the twin's noise (fitting the noisy run
    against a noise-free twin) the same pulse is lost in it."""
    model = known_joint(5.0, 0.5)
    tau = Z.pulse_torque(NSTEPS, DT, T_ON)
    noise = np.random.default_rng(0).normal(0.0, 0.5, NSTEPS)
    clean = fit(model, tau, *twins(model, tau))
    qp, wp, qt, wt = twins(model, tau, extra=noise)
    noisy = fit(model, tau, qp, wp, qt, wt)
    for key in ("stiffness_nm_per_rad", "damping_nms_per_rad"):
        assert noisy[key] == pytest.approx(clean[key], rel=1e-9)  # measured 3e-13
    q0, w0 = run(model, np.zeros(NSTEPS))
    unmatched = fit(model, tau, qp, wp, q0, w0)
    assert abs(rel(unmatched["stiffness_nm_per_rad"], 5.0)) > 0.5  # measured K = 10.0 (+100 %)


def test_fit_is_linear_in_the_pulse():
    """A linear joint: the opposite pulse, or twice it, gives the same K and B (the
    check to run on the muscle-driven elbow)."""
    model = known_joint(20.0, 2.0)
    fits = []
    for a in (0.3, -0.3, 0.6):
        tau = Z.pulse_torque(NSTEPS, DT, T_ON, amplitude_nm=a)
        fits.append(fit(model, tau, *twins(model, tau)))
    for f in fits[1:]:
        assert f["stiffness_nm_per_rad"] == pytest.approx(fits[0]["stiffness_nm_per_rad"], rel=1e-7)
        assert f["damping_nms_per_rad"] == pytest.approx(fits[0]["damping_nms_per_rad"], rel=1e-7)
    assert fits[2]["peak_deviation_deg"] == pytest.approx(2 * fits[0]["peak_deviation_deg"], rel=1e-7)


def test_fit_rejects_bad_input():
    tau = Z.pulse_torque(100, DT, 0.01, 0.05)
    q = np.linspace(0, 1e-3, 100)
    with pytest.raises(ValueError):
        Z.fit_impedance(q[:-1], tau, DT, 0.075)
    with pytest.raises(ValueError):
        Z.fit_impedance(q, tau, DT, 0.0)
    with pytest.raises(ValueError):
        Z.fit_impedance(q, tau, DT, 0.075, window=(50, 55))
    with pytest.raises(ValueError):
        Z.fit_impedance(q, np.zeros(100), DT, 0.075)
    with pytest.raises(ValueError):
        Z.fit_impedance(np.zeros(100), tau, DT, 0.075)
