"""Does the contact-proposal residual admit the task from reset, and does MuJoCo follow what it
admits? Open-loop trajectory optimisation from the frozen seeds' resets, each plan then run in
MuJoCo.

    python -m leaderboards.plan_search --env CubeTwoFinger-v1 [--frozen 8 | --seeds 0 1] \\
        [--iterations 600] [--learning-rate 0.01] [--solver adam|gn] [--ramp 0.5] \\
        [--horizon 20] [--seconds S] [--json OUT.json] [--save-plans P.npz | --load-plans P.npz] \
        [--expert-start [--hold-commands] [--track-expert W]] [key=value ...]
    python -m leaderboards.plan_search --ratio ADAM.json GN.json

The trailing ``key=value`` pairs are the trainer's config (``dexenvs train --trainer contact_gn
--help`` lists them: the residual's weights, ``task_scale``, the force model and every option
of the template). From the reset state of each seed the script minimises that config's
residual over free outputs, one per step (:class:`trainers.contact_gn.openloop.OpenLoop`, no
network), starting from what the untrained network proposes there, with the consistency
weight ramped from the config's ``consistency_start`` to 1 over the first ``--ramp`` of the
iterations (the trainer's continuation, per iteration instead of per update). Then, per
seed:

* **plan**: the optimised rollout, each planned state scored with the task's own success
  rule (the planned joints and object pose written into MuJoCo's data, ``task.evaluate``),
  the object's peak angular speed, and the links' and the table's positive work on the
  object (:func:`leaderboards.plan_fidelity.step_work`);
* **open loop**: the env reset with the same seed and the plan's joint commands and proposed
  forces executed in MuJoCo without feedback, as a deployed policy turns them into joint
  targets and force offsets (:meth:`~trainers.contact_gn.trainer.ContactGNPolicy.act`).

* **forces applied**: the env reset once more, the hand held at its reset targets, and the
  plan's link forces and moments applied to MuJoCo's object directly (``xfrc_applied``, at
  their proposed points), MuJoCo's table in place of the template's: the template's object
  and support without its fingers. Where the plan turns the object and this does too, the
  template's fingers are what MuJoCo does not reproduce; where this does not, its object or
  table is.

It tells apart what training mixes up. If no plan reaches the goal, the residual (with its
weights and options) does not prefer the task from these starts, or its continuation does not
find it, whatever a network or its optimiser does. If plans reach it and MuJoCo's open loop does
not, the template admits what MuJoCo does not do. If both reach it, a network that reproduced
these plans would succeed, and the training of the network is what fails. Free objects only
(the cube tasks).

``--expert-start`` starts each plan from the task's scripted expert's joint commands (the
rate of its servo targets over the horizon, :func:`expert_commands`), the contacts still the
untrained network's, and reports how the expert itself did in MuJoCo. ``--hold-commands``
then optimises the contacts only: the residual's price of the expert's motion, and the
contacts it asks for along it (:meth:`~trainers.contact_gn.openloop.OpenLoop.hold_commands`).
``--track-expert W`` adds a term per step, ``W`` times the template object's offset from where
the expert's MuJoCo object was (:meth:`~trainers.contact_gn.openloop.OpenLoop.track`): can
contacts the residual accepts move the template's object the way MuJoCo's fingers moved it?"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import numpy as np


def prepared_trainer(env_id: str, overrides: dict, seed: int = 0):
    """A ``contact_gn`` trainer of the config ``overrides``, set up on ``env_id`` (its
    template, weights and untrained network) without training; demonstration starts off."""
    import trainers

    overrides = {**overrides, "pool": 1, "test_rollouts": 1, "demo_fraction": 0.0,
                 "continue_fraction": 0.0}
    tr = trainers.make("contact_gn", **overrides)
    if tr.config.contact_model != "proposed":
        raise ValueError("plan_search optimises proposed contacts; contact_model="
                         f"{tr.config.contact_model!r} proposes none")
    tr.env_id, tr.env_kwargs, tr.seed = env_id, {}, seed
    tr.rng = np.random.default_rng(seed)
    tr.metrics = {}
    tr.usage = {"env_steps": 0, "wall_seconds": 0.0, "cpu_threads": 1}
    tr._budget_seconds = 1.0
    tr._setup(env_id, seed)
    if tr.template.hinge:
        raise ValueError(f"{env_id}'s object turns on a hinge; plan_search scores plans by "
                         "writing a free object's pose into MuJoCo's data (the cube tasks)")
    return tr


def _slice(contacts, b: int):
    """Rollout ``b`` of a batch of contacts (float64, as a bound policy's template)."""
    import torch

    return dataclasses.replace(contacts, **{
        f.name: getattr(contacts, f.name)[b:b + 1].to(torch.float64)
        for f in dataclasses.fields(contacts) if getattr(contacts, f.name) is not None})


def links_moment(contacts, b: int, n_links: int, rot: np.ndarray) -> np.ndarray:
    """(3,) the world moment about the object's centre of rollout ``b``'s first ``n_links``
    pairs (the links): their forces at their proposed points on the object, turned into the
    world by ``rot`` (3, 3), plus their torsional moments."""
    lever = contacts.obj_points[b, :n_links].double().numpy() @ rot.T
    torque = np.cross(lever, contacts.forces[b, :n_links].double().numpy()).sum(0)
    if contacts.link_torsion is not None:
        torque = torque + (contacts.link_torsion[b].double().numpy()[:, None]
                           * contacts.link_axes[b].double().numpy()).sum(0)
    return torque


def apply_links_wrench(base, t, contacts) -> None:
    """Set MuJoCo's applied wrench on ``t``'s object (``xfrc_applied``) to the one the
    contacts' links (rollout 0) put on it: their summed force, and their moment about the
    object's centre with each force at its proposed point, the lever turned by MuJoCo's pose
    of the object now. The caller zeroes it when done."""
    import mujoco

    m, d = base.model, base.data
    body, a, n_links = int(m.body(t.object_body).id), t.object_qpos, len(t.link_names)
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, d.qpos[a + 3:a + 7])
    d.xfrc_applied[body, :3] = contacts.forces[0, :n_links].numpy().sum(0)
    d.xfrc_applied[body, 3:] = links_moment(contacts, 0, n_links, rot.reshape(3, 3))


