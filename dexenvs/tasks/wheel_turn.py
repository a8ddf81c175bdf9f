"""WheelTurn: turn a valve-like hand wheel on a stand by a quarter turn."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.task import StepEval, Task
from dexenvs.scene.mounts import PalmPose
from dexenvs.scene.wheel import WheelSpec, add_wheel
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks._cube import FINGERTIPS

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

WHEEL = WheelSpec()
TARGET_ANGLE = 0.5 * math.pi  # rad, the turn asked for (counter-clockwise seen from above)
ANGLE_TOLERANCE = 0.1  # rad
POSITION_RANGE = 0.05  # m, +- in x and y around the workspace centre
PALM_ABOVE = (0.07, 0.09)  # m, palm centre above the wheel plane at reset


class WheelTurn(Task):
    """``dexenvs/WheelTurn-v1``: turn a valve-like hand wheel on a fixed stand by a quarter turn
    (+90 degrees) about its vertical hinge.

    The wheel (9 cm rim radius, a 7 mm rim tube, three spokes and a hub) lies horizontally 15 cm
    above the table on a stand (a mocap body: it never moves) and turns on a hinge with viscous
    damping (0.1 N m s/rad) and dry friction (0.03 N m). At reset the stand is placed within
    +-5 cm of the workspace centre in x and y, with its spokes at a random phase, and the wheel's
    hinge angle is 0. The hand (default mount ``ur10e``; also ``ur5e``, ``floating``) starts palm
    down, fingers along +x and open, its palm centre 7-9 cm above the wheel's centre. Episode:
    150 steps (6 s).

    **Success** (``info["is_success"]``): the hinge angle is at least 90 degrees - 0.1 rad (a
    counter-clockwise turn seen from above; turning further still counts). The success at the
    last step of the episode is the episode's outcome. The episode never terminates early.

    **Task observation block** (26): hinge angle (1, rad), hinge velocity (1, rad/s), remaining
    turn = target - angle (1), sine and cosine of three times the world heading of the first
    spoke (2; the spoke pattern repeats every 120 degrees), wheel centre (3, world), palm centre
    minus wheel centre (3), the five fingertips minus the wheel centre (15). The env appends the
    desired goal (1): the target angle, pi/2.

    **Dense reward terms** (``info["reward_terms"]``, already scaled): ``turn`` = -1.0 x the
    remaining turn, max(target - angle, 0) (rad); ``reach`` = -1.0 x the mean distance of the
    fingertips to the rim's centre line (m); ``success`` = +5 on success.

    **Goal variant** (``goal_env=True``): achieved goal = [hinge angle], desired goal = [pi/2];
    dense goal reward = -max(desired - achieved, 0); sparse: 0 when achieved >= desired - 0.1,
    else -1 (the success rule).

    Metrics in ``info``: ``wheel_angle`` (rad), ``wheel_velocity`` (rad/s),
    ``tip_rim_distance`` (m).
    """

    default_mount = "ur10e"
    allowed_mounts = ("ur10e", "ur5e", "floating")
    object_geoms = WHEEL.wheel_geoms()
    object_bodies = ("wheel",)
    settle_steps = 0

    def palm_pose(self, mount: str) -> PalmPose:
        return PalmPose(pos=(0.0, 0.0, TABLE_TOP + WHEEL.height + 0.5 * sum(PALM_ABOVE)),
                        normal=(0.0, 0.0, -1.0), fingers=(1.0, 0.0, 0.0))

    def build(self, spec: mujoco.MjSpec) -> None:
        add_wheel(spec, WHEEL, pos=(0.0, 0.0, TABLE_TOP))

    def hand_home(self) -> dict[str, float]:
        return {"THJ4": 0.4, "THJ3": 0.3}

    def bind(self, env: DexEnv) -> None:
        m = env.model
        joint = m.joint("wheel_hinge")
        self.hinge_qadr = int(joint.qposadr[0])
        self.hinge_dofadr = int(joint.dofadr[0])
        self.wheel_body = m.body("wheel").id
        self.stand_body = m.body("wheel_stand").id
        self.stand_mocap = int(m.body_mocapid[self.stand_body])
        self.tip_sites = np.array([env.keypoint_sites[k] for k in FINGERTIPS])
        self.centre = np.array([0.0, 0.0, TABLE_TOP + WHEEL.height])
        self.phase = 0.0
        self.target = TARGET_ANGLE

    # ---- episode ---------------------------------------------------------------------------
    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        d = env.data
        x, y = rng.uniform(-POSITION_RANGE, POSITION_RANGE, size=2).tolist()
        self.phase = float(rng.uniform(-math.pi / 3, math.pi / 3))
        d.mocap_pos[self.stand_mocap] = [x, y, TABLE_TOP]
        d.mocap_quat[self.stand_mocap] = [math.cos(0.5 * self.phase), 0.0, 0.0,
                                          math.sin(0.5 * self.phase)]
        d.qpos[self.hinge_qadr] = 0.0
        d.qvel[self.hinge_dofadr] = 0.0
        self.centre = np.array([x, y, TABLE_TOP + WHEEL.height])
        height = rng.uniform(*PALM_ABOVE)
        env.place_palm([x, y, self.centre[2] + height])

    def angle(self, env: DexEnv) -> float:
        """The hinge angle (rad), 0 at reset, positive counter-clockwise seen from above."""
        return float(env.data.qpos[self.hinge_qadr])

    def tip_rim_distances(self, env: DexEnv) -> list[float]:
        """Distance of each fingertip to the rim's centre line (m)."""
        tips = (env.data.site_xpos[self.tip_sites] - self.centre).tolist()
        r = WHEEL.radius
        return [math.hypot(math.hypot(dx, dy) - r, dz) for dx, dy, dz in tips]

    # ---- observation and goals -------------------------------------------------------------
    def observation(self, env: DexEnv) -> np.ndarray:
        d = env.data
        angle = float(d.qpos[self.hinge_qadr])
        heading = 3.0 * (self.phase + angle)
        head = [angle, float(d.qvel[self.hinge_dofadr]), self.target - angle,
                math.sin(heading), math.cos(heading)]
        c = self.centre
        return np.concatenate([head, c, d.site_xpos[env.palm_site] - c,
                               (d.site_xpos[self.tip_sites] - c).ravel()])

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return np.array([self.angle(env)])

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return np.array([self.target])

    def goal_reward(self, achieved, desired, sparse):
        remaining = desired[..., 0] - achieved[..., 0]
        if sparse:
            return (remaining <= ANGLE_TOLERANCE).astype(np.float64) - 1.0
        return -np.maximum(remaining, 0.0)

    def evaluate(self, env: DexEnv) -> StepEval:
        angle = self.angle(env)
        remaining = self.target - angle
        success = remaining <= ANGLE_TOLERANCE
        dists = self.tip_rim_distances(env)
        tip_dist = sum(dists) / len(dists)
        terms = {"turn": -1.0 * max(remaining, 0.0), "reach": -1.0 * tip_dist,
                 "success": 5.0 * success}
        return StepEval(success, False, terms, {
            "wheel_angle": angle, "wheel_velocity": float(env.data.qvel[self.hinge_dofadr]),
            "tip_rim_distance": tip_dist})
