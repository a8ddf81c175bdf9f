"""The differentiable template model of the contact-proposal method, built from an env's MjModel.

* The **robot is kinematic**: its joint positions integrate the commanded joint velocities
  (``q' = q + dt * u``) and the link poses come from forward kinematics
  (:class:`dexenvs.kinematics.TorchKinematics`). Nothing pushes back on it.
* The **object is a rigid body** with the model's mass and inertia, moved only by gravity and the
  proposed contact forces: semi-implicit Euler on the linear and angular velocity (world frame,
  with the gyroscopic term), then the position, and a first-order quaternion update followed by
  normalisation.
* The **table is a contact partner** like any link: its contact point lies on the table plane.

No MuJoCo call happens here after construction; every function is out-of-place torch arithmetic
over a leading batch dimension, so rollouts are differentiable end to end (double backward
included, which the Gauss-Newton products need).

Shapes: ``B`` rollouts, ``n`` robot joints, ``K`` contact pairs (links, then the table).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from dexenvs.kinematics import TorchKinematics

_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_FREE = int(mujoco.mjtJoint.mjJNT_FREE)


# ------------------------------------------------------------------------ quaternions
def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (w, x, y, z) quaternions, broadcasting over leading dims."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotate(mat: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``mat @ v`` for (..., 3, 3) and (..., 3)."""
    return (mat * v.unsqueeze(-2)).sum(-1)


# ------------------------------------------------------------------------ shapes
@dataclass(frozen=True)
class Shape:
    """A collision primitive in its body's frame: a box (``size`` = half extents), a capsule
    (``size`` = radius, half length along local z) or a sphere (``size[0]`` = radius)."""

    kind: str
    pos: np.ndarray
    mat: np.ndarray
    size: np.ndarray


def _shapes(model: mujoco.MjModel, body: int) -> list[Shape]:
    out = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body or (model.geom_contype[g] == 0
                                            and model.geom_conaffinity[g] == 0):
            continue
        kind = {_BOX: "box", _CAPSULE: "capsule", _SPHERE: "sphere"}.get(int(model.geom_type[g]))
        if kind is None:
            continue
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, model.geom_quat[g])
        out.append(Shape(kind, model.geom_pos[g].copy(), mat.reshape(3, 3), model.geom_size[g]
                         .copy()))
    return out


