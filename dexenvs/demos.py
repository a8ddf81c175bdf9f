"""Demonstrations as local Minari datasets, recorded from the scripted experts.

Nothing is downloaded: :func:`generate` rolls the task's expert (:mod:`dexenvs.experts`) out on
seeds ``seed, seed + 1, ...``, keeps the episodes that end in success, and writes them with
Minari's own :class:`minari.DataCollector`. :func:`load` reads them back as :class:`Demo`
records with a deterministic train / held-out split.

**Where.** Datasets live under :func:`data_root`: ``$MINARI_DATASETS_PATH`` when set, else
Minari's default ``~/.minari/datasets`` (never inside the package). The dataset id is
``dexenvs/<EnvName>/<name>-v<env version>`` (name ``expert`` by default, ``expert-jitter`` when
speed jitter is on), e.g. ``dexenvs/CubeGrasp/expert-v2`` for ``dexenvs/CubeGrasp-v2``;
``minari.load_dataset`` opens it.

**What each step stores** (Minari arrays, one row per step; ``infos`` and ``observations`` have
one more row than ``actions``: row 0 is the state right after ``reset``):

* ``observations``: the env's flat float32 observation; ``actions``: the ``joint_pos`` action
  the expert sent (its joint targets, normalized to [-1, 1]); replaying them from the episode's
  seed in ``gym.make(env_id, action_mode="joint_pos")`` reproduces the episode exactly.
* ``infos["joint_targets"]`` (the actuator targets in rad/m), ``infos["keypoint_targets"]``
  (6 x 3: palm centre and ff/mf/rf/lf/th fingertips; row ``t + 1`` holds the targets commanded
  at step ``t``, row 0 the keypoints at reset), ``infos["keypoints"]`` (the measured keypoints),
  ``infos["robot_qpos"]`` / ``infos["robot_qvel"]`` (``env.robot_joints`` order),
  ``infos["object_pose"]`` (one row per task object body: position (3) and w-x-y-z
  quaternion (4)), ``infos["touch"]`` (the five fingertip touch sensors, N),
  ``infos["is_success"]`` and ``infos["speed"]`` (the episode's speed factor).

**Episode metadata**: ``seed`` and ``options`` (Minari's own), plus ``env_id``, ``env_kwargs``
(JSON) and ``speed``; the dataset's env spec carries the id and kwargs, so
``dataset.recover_environment()`` rebuilds the env.

**Speed jitter** ``F``: each episode's expert runs at a constant speed factor drawn
log-uniformly from ``[1 / (1 + F), 1 + F]`` (``F = 0.4``: 0.71-1.4) with a generator seeded by
the episode seed, so the data is a pure function of the arguments.

**Splits**: the last ``ceil(heldout_fraction * N)`` episodes (by episode id; 10 % by default)
are ``"heldout"``, the others ``"train"``. The harness's imitation error takes the held-out
ones (:func:`harness_demos`).

**Safety**: the dataset is written under a temporary folder beside the final one and renamed
into place when complete, so an interrupted run leaves no dataset under the final name; an
existing dataset is never replaced unless ``overwrite=True``.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

SPLITS = ("train", "heldout", "all")
HELDOUT_FRACTION = 0.1
#: episode seeds must stay below the harness's frozen evaluation seeds
SEED_LIMIT = 1_000_000


def data_root() -> Path:
    """The folder datasets live in: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def _env_name(env_id: str) -> str:
    import gymnasium as gym

    import dexenvs

    if env_id not in gym.registry or not env_id.startswith("dexenvs/"):
        raise ValueError(f"unknown env id {env_id!r}; registered dexenvs ids: "
                         f"{', '.join(dexenvs.ENV_IDS)}")
    return re.sub(r"-v\d+$", "", env_id.split("/", 1)[1])


def dataset_id(env_id: str, name: str = "expert") -> str:
    """The Minari dataset id for ``env_id`` and dataset ``name``; the dataset's version is the
    env's, so data recorded on an older env version is never mistaken for the current one."""
    if not re.fullmatch(r"[a-z][a-z0-9_-]*", name or ""):
        raise ValueError(f"dataset name must be lower-case letters, digits, _ or - (starting "
                         f"with a letter), got {name!r}")
    version = int(env_id.rsplit("-v", 1)[1])
    return f"dexenvs/{_env_name(env_id)}/{name}-v{version}"


