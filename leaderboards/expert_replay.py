"""Does the template keep MuJoCo's own physics? The scripted expert's contacts, one control
step at a time, through the contact-proposal template and its residual.

    python -m leaderboards.expert_replay --env CubeTwoFinger-v1 [--frozen 8 | --seeds 0 1] \\
        [--horizon 40] [--json OUT.json] [key=value ...]

The trailing ``key=value`` pairs are the trainer's config, as for ``leaderboards.plan_search``.
The task's scripted expert (:class:`dexenvs.experts.Expert`) runs from each seed's reset for
``--horizon`` control steps. Each step is replayed substep by substep on a copy of MuJoCo's data
(the same state and targets, so the same motion), and MuJoCo's contacts with the object are
summed per pair of the template (each contact link, the table) and for the rest of the hand:
the force and the moment about the object's centre of mass, averaged over the substeps (their
impulse over the step, divided by it), and the point where the normal forces act on average.

Then every step starts the template afresh from MuJoCo's state before it (joints, servo lag,
object pose and velocities), with the expert's joint command and MuJoCo's contacts as the
outputs (:meth:`~trainers.contact_gn.openloop.OpenLoop.expert_outputs`), and the template's
object after one step is compared with MuJoCo's. The steps of the template's force pipeline
are switched on one after another, so that each one's share of the mismatch shows:

* ``wrench``: MuJoCo's whole mean wrench (the rest of the hand included) at the centre of
  mass, through the template's integrator alone;
* ``pairs``: only the pairs' forces, each at its mean point, and the part of its moment that
  the template can propose (a link's torsion about its contact normal, the table's about the
  vertical); the rest of the hand's contacts and the other moments are dropped;
* ``force model``: the config's force model (``cone``: a force outside the friction cone
  moves onto its edge, a pull goes);
* ``gap gate``, ``pusher``, ``passive table``, ``passive face``: the config's options of
  those names, where it has them (the last is the template's whole pipeline, training's).

Per stage the script prints how far the template's object's velocity and angular velocity
after a step are from MuJoCo's: the median over the steps of the error, over the median of
MuJoCo's change over a step (0 is MuJoCo's motion; 1 is as far off as no change at all; a
few steps with large forces dominate any mean, so medians). It also prints the share of
MuJoCo's spin the template keeps (the template's angular velocity after the steps projected
on MuJoCo's, summed over them) and the step where the spin is furthest off. Then the residual
of the whole pipeline on these steps (normalised per step as in training), and of MuJoCo's
own steps (its contacts uncut, its state after each step), with that price's median per step
(and that of its physical-consistency terms alone) and the share of it that the dearest 5 %
of the steps carry. Per link it prints how often it touches, its mean force, how often that
force leaves the residual's friction cone, and how much the pusher limit keeps of it. Free
objects only (the cube tasks).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import sys

import numpy as np

STAGES = ("wrench", "pairs", "force model", "gap gate", "pusher", "passive table",
          "passive face")
"""The stages of :func:`replay`, in order: each adds one step of the template's pipeline."""


