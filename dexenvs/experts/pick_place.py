"""Expert for PickPlace: pinch the box across its width, carry it over the plate, put it down."""

from __future__ import annotations

import mujoco
import numpy as np

from dexenvs.control.robot import build_robot_model
from dexenvs.core.placement import solve_site_pose
from dexenvs.core.rotations import quat_from_axis_angle, quat_mul, quat_yaw
from dexenvs.experts.base import Plan, Script, lerp, ramp, rot_z, slerp

TIPS = ("ff_tip", "mf_tip", "rf_tip", "lf_tip", "th_tip")


class YawReach:
    """Which palm yaws the arm can hold at a palm position: the IK of the palm pose over the
    mount and wrist joints, inside their command ranges narrowed by ``margin`` (rad)."""

    ITERS = 150

    def __init__(self, env, margin: float, wrist: tuple[str, ...]) -> None:
        robot = build_robot_model(env)
        self.model = m = robot.model
        self.data = mujoco.MjData(m)
        self.site = m.site(env.model.site(env.palm_site).name).id
        n = len(env.mount_info.joints)
        names = [*robot.joints[:n], *(j for j in robot.joints[n:] if j.endswith(wrist))]
        jids = np.array([m.joint(j).id for j in names])
        self.qadr, self.dofadr = m.jnt_qposadr[jids], m.jnt_dofadr[jids]
        rng = m.jnt_range[jids]
        m.jnt_range[jids] = np.stack([rng[:, 0] + margin, rng[:, 1] - margin], axis=1)
        self.home = env.robot_home.copy()
        table = m.geom("table_top").id
        self.pairs = (table, {m.geom(g).id for g in robot.collision_geoms})
        self.q_home = np.clip(self.home[m.jnt_qposadr[jids]], m.jnt_range[jids, 0],
                              m.jnt_range[jids, 1])

    def feasible(self, pos: np.ndarray, quat: np.ndarray) -> bool:
        self.data.qpos[:] = self.home
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat)
        _, res = solve_site_pose(self.model, self.data, self.site, self.qadr, self.dofadr,
                                 np.asarray(pos, dtype=float), mat.reshape(3, 3), self.q_home,
                                 iters=self.ITERS)
        if res > 2e-3:
            return False
        # the posture's robot geoms clear of the table (as MuJoCo's contacts see it)
        mujoco.mj_collision(self.model, self.data)
        table, robot = self.pairs
        for g1, g2 in self.data.contact.geom[:self.data.ncon]:
            if (g1 == table and g2 in robot) or (g2 == table and g1 in robot):
                return False
        return True

    def interval(self, pos: np.ndarray, quat_of_yaw, limit: float = 1.6,
                 steps: int = 7) -> tuple[float, float]:
        """The yaws [lo, hi] around 0 at which the palm pose ``quat_of_yaw(yaw)`` is reachable
        at ``pos`` (bisection on each side; 0 is taken as reachable)."""
        out = []
        for sign in (-1.0, 1.0):
            ok, bad = 0.0, limit
            for _ in range(steps):
                mid = 0.5 * (ok + bad)
                if self.feasible(pos, quat_of_yaw(sign * mid)):
                    ok = mid
                else:
                    bad = mid
            out.append(sign * ok)
        return out[0], out[1]