def speed_factor(seed: int, jitter: float) -> float:
    """The speed factor of the episode with ``seed`` under speed jitter ``jitter``."""
    if jitter == 0:
        return 1.0
    u = np.random.default_rng([int(seed), 0x5EED]).uniform(-1.0, 1.0)
    return float(np.exp(u * math.log1p(jitter)))


# ------------------------------------------------------------------------------ generate
@dataclass(frozen=True)
class GenerateReport:
    """What :func:`generate` did."""

    dataset_id: str
    path: Path
    episodes: int  # successful episodes written
    dropped: int  # failed episodes left out
    dropped_seeds: tuple[int, ...]
    steps: int
    seconds: float


class _Recorder:
    """Builds the per-step record (the ``info`` Minari stores) from the env and the expert."""

    def __init__(self, env, expert) -> None:
        self.env, self.expert = env, expert
        self.bodies = np.array([env.model.body(b).id for b in env.task.object_bodies], dtype=int)

    def __call__(self, info: dict) -> dict:
        env, d = self.env, self.env.data
        plan = self.expert.last_plan
        keypoints = self.expert.script.keypoints()
        poses = np.concatenate([d.xpos[self.bodies], d.xquat[self.bodies]], axis=1)
        return {
            "joint_targets": d.ctrl.astype(np.float64),
            "keypoint_targets": (keypoints if plan is None else plan.targets).astype(np.float64),
            "keypoints": keypoints.astype(np.float64),
            "robot_qpos": d.qpos[env.robot_qadr].astype(np.float64),
            "robot_qvel": d.qvel[env.robot_dofadr].astype(np.float64),
            "object_pose": poses.reshape(len(self.bodies), 7).astype(np.float64),
            "touch": d.sensordata[env._touch_adr].astype(np.float64),
            "is_success": np.bool_(info.get("is_success", False)),
            "speed": np.float64(self.expert.speed),
        }


def _rollout(env, expert, seed: int, step_hook: Callable | None = None) -> bool:
    env.reset(seed=seed)
    expert.reset()
    info: dict = {}
    while True:
        _obs, _r, terminated, truncated, info = env.step(expert.act())
        if step_hook is not None:
            step_hook()
        if terminated or truncated:
            return bool(info.get("is_success", False))


