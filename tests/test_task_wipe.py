"""Wipe-v2: cleaning comes from bristle-tile contacts only; the success rule and the reset."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs.core.rotations import quat_from_axis_angle
from dexenvs.scene.wipe_objects import CLEAN_RGBA, DIRT_RGBA, TILE_HALF
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks.wipe import CLEAN_RADIUS, N_MARKERS, TILE_TOP

YAW0 = (1.0, 0.0, 0.0, 0.0)  # brush long axis along world x


@pytest.fixture
def wipe():
    env = gym.make("dexenvs/Wipe-v2")
    base = env.unwrapped
    env.reset(seed=0)
    return env, base, base.task


def _put_brush(base, task, rel_xy, z=TILE_TOP - 0.0005, quat=YAW0):
    """Brush centre at ``rel_xy`` from the tile centre, bristles 0.5 mm into the surface below
    (the tile by default), then forward kinematics and collision."""
    x, y = task.tile_centre[:2] + np.asarray(rel_xy, dtype=float)
    task.brush.set(base.data, [x, y, z], quat)
    mujoco.mj_forward(base.model, base.data)


def _lift_brush(base, task):
    _put_brush(base, task, (0.0, 0.0), z=TILE_TOP + 0.05)


def _geom_pairs(base):
    m, d = base.model, base.data
    return {tuple(sorted((m.geom(int(a)).name, m.geom(int(b)).name)))
            for a, b in d.contact.geom[:d.ncon]}


def test_dragging_the_brush_cleans_the_markers_on_its_path_and_only_those(wipe):
    env, base, task = wipe
    # the brush (long axis along x) drags along the tile's centre line from x = -4 cm to 0; its
    # bristle patch reaches 4.65 cm ahead of its centre and 2.9 cm to either side
    on_path = np.array([[x, y] for x, y in zip(np.linspace(-0.07, 0.04, 10),
                                               [0.0, 0.02, -0.02] * 4, strict=False)])
    ahead = np.array([[0.075, 0.0], [0.08, 0.01]])  # beyond the end of the path
    sides = np.array([[x, s * 0.07] for x in np.linspace(-0.07, 0.07, 9) for s in (1, -1)])
    markers = np.concatenate([on_path, ahead, sides])
    assert markers.shape == (N_MARKERS, 2)
    task.set_markers(base, markers)
    _lift_brush(base, task)
    task.after_step(base)
    assert task.n_clean == 0  # in the air: nothing
    path = np.linspace(-0.04, 0.0, 17)
    for i, x in enumerate(path):
        _put_brush(base, task, (x, 0.0))
        assert task.bristle_tile_contact(base)
        task.after_step(base)
        if i == 0:
            # the marker at x = 4 cm is still ahead of the patch at the start
            assert task.dirty[9] and not task.dirty[0]
    assert not task.dirty[:10].any(), "every marker on the path is clean"
    assert task.dirty[10:].all(), "the markers off the path stay dirty"
    assert task.n_clean == 10
    np.testing.assert_allclose(base.model.site_rgba[task.marker_sites[:10]],
                               np.tile(CLEAN_RGBA, (10, 1)), rtol=1e-6)
    np.testing.assert_allclose(base.model.site_rgba[task.marker_sites[10:]],
                               np.tile(DIRT_RGBA, (20, 1)), rtol=1e-6)
    obs = task.observation(base)
    np.testing.assert_array_equal(obs[:20], 0.0)  # cleaned markers' positions are zeroed
    np.testing.assert_allclose(obs[20:60].reshape(-1, 2), markers[10:])
    np.testing.assert_array_equal(obs[60:90], [0.0] * 10 + [1.0] * 20)
    assert obs[90] == pytest.approx(10 / N_MARKERS) and obs[91] == 1.0
    ev = task.evaluate(base)
    assert ev.metrics["dirt_cleaned"] == pytest.approx(10 / 30) and not ev.success


def test_bristles_on_the_table_clean_nothing(wipe):
    env, base, task = wipe
    half = TILE_HALF[0]
    # markers along the tile's +x edge; the brush stands on the table just past that edge
    markers = np.array([[half - 0.005, y] for y in np.linspace(-0.08, 0.08, N_MARKERS)])
    task.set_markers(base, markers)
    _put_brush(base, task, (half + 0.0465 + 0.0015, 0.0), z=TABLE_TOP - 0.0005)
    pairs = _geom_pairs(base)
    assert ("brush_bristle_0", "table_top") in pairs
    assert not task.bristle_tile_contact(base)
    d = base.data
    table = base.model.geom("table_top").id
    pts = d.contact.pos[:d.ncon][(d.contact.geom[:d.ncon] == table).any(axis=1), :2]
    near = np.hypot(*(pts[:, None, :] - task.marker_world[None]).transpose(2, 0, 1)).min()
    assert near < CLEAN_RADIUS  # close enough to clean, were it the tile
    task.after_step(base)
    assert task.n_clean == 0 and task.dirty.all()
    # control: the same brush moved 3 cm in, onto the tile, does clean them
    _put_brush(base, task, (half - 0.035, 0.0))
    task.after_step(base)
    assert task.n_clean > 0


def test_the_hand_on_the_tile_cleans_nothing(wipe):
    env, base, task = wipe
    tile = task.tile_centre
    # the palm and fingers pressed flat onto the tile, the brush on the tile's far corner
    res = base.place_palm([tile[0] - 0.06, tile[1] + 0.04, TILE_TOP + 0.002])
    assert res < 1e-3
    _put_brush(base, task, (0.03, -0.065))
    d = base.data
    tile_geom = task.tile_geom
    hand = np.array([base.model.geom(i).name.startswith("rh_")
                     for i in range(base.model.ngeom)])
    g = d.contact.geom[:d.ncon]
    on_tile = (g == tile_geom).any(axis=1) & hand[g].any(axis=1)
    hand_pts = d.contact.pos[:d.ncon][on_tile, :2]
    assert len(hand_pts) >= 3, "the hand must touch the tile for this test"
    # markers exactly at the hand's contact points (repeated), one under the brush
    markers = np.resize(hand_pts - tile[:2], (N_MARKERS, 2))
    markers[-1] = (0.03, -0.065)
    task.set_markers(base, markers)
    assert task.bristle_tile_contact(base)
    task.after_step(base)
    assert task.dirty[:-1].all() and not task.dirty[-1]


def test_success_rule_and_reset(wipe):
    env, base, task = wipe
    obs, info = env.reset(seed=3)
    assert not info["is_success"] and info["dirt_cleaned"] == 0.0
    assert not task.bristle_tile_contact(base)
    start_xy = task.marker_xy.copy()
    task.mark_cleaned(base, np.arange(23))
    ev = task.evaluate(base)
    assert not ev.success and ev.metrics["dirt_cleaned"] == pytest.approx(23 / 30)
    task.mark_cleaned(base, [5, 23])  # one already clean, one new
    ev = task.evaluate(base)
    assert ev.success and task.n_clean == 24 and ev.reward_terms["success"] > 0
    ach, des = task.achieved_goal(base), task.desired_goal(base)
    assert task.goal_reward(ach.astype(np.float32), des.astype(np.float32), True) == 0.0
    assert task.goal_reward(ach, des, False) == 0.0
    half = np.array([[0.5], [0.79]])
    np.testing.assert_allclose(task.goal_reward(half, np.full((2, 1), 0.8), False), [-0.3, -0.01])
    np.testing.assert_array_equal(task.goal_reward(half, np.full((2, 1), 0.8), True), [-1, -1])
    # the next reset makes every marker dirty again
    obs, info = env.reset(seed=3)
    assert not info["is_success"] and task.n_clean == 0 and task.dirty.all()
    np.testing.assert_array_equal(task.marker_xy, start_xy)
    np.testing.assert_allclose(base.model.site_rgba[task.marker_sites],
                               np.tile(DIRT_RGBA, (N_MARKERS, 1)), rtol=1e-6)
    np.testing.assert_array_equal(obs[base.obs_layout["task"]][60:90], 1.0)


def test_start_state_varies_with_the_seed_and_stays_off_the_tile():
    env = gym.make("dexenvs/Wipe-v2")
    base = env.unwrapped
    task = base.task
    markers, brushes = [], []
    for seed in range(4):
        env.reset(seed=seed)
        markers.append(task.marker_xy.copy())
        brushes.append(task.brush.pos(base.data).copy())
        # markers on the tile, the brush resting on the table beside it, the palm above it
        assert np.abs(task.marker_xy).max() <= TILE_HALF[0]
        np.testing.assert_allclose(base.model.site_pos[task.marker_sites, :2], task.marker_xy)
        assert ("brush_bristle_0", "table_top") in _geom_pairs(base)
        assert task.brush.pos(base.data)[1] - task.tile_centre[1] > TILE_HALF[1] + 0.1
        palm = base.data.site_xpos[base.palm_site]
        assert np.hypot(*(palm[:2] - brushes[-1][:2])) < 0.02
    for a, b in zip(markers, markers[1:], strict=False):
        assert not np.allclose(a, b)
    assert np.ptp(np.array(brushes)[:, :2], axis=0).min() > 1e-3


def _hold(base):
    """The action that keeps the current joint targets (joint_pos mode)."""
    act = base.active_actuators
    return (base.data.ctrl[act] - base._act_low) / base._act_span * 2.0 - 1.0


def test_a_brush_pushed_across_the_tile_cleans_its_path_through_env_step():
    env = gym.make("dexenvs/Wipe-v2")
    base = env.unwrapped
    task, d = base.task, base.data
    env.reset(seed=0)
    on = np.stack([np.linspace(-0.06, 0.05, 15), np.tile([0.0, 0.015, -0.015], 5)], axis=1)
    off = np.stack([np.linspace(-0.07, 0.07, 15), np.tile([0.06, -0.06, 0.065], 5)], axis=1)
    task.set_markers(base, np.concatenate([on, off]))
    _put_brush(base, task, (-0.035, 0.0), z=TILE_TOP)
    hold = _hold(base)
    body, mass, press = task.brush.body, base.model.body_subtreemass[task.brush.body], 1.0
    total, first = 0.0, None
    for _ in range(20):  # slide at about 0.15 m/s, pressed down by 1 N, for 0.8 s
        vx = d.qvel[task.brush.dofadr]
        d.xfrc_applied[body] = [0.6 * (mass * 9.81 + press) + 2.0 * (0.15 - vx), 0.0, -press,
                                0.0, 0.0, 0.0]
        _, reward, terminated, _, info = env.step(hold)
        first = info if first is None else first
        total += info["reward_terms"]["clean"]
        assert not terminated
    moved = task.brush.pos(d)[0] - task.tile_centre[0]
    assert 0.07 < moved < 0.1
    assert abs(task.brush.pos(d)[2] - TILE_TOP) < 0.002  # upright on its bristles
    assert not task.dirty[:15].any() and task.dirty[15:].all()
    assert info["dirt_cleaned"] == pytest.approx(0.5) and first["brush_tile_contact"] == 1.0
    assert total == pytest.approx(10.0 * 0.5)  # the clean term pays each marker once


def test_sensor_contacts_match_a_scan_of_all_contacts(wipe):
    env, base, task = wipe
    tilt = quat_from_axis_angle([1.0, 0.3, 0.0], 0.04)  # rocked: only some bristles touch
    _put_brush(base, task, (0.02, 0.01), z=TILE_TOP - 0.001, quat=tilt)
    d = base.data
    found = int(d.sensordata[task.contact_adr])
    rows = d.sensordata[task.contact_adr:task.contact_adr + 4 * found].reshape(found, 4)
    scan = task.bristle_tile_contacts(base)
    assert 0 < found < 32 and len(scan) == found
    np.testing.assert_allclose(np.sort(rows[:, 1:], axis=0), np.sort(scan, axis=0))
    # the fallback path (more contacts than the sensor's slots) cleans the same markers
    markers = np.full((N_MARKERS, 2), -0.08)  # a far corner of the tile
    markers[:15] = np.resize(scan[:, :2] - task.tile_centre[:2] + 0.01, (15, 2))
    task.set_markers(base, markers)
    task.after_step(base)
    by_sensor = task.dirty.copy()
    np.testing.assert_array_equal(by_sensor, [False] * 15 + [True] * 15)
    task.set_markers(base, markers)
    task._slots = 0
    task.after_step(base)
    np.testing.assert_array_equal(task.dirty, by_sensor)


def test_goal_variant_reward_follows_the_cleaned_fraction():
    env = gym.make("dexenvs/Wipe-v2", goal_env=True)
    base = env.unwrapped
    task = base.task
    env.reset(seed=1)
    markers = np.full((N_MARKERS, 2), 0.08)
    markers[:3] = [[0.0, 0.0], [0.03, 0.01], [-0.03, -0.01]]
    task.set_markers(base, markers)
    task.brush.set(base.data, [*task.tile_centre[:2], TILE_TOP + 0.002],
                   quat_from_axis_angle([0.0, 0.0, 1.0], 0.3))
    mujoco.mj_forward(base.model, base.data)
    obs, reward, *_, info = env.step(_hold(base))
    assert info["dirt_cleaned"] == pytest.approx(3 / 30)
    assert obs["achieved_goal"][0] == pytest.approx(0.1) and obs["desired_goal"][0] == 0.8
    assert reward == pytest.approx(-0.7, abs=1e-6)
