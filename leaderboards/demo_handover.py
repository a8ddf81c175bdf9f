"""Hand an expert's episode over to a policy part-way, in MuJoCo: can the policy finish (or
hold) what the expert started?

    python -m leaderboards.demo_handover --env CubeGrasp-v2 --policy runs/x/policy \\
        [--fractions 0.25 0.5 0.75] [--dataset expert] [--split heldout] [--episodes 20]

For each demonstration (:mod:`dexenvs.demos`; make them with ``dexenvs demos generate``) and
each fraction ``f``, the env is reset to the episode's seed, the expert's recorded actions are
replayed for the first ``f`` of the episode, and the policy acts for the rest (``reset`` and,
if it reads the simulator, ``bind`` at the hand-over). The figure is success at the episode's
end, beside the same hand-over to *freezing* the expert's last joint targets: where freezing
already succeeds (the object already at its goal and held), a policy that fails has let go of
a grasp it was given. So the study separates reaching the object from holding and moving it,
which the harness's score from reset does not.

Freezing already holds a grasp it is handed, so a policy that barely moves scores as well as
freezing without holding anything itself. Beside each policy the script therefore prints its
*drift*: the mean absolute difference between its actions and the frozen ones (normalised
action units, averaged over the steps after the hand-over; the median over demonstrations).

``--imagine`` also compares, for a policy that can roll itself out in its own model (the
contact-proposal policies' ``imagine``), where it expects the object to go with where MuJoCo
takes it: from the same hand-over state, the object's height change to the episode's end in
the policy's template and in MuJoCo, the farthest it got from where it was handed over on the
way, and the distance between the two end positions (medians over demonstrations; an end
height near the start's can hide a cube thrown about on the way). A policy whose template
holds what MuJoCo drops, or the other way round, has learned something about its template and
not about the task.

``--open-loop`` adds, for each contact-proposal policy, the hand-over to its own template plan
from the hand-over state executed without feedback (``ContactGNPolicy.follow_plan``): where the
plan holds and the closed loop does not, the policy's reactions to MuJoCo's states are what
fails, not the grip it planned.

``--agreement`` compares, for a contact-proposal policy, the force it proposes for each pair
at each step after the hand-over with MuJoCo's contact force on the object from that pair's
body (:mod:`trainers.contact_gn.agreement`): mean magnitudes, the share of steps where both
agree on whether the pair touches, and the mean cosine where both push.

Replay is exact (the demos module's contract), and the hand-over state is checked against the
recorded object pose. The env is made with the dataset's env kwargs; the policy must have been
trained on the same env id.
"""

from __future__ import annotations

import argparse
import sys


