"""PPO built from torchrl's own parts, as trainer ``torchrl_ppo``.

::

    dexenvs train --trainer torchrl_ppo --env CubeGrasp-v2 --budget-seconds 1200

The pieces are torchrl's: ``GymEnv`` (the env through its Gym wrapper, ``is_success`` read from
``info`` into the tensordict), ``ParallelEnv`` (one worker process per env), a
``TransformedEnv`` with ``ObservationNorm`` (statistics from a short rollout of the untrained
policy, as torchrl's PPO tutorial does, then frozen; they are saved with the policy),
``StepCounter`` and ``RewardSum``; a ``ProbabilisticActor`` with a ``TanhNormal`` head and a
``ValueOperator``; the ``Collector``; ``GAE``; ``ClipPPOLoss``; and a ``ReplayBuffer`` with
``SamplerWithoutReplacement`` for the minibatch epochs. The training loop is
:class:`trainers.api.Trainer`'s (budget, progress, checkpoints); one ``_update`` is one
collected batch and its epochs.

Deployment is deterministic: ``tanh`` of the Gaussian's location (the median of the TanhNormal
action distribution), after the saved observation normalisation.

Hyperparameters left at ``None`` come from ``baselines/configs/torchrl_ppo.toml``.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from baselines import config as hyper
from baselines.common import ACTIVATIONS, BaselineTrainer, available_cores, check_common
from trainers.api import TRAINING_SEED_LIMIT, BasePolicy, CheckpointError, register


def _activation(name: str):
    from baselines.sb3.policy import activation_class

    return activation_class(name)


def _actor_mlp(obs_dim: int, act_dim: int, net_arch, activation: str):
    from torchrl.modules import MLP

    return MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=list(net_arch),
               activation_class=_activation(activation))


def _gym_env(env_id: str, kwargs: dict):
    from torchrl.envs import GymEnv
    from torchrl.envs.gym_like import default_info_dict_reader

    import dexenvs  # noqa: F401  (registers the ids in a worker process)

    class SuccessReader(default_info_dict_reader):
        """``info["is_success"]`` (a Python bool) as a float32 entry of the tensordict
        (torchrl's default reader expects numpy values)."""

        def __call__(self, info_dict, tensordict):
            info = {"is_success": np.float32(bool(info_dict.get("is_success", False)))}
            return super().__call__(info, tensordict)

    env = GymEnv(env_id, **kwargs)
    env.set_info_dict_reader(SuccessReader(["is_success"]))
    return env


@dataclass(frozen=True)
class TorchRLPPOConfig:
    action_mode: str | None = None
    """Env action mode: joint_pos or joint_delta (None: the task's config file)."""
    reward_type: str | None = None
    """Env reward: dense or sparse."""
    n_envs: int = 0
    """Parallel envs (torchrl ParallelEnv workers); 0 = one per available core, 1 = in-process."""
    frames_per_batch: int | None = None
    """Env steps collected (over all envs) per update."""
    minibatch_size: int | None = None
    """Minibatch size of the PPO epochs."""
    n_epochs: int | None = None
    """Passes over each batch."""
    learning_rate: float | None = None
    """Adam learning rate."""
    gamma: float | None = None
    """Discount factor."""
    gae_lambda: float | None = None
    """GAE lambda."""
    clip_epsilon: float | None = None
    """PPO clipping parameter."""
    entropy_coef: float | None = None
    """Entropy bonus coefficient."""
    critic_coef: float | None = None
    """Value loss coefficient."""
    max_grad_norm: float | None = None
    """Gradient clipping norm."""
    net_arch: tuple[int, ...] | None = None
    """Hidden layer sizes of the actor and the critic."""
    activation: str | None = None
    """Hidden activation: tanh, relu or elu."""
    normalize_obs: bool | None = None
    """Normalise observations (ObservationNorm, statistics from an initial rollout)."""
    norm_init_steps: int | None = None
    """Env steps (per env) of the initial rollout that sets the normalisation statistics."""
    torch_threads: int = 0
    """torch intra-op threads in the learner; 0 = 1 with worker processes, else one per core."""

    def __post_init__(self) -> None:
        check_common(self)
        for name in ("frames_per_batch", "minibatch_size", "n_epochs", "norm_init_steps"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be >= 1, got {v!r}")


class TorchRLPPOPolicy(BasePolicy):
    """Deterministic actions (``tanh`` of the location) of a ``torchrl_ppo`` actor."""

    def __init__(self, *, net_arch, activation: str, obs_dim: int, act_dim: int,
                 weights: dict[str, np.ndarray], obs_loc=None, obs_scale=None,
                 learning_curve: list | None = None, **info) -> None:
        super().__init__(**info)
        self.net_arch = [int(n) for n in net_arch]
        self.activation = activation
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.weights = {k: np.asarray(v) for k, v in weights.items()}
        self.obs_loc = None if obs_loc is None else np.asarray(obs_loc, np.float32)
        self.obs_scale = None if obs_scale is None else np.asarray(obs_scale, np.float32)
        self.learning_curve = list(learning_curve or [])
        self._mlp = None

    def _build(self):
        if self._mlp is not None:
            return self._mlp
        import torch

        mlp = _actor_mlp(self.obs_dim, self.act_dim, self.net_arch, self.activation)
        state = mlp.state_dict()
        if set(state) != set(self.weights) or any(
                tuple(state[k].shape) != tuple(self.weights[k].shape) for k in state):
            raise CheckpointError(
                f"torchrl_ppo weights do not fit an MLP {self.obs_dim} -> {self.net_arch} -> "
                f"{2 * self.act_dim}: expected {sorted(state)}, got {sorted(self.weights)}")
        mlp.load_state_dict({k: torch.as_tensor(v) for k, v in self.weights.items()})
        mlp.eval()
        self._mlp = mlp
        return mlp

    def reset(self, seed: int | None = None) -> None:
        """Deterministic policy: nothing to reset."""

    def act(self, obs) -> np.ndarray:
        import torch

        a = np.asarray(obs, np.float32)
        if a.shape != (self.obs_dim,):
            raise ValueError(f"observation has shape {a.shape}, expected ({self.obs_dim},)")
        if self.obs_loc is not None:
            a = (a - self.obs_loc) / self.obs_scale
        with torch.no_grad():
            out = self._build()(torch.as_tensor(a))
        return np.tanh(out[: self.act_dim].numpy()).astype(np.float32)

    def _arrays(self) -> dict[str, np.ndarray]:
        out = {f"actor/{k}": v for k, v in self.weights.items()}
        if self.obs_loc is not None:
            out["obs_loc"], out["obs_scale"] = self.obs_loc, self.obs_scale
        return out

    def _extra(self) -> dict:
        return {"net_arch": self.net_arch, "activation": self.activation,
                "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "learning_curve": self.learning_curve}

    @classmethod
    def _from_checkpoint(cls, manifest: dict, arrays: dict) -> TorchRLPPOPolicy:
        extra = manifest["extra"]
        try:
            net_arch, activation = list(extra["net_arch"]), extra["activation"]
            obs_dim, act_dim = int(extra["obs_dim"]), int(extra["act_dim"])
        except (KeyError, TypeError, ValueError):
            raise CheckpointError("torchrl_ppo manifest: extra needs net_arch, activation, "
                                  "obs_dim and act_dim") from None
        if activation not in ACTIVATIONS:
            raise CheckpointError(f"torchrl_ppo manifest: activation must be one of "
                                  f"{', '.join(ACTIVATIONS)}, got {activation!r}")
        weights = {k[len("actor/"):]: v for k, v in arrays.items() if k.startswith("actor/")}
        loc, scale = arrays.get("obs_loc"), arrays.get("obs_scale")
        if (loc is None) != (scale is None) or (
                loc is not None and (loc.shape != (obs_dim,) or scale.shape != (obs_dim,)
                                     or not (scale > 0).all())):
            raise CheckpointError(f"torchrl_ppo weights: obs_loc and obs_scale must both be "
                                  f"({obs_dim},) arrays with scale > 0, or both absent")
        policy = cls(net_arch=net_arch, activation=activation, obs_dim=obs_dim,
                     act_dim=act_dim, weights=weights, obs_loc=loc, obs_scale=scale,
                     learning_curve=extra.get("learning_curve"), **cls._common(manifest))
        policy._build()
        return policy


@register
class TorchRLPPOTrainer(BaselineTrainer):
    """PPO from torchrl's components (ParallelEnv, Collector, GAE, ClipPPOLoss)."""

    name: ClassVar[str] = "torchrl_ppo"
    Config: ClassVar[type] = TorchRLPPOConfig
    policy_class: ClassVar[type] = TorchRLPPOPolicy

    def _setup(self, env_id: str, seed: int) -> None:
        import torch
        from tensordict.nn import TensorDictModule
        from torchrl.collectors import Collector
        from torchrl.data import LazyTensorStorage, ReplayBuffer
        from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
        from torchrl.envs import (
            Compose,
            EnvCreator,
            ObservationNorm,
            ParallelEnv,
            RewardSum,
            StepCounter,
            TransformedEnv,
        )
        from torchrl.modules import (
            MLP,
            NormalParamExtractor,
            ProbabilisticActor,
            TanhNormal,
            ValueOperator,
        )
        from torchrl.objectives import ClipPPOLoss
        from torchrl.objectives.value import GAE

        self._t0 = time.perf_counter() - float(self.usage["wall_seconds"])
        cfg = hyper.resolve(self._given, self.name, env_id)
        self.config = cfg
        self.env_kwargs = {"reward_type": cfg.reward_type, **self.env_kwargs}
        n_envs = cfg.n_envs or available_cores()
        self._n_envs = n_envs
        torch.set_num_threads(self._learner_threads(cfg.torch_threads))
        torch.manual_seed(seed)
        kwargs = {"action_mode": cfg.action_mode, **self.env_kwargs}

        def make_base():
            return _gym_env(env_id, kwargs)

        base = ParallelEnv(n_envs, EnvCreator(make_base)) if n_envs > 1 else make_base()
        transforms = [StepCounter(), RewardSum()]
        norm = None
        if cfg.normalize_obs:
            norm = ObservationNorm(in_keys=["observation"], standard_normal=True)
            transforms.insert(0, norm)
        env = TransformedEnv(base, Compose(*transforms))
        self._env = env
        env.set_seed(int(self.rng.integers(TRAINING_SEED_LIMIT - n_envs)))
        if norm is not None:
            dims = (0, 1) if n_envs > 1 else 0
            norm.init_stats(num_iter=cfg.norm_init_steps, reduce_dim=dims,
                            cat_dim=dims[-1] if n_envs > 1 else 0)
            norm.scale.data.clamp_(min=1e-3)  # constant observation entries stay finite
        self._norm = norm
        obs_dim = env.observation_spec["observation"].shape[-1]
        act_dim = env.action_spec.shape[-1]
        self._dims = (int(obs_dim), int(act_dim))
        act = _activation(cfg.activation)
        self._actor_net = _actor_mlp(obs_dim, act_dim, cfg.net_arch, cfg.activation)
        actor = ProbabilisticActor(
            TensorDictModule(torch.nn.Sequential(self._actor_net, NormalParamExtractor()),
                             in_keys=["observation"], out_keys=["loc", "scale"]),
            spec=env.action_spec, in_keys=["loc", "scale"], distribution_class=TanhNormal,
            distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True)
        critic = ValueOperator(MLP(in_features=obs_dim, out_features=1,
                                   num_cells=list(cfg.net_arch), activation_class=act),
                               in_keys=["observation"])
        self._collector = Collector(env, actor, frames_per_batch=cfg.frames_per_batch,
                                    total_frames=-1, auto_register_policy_transforms=False)
        self._iter = iter(self._collector)
        self._gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic,
                        average_gae=True)
        self._loss = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon,
                                 entropy_bonus=cfg.entropy_coef > 0,
                                 entropy_coeff=cfg.entropy_coef, critic_coeff=cfg.critic_coef,
                                 loss_critic_type="smooth_l1")
        self._optim = torch.optim.Adam(self._loss.parameters(), lr=cfg.learning_rate)
        self._buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.frames_per_batch),
                                    sampler=SamplerWithoutReplacement(),
                                    batch_size=cfg.minibatch_size)
        self._returns: collections.deque = collections.deque(maxlen=100)
        self._success: collections.deque = collections.deque(maxlen=100)
        self._curve: list[dict] = []
        self._steps = int(self.usage["env_steps"])
        self._deadline: float | None = None
        self._timing = {"collect": 0.0, "learn": 0.0}

    def _done(self) -> bool:
        """Stop when the next batch would not finish within the time budget (a batch cannot
        be cut short without wasting it), so the budget is not overrun by a whole batch."""
        duration = self._timing["collect"] + self._timing["learn"]
        return self._deadline is not None and time.perf_counter() + duration > self._deadline

    def _update(self) -> int:
        import torch

        cfg = self.config
        t_start = time.perf_counter()
        if self._deadline is None and self.remaining_seconds is not None:
            self._deadline = t_start + self.remaining_seconds
        data = next(self._iter)
        t_collected = time.perf_counter()
        done = data["next", "done"].squeeze(-1)
        if done.any():
            self._returns.extend(data["next", "episode_reward"][done].squeeze(-1).tolist())
            succ = data["next", "is_success"][done]
            self._success.extend(succ.reshape(-1).float().tolist())
        for _ in range(cfg.n_epochs):
            with torch.no_grad():
                self._gae(data)
            self._buffer.extend(data.reshape(-1))
            for _ in range(max(1, cfg.frames_per_batch // cfg.minibatch_size)):
                batch = self._buffer.sample()
                losses = self._loss(batch)
                loss = (losses["loss_objective"] + losses["loss_critic"]
                        + losses.get("loss_entropy", torch.zeros(())))
                self._optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self._loss.parameters(), cfg.max_grad_norm)
                self._optim.step()
        now = time.perf_counter()
        self._timing = {"collect": t_collected - t_start, "learn": now - t_collected}
        n = int(data.numel())
        self._steps += n
        point = {"env_steps": self._steps,
                 "wall_seconds": round(time.perf_counter() - self._t0, 3),
                 "success_at_end": float(np.mean(self._success)) if self._success else None,
                 "mean_return": float(np.mean(self._returns)) if self._returns else None,
                 "episodes": len(self._returns)}
        self._curve.append(point)
        self.metrics = {k: v for k, v in (("success", point["success_at_end"]),
                                          ("return", point["mean_return"])) if v is not None}
        return n

    def _policy(self) -> TorchRLPPOPolicy:
        weights = {k: v.detach().cpu().numpy().copy()
                   for k, v in self._actor_net.state_dict().items()}
        loc = scale = None
        if self._norm is not None:
            loc = self._norm.loc.detach().cpu().numpy().reshape(-1).copy()
            scale = self._norm.scale.detach().cpu().numpy().reshape(-1).copy()
        obs_dim, act_dim = self._dims
        return TorchRLPPOPolicy(net_arch=self.config.net_arch,
                                activation=self.config.activation, obs_dim=obs_dim,
                                act_dim=act_dim, weights=weights, obs_loc=loc, obs_scale=scale,
                                learning_curve=[dict(p) for p in self._curve],
                                **self.policy_info())

    def _teardown(self) -> None:
        collector = getattr(self, "_collector", None)
        if collector is not None:
            collector.shutdown()
            self._collector = None
        env = getattr(self, "_env", None)
        if env is not None:
            if not env.is_closed:
                env.close()
            self._env = None
