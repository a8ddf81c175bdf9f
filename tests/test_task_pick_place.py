"""PickPlace: the reset layout, the resting box and the success rule."""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs.scene.pick_place_objects import rects_overlap
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks.pick_place import REGION, SEPARATION

ENV_ID = "dexenvs/PickPlace-v2"


def _env(**kw):
    env = gym.make(ENV_ID, **kw)
    return env, env.unwrapped


def _robot_contacts(base) -> list[tuple[str, str]]:
    return base.robot_contacts()


def _yaw_quat(yaw):
    return [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]


def _put_box(base, pos, yaw=0.0, vel=None):
    task = base.task
    task.box.set(base.data, pos, _yaw_quat(yaw))
    if vel is not None:
        base.data.qvel[task.box.dofadr:task.box.dofadr + 6] = vel
    mujoco.mj_forward(base.model, base.data)
    return task.evaluate(base)


def test_rects_overlap():
    half = (0.06, 0.02)
    assert rects_overlap((0.0, 0.0), 0.0, half, (0.1, 0.0), 0.0, half)
    assert not rects_overlap((0.0, 0.0), 0.0, half, (0.13, 0.0), 0.0, half)
    assert rects_overlap((0.0, 0.0), 0.0, half, (0.13, 0.0), 0.0, half, margin=0.02)
    # turned by 90 degrees, the second box is only 2 cm long in x
    assert not rects_overlap((0.0, 0.0), 0.0, half, (0.085, 0.0), math.pi / 2, half)
    assert rects_overlap((0.0, 0.0), 0.0, half, (0.075, 0.0), math.pi / 2, half)
    # corner to corner along the diagonal: the circles overlap, the boxes do not
    assert not rects_overlap((0.0, 0.0), 0.0, (0.05, 0.05), (0.105, 0.105), 0.0, (0.05, 0.05))


def test_box_and_plate_never_overlap_at_reset():
    env, base = _env()
    m, d = base.model, base.data
    box_geom, plate_geom = m.geom("box_geom").id, m.geom("plate_geom").id
    layouts = []
    for seed in range(50):
        _, info = env.reset(seed=seed)
        task = base.task
        assert not info["is_success"] and info["table_contact"] == 1.0
        assert info["plate_contact"] == 0.0
        gap = mujoco.mj_geomDistance(m, d, box_geom, plate_geom, 1.0, None)
        assert gap > SEPARATION - 0.005, (seed, gap)
        box = task.box.pos(d)
        assert box[2] == pytest.approx(TABLE_TOP + 0.02, abs=2e-3)  # lying on the table
        for xy in (box[:2], task.plate_xy):
            assert REGION[0][0] <= xy[0] <= REGION[0][1]
            assert REGION[1][0] <= xy[1] <= REGION[1][1]
        layouts.append([*box[:2], *task.plate_xy, task.plate_yaw])
    layouts = np.array(layouts)
    assert (np.ptp(layouts, axis=0) > 0.1).all()  # box, plate and plate yaw all vary


@pytest.mark.parametrize("mount", ["ur10e", "ur5e", "floating"])
def test_hand_starts_above_the_box_touching_nothing(mount):
    env, base = _env(mount=mount)
    for seed in range(4):
        env.reset(seed=seed)
        assert not _robot_contacts(base), (seed, _robot_contacts(base))
        box = base.task.box.pos(base.data)
        palm = base.data.site_xpos[base.palm_site]
        assert np.abs(palm[:2] - box[:2]).max() < 3e-3
        assert 0.095 <= palm[2] - box[2] <= 0.135


def test_pick_place_success_rule():
    env, base = _env()
    _, info = env.reset(seed=5)
    task = base.task
    assert not info["is_success"]
    start = task.box.pos(base.data).copy()
    goal = task.desired_goal(base)
    np.testing.assert_allclose(goal[:2], task.plate_xy)
    assert goal[2] == pytest.approx(TABLE_TOP + 0.01 + 0.02)
    resting = goal - [0.0, 0.0, 5e-4]  # lying flat on the plate, just touching it
    yaw = task.plate_yaw + 0.4
    ev = _put_box(base, resting, yaw)
    assert ev.success and ev.metrics["plate_contact"] == 1.0
    assert task.goal_reward(task.achieved_goal(base), goal, True) == 0.0
    # lifted 3 cm above the plate: no contact, no success
    ev = _put_box(base, resting + [0.0, 0.0, 0.03], yaw)
    assert not ev.success and ev.metrics["plate_contact"] == 0.0
    # back on the table where it started
    ev = _put_box(base, start, yaw)
    assert not ev.success and ev.metrics["table_contact"] == 1.0
    assert task.goal_reward(task.achieved_goal(base), goal, True) == -1.0
    # on the plate but still moving
    ev = _put_box(base, resting, yaw, vel=[0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert not ev.success
    ev = _put_box(base, resting, yaw, vel=[0.0, 0.0, 0.0, 0.0, 0.0, 2.0])
    assert not ev.success
    # touching the plate with its centre beyond the plate's edge
    c, s = math.cos(task.plate_yaw), math.sin(task.plate_yaw)
    edge = resting + 0.085 * np.array([c, s, 0.0])
    ev = _put_box(base, edge, task.plate_yaw)
    assert ev.metrics["plate_contact"] == 1.0 and not ev.success


def test_box_put_on_the_plate_stays_a_success():
    env, base = _env()
    env.reset(seed=7)
    task = base.task
    ev = _put_box(base, task.desired_goal(base) + [0.0, 0.0, 0.002], task.plate_yaw - 0.7)
    assert not ev.success  # dropped from 2 mm: not yet touching
    mujoco.mj_step(base.model, base.data, nstep=100)  # 0.2 s: it lands and comes to rest
    ev = task.evaluate(base)
    assert ev.success
    np.testing.assert_allclose(task.box.pos(base.data), task.desired_goal(base), atol=2e-3)
    # the plate is fixed: a hard shove of the box does not move it
    plate = base.data.xpos[base.model.body("plate").id].copy()
    base.data.qvel[task.box.dofadr:task.box.dofadr + 3] = [1.0, 0.5, 0.0]
    mujoco.mj_step(base.model, base.data, nstep=100)
    np.testing.assert_array_equal(base.data.xpos[base.model.body("plate").id], plate)