def record(env, template, groups, seeds, horizon: int) -> dict:
    """Run the scripted expert from each seed's reset for ``horizon`` steps (or until its
    episode ends) and record, per step, MuJoCo's state before it (``qpos``, ``qvel``, the
    targets ``ctrl`` of the active actuators), the state and targets after it
    (``qpos_next``, ``qvel_next``, ``ctrl_next``), the episode's goal (``gpos``, ``gquat``
    or None) and MuJoCo's contacts with the object per body group (``groups``;
    :func:`replay_step`): ``forces``, ``moments`` (about the centre of mass),
    ``object_points``, ``link_points`` and ``touching``, averaged over the step's substeps.
    ``seed`` and ``step`` say where each row comes from; ``replay_error`` is the largest gap
    between the replayed and the env's state after a step (0 when the copy moved as the env
    did)."""
    from dexenvs.experts import Expert
    from trainers.contact_gn.trainer import goal_of

    base = env.unwrapped
    m, d = base.model, base.data
    expert = Expert(base)
    rows: dict[str, list] = {k: [] for k in (
        "qpos", "qvel", "ctrl", "ctrl_next", "qpos_next", "qvel_next", "forces", "moments",
        "object_points", "link_points", "touching", "seed", "step", "gpos", "gquat")}
    body = int(m.body(template.object_body).id)
    link_bodies = [int(m.body(name).id) for name in template.link_names]
    worst = 0.0
    for s in seeds:
        env.reset(seed=int(s))
        expert.reset()
        goal = goal_of(base.task, base, template)
        for h in range(int(horizon)):
            before = copy.copy(d)
            act = base.active_actuators
            rows["qpos"].append(d.qpos.copy())
            rows["qvel"].append(d.qvel.copy())
            rows["ctrl"].append(d.ctrl[act].copy())
            _, _, terminated, truncated, _ = env.step(expert.act())
            before.ctrl[:] = d.ctrl
            wrench = replay_step(m, before, template.object_geoms, groups, body,
                                 base.n_substeps, link_bodies)
            worst = max(worst, float(np.abs(before.qpos - d.qpos).max()))
            rows["ctrl_next"].append(d.ctrl[act].copy())
            rows["qpos_next"].append(d.qpos.copy())
            rows["qvel_next"].append(d.qvel.copy())
            for k in ("forces", "moments", "object_points", "link_points", "touching"):
                rows[k].append(wrench[k])
            rows["gpos"].append(goal[0])
            rows["gquat"].append(goal[1])
            rows["seed"].append(int(s))
            rows["step"].append(h)
            if terminated or truncated:
                break
    gquat = rows.pop("gquat")
    out = {k: np.array(v) for k, v in rows.items()}
    out["gquat"] = None if gquat[0] is None else np.array(gquat)
    out["replay_error"] = worst
    return out


def replay_step(model, data, object_geoms, groups, body: int, substeps: int,
                link_bodies=()) -> dict:
    """Step ``data`` (a copy of the env's, its targets set) ``substeps`` times and average
    MuJoCo's contacts with the object per group over them: ``forces`` (K, 3) and ``moments``
    (K, 3; about the object's centre of mass at each substep) world, on the object, and
    ``touching`` (K,). The contacts slide over the bodies as they move within the step, so
    their mean point (weighted by the normal forces over all substeps) is taken on the bodies
    themselves: on the object (``body``, its frame at each substep) and on each of the first
    groups' bodies ``link_bodies`` (one per group), then placed where those body points were
    at the step's start: ``object_points`` (K, 3) and ``link_points`` (len(link_bodies), 3),
    world (NaN where a group never pushed)."""
    import mujoco

    from trainers.contact_gn.agreement import mujoco_pair_wrenches

    k, n_links = len(groups), len(link_bodies)
    forces, moments = np.zeros((k, 3)), np.zeros((k, 3))
    normal = np.zeros(k)
    on_obj, on_link = np.zeros((k, 3)), np.zeros((n_links, 3))
    first = None
    for _ in range(int(substeps)):
        mujoco.mj_step(model, data)
        # after mj_step the contacts and positions are those the substep started from
        w = mujoco_pair_wrenches(model, data, object_geoms, groups, data.xipos[body])
        forces += w["forces"]
        moments += w["moments"]
        normal += w["normal"]
        poses = [(data.xpos[body].copy(), data.xmat[body].reshape(3, 3).copy())] + [
            (data.xpos[b].copy(), data.xmat[b].reshape(3, 3).copy()) for b in link_bodies]
        if first is None:
            first = poses
        # sum_i f_i R^T (p_i - x) = R^T (sum_i f_i p_i - x sum_i f_i), per body frame
        x, r = poses[0]
        on_obj += (w["weighted"] - np.outer(w["normal"], x)) @ r
        for i, (x, r) in enumerate(poses[1:]):
            on_link[i] += (w["weighted"][i] - x * w["normal"][i]) @ r
    touching = normal > 1e-9
    share = np.maximum(normal, 1e-12)[:, None]

    def placed(local, pose, groups):  # body-frame mean points, where they were at the start
        return np.where(touching[groups, None], pose[0] + (local / share[groups]) @ pose[1].T,
                        np.nan)

    link_points = np.array([placed(on_link[i], first[1 + i], i) for i in range(n_links)]
                           ).reshape(n_links, 3)
    return {"forces": forces / substeps, "moments": moments / substeps,
            "object_points": placed(on_obj, first[0], slice(None)), "link_points": link_points,
            "touching": touching}


