"""Does a ``contact_gn`` policy's template plan come true in MuJoCo? Success in the plan, open
loop and closed loop from the same starts, and who does the work on the object in the plan.

    python -m leaderboards.plan_fidelity --policy DIR [--env CubeTwoFinger-v1] \\
        [--frozen 20 | --seeds 0 1 2] [--steps N] [--json OUT.json]

For each seed the script resets the env and binds the policy, then

* **plan**: rolls the network forward ``--steps`` steps in its own template from that state
  (:meth:`~trainers.contact_gn.trainer.ContactGNPolicy.template_rollout`) and scores each
  planned state with the task's own success rule (the planned joints and object pose placed
  in MuJoCo's data, ``task.evaluate``);
* **open loop**: resets with the same seed and executes that plan in MuJoCo without feedback
  (:meth:`~trainers.contact_gn.trainer.ContactGNPolicy.follow_plan`);
* **closed loop**: resets once more and runs the policy as the harness does.

It reports the success rate at the end and at any step of each, how far MuJoCo's object
(open loop) ends from the planned one: position (cm) and rotation (rad), and the object's
peak angular speed in the plan and in the open loop (a one-step kick of the template's light
cube shows as tens of rad/s in the plan only), and the object's signed turn about the vertical
in each. A plan that succeeds
where the open loop does not is a template MuJoCo cannot follow; an open loop that succeeds
where the closed loop does not is feedback that goes wrong.

**Work on the object in the plan.** Each proposed pair's force ``f`` at its object point
``r`` (from the centre of mass) does work ``f . (v + w x r) dt`` over a step, with ``v`` and
``w`` the mean of the object's velocity and angular velocity before and after the step; a
proposed moment ``tau`` does ``tau . w dt``. With gravity's, these add up to the change of the
object's kinetic energy over the template's step (for a cube, whose inertia is the same about
every axis, exactly). A static table is passive: its support does no work on an object at
rest and its friction only takes energy out. The ``table_positive`` share is the table pairs'
positive work over all pairs' positive work in the plan, reported with the median positive
work of the links and of the table per seed (a share says little where the links do next to
nothing). A large share with the links doing little means the plan's table drives the object
(the cheat of CubeTwoFinger's turning table pair, trainers/contact_gn/STUDY.md): the fingers
would have to do what the table did, or MuJoCo's object does not move. Free objects only (the
cube tasks): a hinged object's pose is not set in MuJoCo."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _quat_angle(a: np.ndarray, b: np.ndarray) -> float:
    """The rotation angle (rad) between unit quaternions ``a`` and ``b``."""
    return float(2.0 * np.arccos(np.clip(abs(float(np.dot(a, b))), 0.0, 1.0)))


def yaw_turn(start: np.ndarray, end: np.ndarray) -> float:
    """The signed turn (rad, in (-pi, pi]) about the world vertical from unit quaternion
    ``start`` to ``end`` (w, x, y, z): the difference of their headings."""

    def heading(q):
        w, x, y, z = (float(v) for v in q)
        return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    d = heading(end) - heading(start)
    return float(d - 2.0 * np.pi * np.round(d / (2.0 * np.pi)))


def _plan(policy, steps: int):
    """The template plan from the bound env's state: ``(states, work, n_links)``, per step
    the next state's (full qpos, object position, object quaternion, object angular speed
    rad/s), each pair's work on the
    object over the step (steps, K; J), and the number of link pairs (the table pairs follow
    them). A proposed moment's work is counted with its pair: the table's torsion and tipping
    moment with the first table pair, each link's torsion with its link."""
    t = policy.template
    state, gp, gq = policy._rollout_start("imagine", steps)
    states, work = [], []
    for st, _, c, nxt in policy.template_rollout(state, gp, gq, steps):
        work.append(step_work(t, st, c, nxt)[0])
        states.append(planned_state(t, nxt))
    return states, np.array(work), len(t.link_names)


