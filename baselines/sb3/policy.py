"""The policy the Stable-Baselines3 trainers save: the SB3 network's weights plus the
observation-normalisation statistics, in a dexenvs policy folder.

Nothing is unpickled on load: SB3's own ``model.save`` zip holds cloudpickled objects, so the
folder stores instead the ``state_dict`` tensors as plain arrays (``net/<name>``), the running
mean and variance of ``VecNormalize`` (``obs_mean/<key>``, ``obs_var/<key>``) and, as JSON in
the manifest, the algorithm, the network shape and the observation layout. Loading rebuilds
the SB3 policy class with that shape and loads the arrays into it (every expected tensor must
be present with its shape). Actions are the deterministic ones (the Gaussian mean for PPO,
``tanh`` of the mean for SAC, the actor's output for TD3).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.common import ACTIVATIONS
from trainers.api import BasePolicy, CheckpointError

ALGOS = ("ppo", "sac", "td3")
_SINGLE = "obs"  # the key a plain Box observation's statistics are stored under


def activation_class(name: str):
    from torch import nn

    table = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
    if name not in table:
        raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {name!r}")
    return table[name]


def algo_class(algo: str):
    import stable_baselines3 as sb3

    table = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}
    if algo not in table:
        raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {algo!r}")
    return table[algo]


def space_layout(space) -> dict[str, Any]:
    """JSON description of a Box or Dict-of-Box observation space (shapes only)."""
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        return {"type": "dict", "keys": {k: list(s.shape) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "box", "shape": list(space.shape)}
    raise TypeError(f"the SB3 baselines support Box and Dict observation spaces, got {space}")


def _space_from_layout(layout: dict):
    from gymnasium import spaces

    def box(shape):
        return spaces.Box(-np.inf, np.inf, shape=tuple(int(n) for n in shape), dtype=np.float32)

    if layout.get("type") == "dict" and isinstance(layout.get("keys"), dict):
        return spaces.Dict({k: box(v) for k, v in layout["keys"].items()})
    if layout.get("type") == "box" and isinstance(layout.get("shape"), list):
        return box(layout["shape"])
    raise CheckpointError(f"sb3 policy manifest: extra.observation must be "
                          f"{{'type': 'box', 'shape': [...]}} or {{'type': 'dict', 'keys': "
                          f"{{...}}}}, got {layout!r}")


def build_policy(algo: str, obs_layout: dict, act_low, act_high, net: dict):
    """A fresh SB3 policy module (no env needed) of the given algorithm and shape."""
    from gymnasium import spaces

    obs_space = _space_from_layout(obs_layout)
    act_space = spaces.Box(np.asarray(act_low, np.float32), np.asarray(act_high, np.float32),
                           dtype=np.float32)
    cls = algo_class(algo)
    alias = "MultiInputPolicy" if isinstance(obs_space, spaces.Dict) else "MlpPolicy"
    policy_cls = cls.policy_aliases[alias]
    kwargs = policy_kwargs(algo, net)
    return policy_cls(obs_space, act_space, lambda _: 0.0, **kwargs)


def policy_kwargs(algo: str, net: dict) -> dict:
    """SB3 ``policy_kwargs`` from the JSON network description ``net``."""
    arch = [int(n) for n in net["net_arch"]]
    kwargs: dict[str, Any] = {"activation_fn": activation_class(net["activation"])}
    if algo == "ppo":
        kwargs["net_arch"] = {"pi": arch, "vf": arch}
        kwargs["log_std_init"] = float(net.get("log_std_init", 0.0))
        kwargs["ortho_init"] = bool(net.get("ortho_init", True))
    else:
        kwargs["net_arch"] = arch
    return kwargs


def saved_keys(algo: str, state_dict) -> list[str]:
    """The tensors a policy folder keeps: all of PPO's actor-critic, only the actor of the
    off-policy algorithms (critics are training state, not policy)."""
    if algo == "ppo":
        return list(state_dict)
    return [k for k in state_dict if k.startswith("actor.")]


class SB3Policy(BasePolicy):
    """Deterministic actions of a trained SB3 network, with the training run's observation
    normalisation applied first.

    Built by the ``sb3_*`` trainers (``from_model``) or loaded from a policy folder."""

    def __init__(self, *, algo: str, net: dict, observation: dict, act_low, act_high,
                 weights: dict[str, np.ndarray], obs_stats: dict | None = None,
                 learning_curve: list | None = None, **info) -> None:
        super().__init__(**info)
        if algo not in ALGOS:
            raise ValueError(f"algo must be one of {', '.join(ALGOS)}, got {algo!r}")
        self.algo, self.net, self.observation = algo, dict(net), dict(observation)
        self.act_low = np.asarray(act_low, np.float32)
        self.act_high = np.asarray(act_high, np.float32)
        self.weights = {k: np.asarray(v) for k, v in weights.items()}
        self.obs_stats = obs_stats  # {"mean": {key: arr}, "var": {...}, "clip", "epsilon"}
        self.learning_curve = list(learning_curve or [])
        self._module = None

    # -- building
    @classmethod
    def from_model(cls, model, algo: str, net: dict, vec_normalize=None, learning_curve=None,
                   **info) -> SB3Policy:
        """Snapshot an SB3 model (and its ``VecNormalize``, if any) into a policy."""
        state = model.policy.state_dict()
        weights = {k: state[k].detach().cpu().numpy().copy() for k in saved_keys(algo, state)}
        obs_stats = None
        if vec_normalize is not None and vec_normalize.norm_obs:
            rms = vec_normalize.obs_rms
            if isinstance(rms, dict):
                mean = {k: np.asarray(r.mean, np.float64).copy() for k, r in rms.items()}
                var = {k: np.asarray(r.var, np.float64).copy() for k, r in rms.items()}
            else:
                mean = {_SINGLE: np.asarray(rms.mean, np.float64).copy()}
                var = {_SINGLE: np.asarray(rms.var, np.float64).copy()}
            obs_stats = {"mean": mean, "var": var, "clip": float(vec_normalize.clip_obs),
                         "epsilon": float(vec_normalize.epsilon)}
        space = model.action_space
        return cls(algo=algo, net=net, observation=space_layout(model.observation_space),
                   act_low=space.low, act_high=space.high, weights=weights,
                   obs_stats=obs_stats, learning_curve=learning_curve, **info)

    def _build(self):
        if self._module is not None:
            return self._module
        import torch

        module = build_policy(self.algo, self.observation, self.act_low, self.act_high,
                              self.net)
        state = module.state_dict()
        expected = saved_keys(self.algo, state)
        missing = [k for k in expected if k not in self.weights]
        extra = [k for k in self.weights if k not in state]
        wrong = [k for k in expected if k in self.weights
                 and tuple(self.weights[k].shape) != tuple(state[k].shape)]
        if missing or extra or wrong:
            raise CheckpointError(
                f"sb3 {self.algo} policy weights do not fit the network {self.net}: "
                f"missing {missing[:4]}, unexpected {extra[:4]}, wrong shape {wrong[:4]}")
        state.update({k: torch.as_tensor(self.weights[k]) for k in expected})
        module.load_state_dict(state)
        module.set_training_mode(False)
        self._module = module
        return module

    # -- acting
    def reset(self, seed: int | None = None) -> None:
        """Deterministic policy: nothing to reset."""

    def _normalize(self, obs):
        if isinstance(obs, dict):
            if self.observation.get("type") != "dict":
                raise ValueError("this policy was trained on Box observations, got a dict")
            keys = self.observation["keys"]
            if set(obs) != set(keys):
                raise ValueError(f"observation keys {sorted(obs)} do not match the trained "
                                 f"ones {sorted(keys)}")
            out = {}
            for k, shape in keys.items():
                a = np.asarray(obs[k], np.float32)
                if a.shape != tuple(shape):
                    raise ValueError(f"observation[{k!r}] has shape {a.shape}, expected "
                                     f"{tuple(shape)}")
                out[k] = self._scale(k, a)
            return out
        if self.observation.get("type") != "box":
            raise ValueError("this policy was trained on dict (goal_env) observations, got "
                             f"an array of shape {np.shape(obs)}")
        a = np.asarray(obs, np.float32)
        if a.shape != tuple(self.observation["shape"]):
            raise ValueError(f"observation has shape {a.shape}, expected "
                             f"{tuple(self.observation['shape'])}")
        return self._scale(_SINGLE, a)

    def _scale(self, key: str, a: np.ndarray) -> np.ndarray:
        s = self.obs_stats
        if s is None or key not in s["mean"]:
            return a
        z = (a - s["mean"][key]) / np.sqrt(s["var"][key] + s["epsilon"])
        return np.clip(z, -s["clip"], s["clip"]).astype(np.float32)

    def act(self, obs) -> np.ndarray:
        module = self._build()
        action, _ = module.predict(self._normalize(obs), deterministic=True)
        return np.clip(np.asarray(action, np.float32).reshape(self.act_low.shape),
                       self.act_low, self.act_high)

    # -- saving
    def _arrays(self) -> dict[str, np.ndarray]:
        out = {f"net/{k}": v for k, v in self.weights.items()}
        out["act_low"], out["act_high"] = self.act_low, self.act_high
        if self.obs_stats is not None:
            for k in self.obs_stats["mean"]:
                out[f"obs_mean/{k}"] = self.obs_stats["mean"][k]
                out[f"obs_var/{k}"] = self.obs_stats["var"][k]
        return out

    def _extra(self) -> dict:
        extra = {"algo": self.algo, "net": self.net, "observation": self.observation,
                 "learning_curve": self.learning_curve}
        if self.obs_stats is not None:
            extra["obs_norm"] = {"clip": self.obs_stats["clip"],
                                 "epsilon": self.obs_stats["epsilon"]}
        return extra

    @classmethod
    def _from_checkpoint(cls, manifest: dict, arrays: dict) -> SB3Policy:
        extra = manifest["extra"]
        algo, net = extra.get("algo"), extra.get("net")
        if algo not in ALGOS:
            raise CheckpointError(f"sb3 policy manifest: extra.algo must be one of "
                                  f"{', '.join(ALGOS)}, got {algo!r}")
        if not (isinstance(net, dict) and isinstance(net.get("net_arch"), list)
                and net.get("activation") in ACTIVATIONS):
            raise CheckpointError(f"sb3 policy manifest: extra.net must hold net_arch (a list) "
                                  f"and activation ({', '.join(ACTIVATIONS)}), got {net!r}")
        observation = extra.get("observation")
        if not isinstance(observation, dict):
            raise CheckpointError("sb3 policy manifest: extra.observation is missing")
        _space_from_layout(observation)  # validates the layout
        for key in ("act_low", "act_high"):
            if key not in arrays or arrays[key].ndim != 1:
                raise CheckpointError(f"sb3 policy weights need a 1-D array {key!r}")
        weights = {k[len("net/"):]: v for k, v in arrays.items() if k.startswith("net/")}
        obs_stats = None
        norm = extra.get("obs_norm")
        if norm is not None:
            means = {k[len("obs_mean/"):]: v for k, v in arrays.items()
                     if k.startswith("obs_mean/")}
            var = {k[len("obs_var/"):]: v for k, v in arrays.items() if k.startswith("obs_var/")}
            if not means or set(means) != set(var) or not isinstance(norm, dict):
                raise CheckpointError("sb3 policy weights: obs_mean/* and obs_var/* must come "
                                      "in pairs when extra.obs_norm is set")
            obs_stats = {"mean": means, "var": var, "clip": float(norm["clip"]),
                         "epsilon": float(norm["epsilon"])}
        curve = extra.get("learning_curve") or []
        policy = cls(algo=algo, net=net, observation=observation, act_low=arrays["act_low"],
                     act_high=arrays["act_high"], weights=weights, obs_stats=obs_stats,
                     learning_curve=curve, **cls._common(manifest))
        policy._build()  # fail at load, not at the first act
        return policy
