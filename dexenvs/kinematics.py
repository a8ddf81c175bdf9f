"""Batched, differentiable forward kinematics in torch, built from a compiled ``mujoco.MjModel``.

:class:`TorchKinematics` reads the kinematic tree of a model once (parents, body offsets, joint
axes and anchors, site offsets) and then maps a batch of ``qpos`` of any leading shape to world
poses of chosen bodies and sites, and to their translational/rotational Jacobians w.r.t.
``qvel``, with the conventions of ``mujoco.mj_kinematics`` and ``mujoco.mj_jacBody`` /
``mujoco.mj_jacSite``::

    from dexenvs.kinematics import TorchKinematics

    kin = TorchKinematics(model, bodies=[], sites=["rh_S_palm", "rh_S_fftip"])
    fk = kin.forward(qpos)                  # fk.site_pos (..., 2, 3), fk.site_mat (..., 2, 3, 3)
    jac = kin.jacobian(qpos)                # jac.site_jacp, jac.site_jacr (..., 2, 3, nv)
    fk, jac = kin.forward_jacobian(qpos)    # both from one pass over the tree

Everything is out-of-place torch arithmetic, so ``forward`` is differentiable w.r.t. ``qpos``
(and the optional mocap poses). The Jacobian is analytic, assembled the way ``mj_jac`` does it:
a rotational dof with world axis ``a`` through the anchor ``c`` gives the column ``a x (p - c)``
of the translational Jacobian of a point ``p`` that it moves and ``a`` of the rotational one; a
translational dof gives its axis and zero.

Conventions (MuJoCo's):

* hinge and slide joints move by ``qpos - qpos0`` (``qpos0`` holds the joints' ``ref``) about or
  along their axis through the anchor ``jnt_pos``; several joints of one body apply in order;
* ball joints: a unit quaternion (w, x, y, z) in ``qpos``, three dofs of angular velocity in the
  body frame; free joints: world position and quaternion in ``qpos``, dofs are the linear
  velocity in the world frame, then the angular velocity in the body frame. Quaternions are
  normalized before use (a zero quaternion gives NaN where MuJoCo would use the identity);
* mocap bodies sit at their model pose unless ``mocap_pos`` / ``mocap_quat`` are passed.

How it is evaluated: only bodies on a path from the world to a chosen body or site are used,
and bodies without joints (welds) are folded into the constant offset of whatever hangs below
them. What remains is one frame per joint (plus one per reported joint-less body), each a 3x4
transform relative to its parent frame. The frames are stored with the batch as the *last*
dimension, so composing two transforms is a handful of elementwise products over the batch
rather than many tiny matrix products (slow in torch on CPU). They are composed level by level
down the tree for large batches (fewest flops) or by pointer jumping, ``ceil(log2(depth))``
compositions of all frames at once, for smaller ones, where the number of torch calls is what
costs (see ``STRATEGIES``). The Python work per call never depends on the batch size. Results
come back batch-first. Tendons, equality constraints and dynamics are out of scope.

This module imports torch; nothing else in :mod:`dexenvs` imports it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

__all__ = ["STRATEGIES", "JacobianResult", "KinematicsResult", "TorchKinematics"]

_FREE = int(mujoco.mjtJoint.mjJNT_FREE)
_BALL = int(mujoco.mjtJoint.mjJNT_BALL)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)

#: How the tree is composed (``TorchKinematics.strategy``): "matmul", pointer jumping with 4x4
#: matrix products (fewest torch calls); "jumps", pointer jumping with elementwise products
#: over the batch; "levels", one elementwise composition per tree level (fewest flops); "auto"
#: picks by the flat batch size B: matmul if B < SMALL_BATCH, jumps if B < LEVEL_BATCH, else
#: levels (crossovers measured on CPU for the UR5e + hand).
STRATEGIES = ("auto", "matmul", "jumps", "levels")
SMALL_BATCH = 8
LEVEL_BATCH = 160


@dataclass(frozen=True)
class KinematicsResult:
    """World poses of the chosen bodies and sites (leading dimensions: the batch shape)."""

    body_pos: torch.Tensor  #: (..., n_bodies, 3), as ``MjData.xpos``
    body_mat: torch.Tensor  #: (..., n_bodies, 3, 3), as ``MjData.xmat``
    site_pos: torch.Tensor  #: (..., n_sites, 3), as ``MjData.site_xpos``
    site_mat: torch.Tensor  #: (..., n_sites, 3, 3), as ``MjData.site_xmat``


@dataclass(frozen=True)
class JacobianResult:
    """Jacobians w.r.t. ``qvel`` of the chosen bodies (at their frame origin) and sites."""

    body_jacp: torch.Tensor  #: (..., n_bodies, 3, nv), translational, as ``mj_jacBody``
    body_jacr: torch.Tensor  #: (..., n_bodies, 3, nv), rotational, as ``mj_jacBody``
    site_jacp: torch.Tensor  #: (..., n_sites, 3, nv), translational, as ``mj_jacSite``
    site_jacr: torch.Tensor  #: (..., n_sites, 3, nv), rotational, as ``mj_jacSite``


# ---------------------------------------------------------------------------------- helpers
def _quat_to_mat_np(quat) -> np.ndarray:
    q = np.asarray(quat, dtype=float)
    out = np.empty((q.size // 4, 9))
    for i, qi in enumerate(q.reshape(-1, 4)):
        mujoco.mju_quat2Mat(out[i], qi / np.linalg.norm(qi))
    return out.reshape(q.shape[:-1] + (3, 3))


def _pose_np(mat: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """3x4 transforms [mat | pos]."""
    return np.concatenate([mat, pos[..., None]], axis=-1)


def _skew_np(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``_skew_np(a) @ b == cross(a, b)``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (n, 3, 3, B) of quaternions (n, 4, B) (w, x, y, z), normalized."""
    q = q / torch.linalg.vector_norm(q, dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    entries = (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
               2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
               2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy))
    return torch.stack(entries, dim=1).unflatten(1, (3, 3))


