"""CubeTwoFinger: turn a cube on the table about the vertical with thumb and first finger."""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.rotations import quat_from_axis_angle, quat_to_6d, quat_yaw, wrap_angle
from dexenvs.core.task import StepEval
from dexenvs.scene.hand import hand_spec
from dexenvs.scene.mounts import PalmPose
from dexenvs.scene.objects import add_contact_sensor, add_cube, add_cube_goal
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks._cube import CubeTask

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

YAW_THRESHOLD = 0.1  # rad
POS_THRESHOLD = 0.03  # m, horizontal drift allowed
LIFT_TOLERANCE = 0.01  # m; higher than this above the start counts as "off the table"
TURN_RANGE = (np.pi / 4, np.pi / 2)

# Home pose: first finger and thumb open in a pinch about 9 cm wide (tip to tip), fingertips
# about 8 cm below the palm; middle, ring and little fingers curled into the palm.
_HOME = {"FFJ3": 0.0, "FFJ2": 0.95, "FFJ1": 0.2, "FFJ0": 0.2, "THJ4": 0.21, "THJ3": 0.8,
         "THJ2": 0.2, "THJ1": 0.5, "THJ0": 0.0,
         **{f"{f}J{j}": 1.571 for f in ("MF", "RF", "LF") for j in (2, 1, 0)}}


@functools.lru_cache(maxsize=1)
def _pinch_midpoint() -> np.ndarray:
    """Midpoint of the first-finger and thumb tips at the home pose, in the palm-site frame."""
    model = hand_spec().compile()
    data = mujoco.MjData(model)
    for name, value in _HOME.items():
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    palm = model.site("S_palm").id
    rot = data.site_xmat[palm].reshape(3, 3)
    tips = [data.site_xpos[model.site(s).id] for s in ("S_fftip", "S_thtip")]
    return rot.T @ (0.5 * (tips[0] + tips[1]) - data.site_xpos[palm])