def hold_action(base, t) -> np.ndarray:
    """The env action (in [-1, 1]) that holds the robot at its actuators' targets now."""
    ctrl = base.data.ctrl[base.active_actuators]
    return (2.0 * (ctrl - t.act_low) / (t.act_high - t.act_low) - 1.0).astype(np.float32)


def _applied(env, t, plan, hold: np.ndarray):
    """MuJoCo's object under the plan's link forces and moments applied to it directly
    (``xfrc_applied``, each force at its proposed point on the object, its lever taken at
    MuJoCo's pose), the hand held at ``hold`` (the reset targets) and MuJoCo's own table: the
    template's object and table without its fingers. The success at each step and the
    object's (pos, quat) after each."""
    base = env.unwrapped
    m, d = base.model, base.data
    body = int(m.body(t.object_body).id)
    a = t.object_qpos
    success, poses = [], []
    try:
        for _, c in plan:
            apply_links_wrench(base, t, c)
            _, _, terminated, truncated, _ = env.step(hold)
            success.append(bool(base.task.evaluate(base).success))
            poses.append((d.qpos[a:a + 3].copy(), d.qpos[a + 3:a + 7].copy()))
            if terminated or truncated:
                break
    finally:
        d.xfrc_applied[body] = 0.0
    return success, poses


