"""Where a ``contact_gn`` policy's hand meets the object: in its template plan and in MuJoCo.

    python -m leaderboards.plan_clearance --policy DIR [--env CubeGrasp-v2] \\
        [--seeds 0 1 2 | --frozen N] [--steps 12] [--within 0.01] [--json OUT.json]

For each seed the script resets the env, binds the policy, and

* rolls the policy's template plan forward ``--steps`` steps from that state
  (:meth:`~trainers.contact_gn.trainer.ContactGNPolicy.template_rollout`), placing each
  planned joint configuration and object pose in a copy of MuJoCo's data;
* then runs the policy in MuJoCo for the same steps.

At every step it measures, with MuJoCo's own ``mj_geomDistance``, the signed distance of each
hand body's collision geoms to the object's (negative: overlap), and reports per body the
least distance over the steps, plan and MuJoCo side by side, for the bodies that came within
``--within`` of the object in either. A plan whose hand passes through the object (a body the
template's ``overlap`` residual does not cover, or covers too weakly) shows negative plan
distances; a plan MuJoCo does not follow shows MuJoCo's distances apart from the plan's."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _geoms(model, body_ids):
    return [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in body_ids
            and (model.geom_contype[g] or model.geom_conaffinity[g])]


def hand_bodies(m) -> set[int]:
    """The ids of the hand's bodies (named ``rh_...``)."""
    return {b for b in range(m.nbody) if m.body(b).name.startswith("rh_")}


def _hand_and_object(m, t) -> tuple[list[int], list[int]]:
    """The colliding geoms of the hand's bodies and of the template's object."""
    obj = m.body(t.object_body).id
    return _geoms(m, hand_bodies(m) - {obj}), _geoms(m, {obj})


def _distances(m, d, hand, obj_geoms, within: float) -> dict[str, float]:
    """The least signed distance of each hand body's geoms (``hand``) to the object's at the
    joint positions of ``d`` (beyond ``within``: ``within``)."""
    import mujoco

    mujoco.mj_kinematics(m, d)
    best: dict[str, float] = {}
    for g in hand:
        name = m.body(int(m.geom_bodyid[g])).name
        dist = min(mujoco.mj_geomDistance(m, d, g, o, within, None) for o in obj_geoms)
        best[name] = min(best.get(name, within), dist)
    return best


def planned_clearance(base, t, states, within: float = 0.01) -> dict[str, float]:
    """Per hand body (named ``rh_...``) the least signed distance (m; negative: overlap) of its
    collision geoms to the object's over the planned ``states`` (full qpos, object position,
    object quaternion, ...; :func:`~leaderboards.plan_fidelity.planned_state`), by MuJoCo's
    ``mj_geomDistance`` on a scratch copy of ``base``'s data; bodies never within ``within``
    of the object are left out."""
    import mujoco

    m = base.model
    hand, obj_geoms = _hand_and_object(m, t)
    d = mujoco.MjData(m)
    d.qpos[:] = base.data.qpos
    a = t.object_qpos
    least: dict[str, float] = {}
    for qpos, pos, quat, *_ in states:
        d.qpos[:] = qpos
        d.qpos[a:a + 3] = pos
        d.qpos[a + 3:a + 7] = quat
        for body, dist in _distances(m, d, hand, obj_geoms, within).items():
            least[body] = min(least.get(body, within), dist)
    return {b: float(v) for b, v in sorted(least.items(), key=lambda kv: kv[1]) if v < within}


def load_plan_policy(policy_dir: str):
    """The saved ``contact_gn`` policy at ``policy_dir`` (one with a template plan)."""
    import trainers

    policy = trainers.load_policy(policy_dir)
    if getattr(policy, "template_rollout", None) is None:
        raise ValueError(f"{policy_dir} is not a contact_gn policy (it has no template plan)")
    return policy


def add_seed_arguments(parser, default: str) -> None:
    """The studies' ``--seeds S ...`` (env reset seeds) and ``--frozen N`` (the first N of the
    harness's frozen evaluation seeds, from 1000000 on), one or the other; ``default`` says in
    the help what neither gives (:func:`frozen_seeds` reads them)."""
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--seeds", type=int, nargs="+", default=None,
                       help=f"env reset seeds (default: {default}); the harness's frozen "
                            "evaluation seeds are 1000000 on, see --frozen")
    which.add_argument("--frozen", type=int, default=None, metavar="N",
                       help="the first N of the harness's frozen evaluation seeds")


