"""The compiled side of the controllers and the resistive fields: what the closed loop
(``kernels.simulate``) calls each step, one function per kind.

* A controller sets the two muscles' excitations ``e`` from the step's joint state:
  :func:`control_excitations` dispatches on ``ControlIn.kind`` (``CTRL_*``) to the
  kind's function (:func:`constant_excitations`, :func:`movement_excitations`).
* A resistive field's torque (N m) is a function of its level, one constant of its
  kind (SI units), the joint angle (rad) and its speed (rad/s):
  :func:`field_torque_of` dispatches on the kind's code (``FIELD_*``) to the kind's
  function.  Each has a NumPy twin in :mod:`neuroelbow.fields`, which the plan's
  feed-forward compensates.

The kinds' codes are defined here, next to their functions; the loop's input groups
(:mod:`neuroelbow.kernel_inputs`) check a controller's codes against CTRL_KINDS and
FIELD_KINDS before it is compiled.  The functions are inlined into the loop
(``ijit``): a kind costs nothing when another kind runs.  Adding a field kind:
a ``FIELD_*`` code in FIELD_KINDS, its ``*_torque`` function and its branch in
field_torque_of; then its class in neuroelbow.fields (docs/design.md#adding-a-resistive-field).
"""

from __future__ import annotations

import math

import numpy as np

from .jit import ijit, jit

# numba's cache checks only this file: the files whose values the compiled code below
# bakes in, by SHA-256 (tests/test_kernels.py keeps it current)
SOURCES_SHA256 = {
    "jit.py": "d8dafe282fab60b5d33c05295dfaa5c9ef238c23a27e4c426baf21b36985c109",
}

# --- controller kinds: a ControlIn.kind; control_excitations has a branch for each -----
CTRL_CONSTANT, CTRL_MOVEMENT = 0, 1
CTRL_KINDS = (CTRL_CONSTANT, CTRL_MOVEMENT)

# --- field kinds: a ControlIn.field_kind; field_torque_of has a branch for each ------
FIELD_NONE, FIELD_COULOMB, FIELD_VISCOUS, FIELD_LOAD, FIELD_ELASTIC = 0, 1, 2, 3, 4
FIELD_KINDS = (FIELD_NONE, FIELD_COULOMB, FIELD_VISCOUS, FIELD_LOAD, FIELD_ELASTIC)


# ======================================================================================
# Resistive fields
# ======================================================================================
@ijit
def load_torque(level, const, th, om):
    """-level (N m) at every angle and speed."""
    return -level


@ijit
def coulomb_torque(level, const, th, om):
    """-level tanh(om / const), const the smoothing speed omega0 (rad/s)."""
    return -level * math.tanh(om / const)


@ijit
def viscous_torque(level, const, th, om):
    """-level om, level in N m s/rad."""
    return -level * om


@ijit
def elastic_torque(level, const, th, om):
    """-level (th - const), level in N m/rad, const the rest angle theta0 (rad)."""
    return -level * (th - const)


@ijit
def field_torque_of(kind, level, const, th, om):
    """The torque (N m) of a field of kind FIELD_* at joint angle th (rad) and speed om
    (rad/s); neuroelbow.fields holds each kind's twin."""
    if kind == FIELD_LOAD:
        return load_torque(level, const, th, om)
    elif kind == FIELD_COULOMB:
        return coulomb_torque(level, const, th, om)
    elif kind == FIELD_VISCOUS:
        return viscous_torque(level, const, th, om)
    elif kind == FIELD_ELASTIC:
        return elastic_torque(level, const, th, om)
    return 0.0


# ======================================================================================
# Controllers
# ======================================================================================
@jit
def interp_excitation(force, lmtc, table, l0, dl, df):
    """Excitation giving mean force `force` (N) at musculotendon length lmtc (m), by
    bilinear interpolation in table (NL, NF): rows are lengths l0 + i dl, columns
    forces j df (the inverse static force-excitation relation)."""
    nl, nf = table.shape
    x = (lmtc - l0) / dl
    x = min(max(x, 0.0), nl - 1.000001)
    i = int(x)
    fx = x - i
    y = force / df
    y = min(max(y, 0.0), nf - 1.000001)
    j = int(y)
    fy = y - j
    a = table[i, j] * (1 - fy) + table[i, j + 1] * fy
    b = table[i + 1, j] * (1 - fy) + table[i + 1, j + 1] * fy
    return a * (1 - fx) + b * fx


