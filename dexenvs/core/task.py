"""The Task base class: what one task file implements.

A task says only what differs between tasks: the objects it adds to the scene, where the palm
starts, its reset distribution, its observation, its named reward terms, its goal, and its
success and termination rules. :class:`dexenvs.core.env.DexEnv` owns everything else (stepping,
action modes, seeding, randomization, rendering, instability handling).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import mujoco
import numpy as np

from dexenvs.scene.mounts import PalmPose

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv


@dataclass
class StepEval:
    """A task's verdict on the current state."""

    success: bool
    failed: bool
    """The task can no longer be solved (e.g. the object fell off the table). The env reports
    it as ``info["failed"]``; it does not end the episode (see :class:`DexEnv`)."""
    reward_terms: dict[str, float]
    metrics: dict[str, float] = field(default_factory=dict)


class Task(abc.ABC):
    """Base class of every task; subclasses document their observation and reward terms.

    Class attributes a subclass sets:

    * ``default_mount`` and ``allowed_mounts``;
    * ``active_actuators``: actuator names (without the ``rh_`` prefix for the hand, e.g.
      ``A_FFJ3``) the policy drives, or ``None`` for all; the others hold their home targets;
    * ``object_geoms`` / ``object_bodies``: names of the geoms/bodies domain randomization scales;
    * ``settle_steps``: physics steps run after reset so that objects come to rest.
    """

    default_mount: ClassVar[str] = "fixed"
    allowed_mounts: ClassVar[tuple[str, ...]] = ("fixed",)
    active_actuators: ClassVar[tuple[str, ...] | None] = None
    object_geoms: ClassVar[tuple[str, ...]] = ()
    object_bodies: ClassVar[tuple[str, ...]] = ()
    settle_steps: ClassVar[int] = 0

    # ---- scene -----------------------------------------------------------------------------
    @abc.abstractmethod
    def palm_pose(self, mount: str) -> PalmPose:
        """Nominal palm pose at the robot's home configuration."""

    def arm_base(self, arm: str) -> tuple[float, float, float]:
        """Where an arm's base stands (on the table, facing +x)."""
        from dexenvs.scene.world import TABLE_TOP

        return {"ur5e": (-0.7, 0.0, TABLE_TOP), "ur10e": (-0.9, 0.0, TABLE_TOP)}[arm]

    @abc.abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's objects (and goal markers) to the scene spec."""

    def hand_home(self) -> dict[str, float]:
        """Home targets of hand joints, by joint name without prefix (others: 0 or clipped)."""
        return {}

    def bind(self, env: DexEnv) -> None:  # noqa: B027 - optional hook
        """Look up ids in the compiled model (called once, after compilation)."""

    # ---- episode ---------------------------------------------------------------------------
    @abc.abstractmethod
    def reset(self, env: DexEnv, rng: np.random.Generator) -> None:
        """Sample the episode: object poses, goal; may move the palm with ``env.place_palm``."""

    def after_settle(self, env: DexEnv) -> None:  # noqa: B027 - optional hook
        """Called once the objects have settled (e.g. to record start poses)."""

    def after_step(self, env: DexEnv) -> None:  # noqa: B027 - optional hook
        """Called after the physics of every control step, before ``evaluate``: for task state
        that evolves with the episode (a thread that releases, markers that get cleaned)."""

    @abc.abstractmethod
    def observation(self, env: DexEnv) -> np.ndarray:
        """The task block of the observation (the goal is appended by the env)."""

    @abc.abstractmethod
    def achieved_goal(self, env: DexEnv) -> np.ndarray: ...

    @abc.abstractmethod
    def desired_goal(self, env: DexEnv) -> np.ndarray: ...

    @abc.abstractmethod
    def goal_reward(self, achieved: np.ndarray, desired: np.ndarray, sparse: bool) -> np.ndarray:
        """Reward from goals alone, batched over leading dimensions (used with ``goal_env``)."""

    @abc.abstractmethod
    def evaluate(self, env: DexEnv) -> StepEval:
        """Success, termination, the named dense reward terms (already scaled) and metrics."""
