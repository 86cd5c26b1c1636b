"""The compiled motor units: counter-based random numbers (SplitMix64, Box-Muller), the
common synaptic input, and the Hill-type unit (discharges, Ca2+ and active state,
tendon, force-length, force-velocity, the CE's step), stepped per trial
(muscles_step_trial) and along given inputs for the controller's internal model.
The closed loop that calls them, with MuJoCo, is neuroelbow.kernels.simulate.

numba's cache checks only the file that defines a cached function, and the compiled
code bakes in its callees and the constants it reads: kernels.py and this file record
the SHA-256 of the files they depend on (SOURCES_SHA256), which tests/test_kernels.py
keeps current (updating it changes the dependent file, which invalidates its cache)."""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import prange
from numba.core import types
from numba.extending import intrinsic

from .params import ModelParams
# the JIT policy and the loop's inputs and constants, re-exported: K.pjit, K.ControlIn, K.P_*, ...
from .jit import *  # noqa: F401,F403
from .kernel_inputs import *  # noqa: F401,F403


# numba's cache checks only this file: the files whose values the compiled code below
# bakes in, by SHA-256 (tests/test_kernels.py keeps it current; updating it changes
# this file, so its cached machine code is rebuilt)
SOURCES_SHA256 = {
    "jit.py": "d8dafe282fab60b5d33c05295dfaa5c9ef238c23a27e4c426baf21b36985c109",
    "kernel_inputs.py": "419722d3c9593f683ca5dfdab3a9aa40ed756f0890da92d1748c059f91d334dc",
}


# ========================================================================================
# Counter-based random numbers
# ========================================================================================
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_ONE = np.uint64(1)
_TWO = np.uint64(2)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@ijit
def splitmix64(x):
    """SplitMix64 finaliser of a uint64 (Steele et al. 2014)."""
    z = x
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@ijit
def uniform01(key, counter):
    """Uniform on (0, 1], the counter-th draw of stream key."""
    z = splitmix64(key + counter * _GOLDEN)
    return (float(z >> _S11) + 1.0) * _INV53


@ijit
def std_normal(key, counter):
    """Standard normal from draws 2*counter and 2*counter+1 of stream key (Box-Muller).
    The ISI normals: counter < 2**61, so they use draw indices in [0, IDX_PHASE)."""
    u1 = uniform01(key, _TWO * counter)
    u2 = uniform01(key, _TWO * counter + _ONE)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


# Each kind of draw has its own range of draw indices, so no two kinds ever share a
# number: ISI normals use [0, 2**62) (two uniforms each), first-discharge phases
# [2**62, 2**63); the common synaptic input [2**63, 2**64) (of muscle 0's first
# unit's key: both muscles' white samples at step k, draws IDX_COMMON + 2k and + 2k + 1).
IDX_PHASE = np.uint64(1 << 62)
IDX_COMMON = np.uint64(1 << 63)


_SQRT12 = math.sqrt(12.0)


@ijit
def common_pair(key, k):
    """The common input's two white samples at step k, one per muscle: zero-mean,
    unit-variance uniforms sqrt(12) (u - 1/2) on draws IDX_COMMON + 2k and
    IDX_COMMON + 2k + 1 of stream key (muscle 0's first unit's).  Uniform rather
    than normal: the 2.5 Hz low-pass sums ~10^2 of them per correlation time, so its
    output is Gaussian to an excess kurtosis of -1.2 sum h^4 / (sum h^2)^2 ~ -0.01
    (docs/model.md#decision-common-synaptic-input), at a fraction of Box-Muller's cost."""
    u1 = uniform01(key, IDX_COMMON + _TWO * k)
    u2 = uniform01(key, IDX_COMMON + _TWO * k + _ONE)
    return _SQRT12 * (u1 - 0.5), _SQRT12 * (u2 - 0.5)