def search(env_id: str, seeds, overrides: dict, *, iterations: int = 600,
           learning_rate: float = 1e-2, solver: str = "adam", ramp: float | None = None,
           horizon: int | None = None, cg_iterations: int = 30, seed: int = 0,
           progress=None, seconds: float | None = None, start_raw=None,
           plans_out: dict | None = None, expert_start: bool = False,
           hold_commands: bool = False, track_expert: float = 0.0) -> dict:
    """Optimise one open-loop plan per seed (batched) and score it in the template and in
    MuJoCo. Returns ``{"loss": {"before", "after"}, "terms": {...}, "seconds": s,
    "seeds": {seed: {...}}}``; per seed ``plan`` and ``open`` success at the end and once,
    the object's distance to its goal at the start, at the plan's end and at MuJoCo's end
    (``goal_pos`` m, ``goal_rot`` rad, the latter where the task has a goal orientation), the
    open loop's final offset from the plan, the peak angular speeds, the plan's positive
    work of links and table (J), and per step the distance to the goal in the plan and in
    MuJoCo and the largest gap between MuJoCo's joints and the plan's (rad; ``trace``, its
    largest ``max_joint_error``; ``plan_forces`` and ``open_forces``, the force magnitudes on
    the object per pair, proposed and MuJoCo's, the latter with one more group for the rest of
    the hand, :func:`~leaderboards.plan_fidelity.hand_groups`); ``clearance``: per hand body
    within 1 cm of the object in the plan, its least signed distance to it by MuJoCo's own
    geometry (:func:`~leaderboards.plan_clearance.planned_clearance`; negative: the plan's
    hand inside the object, which MuJoCo answers with a push the plan never made), and
    ``deepest`` the least of them (or 0.01); ``forced`` and ``forced_end``: the same with the plan's
    link forces applied to MuJoCo's object, the hand still (:func:`_applied`). ``ramp``
    defaults to the config's ``consistency_ramp``, ``horizon`` to its ``horizon``.
    ``seconds``: a wall-clock budget for the optimisation (``iterations`` is then a cap; it
    needs ``ramp=0``, the ramp being counted in iterations); ``history`` holds the loss
    against the seconds spent (:meth:`~trainers.contact_gn.openloop.OpenLoop.optimise`).
    ``start_raw`` (B, horizon, outputs): start from these outputs (e.g. saved plans) instead of
    the untrained network's; ``expert_start``: start from the untrained network's outputs with
    the joint commands of the task's scripted expert in their place (:func:`expert_commands`;
    per seed ``expert`` then says how the expert itself did in MuJoCo over the horizon);
    ``hold_commands``: optimise the contacts only, the joint commands held at their start
    (with ``expert_start``, what contacts the residual asks for along the expert's motion);
    ``track_expert`` (with ``expert_start``): weigh the template object's offset from the
    expert's MuJoCo object at each step by this much (:meth:`OpenLoop.track`; per m and rad);
    ``plans_out`` (a dict) receives the optimised ones under ``"raw"``."""
    import torch

    from leaderboards.plan_clearance import planned_clearance, reset_bound
    from leaderboards.plan_fidelity import (
        _quat_angle,
        _score_plan,
        planned_state,
        run_steps,
        step_work,
        yaw_turn,
    )
    from trainers.contact_gn.openloop import OpenLoop, geometric_ramp
    from trainers.contact_gn.trainer import encode

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("give at least one seed")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be an int >= 0, got {iterations!r}")
    tr = prepared_trainer(env_id, overrides, seed)
    cfg, t = tr.config, tr.template
    horizon = cfg.horizon if horizon is None else int(horizon)
    ramp = cfg.consistency_ramp if ramp is None else float(ramp)
    if seconds is not None and ramp > 0:
        raise ValueError("a time budget (seconds) needs ramp=0: the consistency ramp is "
                         "counted in iterations")
    env = tr.make_env()
    try:
        base = env.unwrapped
        rec = tr._records()
        for s in seeds:
            env.reset(seed=s)
            tr._snapshot(base, rec)
        pool = tr._pool_arrays(rec)
        start = tr._initial(pool, np.arange(len(seeds)))
        gpos = torch.as_tensor(pool["gpos"], dtype=t.dtype)
        gquat = None if pool["gquat"] is None else torch.as_tensor(pool["gquat"],
                                                                    dtype=t.dtype)
        problem = OpenLoop.for_config(t, cfg, start, gpos, gquat, horizon=horizon)
        with torch.no_grad():
            first = tr.net(encode(t, start, gpos, gquat)[0])
        expert = None
        if start_raw is not None and expert_start:
            raise ValueError("start from saved plans or from the expert, not both")
        if track_expert and not expert_start:
            raise ValueError("track_expert follows the expert's object: it needs expert_start")
        if start_raw is None:
            raw = problem.repeat(first)
            if expert_start:
                rates, expert, path = expert_commands(env, t, seeds, horizon)
                raw[:, :, :t.n_joints] = torch.as_tensor(rates / cfg.velocity_scale,
                                                         dtype=t.dtype)
                if track_expert:
                    problem.track(path[..., :3], path[..., 3:], track_expert)
        else:
            raw = torch.as_tensor(np.asarray(start_raw), dtype=t.dtype)
            want = (len(seeds), horizon, problem.n_out)
            if tuple(raw.shape) != want:
                raise ValueError(f"the saved plans have shape {tuple(raw.shape)}; these seeds, "
                                 f"horizon and config need {want}")
        if hold_commands:
            problem.hold_commands(raw)
        before = problem.evaluate(raw)
        t0 = time.perf_counter()
        history: list = []
        raw = problem.optimise(raw, solver, iterations, learning_rate=learning_rate,
                               damping=cfg.damping, cg_iterations=cg_iterations,
                               callback=progress,
                               consistency=geometric_ramp(cfg.consistency_start, iterations,
                                                          ramp),
                               history=history, seconds=seconds)
        spent = time.perf_counter() - t0
        after = problem.evaluate(raw)
        if plans_out is not None:
            plans_out["raw"] = raw.numpy().copy()
        steps = problem.plan(raw)
        work = np.stack([step_work(t, st, c, nxt) for st, c, nxt in steps], 1)  # (B, H, K)
        n_links = len(t.link_names)
        policy = tr._policy()  # an untrained policy of the config: it executes the plans
        out = {}
        for b, s in enumerate(seeds):
            reset_bound(env, policy, s, env_id)
            states = [planned_state(t, nxt, b) for _, _, nxt in steps]
            plan_ok = _score_plan(base, t, states)
            clearance = planned_clearance(base, t, states)
            goal_p = pool["gpos"][b]
            goal_q = None if pool["gquat"] is None else pool["gquat"][b]

            def to_goal(pos, quat, goal_p=goal_p, goal_q=goal_q):
                return {"goal_pos": float(np.linalg.norm(pos - goal_p)),
                        "goal_rot": None if goal_q is None else _quat_angle(quat, goal_q)}

            a = t.object_qpos
            start_quat = base.data.qpos[a + 3:a + 7].copy()
            at_start = to_goal(base.data.qpos[a:a + 3].copy(), start_quat)
            plan = [(nxt.qdot[b:b + 1].to(torch.float64), _slice(c, b)) for _, c, nxt in steps]
            policy._plan = list(plan)
            open_forces: list = []
            open_ok, open_poses, open_q, open_peak = run_steps(env, policy, horizon,
                                                               open_forces)
            qi = t.qpos_index.numpy()
            # how far MuJoCo's joints are from the plan's, per step (the largest, rad)
            joint_error = [float(np.abs(q_[qi] - st[0][qi]).max())
                           for q_, st in zip(open_q, states, strict=False)]
            pos, quat = open_poses[-1]
            _, plan_pos, plan_quat, _ = states[len(open_ok) - 1]
            env.reset(seed=s)
            forced_ok, forced_poses = _applied(env, t, plan, hold_action(base, policy.template))
            positive = np.maximum(work[b], 0.0).sum(0)
            out[s] = {
                "plan": {"end": plan_ok[-1], "once": any(plan_ok)},
                "open": {"end": open_ok[-1], "once": any(open_ok)},
                "start": at_start, "plan_end": to_goal(states[-1][1], states[-1][2]),
                "open_end": to_goal(pos, quat),
                "forced": {"end": forced_ok[-1], "once": any(forced_ok)},
                "forced_end": to_goal(*forced_poses[-1]),
                # the signed turn about the vertical from the start (rad): plan, MuJoCo open
                # loop, the plan's forces applied (opposite signs: MuJoCo turns it the other way)
                "turn": {"plan": yaw_turn(start_quat, states[-1][2]),
                         "open": yaw_turn(start_quat, quat),
                         "forced": yaw_turn(start_quat, forced_poses[-1][1])},
                "pos_error": float(np.linalg.norm(pos - plan_pos)),
                "rot_error": _quat_angle(quat, plan_quat),
                "peak_spin": {"plan": max(st[3] for st in states), "open": open_peak},
                "link_positive": float(positive[:n_links].sum()),
                "table_positive": float(positive[n_links:].sum()),
                # per step: the object's distance to its goal, in the plan and in MuJoCo
                "trace": {"plan": [to_goal(st[1], st[2]) for st in states],
                          "open": [to_goal(p_, q_) for p_, q_ in open_poses],
                          "forced": [to_goal(p_, q_) for p_, q_ in forced_poses],
                          "joint_error": joint_error,
                          # per step, N: the plan's proposed force magnitude per pair (links,
                          # then table pairs) and MuJoCo's per pair plus the rest of the hand
                          "plan_forces": [[float(x) for x in c.forces[0].norm(dim=-1)]
                                          for _, c in plan],
                          "open_forces": open_forces},
                "max_joint_error": max(joint_error),
                **({} if expert is None else {"expert": expert[b]}),
                # per hand body within 1 cm of the object in the plan: its least distance (m)
                "clearance": clearance,
                "deepest": min(list(clearance.values()) + [0.01]),
            }
    finally:
        env.close()
    return {"loss": {"before": before.loss, "after": after.loss},
            "terms": {k: float(v) for k, v in after.terms.items()},
            "seconds": spent, "iterations": problem.iterations_done, "solver": solver,
            "horizon": horizon, "history": history, "seeds": out}