@jit
def interp_excitation_many(force, lmtc, table, l0, dl, df):
    """interp_excitation over flat arrays force (N) and lmtc (m), of one length."""
    out = np.empty(force.shape[0])
    for j in range(force.shape[0]):
        out[j] = interp_excitation(force[j], lmtc[j], table, l0, dl, df)
    return out


@ijit
def constant_excitations(i, e0, e):
    """CTRL_CONSTANT: trial i's excitations e0[i] (ControlIn.e0) at every step."""
    for m in range(e.shape[0]):
        e[m] = e0[i, m]


@ijit
def movement_excitations(k, off, th, om, lm, r_flex, r_ext, plan, fb, inv, buf_th, buf_om, e):
    """CTRL_MOVEMENT at step k of a trial whose plan rows start at off: the
    feed-forward torque plus the optional delayed PD feedback on the angle and speed
    errors, split into flexor and extensor forces above a co-contraction force, each
    mapped to an excitation through the inverse static relation (docs/model.md#movement;
    built by movement.build_inputs).  plan, fb, inv: ControlIn's PlanIn, FeedbackIn and
    InverseIn; buf_th, buf_om: the trial's delay lines (rows of Outputs.buf_angle /
    buf_speed), written here."""
    ndelay = buf_th.shape[0]
    slot = k % ndelay
    buf_th[slot] = th
    buf_om[slot] = om
    tau = plan.torque[off + k]
    if fb.on and k >= ndelay - 1:
        kd_ = off + k - (ndelay - 1)
        old = (k + 1) % ndelay
        gain = plan.gain[off + k] if plan.gain.size else 1.0
        tau += gain * (fb.kp * (plan.angle[kd_] - buf_th[old])
                       + fb.kd * (plan.speed[kd_] - buf_om[old]))
    f_cc = plan.cc[off + k] if plan.cc.size else plan.f_cc
    ff = f_cc + (tau / r_flex if tau > 0.0 else 0.0)
    fe = f_cc + (-tau / r_ext if tau < 0.0 else 0.0)
    tp = plan.torque[off + k]
    if plan.e.shape[1] and tau == tp:
        # the dynamic feed-forward alone (feedback off, or adding nothing yet)
        e[0] = plan.e[0, off + k]
        e[1] = plan.e[1, off + k]
    else:
        e[0] = interp_excitation(ff, lm[0], inv.table, inv.l0, inv.dl, inv.df)
        e[1] = interp_excitation(fe, lm[1], inv.table, inv.l0, inv.dl, inv.df)
        if plan.e.shape[1]:
            # the dynamic feed-forward plus what feedback changes: the table's
            # excitation at plan + feedback force less that at the plan's force
            fpf = f_cc + (tp / r_flex if tp > 0.0 else 0.0)
            fpe = f_cc + (-tp / r_ext if tp < 0.0 else 0.0)
            e[0] = min(max(plan.e[0, off + k] + (e[0] - interp_excitation(
                fpf, lm[0], inv.table, inv.l0, inv.dl, inv.df)), 0.0), 100.0)
            e[1] = min(max(plan.e[1, off + k] + (e[1] - interp_excitation(
                fpe, lm[1], inv.table, inv.l0, inv.dl, inv.df)), 0.0), 100.0)


@ijit
def control_excitations(kind, i, k, off, th, om, lm, r_flex, r_ext, e0, plan, fb, inv, buf_th, buf_om, e):
    """The excitations e of trial i at step k from its controller of kind CTRL_* (the
    groups of ControlIn, passed one by one: numba's parallel loop takes flat tuples)."""
    if kind == CTRL_CONSTANT:
        constant_excitations(i, e0, e)
    elif kind == CTRL_MOVEMENT:
        movement_excitations(k, off, th, om, lm, r_flex, r_ext, plan, fb, inv, buf_th, buf_om, e)
