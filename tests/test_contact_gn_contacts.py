"""The contact parts of ``contact_gn`` around the residuals: the nearest-point anchors the
proposals are offsets from, the soft penalty-contact baseline, and the agreement measure between
proposed and MuJoCo contact forces."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
from trainers.contact_gn.penalty import PenaltyContact, penalty_forces, penalty_step  # noqa: E402
from trainers.contact_gn.residuals import _link_point_distance, surface_anchors  # noqa: E402
from trainers.contact_gn.template import State, box_sdf  # noqa: E402
from trainers.contact_gn.trainer import LINKS, template_for  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"
F64 = torch.float64


def test_anchors_lie_on_the_link_and_on_the_box(scene):
    _, t, state = scene
    pos, mat = t.link_poses(state.q)
    obj_pt, link_pt = surface_anchors(t, state, pos, mat)
    # the link point is on its link's surface, the object point on or in the box
    assert torch.allclose(_link_point_distance(t, link_pt), torch.zeros(1, 2, dtype=F64),
                          atol=1e-9)
    assert float(box_sdf(obj_pt, t.object_half).max()) <= 1e-8  # (the sdf smooths by 1e-9)
    # and the object point is the box point nearest to the link point: the gap equals the
    # link point's distance to the box
    from trainers.contact_gn.template import quat_to_mat, rotate

    rot = quat_to_mat(state.quat)
    link_world = pos + rotate(mat, link_pt)
    in_obj = rotate(rot.transpose(-1, -2).unsqueeze(1), link_world - state.pos.unsqueeze(1))
    gap = (state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), obj_pt) - link_world).norm(dim=-1)
    assert torch.allclose(gap, box_sdf(in_obj, t.object_half), atol=1e-9)
    assert float(gap.min()) > 0.005  # the fingers start open around the cube


def test_a_resting_cube_away_from_the_fingers_stays_put_under_penalty_contacts(scene):
    _, t, state = scene
    pos, mat = t.link_poses(state.q)
    qdot = torch.zeros(1, t.n_joints, dtype=F64)
    import dataclasses

    state = dataclasses.replace(state, pos=state.pos + torch.tensor([[0.1, 0.0, 0.0]],
                                                                    dtype=F64))
    s = state
    for _ in range(25):  # one second
        s = penalty_step(t, s, qdot, (pos, mat), (pos, mat), PenaltyContact())
    assert float((s.pos - state.pos).norm()) < 3e-3
    assert float(s.vel.norm()) < 0.02


def test_a_penetrating_link_pushes_the_cube_away_and_a_far_one_barely(scene):
    _, t, state = scene
    pos, mat = t.link_poses(state.q)
    vel = torch.zeros_like(pos)
    # the cube centred 1 mm inside the first fingertip's nearest point: strong outward push
    _, link_pt = surface_anchors(t, state, pos, mat)
    from trainers.contact_gn.template import rotate

    tip = pos[:, 0] + rotate(mat[:, 0], link_pt[:, 0])
    away = state.pos - tip
    away = away / away.norm()
    h = float(t.object_half[0])
    inside = State(q=state.q, pos=tip + away * (h - 1e-3), quat=torch.tensor(
        [[1.0, 0, 0, 0]], dtype=F64), vel=state.vel * 0, omega=state.omega * 0)
    _, f_in = penalty_forces(t, inside, pos, mat, vel, PenaltyContact())
    assert float((f_in[0, 0] * away[0]).sum()) > 0.3  # newtons, along the push direction
    far = State(q=state.q, pos=tip + away * (h + 0.02), quat=inside.quat, vel=inside.vel,
                omega=inside.omega)
    _, f_far = penalty_forces(t, far, pos, mat, vel, PenaltyContact())
    assert float(f_far[0, 0].norm()) < 1e-3 * float(f_in[0, 0].norm())


def test_bad_penalty_parameters_are_refused():
    with pytest.raises(ValueError, match="softness"):
        PenaltyContact(softness=0.0)
    with pytest.raises(ValueError, match="substeps"):
        PenaltyContact(substeps=0)


def test_mujoco_pair_forces_carry_the_resting_cube(scene):
    from trainers.contact_gn.agreement import mujoco_pair_forces

    env, _, _ = scene
    u = env.unwrapped
    m, d = u.model, u.data
    for _ in range(10):
        mujoco.mj_step(m, d)
    table = [int(m.geom("table_top").bodyid[0])]
    fingers = [[int(m.body(b).id)] for b in LINKS["CubeTwoFinger"]]
    f = mujoco_pair_forces(m, d, int(m.geom("cube_geom").id), fingers + [table])
    weight = float(m.body("cube").mass[0]) * 9.81
    assert f[-1, 2] == pytest.approx(weight, rel=0.05)  # the table pushes up with the weight
    assert np.allclose(f[:2], 0.0)  # the open fingers do not touch


def test_force_agreement_reports_every_pair(tmp_path):
    import trainers
    from trainers.contact_gn.agreement import force_agreement

    trainer = trainers.make("contact_gn", solver="adam", pool=8, batch=4, horizon=4,
                            hidden=(16,), test_rollouts=4)
    policy = trainer.fit(ENV, trainers.Budget(seconds=3), seed=0, progress=False)
    report = force_agreement(policy.save(tmp_path / "p"), ENV, seeds=[0], max_steps=8)
    assert report["steps"] == 8
    assert set(report["pairs"]) == {"rh_ffdistal", "rh_thdistal", "table"}
    table = report["pairs"]["table"]
    weight = 0.036288 * 9.81
    assert table["mujoco_mean"] == pytest.approx(weight, rel=0.2)
    assert 0.0 <= table["contact_agreement"] <= 1.0
    with pytest.raises(ValueError, match="threshold"):
        force_agreement(policy, ENV, seeds=[0], threshold=0.0)


def test_the_penalty_baseline_trains_and_deploys(tmp_path):
    import trainers
    from dexenvs.harness import evaluate

    trainer = trainers.make("contact_gn", contact_model="penalty", solver="adam", pool=8,
                            batch=4, horizon=4, hidden=(16,), test_rollouts=4)
    policy = trainer.fit(ENV, trainers.Budget(seconds=4), seed=0, progress=False)
    assert trainer._updates >= 1
    loaded = trainers.load_policy(policy.save(tmp_path / "p"))
    assert loaded.contact_model == "penalty"
    result = evaluate(loaded, ENV, episodes=1, max_steps=5)
    assert len(result.episodes) == 1
    with pytest.raises(ValueError, match="contact_model"):
        trainers.make("contact_gn", contact_model="soft")


@pytest.mark.parametrize("pairs", [1, 4])
def test_the_resting_bias_spreads_the_table_pairs_and_they_carry_the_cube(scene, pairs):
    """An untrained network with ``table_pairs`` pairs: the table points sit on the table plane
    under their object points, spread on a ring over the bottom face (one pair: its centre),
    sharing the weight; the cube at rest is then consistent (no gap, cone, slip or overlap) and
    one template step leaves it (almost) where it was."""
    import dataclasses

    from trainers.contact_gn.residuals import Weights, step_residuals
    from trainers.contact_gn.template import quat_to_mat, rotate
    from trainers.contact_gn.trainer import (
        decode,
        encode,
        make_network,
        n_features,
        n_outputs,
        resting_bias,
    )

    env, base, state = scene
    t = template_for(env.unwrapped, LINKS["CubeTwoFinger"], "float64", table_pairs=pairs)
    assert t.n_pairs == 2 + pairs
    net = make_network(n_features(t), n_outputs(t, "proposed"), (16,), F64)
    with torch.no_grad():  # no motion and zero link forces whatever the input
        net[-1].weight.zero_()
    resting_bias(net, t, 0.1)
    x, anchors = encode(t, state, state.pos, state.quat)
    qdot, contacts = decode(t, net(x), state, 0.1, 2.0, anchors)
    table = slice(2, 2 + pairs)
    f, obj = contacts.forces[0, table], contacts.obj_points[0, table]
    weight = -t.mass * float(t.gravity[2])
    assert torch.allclose(f.sum(0), torch.tensor([0.0, 0.0, weight], dtype=F64), atol=1e-12)
    h = float(t.object_half[0])
    assert torch.allclose(obj[:, 2], torch.full((pairs,), -h, dtype=F64))
    radii = obj[:, :2].norm(dim=-1)
    assert torch.allclose(radii, torch.full((pairs,), 0.0 if pairs == 1 else 0.5 * h,
                                            dtype=F64), atol=1e-12)
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1), obj[None])
    partner = contacts.partner_points[0, table]
    assert torch.allclose(partner[:, :2], world[0, :, :2], atol=1e-12)
    assert torch.allclose(partner[:, 2], torch.full((pairs,), t.table_z, dtype=F64))
    # the cube rests 1 mm above the template's table plane (see template_for): put it on it
    state = dataclasses.replace(state, pos=state.pos - torch.tensor(
        [[0.0, 0.0, float(world[0, :, 2].min()) - t.table_z]], dtype=F64),
        vel=torch.zeros_like(state.vel), omega=torch.zeros_like(state.omega))
    qdot = torch.zeros_like(qdot)
    points = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1),
                                             contacts.obj_points)
    nxt = t.step(state, qdot, points, contacts.forces)
    assert float((nxt.pos - state.pos).norm()) < 1e-9
    assert float(nxt.omega.norm()) < 1e-3  # rad/s: the settled cube tilts by a few mrad
    terms = step_residuals(t, state, nxt, qdot, contacts, nxt.pos, nxt.quat, Weights(),
                           friction_model="coulomb")
    assert float(terms["cone"].abs().max()) < 1e-9
    # the settled cube's few-mrad tilt leaves traces (a 1 mm slip under its weight would be
    # 0.035; 1 mm of overlap 0.3)
    assert float(terms["slip"].abs().max()) < 1e-4
    assert float(terms["overlap"].abs().max()) < 1e-4
    table_gap = terms["gap_force"].reshape(-1, 3, 3)[2:]
    assert float(table_gap.abs().max()) < 1e-5


def test_a_policy_keeps_its_table_pairs_and_refuses_a_bad_count(tmp_path):
    import trainers
    from trainers.api import CheckpointError
    from trainers.contact_gn.trainer import ContactGNPolicy

    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, table_pairs=3)
    policy = trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    loaded = trainers.load_policy(policy.save(tmp_path / "p"))
    assert loaded.table_pairs == 3
    env = gym.make(ENV)
    try:
        env.reset(seed=0)
        loaded.bind(env.unwrapped)
        loaded.act(None)
        assert loaded.last_forces.shape == (2 + 3, 3)
    finally:
        env.close()
    with pytest.raises(CheckpointError, match="table_pairs must be >= 1"):
        ContactGNPolicy(weights={}, links=["a"], hidden=[8], output_scale=0.1,
                        velocity_scale=1.0, stiffness=1.0, table_pairs=0, env_id=ENV,
                        action_mode="joint_pos")
    with pytest.raises(ValueError, match="table_pairs must be >= 1"):
        trainers.make("contact_gn", table_pairs=0)


def test_a_policy_keeps_its_table_torsion_and_corners_exclude_it(tmp_path):
    """``table_torsion``: one more output per table pair, a moment about the vertical within
    ``mu r f_n``; the saved policy rebuilds the same network (its deployment leaves the table
    alone), and torsion with corner pairs is refused."""
    import trainers

    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, table_torsion=True,
                            friction_model="coulomb")
    policy = trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    t = trainer.template
    assert t.table_torsion and t.torsion_radius > 0
    assert trainer.net[-1].out_features == t.n_joints + 9 * t.n_pairs + 1
    loaded = trainers.load_policy(policy.save(tmp_path / "p"))
    assert loaded.table_torsion
    env = gym.make(ENV)
    try:
        env.reset(seed=0)
        loaded.bind(env.unwrapped)
        assert np.all(np.isfinite(loaded.act(None)))
    finally:
        env.close()
    with pytest.raises(ValueError, match="table_torsion"):
        trainers.make("contact_gn", table_torsion=True, table_pairs=4, table_corners=True)


def test_table_corners_put_the_four_table_pairs_at_the_lowest_corners(scene):
    """``table_corners``: whatever the network proposes for the table points, they are the
    bottom face's corners of the resting cube (MuJoCo's box-plane contacts), also when the
    cube lies turned over; the option needs four pairs."""
    import dataclasses

    import trainers
    from trainers.contact_gn.template import quat_mul, quat_to_mat
    from trainers.contact_gn.trainer import decode, encode, make_network, n_features, n_outputs

    env, _, state = scene
    t = template_for(env.unwrapped, LINKS["CubeTwoFinger"], "float64", table_pairs=4,
                     table_corners=True)
    net = make_network(n_features(t), n_outputs(t, "proposed"), (16,), F64)
    torch.nn.init.normal_(net[-1].weight, std=1.0)  # arbitrary proposals
    h = float(t.object_half[0])
    flip = torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=F64)  # upside down about x
    for quat in (state.quat, quat_mul(flip, state.quat)):
        s = dataclasses.replace(state, quat=quat)
        x, anchors = encode(t, s, s.pos, s.quat)
        _, contacts = decode(t, net(x), s, 0.1, 2.0, anchors)
        obj = contacts.obj_points[0, 2:]
        assert torch.allclose(obj.abs(), torch.full((4, 3), h, dtype=F64))
        z = (quat_to_mat(s.quat)[0] @ obj.T)[2]  # the corners' heights from the centre
        assert torch.allclose(z, torch.full((4,), float(z.min()), dtype=F64), atol=2e-3 * h)
        assert float(z.max()) < 0.0  # the bottom face, not the top
    with pytest.raises(ValueError, match="table_corners needs table_pairs=4"):
        trainers.make("contact_gn", table_corners=True)
