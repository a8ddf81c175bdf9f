"""Does the contact-proposal residual prefer holding the object? Open-loop trajectory
optimisation on the template from the states along expert demonstrations.

    python -m leaderboards.template_hold --env CubeGrasp-v2 --step 85 --demos 16 \\
        [--solver adam --iterations 300 --learning-rate 0.01 | --solver gn --iterations 30] \\
        [--starts network bare expert] [--horizon 20] [--dt 0.01] [--no-table] [--at-rest] \\
        [--task-scale 1] [--weights '{"slip": 10}'] [--force-model free] [--balance] \\
        [--json OUT.json]
    python -m leaderboards.template_hold --env CubeGrasp-v2 --step 75 --demos 8 \\
        --horizon 25 --policy DIR


Each demonstration (:mod:`dexenvs.demos`) is replayed to step ``--step`` (85 of CubeGrasp's
100: the cube lifted and held). From the batch of those states the contact-proposal residual
(:mod:`trainers.contact_gn.residuals`, the trainer's weights and options) is minimised over
free per-step outputs, with no network (:class:`trainers.contact_gn.openloop.OpenLoop`), from
each of the starts named (``--starts``; network and expert by default):

* ``network``: what an untrained policy network of the trainer proposes in those states (the
  support carrying the object's weight, every other pair without force), held over the
  horizon: where training starts.
* ``bare``: the same with the support's force taken away (every pair starts without force;
  with ``--balance`` the proposed wrench is zeroed too): the object starts falling, and
  nothing but the optimiser gives the weight to a pair.
* ``expert``: the contacts MuJoCo made in the same state, forces moved to static equilibrium,
  held over the horizon with the hand still (``OpenLoop.expert_outputs``): a hold.

For each start the script prints the loss before and after, its largest terms, the gradient's
norm at the start, and the object's median height change over the horizon and farthest
excursion. If an optimised start ends below the expert start's loss with the object falling,
the residual itself ranks a fall below a hold from these states, whatever the network or its
optimiser. If the expert start is lowest and the others still fall, the search fails. A
moving object's expert start is only a crude hold, since its constant forces do not stop the
motion; ``--at-rest`` sets the object's velocity to zero, and the expert's balanced contacts
are then an exact hold. The object must be free (the cube tasks; WheelTurn's hinged wheel is
not supported). ``--balance`` runs the trainer's ``balance`` parametrisation: the outputs also
propose the contact wrench and the forces are corrected to it, shared among the pairs by their
gaps (the ``network`` start's wrench carries the weight, and the pairs touching the lifted
cube take it).

``--policy DIR`` studies a trained contact_gn policy instead (:func:`policy_pairs`): its
network rolled out in its own template from the same states (``--horizon`` steps), printing
every 4 steps the object's height change and, per pair, the median gap and force, and the
force's vertical part. A vertical force at a link on the cube's side is friction alone, which
MuJoCo gives only to a squeeze; a force across a gap of millimetres, MuJoCo does not give.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

STARTS = ("network", "bare", "expert")
"""Where :func:`run` starts the open-loop outputs (the module's doc says what each is)."""


def demo_states(env_id: str, demos, step: int, links, *, dtype: str = "float64") -> dict:
    """Replay each demonstration to ``step`` (counted as :func:`dexenvs.demos.replay` does)
    and gather the states: ``template``, ``qpos`` (B, nq), ``qvel`` (B, nv), ``goal_pos``
    (B, 3), ``goal_quat`` (B, 4) or None, and MuJoCo's contacts per pair (the links, then the
    table): ``forces`` (B, K, 3), ``points`` (B, K, 3) and ``touching`` (B, K). Demonstrations
    shorter than ``step`` are skipped; none left is an error."""
    import gymnasium as gym
    import numpy as np

    import dexenvs  # noqa: F401
    from dexenvs import demos as demo_io
    from trainers.contact_gn.agreement import mujoco_pair_contacts
    from trainers.contact_gn.trainer import goal_of, template_for

    if step < 0:
        raise ValueError(f"step must be >= 0, got {step!r}")
    rows: dict[str, list] = {k: [] for k in ("qpos", "qvel", "gpos", "gquat", "forces",
                                            "points", "touching")}
    if not demos:
        raise ValueError("no demonstrations given")
    kwargs = demos[0].env_kwargs
    template = None
    env = gym.make(env_id, action_mode="joint_pos", **kwargs)
    u = env.unwrapped
    try:
        for d in demos:
            if d.env_kwargs != kwargs:
                raise ValueError(f"demonstrations with different env kwargs: {d.env_kwargs} "
                                 f"and {kwargs}")
            goal = None
            for k, _ in demo_io.replay(env, d):
                if template is None:
                    template = template_for(u, links, dtype)
                    if template.hinge:
                        raise ValueError(f"template_hold models a free object (the cube tasks); "
                                         f"{env_id}'s {template.object_body!r} is hinged")
                    groups = [[int(u.model.body(name).id)] for name in links]
                    if template.table_z is not None:
                        groups.append([int(u.model.geom("table_top").bodyid[0])])
                if goal is None:
                    goal = goal_of(u.task, u, template)
                if k == step:
                    f, p, on = mujoco_pair_contacts(u.model, u.data, template.object_geoms,
                                                    groups)
                    for key, value in (("qpos", u.data.qpos.copy()), ("qvel", u.data.qvel.copy()),
                                       ("gpos", goal[0]), ("gquat", goal[1]), ("forces", f),
                                       ("points", p), ("touching", on)):
                        rows[key].append(value)
                    break
    finally:
        env.close()
    if not rows["qpos"]:
        raise ValueError(f"no demonstration reaches step {step}")
    return {"template": template, "qpos": np.array(rows["qpos"]), "qvel": np.array(rows["qvel"]),
            "goal_pos": np.array(rows["gpos"]),
            "goal_quat": None if rows["gquat"][0] is None else np.array(rows["gquat"]),
            "forces": np.array(rows["forces"]), "points": np.array(rows["points"]),
            "touching": np.array(rows["touching"])}


def summary(result) -> dict:
    """Plain numbers of an :class:`~trainers.contact_gn.openloop.Rollout`: loss, terms, and
    the medians over rollouts of the object's height change over the horizon and its
    farthest excursion (m), and of each pair's mean vertical force (N)."""
    import numpy as np

    path = result.path
    return {"loss": result.loss, "terms": dict(result.terms),
            "height_change": float(np.median(path[:, -1, 2] - path[:, 0, 2])),
            "farthest": float(np.median(np.linalg.norm(path - path[:, :1], axis=-1).max(1))),
            "vertical_force": [float(v) for v in np.median(result.forces[..., 2].mean(1), 0)]}


def gradient_norms(problem, raw) -> dict:
    """Norms of the loss's gradient at ``raw`` over the joint-velocity outputs, the contact
    points' and the forces' (a hold the optimiser should keep has a small one)."""
    x = raw.detach().clone().requires_grad_(True)
    r = problem.residual(x)
    (0.5 * (r * r).sum()).backward()
    n, k = problem.template.n_joints, problem.template.n_pairs
    g = x.grad
    pairs = g[..., n:n + 9 * k].reshape(*g.shape[:2], k, 9)
    return {"joint_velocities": float(g[..., :n].norm()), "points": float(pairs[..., :6].norm()),
            "forces": float(pairs[..., 6:].norm())}


def run(states: dict, *, starts=("network", "expert"), solver: str = "adam",
        iterations: int = 300, learning_rate: float = 1e-2, cg_iterations: int = 30,
        horizon: int = 20, table: bool = True, config=None, seed: int = 0,
        progress=None) -> dict:
    """Optimise the open-loop outputs from each start; returns ``{start: {"before": summary,
    "after": summary, "seconds": s}}`` (``before`` also holds the start's
    :func:`gradient_norms` under ``"gradient"``). ``config``: a
    :class:`~trainers.contact_gn.trainer.ContactGNConfig` (weights, ``task_scale``, output
    scales, force and friction models; default the trainer's defaults); ``seed`` draws the
    untrained network of the ``network`` start."""
    import time

    import numpy as np
    import torch

    from trainers.contact_gn.openloop import OpenLoop, equilibrium_forces
    from trainers.contact_gn.trainer import (
        ContactGNConfig,
        encode,
        initial_network,
        wrench_index,
    )

    cfg = ContactGNConfig() if config is None else config
    torch.set_num_threads(cfg.threads)  # one core, as the trainer (oversubscribing is slow)
    unknown = set(starts) - set(STARTS)
    if unknown or not starts:
        raise ValueError(f"starts must be among {', '.join(STARTS)}; got {list(starts)}")
    t = states["template"]
    start = t.initial_state(states["qpos"], states["qvel"])
    gpos = torch.as_tensor(states["goal_pos"], dtype=t.dtype)
    gquat = None if states["goal_quat"] is None else torch.as_tensor(states["goal_quat"],
                                                                      dtype=t.dtype)
    problem = OpenLoop.for_config(t, cfg, start, gpos, gquat, horizon=horizon, table=table)
    out = {}
    for name in starts:
        if name in ("network", "bare"):
            torch.manual_seed(seed)
            net = initial_network(t, dataclasses.replace(cfg, contact_model="proposed"),
                                  t.dtype)
            with torch.no_grad():
                first = net(encode(t, start, gpos, gquat)[0])
            if name == "bare":  # no pair carries the weight
                n = t.n_joints
                for i in range(t.n_pairs):
                    first[:, n + 9 * i + 6:n + 9 * i + 9] = 0.0
                if cfg.balance:  # nor the proposed wrench
                    w = wrench_index(t)
                    first[:, w:w + 6] = 0.0
        else:
            weight = t.mass * t.gravity.numpy()
            touching = states["touching"].copy()
            if not table:
                touching[:, len(t.link_names):] = False
            forces = np.stack([equilibrium_forces(f, p, on, c, weight) for f, p, on, c in zip(
                states["forces"], states["points"], touching, start.pos.numpy(), strict=True)])
            first = problem.expert_outputs(forces, states["points"], touching)
        raw = problem.repeat(first)
        before = summary(problem.evaluate(raw))
        before["gradient"] = gradient_norms(problem, raw)
        t0 = time.perf_counter()
        raw = problem.optimise(raw, solver, iterations, learning_rate=learning_rate,
                               damping=cfg.damping, cg_iterations=cg_iterations,
                               callback=None if progress is None else
                               (lambda it, x, name=name: progress(name, it)))
        out[name] = {"before": before, "after": summary(problem.evaluate(raw)),
                     "seconds": time.perf_counter() - t0}
    return out


def policy_pairs(policy, states: dict, horizon: int, env_id: str) -> dict:
    """Roll a trained contact-proposal ``policy`` (its network, in its own template, as
    :meth:`~trainers.contact_gn.trainer.ContactGNPolicy.imagine` does) from each of the
    ``states`` for ``horizon`` steps. Returns ``gaps`` (horizon, B, K): each pair's gap
    (:func:`~trainers.contact_gn.trainer.pair_gaps`, m), ``forces`` (horizon, B, K, 3): its
    proposed force, and ``height`` (horizon + 1, B): the object's height change. It tells
    whether the template carries the object with the links on it, and how (vertical forces
    at side contacts are friction alone)."""
    import gymnasium as gym
    import numpy as np
    import torch

    from trainers.contact_gn.trainer import pair_gaps

    if getattr(policy, "contact_model", None) != "proposed":
        raise ValueError("policy_pairs rolls out proposed contacts: give a contact_gn policy "
                         "with contact_model='proposed'")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon!r}")
    env = gym.make(env_id)
    try:
        env.reset(seed=0)
        policy.bind(env.unwrapped)
    finally:
        env.close()
    t = policy.template
    s = t.initial_state(states["qpos"], states["qvel"])
    gp = torch.as_tensor(states["goal_pos"], dtype=t.dtype)
    gq = None if states["goal_quat"] is None else torch.as_tensor(states["goal_quat"],
                                                                   dtype=t.dtype)
    z0 = s.pos[:, 2].clone()
    gaps, forces, height = [], [], [np.zeros(len(z0))]
    for state, anchors, c, nxt in policy.template_rollout(s, gp, gq, int(horizon)):
        gaps.append(pair_gaps(t, state, anchors, t.link_poses(state.q)).numpy())
        forces.append(c.forces.numpy())
        height.append((nxt.pos[:, 2] - z0).numpy())
    return {"gaps": np.array(gaps), "forces": np.array(forces), "height": np.array(height)}