def handover(env_id: str, policy, fractions, demos, *, freeze: bool = False,
             drift: dict | None = None, imagined: dict | None = None,
             forces: dict | None = None, open_loop: bool = False) -> dict:
    """Success at end per fraction (``{f: [bool, ...]}``) of ``policy`` (or of freezing the
    expert's last action when ``freeze``) taking over each demo at ``f`` of its length.
    ``drift`` (a dict) receives ``{f: [float, ...]}``: per demo, the mean over the steps after
    the hand-over of ``mean |action - frozen action|``. ``imagined`` (a dict; the policy must
    have ``imagine(steps)``) receives ``{f: [(template_path, mujoco_path), ...]}``: per demo,
    the object's centre of mass from the hand-over to the episode's end (arrays (n + 1, 3),
    world, metres; row 0 the hand-over state) as the policy's own model predicts it and as
    MuJoCo has it. ``forces`` (a dict; a contact-proposal policy) receives ``{f: (names,
    proposed (steps, K, 3), mujoco (steps, K, 3))}``: per pair, the force the policy proposed
    at each step after the hand-over and MuJoCo's contact force on the object after it
    (:func:`trainers.contact_gn.agreement.agreement_stats` summarises them). ``open_loop``:
    the policy (one with ``follow_plan(steps)``) plans the rest of the episode in its own
    model at the hand-over, and that plan is executed without feedback."""
    import gymnasium as gym
    import numpy as np

    import dexenvs  # noqa: F401
    from dexenvs import demos as demo_io

    if imagined is not None and (freeze or not callable(getattr(policy, "imagine", None))):
        raise ValueError("imagined needs a policy with imagine(steps) (a contact-proposal "
                         "policy), not freezing")
    if open_loop and (freeze or not callable(getattr(policy, "follow_plan", None))):
        raise ValueError("open_loop needs a policy with follow_plan(steps) (a "
                         "contact-proposal policy), not freezing")
    if forces is not None:
        if freeze or not hasattr(policy, "last_forces"):
            raise ValueError("forces needs a policy that proposes contact forces (a "
                             "contact-proposal policy), not freezing")
        from trainers.contact_gn.agreement import (
            mujoco_pair_forces,
            pair_groups,
            proposed_pairs,
        )
    out: dict[float, list[bool]] = {float(f): [] for f in fractions}
    kwargs = demos[0].env_kwargs if demos else {}
    env = gym.make(env_id, action_mode="joint_pos", **kwargs)
    try:
        base = env.unwrapped
        for d in demos:
            if d.env_kwargs != kwargs:
                raise ValueError(f"demonstrations with different env kwargs in one dataset: "
                                 f"{d.env_kwargs} and {kwargs}")
            for f, results in out.items():
                k = int(round(f * len(d)))
                if not 1 <= k < len(d):
                    raise ValueError(f"fraction {f} hands over at step {k} of a {len(d)}-step "
                                     "demonstration: need a step inside it, 0 < f < 1")
                *_, (_, obs) = demo_io.replay(env, d, k)  # the state at the hand-over
                last = d.actions[k - 1]
                if not freeze:
                    bind = getattr(policy, "bind", None)
                    policy.reset(seed=d.seed)
                    if callable(bind):
                        bind(base)
                    if open_loop:
                        policy.follow_plan(len(d) - k)
                if imagined is not None:
                    body = base.model.body(base.task.object_bodies[0]).id
                    path = [base.data.xipos[body].copy()]
                    expect = policy.imagine(len(d) - k)["pos"]
                if forces is not None:
                    groups, names = pair_groups(policy, base.model)
                    _, prop, sim = forces.setdefault(f, (names, [], []))
                info: dict = {}
                moved = []
                for _ in range(len(d) - k):
                    a = last if freeze else policy.act(obs)
                    moved.append(float(np.abs(np.asarray(a, dtype=float) - last).mean()))
                    obs, _, terminated, truncated, info = env.step(a)
                    if imagined is not None:
                        path.append(base.data.xipos[body].copy())
                    if forces is not None:
                        prop.append(proposed_pairs(policy))
                        sim.append(mujoco_pair_forces(base.model, base.data,
                                                      policy.template.object_geoms, groups))
                    if terminated or truncated:
                        break
                results.append(bool(info.get("is_success", False)))
                if drift is not None:
                    drift.setdefault(f, []).append(float(np.mean(moved)) if moved else 0.0)
                if imagined is not None:
                    imagined.setdefault(f, []).append((expect, np.array(path)))
    finally:
        env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from dexenvs import demos as demo_io
    from dexenvs.cli import resolve_env_id
    from dexenvs.harness.evaluate import bootstrap_ci
    from trainers.api import load_policy

    p = argparse.ArgumentParser(prog="python -m leaderboards.demo_handover",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, help="env id, e.g. CubeGrasp-v2")
    p.add_argument("--policy", action="append", default=[],
                   help="policy folder (repeatable); freezing is always reported beside them")
    p.add_argument("--fractions", type=float, nargs="+", default=[0.25, 0.5, 0.75])
    p.add_argument("--dataset", default="expert", help="demonstration dataset name")
    p.add_argument("--split", default="heldout", choices=demo_io.SPLITS)
    p.add_argument("--episodes", type=int, default=None, help="first N demonstrations")
    p.add_argument("--imagine", action="store_true",
                   help="also compare each policy's own prediction of the object's motion "
                        "(its imagine()) with MuJoCo's")
    p.add_argument("--open-loop", action="store_true",
                   help="also run each contact-proposal policy's own template plan from the "
                        "hand-over open loop (follow_plan), beside its closed loop")
    p.add_argument("--agreement", action="store_true",
                   help="also compare each contact-proposal policy's proposed forces with "
                        "MuJoCo's contact forces, per pair, after the hand-over")
    args = p.parse_args(argv)
    env_id = resolve_env_id(args.env)
    ds = demo_io.load(env_id, episodes=args.episodes, split=args.split, name=args.dataset)
    if not ds:
        p.error(f"the {args.split} split of {args.dataset!r} has no demonstrations")
    runs = [("freeze", None)] + [(path, load_policy(path)) for path in args.policy]
    for path, pol in runs:
        if pol is not None and pol.env_id != env_id:
            p.error(f"{path} was trained on {pol.env_id}, not {env_id}")
        if args.imagine and pol is not None and not callable(getattr(pol, "imagine", None)):
            p.error(f"--imagine: {path} is a {type(pol).__name__}, which has no model of its "
                    "own to roll out (imagine())")
        if args.open_loop and pol is not None and not callable(getattr(pol, "follow_plan",
                                                                      None)):
            p.error(f"--open-loop: {path} is a {type(pol).__name__}, which has no plan of its "
                    "own (follow_plan())")
        if args.agreement and pol is not None and not hasattr(pol, "last_forces"):
            p.error(f"--agreement: {path} is a {type(pol).__name__}, which proposes no "
                    "contact forces")
    print(f"{env_id}: {len(ds)} demonstrations ({args.dataset}, {args.split} split), success "
          "at end after handing over at each fraction of the episode [95 % CI]")
    frozen: dict = {}
    runs = [(path, pol, False) for path, pol in runs]
    if args.open_loop:
        runs += [(f"{path} (open loop)", pol, True) for path, pol, _ in runs if pol is not None]
    for path, pol, open_loop in runs:
        moved: dict = {}
        seen: dict | None = {} if args.imagine and pol is not None else None
        pushed: dict | None = {} if args.agreement and pol is not None else None
        res = handover(env_id, pol, args.fractions, ds, freeze=pol is None, drift=moved,
                       imagined=seen, forces=pushed, open_loop=open_loop)
        frozen = frozen or res
        cells = []
        for f, ok in res.items():
            lo, hi = bootstrap_ci(ok)
            cell = f"{f:.2f}: {sum(ok)}/{len(ok)} [{100 * lo:.0f}-{100 * hi:.0f} %]"
            if pol is not None:  # paired with freezing, demonstration by demonstration
                gained = sum(a and not b for a, b in zip(ok, frozen[f], strict=True))
                lost = sum(b and not a for a, b in zip(ok, frozen[f], strict=True))
                cell += f" (+{gained}/-{lost}, drift {np.median(moved[f]):.3f})"
            cells.append(cell)
        print(f"  {path}: " + "  ".join(cells))
        for f, rows in (seen or {}).items():
            def cm(values):
                return 100 * float(np.median(values))

            dz = [cm([p[-1, 2] - p[0, 2] for p in paths]) for paths in zip(*rows, strict=True)]
            far = [cm([np.linalg.norm(p - p[0], axis=-1).max() for p in paths])
                   for paths in zip(*rows, strict=True)]
            gap = cm([np.linalg.norm(a[-1] - b[-1]) for a, b in rows])
            print(f"    {f:.2f}: object, medians: height change to the end: template "
                  f"{dz[0]:+.1f} cm, MuJoCo {dz[1]:+.1f} cm; farthest from the hand-over: "
                  f"template {far[0]:.1f} cm, MuJoCo {far[1]:.1f} cm; end distance "
                  f"template-MuJoCo {gap:.1f} cm")
        for f, (names, prop, sim) in (pushed or {}).items():
            from trainers.contact_gn.agreement import agreement_stats

            stats = agreement_stats(names, np.array(prop), np.array(sim))
            print(f"    {f:.2f}: forces per pair, mean |f| proposed / MuJoCo (N), steps in "
                  f"agreement on contact (both or neither above {stats['threshold']} N), "
                  "cosine where both are:")
            for name, st in stats["pairs"].items():
                cos = "—" if st["cosine"] is None else f"{st['cosine']:+.2f}"
                print(f"      {name}: {st['proposed_mean']:.2f} / {st['mujoco_mean']:.2f}, "
                      f"{100 * st['contact_agreement']:.0f} %, cosine {cos}")
    print("  (+gained/-lost: demonstrations the policy finishes and freezing does not, and the "
          "other way round; drift: median over demonstrations of the mean |action - frozen "
          "action| after the hand-over, in normalised action units)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
