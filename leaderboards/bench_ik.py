"""Execution-layer benchmarks on the UR5e + Shadow hand (30 DoF, 6 keypoints, all limits).

    python -m leaderboards.bench_ik [--quick]

1. Single-step IK (mink) solve time per QP backend: median and p99 over random keypoint
   commands (each a +-2 cm box around the current keypoints, the env's action box).
2. Windowed trajectory QP (N = 10): median time per control step (all SQP iterations) per
   backend.
3. Tracking (cf. Table II of the hand-arm-from-demonstration paper): a recorded turning motion of
   the six keypoints (the hand's keypoints turned +-0.6 rad about the palm normal at 1 Hz and
   carried +-5 cm sideways at 0.5 Hz: fast enough that the velocity and acceleration limits
   bind) replayed through the windowed layer for window lengths 3, 4, 5, 7, 10,
   the robot following each command exactly; the mean squared keypoint error (m^2) per length.
4. Stress: random keypoint commands (the full +-1 action box) through every env in
   ``action_mode="keypoints"`` with the IK executor: joint-limit or command-range violations,
   NaN observations and QP failures.

The last line is ``ik_median_ms=... window_median_ms=... violations=...``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import mujoco
import numpy as np
import qpsolvers

import dexenvs
from dexenvs.control.ik import SOLVERS as IK_SOLVERS
from dexenvs.control.ik import IKExecutor
from dexenvs.control.keypoints import KEYPOINT_BOX, KeypointCommand
from dexenvs.control.robot import apply_kinematically
from dexenvs.control.window import SOLVERS as WINDOW_SOLVERS
from dexenvs.control.window import WindowExecutor

ENV = "dexenvs/CubeGrasp-v2"


def _base():
    env = gym.make(ENV, mount="ur5e")
    env.reset(seed=0)
    return env.unwrapped


def _apply(base, ex, ctrl):
    apply_kinematically(base, ex.robot, ctrl)


def bench_ik(n: int) -> dict[str, tuple[float, float]]:
    out = {}
    for solver in IK_SOLVERS:
        base = _base()
        ex = IKExecutor(base, solver=solver)
        rng = np.random.default_rng(0)
        times = []
        for i in range(n):
            if i % 50 == 0:
                base.reset(seed=i)
                ex.reset()
            cmd = KeypointCommand(ex.current_keypoints()
                                  + rng.uniform(-KEYPOINT_BOX, KEYPOINT_BOX, (6, 3)))
            t0 = time.perf_counter()
            ctrl, _ = ex.solve(cmd)
            times.append(time.perf_counter() - t0)
            _apply(base, ex, ctrl)
        out[solver] = (1e3 * np.median(times), 1e3 * np.percentile(times, 99))
    return out


def bench_window(n: int) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for solver in WINDOW_SOLVERS:
        if solver not in qpsolvers.available_solvers:
            out[solver] = None
            continue
        base = _base()
        ex = WindowExecutor(base, solver=solver)
        rng = np.random.default_rng(0)
        times = []
        for _ in range(n):
            cmd = KeypointCommand(ex.current_keypoints()
                                  + rng.uniform(-KEYPOINT_BOX, KEYPOINT_BOX, (6, 3)), horizon=0.2)
            t0 = time.perf_counter()
            ctrl, _ = ex.solve(cmd)
            times.append(time.perf_counter() - t0)
            _apply(base, ex, ctrl)
        out[solver] = 1e3 * float(np.median(times))
    return out


def _reference(base, ex, steps: int) -> np.ndarray:
    """The recorded turning motion: (steps + 10, 6, 3) keypoint positions at 25 Hz."""
    kp = ex.current_keypoints()
    palm = kp[0]
    normal = -base.data.site_xmat[base.palm_site].reshape(3, 3)[:, 1]
    t = np.arange(steps + 10) * base.control_dt
    ref = np.empty((len(t), *kp.shape))
    for i, ti in enumerate(t):
        angle = 0.6 * np.sin(2 * np.pi * 1.0 * ti)
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, normal, angle)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        shift = np.array([0.0, 0.05 * np.sin(2 * np.pi * 0.5 * ti), 0.0])
        ref[i] = (kp - palm) @ rot.reshape(3, 3).T + palm + shift
    return ref


def bench_tracking(steps: int, lengths=(3, 4, 5, 7, 10)) -> dict[int, float]:
    out = {}
    for n_kf in lengths:
        base = _base()
        ex = WindowExecutor(base, n_keyframes=n_kf, sqp_iters=4)
        ref = _reference(base, ex, steps)
        errs = []
        for i in range(steps):
            ctrl, _ = ex.track(ref[i:i + n_kf])
            _apply(base, ex, ctrl)
            # the command just applied is the plan's keyframe 1, meant for ref[i + 1]
            errs.append(np.mean(np.sum((ex.current_keypoints() - ref[i + 1]) ** 2, axis=1)))
        out[n_kf] = float(np.mean(errs[10:]))  # after the start-up transient
    return out


def stress(steps_per_env: int) -> dict[str, int]:
    counts = {"steps": 0, "violations": 0, "nan": 0, "qp_failures": 0}
    for env_id in dexenvs.ENV_IDS:
        env = gym.make(env_id, action_mode="keypoints")
        base = env.unwrapped
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(steps_per_env):
            obs, _, term, trunc, info = env.step(env.action_space.sample())
            counts["steps"] += 1
            ctrl = base.data.ctrl
            q = base.data.qpos[base.robot_qadr]
            rng = base.robot_joint_range
            bad = (np.any(ctrl < base.ctrl_low - 1e-9) or np.any(ctrl > base.ctrl_high + 1e-9)
                   or np.any(q < rng[:, 0] - 0.02) or np.any(q > rng[:, 1] + 0.02))
            counts["violations"] += int(bad)
            counts["nan"] += int(not np.isfinite(obs).all())
            counts["qp_failures"] += int(info.get("ik_failed", False))
            if term or trunc:
                env.reset()
        env.close()
    return counts


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    args = parser.parse_args(argv)
    n_ik, n_win, n_track, n_stress = (100, 10, 30, 50) if args.quick else (2000, 100, 150, 0)
    if not args.quick:
        n_stress = 10_000 // len(dexenvs.ENV_IDS) + 1
    print(f"1. single-step IK on {ENV} (mount ur5e): 30 DoF, 6 keypoints, all limits")
    ik = bench_ik(n_ik)
    for solver, (med, p99) in ik.items():
        print(f"   {solver:9s} median {med:6.2f} ms   p99 {p99:6.2f} ms")
    print("2. windowed QP, N = 10, per control step (2 SQP iterations)")
    win = bench_window(n_win)
    for solver, med in win.items():
        print(f"   {solver:9s} " + ("not installed" if med is None else f"median {med:7.1f} ms"))
    print("3. tracking a recorded turning motion, MSE of keypoint positions (m^2)")
    track = bench_tracking(n_track)
    print("   window length " + " ".join(f"{n:>9d}" for n in track))
    print("   MSE           " + " ".join(f"{v:9.2e}" for v in track.values()))
    print(f"4. stress, random keypoint commands over {len(dexenvs.ENV_IDS)} envs (IK executor)")
    st = stress(n_stress)
    print(f"   steps {st['steps']}  limit violations {st['violations']}  NaN {st['nan']}  "
          f"QP failures {st['qp_failures']}")
    best_ik = min(m for m, _ in ik.values())
    default_win = win["clarabel"]
    print(f"ik_median_ms={best_ik:.3f} window_median_ms={default_win:.1f} "
          f"violations={st['violations']}")


if __name__ == "__main__":
    main()
