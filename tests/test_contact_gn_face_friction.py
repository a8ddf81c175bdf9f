"""``contact_gn``'s ``face_friction``: the passive table face's friction coefficient, the
residual's (``cone``) or the env's own object-table friction (``mujoco``)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from trainers.contact_gn.residuals import Weights, step_residuals  # noqa: E402
from trainers.contact_gn.trainer import object_table_friction  # noqa: E402

FACE = {"table_torsion": True, "passive_face": True}


def test_object_table_friction_mixes_as_mujoco_does():
    """CubeTwoFinger's cube and table both have friction 1; the geom of higher priority gives
    the pair's friction (the cube's, priority 1), equal priorities the larger."""
    from leaderboards.face_limit import resting_template

    env, _, t = resting_template("CubeTwoFinger")
    try:
        m = env.unwrapped.model
        assert object_table_friction(m, t.object_geoms) == pytest.approx(1.0)
        cube = t.object_geoms[0]
        table = m.geom("table_top").id
        m.geom_friction[cube, 0], m.geom_friction[table, 0] = 0.7, 0.9
        assert m.geom_priority[cube] > m.geom_priority[table]
        assert object_table_friction(m, t.object_geoms) == pytest.approx(0.7)
        m.geom_priority[cube] = m.geom_priority[table]
        assert object_table_friction(m, t.object_geoms) == pytest.approx(0.9)
    finally:
        env.close()


@pytest.mark.parametrize("coupled", [False, True])
def test_the_face_holds_to_mujocos_friction(coupled):
    """The resting cube under a push, then a twist, of 0.9 of MuJoCo's bound (friction 1):
    the face at the cone's 0.8 lets it slide or turn, the face at MuJoCo's holds it; past
    MuJoCo's bound both give way."""
    from leaderboards.face_limit import resting_template, template_response

    faces = {}
    for kind in ("cone", "mujoco"):
        env, _, t = resting_template("CubeTwoFinger", coupled_face=coupled,
                                     face_friction=kind, **FACE)
        u = env.unwrapped
        faces[kind] = (t, t.initial_state(u.data.qpos[None], u.data.qvel[None]))
        env.close()
    assert faces["cone"][0].face_friction is None
    assert faces["mujoco"][0].face_friction == pytest.approx(1.0)
    t, _ = faces["cone"]
    weight = t.mass * t.gravity_norm
    for load in (0.9, 1.1):
        for push, twist in ((load * weight, 0.0), (0.0, load * weight * t.torsion_radius)):
            moved = {k: max(abs(v) for v in template_response(t_, s, push, twist, 0.8))
                     for k, (t_, s) in faces.items()}
            assert moved["cone"] > 1e-3
            assert (moved["mujoco"] > 1e-3) == (load > 1)


def test_the_table_cone_uses_the_face_friction():
    """The ``cone`` residual of a table pair whose friction is 0.9 of its normal force: zero
    with the face at MuJoCo's friction, positive at the cone's 0.8; a link's cone is the
    residual's either way."""
    from leaderboards.face_limit import resting_template
    from leaderboards.pusher_cut import push_contacts

    cones = {}
    for kind in ("cone", "mujoco"):
        env, _, t = resting_template("CubeTwoFinger", face_friction=kind, **FACE)
        u = env.unwrapped
        state = t.initial_state(u.data.qpos[None], u.data.qvel[None])
        env.close()
        n = len(t.link_names)
        c = push_contacts(t, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        c.forces[0, n, 0] = 0.9 * c.forces[0, n, 2]  # the table pair's friction
        c.torsion = torch.zeros(1, t.n_pairs - n, dtype=t.dtype)
        nxt = t.step(state, torch.zeros(1, t.n_joints, dtype=t.dtype),
                     state.pos.unsqueeze(1) + c.obj_points, c.forces, torque=c.torque())
        out = step_residuals(t, state, nxt, torch.zeros(1, t.n_joints, dtype=t.dtype), c,
                             None, None, Weights())
        cones[kind] = out["cone"][0, :t.n_pairs]
    assert float(cones["cone"][n]) > 0 and float(cones["mujoco"][n]) == 0.0
    assert float(cones["cone"][:n].abs().max()) == float(cones["mujoco"][:n].abs().max())


def test_face_friction_is_checked_and_saved(tmp_path):
    with pytest.raises(ValueError, match="face_friction must be one of cone, mujoco"):
        trainers.make("contact_gn", face_friction="table")
    with pytest.raises(ValueError, match="set passive_face=true too"):
        trainers.make("contact_gn", face_friction="mujoco")
    policy = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                           hidden=(8,), test_rollouts=2, face_friction="mujoco",
                           **FACE).fit("dexenvs/CubeTwoFinger-v1", trainers.Budget(seconds=1),
                                       seed=0, progress=False)
    assert policy.face_friction == "mujoco"
    loaded = trainers.load_policy(policy.save(tmp_path / "p"))
    assert loaded.face_friction == "mujoco"
