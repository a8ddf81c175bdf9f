"""``evaluate``: score a policy on an env the same way for every trainer.

Protocol, per episode (seed ``s``): ``env.reset(seed=s)``, ``policy.reset(s)``, then
``policy.act(obs)`` / ``env.step`` until the env terminates or truncates (its registered
``max_episode_steps``, applied by ``gym.make``). The env is made with
``gym.make(env_id, action_mode=policy.action_mode, **policy.env_kwargs, **env_kwargs)``, so a
keypoint policy drives the execution layer inside the env, which applies the robot's limits.
Nothing else carries over between episodes, so results are identical for any ``workers``.

Per episode (:class:`~dexenvs.harness.result.EpisodeRecord`): the return; ``success_at_end``
(``info["is_success"]`` after the last step); ``success_once`` (after any step);
``time_to_success`` (first successful step x ``control_dt``, seconds; ``None`` if never);
``length``; ``safe`` and the first safety rule broken (``dexenvs.harness.safety``); the task's
numeric metrics at the end; and the imitation error when demonstrations are given.

Aggregates: ``success_at_end`` (the headline number), ``success_once``, ``mean_return``, each
with a 95% percentile-bootstrap CI (2000 resamples of the episodes, generator seeded with
``BOOTSTRAP_SEED`` so the interval is reproducible); ``median_time_to_success`` over the
episodes that succeeded at some step (``None`` if none did); ``safe_deploy_rate``, the fraction
of episodes that broke no safety rule; ``imitation_error`` (below).

Policies that read the simulator state (the scripted experts) have a ``bind(env)`` method;
``evaluate`` calls it with the ``DexEnv`` (``env.unwrapped``) once per env it makes, before the
first episode.

Demonstrations (``demos``): a list of dicts ``{"seed": int, "qpos": array (T, n_robot_joints)}``
where ``qpos[0]`` is the robot's joint positions (``env.robot_joints`` order, i.e.
``data.qpos[env.robot_qadr]``) right after ``env.reset(seed=seed)`` and ``qpos[t]`` after ``t``
steps. For each evaluated episode whose seed has a demo, the imitation error is the mean
absolute joint-position difference (rad; m for slides) between the rollout and the demo over
their common steps and all robot joints; the result's ``imitation_error`` is its mean over
those episodes (``None`` when no demos are given). A demo whose seed is not an evaluation seed
(e.g. the held-out split of a dataset recorded on training seeds, :func:`dexenvs.demos.load`)
gets one extra rollout from its own seed, used for the imitation error only (it counts in no
other figure); the result's ``imitation_episodes`` says how many demos were compared.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import multiprocessing as mp
import os
import pickle
import sys
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dexenvs.harness.result import EpisodeRecord, Result, provenance

#: The frozen evaluation seeds: 100 seeds from 1,000,000 on, disjoint from every training seed
#: (trainers draw env seeds below ``trainers.api.TRAINING_SEED_LIMIT`` = 1,000,000). Never
#: change them: results are only comparable on the same seeds. ``episodes > 100`` continues
#: the same range (1,000,100, ...).
EVAL_SEEDS: tuple[int, ...] = tuple(range(1_000_000, 1_000_100))
N_BOOTSTRAP = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95
_LOG_FIELDS = ("index", "seed", "return", "length", "success_at_end", "success_once",
               "time_to_success", "safe", "unsafe_reason", "unsafe_step", "unsafe_detail",
               "terminated", "sim_unstable", "imitation_error")


# ---------------------------------------------------------------------- statistics
def bootstrap_ci(values, n_resamples: int = N_BOOTSTRAP, confidence: float = CONFIDENCE,
                 seed: int = BOOTSTRAP_SEED) -> list[float]:
    """Percentile-bootstrap CI of the mean of ``values``: resample the values with
    replacement ``n_resamples`` times (``numpy.random.default_rng(seed)``), take the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the resampled means."""
    x = np.asarray(values, dtype=float).ravel()
    if x.size == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if np.all(x == x[0]):
        return [float(x[0]), float(x[0])]
    rng = np.random.default_rng(seed)
    means = np.empty(n_resamples)
    chunk = max(1, 2_000_000 // x.size)
    for start in range(0, n_resamples, chunk):
        k = min(chunk, n_resamples - start)
        means[start:start + k] = x[rng.integers(0, x.size, size=(k, x.size))].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return [float(lo), float(hi)]


def aggregate(records: list[EpisodeRecord]) -> dict[str, Any]:
    """The result's aggregate fields from the per-episode records."""
    if not records:
        raise ValueError("no episodes to aggregate")
    at_end = np.array([r.success_at_end for r in records], dtype=float)
    once = np.array([r.success_once for r in records], dtype=float)
    rets = np.array([r.return_ for r in records], dtype=float)
    times = [r.time_to_success for r in records if r.time_to_success is not None]
    imit = [r.imitation_error for r in records if r.imitation_error is not None]
    return {
        "success_at_end": float(at_end.mean()), "success_at_end_ci": bootstrap_ci(at_end),
        "success_once": float(once.mean()), "success_once_ci": bootstrap_ci(once),
        "mean_return": float(rets.mean()), "mean_return_ci": bootstrap_ci(rets),
        "median_time_to_success": float(np.median(times)) if times else None,
        "safe_deploy_rate": float(np.mean([r.safe for r in records])),
        "imitation_error": float(np.mean(imit)) if imit else None,
    }


