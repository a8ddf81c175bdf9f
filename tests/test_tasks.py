"""Per task: the success rule fires on a solved state set through qpos, and not at reset."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs.core.rotations import quat_angle, quat_conj, quat_from_axis_angle, quat_mul
from dexenvs.scene.world import TABLE_TOP


def _env(env_id, **kw):
    env = gym.make(env_id, **kw)
    return env, env.unwrapped


def _settle_check(base):
    mujoco.mj_forward(base.model, base.data)
    return base.task.evaluate(base)


@pytest.mark.parametrize("mount", ["ur5e", "ur10e", "floating"])
def test_cube_grasp_success_rule(mount):
    env, base = _env("dexenvs/CubeGrasp-v2", mount=mount)
    _, info = env.reset(seed=4)
    task = base.task
    assert not info["is_success"] and info["lift_height"] == pytest.approx(0.0, abs=1e-3)
    # the hand starts 10-15 cm above the cube and touches nothing
    d = base.data
    assert not base.robot_contacts()
    gap = d.site_xpos[base.palm_site, 2] - task.cube_pos(base)[2]
    assert 0.095 <= gap <= 0.155
    assert np.abs(task.cube_pos(base)[:2]).max() <= 0.03 + 1e-3
    quat = task.cube_quat(base).copy()
    task.set_cube(base, task.start + [0.0, 0.0, 0.09], quat)
    assert _settle_check(base).success
    task.set_cube(base, task.start + [0.0, 0.0, 0.07], quat)
    assert not _settle_check(base).success
    task.set_cube(base, task.start, quat)  # back on the table
    assert not _settle_check(base).success


@pytest.mark.parametrize("env_id", ["dexenvs/CubeReorient-v1", "dexenvs/CubeFlipX-v1",
                                    "dexenvs/CubeFlipY-v1", "dexenvs/CubeFlipZ-v1"])
def test_cube_reorient_success_rule(env_id):
    env, base = _env(env_id)
    _, info = env.reset(seed=5)
    task = base.task
    assert not info["is_success"] and not info["dropped"]
    goal = task.goal_quat
    task.set_cube(base, task.target_pos, goal)
    assert _settle_check(base).success
    off = quat_mul(quat_from_axis_angle([1.0, 0.0, 0.0], 0.15), goal)
    task.set_cube(base, task.target_pos, off)
    assert not _settle_check(base).success
    task.set_cube(base, task.target_pos + [0.025, 0.0, 0.0], goal)
    assert not _settle_check(base).success
    task.set_cube(base, [0.0, 0.0, TABLE_TOP + 0.05], goal)  # fell onto the table
    ev = _settle_check(base)
    assert ev.failed and not ev.success


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_flip_goal_is_a_quarter_turn_about_the_world_axis(axis):
    env, base = _env(f"dexenvs/CubeFlip{axis.upper()}-v1")
    for seed in range(3):
        env.reset(seed=seed)
        task = base.task
        assert quat_angle(task.goal_quat, task.start_quat) == pytest.approx(np.pi / 2)
        rel = quat_mul(task.goal_quat, quat_conj(task.start_quat))
        rel = rel if rel[0] >= 0 else -rel
        expected = np.zeros(3)
        expected["xyz".index(axis)] = 1.0
        np.testing.assert_allclose(rel[1:] / np.linalg.norm(rel[1:]), expected, atol=1e-9)


def test_cube_reorient_goals_cover_rotations():
    env, base = _env("dexenvs/CubeReorient-v1")
    angles = []
    for seed in range(20):
        env.reset(seed=seed)
        angles.append(quat_angle(base.task.goal_quat, base.task.start_quat))
    assert np.ptp(angles) > 1.0  # uniform goals: the needed turn varies widely


def test_cube_two_finger_success_rule():
    env, base = _env("dexenvs/CubeTwoFinger-v1")
    _, info = env.reset(seed=6)
    task = base.task
    assert not info["is_success"] and info["yaw_error"] >= np.pi / 4 - 0.05
    assert base.action_space.shape == (8,)
    task.set_cube(base, task.start, task.goal_quat)
    assert _settle_check(base).success
    task.set_cube(base, task.start + [0.035, 0.0, 0.0], task.goal_quat)
    assert not _settle_check(base).success
    task.set_cube(base, task.start + [0.0, 0.0, 0.03], task.goal_quat)  # lifted off the table
    assert not _settle_check(base).success


@pytest.mark.parametrize("gap", [0.001, 0.004])
def test_cube_two_finger_pinch_gap_starts_the_fingers_close(gap):
    env, base = _env("dexenvs/CubeTwoFinger-v1", task_kwargs={"pinch_gap": gap})
    open_env, open_base = _env("dexenvs/CubeTwoFinger-v1")
    task, open_task = base.task, open_base.task
    for seed in (1_000_000, 1_000_001, 1_000_002, 1_000_003):
        _, info = env.reset(seed=seed)
        open_env.reset(seed=seed)
        gaps = [task._pinch_distance(base, i) for i in range(2)]
        assert all(abs(g - gap) < 0.0015 for g in gaps), gaps
        # the same cube and goal as the open start, still resting where it was put
        np.testing.assert_allclose(task.start, open_task.start, atol=1e-4)
        assert task.goal_yaw == pytest.approx(open_task.goal_yaw, abs=1e-4)
        assert info["table_contact"] and not info["is_success"]
        # the actuators hold the closed pinch
        np.testing.assert_allclose(base.data.ctrl[task._pinch_act],
                                   base.data.qpos[task._pinch_qadr], atol=0.06)
    # the open home pinch leaves the links several millimetres away
    open_gaps = [min(mujoco.mj_geomDistance(open_base.model, open_base.data, g,
                                            open_task.cube_geom, 0.1, None)
                     for g in task._pinch_geoms[i]) for i in range(2)]
    assert max(open_gaps) > gap + 0.002


@pytest.mark.parametrize("bad", [0.0, -0.001, 0.05, float("nan"), True, "close"])
def test_cube_two_finger_pinch_gap_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="pinch_gap"):
        gym.make("dexenvs/CubeTwoFinger-v1", task_kwargs={"pinch_gap": bad})


@pytest.mark.parametrize(("env_id", "kwargs", "match"), [
    ("dexenvs/CubeTwoFinger-v1", {"pinchgap": 0.001}, "unknown keyword argument 'pinchgap'; "
                                                      "valid: pinch_gap"),
    ("dexenvs/CubeGrasp-v2", {"pinch_gap": 0.001}, "valid: none"),
    ("dexenvs/CubeFlipX-v1", {"axis": "y"}, "fixed by its env id"),
])
def test_task_kwargs_are_checked(env_id, kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make(env_id, task_kwargs=kwargs)


def test_robot_geoms_cover_mount_and_hand():
    for mount in ("fixed", "floating"):
        base = gym.make("dexenvs/CubeReorient-v1", mount=mount).unwrapped
        names = {base.model.geom(i).name for i in np.flatnonzero(base.robot_geoms)}
        assert "rh_C_palm0" in names and "cube_geom" not in names and "table_top" not in names
    base = gym.make("dexenvs/CubeGrasp-v2", mount="ur10e").unwrapped
    names = {base.model.geom(i).name for i in np.flatnonzero(base.robot_geoms)}
    assert "ur10e/upper_arm_collision" in names or any(n.startswith("ur10e/") for n in names)


def test_two_finger_only_drives_thumb_and_first_finger():
    env, base = _env("dexenvs/CubeTwoFinger-v1", mount="floating")
    env.reset(seed=0)
    names = [base.actuator_names[i] for i in base.active_actuators]
    assert len(names) == 14 and all(n.startswith(("float_", "rh_A_FF", "rh_A_TH")) for n in names)
    held = np.setdiff1d(np.arange(base.model.nu), base.active_actuators)
    before = base.data.ctrl[held].copy()
    for _ in range(5):
        env.step(env.action_space.sample())
    np.testing.assert_array_equal(base.data.ctrl[held], before)


def test_randomization_changes_the_model_and_is_seeded():
    env, base = _env("dexenvs/CubeGrasp-v2", randomize=True)
    env.reset(seed=1)
    mass1 = base.model.body_mass[base.task.cube_body]
    size1 = base.model.geom_size[base.task.cube_geom, 0]
    env.reset(seed=2)
    assert base.model.body_mass[base.task.cube_body] != mass1
    env.reset(seed=1)
    assert base.model.body_mass[base.task.cube_body] == mass1
    assert base.model.geom_size[base.task.cube_geom, 0] == size1
    nominal = gym.make("dexenvs/CubeGrasp-v2").unwrapped
    nominal_mass = nominal.model.body_mass[nominal.task.cube_body]
    assert 0.8 * nominal_mass <= mass1 <= 1.2 * nominal_mass


@pytest.mark.parametrize("mount", ["ur5e", "ur10e", "floating"])
def test_mount_holds_and_tracks_at_the_control_rate(mount):
    env, base = _env("dexenvs/CubeGrasp-v2", mount=mount, action_mode="joint_delta")
    env.reset(seed=0)
    palm0 = base.data.site_xpos[base.palm_site].copy()
    hold = np.zeros(env.action_space.shape)
    for _ in range(25):  # one second of "keep the targets": the robot must not sag or drift
        env.step(hold)
    assert np.linalg.norm(base.data.site_xpos[base.palm_site] - palm0) < 0.003
    n = len(base.mount_info.joints)
    move = hold.copy()
    # half speed for 5 steps, then hold for 10: pan and wrist roll on the arms (motions that
    # keep the hand clear of the table), up and yaw on the floating mount
    move[[2, 5] if mount == "floating" else [0, 5]] = 0.5
    for _ in range(5):
        env.step(move)
    for _ in range(10):
        env.step(hold)
    err = base.data.qpos[base.robot_qadr[:n]] - base.data.ctrl[base._mount_act]
    assert np.abs(err).max() < 0.01


def test_touch_sensors_read_fingertip_contact():
    env, base = _env("dexenvs/CubeTwoFinger-v1", touch=True)
    obs, _ = env.reset(seed=0)
    touch = base.obs_layout["touch"]
    assert np.all(obs[touch] == 0.0)  # nothing touches at the start
    close = np.array([0.0, 0.6, 0.2, 0.6, 0.9, 0.0, 0.3, 0.0])  # curl FF and thumb inwards
    for _ in range(30):
        obs, *_ = env.step(close)
    assert obs[touch].max() > 0.1  # newtons
