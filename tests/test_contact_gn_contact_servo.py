"""``contact_gn``'s ``contact_servo`` deployment option: the joint offsets also close a pushing
link's gap to its proposed point on the object, where MuJoCo has both."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import mujoco  # noqa: E402

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from trainers.contact_gn.trainer import CONTACT_SERVO_FORCE  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"


def _moved(env, t, offset, body, point):
    """Where the link ``body``'s point ``point`` (link frame) is with ``offset`` added to the
    template's joints (coupled joints following their drivers), in a copy of the data."""
    m = env.model
    d = mujoco.MjData(m)
    d.qpos[:] = env.data.qpos
    qi = t.qpos_index.numpy()
    d.qpos[qi] += offset
    for a, drv, r in zip(t.coupled_index, t.coupled_driver, t.coupled_ratio, strict=True):
        d.qpos[int(a)] += float(r) * offset[int(drv)]
    mujoco.mj_kinematics(m, d)
    return d.xpos[body] + d.xmat[body].reshape(3, 3) @ point


def test_contact_servo_moves_a_pushing_link_onto_its_proposed_point(tmp_path, deployed):
    """A first fingertip proposed to push 0.1 N at a point 6 mm from where MuJoCo has the
    fingertip's own proposed point: the servo's offset takes the link's point onto the
    object's (to within a millimetre, the Jacobian's linearisation) and ``f / stiffness`` on
    along the force; without it, or under ``CONTACT_SERVO_FORCE``, only the force's
    millimetre (or a tenth of it) moves it, about along the force (the damped least squares
    leaves the finger's weak directions short). The option survives a save and load."""
    policy = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                           hidden=(8,), test_rollouts=2, contact_servo=True).fit(
        ENV, trainers.Budget(seconds=1), seed=0, progress=False)
    assert policy.contact_servo
    with deployed(policy, ENV, steps=1) as base:
        t = policy.template
        state, gp, gq = policy._observe(policy._command)
        _, contacts = policy._decide(state, gp, gq)
        m, d = base.model, base.data
        body, obj = m.body(t.link_names[0]).id, m.body(t.object_body).id
        point = np.array([0.0, 0.0, 0.01])  # on the fingertip, link frame
        at = d.xpos[body] + d.xmat[body].reshape(3, 3) @ point
        target = at + np.array([0.004, -0.003, 0.003])  # 5.8 mm away
        obj_point = d.xmat[obj].reshape(3, 3).T @ (target - d.xpos[obj])
        push = np.array([0.06, 0.08, 0.0])  # 0.1 N: 1 mm at the default 100 N/m

        def contacts_with(force):
            forces = torch.zeros_like(contacts.forces)
            forces[0, 0] = torch.as_tensor(force)
            obj_points = contacts.obj_points.clone()
            obj_points[0, 0] = torch.as_tensor(obj_point)
            partner = contacts.partner_points.clone()
            partner[0, 0] = torch.as_tensor(point)
            return dataclasses.replace(contacts, forces=forces, obj_points=obj_points,
                                       partner_points=partner)

        moved = _moved(base, t, policy._force_offsets(state, contacts_with(push)), body, point)
        assert np.linalg.norm(moved - (target + push / policy.stiffness)) < 1e-3
        # without the servo the link's origin moves along the force by f / stiffness
        origin, zero = d.xpos[body].copy(), np.zeros(3)
        policy.contact_servo = False
        plain = _moved(base, t, policy._force_offsets(state, contacts_with(push)), body, zero)
        along = float((plain - origin) @ push / np.linalg.norm(push))
        assert 7e-4 < along and np.linalg.norm(plain - origin) < 1.5e-3
        policy.contact_servo = True
        light = 0.5 * CONTACT_SERVO_FORCE * push / np.linalg.norm(push)
        weak = _moved(base, t, policy._force_offsets(state, contacts_with(light)), body, zero)
        # under the threshold no gap is closed: the origin moves by about 0.1 mm
        assert np.linalg.norm(weak - origin) < 2e-4
    loaded = trainers.load_policy(policy.save(tmp_path / "p"))
    assert loaded.contact_servo is True
