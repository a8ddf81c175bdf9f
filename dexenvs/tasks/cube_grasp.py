"""CubeGrasp: pick a 5 cm cube up from the table."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.rotations import quat_from_axis_angle, quat_to_6d
from dexenvs.core.task import StepEval
from dexenvs.scene.mounts import PalmPose
from dexenvs.scene.objects import add_contact_sensor, add_cube
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks._cube import CubeTask

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

LIFT_SUCCESS = 0.08  # m above the start height
LIFT_GOAL = 0.10  # the desired goal sits this far above the start


class CubeGrasp(CubeTask):
    """``dexenvs/CubeGrasp-v2``: grasp a 5 cm cube on the table and lift it.

    The hand (default mount ``ur5e``; also ``ur10e``, ``floating``) starts palm down with the
    fingers open, its palm centre 10-15 cm above the cube; the cube lies on the table within
    +-3 cm of the workspace centre in x and y with a random yaw. Episode: 100 steps (4 s).

    **Success** (``info["is_success"]``): the cube is at least 8 cm above its start height and
    not touching the table. The episode never ends early; the cube falling off the table sets
    ``failed``.

    **Task observation block** (36): cube position (3, world), cube orientation as the first two
    rotation-matrix columns (6), cube linear and angular velocity (6), palm-centre position (3),
    cube minus palm (3), the five fingertips minus the cube (15). The env appends the desired
    goal (3): the start position raised by 10 cm.

    **Dense reward terms** (``info["reward_terms"]``, already scaled):
    ``reach`` = -1.0 x palm-to-cube distance (m); ``fingers`` = -0.5 x mean fingertip-to-cube
    distance (m); ``lift`` = 10 x cube height above start, clipped to [0, 0.1] m;
    ``success`` = +2 on success.

    **Goal variant** (``goal_env=True``): achieved goal = cube position, desired goal = start
    position + 10 cm up; dense goal reward = -distance; sparse: 0 when the cube is within 2 cm
    of the goal height (i.e. lifted >= 8 cm), else -1.

    Metrics in ``info``: ``lift_height`` (m), ``palm_cube_distance`` (m), ``table_contact``.
    """

    default_mount = "ur5e"
    allowed_mounts = ("ur5e", "ur10e", "floating")
    settle_steps = 25

    def palm_pose(self, mount: str) -> PalmPose:
        return PalmPose(pos=(0.0, 0.0, TABLE_TOP + 0.025 + 0.125), normal=(0.0, 0.0, -1.0),
                        fingers=(1.0, 0.0, 0.0))

    def build(self, spec: mujoco.MjSpec) -> None:
        add_cube(spec, self.half_size, pos=(0.0, 0.0, TABLE_TOP + self.half_size))
        add_contact_sensor(spec, "cube_table_contact", "cube_geom", "table_top")

    def hand_home(self) -> dict[str, float]:
        return {"THJ4": 0.4, "THJ3": 0.3}

    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        half = self.cube_half()
        xy = rng.uniform(-0.03, 0.03, size=2)
        yaw = rng.uniform(-np.pi, np.pi)
        pos = np.array([xy[0], xy[1], TABLE_TOP + half + 0.001])
        self.set_cube(env, pos, quat_from_axis_angle([0.0, 0.0, 1.0], yaw))
        height = rng.uniform(0.10, 0.15)
        env.place_palm([0.0, 0.0, pos[2] + height])

    def after_settle(self, env: DexEnv) -> None:
        self.start = self.cube_pos(env).copy()
        self.goal = self.start + np.array([0.0, 0.0, LIFT_GOAL])

    def observation(self, env: DexEnv) -> np.ndarray:
        cube = self.cube_pos(env)
        palm = env.data.site_xpos[env.palm_site]
        return np.concatenate([cube, quat_to_6d(self.cube_quat(env)), self.cube_vel(env), palm,
                               cube - palm, self.tips_relative(env).ravel()])

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return self.cube_pos(env).copy()

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return self.goal.copy()

    def goal_reward(self, achieved, desired, sparse):
        if sparse:
            lifted = achieved[..., 2] >= desired[..., 2] - (LIFT_GOAL - LIFT_SUCCESS)
            return lifted.astype(np.float64) - 1.0
        return -np.linalg.norm(achieved - desired, axis=-1)

    def evaluate(self, env: DexEnv) -> StepEval:
        cube = self.cube_pos(env)
        palm = env.data.site_xpos[env.palm_site]
        lift = float(cube[2] - self.start[2])
        touching = self.touching_table(env)
        success = lift >= LIFT_SUCCESS and not touching
        gap = cube - palm
        reach = math.sqrt(float(gap @ gap))
        tips = self.tips_relative(env)
        tip_dist = float(np.sqrt((tips * tips).sum(axis=1)).mean())
        terms = {
            "reach": -1.0 * reach,
            "fingers": -0.5 * tip_dist,
            "lift": 10.0 * min(max(lift, 0.0), LIFT_GOAL),
            "success": 2.0 * success,
        }
        fell = bool(cube[2] < TABLE_TOP - 0.1)
        return StepEval(success, fell, terms, {"lift_height": lift, "palm_cube_distance": reach,
                                               "table_contact": float(touching)})
