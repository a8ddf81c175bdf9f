"""Where CubeTwoFinger's first finger and thumb can pinch the cube: a kinematic reach study.

    python -m leaderboards.reach_two_finger [--radius 0.026] [--tol 0.003] [--search] [--json]

A pinch that turns the cube about the vertical holds two opposite faces, so the first-finger
tip sits at ``c + R n(l)`` and the thumb tip at ``c - R n(l)``, where ``c`` is the cube centre,
``n(l)`` the horizontal unit vector at angle ``l`` (the *pinch line*, thumb to finger) and ``R``
the tip site's distance from the centre when its pad touches a face: 26 mm by default, the 4 cm
cube's 20 mm half-size plus the distal pads' radius (7 mm for the finger, 9 mm for the thumb),
less the few millimetres the site sits off the pad's axis. Turning the cube by a pinch-and-twist
sweeps ``l``; regrasping on the next face pair moves ``l`` back by a quarter turn. So:

* the longest interval of pinch lines both tips can reach (the *window*) bounds what one stroke
  can turn the cube;
* a window shorter than a quarter turn (pi/2) means that after one stroke the next face pair
  cannot be pinched on the same side, so strokes cannot be chained either.

The study samples the joint ranges of the finger (FFJ3, FFJ2, FFJ1 with FFJ0 following its
coupling tendon) and the thumb (THJ4..THJ0), computes the tip sites by forward kinematics of
the env's own model at the fixed mount, and asks, for each pinch line in steps of 0.05 rad,
whether both tips have a sample within ``--tol`` of their points, at the cube's height and at
``--heights`` offsets from it (the window is the longest run over any one height). ``--search``
repeats it with the cube moved (equivalently, the hand moved the other way) over a grid of
offsets, to show where the hand would have to sit for the pinch-and-twist to work. This is
geometry only: no contact, no collision, no joint speeds; a window is necessary for the
strategy, not sufficient.

Measured (see the CHANGELOG): at the env's cube centre the window is 0.40 rad at R = 26 mm
(0.15 rad at 21 mm, where the expert aims to squeeze), and the task asks for turns of 45-90
degrees.
"""

from __future__ import annotations

import argparse
import itertools
import json

import gymnasium as gym
import mujoco
import numpy as np
from scipy.spatial import cKDTree

import dexenvs  # noqa: F401  (registers the ids)
from dexenvs.control.robot import build_robot_model

ENV_ID = "dexenvs/CubeTwoFinger-v1"
FINGER = ("FFJ3", "FFJ2", "FFJ1")
THUMB = ("THJ4", "THJ3", "THJ2", "THJ1", "THJ0")
STEP = 0.05  # rad between pinch lines
LINES = np.arange(-np.pi, np.pi, STEP)


def _joint(model: mujoco.MjModel, short: str) -> int:
    for j in range(model.njnt):
        if model.joint(j).name.endswith("_" + short) or model.joint(j).name == short:
            return j
    raise KeyError(f"no joint {short!r} in the model")


def tip_samples(env, joints: tuple[str, ...], site: int, points: int) -> np.ndarray:
    """Tip-site positions (N, 3) over a grid of ``points`` values per joint in ``joints``
    (their full ranges); a joint coupled to a sampled one by a tendon follows it."""
    m = env.unwrapped.model
    d = mujoco.MjData(m)
    d.qpos[:] = env.unwrapped.data.qpos
    robot = build_robot_model(env.unwrapped)
    qadr = [int(m.jnt_qposadr[_joint(m, j)]) for j in joints]
    dof_of = {int(m.jnt_dofadr[_joint(m, j)]): a for j, a in zip(joints, qadr, strict=True)}
    follow = []  # (follower qpos adr, leader qpos adr, ratio, follower range)
    for tendon_dofs, coefs in robot.couplings:
        dofs = [int(x) for x in tendon_dofs]
        lead = [i for i, x in enumerate(dofs) if x in dof_of]
        if len(dofs) == 2 and len(lead) == 1:
            i = lead[0]
            other = dofs[1 - i]
            jnt = int(np.flatnonzero(m.jnt_dofadr == other)[0])
            follow.append((int(m.jnt_qposadr[jnt]), dof_of[dofs[i]],
                           -coefs[i] / coefs[1 - i], m.jnt_range[jnt]))
    grids = [np.linspace(*m.jnt_range[_joint(m, j)], points) for j in joints]
    out = []
    for values in itertools.product(*grids):
        d.qpos[qadr] = values
        for adr, lead, ratio, rng in follow:
            d.qpos[adr] = np.clip(ratio * d.qpos[lead], *rng)
        mujoco.mj_kinematics(m, d)
        out.append(d.site_xpos[site].copy())
    return np.array(out)


