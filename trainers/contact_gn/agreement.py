"""Agreement between the contact forces a trained contact-proposal policy proposes and the ones
MuJoCo produces when that policy acts in the real env.

Every env step the policy proposes one force on the object per contact pair (each contact link,
then the table). After the step, MuJoCo's contacts between the object's geom and the geoms of
each link (or the table) are summed into the force on the object (world frame,
``mj_contactForce`` turned out of the contact frame). Per pair the report gives the mean
proposed and simulated magnitudes, the mean magnitude of their difference, how often the two
agree on *whether* there is contact (both above or both below ``threshold`` newtons), and the
mean cosine between them on the steps where both are above it.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np


def mujoco_pair_forces(model: mujoco.MjModel, data: mujoco.MjData, object_geom,
                       partner_bodies: list[list[int]]) -> np.ndarray:
    """(K, 3) world forces on the object, ``object_geom`` (one geom id, or several for an
    object made of many geoms such as the wheel), from the geoms of each group of bodies."""
    return mujoco_pair_contacts(model, data, object_geom, partner_bodies)[0]


def mujoco_pair_contacts(model: mujoco.MjModel, data: mujoco.MjData, object_geoms,
                         partner_bodies: Sequence[Sequence[int]]
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MuJoCo's contacts between the object (its geom ids) and each group of partner bodies:
    ``(forces (K, 3), points (K, 3), touching (K,))``: the summed world force on the object,
    the contacts' world positions averaged with their normal forces as weights, and whether
    the group touches the object with a positive normal force at all (where not, the force
    is 0 and the point NaN)."""
    w = mujoco_pair_wrenches(model, data, object_geoms, partner_bodies, np.zeros(3))
    touching = w["normal"] > 1e-9
    points = np.where(touching[:, None], w["weighted"] / np.maximum(w["normal"], 1e-9)[:, None],
                      np.nan)
    return w["forces"], points, touching


def mujoco_pair_wrenches(model: mujoco.MjModel, data: mujoco.MjData, object_geoms,
                         partner_bodies: Sequence[Sequence[int]], centre) -> dict:
    """The sums, per group of partner bodies, of MuJoCo's contacts with the object (its geom
    ids) at ``data``'s state: ``forces`` (K, 3), the world force on the object; ``moments``
    (K, 3), their world moment on it about ``centre`` (each contact's force at its position,
    plus its torsional and rolling friction where its ``condim`` has them); ``normal`` (K,),
    the normal forces; ``weighted`` (K, 3), the contacts' positions times their normal
    forces (over ``normal``: the force-weighted contact point)."""
    geoms = {int(g) for g in np.atleast_1d(object_geoms)}
    owner = {int(b): k for k, bodies in enumerate(partner_bodies) for b in bodies}
    k = len(partner_bodies)
    centre = np.asarray(centre, dtype=float)
    out = {"forces": np.zeros((k, 3)), "moments": np.zeros((k, 3)), "normal": np.zeros(k),
           "weighted": np.zeros((k, 3))}
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if c.geom1 in geoms:
            other, sign = c.geom2, -1.0  # the force acts on geom2 along +normal
        elif c.geom2 in geoms:
            other, sign = c.geom1, 1.0
        else:
            continue
        pair = owner.get(int(model.geom_bodyid[other]))
        if pair is None:
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        frame = c.frame.reshape(3, 3).T
        force = sign * (frame @ f6[:3])
        out["forces"][pair] += force
        out["moments"][pair] += np.cross(c.pos - centre, force) + sign * (frame @ f6[3:])
        out["weighted"][pair] += f6[0] * c.pos
        out["normal"][pair] += f6[0]
    return out


