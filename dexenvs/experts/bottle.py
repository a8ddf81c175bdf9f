"""Expert for the threaded-lid tasks (BottleCap, BottleOpen): roll the lid open with one
hanging finger, then (BottleOpen) grip it between the first and little fingers, lift it off,
carry it beside the bottle and put it down on the table.

BottleOpen: 100/100 frozen seeds succeed, all safe. BottleCap: 0/100 (99/100 safe). With the
cap's stiffer contact the roll does turn the 3 cm cap, but only about 6 rad in 250 steps (the
fingertip creeps on the 4 g cap and keeps losing contact: the arm lags the fast small orbit
and the cap pushes the compliant finger about), short of the 1.5 turns (3 pi) the thread
needs; on some seeds the cap also kicks the finger past its FFJ2 speed limit mid-roll. There
is no cap grip or lift yet: after the roll the script backs off and rises."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexenvs.experts.base import Plan, Script, lerp, ramp, synergy

#: the reset hand posture (the task's ``hand_home``)
HOME = {"FFJ3": 0.0, "FFJ2": 0.0, "FFJ1": 0.0, "MFJ3": 0.0, "MFJ2": 0.0, "MFJ1": 0.0,
        "RFJ3": 0.0, "RFJ2": 0.0, "RFJ1": 0.0, "LFJ4": 0.0, "LFJ3": 0.0, "LFJ2": 0.0,
        "LFJ1": 0.0, "THJ4": 0.4, "THJ3": 0.3, "THJ2": 0.0, "THJ1": 0.0, "THJ0": 0.0}
#: the rolling posture: the first finger hangs down (its MCP flexion ``FFJ2`` follows the
#: finger round the lid, see :meth:`BottleScript._hang`), the others stay straight
HANG = dict(HOME, FFJ2=1.52)  # FFJ2 replaced by Params.hang
#: the grip: first and little fingers bent down (distal phalanges about vertical) either side
#: of the lid, spread apart (open) or pressed together (closed) by their abduction
GRIP_OPEN = dict(HOME, FFJ2=0.8, FFJ1=0.35, FFJ3=0.3, LFJ2=0.8, LFJ1=0.35, LFJ3=-0.3)
GRIP_CLOSED = dict(GRIP_OPEN, FFJ3=-0.04, LFJ3=0.04)


@dataclass(frozen=True)
class Params:
    """Per-task numbers."""

    omega: float  # rad/s, orbit rate of the hanging fingertip round the bottle axis
    depth: float  # m, the orbit this far inside the touching radius (the press)
    tip_dz: float  # m, fingertip site height from the lid centre while rolling
    margin: float  # rad, keep rolling this far past the release angle
    place: bool  # take the lid off and put it down (BottleOpen)
    hang: float = 1.52  # rad, the hanging finger's FFJ2 (less the dip)
    t_in: float = 40.0  # steps: the fingertip is pressed in by then (see BottleScript.T_DOWN)
    #: the flexion dip and press easing (rad, m) round the commanded angle ``flex_phase``
    #: round the lid (see :meth:`BottleScript._window`)
    flex_dip: float = 0.35
    depth_dip: float = 0.003
    flex_phase: float = 4.4


PARAMS = {
    "BottleOpen": Params(omega=6.0, depth=0.006, tip_dz=-0.006, margin=0.3, place=True),
    "BottleCap": Params(omega=9.0, depth=0.006, tip_dz=-0.005, margin=0.3, place=False,
                        hang=1.25, t_in=48.0),
}


class BottleScript(Script):
    """Both threaded-lid tasks. Phases:

    1. shape: the first finger hangs down (joint targets), the hand moves so that its tip is
       beside the lid at lid height, just outside it;
    2. roll: the whole hand translates (palm orientation held) so that the fingertip circles
       the bottle axis counter-clockwise, pressed a few mm into the lid's side: the lid rolls
       round with it until the thread has let go (closed loop on the lid's measured turn and
       the thread state). Where the lid's push and its drag both drive the finger towards its
       flexion stop, the finger's flexion target dips and the press eases (a window in the
       orbit angle). The roll runs in real time whatever the speed factor: the finger's
       lag behind its targets, which the window allows for, is a matter of seconds;
    3. regrip (BottleOpen): the finger slows down and backs off; the hand rises, goes over the
       lid with the first and little fingers bent down (distal phalanges vertical) and spread,
       comes down so that their tips are either side of the lid, just below its middle, and
       closes them (abduction targets);
    4. hold (BottleOpen; on a clock at least as fast as real time, since the lid creeps down
       through the grip at about 1 cm/s): lift the lid 2.5 cm (it comes off the thread after
       1.2 cm), carry it to a point 11-15 cm from the axis on the thumb's side (the goal spot
       where the hand, with the lid at its little-finger side, clears the bottle) while
       lowering it; once the lid touches the table (measured), open the fingers and rise.

    All joint targets are rate-limited (1.6 rad/s): they bypass the IK's velocity limits.
    BottleCap: the cap turns too slowly for the thread to let go within the episode (see
    the module docstring), so for it the script rolls until :attr:`T_GIVE_UP`, then backs
    off and rises.
    """

    orientation = True
    palm_cost = (0.2, 0.1)

    RHO = 0.008  # fingertip radius (distal capsule plus a mm)
    T_SHAPE, T_DOWN = 22.0, 32.0  # and Params.t_in
    T_STOP, T_OUT, T_UP = 8.0, 6.0, 10.0  # after the release: slow down, back off, rise
    T_GIVE_UP = 250.0  # stop rolling at this time if the thread has not let go
    JOINT_RATE = 1.6  # rad/s, the most any joint target moves
    #: regrip, from the end of backing off: over the lid (rising), down, closed
    G_MOVE, G_DOWN, G_CLOSE = 24.0, 36.0, 44.0
    #: hold, from the grip (on a clock at least as fast as real time: the lid creeps down
    #: through the grip at about 1 cm/s): lift, carry out (from, to), lower (from, to)
    H_LIFT, H_CARRY, H_LOWER = 10.0, (6.0, 24.0), (16.0, 34.0)
    HOLD_RATE = (1.0, 1.4)
    P_OPEN, P_RISE = 8.0, 22.0  # from the lid touching the table: open, rise
    HOVER = 0.045  # tips this far above the lid centre over the lid before coming down
    GRIP_DZ = -0.008  # gripping tips this far below the lid centre
    LIFT = 0.025  # lift the lid this far off its seat before carrying it
    PLACE_RADIUS = (0.11, 0.15)  # put the lid down this far from the bottle axis ...
    PLACE_ANGLE = (1.15, 1.75)  # ... in this direction (rad from +x; the thumb's side)
    PLACE_DZ = 0.005  # lowered lid centre this far above its resting height
    RISE = 0.06  # the open hand rises this much at the end

    def start(self) -> None:
        task = self.task
        self.name = type(task).__name__
        self.p = PARAMS[self.name]
        self.seat = task.seat.copy()
        self.r = float(task.bottle.lid_radius)
        self.quat0 = self.palm_quat()
        self.palm0 = self.palm()
        self._scratch = mujoco.MjData(self.env.model)
        self.hang_off = [self._offset(dict(HANG, FFJ2=self.p.hang - d), ("ff_tip",))
                         for d in (0.0, self.p.flex_dip)]
        self.grip_off = self._offset(GRIP_OPEN, ("ff_tip", "lf_tip"))
        self.phi = 0.0
        self.started = False
        self.tau = 0.0  # the roll's clock
        self.t_roll = 0.0  # its value at the last roll step
        self.t_regrip: float | None = None  # script time when the regrip began
        self.q_prev = dict(HOME)  # the last joint targets
        self.h: float | None = None  # the hold clock (from the grip)
        self.g_prev = 0.0
        self.g_table: float | None = None  # regrip time when the lid touched the table
        self.h_table = 0.0
        self.t_rel: float | None = None  # when the thread let go (and the margin was turned)
        self.kp_out: np.ndarray | None = None  # keypoints when the finger has backed off
        self.lid0: np.ndarray | None = None  # lid centre then
        self.target = self._place_point()

    def _place_point(self) -> np.ndarray:
        """Where the lid centre goes down: towards the goal spot (BottleOpen), within the
        directions and distances where the hand, which holds the lid at the little-finger side
        of its footprint, clears the bottle."""
        b = self.task.bottle
        spot = getattr(self.task, "spot", None)
        gap = np.array([0.0, 1.0]) if spot is None else spot[:2] - self.seat[:2]
        angle = float(np.clip(np.arctan2(gap[1], gap[0]), *self.PLACE_ANGLE))
        radius = float(np.clip(np.hypot(*gap), *self.PLACE_RADIUS))
        rest = self.seat[2] - b.seat_height + 0.5 * b.lid_height
        return np.array([self.seat[0] + radius * np.cos(angle),
                         self.seat[1] + radius * np.sin(angle), rest + self.PLACE_DZ])

    def _offset(self, joints: dict[str, float], tips: tuple[str, ...]) -> np.ndarray:
        """Mean offset of ``tips`` from the palm centre (world) with the hand joints at
        ``joints``, by forward kinematics from the current arm posture."""
        env, m, d = self.env, self.env.model, self._scratch
        d.qpos[:] = env.data.qpos
        js = dict(joints)
        for f in ("FF", "MF", "RF", "LF"):  # the coupled distal joint follows J1 (its tendon)
            js[f"{f}J0"] = max(0.0, 1.14 * js[f"{f}J1"] - 0.14)
        for j, v in js.items():
            d.qpos[m.jnt_qposadr[m.joint("rh_" + j).id]] = v
        mujoco.mj_kinematics(m, d)
        tip = np.mean([d.site_xpos[env.keypoint_sites[k]] for k in tips], axis=0)
        return tip - d.site_xpos[env.palm_site]

    # ------------------------------------------------------------------ phases
    def plan(self, t: float) -> Plan:
        task, env = self.task, self.env
        if self.started:  # the roll's clock: control steps
            self.tau += 1.0
        self.started = True
        if self.t_rel is None and task.released(env) and (
                task.turn_angle(env) > task.release_angle + self.p.margin):
            self.t_rel = self.tau
        if self.t_rel is None and self.tau >= self.T_GIVE_UP:
            self.t_rel = self.tau
        if (self.t_rel is not None and self.p.place
                and self.tau >= self.t_rel + self.T_STOP + self.T_OUT):
            if self.t_regrip is None:
                self.t_regrip = t
            plan = self._regrip(t - self.t_regrip)
        else:
            plan = self._roll(self.tau)
        return self._limited(plan)

    def _limited(self, plan: Plan) -> Plan:
        """Rate-limit the joint targets (they bypass the IK's velocity limits)."""
        step = self.JOINT_RATE * self.env.control_dt
        for j, v in plan.joints.items():
            prev = self.q_prev[j]
            plan.joints[j] = self.q_prev[j] = prev + float(np.clip(v - prev, -step, step))
        return plan

    def _window(self) -> float:
        """0..1, peaking where the finger's commanded angle round the lid is
        ``Params.flex_phase`` (ahead of the place where the lid's push and drag both drive the
        finger towards its flexion stop, by the finger's lag)."""
        return float((0.5 * (1.0 + np.cos(self.phi - self.p.flex_phase))) ** 2)

    def _hang(self) -> tuple[dict[str, float], np.ndarray]:
        """The rolling posture and its fingertip offset at the finger's angle round the lid:
        less flexion where the lid pushes the finger towards its flexion stop."""
        c = self._window()
        flex = self.p.hang - self.p.flex_dip * c
        return dict(HANG, FFJ2=flex), lerp(self.hang_off[0], self.hang_off[1], c)

    def _roll(self, t: float) -> Plan:
        p, lid = self.p, self.task.bottle
        s_shape = ramp(t, 0.0, self.T_SHAPE)
        s_down = ramp(t, self.T_SHAPE, self.T_DOWN)
        s_in = ramp(t, self.T_DOWN, p.t_in)
        w = p.omega * ramp(t, self.T_DOWN, p.t_in + 5)
        s_out = s_up = 0.0
        if self.t_rel is not None:
            w *= 1.0 - ramp(t, self.t_rel, self.t_rel + self.T_STOP)
            t_out = self.t_rel + self.T_STOP
            s_out = ramp(t, t_out, t_out + self.T_OUT)
            s_up = ramp(t, t_out + self.T_OUT, t_out + self.T_OUT + self.T_UP)
        self.phi += w * (t - self.t_roll) * self.env.control_dt
        self.t_roll = t
        hang, off = self._hang()
        r_touch = self.r + self.RHO
        depth = p.depth - p.depth_dip * self._window()
        radius = lerp(r_touch + 0.012, r_touch - depth, s_in - s_out)
        dz = lerp(0.5 * lid.lid_height + 0.03, p.tip_dz, s_down - s_up)
        tip = self.seat + np.array([radius * np.cos(self.phi), radius * np.sin(self.phi), dz])
        palm_t = lerp(self.palm0, tip - off, s_shape)
        return Plan(self.carried(palm_t), self.quat0, synergy(HOME, hang, s_shape))

    def _regrip(self, g: float) -> Plan:
        """Over the lid, grip it, lift, carry, put down (``g``: script time since the finger
        backed off)."""
        task, env = self.task, self.env
        if self.kp_out is None:
            self.kp_out = self.keypoints()
            self.lid0 = task.lid_pos(env).copy()
        if g >= self.G_CLOSE:
            if self.h is None:
                self.h, self.g_prev = 0.0, g
            self.h += float(np.clip(g - self.g_prev, *self.HOLD_RATE))
            self.g_prev = g
        h = -1.0 if self.h is None else self.h
        if self.g_table is None and h > 0.0 and task.free(env) and task.lid_on_table(env):
            self.g_table, self.h_table = g, h
        hang, _ = self._hang()
        lid0 = self.lid0
        s_move = ramp(g, 0.0, self.G_MOVE)
        s_rise = ramp(g, 0.0, 0.5 * self.G_MOVE)
        s_down = ramp(g, self.G_MOVE, self.G_DOWN)
        s_close = ramp(g, self.G_DOWN, self.G_CLOSE)
        if self.g_table is not None:  # the lid is down: stop there, open, rise
            h = self.h_table
        s_lift = ramp(h, 0.0, self.H_LIFT)
        s_carry = ramp(h, *self.H_CARRY)
        s_lower = ramp(h, *self.H_LOWER)
        s_open = s_up = 0.0
        if self.g_table is not None:
            s_open = ramp(g, self.g_table, self.g_table + self.P_OPEN)
            s_up = ramp(g, self.g_table + 0.5 * self.P_OPEN, self.g_table + self.P_RISE)
        # where the tips' midpoint goes
        mid = lid0 + np.array([0.0, 0.0, self.GRIP_DZ + self.HOVER * (1.0 - s_down)])
        lift = self.seat[2] + self.LIFT + self.GRIP_DZ
        mid[2] = lerp(mid[2], lift, s_lift)
        mid[:2] = lerp(mid[:2], self.target[:2], s_carry)
        mid[2] = lerp(mid[2], self.target[2] + self.GRIP_DZ, s_lower) + self.RISE * s_up
        palm_t = mid - self.grip_off
        # from the backed-off hand: first straight up, then over
        palm_out = self.kp_out[0]
        rise = palm_out + np.array([0.0, 0.0, max(0.0, palm_t[2] - palm_out[2]) * s_rise])
        palm_t = lerp(rise, palm_t, s_move)
        joints = synergy(hang, GRIP_OPEN, s_move)
        joints = synergy(joints, GRIP_CLOSED, s_close - s_open)
        return Plan(self.carried(palm_t), self.quat0, joints)