def _stage_config(cfg, stage: int):
    """The config's options that the stages up to ``stage`` (an index into :data:`STAGES`)
    switch on: ``(force_model, gap_gate, pusher, passive_table, passive_face)``."""
    on = [stage >= STAGES.index(name) for name in STAGES[2:]]
    return ("free" if not on[0] else cfg.force_model, cfg.gap_gate if on[1] else 0.0,
            cfg.pusher_limit and on[2], cfg.passive_table and on[3], on[4])


def prepare(env_id: str, seeds, overrides: dict, *, horizon: int = 40) -> dict:
    """:func:`record` the expert on ``env_id`` from ``seeds`` and put MuJoCo's steps into the
    template's terms, for the contact_gn config ``overrides``: ``trainer`` (set up, not
    trained), ``rec`` (:func:`record`'s), ``start`` (the template states before the steps),
    ``rate`` (the expert's joint commands, rad/s), ``forces``, ``points`` (on the object),
    ``touching`` and ``moments`` per pair (the links, then the table pairs sharing the table's
    contacts; ``moments`` is what each pair's mean moment adds to that of its force at its
    point), ``link_points`` (the link pairs' points on their links),
    ``gpos`` and ``gquat`` (the goals, tensors)."""
    import torch

    from leaderboards.plan_fidelity import hand_groups
    from leaderboards.plan_search import prepared_trainer

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("give at least one seed")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon!r}")
    tr = prepared_trainer(env_id, overrides)
    t = tr.template
    if t.servo_tau is None:
        raise ValueError("expert_replay replays the expert's servo targets: give the config "
                         "servo_lag=true")
    env = tr.make_env()
    try:
        env.reset(seed=seeds[0])
        policy = tr._policy()
        policy.bind(env.unwrapped)  # its pairs' bodies, and the rest of the hand's
        groups = hand_groups(policy, env.unwrapped.model)
        rec = record(env, t, groups, seeds, horizon)
        control_dt = env.unwrapped.control_dt
    finally:
        env.close()
    n_links, k = len(t.link_names), t.n_pairs
    n_table = k - n_links
    qidx = t.qpos_index.numpy()
    start = t.initial_state(rec["qpos"], rec["qvel"])
    # the expert's servos lag their targets
    start = dataclasses.replace(start, lag=t._t(rec["ctrl"] - rec["qpos"][:, qidx]))
    rate = (rec["ctrl_next"] - rec["ctrl"]) / control_dt

    def pairs(x):  # the links' groups, the table's group shared among the table pairs
        return np.concatenate([x[:, :n_links], np.repeat(x[:, n_links:n_links + 1], n_table, 1)],
                              1)

    forces = pairs(rec["forces"])
    forces[:, n_links:] /= n_table
    # each pair's mean point on the object, and on its link (the bodies' own points)
    points, touching = pairs(rec["object_points"]), pairs(rec["touching"])
    link_points = rec["link_points"]
    moments = pairs(rec["moments"])
    moments[:, n_links:] /= n_table
    # the part of each pair's mean moment that its force at its mean point does not give
    lever = np.nan_to_num(points - start.pos.numpy()[:, None])
    moments = moments - np.cross(lever, forces)
    gquat = None if rec["gquat"] is None else torch.as_tensor(rec["gquat"], dtype=t.dtype)
    return {"trainer": tr, "rec": rec, "start": start, "rate": rate, "forces": forces,
            "points": points, "link_points": link_points, "touching": touching,
            "moments": moments,
            "gpos": torch.as_tensor(rec["gpos"], dtype=t.dtype), "gquat": gquat}


