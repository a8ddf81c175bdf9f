"""The evaluation harness: determinism, parallel = serial, result schema and append-only
writing, bootstrap CIs, safety rules, video and per-episode logs."""

from __future__ import annotations

import csv
import importlib
import json
import math
import os
import subprocess
import sys
import threading
from datetime import datetime
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs.harness import (
    EVAL_SEEDS,
    EpisodeRecord,
    Result,
    ResultError,
    bootstrap_ci,
    evaluate,
    read_result,
    validate_result,
    write_result,
)
from dexenvs.harness import result as result_mod
from dexenvs.harness.evaluate import aggregate
from dexenvs.harness.safety import (
    ARM_ACCELERATION_LIMIT,
    HAND_ACCELERATION_LIMIT,
    SAFETY_RULES,
    SafetyMonitor,
)

# the package attribute `evaluate` is the function; this is its module
evaluate_mod = importlib.import_module("dexenvs.harness.evaluate")
TWO = "dexenvs/CubeTwoFinger-v1"
GRASP = "dexenvs/CubeGrasp-v2"
REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------- stand-in policies
# (module level, so that spawned workers can unpickle them)
class ZeroPolicy:
    """Zero joint_delta actions: hold the initial targets."""

    def __init__(self, n: int, action_mode: str = "joint_delta", env_kwargs=None):
        self.n, self.action_mode, self.env_kwargs = n, action_mode, dict(env_kwargs or {})
        self.trainer = "zero"

    def reset(self, seed=None):
        pass

    def act(self, obs):
        return np.zeros(self.n, np.float32)


class RandomPolicy(ZeroPolicy):
    """Uniform actions from a generator seeded by reset(seed)."""

    def reset(self, seed=None):
        self.rng = np.random.default_rng(seed)

    def act(self, obs):
        return self.rng.uniform(-1, 1, self.n).astype(np.float32)


def _n_act(env_id: str, **kw) -> int:
    env = gym.make(env_id, **kw)
    n = env.action_space.shape[0]
    env.close()
    return n


@pytest.fixture(scope="module")
def n_two():
    return _n_act(TWO)


@pytest.fixture(scope="module")
def small_result(n_two):
    return evaluate(RandomPolicy(n_two), TWO, episodes=3, max_steps=8)


# ---------------------------------------------------------------------- seeds and imports
def test_eval_seeds_are_frozen_and_disjoint_from_training_seeds():
    assert EVAL_SEEDS == tuple(range(1_000_000, 1_000_100))
    assert min(EVAL_SEEDS) >= 1_000_000  # trainers draw seeds below 1_000_000


def test_import_is_cheap_and_separate():
    code = ("import sys, dexenvs; a = 'dexenvs.harness' in sys.modules; "
            "import dexenvs.harness; "
            "print(a, 'mujoco' in sys.modules, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False", "False"]


# ---------------------------------------------------------------------- evaluate
def test_evaluate_is_deterministic(n_two, small_result):
    again = evaluate(RandomPolicy(n_two), TWO, episodes=3, max_steps=8)
    assert again.episodes == small_result.episodes
    assert again.eval_seeds == list(EVAL_SEEDS[:3])
    assert again.mean_return_ci == small_result.mean_return_ci
    # different seeds give different episodes
    assert len({e["return"] for e in again.episodes}) == 3
    assert all(e["length"] == 8 for e in again.episodes)
    assert again.env_kwargs == {"action_mode": "joint_delta", "max_episode_steps": 8}


def test_parallel_equals_serial(n_two):
    pol = RandomPolicy(n_two)
    serial = evaluate(pol, TWO, episodes=4, max_steps=12, workers=1)
    parallel = evaluate(pol, TWO, episodes=4, max_steps=12, workers=2)
    a, b = serial.to_dict(), parallel.to_dict()
    a.pop("provenance")
    b.pop("provenance")
    assert a == b


def test_evaluate_honours_the_envs_episode_length(n_two):
    r = evaluate(ZeroPolicy(n_two), TWO, episodes=1)
    assert r.episodes[0]["length"] == gym.spec(TWO).max_episode_steps == 100
    assert r.env_kwargs == {"action_mode": "joint_delta"}


