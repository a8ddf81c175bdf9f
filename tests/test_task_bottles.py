"""BottleOpen and BottleCap: the thread holds, releases and re-engages; the success rules."""

from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs.scene.world import TABLE_TOP

OPEN, CAP = "dexenvs/BottleOpen-v2", "dexenvs/BottleCap-v2"
PULL = 40.0  # N, upwards on the lid


def _env(env_id, seed=0, **kw):
    base = gym.make(env_id, **kw).unwrapped
    base.reset(seed=seed)
    return base, base.task


def _control_steps(base, n, wrench=None):
    """``n`` control steps of physics with the hand holding its targets and ``wrench`` (force,
    torque) on the lid; the task's thread logic runs after each, as in ``env.step``. Returns the
    lid's highest rise above its seat (m)."""
    task, m, d = base.task, base.model, base.data
    top = -np.inf
    for _ in range(n):
        if wrench is not None:
            d.xfrc_applied[task.lid_body] = wrench
        mujoco.mj_step(m, d, nstep=base.n_substeps)
        task.after_step(base)
        top = max(top, float(task.lid_pos(base)[2] - task.seat[2]))
        if top > 0.02:  # clearly lifted (and on its way into the hand): stop pulling
            break
    d.xfrc_applied[task.lid_body] = 0.0
    return top


def _pull(base, force=PULL, seconds=0.5):
    return _control_steps(base, round(seconds / base.control_dt), [0.0, 0.0, force, 0, 0, 0])


def _turned(base, angle):
    """Set the lid's turn, then one control step so that the thread rule applies."""
    base.task.set_turn(base, angle)
    _control_steps(base, 1)


@pytest.mark.parametrize("force", [30.0, 50.0])
def test_lid_cannot_be_lifted_before_one_turn(force):
    base, task = _env(OPEN)
    assert _pull(base, force) < 0.001
    assert not task.released(base) and not task.free(base)
    _turned(base, 2 * math.pi - 0.1)  # not quite one turn
    assert not task.released(base)
    assert _pull(base, force) < 0.001
    _turned(base, 2 * math.pi + 0.05)
    assert task.released(base) and not task.free(base)
    assert _pull(base, force) > 0.015  # the same force now lifts it ...
    assert task.free(base)  # ... off the thread


def test_cap_needs_one_and_a_half_turns():
    base, task = _env(CAP)
    assert _pull(base) < 0.001
    _turned(base, 2 * math.pi + 0.1)  # one turn does not release a cap
    assert not task.released(base)
    assert _pull(base) < 0.001
    _turned(base, 3 * math.pi + 0.05)
    assert task.released(base)
    assert _pull(base) > 0.015 and task.free(base)


@pytest.mark.parametrize("env_id", [OPEN, CAP])
def test_turning_back_reengages_the_thread(env_id):
    base, task = _env(env_id)
    release = task.release_angle
    _turned(base, release + 0.2)
    assert task.released(base)
    _turned(base, release - 0.3)  # back below the release angle, still on its seat
    assert not task.released(base)
    assert _pull(base) < 0.001
    _turned(base, release + 0.2)  # and forwards again: released again
    assert task.released(base)
    assert _pull(base) > 0.015


def test_free_lid_loses_the_thread_and_reset_restores_it():
    base, task = _env(OPEN)
    m = base.model
    friction = m.dof_frictionloss[task.turn_dof]
    assert friction == task.bottle.turn_friction and m.jnt_limited[task.turn_joint]
    _turned(base, 2 * math.pi + 0.1)
    assert _pull(base) > 0.015 and task.free(base)
    # off the neck the turn joint is the lid's own spin: no thread friction, no tight stop
    assert m.dof_frictionloss[task.turn_dof] == 0.0 and not m.jnt_limited[task.turn_joint]
    base.reset(seed=1)
    assert not task.free(base) and not task.released(base)
    assert m.dof_frictionloss[task.turn_dof] == friction and m.jnt_limited[task.turn_joint]
    assert _pull(base) < 0.001