def planned_state(t, nxt, b: int = 0) -> tuple:
    """Rollout ``b`` of the template state ``nxt`` as :func:`_score_plan` takes it: (full
    qpos, object position, object quaternion, object angular speed rad/s)."""
    return (t.full_qpos(nxt.q)[b].numpy().copy(), nxt.pos[b].numpy().copy(),
            nxt.quat[b].numpy().copy(), float(nxt.omega[b].norm()))


def step_work(t, st, c, nxt) -> np.ndarray:
    """Each pair's work (J) on the object over the template's step from ``st`` to ``nxt``
    under the contacts ``c``, per rollout (B, K): the module's doc says how it is counted."""
    import torch

    from trainers.contact_gn.template import quat_to_mat

    n_links = len(t.link_names)
    with torch.no_grad():
        r = torch.einsum("bij,bkj->bki", quat_to_mat(st.quat), c.obj_points)  # (B, K, 3)
        v, w = 0.5 * (st.vel + nxt.vel), 0.5 * (st.omega + nxt.omega)
        point_vel = v.unsqueeze(1) + torch.linalg.cross(w.unsqueeze(1).expand_as(r), r, dim=-1)
        per_pair = (c.forces * point_vel).sum(-1) * t.dt  # (B, K)
        table = c.table_torque()
        if table is not None and per_pair.shape[1] > n_links:
            per_pair[:, n_links] += (table * w).sum(-1) * t.dt
        if c.link_torsion is not None:
            per_pair[:, :n_links] += (c.link_torsion.unsqueeze(-1) * c.link_axes
                                      * w.unsqueeze(1)).sum(-1) * t.dt
    return per_pair.numpy().copy()


def _score_plan(base, t, states) -> list[bool]:
    """The task's success at each planned state, the planned joints and object pose written
    into MuJoCo's data (velocities zero) and put back afterwards."""
    import mujoco

    m, d = base.model, base.data
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    saved = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, saved, spec)
    a = t.object_qpos
    out = []
    try:
        for qpos, pos, quat, *_ in states:
            d.qpos[:] = qpos
            d.qpos[a:a + 3] = pos
            d.qpos[a + 3:a + 7] = quat
            d.qvel[:] = 0.0
            mujoco.mj_forward(m, d)
            out.append(bool(base.task.evaluate(base).success))
    finally:
        mujoco.mj_setState(m, d, saved, spec)
        mujoco.mj_forward(m, d)
    return out


def _run(env, policy, steps: int, plan: bool):
    """MuJoCo from the bound env's state: ``steps`` steps of the policy (``plan``: its template
    plan, open loop). Returns the success at each step, the object's last (pos, quat) and its
    peak angular speed (rad/s)."""
    if plan:
        policy.follow_plan(steps)
    success, poses, _, peak = run_steps(env, policy, steps)
    return success, poses[-1], peak


def run_steps(env, policy, steps: int, pair_forces: list | None = None):
    """``steps`` steps of ``policy`` in ``env`` (a plan loaded into it runs open loop): the
    task's success at each step, the object's (pos, quat) and the full qpos after each, and
    the object's peak angular speed (rad/s). Stops early where the episode ends. With
    ``pair_forces`` (a list), each step appends MuJoCo's force magnitudes on the object (N)
    from each of :func:`hand_groups`' groups: the policy's pairs, then the rest of the hand."""
    base = env.unwrapped
    t = policy.template
    a, d = t.object_qpos, t.object_dof
    if pair_forces is not None:
        from trainers.contact_gn.agreement import mujoco_pair_forces
        groups = hand_groups(policy, base.model)
    success, poses, joints, peak = [], [], [], 0.0
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(policy.act(None))
        success.append(bool(base.task.evaluate(base).success))
        poses.append((base.data.qpos[a:a + 3].copy(), base.data.qpos[a + 3:a + 7].copy()))
        joints.append(base.data.qpos.copy())
        peak = max(peak, float(np.linalg.norm(base.data.qvel[d + 3:d + 6])))
        if pair_forces is not None:
            f = mujoco_pair_forces(base.model, base.data, t.object_geoms, groups)
            pair_forces.append([float(x) for x in np.linalg.norm(f, axis=-1)])
        if terminated or truncated:
            break
    return success, poses, joints, peak


