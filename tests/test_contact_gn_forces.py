"""``contact_gn``'s force parametrisations ``force_model="cone"`` (proposed forces inside the
friction cone by construction) and ``"push"`` (pushes only, friction kept in the cone by the
residual)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from trainers.contact_gn.residuals import Weights, step_residuals  # noqa: E402
from trainers.contact_gn.template import quat_to_mat, rotate  # noqa: E402
from trainers.contact_gn.trainer import (  # noqa: E402
    CONE_EPS,
    CONE_START,
    cone_forces,
    decode,
    encode,
    make_network,
    n_features,
    n_outputs,
    resting_bias,
)

ENV = "dexenvs/CubeGrasp-v2"
F64 = torch.float64


def _net(t, force_model):
    net = make_network(n_features(t), n_outputs(t, "proposed"), (16,), F64)
    resting_bias(net, t, 0.1, force_model)
    return net


def _spread_outputs(t, state):
    """``(outputs, anchors)`` at ``state`` of a free-force network whose output biases are
    spread over [-3, 3]: large forces of every sign on every pair."""
    net = _net(t, "free")
    with torch.no_grad():
        net[-1].bias.add_(torch.linspace(-3.0, 3.0, net[-1].bias.numel(), dtype=F64))
    x, anchors = encode(t, state, state.pos, state.quat)
    return net(x).detach(), anchors


def test_cone_forces_push_inside_the_cone_for_any_output():
    """Whatever the network outputs (large ones included), the force's normal part is >= 0
    and its tangential part below ``mu`` times it; the map has a gradient everywhere."""
    g = torch.Generator().manual_seed(0)
    raw = (10.0 * torch.randn(64, 5, 3, generator=g, dtype=F64)).requires_grad_()
    normals = torch.randn(64, 5, 3, generator=g, dtype=F64)
    normals = normals / normals.norm(dim=-1, keepdim=True)
    f = cone_forces(raw, normals, 0.8)
    with torch.no_grad():
        fn = (f * normals).sum(-1)
        ft = (f - fn.unsqueeze(-1) * normals).norm(dim=-1)
    assert float(fn.min()) >= 0.0
    assert bool((ft <= 0.8 * fn + 1e-12).all())
    assert float((ft / fn.clamp_min(1e-300)).max()) > 0.7  # the cone's edge is reachable
    f.sum().backward()
    assert bool(raw.grad.isfinite().all()) and float(raw.grad.abs().min()) > 0
    # a zero output is no force; a zero tangential output a pure push along the normal,
    # growing with the output's size (slope 1 away from zero: no flat tail)
    n = torch.tensor([[[0.0, 0.6, 0.8]]], dtype=F64)
    assert float(cone_forces(torch.zeros(1, 1, 3, dtype=F64), n, 0.8).abs().max()) == 0.0
    for size in (0.5, -0.5, 2.0):
        push = cone_forces(torch.tensor([[[0.0, 0.0, size]]], dtype=F64), n, 0.8)
        assert torch.allclose(push, (abs(size) - CONE_EPS) * n, atol=1e-4)


def test_push_forces_never_pull_and_their_friction_is_linear():
    """``saturate=False``: the normal part is the same push as the cone's, the tangential part
    is the two tangential outputs themselves, however large (no bound at ``mu f_n``)."""
    g = torch.Generator().manual_seed(1)
    raw = 10.0 * torch.randn(64, 5, 3, generator=g, dtype=F64)
    normals = torch.randn(64, 5, 3, generator=g, dtype=F64)
    normals = normals / normals.norm(dim=-1, keepdim=True)
    f = cone_forces(raw, normals, 0.8, saturate=False)
    fn = (f * normals).sum(-1)
    ft = f - fn.unsqueeze(-1) * normals
    torch.testing.assert_close(fn, (cone_forces(raw, normals, 0.8) * normals).sum(-1))
    assert float(fn.min()) >= 0.0
    torch.testing.assert_close(ft.norm(dim=-1), raw[..., :2].norm(dim=-1))
    assert bool((ft.norm(dim=-1) > 0.8 * fn).any())  # it can leave the cone: the residual's job


def test_push_friction_outside_the_cone_is_penalised(scene):
    """With ``push`` forces the ``cone`` residual is zero for a pure push and positive once a
    pair's friction exceeds ``mu`` times its push (where ``cone`` forces would saturate)."""
    env, t, state = scene
    net = _net(t, "push")
    with torch.no_grad():
        net[-1].weight.zero_()
    x, anchors = encode(t, state, state.pos, state.quat)
    n = t.n_joints

    def cone_term(tangential):
        out = net(x).detach().clone()
        out[:, n + 6:n + 8] = tangential  # the first link pair's two tangential numbers
        qdot, c = decode(t, out, state, 0.1, 2.0, anchors, force_model="push")
        pts = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1),
                                              c.obj_points)
        nxt = t.step(state, qdot, pts, c.forces)
        return float(step_residuals(t, state, nxt, qdot, c, state.pos, state.quat,
                                    Weights())["cone"].abs().max())

    assert cone_term(0.0) == 0.0
    assert cone_term(5.0) > 0.1