def _select(x: torch.Tensor, dim: int, sel) -> torch.Tensor:
    """``x`` restricted along ``dim`` to ``sel``: None (all), (start, length), or an index."""
    if sel is None:
        return x
    if isinstance(sel, tuple):
        return x.narrow(dim, sel[0], sel[1])
    return x.index_select(dim, sel)


def _batch_first(x: torch.Tensor) -> torch.Tensor:
    """(..., B) -> contiguous (B, ...); a 2-D transpose is much faster than a general permute."""
    lead = x.shape[:-1]
    return x.reshape(-1, x.shape[-1]).t().contiguous().reshape(x.shape[-1], *lead)


def _sel_spec(index, size: int):
    """The cheapest selector for ``index`` into an axis of length ``size``."""
    index = np.asarray(index, dtype=np.int64)
    if index.size == size and np.array_equal(index, np.arange(size)):
        return None
    if index.size and np.array_equal(index, np.arange(index[0], index[0] + index.size)):
        return (int(index[0]), int(index.size))
    return index


def _resolve(model: mujoco.MjModel, kind: str, items, count: int) -> list[int]:
    if items is None:
        return list(range(count))
    if isinstance(items, (str, int, np.integer)):
        items = [items]
    obj = mujoco.mjtObj.mjOBJ_BODY if kind == "body" else mujoco.mjtObj.mjOBJ_SITE
    ids = []
    for item in items:
        if isinstance(item, str):
            idx = mujoco.mj_name2id(model, obj, item)
            if idx < 0:
                raise KeyError(f"the model has no {kind} named {item!r}")
        else:
            idx = int(item)
            if not 0 <= idx < count:
                raise IndexError(f"{kind} id {idx} is out of range [0, {count})")
        ids.append(idx)
    return ids


def _ancestors(model: mujoco.MjModel, body: int) -> set[int]:
    """``body`` and its ancestors, the world excluded."""
    out = set()
    while body > 0:
        out.add(body)
        body = int(model.body_parentid[body])
    return out


@dataclass
class _Frame:
    """A node of the evaluated tree: its pose relative to frame ``parent`` (-1: the world) is
    ``const`` (3x4, identity when None) followed by the motion of ``joint`` (-1: none)."""

    parent: int
    body: int
    joint: int = -1
    jtype: int = -1
    const: np.ndarray | None = None
    mocap: int = -1


