"""Experts for the threaded-lid tasks.

* BottleOpen (:class:`BottleScript`): roll the lid open with one hanging finger, grip it
  between the first and little fingers, lift it off, carry it beside the bottle and put it
  down on the table. 100/100 frozen seeds succeed, all safe.
* BottleCap (:class:`CapScript`): pinch the 3 cm cap between the first and ring fingertips and
  twist it in short strokes (the two tips move round it in opposite directions), let go and
  re-pinch, until the thread lets go; then pinch it across its diameter, lift it off and carry
  it aside. The lid's roll does not work on the cap: under MuJoCo's soft friction the
  fingertip slides over the 4 g cap, which turns only about 6 of the 9.4 rad the thread needs
  in the episode (see the README's BottleCap notes).
"""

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


def tip_offset(env, scratch: mujoco.MjData, joints: dict[str, float],
               tips: tuple[str, ...]) -> np.ndarray:
    """Mean offset of fingertips ``tips`` from the palm centre (world) with the hand joints at
    ``joints`` (names without ``rh_``), by forward kinematics from the env's current arm
    posture, computed in ``scratch`` (an ``MjData`` of the env's model)."""
    m, d = env.model, scratch
    d.qpos[:] = env.data.qpos
    js = dict(joints)
    for f in ("FF", "MF", "RF", "LF"):  # the coupled distal joint follows J1 (its tendon)
        js[f"{f}J0"] = max(0.0, 1.14 * js[f"{f}J1"] - 0.14)
    for j, v in js.items():
        d.qpos[m.jnt_qposadr[m.joint("rh_" + j).id]] = v
    mujoco.mj_kinematics(m, d)
    tip = np.mean([d.site_xpos[env.keypoint_sites[k]] for k in tips], axis=0)
    return tip - d.site_xpos[env.palm_site]


@dataclass(frozen=True)
class Params:
    """Per-task numbers."""

    omega: float  # rad/s, orbit rate of the hanging fingertip round the bottle axis
    depth: float  # m, the orbit this far inside the touching radius (the press)
    tip_dz: float  # m, fingertip site height from the lid centre while rolling
    margin: float  # rad, keep rolling this far past the release angle
    hang: float = 1.52  # rad, the hanging finger's FFJ2 (less the dip)
    t_in: float = 40.0  # steps: the fingertip is pressed in by then (see BottleScript.T_DOWN)
    #: the flexion dip and press easing (rad, m) round the commanded angle ``flex_phase``
    #: round the lid (see :meth:`BottleScript._window`)
    flex_dip: float = 0.35
    depth_dip: float = 0.003
    flex_phase: float = 4.4


PARAMS = {
    "BottleOpen": Params(omega=6.0, depth=0.006, tip_dz=-0.006, margin=0.3),
}


