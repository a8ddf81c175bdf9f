"""``contact_gn``'s ``balance`` option: the network proposes the contact wrench on the object, and
the pairs' forces are corrected to it by the least change weighted toward the pairs in contact
(:func:`~trainers.contact_gn.trainer.balance_forces`)."""

from __future__ import annotations

import dataclasses

import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from trainers.contact_gn.template import quat_to_mat, rotate  # noqa: E402
from trainers.contact_gn.trainer import (  # noqa: E402
    BALANCE_GAP,
    ContactGNConfig,
    balance_forces,
    decode,
    encode,
    initial_network,
    n_outputs,
    pair_gaps,
    passive_support,
    wrench_index,
)

ENV = "dexenvs/CubeGrasp-v2"
F64 = torch.float64


def _wrench(state, points, forces):
    r = points - state.pos.unsqueeze(1)
    return torch.cat([forces.sum(1), torch.linalg.cross(r, forces, dim=-1).sum(1)], -1)


def test_balanced_forces_meet_the_wrench_and_move_the_far_pairs_least(scene):
    """For random forces at random points on the cube, the corrected forces sum to the asked
    wrench (force and moment) to 1e-7 (the ridge's error, for forces near 1 N); forces that
    already do are left as they are; and a pair 15 cm away takes about 1 / (1 + 15^2) of a
    touching pair's change, as its weight says."""
    _, t, state = scene
    g = torch.Generator().manual_seed(0)
    b, k = 8, 7
    s = dataclasses.replace(state, pos=state.pos.expand(b, 3), quat=state.quat.expand(b, 4))
    half = t.object_half
    points = s.pos.unsqueeze(1) + (2 * torch.rand(b, k, 3, generator=g, dtype=F64) - 1) * half
    forces = torch.randn(b, k, 3, generator=g, dtype=F64)
    wrench = torch.randn(b, 6, generator=g, dtype=F64) * torch.tensor([1, 1, 1, .02, .02, .02],
                                                                      dtype=F64)
    gaps = torch.zeros(b, k, dtype=F64)
    out = balance_forces(t, s, points, forces, wrench, gaps)
    torch.testing.assert_close(_wrench(s, points, out), wrench, atol=1e-7, rtol=0)
    again = balance_forces(t, s, points, out, wrench, gaps)
    torch.testing.assert_close(again, out, atol=1e-7, rtol=0)
    # a pure force change of the target: with every pair at the centre line, the change is
    # shared as the inverse weights say
    centred = s.pos.unsqueeze(1).expand(b, k, 3).clone()
    far = gaps.clone()
    far[:, -1] = 0.15
    moved = balance_forces(t, s, centred, torch.zeros_like(forces), wrench * torch.tensor(
        [1, 1, 1, 0, 0, 0], dtype=F64), far)
    ratio = moved[:, -1].norm(dim=-1) / moved[:, 0].norm(dim=-1)
    torch.testing.assert_close(ratio, torch.full_like(ratio, 1 / (1 + (0.15 / BALANCE_GAP) ** 2)))


def test_the_untrained_balance_network_rests_the_cube_on_the_table(scene):
    """At reset the cube rests on the table, the fingers away from it: the untrained network's
    wrench (its bias; the input weights zeroed) carries the weight and the table pair takes it
    (the links next to none), so the template leaves the cube's velocity as it is, as
    without ``balance``."""
    _, t, state = scene
    torch.manual_seed(0)
    net = initial_network(t, ContactGNConfig(balance=True), F64).requires_grad_(False)
    net[-1].weight.zero_()
    assert net[-1].out_features == n_outputs(t, "proposed", True) == n_outputs(t, "proposed") + 6
    x, anchors = encode(t, state, state.pos, state.quat)
    qdot, c = decode(t, net(x), state, 0.1, 2.0, anchors, balance=True)
    weight = -t.mass * float(t.gravity[2])
    gaps = pair_gaps(t, state, anchors, t.link_poses(state.q))
    assert float(gaps[0, -1]) < 1e-3 < float(gaps[0, :-1].min())  # table touches, links do not
    assert abs(float(c.forces[0, -1, 2]) - weight) < 0.1 * weight
    assert float(c.forces[0, :-1].norm(dim=-1).max()) < 0.1 * weight
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1), c.obj_points)
    nxt = t.step(state, qdot, world, c.forces)
    # no net force: the velocity the reset left (the cube settling) is kept
    torch.testing.assert_close(nxt.vel, state.vel, atol=1e-9, rtol=0)