# ---------------------------------------------------------------------- episodes
@dataclass
class _Spec:
    """What a worker needs to run episodes (picklable)."""

    policy: Any  # a policy object, or a policy folder path (str) loaded in the worker
    env_id: str
    make_kwargs: dict
    video: frozenset
    demos: dict  # seed -> (T, n) float array


def _load_policy(path):
    try:
        from trainers.api import load_policy
    except ImportError as e:  # pragma: no cover - the trainers package ships with dexenvs
        raise ImportError("evaluating a policy folder needs the `trainers` package "
                          f"(from this repository) importable: {e}") from e
    return load_policy(path)


def _number(v) -> float | bool | None:
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | float | np.integer | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    return None


def _final_metrics(info: dict) -> dict[str, Any]:
    out = {}
    for k, v in info.items():
        if k in ("is_success", "sim_unstable", "reward_terms"):
            continue
        n = _number(v)
        if n is not None or v is None:
            out[str(k)] = n
    return out


def _run_episode(env, policy, monitor, seed: int, render: bool, demo) -> tuple:
    u = env.unwrapped
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    monitor.reset()
    frames = [env.render()] if render else None
    qpos = [u.data.qpos[u.robot_qadr].copy()] if demo is not None else None
    ret, steps, t_success = 0.0, 0, None
    terminated = truncated = False
    unstable = False
    while not (terminated or truncated):
        action = np.asarray(policy.act(obs), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        ret += float(reward)
        monitor.check()
        unstable |= bool(info.get("sim_unstable", False))
        if t_success is None and info.get("is_success", False):
            t_success = steps * u.control_dt
        if render:
            frames.append(env.render())
        if qpos is not None:
            qpos.append(u.data.qpos[u.robot_qadr].copy())
    v = monitor.violation
    imitation = None
    if demo is not None:
        roll = np.asarray(qpos)
        if demo.shape[1] != roll.shape[1]:
            raise ValueError(f"demo for seed {seed} has {demo.shape[1]} joints per row; the env "
                             f"has {roll.shape[1]} robot joints ({', '.join(u.robot_joints)})")
        n = min(len(roll), len(demo))
        imitation = float(np.mean(np.abs(roll[:n] - demo[:n])))
    rec = EpisodeRecord(
        seed=int(seed), return_=float(ret), length=steps,
        success_at_end=bool(info.get("is_success", False)), success_once=t_success is not None,
        time_to_success=t_success, safe=v is None, unsafe_reason=v.rule if v else None,
        unsafe_step=v.step if v else None, unsafe_detail=v.describe() if v else None,
        terminated=bool(terminated), sim_unstable=unstable, imitation_error=imitation,
        final_metrics=_final_metrics(info))
    return rec, frames


def _run_chunk(spec: _Spec, items: list[tuple[int, int]]) -> list[tuple[int, dict, Any]]:
    """Run episodes ``(index, seed)`` in one env; returns ``(index, record dict, frames)``."""
    import gymnasium as gym

    import dexenvs  # noqa: F401  (registers the ids in a fresh worker)
    from dexenvs.harness.safety import SafetyMonitor

    policy = _load_policy(spec.policy) if isinstance(spec.policy, str) else spec.policy
    env = gym.make(spec.env_id, **spec.make_kwargs)
    try:
        bind = getattr(policy, "bind", None)
        if callable(bind):
            bind(env.unwrapped)
        monitor = SafetyMonitor(env.unwrapped)
        out = []
        for index, seed in items:
            rec, frames = _run_episode(env, policy, monitor, seed,
                                       index >= 0 and index in spec.video,
                                       spec.demos.get(seed))
            out.append((index, rec.to_dict(), frames))
        return out
    finally:
        env.close()


# ---------------------------------------------------------------------- inputs
def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    return str(obj)


def _seeds(episodes: int, seeds) -> list[int]:
    if seeds is None:
        if not isinstance(episodes, int | np.integer) or episodes < 1:
            raise ValueError(f"episodes must be a positive int, got {episodes!r}")
        return [EVAL_SEEDS[0] + i for i in range(int(episodes))]
    out = [int(s) for s in seeds]
    if not out:
        raise ValueError("seeds is empty")
    if any(s < 0 for s in out):
        raise ValueError("seeds must be non-negative ints")
    if len(set(out)) != len(out):
        raise ValueError("seeds must be distinct")
    return out


def _demos(demos) -> dict[int, np.ndarray]:
    if demos is None:
        return {}
    by_seed = {}
    for i, d in enumerate(demos):
        if not isinstance(d, dict) or "seed" not in d or "qpos" not in d:
            raise ValueError(f"demos[{i}] must be a dict with 'seed' and 'qpos' (T, "
                             f"n_robot_joints)")
        q = np.asarray(d["qpos"], dtype=float)
        if q.ndim != 2 or len(q) == 0 or not np.isfinite(q).all():
            raise ValueError(f"demos[{i}]['qpos'] must be a finite (T, n_robot_joints) array, "
                             f"got shape {q.shape}")
        seed = d["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"demos[{i}]['seed'] must be an int, got {seed!r}")
        if int(seed) in by_seed:
            raise ValueError(f"demos[{i}] repeats seed {int(seed)}; one demo per seed")
        by_seed[int(seed)] = q
    return by_seed


def _policy_info(policy, path: str | None) -> dict[str, Any]:
    manifest: dict = {}
    if path is not None:
        try:
            manifest = json.loads((Path(path) / "manifest.json").read_text())
        except (OSError, json.JSONDecodeError):
            manifest = {}
    trainer = manifest.get("trainer")
    for attr in ("trainer", "trainer_name", "name"):
        if not trainer and isinstance(getattr(policy, attr, None), str):
            trainer = getattr(policy, attr)
    config = manifest.get("config", getattr(policy, "config", None))
    extra = manifest.get("extra") or {}
    usage = extra.get("usage", getattr(policy, "usage", None))
    curve = extra.get("learning_curve", getattr(policy, "learning_curve", None))
    return {"trainer": trainer or type(policy).__name__,
            "config": _jsonable(config) if isinstance(config, dict) or (
                dataclasses.is_dataclass(config)) else {},
            "usage": usage if isinstance(usage, dict) else None,
            "learning_curve": curve}


def _training(training: dict | None, usage: dict | None) -> tuple[dict, list | None]:
    src = dict(training if training is not None else (usage or {}))
    curve = src.pop("learning_curve", None)
    out = {"env_steps": src.get("env_steps"), "wall_seconds": src.get("wall_seconds"),
           "cpu_threads": src.get("cpu_threads")}
    return _jsonable(out), curve


def _write_log(path: Path, records: list[dict]) -> None:
    from dexenvs.io import atomic_write, write_json

    if path.suffix.lower() == ".csv":
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=_LOG_FIELDS, extrasaction="ignore")
        w.writeheader()
        for i, r in enumerate(records):
            w.writerow({**{k: ("" if v is None else v) for k, v in r.items()}, "index": i})
        text = buf.getvalue()
        atomic_write(path, lambda p: p.write_text(text))
    else:
        write_json(path, [{"index": i, **r} for i, r in enumerate(records)])


# ---------------------------------------------------------------------- evaluate
#: Modules the forkserver imports once, so each worker forks with them loaded (no GL context
#: is made before a worker renders).
_PRELOAD = ["numpy", "gymnasium", "mujoco", "dexenvs", "dexenvs.harness.evaluate",
            "dexenvs.harness.safety", "dexenvs.core.env"]


def _mp_context():
    """A forkserver context on Linux (workers fork from a clean server that has the heavy
    modules imported), spawn elsewhere; never plain fork (unsafe with threads and GL)."""
    if sys.platform.startswith("linux"):
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        return ctx
    return mp.get_context("spawn")


def evaluate(policy, env_id: str, episodes: int = 100, seeds=None, env_kwargs=None,
             workers: int = 1, video: str | os.PathLike | None = None, video_episodes=(0,),
             demos=None, log: str | os.PathLike | None = None, training: dict | None = None,
             max_steps: int | None = None, learning_curve: list | None = None) -> Result:
    """Evaluate ``policy`` on ``env_id`` and return the :class:`Result` (not written; see
    :func:`~dexenvs.harness.result.write_result`).

    * ``policy``: a policy object (``action_mode``, ``env_kwargs``, ``reset(seed)``,
      ``act(obs)``) or a path to a policy folder (loaded with ``trainers.api.load_policy``; the
      trainer name, config and training usage come from its manifest).
    * ``episodes``: the first ``episodes`` of :data:`EVAL_SEEDS`; ``seeds`` overrides them.
    * ``env_kwargs``: extra ``gym.make`` keyword arguments on top of the policy's.
    * ``workers``: > 1 runs contiguous blocks of episodes in that many spawned processes
      (the policy object must be picklable); the result is identical to ``workers=1``.
    * ``video``: a ``.gif`` (or ``.mp4`` with imageio-ffmpeg) of the episodes at the indices
      ``video_episodes`` (into the seed list), one after the other, from the env's camera.
    * ``demos``: demonstrations for the imitation error (format in the module docstring).
    * ``log``: per-episode log, CSV if the path ends in ``.csv``, else JSON.
    * ``training``: ``{"env_steps", "wall_seconds", "cpu_threads"}`` of the training run
      (default: the policy's manifest ``extra["usage"]`` or its ``usage`` attribute); a
      ``"learning_curve"`` key, or ``learning_curve``, fills the result's learning curve.
    * ``max_steps``: for smoke tests only: cap episodes at this many steps (passed to
      ``gym.make`` as ``max_episode_steps`` and so recorded in ``env_kwargs``); leaderboard
      results use the env's own episode length.
    """
    import gymnasium as gym

    import dexenvs

    if env_id not in gym.registry:
        raise ValueError(f"unknown env id {env_id!r}; registered dexenvs ids: "
                         f"{', '.join(dexenvs.ENV_IDS)}")
    path = None
    if isinstance(policy, str | os.PathLike):
        path = str(Path(policy))
        policy = _load_policy(path)
    for attr in ("reset", "act"):
        if not callable(getattr(policy, attr, None)):
            raise TypeError(f"policy must have a {attr}() method; got {type(policy).__name__}")
    action_mode = getattr(policy, "action_mode", "joint_pos")
    policy_env = getattr(policy, "env_id", None)
    if policy_env and policy_env != env_id:
        warnings.warn(f"policy was made for {policy_env!r}, evaluating on {env_id!r}",
                      stacklevel=2)
    kwargs = {**dict(getattr(policy, "env_kwargs", None) or {}), **dict(env_kwargs or {})}
    if kwargs.get("action_mode", action_mode) != action_mode:
        raise ValueError(f"env_kwargs action_mode={kwargs['action_mode']!r} conflicts with the "
                         f"policy's action_mode={action_mode!r}")
    kwargs["action_mode"] = action_mode
    if max_steps is not None:
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        kwargs["max_episode_steps"] = int(max_steps)
    seed_list = _seeds(episodes, seeds)
    video_idx: frozenset = frozenset()
    if video is not None:
        from dexenvs.harness.video import check_video_path

        video = check_video_path(video)
        video_idx = frozenset(int(i) for i in video_episodes)
        bad = [i for i in video_idx if not 0 <= i < len(seed_list)]
        if not video_idx or bad:
            raise ValueError(f"video_episodes must be indices in [0, {len(seed_list)}), got "
                             f"{sorted(video_episodes)}")
    make_kwargs = dict(kwargs)
    if video_idx:
        make_kwargs["render_mode"] = "rgb_array"
    demo_map = _demos(demos)
    extra_seeds = sorted(set(demo_map) - set(seed_list))
    if not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    workers = min(int(workers), len(seed_list))
    if workers > 1 and path is None:
        try:
            pickle.dumps(policy)
        except Exception as e:
            raise TypeError(f"workers > 1 sends the policy to other processes, but "
                            f"{type(policy).__name__} can't be pickled ({e}); save it and pass "
                            "its folder, or use workers=1") from e

    spec = _Spec(policy=path if path is not None else policy, env_id=env_id,
                 make_kwargs=make_kwargs, video=video_idx, demos=demo_map)
    # demo seeds outside the evaluation seeds: imitation-only rollouts (negative indices)
    items = list(enumerate(seed_list)) + [(-1 - k, s) for k, s in enumerate(extra_seeds)]
    if workers == 1:
        outputs = _run_chunk(spec, items)
    else:
        bounds = np.linspace(0, len(items), workers + 1).round().astype(int)
        chunks = [items[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
        ctx = _mp_context()
        with ProcessPoolExecutor(max_workers=len(chunks), mp_context=ctx) as pool:
            futures = [pool.submit(_run_chunk, spec, c) for c in chunks]
            outputs = [o for f in futures for o in f.result()]
    outputs.sort(key=lambda o: o[0])
    extra_imitation = [o[1]["imitation_error"] for o in outputs if o[0] < 0]
    outputs = [o for o in outputs if o[0] >= 0]
    episode_dicts = [o[1] for o in outputs]
    records = [EpisodeRecord.from_dict(d) for d in episode_dicts]
    agg = aggregate(records)
    imitation = [r.imitation_error for r in records if r.imitation_error is not None]
    imitation += [float(v) for v in extra_imitation]
    agg["imitation_error"] = float(np.mean(imitation)) if imitation else None

    if video is not None:
        from dexenvs.harness.video import write_video

        frames = [f for o in outputs if o[2] is not None for f in o[2]]
        write_video(video, frames)
    if log is not None:
        _write_log(Path(log), episode_dicts)

    info = _policy_info(policy, path)
    train, curve = _training(training, info["usage"])
    curve = learning_curve if learning_curve is not None else (curve or info["learning_curve"])
    return Result(env_id=env_id, env_kwargs=_jsonable(kwargs), trainer=str(info["trainer"]),
                  trainer_config=info["config"], policy_path=path, training=train,
                  eval_seeds=seed_list, episodes=episode_dicts, **agg,
                  imitation_episodes=len(imitation) if demo_map else None,
                  learning_curve=_jsonable(curve) if curve is not None else None,
                  provenance=provenance())