@contextmanager
def _datasets_path(path: Path):
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _check_int(name: str, value, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low or (
            high is not None and value >= high):
        bound = f"in [{low}, {high})" if high is not None else f">= {low}"
        raise ValueError(f"{name} must be an int {bound}, got {value!r}")
    return int(value)


def generate(env_id: str, episodes: int, seed: int = 0, speed_jitter: float = 0.0,
             name: str | None = None, overwrite: bool = False, env_kwargs: dict | None = None,
             progress: Callable[[str], None] | None = None) -> GenerateReport:
    """Roll the expert out on seeds ``seed .. seed + episodes - 1`` and write the successful
    episodes as a Minari dataset (see the module docstring). Returns a :class:`GenerateReport`;
    the number of dropped (failed) episodes is in it and in the progress messages.

    Episodes are run twice: once to find the successful seeds, once under Minari's
    ``DataCollector`` (the expert is deterministic, so the second run is the first one)."""
    import gymnasium as gym
    import minari  # noqa: F401  (fail before the rollouts, not after, if it is missing)

    from dexenvs.experts import Expert

    episodes = _check_int("episodes", episodes, 1)
    seed = _check_int("seed", seed, 0, SEED_LIMIT)
    if seed + episodes > SEED_LIMIT:
        raise ValueError(f"seeds {seed}..{seed + episodes - 1} reach the evaluation seeds "
                         f"(>= {SEED_LIMIT}); demonstrations must use training seeds")
    if not (isinstance(speed_jitter, int | float) and 0.0 <= speed_jitter <= 1.0):
        raise ValueError(f"speed_jitter must be a number in [0, 1], got {speed_jitter!r}")
    name = name or ("expert-jitter" if speed_jitter else "expert")
    did = dataset_id(env_id, name)
    root = data_root()
    final = root / did
    if final.exists() and not overwrite:
        raise FileExistsError(f"dataset {did} already exists at {final}; pass overwrite=True "
                              "(--overwrite) to replace it, or choose another name")
    kwargs = dict(env_kwargs or {})
    if kwargs.get("action_mode", "joint_pos") != "joint_pos":
        raise ValueError("demonstrations record joint_pos actions; leave action_mode out")
    kwargs.pop("action_mode", None)
    say = progress or (lambda _msg: None)
    t0 = time.perf_counter()

    # pass 1: which seeds succeed
    env = gym.make(env_id, action_mode="joint_pos", **kwargs)
    kept, dropped = [], []
    expert = Expert(env.unwrapped)
    try:
        for i, s in enumerate(range(seed, seed + episodes)):
            expert.speed = speed_factor(s, speed_jitter)
            (kept if _rollout(env, expert, s) else dropped).append(s)
            if (i + 1) % 10 == 0 or i + 1 == episodes:
                say(f"{i + 1}/{episodes} episodes rolled out, {len(dropped)} failed")
    finally:
        env.close()
    if not kept:
        raise RuntimeError(f"the expert failed on all {episodes} seeds of {env_id}; no dataset "
                           "written")

    # pass 2: record the successful ones with Minari's collector, under a temporary root
    root.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=".dexenvs-demos-", dir=root))
    try:
        with _datasets_path(tmp_root):
            steps = _record(env_id, kwargs, kept, speed_jitter, did)
        built = tmp_root / did
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # overwrite=True: move the old one aside, then drop it
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
            os.replace(final, old / final.name)
            os.replace(built, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(built, final)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    say(f"wrote {did}: {len(kept)} episodes, {steps} steps; dropped {len(dropped)} failed "
        f"episode(s){' (seeds ' + ', '.join(map(str, dropped[:10])) + ')' if dropped else ''}")
    return GenerateReport(did, final, len(kept), len(dropped), tuple(dropped), steps,
                          time.perf_counter() - t0)


def _record(env_id, kwargs, seeds, jitter, did) -> int:
    import gymnasium as gym
    import minari
    from minari.data_collector.callbacks import EpisodeMetadataCallback, StepDataCallback

    from dexenvs.experts import Expert

    env = gym.make(env_id, action_mode="joint_pos", **kwargs)
    u = env.unwrapped
    expert = Expert(u)
    recorder = _Recorder(u, expert)
    meta = {"env_id": env_id, "env_kwargs": json.dumps(kwargs, sort_keys=True)}

    class StepData(StepDataCallback):
        def __call__(self, env, obs, info, **kw):
            data = super().__call__(env, obs, recorder(info), **kw)
            return data

    class EpisodeMeta(EpisodeMetadataCallback):
        def __call__(self, episode):
            out = super().__call__(episode)
            out.update(meta)
            out["speed"] = float(np.asarray(episode["infos"]["speed"])[0])
            return out

    collector = minari.DataCollector(env, step_data_callback=StepData,
                                     episode_metadata_callback=EpisodeMeta, record_infos=True)
    steps = 0
    try:
        for s in seeds:
            expert.speed = speed_factor(s, jitter)
            collector.reset(seed=s)
            expert.reset()
            while True:
                _o, _r, term, trunc, info = collector.step(expert.act())
                steps += 1
                if term or trunc:
                    break
            if not info.get("is_success", False):
                raise RuntimeError(f"seed {s} succeeded in the first pass and failed when "
                                   "recorded; the expert is not deterministic")
        from dexenvs.harness.result import provenance

        prov = provenance()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="`author_email` is set to None")
            collector.create_dataset(
                dataset_id=did, eval_env=env.spec, algorithm_name="dexenvs scripted expert",
                code_permalink=f"dexenvs {prov['packages'].get('dexenvs', '?')} at git "
                               f"revision {prov['git_revision']}",
                author="dexenvs", description=f"Successful scripted-expert episodes on {env_id} "
                f"(seeds from {seeds[0]}; speed jitter {jitter}). Generated by dexenvs.demos.")
    finally:
        collector.close()
    return steps


# ---------------------------------------------------------------------------------- load
@dataclass(frozen=True)
class Demo:
    """One demonstration episode (arrays as described in the module docstring)."""

    seed: int
    speed: float
    observations: np.ndarray  # (T + 1, obs_dim)
    actions: np.ndarray  # (T, act_dim), joint_pos
    joint_targets: np.ndarray  # (T + 1, n_actuators)
    keypoint_targets: np.ndarray  # (T + 1, 6, 3)
    keypoints: np.ndarray  # (T + 1, 6, 3)
    robot_qpos: np.ndarray  # (T + 1, n_robot_joints)
    robot_qvel: np.ndarray  # (T + 1, n_robot_joints)
    object_pose: np.ndarray  # (T + 1, n_objects, 7)
    touch: np.ndarray  # (T + 1, 5)
    rewards: np.ndarray  # (T,)
    #: the env keyword arguments the episode was recorded with (episode metadata)
    env_kwargs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)