def test_a_lifted_cube_is_carried_by_the_touching_links(scene):
    """Lift the cube 15 cm, the hand left where it is: the same network's wrench still
    carries the weight, now given to the links nearest the cube, and the table pair's share
    falls below 1 % of it."""
    _, t, state = scene
    torch.manual_seed(0)
    net = initial_network(t, ContactGNConfig(balance=True), F64).requires_grad_(False)
    net[-1].weight.zero_()
    lifted = dataclasses.replace(state, pos=state.pos + torch.tensor([0.0, 0.0, 0.15],
                                                                     dtype=F64))
    x, anchors = encode(t, lifted, lifted.pos, lifted.quat)
    _, c = decode(t, net(x), lifted, 0.1, 2.0, anchors, balance=True)
    weight = -t.mass * float(t.gravity[2])
    gaps = pair_gaps(t, lifted, anchors, t.link_poses(lifted.q))
    assert float(gaps[0, -1]) > 0.14
    nearest = int(gaps[0, :-1].argmin())
    assert float(c.forces[0, -1].norm()) < 0.01 * weight
    assert float(c.forces[0, nearest, 2]) > float(c.forces[0, -1, 2])
    torch.testing.assert_close(c.forces[0].sum(0)[2], torch.tensor(weight, dtype=F64),
                               atol=1e-3 * weight, rtol=0)


def test_a_balance_policy_trains_saves_and_acts(reloaded, refused):
    """The options (with ``passive_table``) reach the saved policy, whose rebuilt network gives
    the same forces in the env; a penalty model or a hinged object is refused with a reason."""
    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, balance=True, passive_table=True)
    policy = trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)

    def imagines(loaded):
        out = loaded.imagine(3)
        assert out["forces"].shape == (3, len(loaded.links) + 1, 3)

    loaded, _ = reloaded(policy, ENV, imagines)
    assert loaded.balance is True and loaded.passive_table is True
    assert wrench_index(loaded.template) + 6 == loaded.net[-1].out_features
    refused(balance=True)


def test_a_passive_table_stops_the_cube_and_never_throws_it(scene):
    """``passive_support``: a table push beyond what stops the cube's vertical motion over the
    step is cut to it (the cube then ends the step at rest vertically, whatever was proposed),
    one below it is left alone, and the links' forces are never changed."""
    _, t, state = scene
    b, k = 3, t.n_pairs
    weight = -t.mass * float(t.gravity[2])
    s = dataclasses.replace(state, pos=state.pos.expand(b, 3), quat=state.quat.expand(b, 4),
                            q=state.q.expand(b, -1),
                            vel=torch.tensor([[0.0, 0, 0], [0, 0, -0.2], [0, 0, 0]], dtype=F64),
                            omega=torch.zeros(b, 3, dtype=F64))
    forces = torch.zeros(b, k, 3, dtype=F64)
    forces[:, -1] = torch.tensor([0.1, 0.0, 5.0], dtype=F64)  # a table push of 7 weights
    forces[2, -1, 2] = 0.5 * weight  # less than the weight: kept
    forces[:, 0, 2] = 0.1  # a finger pushing up a little
    out = passive_support(t, s, forces)
    torch.testing.assert_close(out[:, :-1], forces[:, :-1], atol=0, rtol=0)
    torch.testing.assert_close(out[2], forces[2], atol=0, rtol=0)
    points = s.pos.unsqueeze(1).expand(b, k, 3)
    nxt = t.step(s, torch.zeros_like(s.q), points, out)
    torch.testing.assert_close(nxt.vel[:2, 2], torch.zeros(2, dtype=F64), atol=1e-12, rtol=0)
    # the push is scaled as a whole (its friction with it): direction kept
    torch.testing.assert_close(out[0, -1] / out[0, -1].norm(), forces[0, -1] / forces[0, -1]
                               .norm())
    # the falling cube (0.2 m/s down) may take more: the support that stops it
    assert float(out[1, -1, 2]) > float(out[0, -1, 2])