def box_sdf(points: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Signed distance of points (..., 3), in the box's frame, to a box of half extents."""
    d = points.abs() - half
    outside = torch.clamp(d, min=0).pow(2).sum(-1).add(1e-18).sqrt()
    inside = torch.clamp(d.max(-1).values, max=0)
    return outside + inside


def box_normal(points: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Outward unit normal (box frame) of the face nearest to each point: the axis with the
    largest ``|p| - half`` (a smooth-enough choice away from edges)."""
    d = points.abs() - half
    axis = d.argmax(-1, keepdim=True)
    onehot = torch.zeros_like(points).scatter(-1, axis, 1.0)
    return onehot * torch.sign(points + 1e-12)


def capsule_distance(points: torch.Tensor, radius, half_length) -> torch.Tensor:
    """Signed distance of points (capsule frame, axis z) to a capsule's surface (``radius``
    and ``half_length`` are numbers or tensors broadcasting against ``points[..., 0]``)."""
    beyond = torch.relu(points[..., 2].abs() - half_length)
    return (points[..., 0].pow(2) + points[..., 1].pow(2) + beyond.pow(2)).add(1e-18).sqrt() \
        - radius


# ------------------------------------------------------------------------ state
@dataclass
class State:
    """Template state of a batch of rollouts (all tensors batch-first)."""

    q: torch.Tensor       #: (B, n) robot joint positions
    pos: torch.Tensor     #: (B, 3) object position (its body frame origin = centre of mass)
    quat: torch.Tensor    #: (B, 4) object orientation (w, x, y, z)
    vel: torch.Tensor     #: (B, 3) object linear velocity, world frame
    omega: torch.Tensor   #: (B, 3) object angular velocity, world frame
    qdot: torch.Tensor | None = None  #: (B, n) the joint velocity command that led here


class TemplateModel:
    """The template model of one env: robot joints, contact links, the free object, the table.

    Args:
        model: the env's compiled MjModel.
        robot_joints: names of the robot joints the policy commands (hinges/slides).
        links: body names of the contact links (e.g. the five distal phalanges and the palm).
        object_body: the free body the task moves (its centre of mass must be its frame origin).
        table_z: height of the table top (the table is the plane z = table_z), or None for no
            table partner.
        qpos0: the model qpos the kinematics fills in for joints not commanded.
    """

    def __init__(self, model: mujoco.MjModel, robot_joints: Sequence[str], links: Sequence[str],
                 object_body: str, table_z: float | None, qpos0=None,
                 dtype: torch.dtype = torch.float64,
                 couplings: Sequence[tuple[str, str, float]] = (),
                 extra_bodies: Sequence[str] = ()) -> None:
        self.dtype = dtype
        self.dt = float(model.opt.timestep)  # overwritten by the trainer to the control dt
        jids = [model.joint(j).id for j in robot_joints]
        self.joint_names = tuple(robot_joints)
        self.qpos_index = torch.as_tensor([int(model.jnt_qposadr[j]) for j in jids])
        self.q_low = self._t(model.jnt_range[jids, 0])
        self.q_high = self._t(model.jnt_range[jids, 1])
        self.qpos0 = self._t(model.qpos0 if qpos0 is None else qpos0)
        # coupled joints (follower, driver, ratio): q_follower = ratio * q_driver
        self.coupled_index = torch.as_tensor(
            [int(model.jnt_qposadr[model.joint(f).id]) for f, _, _ in couplings], dtype=torch.long)
        self.coupled_driver = torch.as_tensor(
            [list(robot_joints).index(d) for _, d, _ in couplings], dtype=torch.long)
        self.coupled_ratio = self._t([r for _, _, r in couplings])
        self.kin = TorchKinematics(model, bodies=list(links) + list(extra_bodies), sites=[],
                                   dtype=dtype)
        self.link_names = tuple(links)
        self.extra_names = tuple(extra_bodies)
        self.link_shapes = [_shapes(model, model.body(b).id) for b in links]
        for name, shapes in zip(links, self.link_shapes, strict=True):
            if not shapes:
                raise ValueError(f"contact link {name!r} has no box/capsule/sphere collision geom")
        body = model.body(object_body)
        jnt = [j for j in range(model.njnt) if model.jnt_bodyid[j] == body.id]
        if len(jnt) != 1 or model.jnt_type[jnt[0]] != _FREE:
            raise ValueError(f"object body {object_body!r} must have exactly one free joint")
        if np.abs(model.body_ipos[body.id]).max() > 1e-9:
            raise ValueError(f"object body {object_body!r}: its centre of mass must be at its "
                             f"frame origin, got ipos {model.body_ipos[body.id]}")
        self.object_qpos = int(model.jnt_qposadr[jnt[0]])
        self.object_dof = int(model.jnt_dofadr[jnt[0]])
        self.mass = float(model.body_mass[body.id])
        imat = np.zeros(9)
        mujoco.mju_quat2Mat(imat, model.body_iquat[body.id])
        imat = imat.reshape(3, 3)
        self.inertia = self._t(imat @ np.diag(model.body_inertia[body.id]) @ imat.T)
        shapes = _shapes(model, body.id)
        if len(shapes) != 1 or shapes[0].kind != "box" or np.abs(shapes[0].pos).max() > 1e-9:
            raise ValueError(f"object body {object_body!r} must have one centred box geom")
        self.object_half = self._t(shapes[0].size)
        self.gravity = self._t(model.opt.gravity)
        self.table_z = None if table_z is None else float(table_z)

    def _t(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=float), dtype=self.dtype)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_pairs(self) -> int:
        return len(self.link_names) + (self.table_z is not None)

    # ------------------------------------------------------------------ kinematics
    def full_qpos(self, q: torch.Tensor) -> torch.Tensor:
        """The model qpos (B, nq) of commanded joints ``q`` (B, n): ``qpos0`` elsewhere, the
        coupled joints following their drivers."""
        qpos = self.qpos0.expand(q.shape[0], -1).index_copy(1, self.qpos_index, q)
        if len(self.coupled_index):
            qpos = qpos.index_copy(1, self.coupled_index,
                                   q[:, self.coupled_driver] * self.coupled_ratio)
        return qpos

    def body_poses(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World positions (B, L + E, 3) and rotations (B, L + E, 3, 3): the contact links,
        then the extra bodies."""
        fk = self.kin.forward(self.full_qpos(q))
        return fk.body_pos, fk.body_mat

    def link_poses(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World positions (B, L, 3) and rotation matrices (B, L, 3, 3) of the contact links."""
        pos, mat = self.body_poses(q)
        n = len(self.link_names)
        return pos[:, :n], mat[:, :n]

    def initial_state(self, qpos: np.ndarray, qvel: np.ndarray) -> State:
        """The template state of MuJoCo ``qpos`` / ``qvel`` (arrays of shape (B, nq) and
        (B, nv)): the commanded joints, the object's pose, its world linear velocity and its
        angular velocity turned from the body frame (MuJoCo's free-joint convention) to the
        world frame."""
        qpos = self._t(np.atleast_2d(qpos))
        qvel = self._t(np.atleast_2d(qvel))
        a, d = self.object_qpos, self.object_dof
        quat = qpos[:, a + 3:a + 7]
        omega_body = qvel[:, d + 3:d + 6]
        return State(q=qpos[:, self.qpos_index], pos=qpos[:, a:a + 3], quat=quat,
                     qdot=torch.zeros_like(qpos[:, self.qpos_index]),
                     vel=qvel[:, d:d + 3], omega=rotate(quat_to_mat(quat), omega_body))

    # ------------------------------------------------------------------ dynamics
    def step(self, state: State, qdot: torch.Tensor, points: torch.Tensor,
             forces: torch.Tensor, dt: float | None = None) -> State:
        """One template step of length ``dt`` (default ``self.dt``).

        ``qdot`` (B, n): commanded joint velocities; ``points`` (B, K, 3): world points on the
        object where the forces act; ``forces`` (B, K, 3): world forces *on the object*."""
        dt = self.dt if dt is None else float(dt)
        q = state.q + dt * qdot
        total = forces.sum(1) + self.mass * self.gravity
        torque = torch.linalg.cross(points - state.pos.unsqueeze(1), forces, dim=-1).sum(1)
        rot = quat_to_mat(state.quat)
        inertia = rot @ self.inertia @ rot.transpose(-1, -2)
        gyro = torch.linalg.cross(state.omega, rotate(inertia, state.omega), dim=-1)
        alpha = torch.linalg.solve(inertia, (torque - gyro).unsqueeze(-1)).squeeze(-1)
        vel = state.vel + dt * total / self.mass
        omega = state.omega + dt * alpha
        pos = state.pos + dt * vel
        half = torch.cat([torch.zeros_like(omega[..., :1]), 0.5 * dt * omega], -1)
        quat = state.quat + quat_mul(half, state.quat)
        quat = quat / quat.pow(2).sum(-1, keepdim=True).sqrt()
        return State(q=q, pos=pos, quat=quat, vel=vel, omega=omega, qdot=qdot)