def _line(s: dict) -> str:
    top = sorted(s["terms"].items(), key=lambda kv: -kv[1])[:4]
    return (f"loss {s['loss']:.3g} ({', '.join(f'{k} {v:.2g}' for k, v in top)}); object "
            f"height {100 * s['height_change']:+.1f} cm, farthest {100 * s['farthest']:.1f} cm")


def main(argv: list[str] | None = None) -> int:
    from dexenvs import demos as demo_io
    from dexenvs.cli import resolve_env_id
    from dexenvs.io import write_json
    from trainers.contact_gn.trainer import DEFAULT_LINKS, LINKS, ContactGNConfig, _task_name

    p = argparse.ArgumentParser(prog="python -m leaderboards.template_hold",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, help="env id, e.g. CubeGrasp-v2")
    p.add_argument("--step", type=int, default=85, help="demonstration step to start from")
    p.add_argument("--demos", type=int, default=16, help="first N demonstrations of the split")
    p.add_argument("--dataset", default="expert", help="demonstration dataset name")
    p.add_argument("--split", default="train", choices=demo_io.SPLITS)
    p.add_argument("--starts", nargs="+", default=["network", "expert"], choices=STARTS)
    p.add_argument("--solver", default="adam", choices=["adam", "gn"])
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--learning-rate", type=float, default=1e-2, help="adam's step size")
    p.add_argument("--cg-iterations", type=int, default=30, help="gn's CG iterations")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--no-table", action="store_true", help="the table pair proposes no force")
    p.add_argument("--dt", type=float, default=None,
                   help="template step in seconds (default: the env's control step; the "
                        "paper's authors roll out 0.01 s steps)")
    p.add_argument("--at-rest", action="store_true",
                   help="start the object at rest (its velocity set to zero): the expert's "
                        "balanced contacts are then an exact hold")
    p.add_argument("--task-scale", type=float, default=1.0)
    p.add_argument("--weights", default="{}", help="residual weights as JSON")
    p.add_argument("--friction-model", default="stick", choices=["stick", "coulomb"])
    p.add_argument("--force-model", default="free", choices=["free", "cone", "push"],
                   help="the pairs' force parametrisation (the expert start needs free)")
    p.add_argument("--balance", action="store_true",
                   help="propose the contact wrench and correct the forces to it (the "
                        "trainer's balance=true)")
    p.add_argument("--seed", type=int, default=0, help="draws the untrained network")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--policy", default=None,
                   help="instead of the open-loop study, roll this trained contact_gn policy "
                        "out in its template from the states and print each pair's gap and "
                        "force every 4 steps")
    args = p.parse_args(argv)
    if args.demos < 1 or args.iterations < 0 or args.horizon < 1:
        p.error("need --demos >= 1, --iterations >= 0 and --horizon >= 1")
    if args.force_model != "free" and "expert" in args.starts:
        p.error("the expert start writes MuJoCo's world forces, which only --force-model free "
                "takes as they are")
    try:
        weights = json.loads(args.weights)
        cfg = ContactGNConfig(weights=weights, task_scale=args.task_scale,
                              friction_model=args.friction_model,
                              force_model=args.force_model, balance=args.balance)
    except (json.JSONDecodeError, ValueError, TypeError) as e:
        p.error(f"--weights / --task-scale: {e}")
    env_id = resolve_env_id(args.env)
    ds = demo_io.load(env_id, episodes=args.demos, split=args.split, name=args.dataset)
    if not ds:
        p.error(f"the {args.split} split of {args.dataset!r} has no demonstrations")
    links = LINKS.get(_task_name(env_id), DEFAULT_LINKS)
    states = demo_states(env_id, ds, args.step, links)
    if args.at_rest:
        states["qvel"][:] = 0.0
    if args.dt is not None:
        if not args.dt > 0:
            p.error(f"--dt must be > 0 seconds, got {args.dt}")
        states["template"].dt = float(args.dt)
    n = len(states["qpos"])
    if args.policy is not None:
        import numpy as np

        from trainers.api import load_policy

        pairs = policy_pairs(load_policy(args.policy), states, args.horizon, env_id)
        names = ", ".join(links) + (", table" if states["template"].table_z is not None else "")
        print(f"{env_id}: {args.policy} from {n} states at step {args.step}, medians over the "
              f"states (pairs: {names})")
        for h in range(0, args.horizon, 4):
            f = pairs["forces"][h]
            print(f"  step {h:2d}: object {100 * np.median(pairs['height'][h]):+.1f} cm; gap mm "
                  f"{np.round(1000 * np.median(pairs['gaps'][h], 0), 1).tolist()}; force N "
                  f"{np.round(np.median(np.linalg.norm(f, axis=-1), 0), 3).tolist()}, of it "
                  f"vertical {np.round(np.median(f[..., 2], 0), 3).tolist()}")
        print(f"  end: object {100 * np.median(pairs['height'][-1]):+.1f} cm")
        if args.json:
            write_json(args.json, {"env_id": env_id, "step": args.step, "states": n,
                                   "policy": args.policy,
                                   **{k: v.tolist() for k, v in pairs.items()}})
        return 0
    print(f"{env_id}: {n} states at step {args.step} ({args.dataset}, {args.split} split); "
          f"{args.solver}, {args.iterations} iterations, horizon {args.horizon} x "
          f"{states['template'].dt:g} s"
          f"{', no table force' if args.no_table else ''}"
          f"{', object at rest' if args.at_rest else ''}")
    res = run(states, starts=args.starts, solver=args.solver, iterations=args.iterations,
              learning_rate=args.learning_rate, cg_iterations=args.cg_iterations,
              horizon=args.horizon, table=not args.no_table, config=cfg, seed=args.seed)
    for name, r in res.items():
        g = r["before"]["gradient"]
        print(f"  {name} start:  {_line(r['before'])}; gradient norm: joint velocities "
              f"{g['joint_velocities']:.3g}, points {g['points']:.3g}, forces {g['forces']:.3g}")
        print(f"  {name} optimised ({r['seconds']:.0f} s):  {_line(r['after'])}")
        forces = ", ".join(f"{v:+.2f}" for v in r["after"]["vertical_force"])
        print(f"    mean vertical force per pair (N; {', '.join(links)}"
              f"{', table' if states['template'].table_z is not None else ''}): {forces}")
    if args.json:
        write_json(args.json, {"env_id": env_id, "step": args.step, "states": n,
                               "args": vars(args), "results": res})
    return 0


if __name__ == "__main__":
    sys.exit(main())
