"""MuJoCo's soft friction under the table face: how fast a resting object creeps under a load
below its friction bound, measured on the env's own model, and the template's passive face
with that creep (``table_creep``, :func:`~trainers.contact_gn.trainer.face_support`).

MuJoCo's friction is a soft constraint: below the Coulomb bound it does not hold an object
still but lets it slide at a rate proportional to the load (its constraint's regularisation
over its damping), and faster as the load nears the bound. A rigid Coulomb face, as the
template has it without this option, turns nothing under a sub-bound push, so the only turns
it offers are pushes past the bound, which the fingers cannot give as briefly as a plan asks.

:func:`measure_creep` puts the object at rest on the table in its model pose (on a copy of
the model in which nothing else touches it), applies a constant moment about the vertical
(then a constant horizontal force) at its centre of mass, and records its spin (speed) after
``steps`` control steps, for loads that are fractions of ``mu r N`` (``mu N``), ``N`` its
weight, ``mu`` the contact's friction in the model and ``r`` the face's corner radius. The
result is a rate per unit load at light loads (rad/s per N m, m/s per N) and a profile over
the fractions: the rate at each fraction over the light-load rate at it (1 where the creep
is linear), made non-decreasing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: measurements by model and arguments (the pose is the model's, so a policy's template,
#: built at every bind, measures once per process)
_CACHE: dict = {}
#: the fractions of the friction bound at which the creep is measured
#: (beyond 0.8 the cube breaks away at a load that depends on its yaw, and the template's
#: own bound, at its cone's friction of 0.8 against the model's 1, comes first)
FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)


@dataclass(frozen=True)
class Creep:
    """A measured creep law: ``rate(load) = k * load * profile(load / (mu_model * lever * N))``
    below the bound, ``k`` the light-load rate per unit load, ``profile`` piecewise linear
    over ``fractions`` (1 at 0, held at its last value beyond the last fraction)."""

    k: float
    mu_model: float
    fractions: tuple[float, ...]
    profile: tuple[float, ...]
    rates: tuple[float, ...]  # the measured rates at the fractions (rad/s or m/s)


def _body_dof(model, body: int) -> int:
    jnt = int(model.body_jntadr[body])
    if jnt < 0 or int(model.jnt_type[jnt]) != 0:
        raise ValueError("table creep is measured on a free object")
    return int(model.jnt_dofadr[jnt])


def measure_creep(model, data, body: int, lever: float, n_sub: int, *, steps: int = 10,
                  settle: int = 10, fractions=FRACTIONS, press: float = 0.0,
                  yaw: float = 0.0) -> dict[str, Creep]:
    """``{"torsion": Creep, "slide": Creep}`` of ``body`` (a free object resting on the table
    in the model's initial pose, ``qpos0``, turned by ``yaw`` rad about the vertical; the
    rest of the state from ``data``, which is not changed) under moments about the vertical of
    ``f * mu * lever * N`` and horizontal forces of ``f * mu * N`` for each ``f`` in
    ``fractions``. ``n_sub``: physics steps per control step; ``press``: a downward force (N)
    on the object throughout, added to ``N`` (a hand pressing). Near the bound the rates
    depend on the yaw (the box's corners against the pyramid of MuJoCo's friction cone), so
    the pose is the model's, not the state's: the same model always gives the same law. The
    measurement's copy of the model lets no body but the static world touch the object."""
    key = (body, float(lever), int(n_sub), int(steps), int(settle), tuple(fractions),
           float(press), float(yaw),
           *(np.asarray(a).tobytes() for a in (
               model.geom_friction, model.geom_solref, model.geom_solimp, model.geom_margin,
               model.body_mass, model.body_inertia, model.opt.gravity, model.opt.timestep,
               model.opt.cone, model.opt.impratio, model.opt.noslip_iterations)))
    if key in _CACHE:
        return _CACHE[key]
    mu, weight, push = _resting(model, data, body, lever, n_sub, steps=steps, settle=settle,
                                press=press, yaw=yaw)

    def run(channel: int, load: float) -> float:
        wrench = np.zeros(6)
        wrench[channel] = load
        vel, spin = push(wrench)
        return abs(spin) if channel == 5 else abs(vel[0])

    out = {}
    for name, channel, unit in (("torsion", 5, mu * lever * weight), ("slide", 0, mu * weight)):
        rates = [run(channel, f * unit) for f in fractions]
        k = rates[0] / (fractions[0] * unit)
        profile = np.maximum.accumulate([r / (k * f * unit)
                                         for r, f in zip(rates, fractions, strict=True)])
        out[name] = Creep(k=float(k), mu_model=mu, fractions=tuple(float(f) for f in fractions),
                          profile=tuple(float(p) for p in profile),
                          rates=tuple(float(r) for r in rates))
    if len(_CACHE) >= 8:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = out
    return out


