"""The differentiable template model of the contact-proposal method, built from an env's MjModel.

* The **robot is kinematic**: its joint positions integrate the commanded joint velocities
  (``q' = q + dt * u``) and the link poses come from forward kinematics
  (:class:`dexenvs.kinematics.TorchKinematics`). Nothing pushes back on it. With
  ``servo_tau`` set, the commands integrate into joint *targets* instead, which the joints
  follow with a first-order lag of time constant ``tau`` per joint (a position servo's
  ``damping / kp``; :meth:`TemplateModel.robot_step`). With ``servo_kp`` set as well (the
  servos' stiffness, ``servo_load``), the proposed forces push back on the joints through the
  links' Jacobians (:meth:`TemplateModel.contact_load`): a blocked servo's joint stays
  behind its target by ``J^T f / kp``, so a force needs a target pushed into the object.
* The **object is a rigid body** with the model's mass and inertia, moved only by gravity and the
  proposed contact forces: semi-implicit Euler on the linear and angular velocity (world frame,
  with the gyroscopic term), then the position, and a first-order quaternion update followed by
  normalisation.
* A **hinged object** (WheelTurn's wheel: one hinge to a fixed or mocap parent) turns about its
  axis only: the proposed forces' torque about the axis, against the joint's viscous damping
  (integrated implicitly) and dry friction (a regularised Coulomb term), drives its angular
  velocity; its position stays put.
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
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_FREE = int(mujoco.mjtJoint.mjJNT_FREE)
_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)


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
    """A collision primitive in its body's frame: a box (``size`` = half extents), a capsule or
    a cylinder (``size`` = radius, half length along local z) or a sphere (``size[0]`` =
    radius)."""

    kind: str
    pos: np.ndarray
    mat: np.ndarray
    size: np.ndarray


def _shapes(model: mujoco.MjModel, body: int, cylinders: bool = False) -> list[Shape]:
    """The body's colliding box/capsule/sphere geoms (and cylinders when ``cylinders``)."""
    kinds = {_BOX: "box", _CAPSULE: "capsule", _SPHERE: "sphere"}
    if cylinders:
        kinds[_CYLINDER] = "cylinder"
    out = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body or (model.geom_contype[g] == 0
                                            and model.geom_conaffinity[g] == 0):
            continue
        kind = kinds.get(int(model.geom_type[g]))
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


class BoxShape:
    """The object as one box centred on its frame (the cube tasks); points in that frame."""

    def __init__(self, half: torch.Tensor) -> None:
        self.half = half

    def sdf(self, p: torch.Tensor) -> torch.Tensor:
        return box_sdf(p, self.half)

    def clamp(self, p: torch.Tensor) -> torch.Tensor:
        """The point of the solid box nearest to each point (the point itself inside)."""
        return torch.maximum(torch.minimum(p, self.half), -self.half)

    def normal(self, p: torch.Tensor) -> torch.Tensor:
        return box_normal(p, self.half)

    def outside(self, p: torch.Tensor) -> torch.Tensor:
        """(..., 3): how far each point lies beyond each face pair (zero on or in the box)."""
        return torch.relu(p.abs() - self.half)


