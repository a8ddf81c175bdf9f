"""PickPlace: pick an elongated box up from the table and put it down on a plate."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.rotations import quat_to_6d
from dexenvs.core.task import StepEval, Task
from dexenvs.scene.mounts import PalmPose
from dexenvs.scene.objects import add_contact_sensor
from dexenvs.scene.pick_place_objects import BOX_HALF, PLATE_HALF, add_box, add_plate, rects_overlap
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks._cube import FINGERTIPS
from dexenvs.tasks._objects import FreeBody

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

#: Box and plate centres are drawn in this region of the table (m, x and y ranges). It reaches
#: less far towards the arms (-x): with the palm above a box at x < -0.09 the UR5e folds so far
#: that its wrist touches its upper arm.
REGION = ((-0.07, 0.15), (-0.14, 0.14))
SEPARATION = 0.03  # m, the least gap between the box's and the plate's footprints at reset
PALM_ABOVE = (0.10, 0.13)  # m, palm centre above the box centre at reset
REST_LINEAR = 0.05  # m/s: the box counts as at rest below this speed ...
REST_ANGULAR = 0.5  # rad/s ... and this angular speed
GOAL_XY_TOLERANCE = 0.05  # m, goal variant: horizontal distance to the plate centre
GOAL_Z_TOLERANCE = 0.01  # m, goal variant: height error from the resting height
LIFT_CAP = 0.10  # m, the lift term stops growing here


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]


class PickPlace(Task):
    """``dexenvs/PickPlace-v2``: pick a 12 x 4 x 4 cm box up from the table and put it down on
    a 15 x 15 cm plate.

    The box (about 96 g) and the plate (1 cm thick, a mocap body fixed to the table: it never
    moves) lie at random positions within x in [-0.07, 0.15] m, y in [-0.14, 0.14] m of the
    workspace centre, each with a random yaw; their footprints are at least 3 cm apart. The hand
    (default mount ``ur10e``; also ``ur5e``, ``floating``) starts palm down, fingers along +x and
    open, its palm centre 10-13 cm above the box's centre. Episode: 200 steps (8 s).

    **Success** (``info["is_success"]``): the box rests on the plate: its centre is over the
    plate (inside the plate's outline seen from above), it touches the plate and not the table,
    and it is nearly at rest (speed < 0.05 m/s, angular speed < 0.5 rad/s).
    **Failed** (``info["failed"]``; the episode goes on): the box falls off the table (its
    centre 10 cm below the table top).

    **Task observation block** (44): box position (3, world), box orientation as the first two
    rotation-matrix columns (6), box linear and angular velocity (6), plate centre (3, the
    middle of its top face), sine and cosine of the plate's yaw (2), box minus plate centre (3),
    palm-centre position (3), box minus palm (3), the five fingertips minus the box (15). The env
    appends the desired goal (3): the plate centre raised by the box's half height, where the
    centre of a box lying flat on the plate would be.

    **Dense reward terms** (``info["reward_terms"]``, already scaled): ``reach`` = -1.0 x
    palm-to-box distance (m); ``fingers`` = -0.5 x mean fingertip-to-box distance (m);
    ``lift`` = 2.0 x the box's height above its resting height on the table, clipped to
    [0, 0.1] m; ``place`` = -2.0 x horizontal box-to-plate-centre distance (m); ``success`` = +5
    on success.

    **Goal variant** (``goal_env=True``): achieved goal = box position, desired goal = the plate
    centre raised by the box's half height; dense goal reward = -distance (m); sparse: 0 when the
    box is within 5 cm of the goal horizontally and within 1 cm of it vertically (the goal
    tolerance: a box lying on the plate near its middle; the contact and rest conditions of the
    success rule are not visible from the goals alone), else -1.

    Metrics in ``info``: ``box_plate_distance`` (m, horizontal), ``palm_box_distance`` (m),
    ``plate_contact``, ``table_contact``.
    """

    default_mount = "ur10e"
    allowed_mounts = ("ur10e", "ur5e", "floating")
    object_geoms = ("box_geom",)
    object_bodies = ("box",)
    settle_steps = 25

    def palm_pose(self, mount: str) -> PalmPose:
        return PalmPose(pos=(0.0, 0.0, TABLE_TOP + BOX_HALF[2] + 0.5 * sum(PALM_ABOVE)),
                        normal=(0.0, 0.0, -1.0), fingers=(1.0, 0.0, 0.0))

    def build(self, spec: mujoco.MjSpec) -> None:
        add_box(spec, BOX_HALF, pos=(0.0, 0.0, TABLE_TOP + BOX_HALF[2]))
        add_plate(spec, PLATE_HALF, pos=(0.0, 0.25, TABLE_TOP))
        add_contact_sensor(spec, "box_table_contact", "box_geom", "table_top")
        add_contact_sensor(spec, "box_plate_contact", "box_geom", "plate_geom")

    def hand_home(self) -> dict[str, float]:
        return {"THJ4": 0.4, "THJ3": 0.3}

    def bind(self, env: DexEnv) -> None:
        m = env.model
        self.box = FreeBody(m, "box", "box_joint")
        self.box_geom = m.geom("box_geom").id
        self.plate_mocap = int(m.body_mocapid[m.body("plate").id])
        self.table_sensor = env.sensor_adr("box_table_contact")
        self.plate_sensor = env.sensor_adr("box_plate_contact")
        self.tip_sites = np.array([env.keypoint_sites[k] for k in FINGERTIPS])
        # the model itself, not a view of geom_size: a view would turn into a copy when the env
        # is pickled, and randomization rescales the box in place
        self._model = m
        self._set_plate(0.0, 0.25, 0.0)
        self.rest_z = TABLE_TOP + BOX_HALF[2]

    def _set_plate(self, x: float, y: float, yaw: float) -> None:
        self.plate_xy = (x, y)
        self.plate_yaw = yaw
        self.plate_axes = (math.cos(yaw), math.sin(yaw))
        self.plate_top = np.array([x, y, TABLE_TOP + 2 * PLATE_HALF[2]])
        self.goal = self.plate_top + np.array([0.0, 0.0, self.box_half()[2]])

    def box_half(self) -> np.ndarray:
        """The box's half sizes now (domain randomization may scale them)."""
        return self._model.geom_size[self.box_geom]

    # ---- episode ---------------------------------------------------------------------------
    def sample_layout(self, rng: np.random.Generator) -> tuple[tuple, tuple]:
        """Box and plate (x, y, yaw) on the table whose footprints are SEPARATION apart."""
        (x0, x1), (y0, y1) = REGION
        box_half = self.box_half()[:2].tolist()
        for _ in range(1000):
            u = rng.uniform([x0, y0, -math.pi, x0, y0, -math.pi],
                            [x1, y1, math.pi, x1, y1, math.pi]).tolist()
            box, plate = tuple(u[:3]), tuple(u[3:])
            if not rects_overlap(box[:2], box[2], box_half, plate[:2], plate[2], PLATE_HALF[:2],
                                 margin=SEPARATION):
                return box, plate
        raise RuntimeError("could not place the box and the plate apart")  # pragma: no cover

    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        d = env.data
        box, plate = self.sample_layout(rng)
        d.mocap_pos[self.plate_mocap] = [plate[0], plate[1], TABLE_TOP]
        d.mocap_quat[self.plate_mocap] = _yaw_quat(plate[2])
        self._set_plate(*plate)
        half_z = float(self.box_half()[2])
        self.rest_z = TABLE_TOP + half_z
        self.box.set(d, [box[0], box[1], self.rest_z + 0.001], _yaw_quat(box[2]))
        height = rng.uniform(*PALM_ABOVE)
        env.place_palm([box[0], box[1], self.rest_z + height])

    # ---- state -----------------------------------------------------------------------------
    def touching_table(self, env: DexEnv) -> bool:
        return bool(env.data.sensordata[self.table_sensor] > 0)

    def touching_plate(self, env: DexEnv) -> bool:
        return bool(env.data.sensordata[self.plate_sensor] > 0)

    # ---- observation and goals -------------------------------------------------------------
    def observation(self, env: DexEnv) -> np.ndarray:
        d = env.data
        box = self.box.pos(d)
        palm = d.site_xpos[env.palm_site]
        plate = self.plate_top
        return np.concatenate([box, quat_to_6d(self.box.quat(d)), self.box.vel(d), plate,
                               (self.plate_axes[1], self.plate_axes[0]), box - plate, palm,
                               box - palm, (d.site_xpos[self.tip_sites] - box).ravel()])

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return self.box.pos(env.data).copy()

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return self.goal.copy()

    def goal_reward(self, achieved, desired, sparse):
        diff = achieved - desired
        if sparse:
            xy = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
            ok = (xy < GOAL_XY_TOLERANCE) & (np.abs(diff[..., 2]) < GOAL_Z_TOLERANCE)
            return ok.astype(np.float64) - 1.0
        return -np.linalg.norm(diff, axis=-1)

    def evaluate(self, env: DexEnv) -> StepEval:
        d = env.data
        bx, by, bz = self.box.pos(d).tolist()
        vx, vy, vz, wx, wy, wz = self.box.vel(d).tolist()
        dx, dy = bx - self.plate_xy[0], by - self.plate_xy[1]
        c, s = self.plate_axes
        u, v = c * dx + s * dy, c * dy - s * dx  # the box centre in the plate's frame
        over = abs(u) <= PLATE_HALF[0] and abs(v) <= PLATE_HALF[1]
        on_plate = self.touching_plate(env)
        on_table = self.touching_table(env)
        still = (vx * vx + vy * vy + vz * vz < REST_LINEAR ** 2
                 and wx * wx + wy * wy + wz * wz < REST_ANGULAR ** 2)
        success = over and on_plate and not on_table and still
        px, py, pz = d.site_xpos[env.palm_site].tolist()
        reach = math.sqrt((bx - px) ** 2 + (by - py) ** 2 + (bz - pz) ** 2)
        tips = d.site_xpos[self.tip_sites].tolist()
        tip_dist = sum(math.sqrt((x - bx) ** 2 + (y - by) ** 2 + (z - bz) ** 2)
                       for x, y, z in tips) / len(tips)
        place = math.hypot(dx, dy)
        terms = {
            "reach": -1.0 * reach,
            "fingers": -0.5 * tip_dist,
            "lift": 2.0 * min(max(bz - self.rest_z, 0.0), LIFT_CAP),
            "place": -2.0 * place,
            "success": 5.0 * success,
        }
        fell = bz < TABLE_TOP - 0.1
        return StepEval(success, fell, terms, {
            "box_plate_distance": place, "palm_box_distance": reach,
            "plate_contact": float(on_plate), "table_contact": float(on_table)})
