"""The quick end-to-end run: train, evaluate, record, rank.

    python -m dexenvs.quickstart [--env dexenvs/CubeGrasp-v2] [--trainer random]
                                 [--episodes 10] [--workers 2] [--out outputs/quickstart]

1. trains a policy with a registered trainer (``random`` by default: the suite has no learning
   trainer yet, so this "training" takes no env steps; later releases swap in a learning one),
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
        budget_seconds: float = 60.0) -> dict:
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
    parser.add_argument("--env", default="dexenvs/CubeGrasp-v2", help="a registered env id")
    parser.add_argument("--trainer", default="random", help="a registered trainer")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"))
    args = parser.parse_args(argv)
    r = run(args.env, args.trainer, args.episodes, args.workers, args.out)
    lo, hi = r["ci"]
    print(f"{r['env_id']}: trainer {r['trainer']}"
          + (" (a reference trainer; no learning trainer ships yet)"
             if r["trainer"] in ("random", "zero") else ""))
    print(f"  success at end {r['success_at_end']:.2f} [{lo:.2f}, {hi:.2f}] over "
          f"{args.episodes} episodes, safe deploy {r['safe_deploy_rate']:.2f}, "
          f"mean return {r['mean_return']:.2f} ({r['wall_seconds']:.0f} s in all)")
    for key in ("policy", "result", "video", "leaderboard", "plots"):
        print(f"  {key:12s} {r[key]}")
    return r


if __name__ == "__main__":
    main()
