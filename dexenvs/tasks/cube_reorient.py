"""CubeReorient and the CubeFlip variants: turn a cube in the palm to a goal orientation."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.rotations import (
    quat_angle,
    quat_conj,
    quat_from_axis_angle,
    quat_mul,
    quat_to_6d,
    random_quat,
)
from dexenvs.core.task import StepEval
from dexenvs.scene.mounts import PalmPose
from dexenvs.scene.objects import add_contact_sensor, add_cube, add_cube_goal
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks._cube import CubeTask

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

ROT_THRESHOLD = 0.1  # rad, as HandManipulateBlock
POS_THRESHOLD = 0.02  # m
DROP_MARGIN = 0.03  # the cube counts as dropped below palm height minus this
PALM_HEIGHT = 0.25  # palm centre above the table top


class CubeReorient(CubeTask):
    """``dexenvs/CubeReorient-v1``: turn a 5 cm cube held in the upturned palm to a goal
    orientation drawn uniformly over all rotations.

    The hand (default mount ``fixed``; also ``floating``) is palm up, fingers along +x, its palm
    centre 25 cm above the table, fingers slightly cupped. The cube is dropped 1.5 cm above the
    palm (+-5 mm in x/y, random yaw) and allowed to settle for 0.1 s. Episode: 100 steps (4 s).

    **Success**: orientation error < 0.1 rad and the cube within 2 cm of its target position
    (its settled start position), the thresholds of Gymnasium-Robotics' HandManipulateBlock.
    **Failed** (``info["failed"]``; the episode goes on): the cube drops (its centre falls 3 cm
    below the palm centre).

    **Task observation block** (36): cube minus palm centre (3), cube orientation as two
    rotation-matrix columns (6), cube linear and angular velocity (6), the rotation from cube to
    goal as two rotation-matrix columns (6), fingertips minus cube (15). The env appends the
    desired goal (7): target position (3) and orientation quaternion (4, w-x-y-z).

    **Dense reward terms**: ``position`` = -10 x distance to the target position (m);
    ``orientation`` = -1 x orientation error (rad); ``success`` = +5 on success; ``drop`` = -20
    when the cube drops. Goal variant: achieved/desired goal = position + quaternion (7); dense
    goal reward = -(10 x position error + orientation error), as HandManipulateBlock; sparse: 0
    on success, -1 otherwise.

    Metrics: ``orientation_error`` (rad), ``position_error`` (m), ``dropped``.
    """

    default_mount = "fixed"
    allowed_mounts = ("fixed", "floating")
    settle_steps = 50

    def palm_pose(self, mount: str) -> PalmPose:
        return PalmPose(pos=(0.0, 0.0, TABLE_TOP + PALM_HEIGHT), normal=(0.0, 0.0, 1.0),
                        fingers=(1.0, 0.0, 0.0))

    def build(self, spec: mujoco.MjSpec) -> None:
        add_cube(spec, self.half_size, pos=(0.03, 0.0, TABLE_TOP + PALM_HEIGHT + 0.04))
        add_contact_sensor(spec, "cube_table_contact", "cube_geom", "table_top")
        add_cube_goal(spec, self.half_size)

    def hand_home(self) -> dict[str, float]:
        cup = {}
        for f in ("FF", "MF", "RF", "LF"):
            cup.update({f"{f}J2": 0.15, f"{f}J1": 0.15, f"{f}J0": 0.15})
        cup.update({"THJ4": 0.5, "THJ3": 0.6, "THJ0": -0.2})
        return cup

    def bind(self, env: DexEnv) -> None:
        super().bind(env)
        self.goal_mocap = int(env.model.body_mocapid[env.model.body("cube_goal").id])

    def sample_goal(self, start_quat: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return random_quat(rng)

    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        palm = np.array(self.palm_pose(env.mount).pos)
        xy = rng.uniform(-0.005, 0.005, size=2)
        pos = palm + np.array([0.035 + xy[0], xy[1], self.cube_half() + 0.015])
        yaw = rng.uniform(-np.pi, np.pi)
        self.set_cube(env, pos, quat_from_axis_angle([0.0, 0.0, 1.0], yaw))
        # the goal is drawn here, before settling, so it is a function of the seed alone
        self._goal_rng_quat = self.sample_goal(quat_from_axis_angle([0.0, 0.0, 1.0], yaw), rng)

    def after_settle(self, env: DexEnv) -> None:
        self.target_pos = self.cube_pos(env).copy()
        self.start_quat = self.cube_quat(env).copy()
        self.goal_quat = self._goal_from_settled()
        env.data.mocap_pos[self.goal_mocap] = self.target_pos + np.array([0.0, -0.12, 0.0])
        env.data.mocap_quat[self.goal_mocap] = self.goal_quat

    def _goal_from_settled(self) -> np.ndarray:
        return self._goal_rng_quat

    def observation(self, env: DexEnv) -> np.ndarray:
        cube = self.cube_pos(env)
        palm = env.data.site_xpos[env.palm_site]
        to_goal = quat_mul(self.goal_quat, quat_conj(self.cube_quat(env)))
        return np.concatenate([cube - palm, quat_to_6d(self.cube_quat(env)), self.cube_vel(env),
                               quat_to_6d(to_goal), self.tips_relative(env).ravel()])

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return np.concatenate([self.cube_pos(env), self.cube_quat(env)])

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return np.concatenate([self.target_pos, self.goal_quat])

    @staticmethod
    def _errors(achieved, desired):
        d_pos = np.linalg.norm(achieved[..., :3] - desired[..., :3], axis=-1)
        d_rot = quat_angle(achieved[..., 3:7], desired[..., 3:7])
        return d_pos, d_rot

    def goal_reward(self, achieved, desired, sparse):
        d_pos, d_rot = self._errors(achieved, desired)
        if sparse:
            return ((d_pos < POS_THRESHOLD) & (d_rot < ROT_THRESHOLD)).astype(np.float64) - 1.0
        return -(10.0 * d_pos + d_rot)

    def evaluate(self, env: DexEnv) -> StepEval:
        cube = self.cube_pos(env)
        gap = cube - self.target_pos
        d_pos = math.sqrt(float(gap @ gap))
        d_rot = quat_angle(self.cube_quat(env), self.goal_quat)
        dropped = bool(cube[2] < env.data.site_xpos[env.palm_site, 2] - DROP_MARGIN)
        success = d_pos < POS_THRESHOLD and d_rot < ROT_THRESHOLD and not dropped
        terms = {"position": -10.0 * d_pos, "orientation": -1.0 * d_rot,
                 "success": 5.0 * success, "drop": -20.0 * dropped}
        return StepEval(success, dropped, terms, {"orientation_error": d_rot,
                                                  "position_error": d_pos,
                                                  "dropped": float(dropped)})


class CubeFlip(CubeReorient):
    """``dexenvs/CubeFlip{X,Y,Z}-v0``: turn the cube in the upturned palm a quarter turn
    (+90 degrees) about the world x, y or z axis.

    As :class:`CubeReorient`, except that the goal is the settled start orientation turned by
    +90 degrees about the world axis ``axis``. Everything else (observation, reward terms,
    success, failure, episode length) is as CubeReorient."""

    AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}

    def __init__(self, axis: str = "x") -> None:
        if axis not in self.AXES:
            raise ValueError(f"axis must be one of {sorted(self.AXES)}, got {axis!r}")
        self.axis = axis
        self._turn = quat_from_axis_angle(self.AXES[axis], np.pi / 2)

    def _goal_from_settled(self) -> np.ndarray:
        return quat_mul(self._turn, self.start_quat)