def _resting(model, data, body: int, lever: float, n_sub: int, *, steps: int, settle: int,
             press: float = 0.0, yaw: float = 0.0):
    """``(mu, weight, push)`` for ``body`` at rest on the table in the model's pose turned by
    ``yaw``, on a copy of the model in which only the static world touches it (a slide at a
    large fraction of the bound would otherwise carry it into the hand): its friction, its
    weight (plus ``press``), and ``push(wrench)`` -> ``(velocity (3,), spin about the
    vertical)`` after ``steps`` control steps of ``n_sub`` physics steps under a constant
    world wrench (force, moment) at its centre of mass, from rest after ``settle`` steps."""
    import copy

    import mujoco

    dof = _body_dof(model, body)
    geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) == body]
    mu = float(max(model.geom_friction[g, 0] for g in geoms))
    weight = float(model.body_subtreemass[body]) * float(-model.opt.gravity[2]) + float(press)
    if not (press >= 0 and weight > 0 and lever > 0 and mu > 0):
        raise ValueError(f"table creep needs a body with weight, friction and a lever > 0 "
                         f"and a press >= 0 (weight {weight}, mu {mu}, lever {lever}, "
                         f"press {press})")
    model = copy.deepcopy(model)
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b != body and int(model.body_weldid[b]) != 0:
            model.geom_contype[g] = model.geom_conaffinity[g] = 0
    d = mujoco.MjData(model)
    adr = int(model.jnt_qposadr[model.body_jntadr[body]])
    start = np.array(data.qpos)
    start[adr:adr + 7] = model.qpos0[adr:adr + 7]
    turn = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, turn, start[adr + 3:adr + 7])
    start[adr + 3:adr + 7] = quat

    def push(wrench) -> tuple[np.ndarray, float]:
        d.qpos[:] = start
        d.qvel[:] = 0.0
        d.act[:] = data.act
        d.ctrl[:] = data.ctrl
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[body, 2] = -press
        mujoco.mj_forward(model, d)
        for _ in range(settle * n_sub):
            mujoco.mj_step(model, d)
        if not any(body in (int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2]))
                   for g1, g2 in d.contact.geom[:d.ncon]):
            raise ValueError("table creep is measured on an object resting on the table; "
                             "it touches nothing in this state")
        d.xfrc_applied[body] += np.asarray(wrench, dtype=float)
        for _ in range(steps * n_sub):
            mujoco.mj_step(model, d)
        return np.array(d.qvel[dof:dof + 3]), float(d.qvel[dof + 5])

    return mu, weight, push


def breakaway(model, data, body: int, lever: float, n_sub: int, directions, *,
              steps: int = 10, settle: int = 10, yaw: float = 0.0, speed: float = 0.05,
              bisections: int = 14) -> list[float]:
    """Where MuJoCo's resting ``body`` gives way under a horizontal force and a moment about
    the vertical together: per direction ``a`` (radians) in the plane of ``(F / (mu N),
    M / (mu N lever))``, the length ``s`` of the load ``(s cos a, s sin a)`` in those units
    above which the body moves faster than ``speed`` (m/s; the spin times ``lever``) after
    ``steps`` control steps (bisected in ``[0, 2]``). Separate bounds of ``mu N`` and ``mu N
    lever`` give way at ``1 / max(|cos a|, |sin a|)``, one shared bound (``coupled_face``) at
    ``1 / (|cos a| + |sin a|)``."""
    mu, weight, push = _resting(model, data, body, lever, n_sub, steps=steps, settle=settle,
                                yaw=yaw)
    out = []
    for a in directions:
        lo, hi = 0.0, 2.0
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            vel, spin = push(_load(mid, a, mu * weight, lever))
            moving = np.linalg.norm(vel[:2]) > speed or abs(spin) * lever > speed
            lo, hi = (lo, mid) if moving else (mid, hi)
        out.append(lo)
    return out


def _load(length: float, a: float, bound: float, lever: float) -> np.ndarray:
    """The world wrench of a load ``length`` in direction ``a`` of the plane ``(F / bound,
    M / (bound lever))``: a force along x and a moment about the vertical."""
    wrench = np.zeros(6)
    wrench[0] = length * np.cos(a) * bound
    wrench[5] = length * np.sin(a) * bound * lever
    return wrench


def step_response(model, data, body: int, lever: float, n_sub: int, loads, *,
                  steps: int = 1, settle: int = 10) -> list[tuple[float, float]]:
    """How MuJoCo's resting ``body`` moves under a load past (or short of) its breakaway: per
    load ``(s, a)`` (a length ``s`` in the units of :func:`breakaway` and a direction ``a``,
    radians, in the plane of ``(F / (mu N), M / (mu N lever))``) the ``(speed m/s, spin rad/s
    about the vertical)`` after ``steps`` control steps of ``n_sub`` physics steps from rest
    (on the isolated model of :func:`breakaway`)."""
    mu, weight, push = _resting(model, data, body, lever, n_sub, steps=steps, settle=settle)
    out = []
    for length, a in loads:
        vel, spin = push(_load(length, a, mu * weight, lever))
        out.append((float(np.linalg.norm(vel[:2])), spin))
    return out


def hold_factor(creep: Creep, load, bound_unit, scale: float):
    """The factor in [0, 1] by which the friction's holding moment (force) is reduced so that
    the object is left creeping at ``creep``'s rate: ``1 - scale * k * profile(load /
    (mu_model * bound_unit))``, ``load`` the magnitude of the holding moment (force) that
    would stop the object over the step, ``bound_unit`` the lever times the normal force (the
    normal force for sliding), ``scale`` the inertia (mass) over the step's length. Torch."""
    import torch

    frac = load / (creep.mu_model * bound_unit).clamp_min(1e-12)
    # piecewise linear as a sum of clamped ramps: Python constants only, so that it compiles
    # into the rollout without a graph break
    xs = (0.0,) + creep.fractions
    ys = (1.0,) + creep.profile
    prof = torch.full_like(frac, ys[0])
    for x0, x1, y0, y1 in zip(xs, xs[1:], ys, ys[1:], strict=False):
        prof = prof + ((y1 - y0) / (x1 - x0)) * (frac.clamp(x0, x1) - x0)
    return (1.0 - scale * creep.k * prof).clamp(0.0, 1.0)


__all__ = ["FRACTIONS", "Creep", "breakaway", "hold_factor", "measure_creep"]
