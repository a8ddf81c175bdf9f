"""Stable-Baselines3 baselines as registered trainers: ``sb3_ppo``, ``sb3_sac``, ``sb3_td3`` and
``sb3_her`` (SAC with SB3's ``HerReplayBuffer`` on the ``goal_env=True`` variant, relabelling
goals with the env's own batched ``compute_reward``).

::

    dexenvs train --trainer sb3_ppo --env CubeGrasp-v2 --budget-seconds 1200
    dexenvs train --trainer sb3_sac --env CubeGrasp-v2 --budget-seconds 1200 learning_rate=1e-3

Training runs ``n_envs`` copies of the env (``SubprocVecEnv``; default one per available CPU
core), each wrapped in SB3's ``Monitor``, optionally under ``VecNormalize`` (observation
normalisation; its statistics are saved with the policy and applied at deployment). The
trainer loop (:class:`trainers.api.Trainer`) calls ``model.learn`` in chunks, so the wall-clock
and step budget, the progress output, periodic checkpoints and Ctrl-C handling are the same
as every other trainer's. After every chunk it records a learning-curve point: env steps, wall
seconds, the success rate (``info["is_success"]`` at the end of each of the last 100 training
episodes, exploration noise included) and their mean return; the policy folder keeps the curve
and the harness copies it into the result, where the leaderboard plots it.

Hyperparameters left at ``None`` come from ``baselines/configs/<trainer>.toml`` for the task
being trained (see :mod:`baselines.config`); the resolved values are what the policy folder
and the result record.

Checkpoints hold the policy (the network and normalisation statistics), not the optimiser
state or replay buffer, so ``resume=`` is not offered for these trainers.

SB3 and torch are imported when training starts, not when this module is imported (importing
:mod:`trainers` registers these names without loading them).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import numpy as np

from baselines import config as hyper
from baselines.common import ACTION_MODES, BaselineTrainer, available_cores, check_common
from baselines.sb3.policy import SB3Policy, policy_kwargs
from trainers.api import TRAINING_SEED_LIMIT, register

logger = logging.getLogger("trainers")

def _make_env(env_id: str, kwargs: dict):
    import gymnasium as gym

    import dexenvs  # noqa: F401  (registers the ids in a fresh subprocess)

    return gym.make(env_id, **kwargs)


# ------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class SB3Config:
    action_mode: str | None = None
    """Env action mode: joint_pos or joint_delta (None: the task's config file)."""
    n_envs: int = 0
    """Parallel training envs (SubprocVecEnv); 0 = one per available CPU core, 1 = in-process."""
    normalize_obs: bool | None = None
    """Normalise observations with running statistics (VecNormalize); saved with the policy."""
    learning_rate: float | None = None
    """Adam learning rate."""
    gamma: float | None = None
    """Discount factor."""
    net_arch: tuple[int, ...] | None = None
    """Hidden layer sizes of the policy (and value/critic) networks."""
    activation: str | None = None
    """Hidden activation: tanh, relu or elu."""
    reward_type: str | None = None
    """Env reward: dense or sparse."""
    torch_threads: int = 0
    """torch intra-op threads in the learner; 0 = 1 when the envs run in subprocesses (more
    threads only contend with them: 490 vs 320 env steps/s measured here), else one per core."""
    device: str = "cpu"
    """torch device of the networks."""

    def check(self) -> None:
        check_common(self)

    def __post_init__(self) -> None:
        self.check()


@dataclass(frozen=True)
class PPOConfig(SB3Config):
    n_steps: int | None = None
    """Rollout length per env between updates."""
    batch_size: int | None = None
    """Minibatch size."""
    n_epochs: int | None = None
    """Passes over each rollout."""
    gae_lambda: float | None = None
    """GAE lambda."""
    clip_range: float | None = None
    """PPO clipping parameter."""
    ent_coef: float | None = None
    """Entropy bonus coefficient."""
    vf_coef: float | None = None
    """Value loss coefficient."""
    max_grad_norm: float | None = None
    """Gradient clipping norm."""
    target_kl: float | None = None
    """Stop an update's epochs early past this KL (None: never)."""
    log_std_init: float | None = None
    """Initial log standard deviation of the Gaussian policy."""
    normalize_reward: bool | None = None
    """Scale rewards by a running estimate of the return's standard deviation."""


@dataclass(frozen=True)
class OffPolicyConfig(SB3Config):
    buffer_size: int | None = None
    """Replay buffer capacity (transitions)."""
    learning_starts: int | None = None
    """Env steps of uniformly random actions before learning starts."""
    batch_size: int | None = None
    """Minibatch size per gradient step."""
    tau: float | None = None
    """Target network soft-update rate."""
    train_freq: int | None = None
    """Collect this many vector steps between training phases."""
    gradient_steps: int | None = None
    """Gradient steps per training phase."""
    chunk_steps: int = 2000
    """Env steps per model.learn call (the budget is checked between chunks)."""


@dataclass(frozen=True)
class SACConfig(OffPolicyConfig):
    ent_coef: str | None = None
    """Entropy coefficient: "auto", "auto_<init>" or a number as text."""


@dataclass(frozen=True)
class TD3Config(OffPolicyConfig):
    action_noise: float | None = None
    """Std of the Gaussian exploration noise on actions in [-1, 1]."""
    policy_delay: int | None = None
    """Actor updates once per this many critic updates."""
    target_policy_noise: float | None = None
    """Std of the target policy smoothing noise."""
    target_noise_clip: float | None = None
    """Clip of the target policy smoothing noise."""


@dataclass(frozen=True)
class HERConfig(SACConfig):
    n_sampled_goal: int | None = None
    """Relabelled goals per real transition."""
    goal_selection_strategy: str | None = None
    """HER goal selection: future, final or episode."""


_OPTIONAL = frozenset({"target_kl"})


# ------------------------------------------------------------------------------- trainers
def _deadline(seconds: float | None):
    """An SB3 callback that ends ``model.learn`` once ``seconds`` have passed (None: never),
    so a wall-clock budget is not overrun by a whole rollout or chunk. PPO then drops the
    partial rollout (it never trains on it); the steps it took still count."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Deadline(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.end = None if seconds is None else time.perf_counter() + seconds

        def _on_step(self) -> bool:
            return self.end is None or time.perf_counter() < self.end

    return Deadline()


class SB3Trainer(BaselineTrainer):
    """Shared loop of the SB3 baselines (subclasses name the algorithm and its kwargs)."""

    algo: ClassVar[str]
    goal_env: ClassVar[bool] = False

    # -- pieces subclasses provide
    def _algo_kwargs(self, cfg) -> dict:
        raise NotImplementedError

    def _chunk(self, cfg, n_envs: int) -> int:
        raise NotImplementedError

    # -- the Trainer hooks
    def _setup(self, env_id: str, seed: int) -> None:
        import torch
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

        from baselines.sb3.policy import algo_class

        self._t0 = time.perf_counter() - float(self.usage["wall_seconds"])
        cfg = hyper.resolve(self._given, self.name, env_id, _OPTIONAL)
        cfg.check()
        self.config = cfg
        kwargs = {"reward_type": cfg.reward_type, **self.env_kwargs}
        if self.goal_env:
            if kwargs.get("goal_env") is False:
                raise ValueError(f"{self.name} trains on the goal_env=True variant; do not "
                                 "pass goal_env=False")
            kwargs["goal_env"] = True
        self.env_kwargs = kwargs
        n_envs = cfg.n_envs or available_cores()
        self._n_envs = n_envs
        torch.set_num_threads(self._learner_threads(cfg.torch_threads))
        base_seed = int(self.rng.integers(TRAINING_SEED_LIMIT - n_envs))
        factory = partial(_make_env, env_id, {"action_mode": cfg.action_mode, **kwargs})
        vec = make_vec_env(factory, n_envs=n_envs, seed=base_seed,
                           vec_env_cls=SubprocVecEnv if n_envs > 1 else DummyVecEnv)
        self._vec_normalize = None
        if cfg.normalize_obs or getattr(cfg, "normalize_reward", False):
            keys = ["observation", "desired_goal", "achieved_goal"] if self.goal_env else None
            vec = VecNormalize(vec, norm_obs=bool(cfg.normalize_obs),
                               norm_reward=bool(getattr(cfg, "normalize_reward", False)),
                               gamma=cfg.gamma, norm_obs_keys=keys)
            self._vec_normalize = vec
        self._vec = vec
        policy = "MultiInputPolicy" if self.goal_env else "MlpPolicy"
        self.model = algo_class(self.algo)(
            policy, vec, learning_rate=cfg.learning_rate, gamma=cfg.gamma,
            policy_kwargs=policy_kwargs(self.algo, self._net(cfg)), seed=base_seed,
            device=cfg.device, verbose=0, **self._algo_kwargs(cfg))
        # a logger with no outputs: SB3's default one makes an empty SB3-<date> folder in the
        # temp directory on every learn call (the progress and curve come from this trainer)
        from stable_baselines3.common.logger import Logger

        self.model.set_logger(Logger(folder=None, output_formats=[]))
        self._chunk_steps = self._chunk(cfg, n_envs)
        self._curve: list[dict] = []

    def _net(self, cfg) -> dict:
        net = {"net_arch": [int(n) for n in cfg.net_arch], "activation": cfg.activation}
        if self.algo == "ppo":
            net["log_std_init"] = float(cfg.log_std_init)
        return net

    def _update(self) -> int:
        model = self.model
        before = model.num_timesteps
        chunk = self._chunk_steps
        if self.remaining_steps is not None:
            chunk = max(1, min(chunk, self.remaining_steps))
        model.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False,
                    callback=_deadline(self.remaining_seconds))
        taken = model.num_timesteps - before
        self._record(model.num_timesteps)
        return int(taken)

    def _record(self, env_steps: int) -> None:
        model = self.model
        success = (float(np.mean(model.ep_success_buffer)) if model.ep_success_buffer
                   else None)
        returns = [ep["r"] for ep in model.ep_info_buffer]
        point = {"env_steps": int(env_steps),
                 "wall_seconds": round(time.perf_counter() - self._t0, 3),
                 "success_at_end": success,
                 "mean_return": float(np.mean(returns)) if returns else None,
                 "episodes": len(returns)}
        self._curve.append(point)
        self.metrics = {k: v for k, v in (("success", success),
                                          ("return", point["mean_return"])) if v is not None}

    def _policy(self) -> SB3Policy:
        return self.policy_class.from_model(
            self.model, self.algo, self._net(self.config), vec_normalize=self._vec_normalize,
            learning_curve=[dict(p) for p in self._curve], **self.policy_info())

    def _teardown(self) -> None:
        vec = getattr(self, "_vec", None)
        if vec is not None:
            vec.close()
            self._vec = None


class _PPOPolicy(SB3Policy):
    """Deterministic actions of an ``sb3_ppo`` policy (the Gaussian's mean)."""


class _SACPolicy(SB3Policy):
    """Deterministic actions of an ``sb3_sac`` policy (tanh of the Gaussian's mean)."""


class _TD3Policy(SB3Policy):
    """Actions of an ``sb3_td3`` actor."""


class _HERPolicy(SB3Policy):
    """Deterministic actions of an ``sb3_her`` policy (goal_env observations)."""


@register
class PPOTrainer(SB3Trainer):
    """Stable-Baselines3 PPO (clipped surrogate, GAE) on SubprocVecEnv."""

    name: ClassVar[str] = "sb3_ppo"
    Config: ClassVar[type] = PPOConfig
    policy_class: ClassVar[type] = _PPOPolicy
    algo: ClassVar[str] = "ppo"

    def _algo_kwargs(self, cfg) -> dict:
        return {"n_steps": cfg.n_steps, "batch_size": cfg.batch_size, "n_epochs": cfg.n_epochs,
                "gae_lambda": cfg.gae_lambda, "clip_range": cfg.clip_range,
                "ent_coef": cfg.ent_coef, "vf_coef": cfg.vf_coef,
                "max_grad_norm": cfg.max_grad_norm, "target_kl": cfg.target_kl}

    def _chunk(self, cfg, n_envs: int) -> int:
        return cfg.n_steps * n_envs  # one rollout and its update per chunk


class _OffPolicyTrainer(SB3Trainer):
    def _common_kwargs(self, cfg) -> dict:
        return {"buffer_size": cfg.buffer_size, "learning_starts": cfg.learning_starts,
                "batch_size": cfg.batch_size, "tau": cfg.tau,
                "train_freq": cfg.train_freq, "gradient_steps": cfg.gradient_steps}

    def _chunk(self, cfg, n_envs: int) -> int:
        return max(cfg.chunk_steps, n_envs * cfg.train_freq)


@register
class SACTrainer(_OffPolicyTrainer):
    """Stable-Baselines3 SAC (automatic entropy tuning by default)."""

    name: ClassVar[str] = "sb3_sac"
    Config: ClassVar[type] = SACConfig
    policy_class: ClassVar[type] = _SACPolicy
    algo: ClassVar[str] = "sac"

    def _algo_kwargs(self, cfg) -> dict:
        ent = cfg.ent_coef
        try:
            ent = float(ent)
        except ValueError:
            pass
        return {**self._common_kwargs(cfg), "ent_coef": ent}


@register
class TD3Trainer(_OffPolicyTrainer):
    """Stable-Baselines3 TD3 with Gaussian exploration noise."""

    name: ClassVar[str] = "sb3_td3"
    Config: ClassVar[type] = TD3Config
    policy_class: ClassVar[type] = _TD3Policy
    algo: ClassVar[str] = "td3"

    def _algo_kwargs(self, cfg) -> dict:
        from stable_baselines3.common.noise import NormalActionNoise

        env = self._vec
        dim = env.action_space.shape[0]
        noise = NormalActionNoise(np.zeros(dim), np.full(dim, cfg.action_noise))
        return {**self._common_kwargs(cfg), "action_noise": noise,
                "policy_delay": cfg.policy_delay,
                "target_policy_noise": cfg.target_policy_noise,
                "target_noise_clip": cfg.target_noise_clip}


@register
class HERTrainer(SACTrainer):
    """SAC with Hindsight Experience Replay on the env's ``goal_env=True`` variant."""

    name: ClassVar[str] = "sb3_her"
    Config: ClassVar[type] = HERConfig
    policy_class: ClassVar[type] = _HERPolicy
    goal_env: ClassVar[bool] = True

    def _algo_kwargs(self, cfg) -> dict:
        from stable_baselines3 import HerReplayBuffer

        if cfg.goal_selection_strategy not in ("future", "final", "episode"):
            raise ValueError(f"goal_selection_strategy must be future, final or episode, got "
                             f"{cfg.goal_selection_strategy!r}")
        return {**super()._algo_kwargs(cfg), "replay_buffer_class": HerReplayBuffer,
                "replay_buffer_kwargs": {"n_sampled_goal": cfg.n_sampled_goal,
                                         "goal_selection_strategy":
                                             cfg.goal_selection_strategy}}


TRAINERS = (PPOTrainer, SACTrainer, TD3Trainer, HERTrainer)
__all__ = ["ACTION_MODES", "TRAINERS", "HERTrainer", "PPOTrainer", "SACTrainer", "SB3Policy",
           "TD3Trainer", "available_cores"]