def load(env_id: str, episodes: int | None = None, split: str = "train",
         name: str = "expert", heldout_fraction: float = HELDOUT_FRACTION) -> list[Demo]:
    """The demonstrations of ``env_id`` (dataset ``name``) in ``split`` (``"train"``,
    ``"heldout"`` or ``"all"``), the first ``episodes`` of them (all when None), in episode
    order. Raises ``FileNotFoundError`` with the command to make the dataset if it is
    missing."""
    import minari

    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if not 0.0 < heldout_fraction < 1.0:
        raise ValueError(f"heldout_fraction must be in (0, 1), got {heldout_fraction!r}")
    did = dataset_id(env_id, name)
    path = data_root() / did
    if not (path / "data" / "metadata.json").is_file():
        raise FileNotFoundError(
            f"no dataset {did} under {data_root()}; make it with: dexenvs demos generate "
            f"--env {env_id} --episodes 50 --seed 0")
    with _datasets_path(data_root()):
        ds = minari.load_dataset(did)
    n = ds.total_episodes
    n_held = min(max(1, math.ceil(heldout_fraction * n)), n - 1) if n > 1 else 0
    ids = {"train": range(n - n_held), "heldout": range(n - n_held, n), "all": range(n)}[split]
    ids = list(ids)
    if episodes is not None:
        _check_int("episodes", episodes, 1)
        ids = ids[:episodes]
    out = []
    metas = list(ds.storage.get_episode_metadata(ids))
    for ep, meta in zip(ds.iterate_episodes(ids), metas, strict=True):
        inf = ep.infos
        out.append(Demo(
            seed=int(meta["seed"]),
            speed=float(np.asarray(inf["speed"])[0]),
            observations=np.asarray(ep.observations), actions=np.asarray(ep.actions),
            joint_targets=np.asarray(inf["joint_targets"]),
            keypoint_targets=np.asarray(inf["keypoint_targets"]),
            keypoints=np.asarray(inf["keypoints"]), robot_qpos=np.asarray(inf["robot_qpos"]),
            robot_qvel=np.asarray(inf["robot_qvel"]),
            object_pose=np.asarray(inf["object_pose"]), touch=np.asarray(inf["touch"]),
            rewards=np.asarray(ep.rewards),
            env_kwargs=json.loads(meta.get("env_kwargs", "{}"))))
    return out


def replay(env, demo: Demo, steps: int | None = None, atol: float = 1e-6):
    """Replay ``demo`` in ``env`` (made with the demo's env id and ``env_kwargs`` and
    ``action_mode="joint_pos"``): reset to its seed, then its actions, the first ``steps`` of
    them (all when None). Yields ``(k, obs)`` at each state ``k = 0 .. steps`` (after the
    reset, then after each action), each checked first: the task's object bodies must be
    within ``atol`` of the recorded poses, or a ``ValueError`` says where the replay left the
    recording (a dataset made with another version, or another env)."""
    n = len(demo) if steps is None else _check_int("steps", steps, 0, len(demo))
    base = env.unwrapped
    bodies = [base.model.body(b).id for b in base.task.object_bodies]
    obs, _ = env.reset(seed=demo.seed)
    for k in range(n + 1):
        off = float(np.abs(base.data.xpos[bodies] - demo.object_pose[k, :, :3]).max())
        if not off <= atol:
            raise ValueError(f"replaying demonstration seed {demo.seed} does not reproduce it: "
                             f"the object is {off:.2e} m off the recorded pose at step {k} (was "
                             "the dataset made with another version, or another env?)")
        yield k, obs
        if k < n:
            obs = env.step(demo.actions[k])[0]


def harness_demos(demos: list[Demo]) -> list[dict[str, Any]]:
    """``demos`` in the harness's format (``{"seed", "qpos"}``) for the imitation error."""
    return [{"seed": d.seed, "qpos": d.robot_qpos} for d in demos]