def hand_groups(policy, model) -> list[list[int]]:
    """The body groups of :func:`trainers.contact_gn.agreement.pair_groups` (each contact
    link, the table) and one more: every other body of the hand (named ``rh_...``), which
    proposes no force in the template."""
    from leaderboards.plan_clearance import hand_bodies
    from trainers.contact_gn.agreement import pair_groups

    groups, _ = pair_groups(policy, model)
    taken = {b for g in groups for b in g}
    return groups + [sorted(hand_bodies(model) - taken)]


def measure(policy_dir: str, env_id: str = "CubeTwoFinger-v1", seeds=(0,),
            steps: int | None = None) -> dict:
    """Per seed: ``plan`` / ``open`` / ``closed`` success at the end and at any step, the
    open loop's final object offset from the plan (``pos_error`` m, ``rot_error`` rad), the
    object's signed turn about the vertical from its start to the end of the plan and of the
    open loop (``turn``, rad: a plan and an open loop that turn opposite ways show here), and
    the plan's work per pair (``work``, J, pairs in the template's order, the table pairs last).
    ``steps`` defaults to the env's episode length."""
    import gymnasium as gym

    import dexenvs  # noqa: F401
    from leaderboards.plan_clearance import load_plan_policy, reset_bound

    policy = load_plan_policy(policy_dir)
    env = gym.make(env_id if env_id.startswith("dexenvs/") else f"dexenvs/{env_id}")
    try:
        if steps is None:
            steps = int(env.spec.max_episode_steps)
        if isinstance(steps, bool) or steps < 1:
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        base = env.unwrapped
        out: dict = {}
        for seed in seeds:
            t = reset_bound(env, policy, seed, env_id)
            a = t.object_qpos
            start = base.data.qpos[a + 3:a + 7].copy()
            states, work, n_links = _plan(policy, steps)
            plan_ok = _score_plan(base, t, states)
            runs = {}
            for name, open_loop in (("open", True), ("closed", False)):
                reset_bound(env, policy, seed, env_id)
                runs[name] = _run(env, policy, steps, open_loop)
            open_ok, (pos, quat), open_peak = runs["open"]
            _, plan_pos, plan_quat, _ = states[len(open_ok) - 1]
            out[int(seed)] = {
                "plan": {"end": plan_ok[-1], "once": any(plan_ok)},
                "open": {"end": open_ok[-1], "once": any(open_ok)},
                "closed": {"end": runs["closed"][0][-1], "once": any(runs["closed"][0])},
                "pos_error": float(np.linalg.norm(pos - plan_pos)),
                "rot_error": _quat_angle(quat, plan_quat),
                "peak_spin": {"plan": max(st[3] for st in states), "open": open_peak},
                "turn": {"plan": yaw_turn(start, plan_quat), "open": yaw_turn(start, quat)},
                "work": work.sum(0).tolist(),
                "positive_work": np.maximum(work, 0.0).sum(0).tolist(),
                "n_links": n_links,
            }
    finally:
        env.close()
    return out