def replay(env_id: str, seeds, overrides: dict, *, horizon: int = 40) -> dict:
    """:func:`prepare` the expert's steps on ``env_id`` from ``seeds`` and replay each through
    the template of the contact_gn config ``overrides`` (the module's doc says how). Returns
    ``{"steps": n, "replay_error": m, "stages": {name: {"velocity_missed",
    "spin_missed", "spin_kept", "worst"}}, "terms": {...}, "loss": x, "own_terms": {...},
    "own_loss": y, "own_spread": {"median", "consistency_median", "top5_share", "dearest"},
    "links": {name: {...}}, "rest": {"force", "moment", "touching"}}``."""
    import torch

    from trainers.contact_gn.openloop import OpenLoop

    p = prepare(env_id, seeds, overrides, horizon=horizon)
    tr, rec, start, rate = p["trainer"], p["rec"], p["start"], p["rate"]
    forces, points, touching, moments = p["forces"], p["points"], p["touching"], p["moments"]
    gpos, gquat = p["gpos"], p["gquat"]
    cfg, t = tr.config, tr.template
    n_links = len(t.link_names)
    b = len(rec["seed"])
    after = t.initial_state(rec["qpos_next"], rec["qvel_next"])  # MuJoCo's, after each step
    vel_mj, omega_mj = after.vel, after.omega
    dv_mj, dw_mj = vel_mj - start.vel, omega_mj - start.omega

    def score(nxt) -> dict:
        v_err = (nxt.vel - vel_mj).pow(2).sum(-1)
        w_err = (nxt.omega - omega_mj).pow(2).sum(-1)
        kept = (nxt.omega * omega_mj).sum() / omega_mj.pow(2).sum().clamp_min(1e-30)
        worst = int(w_err.argmax())
        return {"velocity_missed": float(v_err.sqrt().median()
                                         / dv_mj.norm(dim=-1).median()),
                "spin_missed": float(w_err.sqrt().median() / dw_mj.norm(dim=-1).median()),
                "spin_kept": float(kept),
                # the step the template's spin is furthest off MuJoCo's: seed, step, rad/s
                "worst": [int(rec["seed"][worst]), int(rec["step"][worst]),
                          float(w_err[worst].sqrt())]}

    stages: dict[str, dict] = {}
    with torch.no_grad():  # the integrator alone, under MuJoCo's whole mean wrench
        qdot = torch.as_tensor(rate, dtype=t.dtype)
        total = torch.as_tensor(rec["forces"].sum(1), dtype=t.dtype)
        torque = torch.as_tensor(rec["moments"].sum(1), dtype=t.dtype)
        nxt = t.step(start, qdot, start.pos.unsqueeze(1), total.unsqueeze(1), torque=torque)
        stages["wrench"] = score(nxt)
    kept_face = getattr(t, "passive_face", False)
    plans, whole = {}, None
    try:
        for i in range(1, len(STAGES)):
            force_model, gate, pusher, passive_table, face = _stage_config(cfg, i)
            t.passive_face = kept_face and face
            problem = OpenLoop(t, _weights(cfg), start, gpos, gquat, horizon=1,
                               output_scale=cfg.output_scale,
                               velocity_scale=cfg.velocity_scale, force_model=force_model,
                               friction_model=cfg.friction_model,
                               passive_table=passive_table, gap_gate=gate, pusher=pusher)
            out = problem.expert_outputs(forces, points, touching, moments=moments,
                                         link_points=p["link_points"])
            out[:, :t.n_joints] = torch.as_tensor(rate / cfg.velocity_scale, dtype=t.dtype)
            (_, contacts, nxt), = problem.plan(out.unsqueeze(1))
            stages[STAGES[i]] = score(nxt)
            if STAGES[i] == "pairs":  # MuJoCo's own step, priced by the residual
                own, own_steps = _own_terms(t, cfg, start, rec, rate, contacts, gpos, gquat)
            plans[STAGES[i]] = contacts
            if i == len(STAGES) - 1:  # the whole pipeline: the residual's price of the steps
                whole = problem.evaluate(out.unsqueeze(1))
    finally:
        t.passive_face = kept_face
    return {"steps": b, "replay_error": rec["replay_error"], "stages": stages,
            "loss": whole.loss, "terms": {k: float(v) for k, v in whole.terms.items()},
            "own_loss": sum(own.values()), "own_terms": own,
            "own_spread": _spread(own_steps, rec),
            "links": _links(t, cfg, rec, plans, start), "rest": _rest(rec, n_links)}