def force_agreement(policy, env_id: str, seeds, threshold: float = 0.05,
                    max_steps: int | None = None) -> dict:
    """Roll ``policy`` (a :class:`~trainers.contact_gn.trainer.ContactGNPolicy` or its folder)
    out in ``env_id`` from ``seeds`` and compare its proposed forces with MuJoCo's, per pair.

    Returns ``{"pairs": {name: stats}, "steps": n, "threshold": threshold}``; ``stats`` holds
    ``proposed_mean``, ``mujoco_mean`` and ``difference_mean`` (N), ``contact_agreement``
    (fraction of steps) and ``cosine`` (mean over steps where both exceed the threshold, or
    None where there were none)."""
    import gymnasium as gym

    import dexenvs  # noqa: F401  (registers the ids)
    from trainers.api import load_policy

    if isinstance(policy, str) or hasattr(policy, "__fspath__"):
        policy = load_policy(policy)
    if not hasattr(policy, "last_forces"):
        raise TypeError(f"force_agreement needs a contact_gn policy, got {type(policy).__name__}")
    if not float(threshold) > 0:
        raise ValueError(f"threshold must be > 0 newtons, got {threshold!r}")
    kwargs = {**dict(policy.env_kwargs or {}), "action_mode": policy.action_mode}
    if max_steps is not None:
        kwargs["max_episode_steps"] = int(max_steps)
    env = gym.make(env_id, **kwargs)
    try:
        u = env.unwrapped
        policy.bind(u)
        groups, names = pair_groups(policy, u.model)
        proposed, simulated = [], []
        for seed in seeds:
            obs, _ = env.reset(seed=int(seed))
            policy.reset(int(seed))
            done = False
            while not done:
                obs, _, term, trunc, _ = env.step(policy.act(obs))
                done = term or trunc
                proposed.append(proposed_pairs(policy))
                simulated.append(mujoco_pair_forces(u.model, u.data,
                                                    policy.template.object_geoms, groups))
    finally:
        env.close()
    if not proposed:
        raise ValueError("seeds is empty")
    return agreement_stats(names, np.array(proposed), np.array(simulated), threshold)


def pair_groups(policy, model: mujoco.MjModel) -> tuple[list[list[int]], list[str]]:
    """The partner bodies of a bound contact_gn ``policy``'s pairs in ``model`` (one group per
    contact link, and the table's body where the template has a table) and their names."""
    groups = [[int(model.body(name).id)] for name in policy.links]
    names = list(policy.links)
    if policy.template.table_z is not None:
        groups.append([int(model.geom("table_top").bodyid[0])])
        names.append("table")
    return groups, names


def proposed_pairs(policy) -> np.ndarray:
    """The forces ``policy`` proposed at its last act, one row per :func:`pair_groups` group
    (the table pairs summed)."""
    forces = policy.last_forces
    n = len(policy.links)
    if len(forces) > n:
        forces = np.concatenate([forces[:n], forces[n:].sum(0, keepdims=True)])
    return forces.copy()


def agreement_stats(names, proposed: np.ndarray, simulated: np.ndarray,
                    threshold: float = 0.05) -> dict:
    """:func:`force_agreement`'s summary of ``proposed`` and ``simulated`` forces (steps, K,
    3) of the pairs ``names``."""
    if not float(threshold) > 0:
        raise ValueError(f"threshold must be > 0 newtons, got {threshold!r}")
    prop, sim = np.asarray(proposed), np.asarray(simulated)
    pn, sn = np.linalg.norm(prop, axis=-1), np.linalg.norm(sim, axis=-1)
    pairs = {}
    for k, name in enumerate(names):
        both = (pn[:, k] > threshold) & (sn[:, k] > threshold)
        cos = (prop[both, k] * sim[both, k]).sum(-1) / (pn[both, k] * sn[both, k])
        pairs[name] = {
            "proposed_mean": float(pn[:, k].mean()), "mujoco_mean": float(sn[:, k].mean()),
            "difference_mean": float(np.linalg.norm(prop[:, k] - sim[:, k], axis=-1).mean()),
            "contact_agreement": float(np.mean((pn[:, k] > threshold) == (sn[:, k] > threshold))),
            "cosine": float(cos.mean()) if both.any() else None}
    return {"pairs": pairs, "steps": len(prop), "threshold": float(threshold)}
