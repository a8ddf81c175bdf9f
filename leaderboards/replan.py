"""Does feedback rescue the plans MuJoCo does not follow? Receding-horizon replanning of the
contact-proposal residual from MuJoCo's state, on the frozen seeds.

    python -m leaderboards.replan --env CubeTwoFinger-v1 [--frozen 8 | --seeds 0 1] \\
        [--steps 100] [--horizon 20] [--every 4] [--iterations 30] \\
        [--first-iterations 400 | --load-plans P.npz] [--learning-rate 0.01] \\
        [--solver adam|gn] [--ramp 0.5] [--replan-ramp 0.5] [--deliver fingers|forces] \\
        [--json OUT.json] [key=value ...]

The trailing ``key=value`` pairs are the trainer's config, as for
:mod:`leaderboards.plan_search`. Per seed the env is reset and a contact_gn policy of that
config bound to it (it turns template commands and proposed forces into joint targets and
force offsets, :meth:`~trainers.contact_gn.trainer.ContactGNPolicy.act`). Then, every
``--every`` control steps, all seeds at once:

1. the template state is read from MuJoCo (the object's measured pose and velocity, the
   policy's commanded joints and last command, as a deployed policy reads it);
2. the residual's open-loop problem from those states over ``--horizon`` steps
   (:class:`~trainers.contact_gn.openloop.OpenLoop`) is optimised for ``--iterations``
   steps, at full consistency or with the weight ramped up again (``--replan-ramp``),
   warm-started from the last plan shifted by ``--every`` steps (its last output held over
   the new tail);
3. the first ``--every`` steps of each plan run in MuJoCo open loop.

The first plan comes from ``--load-plans`` (plans saved by ``plan_search --save-plans`` for
the same seeds and config; the first ``--horizon`` steps of them) or from a search of
``--first-iterations`` with the consistency ramp, as ``plan_search`` does. Per seed it reports
the task's success at the end and at any step, the harness's safety rules
(:class:`dexenvs.harness.safety.SafetyMonitor`), the distance to the goal per step, and per
replan how far each segment's plan said the object would turn and how far MuJoCo turned it
(``predicted`` and ``realised``, rad about the vertical), and the mean moment about the
vertical on the object from the plan's links, MuJoCo's same links and the rest of MuJoCo's
hand (``moment``: ``plan``, ``links``, ``hand``, N m). If replanning reaches the goal where
the open loop does not, MuJoCo can be steered by the template with feedback, and a network that
matched these plans from MuJoCo's states (e.g. trained on them) would be the way to it; if it
does not, the template's short-horizon predictions are off, and ``realised / predicted`` says
by how much. ``--deliver forces`` splits that: the plans' link forces are applied to MuJoCo's
object directly while the hand stays out of the way, so what is left is the template's object
and table against MuJoCo's. Free objects only (the cube tasks)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import numpy as np

from leaderboards.plan_fidelity import yaw_turn

DELIVERIES = ("fingers", "forces")


def _batch_states(states, dtype):
    """One template :class:`~trainers.contact_gn.template.State` of single-rollout states,
    cast to ``dtype``."""
    import torch

    from trainers.contact_gn.template import State

    fields = {}
    for f in dataclasses.fields(State):
        vals = [getattr(s, f.name) for s in states]
        fields[f.name] = (None if vals[0] is None
                          else torch.cat([v.to(dtype) for v in vals], 0))
    return State(**fields)


def shifted(raw, every: int):
    """``raw`` (B, horizon, n) advanced by ``every`` steps: its outputs from step ``every`` on,
    the last one held over the new tail (the warm start of the next replan)."""
    import torch

    h = raw.shape[1]
    if every >= h:
        return raw[:, -1:].repeat(1, h, 1).clone()
    return torch.cat([raw[:, every:], raw[:, -1:].repeat(1, every, 1)], 1).clone()


def plan_moment(t, state, contacts, b: int) -> float:
    """The moment about the vertical (N m) that the plan's links put on the object of rollout
    ``b`` in a step: their forces at their proposed points, about the object's centre, and
    their torsional moments."""
    from leaderboards.plan_search import links_moment
    from trainers.contact_gn.template import quat_to_mat

    rot = quat_to_mat(state.quat[b:b + 1])[0].double().numpy()
    return float(links_moment(contacts, b, len(t.link_names), rot)[2])


def step_record(t, state, contacts, nxt, b: int, before, after, moments) -> dict:
    """One executed step of rollout ``b``: the turn about the vertical the plan made in it
    and MuJoCo's (``predicted``, ``realised``, rad), the moments of :func:`plan_moment` and
    :func:`mujoco_moments` (``plan``, ``links``, ``hand``, N m), and the plan's load on the
    table's face: the links' horizontal force (``push``, N) and the table pairs' vertical
    force (``support``, N). The first step of a segment starts from MuJoCo's state, so there
    plan and MuJoCo answer the same wrench (with ``deliver="forces"``) from the same state."""
    n = len(t.link_names)
    f = contacts.forces[b].double().numpy()
    return {"predicted": yaw_turn(state.quat[b].numpy(), nxt.quat[b].numpy()),
            "realised": yaw_turn(before, after),
            "plan": moments[0], "links": moments[1], "hand": moments[2],
            "push": float(np.linalg.norm(f[:n, :2].sum(0))),
            "support": float(f[n:, 2].sum())}


def mujoco_moments(base, t, groups, n_links: int) -> tuple[float, float]:
    """MuJoCo's moments about the vertical through the object's centre (N m) now: from the
    policy's contact links together, and from the rest of the hand (:func:`~leaderboards.
    plan_fidelity.hand_groups`, whose last group it is)."""
    from trainers.contact_gn.agreement import mujoco_pair_wrenches

    centre = base.data.xpos[base.model.body(t.object_body).id]
    w = mujoco_pair_wrenches(base.model, base.data, t.object_geoms, groups, centre)
    return float(w["moments"][:n_links, 2].sum()), float(w["moments"][-1, 2])


def untouchable_hand(model) -> None:
    """Make the geoms of the hand's bodies (``rh_...``) of ``model`` collide with nothing."""
    from leaderboards.plan_clearance import hand_bodies

    bodies = hand_bodies(model)
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) in bodies:
            model.geom_contype[g] = model.geom_conaffinity[g] = 0


def replan(env_id: str, seeds, overrides: dict, *, steps: int = 100, horizon: int = 20,
           every: int = 4, iterations: int = 30, first_iterations: int = 400,
           learning_rate: float = 1e-2, solver: str = "adam", cg_iterations: int = 30,
           ramp: float | None = None, replan_ramp: float = 0.0, start_raw=None,
           deliver: str = "fingers", progress=None) -> dict:
    """Run the receding-horizon loop above on ``seeds`` (batched) for ``steps`` control steps.
    Returns ``{"seconds", "replans", "seeds": {seed: {...}}, "loss": [...], "terms": [...]}``
    (``loss`` and the residual's ``terms`` of each replan's plan, all seeds together); per
    seed ``success`` (``end`` and ``once``), ``safe`` and ``unsafe_reason``, ``start`` and
    ``end`` distances to the goal (``goal_pos`` m, ``goal_rot`` rad), ``trace`` (per step, the
    distance to the goal in MuJoCo), ``turn`` (the signed turn about the vertical from the
    start, rad) and ``segments``: per replan the turn the plan predicted over the executed
    steps, the turn MuJoCo made, the mean moments about the vertical (:func:`plan_moment`,
    :func:`mujoco_moments`) and ``steps``, each executed step (:func:`step_record`).
    ``start_raw`` (B, >= horizon, outputs): the first plan (its first ``horizon`` steps),
    else one is searched for with ``first_iterations``.
    ``replan_ramp``: each replan ramps the consistency weight from the config's
    ``consistency_start`` to 1 over that fraction of its iterations (0: full consistency
    throughout), the continuation the first search has, so that a replan can make contacts
    anew where MuJoCo left the hand elsewhere than the last plan had it.

    ``deliver``: ``"fingers"`` (MuJoCo's hand executes the plans, as a deployed policy) or
    ``"forces"``: the plan's link forces and moments are applied to MuJoCo's object directly
    (:func:`~leaderboards.plan_search.apply_links_wrench`), the hand held at its reset targets
    with its geoms unable to touch anything, while the policy's commanded joints follow the
    plan (so ``robot_state=commanded`` is required): the template's fingers delivering
    exactly what they planned, MuJoCo's object and table answering. Where replanning reaches
    the goal this way and not with ``"fingers"``, the fingers' delivery is what fails; where
    it does not, the template's object and table are off even under feedback. MuJoCo's
    ``links`` moment is then that of the applied wrench."""
    import torch

    from dexenvs.harness.safety import SafetyMonitor
    from leaderboards.plan_clearance import reset_bound
    from leaderboards.plan_fidelity import _quat_angle, hand_groups
    from leaderboards.plan_search import (
        _slice,
        apply_links_wrench,
        hold_action,
        prepared_trainer,
    )
    from trainers.contact_gn.openloop import OpenLoop, geometric_ramp
    from trainers.contact_gn.trainer import encode

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("give at least one seed")
    for name, v, low in (("steps", steps, 1), ("horizon", horizon, 1), ("every", every, 1),
                         ("iterations", iterations, 0),
                         ("first_iterations", first_iterations, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ValueError(f"{name} must be an int >= {low}, got {v!r}")
    if not 0 <= replan_ramp <= 1:
        raise ValueError(f"replan_ramp must be in [0, 1], got {replan_ramp!r}")
    if deliver not in DELIVERIES:
        raise ValueError(f"deliver must be one of {', '.join(DELIVERIES)}, got {deliver!r}")
    if every > horizon:
        raise ValueError(f"every ({every}) must not exceed the horizon ({horizon}): each "
                         "replan executes that many steps of its plan")
    tr = prepared_trainer(env_id, overrides)
    cfg, t = tr.config, tr.template
    if deliver == "forces" and cfg.robot_state != "commanded":
        raise ValueError("deliver='forces' holds MuJoCo's hand still, so the plans must start "
                         "from the policy's commanded joints: set robot_state=commanded")
    ramp = cfg.consistency_ramp if ramp is None else float(ramp)
    envs = [tr.make_env() for _ in seeds]
    try:
        policies, monitors, holds = [], [], []
        for env, s in zip(envs, seeds, strict=True):
            p = tr._policy()
            reset_bound(env, p, s, env_id)
            holds.append(hold_action(env.unwrapped, p.template))
            if deliver == "forces":
                untouchable_hand(env.unwrapped.model)
            m = SafetyMonitor(env.unwrapped)
            m.reset()
            policies.append(p)
            monitors.append(m)
        a, n_links = t.object_qpos, len(t.link_names)
        body = int(envs[0].unwrapped.model.body(t.object_body).id)
        groups = [hand_groups(p, env.unwrapped.model) for p, env in zip(policies, envs,
                                                                        strict=True)]

        def observe():
            obs = [p._observe(torch.zeros(1, t.n_joints, dtype=p.template.dtype)
                              if p._targets is None else p._command) for p in policies]
            return (_batch_states([o[0] for o in obs], t.dtype),
                    torch.cat([o[1] for o in obs], 0).to(t.dtype),
                    None if obs[0][2] is None else torch.cat([o[2] for o in obs], 0).to(t.dtype))

        start, gpos, gquat = observe()
        gp, gq = gpos.numpy(), None if gquat is None else gquat.numpy()
        problem = OpenLoop.for_config(t, cfg, start, gpos, gquat, horizon=horizon)
        if start_raw is not None:
            saved = torch.as_tensor(np.asarray(start_raw), dtype=t.dtype)
            if (saved.ndim != 3 or saved.shape[0] != len(seeds) or saved.shape[1] < horizon
                    or saved.shape[2] != problem.n_out):
                raise ValueError(f"the first plans have shape {tuple(saved.shape)}; these seeds "
                                 f"and config need ({len(seeds)}, >= {horizon}, "
                                 f"{problem.n_out})")
            raw = saved[:, :horizon].clone()
        else:
            with torch.no_grad():
                raw = problem.repeat(tr.net(encode(t, start, gpos, gquat)[0]))
            raw = problem.optimise(raw, solver, first_iterations, learning_rate=learning_rate,
                                   damping=cfg.damping, cg_iterations=cg_iterations,
                                   consistency=geometric_ramp(cfg.consistency_start,
                                                              first_iterations, ramp))

        def to_goal(b, pos, quat):
            return {"goal_pos": float(np.linalg.norm(pos - gp[b])),
                    "goal_rot": None if gq is None else _quat_angle(quat, gq[b])}

        n = len(seeds)
        quat0 = [env.unwrapped.data.qpos[a + 3:a + 7].copy() for env in envs]
        out = {s: {"start": to_goal(b, envs[b].unwrapped.data.qpos[a:a + 3].copy(), quat0[b]),
                   "success": [], "trace": [], "segments": []} for b, s in enumerate(seeds)}
        done = [False] * n
        losses, terms, t0, k, replans = [], [], time.perf_counter(), 0, 0
        while k < steps and not all(done):
            if replans:
                start, _, _ = observe()
                problem = OpenLoop.for_config(t, cfg, start, gpos, gquat, horizon=horizon)
                raw = problem.optimise(
                    shifted(raw, every), solver, iterations, learning_rate=learning_rate,
                    damping=cfg.damping, cg_iterations=cg_iterations,
                    consistency=(geometric_ramp(cfg.consistency_start, iterations, replan_ramp)
                                 if replan_ramp > 0 else None))
            ev = problem.evaluate(raw)
            losses.append(ev.loss)
            terms.append({name: float(v) for name, v in ev.terms.items()})
            plan = problem.plan(raw)
            run = min(every, steps - k)
            for b, (env, p, mon) in enumerate(zip(envs, policies, monitors, strict=True)):
                if done[b]:
                    continue
                base = env.unwrapped
                before = base.data.qpos[a + 3:a + 7].copy()
                p._plan = [(nxt.qdot[b:b + 1].to(torch.float64), _slice(c, b))
                           for _, c, nxt in plan[:run]]
                r, ran, moments, per_step = out[seeds[b]], 0, [], []
                for st, c, nxt in plan[:run]:
                    was = base.data.qpos[a + 3:a + 7].copy()
                    action = p.act(None)  # the policy's commanded joints follow the plan
                    if deliver == "forces":
                        apply_links_wrench(base, t, _slice(c, b))
                        applied = float(base.data.xfrc_applied[body, 5])
                        _, _, terminated, truncated, _ = env.step(holds[b])
                        base.data.xfrc_applied[body] = 0.0
                        hand = mujoco_moments(base, t, groups[b], n_links)[1]
                        mujoco_m = (applied, hand)
                    else:
                        _, _, terminated, truncated, _ = env.step(action)
                        mujoco_m = mujoco_moments(base, t, groups[b], n_links)
                    ran += 1
                    moments.append((plan_moment(t, st, c, b), *mujoco_m))
                    per_step.append(step_record(t, st, c, nxt, b, was,
                                                base.data.qpos[a + 3:a + 7], moments[-1]))
                    mon.check()
                    r["success"].append(bool(base.task.evaluate(base).success))
                    r["trace"].append(to_goal(b, base.data.qpos[a:a + 3].copy(),
                                              base.data.qpos[a + 3:a + 7].copy()))
                    if terminated or truncated:
                        done[b] = True
                        break
                # the plan's turn over the steps that ran (fewer where the episode ended)
                predicted = yaw_turn(plan[0][0].quat[b].numpy(), plan[ran - 1][2].quat[b].numpy())
                mean = np.mean(moments, 0)
                r["segments"].append({"predicted": predicted,
                                      "realised": yaw_turn(before, base.data.qpos[a + 3:a + 7]),
                                      # mean moments about the vertical on the object (N m):
                                      # the plan's links, MuJoCo's links, the rest of MuJoCo's
                                      # hand
                                      "moment": {"plan": float(mean[0]), "links": float(mean[1]),
                                                 "hand": float(mean[2])},
                                      "steps": per_step})
            k += run
            replans += 1
            if progress is not None:
                progress(replans, k, losses[-1])
        spent = time.perf_counter() - t0
        for b, s in enumerate(seeds):
            r, d = out[s], envs[b].unwrapped.data
            v = monitors[b].violation
            r.update({"end": r["trace"][-1], "safe": v is None,
                      "unsafe_reason": None if v is None else v.rule,
                      "turn": yaw_turn(quat0[b], d.qpos[a + 3:a + 7]),
                      "success": {"end": r["success"][-1], "once": any(r["success"])}})
    finally:
        for env in envs:
            env.close()
    return {"seconds": spent, "replans": replans, "loss": losses, "terms": terms, "seeds": out}


def summary(res: dict) -> dict:
    """Success rates, the safe share, the median distances to the goal and the ratio of the
    turn MuJoCo made to the turn the plans predicted, over all seeds' segments."""
    rows = list(res["seeds"].values())

    def med(key, which):
        vals = [r[which][key] for r in rows if r[which][key] is not None]
        return float(np.median(vals)) if vals else None

    pred = np.array([g["predicted"] for r in rows for g in r["segments"]])
    real = np.array([g["realised"] for r in rows for g in r["segments"]])
    moving = np.abs(pred) > 0.02
    return {"seeds": len(rows), "segments": len(pred),
            "success_end": float(np.mean([r["success"]["end"] for r in rows])),
            "success_once": float(np.mean([r["success"]["once"] for r in rows])),
            "safe": float(np.mean([r["safe"] for r in rows])),
            "median_start_goal_rot": med("goal_rot", "start"),
            "median_end_goal_rot": med("goal_rot", "end"),
            "median_end_goal_pos": med("goal_pos", "end"),
            # over the segments whose plan turned the object by more than 0.02 rad
            "turning_segments": int(moving.sum()),
            "realised_over_predicted": (float(real[moving].sum() / pred[moving].sum())
                                        if moving.any() else None),
            "same_sign_share": (float(np.mean(np.sign(real[moving]) == np.sign(pred[moving])))
                                if moving.any() else None),
            # over all segments: does MuJoCo turn more where the plan says it will?
            "correlation": (float(np.corrcoef(pred, real)[0, 1])
                            if len(pred) > 1 and pred.std() > 0 and real.std() > 0 else None)}


def main(argv=None) -> int:
    from leaderboards.plan_clearance import add_seed_arguments, frozen_seeds
    from leaderboards.plan_search import _rot, load_plans

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CubeTwoFinger-v1")
    add_seed_arguments(p, "the first 8 frozen seeds")
    p.add_argument("--steps", type=int, default=100, help="control steps per episode")
    p.add_argument("--horizon", type=int, default=20, help="steps per plan")
    p.add_argument("--every", type=int, default=4, help="steps executed between replans")
    p.add_argument("--iterations", type=int, default=30, help="optimiser steps per replan")
    p.add_argument("--first-iterations", type=int, default=400,
                   help="optimiser steps of the first plan (without --load-plans)")
    p.add_argument("--load-plans", default=None, metavar="FILE.npz",
                   help="first plans saved by plan_search --save-plans (same seeds and config)")
    p.add_argument("--learning-rate", type=float, default=1e-2, help="adam's step size")
    p.add_argument("--solver", default="adam", choices=["adam", "gn"])
    p.add_argument("--cg-iterations", type=int, default=30, help="gn's CG iterations")
    p.add_argument("--ramp", type=float, default=None,
                   help="the first search's consistency ramp (default: the config's)")
    p.add_argument("--replan-ramp", type=float, default=0.0,
                   help="each replan ramps the consistency weight to 1 over this fraction of "
                        "its iterations (default 0: full consistency)")
    p.add_argument("--deliver", default="fingers", choices=list(DELIVERIES),
                   help="fingers: MuJoCo's hand runs the plans; forces: the plans' link "
                        "forces applied to MuJoCo's object, the hand held out of the way")
    p.add_argument("--json", default=None, help="also write the per-seed results and summary")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="the contact_gn config (dexenvs train --trainer contact_gn --help)")
    a = p.parse_args(argv)
    import dexenvs  # noqa: F401
    from dexenvs.cli import resolve_env_id
    from trainers.api import parse_overrides
    from trainers.contact_gn.trainer import ContactGNTrainer

    try:
        a.seeds = frozen_seeds(a.seeds, a.frozen, 8)
        if a.ramp is not None and not 0 <= a.ramp <= 1:
            raise ValueError(f"--ramp must be in [0, 1], got {a.ramp}")
        env_id = resolve_env_id(a.env)
        overrides = parse_overrides(ContactGNTrainer, a.overrides)
        start_raw = None if a.load_plans is None else load_plans(a.load_plans, a.seeds)
        res = replan(env_id, a.seeds, overrides, steps=a.steps, horizon=a.horizon,
                     every=a.every, iterations=a.iterations,
                     first_iterations=a.first_iterations, learning_rate=a.learning_rate,
                     solver=a.solver, cg_iterations=a.cg_iterations, ramp=a.ramp,
                     replan_ramp=a.replan_ramp, start_raw=start_raw, deliver=a.deliver,
                     progress=lambda i, k, loss: print(f"  replan {i}: step {k}, loss {loss:.4g}",
                                                       file=sys.stderr))
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.env}: {res['replans']} replans of {a.horizon} steps every {a.every} steps, "
          f"{a.iterations} {a.solver} iterations each, in {res['seconds']:.0f} s")
    print("per seed: success at end / once, safe, distance to the goal at the start and the "
          "end, the turn about the vertical, and the turn the segments' plans predicted vs the "
          "turn MuJoCo made (summed)")
    for s, r in res["seeds"].items():
        pred = sum(g["predicted"] for g in r["segments"])
        real = sum(g["realised"] for g in r["segments"])
        print(f"  seed {s}: {int(r['success']['end'])}/{int(r['success']['once'])} "
              f"{'safe' if r['safe'] else 'unsafe (' + str(r['unsafe_reason']) + ')'}  start "
              f"{_rot(r['start']['goal_rot'])} end {100 * r['end']['goal_pos']:.1f} cm "
              f"{_rot(r['end']['goal_rot'])}  turn {r['turn']:+.2f} rad  predicted "
              f"{pred:+.2f} realised {real:+.2f} rad")
    s = summary(res)
    ratio, same, corr = s["realised_over_predicted"], s["same_sign_share"], s["correlation"]
    print(f"over {s['seeds']} seeds: success {100 * s['success_end']:.0f} % at end, "
          f"{100 * s['success_once']:.0f} % once, {100 * s['safe']:.0f} % safe; median distance "
          f"to the goal {_rot(s['median_start_goal_rot'])} -> {_rot(s['median_end_goal_rot'])}"
          f"; over {s['turning_segments']} turning segments MuJoCo turned "
          f"{'—' if ratio is None else f'{ratio:.2f}'} of the predicted turn, the same way in "
          f"{'—' if same is None else f'{100 * same:.0f} %'} of them; correlation of the "
          f"predicted and realised turns over all {s['segments']} segments "
          f"{'—' if corr is None else f'{corr:.2f}'}")
    if a.json:
        from dexenvs.io import write_json

        write_json(a.json, {"env": env_id, "overrides": a.overrides, "seeds": a.seeds,
                            "steps": a.steps, "horizon": a.horizon, "every": a.every,
                            "iterations": a.iterations, "solver": a.solver,
                            "replan_ramp": a.replan_ramp, "deliver": a.deliver,
                            "load_plans": a.load_plans, "result": {
                                **res, "seeds": {str(k): v for k, v in res["seeds"].items()}},
                            "summary": s})
    return 0 if all(math.isfinite(x) for x in res["loss"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