def expert_commands(env, template, seeds,
                    horizon: int) -> tuple[np.ndarray, list[dict], np.ndarray]:
    """The joint commands of the task's scripted expert (:class:`dexenvs.experts.Expert`) from
    each seed's reset: ``(B, horizon, n)`` rad/s, the rate of what the template's commands
    integrate (the servo targets with ``servo_lag``, else the joints), zero after an episode
    ends; and per seed how the expert did in MuJoCo: ``end`` and ``once`` (the task's success
    at the horizon's last step and at any step) and ``goal_rot``/``goal_pos``, its distance
    to the goal then; and ``(B, horizon + 1, 7)`` the object's pose (position, quaternion) in
    MuJoCo at the start and after each step (held after an episode ends). The plan that
    starts from them has the expert's motion and the untrained network's contacts; whether
    the residual keeps that motion is the question."""
    from dexenvs.experts import Expert
    from leaderboards.plan_fidelity import _quat_angle
    from trainers.contact_gn.trainer import goal_of

    base = env.unwrapped
    expert = Expert(base)
    qidx = template.qpos_index.numpy()
    lagging = template.servo_tau is not None
    rates = np.zeros((len(seeds), horizon, template.n_joints))
    a = template.object_qpos
    poses = np.zeros((len(seeds), horizon + 1, 7))
    runs = []

    def path():
        d = base.data
        return (d.ctrl[base.active_actuators] if lagging else d.qpos[qidx]).copy()

    for b, s in enumerate(seeds):
        env.reset(seed=int(s))
        expert.reset()
        goal_p, goal_q = goal_of(base.task, base, template)
        prev, ok = path(), []
        poses[b] = base.data.qpos[a:a + 7]
        for h in range(horizon):
            _, _, terminated, truncated, info = env.step(expert.act())
            now = path()
            rates[b, h] = (now - prev) / base.control_dt
            prev = now
            poses[b, h + 1:] = base.data.qpos[a:a + 7]
            ok.append(bool(info.get("is_success", False)))
            if terminated or truncated:
                break
        qpos = base.data.qpos
        runs.append({"end": ok[-1], "once": any(ok),
                     "goal_pos": float(np.linalg.norm(qpos[a:a + 3] - goal_p)),
                     "goal_rot": None if goal_q is None else _quat_angle(qpos[a + 3:a + 7],
                                                                         goal_q)})
    return rates, runs, poses


