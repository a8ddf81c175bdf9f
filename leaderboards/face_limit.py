"""Where MuJoCo's resting cube gives way under a push and a twist together, beside the
contact-proposal template's passive face with separate bounds and with ``coupled_face``.

    python -m leaderboards.face_limit --env CubeTwoFinger-v1 [--directions 0 15 30 45 60 75 90]
        [--response 0.9 1 1.05 1.1 1.2 1.5 2] [--cone elliptic] [--impratio 10]

A horizontal force ``F`` and a moment ``M`` about the vertical act together on the cube at rest
on the table, in a fixed proportion: the direction ``a`` in the plane of ``(F / (mu N),
M / (mu N r))`` (``r`` the template's torsion lever, the corners' distance from the centre; 0
degrees a pure push, 90 a pure twist). Per direction the script bisects the length of the load
in those units at which the cube gives way: in MuJoCo, when it moves faster than 5 cm/s after
10 control steps (:func:`trainers.contact_gn.creep.breakaway`, the hand kept from touching
it); in the template, when its face (friction ``mu`` the residual's 0.8, MuJoCo's own in the
last column) lets it move at all after one step, with separate bounds for the sliding and
the torsion (the default) and with one shared bound (``coupled_face``).

With ``--response`` it also prints, per direction and load length (in the same units), how
fast the cube moves and turns after one control step from rest in MuJoCo
(:func:`trainers.contact_gn.creep.step_response`) and in the template with ``coupled_face`` at
MuJoCo's friction, and the spin times the step (the template's turn over the step; for
MuJoCo, whose spin changes within the step, only a measure of its pace): the template's
face stops the light cube's turn within a step, so a plan turns it by single steps whose load
passes the bound, and this is how far each model turns it for a given excess. ``--cone`` and
``--impratio`` measure MuJoCo's cube with other friction-cone settings (on a copy of the
env's model; the env itself keeps its pyramidal cone and impratio 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys

DIRECTIONS = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0)


def resting_template(env_name: str, **template_kw):
    """``(env, env_id, template)``: the env of ``env_name`` (an id or its short name) reset
    with seed 0, and its contact-proposal template with the default contact links and
    ``template_kw`` (``trainers.contact_gn.trainer.template_for``'s options). Raises
    ``ValueError`` (an unknown id, a template option the env cannot have) or gymnasium's
    error."""
    import gymnasium as gym

    import dexenvs  # noqa: F401
    from dexenvs.cli import resolve_env_id
    from trainers.contact_gn.trainer import DEFAULT_LINKS, LINKS, _task_name, template_for

    env_id = resolve_env_id(env_name)
    env = gym.make(env_id)
    env.reset(seed=0)
    try:
        t = template_for(env.unwrapped, LINKS.get(_task_name(env_id), DEFAULT_LINKS),
                         "float64", **template_kw)
    except ValueError:
        env.close()
        raise
    return env, env_id, t


def template_moves(template, state, force: float, moment: float, friction: float) -> bool:
    """Whether the template's resting cube moves after one step under a link force ``force``
    (N, along world x, at its centre of mass) and a link moment ``moment`` (N m) about the
    vertical, through the passive face."""
    speed, spin = template_response(template, state, force, moment, friction)
    return speed > 1e-9 or abs(spin) > 1e-9


def template_response(template, state, force: float, moment: float,
                      friction: float) -> tuple[float, float]:
    """``(speed m/s, spin rad/s about the vertical)`` of the template's cube after one step
    from ``state`` under a link force ``force`` (N, along world x, at its centre of mass) and a
    link moment ``moment`` (N m) about the vertical, through the passive face."""
    import torch

    from trainers.contact_gn.residuals import Contacts
    from trainers.contact_gn.template import quat_to_mat, rotate
    from trainers.contact_gn.trainer import face_support

    t = template
    n_links, k = len(t.link_names), t.n_pairs
    obj = torch.zeros(1, k, 3, dtype=t.dtype)
    obj[0, n_links:, 2] = -float(t.object_half_min)
    forces = torch.zeros(1, k, 3, dtype=t.dtype)
    forces[0, 0, 0] = force
    forces[0, n_links:, 2] = t.mass * t.gravity_norm / (k - n_links)
    twist = torch.zeros(1, n_links, dtype=t.dtype)
    twist[0, 0] = moment
    axes = torch.zeros(1, n_links, 3, dtype=t.dtype)
    axes[..., 2] = 1.0
    c = Contacts(obj, torch.zeros_like(obj), forces, torch.zeros(1, k - n_links, dtype=t.dtype),
                 twist, axes)
    (c.obj_points, c.partner_points, c.forces, c.torsion,
     c.support_moment) = face_support(t, state, c, friction)
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1),
                                            c.obj_points)
    nxt = t.step(state, torch.zeros(1, t.n_joints, dtype=t.dtype), world, c.forces,
                 torque=c.torque())
    return float(nxt.vel[0, :2].norm()), float(nxt.omega[0, 2])


def template_breakaway(template, state, directions, *, mu: float, friction: float,
                       coupled: bool, bisections: int = 30) -> list[float]:
    """:func:`trainers.contact_gn.creep.breakaway`'s lengths for the template's face, in
    units of ``mu`` (MuJoCo's friction, so that both are on one scale), its face at
    ``friction`` with separate bounds or, ``coupled``, one shared bound."""
    t = template
    weight = t.mass * t.gravity_norm
    kept = t.coupled_face
    t.coupled_face = coupled
    out = []
    try:
        for a in directions:
            lo, hi = 0.0, 2.0
            for _ in range(bisections):
                mid = 0.5 * (lo + hi)
                f = mid * math.cos(a) * mu * weight
                m = mid * math.sin(a) * mu * weight * t.torsion_radius
                lo, hi = (lo, mid) if template_moves(t, state, f, m, friction) else (mid, hi)
            out.append(lo)
    finally:
        t.coupled_face = kept
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CubeTwoFinger-v1")
    p.add_argument("--directions", type=float, nargs="+", default=list(DIRECTIONS),
                   metavar="DEG", help="0: a pure push, 90: a pure twist")
    p.add_argument("--response", type=float, nargs="+", default=None, metavar="S",
                   help="also the motion after one step under loads of these lengths (units "
                        "of the bound), per direction")
    p.add_argument("--cone", choices=("pyramidal", "elliptic"), default=None,
                   help="MuJoCo's friction cone for the measurement (default: the env's)")
    p.add_argument("--impratio", type=float, default=None,
                   help="MuJoCo's impratio for the measurement (default: the env's)")
    a = p.parse_args(argv)
    import gymnasium as gym
    import torch

    from trainers.contact_gn.creep import breakaway, step_response
    from trainers.contact_gn.residuals import Weights

    if any(not 0 <= d <= 90 for d in a.directions):
        print(f"error: --directions must be in [0, 90] degrees, got {a.directions}",
              file=sys.stderr)
        return 2
    if a.impratio is not None and not (math.isfinite(a.impratio) and a.impratio >= 1):
        print(f"error: --impratio must be a number >= 1, got {a.impratio}", file=sys.stderr)
        return 2
    if a.response is not None and any(not (math.isfinite(x) and 0 <= x <= 10)
                                      for x in a.response):
        print(f"error: --response lengths must be in [0, 10] (units of the bound), got "
              f"{a.response}", file=sys.stderr)
        return 2
    try:
        env, env_id, t = resting_template(a.env, table_torsion=True, passive_face=True)
    except (ValueError, gym.error.Error) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    u = env.unwrapped
    m = u.model
    if a.cone is not None or a.impratio is not None:
        import copy

        import mujoco

        m = copy.deepcopy(m)  # the measurement's own physics; the env keeps its options
        if a.cone is not None:
            m.opt.cone = (mujoco.mjtCone.mjCONE_ELLIPTIC if a.cone == "elliptic"
                          else mujoco.mjtCone.mjCONE_PYRAMIDAL)
        if a.impratio is not None:
            m.opt.impratio = a.impratio
    body = m.body(t.object_body).id
    mu = float(max(m.geom_friction[g, 0] for g in range(m.ngeom)
                   if int(m.geom_bodyid[g]) == body))
    rad = [math.radians(d) for d in a.directions]
    n_sub = int(round(u.control_dt / m.opt.timestep))
    mujoco_at = breakaway(m, u.data, body, t.torsion_radius, n_sub, rad)
    state = t.initial_state(u.data.qpos[None], u.data.qvel[None])
    state = dataclasses.replace(state, vel=torch.zeros_like(state.vel),
                                omega=torch.zeros_like(state.omega))
    friction = Weights().friction
    rows = {"separate": template_breakaway(t, state, rad, mu=mu, friction=friction,
                                           coupled=False),
            "coupled": template_breakaway(t, state, rad, mu=mu, friction=friction,
                                          coupled=True),
            "coupled_mu": template_breakaway(t, state, rad, mu=mu, friction=mu,
                                             coupled=True)}
    cone = "elliptic" if int(m.opt.cone) == 1 else "pyramidal"
    print(f"{env_id}: the load (F / (mu N), M / (mu N r)) at which the resting cube gives way, "
          f"its length per direction (mu {mu:g}, N {t.mass * t.gravity_norm:.3f} N, "
          f"r {1000 * t.torsion_radius:.1f} mm; MuJoCo's cone {cone}, impratio "
          f"{float(m.opt.impratio):g})")
    print("direction  MuJoCo (F, M)          template: separate  coupled  coupled at "
          f"friction {mu:g}")
    for i, d in enumerate(a.directions):
        s = mujoco_at[i]
        print(f"{d:>9g}  {s:.3f} ({s * math.cos(rad[i]):.3f}, {s * math.sin(rad[i]):.3f})"
              f"  {rows['separate'][i]:>18.3f}  {rows['coupled'][i]:>7.3f}  "
              f"{rows['coupled_mu'][i]:>7.3f}")
    if a.response is not None:
        loads = [(x, r) for r in rad for x in a.response]
        mj = step_response(m, u.data, body, t.torsion_radius, n_sub, loads)
        weight = t.mass * t.gravity_norm
        kept = t.coupled_face
        t.coupled_face = True
        try:
            tm = [template_response(t, state, x * math.cos(r) * mu * weight,
                                    x * math.sin(r) * mu * weight * t.torsion_radius, mu)
                  for x, r in loads]
        finally:
            t.coupled_face = kept
        print(f"after one step ({1000 * u.control_dt:g} ms) from rest: speed cm/s, spin rad/s "
              f"and spin x step (rad) in MuJoCo and in the template (coupled_face, friction "
              f"{mu:g})")
        print("direction  load   MuJoCo speed  spin  x step  template speed  spin  x step")
        for (x, r), (ms, mw), (ts, tw) in zip(loads, mj, tm, strict=True):
            print(f"{math.degrees(r):>9g}  {x:>4.2f}  {100 * ms:>12.2f} {mw:>6.2f} "
                  f"{mw * u.control_dt:>6.3f}  {100 * ts:>14.2f} {tw:>6.2f} "
                  f"{tw * u.control_dt:>6.3f}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