@ijit
def common_white(keys, i, m, k, n0, n1, rho):
    """Muscle m's white input at step k, given the pair (n0, n1) = common_pair of
    trial i's muscle-0 key: n0 for muscle 0, rho n0 + sqrt(1 - rho^2) n1 for muscle 1
    (correlation rho; 0 = independent); a further muscle m >= 2 (none in this model)
    uses the first of its own first unit's key's pair (keys: (T, M, U))."""
    if m == 0:
        return n0
    if m == 1:
        return n1 if rho == 0.0 else rho * n0 + math.sqrt(1.0 - rho * rho) * n1
    return common_pair(keys[i, m, 0], k)[0]


@ijit
def biquad_step(x, z, mp):
    """One step of the common input's filter (direct form II transposed), state
    z[0], z[1] updated in place; returns the output."""
    y = mp[P_CI_B0] * x + z[0]
    z[0] = mp[P_CI_B1] * x - mp[P_CI_A1] * y + z[1]
    z[1] = mp[P_CI_B2] * x - mp[P_CI_A2] * y
    return y


@jit
def common_input_series(keys_i, m, k0, nsteps, mp):
    """Muscle m's filtered common input (unit variance once settled, before the
    factor common_input_sd) for steps k0..k0+nsteps-1, the filter starting at rest
    at step 0: the same numbers the kernel adds (for tests and analysis)."""
    out = np.empty(nsteps)
    z = np.zeros(2)
    rho = mp[P_CI_RHO]
    keys = keys_i.reshape((1,) + keys_i.shape)
    for k in range(k0 + nsteps):
        ku = np.uint64(k)
        n0, n1 = common_pair(keys_i[0, 0], ku)
        y = biquad_step(common_white(keys, 0, m, ku, n0, n1, rho), z, mp)
        if k >= k0:
            out[k - k0] = y
    return out


@ijit
def isi_cv_moritz(drive, mp):
    """ISI CV at excitation drive = E - RTE above a unit's threshold (Moritz et al.
    2005): floor + excess exp(-drive / decay)."""
    return mp[P_CV_FLOOR] + mp[P_CV_EXCESS] * math.exp(-drive / mp[P_CV_DECAY])


@ijit
def pulse_gain(drive, cv, mp):
    """pool.pulse_area's factor on a pulse at drive = E - RTE (docs/model.md#decision-pulse-area):
    1 for a muscle without ISI noise (cv = 0), else mp's table (kernel_inputs.pack_params)
    interpolated linearly, held beyond its last drive."""
    if cv == 0.0:
        return 1.0
    x = drive / mp[P_PULSE_DSTEP]
    j = min(int(x), PULSE_GAIN_POINTS - 2)
    w = min(x - j, 1.0)
    return mp[P_PULSE_GAIN + j] + w * (mp[P_PULSE_GAIN + j + 1] - mp[P_PULSE_GAIN + j])


@ijit
def phase_uniform(key, counter):
    """Uniform on (0, 1] for a unit's first-discharge phase: draw IDX_PHASE + counter."""
    return uniform01(key, IDX_PHASE + counter)


# ========================================================================================
# The Hill-type unit (docs/model.md#motor-unit)
# ========================================================================================
@ijit
def force_length(lce, mp):
    """F_isom = max(1 - ((lce/lce_opt - 1)/w)^2, 1e-5) (paper eq. 4)."""
    x = (lce / mp[P_LOPT] - 1.0) / mp[P_W]
    return max(1.0 - x * x, 1e-5)


@ijit
def active_state(gamma, lce, mp):
    """q = (q0 + (rho gamma)^3) / (1 + (rho gamma)^3), rho = G lce (lam-1)/(lam lce_opt - lce) (eq. 2)."""
    lam = mp[P_LAM]
    rho = mp[P_G] * lce * (lam - 1.0) / (lam * mp[P_LOPT] - lce)
    rg = rho * gamma
    rg3 = rg * rg * rg
    return (mp[P_Q0] + rg3) / (1.0 + rg3)


