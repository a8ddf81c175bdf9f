"""The RL baselines (``baselines/``): config files, tiny-budget training of every trainer,
policy-folder round trips, HER on a goal variant, deployment equal to the trained model."""

from __future__ import annotations

import dataclasses
import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torchrl")

import dexenvs  # noqa: E402
import trainers  # noqa: E402
from baselines import config as hyper  # noqa: E402
from trainers.api import CheckpointError  # noqa: E402

BASELINES = ("sb3_ppo", "sb3_sac", "sb3_td3", "sb3_her", "torchrl_ppo")
ENV = "dexenvs/CubeTwoFinger-v1"  # the smallest action space (8)
OPTIONAL = {"sb3_ppo": frozenset({"target_kl"})}

# Tiny settings so each smoke run takes seconds, in-process (n_envs=1) except where noted.
TINY = {
    "sb3_ppo": {"n_envs": 1, "n_steps": 64, "batch_size": 32, "n_epochs": 2,
                "net_arch": (32, 32)},
    "sb3_sac": {"n_envs": 1, "learning_starts": 40, "batch_size": 32, "net_arch": (32, 32),
                "buffer_size": 1000, "chunk_steps": 50},
    "sb3_td3": {"n_envs": 1, "learning_starts": 40, "batch_size": 32, "net_arch": (32, 32),
                "buffer_size": 1000, "chunk_steps": 50},
    "sb3_her": {"n_envs": 1, "learning_starts": 110, "batch_size": 32, "net_arch": (32, 32),
                "buffer_size": 2000, "chunk_steps": 60},
    "torchrl_ppo": {"n_envs": 1, "frames_per_batch": 64, "minibatch_size": 32, "n_epochs": 2,
                    "net_arch": (32, 32), "norm_init_steps": 20},
}
STEPS = {"sb3_ppo": 128, "sb3_sac": 100, "sb3_td3": 100, "sb3_her": 180, "torchrl_ppo": 128}


