"""``contact_gn``'s ``contact_normals``: a link pair's contact normal from the object's nearest
face (``object``) or from the link's own surface (``link``), the latter MuJoCo's normal of a
capsule's contact, also at the cube's edges, where the nearest face is a coin toss."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
from dexenvs.experts import Expert  # noqa: E402
from dexenvs.harness.evaluate import EVAL_SEEDS  # noqa: E402
from trainers.contact_gn.residuals import link_normals, pair_normals  # noqa: E402
from trainers.contact_gn.template import quat_to_mat, rotate  # noqa: E402
from trainers.contact_gn.trainer import ContactGNConfig, template_for  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"
LINKS = ("rh_ffdistal", "rh_thdistal")


@pytest.fixture(scope="module")
def pressing():
    """CubeTwoFinger's expert from the first frozen seed's reset, up to the first step after
    which its first fingertip pushes the cube: the env, and the templates of both kinds."""
    env = gym.make(ENV)
    env.reset(seed=int(EVAL_SEEDS[0]))
    u = env.unwrapped
    expert = Expert(u)
    expert.reset()
    tip = u.model.body("rh_ffdistal").id
    cube = u.model.geom("cube_geom").id
    for _ in range(40):
        env.step(expert.act())
        if any(cube in (c.geom1, c.geom2) and tip in (u.model.geom_bodyid[c.geom1],
                                                      u.model.geom_bodyid[c.geom2])
               for c in u.data.contact[:u.data.ncon]):
            break
    else:
        pytest.fail("the expert's first fingertip never touched the cube")
    mujoco.mj_forward(u.model, u.data)  # the kinematics of the state the contacts are of
    kinds = {k: template_for(u, LINKS, "float64", contact_normals=k) for k in ("object", "link")}
    yield u, kinds
    env.close()


def test_link_normals_are_mujocos_contact_normals(pressing):
    """At each of MuJoCo's contacts of the first fingertip with the cube, the link normal at
    the contact point is MuJoCo's contact normal (within 3 degrees: the template's own
    kinematics place the fingertip a little off MuJoCo's, 1.3 degrees here); the first such
    contact of the expert is at the cube's top edge, where the object's nearest face is not
    the face MuJoCo pushes."""
    u, kinds = pressing
    m, d = u.model, u.data
    t = kinds["link"]
    tip = m.body("rh_ffdistal").id
    cube = m.geom("cube_geom").id
    q = torch.as_tensor(d.qpos[None, t.qpos_index.numpy()])
    state = t.initial_state(d.qpos[None], d.qvel[None])
    link_pos, link_mat = t.link_poses(q)
    rot = quat_to_mat(state.quat)[0]
    seen = 0
    for c in d.contact[:d.ncon]:
        if cube not in (c.geom1, c.geom2) or tip not in (m.geom_bodyid[c.geom1],
                                                          m.geom_bodyid[c.geom2]):
            continue
        into_cube = c.frame[:3] * (1.0 if c.geom2 == cube else -1.0)
        world = torch.as_tensor(c.pos)
        partner = torch.zeros(1, len(LINKS), 3, dtype=torch.float64)
        partner[0, 0] = rotate(link_mat[0, 0].T, world - link_pos[0, 0])
        obj = torch.zeros_like(partner)
        obj[0, 0] = rotate(rot.T, world - state.pos[0])
        got = pair_normals(t, state.quat, obj, partner, link_mat)[0, 0].numpy()
        assert np.degrees(np.arccos(np.clip(got @ into_cube, -1, 1))) < 3.0
        face = pair_normals(kinds["object"], state.quat, obj, partner, link_mat)[0, 0].numpy()
        assert np.degrees(np.arccos(np.clip(face @ into_cube, -1, 1))) > 30.0
        seen += 1
    assert seen


def test_link_normals_of_a_capsule(pressing):
    """Beside a capsule's axis the normal points radially away from it, past an end along
    the line from that end; every normal is a unit vector."""
    _, kinds = pressing
    t = kinds["link"]
    shape = t.link_shapes[0][0]
    assert shape.kind == "capsule"
    radius, half = float(shape.size[0]), float(shape.size[1])
    mat = np.asarray(shape.mat)
    axis = mat[:, 2]
    side = mat[:, 0]
    points = np.stack([shape.pos + 0.3 * half * axis + 2 * radius * side,
                       shape.pos + (half + radius) * axis + 0.5 * radius * side])
    normals = link_normals(t, torch.as_tensor(points[:, None].repeat(len(LINKS), 1)))
    n = normals[:, 0].numpy()
    np.testing.assert_allclose(n[0], side, atol=1e-9)
    tip = (half + radius) * axis + 0.5 * radius * side - half * axis  # from the end's centre
    np.testing.assert_allclose(n[1], tip / np.linalg.norm(tip), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(normals.numpy(), axis=-1), 1.0, atol=1e-12)


def test_contact_normals_are_checked_and_saved(tiny_reloaded, acts):
    with pytest.raises(ValueError, match="contact_normals must be one of object, link"):
        ContactGNConfig(contact_normals="surface")
    policy, again = tiny_reloaded(force_model="cone", link_torsion=True, contact_normals="link")
    assert policy.contact_normals == "link"
    assert again.contact_normals == "link"

    def bound_with_link_normals(p, _action):
        assert p.template.contact_normals == "link"

    acts(again, 1, bound_with_link_normals)
