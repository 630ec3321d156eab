"""What the controller knows of a vehicle, identified from its compiled MuJoCo model.

At a reference pose (the free joint at the origin, level), over the vehicle's bodies (the free
body's subtree):

* mass ``m = sum m_b``; centre of mass ``c = sum m_b x_b / m`` (MuJoCo's ``xipos``);
* inertia about ``c`` in body axes, each body's principal inertia rotated by its inertial frame
  (``ximat``: ``body_iquat`` composed with the body's pose) and moved by the parallel-axis theorem::

      J = sum_b R_b diag(I_b) R_b^T + m_b (|r_b|^2 1 - r_b r_b^T),   r_b = x_b - c

* the allocation ``B`` (4, n): actuator ``i``'s generalized force per unit control on the free
  joint (``actuator_moment`` times its fixed gain) is a world force ``F`` (= body axes at the
  reference pose) and a body-axes torque about the body origin ``tau_o``; about the centre of mass
  ``tau_c = tau_o - c x F``, and ``B[:, i] = [F_z, tau_c]``.

A vehicle the cascade cannot fly is refused with :class:`VehicleError` (one line): an actuator that
pushes sideways or is not a force actuator, joints inside the airframe, or actuators that do not
span thrust plus three independent torques (rank of ``B`` below 4).

An actuator's control is limited as MuJoCo limits it (``actuator_ctrllimited``; unlimited: +-inf).
MuJoCo (``autolimits``) leaves unlimited an actuator whose ``ctrlrange`` is empty, ``lo >= hi``:
``0 0``, its default, means no range, but any other empty range is a mistake in the file and refused.
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..model.vehicle import Vehicle
from .errors import ScenarioError

#: Relative size below which a lateral force counts as zero.
TOLERANCE = 1e-9
#: Smallest singular value of the row-scaled allocation that counts as an independent direction.
RANK_TOLERANCE = 1e-6
#: Actuator dynamics whose steady state passes the control through (force = gain * control).
PASS_THROUGH = tuple(
    int(d) for d in (mujoco.mjtDyn.mjDYN_NONE, mujoco.mjtDyn.mjDYN_FILTER, mujoco.mjtDyn.mjDYN_FILTEREXACT)
)


class VehicleError(ScenarioError):
    """The vehicle's model cannot be flown by the cascade; the message is one line."""


def subtree(m: mujoco.MjModel, root: int) -> list[int]:
    """Body ids of ``root`` and all its descendants."""
    out = [root]
    for b in range(root + 1, m.nbody):
        if m.body_parentid[b] in out:
            out.append(b)
    return out


def free_joint_of(m: mujoco.MjModel, body: int) -> int:
    """The free joint of ``body`` (the vehicle's root)."""
    free = int(mujoco.mjtJoint.mjJNT_FREE)
    joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] == body and int(m.jnt_type[j]) == free]
    if len(joints) != 1:
        raise VehicleError(f"body {m.body(body).name!r} has {len(joints)} free joints, not one")
    return joints[0]