def _obs_samples(policy, n=4):
    env = gym.make(policy.env_id, action_mode=policy.action_mode, **policy.env_kwargs)
    out = []
    try:
        obs, _ = env.reset(seed=7)
        for _ in range(n):
            out.append(obs)
            obs, *_ = env.step(env.action_space.sample())
    finally:
        env.close()
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Each baseline trained for a few env steps (shared by the tests below)."""
    out = {}
    for name in BASELINES:
        trainer = trainers.make(name, **TINY[name])
        policy = trainer.fit(ENV, trainers.Budget(steps=STEPS[name]), seed=3, progress=False)
        out[name] = (trainer, policy)
    return out


# ------------------------------------------------------------------------- config files
@pytest.mark.parametrize("name", BASELINES)
def test_config_file_parses_and_names_only_known_fields(name):
    cls = trainers.get(name).Config
    hyper.check_file(name, cls)  # raises on an unknown field or task table
    fields = {f.name for f in dataclasses.fields(cls)}
    for table, entries in hyper.read(name).items():
        assert set(entries) - set(hyper.DOC_KEYS) <= fields, table
        assert isinstance(entries.get("source", hyper.read(name)["default"]["source"]), str)


@pytest.mark.parametrize("name", BASELINES)
def test_every_env_id_resolves_every_field(name):
    cls = trainers.get(name).Config
    for env_id in dexenvs.ENV_IDS:
        cfg = hyper.resolve(cls(), name, env_id, OPTIONAL.get(name, frozenset()))
        left = [f.name for f in dataclasses.fields(cfg)
                if getattr(cfg, f.name) is None and f.name not in OPTIONAL.get(name, ())]
        assert not left, (env_id, left)


def test_explicit_values_win_over_the_file():
    cls = trainers.get("sb3_ppo").Config
    cfg = hyper.resolve(cls(learning_rate=1e-5), "sb3_ppo", "dexenvs/CubeGrasp-v2",
                        OPTIONAL["sb3_ppo"])
    assert cfg.learning_rate == 1e-5
    assert cfg.n_steps == hyper.values("sb3_ppo", "dexenvs/CubeGrasp-v2")["n_steps"]


def test_a_bad_config_file_is_refused(tmp_path, monkeypatch):
    (tmp_path / "sb3_ppo.toml").write_text('[default]\nlearning_rat = 1e-3\n')
    monkeypatch.setattr(hyper, "CONFIG_DIR", tmp_path)
    hyper.read.cache_clear()
    try:
        with pytest.raises(ValueError, match="unknown field learning_rat"):
            hyper.check_file("sb3_ppo", trainers.get("sb3_ppo").Config)
        (tmp_path / "sb3_ppo.toml").write_text('[default]\n[CubeGrab]\nn_steps = 8\n')
        hyper.read.cache_clear()
        with pytest.raises(ValueError, match="table \\[CubeGrab\\] for no task"):
            hyper.check_file("sb3_ppo", trainers.get("sb3_ppo").Config)
        (tmp_path / "sb3_ppo.toml").write_text('[default\n')
        hyper.read.cache_clear()
        with pytest.raises(ValueError, match="not valid TOML"):
            hyper.read("sb3_ppo")
    finally:
        hyper.read.cache_clear()


@pytest.mark.parametrize("name", BASELINES)
def test_bad_overrides_are_refused(name):
    with pytest.raises(ValueError, match="action_mode"):
        trainers.make(name, action_mode="keypoints")
    with pytest.raises(ValueError, match="unknown config key"):
        trainers.make(name, learning_rat=1e-3)
    with pytest.raises(ValueError, match="activation"):
        trainers.make(name, activation="gelu")


# ----------------------------------------------------------------------- smoke training
@pytest.mark.parametrize("name", BASELINES)
def test_tiny_training_gives_a_policy_that_round_trips(trained, name, tmp_path):
    trainer, policy = trained[name]
    assert policy.usage["env_steps"] >= STEPS[name]
    assert policy.config["learning_rate"] is not None  # the resolved values are recorded
    curve = policy.learning_curve
    assert curve and curve[-1]["env_steps"] == policy.usage["env_steps"]
    assert all(b["env_steps"] > a["env_steps"] for a, b in zip(curve[:-1], curve[1:], strict=True))
    folder = policy.save(tmp_path / "policy")
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["trainer"] == name and manifest["extra"]["learning_curve"] == curve
    loaded = trainers.load_policy(folder)
    assert type(loaded) is type(policy)
    env = gym.make(policy.env_id, action_mode=policy.action_mode, **policy.env_kwargs)
    try:
        for obs in _obs_samples(policy):
            a, b = policy.act(obs), loaded.act(obs)
            np.testing.assert_array_equal(a, b)
            assert a.shape == env.action_space.shape and env.action_space.contains(a)
    finally:
        env.close()


def test_sb3_deployment_equals_the_trained_model_on_normalised_input(trained):
    trainer, policy = trained["sb3_ppo"]
    assert trainer._vec_normalize is not None and policy.obs_stats is not None
    for obs in _obs_samples(policy):
        expected, _ = trainer.model.predict(trainer._vec_normalize.normalize_obs(obs),
                                            deterministic=True)
        np.testing.assert_allclose(policy.act(obs), np.clip(expected, -1, 1), atol=1e-6)


def test_torchrl_deployment_is_tanh_of_the_actor_location(trained):
    import torch

    trainer, policy = trained["torchrl_ppo"]
    obs = _obs_samples(policy, 1)[0]
    z = (torch.as_tensor(obs) - trainer._norm.loc) / trainer._norm.scale
    loc = trainer._actor_net(z.float())[: policy.act_dim]
    np.testing.assert_allclose(policy.act(obs), torch.tanh(loc).detach().numpy(), atol=1e-6)


def test_her_trains_on_the_goal_variant_and_the_harness_scores_it(trained):
    from dexenvs.harness import evaluate

    _, policy = trained["sb3_her"]
    assert policy.env_kwargs["goal_env"] is True
    assert policy.env_kwargs["reward_type"] == "sparse"
    assert policy.observation["type"] == "dict"
    result = evaluate(policy, ENV, episodes=1, max_steps=5)
    assert len(result.episodes) == 1
    with pytest.raises(ValueError, match="dict"):
        policy.act(np.zeros(94, np.float32))


def test_wrong_observations_are_refused(trained):
    _, policy = trained["sb3_sac"]
    with pytest.raises(ValueError, match="expected"):
        policy.act(np.zeros(3, np.float32))
    _, policy = trained["torchrl_ppo"]
    with pytest.raises(ValueError, match="expected"):
        policy.act(np.zeros(3, np.float32))


@pytest.mark.parametrize("name", ["sb3_td3", "torchrl_ppo"])
def test_tampered_weights_are_refused(trained, name, tmp_path):
    from trainers.api import load_checkpoint, save_checkpoint

    _, policy = trained[name]
    folder = policy.save(tmp_path / "p")
    manifest, arrays = load_checkpoint(folder)
    key = next(k for k in arrays if k.endswith("weight"))
    arrays[key] = arrays[key][:, :-1]
    save_checkpoint(tmp_path / "bad", trainer=manifest["trainer"], config=manifest["config"],
                    env_id=manifest["env_id"], env_kwargs=manifest["env_kwargs"],
                    action_mode=manifest["action_mode"], arrays=arrays,
                    extra=manifest["extra"])
    with pytest.raises(CheckpointError, match="do not fit"):
        trainers.load_policy(tmp_path / "bad")


@pytest.mark.parametrize("name", ["sb3_ppo", "torchrl_ppo"])
def test_resume_is_refused_with_a_reason(name, tmp_path):
    with pytest.raises(CheckpointError, match="cannot resume"):
        trainers.make(name).fit(ENV, trainers.Budget(steps=10), resume=tmp_path)


def test_subprocess_envs_and_the_time_budget(monkeypatch):
    """Two SubprocVecEnv workers; a wall-clock budget stops inside the rollout, and the
    worker processes are gone afterwards."""
    from baselines.sb3.trainers import SB3Trainer

    seen = []
    original = SB3Trainer._teardown

    def teardown(self):
        seen.extend(self._vec.venv.processes)
        original(self)

    monkeypatch.setattr(SB3Trainer, "_teardown", teardown)
    # A 2 x 32768-step rollout takes minutes on any machine this runs on (CI once finished
    # 2 x 4096 steps inside 15 s), so a 10 s budget must stop inside it.
    trainer = trainers.make("sb3_ppo", n_envs=2, n_steps=32768, batch_size=64, n_epochs=1,
                            net_arch=(16,))
    policy = trainer.fit(ENV, trainers.Budget(seconds=10), seed=1, progress=False)
    assert policy.usage["wall_seconds"] < 10 + 5
    assert 0 < policy.usage["env_steps"] < 2 * 32768
    assert len(seen) == 2 and not any(p.is_alive() for p in seen)
    assert policy.usage["cpu_threads"] == min(2, trainer._cpu_threads())


def test_dexenvs_train_with_eval_writes_a_result_with_the_learning_curve(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    from dexenvs.harness import read_result

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        filter(None, [str(repo), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run(
        [sys.executable, "-m", "dexenvs.cli", "train", "--trainer", "sb3_ppo", "--env", ENV,
         "--budget-steps", "64", "--out", "run", "--eval", "1", "--results", "res",
         "n_envs=1", "n_steps=32", "batch_size=32", "n_epochs=1", "net_arch=16"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    files = sorted((tmp_path / "res").rglob("*.json"))
    assert len(files) == 1, proc.stdout
    result = read_result(files[0])
    assert result.trainer == "sb3_ppo" and result.eval_seeds == [1_000_000]
    assert result.learning_curve and result.learning_curve[-1]["env_steps"] == 64
    assert result.trainer_config["command"].startswith("dexenvs train --trainer sb3_ppo")
    assert result.trainer_config["n_steps"] == 32
    assert (tmp_path / "run" / "policy" / "manifest.json").is_file()