def quat_mat(q: np.ndarray) -> np.ndarray:
    """The rotation matrix (3, 3) of a unit quaternion (w-x-y-z)."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, dtype=float))
    return mat.reshape(3, 3)


def grasp_yaw(axis: float, lo: float, hi: float) -> tuple[float, float]:
    """The hand yaw in [lo, hi] nearest to the direction ``axis`` or its opposite (a pinch
    along a box axis looks the same every half turn), and how far (rad) it is from it."""
    want = (axis + np.pi / 2) % np.pi - np.pi / 2  # in [-pi/2, pi/2)
    yaw = float(np.clip(want, lo, hi))
    return yaw, abs(want - yaw)


def reachable_grasp(script, centre: np.ndarray, long_yaw: float
                    ) -> tuple[float, float, tuple[float, float], np.ndarray]:
    """The palm yaw for a pinch across an object whose long axis has yaw ``long_yaw``: the
    reachable yaw (:class:`YawReach` at the palm's grasp position ``centre + PALM_CLOSED``, the
    palm tilted by ``TILT``) nearest the object's short axis. Returns the yaw, how far it misses
    the short axis, the reachable interval and the palm orientation at that yaw. ``script``
    supplies ``reach`` (built on first
    use), ``WRIST``, ``YAW_MARGIN``, ``TILT``, ``PALM_CLOSED`` and ``quat0``."""
    if script.reach is None:
        free = tuple(j for j in ("WRJ1", "WRJ0") if j not in script.WRIST)
        script.reach = YawReach(script.env, script.YAW_MARGIN, free)
    tilted = quat_mul(np.array(script.TILT) / np.linalg.norm(script.TILT), script.quat0)

    def quat_of(yaw: float) -> np.ndarray:
        return quat_mul(quat_from_axis_angle([0.0, 0.0, 1.0], yaw), tilted)

    lo, hi = script.reach.interval(centre + np.array(script.PALM_CLOSED), quat_of)
    yaw, miss = grasp_yaw(long_yaw + np.pi / 2, lo, hi)
    return yaw, miss, (lo, hi), quat_of(yaw)


class PinchScript(Script):
    """What the pinch-grasp scripts share: keypoint rows for a pinch in the grasp frame
    ``rot`` (palm ``PALM_OPEN`` -> ``PALM_CLOSED``, fingertips ``open`` -> ``closed``) and the
    finger-curl joint targets (``CURL`` x closure, plus the held ``WRIST`` joints)."""

    def _pinch_frame(self, h: float) -> None:
        """Open and closed fingertip offsets for a pinch across a width ``2 h`` (thumb on the
        near side), and the grasp frame ``rot`` at ``yaw``."""
        self.open, self.closed = {}, {}
        for k, (y, z) in self.SPREAD.items():
            side = -1.0 if k == "th_tip" else 1.0
            self.open[k] = np.array((side * (h + self.OPEN_GAP), y, z))
            self.closed[k] = np.array((side * (h - self.DEPTH), y, z))
        self.rot = rot_z(self.yaw)

    def _rows(self, base: np.ndarray, s_close: float, turn: np.ndarray | None = None
              ) -> np.ndarray:
        r = self.rot if turn is None else turn @ self.rot
        rows = [base + r @ lerp(self.PALM_OPEN, self.PALM_CLOSED, s_close)]
        for k in TIPS:
            rows.append(base + r @ lerp(self.open[k], self.closed[k], s_close))
        return np.array(rows)

    def _joints(self, s: float) -> dict[str, float]:
        out = {f"{f}J1": self.CURL * s for f in ("FF", "MF", "RF", "LF")}
        out.update(self.WRIST)
        return out


class PickPlaceScript(PinchScript):
    """PickPlace: a fingertip pinch across the box's 4 cm width, turned with the box's yaw.

    At reset the script finds the palm yaws the arm can hold above the box (:class:`YawReach`)
    and takes the one nearest the box's short axis (a box lying along the fingers is pinched
    at up to about 1 rad from square; the squeeze turns it part of the way). Phases (script
    time): the open hand turns to that yaw, pitches its fingers 0.4 rad down and goes above the
    box, then down beside its long faces (fingers on the far side, thumb on the near side); the
    fingertips close onto the box's mid-plane (the faces stop them; the remaining IK error is
    the squeeze) with the finger PIP/DIP joints curled in joint space; the hand lifts, carries
    the box over the plate centre (the palm target corrects for the box's offset in the hand,
    measured after the lift), lowers it onto the plate, opens and backs off upwards. During the
    carry the hand turns about the box by the least yaw/pitch that the arm can hold over the
    plate inside its command windows (:meth:`_place_turn`; the grasping yaw is often out of
    reach on the plate's side). The wrist's deviation (WRJ1) is free, which widens the yaws."""

    OPEN_GAP = 0.04  # open fingertips this far outside the box's faces
    DEPTH = 0.03  # closed fingertip targets this far inside the faces (the squeeze)
    PALM_OPEN = (-0.03, 0.0, 0.10)  # palm offsets from the box centre (grasp frame)
    PALM_CLOSED = (-0.065, 0.0, 0.085)
    CURL = 1.0  # PIP + DIP flexion of the closed fingers (rad, the FFJ1... actuators)
    #: fingertip offsets across the fingers (y) and up (z), grasp frame
    SPREAD = {"ff_tip": (0.02, 0.0), "mf_tip": (0.0, 0.0), "rf_tip": (-0.02, 0.0),
              "lf_tip": (-0.035, 0.01), "th_tip": (-0.012, 0.0)}
    HOVER = 0.06  # the open hand first goes this much higher, then down beside the faces
    T_OPEN, T_DOWN, T_CLOSE, T_HOLD, T_LIFT = 22.0, 32.0, 46.0, 50.0, 62.0
    T_CARRY, T_LOWER, T_RELEASE, T_BACK = 86.0, 98.0, 114.0, 122.0
    YAW_MARGIN = 0.1  # rad kept from the arm's command window when choosing the yaw
    WRIST: dict[str, float] = {}  # wrist joints held (the IK steers the arm around them)
    LIFT = 0.08  # box centre above its start height while carried
    PLACE_GAP = 0.004  # the box's bottom this far above the plate at the end of lowering
    TOUCH = 0.002  # the box counts as on the plate with its bottom this close to it
    TURN_MARGIN = 0.15  # rad kept from the command windows when choosing the placing turn
    TURN_YAWS = tuple(0.15 * np.arange(-8, 9))  # hand turns over the plate tried (rad) ...
    TURN_PITCHES = (0.0, 0.2, -0.2)  # ... least first
    orientation = True
    palm_cost = (0.2, 0.1)
    #: world-frame turn from the start palm orientation to the grasping one: fingers pitched
    #: 0.4 rad down
    TILT = (0.98007, 0.0, 0.19867, 0.0)

    def __init__(self, env, speed: float = 1.0) -> None:
        super().__init__(env, speed)
        self.reach: YawReach | None = None
        self.turn_reach: YawReach | None = None

    def start(self) -> None:
        d = self.env.data
        box = self.task.box
        self.box0 = box.pos(d).copy()
        half = self.task.box_half()
        self.kp0 = self.keypoints()
        self.quat0 = self.palm_quat()
        self.yaw, self.miss, self.yaw_range, self.quat = reachable_grasp(
            self, self.box0, float(quat_yaw(box.quat(d))))
        h = float(half[1])  # the box's half width, along the pinch
        self._pinch_frame(h)
        self.goal = self.task.plate_top + np.array([0.0, 0.0, float(half[2]) + self.PLACE_GAP])
        self.turn = self._place_turn()
        self.offset = None  # box centre minus the planned grasp base, measured after the lift
        self.half_z = float(half[2])
        self.touch_z = None  # the planned base height when the box first touched the plate

    def _place_turn(self) -> np.ndarray:
        """The turn (w-x-y-z) of the hand, about the box, from its grasping pose to its placing
        pose: the least yaw and pitch (the latter in the vertical plane through the arm's base
        and the plate) at which the arm holds the hand above the plate and at the placing height
        with its joints ``TURN_MARGIN`` inside their command windows (the wrist's flexion held
        at 0); no turn when none is found."""
        if self.turn_reach is None:
            self.turn_reach = YawReach(self.env, self.TURN_MARGIN, ("WRJ1",))
        base = self.env.data.xanchor[self.env.model.joint(self.env.mount_info.joints[0]).id]
        out = self.goal[:2] - base[:2]
        axis = np.array([-out[1], out[0], 0.0]) / np.linalg.norm(out)
        up = max(self.box0[2] + self.LIFT - self.goal[2], 0.04)
        turns = [(y, p) for y in self.TURN_YAWS for p in self.TURN_PITCHES]
        for yaw, pitch in sorted(turns, key=lambda yp: abs(yp[0]) + 2.0 * abs(yp[1])):
            q = quat_mul(quat_from_axis_angle([0.0, 0.0, 1.0], yaw),
                         quat_from_axis_angle(axis, pitch))
            quat = quat_mul(q, self.quat)
            palm = quat_mat(q) @ self.rot @ np.array(self.PALM_CLOSED)
            if all(self.turn_reach.feasible(self.goal + palm + np.array([0.0, 0.0, dz]), quat)
                   for dz in (0.0, up)):
                return q
        return np.array([1.0, 0.0, 0.0, 0.0])

    def plan(self, t: float) -> Plan:
        s_open = ramp(t, 0.0, self.T_OPEN)
        s_down = ramp(t, self.T_OPEN, self.T_DOWN)
        s_close = ramp(t, self.T_DOWN, self.T_CLOSE)
        s_lift = ramp(t, self.T_HOLD, self.T_LIFT)
        lifted = self.box0 + np.array([0.0, 0.0, self.LIFT])
        if t < self.T_LIFT:
            base = self.box0 + np.array([0.0, 0.0, self.LIFT * s_lift
                                         + self.HOVER * (1.0 - s_down)])
            targets = lerp(self.kp0, self._rows(base, s_close), s_open)
            return Plan(targets, slerp(self.quat0, self.quat, s_open), self._joints(s_close))
        if self.offset is None:
            self.offset = self.task.box.pos(self.env.data) - lifted
        s_carry = ramp(t, self.T_LIFT, self.T_CARRY)
        s_lower = ramp(t, self.T_CARRY, self.T_LOWER)
        s_release = ramp(t, self.T_LOWER, self.T_RELEASE)
        s_back = ramp(t, self.T_RELEASE, self.T_BACK)
        q_turn = slerp(np.array([1.0, 0.0, 0.0, 0.0]), self.turn, s_carry)
        turn = quat_mat(q_turn)
        lifted_box = lifted + self.offset
        above = self.goal + np.array([0.0, 0.0, max(lifted_box[2] - self.goal[2], 0.04)])
        box = lerp(lerp(lifted_box, above, s_carry), self.goal, s_lower)
        base = box - turn @ self.offset + np.array([0.0, 0.0, 0.06 * s_back])
        # A box that slipped down in the pinch reaches the plate before the lowering ends:
        # from then on the hand goes no lower (pressing on would squeeze the fingers round the
        # box and push the thumb past its stop)
        bottom = float(self.task.box.pos(self.env.data)[2]) - self.half_z
        if self.touch_z is None and bottom - float(self.task.plate_top[2]) < self.TOUCH:
            self.touch_z = float(base[2])
        if self.touch_z is not None:
            base[2] = max(float(base[2]), self.touch_z)
        return Plan(self._rows(base, 1.0 - s_release, turn), quat_mul(q_turn, self.quat),
                    self._joints(1.0 - s_release))
