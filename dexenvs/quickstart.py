"""The quick end-to-end run: train, evaluate, record, rank.

    python -m dexenvs.quickstart [--env dexenvs/CubeTwoFinger-v1] [--trainer contact_gn]
                                 [--budget-seconds 45] [--episodes 10] [--workers 2]
                                 [--out outputs/quickstart]

1. trains a policy with a registered trainer: by default the contact-proposal trainer
   ``contact_gn`` (Gauss-Newton on its template model, one CPU thread) for 45 s on
   CubeTwoFinger. At that budget it does not turn the cube (0 % success; at 300 s neither,
   see the leaderboard); the run shows the whole pipeline with a learning trainer,
2. saves it as a policy folder,
3. evaluates it with the harness on the first ``--episodes`` frozen evaluation seeds, recording
   a GIF of the first episode,
4. writes the result JSON and rebuilds a leaderboard (README.md + plots) from it.

Everything goes under ``--out`` (the committed leaderboard in ``leaderboards/`` is not touched);
each file's path is printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import dexenvs  # noqa: E402


def run(env_id: str, trainer: str, episodes: int, workers: int, out: Path,
        budget_seconds: float = 45.0) -> dict:
    if env_id not in dexenvs.ENV_IDS:
        raise SystemExit(f"unknown env id {env_id!r}; registered ids: {', '.join(dexenvs.ENV_IDS)}")
    import trainers
    from dexenvs.harness import evaluate, write_result
    from leaderboards.build import build

    name = env_id.rsplit("/", maxsplit=1)[-1]
    t0 = time.perf_counter()
    learner = trainers.make(trainer)
    policy = learner.fit(env_id, trainers.Budget(seconds=budget_seconds), seed=0)
    policy_dir = policy.save(out / "policy" / f"{trainer}_{name}", overwrite=True)
    video = out / f"{trainer}_{name}.gif"
    result = evaluate(policy, env_id, episodes=episodes, workers=workers, video=video,
                      training=dict(learner.usage))
    result_path = write_result(result, root=out / "results")
    board = build(results_dir=out / "results", out_dir=out / "leaderboard")
    return {"env_id": env_id, "trainer": trainer, "policy": policy_dir, "video": video,
            "result": result_path, "leaderboard": out / "leaderboard" / "README.md",
            "plots": out / "leaderboard" / "plots", "summary": board,
            "success_at_end": result.success_at_end, "ci": result.success_at_end_ci,
            "safe_deploy_rate": result.safe_deploy_rate, "mean_return": result.mean_return,
            "wall_seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="Train, evaluate, record and rank one policy.")
    parser.add_argument("--env", default="dexenvs/CubeTwoFinger-v1", help="a registered env id")
    parser.add_argument("--trainer", default="contact_gn", help="a registered trainer")
    parser.add_argument("--budget-seconds", type=float, default=45.0,
                        help="training wall-clock budget (seconds)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"))
    args = parser.parse_args(argv)
    if not args.budget_seconds > 0:
        parser.error(f"--budget-seconds must be > 0, got {args.budget_seconds}")
    r = run(args.env, args.trainer, args.episodes, args.workers, args.out, args.budget_seconds)
    lo, hi = r["ci"]
    note = {"random": " (a reference trainer: no learning)",
            "zero": " (a reference trainer: no learning)",
            "contact_gn": f" for {args.budget_seconds:g} s (expect 0 success: contact_gn does "
                          "not solve the cube tasks yet; see leaderboards/README.md)"}
    print(f"{r['env_id']}: trainer {r['trainer']}{note.get(r['trainer'], '')}")
    print(f"  success at end {r['success_at_end']:.2f} [{lo:.2f}, {hi:.2f}] over "
          f"{args.episodes} episodes, safe deploy {r['safe_deploy_rate']:.2f}, "
          f"mean return {r['mean_return']:.2f} ({r['wall_seconds']:.0f} s in all)")
    for key in ("policy", "result", "video", "leaderboard", "plots"):
        print(f"  {key:12s} {r[key]}")
    return r


if __name__ == "__main__":
    main()
