"""Experts for the cube tasks: grasp-and-lift, two-finger pinch, in-hand reorientation."""

from __future__ import annotations

import numpy as np

from dexenvs.core.rotations import quat_from_axis_angle, quat_mul, quat_yaw
from dexenvs.experts.base import Plan, Script, lerp, ramp, rot_z, slerp


def face_yaw(quat: np.ndarray) -> float:
    """The cube's yaw folded into [-pi/4, pi/4] (a cube looks the same every quarter turn)."""
    yaw = float(quat_yaw(quat))
    return (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4


def _fingers(j2: float, j1: float) -> dict[str, float]:
    out = {}
    for f in ("FF", "MF", "RF", "LF"):
        out.update({f"{f}J2": j2, f"{f}J1": j1})
    return out


class GraspScript(Script):
    """CubeGrasp: a fingertip pinch. The fingertips go to open positions beside two opposite
    faces of the cube (fingers on the far side, thumb on the near side), close onto the cube
    centre (the faces stop them; the remaining IK error is the squeeze), lift 12 cm and hold.
    The fingertip targets lead the IK; the palm target and orientation weigh little and only
    keep the hand's roll and pitch where the thumb can oppose the fingers."""

    REACH = 0.063  # open fingertips this far from the cube centre (x, in the cube's frame)
    SQUEEZE = -0.007  # closed fingertip targets this far past the centre (< 0: short of it)
    #: fingertip y (across the fingers) and z offsets from the cube centre
    SPREAD = {"ff_tip": (0.02, 0.0), "mf_tip": (0.0, 0.0), "rf_tip": (-0.02, 0.0),
              "lf_tip": (-0.035, 0.01), "th_tip": (0.0, 0.0)}
    HOVER = 0.05  # the open fingertips first go this much higher, then down beside the faces
    PALM_OPEN = (-0.03, 0.0, 0.10)
    PALM_CLOSED = (-0.067, 0.0, 0.072)
    T_OPEN, T_DOWN, T_CLOSE, T_HOLD, T_LIFT, LIFT = 20.0, 32.0, 46.0, 57.0, 80.0, 0.14
    align = False
    orientation = True
    palm_cost = (0.2, 0.1)
    #: world-frame turn from the start palm orientation to the grasping one (rolled ~0.3 rad
    #: about the fingers, pitched ~0.17 rad down)
    TILT = (0.9813, -0.1604, 0.075, 0.0759)

    def start(self) -> None:
        self.open, self.closed = {}, {}
        for k, (y, z) in self.SPREAD.items():
            side = -1.0 if k == "th_tip" else 1.0
            self.open[k] = (side * self.REACH, y, z)
            self.closed[k] = (-side * self.SQUEEZE, y, z)
        self.cube0 = self.task.cube_pos(self.env).copy()
        yaw = face_yaw(self.task.cube_quat(self.env)) if self.align else 0.0
        self.rot = rot_z(yaw)
        self.kp0 = self.keypoints()
        self.quat0 = self.palm_quat()
        self.quat = quat_mul(quat_from_axis_angle([0.0, 0.0, 1.0], yaw),
                             quat_mul(np.array(self.TILT) / np.linalg.norm(self.TILT),
                                      self.quat0))

    def plan(self, t: float) -> Plan:
        r = self.rot
        s_open = ramp(t, 0.0, self.T_OPEN)
        s_down = ramp(t, self.T_OPEN, self.T_DOWN)
        s_close = ramp(t, self.T_DOWN, self.T_CLOSE)
        s_lift = ramp(t, self.T_HOLD, self.T_LIFT)
        base = self.cube0 + np.array([0.0, 0.0, self.LIFT * s_lift
                                      + self.HOVER * (1.0 - s_down)])
        rows = [base + r @ lerp(self.PALM_OPEN, self.PALM_CLOSED, s_close)]
        for k in ("ff_tip", "mf_tip", "rf_tip", "lf_tip", "th_tip"):
            rows.append(base + r @ lerp(self.open[k], self.closed[k], s_close))
        targets = lerp(self.kp0, np.array(rows), s_open)
        return Plan(targets, slerp(self.quat0, self.quat, s_open))


class TwoFingerScript(Script):
    """CubeTwoFinger: turn the cube about the vertical with first finger and thumb, in strokes.

    A stroke pinches two opposite faces off-centre (the fingertips sit :attr:`LEVER` to
    either side of the face centres, so the normal forces make a couple about the vertical)
    and turns both fingertip targets about the cube's vertical axis; the cube turns with them.
    The stroke ends when the yaw is within :attr:`DONE` of the goal, when the pinch reaches the
    end of the fingers' range (:attr:`RANGE`, about the home pinch direction), or when the
    fingertips lag their targets; then the fingertips open, swing back round the cube to the
    face pair nearest the start of the range, and close again. Once the yaw is within
    :attr:`DONE` the fingertips open and stay clear, leaving the cube on the table. Closed loop
    on the measured cube yaw."""

    RADIUS = 0.021  # closed targets this far from the centre along the face normal (m): the
    # fingertip sites sit ~8.5 mm behind the pad surface, so ~4 mm into the face
    #: ...and this far along the face, opposite ways (the normal forces make a couple); each
    #: stroke picks the lever that puts the fingertip line nearest the start of the range
    LEVERS = (0.006, 0.009, 0.012, 0.015)
    OPEN = 0.045  # open targets this far from the centre
    Z = -0.004  # targets this far below the cube centre (keeps the pinch from lifting it)
    RANGE = (-0.6, 0.5)  # rad about the home direction the fingertip line can turn through
    REACH_BELOW = 0.35  # a stroke may start this far below the range (the tips catch up)
    DONE = 0.04  # rad of yaw error at which the turning stops
    LEAD = 2.0  # the fingers' commands lead the IK step this much while turning
    LAG = 0.3  # rad the pinch may lag its target before the stroke ends
    T_CLOSE, TURN_RATE, T_OPEN, SWING_RATE = 6.0, 0.08, 4.0, 0.2  # steps; rad per step

    def start(self) -> None:
        kp = self.keypoints()
        axis = kp[1] - kp[5]
        self.pinch_dir = float(np.arctan2(axis[1], axis[0]))  # home direction, thumb -> finger
        self.kp0 = kp
        self.angle = self.pinch_dir
        self.centre = self.task.cube_pos(self.env).copy()
        self.done = False
        self.r = self.OPEN
        self.grip = 0.0
        self.lever = self.LEVERS[0]
        self._swing_to_next(0.0)

    def _yaw_error(self) -> float:
        from dexenvs.core.rotations import wrap_angle

        return float(wrap_angle(self.task.goal_yaw - quat_yaw(self.task.cube_quat(self.env))))

    def _pinch_angle(self) -> float:
        kp = self.keypoints()
        d = kp[1] - kp[5]
        return float(np.arctan2(d[1], d[0]))

    def _swing_to_next(self, t: float) -> None:
        """Open, then swing round to the face pair (and lever) whose fingertip line starts
        nearest the low end of the range, leaving the longest stroke."""
        yaw = float(quat_yaw(self.task.cube_quat(self.env)))
        low, high = self.pinch_dir + self.RANGE[0], self.pinch_dir + self.RANGE[1]
        best = None
        for k in range(-4, 5):
            f = yaw + k * np.pi / 2
            for lever in self.LEVERS:
                line = f + float(np.arctan2(lever, self.RADIUS))
                if line < low - self.REACH_BELOW:
                    continue
                room = high - max(line, low)  # below the range the tips start late
                room -= 0.5 * max(low - line, 0.0)
                if best is None or room > best[0]:
                    best = (room, f, lever)
        self.next_angle, self.lever = best[1], best[2]
        self.swing_from = self.angle
        self.r_from = self.r
        self.grip_from = self.grip
        self.phase, self.t0 = "swing", t

    def _skew(self) -> float:
        """Angle between the fingertip line and the face normal (from the lever)."""
        return float(np.arctan2(self.lever, self.RADIUS))

    def _tips(self, angle: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
        n = np.array([np.cos(angle), np.sin(angle), 0.0])
        tau = np.array([-n[1], n[0], 0.0])
        c = self.centre + np.array([0.0, 0.0, self.Z])
        off = radius * n + self.lever * tau
        return c + off, c - off

    def plan(self, t: float) -> Plan:
        err = self._yaw_error()
        r = self.OPEN
        if self.phase == "swing":  # open radius, arc from the last angle to the next face
            s = ramp(t, self.t0, self.t0 + max(
                self.T_OPEN, abs(self.next_angle - self.swing_from) / self.SWING_RATE))
            self.angle = self.swing_from + (self.next_angle - self.swing_from) * s
            if s >= 1.0 and not self.done:
                self.centre = self.task.cube_pos(self.env).copy()
                self.phase, self.t0 = "close", t
        elif self.phase == "close":
            s = ramp(t, self.t0, self.t0 + self.T_CLOSE)
            r = self.OPEN + (self.RADIUS - self.OPEN) * s
            if s >= 1.0:
                self.phase, self.t_last = "turn", t
        elif self.phase == "turn":
            r = self.RADIUS
            step = (t - self.t_last) * self.TURN_RATE
            self.t_last = t
            self.angle += float(np.clip(err, -step, step))
            lag = abs(float(np.angle(np.exp(1j * (self.angle + self._skew()
                                                  - self._pinch_angle())))))
            if abs(err) < self.DONE:
                self.done = True
                self.next_angle = self.angle
                self.swing_from, self.r_from, self.grip_from = self.angle, self.r, self.grip
                self.phase, self.t0 = "swing", t
            elif self.angle + self._skew() > self.pinch_dir + self.RANGE[1] or lag > self.LAG:
                self._swing_to_next(t)
        if self.phase == "swing":  # open first (from the radius the swing started at)
            r = self.r_from + (self.OPEN - self.r_from) * ramp(t, self.t0, self.t0 + self.T_OPEN)
        self.r = r
        ff, th = self._tips(self.angle, r)
        targets = self.kp0.copy()
        targets[1], targets[5] = ff, th
        # the lead eases in while closing and out while opening (no jolts)
        if self.phase == "swing":
            grip = 1.0 - ramp(t, self.t0, self.t0 + self.T_OPEN)
            grip *= self.grip_from
        elif self.phase == "close":
            grip = ramp(t, self.t0, self.t0 + self.T_CLOSE)
        else:
            grip = 1.0
        self.grip = grip
        return Plan(targets, lead=1.0 + (self.LEAD - 1.0) * grip)
