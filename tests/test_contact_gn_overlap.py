"""The ``overlap`` residual's samples and the ``collision`` term (``dense_overlap``,
``Weights.collision``): an object edge or corner that reaches into a hand body between the
sparse samples is caught by the dense ones, to the depth MuJoCo measures."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
from trainers.contact_gn.residuals import (  # noqa: E402
    Contacts,
    Weights,
    _shape_samples,
    step_residuals,
)
from trainers.contact_gn.template import State, TemplateModel  # noqa: E402

F64 = torch.float64
LINKS = ["rh_ffdistal", "rh_thdistal"]


def _template(m, joints, body, dense):
    t = TemplateModel(m, joints, LINKS, "cube", table_z=None, collision_bodies=[body])
    t.dt = 0.04
    t.dense_overlap = dense
    return t


def _world_geom(m, t, q, body):
    """MuJoCo's data at the template's joints ``q`` and the world pose (pos, mat) of the
    body's first colliding geom."""
    d = mujoco.MjData(m)
    d.qpos[:] = t.full_qpos(q[None])[0].numpy()
    mujoco.mj_kinematics(m, d)
    bid = m.body(body).id
    g = next(g for g in range(m.ngeom) if m.geom_bodyid[g] == bid
             and (m.geom_contype[g] or m.geom_conaffinity[g]))
    return d, g, d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(3, 3).copy()


def _place_cube(t, point, away):
    """A cube pose (centre, quat) whose corner sits at ``point`` with the cube on the side
    ``away`` (unit) of it, its body diagonal along ``away``: the corner is the cube's point
    nearest to anything beyond ``point`` at right angles to ``away``."""
    d = np.ones(3) / np.sqrt(3.0)
    v = np.cross(-d, away)
    s, c = np.linalg.norm(v), float(np.dot(-d, away))
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    rot = np.eye(3) + k + k @ k * ((1 - c) / s**2)  # Rodrigues: takes -d to ``away``
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(-1))
    h = float(t.object_half[0])
    centre = point + away * h * np.sqrt(3.0)
    assert np.allclose(centre + rot @ (h * np.ones(3)), point)  # the corner (+, +, +)
    return centre, quat


def _overlap(t, q, centre, quat, weights):
    state = State(q=q[None], pos=torch.tensor(centre, dtype=F64)[None],
                  quat=torch.tensor(quat, dtype=F64)[None], vel=torch.zeros(1, 3, dtype=F64),
                  omega=torch.zeros(1, 3, dtype=F64))
    z = torch.zeros(1, len(LINKS), 3, dtype=F64)
    contacts = Contacts(z, z.clone(), z.clone())
    return step_residuals(t, state, state, torch.zeros_like(q)[None], contacts, None, None,
                          weights)


def _cube_depth(m, d, g, centre, quat):
    """MuJoCo's penetration (m, > 0) of the cube into geom ``g``."""
    cube = m.body("cube").id
    adr = m.jnt_qposadr[m.body_jntadr[cube]]
    d.qpos[adr:adr + 3], d.qpos[adr + 3:adr + 7] = centre, quat
    mujoco.mj_kinematics(m, d)
    cg = next(g for g in range(m.ngeom) if m.geom_bodyid[g] == cube)
    return -mujoco.mj_geomDistance(m, d, g, cg, 0.05, None)


def test_dense_capsule_samples_cover_the_axis_at_half_the_radius():
    from trainers.contact_gn.template import Shape

    cap = Shape("capsule", np.zeros(3), np.eye(3), np.array([0.01, 0.0225, 0.0]))
    sparse, r = _shape_samples(cap, (-1, 1))
    dense, r_dense = _shape_samples(cap, (-1, 1), dense=True)
    assert len(sparse) == 3 and r == r_dense == 0.01
    z = np.sort(dense[:, 2])
    assert z[0] == pytest.approx(-0.0225) and z[-1] == pytest.approx(0.0225)
    assert np.diff(z).max() <= 0.5 * 0.01 + 1e-12 and len(z) == 10