def test_free_forces_may_pull_and_cone_forces_may_not(scene):
    """The same network output, decoded both ways: the free forces leave the cone (the
    ``cone`` residual is positive), the cone forces never do (it is zero)."""
    env, t, state = scene
    out, anchors = _spread_outputs(t, state)
    cone = {}
    for model in ("free", "cone"):
        qdot, c = decode(t, out, state, 0.1, 2.0, anchors, force_model=model)
        pts = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1),
                                              c.obj_points)
        nxt = t.step(state, qdot, pts, c.forces)
        cone[model] = float(step_residuals(t, state, nxt, qdot, c, state.pos, state.quat,
                                           Weights())["cone"].abs().max())
    assert cone["free"] > 0.1
    assert cone["cone"] == 0.0
    with pytest.raises(ValueError, match="one of free, cone, push"):
        decode(t, out, state, 0.1, 2.0, anchors, force_model="box")


def test_the_cone_resting_bias_carries_the_cube_on_the_table(scene):
    """With cone forces the untrained network's table pair carries the cube's weight straight
    up, and every link pair starts with a small push (``CONE_START``, off the flat zero of
    the normal force's map)."""
    env, t, state = scene
    net = _net(t, "cone")
    with torch.no_grad():
        net[-1].weight.zero_()
    x, anchors = encode(t, state, state.pos, state.quat)
    _, c = decode(t, net(x), state, 0.1, 2.0, anchors, force_model="cone")
    weight = -t.mass * float(t.gravity[2])
    table = c.forces[0, -1]
    assert torch.allclose(table, torch.tensor([0.0, 0.0, weight], dtype=F64), atol=1e-12)
    push = weight * (np.hypot(CONE_START, CONE_EPS) - CONE_EPS)
    assert torch.allclose(c.forces[0, :-1].norm(dim=-1),
                          torch.full((len(t.link_names),), push, dtype=F64), rtol=1e-9)


def test_a_cone_policy_trains_saves_and_acts(reloaded):
    """The option and the cone's friction reach the saved policy, which rebuilds the same
    forces in the env; bad values are refused with the valid ones named."""
    from trainers.api import CheckpointError
    from trainers.contact_gn.trainer import ContactGNPolicy

    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, force_model="cone",
                            weights={"friction": 0.5})
    policy = trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    loaded, forces = reloaded(policy, ENV)
    assert (loaded.force_model, loaded.friction) == ("cone", 0.5)
    normals = np.array([0.0, 0.0, 1.0])  # the table pair pushes up, inside its cone
    fn = forces[-1] @ normals
    assert fn > 0 and np.linalg.norm(forces[-1] - fn * normals) <= 0.5 * fn
    with pytest.raises(ValueError, match="force_model must be one of free, cone, push"):
        trainers.make("contact_gn", force_model="soft")
    with pytest.raises(ValueError, match="proposes none"):
        trainers.make("contact_gn", contact_model="penalty", force_model="cone")
    with pytest.raises(CheckpointError, match="force_model"):
        ContactGNPolicy(weights={}, links=["a"], hidden=[8], output_scale=0.1,
                        velocity_scale=1.0, stiffness=1.0, force_model="soft", env_id=ENV,
                        action_mode="joint_pos")