def test_released_lid_rests_on_its_seat():
    base, task = _env(OPEN)
    _turned(base, 2 * math.pi + 0.1)
    _control_steps(base, 12)  # 0.5 s with nothing touching it: gravity keeps it seated
    assert task.released(base) and not task.free(base)
    assert abs(task.lid_pos(base)[2] - task.seat[2]) < 0.001


def test_thread_friction_and_the_tight_stop():
    base, task = _env(OPEN)
    friction = task.bottle.turn_friction
    _control_steps(base, 25, [0, 0, 0, 0, 0, 0.7 * friction])  # below the thread's friction
    assert abs(task.turn_angle(base)) < 0.01
    _control_steps(base, 25, [0, 0, 0, 0, 0, -10 * friction])  # clockwise: already tight
    assert task.turn_angle(base) > -0.02
    # a torque above the friction unscrews it; the thread lets go after one full turn
    angles = []
    for _ in range(50):
        _control_steps(base, 1, [0, 0, 0, 0, 0, 2 * friction])
        angles.append((task.turn_angle(base), task.released(base)))
        if task.released(base):
            break
    assert task.released(base)
    assert all(not rel for a, rel in angles if a < 2 * math.pi)
    assert angles[-1][0] >= 2 * math.pi
    # unwrapped: the lid's orientation is back near the start, the turn count is not
    assert task.turn_angle(base) > 6.0


def _solved_open(base, task, offset, quat=(1.0, 0.0, 0.0, 0.0), z=None):
    x, y = task.axis
    rest = TABLE_TOP + 0.5 * task.bottle.lid_height - 0.0005  # resting: pressed in a little
    task.set_free_lid(base, [x + offset[0], y + offset[1], rest if z is None else z], quat)
    mujoco.mj_forward(base.model, base.data)
    return task.evaluate(base)


def test_bottle_open_success_rule():
    base, task = _env(OPEN, seed=3)
    _, info = base.reset(seed=3)
    assert not info["is_success"] and info["lid_angle"] == 0.0 and not info["free"]
    # the lid off the bottle, lying flat on the table 10 cm from the axis (in front of the
    # bottle, clear of the hand): a success, and it stays one as the lid rests there
    ev = _solved_open(base, task, (0.10, 0.0))
    assert ev.success and ev.metrics["lid_distance"] == pytest.approx(0.10)
    _control_steps(base, 5)
    assert task.evaluate(base).success
    # lying on its side against the bottle, 5 cm from the axis: off, on the table, too close
    side = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
    r = task.bottle.body_radius + 0.5 * task.bottle.lid_height + 0.001
    ev = _solved_open(base, task, (r, 0.0), side, TABLE_TOP + task.bottle.lid_radius - 0.0005)
    assert not ev.success and ev.metrics["lid_distance"] == pytest.approx(0.05, abs=0.001)
    _control_steps(base, 5)
    assert not task.evaluate(base).success and task.lid_on_table(base)
    # far enough but held in the air: not resting on the table
    assert not _solved_open(base, task, (0.10, 0.0), z=TABLE_TOP + 0.06).success
    # on the bottle, fully unscrewed but still on the thread: not off the bottle
    task.seat_lid(base, turn=2 * math.pi + 0.5, lift=0.005)
    mujoco.mj_forward(base.model, base.data)
    assert not task.evaluate(base).success