class BottleScript(Script):
    """BottleOpen's roll, grip and put-down. Phases:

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
    If the thread has not let go by :attr:`T_GIVE_UP`, the script goes on to the regrip as if
    it had.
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
        return tip_offset(self.env, self._scratch, joints, tips)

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
        if self.t_rel is not None and self.tau >= self.t_rel + self.T_STOP + self.T_OUT:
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


#: the cap pinch: first and ring fingers bent down (distal phalanges about vertical) either side
#: of the cap, the others straight (well above it)
PINCH = dict(HOME, FFJ2=1.0, FFJ1=0.3, RFJ2=1.0, RFJ1=0.3)


class CapScript(Script):
    """BottleCap: unscrew the cap by pinch-and-twist strokes, then lift it off. Phases:

    1. shape and down (script clock): the first and ring fingers bend down either side of the
       cap, spread apart (abduction), and the hand comes down until their tips are level with
       the cap's middle, one each side of it across the palm (y);
    2. twist (real time, whatever the speed factor): a cycle of :attr:`PERIOD` steps. The tips
       squeeze the cap (abduction targets past touching), then move round it in opposite
       directions, counter-clockwise seen from above: the first finger (+y side) flexes, so its
       tip goes towards the wrist (-x), and the ring finger (-y side) straightens. Each
       finger's middle joint moves with its knuckle (:attr:`K1`), so the tip pushes along the
       cap's rim: with the knuckle alone, the tip's force points down its soft distal joints
       and the cap hardly turns. Then the tips open, go back and squeeze again. Each stroke
       turns the cap about 0.6 rad; the cycle repeats until the thread has let go
       (measured: released and turned :attr:`MARGIN` past the release angle);
    3. lift: the tips open, come back to the middle of the stroke, squeeze the cap across its
       diameter, and the hand rises :attr:`LIFT` (the cap is off the thread after 1 cm), then
       moves :attr:`CARRY` along +y, so that if the cap slips out of the pinch it falls beside
       the bottle rather than back on its neck (it usually does slip out, and ends on the
       table).

    All joint targets are rate-limited (:attr:`JOINT_RATE`); the palm keeps its orientation.
    """

    orientation = True
    palm_cost = (5.0, 2.0)  # the palm holds still: the fingers do the work

    DZ = -0.003  # m: the tips this far below the cap's centre
    HIGH = 0.03  # m: the hand first goes this far above its pinch pose
    T_SHAPE, T_DOWN = 14.0, 8.0  # script steps: shape (from 0), down (after the shape)
    SPREAD = 0.25  # rad of abduction, each finger away from the cap, while coming down
    #: the stroke: knuckle flexion either side of PINCH (rad), and the middle joint's share
    STROKE, K1 = 0.2, 1.75
    #: the squeeze: abduction (rad) past the posture that just touches the cap, more at the
    #: stroke's ends (following the rim); abduction away from the cap between strokes
    SQUEEZE, CURVE, OPEN = 0.09, 0.1, 0.12
    #: control steps of one cycle: squeeze, twist, open, go back
    T_SQ, T_TW, T_REL, T_RET = 1.0, 8.0, 1.0, 3.0
    PERIOD = T_SQ + T_TW + T_REL + T_RET
    MARGIN = 0.1  # rad past the release angle before the lift
    #: control steps after the release: open, centre the stroke, close; then lift, carry
    G_OPEN, G_CENTRE, G_CLOSE = 1.0, 2.0, 2.0
    LIFT, T_LIFT = 0.04, 10.0  # m, steps
    CARRY, T_CARRY = 0.04, 10.0  # m along +y, steps
    JOINT_RATE = 3.0  # rad/s, the most any joint target moves while twisting and lifting
    SHAPE_RATE = 2.0  # rad/s, ... while shaping (at a speed factor > 1 the shape is faster)

    def start(self) -> None:
        task = self.task
        self.seat = task.seat.copy()
        self.quat0 = self.palm_quat()
        self.palm0 = self.palm()
        self._scratch = mujoco.MjData(self.env.model)
        off = tip_offset(self.env, self._scratch, PINCH, ("ff_tip", "rf_tip"))
        #: palm target of the pinch: the tips' midpoint at the cap's axis, DZ below its centre
        self.palm_pinch = self.seat + np.array([0.0, 0.0, self.DZ]) - off
        self.spread = dict(PINCH, FFJ3=self.SPREAD, RFJ3=-self.SPREAD)
        self.others = {j: v for j, v in HOME.items() if not j.startswith(("FF", "RF"))}
        self.q_prev = dict(HOME)
        self.k = 0  # control steps so far
        self.k_twist: int | None = None  # control step when the twist began
        self.k_rel: int | None = None  # ... and when the thread had let go (by MARGIN)
        self.u = self.s = 0.0  # the stroke (-1..1) and the squeeze (0..1) of the last step

    def plan(self, t: float) -> Plan:
        task, env = self.task, self.env
        k, self.k = self.k, self.k + 1
        t_down = self.T_SHAPE + self.T_DOWN
        if t < t_down and self.k_twist is None:
            s = ramp(t, 0.0, self.T_SHAPE)
            palm = lerp(self.palm0, self.palm_pinch + np.array([0.0, 0.0, self.HIGH]), s)
            palm[2] = lerp(palm[2], self.palm_pinch[2], ramp(t, self.T_SHAPE, t_down))
            joints = self._limited(synergy(HOME, self.spread, s), self.SHAPE_RATE)
            return Plan(self.carried(palm), self.quat0, joints)
        if self.k_twist is None:
            self.k_twist = k
        if self.k_rel is None and task.released(env) and (
                task.turn_angle(env) > task.release_angle + self.MARGIN):
            self.k_rel = k
        lift = carry = 0.0
        if self.k_rel is None:
            self.u, self.s = self._cycle((k - self.k_twist) % self.PERIOD)
            u, s = self.u, self.s
        else:
            g = k - self.k_rel
            closing = self.G_OPEN + self.G_CENTRE
            u = lerp(self.u, 0.0, ramp(g, 0.0, closing))
            s = lerp(self.s, 0.0, ramp(g, 0.0, self.G_OPEN))
            s = lerp(s, 1.0, ramp(g, closing, closing + self.G_CLOSE))
            g_up = closing + self.G_CLOSE + 1.0
            lift = self.LIFT * ramp(g, g_up, g_up + self.T_LIFT)
            carry = self.CARRY * ramp(g, g_up + self.T_LIFT, g_up + self.T_LIFT + self.T_CARRY)
        squeeze = lerp(-self.OPEN, self.SQUEEZE + self.CURVE * u * u, s)
        flex, mid = self.STROKE * u, self.K1 * self.STROKE * u
        joints = dict(self.others,
                      FFJ3=PINCH["FFJ3"] - squeeze, FFJ2=PINCH["FFJ2"] + flex,
                      FFJ1=PINCH["FFJ1"] + mid,
                      RFJ3=PINCH["RFJ3"] + squeeze, RFJ2=PINCH["RFJ2"] - flex,
                      RFJ1=PINCH["RFJ1"] - mid)
        palm = self.palm_pinch + np.array([0.0, carry, lift])
        return Plan(self.carried(palm), self.quat0, self._limited(joints))

    def _cycle(self, c: float) -> tuple[float, float]:
        """(stroke, squeeze) at step ``c`` of a twist cycle."""
        if c < self.T_SQ:
            return -1.0, ramp(c, 0.0, self.T_SQ)
        c -= self.T_SQ
        if c < self.T_TW:
            return lerp(-1.0, 1.0, ramp(c, 0.0, self.T_TW)).item(), 1.0
        c -= self.T_TW
        if c < self.T_REL:
            return 1.0, 1.0 - ramp(c, 0.0, self.T_REL)
        c -= self.T_REL
        return lerp(1.0, -1.0, ramp(c, 0.0, self.T_RET)).item(), 0.0

    def _limited(self, joints: dict[str, float], rate: float | None = None) -> dict[str, float]:
        """Rate-limit the joint targets (they bypass the IK's velocity limits) to ``rate``
        (rad/s; default :attr:`JOINT_RATE`)."""
        step = (self.JOINT_RATE if rate is None else rate) * self.env.control_dt
        for j, v in joints.items():
            prev = self.q_prev.get(j, v)
            joints[j] = self.q_prev[j] = prev + float(np.clip(v - prev, -step, step))
        return joints