def summary(res: dict) -> dict:
    """Success rates (fractions) of plan and open loop at the end and once; medians over the
    seeds of the distance to the goal (start, plan's end, MuJoCo's end), of the open loop's
    offset from the plan, of the plan's peak spin, of the links' and table's positive
    work and of the plan's deepest overlap of the hand into the object."""
    rows = list(res["seeds"].values())
    n = len(rows)
    out = {f"{k}_{w}": sum(r[k][w] for r in rows) / n
           for k in ("plan", "open", "forced") for w in ("end", "once")}
    for where in ("start", "plan_end", "open_end", "forced_end"):
        for key in ("goal_pos", "goal_rot"):
            vals = [r[where][key] for r in rows if r[where][key] is not None]
            out[f"median_{where}_{key}"] = float(np.median(vals)) if vals else None
    for key in ("pos_error", "rot_error", "link_positive", "table_positive", "deepest"):
        out[f"median_{key}"] = float(np.median([r[key] for r in rows]))
    if all("expert" in r for r in rows):
        out.update({f"expert_{w}": sum(r["expert"][w] for r in rows) / n
                    for w in ("end", "once")})
    out["median_peak_spin_plan"] = float(np.median([r["peak_spin"]["plan"] for r in rows]))
    # seeds where the plan and MuJoCo (open loop / forces applied) both turn the object more
    # than 0.1 rad about the vertical, the opposite ways
    for k in ("open", "forced"):
        out[f"opposite_turns_{k}"] = sum(
            abs(r["turn"]["plan"]) > 0.1 and abs(r["turn"][k]) > 0.1
            and r["turn"]["plan"] * r["turn"][k] < 0 for r in rows)
    out["max_peak_spin_plan"] = float(np.max([r["peak_spin"]["plan"] for r in rows]))
    out["seeds"] = n
    return out


