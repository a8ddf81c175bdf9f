"""The ``expert`` trainer: the task's scripted expert (:mod:`dexenvs.experts`) as a policy.

It learns nothing (``fit`` takes zero env steps); the policy folder holds only the config
(speed factor, IK solver). The expert reads the simulator's true state, so the policy must be
bound to the env it acts in: ``policy.bind(env)``. :func:`dexenvs.harness.evaluate` does that
for every policy that has a ``bind`` method, so ``dexenvs eval`` and the leaderboard score it
like any other trainer. Its row is the reference a learner is compared with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from trainers.api import BasePolicy, CheckpointError, register
from trainers.reference import NoTraining

SOLVERS = ("daqp", "quadprog", "clarabel", "osqp")


class ExpertPolicy(BasePolicy):
    """The scripted expert of the policy's env id; ``bind(env)`` before ``act``."""

    def __init__(self, *, speed: float = 1.0, solver: str = "daqp", **info) -> None:
        super().__init__(**info)
        if self.action_mode != "joint_pos":
            raise ValueError(f"the expert acts in joint_pos mode, got {self.action_mode!r}")
        if not (isinstance(speed, int | float) and np.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a finite number > 0, got {speed!r}")
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.speed = float(speed)
        self.solver = solver
        self._expert = None
        self._env = None

    def bind(self, env) -> None:
        """Act in ``env`` (a ``gym.make`` env or its ``unwrapped`` DexEnv) from now on."""
        from dexenvs.experts import Expert

        u = getattr(env, "unwrapped", env)
        if u is not self._env:
            self._expert = Expert(u, speed=self.speed, solver=self.solver)
            self._env = u

    def reset(self, seed: int | None = None) -> None:
        """Call after ``env.reset``; re-reads the initial state."""
        if self._expert is None:
            raise RuntimeError("the expert reads the simulator state: call policy.bind(env) "
                               "before reset/act (the harness does this)")
        self._expert.reset()

    def act(self, obs) -> np.ndarray:
        if self._expert is None:
            raise RuntimeError("the expert reads the simulator state: call policy.bind(env) "
                               "before reset/act (the harness does this)")
        return self._expert.act()

    @property
    def last_plan(self):
        """The keypoint plan of the last ``act`` (None before the first)."""
        return None if self._expert is None else self._expert.last_plan

    def __getstate__(self):
        # the bound env stays behind (a worker process binds its own)
        state = dict(self.__dict__)
        state["_expert"] = None
        state["_env"] = None
        return state

    def _arrays(self) -> dict[str, np.ndarray]:
        return {}

    def _extra(self) -> dict:
        return {"speed": self.speed, "solver": self.solver}

    @classmethod
    def _from_checkpoint(cls, manifest: dict, arrays: dict) -> ExpertPolicy:
        extra = manifest.get("extra", {})
        try:
            return cls(speed=extra.get("speed", 1.0), solver=extra.get("solver", "daqp"),
                       **cls._common(manifest))
        except ValueError as e:
            raise CheckpointError(f"'expert' policy manifest: {e}") from e


@dataclass(frozen=True)
class ExpertConfig:
    speed: float = 1.0
    """Speed factor of the script's clock (2.0 runs every phase in half the steps)."""
    solver: str = "daqp"
    """QP solver of the IK: daqp, quadprog, clarabel or osqp."""

    def __post_init__(self) -> None:
        if not (isinstance(self.speed, int | float) and np.isfinite(self.speed)
                and self.speed > 0):
            raise ValueError(f"speed must be a finite number > 0, got {self.speed!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got "
                             f"{self.solver!r}")


@register
class ExpertTrainer(NoTraining):
    """The task's scripted expert (keypoint plans through the IK); trains for zero steps."""

    name: ClassVar[str] = "expert"
    Config: ClassVar[type] = ExpertConfig
    policy_class: ClassVar[type] = ExpertPolicy

    def _setup(self, env_id: str, seed: int) -> None:
        from dexenvs.experts import script_class

        env = self.make_env()
        try:
            script_class(type(env.unwrapped.task).__name__)  # fails early with the valid tasks
        finally:
            env.close()

    def _policy(self) -> ExpertPolicy:
        cfg = self.config
        return ExpertPolicy(speed=cfg.speed, solver=cfg.solver, **self.policy_info())