def test_keypoint_policy_runs_through_the_execution_layer():
    n = _n_act(GRASP, action_mode="keypoints")
    r = evaluate(ZeroPolicy(n, action_mode="keypoints"), GRASP, episodes=1, max_steps=5)
    assert r.env_kwargs["action_mode"] == "keypoints"
    assert r.episodes[0]["length"] == 5 and r.episodes[0]["safe"]
    with pytest.raises(ValueError, match="conflicts"):
        evaluate(ZeroPolicy(n, action_mode="keypoints"), GRASP, episodes=1, max_steps=2,
                 env_kwargs={"action_mode": "joint_pos"})


def test_evaluate_rejects_bad_arguments(n_two):
    pol = ZeroPolicy(n_two)
    with pytest.raises(ValueError, match="unknown env id"):
        evaluate(pol, "dexenvs/Nope-v0", episodes=1)
    with pytest.raises(ValueError, match="episodes"):
        evaluate(pol, TWO, episodes=0)
    with pytest.raises(ValueError, match="workers"):
        evaluate(pol, TWO, episodes=1, workers=0)
    with pytest.raises(ValueError, match="distinct"):
        evaluate(pol, TWO, seeds=[1_000_000, 1_000_000])
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        evaluate(pol, TWO, episodes=1, video="out.avi")
    with pytest.raises(ValueError, match="video_episodes"):
        evaluate(pol, TWO, episodes=1, video="out.gif", video_episodes=(3,))


def test_explicit_seeds_and_training_info(n_two):
    r = evaluate(ZeroPolicy(n_two), TWO, seeds=[1_000_050, 1_000_007], max_steps=3,
                 training={"env_steps": 1000, "wall_seconds": 2.5, "cpu_threads": 2,
                           "learning_curve": [{"env_steps": 500, "success_at_end": 0.0}]})
    assert r.eval_seeds == [1_000_050, 1_000_007]
    assert [e["seed"] for e in r.episodes] == r.eval_seeds
    assert r.training == {"env_steps": 1000, "wall_seconds": 2.5, "cpu_threads": 2}
    assert r.learning_curve == [{"env_steps": 500, "success_at_end": 0.0}]
    assert r.trainer == "zero" and r.policy_path is None


def test_policy_folder_is_loaded_and_its_manifest_read(tmp_path, monkeypatch, n_two):
    folder = tmp_path / "pol"
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({
        "trainer": "random", "config": {"action_mode": "joint_delta"}, "env_id": TWO,
        "extra": {"usage": {"env_steps": 0, "wall_seconds": 0.0, "cpu_threads": 1}}}))
    loaded = []

    def fake_load(path):
        loaded.append(path)
        return RandomPolicy(n_two)

    monkeypatch.setattr(evaluate_mod, "_load_policy", fake_load)
    r = evaluate(folder, TWO, episodes=1, max_steps=3)
    assert loaded and Path(loaded[0]) == folder
    assert r.trainer == "random" and r.policy_path == str(folder)
    assert r.trainer_config == {"action_mode": "joint_delta"}
    assert r.training == {"env_steps": 0, "wall_seconds": 0.0, "cpu_threads": 1}


# ---------------------------------------------------------------------- imitation error
def _demo_qpos(n: int, seed: int, steps: int) -> np.ndarray:
    env = gym.make(TWO, action_mode="joint_delta", max_episode_steps=steps)
    u = env.unwrapped
    env.reset(seed=seed)
    rows = [u.data.qpos[u.robot_qadr].copy()]
    done = False
    while not done:
        *_, term, trunc, _ = env.step(np.zeros(n, np.float32))
        rows.append(u.data.qpos[u.robot_qadr].copy())
        done = term or trunc
    env.close()
    return np.array(rows)