def speed_ratio(adam: dict, gn: dict) -> dict:
    """The issue's ratio on two searches' JSON (``--json``) of one problem: Adam's time to its
    best loss over Gauss-Newton's time to that loss, and the same at GN's best
    (:func:`leaderboards.bench_contact_gn.speed_ratio` on the ``history`` curves)."""
    from leaderboards.bench_contact_gn import speed_ratio as ratio

    def curve(res):
        return [{"wall_seconds": t, "test_loss": loss} for t, loss in res["history"]]

    for name, res in (("adam", adam), ("gn", gn)):
        if not res.get("history"):
            raise ValueError(f"the {name} search has no loss history")
    if adam.get("problem") != gn.get("problem"):
        raise ValueError(f"the searches solved different problems: {adam.get('problem')} and "
                         f"{gn.get('problem')}")
    return ratio(curve(gn), curve(adam))


def load_plans(path: str, seeds) -> np.ndarray:
    """The outputs (seeds, horizon, outputs) of plans saved by ``--save-plans`` in ``path``
    (no pickles), which must hold plans of exactly ``seeds``, in that order."""
    with np.load(path, allow_pickle=False) as saved:
        held = [int(x) for x in saved["seeds"]]
        if held != [int(s) for s in seeds]:
            raise ValueError(f"{path} holds plans of seeds {held}, not {list(seeds)}")
        return saved["raw"]


def _depth(r: dict) -> str:
    """A seed's deepest planned overlap as text (the body; "none" beyond 1 cm)."""
    if not r["clearance"]:
        return "none"
    body, dist = next(iter(r["clearance"].items()))
    return f"{1000 * dist:.1f} mm ({body})"


def _rot(v) -> str:
    return "—" if v is None else f"{v:.2f} rad"


