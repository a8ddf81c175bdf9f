"""The ``dexenvs`` command line: list and inspect envs, train, evaluate, render, leaderboard.

    dexenvs list
    dexenvs info ID [key=value ...]
    dexenvs train --trainer NAME --env ID [--budget-seconds S] [--budget-steps N] [--seed K]
                  [--out DIR] [key=value ...]
    dexenvs train --trainer NAME --help           # the trainer's config fields, documented
    dexenvs eval (--policy DIR | --trainer NAME --env ID) [--episodes N] [--seeds A:B]
                 [--workers W] [--video PATH] [--log PATH] [--json] [--no-save]
                 [--results DIR] [--max-steps N]
    dexenvs render [ID] --out FILE [--policy DIR] [--steps N] [key=value ...]
    dexenvs leaderboard build [--results DIR] [--out DIR]

Also ``python -m dexenvs.cli ...``. Mistakes a user can make (an unknown env id or trainer, a
bad ``--seeds`` range, a missing or unreadable policy folder, an invalid config value) print one
line ``dexenvs: error: <message>`` on stderr and exit with status 2, without a traceback.

Only ``argparse`` is imported up front: trainers, the harness, MuJoCo and matplotlib are imported
by the subcommands that use them.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from pathlib import Path
from typing import Any

PROG = "dexenvs"
DEFAULT_BUDGET_SECONDS = 600.0
RUN_FILE = "run.json"  # written by `train` beside the policy folder: budget used, command


class UserError(ValueError):
    """A mistake on the command line; printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of usage + message
        raise UserError(f"{message} (see '{self.prog} --help')")


# ---------------------------------------------------------------------------- helpers
def _env_ids() -> tuple[str, ...]:
    import dexenvs

    return dexenvs.ENV_IDS


def resolve_env_id(name: str) -> str:
    """A registered id from ``dexenvs/Name-v0``, ``Name-v0`` or ``Name`` (latest version)."""
    import dexenvs

    ids = dexenvs.ENV_IDS
    if name in ids:
        return name
    candidates = [i for i in ids if i == f"{dexenvs.NAMESPACE}/{name}"]
    if not candidates:
        candidates = sorted(i for i in ids if i.rsplit("-v", 1)[0] in
                            (name, f"{dexenvs.NAMESPACE}/{name}"))[-1:]
    if candidates:
        return candidates[0]
    import difflib

    close = difflib.get_close_matches(name, ids, n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]}?" if close else ""
    raise UserError(f"unknown env id {name!r}{hint} (run '{PROG} list' for the registered ids)")


def _task_class(env_id: str):
    import dexenvs
    from dexenvs.tasks import TASKS, task_class

    for task_name, entry in TASKS.items():
        if f"{dexenvs.NAMESPACE}/{entry.env_name}-v{entry.version}" == env_id:
            return task_class(task_name)
    raise UserError(f"no task class for {env_id!r}")


def _summary(cls) -> str:
    import inspect

    doc = inspect.getdoc(cls) or ""
    first = doc.split("\n\n")[0]
    if first.startswith("``") and ":" in first:  # "``dexenvs/X-v0``: what it is."
        first = first.split(":", 1)[1]
    return " ".join(first.split())