@ijit
def force_velocity(f, q, fiso, lce, mp):
    """(v, num, den): the CE velocity v = dlce/dt (m/s, negative = shortening) at
    normalised force f = F_ce / (q Fmax), and its slope dv/df = num / den (num,
    den > 0; m/s per unit of f), analytic on the branch that v is taken from
    (paper eqs. 5-6 as restated in docs/model.md#force-velocity).

    Eccentric branch: we implement docs/model.md#decision-eccentric-reading of the paper's eq. 6, with the
    lce_opt factor the printed formula omits and the denominator
    sigma (F_isom + v_shape), so both branches are in m/s, meet at v = 0, and the
    eccentric slope df/dv at v = 0 is sigma times the concentric one.  Beyond
    f_lin = F_isom (1 + f_lin_frac (F_ecc - 1)) the hyperbola continues along its
    tangent (the linear eccentric condition), so v stays finite and C1.

    Slope: concentric vscale lce_opt (F_isom + v_shape) / (f + v_shape)^2;
    eccentric -lce_opt p1 / (f + p2)^2 up to f_lin, the tangent's
    -lce_opt p1 / (f_lin + p2)^2 beyond (continuous at f_lin; it drops by the
    factor sigma across f = F_isom).  A fraction, so the contraction pass divides
    once for the whole CE step (ce_update).

    Both branches are computed and one is selected (jit.select: no branch is left
    for LLVM to keep), so the loop over units that calls this vectorises (SIMD),
    which more than halves the muscles' cost.  Each branch is written over a common
    denominator (below), so v costs one division and the slope none here.
    """
    lopt = mp[P_LOPT]
    fecc = mp[P_FECC]
    phi = mp[P_FLIN]
    vscale = min(1.0, 3.333 * q) * mp[P_BREL]
    vshape = select(lce >= lopt, mp[P_AREL] * fiso, mp[P_AREL])
    # docs/model.md#force-velocity's formulas over common denominators, so that v and its slope take one
    # division each on either branch.  Concentric: (F_isom + v_shape) / (f + v_shape) - 1
    # = (F_isom - f) / (f + v_shape).  Eccentric, with a = (1 - F_ecc) F_isom = F_isom + p2,
    # e = min(f, f_lin) + p2 and c = vscale / (sigma (F_isom + v_shape)):  p1 = -c a^2,
    # p3 = c a, so p1 / e + p3 = c a (e - a) / e = c a (min(f, f_lin) - F_isom) / e, and
    # f_lin + p2 = (1 - phi) a, so the tangent's slope -p1 / (f_lin + p2)^2 = c / (1 - phi)^2.
    s = f + vshape
    a = (1.0 - fecc) * fiso
    flin = fiso * (1.0 + phi * (fecc - 1.0))
    fh = min(f, flin)  # on the hyperbola up to f_lin, then along its tangent
    e = fh - fecc * fiso  # < 0 on the eccentric side
    g = (1.0 - phi) * (1.0 - phi)
    sd = mp[P_SIGMA] * (fiso + vshape)
    vl = vscale * lopt
    con = f <= fiso
    vn = select(con, -vl * (fiso - f), vl * (a * (fh - fiso) * g + e * (f - fh)))
    vd = select(con, s, sd * e * g)
    num = select(con, vl * (fiso + vshape), vl * a * a)
    den = select(con, s * s, sd * e * e)
    return vn / vd, num, den


@ijit
def ce_velocity(f, q, fiso, lce, mp):
    """CE velocity dlce/dt in m/s (negative = shortening) given normalised force
    f = F_ce / (q Fmax): force_velocity's v (docs/model.md#force-velocity)."""
    return force_velocity(f, q, fiso, lce, mp)[0]


@ijit
def ce_velocity_slope(f, q, fiso, lce, mp):
    """dv/df of ce_velocity (m/s per unit of normalised force; > 0), analytic."""
    _, num, den = force_velocity(f, q, fiso, lce, mp)
    return num / den