def test_bottle_open_goal_is_a_table_spot_beyond_the_success_distance():
    base, task = _env(OPEN)
    dist = []
    for seed in range(10):
        base.reset(seed=seed)
        spot = task.desired_goal(base)
        dist.append(math.hypot(spot[0] - task.axis[0], spot[1] - task.axis[1]))
        assert spot[2] == pytest.approx(TABLE_TOP + 0.5 * task.bottle.lid_height)
        assert spot[0] >= task.axis[0] - 1e-9  # on the side away from the arm
        np.testing.assert_allclose(base.data.mocap_pos[task.goal_mocap][:2], spot[:2])
        assert task.goal_reward(spot, spot, sparse=True) == 0.0
        assert task.goal_reward(spot + [0.05, 0, 0], spot, sparse=True) == -1.0
        assert task.goal_reward(spot + [0, 0, 0.03], spot, sparse=True) == -1.0
        assert task.goal_reward(spot + [0.02, 0, 0], spot, sparse=False) == pytest.approx(-0.02)
    # any lid within the goal's 3 cm is at least 8 cm from the axis
    assert min(dist) - 0.03 >= 0.08 and np.ptp(dist) > 0.01
    # the lid placed on the spot: the goal and the success rule agree
    offset = task.desired_goal(base)[:2] - np.array(task.axis)
    ev = _solved_open(base, task, offset)
    assert ev.success
    ach = task.achieved_goal(base)
    assert task.goal_reward(ach, task.desired_goal(base), sparse=True) == 0.0


def test_bottle_cap_success_rule():
    base, task = _env(CAP, seed=2)
    _, info = base.reset(seed=2)
    assert not info["is_success"] and not info["released"]
    seat = task.seat.copy()
    # released, off the thread and held 3 cm above the neck: free of the bottle
    task.set_free_lid(base, seat + [0.0, 0.0, 0.03])
    mujoco.mj_forward(base.model, base.data)
    assert task.evaluate(base).success
    assert task.goal_reward(task.achieved_goal(base), task.desired_goal(base), True) == 0.0
    # put down on the table beside the bottle: still free of it
    rest = TABLE_TOP + 0.5 * task.bottle.lid_height - 0.0005
    task.set_free_lid(base, [seat[0] + 0.1, seat[1], rest])
    mujoco.mj_forward(base.model, base.data)
    assert task.evaluate(base).success
    # off the thread but back on the neck: seated, not a success
    task.set_free_lid(base, seat)
    mujoco.mj_forward(base.model, base.data)
    assert not task.evaluate(base).success
    # released and lifted, but still on the thread
    task.seat_lid(base, turn=3 * math.pi + 0.2, lift=0.008)
    mujoco.mj_forward(base.model, base.data)
    ev = task.evaluate(base)
    assert not ev.success and ev.metrics["released"] == 1.0 and ev.metrics["free"] == 0.0
    assert task.goal_reward(task.achieved_goal(base), task.desired_goal(base), True) == -1.0


@pytest.mark.parametrize("env_id", [OPEN, CAP])
def test_reset_varies_with_seed_and_starts_screwed_on(env_id):
    base, task = _env(env_id)
    axes = []
    for seed in range(3):
        _, info = base.reset(seed=seed)
        axes.append(task.axis)
        assert not info["is_success"] and not info["released"] and not info["free"]
        assert max(abs(a) for a in task.axis) <= 0.03
        lid = task.lid_pos(base)
        np.testing.assert_allclose(lid, task.seat, atol=1e-9)
        np.testing.assert_allclose(lid[:2], base.data.mocap_pos[task.bottle_mocap][:2])
    assert len(set(axes)) == 3


@pytest.mark.parametrize("mount", ["ur10e", "ur5e", "floating"])
def test_hand_starts_above_the_lid_touching_nothing(mount):
    for env_id in (OPEN, CAP):
        base, task = _env(env_id, mount=mount)
        m, d = base.model, base.data
        robot = {i for i in range(m.ngeom)
                 if m.geom(i).name.startswith(("rh_", mount, "float"))}
        for seed in range(3):
            base.reset(seed=seed)
            assert not any(int(a) in robot or int(b) in robot for a, b in d.contact.geom[:d.ncon])
            palm = d.site_xpos[base.palm_site]
            lid_top = TABLE_TOP + task.bottle.lid_top
            assert 0.099 <= palm[2] - lid_top <= 0.131
            np.testing.assert_allclose(palm[:2], task.axis, atol=2e-3)
