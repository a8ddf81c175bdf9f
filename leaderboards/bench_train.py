"""Training throughput of the RL baselines against the env's raw single-process step rate.

    python -m leaderboards.bench_train [--env dexenvs/CubeGrasp-v2] [--seconds 90]
                                       [--trainers sb3_ppo sb3_sac ...]

First the env alone: ``env.step`` with uniform random actions in the baselines' action mode
(``joint_delta``), one process, best of 3 runs of 500 steps. Then each trainer trains with its
default config for the task (``baselines/configs``) for ``--seconds`` of wall time on all
available cores, and the script prints its env steps per second over the second half of the
run (from the learning-curve points, so process start-up and the off-policy algorithms' random
warm-up are left out) and over the whole run, each divided by the raw rate measured in the
same invocation. A ratio above 1 means the parallel envs more than pay for the learning.
The last line is machine-readable: ``<trainer>=<ratio> ...``.
"""

from __future__ import annotations

import argparse
import time

DEFAULT_TRAINERS = ("sb3_ppo", "sb3_sac", "sb3_td3", "sb3_her", "torchrl_ppo")


def raw_rate(env_id: str, steps: int = 500, repeats: int = 3) -> float:
    import gymnasium as gym
    import numpy as np

    import dexenvs  # noqa: F401

    env = gym.make(env_id, action_mode="joint_delta")
    rng = np.random.default_rng(0)
    best = 0.0
    try:
        for r in range(repeats):
            env.reset(seed=r)
            t = time.perf_counter()
            for _ in range(steps):
                a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    env.reset()
            best = max(best, steps / (time.perf_counter() - t))
    finally:
        env.close()
    return best


def second_half_rate(curve: list[dict]) -> float | None:
    points = [p for p in curve if p.get("wall_seconds") is not None]
    if len(points) < 2:
        return None
    end = points[-1]
    mid = min(points[:-1], key=lambda p: abs(p["wall_seconds"] - end["wall_seconds"] / 2))
    dt = end["wall_seconds"] - mid["wall_seconds"]
    return (end["env_steps"] - mid["env_steps"]) / dt if dt > 0 else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="dexenvs/CubeGrasp-v2")
    parser.add_argument("--seconds", type=float, default=90.0,
                        help="training wall time per trainer (default 90)")
    parser.add_argument("--trainers", nargs="+", default=list(DEFAULT_TRAINERS))
    args = parser.parse_args(argv)

    import trainers
    from baselines.common import available_cores

    raw = raw_rate(args.env)
    print(f"{args.env}: raw env.step {raw:.0f} steps/s (one process, joint_delta, random "
          f"actions); {available_cores()} cores available")
    print(f"{'trainer':<13} {'env steps':>9} {'wall s':>7} {'steps/s':>8} {'2nd half':>8} "
          f"{'ratio':>6}")
    ratios = {}
    for name in args.trainers:
        trainer = trainers.make(name)
        policy = trainer.fit(args.env, trainers.Budget(seconds=args.seconds), seed=0,
                             progress=False)
        steps, wall = policy.usage["env_steps"], policy.usage["wall_seconds"]
        late = second_half_rate(policy.learning_curve)
        rate = late if late is not None else steps / wall
        ratios[name] = rate / raw
        print(f"{name:<13} {steps:>9} {wall:>7.1f} {steps / wall:>8.0f} "
              f"{'—' if late is None else f'{late:.0f}':>8} {rate / raw:>6.2f}", flush=True)
    print(" ".join(f"{k}={v:.3f}" for k, v in ratios.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