@ijit
def ce_update(lce, v, zn, zd, dt, vmtc):
    """The CE length after one step (docs/model.md#step-accuracy):

        lce + dt (v + w vmtc) / D,   D = (1 + z + z^2) / (1 + z),   w = D - 1.

    v = dlce/dt at the step's start (force_velocity).  z = -dt dv/dlce >= 0 is the
    step's stiffness, its tendon part z = dt (dv/df) 2 kse lse / (q Fmax) (the
    length dependence of q and F_isom adds a few % and is left out), 0 where the
    tendon is slack; it comes as zn / zd (zd > 0), so the step divides once.  vmtc
    is dl_mtc/dt (m/s) over the step: simulate passes the joint's speed times the
    moment arm, the isometric kernels 0 (see Accuracy).

    Why this step.  Explicit Euler (lce + dt v) multiplies a deviation by 1 - z per
    step: it alternates for z > 1 and diverges for z > 2, the chatter.  At 1 ms z
    is ~0.2 for recruited units, but for resting ones (q = q0) lengthened at 20 and
    29 deg/s it is 1.5 and 2.9, and beyond f_lin 10-40.  This step is linearly
    implicit Euler, lce + dt v / (1 - dt J_w), with the Jacobian weighted
    J_w = J z / (1 + z) (a W-method: first order with any Jacobian).  It multiplies
    a deviation by 1 / (1 + z + z^2), in (0, 1] for every z: no alternation,
    L-stable.  It stops short of the linearised v = 0 (D >= z), so on the eccentric
    branch, where v is convex in lce, a taut tendon being lengthened cannot go
    slack in one step.  For z << 1 it is explicit Euler (the paper's method) to
    O(z^3) per step.

    Accuracy.  Under lengthening at speed u with l_mtc held over the step
    (vmtc = 0), the step settles where v = u D: the tendon lags by (D - 1) / z =
    z / (1 + z) of one step's l_mtc motion.  That is O(z^2) for z << 1 (recruited
    units at 20 deg/s: 0.07 % of their force at 1 ms, second order in dt) but ~7 %
    for resting units (z grows to ~10 at the lagged state; first order).  Plain linearly implicit
    Euler (D = 1 + z) lags a whole step, O(z): 5-10x more for recruited units.
    Integrating exactly with l_mtc held, which sub-stepping converges to, gives
    D = z / (1 - exp(-z)) = 1 + z/2 + ... (half a step's lag for small z: the held
    l_mtc is a staircase): worse for z < 1, alike beyond; sub-stepping would also need
    ~z/2 sub-steps (~20 beyond f_lin) for the whole pass, or a per-unit count that
    does not vectorise.  With vmtc = u given, w vmtc is Rosenbrock's time-derivative
    term and the steady state v = u is exact for every z.

    Branch-free, one division: lce + dt (v zd (zd + zn) + vmtc zn^2) / (zd^2 + zd zn + zn^2).
    With force_velocity's common denominators the contraction pass takes 8 divisions
    per unit and step (explicit Euler's took 11)."""
    return lce + dt * (v * zd * (zd + zn) + vmtc * zn * zn) / (zd * zd + zd * zn + zn * zn)