def test_imitation_error(n_two):
    seed = EVAL_SEEDS[0]
    q = _demo_qpos(n_two, seed, 6)
    r = evaluate(ZeroPolicy(n_two), TWO, episodes=2, max_steps=6,
                 demos=[{"seed": seed, "qpos": q}])
    assert r.imitation_error == 0.0
    assert r.episodes[0]["imitation_error"] == 0.0 and r.episodes[1]["imitation_error"] is None
    r = evaluate(ZeroPolicy(n_two), TWO, episodes=1, max_steps=6,
                 demos=[{"seed": seed, "qpos": (q + 0.1)[:4].tolist()}])
    assert r.imitation_error == pytest.approx(0.1)
    assert evaluate(ZeroPolicy(n_two), TWO, episodes=1, max_steps=2).imitation_error is None
    with pytest.raises(ValueError, match="joints"):
        evaluate(ZeroPolicy(n_two), TWO, episodes=1, max_steps=2,
                 demos=[{"seed": seed, "qpos": q[:, :3]}])
    # a demo on a seed outside the evaluation seeds gets its own (imitation-only) rollout
    q5 = _demo_qpos(n_two, 5, 6)
    r = evaluate(ZeroPolicy(n_two), TWO, episodes=1, max_steps=6,
                 demos=[{"seed": 5, "qpos": q5 + 0.2}, {"seed": seed, "qpos": q}])
    assert r.imitation_error == pytest.approx(0.1)  # mean of 0.2 (seed 5) and 0.0
    assert r.imitation_episodes == 2 and len(r.episodes) == 1
    assert r.episodes[0]["imitation_error"] == 0.0
    with pytest.raises(ValueError, match="repeats seed"):
        evaluate(ZeroPolicy(n_two), TWO, episodes=1, max_steps=2,
                 demos=[{"seed": 5, "qpos": q}, {"seed": 5, "qpos": q}])
    with pytest.raises(ValueError, match="'seed' and 'qpos'"):
        evaluate(ZeroPolicy(n_two), TWO, episodes=1, demos=[{"qpos": q}])


# ---------------------------------------------------------------------- statistics
def test_bootstrap_ci_on_known_inputs():
    assert bootstrap_ci([1.0] * 10) == [1.0, 1.0]
    assert bootstrap_ci([0.0]) == [0.0, 0.0]
    half = [1.0] * 50 + [0.0] * 50
    lo, hi = bootstrap_ci(half)
    # normal approximation: 0.5 +- 1.96 * sqrt(0.25 / 100) = [0.402, 0.598]
    assert lo == pytest.approx(0.402, abs=0.02) and hi == pytest.approx(0.598, abs=0.02)
    assert bootstrap_ci(half) == [lo, hi]  # fixed seed: reproducible
    # the same percentile bootstrap by hand
    x = np.array(half)
    rng = np.random.default_rng(0)
    means = x[rng.integers(0, 100, size=(2000, 100))].mean(1)
    assert [lo, hi] == pytest.approx(list(np.quantile(means, [0.025, 0.975])))
    from scipy import stats

    ref = stats.bootstrap((x,), np.mean, n_resamples=2000, method="percentile",
                          random_state=1).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.015) and hi == pytest.approx(ref.high, abs=0.015)
    vals = np.arange(20.0)
    lo, hi = bootstrap_ci(vals)
    assert lo < vals.mean() < hi
    with pytest.raises(ValueError):
        bootstrap_ci([])


def _rec(seed, success_at_end, t, safe=True, ret=1.0):
    return EpisodeRecord(seed=seed, return_=ret, length=10, success_at_end=success_at_end,
                         success_once=t is not None, time_to_success=t, safe=safe)


def test_aggregates_on_known_records():
    recs = [_rec(0, True, 0.4), _rec(1, False, 1.2, ret=3.0), _rec(2, False, None, safe=False),
            _rec(3, True, 0.8)]
    a = aggregate(recs)
    assert a["success_at_end"] == 0.5 and a["success_once"] == 0.75
    assert a["median_time_to_success"] == pytest.approx(0.8)
    assert a["mean_return"] == 1.5 and a["safe_deploy_rate"] == 0.75
    assert a["imitation_error"] is None
    assert a["success_at_end_ci"][0] <= 0.5 <= a["success_at_end_ci"][1]
    assert aggregate([_rec(0, False, None)])["median_time_to_success"] is None


