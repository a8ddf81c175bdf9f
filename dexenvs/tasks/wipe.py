"""Wipe: scrub the dirt markers off a tile with a brush."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.rotations import quat_from_axis_angle, quat_to_6d
from dexenvs.core.task import StepEval, Task
from dexenvs.scene.mounts import PalmPose
from dexenvs.scene.wipe_objects import (
    BRISTLE_HALF,
    BRISTLE_XY,
    BRUSH_HEIGHT,
    CLEAN_RGBA,
    DIRT_RGBA,
    TILE_HALF,
    add_body_contact_sensor,
    add_brush,
    add_dirt_markers,
    add_tile,
)
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks._cube import FINGERTIPS
from dexenvs.tasks._objects import FreeBody

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

N_MARKERS = 30
CLEAN_RADIUS = 0.015  # m, horizontal: a bristle contact this close to a marker cleans it
SUCCESS_FRACTION = 0.8
N_SUCCESS = math.ceil(SUCCESS_FRACTION * N_MARKERS - 1e-9)
TILE_XY = (0.06, -0.14)  # tile centre on the table (fixed)
TILE_TOP = TABLE_TOP + 2 * TILE_HALF[2]
MARKER_MARGIN = 0.012  # marker centres keep this far inside the tile's edges
BRUSH_X = (0.02, 0.08)  # range of the brush centre at reset
BRUSH_Y = (0.07, 0.10)
BRUSH_YAW_SPREAD = 0.4  # rad about the long axis lying along world y
PALM_CLEARANCE = (0.09, 0.12)  # palm centre above the top of the handle at reset
REST_DEPTH = 2e-5  # m, the bristles' penetration into the table at rest
FALL_HEIGHT = TABLE_TOP - 0.1  # the brush below this has fallen off the table
#: Bristle-tile contacts the contact sensor reports with their positions (8 bristle boxes flat
#: on the tile make 32); beyond this many, ``data.contact`` is scanned instead.
CONTACT_SLOTS = 64


class Wipe(Task):
    """``dexenvs/Wipe-v2``: pick up a brush lying beside a tile and scrub at least 80% of the 30
    dirt markers off the tile.

    The scene: an 18 x 18 cm tile, 6 mm thick, lies fixed on the table (centre x = 0.06,
    y = -0.14); a 10 x 6.4 cm scrubbing brush (a back with a 9 cm handle bar on top, 5.6 cm
    tall, 0.13 kg, resting on a 2 x 4 grid of bristle boxes) lies on the table beside it. At
    reset the brush centre is drawn in x in [0.02, 0.08], y in [0.07, 0.10] (at least 5 cm
    clear of the tile) with its long axis along world y +-0.4 rad; the 30 markers are drawn
    uniformly over the tile (centres at least 1.2 cm inside its edges, overlaps allowed). The
    hand (default mount ``ur10e``; also ``ur5e``, ``floating``) starts palm down, fingers along
    +x, its palm centre within 1 cm (x, y) of the brush centre and 9-12 cm above the handle,
    touching nothing. Episode: 300 steps (12 s).

    **Cleaning**: at the end of every control step (25 Hz), each contact MuJoCo found between a
    bristle geom (``brush_bristle_*``) and the tile (``tile_geom``) cleans every dirty marker
    whose centre is within 1.5 cm of the contact point horizontally (the contact sensor
    ``bristle_tile_contact`` lists those contacts); cleaned markers stay clean until the next
    reset and turn pale green. Contacts of the brush back, of the hand or with the table clean
    nothing.

    **Success**: at least 80% (24) of the markers are clean. Since markers never get dirty
    again, success at any step is success at the end. **Failed** (``info["failed"]``; the
    episode goes on): the brush falls off the table (its origin 10 cm below the table top).

    **Task observation block** (128): each marker's position (x, y) relative to the tile centre,
    zeroed once it is clean (60); the dirty mask, 1 for a dirty marker (30); the cleaned
    fraction (1); bristle-tile contact, 0 or 1 (1); brush position (the centre of the bristles'
    bottom face) minus the tile's top centre (3); brush orientation as two rotation-matrix
    columns (6); brush linear and angular velocity (6); palm-centre position (3, world); handle
    centre minus palm (3); the five fingertips minus the handle centre (15). The env appends the
    desired goal (1).

    **Dense reward terms** (already scaled): ``reach`` = -1.0 x palm-to-handle distance (m);
    ``dirt`` = -1.0 x horizontal distance from the brush centre to the nearest dirty marker (m;
    0 when none is left); ``contact`` = +0.1 while the bristles touch the tile; ``clean`` =
    +10 x the fraction of markers cleaned during this step (1/3 per marker); ``cleaned`` = +1 x
    the cleaned fraction; ``success`` = +2 on success; ``drop`` = -10 when the brush falls off
    the table.

    **Goal variant** (``goal_env=True``): the goal is not an object pose here; achieved goal =
    [cleaned fraction], desired goal = [0.8]. Dense goal reward = -max(0, desired - achieved);
    sparse: 0 when achieved >= desired (success), else -1.

    Metrics in ``info``: ``dirt_cleaned`` (fraction of markers clean), ``brush_tile_contact``
    (0/1), ``palm_brush_distance`` (m, palm to handle centre).
    """

    default_mount = "ur10e"
    allowed_mounts = ("ur10e", "ur5e", "floating")
    settle_steps = 25
    object_geoms = ("brush_back", "brush_handle",
                    *(f"brush_bristle_{i}" for i in range(len(BRISTLE_XY))))
    object_bodies = ("brush", "brush_bristles")

    def palm_pose(self, mount: str) -> PalmPose:
        # home: between the brush and the tile, so that the floating mount's +-0.3 m and the
        # arms' command windows cover both; every reset moves the palm above the brush
        return PalmPose(pos=(0.05, -0.02, TABLE_TOP + BRUSH_HEIGHT + 0.105),
                        normal=(0.0, 0.0, -1.0), fingers=(1.0, 0.0, 0.0))

    def build(self, spec: mujoco.MjSpec) -> None:
        add_brush(spec, pos=(0.05, 0.085, TABLE_TOP))
        tile = add_tile(spec, (TILE_XY[0], TILE_XY[1], TABLE_TOP))
        self.marker_names = tuple(add_dirt_markers(spec, tile, N_MARKERS))
        add_body_contact_sensor(spec, "bristle_tile_contact", "brush_bristles", "tile_geom",
                                slots=CONTACT_SLOTS)

    def hand_home(self) -> dict[str, float]:
        return {"THJ4": 0.4, "THJ3": 0.3}

    def bind(self, env: DexEnv) -> None:
        m = env.model
        self.brush = FreeBody(m, "brush")
        self.tile_geom = m.geom("tile_geom").id
        self.handle_geom = m.geom("brush_handle").id
        bristles = m.body("brush_bristles").id
        self._is_bristle = np.asarray(m.geom_bodyid == bristles)
        self._bristle0 = int(np.flatnonzero(self._is_bristle)[0])
        self.contact_adr = env.sensor_adr("bristle_tile_contact")
        self._slots = int(m.sensor_dim[m.sensor("bristle_tile_contact").id]) // 4
        self.marker_sites = np.array([m.site(n).id for n in self.marker_names])
        self.tile_centre = np.array([TILE_XY[0], TILE_XY[1], TILE_TOP])
        self.tip_sites = np.array([env.keypoint_sites[k] for k in FINGERTIPS])
        lim = (TILE_HALF[0] - MARKER_MARGIN, TILE_HALF[1] - MARKER_MARGIN)
        self._marker_limit = np.array(lim)
        self.set_markers(env, np.zeros((N_MARKERS, 2)))

    # ---- markers ---------------------------------------------------------------------------
    def set_markers(self, env: DexEnv, xy) -> None:
        """Put the markers at ``xy`` ((30, 2), relative to the tile centre), all dirty."""
        xy = np.array(xy, dtype=float).reshape(N_MARKERS, 2)
        m = env.model
        m.site_pos[self.marker_sites, :2] = xy
        m.site_rgba[self.marker_sites] = DIRT_RGBA
        self.marker_xy = xy
        self.marker_world = xy + self.tile_centre[:2]
        self.dirty = np.ones(N_MARKERS, dtype=bool)
        self._dirty_f = np.ones(N_MARKERS)
        self._obs_xy = xy.ravel().copy()
        self._set_dirty_lists()
        self.n_clean = 0
        self.new_clean = 0

    def mark_cleaned(self, env: DexEnv, idx) -> int:
        """Mark the markers ``idx`` clean (as bristle contact does); returns how many were
        dirty."""
        idx = np.asarray(idx, dtype=int).reshape(-1)
        idx = idx[self.dirty[idx]]
        if idx.size == 0:
            return 0
        idx = np.unique(idx)
        self.dirty[idx] = False
        self._dirty_f[idx] = 0.0
        self._obs_xy.reshape(N_MARKERS, 2)[idx] = 0.0
        env.model.site_rgba[self.marker_sites[idx]] = CLEAN_RGBA
        self._set_dirty_lists()
        self.n_clean += int(idx.size)
        self.new_clean += int(idx.size)
        return int(idx.size)

    def _set_dirty_lists(self) -> None:
        self._dirty_idx = np.flatnonzero(self.dirty)
        self._dirty_x = self.marker_world[self._dirty_idx, 0].copy()
        self._dirty_y = self.marker_world[self._dirty_idx, 1].copy()

    def bristle_tile_contact(self, env: DexEnv) -> bool:
        return bool(env.data.sensordata[self.contact_adr] > 0)

    # ---- episode ---------------------------------------------------------------------------
    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        x = rng.uniform(*BRUSH_X)
        y = rng.uniform(*BRUSH_Y)
        yaw = 0.5 * np.pi + rng.uniform(-BRUSH_YAW_SPREAD, BRUSH_YAW_SPREAD)
        # the bristles at their resting depth in the table (about 0.02 mm with MuJoCo's default
        # soft contacts), so the brush starts at rest; domain randomization rescales them
        bottom = BRISTLE_HALF[2] - float(env.model.geom_size[self._bristle0, 2])
        self.brush.set(env.data, [x, y, TABLE_TOP - bottom - REST_DEPTH],
                       quat_from_axis_angle([0.0, 0.0, 1.0], yaw))
        self.set_markers(env, rng.uniform(-self._marker_limit, self._marker_limit,
                                          size=(N_MARKERS, 2)))
        off = rng.uniform(-0.01, 0.01, size=2)
        height = rng.uniform(*PALM_CLEARANCE)
        env.place_palm([x + off[0], y + off[1], TABLE_TOP + BRUSH_HEIGHT + height])

    def after_settle(self, env: DexEnv) -> None:
        self.new_clean = 0

    def after_step(self, env: DexEnv) -> None:
        self.new_clean = 0
        sd = env.data.sensordata
        found = int(sd[self.contact_adr])
        if found == 0 or self.n_clean == N_MARKERS:
            return
        if found <= self._slots:  # MuJoCo's contact sensor lists the bristle-tile contacts
            rows = sd[self.contact_adr:self.contact_adr + 4 * found].reshape(found, 4)
            self.clean_at(env, rows[:, 1], rows[:, 2])
        else:
            pts = self.bristle_tile_contacts(env)
            self.clean_at(env, pts[:, 0], pts[:, 1])

    def bristle_tile_contacts(self, env: DexEnv) -> np.ndarray:
        """Positions (k, 3) of the bristle-tile contacts, from a scan of ``data.contact``."""
        d = env.data
        n = d.ncon
        g = d.contact.geom[:n]
        g0, g1 = g[:, 0], g[:, 1]
        tile, bristle = self.tile_geom, self._is_bristle
        sel = ((g0 == tile) & bristle[g1]) | ((g1 == tile) & bristle[g0])
        return d.contact.pos[:n][sel]

    def clean_at(self, env: DexEnv, x: np.ndarray, y: np.ndarray) -> None:
        """Clean the dirty markers within the cleaning radius (horizontally) of the points
        (``x``, ``y``: world coordinates of bristle-tile contacts)."""
        dx = np.subtract.outer(x, self._dirty_x)
        dy = np.subtract.outer(y, self._dirty_y)
        dx *= dx
        dy *= dy
        dx += dy
        hit = dx.min(axis=0) <= CLEAN_RADIUS * CLEAN_RADIUS
        if hit.any():
            self.mark_cleaned(env, self._dirty_idx[hit])

    # ---- observation, goal, evaluation -----------------------------------------------------
    def _grip(self, env: DexEnv) -> np.ndarray:
        return env.data.geom_xpos[self.handle_geom]

    def observation(self, env: DexEnv) -> np.ndarray:
        d = env.data
        pos = self.brush.pos(d)
        palm = d.site_xpos[env.palm_site]
        grip = self._grip(env)
        tips = d.site_xpos[self.tip_sites] - grip
        head = (self.n_clean / N_MARKERS, float(d.sensordata[self.contact_adr] > 0))
        return np.concatenate([self._obs_xy, self._dirty_f, head, pos - self.tile_centre,
                               quat_to_6d(self.brush.quat(d)), self.brush.vel(d), palm,
                               grip - palm, tips.ravel()])

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return np.array([self.n_clean / N_MARKERS])

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return np.array([SUCCESS_FRACTION])

    def goal_reward(self, achieved, desired, sparse):
        gap = desired[..., 0] - achieved[..., 0]
        if sparse:
            return (gap <= 1e-6).astype(np.float64) - 1.0
        return -np.maximum(gap, 0.0)

    def evaluate(self, env: DexEnv) -> StepEval:
        d = env.data
        palm = d.site_xpos[env.palm_site]
        gx, gy, gz = self._grip(env).tolist()
        px, py, pz = palm.tolist()
        reach = math.sqrt((gx - px) ** 2 + (gy - py) ** 2 + (gz - pz) ** 2)
        bx, by, bz = self.brush.pos(d).tolist()
        if self.n_clean < N_MARKERS:
            dx = self._dirty_x - bx
            dy = self._dirty_y - by
            dx *= dx
            dy *= dy
            dx += dy
            dirt = math.sqrt(float(dx.min()))
        else:
            dirt = 0.0
        touching = bool(d.sensordata[self.contact_adr] > 0)
        fraction = self.n_clean / N_MARKERS
        success = self.n_clean >= N_SUCCESS
        fell = bz < FALL_HEIGHT
        terms = {
            "reach": -1.0 * reach,
            "dirt": -1.0 * dirt,
            "contact": 0.1 * touching,
            "clean": 10.0 * self.new_clean / N_MARKERS,
            "cleaned": 1.0 * fraction,
            "success": 2.0 * success,
            "drop": -10.0 * fell,
        }
        return StepEval(success, fell, terms, {"dirt_cleaned": fraction,
                                               "brush_tile_contact": float(touching),
                                               "palm_brush_distance": reach})