@ijit
def apply_common_input(i, k, e, keys, ci, mp):
    """Trial i's excitations e (M,) with the common input for step k
    (docs/model.md#decision-common-synaptic-input), in place: each muscle's filter (biquad_step,
    written out on ci's elements) advances by one white sample, and e[m] = clip(E_m (1 + sd y_m), 0,
    E_MAX).  Called by the trial loops (run_muscles, simulate) before
    muscles_step_trial, so the unit kernel sees one excitation per muscle either
    way.  Inlined into the trial loop, where no unit loop competes for registers;
    keys and ci are indexed in full rather than sliced (no per-step views).  Its
    cost, bench (b'): ~+0.5 % of the muscle kernel (the filter's design, not this,
    was the earlier 2-thread cost: see common_input_filter)."""
    n0, n1 = common_pair(keys[i, 0, 0], np.uint64(k))
    b0, b1, b2, a1, a2 = mp[P_CI_B0], mp[P_CI_B1], mp[P_CI_B2], mp[P_CI_A1], mp[P_CI_A2]
    sd, rho, emax = mp[P_CI_SD], mp[P_CI_RHO], mp[P_EMAX]
    for m in range(e.shape[0]):
        x = n0 if m == 0 else common_white(keys, i, m, np.uint64(k), n0, n1, rho)
        z0, z1 = ci[i, m, 0], ci[i, m, 1]
        y = b0 * x + z0
        ci[i, m, 0] = b1 * x - a1 * y + z1
        ci[i, m, 1] = b2 * x - a2 * y
        e[m] = min(max(e[m] * (1.0 + sd * y), 0.0), emax)


@ijit
def rate_units(nu, em, rte, st, i, m, gain, mfr, frmax, t_end, pulse):
    """A rate-mode muscle's discharge pass (the internal model's: continuous
    stimulation at the noise-free mean rate, no discharges) at excitation em, over
    its units 0 .. nu - 1: thresholds rte[m], and the rows of st (UnitState) at [i, m]
    (indexed in full, as contract_units does); branch-free (select), so the loop
    vectorises."""
    for u in range(nu):
        r = rte[m, u]
        on = em >= r
        st.n[i, m, u] = select(on, 0.5 * min(gain * (em - r) + mfr, frmax) / frmax, 0.0)
        st.tn[i, m, u] = select(on, t_end, np.inf)
        st.out_s[i, m, u] = 0
        st.out_j[i, m, u] = select(pulse, 0.0, st.out_j[i, m, u])


@ijit
def contract_units(nu, dt, lm, vm, st, fmax, kse, i, m, mp):
    """The contraction pass of one muscle's units 0 .. nu - 1 (docs/model.md#motor-unit):
    gamma by explicit Euler, active state, tendon force, CE velocity and the CE's
    step (ce_update), at musculotendon length lm (m) moving at vm (m/s); the state
    rows of st (UnitState) at [i, m] are updated in place (indexed in full, not
    through row views, which would take a reference count each per step).  Branch-free, so it
    vectorises; each unit's arithmetic is its own (no lane depends on another)."""
    slack, cmax, t_act, t_rel = mp[P_SLACK], mp[P_C], mp[P_TAU_ACT], mp[P_TAU_REL]
    qrest = mp[P_QREST]
    for u in range(nu):
        lce = st.l[i, m, u]
        gamma = st.g[i, m, u]
        lse = lm - lce - slack
        fse = kse[m, u] * lse * lse
        fse = select(lse <= 0.0, 0.0, fse)  # written so a NaN length stays NaN (the guard sees it)
        fiso = force_length(lce, mp)
        q = active_state(gamma, lce, mp)
        fq = q * fmax[m, u]
        f = fse / fq
        v, num, den = force_velocity(f, q, fiso, lce, mp)
        # the step's stiffness z = zn / zd = -dt dv/dlce = dt (dv/df) 2 kse lse / (q Fmax),
        # 0 where the tendon is slack (again so a NaN length stays NaN)
        zn = dt * num * (2.0 * kse[m, u] * lse)
        zn = select(lse <= 0.0, 0.0, zn)
        zd = den * fq
        cn = cmax * st.n[i, m, u]
        tau = select(cn >= gamma, t_act, t_rel)
        st.g[i, m, u] = gamma + dt * (cn - gamma) / tau + st.out_j[i, m, u]  # "interval": + 0.0, exactly gamma's step
        # a resting unit (q <= qrest; never with the paper's q0 floor, qrest = -1):
        # no force, and its CE follows l_mtc with the tendon at slack (f, v above
        # are 0/0 there and discarded by the select, which keeps the loop SIMD)
        rest = q <= qrest
        lnew = ce_update(lce, v, zn, zd, dt, vm)
        st.l[i, m, u] = select(rest, lm + dt * vm - slack, lnew)
        st.out_q[i, m, u] = q
        st.out_f[i, m, u] = select(rest, 0.0, fse)


