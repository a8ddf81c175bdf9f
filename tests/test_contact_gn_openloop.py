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
    k = t.n_pairs
    with pytest.raises(ValueError, match="moments must have shape"):
        problem.expert_outputs(np.zeros((2, k, 3)), np.zeros((2, k, 3)), np.zeros((2, k), bool),
                               moments=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="horizon"):
        OpenLoop(t, Weights(), problem.start, None, None, horizon=0, output_scale=0.1,
                 velocity_scale=2.0)


@pytest.fixture(scope="module")
def two_finger():
    """CubeTwoFinger's reset, its template with both torsions."""
    env = gym.make("dexenvs/CubeTwoFinger-v1")
    env.reset(seed=3)
    u = env.unwrapped
    t = template_for(u, LINKS["CubeTwoFinger"], "float64", link_torsion=True,
                     table_torsion=True)
    yield u, t
    env.close()


def _side_contacts(t, start, mu):
    """World points and forces: the first link at the cube's +x face (a push inside the cone),
    the second at its -x face (a push with twice the cone's friction), the table under the
    bottom face's centre (carrying a little more than the weight), and pure moments: the first
    link's about its face's normal and across it, the table's about the vertical."""
    from trainers.contact_gn.template import quat_to_mat

    rot = quat_to_mat(start.quat)[0].numpy()
    c, half = start.pos[0].numpy(), t.object_half.numpy()
    x, z = rot[:, 0], rot[:, 2]
    points = np.stack([c + half[0] * x, c - half[0] * x, c - half[2] * z])[None]
    y = rot[:, 1]
    forces = np.stack([-0.2 * x + 0.5 * mu * 0.2 * y, 0.1 * x + 2.0 * mu * 0.1 * z,
                       0.4 * z + 0.01 * y])[None]
    moments = np.stack([1e-3 * -x + 5e-4 * y, np.zeros(3), 2e-3 * z])[None]
    return points, forces, moments


@pytest.mark.parametrize("force_model", ["cone", "push"])
def test_expert_outputs_of_cone_and_push_decode_to_mujocos_forces(two_finger, force_model):
    """Under the ``cone`` and ``push`` force models the expert's forces are written as the
    numbers that decode to them: a force inside the cone exactly; under ``cone`` a force
    outside it keeps its normal part and gets the cone's edge (``push`` keeps it whole); a
    pull becomes no force. A link's moment about its contact normal becomes its torsion and the
    table's vertical one the table's; the rest of a moment is dropped."""
    u, t = two_finger
    mu = Weights().friction
    start = t.initial_state(u.data.qpos[None], u.data.qvel[None])
    problem = OpenLoop(t, Weights(), start, start.pos.clone(), None, horizon=1,
                       output_scale=0.1, velocity_scale=2.0, force_model=force_model)
    points, forces, moments = _side_contacts(t, start, mu)
    k = t.n_pairs
    out = problem.expert_outputs(forces, points, np.ones((1, k), bool), moments=moments)
    (_, c, _), = problem.plan(out.unsqueeze(1))
    got = c.forces[0].numpy()
    np.testing.assert_allclose(got[0], forces[0, 0], atol=1e-12)
    np.testing.assert_allclose(got[2], forces[0, 2], atol=1e-12)
    n1 = c.link_axes[0, 1].numpy()  # the second link's inward normal: the cube's +x
    np.testing.assert_allclose(np.dot(got[1], n1), np.dot(forces[0, 1], n1), atol=1e-12)
    tangential = got[1] - np.dot(got[1], n1) * n1
    want = forces[0, 1] - np.dot(forces[0, 1], n1) * n1
    if force_model == "cone":  # on the cone's edge, in the force's own direction
        np.testing.assert_allclose(np.linalg.norm(tangential), 0.999 * mu * 0.1, rtol=1e-9)
        np.testing.assert_allclose(tangential / np.linalg.norm(tangential),
                                   want / np.linalg.norm(want), atol=1e-9)
    else:
        np.testing.assert_allclose(tangential, want, atol=1e-12)
    n0 = c.link_axes[0, 0].numpy()
    np.testing.assert_allclose(c.link_torsion[0].numpy(), [np.dot(moments[0, 0], n0), 0.0],
                               atol=1e-15)
    np.testing.assert_allclose(float(c.torsion.sum()), 2e-3, atol=1e-15)
    # a pull: no force
    pulled = forces.copy()
    pulled[0, 0] = -0.2 * n0
    out = problem.expert_outputs(pulled, points, np.ones((1, k), bool))
    (_, c, _), = problem.plan(out.unsqueeze(1))
    np.testing.assert_allclose(c.forces[0, 0].numpy(), 0.0, atol=1e-12)