class PinchReach:
    """The pinch lines both tips reach around a cube centre (see the module docstring)."""

    def __init__(self, env, finger_points: int = 25, thumb_points: int = 11) -> None:
        u = env.unwrapped
        self.finger = cKDTree(tip_samples(env, FINGER, u.keypoint_sites["ff_tip"],
                                          finger_points))
        self.thumb = cKDTree(tip_samples(env, THUMB, u.keypoint_sites["th_tip"], thumb_points))

    def lines(self, centre: np.ndarray, radius: float, tol: float) -> np.ndarray:
        """Boolean per :data:`LINES`: both tips within ``tol`` of their pinch points."""
        n = np.stack([np.cos(LINES), np.sin(LINES), np.zeros_like(LINES)], axis=1)
        return ((self.finger.query(centre + radius * n)[0] < tol)
                & (self.thumb.query(centre - radius * n)[0] < tol))

    def window(self, centre, radius: float, tol: float,
               heights=(0.0,)) -> tuple[float, float | None, float | None]:
        """Longest circular run of reachable pinch lines over the ``heights`` (offsets of
        the tips from the cube centre's height): (length in rad, first line, last line)."""
        best = (0.0, None, None)
        for h in heights:
            ok = self.lines(np.asarray(centre, dtype=float) + [0.0, 0.0, h], radius, tol)
            n = len(ok)
            if ok.all():
                return (2 * np.pi, -np.pi, np.pi)
            run, start = 0, 0
            for i in range(2 * n):
                if ok[i % n]:
                    if run == 0:
                        start = i
                    run += 1
                    if run * STEP > best[0]:
                        last = LINES[(start + run - 1) % n]
                        best = (run * STEP, float(LINES[start % n]), float(last))
                else:
                    run = 0
        return best


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--radius", type=float, default=0.026,
                   help="tip-site distance from the cube centre while pinching (m)")
    p.add_argument("--tol", type=float, default=0.003, help="reach tolerance (m)")
    p.add_argument("--heights", type=float, nargs="+", default=[-0.008, -0.004, 0.0, 0.004],
                   help="tip heights tried, relative to the cube centre (m)")
    p.add_argument("--search", action="store_true",
                   help="also search cube offsets from the env's placement")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    if not (args.radius > 0 and args.tol > 0):
        raise SystemExit("--radius and --tol must be > 0")

    env = gym.make(ENV_ID)
    env.reset(seed=0)
    u = env.unwrapped
    centre = np.array(u.task.centre, dtype=float)
    reach = PinchReach(env)
    length, first, last = reach.window(centre, args.radius, args.tol, args.heights)
    result = {"env_id": ENV_ID, "radius": args.radius, "tol": args.tol,
              "heights": args.heights, "window_rad": length, "window_lines": [first, last],
              "quarter_turn_rad": np.pi / 2, "task_turn_rad": [np.pi / 4, np.pi / 2]}
    print(f"{ENV_ID}: pinch lines both tips reach within {args.tol * 1000:.1f} mm at "
          f"R = {args.radius * 1000:.1f} mm around the cube centre: {length:.2f} rad"
          + (f" ({first:+.2f} .. {last:+.2f})" if first is not None else ""))
    print(f"  the task asks for turns of {np.pi / 4:.2f}-{np.pi / 2:.2f} rad; chaining strokes "
          f"needs a window of at least a quarter turn ({np.pi / 2:.2f} rad)")
    if args.search:
        rows = []
        grid = itertools.product(np.arange(-0.035, 0.0051, 0.005),
                                 np.arange(-0.025, 0.0151, 0.005),
                                 np.arange(-0.01, 0.0301, 0.005))
        for dx, dy, dz in grid:
            off = np.array([dx, dy, dz])
            w = reach.window(centre + off, args.radius, args.tol, args.heights)
            rows.append((w[0], [round(float(v), 3) for v in off], w[1], w[2]))
        rows.sort(key=lambda r: -r[0])
        result["search"] = [{"cube_offset": o, "window_rad": w, "window_lines": [a, b]}
                            for w, o, a, b in rows[:10]]
        print("  cube offsets from the env's placement (hand frame = world here) with the "
              "widest windows:")
        for w, o, a, b in rows[:5]:
            print(f"    offset {o} m: {w:.2f} rad ({a:+.2f} .. {b:+.2f})")
    if args.json:
        print(json.dumps(result))
    env.close()
    return result


if __name__ == "__main__":
    main()