@ijit
def force_sum(fv):
    """A muscle's force: its units' tendon forces summed in unit order (an ordered
    loop, so the rounding does not depend on vector width)."""
    total = 0.0
    for u in range(fv.shape[0]):
        total += fv[u]
    return total


@jit
def muscles_step_trial(i, t, dt, e, lmtc, vmtc, mus, st, force):
    """Trial i's muscles by one step dt from time t (s).

    e, lmtc, vmtc, force: (M,) excitation, musculotendon length (m) and its rate over
    the step (m/s; 0 where it is held), muscle force (N, the sum of the units'
    tendon forces at the step's start).  mus: MuscleIn; st:
    UnitState, whose (T, M, U) arrays are updated in place at [i].

    Discharge process (docs/model.md#discharge-process): while E >= RTE the unit fires at
    FR = min(g (E - RTE) + mfr, FR_max); at each discharge the next ISI is
    (1/FR)(1 + cv xi) (cv: the muscle's isi_cv, or with pool.isi_cv_model
    "moritz2005" isi_cv_moritz of the unit's drive E - RTE, docs/model.md#decision-drive-dependent-isi-cv),
    floored at the refractory period, and the halved normalised
    rate nFR = (1/ISI)/FR_max/2 is held until the next discharge.  Discharges whose
    time falls in [t, t + dt) act within this step.
    DECISION (docs/model.md#decision-first-discharge-phase): a unit recruited during a run has
    nFR = 0 until its first discharge, which falls at a uniformly random phase of
    its first ISI, so units never start in lockstep.

    Stimulation (docs/model.md#stimulation-pulse): under pool.stimulation "pulse"
    (mp[P_STIM] = STIM_PULSE) a discharge holds no nFR: gamma rises by mp[P_PULSE_JUMP]
    (times pool.pulse_area's factor, pulse_gain) in the step it falls in and otherwise decays with tau_rel (a unit recruited at t = 0
    keeps its initial held nFR until its first discharge); out_s counts the step's
    discharges.

    Common input (docs/model.md#decision-common-synaptic-input, when mp[P_CI_SD] > 0): the callers have
    already replaced each muscle's E by E (1 + sd y) (apply_common_input).

    Contraction (docs/model.md#motor-unit): Ca2+ gamma by explicit Euler with
    tau_act/tau_rel, active state q(gamma, lce), tendon force from lse, CE velocity
    from the force-velocity relation at f = F_se / (q Fmax), and the CE length by
    the stabilised step of ce_update (docs/model.md#step-accuracy).

    Two passes over the units: the discharges (scalar; a unit fires every ~25-125
    steps, so the branch is rarely taken), then the contraction, which is
    branch-free and vectorises; the force sum is a third, ordered loop so its
    rounding does not depend on vector width.
    """
    rte, fmax, kse, keys, mp = mus.rte, mus.fmax, mus.kse, mus.keys, mus.mp
    n, tn, c, out_s, out_j = st.n, st.tn, st.c, st.out_s, st.out_j
    g, l, out_f, out_q = st.g, st.l, st.out_f, st.out_q
    gain, mfr, frmax, refr = mp[P_GAIN], mp[P_MFR], mp[P_FRMAX], mp[P_REFR]
    # pool.stimulation (docs/model.md#stimulation-pulse): under "pulse" each discharge
    # raises gamma by jump (mol/l; times pool.pulse_area's factor) after the step it falls
    # in, no nFR held between them; under "interval" the held nFR is the stimulation (the paper)
    pulse = mp[P_STIM] == STIM_PULSE
    jump = mp[P_PULSE_JUMP]
    t_end = t + dt
    nu = rte.shape[1]
    moritz = mp[P_CV_MODEL] == CV_MORITZ2005
    rec_t = st.ts.shape[0] == n.shape[0]
    for m in range(rte.shape[0]):
        em = e[m]
        lm = lmtc[m]
        rv, kv, nv, tv, cnt, sv, jv = rte[m], keys[i, m], n[i, m], tn[i, m], c[i, m], out_s[i, m], out_j[i, m]
        cv = mus.isi_cv[m]
        rate = mus.rate_mode[m] != 0
        # a Hill-only muscle (the internal model's): continuous stimulation at the
        # noise-free mean rate, no discharges
        if rate:
            rate_units(nu, em, rte, st, i, m, gain, mfr, frmax, t_end, pulse)
        for u in range(0 if rate else nu):
            spiked = 0
            r = rv[u]
            if em >= r:
                tnu = tv[u]
                if tnu < t_end or tnu == np.inf:
                    fr = min(gain * (em - r) + mfr, frmax)
                    if tnu == np.inf:  # newly recruited: random first phase
                        tnu = t + phase_uniform(kv[u], cnt[u]) / fr
                        cnt[u] += _ONE
                        nv[u] = 0.0
                    cvu = isi_cv_moritz(em - r, mp) if (moritz and cv > 0.0) else cv
                    while tnu < t_end:
                        if rec_t:  # the discharge's time within the step (the EMG's MUAP onset)
                            st.ts[i, m, u] = tnu
                        xi = std_normal(kv[u], cnt[u])
                        cnt[u] += _ONE
                        isi = max((1.0 + cvu * xi) / fr, refr)
                        nv[u] = 0.5 / (isi * frmax)
                        tnu += isi
                        spiked += 1
                    if pulse and spiked:  # no held stimulation once the pulses start
                        nv[u] = 0.0
                        jv[u] = jump * pulse_gain(em - r, cv, mp) * spiked
                    tv[u] = tnu
            else:
                tv[u] = np.inf
                nv[u] = 0.0
            sv[u] = spiked
            if pulse and not spiked:
                jv[u] = 0.0
        contract_units(nu, dt, lm, vmtc[m], st, fmax, kse, i, m, mp)
        force[m] = force_sum(out_f[i, m])