def frozen_seeds(seeds, frozen: int | None, default: list[int] | int) -> list[int]:
    """The seeds a study runs: ``seeds`` if given, else the first ``frozen`` of the harness's
    frozen evaluation seeds, else ``default`` (a list of seeds, or a count of frozen ones).
    ``frozen`` out of range is a ValueError."""
    from dexenvs.harness import EVAL_SEEDS

    if seeds is not None:
        return [int(s) for s in seeds]
    if frozen is None:
        if not isinstance(default, int):
            return [int(s) for s in default]
        frozen = default
    if not 1 <= frozen <= len(EVAL_SEEDS):
        raise ValueError(f"--frozen must be 1..{len(EVAL_SEEDS)}, got {frozen}")
    return [int(s) for s in EVAL_SEEDS[:frozen]]


def reset_bound(env, policy, seed: int, env_id: str):
    """Reset ``env`` with ``seed``, bind and reset ``policy`` to it, and return its template;
    a hinged object is refused (its plan's pose cannot be written into MuJoCo's data)."""
    env.reset(seed=int(seed))
    policy.bind(env.unwrapped)
    policy.reset()
    t = policy.template
    if t.hinge:
        raise ValueError(f"{env_id}'s object turns on a hinge; the plan's object pose cannot be "
                         "set in MuJoCo's data (a free object only: the cube tasks)")
    return t


def measure(policy_dir: str, env_id: str = "CubeGrasp-v2", seeds=(0,), steps: int = 12,
            within: float = 0.01) -> dict:
    """``{seed: {body: {"plan": [d per step], "mujoco": [d per step]}}}`` (metres; ``None``
    beyond ``within``) for the hand bodies within ``within`` of the object in either."""
    import gymnasium as gym
    import mujoco

    import dexenvs  # noqa: F401

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not within > 0:
        raise ValueError(f"within must be > 0 (m), got {within}")
    policy = load_plan_policy(policy_dir)
    env = gym.make(env_id if env_id.startswith("dexenvs/") else f"dexenvs/{env_id}")
    out: dict = {}
    try:
        base = env.unwrapped
        m = base.model
        for seed in seeds:
            t = reset_bound(env, policy, seed, env_id)
            hand, obj_geoms = _hand_and_object(m, t)

            plan_data = mujoco.MjData(m)
            plan_data.qpos[:] = base.data.qpos
            a = t.object_qpos
            plan = []
            state, gp, gq = policy._rollout_start("imagine", steps)
            for _, _, _, nxt in policy.template_rollout(state, gp, gq, steps):
                plan_data.qpos[:] = t.full_qpos(nxt.q)[0].numpy()
                plan_data.qpos[a:a + 3] = nxt.pos[0].numpy()
                plan_data.qpos[a + 3:a + 7] = nxt.quat[0].numpy()
                plan.append(_distances(m, plan_data, hand, obj_geoms, within))
            real, scratch = [], mujoco.MjData(m)
            for _ in range(steps):
                env.step(policy.act(None))
                scratch.qpos[:] = base.data.qpos  # the env's own data stays as the step left it
                real.append(_distances(m, scratch, hand, obj_geoms, within))
            rows = plan + real
            bodies = sorted({b for row in rows for b, v in row.items() if v < within},
                            key=lambda b: min(r.get(b, within) for r in rows))

            def col(rows, b):
                return [None if r.get(b, within) >= within else float(r[b]) for r in rows]

            out[int(seed)] = {b: {"plan": col(plan, b), "mujoco": col(real, b)} for b in bodies}
    finally:
        env.close()
    return out


def _least(values):
    vals = [v for v in values if v is not None]
    return (min(vals), int(np.argmin([np.inf if v is None else v for v in values])) + 1) \
        if vals else (None, None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="a saved contact_gn policy folder")
    p.add_argument("--env", default="CubeGrasp-v2")
    add_seed_arguments(p, "0")
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--within", type=float, default=0.01, help="m; bodies farther are left out")
    p.add_argument("--json", default=None, help="also write the per-step distances here")
    a = p.parse_args(argv)
    try:
        a.seeds = frozen_seeds(a.seeds, a.frozen, [0])
        res = measure(a.policy, a.env, a.seeds, a.steps, a.within)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.env}: least signed distance (mm; negative: overlap) of each hand body to the "
          f"object over {a.steps} steps, and its step: plan | MuJoCo")
    for seed, bodies in res.items():
        print(f"seed {seed}:")
        for body, r in bodies.items():
            cells = []
            for side in ("plan", "mujoco"):
                d, k = _least(r[side])
                cells.append("    —      " if d is None else f"{1000 * d:6.1f} @{k:<3d}")
            print(f"  {body:16s} {cells[0]} | {cells[1]}")
    if a.json:
        from dexenvs.io import write_json

        write_json(a.json, {str(k): v for k, v in res.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
