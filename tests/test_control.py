"""The execution layer: keypoint IK (mink) and the windowed trajectory QP."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs.control.ik import IKExecutor
from dexenvs.control.keypoints import KeypointCommand
from dexenvs.control.posture import PosturePrior
from dexenvs.control.robot import apply_kinematically
from dexenvs.control.window import ACCELERATION_LIMIT, WindowExecutor


def _env(env_id="dexenvs/CubeGrasp-v2", **kw):
    env = gym.make(env_id, **kw)
    env.reset(seed=0)
    return env.unwrapped


def _kinematic_targets(base, ex, dq_scale, seed):
    """Keypoint positions of a random configuration near the current one (so reachable)."""
    rng = np.random.default_rng(seed)
    robot = ex.robot
    model = robot.model
    q = base.data.qpos[robot.env_qadr].copy()
    q = np.clip(q + rng.uniform(-dq_scale, dq_scale, q.shape), model.jnt_range[:, 0],
                model.jnt_range[:, 1])
    for dofs, coefs in robot.couplings:  # respect the couplings: J0 follows J1
        q[dofs[0]] = -q[dofs[1]] * coefs[1] / coefs[0]
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    return np.stack([data.site_xpos[model.site(s).id] for s in ex.sites.values()])


def _apply_kinematically(base, ex, ctrl):
    apply_kinematically(base, ex.robot, ctrl)


@pytest.mark.parametrize("mount", ["ur5e", "floating"])
def test_ik_reaches_reachable_targets(mount):
    base = _env(mount=mount)
    ex = IKExecutor(base)
    targets = _kinematic_targets(base, ex, 0.15, seed=1)
    for _ in range(60):
        ctrl, info = ex.solve(KeypointCommand(targets))
        assert not info["ik_failed"]
        _apply_kinematically(base, ex, ctrl)
    err = np.linalg.norm(ex.current_keypoints() - targets, axis=1)
    assert err.max() < 0.002, err


def test_ik_unreachable_targets_give_best_effort_within_limits():
    base = _env()
    ex = IKExecutor(base)
    far = ex.current_keypoints() + np.array([1.5, 0.0, -1.0])  # through the table, out of reach
    before = np.linalg.norm(ex.current_keypoints() - far, axis=1).mean()
    for _ in range(30):
        ctrl, _ = ex.solve(KeypointCommand(far))
        assert np.all(ctrl >= base.ctrl_low - 1e-9) and np.all(ctrl <= base.ctrl_high + 1e-9)
        _apply_kinematically(base, ex, ctrl)
        q = base.data.qpos[base.robot_qadr]
        rng = base.robot_joint_range
        assert np.all(q >= rng[:, 0] - 1e-6) and np.all(q <= rng[:, 1] + 1e-6)
    after = np.linalg.norm(ex.current_keypoints() - far, axis=1).mean()
    assert after < before  # it moved towards the targets as far as the limits allow
    # the hand stays above the table (collision avoidance)
    assert base.data.site_xpos[base.palm_site, 2] > dexenvs.scene.TABLE_TOP


def test_ik_respects_velocity_limits_per_step():
    base = _env()
    ex = IKExecutor(base)
    q0 = base.data.qpos[ex.robot.env_qadr][ex.robot.actuator_dof].copy()
    ctrl, _ = ex.solve(KeypointCommand(ex.current_keypoints() + [0.3, 0.3, 0.3]))
    step = np.abs(ctrl - q0)
    limit = base.actuator_velocity_limits * base.control_dt
    assert np.all(step <= limit + 1e-6)


def test_ik_failure_holds_last_command_and_reports_it(monkeypatch):
    base = _env()
    ex = IKExecutor(base)
    first, _ = ex.solve(KeypointCommand(ex.current_keypoints()))
    import mink

    def boom(*args, **kwargs):
        raise mink.NoSolutionFound("daqp")

    monkeypatch.setattr(mink, "solve_ik", boom)
    ctrl, info = ex.solve(KeypointCommand(ex.current_keypoints() + 0.01))
    assert info["ik_failed"] and ex.n_failed == 1
    np.testing.assert_array_equal(ctrl, first)


@pytest.mark.parametrize("cls", [IKExecutor, WindowExecutor])
def test_bad_targets_raise(cls):
    base = _env()
    ex = cls(base)
    k = len(ex.keypoints)
    with pytest.raises(ValueError, match=rf"shape \({k}, 3\)"):
        ex.solve(KeypointCommand(np.zeros((k + 1, 3))))
    bad = ex.current_keypoints()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        ex.solve(KeypointCommand(bad))


@pytest.mark.parametrize("seed", range(3))
def test_window_plan_satisfies_every_constraint(seed):
    base = _env(mount="ur5e")
    ex = WindowExecutor(base)
    rng = np.random.default_rng(seed)
    tol = 1e-5
    for _ in range(4):
        goal = ex.current_keypoints() + rng.uniform(-0.05, 0.05, (len(ex.keypoints), 3))
        ctrl, info = ex.solve(KeypointCommand(goal, horizon=0.2))
        plan = ex.plan
        lo, hi = ex.lo, ex.hi
        assert np.all(plan >= lo - tol) and np.all(plan <= hi + tol)
        vel = np.abs(np.diff(plan, axis=0))
        assert np.all(vel <= ex.vmax + tol)
        acc = np.abs(np.diff(plan, n=2, axis=0))
        assert np.all(acc <= ex.amax + tol), acc.max() / (ACCELERATION_LIMIT * ex.dt**2)
        for dofs, coefs in ex.robot.couplings:
            assert np.all(np.abs(plan[2:, dofs] @ coefs) < 1e-4)
        assert np.all(ctrl >= base.ctrl_low - 1e-9) and np.all(ctrl <= base.ctrl_high + 1e-9)
        _apply_kinematically(base, ex, ctrl)


def test_window_fixes_its_first_two_keyframes():
    base = _env()
    ex = WindowExecutor(base)
    ex.solve(KeypointCommand(ex.current_keypoints() + [0.0, 0.0, 0.03], horizon=0.2))
    previous = ex.plan.copy()
    ex.solve(KeypointCommand(ex.current_keypoints() + [0.05, 0.0, 0.0], horizon=0.2))
    np.testing.assert_allclose(ex.plan[:2], previous[1:3])


def test_posture_prior_fit_and_errors():
    rng = np.random.default_rng(0)
    data = rng.normal([0.5, -0.2], [0.1, 0.001], size=(500, 2))
    prior = PosturePrior.fit(data, ["a", "b"])
    np.testing.assert_allclose(prior.mean, [0.5, -0.2], atol=0.02)
    assert prior.std[0] == pytest.approx(0.1, rel=0.1) and prior.std[1] == 0.05  # floored
    with pytest.raises(ValueError, match=r"shape \(T >= 2, 3\)"):
        PosturePrior.fit(data, ["a", "b", "c"])
    hand = PosturePrior.default_hand()
    assert len(hand.joints) == 24 and np.all(hand.std > 0)
    with pytest.raises(ValueError, match="no entry"):
        hand.for_joints(["rh_FFJ3", "nope"])


def _deepest_table_contact(base) -> float:
    """The most negative robot-table contact distance now (0 when none)."""
    table = base.model.geom("table_top").id
    d = base.data
    dists = [c.dist for c in d.contact[:d.ncon]
             if table in (c.geom1, c.geom2) and base.robot_geoms[[c.geom1, c.geom2]].any()]
    return min([0.0, *dists])


@pytest.mark.parametrize("mount", ["ur5e", "floating"])
def test_ik_keeps_the_robot_out_of_the_table(mount):
    """Commands that pull the hand down through the table: no robot geom may sink more than
    the harness's 5 mm safety margin (mink's own limit let the hand 4 cm in; see IKExecutor)."""
    base = _env(mount=mount)
    ex = IKExecutor(base)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(40):
        down = ex.current_keypoints() + np.array([0.3, 0.0, -0.5]) + rng.uniform(-0.1, 0.1, 3)
        ctrl, _ = ex.solve(KeypointCommand(down))
        _apply_kinematically(base, ex, ctrl)
        worst = min(worst, _deepest_table_contact(base))
    assert worst > -0.005, worst


def test_window_keeps_the_hand_out_of_the_table():
    base = _env()
    ex = WindowExecutor(base)
    worst = 0.0
    for _ in range(15):
        down = ex.current_keypoints() + np.array([0.0, 0.0, -0.3])
        ctrl, _ = ex.solve(KeypointCommand(down, horizon=0.1))
        _apply_kinematically(base, ex, ctrl)
        worst = min(worst, _deepest_table_contact(base))
    assert worst > -0.005, worst
