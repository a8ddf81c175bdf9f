"""Reference trainers that learn nothing: the floor every leaderboard row is read against.

* ``random``: uniform actions in the env's action space, seeded by ``policy.reset(seed)``.
* ``zero``: zero actions; in ``joint_delta`` (and ``keypoints``) mode that holds the initial
  targets, i.e. the hand stays where the reset put it.

Both train for zero env steps (``fit`` returns at once) and save and load through the policy
folder like any other trainer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from trainers.api import BasePolicy, CheckpointError, Trainer, register

#: The env's action modes (``dexenvs.core.env.ACTION_MODES``; not imported to keep this light).
ACTION_MODES = ("joint_pos", "joint_delta", "keypoints")


def _check_mode(mode: str, allowed: tuple[str, ...], why: str = "") -> None:
    if mode not in allowed:
        raise ValueError(f"action_mode={mode!r} is not valid{why}; choose one of: "
                         f"{', '.join(repr(m) for m in allowed)}")


def _vector(arrays: dict, key: str, manifest: dict) -> np.ndarray:
    a = arrays.get(key)
    if a is None or a.ndim != 1 or a.dtype.kind != "f" or not np.isfinite(a).all():
        raise CheckpointError(f"the {manifest['trainer']!r} policy folder needs a finite 1-D "
                              f"float array {key!r} in its weights; got "
                              f"{None if a is None else (a.shape, str(a.dtype))}")
    return a.astype(np.float32)


class RandomPolicy(BasePolicy):
    """Uniform random actions in ``[low, high]`` (the env's action space)."""

    def __init__(self, low, high, *, seed: int = 0, **info) -> None:
        super().__init__(**info)
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)
        if self.low.shape != self.high.shape or self.low.ndim != 1:
            raise ValueError(f"low and high must be 1-D of one shape, got {self.low.shape} and "
                             f"{self.high.shape}")
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def reset(self, seed: int | None = None) -> None:
        """Re-seed the action stream (None: carry on with the current one)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def act(self, obs) -> np.ndarray:
        return self._rng.uniform(self.low, self.high).astype(np.float32)

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"low": self.low, "high": self.high}

    def _extra(self) -> dict:
        return {"seed": self.seed}

    @classmethod
    def _from_checkpoint(cls, manifest: dict, arrays: dict) -> RandomPolicy:
        low, high = _vector(arrays, "low", manifest), _vector(arrays, "high", manifest)
        if low.shape != high.shape or (low > high).any():
            raise CheckpointError(f"'random' policy weights: low and high must have one shape "
                                  f"and low <= high; got {low.shape} and {high.shape}")
        seed = manifest["extra"].get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise CheckpointError(f"'random' policy manifest: extra.seed must be an int, got "
                                  f"{seed!r}")
        return cls(low, high, seed=seed, **cls._common(manifest))


class ZeroPolicy(BasePolicy):
    """Always the zero action (hold the current targets in ``joint_delta`` mode)."""

    def __init__(self, action: np.ndarray, **info) -> None:
        super().__init__(**info)
        self.action = np.zeros_like(np.asarray(action, dtype=np.float32))

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        return self.action.copy()

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"action": self.action}

    @classmethod
    def _from_checkpoint(cls, manifest: dict, arrays: dict) -> ZeroPolicy:
        return cls(_vector(arrays, "action", manifest), **cls._common(manifest))


class NoTraining(Trainer):
    """A trainer that takes no env steps (``fit`` returns at once); ``_setup`` reads the env's
    action space into ``_low`` / ``_high``. Base of the reference and expert trainers."""

    def _setup(self, env_id: str, seed: int) -> None:
        env = self.make_env()
        try:
            space = env.action_space
            self._low = np.asarray(space.low, dtype=np.float32).ravel()
            self._high = np.asarray(space.high, dtype=np.float32).ravel()
        finally:
            env.close()

    def _done(self) -> bool:
        return True

    def _update(self) -> int:  # never called: _done() is True from the start
        return 0

    def _state(self) -> tuple[dict, dict]:
        return {}, {}

    def _load_state(self, arrays: dict, meta: dict) -> None:
        pass


@dataclass(frozen=True)
class RandomConfig:
    action_mode: str = "joint_delta"
    """Env action mode the actions are drawn for: joint_pos, joint_delta or keypoints."""

    def __post_init__(self) -> None:
        _check_mode(self.action_mode, ACTION_MODES)


@register
class RandomTrainer(NoTraining):
    """Uniform random actions; trains for zero steps."""

    name: ClassVar[str] = "random"
    Config: ClassVar[type] = RandomConfig
    policy_class: ClassVar[type] = RandomPolicy

    def _policy(self) -> RandomPolicy:
        return RandomPolicy(self._low, self._high, seed=self.seed, **self.policy_info())


@dataclass(frozen=True)
class ZeroConfig:
    action_mode: str = "joint_delta"
    """Env action mode: joint_delta (hold the joint targets) or keypoints (hold the keypoint
    targets); in joint_pos mode zero would mean mid-range, not hold, so it is refused."""

    def __post_init__(self) -> None:
        _check_mode(self.action_mode, ("joint_delta", "keypoints"),
                    " for the zero trainer (zero must mean 'hold')")


@register
class ZeroTrainer(NoTraining):
    """Zero actions (hold the initial targets); trains for zero steps."""

    name: ClassVar[str] = "zero"
    Config: ClassVar[type] = ZeroConfig
    policy_class: ClassVar[type] = ZeroPolicy

    def _policy(self) -> ZeroPolicy:
        return ZeroPolicy(np.zeros_like(self._low), **self.policy_info())