@pytest.mark.parametrize("dense", [False, True])
def test_a_cube_corner_between_a_capsules_sparse_samples(hand_model, dense):
    """The cube's corner 0.4 radius from the proximal phalanx's axis, midway between its
    centre and end sample: MuJoCo measures 0.6 radius of depth; the sparse samples see none,
    the dense ones that depth to within 3 % of the radius."""
    m, joints = hand_model
    t = _template(m, joints, "rh_ffproximal", dense)
    q = (0.5 * (t.q_low + t.q_high)).clone()
    d, g, pos, mat = _world_geom(m, t, q, "rh_ffproximal")
    r, half = m.geom_size[g, 0], m.geom_size[g, 1]
    axis, side = mat[:, 2], mat[:, 0]
    centre, quat = _place_cube(t, pos + axis * half / 2 + side * 0.4 * r, side)
    assert _cube_depth(m, d, g, centre, quat) == pytest.approx(0.6 * r, abs=1e-5)
    depth = float(_overlap(t, q, centre, quat, Weights(overlap=1.0))["overlap"].max())
    if dense:
        assert depth == pytest.approx(0.6 * r, abs=0.03 * r)
    else:
        assert depth < 1e-12


@pytest.mark.parametrize("dense", [False, True])
def test_a_cube_corner_into_a_palm_face_between_its_grid(hand_model, dense):
    """The cube's corner 5 mm into the palm's broad face, off its 3 x 3 x 3 sample grid: only
    the dense check (the object's points in the body's boxes) sees it."""
    m, joints = hand_model
    t = _template(m, joints, "rh_palm", dense)
    q = (0.5 * (t.q_low + t.q_high)).clone()
    d, g, pos, mat = _world_geom(m, t, q, "rh_palm")
    hx, hy, hz = m.geom_size[g]
    normal = mat[:, 1]
    point = pos + mat[:, 0] * hx / 2 + mat[:, 2] * hz / 2 + normal * (hy - 0.005)
    centre, quat = _place_cube(t, point, normal)
    assert _cube_depth(m, d, g, centre, quat) == pytest.approx(0.005, abs=1e-5)
    depth = float(_overlap(t, q, centre, quat, Weights(overlap=1.0))["overlap"].max())
    assert depth == (pytest.approx(0.005, abs=1e-9) if dense else 0.0)


def test_the_collision_weight_takes_the_bodies_out_of_overlap_unramped(hand_model):
    m, joints = hand_model
    t = _template(m, joints, "rh_ffproximal", True)
    q = (0.5 * (t.q_low + t.q_high)).clone()
    d, g, pos, mat = _world_geom(m, t, q, "rh_ffproximal")
    r, half = m.geom_size[g, 0], m.geom_size[g, 1]
    centre, quat = _place_cube(t, pos + mat[:, 2] * half / 2 + mat[:, 0] * 0.4 * r, mat[:, 0])
    merged = _overlap(t, q, centre, quat, Weights(overlap=1.0))
    assert "collision" not in merged
    split = _overlap(t, q, centre, quat, Weights(overlap=1.0, collision=1000.0))
    assert float(split["overlap"].abs().max()) < 1e-12  # the links are far from the cube
    assert float(split["collision"].max()) == pytest.approx(
        1000.0 * float(merged["overlap"].max()), rel=1e-9)
    state = State(q=q[None], pos=torch.tensor(centre, dtype=F64)[None],
                  quat=torch.tensor(quat, dtype=F64)[None], vel=torch.zeros(1, 3, dtype=F64),
                  omega=torch.zeros(1, 3, dtype=F64))
    z = torch.zeros(1, len(LINKS), 3, dtype=F64)
    ramped = step_residuals(t, state, state, torch.zeros_like(q)[None],
                            Contacts(z, z.clone(), z.clone()), None, None,
                            Weights(overlap=1.0, collision=1000.0), consistency=0.01)
    assert torch.equal(ramped["collision"], split["collision"])