def parse_kv(pairs: list[str], what: str = "argument") -> dict[str, Any]:
    """``key=value`` strings to a dict; values are JSON when they parse (numbers, true/false,
    null, lists), strings otherwise."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UserError(f"expected {what} as key=value, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def parse_seeds(text: str) -> list[int]:
    """``"A:B"`` -> ``list(range(A, B))`` (``B > A >= 0``)."""
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        a, b = int(start), int(stop)
    except ValueError:
        raise UserError(f"--seeds expects A:B (two integers, the seeds range(A, B)), "
                        f"got {text!r}") from None
    if a < 0 or b <= a:
        raise UserError(f"--seeds {text}: need 0 <= A < B")
    return list(range(a, b))


def _trainers():
    try:
        import trainers
        from trainers import api
    except ImportError as exc:
        raise UserError(f"the trainers package is not available ({exc})") from exc
    return trainers, api


def _trainer_class(name: str):
    trainers, api = _trainers()
    registered = list(trainers.names())
    if name not in registered:
        raise UserError(f"unknown trainer {name!r}; registered trainers: "
                        f"{', '.join(registered) or '(none)'}")
    return trainers.get(name)


def _config_fields(cls) -> list[tuple]:
    _, api = _trainers()
    return list(api.config_fields(cls))


def _fmt_default(value: Any) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def _fmt_type(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def config_help(name: str) -> str:
    cls = _trainer_class(name)
    fields = _config_fields(cls)
    lines = [f"config fields of trainer {name!r} (override as key=value after the options):"]
    note = getattr(cls, "config_note", "")
    if note:
        lines.append(f"  ({note.format(name=name)})")
    if not fields:
        lines.append("  (none)")
    for fname, ftype, default, fhelp in fields:
        lines.append(f"  {fname} ({_fmt_type(ftype)}, default {_fmt_default(default)})")
        for line in (fhelp or "(undocumented)").strip().splitlines():
            lines.append(f"      {line.strip()}")
    return "\n".join(lines)


def _budget(args, default_seconds: float | None):
    trainers, _ = _trainers()
    seconds, steps = args.budget_seconds, args.budget_steps
    if seconds is None and steps is None:
        if default_seconds is None:
            return trainers.Budget(steps=1)
        seconds = default_seconds
    return trainers.Budget(seconds=seconds, steps=steps)


def _policy_dir(path: str) -> Path:
    p = Path(path)
    if not p.exists():
        raise UserError(f"policy folder {path!r} does not exist")
    if not p.is_dir():
        raise UserError(f"--policy expects a policy folder, and {path!r} is a file")
    if not (p / "manifest.json").exists() and (p / "policy" / "manifest.json").exists():
        return p / "policy"  # the run folder `dexenvs train` wrote
    return p


def _load_policy(path: str):
    trainers, _ = _trainers()
    folder = _policy_dir(path)
    return folder, trainers.load_policy(folder)


def _run_info(policy_folder: Path) -> dict:
    """The run.json `train` wrote beside (or in) the policy folder, or {}."""
    for p in (policy_folder / RUN_FILE, policy_folder.parent / RUN_FILE):
        try:
            info = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(info, dict):
            return info
    return {}


def _resume_dir(path: str) -> str:
    """A checkpoint folder, or the latest checkpoint of a run folder (``DIR/checkpoints``)."""
    trainers, _ = _trainers()
    p = Path(path)
    if not p.is_dir():
        raise UserError(f"--resume folder {path!r} does not exist")
    if (p / "manifest.json").exists():
        return str(p)
    latest = trainers.latest_checkpoint(p)
    if latest is None:
        raise UserError(f"{path!r} is neither a checkpoint folder nor a run folder with "
                        "checkpoints/step-*")
    return str(latest)


def _make_env(env_id: str, **kwargs):
    import gymnasium as gym

    try:
        return gym.make(env_id, **kwargs)
    except TypeError as exc:  # an env keyword argument that does not exist
        raise UserError(f"cannot make {env_id} with these keyword arguments: {exc}") from None


def _out_path(trainer: str, env_id: str, seed: int) -> Path:
    return Path("outputs") / trainer / env_id.rsplit("/", 1)[-1] / f"seed{seed}"


def _setup_logging() -> None:
    """Trainers log progress lines on the ``trainers`` logger when stderr is no terminal."""
    import logging

    log = logging.getLogger("trainers")
    if not log.handlers and not logging.getLogger().handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)


def _print_err(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- commands
def cmd_list(args) -> int:
    for env_id in _env_ids():
        print(f"{env_id:<26} {_summary(_task_class(env_id))}")
    return 0


def _describe_space(space) -> str:
    shape = getattr(space, "shape", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if shape is not None and low is not None and high is not None and low.size:
        lo, hi = float(low.min()), float(high.max())
        return f"{type(space).__name__} shape {tuple(shape)} in [{lo:g}, {hi:g}] {space.dtype}"
    return str(space)


def cmd_info(args) -> int:
    import inspect

    import gymnasium as gym
    import numpy as np

    env_id = resolve_env_id(args.env_id)
    kwargs = parse_kv(args.env_kwargs, "an env keyword argument")
    cls = _task_class(env_id)
    env = _make_env(env_id, **kwargs)
    try:
        base = env.unwrapped
        obs, _ = env.reset(seed=0)
        _, _, _, _, step_info = env.step(np.zeros(env.action_space.shape, np.float32))
        print(env_id)
        print(f"task class: {cls.__module__}.{cls.__name__}")
        if kwargs:
            print(f"env kwargs: {', '.join(f'{k}={v!r}' for k, v in kwargs.items())}")
        spec = gym.spec(env_id)
        mount = getattr(getattr(base, "mount_info", None), "name", None) or getattr(
            base, "mount", None)
        print(f"max episode steps: {spec.max_episode_steps}; control dt: "
              f"{getattr(base, 'control_dt', float('nan')):g} s; action mode: "
              f"{getattr(base, 'action_mode', '?')}" + (f"; mount: {mount}" if mount else ""))
        print(f"action space: {_describe_space(env.action_space)}")
        print(f"observation space: {_describe_space(env.observation_space)}")
        print("observation layout:")
        for name, sl in base.obs_layout.items():
            print(f"  {name:<14} [{sl.start}:{sl.stop}]  ({sl.stop - sl.start})")
        terms = step_info.get("reward_terms") or {}
        if terms:
            print(f"reward terms: {', '.join(terms)}")
        print()
        print(f"{cls.__name__}:")
        for line in (inspect.getdoc(cls) or "(no docstring)").splitlines():
            print(f"  {line}" if line else "")
    finally:
        env.close()
    return 0


def _make_trainer(args):
    """The trainer ``--trainer`` names, configured by the trailing key=value overrides."""
    cls = _trainer_class(args.trainer)
    trainers, api = _trainers()
    overrides = api.parse_overrides(cls, list(args.overrides))
    return trainers.make(args.trainer, **overrides), overrides


def cmd_train(args) -> int:
    if args.help or args.list_config:
        print(args.parser.format_help().rstrip())
        if args.trainer:
            print()
            print(config_help(args.trainer))
        else:
            try:
                names = ", ".join(_trainers()[0].names())
            except UserError as exc:
                names = f"unavailable: {exc}"
            print(f"\ntrainers: {names}\n(pass --trainer NAME --help for its config fields)")
        return 0
    if not args.trainer:
        raise UserError("train needs --trainer NAME (see 'dexenvs train --help')")
    if not args.env:
        raise UserError("train needs --env ID (see 'dexenvs list')")
    env_id = resolve_env_id(args.env)
    if args.eval < 0 or args.workers < 1:
        raise UserError("--eval must be >= 0 and --workers >= 1")
    trainer, overrides = _make_trainer(args)
    budget = _budget(args, DEFAULT_BUDGET_SECONDS)
    out = Path(args.out) if args.out else _out_path(args.trainer, env_id, args.seed)
    policy_dir = out / "policy"
    if policy_dir.exists():
        raise UserError(f"{policy_dir} already exists; pass another --out (results and "
                        "policies are never overwritten)")
    resume = _resume_dir(args.resume) if args.resume else None
    env_kwargs = parse_kv(args.env_kwarg, "--env-kwarg")
    _print_err(f"training {args.trainer} on {env_id} (seed {args.seed}, budget "
               f"{_fmt_budget(budget)}) -> {out}")
    _setup_logging()
    policy = trainer.fit(env_id, budget, seed=args.seed, out=out, resume=resume,
                         env_kwargs=env_kwargs)
    saved = Path(policy.save(policy_dir) or policy_dir)
    usage = dict(getattr(trainer, "usage", {}) or {})
    command = _train_command(args, env_id)
    run = {"trainer": args.trainer, "env_id": env_id, "seed": args.seed,
           "budget": {"seconds": budget.seconds, "steps": budget.steps},
           "overrides": overrides, "env_kwargs": env_kwargs, "usage": usage,
           "policy": str(saved), "command": command}
    from dexenvs.io import write_json

    write_json(out / RUN_FILE, run)
    used = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                     for k, v in usage.items())
    print(f"saved policy to {saved}" + (f" ({used})" if used else ""))
    if not args.eval:
        print(f"evaluate it with: {PROG} eval --policy {shlex.quote(str(saved))}")
        return 0
    from dexenvs.harness import evaluate, write_result

    _print_err(f"evaluating on {env_id}: {args.eval} episodes (frozen evaluation seeds)")
    result = evaluate(str(saved), env_id, episodes=args.eval, workers=args.workers)
    if isinstance(getattr(result, "trainer_config", None), dict):
        result.trainer_config.setdefault("command", command)
    for line in _result_lines(result):
        print(line)
    print(f"wrote {write_result(result, root=args.results)}")
    return 0


def _fmt_budget(budget) -> str:
    parts = []
    if budget.seconds is not None:
        parts.append(f"{budget.seconds:g} s")
    if budget.steps is not None:
        parts.append(f"{budget.steps} env steps")
    return " / ".join(parts)


def _train_command(args, env_id: str) -> str:
    parts = [PROG, "train", "--trainer", args.trainer, "--env", env_id, "--seed", str(args.seed)]
    if args.budget_seconds is not None:
        parts += ["--budget-seconds", f"{args.budget_seconds:g}"]
    if args.budget_steps is not None:
        parts += ["--budget-steps", str(args.budget_steps)]
    if args.budget_seconds is None and args.budget_steps is None:
        parts += ["--budget-seconds", f"{DEFAULT_BUDGET_SECONDS:g}"]
    for kv in args.env_kwarg:
        parts += ["--env-kwarg", kv]
    parts += list(args.overrides)
    return " ".join(shlex.quote(p) for p in parts)


def cmd_eval(args) -> int:
    seeds = parse_seeds(args.seeds) if args.seeds else None
    if seeds is not None and args.episodes is not None and args.episodes != len(seeds):
        raise UserError(f"--episodes {args.episodes} disagrees with --seeds {args.seeds} "
                        f"({len(seeds)} seeds); give one of them")
    if args.episodes is not None and args.episodes < 1:
        raise UserError("--episodes must be at least 1")
    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise UserError("--max-steps must be at least 1")
    training, command = None, None
    if args.policy:
        if args.trainer:
            raise UserError("give either --policy DIR or --trainer NAME --env ID, not both")
        if args.overrides:
            raise UserError(f"config overrides ({' '.join(args.overrides)}) only apply with "
                            "--trainer; a saved policy keeps its config")
        if args.env_kwarg:
            raise UserError("--env-kwarg only applies with --trainer; a saved policy keeps "
                            "its env kwargs")
        folder, policy = _load_policy(args.policy)  # fails early, with CheckpointError's text
        env_id = resolve_env_id(args.env) if args.env else policy.env_id
        command = _run_info(folder).get("command")
        policy_ref: Any = str(folder)  # the result records the folder, trainer and config
    elif args.trainer:
        if not args.env:
            raise UserError("eval --trainer NAME also needs --env ID")
        env_id = resolve_env_id(args.env)
        trainer, _ = _make_trainer(args)
        _setup_logging()
        policy_ref = trainer.fit(env_id, _budget(args, None), seed=args.seed,
                                 env_kwargs=parse_kv(args.env_kwarg, "--env-kwarg"))
        training = dict(getattr(trainer, "usage", {}) or {}) or None
    else:
        raise UserError("eval needs --policy DIR, or --trainer NAME with --env ID")

    from dexenvs.harness import evaluate, write_result

    n = len(seeds) if seeds is not None else (args.episodes or 100)
    _print_err(f"evaluating on {env_id}: {n} episodes"
               + (f" (seeds {seeds[0]}..{seeds[-1]})" if seeds else " (frozen evaluation seeds)")
               + (f", {args.workers} workers" if args.workers > 1 else ""))
    demos = None
    if args.demos:
        from dexenvs import demos as demo_io

        demos = demo_io.harness_demos(demo_io.load(env_id, split="heldout", name=args.demos))
        _print_err(f"imitation error against the {len(demos)} held-out demos of "
                   f"{demo_io.dataset_id(env_id, args.demos)}")
    result = evaluate(policy_ref, env_id, episodes=n, seeds=seeds, workers=args.workers,
                      video=args.video, log=args.log, training=training,
                      max_steps=args.max_steps, demos=demos)
    if command and isinstance(getattr(result, "trainer_config", None), dict):
        result.trainer_config.setdefault("command", command)
    saved = None
    if not args.no_save:
        saved = write_result(result, root=args.results)
    if args.json:
        print(json.dumps(result.to_dict(), indent=2, sort_keys=True))
        if saved:
            _print_err(f"wrote {saved}")
        return 0
    for line in _result_lines(result):
        print(line)
    if args.video:
        print(f"video: {args.video}")
    if saved:
        print(f"wrote {saved}")
    return 0


def _rate(value: float, ci) -> str:
    text = f"{value:.3f}"
    if ci and len(ci) == 2:
        text += f" [{ci[0]:.3f}, {ci[1]:.3f}]"
    return text


def _result_lines(result) -> list[str]:
    d = result.to_dict() if hasattr(result, "to_dict") else dict(result)
    tts = d.get("median_time_to_success")
    imitation = d.get("imitation_error")
    lines = [f"{d['env_id']}  trainer {d['trainer']}  {len(d.get('episodes') or [])} episodes",
             f"  success at end  {_rate(d['success_at_end'], d.get('success_at_end_ci'))}",
             f"  success once    {_rate(d['success_once'], d.get('success_once_ci'))}",
             f"  mean return     {_rate(d['mean_return'], d.get('mean_return_ci'))}",
             f"  safe deploy     {d['safe_deploy_rate']:.3f}",
             "  median time to success  " + (f"{tts:.3g} s" if tts is not None else "—")]
    if imitation is not None:
        lines.append(f"  imitation error {imitation:.4g}")
    return lines


def cmd_render(args) -> int:
    import numpy as np

    from dexenvs.harness.video import check_video_path, write_video

    out = check_video_path(args.out)
    if args.steps < 1:
        raise UserError("--steps must be at least 1")
    kwargs = parse_kv(args.env_kwargs, "an env keyword argument")
    policy = None
    if args.policy:
        _, policy = _load_policy(args.policy)
        env_id = resolve_env_id(args.env_id) if args.env_id else policy.env_id
        kwargs = {**(policy.env_kwargs or {}), "action_mode": policy.action_mode, **kwargs}
    elif args.env_id:
        env_id = resolve_env_id(args.env_id)
    else:
        raise UserError("render needs an env ID (or --policy DIR)")
    env = _make_env(env_id, render_mode="rgb_array", width=args.width, height=args.height,
                    camera=args.camera, **kwargs)
    try:
        env.action_space.seed(args.seed)
        obs, _ = env.reset(seed=args.seed)
        if policy is not None:
            policy.reset(args.seed)
        frames = [env.render()]
        for _ in range(args.steps):
            action = policy.act(obs) if policy is not None else env.action_space.sample()
            obs, _, terminated, truncated, _ = env.step(np.asarray(action, np.float32))
            frames.append(env.render())
            if terminated or truncated:
                break
    finally:
        env.close()
    if args.fps is not None:
        write_video(out, frames, fps=args.fps)
    else:
        write_video(out, frames)
    who = f"policy {args.policy}" if policy is not None else "random actions"
    print(f"wrote {out} ({len(frames)} frames of {env_id}, {who})")
    return 0


def cmd_sweep(args) -> int:
    from dexenvs.harness.sweep import grid, sweep

    if not args.trainers or not args.envs:
        raise UserError("sweep needs --trainers NAME [NAME ...] and --envs ID [ID ...]")
    for name in args.trainers:
        _trainer_class(name)  # unknown names fail here with the list of known ones
    env_ids = [resolve_env_id(e) for e in args.envs]
    if args.episodes < 1 or args.workers < 1:
        raise UserError("--episodes and --workers must be at least 1")
    steps = args.budget_steps
    seconds = args.budget_seconds
    if steps is None and seconds is None:
        steps = 1
    jobs = grid(list(args.trainers), env_ids, list(args.seeds), budget_seconds=seconds,
                budget_steps=steps, episodes=args.episodes, max_steps=args.max_steps,
                results=args.results)
    where = f"Ray at {args.ray}" if args.ray else f"{args.workers} local worker(s)"
    _print_err(f"sweep: {len(jobs)} jobs on {where}")
    records = sweep(jobs, workers=args.workers, ray_address=args.ray)
    failed = 0
    for rec in records:
        job = rec["job"]
        label = f"{job['trainer']} {job['env_id']} seed {job['seed']}"
        if "error" in rec:
            failed += 1
            print(f"FAILED {label}: {rec['error']}")
        else:
            print(f"ok     {label}: success_at_end {rec['success_at_end']:.3f} -> {rec['result']}")
    print(f"{len(records) - failed} of {len(records)} jobs succeeded")
    return 1 if failed else 0


def cmd_demos(args) -> int:
    from dexenvs import demos

    if args.action == "generate":
        env_id = resolve_env_id(args.env)
        report = demos.generate(env_id, args.episodes, seed=args.seed,
                                speed_jitter=args.speed_jitter, name=args.name,
                                overwrite=args.overwrite,
                                env_kwargs=parse_kv(args.env_kwarg, "--env-kwarg"),
                                progress=_print_err)
        print(f"{report.dataset_id}: {report.episodes} episodes ({report.steps} steps) written "
              f"to {report.path}; {report.dropped} failed episode(s) dropped; "
              f"{report.seconds:.1f} s")
        return 0
    if args.action == "list":
        root = demos.data_root()
        found = sorted(p.parent.parent.relative_to(root)
                       for p in root.glob("dexenvs/*/*/data/metadata.json"))
        if not found:
            print(f"no dexenvs datasets under {root}")
        for did in found:
            meta = json.loads((root / did / "data" / "metadata.json").read_text())
            print(f"{did}  episodes={meta.get('total_episodes')}  "
                  f"steps={meta.get('total_steps')}")
        return 0
    raise UserError(f"unknown demos action {args.action!r}; use generate or list")


def cmd_leaderboard(args) -> int:
    if args.action != "build":
        raise UserError(f"unknown leaderboard action {args.action!r}")
    from leaderboards.build import build, summary_lines

    summary = build(args.results, args.out)
    for line in summary_lines(summary):
        print(line)
    return 0


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Dexterous Shadow-hand environments: list, inspect, "
                     "train, evaluate, render, and build the leaderboard.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("list", help="registered env ids with one-line descriptions",
                       description="List every registered env id with a one-line description.")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("info", help="spaces, observation layout, reward terms, success rule",
                       description="Describe one env: action and observation spaces, the "
                                   "observation layout, reward terms and the task's docstring "
                                   "(success rule, metrics).")
    p.add_argument("env_id", metavar="ID", help="env id, e.g. dexenvs/CubeGrasp-v2 or CubeGrasp")
    p.add_argument("env_kwargs", nargs="*", metavar="key=value",
                   help="env keyword arguments, e.g. mount=floating touch=true")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("train", add_help=False, help="train a policy with a registered trainer",
                       description="Train a policy and save it (a policy folder) under --out. "
                                   "Trailing key=value pairs override the trainer's config; "
                                   "'--trainer NAME --help' lists them.")
    p.add_argument("-h", "--help", action="store_true",
                   help="show this help (with --trainer: also that trainer's config fields)")
    p.add_argument("--list-config", action="store_true",
                   help="list the trainer's config fields with their documentation")
    p.add_argument("--trainer", metavar="NAME", help="registered trainer name")
    p.add_argument("--env", metavar="ID", help="env id")
    _budget_args(p)
    p.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    p.add_argument("--out", metavar="DIR",
                   help="run folder (default outputs/<trainer>/<env name>/seed<K>); the policy "
                        "goes to DIR/policy, periodic checkpoints to DIR/checkpoints")
    p.add_argument("--resume", metavar="DIR", help="continue from this checkpoint folder")
    p.add_argument("--env-kwarg", action="append", default=[], metavar="KEY=VALUE",
                   help="env keyword argument (repeatable), e.g. --env-kwarg mount=floating")
    p.add_argument("--eval", type=int, default=0, metavar="N",
                   help="after training, evaluate the saved policy with the harness on the "
                        "first N frozen evaluation seeds and write the result (default 0: no)")
    p.add_argument("--workers", type=int, default=1, metavar="W",
                   help="evaluation worker processes with --eval (default 1)")
    p.add_argument("--results", default="leaderboards/results", metavar="DIR",
                   help="where the --eval result is written (default leaderboards/results)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    p.set_defaults(func=cmd_train, parser=p)

    p = sub.add_parser("eval", help="evaluate a policy with the harness and record the result",
                       description="Evaluate a saved policy (--policy DIR), or a trainer fitted "
                                   "on the spot (--trainer NAME --env ID; default budget: 1 env "
                                   "step, meant for the reference trainers), on the frozen "
                                   "evaluation seeds; the result is written under --results "
                                   "(never over an older file) unless --no-save.")
    p.add_argument("--policy", metavar="DIR", help="policy folder (or a run folder from train)")
    p.add_argument("--trainer", metavar="NAME", help="registered trainer name")
    p.add_argument("--env", metavar="ID",
                   help="env id (required with --trainer; with --policy the policy's env)")
    p.add_argument("--episodes", type=int, metavar="N",
                   help="episodes, on the first N frozen evaluation seeds (default 100)")
    p.add_argument("--seeds", metavar="A:B", help="evaluate on seeds range(A, B) instead")
    p.add_argument("--workers", type=int, default=1, metavar="W",
                   help="parallel worker processes (results identical to 1; default 1)")
    p.add_argument("--video", metavar="PATH", help="record the first episode to PATH")
    p.add_argument("--log", metavar="PATH", help="per-episode log (.csv or .json)")
    p.add_argument("--max-steps", type=int, metavar="N",
                   help="cap episodes at N steps (smoke tests only; recorded in env_kwargs)")
    p.add_argument("--demos", metavar="NAME",
                   help="report the imitation error against the held-out split of the env's "
                        "demo dataset NAME (e.g. expert; see 'demos generate')")
    p.add_argument("--json", action="store_true", help="print the result JSON on stdout")
    p.add_argument("--no-save", action="store_true", help="do not write the result file")
    p.add_argument("--results", default="leaderboards/results", metavar="DIR",
                   help="where results are written (default leaderboards/results)")
    p.add_argument("--seed", type=int, default=0, help="training seed with --trainer (default 0)")
    _budget_args(p, " with --trainer (default: 1 env step)")
    p.add_argument("--env-kwarg", action="append", default=[], metavar="KEY=VALUE",
                   help="env keyword argument with --trainer (repeatable), e.g. mount=floating")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides with --trainer")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("render", help="write a short GIF/MP4 of random actions or a policy",
                       description="Render a short video (GIF, or MP4 with imageio-ffmpeg) of "
                                   "random actions, or of --policy.")
    p.add_argument("env_id", metavar="ID", nargs="?", help="env id (default: the policy's env)")
    p.add_argument("--out", required=True, metavar="FILE", help="output .gif or .mp4")
    p.add_argument("--policy", metavar="DIR", help="policy folder (default: random actions)")
    p.add_argument("--steps", type=int, default=50, metavar="N",
                   help="env steps at most (default 50; stops at the episode's end)")
    p.add_argument("--seed", type=int, default=0, help="reset seed (default 0)")
    p.add_argument("--camera", default="front", help="front, side or top (default front)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--fps", type=int, default=None, help="frames per second (default 25)")
    p.add_argument("env_kwargs", nargs="*", metavar="key=value", help="env keyword arguments")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("sweep", help="train + evaluate a grid of trainers x envs x seeds",
                       description="Run the grid of train+evaluate jobs, each writing its own "
                                   "result file (a failed job loses nothing else): in local "
                                   "worker processes, or on a Ray cluster with --ray.")
    p.add_argument("--trainers", nargs="+", metavar="NAME", help="registered trainer names")
    p.add_argument("--envs", nargs="+", metavar="ID", help="env ids")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], metavar="K",
                   help="training seeds (default 0)")
    _budget_args(p, " per job (default: 1 env step, meant for the reference trainers)")
    p.add_argument("--episodes", type=int, default=100, metavar="N",
                   help="evaluation episodes per job (default 100)")
    p.add_argument("--max-steps", type=int, metavar="N",
                   help="cap evaluation episodes at N steps (smoke tests only)")
    p.add_argument("--workers", type=int, default=1, metavar="W",
                   help="local worker processes (default 1)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run on Ray: a cluster address, 'auto', or 'local' for a local instance "
                        "(needs the ray extra)")
    p.add_argument("--results", default="leaderboards/results", metavar="DIR",
                   help="where results are written (default leaderboards/results)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("demos", help="record scripted-expert demonstrations (Minari datasets)",
                       description="Demonstration datasets in Minari format, recorded from the "
                                   "scripted experts; stored under $MINARI_DATASETS_PATH or "
                                   "~/.minari/datasets.")
    dsub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=_Parser)
    g = dsub.add_parser("generate", help="roll the expert out and keep the successful episodes",
                        description="Roll the env's scripted expert out on seeds SEED.. and "
                                    "write the successful episodes as the Minari dataset "
                                    "dexenvs/<Env>/<name>-v0 (failed ones are dropped and "
                                    "counted). Same arguments, same data.")
    g.add_argument("--env", required=True, metavar="ID", help="env id, e.g. CubeGrasp")
    g.add_argument("--episodes", required=True, type=int, metavar="N",
                   help="episodes to roll out (seeds SEED .. SEED+N-1)")
    g.add_argument("--seed", type=int, default=0, help="first seed (default 0; < 1,000,000)")
    g.add_argument("--speed-jitter", type=float, default=0.0, metavar="F",
                   help="play each episode at a constant speed drawn log-uniformly from "
                        "[1/(1+F), 1+F] (default 0: speed 1)")
    g.add_argument("--name", metavar="NAME",
                   help="dataset name (default expert, or expert-jitter with --speed-jitter)")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    g.add_argument("--env-kwarg", action="append", default=[], metavar="KEY=VALUE",
                   help="env keyword argument (repeatable), e.g. mount=floating")
    dsub.add_parser("list", help="the dexenvs datasets in the data folder",
                    description="List the dexenvs demonstration datasets in the data folder.")
    p.set_defaults(func=cmd_demos)

    p = sub.add_parser("leaderboard", help="build the leaderboard README and plots",
                       description="Leaderboard tools.")
    lsub = p.add_subparsers(dest="action", metavar="ACTION", parser_class=_Parser)
    b = lsub.add_parser("build", help="write README.md and plots/ from the result files",
                        description="Build the leaderboard (README.md and plots/) from the "
                                    "result JSON files; malformed files are reported and "
                                    "skipped.")
    b.add_argument("--results", default="leaderboards/results", metavar="DIR",
                   help="folder of result files (default leaderboards/results)")
    b.add_argument("--out", default="leaderboards", metavar="DIR",
                   help="output folder (default leaderboards)")
    p.set_defaults(func=cmd_leaderboard, leaderboard_parser=p)
    return parser


def _budget_args(p, extra: str = "") -> None:
    default = extra or " (default 600 when neither is given)"
    p.add_argument("--budget-seconds", type=float, metavar="S",
                   help=f"wall-clock budget in seconds{default}")
    p.add_argument("--budget-steps", type=int, metavar="N", help=f"env-step budget{extra}")


def _user_error_types() -> tuple[type[BaseException], ...]:
    types: list[type[BaseException]] = [UserError, ValueError, FileNotFoundError,
                                        NotADirectoryError, FileExistsError, PermissionError]
    for module, name in (("trainers.api", "CheckpointError"), ("dexenvs.harness", "ResultError"),
                         ("gymnasium.error", "Error")):
        mod = sys.modules.get(module)
        cls = getattr(mod, name, None) if mod is not None else None
        if isinstance(cls, type) and issubclass(cls, BaseException):
            types.append(cls)
    return tuple(types)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, KeyError | FileExistsError | PermissionError):
        text = f"{type(exc).__name__}: {text}"
    return text


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args, extra = parser.parse_known_args(argv)
        # key=value pairs may come after options too ("--seed 3 lr=0.1"): argparse takes a
        # positional list in one piece, so gather the stragglers here
        dest = {"info": "env_kwargs", "render": "env_kwargs", "train": "overrides",
                "eval": "overrides"}.get(args.command)
        stray = [a for a in extra if dest is None or a.startswith("-") or "=" not in a]
        if stray:
            raise UserError(f"unrecognized arguments: {' '.join(stray)} (see '{PROG} "
                            f"{args.command or ''} --help')".replace("  ", " "))
        if dest is not None:
            setattr(args, dest, [*getattr(args, dest), *extra])
        if args.command is None:
            raise UserError("no command given; choose one of: list, info, train, eval, render, "
                            "sweep, demos, leaderboard (see 'dexenvs --help')")
        if args.command == "leaderboard" and args.action is None:
            raise UserError("leaderboard needs an action: build (see 'dexenvs leaderboard "
                            "--help')")
        if args.command == "demos" and args.action is None:
            raise UserError("demos needs an action: generate or list (see 'dexenvs demos "
                            "--help')")
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        _print_err(f"{PROG}: interrupted")
        return 130
    except BrokenPipeError:  # e.g. `dexenvs list | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:
        if isinstance(exc, _user_error_types()):
            _print_err(f"{PROG}: error: {_one_line(exc)}")
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