# ---------------------------------------------------------------------------------- the class
class TorchKinematics:
    """Forward kinematics and Jacobians of ``model`` for batches of ``qpos``, in torch.

    Args:
        model: the compiled model; its tree is copied, later edits to ``model`` are not seen.
        bodies: names or ids of the bodies to report; ``None`` means every body (the world
            included, so rows line up with ``MjData.xpos``), ``[]`` none.
        sites: names or ids of the sites to report; ``None`` means every site, ``[]`` none.
        dtype: ``torch.float64`` (default) or ``torch.float32``.
        device: where the constants live and the computation runs.

    Attributes: ``nq``, ``nv``, ``nmocap``; ``body_ids`` / ``body_names`` and ``site_ids`` /
    ``site_names``, the rows of the results in order; ``strategy``, one of ``STRATEGIES``
    ("auto" by default; every strategy gives the same results up to rounding).
    """

    def __init__(self, model: mujoco.MjModel, bodies: Sequence[str | int] | None = None,
                 sites: Sequence[str | int] | None = None, dtype: torch.dtype = torch.float64,
                 device: str | torch.device = "cpu"):
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.dtype = dtype
        self.device = torch.device(device)
        self.nq, self.nv, self.nmocap = int(model.nq), int(model.nv), int(model.nmocap)
        self.body_ids = tuple(_resolve(model, "body", bodies, model.nbody))
        self.site_ids = tuple(_resolve(model, "site", sites, model.nsite))
        self.body_names = tuple(model.body(i).name for i in self.body_ids)
        self.site_names = tuple(model.site(i).name for i in self.site_ids)
        self.strategy = "auto"
        self._build(model)

    def __repr__(self) -> str:
        return (f"TorchKinematics(nq={self.nq}, nv={self.nv}, bodies={len(self.body_ids)}, "
                f"sites={len(self.site_ids)}, frames={self._nframes}, "
                f"depth={len(self._levels)}, dtype={self.dtype}, device={self.device})")

    # ------------------------------------------------------------------ precomputation
    def _tensor(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=float), dtype=self.dtype, device=self.device)

    def _index(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.int64).reshape(-1), device=self.device)

    def _sel(self, index, size: int):
        spec = _sel_spec(index, size)
        return self._index(spec) if isinstance(spec, np.ndarray) else spec

    def _tree(self, model: mujoco.MjModel) -> tuple[list[_Frame], dict[int, int]]:
        """Frames of the evaluated tree (parents first) and the frame of each target body."""
        site_body = [int(model.site_bodyid[s]) for s in self.site_ids]
        targets = {b for b in (*self.body_ids, *site_body) if b > 0}
        needed = set().union(*(_ancestors(model, b) for b in targets))
        frames: list[_Frame] = []
        # base[b] = (frame, offset): world pose of body b = world pose of frame, then offset
        base: dict[int, tuple[int, np.ndarray]] = {0: (-1, _pose_np(np.eye(3), np.zeros(3)))}
        body_frame: dict[int, int] = {}
        for b in sorted(needed):  # MuJoCo numbers parents before their children
            pframe, off = base[int(model.body_parentid[b])]
            const = _pose_np(off[:, :3] @ _quat_to_mat_np(model.body_quat[b]),
                             off[:, :3] @ model.body_pos[b] + off[:, 3])
            jadr, jnum = int(model.body_jntadr[b]), int(model.body_jntnum[b])
            if jnum == 0 and model.body_mocapid[b] < 0:
                # welded: folded into the children; a leaf frame only when reported
                base[b] = (pframe, const)
                if b in targets:
                    frames.append(_Frame(pframe, b, const=const))
                    body_frame[b] = len(frames) - 1
                continue
            if jnum == 0:  # mocap: always a joint-less child of the world
                frames.append(_Frame(pframe, b, const=const, mocap=int(model.body_mocapid[b])))
            for k, j in enumerate(range(jadr, jadr + jnum)):
                jtype = int(model.jnt_type[j])
                if jtype == _FREE:  # only ever on a child of the world; the pose is all qpos
                    frames.append(_Frame(-1, b, j, jtype))
                elif k == 0:
                    frames.append(_Frame(pframe, b, j, jtype, const))
                else:
                    frames.append(_Frame(len(frames) - 1, b, j, jtype))
            base[b] = (len(frames) - 1, _pose_np(np.eye(3), np.zeros(3)))
            body_frame[b] = len(frames) - 1
        return frames, body_frame

    def _build(self, model: mujoco.MjModel) -> None:
        frames, body_frame = self._tree(model)
        n = len(frames)
        self._nframes = n
        root = n  # row of the identity frame standing for the world, appended last
        eye34 = _pose_np(np.eye(3), np.zeros(3))

        # Level order: by depth, and inside a level by the parent's position, so every level
        # is a contiguous block whose parents are a sorted run of the previous block.
        depth: list[int] = []
        for f in frames:
            depth.append(1 if f.parent < 0 else depth[f.parent] + 1)
        order: list[int] = []
        pos_of = {-1: -1}
        for d in range(1, max(depth, default=0) + 1):
            level = sorted((i for i in range(n) if depth[i] == d),
                           key=lambda i: (pos_of[frames[i].parent], i))
            for i in level:
                pos_of[i] = len(order)
                order.append(i)
        remap = {old: new for new, old in enumerate(order)}
        frames = [frames[i] for i in order]
        for f in frames:
            f.parent = remap[f.parent] if f.parent >= 0 else -1
        body_frame = {b: remap[i] for b, i in body_frame.items()}
        depth = [depth[i] for i in order]

        jnt_axis = model.jnt_axis.astype(float)
        jnt_pos = model.jnt_pos.astype(float)

        # ---- local transforms. "Generic" frames (hinge, slide, joint-less) share one formula,
        # T = C + s CK + (1 - c) CK2 + d CA, with C the constant offset, s and c the sine and
        # cosine of the hinge angle and d the slide displacement: Rodrigues' formula
        # R = I + s K + (1 - c) K^2 (K the cross-product matrix of the unit axis) about the
        # anchor a (translation a - R a), or the slide along the axis, premultiplied by C. A
        # frame without a hinge (slide) reads its angle (displacement) from an appended zero,
        # which makes that term exactly zero. Ball and free frames, and mocap frames when poses
        # are passed, are computed separately and merged in.
        special = {i for i, f in enumerate(frames) if f.jtype in (_BALL, _FREE)}
        generic = [i for i in range(n) if i not in special]
        c, k1, k2, sl = (np.zeros((len(generic), 3, 4)) for _ in range(4))
        hinge_adr = np.full(len(generic), self.nq)
        slide_adr = np.full(len(generic), self.nq)
        for r, i in enumerate(generic):
            f = frames[i]
            c[r] = eye34 if f.const is None else f.const
            cm = c[r, :, :3]
            if f.jtype == _HINGE:
                kk = _skew_np(jnt_axis[f.joint])
                k1[r] = _pose_np(cm @ kk, -cm @ kk @ jnt_pos[f.joint])
                k2[r] = _pose_np(cm @ kk @ kk, -cm @ kk @ kk @ jnt_pos[f.joint])
                hinge_adr[r] = model.jnt_qposadr[f.joint]
            elif f.jtype == _SLIDE:
                sl[r, :, 3] = cm @ jnt_axis[f.joint]
                slide_adr[r] = model.jnt_qposadr[f.joint]
        q0 = np.append(model.qpos0, 0.0)
        self._generic = {
            "n": len(generic), "c": self._tensor(c[..., None]), "k1": self._tensor(k1[..., None]),
            "k2": self._tensor(k2[..., None]), "sl": self._tensor(sl[..., None]),
            "hinge": bool((hinge_adr < self.nq).any()), "hinge_adr": self._index(hinge_adr),
            "hinge_q0": self._tensor(q0[hinge_adr][:, None]),
            "slide": bool((slide_adr < self.nq).any()), "slide_adr": self._index(slide_adr),
            "slide_q0": self._tensor(q0[slide_adr][:, None]),
        }
        balls = [i for i in range(n) if frames[i].jtype == _BALL]
        frees = [i for i in range(n) if frames[i].jtype == _FREE]
        self._ball = None
        if balls:
            js = [frames[i].joint for i in balls]
            bc = np.stack([eye34 if frames[i].const is None else frames[i].const for i in balls])
            self._ball = {
                "n": len(balls), "adr": self._index(model.jnt_qposadr[js][:, None] + np.arange(4)),
                "cm": self._tensor(bc[:, :, :3]),
                "cpa": self._tensor(bc[:, :, 3] + np.einsum("nij,nj->ni", bc[:, :, :3],
                                                            jnt_pos[js]))[..., None],
                "anchor": self._tensor(jnt_pos[js])}
        self._free = None
        if frees:
            adr = model.jnt_qposadr[[frames[i].joint for i in frees]][:, None] + np.arange(7)
            self._free = {"n": len(frees), "adr": self._index(adr)}
        # mocap frames are generic; when poses are passed, their rows are replaced
        mocap_rows = [r for r, i in enumerate(generic) if frames[i].mocap >= 0]
        self._mocap = None
        if mocap_rows:
            keep = [r for r in range(len(generic)) if r not in set(mocap_rows)]
            self._mocap = {
                "keep": self._index(keep), "rows": self._index(mocap_rows),
                "perm": self._index(np.argsort(np.array(keep + mocap_rows), kind="stable")),
                "ids": self._index([frames[generic[r]].mocap for r in mocap_rows])}
        # rows of cat([generic, balls, frees, world]) -> level order
        inv = np.empty(n + 1, dtype=np.int64)
        inv[np.array(generic + balls + frees, dtype=np.int64)] = np.arange(n)
        inv[n] = n
        self._local_perm = self._sel(inv, n + 1)
        self._world_row = self._tensor(eye34[None, ..., None])  # (1, 3, 4, 1)
        self._e3 = self._tensor(np.array([0.0, 0.0, 0.0, 1.0]).reshape(1, 1, 4, 1))

        # ---- composition schedules
        # levels: (start, length, selector of the parents in the previous level's block)
        starts = np.searchsorted(depth, np.arange(1, max(depth, default=0) + 2))
        self._levels = []
        for d in range(len(starts) - 1):
            s, e = int(starts[d]), int(starts[d + 1])
            par = None
            if d > 0:
                ps = int(starts[d - 1])
                par = self._sel([frames[i].parent - ps for i in range(s, e)], s - ps)
            self._levels.append((s, e - s, par))
        # pointer jumping: after step k each frame holds its pose relative to its 2^k-th
        # ancestor (the world row is its own ancestor)
        anc = np.array([f.parent if f.parent >= 0 else root for f in frames] + [root])
        self._jumps = []
        while (anc[:n] != root).any():
            self._jumps.append(self._index(anc))
            anc = anc[anc]

        # ---- targets
        site_body = [int(model.site_bodyid[s]) for s in self.site_ids]
        self._body_rows = self._index([body_frame.get(b, root) for b in self.body_ids])
        self._site_rows = self._index([body_frame.get(b, root) for b in site_body])
        s_mat = _quat_to_mat_np(model.site_quat[list(self.site_ids)].reshape(-1, 4))
        s_pos = model.site_pos[list(self.site_ids)].astype(float).reshape(-1, 3)
        self._site_off = self._tensor(_pose_np(s_mat.reshape(-1, 3, 3), s_pos)[..., None])

        # ---- Jacobian. Each dof of the evaluated frames is read off one frame (the world row
        # for the translations of a free joint) as a local axis and a local anchor. Rotational
        # dofs give (ang, lin) =
        # (a, c x a), translational ones (0, a); a point p moved by the dof then has jacr = ang
        # and jacp = ang x p + lin = [-[p]x | I] [ang; lin] (a x (p - c), or a).
        d_frame, d_cols, d_rot, d_index, d_body = [], [], [], [], []

        def add(frame, axis, anchor, rot, index, body):
            d_frame.append(frame)
            d_cols.append(np.stack([np.append(axis, 0.0), np.append(anchor, 1.0)], axis=1))
            d_rot.append(rot)
            d_index.append(index)
            d_body.append(body)

        for i, f in enumerate(frames):
            if f.joint < 0:
                continue
            dadr = int(model.jnt_dofadr[f.joint])
            if f.jtype in (_HINGE, _SLIDE):
                add(i, jnt_axis[f.joint], jnt_pos[f.joint], f.jtype == _HINGE, dadr, f.body)
                continue
            anchor = jnt_pos[f.joint]
            if f.jtype == _FREE:
                for k in range(3):
                    add(root, np.eye(3)[k], np.zeros(3), False, dadr + k, f.body)
                dadr, anchor = dadr + 3, np.zeros(3)
            for k in range(3):
                add(i, np.eye(3)[k], anchor, True, dadr + k, f.body)
        n_dofs = len(d_index)
        rot = np.array(d_rot, dtype=bool).reshape(-1, 1, 1)
        self._dof_frames = self._index(d_frame)
        cols = np.reshape(d_cols, (-1, 4, 2))
        self._dof_axis = self._tensor(cols[:, :3, 0, None, None])
        self._dof_anchor = self._tensor(cols[:, :3, 1, None, None])
        self._dof_rot, self._dof_trans = self._tensor(rot), self._tensor(~rot)
        # qvel columns <- rows of cat([evaluated dofs, a zero row])
        col = np.full(self.nv, n_dofs, dtype=np.int64)
        col[np.array(d_index, dtype=np.int64)] = np.arange(n_dofs)
        self._dof_select = self._sel(col, n_dofs)
        self._dof_pad = n_dofs < self.nv
        dof_body = [*d_body, -1]
        targets = (*self.body_ids, *site_body)
        chains = [_ancestors(model, b) for b in targets]
        affects = np.array([[dof_body[k] in chain for k in col] for chain in chains],
                           dtype=float).reshape(len(targets), 1, self.nv)
        self._affects = self._tensor(affects)  # (n_targets, 1, nv)
        # p -> the 3x6 block [-[p]x | I], flattened row-major, as p @ lever + lever0
        lever = np.zeros((3, 3, 6))
        for k in range(3):
            lever[k, :, :3] = -_skew_np(np.eye(3)[k])
        lever0 = np.zeros((3, 6))
        lever0[:, 3:] = np.eye(3)
        self._lever = self._tensor(lever.reshape(3, 18))
        self._lever0 = self._tensor(lever0.reshape(18))

        # ---- qvel -> d(qpos)/dt (constant ones for hinge, slide and free-joint positions)
        vconst = np.zeros((self.nq, self.nv))
        quat_blocks = []
        for j in range(model.njnt):
            qa, da, jt = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j]), int(model.jnt_type[j])
            if jt in (_HINGE, _SLIDE):
                vconst[qa, da] = 1.0
                continue
            if jt == _FREE:
                vconst[qa:qa + 3, da:da + 3] = np.eye(3)
                qa, da = qa + 3, da + 3
            quat_blocks.append((qa, da))
        self._vmap_const = self._tensor(vconst)
        self._vmap_quat = self._index([qa + k for qa, _ in quat_blocks for k in range(4)])
        self._vmap_flat = self._index([(qa + r) * self.nv + da + c for qa, da in quat_blocks
                                       for r in range(4) for c in range(3)])

    # ------------------------------------------------------------------ evaluation
    # Internally transforms are (n, 3, 4, B): n frames, 3x4 [R | p], then the flat batch.
    def _inputs(self, qpos, mocap_pos, mocap_quat):
        """Inputs converted, batch flattened and moved last, and the batch shape."""
        qpos = torch.as_tensor(qpos, dtype=self.dtype, device=self.device)
        if qpos.ndim == 0 or qpos.shape[-1] != self.nq:
            raise ValueError(f"qpos must have shape (..., nq) with nq={self.nq} for this model, "
                             f"got shape {tuple(qpos.shape)}")
        batch = qpos.shape[:-1]
        mocap = []
        for name, raw, width in (("mocap_pos", mocap_pos, 3), ("mocap_quat", mocap_quat, 4)):
            value = None
            if raw is not None:
                value = torch.as_tensor(raw, dtype=self.dtype, device=self.device)
                if value.ndim < 2 or tuple(value.shape[-2:]) != (self.nmocap, width):
                    raise ValueError(f"{name} must have shape (..., nmocap, {width}) with "
                                     f"nmocap={self.nmocap}, got shape {tuple(value.shape)}")
                batch = torch.broadcast_shapes(batch, value.shape[:-2])
            mocap.append(value)
        batch = tuple(batch)
        q_t = qpos.expand(*batch, self.nq).reshape(-1, self.nq).t().contiguous()  # (nq, B)
        mocap = [None if v is None else
                 v.expand(*batch, *v.shape[-2:]).reshape(-1, *v.shape[-2:]).permute(1, 2, 0)
                 for v in mocap]  # (nmocap, 3 or 4, B)
        return q_t, mocap[0], mocap[1], batch

    def _compose(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``a * b`` for 3x4 transforms (n, 3, 4, B): [Ra Rb | Ra pb + pa]."""
        out = a[:, :, 0:1] * b[:, 0:1]
        out = torch.addcmul(out, a[:, :, 1:2], b[:, 1:2])
        out = torch.addcmul(out, a[:, :, 2:3], b[:, 2:3])
        return torch.addcmul(out, a[:, :, 3:4], self._e3)

    def _local(self, q_t, mocap_pos, mocap_quat) -> torch.Tensor:
        """Every frame's transform (F + 1, 3, 4, B) relative to its parent, in level order,
        the world (identity) row last."""
        g, nb = self._generic, q_t.shape[1]
        tf = g["c"]
        if g["hinge"] or g["slide"]:
            q_ext = torch.cat([q_t, q_t.new_zeros((1, nb))], dim=0)
        if g["hinge"]:
            ang = (q_ext.index_select(0, g["hinge_adr"]) - g["hinge_q0"])[:, None, None, :]
            tf = torch.addcmul(torch.addcmul(tf, torch.sin(ang), g["k1"]),
                               1 - torch.cos(ang), g["k2"])
        if g["slide"]:
            disp = (q_ext.index_select(0, g["slide_adr"]) - g["slide_q0"])[:, None, None, :]
            tf = torch.addcmul(tf, disp, g["sl"])
        tf = tf.expand(g["n"], 3, 4, nb)
        if self._mocap is not None and (mocap_pos is not None or mocap_quat is not None):
            m = self._mocap
            old = tf.index_select(0, m["rows"])
            rot = old[:, :, :3] if mocap_quat is None else _quat_to_mat(
                mocap_quat.index_select(0, m["ids"]))
            pos = old[:, :, 3] if mocap_pos is None else mocap_pos.index_select(0, m["ids"])
            new = torch.cat([rot, pos.unsqueeze(2)], dim=2)
            tf = torch.cat([tf.index_select(0, m["keep"]), new]).index_select(0, m["perm"])
        parts = [tf]
        if self._ball is not None:
            b = self._ball
            quat = q_t.index_select(0, b["adr"]).unflatten(0, (b["n"], 4))
            rot = torch.einsum("nij,njkb->nikb", b["cm"], _quat_to_mat(quat))
            pos = b["cpa"] - torch.einsum("nikb,nk->nib", rot, b["anchor"])
            parts.append(torch.cat([rot, pos.unsqueeze(2)], dim=2))
        if self._free is not None:
            qf = q_t.index_select(0, self._free["adr"]).unflatten(0, (self._free["n"], 7))
            parts.append(torch.cat([_quat_to_mat(qf[:, 3:]), qf[:, :3].unsqueeze(2)], dim=2))
        parts.append(self._world_row.expand(1, 3, 4, nb))
        return _select(torch.cat(parts), 0, self._local_perm)

    def _strategy(self, nb: int) -> str:
        if self.strategy != "auto":
            return self.strategy
        if nb < SMALL_BATCH:
            return "matmul"
        return "jumps" if nb < LEVEL_BATCH else "levels"

    def _world(self, q_t, mocap_pos, mocap_quat) -> torch.Tensor:
        """World transforms (F + 1, 3, 4, B) of every frame."""
        tf = self._local(q_t, mocap_pos, mocap_quat)
        nb = q_t.shape[1]
        strategy = self._strategy(nb)
        if strategy == "matmul":  # pointer jumping with 4x4 matrix products, batch first
            bottom = self._e3.expand(self._nframes + 1, 1, 4, nb)
            tf = torch.cat([tf, bottom], dim=1).permute(3, 0, 1, 2).contiguous()
            for anc in self._jumps:
                tf = tf.index_select(1, anc) @ tf
            return tf[:, :, :3].permute(1, 2, 3, 0)
        if strategy == "jumps":
            for anc in self._jumps:
                tf = self._compose(tf.index_select(0, anc), tf)
            return tf
        if strategy != "levels":
            raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")
        levels = []
        for start, length, par in self._levels:
            local = tf.narrow(0, start, length)
            levels.append(self._compose(_select(levels[-1], 0, par), local) if levels else local)
        levels.append(tf.narrow(0, self._nframes, 1))
        return torch.cat(levels)

    def _jacobians(self, tf, points) -> tuple[torch.Tensor, torch.Tensor]:
        """jacp, jacr (B, n_targets, 3, nv) of the target points (B, n_targets, 3)."""
        nb, nt = points.shape[0], points.shape[1]
        wd = tf.index_select(0, self._dof_frames)  # (n_dofs, 3, 4, B)
        u, v = self._dof_axis, self._dof_anchor  # (n_dofs, 3, 1, 1) each
        axis = torch.addcmul(torch.addcmul(wd[:, :, 0] * u[:, 0], wd[:, :, 1], u[:, 1]),
                             wd[:, :, 2], u[:, 2])
        anchor = torch.addcmul(torch.addcmul(torch.addcmul(wd[:, :, 3], wd[:, :, 0], v[:, 0]),
                                             wd[:, :, 1], v[:, 1]), wd[:, :, 2], v[:, 2])
        ang = axis * self._dof_rot
        lin = torch.linalg.cross(anchor, ang, dim=1) + axis * self._dof_trans
        motion = torch.cat([ang, lin], dim=1)  # (n_dofs, 6, B)
        if self._dof_pad:
            motion = torch.cat([motion, motion.new_zeros((1, 6, nb))])
        motion = _batch_first(_select(motion, 0, self._dof_select).transpose(0, 1))  # (B, 6, nv)
        lever = (points @ self._lever + self._lever0).reshape(nb, nt * 3, 6)
        jacp = torch.bmm(lever, motion).reshape(nb, nt, 3, self.nv) * self._affects
        jacr = motion[:, None, :3] * self._affects
        return jacp, jacr

    def _evaluate(self, qpos, mocap_pos, mocap_quat, jacobian: bool):
        q_t, mocap_pos, mocap_quat, batch = self._inputs(qpos, mocap_pos, mocap_quat)
        tf = self._world(q_t, mocap_pos, mocap_quat)
        body = tf.index_select(0, self._body_rows)
        site = self._compose(tf.index_select(0, self._site_rows), self._site_off)
        body_pos, site_pos = _batch_first(body[:, :, 3]), _batch_first(site[:, :, 3])

        def out(x):
            return x.reshape(*batch, *x.shape[1:])

        fk = KinematicsResult(out(body_pos), out(_batch_first(body[:, :, :3])),
                              out(site_pos), out(_batch_first(site[:, :, :3])))
        if not jacobian:
            return fk, None
        jacp, jacr = self._jacobians(tf, torch.cat([body_pos, site_pos], dim=1))
        nbod = len(self.body_ids)
        return fk, JacobianResult(out(jacp[:, :nbod]), out(jacr[:, :nbod]),
                                  out(jacp[:, nbod:]), out(jacr[:, nbod:]))

    # ------------------------------------------------------------------ public API
    def forward(self, qpos, mocap_pos=None, mocap_quat=None) -> KinematicsResult:
        """World poses of the chosen bodies and sites for ``qpos`` of shape (..., nq).

        ``mocap_pos`` (..., nmocap, 3) and ``mocap_quat`` (..., nmocap, 4) replace the model
        pose of the mocap bodies; their leading dimensions broadcast with those of ``qpos``.
        Inputs that are not tensors of this instance's dtype and device are converted.
        """
        return self._evaluate(qpos, mocap_pos, mocap_quat, jacobian=False)[0]

    __call__ = forward

    def jacobian(self, qpos, mocap_pos=None, mocap_quat=None) -> JacobianResult:
        """Translational and rotational Jacobians (..., n, 3, nv) w.r.t. ``qvel`` of the chosen
        bodies and sites, as ``mujoco.mj_jacBody`` / ``mujoco.mj_jacSite`` compute them."""
        return self._evaluate(qpos, mocap_pos, mocap_quat, jacobian=True)[1]

    def forward_jacobian(self, qpos, mocap_pos=None, mocap_quat=None
                         ) -> tuple[KinematicsResult, JacobianResult]:
        """:meth:`forward` and :meth:`jacobian` from a single pass over the tree."""
        return self._evaluate(qpos, mocap_pos, mocap_quat, jacobian=True)

    def velocity_map(self, qpos) -> torch.Tensor:
        """The matrix (..., nq, nv) taking ``qvel`` to the time derivative of ``qpos``.

        Ones for hinge, slide and free-joint position coordinates; ``0.5 * q * (0, omega)`` for
        each quaternion ``q`` (``omega`` in the body frame). An autograd Jacobian w.r.t. ``qpos``
        times this matrix is the Jacobian w.r.t. ``qvel`` (for unit quaternions).
        """
        q_t, _, _, batch = self._inputs(qpos, None, None)
        nb = q_t.shape[1]
        out = self._vmap_const.expand(nb, self.nq, self.nv)
        if self._vmap_quat.numel():
            w, x, y, z = q_t.index_select(0, self._vmap_quat).t().unflatten(1, (-1, 4)).unbind(2)
            block = 0.5 * torch.stack([-x, -y, -z, w, -z, y, z, w, -x, -y, x, w], dim=2)
            flat = out.reshape(nb, self.nq * self.nv)
            out = flat.index_copy(1, self._vmap_flat, block.flatten(1))
        return out.reshape(*batch, self.nq, self.nv)