def summary(res: dict) -> dict:
    """Success rates (fractions) of plan, open and closed loop at the end and once, the median
    open-loop offsets from the plan, the median and largest peak angular speed of the object in
    the plan and in the open loop (rad/s), the table's share of the plan's positive work (pooled
    over the seeds; None where no pair did positive work), and the median positive work per
    seed of the links and of the table (J)."""
    n = len(res)
    out = {f"{k}_{w}": sum(r[k][w] for r in res.values()) / n
           for k in ("plan", "open", "closed") for w in ("end", "once")}
    out["median_pos_error"] = float(np.median([r["pos_error"] for r in res.values()]))
    out["median_rot_error"] = float(np.median([r["rot_error"] for r in res.values()]))
    # seeds where plan and open loop both turn (more than 0.1 rad) and turn opposite ways
    out["opposite_turns"] = sum(abs(r["turn"]["plan"]) > 0.1 and abs(r["turn"]["open"]) > 0.1
                                and r["turn"]["plan"] * r["turn"]["open"] < 0
                                for r in res.values())
    for side in ("plan", "open"):  # the object's fastest turn: a one-step kick shows here
        peaks = [r["peak_spin"][side] for r in res.values()]
        out[f"median_peak_spin_{side}"] = float(np.median(peaks))
        out[f"max_peak_spin_{side}"] = float(np.max(peaks))
    pos = np.array([r["positive_work"] for r in res.values()])
    n_links = next(iter(res.values()))["n_links"]
    total = pos.sum()
    out["table_positive"] = float(pos[:, n_links:].sum() / total) if total > 0 else None
    # per seed, in J: a share alone says little where the links do next to nothing
    out["median_link_positive"] = float(np.median(pos[:, :n_links].sum(1)))
    out["median_table_positive"] = float(np.median(pos[:, n_links:].sum(1)))
    out["seeds"] = n
    return out


def main(argv=None) -> int:
    from leaderboards.plan_clearance import add_seed_arguments, frozen_seeds

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="a saved contact_gn policy folder")
    p.add_argument("--env", default="CubeTwoFinger-v1")
    add_seed_arguments(p, "the first 20 frozen seeds")
    p.add_argument("--steps", type=int, default=None,
                   help="plan and run this many steps (default: the env's episode length)")
    p.add_argument("--json", default=None, help="also write the per-seed results and summary")
    a = p.parse_args(argv)

    try:
        a.seeds = frozen_seeds(a.seeds, a.frozen, 20)
        res = measure(a.policy, a.env, a.seeds, a.steps)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.env}: success at end / once (plan = the template's own rollout; open = that "
          "plan executed in MuJoCo; closed = the policy in MuJoCo), the open loop's final "
          "offset from the plan, and the plan's work on the object (mJ; links, then table)")
    for seed, r in res.items():
        cells = " ".join(f"{k} {int(r[k]['end'])}/{int(r[k]['once'])}"
                         for k in ("plan", "open", "closed"))
        work = " ".join(f"{1000 * w:+.2f}" for w in r["work"])
        print(f"  seed {seed}: {cells}  offset {100 * r['pos_error']:.1f} cm "
              f"{r['rot_error']:.2f} rad  peak spin {r['peak_spin']['plan']:.1f} | "
              f"{r['peak_spin']['open']:.1f} rad/s  turn {r['turn']['plan']:+.2f} | "
              f"{r['turn']['open']:+.2f} rad  work {work}")
    s = summary(res)
    share = "—" if s["table_positive"] is None else f"{100 * s['table_positive']:.0f} %"
    print(f"over {s['seeds']} seeds: plan {100 * s['plan_end']:.0f} % / "
          f"{100 * s['plan_once']:.0f} %, open loop {100 * s['open_end']:.0f} % / "
          f"{100 * s['open_once']:.0f} %, closed loop {100 * s['closed_end']:.0f} % / "
          f"{100 * s['closed_once']:.0f} %; median offset {100 * s['median_pos_error']:.1f} cm "
          f"{s['median_rot_error']:.2f} rad; the cube's peak spin, median (largest): plan "
          f"{s['median_peak_spin_plan']:.1f} ({s['max_peak_spin_plan']:.1f}) rad/s, open "
          f"loop {s['median_peak_spin_open']:.1f} ({s['max_peak_spin_open']:.1f}) rad/s; "
          f"plan and open loop turn opposite ways on {s['opposite_turns']} seeds; "
          f"the plan's positive work on the object, median "
          f"per seed: links {1000 * s['median_link_positive']:.3f} mJ, table "
          f"{1000 * s['median_table_positive']:.3f} mJ (the table's share {share})")
    if a.json:
        from dexenvs.io import write_json

        write_json(a.json, {"seeds": {str(k): v for k, v in res.items()}, "summary": s})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
