"""BottleCap: unscrew the small cap of a beverage bottle and take it off."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from dexenvs.core.task import StepEval
from dexenvs.scene.bottle import BottleSpec
from dexenvs.tasks._threaded import FALL_HEIGHT, ThreadedLidTask

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

#: A 0.5 l beverage bottle, shortened to the hand's reach: 6.4 cm body, 3 cm cap (4 g), one
#: and a half turns to open.
BEVERAGE_BOTTLE = BottleSpec(
    lid="cap", body_radius=0.032, body_height=0.12, shoulder_radius=0.020, shoulder_height=0.03,
    neck_radius=0.0125, neck_height=0.012, thread_radius=0.012, thread_length=0.010,
    lid_radius=0.015, lid_height=0.016, lid_mass=0.004, release_angle=3.0 * math.pi,
    turn_friction=0.01, turn_damping=0.0005, lid_rgba=(0.85, 0.15, 0.15, 1.0),
    body_rgba=(0.6, 0.8, 0.9, 0.6), lid_solref=(0.004, 1.0), lid_solimp=(0.95, 0.99, 0.001))
CAP_GOAL_LIFT = 0.04  # the desired goal: the cap this far above its seat
CAP_GOAL_MIN = 0.02  # goal reached: at least this far above the seat


class BottleCap(ThreadedLidTask):
    """``dexenvs/BottleCap-v2``: unscrew the 3 cm cap of a beverage bottle fixed on the table
    (one and a half turns counter-clockwise) and take it off.

    The bottle (6.4 cm across, 17.9 cm to the cap top; fixed: a mocap body) stands within +-3 cm
    of the workspace centre in x and y; its 3 cm cap (4 g) is screwed on. The hand (default
    mount ``ur10e``; also ``ur5e``, ``floating``) starts palm down, fingers along +x, fingers
    open, its palm centre 10-13 cm above the centre of the cap top. Episode: 300 steps (12 s).

    The thread (see :mod:`dexenvs.scene.bottle` and :mod:`dexenvs.tasks._threaded`): the cap
    turns about the bottle axis against the thread's friction (0.01 N m, damping 0.0005 N m s)
    and cannot be lifted until it has turned 1.5 turns (3 pi) counter-clockwise seen from above;
    one turn is not enough. Then it slides along the axis and, lifted 1 cm (the thread length),
    it is off the bottle. Turned back below 1.5 turns while on its seat, the thread holds it
    again. The turn count and the thread's state are not observed.

    **Success**: the cap is free of the bottle: off the thread and its centre at least 1 cm from
    its seated position (so a cap put back down on the neck is not). The episode never
    ends early; the cap falling off the table (10 cm below the table top) sets ``failed``.

    **Task observation block** (42): cap seat position (3, world), cap centre position (3), cap
    minus seat (3), cap orientation as the first two rotation-matrix columns (6), cap linear
    and angular velocity (6, world), palm-centre position (3), cap minus palm (3), the five
    fingertips minus the cap (15). The env appends the desired goal (3): the seat raised by
    4 cm.

    **Dense reward terms** (already scaled): ``reach`` = -0.5 x mean fingertip-to-cap distance
    (m); ``turn`` = turn / (3 pi), clipped to [0, 1]; ``lift`` = height off the seat / 1 cm,
    clipped to [0, 1] (both 1 once the cap is off); ``success`` = +5 on success.

    **Goal variant** (``goal_env=True``): achieved goal = cap centre position (3), desired goal
    = the seat raised by 4 cm (3); dense goal reward = -distance (m); sparse: 0 when the cap
    centre is at least 2 cm above its seat, else -1. A cap that reaches 1 cm above its seat is
    taken off the thread before the step's reward is computed, so a reached goal implies the
    success rule; the success rule also accepts a cap taken off and put down anywhere, which
    the goal does not.

    Metrics in ``info``: ``cap_angle`` (rad, the unwrapped turn on the neck; once the cap is off,
    its spin about its own axis), ``cap_height`` (m, cap centre above its seat),
    ``cap_distance`` (m, horizontal, from the bottle axis), ``released`` (the thread has let
    go), ``free`` (the cap is off the thread).
    """

    bottle = BEVERAGE_BOTTLE
    object_geoms = ("cap_geom",)
    object_bodies = ("cap",)

    def reset_goal(self, env: DexEnv, rng: np.random.Generator) -> None:
        self.goal = self.seat + np.array([0.0, 0.0, CAP_GOAL_LIFT])

    def bind(self, env: DexEnv) -> None:
        super().bind(env)
        self.goal = self.seat + np.array([0.0, 0.0, CAP_GOAL_LIFT])

    def achieved_goal(self, env: DexEnv) -> np.ndarray:
        return self.lid_pos(env)

    def desired_goal(self, env: DexEnv) -> np.ndarray:
        return self.goal.copy()

    def goal_reward(self, achieved, desired, sparse):
        if sparse:
            high = achieved[..., 2] >= desired[..., 2] - (CAP_GOAL_LIFT - CAP_GOAL_MIN)
            return high.astype(np.float64) - 1.0
        return -np.linalg.norm(achieved - desired, axis=-1)

    def evaluate(self, env: DexEnv) -> StepEval:
        distance, height, lid = self.lid_state(env)
        off_seat = math.sqrt(distance * distance + height * height)
        success = self.free(env) and off_seat >= self.thread_length
        terms = self.progress_terms(env, height, lid)
        terms["success"] = 5.0 * success
        return StepEval(success, lid[2] < FALL_HEIGHT, terms,
                        self.metrics(env, distance, height))
