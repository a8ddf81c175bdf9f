"""How far MuJoCo's joints lag the targets a kinematic plan sets, and how much of it
``contact_gn``'s ``servo_lag`` model (:meth:`trainers.contact_gn.template.TemplateModel.robot_step`)
predicts.

    python -m leaderboards.servo_lag --env CubeGrasp-v2 [--episodes 6] [--steps 25] \\
        [--speed 1.0] [--json OUT.json]

From each reset (seeds 0, 1, ...) the script drives every commanded joint with smooth random
velocity commands (each joint, with probability one half per step, asks for a speed drawn up
to ``--speed`` times the trainer's command limit, reached within its acceleration limit),
integrated into position targets, open loop, as a deployed ``contact_gn`` policy does. It
rolls the lag model forward from the same start with the same commands, and reports per joint
group (the arm, the wrist, the fingers, the thumb) the RMS distance over all steps of MuJoCo's
joint positions from the targets (what a template without the lag assumes) and from the lag
model's. Joints pushed against their limits lag in neither model; the commands are random, so
some are."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _group(name: str) -> str:
    if not name.startswith("rh_"):
        return "arm"
    if name.startswith("rh_WR"):
        return "wrist"
    if name.startswith("rh_TH"):
        return "thumb"
    return "fingers"


def measure(env_id: str, episodes: int = 6, steps: int = 25, speed: float = 1.0,
            seed: int = 0) -> dict:
    """``{group: {"target": RMS, "model": RMS, "joints": n}}`` (radians or metres) over
    ``episodes`` open-loop rollouts of ``steps`` control steps (see the module's doc)."""
    import gymnasium as gym
    import torch

    import dexenvs  # noqa: F401
    from trainers.contact_gn.trainer import DEFAULT_LINKS, LINKS, _task_name, template_for

    if episodes < 1 or steps < 1:
        raise ValueError(f"episodes and steps must be >= 1, got {episodes} and {steps}")
    if not 0.0 < speed <= 1.0:
        raise ValueError(f"speed must be in (0, 1] (a fraction of the command limit), got "
                         f"{speed}")
    env = gym.make(env_id if env_id.startswith("dexenvs/") else f"dexenvs/{env_id}")
    try:
        base = env.unwrapped
        env.reset(seed=seed)
        t = template_for(base, LINKS.get(_task_name(env.spec.id), DEFAULT_LINKS), "float64",
                         servo_lag=True)
        rng = np.random.default_rng(seed)
        n, idx = t.n_joints, t.qpos_index.numpy()
        vl, al = speed * t.vel_limit.numpy(), t.acc_limit.numpy()
        err_target, err_model = [], []
        for ep in range(episodes):
            env.reset(seed=seed + ep)
            d = base.data
            targets = d.ctrl[base.active_actuators].copy()
            q = torch.as_tensor(d.qpos[idx][None].copy())
            lag = torch.as_tensor(targets[None]) - q
            u = np.zeros(n)
            for _ in range(steps):
                want = rng.uniform(-vl, vl) * (rng.random(n) < 0.5)
                u = u + np.clip(want - u, -al * t.dt, al * t.dt)
                targets = np.clip(targets + t.dt * u, t.act_low, t.act_high)
                env.step((2.0 * (targets - t.act_low) / (t.act_high - t.act_low) - 1.0)
                         .astype(np.float32))
                q, lag = t.robot_step(q, lag, torch.as_tensor(u[None]))
                q = torch.minimum(torch.maximum(q, t.q_low), t.q_high)
                real = d.qpos[idx]
                err_target.append(targets - real)
                err_model.append(q[0].numpy() - real)
    finally:
        env.close()
    err_target, err_model = np.array(err_target), np.array(err_model)
    out = {}
    for group in ("arm", "wrist", "fingers", "thumb"):
        cols = [j for j, name in enumerate(t.joint_names) if _group(name) == group]
        if not cols:
            continue
        out[group] = {"target": float(np.sqrt((err_target[:, cols] ** 2).mean())),
                      "model": float(np.sqrt((err_model[:, cols] ** 2).mean())),
                      "joints": len(cols),
                      "tau": sorted({round(float(t.servo_tau[j]), 4) for j in cols})}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CubeGrasp-v2")
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    a = p.parse_args(argv)
    try:
        res = measure(a.env, a.episodes, a.steps, a.speed, a.seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.env}: RMS of MuJoCo's joints from the targets / from the lag model, "
          f"{a.episodes} x {a.steps} steps of random commands at up to {a.speed:g} of the "
          "limit")
    for group, r in res.items():
        print(f"  {group:8s} ({r['joints']:2d} joints, tau {', '.join(map(str, r['tau']))} s): "
              f"{r['target']:.4f} / {r['model']:.4f}  ({r['target'] / r['model']:.1f}x)")
    if a.json:
        from dexenvs.io import write_json

        write_json(a.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
