"""Open-loop trajectory optimisation on the contact-proposal template (openloop module):
MuJoCo's contacts per pair, the equilibrium projection, the free-output residual."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import dexenvs  # noqa: F401
from trainers.contact_gn.agreement import mujoco_pair_contacts, mujoco_pair_forces
from trainers.contact_gn.openloop import OpenLoop, equilibrium_forces
from trainers.contact_gn.residuals import Weights
from trainers.contact_gn.trainer import LINKS, template_for

ENV = "dexenvs/CubeGrasp-v2"
LINKS_ = LINKS["CubeGrasp"]


def _net(forces, points, active, centre):
    use = np.asarray(active, bool)
    f = forces[use]
    return f.sum(0), np.cross(points[use] - centre, f).sum(0)


def test_equilibrium_forces_balance_the_weight_and_change_least():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(5, 3)) * 0.03
    forces = rng.normal(size=(5, 3))
    active = np.array([True, True, False, True, True])
    centre = np.array([0.01, -0.02, 0.1])
    weight = np.array([0.0, 0.0, -0.7])
    f = equilibrium_forces(forces, points, active, centre, weight)
    force, moment = _net(f, points, active, centre)
    np.testing.assert_allclose(force + weight, 0.0, atol=1e-12)
    np.testing.assert_allclose(moment, 0.0, atol=1e-12)  # the weight acts at the centre
    np.testing.assert_array_equal(f[2], 0.0)  # an inactive pair carries nothing
    # already balanced forces are left as they are
    np.testing.assert_allclose(equilibrium_forces(f, points, active, centre, weight), f,
                               atol=1e-12)
    # the least change: no other balanced forces are nearer (random balanced perturbations)
    a = np.hstack([np.vstack([np.eye(3), np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]],
                                                   [-r[1], r[0], 0]])])
                   for r in points[active] - centre])
    null = np.linalg.svd(a)[2][6:]  # directions that keep the balance
    best = np.linalg.norm(f[active] - forces[active])
    for _ in range(20):
        other = f[active].reshape(-1) + null.T @ rng.normal(size=len(null)) * 0.1
        assert np.linalg.norm(other - forces[active].reshape(-1)) >= best - 1e-12
    np.testing.assert_array_equal(
        equilibrium_forces(forces, points, np.zeros(5, bool), centre, weight), 0.0)


@pytest.fixture(scope="module")
def resting():
    """CubeGrasp after a few physics steps at reset: the cube rests on the table."""
    env = gym.make(ENV, action_mode="joint_pos")
    env.reset(seed=3)
    u = env.unwrapped
    for _ in range(20):
        mujoco.mj_step(u.model, u.data)
    yield u
    env.close()


def _groups(u):
    return ([[int(u.model.body(n).id)] for n in LINKS_]
            + [[int(u.model.geom("table_top").bodyid[0])]])


def test_mujoco_pair_contacts_of_a_resting_cube(resting):
    u = resting
    t = template_for(u, LINKS_, "float64")
    forces, points, touching = mujoco_pair_contacts(u.model, u.data, t.object_geoms,
                                                    _groups(u))
    weight = t.mass * 9.81
    assert touching.tolist() == [False] * len(LINKS_) + [True]
    np.testing.assert_allclose(forces[-1], [0.0, 0.0, weight], rtol=0.03, atol=0.02 * weight)
    np.testing.assert_array_equal(forces[:-1], 0.0)
    assert np.isnan(points[:-1]).all()
    # the table's contacts lie on the cube's bottom face, around its centre
    cube = u.data.xpos[u.model.body("cube").id]
    half = t.object_half.numpy()
    assert abs(points[-1, 2] - (cube[2] - half[2])) < 2e-3
    assert np.abs(points[-1, :2] - cube[:2]).max() < 0.5 * half[0]
    # the forces are mujoco_pair_forces' (agreement), unchanged
    np.testing.assert_array_equal(mujoco_pair_forces(u.model, u.data, t.object_geoms,
                                                     _groups(u)), forces)


def _problem(u, horizon, table=True):
    t = template_for(u, LINKS_, "float64")
    t.dt = 0.04
    d = u.data
    start = t.initial_state(np.repeat(d.qpos[None], 2, 0), np.zeros((2, u.model.nv)))
    goal = start.pos.clone()
    problem = OpenLoop(t, Weights(), start, goal, None, horizon=horizon, output_scale=0.1,
                       velocity_scale=2.0, table=table)
    return t, problem


def test_expert_outputs_hold_a_resting_cube_and_no_force_drops_it(resting):
    u = resting
    h = 5
    t, problem = _problem(u, h)
    forces, points, touching = mujoco_pair_contacts(u.model, u.data, t.object_geoms,
                                                    _groups(u))
    cube = t.initial_state(u.data.qpos[None], u.data.qvel[None]).pos[0].numpy()
    balanced = equilibrium_forces(forces, points, touching, cube, t.mass * t.gravity.numpy())
    out = problem.expert_outputs(np.stack([balanced] * 2), np.stack([points] * 2),
                                 np.stack([touching] * 2))
    held = problem.evaluate(problem.repeat(out))
    assert np.abs(held.path - held.path[:, :1]).max() < 1e-9  # in equilibrium, at rest
    np.testing.assert_allclose(held.forces[:, 0, -1], [balanced[-1]] * 2, atol=1e-12)
    # the proposed table point is MuJoCo's, and its partner point on the table plane below
    # it: the gap is the template plane's 1 mm under the top (0.5 (100 x 1 mm x 0.7 N)^2
    # = 2.4e-3; the cube's centre instead, 2.5 cm up, would give about 1.5)
    assert held.terms["gap_force"] < 5e-3 and held.terms["outside"] < 1e-6
    # no force at all: free fall, semi-implicit Euler: z_h = z_0 - g dt^2 h (h + 1) / 2
    dropped = problem.evaluate(problem.repeat(torch.zeros_like(out)))
    fall = dropped.path[:, 0, 2] - dropped.path[:, -1, 2]
    np.testing.assert_allclose(fall, 9.81 * 0.04 ** 2 * h * (h + 1) / 2, rtol=1e-3)
    assert dropped.loss > held.loss
    # table=False: the same outputs drop the cube, since the table pair carried it
    _, no_table = _problem(u, h, table=False)
    gone = no_table.evaluate(no_table.repeat(out))
    np.testing.assert_allclose(gone.path[:, -1, 2], dropped.path[:, -1, 2], atol=1e-12)


def test_balance_expert_outputs_propose_their_own_wrench(resting):
    """With ``balance`` the expert start proposes its forces' own wrench, so the correction
    leaves them as they are and the resting cube stays put; the same outputs with the wrench
    zeroed drop it, whatever the pairs propose (the wrench alone sets the motion)."""
    u = resting
    t = template_for(u, LINKS_, "float64")
    t.dt = 0.04
    start = t.initial_state(np.repeat(u.data.qpos[None], 2, 0), np.zeros((2, u.model.nv)))
    problem = OpenLoop(t, Weights(), start, start.pos.clone(), None, horizon=3,
                       output_scale=0.1, velocity_scale=2.0, balance=True)
    forces, points, touching = mujoco_pair_contacts(u.model, u.data, t.object_geoms,
                                                    _groups(u))
    balanced = equilibrium_forces(forces, points, touching, start.pos[0].numpy(),
                                  t.mass * t.gravity.numpy())
    out = problem.expert_outputs(np.stack([balanced] * 2), np.stack([points] * 2),
                                 np.stack([touching] * 2))
    held = problem.evaluate(problem.repeat(out))
    assert np.abs(held.path - held.path[:, :1]).max() < 1e-9
    np.testing.assert_allclose(held.forces[:, 0, -1], [balanced[-1]] * 2, atol=1e-9)
    from trainers.contact_gn.trainer import wrench_index

    out[:, wrench_index(t):] = 0.0
    dropped = problem.evaluate(problem.repeat(out))
    fall = dropped.path[:, 0, 2] - dropped.path[:, -1, 2]
    np.testing.assert_allclose(fall, 9.81 * 0.04 ** 2 * 3 * 4 / 2, rtol=1e-3)


def test_optimise_lowers_the_residual_and_leaves_its_input(resting):
    _, problem = _problem(resting, 3)
    raw = problem.repeat(torch.zeros(2, problem.n_out, dtype=torch.float64))
    copy = raw.clone()
    before = problem.evaluate(raw).loss
    for solver, iters in (("adam", 10), ("gn", 2)):
        after = problem.evaluate(problem.optimise(raw, solver, iters, learning_rate=1e-2,
                                                  cg_iterations=5)).loss
        assert after < 0.5 * before, solver
    torch.testing.assert_close(raw, copy, rtol=0, atol=0)
    seen = []
    problem.optimise(raw, "adam", 3, callback=lambda it, x: seen.append(it))
    assert seen == [1, 2, 3]


def test_openloop_refuses_bad_input(resting):
    t, problem = _problem(resting, 3)
    with pytest.raises(ValueError, match=r"shape \(batch, horizon, outputs\)"):
        problem.residual(torch.zeros(2, 4, problem.n_out, dtype=torch.float64))
    with pytest.raises(ValueError, match="outputs must have shape"):
        problem.repeat(torch.zeros(3, problem.n_out, dtype=torch.float64))
    with pytest.raises(ValueError, match="solver"):
        problem.optimise(problem.repeat(torch.zeros(2, problem.n_out, dtype=torch.float64)),
                         "lbfgs", 1)
    with pytest.raises(ValueError, match="forces and points must have shape"):
        problem.expert_outputs(np.zeros((2, 3, 3)), np.zeros((2, 3, 3)), np.zeros((2, 3)))
    push = OpenLoop(t, Weights(), problem.start, problem.goal_pos, None, horizon=3,
                    output_scale=0.1, velocity_scale=2.0, force_model="push")
    k = t.n_pairs
    with pytest.raises(ValueError, match="force_model='free'"):
        push.expert_outputs(np.zeros((2, k, 3)), np.zeros((2, k, 3)), np.zeros((2, k), bool))
    with pytest.raises(ValueError, match="horizon"):
        OpenLoop(t, Weights(), problem.start, None, None, horizon=0, output_scale=0.1,
                 velocity_scale=2.0)