class UnionShape:
    """The object as a union of capsules, spheres, cylinders and boxes (a wheel: hub, spokes
    and rim segments); points in the object's frame. Each query goes to the shape with the
    smallest signed distance."""

    KINDS = ("capsule", "sphere", "cylinder", "box")

    def __init__(self, shapes: Sequence[Shape], dtype: torch.dtype) -> None:
        if not shapes:
            raise ValueError("a union shape needs at least one shape")

        def t(x):
            return torch.as_tensor(np.asarray(x, dtype=float), dtype=dtype)

        self.kind = torch.as_tensor([self.KINDS.index(s.kind) for s in shapes])
        self.pos = t([s.pos for s in shapes])
        self.mat = t([s.mat for s in shapes])
        self.size = t([s.size for s in shapes])
        self.radius = torch.where(self.kind == 3, torch.zeros_like(self.size[:, 0]),
                                  self.size[:, 0])
        self.half_len = torch.where(self.kind == 1, torch.zeros_like(self.size[:, 1]),
                                    self.size[:, 1])
        self.extent = float(max(np.linalg.norm(s.pos) + np.max(s.size) for s in shapes))
        self._x = t([1.0, 0.0, 0.0])  # the fallback direction on a capsule's axis
        self._has_box = bool((self.kind == 3).any())

    def _per_shape(self, p: torch.Tensor):
        """Signed distance (..., S), nearest solid point (..., S, 3) and outward normal
        (..., S, 3) of every shape, the latter two in the object frame."""
        c = rotate(self.mat.transpose(-1, -2), p.unsqueeze(-2) - self.pos)  # shape frames
        k, r, h = self.kind, self.radius, self.half_len
        eps = 1e-12
        # capsule / sphere: the axis point, then the radius toward c
        axis = torch.cat([torch.zeros_like(c[..., :2]),
                          torch.maximum(torch.minimum(c[..., 2:], h.unsqueeze(-1)),
                                        -h.unsqueeze(-1))], -1)
        v = c - axis
        vn = v.pow(2).sum(-1).add(eps).sqrt()
        round_sdf = vn - r
        # on the axis itself the direction is undefined: take the shape's local x
        on_axis = (v.pow(2).sum(-1) < 1e-14).unsqueeze(-1)
        round_dir = torch.where(on_axis, self._x, v / vn.unsqueeze(-1))
        round_pt = torch.where((round_sdf > 0).unsqueeze(-1), axis + r.unsqueeze(-1) * round_dir,
                               c)
        # cylinder (axis z): radial and axial excess
        rho = c[..., :2].pow(2).sum(-1).add(eps).sqrt()
        dr, dz = rho - r, c[..., 2].abs() - h
        cyl_sdf = (torch.relu(dr).pow(2) + torch.relu(dz).pow(2)).add(eps).sqrt() - eps ** 0.5 \
            + torch.clamp(torch.maximum(dr, dz), max=0)
        scale = torch.clamp(r / rho, max=1.0).unsqueeze(-1)
        cyl_pt = torch.cat([c[..., :2] * scale,
                            torch.maximum(torch.minimum(c[..., 2:], h.unsqueeze(-1)),
                                          -h.unsqueeze(-1))], -1)
        radial = torch.cat([c[..., :2] / rho.unsqueeze(-1), torch.zeros_like(c[..., 2:])], -1)
        axial = torch.cat([torch.zeros_like(c[..., :2]), torch.sign(c[..., 2:] + 1e-12)], -1)
        away = c - cyl_pt
        away_n = away.pow(2).sum(-1, keepdim=True).add(eps).sqrt()
        cyl_n = torch.where((cyl_sdf > 0).unsqueeze(-1), away / away_n,
                            torch.where((dr > dz).unsqueeze(-1), radial, axial))
        is_cyl = (k == 2)
        sdf = torch.where(is_cyl, cyl_sdf, round_sdf)
        pt = torch.where(is_cyl.unsqueeze(-1), cyl_pt, round_pt)
        n = torch.where(is_cyl.unsqueeze(-1), cyl_n, round_dir)
        if self._has_box:  # box members (the wheel has none: skip the work)
            bsize = self.size
            is_box = (k == 3)
            sdf = torch.where(is_box, box_sdf(c, bsize), sdf)
            pt = torch.where(is_box.unsqueeze(-1), torch.maximum(torch.minimum(c, bsize), -bsize),
                             pt)
            n = torch.where(is_box.unsqueeze(-1), box_normal(c, bsize), n)
        return sdf, self.pos + rotate(self.mat, pt), rotate(self.mat, n)

    def _nearest(self, p: torch.Tensor):
        sdf, pt, n = self._per_shape(p)
        i = sdf.argmin(-1, keepdim=True)
        pick = i.unsqueeze(-1).expand(*i.shape, 3)
        return sdf.gather(-1, i).squeeze(-1), pt.gather(-2, pick).squeeze(-2), \
            n.gather(-2, pick).squeeze(-2)

    def sdf(self, p: torch.Tensor) -> torch.Tensor:
        return self._per_shape(p)[0].min(-1).values

    def clamp(self, p: torch.Tensor) -> torch.Tensor:
        """The point of the solid nearest to each point (the point itself inside)."""
        return self._nearest(p)[1]

    def normal(self, p: torch.Tensor) -> torch.Tensor:
        return self._nearest(p)[2]

    def outside(self, p: torch.Tensor) -> torch.Tensor:
        """(..., 1): distance of each point outside the solid (zero on or in it)."""
        return torch.relu(self.sdf(p)).unsqueeze(-1)


