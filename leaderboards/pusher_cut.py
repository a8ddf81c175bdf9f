"""How much of a slow fingertip push on the resting cube the contact-proposal template's pusher
limit keeps, without and with ``pusher_face`` (the limit counting the passive face's hold).

    python -m leaderboards.pusher_cut --env CubeTwoFinger-v1 [--speed 0.05] [--offset 12] \\
        [--loads 0.5 0.9 1.5 2 5 10] [--coupled]

The template of the env (``passive_face``, ``passive_table``), its cube at rest on the table in
the reset state of seed 0, the first contact link's joints all turning at ``--speed`` rad/s,
so that the link moves a few millimetres a second into the face it meets. The link pushes
along that face's inward normal at ``--offset`` mm from its centre, with a force of each of
``--loads`` times the face's sliding bound (``mu m g``, the residual's friction). Per load the
script prints the fraction of the push each limit keeps, the fraction at which the pushed
point leaves the link exactly as fast as the link moves after the whole step (the face
included; found by bisection), and the cube's speed and spin after that step under the push
``pusher_face`` keeps. ``--coupled``: the face's sliding friction and torsion share one
bound (``coupled_face``), so that a push off the face's centre turns the cube as it slides.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

LOADS = (0.5, 0.9, 1.5, 2.0, 5.0, 10.0)


def push_contacts(template, point, force):
    """Contacts of a single push: the first link's object point ``point`` (3, object frame)
    with world force ``force`` (3,), the other links' zero, the partners at the link origins,
    and the table pairs carrying the cube's weight below its centre."""
    import torch

    from trainers.contact_gn.residuals import Contacts

    t = template
    n_links, k = len(t.link_names), t.n_pairs
    obj = torch.zeros(1, k, 3, dtype=t.dtype)
    obj[0, 0] = torch.as_tensor(point, dtype=t.dtype)
    obj[0, n_links:, 2] = -float(t.object_half_min)
    forces = torch.zeros(1, k, 3, dtype=t.dtype)
    forces[0, 0] = torch.as_tensor(force, dtype=t.dtype)
    forces[0, n_links:, 2] = t.mass * t.gravity_norm / (k - n_links)
    return Contacts(obj, torch.zeros(1, k, 3, dtype=t.dtype), forces)


def whole_step(template, state, qdot, contacts, friction: float):
    """``(separation rate (m/s) of the first link's point along its normal, the template's
    next state)`` after the whole step under ``contacts``: the table's push limited, then the
    passive face's friction and moments, as ``decode`` does after the pusher limit."""
    import torch

    from trainers.contact_gn.residuals import pair_normals
    from trainers.contact_gn.template import quat_to_mat, rotate
    from trainers.contact_gn.trainer import face_support, passive_support

    t = template
    c = dataclasses.replace(contacts)
    c.forces = passive_support(t, state, c.forces)
    (c.obj_points, c.partner_points, c.forces, c.torsion,
     c.support_moment) = face_support(t, state, c, friction)
    rot = quat_to_mat(state.quat)
    world = state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), c.obj_points)
    nxt = t.step(state, qdot, world, c.forces, torque=c.torque())
    pos0, mat0 = t.link_poses(state.q)
    pos1, mat1 = t.link_poses(nxt.q)
    normal = pair_normals(t, state.quat, c.obj_points[:, :1], c.partner_points[:, :1],
                          mat0[:, :1])[0, 0]
    r = rot[0] @ c.obj_points[0, 0]
    v_obj = nxt.vel[0] + torch.linalg.cross(nxt.omega[0], r, dim=-1)
    p = c.partner_points[0, 0]
    v_link = (pos1[0, 0] + mat1[0, 0] @ p - pos0[0, 0] - mat0[0, 0] @ p) / t.dt
    return float((v_obj - v_link) @ normal), nxt