class CubeTwoFinger(CubeTask):
    """``dexenvs/CubeTwoFinger-v1``: turn a 4 cm cube resting on the table about the vertical
    axis with only the thumb and first finger.

    The hand (default mount ``fixed``, palm down above the table; also ``floating``) starts with
    the first finger and thumb open in a 9 cm pinch around the cube and the other three fingers
    curled into the palm, where they stay: only the first finger (3 actuators: FFJ3, FFJ2,
    FFJ1) and the thumb (5: THJ4..THJ0) are driven, plus the mount's 6 joints with
    ``mount="floating"``. The cube lies between the fingertips (+-5 mm, random yaw). The goal is
    the start yaw turned by a random angle in [45, 90] degrees. Episode: 100 steps (4 s).

    **Success**: yaw error < 0.1 rad, the cube within 3 cm (horizontally) of its start, no more
    than 1 cm higher than at the start, and touching the table. **Failed** (``info["failed"]``;
    the episode goes on): the cube ends up more than 10 cm from its start.

    **Task observation block** (26): cube minus pinch centre (3), cube orientation as two
    rotation-matrix columns (6), cube linear and angular velocity (6), sine and cosine of the
    yaw error (2), first-finger and thumb tips minus cube (6), cube minus start position (3).
    The env appends the desired goal (7): start position and goal quaternion.

    **Dense reward terms**: ``yaw`` = -1 x |yaw error| (rad); ``position`` = -10 x horizontal
    drift (m); ``tips`` = -2 x mean distance of the two tips to the cube centre (m);
    ``success`` = +5 on success. Goal variant: achieved goal = cube position + quaternion, desired
    goal = start position + goal quaternion; dense goal reward = -(|yaw error| + 10 x drift);
    sparse: 0 when the yaw, drift and height conditions hold, else -1.

    Metrics: ``yaw_error`` (rad), ``position_error`` (m, horizontal), ``table_contact``.

    **Known limitation of this version.** With the hand where it is, the two tips can touch
    opposite faces of the cube (tip sites 26 mm from its centre, within 3 mm) only for pinch
    lines in a 0.40 rad window (``python -m leaderboards.reach_two_finger``): the first finger's
    abduction runs out. A pinch-and-twist therefore turns the cube far less than the 45-90
    degrees asked, and strokes cannot be chained (that needs a quarter-turn window). Policies
    that succeed push with off-centre contacts instead: the sampling-planner expert
    (:mod:`dexenvs.experts.sampling`) 87 % on mujoco 4.1.0 (89 % on 4.0.1), PPO 28 %, a
    hand-written stroke script 12 %.
    The same study finds a 2.35 rad window with the cube 2 cm further toward the wrist and
    1.5 cm higher relative to the hand; a next version of the task could move the hand there.
    """

    half_size = 0.02
    default_mount = "fixed"
    allowed_mounts = ("fixed", "floating")
    settle_steps = 25
    active_actuators = ("A_FFJ3", "A_FFJ2", "A_FFJ1", "A_THJ4", "A_THJ3", "A_THJ2", "A_THJ1",
                        "A_THJ0")

    def palm_pose(self, mount: str) -> PalmPose:
        pose = PalmPose(pos=(0.0, 0.0, 0.0), normal=(0.0, 0.0, -1.0), fingers=(1.0, 0.0, 0.0))
        mid = pose.rotation() @ self._mid_in_mount_axes()
        centre = np.array([0.0, 0.0, TABLE_TOP + self.half_size])
        return PalmPose(pos=tuple(centre - mid), normal=pose.normal, fingers=pose.fingers)

    @staticmethod
    def _mid_in_mount_axes() -> np.ndarray:
        from dexenvs.scene.hand import palm_in_mount

        return palm_in_mount()[1] @ _pinch_midpoint()

    def build(self, spec: mujoco.MjSpec) -> None:
        add_cube(spec, self.half_size, pos=(0.0, 0.0, TABLE_TOP + self.half_size))
        add_contact_sensor(spec, "cube_table_contact", "cube_geom", "table_top")
        add_cube_goal(spec, self.half_size)

    def hand_home(self) -> dict[str, float]:
        return dict(_HOME)

    def bind(self, env: DexEnv) -> None:
        super().bind(env)
        self.goal_mocap = int(env.model.body_mocapid[env.model.body("cube_goal").id])
        self.pinch_sites = np.array([env.keypoint_sites["ff_tip"], env.keypoint_sites["th_tip"]])
        self.centre = np.array([0.0, 0.0, TABLE_TOP + self.half_size])

    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        xy = rng.uniform(-0.005, 0.005, size=2)
        pos = np.array([xy[0], xy[1], TABLE_TOP + self.cube_half() + 0.001])
        yaw = rng.uniform(-np.pi, np.pi)
        self.set_cube(env, pos, quat_from_axis_angle([0.0, 0.0, 1.0], yaw))
        self._turn = rng.uniform(*TURN_RANGE)

    def after_settle(self, env: DexEnv) -> None:
        self.start = self.cube_pos(env).copy()
        start_quat = self.cube_quat(env).copy()
        self.goal_yaw = wrap_angle(quat_yaw(start_quat) + self._turn)
        self.goal_quat = quat_from_axis_angle([0.0, 0.0, 1.0], self.goal_yaw)
        env.data.mocap_pos[self.goal_mocap] = self.start + np.array([0.0, -0.12, 0.0])
        env.data.mocap_quat[self.goal_mocap] = self.goal_quat

    def _yaw_error(self, quat) -> float:
        return wrap_angle(quat_yaw(quat) - self.goal_yaw)

    def observation(self, env: DexEnv) -> np.ndarray:
        cube = self.cube_pos(env)
        quat = self.cube_quat(env)
        err = self._yaw_error(quat)
        tips = env.data.site_xpos[self.pinch_sites] - cube
        return np.concatenate([cube - self.centre, quat_to_6d(quat), self.cube_vel(env),
                               [math.sin(err), math.cos(err)], tips.ravel(), cube - self.start])

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return np.concatenate([self.cube_pos(env), self.cube_quat(env)])

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return np.concatenate([self.start, self.goal_quat])

    @staticmethod
    def _goal_errors(achieved, desired):
        yaw = np.abs(wrap_angle(quat_yaw(achieved[..., 3:7]) - quat_yaw(desired[..., 3:7])))
        drift = np.linalg.norm(achieved[..., :2] - desired[..., :2], axis=-1)
        lifted = achieved[..., 2] - desired[..., 2] > LIFT_TOLERANCE
        return yaw, drift, lifted

    def goal_reward(self, achieved, desired, sparse):
        yaw, drift, lifted = self._goal_errors(achieved, desired)
        if sparse:
            ok = (yaw < YAW_THRESHOLD) & (drift < POS_THRESHOLD) & ~lifted
            return ok.astype(np.float64) - 1.0
        return -(yaw + 10.0 * drift)

    def evaluate(self, env: DexEnv) -> StepEval:
        cube = self.cube_pos(env)
        yaw = abs(self._yaw_error(self.cube_quat(env)))
        dx, dy, dz = (cube - self.start).tolist()
        drift = math.hypot(dx, dy)
        lifted = dz > LIFT_TOLERANCE
        touching = self.touching_table(env)
        success = yaw < YAW_THRESHOLD and drift < POS_THRESHOLD and not lifted and touching
        tips = env.data.site_xpos[self.pinch_sites] - cube
        tip_dist = 0.5 * float(np.sqrt((tips * tips).sum(axis=1)).sum())
        terms = {"yaw": -1.0 * yaw, "position": -10.0 * drift, "tips": -2.0 * tip_dist,
                 "success": 5.0 * success}
        far = math.sqrt(dx * dx + dy * dy + dz * dz) > 0.10
        return StepEval(success, far, terms, {"yaw_error": yaw, "position_error": drift,
                                              "table_contact": float(touching)})
