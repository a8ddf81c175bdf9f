"""BottleOpen: unscrew the wide lid of a chemical bottle and put it down on the table."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from dexenvs.core.task import StepEval
from dexenvs.scene.bottle import BottleSpec
from dexenvs.scene.world import TABLE_TOP
from dexenvs.tasks._threaded import FALL_HEIGHT, ThreadedLidTask

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

#: A wide-mouth reagent bottle (about 250 ml): 7.4 cm body, 6 cm lid, one turn to open.
CHEMICAL_BOTTLE = BottleSpec(
    lid="lid", body_radius=0.037, body_height=0.10, shoulder_radius=0.030, shoulder_height=0.012,
    neck_radius=0.026, neck_height=0.008, thread_radius=0.025, thread_length=0.012,
    lid_radius=0.030, lid_height=0.024, lid_mass=0.030, release_angle=2.0 * math.pi,
    turn_friction=0.03, turn_damping=0.002)
PLACE_DISTANCE = 0.08  # success: the lid rests at least this far (horizontally) from the axis
SPOT_RADIUS = (0.11, 0.15)  # the goal spot's horizontal distance from the axis ...
SPOT_ANGLE = math.pi / 2  # ... and its direction, within +- this of +x (away from the arm)
SPOT_TOLERANCE = 0.03  # goal reached: lid centre within this of the spot horizontally ...
SPOT_HEIGHT_TOLERANCE = 0.01  # ... and within this of its resting height


class BottleOpen(ThreadedLidTask):
    """``dexenvs/BottleOpen-v2``: unscrew the wide lid of a chemical bottle fixed on the table
    (one full turn counter-clockwise), lift it off and put it down on the table beside the
    bottle.

    The bottle (7.4 cm across, 14.5 cm to the lid top; heavy and fixed: a mocap body) stands
    within +-3 cm of the workspace centre in x and y; its 6 cm lid (30 g) is screwed on. The
    hand (default mount ``ur10e``; also ``ur5e``, ``floating``) starts palm down, fingers along
    +x, fingers open, its palm centre 10-13 cm above the centre of the lid top. Episode: 400
    steps (16 s).

    The thread (see :mod:`dexenvs.scene.bottle` and :mod:`dexenvs.tasks._threaded`): the lid
    turns about the bottle axis against the thread's friction (0.03 N m, damping 0.002 N m s)
    and cannot be lifted at all until it has turned one full turn (2 pi) counter-clockwise seen
    from above; clockwise it is already tight. Then it slides freely along the axis, and once
    lifted 1.2 cm (the thread length) it is off the bottle, a free body. Turned back below one
    turn while still on its seat, the thread holds it again. The turn count and the thread's
    state are not observed (the lid looks the same after one turn as before it): a policy has
    to remember how far it has turned, then change from turning to lifting and placing.

    **Success**: the lid is off the bottle, touches the table, and its centre is at least 8 cm
    (horizontally) from the bottle axis. The episode never ends early; the lid falling off the table
    (its centre 10 cm below the table top) sets ``failed``.

    **Task observation block** (42): lid seat position (3, world: where the bottle stands), lid
    centre position (3), lid minus seat (3), lid orientation as the first two rotation-matrix
    columns (6), lid linear and angular velocity (6, world), palm-centre position (3), lid minus
    palm (3), the five fingertips minus the lid (15). The env appends the desired goal (3): the
    episode's placement spot (lid centre resting flat on the table, 11-15 cm from the bottle
    axis, in a direction within +-90 degrees of +x, i.e. on the side away from the arm; shown by
    a translucent green disc).

    **Dense reward terms** (already scaled): ``reach`` = -0.5 x mean fingertip-to-lid distance
    (m); ``turn`` = turn / (2 pi), clipped to [0, 1]; ``lift`` = height off the seat / 1.2 cm,
    clipped to [0, 1] (both 1 once the lid is off); ``place`` = -2 x distance from the lid
    centre to the placement spot (m); ``success`` = +5 on success.

    **Goal variant** (``goal_env=True``): achieved goal = lid centre position (3), desired goal =
    the placement spot (3); dense goal reward = -distance (m); sparse: 0 when the lid centre is
    within 3 cm of the spot horizontally and within 1 cm of its resting height, else -1. The spot
    is at least 11 cm from the axis, so a reached goal puts the lid at least 8 cm from the axis,
    lying flat at table height: it implies the success rule (bar a lid held at exactly that
    height); the success rule accepts any spot at least 8 cm from the axis.

    Metrics in ``info``: ``lid_angle`` (rad, the unwrapped turn on the neck; once the lid is off,
    its spin about its own axis), ``lid_height`` (m, lid centre above its seat),
    ``lid_distance`` (m, horizontal, from the bottle axis), ``released`` (the thread has let
    go), ``free`` (the lid is off the bottle), ``spot_distance`` (m).
    """

    bottle = CHEMICAL_BOTTLE
    # low enough that the UR5e, within its command window, reaches the table beside the bottle
    # palm down (the hand touches nothing at this posture either)
    home_clearance = 0.055
    object_geoms = ("lid_geom",)
    object_bodies = ("lid",)

    def build(self, spec: mujoco.MjSpec) -> None:
        super().build(spec)
        goal = spec.worldbody.add_body(name="lid_goal", mocap=True,
                                       pos=[0.0, 0.12, TABLE_TOP + 0.0005])
        goal.add_geom(name="lid_goal_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[self.bottle.lid_radius, 0.0005, 0.0], rgba=[0.2, 0.8, 0.3, 0.35],
                      contype=0, conaffinity=0, group=2, mass=0.0)

    def bind(self, env: DexEnv) -> None:
        super().bind(env)
        self.goal_mocap = int(env.model.body_mocapid[env.model.body("lid_goal").id])
        self.spot = np.array([0.0, 0.12, TABLE_TOP + 0.5 * self.bottle.lid_height])
        self._spot = tuple(self.spot.tolist())

    def reset_goal(self, env: DexEnv, rng: np.random.Generator) -> None:
        angle = rng.uniform(-SPOT_ANGLE, SPOT_ANGLE)
        radius = rng.uniform(*SPOT_RADIUS)
        x = self.axis[0] + radius * math.cos(angle)
        y = self.axis[1] + radius * math.sin(angle)
        self.spot = np.array([x, y, TABLE_TOP + 0.5 * self.bottle.lid_height])
        self._spot = tuple(self.spot.tolist())
        env.data.mocap_pos[self.goal_mocap] = [x, y, TABLE_TOP + 0.0005]

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return self.lid_pos(env)

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return self.spot.copy()

    def goal_reward(self, achieved, desired, sparse):
        gap = achieved - desired
        if sparse:
            near = np.hypot(gap[..., 0], gap[..., 1]) < SPOT_TOLERANCE
            level = np.abs(gap[..., 2]) < SPOT_HEIGHT_TOLERANCE
            return (near & level).astype(np.float64) - 1.0
        return -np.linalg.norm(gap, axis=-1)

    def evaluate(self, env: DexEnv) -> StepEval:
        distance, height, lid = self.lid_state(env)
        success = self.free(env) and self.lid_on_table(env) and distance >= PLACE_DISTANCE
        x, y, z = lid
        sx, sy, sz = self._spot
        spot_distance = math.sqrt((x - sx) ** 2 + (y - sy) ** 2 + (z - sz) ** 2)
        terms = self.progress_terms(env, height, lid)
        terms["place"] = -2.0 * spot_distance
        terms["success"] = 5.0 * success
        metrics = self.metrics(env, distance, height)
        metrics["spot_distance"] = spot_distance
        fell = z < FALL_HEIGHT
        return StepEval(success, fell, terms, metrics)