def _own_terms(t, cfg, start, rec, rate, contacts, gpos, gquat) -> tuple[dict, dict]:
    """The residual's terms (per step, as :meth:`OpenLoop.evaluate` normalises them) of
    MuJoCo's own steps: from its state before each step to its state after it, under its
    contacts as the template reads them (``contacts``: the ``pairs`` stage's, no cut). Also
    each term's price at each step (arrays of the steps' length), which they average."""
    import torch

    from trainers.contact_gn.residuals import step_residuals
    from trainers.contact_gn.trainer import encode

    qidx = t.qpos_index.numpy()
    nxt = t.initial_state(rec["qpos_next"], rec["qvel_next"])
    nxt = dataclasses.replace(nxt, qdot=torch.as_tensor(rate, dtype=t.dtype),
                              lag=t._t(rec["ctrl_next"] - rec["qpos_next"][:, qidx]))
    n_links = len(t.link_names)
    n_first = n_links + len(t.extra_names)
    with torch.no_grad():
        _, anchors = encode(t, start, gpos, gquat)
        poses, poses_next = t.body_poses(start.q), t.body_poses(nxt.q)
        terms = step_residuals(
            t, start, nxt, nxt.qdot, contacts, gpos, gquat, _weights(cfg), 1.0,
            friction_model=cfg.friction_model, anchors=anchors,
            poses=(poses[0][:, :n_links], poses[1][:, :n_links]),
            poses_next=(poses_next[0][:, :n_links], poses_next[1][:, :n_links]),
            collision_poses=(poses[0][:, n_first:], poses[1][:, n_first:]))
    b = len(rec["seed"])
    per_step = {k: (0.5 * v.pow(2).reshape(b, -1).sum(-1)).numpy() for k, v in terms.items()}
    return {k: float(v.sum()) / b for k, v in per_step.items()}, per_step


def _spread(per_step: dict, rec, top: int = 3) -> dict:
    """How the residual's price of MuJoCo's steps (``per_step``: each term's price per step)
    is spread over them: its ``median`` per step, that of its physical-consistency part alone
    (``consistency_median``: every term but the task's ``task_*``), the share of the total in
    the dearest 5 % of the steps (``top5_share``), and the ``dearest`` few steps as
    ``[seed, step, price]``."""
    total = sum(per_step.values())
    physical = sum(v for k, v in per_step.items() if not k.startswith("task"))
    order = np.argsort(total)[::-1]
    n5 = max(1, int(round(0.05 * len(total))))
    return {"median": float(np.median(total)),
            "consistency_median": float(np.median(physical)),
            "top5_share": float(total[order[:n5]].sum() / max(float(total.sum()), 1e-300)),
            "dearest": [[int(rec["seed"][i]), int(rec["step"][i]), float(total[i])]
                        for i in order[:top]]}


def _weights(cfg):
    from trainers.contact_gn.trainer import residual_weights

    return residual_weights(cfg)


def _links(t, cfg, rec, plans, start) -> dict:
    """Per link: how often MuJoCo's contact touches, its mean force when it does, how often
    that force leaves the residual's cone (about the normals of the config's
    ``contact_normals`` at the pairs' points), and the pusher limit's median share of it."""
    from trainers.contact_gn.residuals import pair_normals

    mu = _weights(cfg).friction
    out = {}
    before, after = plans.get("gap gate"), plans.get("pusher")
    n_links = len(t.link_names)
    if before is not None:
        normals = pair_normals(t, start.quat, before.obj_points[:, :n_links],
                               before.partner_points[:, :n_links],
                               t.link_poses(start.q)[1]).numpy()
    for i, name in enumerate(t.link_names):
        on = rec["touching"][:, i]
        f = rec["forces"][on, i]
        cell = {"touching": float(on.mean()), "force": float(np.linalg.norm(f, axis=-1).mean())
                if on.any() else 0.0}
        if on.any() and before is not None:
            n = normals[on, i]
            fn = (f * n).sum(-1)
            tan = np.linalg.norm(f - fn[:, None] * n, axis=-1)
            cell["outside_cone"] = float(np.mean(tan > mu * np.maximum(fn, 0.0)))
            if after is not None:
                kept = (after.forces[on, i].norm(dim=-1)
                        / before.forces[on, i].norm(dim=-1).clamp_min(1e-12)).numpy()
                cell["pusher_kept_median"] = float(np.median(kept))
                cell["pusher_cut_half"] = float(np.mean(kept < 0.5))
        out[name] = cell
    return out


