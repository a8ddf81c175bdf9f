"""What the RL-baseline trainers share: config checks, the per-task config resolution and the
cores a run reports (:class:`BaselineTrainer`)."""

from __future__ import annotations

import os
from typing import ClassVar

from trainers.api import CheckpointError, Trainer

ACTION_MODES = ("joint_pos", "joint_delta")
ACTIVATIONS = ("tanh", "relu", "elu")


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def check_common(cfg) -> None:
    """Validate the fields every baseline config has (``None`` = from the task's file)."""
    if cfg.action_mode is not None and cfg.action_mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {', '.join(ACTION_MODES)} for the RL "
                         f"baselines, got {cfg.action_mode!r}")
    if cfg.activation is not None and cfg.activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got "
                         f"{cfg.activation!r}")
    if cfg.reward_type is not None and cfg.reward_type not in ("dense", "sparse"):
        raise ValueError(f"reward_type must be dense or sparse, got {cfg.reward_type!r}")
    if cfg.n_envs < 0 or cfg.torch_threads < 0:
        raise ValueError("n_envs and torch_threads must be >= 0 (0 = automatic)")
    if cfg.net_arch is not None and (not cfg.net_arch or any(int(n) < 1 for n in cfg.net_arch)):
        raise ValueError(f"net_arch must be a non-empty list of positive sizes, got "
                         f"{cfg.net_arch!r}")
    for name in ("learning_rate", "gamma"):
        v = getattr(cfg, name)
        if v is not None and not 0 < v <= 1:
            raise ValueError(f"{name} must be in (0, 1], got {v!r}")


class BaselineTrainer(Trainer):
    """Base of the RL baselines: the config as given is kept (``_given``) and each ``fit``
    resolves its ``None`` fields from ``baselines/configs/<name>.toml`` for the task (in
    ``_setup``); checkpoints hold the policy only, so ``resume`` is refused; the reported CPU
    threads are the env workers plus the learner's threads."""

    config_note: ClassVar[str] = ("fields at None take the task's value from "
                                  "baselines/configs/{name}.toml")
    _n_envs: int = 1

    def __init__(self, config=None, **overrides) -> None:
        super().__init__(config, **overrides)
        self._given = self.config  # before the task's file fills the None fields

    def fit(self, env_id, budget, seed=0, callback=None, out=None, resume=None, **kw):
        if resume is not None:
            raise CheckpointError(f"trainer {self.name!r} cannot resume: its checkpoints hold "
                                  "the policy, not the optimiser state or replay buffer")
        self.config = self._given
        return super().fit(env_id, budget, seed, callback, out, resume, **kw)

    def _learner_threads(self, requested: int) -> int:
        """torch threads for the learner: ``requested``, or 1 when envs run in worker
        processes (more only contend with them), else one per core."""
        return requested or (1 if self._n_envs > 1 else available_cores())

    def _cpu_threads(self) -> int:
        """Cores the run kept busy: env workers plus learner threads, at most those available
        (what the leaderboard's CPU threads column reports)."""
        import torch

        workers = self._n_envs if self._n_envs > 1 else 0
        return min(available_cores(), workers + torch.get_num_threads())