@jit
def step_muscles(t, dt, e, lmtc, rte, fmax, kse, keys, mp, g, l, n, tn, c,
                 out_f, out_q, out_s, force):
    """All trials' muscles by one step, one trial after another (the unit kernel on
    its own, for tests; the arrays are MuscleIn's and UnitState's, in their order;
    without the common input, which needs its filter state across steps).  Not a
    parallel kernel: numba's parallel lowering compiled the unit kernel into a gufunc
    a second time (9.8 s of a cold test worker's compiling), for calls of one step of
    a few trials each.

    e, lmtc, force: (T, M); keys, g (gamma, mol/l), l (lce, m), n (nFR), tn (next
    discharge time, s; inf = not recruited), c (draw counter, uint64),
    out_f (tendon force, N), out_q (active state), out_s (discharged, uint8): (T, M, U)."""
    mus = MuscleIn(rte, fmax, kse, keys, mp, np.full(rte.shape[0], mp[P_CV]), np.zeros(rte.shape[0], np.uint8))
    # no common input here, no discharge times (numba's constructor takes no defaults: every field given)
    st = UnitState(g, l, n, tn, c, out_f, out_q, out_s, np.zeros(g.shape), np.zeros((0, e.shape[1], 2)),
                   np.zeros((0, 0, 0)))
    for i in range(e.shape[0]):
        muscles_step_trial(np.int64(i), t, dt, e[i], lmtc[i], np.zeros(e.shape[1]), mus, st, force[i])


