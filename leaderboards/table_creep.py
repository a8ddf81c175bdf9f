"""How MuJoCo's soft friction lets a resting cube creep under a load below its friction bound,
and what the contact-proposal template's passive face makes of the same load (``table_creep``).

    python -m leaderboards.table_creep --env CubeTwoFinger-v1 --yaws 0 15 30 [--press 0 0.36 1]

With the cube in the model's resting pose turned by each yaw it applies a constant moment
about the vertical,
then a constant horizontal force, at fractions of MuJoCo's own bound (``mu r N``, ``mu N``;
:func:`trainers.contact_gn.creep.measure_creep`, the hand kept from touching) and prints the
cube's spin (speed) after 10 control steps (``--press N ...``: also with the cube pressed
down by N newtons, the bound growing with it). Then, at the torsion's fractions, the spin the
template's face leaves after one step with ``table_creep`` (0 without it, below its bound).
"""

from __future__ import annotations

import argparse
import math
import sys

SHOWN = (0.1, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def template_spin(template, state, moment: float) -> float:
    """The template cube's spin (rad/s) after one step under a link push of ``moment`` about
    the vertical at a side face's centre, through the passive face."""
    import torch

    from trainers.contact_gn.residuals import Contacts, Weights
    from trainers.contact_gn.template import quat_to_mat, rotate
    from trainers.contact_gn.trainer import face_support

    t = template
    f64 = torch.float64
    k = len(t.link_names) + 1
    half = float(t.object_half[0])
    obj = torch.zeros(1, k, 3, dtype=f64)
    obj[0, 0] = torch.tensor([half, 0.0, 0.0])
    obj[0, -1] = torch.tensor([0.0, 0.0, -half])
    rot = quat_to_mat(state.quat).unsqueeze(1)
    lever = rotate(rot, obj)[0, 0]
    forces = torch.zeros(1, k, 3, dtype=f64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=f64)
    forces[0, 0] = (moment / half) * torch.linalg.cross(up, lever / lever.norm(), dim=-1)
    forces[0, -1, 2] = float(t.mass * -t.gravity[2])
    c = Contacts(obj, obj.clone(), forces, torch.zeros(1, 1, dtype=f64))
    (c.obj_points, c.partner_points, c.forces, c.torsion,
     c.support_moment) = face_support(t, state, c, Weights().friction)
    world = state.pos.unsqueeze(1) + rotate(rot, c.obj_points)
    nxt = t.step(state, torch.zeros(1, t.n_joints, dtype=f64), world, c.forces,
                 torque=c.table_torque())
    return float(nxt.omega[0, 2])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CubeTwoFinger-v1")
    p.add_argument("--yaws", type=float, nargs="+", default=[0.0, 15.0, 30.0], metavar="DEG",
                   help="turns of the cube about the vertical from its model pose (degrees)")
    p.add_argument("--press", type=float, nargs="+", default=[0.0], metavar="N",
                   help="downward forces on the cube (N) to measure under, as a hand pressing")
    a = p.parse_args(argv)
    import gymnasium as gym

    import dexenvs  # noqa: F401
    from dexenvs.cli import resolve_env_id
    from trainers.contact_gn import creep as creep_mod
    from trainers.contact_gn.residuals import Weights
    from trainers.contact_gn.trainer import DEFAULT_LINKS, LINKS, _task_name, template_for

    try:
        env_id = resolve_env_id(a.env)
        env = gym.make(env_id)
    except (ValueError, gym.error.Error) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    u = env.unwrapped
    links = LINKS.get(_task_name(env_id), DEFAULT_LINKS)
    print(f"{env_id}: spin (rad/s) and speed (mm/s) after 10 steps of {u.control_dt:g} s under "
          f"a constant load, at fractions of MuJoCo's friction bound")
    env.reset(seed=0)
    try:
        t = template_for(u, links, "float64", table_torsion=True, passive_face=True,
                         table_creep=True)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("yaw   channel       " + " ".join(f"{f:>7.2f}" for f in SHOWN) + "   k")
    n_sub = int(round(u.control_dt / u.model.opt.timestep))
    for yaw in a.yaws:
        for press in a.press:
            shown = creep_mod.measure_creep(u.model, u.data, u.model.body(t.object_body).id,
                                            t.torsion_radius, n_sub, fractions=SHOWN,
                                            press=press, yaw=math.radians(yaw))
            for name, mult, unit in (("torsion", 1.0, "rad/s per N m"),
                                     ("slide", 1000.0, "m/s per N")):
                c = shown[name]
                label = name if press == 0 else f"{name}+{press:g}N"
                print(f"{yaw:<5g} {label:<13s} " + " ".join(f"{mult * r:7.3g}"
                                                          for r in c.rates)
                      + f"   {c.k:.4g} {unit}")
    state = t.initial_state(u.data.qpos[None], u.data.qvel[None])
    weight = float(t.mass * -t.gravity[2])
    c = t.table_creep["torsion"]
    spins = [template_spin(t, state, f * c.mu_model * t.torsion_radius * weight)
             for f in SHOWN]
    print(f"{'':<5s} {'template':<13s} " + " ".join(f"{s:7.3g}" for s in spins)
          + f"   (one step with table_creep, its law measured at yaw 0; the face's own bound "
          f"is at {Weights().friction / c.mu_model:.2f} of MuJoCo's)")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