def segment_distance(p1, q1, p2, q2, eps: float = 1e-12) -> torch.Tensor:
    """(...,) the distance between the segments ``p1 q1`` and ``p2 q2`` (..., 3), from their
    closest points (the clamped solution of the two-parameter least squares, as in Ericson,
    *Real-Time Collision Detection*, 5.1.9); a segment may have zero length (a sphere)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = (d1 * d1).sum(-1) + eps
    e = (d2 * d2).sum(-1) + eps
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    denom = a * e - b * b
    s = torch.where(denom > 1e-12 * a * e, ((b * f - c * e) / denom.clamp_min(1e-30)),
                    torch.zeros_like(a)).clamp(0.0, 1.0)
    t = (b * s + f) / e
    s = torch.where(t < 0, (-c / a).clamp(0.0, 1.0),
                    torch.where(t > 1, ((b - c) / a).clamp(0.0, 1.0), s))
    t = t.clamp(0.0, 1.0)
    gap = p1 + s.unsqueeze(-1) * d1 - p2 - t.unsqueeze(-1) * d2
    return gap.pow(2).sum(-1).add(1e-18).sqrt()


def _self_pairs(model: mujoco.MjModel, bodies: Sequence[str]):
    """``(body names, pairs)`` for :meth:`TemplateModel.self_distances`: the bodies that have
    a capsule, cylinder or sphere collision geom, and for every pair of such geoms that MuJoCo
    would collide, ``pairs = {"body": (P, 2) index into the names, "pos": (P, 2, 3) and "axis":
    (P, 2, 3) the geom's centre and half axis in its body's frame, "radius": (P, 2), "geoms":
    (P, 2) the MuJoCo geom ids}``."""
    kinds = (_CAPSULE, _CYLINDER, _SPHERE)
    geoms = []  # (body id, geom id)
    for name in bodies:
        b = model.body(name).id
        for g in range(model.ngeom):
            if (model.geom_bodyid[g] == b and int(model.geom_type[g]) in kinds
                    and (model.geom_contype[g] or model.geom_conaffinity[g])):
                geoms.append((b, g))
    excluded = {int(x) for x in model.exclude_signature}
    filter_parent = not (model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT))
    names = list(dict.fromkeys(model.body(b).name for b, _ in geoms))
    index = {model.body(n).id: i for i, n in enumerate(names)}
    rows = []
    for i, (b1, g1) in enumerate(geoms):
        for b2, g2 in geoms[i + 1:]:
            if b1 == b2 or ((b1 << 16) + b2) in excluded or ((b2 << 16) + b1) in excluded:
                continue
            if filter_parent and (model.body_parentid[b1] == b2 or model.body_parentid[b2] == b1):
                continue
            if not ((model.geom_contype[g1] & model.geom_conaffinity[g2])
                    or (model.geom_contype[g2] & model.geom_conaffinity[g1])):
                continue
            rows.append(((index[b1], index[b2]), (g1, g2)))
    pos = np.zeros((len(rows), 2, 3))
    axis = np.zeros((len(rows), 2, 3))
    radius = np.zeros((len(rows), 2))
    for k, (_, gs) in enumerate(rows):
        for side, g in enumerate(gs):
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, model.geom_quat[g])
            pos[k, side] = model.geom_pos[g]
            kind, (r, h) = int(model.geom_type[g]), model.geom_size[g, :2]
            if kind == _CYLINDER:  # the largest capsule inside it along its axis
                r, h = min(r, h), max(h - r, 0.0)
            axis[k, side] = mat.reshape(3, 3)[:, 2] * (0.0 if kind == _SPHERE else float(h))
            radius[k, side] = float(r)
    pairs = {"body": torch.as_tensor([r[0] for r in rows], dtype=torch.long).reshape(-1, 2),
             "pos": pos, "axis": axis, "radius": radius,
             "geoms": np.array([r[1] for r in rows], dtype=int).reshape(-1, 2)}
    return tuple(names), pairs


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
    #: (B, n) target minus position of each joint (with ``servo_tau``; None: no lag modelled)
    lag: torch.Tensor | None = None


# a pytree node, so that torch.func (forward-mode products) and torch.compile take and return it
torch.utils._pytree.register_dataclass(State)


class TemplateModel:
    """The template model of one env: robot joints, contact links, the free object, the table.

    Args:
        model: the env's compiled MjModel.
        robot_joints: names of the robot joints the policy commands (hinges/slides).
        links: body names of the contact links (e.g. the five distal phalanges and the palm).
        object_body: the body the task moves: free (one centred box geom) or on one hinge
            through its origin (a union of box/capsule/sphere/cylinder geoms); its centre of
            mass must be its frame origin.
        table_z: height of the table top (the table is the plane z = table_z), or None for no
            table partner.
        qpos0: the model qpos the kinematics fills in for joints not commanded.
        collision_bodies: robot bodies that are no contact partner but whose collision shapes
            must stay out of the object (the ``overlap`` residual); bodies without a box,
            capsule or sphere geom are skipped.
        self_collision_bodies: robot bodies whose capsule, cylinder and sphere collision geoms
            must stay apart (:meth:`self_distances`): every pair of them on two bodies that
            MuJoCo lets collide (not parent and child, not excluded, contype/conaffinity
            matching), each cylinder taken as the largest capsule inside it along its axis
            (its rims lie outside it).
    """

    def __init__(self, model: mujoco.MjModel, robot_joints: Sequence[str], links: Sequence[str],
                 object_body: str, table_z: float | None, qpos0=None,
                 dtype: torch.dtype = torch.float64,
                 couplings: Sequence[tuple[str, str, float]] = (),
                 extra_bodies: Sequence[str] = (),
                 collision_bodies: Sequence[str] = (),
                 self_collision_bodies: Sequence[str] = ()) -> None:
        self.dtype = dtype
        self.dt = float(model.opt.timestep)  # overwritten by the trainer to the control dt
        #: (n,) s: the joints' first-order lag behind their targets, or None (no lag; set by
        #: the trainer, :func:`trainers.contact_gn.trainer.servo_time_constants`)
        self.servo_tau: torch.Tensor | None = None
        #: (n,) N·m/rad: the servos' stiffness, or None (the robot feels no contact force; set
        #: by the trainer with ``servo_load``, :meth:`contact_load`)
        self.servo_kp: torch.Tensor | None = None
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
        # q -> qpos as one product, q @ map + qpos0 * keep (no index_copy into an expanded
        # qpos0: under torch.compile its forward-mode product came out wrong)
        qmap = np.zeros((len(jids), model.nq))
        qmap[np.arange(len(jids)), self.qpos_index.numpy()] = 1.0
        for (_, _, ratio), f, d in zip(couplings, self.coupled_index.tolist(),
                                       self.coupled_driver.tolist(), strict=True):
            qmap[d, f] = ratio
        self._qpos_map = self._t(qmap)
        self._qpos_keep = self._t((qmap == 0).all(0).astype(float))
        # robot bodies that only collide (their shapes must stay out of the object)
        self.collision_names = tuple(b for b in collision_bodies
                                     if b not in links and _shapes(model, model.body(b).id))
        self.collision_shapes = [_shapes(model, model.body(b).id) for b in self.collision_names]
        self.self_names, pairs = _self_pairs(model, self_collision_bodies)
        #: the self-collision geom pairs (:func:`_self_pairs`), as tensors
        self.self_pairs = {k: v if k in ("body", "geoms") else torch.as_tensor(v, dtype=dtype)
                           for k, v in pairs.items()}
        # the dofs of the commanded joints and of the coupled followers (contact_load)
        self._dof_index = torch.as_tensor([int(model.jnt_dofadr[j]) for j in jids])
        self._coupled_dof = torch.as_tensor(
            [int(model.jnt_dofadr[model.joint(f).id]) for f, _, _ in couplings], dtype=torch.long)
        self._link_kin = TorchKinematics(model, bodies=list(links), sites=[], dtype=dtype)
        self.kin = TorchKinematics(model, bodies=list(links) + list(extra_bodies)
                                   + list(self.collision_names) + list(self.self_names),
                                   sites=[], dtype=dtype)
        self._self_first = len(links) + len(extra_bodies) + len(self.collision_names)
        self.link_names = tuple(links)
        self.extra_names = tuple(extra_bodies)
        self.link_shapes = [_shapes(model, model.body(b).id) for b in links]
        for name, shapes in zip(links, self.link_shapes, strict=True):
            if not shapes:
                raise ValueError(f"contact link {name!r} has no box/capsule/sphere collision geom")
        body = model.body(object_body)
        jnt = [j for j in range(model.njnt) if model.jnt_bodyid[j] == body.id]
        if len(jnt) != 1 or model.jnt_type[jnt[0]] not in (_FREE, _HINGE):
            raise ValueError(f"object body {object_body!r} must have exactly one free or hinge "
                             "joint")
        if np.abs(model.body_ipos[body.id]).max() > 1e-9:
            raise ValueError(f"object body {object_body!r}: its centre of mass must be at its "
                             f"frame origin, got ipos {model.body_ipos[body.id]}")
        self.object_body = object_body
        self.object_qpos = int(model.jnt_qposadr[jnt[0]])
        self.object_dof = int(model.jnt_dofadr[jnt[0]])
        self.mass = float(model.body_mass[body.id])
        imat = np.zeros(9)
        mujoco.mju_quat2Mat(imat, model.body_iquat[body.id])
        imat = imat.reshape(3, 3)
        inertia = imat @ np.diag(model.body_inertia[body.id]) @ imat.T
        self.inertia = self._t(inertia)
        self.hinge = bool(model.jnt_type[jnt[0]] == _HINGE)
        if self.hinge:
            if np.abs(model.jnt_pos[jnt[0]]).max() > 1e-9:
                raise ValueError(f"object body {object_body!r}: its hinge must pass through the "
                                 f"body's origin, got pos {model.jnt_pos[jnt[0]]}")
            axis = np.asarray(model.jnt_axis[jnt[0]], dtype=float)
            axis = axis / np.linalg.norm(axis)
            self.axis_local = self._t(axis)
            d = self.object_dof
            self.hinge_inertia = float(axis @ inertia @ axis + model.dof_armature[d])
            self.hinge_damping = float(model.dof_damping[d])
            self.hinge_friction = float(model.dof_frictionloss[d])
            shapes = _shapes(model, body.id, cylinders=True)
            if not shapes:
                raise ValueError(f"object body {object_body!r} has no box/capsule/sphere/"
                                 "cylinder collision geom")
            self.object_shape = UnionShape(shapes, dtype)
            self.object_half = None
            self.object_half_min = self.object_half_max = None
        else:
            shapes = _shapes(model, body.id)
            if len(shapes) != 1 or shapes[0].kind != "box" or np.abs(shapes[0].pos).max() > 1e-9:
                raise ValueError(f"object body {object_body!r} must have one centred box geom")
            self.object_half = self._t(shapes[0].size)
            # the box's smallest and largest half size as Python floats (no tensor-to-float
            # conversion inside a compiled step)
            self.object_half_min = float(np.min(shapes[0].size))
            self.object_half_max = float(np.max(shapes[0].size))
            self.object_shape = BoxShape(self.object_half)
        self.object_geoms = tuple(
            g for g in range(model.ngeom) if model.geom_bodyid[g] == body.id
            and (model.geom_contype[g] or model.geom_conaffinity[g]))
        self.gravity = self._t(model.opt.gravity)
        self.gravity_norm = float(np.linalg.norm(model.opt.gravity))
        self.table_z = None if table_z is None else float(table_z)
        #: contact pairs between the object and the table (when there is a table): one, or
        #: several spread over the face that rests on it, whose friction then also resists
        #: the object's spin about the vertical (a single point has no torsional friction)
        self.table_pairs = 1
        #: the table pairs act at the box's four lowest corners instead of proposed points
        self.table_corners = False
        #: each table pair also transmits a proposed moment about the vertical, the torsional
        #: friction of a face contact, bounded by ``mu x torsion_radius x`` its normal force
        self.table_torsion = False
        #: m: the lever of that torsional friction: the distance of the resting face's corners
        #: from its centre, where MuJoCo's box-plane contact puts its contact points (a box
        #: rests on its largest face, spanned by its two largest half extents)
        self.torsion_radius = (0.0 if self.object_half is None
                               else float(np.hypot(*np.sort(shapes[0].size)[-2:])))

    def _t(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=float), dtype=self.dtype)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_pairs(self) -> int:
        return len(self.link_names) + (self.table_pairs if self.table_z is not None else 0)

    # ------------------------------------------------------------------ kinematics
    def full_qpos(self, q: torch.Tensor) -> torch.Tensor:
        """The model qpos (B, nq) of commanded joints ``q`` (B, n): ``qpos0`` elsewhere, the
        coupled joints following their drivers."""
        return torch.addmm(self.qpos0 * self._qpos_keep, q, self._qpos_map)

    def body_poses(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World positions (B, L + E + C, 3) and rotations (B, L + E + C, 3, 3): the contact
        links, then the extra bodies, then the collision bodies."""
        fk = self.kin.forward(self.full_qpos(q))
        return fk.body_pos, fk.body_mat

    def link_poses(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World positions (B, L, 3) and rotation matrices (B, L, 3, 3) of the contact links."""
        pos, mat = self.body_poses(q)
        n = len(self.link_names)
        return pos[:, :n], mat[:, :n]

    def initial_state(self, qpos: np.ndarray, qvel: np.ndarray, object_pose=None) -> State:
        """The template state of MuJoCo ``qpos`` / ``qvel`` (arrays of shape (B, nq) and
        (B, nv)): the commanded joints, the object's pose, its world linear velocity and its
        angular velocity turned from the body frame (MuJoCo's free-joint convention) to the
        world frame. A hinged object's pose depends on its parent (a mocap stand), so it comes
        from the simulator: ``object_pose = (xpos (B, 3), xquat (B, 4))`` of the object body;
        its angular velocity is the hinge rate about the axis."""
        qpos = self._t(np.atleast_2d(qpos))
        qvel = self._t(np.atleast_2d(qvel))
        q = qpos[:, self.qpos_index]
        if self.hinge:
            if object_pose is None:
                raise ValueError("a hinged object's world pose comes from the simulator: pass "
                                 "object_pose=(data.xpos[body], data.xquat[body]) per rollout")
            pos = self._t(np.reshape(object_pose[0], (-1, 3)))
            quat = self._t(np.reshape(object_pose[1], (-1, 4)))
            if pos.shape[0] != q.shape[0] or quat.shape[0] != q.shape[0]:
                raise ValueError(f"object_pose needs one pose per rollout ({q.shape[0]}), got "
                                 f"{tuple(pos.shape)} and {tuple(quat.shape)}")
            axis = rotate(quat_to_mat(quat), self.axis_local)
            return State(q=q, pos=pos, quat=quat, vel=torch.zeros_like(pos),
                         omega=qvel[:, self.object_dof:self.object_dof + 1] * axis,
                         qdot=torch.zeros_like(q), lag=self._rest_lag(q))
        a, d = self.object_qpos, self.object_dof
        quat = qpos[:, a + 3:a + 7]
        omega_body = qvel[:, d + 3:d + 6]
        return State(q=q, pos=qpos[:, a:a + 3], quat=quat, qdot=torch.zeros_like(q),
                     vel=qvel[:, d:d + 3], omega=rotate(quat_to_mat(quat), omega_body),
                     lag=self._rest_lag(q))

    def _rest_lag(self, q: torch.Tensor) -> torch.Tensor | None:
        """The lag of a robot at rest on its targets: zeros with ``servo_tau``, else None."""
        return None if self.servo_tau is None else torch.zeros_like(q)

    def contact_load(self, q: torch.Tensor, points: torch.Tensor, forces: torch.Tensor,
                     moments: torch.Tensor | None = None) -> torch.Tensor:
        """(B, n) the generalized forces on the commanded joints of forces ``forces`` (B, L, 3;
        world, *on* each contact link) acting at world ``points`` (B, L, 3), plus pure
        ``moments`` (B, L, 3; world) on the links: ``J_p^T f + J_r^T m`` with each link's
        point Jacobian ``J_p = J_o - [p - o]_x J_r`` at ``q``. A coupled follower's share goes
        to its driver (``ratio`` times), as its equality constraint passes it on."""
        fk, jac = self._link_kin.forward_jacobian(self.full_qpos(q))
        lever = points - fk.body_pos
        # J_p^T f = J_o^T f + J_r^T (lever x f)
        moment = torch.linalg.cross(lever, forces, dim=-1)
        if moments is not None:
            moment = moment + moments
        gen = (torch.einsum("blin,bli->bn", jac.body_jacp, forces)
               + torch.einsum("blin,bli->bn", jac.body_jacr, moment))
        load = gen[:, self._dof_index]
        if len(self._coupled_dof):
            load = load.index_add(1, self.coupled_driver,
                                  gen[:, self._coupled_dof] * self.coupled_ratio)
        return load

    def robot_step(self, q: torch.Tensor, lag: torch.Tensor | None, qdot: torch.Tensor,
                   dt: float | None = None, load: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The joints ``(q', lag')`` one step of ``dt`` after ``(q, lag)`` under the command
        ``qdot``. Without ``servo_tau``, ``q' = q + dt * qdot`` (lag None). With it, the target
        ``r = q + lag`` ramps at ``qdot`` over the step and each joint follows it with
        ``tau dq/dt = r - q``, integrated exactly: ``lag' = a lag + qdot tau (1 - a)``,
        ``a = exp(-dt / tau)``, so a constant command settles at ``lag = qdot tau``.

        ``load`` (B, n): generalized forces of the contacts on the joints (needs ``servo_kp``;
        :meth:`contact_load`), held over the step. The servo's balance ``kp (r - q) - (kv +
        damping) dq/dt + load = 0`` gives ``tau dq/dt = r - q + load / kp``: the same
        exact integration of ``e = lag + load / kp``, and ``lag' = e' - load / kp``. A joint
        held still against a load lags its target by ``-load / kp``."""
        dt = self.dt if dt is None else float(dt)
        if self.servo_tau is None:
            if load is not None:
                raise ValueError("a contact load needs the servo model (servo_tau)")
            return q + dt * qdot, None
        if lag is None:
            lag = torch.zeros_like(q)
        a = torch.exp(-dt / self.servo_tau)
        if load is None:
            new_lag = a * lag + qdot * self.servo_tau * (1.0 - a)
        else:
            if self.servo_kp is None:
                raise ValueError("a contact load needs the servos' stiffness (servo_kp)")
            shift = load / self.servo_kp
            new_lag = a * (lag + shift) + qdot * self.servo_tau * (1.0 - a) - shift
        return q + lag + dt * qdot - new_lag, new_lag

    def self_distances(self, pos: torch.Tensor, mat: torch.Tensor) -> torch.Tensor:
        """(B, P) the surface distance (m; negative: overlap) of each self-collision pair
        (``self_pairs``) at the body poses ``pos`` (B, N, 3), ``mat`` (B, N, 3, 3) of
        :meth:`body_poses`."""
        pairs = self.self_pairs
        pos = pos[:, self._self_first:]
        mat = mat[:, self._self_first:]

        def ends(side):
            body = pairs["body"][:, side]
            centre = pos[:, body] + rotate(mat[:, body], pairs["pos"][:, side])
            half = rotate(mat[:, body], pairs["axis"][:, side])
            return centre - half, centre + half

        p1, q1 = ends(0)
        p2, q2 = ends(1)
        return segment_distance(p1, q1, p2, q2) - pairs["radius"].sum(-1)

    # ------------------------------------------------------------------ dynamics
    def step(self, state: State, qdot: torch.Tensor, points: torch.Tensor,
             forces: torch.Tensor, dt: float | None = None,
             torque: torch.Tensor | None = None, load: torch.Tensor | None = None) -> State:
        """One template step of length ``dt`` (default ``self.dt``).

        ``qdot`` (B, n): commanded joint velocities; ``points`` (B, K, 3): world points on the
        object where the forces act; ``forces`` (B, K, 3): world forces *on the object*;
        ``torque`` (B, 3): a pure moment on the free object besides the forces' (the table's
        torsional friction, world frame); ``load`` (B, n): the contacts' generalized forces on
        the robot's joints (:meth:`robot_step`)."""
        dt = self.dt if dt is None else float(dt)
        q, lag = self.robot_step(state.q, state.lag, qdot, dt, load)
        if self.hinge:
            if torque is not None:
                raise ValueError("a hinged object takes no extra torque")
            return self._hinge_step(state, q, lag, qdot, points, forces, dt)
        total = forces.sum(1) + self.mass * self.gravity
        torque_f = torch.linalg.cross(points - state.pos.unsqueeze(1), forces, dim=-1).sum(1)
        torque = torque_f if torque is None else torque_f + torque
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
        return State(q=q, pos=pos, quat=quat, vel=vel, omega=omega, qdot=qdot, lag=lag)

    def _hinge_step(self, state: State, q, lag, qdot, points, forces, dt: float) -> State:
        """The hinged object: the forces' torque about the axis (through the body's origin,
        where its centre of mass is, so gravity has none) against the hinge's damping
        (implicit, stable for any ``dt``) and dry friction. The friction impulse over a step,
        ``delta = dt * frictionloss / I``, takes ``delta tanh(w / (2 delta))`` off the rate
        before the damping: Coulomb's for ``|w| >> delta`` (a constant torque ``tau`` then
        settles at ``(tau - frictionloss) / damping``), and half the rate near rest instead of
        sticking, so a push from rest still has a gradient."""
        rot = quat_to_mat(state.quat)
        axis = rotate(rot, self.axis_local)
        torque = torch.linalg.cross(points - state.pos.unsqueeze(1), forces, dim=-1).sum(1)
        tau = (torque * axis).sum(-1)
        w = (state.omega * axis).sum(-1)
        inertia = self.hinge_inertia
        w = w + dt * tau / inertia
        delta = dt * self.hinge_friction / inertia
        if delta > 0:
            w = w - delta * torch.tanh(w / (2.0 * delta))
        w = w / (1.0 + dt * self.hinge_damping / inertia)
        omega = w.unsqueeze(-1) * axis
        half = torch.cat([torch.zeros_like(omega[..., :1]), 0.5 * dt * omega], -1)
        quat = state.quat + quat_mul(half, state.quat)
        quat = quat / quat.pow(2).sum(-1, keepdim=True).sqrt()
        return State(q=q, pos=state.pos, quat=quat, vel=torch.zeros_like(state.vel),
                     omega=omega, qdot=qdot, lag=lag)
