"""Expert for CubeGrasp: a fingertip pinch, then lift. (CubeTwoFinger and the in-hand
reorientation family are planned by sampling: :mod:`dexenvs.experts.sampling`.)"""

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
