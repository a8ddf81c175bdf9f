"""Expert for WheelTurn: a two-finger paddle hooked behind a spoke drags the wheel round."""

from __future__ import annotations

import numpy as np

from dexenvs.core.rotations import quat_from_axis_angle, quat_mul, wrap_angle
from dexenvs.experts.base import KEYPOINTS, Plan, Script, lerp, ramp, rot_z


class WheelScript(Script):
    """WheelTurn: the first and middle fingers, bent down through the wheel plane side by
    side (a paddle, pads towards the palm), sit just clockwise of a spoke and drag it round;
    ring and little finger stay straight above the wheel, the thumb keeps its start pose.

    The paddle's centre moves on a circle of radius ``RHO`` about the wheel axis at the contact
    angle ``theta`` while the hand translates with it. Ideally the hand yaw is
    ``psi = theta - 90 deg`` (paddle along the spoke, the pads push it), but the arm's command
    ranges leave little yaw: ``psi`` follows ``FOLLOW`` of the sweep, smoothly clipped to
    ``YAW``; elsewhere the leading finger pushes the spoke with its side (``SPREAD`` preloads
    the paddle's spread against that). The spoke to drag is the one whose sweep is centred
    nearest ``CENTRE``. Fingertips lead the IK; the palm target and orientation weigh less.

    Phases (script time): *pre* (0-``T_PRE``) the paddle fingers bend (in joint space) while
    the tips go to ``HOVER`` above a start point ``GAP_OPEN`` behind the spoke and the hand
    yaws; *down* (``T_PRE``-``T_DOWN``, started once the tips are within ``READY`` of their
    hover targets, at most ``WAIT`` late) the tips descend through the wheel plane to
    ``TIP_Z``; *turn* (-``T_TURN``) ``theta`` sweeps ``TURN`` counter-clockwise while the
    paddle closes onto the spoke (``GAP_PULL``, which itself advances the wheel ~24 deg);
    *hold*: the hand stays on the spoke, and while the measured wheel angle is short of the
    target plus ``MARGIN`` ``theta`` creeps on (closed loop, at most ``EXTRA``).
    """

    orientation = True
    palm_cost = (0.3, 0.5)
    T_PRE, T_DOWN, T_TURN = 28.0, 40.0, 92.0
    TURN = np.radians(84.0)  # contact-angle sweep after the paddle is placed
    MARGIN = np.radians(6.0)  # the closed-loop creep stops this far past the target
    CREEP = np.radians(1.0)  # contact angle added per script step while short of the target
    EXTRA = np.radians(45.0)  # ... at most this much in all
    #: the contact angle the sweep's middle aims at (the spoke is picked for it): the palm is
    #: then on the -x side of the paddle where the arm has room
    CENTRE = np.radians(80.0)
    #: hand yaw limits: the arm (wrist_2's command range) and WRJ1 allow little more
    YAW = (np.radians(-20.0), np.radians(10.0))
    SOFT = np.radians(12.0)  # width of the yaw limit's smoothing
    FOLLOW = 0.3  # share of the contact angle's sweep the hand yaw follows
    RHO = 0.059  # paddle centre's distance from the axis
    HALF = 0.011  # ff and mf tips this far either side of the paddle centre
    HOVER = 0.055  # paddle height above the wheel plane before the descent
    READY = 0.012  # the descent waits until the paddle tips are this near their hover targets
    WAIT = 12.0  # ... or this long
    TIP_Z = -0.025  # paddle tip height while hooked (wheel plane = 0)
    GAP_OPEN, GAP_PULL = 0.025, 0.0  # paddle centre behind the spoke centre line (m)
    #: the palm relative to the paddle centre (hand frame: x along the fingers, z up)
    PALM = (-0.06, -0.011, 0.08)
    #: the paddle fingers' shape, set in joint space while the hand moves over (the IK alone
    #: bends the weak fingers slowly), handed to the IK from the descent on
    SHAPE = {"FFJ2": 1.25, "FFJ1": 0.3, "MFJ2": 1.25, "MFJ1": 0.3}
    #: fixed joint targets: the idle fingers straight (above the wheel)
    FIXED = {"RFJ2": 0.0, "RFJ1": 0.0, "LFJ2": 0.0, "LFJ1": 0.0}
    #: the paddle fingers' spread (FFJ3 = MFJ3) is ``SPREAD cos(contact angle in the hand
    #: frame)``: a preload against the sideways push the leading finger gets when the spoke
    #: lies along the fingers (it would shove a finger at 0 spread past its joint limit)
    SPREAD = 0.2

    def start(self) -> None:
        self.c = self.task.centre.copy()
        self.kp0 = self.keypoints()
        self.quat0 = self.palm_quat()
        self.thumb = self.kp0[5] - self.kp0[0]  # the thumb keeps its start offset (hand frame)
        yaw = self._wheel_yaw()
        eps = self.GAP_OPEN / self.RHO
        mid = self.CENTRE - 0.5 * self.TURN + eps  # spoke heading that centres the sweep
        offs = [wrap_angle(yaw + 2.0 * np.pi * k / 3 - mid) for k in range(3)]
        self.theta0 = mid + min(offs, key=abs) - eps  # paddle start, behind that spoke
        self.extra = 0.0  # closed-loop addition to the sweep
        self.t_last = 0.0
        self.t0: float | None = None  # delay of the descent (waiting for the hover pose)
        self.last = self.kp0

    def _wheel_yaw(self) -> float:
        xmat = self.env.data.xmat[self.task.wheel_body].reshape(3, 3)
        return float(np.arctan2(xmat[1, 0], xmat[0, 0]))

    def _psi(self, theta: float) -> float:
        """Hand yaw for contact angle ``theta``: ``theta - 90 deg`` (the paddle along the
        spoke), of whose change over the sweep only ``FOLLOW`` is followed, smoothly clipped to
        ``YAW`` (a kink would jolt the arm)."""
        mid = self.theta0 + 0.5 * self.TURN - 0.5 * np.pi
        x = self.FOLLOW * (theta - 0.5 * np.pi) + (1.0 - self.FOLLOW) * mid
        (lo, hi), w = self.YAW, self.SOFT
        return float(x - w * np.logaddexp(0.0, (x - hi) / w)
                     + w * np.logaddexp(0.0, (lo - x) / w))

    def _targets(self, theta: float, gap: float, z: float) -> tuple[np.ndarray, float]:
        """Keypoint targets (6, 3) with the paddle at contact angle ``theta`` ``gap`` behind
        the spoke at height ``z``; and the hand yaw."""
        phi = theta + (self.GAP_OPEN - gap) / self.RHO
        psi = self._psi(theta)
        r = rot_z(psi)
        centre = self.c + np.array([self.RHO * np.cos(phi), self.RHO * np.sin(phi), z])
        palm = centre + r @ np.array(self.PALM)
        rows = {"palm": palm, "ff_tip": centre + r @ np.array([0.0, self.HALF, 0.0]),
                "mf_tip": centre + r @ np.array([0.0, -self.HALF, 0.0]),
                "th_tip": palm + r @ self.thumb}
        kp = self.keypoints()
        for i in (3, 4):  # the idle fingers' tips just ride along with the palm
            rows[KEYPOINTS[i]] = palm + kp[i] - kp[0]
        return np.stack([rows[k] for k in KEYPOINTS]), psi

    def plan(self, t: float) -> Plan:
        s_pre = ramp(t, 0.0, self.T_PRE)
        dt, self.t_last = t - self.t_last, t
        if self.t0 is None and t >= self.T_PRE:
            tips = self.keypoints()[1:3]
            if (np.linalg.norm(tips - self.last[1:3], axis=1).max() < self.READY
                    or t >= self.T_PRE + self.WAIT):
                self.t0 = t - self.T_PRE  # the descent starts now
        t = min(t, self.T_PRE) if self.t0 is None else t - self.t0
        s_down = ramp(t, self.T_PRE, self.T_DOWN)
        s_turn = ramp(t, self.T_DOWN, self.T_TURN)
        s_pull = ramp(t, self.T_DOWN, self.T_DOWN + 15.0)
        if t > self.T_TURN and self.task.angle(self.env) < self.task.target + self.MARGIN:
            self.extra = min(self.extra + self.CREEP * dt, self.EXTRA)
        theta = self.theta0 + self.TURN * s_turn + self.extra
        z = self.TIP_Z + self.HOVER * (1.0 - s_down)
        gap = self.GAP_OPEN + (self.GAP_PULL - self.GAP_OPEN) * s_pull
        targets, psi = self._targets(theta, gap, z)
        self.last = targets
        if s_pre < 1.0:
            targets = lerp(self.kp0, targets, s_pre)
            psi *= s_pre
        quat = quat_mul(quat_from_axis_angle([0.0, 0.0, 1.0], psi), self.quat0)
        joints = dict(self.FIXED)
        # spread preload against the sideways push when the spoke lies along the fingers
        spread = self.SPREAD * np.cos(theta - psi) * s_pre
        joints.update({"FFJ3": spread, "MFJ3": spread})
        if s_pre < 1.0:
            joints.update({j: q * s_pre for j, q in self.SHAPE.items()})
        return Plan(targets, quat, joints)
