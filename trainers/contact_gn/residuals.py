"""Residuals of the contact-proposal method: task goals and physical consistency, per step.

A contact pair ``k`` is proposed as a point ``p_k`` on the object (object frame), a point ``q_k``
on its partner (the link's frame; for the table, a world point) and a force ``f_k`` (world
frame, acting on the object; its reaction acts on the partner). With ``P_k``, ``Q_k`` the world
points, the terms are (each a tensor ``(B, ...)``, already multiplied by its weight):

* ``gap_force``  ``(P_k - Q_k) ⊗ f_k``, the 9 products of the paper's Eq. (1): zero when the
  points meet *or* the force vanishes, so the optimiser may choose either;
* ``force``      ``f_k`` (the force magnitude term of Eq. (1); a small regulariser);
* ``overlap``    depth (less ``Weights.overlap_margin`` for the contact links) by which link
  shapes (and the template's collision bodies, e.g. the rest of the hand above WheelTurn's
  wheel) sink into the object (a box, or a union of shapes for a hinged wheel), and the
  object box into the table (the overlap ``o`` of Eq. (1)); with the template's
  ``dense_overlap``, also the object's surface points into the links' and collision bodies'
  boxes. With ``Weights.collision`` > 0 the collision bodies' part is a term of its own,
  ``collision``, not ramped;
* ``table``      depth by which link shapes sink below the table top;
* ``cone``       ``relu(|f_t| - mu f_n)``: deviation from the friction cone around the inward
  surface normal (pulling forces included: ``f_n < 0`` is outside the cone); with the table's
  torsion (``Contacts.torsion``, a moment ``tau`` about the vertical per table pair) also
  ``relu(|tau| / r - mu f_n)``, ``r`` the lever of a face contact
  (``TemplateModel.torsion_radius``); with the links' torsion (``Contacts.link_torsion``, a
  moment about each link's contact normal) ``relu(|tau| / mu_t - f_n)``, MuJoCo's condim-4
  bound with its torsional coefficient ``mu_t`` (``TemplateModel.link_torsion_mu``, metres);
* ``outside``    object points outside the object (for the box: relu of the face-plane
  distances), link points
  outside their link's collision shapes, table points off the table plane;
* ``slip``       ``(v_P - v_Q) dt ⊗ f_k``: relative motion of the two contact points while a
  force is transmitted (``friction_model="stick"``); or, with ``"coulomb"``, what Coulomb's
  law forbids of a sliding contact: with ``s`` the step's relative displacement and ``s_t``
  its tangential part, ``|s_t| f_t + mu f_n s_t`` (zero when the contact sticks, or when it
  slides with the friction at the cone's edge and against the motion) and ``s_n f_n``
  (normal motion under a normal force). A static palm cannot then drag the object along by
  friction, and a cube may slide on the table against its friction. With the table's torsion,
  the object's turn ``s`` about the vertical over the step adds ``|s| tau + mu f_n r s``
  (Coulomb) or ``s r f_n`` (stick); with the links' torsion, the object's turn relative to
  each link about its contact normal adds ``|s| tau + mu_t f_n s`` or ``s mu_t f_n``;
* ``joint_limit`` ``relu(q - q_high) + relu(q_low - q)``;
* ``command``    the commanded joint velocities (a small regulariser);
* ``reach``      (only with a non-zero weight) each link's gap to the object, a task shaping
  term;
* ``task_pos`` / ``task_rot`` the object's position error and orientation error (the vector
  part of ``q_goal^-1 ⊗ q``, sign-fixed) to the goal pose.

:class:`Weights` documents the defaults; ``consistency`` multiplies every physical term (the
continuation schedule ramps it up during training so the optimiser does not settle on
"no contact" early).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from trainers.contact_gn.template import (
    State,
    TemplateModel,
    box_normal,
    box_sdf,
    capsule_distance,
    quat_mul,
    quat_to_mat,
    rotate,
)

PHYSICAL = ("gap_force", "force", "overlap", "table", "cone", "outside", "slip")
SELF_MARGIN = 0.03
"""m: the clearance between the robot's own collision geoms below which ``self_collision``
counts. MuJoCo's contacts between them start at zero distance; the template takes a cylinder
for the largest capsule inside it, so its distances between the UR5e's geoms are never below
MuJoCo's and up to 4.7 cm above (2.7 cm on average over the pairs within 10 cm, random arm
poses, ``tests/test_contact_gn_self.py``)."""


@dataclass(frozen=True)
class Weights:
    """Residual weights (each multiplies its term before squaring, i.e. sqrt of the loss
    weight). Lengths are in metres, forces in newtons, so e.g. ``gap_force`` 100 turns a
    1 cm gap under 1 N into a residual of 1."""

    task_pos: float = 10.0
    """Object position error (per metre)."""
    task_rot: float = 1.0
    """Object orientation error (per unit of the error quaternion's vector part)."""
    gap_force: float = 100.0
    """The gap-force products (per metre-newton)."""
    force: float = 0.03
    """Force magnitude (per newton)."""
    overlap: float = 300.0
    """Penetration of links into the object and of the object into the table (per metre)."""
    table: float = 300.0
    """Penetration of links into the table (per metre)."""
    cone: float = 3.0
    """Friction-cone violation (per newton)."""
    outside: float = 300.0
    """Contact points off their shapes (per metre)."""
    slip: float = 100.0
    """Slip products: relative displacement of the contact points per step times force."""
    joint_limit: float = 10.0
    """Joint-limit violation (per radian)."""
    command: float = 0.01
    """Commanded joint velocity (per rad/s)."""
    collision: float = 0.0
    """If > 0: the collision bodies' penetration of the object (the hand bodies that are no
    contact partner, trainer option ``collisions``) is a term of its own, ``collision``, with
    this weight (per metre) and not ramped by the continuation, rather than part of
    ``overlap``. Such a body proposes no force, so the template's object never feels it: any
    depth is a plan MuJoCo cannot follow. At ``overlap``'s 300, a from-reset CubeGrasp plan
    kept the index finger's proximal phalanx 1-1.4 cm inside the cube for the task's gain
    (STUDY.md)."""
    imitate: float = 0.0
    """If > 0 (per rad/s; needs the trainer's ``demo_fraction``): the first command of each
    rollout that starts along a demonstration against the expert's there, the rate of its
    servo targets to the next step (with ``servo_lag``; else of its joints). A
    behaviour-cloning prior: from reset, the task and consistency terms alone leave a local
    optimiser to find the approach and the grasp by itself, and with the whole hand kept
    out of CubeGrasp's cube it found none (STUDY.md)."""
    self_collision: float = 300.0
    """Robot collision geoms closer than :data:`SELF_MARGIN` to each other (per metre; only
    with the trainer's ``self_collision``)."""
    reach: float = 0.0
    """Distance from each contact link to the object (per metre; off by default): a task
    shaping term that draws the links to the object, where a short rollout would otherwise
    see no gain in moving them there before it ends."""
    spin: float = 0.0
    """If > 0: the object's angular speed above ``spin_limit`` at each step reached (per
    rad/s; off by default). A kinematic template finger can flick the light cube to 12-23
    rad/s within one or two steps, and MuJoCo's open loop did not follow such flicks (STUDY.md);
    this term asks for a slower turn instead."""
    spin_limit: float = 3.0
    """Angular speed (rad/s) the object may reach before ``spin`` counts it (not a weight)."""
    edge: float = 0.0
    """If > 0 (per metre-newton; off by default; box objects only): each link's force times how
    far its proposed point on the object lies within ``edge_margin`` of an edge of the box
    (the distance to the nearest edge of the face it is on). A push on an edge of the cube
    turns it with the largest lever in the template, but a fingertip a millimetre off meets
    the other face, or slides off, and a push near a face's centre turns it either way: the
    template's plans used both, and MuJoCo turned those cubes less or the other way
    (STUDY.md)."""
    edge_margin: float = 0.005
    """Distance (m) from an edge within which ``edge`` counts a link's force (not a weight)."""
    spin_change: float = 0.0
    """If > 0: the change of the object's angular velocity over each step (per rad/s; off by
    default). The template's face stops the light cube's turn within one step, so a plan can
    turn it by kicks, a step whose load passes the face's bound by a few per cent (0.18 rad
    for 10 %) and a step that stops it; MuJoCo's cube under the same forces turns about a third
    of that (STUDY.md). This term asks for a steady turn instead."""
    friction: float = 0.8
    """Friction coefficient of the cone (not a weight)."""
    overlap_margin: float = 0.0
    """Depth (m) to which a contact link may sink into the object before ``overlap`` counts it
    (not a weight). MuJoCo's soft contacts hold an object with the links about a millimetre
    inside it: with no margin the residual pushes the links out of such a grip, and the
    template's links then carry the object from a few millimetres away, which MuJoCo cannot
    (CubeGrasp, trainers/contact_gn/STUDY.md)."""

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class Contacts:
    """One step's proposed contacts (batch-first)."""

    obj_points: torch.Tensor    #: (B, K, 3) points on the object, object frame
    partner_points: torch.Tensor  #: (B, K, 3) link frame for links; world for the table
    forces: torch.Tensor        #: (B, K, 3) world forces on the object
    #: (B, T) moments about the world vertical on the object, one per table pair (the table's
    #: torsional friction, ``TemplateModel.table_torsion``), or None
    torsion: torch.Tensor | None = None
    #: (B, L) moments on the object about each link pair's contact normal (its torsional
    #: friction, ``TemplateModel.link_torsion``), or None
    link_torsion: torch.Tensor | None = None
    #: (B, L, 3) those normals: unit, world, into the object at its proposed point
    link_axes: torch.Tensor | None = None
    #: (B, 3) the table face's passive tipping moment on the object (horizontal, world;
    #: ``passive_face``), or None
    support_moment: torch.Tensor | None = None

    def table_torque(self) -> torch.Tensor | None:
        """The table pairs' torsion (and the face's tipping moment, where there is one) as one
        world moment (B, 3) on the object, or None."""
        if self.torsion is None:
            return None
        spin = self.torsion.sum(-1, keepdim=True)
        out = torch.cat([torch.zeros_like(spin), torch.zeros_like(spin), spin], -1)
        return out if self.support_moment is None else out + self.support_moment

    def torque(self) -> torch.Tensor | None:
        """All proposed torsion (the table's and the links') as one world moment (B, 3) on
        the object, or None."""
        table = self.table_torque()
        if self.link_torsion is None:
            return table
        links = (self.link_torsion.unsqueeze(-1) * self.link_axes).sum(1)
        return links if table is None else table + links


@dataclass(frozen=True)
class _LinkGeometry:
    """The contact links' collision shapes as flat tensors, so every link is handled by the
    same few operations (the per-operation overhead, not arithmetic, is the cost on a CPU).

    ``kind_*``: per shape kind, the link index, pose in the link frame and sizes;
    ``gather``: (L, S) indices into the concatenation [capsules, spheres, boxes, padding] so
    that ``min`` over its last axis is each link's nearest shape; ``sample_*``: points on the
    shapes (link frame) with their radii and link index, for penetration; ``object_grid``:
    with the template's ``dense_overlap`` and a box object, points on the box's surface
    (object frame: its corners, edge midpoints and face centres) that must stay out of the
    links' and the collision bodies' boxes, else (0, 3)."""

    capsule: tuple
    sphere: tuple
    box: tuple
    gather: torch.Tensor
    sample_link: torch.Tensor
    sample_points: torch.Tensor
    sample_radii: torch.Tensor
    corners: torch.Tensor
    up: torch.Tensor
    primary: tuple  # each link's first shape: pos (L, 3), mat (L, 3, 3), size (L, 3), kind (L,)
    object_grid: torch.Tensor


def _shape_samples(shape, box_grid: tuple[int, ...],
                   dense: bool = False) -> tuple[np.ndarray, float]:
    """Sample points of a collision shape in its body's frame and the radius around them: a
    capsule's axis ends and centre (``dense``: points along its axis at most half its radius
    apart, so that no edge of the object can reach more than 3 % of the radius into it between
    two of them), a sphere's centre, or the grid ``box_grid`` (fractions of the half extents
    per axis, e.g. ``(-1, 1)`` for the corners) over a box (radius 0)."""
    if shape.kind == "capsule":
        half, r = float(shape.size[1]), float(shape.size[0])
        n = max(3, int(np.ceil(2 * half / (0.5 * r))) + 1) if dense else 3
        local = [[0, 0, z] for z in np.linspace(-half, half, n)]
    elif shape.kind == "sphere":
        local, r = [[0, 0, 0]], shape.size[0]
    else:
        h = shape.size
        local = [[x * h[0], y * h[1], z * h[2]] for x in box_grid for y in box_grid
                 for z in box_grid]
        r = 0.0
    return shape.pos + np.asarray(local, dtype=float) @ shape.mat.T, float(r)


def _geometry(template: TemplateModel) -> _LinkGeometry:
    cache = getattr(template, "_geometry", None)
    if cache is not None:
        return cache
    dt = template.dtype
    dense = bool(getattr(template, "dense_overlap", False))

    def t(x):
        return torch.as_tensor(np.asarray(x, dtype=float), dtype=dt)

    by_kind = {"capsule": [], "sphere": [], "box": []}
    slots = []  # per link: (kind, index within kind)
    pts, radii, owner = [], [], []
    for link, shapes in enumerate(template.link_shapes):
        slots.append([])
        for s in shapes:
            slots[-1].append((s.kind, len(by_kind[s.kind])))
            by_kind[s.kind].append((link, s))
            # a box: its corners (dense: a 3 x 3 x 3 grid over it)
            local, r = _shape_samples(s, (-1, 0, 1) if dense else (-1, 1), dense)
            pts.append(local)
            radii += [r] * len(local)
            owner += [link] * len(local)

    def table(kind):
        rows = by_kind[kind]
        return (torch.as_tensor([link for link, _ in rows], dtype=torch.long),
                t([s.pos for _, s in rows]).reshape(-1, 3),
                t([s.mat for _, s in rows]).reshape(-1, 3, 3),
                t([s.size for _, s in rows]).reshape(-1, 3))

    offset = {"capsule": 0, "sphere": len(by_kind["capsule"])}
    offset["box"] = offset["sphere"] + len(by_kind["sphere"])
    pad = offset["box"] + len(by_kind["box"])  # index of the padding column
    width = max(len(sl) for sl in slots)
    gather = torch.as_tensor([[offset[k] + i for k, i in sl] + [pad] * (width - len(sl))
                              for sl in slots], dtype=torch.long)
    h = template.object_half  # the box's corners (for the table); none for other shapes
    corners = t(np.zeros((0, 3))) if h is None else torch.stack(
        [torch.stack([x * h[0], y * h[1], z * h[2]])
         for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    first = [shapes[0] for shapes in template.link_shapes]
    primary = (t([s.pos for s in first]), t([s.mat for s in first]), t([s.size for s in first]),
               torch.as_tensor([("capsule", "sphere", "box").index(s.kind) for s in first]))
    grid = t(np.zeros((0, 3)))
    if dense and h is not None:
        grid = torch.stack([torch.stack([x * h[0], y * h[1], z * h[2]])
                            for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
                            if (x, y, z) != (0, 0, 0)])
    geo = _LinkGeometry(table("capsule"), table("sphere"), table("box"), gather,
                        torch.as_tensor(owner, dtype=torch.long), t(np.concatenate(pts)),
                        t(radii), corners, t([[[0.0, 0.0, 1.0]]]), primary, grid)
    template._geometry = geo
    return geo


def _collision_samples(template: TemplateModel) -> tuple[torch.Tensor, torch.Tensor,
                                                         torch.Tensor]:
    """Sample points of the collision bodies' shapes (body frames): ``(owner (N,), points
    (N, 3), radii (N,))``. A capsule gives its axis ends and centre with its radius; a box a
    3 x 3 x 3 grid of points over its volume (radius 0), so a thin rim cannot slip between
    the corners of a palm-sized box; a sphere its centre. With the template's
    ``dense_overlap``, a capsule gives points along its whole axis (:func:`_shape_samples`)."""
    cache = getattr(template, "_collision_samples", None)
    if cache is not None:
        return cache
    dense = bool(getattr(template, "dense_overlap", False))
    pts, radii, owner = [], [], []
    for body, shapes in enumerate(template.collision_shapes):
        for sh in shapes:
            local, r = _shape_samples(sh, (-1, 0, 1), dense)
            pts.append(local)
            radii += [r] * len(local)
            owner += [body] * len(local)
    dt = template.dtype
    out = (torch.as_tensor(owner, dtype=torch.long),
           torch.as_tensor(np.concatenate(pts) if pts else np.zeros((0, 3)), dtype=dt),
           torch.as_tensor(radii, dtype=dt))
    template._collision_samples = out
    return out


def _collision_boxes(template: TemplateModel) -> tuple[torch.Tensor, ...]:
    """The collision bodies' boxes in their body frames: ``(owner (N,), pos (N, 3), rotation
    (N, 3, 3), half extents (N, 3))``, for the object's points to stay out of
    (``dense_overlap``)."""
    cache = getattr(template, "_collision_boxes", None)
    if cache is not None:
        return cache
    rows = [(body, sh) for body, shapes in enumerate(template.collision_shapes)
            for sh in shapes if sh.kind == "box"]
    dt = template.dtype
    out = (torch.as_tensor([b for b, _ in rows], dtype=torch.long),
           torch.as_tensor(np.array([sh.pos for _, sh in rows]).reshape(-1, 3), dtype=dt),
           torch.as_tensor(np.array([sh.mat for _, sh in rows]).reshape(-1, 3, 3), dtype=dt),
           torch.as_tensor(np.array([sh.size for _, sh in rows]).reshape(-1, 3), dtype=dt))
    template._collision_boxes = out
    return out


def _object_in_boxes(points: torch.Tensor, body_pos: torch.Tensor, body_mat: torch.Tensor,
                     boxes: tuple, margin: float) -> torch.Tensor:
    """(B, N * G) depth (less ``margin``) by which world points (B, G, 3) lie inside N boxes
    ``(owner, pos, rotation, half)`` of bodies at ``body_pos`` (B, M, 3), ``body_mat``."""
    owner, pos, mat, half = boxes
    frame = body_mat[:, owner]
    centre = body_pos[:, owner] + rotate(frame, pos)
    frame = frame @ mat
    local = rotate(frame.transpose(-1, -2).unsqueeze(2), points.unsqueeze(1)
                   - centre.unsqueeze(2))
    return torch.relu(-margin - box_sdf(local, half.unsqueeze(1))).flatten(1)


def _link_shapes_at(template: TemplateModel, points: torch.Tensor) -> list[tuple]:
    """Per kind of the links' collision shapes present: ``(kind, local, size, mat)``, with
    each link's point (``points`` (B, L, 3), link frames) in the frame of each of that kind's
    shapes (``local`` (B, S, 3)), their sizes and their rotations in the link frames."""
    geo = _geometry(template)
    return [(kind, rotate(mat.transpose(-1, -2), points[:, link] - pos), size, mat)
            for kind, (link, pos, mat, size) in (("capsule", geo.capsule),
                                                 ("sphere", geo.sphere), ("box", geo.box))
            if len(link)]


def _nearest_of(template: TemplateModel, values: list[torch.Tensor], pad: torch.Tensor):
    """``values`` per shape (concatenated along dim 1, as :func:`_link_shapes_at` yields the
    shapes) gathered per link: (B, L, W, ...), ``pad`` in the padding columns."""
    return torch.cat(values + [pad], 1)[:, _geometry(template).gather]


def _link_point_distance(template: TemplateModel, points: torch.Tensor) -> torch.Tensor:
    """Signed distance (B, L) of link-frame points (B, L, 3), one per link, to the nearest of
    that link's collision shapes."""
    parts = []
    for kind, local, size, _ in _link_shapes_at(template, points):
        if kind == "capsule":
            parts.append(capsule_distance(local, size[:, 0], size[:, 1]))
        elif kind == "sphere":
            parts.append(local.pow(2).sum(-1).add(1e-18).sqrt() - size[:, 0])
        else:
            parts.append(box_sdf(local, size))
    pad = torch.full_like(points[:, :1, 0], 1e9)  # padding: never the nearest
    return _nearest_of(template, parts, pad).min(-1).values


def link_normals(template: TemplateModel, points: torch.Tensor) -> torch.Tensor:
    """(B, L, 3) the outward unit normal, in each link's frame, of that link's nearest
    collision shape at a link-frame point (B, L, 3), one per link: for a capsule the direction
    from its axis to the point (MuJoCo's normal of a capsule's contact), for a sphere from its
    centre, for a box its nearest face's."""
    dists, normals = [], []
    for kind, local, size, mat in _link_shapes_at(template, points):
        if kind == "box":
            dists.append(box_sdf(local, size))
            n = box_normal(local, size)
        else:
            centre = torch.zeros_like(local)
            if kind == "capsule":
                half = size[:, 1:2]
                centre = torch.cat([centre[..., :2],
                                    torch.maximum(torch.minimum(local[..., 2:], half), -half)],
                                   -1)
            v = local - centre
            r = v.pow(2).sum(-1).add(1e-18).sqrt()
            dists.append(r - size[:, 0])
            n = v / r.unsqueeze(-1)
        normals.append(rotate(mat, n))
    d = _nearest_of(template, dists, torch.full_like(points[:, :1, 0], 1e9))  # (B, L, W)
    n = _nearest_of(template, normals, torch.zeros_like(points[:, :1]))  # (B, L, W, 3)
    i = d.argmin(-1, keepdim=True)
    return n.gather(-2, i.unsqueeze(-1).expand(*i.shape, 3)).squeeze(-2)


def pair_normals(template: TemplateModel, quat: torch.Tensor, obj_points: torch.Tensor,
                 partner_points: torch.Tensor, link_mat: torch.Tensor) -> torch.Tensor:
    """(B, L, 3) each link pair's unit contact normal, world, pointing into the object: by
    the template's ``contact_normals`` (``ContactGNConfig``), the inward normal of the
    object's face nearest its point ``obj_points`` (B, L, 3; object frame, ``quat`` (B, 4)
    the object's orientation), or the outward normal of the link's surface at its point
    ``partner_points`` (B, L, 3; link frames, ``link_mat`` (B, L, 3, 3) their rotations)."""
    if getattr(template, "contact_normals", "object") == "link":
        return rotate(link_mat, link_normals(template, partner_points))
    return -rotate(quat_to_mat(quat).unsqueeze(1), template.object_shape.normal(obj_points))


def surface_anchors(template: TemplateModel, state: State, link_pos: torch.Tensor,
                    link_mat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The nearest points between each contact link and the object, as the contact proposal's
    reference: ``(object points (B, L, 3) in the object frame, link points (B, L, 3) in the link
    frames)``. The link point is the point of the link's first collision shape nearest to the
    object's centre; the object point is the point of the object nearest to that link point.

    The network proposes its contact points as offsets from these (``decode``): proposing
    absolute points starts every pair at the object's centre with zero force, a saddle of
    the bilinear gap-force and torque terms where no gradient moves either."""
    pos, mat, size, kind = _geometry(template).primary
    rot = quat_to_mat(state.quat)
    centre = rotate(link_mat.transpose(-1, -2), state.pos.unsqueeze(1) - link_pos)  # link frame
    c = rotate(mat.transpose(-1, -2), centre - pos)  # shape frame
    radius = size[:, 0:1]
    # capsule (axis z, half length size[1]) / sphere: the axis point plus radius toward c
    half_len = torch.where(kind == 0, size[:, 1], torch.zeros_like(size[:, 1])).unsqueeze(-1)
    axis = torch.cat([torch.zeros_like(c[..., :2]),
                      torch.maximum(torch.minimum(c[..., 2:], half_len), -half_len)], -1)
    d = c - axis
    round_pt = axis + radius * d / d.pow(2).sum(-1, keepdim=True).add(1e-12).sqrt()
    box_pt = torch.maximum(torch.minimum(c, size), -size)
    local = torch.where((kind == 2).unsqueeze(-1), box_pt, round_pt)
    link_pt = pos + rotate(mat, local)
    world = link_pos + rotate(link_mat, link_pt)
    in_obj = rotate(rot.transpose(-1, -2).unsqueeze(1), world - state.pos.unsqueeze(1))
    return template.object_shape.clamp(in_obj), link_pt


def orientation_error(quat: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Vector part of ``goal^-1 ⊗ quat``, sign-fixed so w >= 0 (zero iff the same rotation;
    its norm is sin(angle / 2))."""
    inv = torch.cat([goal[..., :1], -goal[..., 1:]], -1)
    err = quat_mul(inv, quat)
    sign = torch.where(err[..., :1] < 0, -1.0, 1.0).to(err.dtype)
    return err[..., 1:] * sign


def step_residuals(template: TemplateModel, state: State, nxt: State, qdot: torch.Tensor,
                   contacts: Contacts, goal_pos: torch.Tensor | None,
                   goal_quat: torch.Tensor | None, weights: Weights,
                   consistency: float = 1.0, poses=None,
                   poses_next=None, collision_poses=None,
                   friction_model: str = "stick", anchors=None) -> dict[str, torch.Tensor]:
    """The weighted residual terms of one step (``state`` -> ``nxt`` under ``qdot`` and
    ``contacts``), each of shape (B, ...). The physical terms are also scaled by
    ``consistency``; the task terms are measured on ``nxt``. ``poses`` / ``poses_next``: the
    contact links' (positions, rotations) at ``state.q`` / ``nxt.q`` when already computed
    (:meth:`TemplateModel.link_poses`); ``collision_poses``: the collision bodies'
    (positions, rotations) at ``state.q``, which the ``overlap`` term then also covers
    (computed when the template has collision bodies and they are not given);
    ``friction_model``: ``stick`` or ``coulomb``, what the ``slip`` term asks (module doc);
    ``anchors``: the state's :func:`surface_anchors` when already computed (``reach`` uses
    them)."""
    w, c = weights, consistency
    geo = _geometry(template)
    n_links = len(template.link_names)
    rot = quat_to_mat(state.quat)
    link_pos, link_mat = template.link_poses(state.q) if poses is None else poses
    P = state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), contacts.obj_points)
    q_links = link_pos + rotate(link_mat, contacts.partner_points[:, :n_links])
    has_table = template.table_z is not None
    Q = torch.cat([q_links, contacts.partner_points[:, n_links:]], 1) if has_table else q_links
    f = contacts.forces
    out: dict[str, torch.Tensor] = {}
    out["gap_force"] = (w.gap_force * c) * ((P - Q).unsqueeze(-1) * f.unsqueeze(-2)).flatten(1)
    out["force"] = (w.force * c) * f.flatten(1)

    # points on their shapes
    outside = [template.object_shape.outside(contacts.obj_points).flatten(1),
               torch.relu(_link_point_distance(template, contacts.partner_points[:, :n_links]))]
    if has_table:
        outside.append(contacts.partner_points[:, n_links:, 2] - template.table_z)
    out["outside"] = (w.outside * c) * torch.cat(outside, -1)
    if w.edge > 0:
        if template.object_half is None:
            raise ValueError("the edge term measures the distance to a box's edges: the "
                             "object must be one box (the cube tasks)")
        # per point, how far inside each face pair; on a face the least is ~0, and the
        # middle one is the distance to that face's nearest edge
        inner = torch.relu(template.object_half - contacts.obj_points[:, :n_links].abs())
        to_edge = inner.sum(-1) - inner.amin(-1) - inner.amax(-1)
        fmag = f[:, :n_links].pow(2).sum(-1).add(1e-12).sqrt()
        out["edge"] = w.edge * torch.relu(w.edge_margin - to_edge) * fmag

    # penetration: link shapes into the object and the table; the object into the table
    world = link_pos[:, geo.sample_link] + rotate(link_mat[:, geo.sample_link],
                                                   geo.sample_points)
    in_obj = rotate(rot.transpose(-1, -2).unsqueeze(1), world - state.pos.unsqueeze(1))
    overlap = [torch.relu(geo.sample_radii - w.overlap_margin
                          - template.object_shape.sdf(in_obj))]
    coll = []  # the collision bodies' (no contact partners) penetration of the object
    if template.collision_names:
        if collision_poses is None:
            pos_all, mat_all = template.body_poses(state.q)
            first = n_links + len(template.extra_names)
            collision_poses = (pos_all[:, first:], mat_all[:, first:])
        owner, pts, radii = _collision_samples(template)
        cpos, cmat = collision_poses
        cworld = cpos[:, owner] + rotate(cmat[:, owner], pts)
        c_obj = rotate(rot.transpose(-1, -2).unsqueeze(1), cworld - state.pos.unsqueeze(1))
        coll.append(torch.relu(radii - template.object_shape.sdf(c_obj)))
    if len(geo.object_grid):
        # dense_overlap: the object's surface points inside the links' and collision bodies'
        # boxes (the box samples above are the other way round, and let an edge of the
        # object reach into a palm-sized face between them)
        grid = state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), geo.object_grid)
        if len(geo.box[0]):
            overlap.append(_object_in_boxes(grid, link_pos, link_mat, geo.box,
                                            w.overlap_margin))
        boxes = _collision_boxes(template)
        if template.collision_names and len(boxes[0]):
            coll.append(_object_in_boxes(grid, *collision_poses, boxes, 0.0))
    if has_table:
        cz = state.pos[:, 2:3] + rotate(rot.unsqueeze(1), geo.corners)[..., 2]
        overlap.append(torch.relu(template.table_z - cz))
        out["table"] = (w.table * c) * torch.relu(template.table_z + geo.sample_radii
                                                  - world[..., 2])
    if coll and w.collision > 0:
        out["collision"] = w.collision * torch.cat(coll, -1)
    else:
        overlap += coll
    out["overlap"] = (w.overlap * c) * torch.cat(overlap, -1)

    # friction cone around the inward normal (a link's: pair_normals; +z for the table)
    normals = pair_normals(template, state.quat, contacts.obj_points[:, :n_links],
                           contacts.partner_points[:, :n_links], link_mat)
    if has_table:
        normals = torch.cat([normals, geo.up.expand(normals.shape[0],
                                                     f.shape[1] - n_links, 3)], 1)
    fn = (f * normals).sum(-1)
    ft = f - fn.unsqueeze(-1) * normals
    ft_norm = ft.pow(2).sum(-1).add(1e-12).sqrt() - 1e-6  # smooth |f_t|, zero at zero
    # the links' cone has the residual's friction; the table's, the face's where the
    # template has one (face_friction)
    face = getattr(template, "face_friction", None)
    mu_table = w.friction if face is None else float(face)
    mu = torch.full_like(fn[:1], w.friction)
    if has_table and mu_table != w.friction:
        mu = torch.cat([mu[:, :n_links], torch.full_like(mu[:, n_links:], mu_table)], -1)
    cone = torch.relu(ft_norm - mu * fn)
    tors = contacts.torsion
    if tors is not None:
        # torsional friction: |tau| <= mu r f_n, in force units (divided by the lever r)
        r = template.torsion_radius
        fn_table = fn[:, n_links:]
        tau_norm = tors.pow(2).add(1e-16).sqrt() - 1e-8
        cone = torch.cat([cone, torch.relu(tau_norm / r - mu_table * fn_table)], -1)
        out["force"] = torch.cat([out["force"], (w.force * c) * tors / r], -1)
    link_tors = contacts.link_torsion
    if link_tors is not None:
        # a link's torsional friction: |tau| <= mu_t f_n (MuJoCo's condim-4 bound), in force
        # units (divided by mu_t); f_n along the same normal as the moment
        mu_t = template.link_torsion_mu
        fn_link = (f[:, :n_links] * contacts.link_axes).sum(-1)
        tau_norm = link_tors.pow(2).add(1e-16).sqrt() - 1e-8
        cone = torch.cat([cone, torch.relu(tau_norm / mu_t - fn_link)], -1)
        out["force"] = torch.cat([out["force"], (w.force * c) * link_tors / mu_t], -1)
    out["cone"] = (w.cone * c) * cone

    # slip: displacement of the object point relative to the partner point over the step
    rot_n = quat_to_mat(nxt.quat)
    P_next = nxt.pos.unsqueeze(1) + rotate(rot_n.unsqueeze(1), contacts.obj_points)
    link_pos_n, link_mat_n = template.link_poses(nxt.q) if poses_next is None else poses_next
    Q_next = link_pos_n + rotate(link_mat_n, contacts.partner_points[:, :n_links])
    if has_table:
        Q_next = torch.cat([Q_next, contacts.partner_points[:, n_links:]], 1)
    rel = (P_next - P) - (Q_next - Q)
    if friction_model == "coulomb":
        rel_n = (rel * normals).sum(-1)
        rel_t = rel - rel_n.unsqueeze(-1) * normals
        rel_t_norm = rel_t.pow(2).sum(-1).add(1e-16).sqrt() - 1e-8  # smooth |s_t|, 0 at 0
        coulomb = rel_t_norm.unsqueeze(-1) * ft + (mu * fn).unsqueeze(-1) * rel_t
        out["slip"] = (w.slip * c) * torch.cat([coulomb.flatten(1), rel_n * fn], -1)
    else:
        out["slip"] = (w.slip * c) * (rel.unsqueeze(-1) * f.unsqueeze(-2)).flatten(1)
    if tors is not None:
        # the object's turn about the vertical over the step against the static table: with
        # Coulomb's law the moment must sit at its cone's edge against the turn
        # (|s| tau + mu f_n r s, zero when the object does not turn or when tau = -mu f_n r
        # sign(s)); sticking, no turn under a normal load at all (s r f_n)
        s_turn = (nxt.omega[:, 2:3] * template.dt).expand_as(tors)
        r = template.torsion_radius
        if friction_model == "coulomb":
            s_abs = s_turn.pow(2).add(1e-16).sqrt() - 1e-8
            spin = s_abs * tors + (mu_table * r) * fn[:, n_links:] * s_turn
        else:
            spin = s_turn * r * fn[:, n_links:]
        out["slip"] = torch.cat([out["slip"], (w.slip * c) * spin], -1)
    if link_tors is not None:
        # the object's turn relative to each link about the contact normal over the step
        # (the link's turn from the antisymmetric part of R_next R^T), with the moment as
        # the table's: at its bound against the turn (coulomb) or no turn under load (stick)
        d_rot = link_mat_n @ link_mat.transpose(-1, -2)
        turn = 0.5 * torch.stack([d_rot[..., 2, 1] - d_rot[..., 1, 2],
                                  d_rot[..., 0, 2] - d_rot[..., 2, 0],
                                  d_rot[..., 1, 0] - d_rot[..., 0, 1]], -1)
        s_turn = ((nxt.omega.unsqueeze(1) * template.dt - turn) * contacts.link_axes).sum(-1)
        if friction_model == "coulomb":
            s_abs = s_turn.pow(2).add(1e-16).sqrt() - 1e-8
            spin = s_abs * link_tors + mu_t * fn_link * s_turn
        else:
            spin = s_turn * mu_t * fn_link
        out["slip"] = torch.cat([out["slip"], (w.slip * c) * spin], -1)

    if w.reach > 0:
        # the gap between each link's point nearest the object and the object's nearest to it
        anchor_obj, anchor_link = (surface_anchors(template, state, link_pos, link_mat)
                                   if anchors is None else anchors)
        gap = (state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), anchor_obj)
               - link_pos - rotate(link_mat, anchor_link))
        out["reach"] = w.reach * gap.flatten(1)
    out.update(task_residuals(template, nxt, qdot, goal_pos, goal_quat, weights, state))
    return out