# ---------------------------------------------------------------------- result schema
def test_result_round_trip(tmp_path, small_result):
    d = small_result.to_dict()
    validate_result(d)
    assert Result.from_dict(d) == small_result
    path = write_result(small_result, root=tmp_path)
    assert path.parent == tmp_path / "CubeTwoFinger-v1" / "zero"
    assert path.suffix == ".json" and len(path.stem.rsplit("-", 1)[1]) == 8
    back = read_result(path)
    assert back == small_result
    assert back.records()[0].to_dict() == small_result.episodes[0]
    prov = back.provenance
    assert set(prov) >= {"git_revision", "packages", "cpu_model", "cpu_count", "python",
                         "date", "hostname"}
    assert datetime.fromisoformat(prov["date"]).utcoffset().total_seconds() == 0
    assert {"numpy", "mujoco", "gymnasium", "dexenvs"} <= set(prov["packages"])


def test_provenance_git_revision(monkeypatch, tmp_path):
    rev = result_mod._git_revision(REPO)
    if (REPO / ".git").exists():
        assert len(rev) == 40 and int(rev, 16) >= 0
    assert result_mod._git_revision(tmp_path) == "unknown"


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda d: d.pop("success_at_end"), "success_at_end"),
    (lambda d: d["provenance"].pop("git_revision"), "provenance.git_revision"),
    (lambda d: d.__setitem__("trainer", 3), "trainer"),
    (lambda d: d.__setitem__("eval_seeds", "1,2,3"), "eval_seeds"),
    (lambda d: d.__setitem__("success_at_end", float("nan")), "success_at_end"),
    (lambda d: d.__setitem__("safe_deploy_rate", 1.5), "safe_deploy_rate"),
    (lambda d: d.__setitem__("mean_return", float("inf")), "mean_return"),
    (lambda d: d["episodes"][1].pop("return"), "episodes[1].return"),
    (lambda d: d["episodes"][2].__setitem__("safe", "yes"), "episodes[2].safe"),
    (lambda d: d["training"].__setitem__("env_steps", -1), "training.env_steps"),
    (lambda d: d.__setitem__("bogus", 1), "bogus"),
    (lambda d: d.__setitem__("schema_version", 2), "schema_version"),
    (lambda d: d["episodes"].pop(), "episodes"),
    (lambda d: d["episodes"][0].__setitem__("seed", 7), "episodes[0].seed"),
])
def test_malformed_results_are_rejected_naming_the_field(small_result, tmp_path, mutate, field):
    d = small_result.to_dict()
    mutate(d)
    with pytest.raises(ResultError) as err:
        validate_result(d)
    assert err.value.field == field
    assert field in str(err.value)
    with pytest.raises(ResultError):
        write_result(d, root=tmp_path)
    assert not any(tmp_path.rglob("*.json"))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    with pytest.raises(ResultError):
        read_result(bad)