def reference_data(m: mujoco.MjModel, root: int) -> mujoco.MjData:
    """An ``MjData`` at the reference pose (free joint at the origin, level), forward dynamics done."""
    d = mujoco.MjData(m)
    qa = m.jnt_qposadr[free_joint_of(m, root)]
    d.qpos[qa : qa + 7] = [0, 0, 0, 1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    return d


def mass_properties(m: mujoco.MjModel, d: mujoco.MjData, bodies: list[int]) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass (3,) and inertia about it (3, 3) of ``bodies`` in ``d``'s world axes."""
    masses = m.body_mass[bodies]
    mass = float(masses.sum())
    com = masses @ d.xipos[bodies] / mass
    J = np.zeros((3, 3))
    for b, mb in zip(bodies, masses):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        J += R @ np.diag(m.body_inertia[b]) @ R.T + mb * (r @ r * np.eye(3) - np.outer(r, r))
    return mass, com, 0.5 * (J + J.T)


def moments(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """Dense ``actuator_moment`` (nu, nv) from MuJoCo's sparse rows (dense already before MuJoCo 3.2.5)."""
    if not hasattr(d, "moment_rownnz"):
        return np.asarray(d.actuator_moment, dtype=float).reshape(m.nu, m.nv).copy()
    out = np.zeros((m.nu, m.nv))
    for i in range(m.nu):
        adr, nnz = d.moment_rowadr[i], d.moment_rownnz[i]
        out[i, d.moment_colind[adr : adr + nnz]] = d.actuator_moment[adr : adr + nnz]
    return out


def allocation(m: mujoco.MjModel, d: mujoco.MjData, root: int, com: np.ndarray) -> np.ndarray:
    """``B`` (4, nu) of the module docstring, after checking each actuator is a force along body z."""
    va = m.jnt_dofadr[free_joint_of(m, root)]
    moment = moments(m, d)
    B = np.zeros((4, m.nu))
    for i in range(m.nu):
        name = (m.actuator(i).name or f"actuator {i}").removeprefix(m.body(root).name)
        if (
            m.actuator_gaintype[i] != mujoco.mjtGain.mjGAIN_FIXED
            or m.actuator_biastype[i] != mujoco.mjtBias.mjBIAS_NONE
        ):
            raise VehicleError(
                f"actuator {name!r} is not a force actuator (a gain of its control, no bias: motor, general)"
            )
        if int(m.actuator_dyntype[i]) not in PASS_THROUGH:
            raise VehicleError(f"actuator {name!r}: its dynamics do not pass the control through (none or filter)")
        g = m.actuator_gainprm[i, 0] * moment[i, va : va + 6]
        force, torque = g[:3], g[3:] - np.cross(com, g[:3])
        if np.hypot(force[0], force[1]) > TOLERANCE * float(np.linalg.norm(g)):
            raise VehicleError(f"actuator {name!r} pushes along body x or y; the model has thrust along body z only")
        B[:, i] = [force[2], *torque]
    return B


def check_rank(names: list[str], B: np.ndarray) -> None:
    """Refuse actuators that cannot produce thrust and three independent torques: ``B`` with its rows
    scaled to unit length (each wrench component in its own unit) must have four singular values above
    :data:`RANK_TOLERANCE`."""
    if len(names) < 4:
        listed = ", ".join(names) or "none"
        raise VehicleError(f"{len(names)} actuators ({listed}): thrust and three torques need at least four")
    norms = np.linalg.norm(B, axis=1)
    scaled = B / np.where(norms > 0, norms, 1.0)[:, None]
    _, sv, Vt = np.linalg.svd(scaled.T, full_matrices=True)
    rank = int(np.sum(sv > RANK_TOLERANCE))
    if rank < 4:
        lost = Vt[-1] if len(sv) >= 4 else Vt[rank]  # a wrench direction no control produces
        axes = " and ".join(n for n, c in zip(("thrust", "tau_x", "tau_y", "tau_z"), lost) if abs(c) > 1e-6)
        raise VehicleError(
            f"the actuators ({', '.join(names)}) span only {rank} of thrust and three torques: "
            f"{axes} are not independent"
        )


def identify(m: mujoco.MjModel, d: mujoco.MjData, root: int, name: str, source: str) -> Vehicle:
    """The :class:`~vtol_mj.model.vehicle.Vehicle` of the free body ``root`` and its subtree in ``m``, from ``d``
    at the reference pose (:func:`reference_data`); actuator names without the prefix of ``root``'s name,
    which an attached model's elements carry."""
    bodies = subtree(m, root)
    inner = [m.joint(j).name or str(j) for j in range(m.njnt) if m.jnt_bodyid[j] in bodies[1:]]
    if inner or m.body_jntnum[root] != 1:
        raise VehicleError(
            f"joints inside the airframe ({', '.join(inner) or 'on its root'}): vtol-mj flies rigid vehicles"
        )
    mass, com, J = mass_properties(m, d, bodies)
    if not mass > 0:
        raise VehicleError("the vehicle has no mass")
    B = allocation(m, d, root, com)
    actuators = tuple((m.actuator(i).name or str(i)).removeprefix(m.body(root).name) for i in range(m.nu))
    check_rank(list(actuators), B)
    limited = m.actuator_ctrllimited.astype(bool)
    lo, hi = m.actuator_ctrlrange.T
    empty = np.flatnonzero(~limited & (lo >= hi) & ((lo != 0) | (hi != 0)))
    if len(empty):
        i = empty[0]
        raise VehicleError(
            f"actuator {actuators[i]!r}: ctrlrange {lo[i]:g} {hi[i]:g} is empty (lo >= hi), which MuJoCo takes as no "
            f"limit: give lo < hi, or no ctrlrange for an unlimited actuator"
        )
    ranges = np.where(limited[:, None], m.actuator_ctrlrange, [-np.inf, np.inf])
    vehicle = Vehicle(
        name=name,
        mass=mass,
        inertia=tuple(tuple(float(v) for v in row) for row in J),
        com=tuple(float(v) for v in com),  # type: ignore[arg-type]
        allocation=tuple(tuple(float(v) for v in row) for row in B),
        ctrl_range=tuple(tuple(float(v) for v in row) for row in ranges),
        actuators=actuators,
        source=source,
    )
    hover = vehicle.hover_ctrl
    if np.any(hover < ranges[:, 0] - 1e-9) or np.any(hover > ranges[:, 1] + 1e-9):
        raise VehicleError(
            f"cannot hover: m g = {vehicle.hover_thrust:.4g} N needs controls "
            f"[{', '.join(f'{c:.4g}' for c in hover)}], outside the actuators' ctrlrange"
        )
    return vehicle