def main(argv=None) -> int:
    from leaderboards.plan_clearance import add_seed_arguments, frozen_seeds

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CubeTwoFinger-v1")
    add_seed_arguments(p, "the first 8 frozen seeds")
    p.add_argument("--iterations", type=int, default=600)
    p.add_argument("--learning-rate", type=float, default=1e-2, help="adam's step size")
    p.add_argument("--solver", default="adam", choices=["adam", "gn"])
    p.add_argument("--cg-iterations", type=int, default=30, help="gn's CG iterations")
    p.add_argument("--ramp", type=float, default=None,
                   help="fraction of the iterations over which the consistency weight ramps "
                        "to 1 (default: the config's consistency_ramp)")
    p.add_argument("--horizon", type=int, default=None, help="default: the config's horizon")
    p.add_argument("--seconds", type=float, default=None,
                   help="wall-clock budget of the optimisation (--iterations is then a cap; "
                        "needs --ramp 0)")
    p.add_argument("--json", default=None, help="also write the per-seed results and summary")
    p.add_argument("--save-plans", default=None, metavar="FILE.npz",
                   help="write the optimised plans (outputs per seed and step) here")
    p.add_argument("--load-plans", default=None, metavar="FILE.npz",
                   help="start from plans saved with --save-plans (same seeds, horizon and "
                        "config; --iterations 0 scores them as they are)")
    p.add_argument("--expert-start", action="store_true",
                   help="start each plan from the task's scripted expert's joint commands "
                        "(its contacts: the untrained network's) and report how the expert "
                        "itself did over the horizon")
    p.add_argument("--hold-commands", action="store_true",
                   help="optimise the contacts only, the joint commands held at their start "
                        "(with --expert-start: the expert's)")
    p.add_argument("--track-expert", type=float, default=0.0, metavar="W",
                   help="with --expert-start: weigh the template object's offset from the "
                        "expert's MuJoCo object at each step by W (per m and per rad)")
    p.add_argument("--ratio", nargs=2, default=None, metavar=("ADAM.json", "GN.json"),
                   help="instead of a search: Adam's time to its best loss over Gauss-Newton's "
                        "time to it, from two searches' --json of one problem")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="the contact_gn config (dexenvs train --trainer contact_gn --help)")
    a = p.parse_args(argv)
    if a.ratio:
        import json

        try:
            adam, gn = (json.loads(open(f).read()) for f in a.ratio)
            r = speed_ratio(adam, gn)
        except (OSError, ValueError, KeyError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        gn_time = "never" if r["gn_seconds"] is None else f"{r['gn_seconds']:.1f} s"
        ratio = "—" if r["ratio"] is None else f"{r['ratio']:.2f}"
        print(f"Adam's best {r['adam_best']:.4g} at {r['adam_seconds']:.1f} s; Gauss-Newton "
              f"reaches it: {gn_time}; ratio {ratio} (GN's best {r['gn_best']:.4g})")
        return 0
    import dexenvs  # noqa: F401
    from dexenvs.cli import resolve_env_id
    from trainers.api import parse_overrides
    from trainers.contact_gn.trainer import ContactGNTrainer

    try:
        a.seeds = frozen_seeds(a.seeds, a.frozen, 8)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.ramp is not None and not 0 <= a.ramp <= 1:
        print(f"error: --ramp must be in [0, 1], got {a.ramp}", file=sys.stderr)
        return 2
    if a.horizon is not None and a.horizon < 1:
        print(f"error: --horizon must be >= 1, got {a.horizon}", file=sys.stderr)
        return 2
    try:
        env_id = resolve_env_id(a.env)
        overrides = parse_overrides(ContactGNTrainer, a.overrides)
        tick = max(1, a.iterations // 10)
        start_raw = None if a.load_plans is None else load_plans(a.load_plans, a.seeds)
        plans: dict = {}
        res = search(env_id, a.seeds, overrides, iterations=a.iterations,
                     learning_rate=a.learning_rate, solver=a.solver, ramp=a.ramp,
                     horizon=a.horizon, cg_iterations=a.cg_iterations, seconds=a.seconds,
                     start_raw=start_raw, plans_out=plans, expert_start=a.expert_start,
                     hold_commands=a.hold_commands, track_expert=a.track_expert,
                     progress=lambda it, _x: print(f"  iteration {it}", file=sys.stderr)
                     if it % tick == 0 else None)
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.save_plans:
        from dexenvs.io import atomic_write

        def write(path):
            with open(path, "wb") as f:  # a file object: np.savez adds no suffix
                np.savez(f, raw=plans["raw"], seeds=np.array(a.seeds))

        atomic_write(a.save_plans, write)
    loss = res["loss"]
    top = sorted(res["terms"].items(), key=lambda kv: -kv[1])[:5]
    print(f"{a.env}: {res['solver']} {res['iterations']} iterations over {len(a.seeds)} "
          f"plans of {res['horizon']} steps in {res['seconds']:.0f} s: loss {loss['before']:.4g}"
          f" -> {loss['after']:.4g} ({', '.join(f'{k} {v:.3g}' for k, v in top)})")
    print("per seed: success at end / once (plan = the optimised template rollout; open = it "
          "executed in MuJoCo; forced = its link forces applied to MuJoCo's cube, the hand "
          "still), distance to the goal at the start, the plan's end and MuJoCo's "
          "end, the open loop's offset from the plan, peak spin, positive work (mJ), MuJoCo's "
          "joints' largest gap from the plan's, the plan's deepest overlap of a hand body into the "
          "object (MuJoCo's geometry), the turn about the vertical in plan | open loop | forced")
    for s, r in res["seeds"].items():
        cells = " ".join(f"{k} {int(r[k]['end'])}/{int(r[k]['once'])}"
                         for k in ("plan", "open", "forced"))
        goal = " ".join(f"{w} {100 * r[w]['goal_pos']:.1f} cm {_rot(r[w]['goal_rot'])}"
                        for w in ("start", "plan_end", "open_end", "forced_end"))
        print(f"  seed {s}: {cells}  {goal}  offset {100 * r['pos_error']:.1f} cm "
              f"{r['rot_error']:.2f} rad  spin {r['peak_spin']['plan']:.1f} | "
              f"{r['peak_spin']['open']:.1f} rad/s  work links {1000 * r['link_positive']:.2f}"
              f" table {1000 * r['table_positive']:.2f}  joints off by {r['max_joint_error']:.2f}"
              f" rad  deepest {_depth(r)}  turn {r['turn']['plan']:+.2f} | "
              f"{r['turn']['open']:+.2f} | {r['turn']['forced']:+.2f} rad"
              + ("" if "expert" not in r else
                 f"  expert {int(r['expert']['end'])}/{int(r['expert']['once'])} "
                 f"{_rot(r['expert']['goal_rot'])}"))
    s = summary(res)
    print(f"over {s['seeds']} seeds: plan {100 * s['plan_end']:.0f} % / "
          f"{100 * s['plan_once']:.0f} %, open loop {100 * s['open_end']:.0f} % / "
          f"{100 * s['open_once']:.0f} %, forces applied {100 * s['forced_end']:.0f} % / "
          f"{100 * s['forced_once']:.0f} %; median distance to the goal: start "
          f"{_rot(s['median_start_goal_rot'])}, plan's end {_rot(s['median_plan_end_goal_rot'])}"
          f", MuJoCo's end {_rot(s['median_open_end_goal_rot'])}, with the forces applied "
          f"{_rot(s['median_forced_end_goal_rot'])} (position "
          f"{100 * s['median_start_goal_pos']:.1f} / {100 * s['median_plan_end_goal_pos']:.1f} / "
          f"{100 * s['median_open_end_goal_pos']:.1f} cm); median offset "
          f"{100 * s['median_pos_error']:.1f} cm {s['median_rot_error']:.2f} rad; peak spin "
          f"median (largest) {s['median_peak_spin_plan']:.1f} "
          f"({s['max_peak_spin_plan']:.1f}) rad/s; deepest overlap median "
          f"{1000 * s['median_deepest']:.1f} mm; turned the other way: open loop "
          f"{s['opposite_turns_open']}, forces applied {s['opposite_turns_forced']} seeds"
          + ("" if "expert_end" not in s else
             f"; the expert over the horizon {100 * s['expert_end']:.0f} % / "
             f"{100 * s['expert_once']:.0f} %"))
    if a.json:
        from dexenvs.io import write_json

        write_json(a.json, {
            "env": env_id, "overrides": a.overrides,
            # what two searches must share for their speeds to compare (--ratio)
            "problem": {"env": env_id, "overrides": sorted(a.overrides), "seeds": a.seeds,
                        "horizon": res["horizon"], "ramp": a.ramp},
            "solver": res["solver"], "iterations": res["iterations"],
            "seeds": {str(k): v for k, v in res["seeds"].items()},
            "loss": loss, "terms": res["terms"], "seconds": res["seconds"],
            "history": res["history"], "summary": s})
    return 0 if all(math.isfinite(v) for v in loss.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
