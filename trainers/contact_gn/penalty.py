"""The paper's direct differentiable-physics baseline: no proposed contacts; the template's
object is pushed by penalty contacts with a soft distance falloff.

Each contact link pushes the object along the box's outward normal at the link's nearest
point with ``stiffness * softness * softplus(-d / softness)`` newtons, ``d`` the signed distance
of that point to the box (negative inside), plus normal damping and smoothed Coulomb friction on
the relative velocity of the two points. The table pushes each box corner up the same way with
its own (shorter) falloff. Because the force is smooth in the distance, its gradient reaches a
link that does not touch yet, but it decays like ``exp(-d / softness)``: fingers a centimetre
away get almost none, which is the failure the contact proposals are meant to overcome.

The step is split into ``substeps`` semi-implicit Euler steps (penalty stiffness needs a shorter
step than the 40 ms control step); the links move linearly between their poses at the start and
the end of the step. The defaults keep the explicit integration stable for the 36 g, 4 cm cube:
its rotational inertia (1e-5 kg m^2) is what limits the corner damping and friction smoothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from trainers.contact_gn.residuals import _geometry, surface_anchors
from trainers.contact_gn.template import (
    State,
    TemplateModel,
    box_normal,
    box_sdf,
    quat_to_mat,
    rotate,
)


@dataclass(frozen=True)
class PenaltyContact:
    """Parameters of the soft penalty contacts (SI units)."""

    stiffness: float = 300.0
    """N/m per contact."""
    softness: float = 0.002
    """Falloff length of the link contacts (m)."""
    table_softness: float = 0.001
    """Falloff length of the table contacts (m)."""
    damping: float = 0.3
    """N s/m along the normal, faded in with the contact."""
    friction: float = 0.8
    """Coulomb coefficient."""
    slip_speed: float = 1.0
    """m/s over which friction saturates (smooth sign)."""
    substeps: int = 10
    """Integration substeps per template step."""

    def __post_init__(self) -> None:
        for name in ("stiffness", "softness", "table_softness", "slip_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.substeps < 1 or self.damping < 0 or self.friction < 0:
            raise ValueError("need substeps >= 1, damping >= 0 and friction >= 0")


PENALTY = PenaltyContact()
"""The parameters the ``contact_model="penalty"`` trainer uses."""


def _push(depth_fn, softness, p: PenaltyContact, normal, rel_vel):
    """Normal push, damping and friction of a contact with signed distance ``depth_fn``;
    ``normal`` is the direction the push acts on the object (world), ``rel_vel`` the object
    point's velocity relative to its partner."""
    x = -depth_fn / softness
    push = p.stiffness * softness * torch.nn.functional.softplus(x)
    vn = (rel_vel * normal).sum(-1)
    push = push + p.damping * torch.relu(-vn) * torch.sigmoid(x)
    vt = rel_vel - vn.unsqueeze(-1) * normal
    speed = vt.pow(2).sum(-1, keepdim=True).add(p.slip_speed ** 2).sqrt()
    return push.unsqueeze(-1) * (normal - p.friction * vt / speed)


def penalty_forces(template: TemplateModel, state: State, link_pos, link_mat, link_vel,
                   params: PenaltyContact) -> tuple[torch.Tensor, torch.Tensor]:
    """World points (B, K, 3) and forces on the object (B, K, 3): the links, then the box's
    eight corners on the table (when the template has one)."""
    rot = quat_to_mat(state.quat)
    obj_pt, link_pt = surface_anchors(template, state, link_pos, link_mat)
    Q = link_pos + rotate(link_mat, link_pt)
    in_obj = rotate(rot.transpose(-1, -2).unsqueeze(1), Q - state.pos.unsqueeze(1))
    d = box_sdf(in_obj, template.object_half)
    # the push on the object points into it: the inward normal of the face the link is at
    normal = -rotate(rot.unsqueeze(1), box_normal(obj_pt, template.object_half))
    P = state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), obj_pt)
    v_obj = state.vel.unsqueeze(1) + torch.linalg.cross(
        state.omega.unsqueeze(1).expand_as(P), P - state.pos.unsqueeze(1), dim=-1)
    forces = _push(d, params.softness, params, normal, v_obj - link_vel)
    points = P
    if template.table_z is not None:
        corners = rotate(rot.unsqueeze(1), _geometry(template).corners)
        world = state.pos.unsqueeze(1) + corners
        v = state.vel.unsqueeze(1) + torch.linalg.cross(
            state.omega.unsqueeze(1).expand_as(corners), corners, dim=-1)
        up = _geometry(template).up.expand_as(world)
        table = _push(world[..., 2] - template.table_z, params.table_softness, params, up, v)
        forces = torch.cat([forces, table], 1)
        points = torch.cat([points, world], 1)
    return points, forces


def penalty_step(template: TemplateModel, state: State, qdot: torch.Tensor, poses,
                 poses_next, params: PenaltyContact) -> State:
    """One template step under penalty contacts. ``poses`` / ``poses_next``: the contact links'
    (positions, rotations) at ``state.q`` and at ``state.q + dt * qdot``."""
    n = params.substeps
    dt = template.dt
    pos0, mat0 = poses
    pos1, _ = poses_next
    link_vel = (pos1 - pos0) / dt
    sub = state
    zero = torch.zeros_like(qdot)
    for i in range(n):
        a = (i + 0.5) / n
        points, forces = penalty_forces(template, sub, pos0 + a * (pos1 - pos0), mat0,
                                        link_vel, params)
        sub = template.step(sub, zero, points, forces, dt=dt / n)
    return State(q=state.q + dt * qdot, pos=sub.pos, quat=sub.quat, vel=sub.vel,
                 omega=sub.omega, qdot=qdot)