def _rest(rec, n_links: int) -> dict:
    """The rest of the hand's contacts (the last group): how often, and their mean force and
    moment when touching."""
    on = rec["touching"][:, -1]
    if not on.any():
        return {"touching": 0.0, "force": 0.0, "moment": 0.0}
    return {"touching": float(on.mean()),
            "force": float(np.linalg.norm(rec["forces"][on, -1], axis=-1).mean()),
            "moment": float(np.linalg.norm(rec["moments"][on, -1], axis=-1).mean())}


def main(argv=None) -> int:
    from leaderboards.plan_clearance import add_seed_arguments, frozen_seeds

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CubeTwoFinger-v1")
    add_seed_arguments(p, "the first 8 frozen seeds")
    p.add_argument("--horizon", type=int, default=40, help="expert steps per seed")
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="the contact_gn config (dexenvs train --trainer contact_gn --help)")
    a = p.parse_args(argv)
    import dexenvs  # noqa: F401
    from dexenvs.cli import resolve_env_id
    from trainers.api import parse_overrides
    from trainers.contact_gn.trainer import ContactGNTrainer

    try:
        seeds = frozen_seeds(a.seeds, a.frozen, 8)
        res = replay(resolve_env_id(a.env), seeds,
                     parse_overrides(ContactGNTrainer, a.overrides), horizon=a.horizon)
    except (ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.env}: the expert's {res['steps']} steps from {len(seeds)} seeds (replayed "
          f"substeps off the env's by at most {res['replay_error']:.1e})")
    print("stage: median velocity error, median spin error (in MuJoCo's median change per step); "
          "share of MuJoCo's spin kept")
    for name, r in res["stages"].items():
        print(f"  {name:14s} {r['velocity_missed']:.2f}  {r['spin_missed']:.2f}  "
              f"{r['spin_kept']:.2f}  (furthest: seed {r['worst'][0]} step {r['worst'][1]}, "
              f"{r['worst'][2]:.1f} rad/s off)")
    top = sorted(res["terms"].items(), key=lambda kv: -kv[1])[:6]
    print(f"the residual of the whole pipeline on these steps: {res['loss']:.4g} per step ("
          + ", ".join(f"{k} {v:.3g}" for k, v in top) + ")")
    top = sorted(res["own_terms"].items(), key=lambda kv: -kv[1])[:6]
    print(f"the residual of MuJoCo's own steps (its contacts uncut, its next state): "
          f"{res['own_loss']:.4g} per step (" + ", ".join(f"{k} {v:.3g}" for k, v in top) + ")")
    s = res["own_spread"]
    print(f"  per step: median {s['median']:.4g} (its physical consistency alone "
          f"{s['consistency_median']:.4g}); the dearest 5 % of the steps carry "
          f"{100 * s['top5_share']:.0f} % of it (dearest: "
          + ", ".join(f"seed {a} step {b} {c:.4g}" for a, b, c in s["dearest"]) + ")")
    for name, c in res["links"].items():
        extra = ""
        if "outside_cone" in c:
            extra = f", outside the cone {100 * c['outside_cone']:.0f} %"
        if "pusher_kept_median" in c:
            extra += (f", the pusher keeps {100 * c['pusher_kept_median']:.0f} % (median), "
                      f"cuts below half {100 * c['pusher_cut_half']:.0f} %")
        print(f"  {name}: touching {100 * c['touching']:.0f} %, {c['force']:.2f} N{extra}")
    r = res["rest"]
    print(f"  rest of the hand: touching {100 * r['touching']:.0f} %, {r['force']:.2f} N, "
          f"{1000 * r['moment']:.2f} mN m")
    if a.json:
        from dexenvs.io import write_json

        write_json(a.json, {"env": a.env, "seeds": seeds, "horizon": a.horizon,
                            "overrides": a.overrides, **res})
    ok = all(math.isfinite(r[k]) for r in res["stages"].values()
             for k in ("velocity_missed", "spin_missed", "spin_kept"))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
