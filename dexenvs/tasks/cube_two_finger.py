"""CubeTwoFinger: turn a cube on the table about the vertical with thumb and first finger."""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.rotations import quat_from_axis_angle, quat_to_6d, quat_yaw, wrap_angle
from dexenvs.core.task import StepEval
from dexenvs.scene.hand import HAND_PREFIX, hand_spec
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
MAX_PINCH_GAP = 0.015  # m; the open home pinch leaves 3-18 mm, depending on the cube's yaw
_PINCH_JOINTS = ("FFJ3", "FFJ2", "FFJ1", "THJ4", "THJ3", "THJ2", "THJ1", "THJ0")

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


def _collision_geoms(model: mujoco.MjModel, body: str) -> list[int]:
    """The geoms of ``body`` that collide with anything."""
    b = model.body(body).id
    return [g for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b])
            if model.geom_contype[g] or model.geom_conaffinity[g]]


class CubeTwoFinger(CubeTask):
    """``dexenvs/CubeTwoFinger-v1``: turn a 4 cm cube resting on the table about the vertical
    axis with only the thumb and first finger.

    The hand (default mount ``fixed``, palm down above the table; also ``floating``) starts with
    the first finger and thumb open in a 9 cm pinch around the cube and the other three fingers
    curled into the palm, where they stay: only the first finger (3 actuators: FFJ3, FFJ2,
    FFJ1) and the thumb (5: THJ4..THJ0) are driven, plus the mount's 6 joints with
    ``mount="floating"``. The cube lies between the fingertips (+-5 mm, random yaw). The goal is
    the start yaw turned by a random angle in [45, 90] degrees. Episode: 100 steps (4 s).

    **Close start** (``task_kwargs={"pinch_gap": g}``, g in (0, 0.015] m; default ``None``): at
    reset the first finger and thumb close along the horizontal rays from the cube's centre
    through their home tips until each distal link is about ``g`` from the cube, on opposite
    sides (within 1 mm on most seeds; the settle may leave the first finger up to 2.5 mm
    further). The cube, its yaw and the goal are those of the open start with the same seed. The
    open home pinch leaves the links 3-18 mm from the cube, depending on the yaw. This is the
    condition under which the contact-proposal paper's differentiable-physics baseline
    succeeds ("if the fingers start close to the object on opposite sides").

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

    def __init__(self, pinch_gap: float | None = None) -> None:
        if pinch_gap is not None:
            if isinstance(pinch_gap, bool) or not isinstance(pinch_gap, int | float) \
                    or not math.isfinite(pinch_gap) or not 0.0 < pinch_gap <= MAX_PINCH_GAP:
                raise ValueError(f"pinch_gap must be None (the open home pinch) or a distance in "
                                 f"(0, {MAX_PINCH_GAP}] m, got {pinch_gap!r}")
            pinch_gap = float(pinch_gap)
        self.pinch_gap = pinch_gap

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
        if self.pinch_gap is not None:
            m = env.model
            joints = [m.joint(HAND_PREFIX + j) for j in _PINCH_JOINTS]
            self._pinch_qadr = np.array([int(j.qposadr[0]) for j in joints])
            self._pinch_dofadr = np.array([int(j.dofadr[0]) for j in joints])
            self._pinch_range = np.array([j.range for j in joints])
            self._pinch_act = np.array([m.actuator(HAND_PREFIX + "A_" + j).id
                                        for j in _PINCH_JOINTS])
            self._pinch_geoms = [_collision_geoms(m, HAND_PREFIX + b)
                                 for b in ("ffdistal", "thdistal")]
            # FFJ0 has no actuator: the tendon T_FFJ1c keeps a0 FFJ0 + a1 FFJ1 within a narrow
            # band (the distal coupling, a1 < 0), so FFJ0 follows FFJ1
            tendon = m.tendon(HAND_PREFIX + "T_FFJ1c").id  # its range is +-1 mm
            adr = int(m.tendon_adr[tendon])
            wraps = range(adr, adr + int(m.tendon_num[tendon]))
            coef = {m.joint(int(m.wrap_objid[k])).name: float(m.wrap_prm[k]) for k in wraps}
            j0 = m.joint(HAND_PREFIX + "FFJ0")
            self._ff_j0 = (int(j0.qposadr[0]), int(j0.dofadr[0]))
            self._ff_coupling = (coef[HAND_PREFIX + "FFJ0"], coef[HAND_PREFIX + "FFJ1"])
            self._ff_j1 = _PINCH_JOINTS.index("FFJ1")

    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        xy = rng.uniform(-0.005, 0.005, size=2)
        pos = np.array([xy[0], xy[1], TABLE_TOP + self.cube_half() + 0.001])
        yaw = rng.uniform(-np.pi, np.pi)
        self.set_cube(env, pos, quat_from_axis_angle([0.0, 0.0, 1.0], yaw))
        self._turn = rng.uniform(*TURN_RANGE)
        if self.pinch_gap is not None:
            self._close_pinch(env)

    def _close_pinch(self, env: DexEnv) -> None:
        """Close the first finger and thumb until each distal link is ``pinch_gap`` from the
        cube, on opposite sides: each fingertip moves along the horizontal ray from the cube's
        centre through where it is at home (damped least squares on the tip sites), and the
        ray distance is corrected by the measured link-cube gap. The position actuators are
        set to the new joint values so that the fingers stay there."""
        m, d = env.model, env.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)  # the Jacobians need the com-based dof axes
        centre = self.cube_pos(env).copy()
        rays = d.site_xpos[self.pinch_sites] - centre
        rays[:, 2] = 0.0
        rays_xy = rays[:, :2].copy()
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        gaps = np.array([self._pinch_distance(env, i) for i in range(2)])
        radius = np.linalg.norm(rays_xy, axis=1) - gaps + self.pinch_gap
        jac = np.zeros((3, m.nv))
        a0, a1 = self._ff_coupling
        for _ in range(4):  # outer: correct the ray distance by the measured gap
            target = centre + rays * radius[:, None]
            target[:, 2] = d.site_xpos[self.pinch_sites, 2]
            for _ in range(60):  # inner: damped least squares towards the two targets
                err = (target - d.site_xpos[self.pinch_sites]).ravel()
                if float(np.abs(err).max()) < 2e-4:
                    break
                rows = []
                for site in self.pinch_sites:
                    mujoco.mj_jacSite(m, d, jac, None, int(site))
                    cols = jac[:, self._pinch_dofadr].copy()
                    cols[:, self._ff_j1] += (-a1 / a0) * jac[:, self._ff_j0[1]]
                    rows.append(cols)
                J = np.vstack(rows)
                dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)
                q = d.qpos[self._pinch_qadr] + np.clip(dq, -0.1, 0.1)
                d.qpos[self._pinch_qadr] = np.clip(q, self._pinch_range[:, 0],
                                                   self._pinch_range[:, 1])
                # FFJ0 at the middle of its band: the tendon's length a0 FFJ0 + a1 FFJ1 = 0
                d.qpos[self._ff_j0[0]] = -a1 / a0 * d.qpos[self._pinch_qadr[self._ff_j1]]
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
            gaps = np.array([self._pinch_distance(env, i) for i in range(2)])
            if float(np.abs(gaps - self.pinch_gap).max()) < 5e-4:
                break
            radius += self.pinch_gap - gaps
        d.ctrl[self._pinch_act] = np.clip(d.qpos[self._pinch_qadr],
                                          m.actuator_ctrlrange[self._pinch_act, 0],
                                          m.actuator_ctrlrange[self._pinch_act, 1])

    def _pinch_distance(self, env: DexEnv, finger: int) -> float:
        """Smallest distance from the first finger's (0) or thumb's (1) distal link to the cube."""
        return min(mujoco.mj_geomDistance(env.model, env.data, g, self.cube_geom, 0.1, None)
                   for g in self._pinch_geoms[finger])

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