def test_read_rejects_non_json(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(ResultError, match="not valid JSON"):
        read_result(p)


# ---------------------------------------------------------------------- append-only writing
def test_write_never_overwrites_on_a_name_collision(small_result, tmp_path, monkeypatch):
    names = iter(["a.json", "a.json", "a.json", "b.json"])
    monkeypatch.setattr(result_mod, "_new_name", lambda: next(names))
    first = write_result(small_result, root=tmp_path)
    before = first.read_bytes()
    other = small_result.to_dict()
    other["mean_return"] = 123.0
    second = write_result(other, root=tmp_path)
    assert first.name == "a.json" and second.name == "b.json"
    assert first.read_bytes() == before
    assert read_result(second).mean_return == 123.0
    monkeypatch.setattr(result_mod, "_new_name", lambda: "a.json")
    with pytest.raises(FileExistsError):
        write_result(other, root=tmp_path)
    assert first.read_bytes() == before
    assert sorted(p.name for p in first.parent.iterdir()) == ["a.json", "b.json"]


def test_concurrent_writers_never_collide(small_result, tmp_path):
    paths, errors = [], []

    def write(i):
        d = small_result.to_dict()
        d["mean_return"] = float(i)
        try:
            paths.append(write_result(d, root=tmp_path))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(set(paths)) == 16
    assert sorted(read_result(p).mean_return for p in paths) == [float(i) for i in range(16)]
    assert not [p for p in tmp_path.rglob("*") if p.is_file() and p.suffix != ".json"]


def test_write_without_hard_links_still_never_overwrites(small_result, tmp_path, monkeypatch):
    def no_link(src, dst):
        raise PermissionError("hard links not supported")

    monkeypatch.setattr(result_mod.os, "link", no_link)
    a = write_result(small_result, root=tmp_path)
    b = write_result(small_result, root=tmp_path)
    assert a != b and read_result(a) == read_result(b) == small_result
    assert sorted(p.name for p in a.parent.iterdir()) == sorted([a.name, b.name])


def test_unpicklable_policy_with_workers_is_a_clear_error(n_two):
    pol = ZeroPolicy(n_two)
    pol.hook = lambda: None
    with pytest.raises(TypeError, match="pickled"):
        evaluate(pol, TWO, episodes=2, workers=2, max_steps=2)


def test_crash_mid_write_leaves_no_partial_file(small_result, tmp_path, monkeypatch):
    def crash(fd, data):
        os.write(fd, data[: len(data) // 2])
        raise KeyboardInterrupt("simulated crash")

    monkeypatch.setattr(result_mod, "_write_all", crash)
    with pytest.raises(KeyboardInterrupt):
        write_result(small_result, root=tmp_path)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


# ---------------------------------------------------------------------- safety
def test_holding_still_is_safe():
    for env_id in (TWO, GRASP):
        r = evaluate(ZeroPolicy(_n_act(env_id)), env_id, episodes=2, max_steps=25)
        assert r.safe_deploy_rate == 1.0
        assert all(e["unsafe_reason"] is None for e in r.episodes)


def test_violent_actions_are_unsafe_with_the_reason(n_two):
    r = evaluate(RandomPolicy(n_two, action_mode="joint_pos"), TWO, episodes=2, max_steps=5)
    assert r.safe_deploy_rate == 0.0
    for e in r.episodes:
        assert e["unsafe_reason"] == "velocity" and e["unsafe_step"] == 1
        assert "velocity at step 1" in e["unsafe_detail"]


@pytest.fixture()
def grasp_env():
    env = gym.make(GRASP)
    env.reset(seed=0)
    u = env.unwrapped
    yield u, SafetyMonitor(u)
    env.close()


def test_safety_joint_past_its_limit(grasp_env):
    u, mon = grasp_env
    assert mon.reset() is None and mon.safe
    i = u.robot_joints.index("rh_FFJ3")
    u.data.qpos[u.robot_qadr[i]] = u.robot_joint_range[i, 1] + 0.01
    mujoco.mj_forward(u.model, u.data)
    v = mon.check()
    assert v.rule == "joint_range" and v.where == "rh_FFJ3" and v.step == 1
    assert not mon.safe
    # within the 1e-3 tolerance is fine
    u.data.qpos[u.robot_qadr[i]] = u.robot_joint_range[i, 1] + 5e-4
    mujoco.mj_forward(u.model, u.data)
    assert mon.reset() is None and mon.check() is None


def test_safety_robot_geom_into_the_table():
    env = gym.make(TWO, mount="floating")
    env.reset(seed=0)
    u = env.unwrapped
    mon = SafetyMonitor(u)
    mon.reset()
    z = u.robot_joints.index("float_z")
    u.data.qpos[u.robot_qadr[z]] -= 0.005  # touching, not penetrating 5 mm
    mujoco.mj_forward(u.model, u.data)
    assert mon.check() is None
    u.data.qpos[u.robot_qadr[z]] -= 0.05
    mujoco.mj_forward(u.model, u.data)
    v = mon.check()
    assert v.rule == "table_penetration" and v.where.startswith("rh_") and v.value > 0.005
    env.close()


def test_safety_violent_velocity_and_acceleration(grasp_env):
    u, mon = grasp_env
    arm, hand = 0, u.robot_joints.index("rh_MFJ2")
    mon.reset()
    u.data.qvel[u.robot_dofadr[hand]] = 10.0
    v = mon.check()
    assert v.rule == "velocity" and v.where == "rh_MFJ2"
    # the arm: 1 rad/s is within its speed limit, but reached within one control step it is
    # 25 rad/s^2 > ARM_ACCELERATION_LIMIT
    mon.reset()
    u.data.qvel[:] = 0.0
    mon.reset()
    u.data.qvel[u.robot_dofadr[arm]] = 1.0
    v = mon.check()
    assert v.rule == "acceleration" and v.where == u.robot_joints[arm]
    assert v.limit == ARM_ACCELERATION_LIMIT == 15.0
    # the hand: a rise to 2.2 rad/s in a step (55 rad/s^2) is allowed, a reversal is not
    u.data.qvel[:] = 0.0
    mon.reset()
    u.data.qvel[u.robot_dofadr[hand]] = 2.2
    assert mon.check() is None
    u.data.qvel[u.robot_dofadr[hand]] = -2.2
    v = mon.check()
    assert v.rule == "acceleration" and v.where == "rh_MFJ2" and v.step == 2
    assert v.limit == HAND_ACCELERATION_LIMIT
    # the first violation is kept
    u.data.qvel[u.robot_dofadr[hand]] = 50.0
    assert mon.check() is v
    assert set(SAFETY_RULES) == {"joint_range", "table_penetration", "velocity", "acceleration"}


# ---------------------------------------------------------------------- video and log
def test_video_and_logs_are_written(tmp_path, n_two):
    import imageio.v3 as iio

    gif = tmp_path / "v" / "eval.gif"
    r = evaluate(ZeroPolicy(n_two), TWO, episodes=3, max_steps=5, video=gif,
                 video_episodes=(0, 2), log=tmp_path / "log.csv",
                 env_kwargs={"width": 64, "height": 48})
    plain = evaluate(ZeroPolicy(n_two), TWO, episodes=3, max_steps=5,
                     env_kwargs={"width": 64, "height": 48})
    assert plain.episodes == r.episodes  # rendering changes nothing
    frames = iio.imread(gif, index=None)
    assert frames.shape[0] == 6 and frames.shape[1:3] == (48, 64)  # 2 x 6 frames, every 2nd
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert [int(x["seed"]) for x in rows] == r.eval_seeds
    assert rows[0]["safe"] == "True" and rows[0]["length"] == "5"
    evaluate(ZeroPolicy(n_two), TWO, episodes=2, max_steps=3, log=tmp_path / "log.json")
    log = json.loads((tmp_path / "log.json").read_text())
    assert [e["index"] for e in log] == [0, 1] and log[0]["seed"] == EVAL_SEEDS[0]
    assert not [p for p in tmp_path.rglob("*.tmp*")]


def test_mp4_needs_imageio_ffmpeg(tmp_path, n_two):
    from dexenvs.harness.video import mp4_available

    if mp4_available():
        evaluate(ZeroPolicy(n_two), TWO, episodes=1, max_steps=3, video=tmp_path / "v.mp4",
                 env_kwargs={"width": 64, "height": 48})
        assert (tmp_path / "v.mp4").stat().st_size > 0
    else:
        with pytest.raises(ValueError, match="imageio-ffmpeg"):
            evaluate(ZeroPolicy(n_two), TWO, episodes=1, video=tmp_path / "v.mp4")


def test_result_json_is_strict(small_result):
    text = small_result.to_json()
    assert "NaN" not in text and math.isfinite(json.loads(text)["mean_return"])


def test_real_policy_folder_serial_and_parallel(tmp_path):
    trainers = pytest.importorskip("trainers")
    policy = trainers.make("random", action_mode="joint_delta").fit(TWO, trainers.Budget(steps=1))
    folder = policy.save(tmp_path / "policy")
    serial = evaluate(folder, TWO, episodes=4, max_steps=6)
    parallel = evaluate(folder, TWO, episodes=4, max_steps=6, workers=2)
    assert serial.episodes == parallel.episodes
    assert serial.trainer == "random" and serial.policy_path == str(folder)
    assert serial.trainer_config["action_mode"] == "joint_delta"
    assert serial.training["env_steps"] == 0
    assert evaluate(policy, TWO, episodes=4, max_steps=6).episodes == serial.episodes
