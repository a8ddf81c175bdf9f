"""Expert for Wipe: pinch the brush's handle, put the brush on the tile, scrub the dirt off."""

from __future__ import annotations

import numpy as np

from dexenvs.core.rotations import quat_yaw
from dexenvs.experts.base import Plan, lerp, ramp, slerp
from dexenvs.experts.pick_place import PinchScript, YawReach, reachable_grasp


class WipeScript(PinchScript):
    """Wipe: a fingertip pinch across the brush's handle bar, then a scrubbing path over the
    tile that passes the brush's bristle head over the dirty markers.

    Phases (script time): the open hand turns to the reachable yaw nearest square to the handle
    (:class:`~dexenvs.experts.pick_place.YawReach`), pitches its fingers down and goes above
    the handle, then down beside it; the fingertips close onto the handle's mid-plane (the
    remaining IK error is the squeeze; the thumb opposes the ring finger) with the
    finger PIP/DIP joints curled in joint space, and the hand's commands lead the IK step by
    ``LEAD`` (eased in while closing, then held) so that the weak finger servos squeeze harder;
    the hand lifts the brush, carries it over the first point of the scrubbing path and lowers
    the bristles onto the tile (the palm target corrects for the brush's offset in the hand,
    measured after the lift; the bristles' target is ``PRESS`` below the tile top). The path is
    a boustrophedon over the markers: strokes along world x at rows of y spaced by ``ROW``
    (the bristle head's swath across its long axis, which lies near world y), trimmed to the
    span of the markers in that band; afterwards the brush goes back up and is held.

    Known weakness: the grip is still a fingertip pinch; in rare resets the brush slips in the
    hand during the strokes and some markers are missed."""

    GRIP_GEOM = "brush_handle"  # the part pinched across its width
    OPEN_GAP = 0.035  # open fingertips this far outside the handle's faces
    DEPTH = 0.02  # closed fingertip targets this far inside the faces (the squeeze)
    PALM_OPEN = (-0.03, 0.0, 0.10)  # palm offsets from the handle centre (grasp frame)
    PALM_CLOSED = (-0.065, 0.0, 0.07)
    CURL = 1.0
    SPREAD = {"ff_tip": (0.025, -0.01), "mf_tip": (0.005, -0.01), "rf_tip": (-0.015, -0.01),
              "lf_tip": (-0.03, 0.0), "th_tip": (-0.02, -0.01)}
    HOVER = 0.06
    T_OPEN, T_DOWN, T_CLOSE, T_HOLD, T_LIFT = 22.0, 32.0, 46.0, 50.0, 62.0
    T_CARRY, T_LOWER = 86.0, 98.0
    T_END = 192.0  # the scrubbing path ends here; then the brush goes up
    T_UP = 202.0
    LIFT = 0.06  # the brush's bottom above the tile while carried
    PRESS = 0.0  # the bristles' target this far below the tile top while scrubbing
    ROW = 0.07  # m between stroke rows (y)
    EDGE = 0.045  # the brush centre keeps this far inside the tile's edges (x)
    YAW_MARGIN = 0.1
    LEAD = 1.5  # the hand's commands lead the IK step this much while holding (eased in)
    WRIST = {"WRJ1": 0.0}
    orientation = True
    palm_cost = (0.2, 0.1)
    TILT = (0.98007, 0.0, 0.19867, 0.0)  # fingers pitched 0.4 rad down

    def __init__(self, env, speed: float = 1.0) -> None:
        super().__init__(env, speed)
        self.reach: YawReach | None = None

    def start(self) -> None:
        d, task = self.env.data, self.task
        self.grip_geom = self.env.model.geom(self.GRIP_GEOM).id
        self.grip0 = d.geom_xpos[self.grip_geom].copy()
        self.brush_z0 = float(task.brush.pos(d)[2])  # the bottom of the bristles at reset
        self.kp0 = self.keypoints()
        self.quat0 = self.palm_quat()
        # the handle lies along the brush's x
        self.yaw, self.miss, _, self.quat = reachable_grasp(
            self, self.grip0, float(quat_yaw(task.brush.quat(d))))
        h = float(self.env.model.geom_size[self.grip_geom][1])  # half width, along the pinch
        self._pinch_frame(h)
        self.path = self._path()
        self.offset = None  # brush origin minus the planned grasp base, measured after the lift

    def _path(self) -> np.ndarray:
        """Waypoints (k, 2) of the brush centre on the tile: strokes along x, one per row."""
        task = self.task
        c = task.tile_centre[:2]
        xy = task.marker_world - c
        lim = task._marker_limit
        n_rows = max(1, int(np.ceil(2 * lim[1] / self.ROW - 1e-9)))
        rows = (np.arange(n_rows) - 0.5 * (n_rows - 1)) * self.ROW
        x_max = float(lim[0]) + 0.012 - self.EDGE
        pts = []
        for i, y in enumerate(rows[::-1]):
            band = np.abs(xy[:, 1] - y) <= 0.5 * self.ROW + 1e-9
            if band.any():
                x0 = float(np.clip(xy[band, 0].min(), -x_max, x_max))
                x1 = float(np.clip(xy[band, 0].max(), -x_max, x_max))
            else:
                x0 = x1 = 0.0
            seg = [(x0, y), (x1, y)] if i % 2 == 0 else [(x1, y), (x0, y)]
            pts.extend(seg)
        return np.array(pts) + c

    def _along(self, t: float) -> np.ndarray:
        """The brush centre (x, y) on the scrubbing path at time ``t``: equal time per metre,
        each leg eased in and out."""
        pts = self.path
        legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        total = float(legs.sum())
        if total < 1e-9:
            return pts[0]
        ends = np.concatenate([[0.0], np.cumsum(legs)]) / total
        s = min(max((t - self.T_LOWER) / (self.T_END - self.T_LOWER), 0.0), 1.0)
        i = int(np.clip(np.searchsorted(ends, s, side="right") - 1, 0, len(legs) - 1))
        if legs[i] < 1e-9:
            return pts[i + 1]
        u = ramp(s, ends[i], ends[i + 1])
        return lerp(pts[i], pts[i + 1], u)

    def plan(self, t: float) -> Plan:
        s_open = ramp(t, 0.0, self.T_OPEN)
        s_down = ramp(t, self.T_OPEN, self.T_DOWN)
        s_close = ramp(t, self.T_DOWN, self.T_CLOSE)
        s_lift = ramp(t, self.T_HOLD, self.T_LIFT)
        task, d = self.task, self.env.data
        tile_top = float(task.tile_centre[2])
        lift = tile_top + self.LIFT - self.brush_z0
        if t < self.T_LIFT:
            rise = lift * s_lift + self.HOVER * (1.0 - s_down)
            base = self.grip0 + np.array([0.0, 0.0, rise])
            targets = lerp(self.kp0, self._rows(base, s_close), s_open)
            return Plan(targets, slerp(self.quat0, self.quat, s_open), self._joints(s_close),
                        lead=1.0 + (self.LEAD - 1.0) * s_close)
        lifted = self.grip0 + np.array([0.0, 0.0, lift])
        if self.offset is None:
            self.offset = task.brush.pos(d) - lifted  # brush origin minus the grasp base
        start = np.array([*self.path[0], tile_top + self.LIFT]) - self.offset
        s_carry = ramp(t, self.T_LIFT, self.T_CARRY)
        s_lower = ramp(t, self.T_CARRY, self.T_LOWER)
        s_up = ramp(t, self.T_END, self.T_UP)
        xy = self._along(t)
        on = np.array([xy[0], xy[1], tile_top - self.PRESS]) - self.offset
        base = lerp(lerp(lifted, start, s_carry), on, s_lower)
        base = base + np.array([0.0, 0.0, (self.LIFT + self.PRESS) * s_up])
        return Plan(self._rows(base, 1.0), self.quat, self._joints(1.0), lead=self.LEAD)
