"""WheelTurn: the wheel's physics, its reset distribution and the success rule."""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks.wheel_turn import WHEEL

ENV_ID = "dexenvs/WheelTurn-v1"


def _env(**kw):
    env = gym.make(ENV_ID, **kw)
    return env, env.unwrapped


def _robot_contacts(base) -> list[tuple[str, str]]:
    return base.robot_contacts()


def _evaluate_at(base, angle):
    base.data.qpos[base.task.hinge_qadr] = angle
    mujoco.mj_forward(base.model, base.data)
    return base.task.evaluate(base)


def test_wheel_turns_under_torque_and_stops_by_damping():
    env, base = _env()
    env.reset(seed=0)
    m, d, task = base.model, base.data, base.task
    stand = d.xpos[task.stand_body].copy()
    centre = d.xpos[task.wheel_body].copy()
    d.qfrc_applied[task.hinge_dofadr] = 0.2  # N m, well above the 0.03 N m dry friction
    mujoco.mj_step(m, d, nstep=250)  # 0.5 s
    turned = d.qpos[task.hinge_qadr]
    assert turned > 0.5
    assert d.qvel[task.hinge_dofadr] > 1.0
    d.qfrc_applied[:] = 0.0
    mujoco.mj_step(m, d, nstep=100)  # 0.2 s of coasting: damping and friction stop it
    assert abs(d.qvel[task.hinge_dofadr]) < 1e-3
    coasted = d.qpos[task.hinge_qadr]
    assert 0.0 <= coasted - turned < 0.1
    mujoco.mj_step(m, d, nstep=250)
    assert abs(d.qpos[task.hinge_qadr] - coasted) < 1e-3
    # neither the stand nor the wheel's centre moved
    np.testing.assert_allclose(d.xpos[task.stand_body], stand, atol=1e-9)
    np.testing.assert_allclose(d.xpos[task.wheel_body], centre, atol=1e-9)
    # the other way round, and a torque below the dry friction barely creeps
    env.reset(seed=0)
    d.qfrc_applied[task.hinge_dofadr] = -0.2
    mujoco.mj_step(m, d, nstep=250)
    assert d.qpos[task.hinge_qadr] < -0.5
    env.reset(seed=0)
    d.qfrc_applied[task.hinge_dofadr] = 0.01
    mujoco.mj_step(m, d, nstep=250)
    assert 0.0 <= d.qpos[task.hinge_qadr] < 0.01


def test_wheel_geometry():
    env, base = _env()
    env.reset(seed=1)
    m, d, task = base.model, base.data, base.task
    assert 0.3 < m.body_mass[task.wheel_body] < 0.6  # kg
    centre = d.xpos[task.wheel_body]
    np.testing.assert_allclose(centre, task.centre, atol=1e-9)
    assert 0.12 <= centre[2] - TABLE_TOP <= 0.18
    # the rim segments lie on a horizontal circle of the documented radius
    for name in WHEEL.rim_geoms():
        p = d.geom_xpos[m.geom(name).id] - centre
        assert abs(p[2]) < 1e-9
        assert 0.08 <= math.hypot(p[0], p[1]) <= 0.1
    # the stand's base stands on the table top
    base_geom = m.geom("wheel_stand_base").id
    bottom = d.geom_xpos[base_geom, 2] - m.geom_size[base_geom, 1]
    assert bottom == pytest.approx(TABLE_TOP)


@pytest.mark.parametrize("mount", ["ur10e", "ur5e", "floating"])
def test_wheel_success_rule(mount):
    env, base = _env(mount=mount)
    _, info = env.reset(seed=4)
    task = base.task
    assert not info["is_success"] and info["wheel_angle"] == 0.0
    assert not _robot_contacts(base)
    assert _evaluate_at(base, math.pi / 2).success
    assert _evaluate_at(base, math.pi / 2 - 0.09).success
    assert _evaluate_at(base, math.pi).success  # turning further still counts
    assert not _evaluate_at(base, math.pi / 2 - 0.15).success
    assert not _evaluate_at(base, -math.pi / 2).success  # the wrong way
    ev = _evaluate_at(base, 0.5)
    assert ev.metrics["wheel_angle"] == pytest.approx(0.5)
    assert ev.reward_terms["turn"] == pytest.approx(-(math.pi / 2 - 0.5))
    # the sparse goal reward agrees with the success rule
    for angle, ok in ((math.pi / 2, True), (1.0, False)):
        _evaluate_at(base, angle)
        r = task.goal_reward(task.achieved_goal(base), task.desired_goal(base), True)
        assert r == (0.0 if ok else -1.0)
    np.testing.assert_array_equal(task.desired_goal(base), [math.pi / 2])


def test_wheel_position_varies_with_seed_and_the_palm_follows():
    env, base = _env()
    centres = []
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        task = base.task
        centre = base.data.xpos[task.wheel_body].copy()
        assert np.abs(centre[:2]).max() <= 0.05
        palm = base.data.site_xpos[base.palm_site]
        assert np.abs(palm[:2] - centre[:2]).max() < 2e-3
        assert 0.065 <= palm[2] - centre[2] <= 0.095
        # the wheel centre is in the observation's task block
        block = obs[base.obs_layout["task"]]
        np.testing.assert_allclose(block[5:8], centre, atol=1e-6)
        centres.append(centre)
    centres = np.array(centres)
    assert np.ptp(centres[:, 0]) > 0.03 and np.ptp(centres[:, 1]) > 0.03