def test_the_gap_gate_keeps_far_links_from_pushing(scene):
    """``gap_gate``: each link pair's force is the ungated one times ``exp(-(gap / gate)^2)``
    of its gap, so the links at reset (centimetres from the cube) transmit next to nothing
    while the table pair is unchanged; a near link keeps most of its force. Negative sizes and
    penalty contacts are refused."""
    from trainers.contact_gn.trainer import pair_gaps

    env, t, state = scene
    out, anchors = _spread_outputs(t, state)
    _, free = decode(t, out, state, 0.1, 2.0, anchors)
    _, gated = decode(t, out, state, 0.1, 2.0, anchors, gap_gate=0.005)
    n = len(t.link_names)
    gaps = pair_gaps(t, state, anchors, t.link_poses(state.q))[:, :n]
    assert float(gaps.min()) > 0.015  # the hand is away from the cube at reset
    gate = torch.exp(-(gaps / 0.005) ** 2).unsqueeze(-1)
    torch.testing.assert_close(gated.forces[:, :n], free.forces[:, :n] * gate)
    assert float(free.forces[:, :n].norm(dim=-1).min()) > 1e-3
    assert float(gated.forces[:, :n].norm(dim=-1).max()) < 1e-6
    torch.testing.assert_close(gated.forces[:, n:], free.forces[:, n:])
    # the cube moved along the first link's gap to about 1 mm from it: the link keeps most
    # of its force
    first = gaps[0, 0]
    d = (state.pos + rotate(quat_to_mat(state.quat), anchors[0][:, 0])
         - t.link_poses(state.q)[0][:, 0] - rotate(t.link_poses(state.q)[1][:, 0],
                                                    anchors[1][:, 0]))
    moved = dataclasses.replace(state, pos=state.pos - d * (1.0 - 0.001 / first))
    _, near_anchors = encode(t, moved, moved.pos, moved.quat)
    near_gap = pair_gaps(t, moved, near_anchors, t.link_poses(moved.q))[0, 0]
    assert 0.0005 < float(near_gap) < 0.002
    _, free = decode(t, out, moved, 0.1, 2.0, near_anchors)
    _, gated = decode(t, out, moved, 0.1, 2.0, near_anchors, gap_gate=0.005)
    kept = gated.forces[0, 0].norm() / free.forces[0, 0].norm()
    assert float(kept) == pytest.approx(float(torch.exp(-(near_gap / 0.005) ** 2)))
    assert float(kept) > 0.85
    with pytest.raises(ValueError, match="gap_gate must be a finite number >= 0"):
        trainers.make("contact_gn", gap_gate=-0.01)
    with pytest.raises(ValueError, match="gap_gate scales proposed forces"):
        trainers.make("contact_gn", contact_model="penalty", gap_gate=0.005)


def test_a_gap_gated_policy_trains_saves_and_acts(reloaded):
    """The gate travels with the policy: the loaded one proposes the same (gated) forces."""
    policy = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2, hidden=(8,),
                           test_rollouts=2, gap_gate=0.005).fit(
        ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    loaded, forces = reloaded(policy, ENV)
    assert loaded.gap_gate == 0.005
    assert float(np.abs(forces[:len(loaded.links)]).max()) < 1e-6  # the hand is away at reset


def test_a_gated_balance_puts_the_wrench_on_the_table_not_the_far_links(scene):
    """``balance`` with ``gap_gate`` at reset (the hand centimetres away), the network proposing
    a push up from every link: ungated, the correction keeps most of those pushes (the links
    lift the cube from afar); gated, the pairs' forces still sum to the proposed net force,
    carried by the table pair, and the links keep under a tenth of what they had."""
    from trainers.contact_gn.trainer import initial_network, wrench_index

    env, t, state = scene
    cfg = trainers.make("contact_gn", balance=True).config
    torch.manual_seed(0)
    net = initial_network(t, cfg, F64)
    n = len(t.link_names)
    with torch.no_grad():
        for i in range(n):  # each link's force, raw output z
            net[-1].bias[t.n_joints + 9 * i + 8] += 2.0
        w = wrench_index(t)  # a wrench asking for more than the weight
        net[-1].bias[w + 2] += 1.0
    x, anchors = encode(t, state, state.pos, state.quat)
    out = net(x).detach()
    wanted = None
    links = {}
    for gate in (0.0, 0.005):
        _, c = decode(t, out, state, 0.1, 2.0, anchors, balance=True, gap_gate=gate)
        total = c.forces[0].sum(0)
        if wanted is None:
            wanted = total
        torch.testing.assert_close(total, wanted, atol=1e-5, rtol=0)
        links[gate] = float(c.forces[0, :n, 2].sum())
    assert links[0.0] > 0.1  # newtons up, from links 10-17 cm away
    assert abs(links[0.005]) < 0.1 * links[0.0]


def test_the_gap_gate_ramp_narrows_with_the_consistency_weight(monkeypatch):
    """``gap_gate_ramp``: a training rollout at consistency ``c`` gates at ``gap_gate / c``; the
    held-out loss (full consistency) at ``gap_gate``; without the ramp, always ``gap_gate``."""
    import trainers.contact_gn.trainer as T

    seen = []
    real = T.decode

    def spy(*args, **kw):
        seen.append(kw.get("gap_gate"))
        return real(*args, **kw)

    monkeypatch.setattr(T, "decode", spy)
    for ramp, expect in ((True, (1.0, 0.04, 0.01)), (False, (0.01, 0.01, 0.01))):
        tr = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=1,
                           hidden=(8,), test_rollouts=2, gap_gate=0.01, gap_gate_ramp=ramp)
        tr.fit(ENV, trainers.Budget(seconds=1), seed=0, progress=False)
        for c, want in zip((0.01, 0.25, 1.0), expect, strict=True):
            seen.clear()
            tr.residual_fn(np.arange(2), c)()
            assert seen == [pytest.approx(want)]
        seen.clear()
        tr.test_loss()
        assert seen == [pytest.approx(0.01)]
    with pytest.raises(ValueError, match="gap_gate_ramp narrows the gap gate"):
        trainers.make("contact_gn", gap_gate_ramp=True)