@pjit
def run_muscles(nsteps, dt, e, lmtc, mus, st, force_hist):
    """The muscle kernel alone for nsteps at constant e and lmtc (T, M): the
    muscles' share of the cost floor.  mus: MuscleIn; st: UnitState (updated in
    place); force_hist: (T, M, nsteps)."""
    nt = e.shape[0]
    ci = st.ci
    use_ci = mus.mp[P_CI_SD] > 0.0 and ci.shape[0] == nt
    for i in prange(nt):
        force = np.empty(e.shape[1])
        vzero = np.zeros(e.shape[1])
        ei = np.empty(e.shape[1])
        for k in range(nsteps):
            for m in range(e.shape[1]):
                ei[m] = e[i, m]
            if use_ci:
                apply_common_input(i, k, ei, mus.keys, ci, mus.mp)
            muscles_step_trial(np.int64(i), k * dt, dt, ei, lmtc[i], vzero, mus, st, force)
            for m in range(e.shape[1]):
                force_hist[i, m, k] = force[m]


@jit
def run_muscles_along(dt, e, lmtc, vmtc, mus, st, force):
    """Trial 0 of mus/st along given inputs, for the controller's internal model:
    e, lmtc (m), vmtc (m/s) and the output force (N) are (nsteps, M); step k uses
    row k and writes the force at its start."""
    f = np.empty(e.shape[1])
    for k in range(e.shape[0]):
        muscles_step_trial(np.int64(0), k * dt, dt, e[k], lmtc[k], vmtc[k], mus, st, f)
        for m in range(e.shape[1]):
            force[k, m] = f[m]



@ijit
def tabled_damping(i, m, lm, mus, st, passive_l, k, na):
    """Muscle m's force-velocity damping (N s/m) at musculotendon length lm, at the
    start of a step of trial i: the sum over its units whose tendon is taut and which
    are not resting (q > qrest: a resting unit has no force,
    docs/model.md#resting-active-state) of q Fmax / (dv/df) (force_velocity's slope),
    the force a unit gains per m/s of lengthening at its state, in unit order.  The
    units from na on are on the plan's passive run (kernels.muscles_step_tabled): at its
    CE length passive_l[k] and gamma 0; with na = U (run_muscles_along_damping) every
    unit's state is read and passive_l is not."""
    mp = mus.mp
    slack, qrest = mp[P_SLACK], mp[P_QREST]
    b = 0.0
    for u in range(mus.rte.shape[1]):
        lce = st.l[i, m, u] if u < na else passive_l[k, m, u]
        gam = st.g[i, m, u] if u < na else 0.0
        lse = lm - lce - slack
        q = active_state(gam, lce, mp)
        if lse > 0.0 and q > qrest:  # a resting unit (q <= qrest) has no force, so no damping
            fq = q * mus.fmax[m, u]
            _, num, den = force_velocity(mus.kse[m, u] * lse * lse / fq, q, force_length(lce, mp), lce, mp)
            b += fq * den / num
    return b


@jit
def run_muscles_along_damping(dt, e, lmtc, vmtc, mus, st, force, damping):
    """run_muscles_along, also writing each muscle's force-velocity damping (N s/m)
    at each step's start into damping (nsteps, M) (tabled_damping over every unit).
    In the steady state the CE moves with l_mtc, so this is -dF/dv_mtc of the muscle
    at fixed excitation; r^2 times it is the muscle's share of the joint's damping
    (movement.cocontraction_schedule)."""
    f = np.empty(e.shape[1])
    nu = mus.rte.shape[1]
    for k in range(e.shape[0]):
        for m in range(e.shape[1]):
            damping[k, m] = tabled_damping(0, m, lmtc[k, m], mus, st, st.l, 0, nu)  # na = U: st.l unread
        muscles_step_trial(np.int64(0), k * dt, dt, e[k], lmtc[k], vmtc[k], mus, st, f)
        for m in range(e.shape[1]):
            force[k, m] = f[m]