def measure(template, state, *, speed: float = 0.05, offset: float = 0.012,
            loads=LOADS, friction: float = 0.8) -> dict:
    """The rows the script prints: per load (times the face's sliding bound), the fraction of
    the push kept without and with ``pusher_face`` (``free``, ``face``), the exact fraction
    (``exact``, by bisection) and the cube's speed (m/s) and spin (rad/s) after the step
    under the ``face`` push; also the link's approach speed (m/s) along the normal."""
    import torch

    from trainers.contact_gn.template import quat_to_mat
    from trainers.contact_gn.trainer import pusher_limit

    t = template
    qdot = torch.zeros_like(state.q)
    qdot[0, :] = speed
    pos0, _ = t.link_poses(state.q)
    pos1, _ = t.link_poses(state.q + t.dt * qdot)
    v_link = (pos1[0, 0] - pos0[0, 0]) / t.dt
    rot = quat_to_mat(state.quat)[0]
    local = rot.T @ -v_link
    axis = int(local.abs().argmax())
    point = torch.zeros(3, dtype=t.dtype)
    point[(axis + 1) % 3] = offset
    point[axis] = float(t.object_shape.half[axis]) * float(torch.sign(local[axis]))
    normal = -rot @ t.object_shape.normal(point[None])[0]
    bound = friction * t.mass * t.gravity_norm
    kept_face = t.pusher_face
    rows = []
    try:
        for load in loads:
            force = load * bound * normal

            def kept(face, f=force):
                t.pusher_face = face
                c = pusher_limit(t, state, qdot, push_contacts(t, point, f),
                                 passive_table=True, friction=friction)
                return float(c.forces[0, 0] @ normal) / float(f @ normal), c

            lo, hi = 0.0, 1.0
            if whole_step(t, state, qdot, push_contacts(t, point, force), friction)[0] <= 0:
                lo = 1.0
            else:
                for _ in range(40):
                    mid = 0.5 * (lo + hi)
                    rate = whole_step(t, state, qdot, push_contacts(t, point, mid * force),
                                      friction)[0]
                    lo, hi = (lo, mid) if rate > 0 else (mid, hi)
            free, _ = kept(False)
            face, c = kept(True)
            _, nxt = whole_step(t, state, qdot, c, friction)
            rows.append({"load": float(load), "free": free, "face": face, "exact": lo,
                         "speed": float(nxt.vel[0, :2].norm()),
                         "spin": float(nxt.omega[0, 2])})
    finally:
        t.pusher_face = kept_face
    return {"approach": float(v_link @ normal), "bound": bound, "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CubeTwoFinger-v1")
    p.add_argument("--speed", type=float, default=0.05,
                   help="the first link's joint speeds (rad/s, all of them)")
    p.add_argument("--offset", type=float, default=12.0,
                   help="the push's point from the face's centre (mm)")
    p.add_argument("--loads", type=float, nargs="+", default=list(LOADS),
                   help="pushes, in multiples of the face's sliding bound")
    p.add_argument("--coupled", action="store_true",
                   help="the face's sliding friction and torsion share one bound")
    a = p.parse_args(argv)
    import gymnasium as gym
    import torch

    from leaderboards.face_limit import resting_template
    from trainers.contact_gn.residuals import Weights

    if any(x <= 0 for x in a.loads):
        print(f"error: --loads must be > 0, got {a.loads}", file=sys.stderr)
        return 2
    try:
        env, env_id, t = resting_template(a.env, table_torsion=True, passive_face=True,
                                          pusher_face=True, coupled_face=a.coupled)
    except (ValueError, gym.error.Error) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    u = env.unwrapped
    state = t.initial_state(u.data.qpos[None], u.data.qvel[None])
    state = dataclasses.replace(state, vel=torch.zeros_like(state.vel),
                                omega=torch.zeros_like(state.omega))
    res = measure(t, state, speed=a.speed, offset=a.offset / 1000.0, loads=a.loads,
                  friction=Weights().friction)
    print(f"{env_id}: {t.link_names[0]} moving {1000 * res['approach']:.2f} mm/s into the "
          f"cube's face, pushing {a.offset:g} mm off its centre; the face's sliding bound "
          f"{res['bound']:.3f} N" + (" (one bound with the torsion's)" if a.coupled else ""))
    print("load (x bound)  kept: free cube  pusher_face  exact   cube after: speed mm/s  "
          "spin rad/s")
    for r in res["rows"]:
        print(f"{r['load']:>14g}  {r['free']:>15.4f}  {r['face']:>11.4f}  {r['exact']:>5.4f}"
              f"   {1000 * r['speed']:>21.2f}  {r['spin']:>10.3f}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