def task_residuals(template: TemplateModel, nxt: State, qdot: torch.Tensor,
                   goal_pos: torch.Tensor | None, goal_quat: torch.Tensor | None,
                   weights: Weights, state: State | None = None) -> dict[str, torch.Tensor]:
    """The terms that are not physical consistency: joint limits and the command regulariser
    at the step, and the task errors of the state it reaches (all a penalty-contact rollout
    has); with ``state``, the step's start, also ``spin_change``."""
    w = weights
    out = {"joint_limit": w.joint_limit * (torch.relu(nxt.q - template.q_high)
                                           + torch.relu(template.q_low - nxt.q)),
           "command": w.command * qdot}
    if goal_pos is not None:
        out["task_pos"] = w.task_pos * (nxt.pos - goal_pos)
    if goal_quat is not None:
        out["task_rot"] = w.task_rot * orientation_error(nxt.quat, goal_quat)
    if w.spin > 0:
        # smooth at rest (a plain norm has no derivative at zero, which forward mode needs)
        speed = torch.sqrt(nxt.omega.pow(2).sum(-1, keepdim=True) + 1e-12)
        out["spin"] = w.spin * torch.relu(speed - w.spin_limit)
    if w.spin_change > 0:
        if state is None:
            raise ValueError("spin_change weighs the change of the object's angular velocity "
                             "over the step: pass the step's start state")
        out["spin_change"] = w.spin_change * (nxt.omega - state.omega)
    return out


def self_collision_residual(template: TemplateModel, pos: torch.Tensor, mat: torch.Tensor,
                            weights: Weights) -> torch.Tensor:
    """(B, P) ``self_collision * relu(SELF_MARGIN - d)`` of each of the template's
    self-collision pairs at the body poses ``pos``, ``mat`` (:meth:`TemplateModel.body_poses`),
    ``d`` their surface distance (:meth:`TemplateModel.self_distances`)."""
    return weights.self_collision * torch.relu(SELF_MARGIN - template.self_distances(pos, mat))


def stack(terms: list[dict[str, torch.Tensor]]) -> torch.Tensor:
    """One 1-D residual vector from per-step term dicts (the order is fixed by the dicts)."""
    return torch.cat([t.reshape(-1) for step in terms for t in step.values()])


def term_losses(terms: list[dict[str, torch.Tensor]]) -> dict[str, float]:
    """0.5 * sum of squares per term name, summed over steps (for logging)."""
    out: dict[str, float] = {}
    for step in terms:
        for name, t in step.items():
            out[name] = out.get(name, 0.0) + 0.5 * float(t.detach().pow(2).sum())
    return out
