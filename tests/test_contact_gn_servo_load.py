"""``contact_gn``'s ``servo_load``: the proposed link forces push back on the template's
servos, through the links' Jacobians, as MuJoCo's contacts push back on its position servos."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
from trainers.contact_gn.trainer import ContactGNConfig, template_for  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"
LINKS = ("rh_ffdistal", "rh_thdistal")


@pytest.fixture(scope="module")
def bound(two_finger_env):
    return two_finger_env, template_for(two_finger_env, LINKS, "float64", servo_lag=True,
                                        servo_load=True)


def test_the_load_is_mujocos_generalized_force(bound):
    """Forces and moments on the links give the joints what ``mj_applyFT`` gives them, a
    coupled follower's share added to its driver (the first finger's J1 follows J2)."""
    env, t = bound
    m, d = env.model, env.data
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    q = torch.as_tensor(d.qpos[None, t.qpos_index.numpy()])
    pos, _ = t.link_poses(q)
    points = pos + torch.as_tensor(rng.normal(scale=0.01, size=(1, len(LINKS), 3)))
    forces = torch.as_tensor(rng.normal(size=(1, len(LINKS), 3)))
    moments = torch.as_tensor(rng.normal(scale=0.01, size=(1, len(LINKS), 3)))
    load = t.contact_load(q, points, forces, moments)[0].numpy()
    qfrc = np.zeros(m.nv)
    for i, name in enumerate(LINKS):
        mujoco.mj_applyFT(m, d, forces[0, i].numpy(), moments[0, i].numpy(),
                          points[0, i].numpy(), m.body(name).id, qfrc)
    want = qfrc[[int(m.jnt_dofadr[m.joint(j).id]) for j in t.joint_names]]
    assert len(t.coupled_driver)  # the model has a coupled joint to fold in
    for follower, driver, ratio in zip(t._coupled_dof.tolist(), t.coupled_driver.tolist(),
                                       t.coupled_ratio.tolist(), strict=True):
        want[driver] += ratio * qfrc[follower]
    assert np.abs(want).max() > 1e-3
    np.testing.assert_allclose(load, want, atol=1e-12)


def test_a_held_load_bends_the_joint_by_load_over_kp(bound):
    _, t = bound
    n = t.n_joints
    q0 = torch.zeros(1, n, dtype=torch.float64)
    load = torch.linspace(-0.02, 0.02, n, dtype=torch.float64)[None]
    q, lag = q0, torch.zeros_like(q0)
    for _ in range(300):  # 300 steps of the control dt: many servo time constants
        q, lag = t.robot_step(q, lag, torch.zeros_like(q0), load=load)
    torch.testing.assert_close(q - q0, load / t.servo_kp)  # the target stayed at q0
    torch.testing.assert_close(lag, -load / t.servo_kp)
    # no load, or a zero one, is the unloaded servo
    cmd = torch.full((1, n), 0.3, dtype=torch.float64)
    lag0 = torch.full((1, n), 0.01, dtype=torch.float64)
    free = t.robot_step(q0, lag0, cmd)
    zero = t.robot_step(q0, lag0, cmd, load=torch.zeros_like(q0))
    for a, b in zip(free, zero, strict=True):
        torch.testing.assert_close(a, b)


def test_a_pushing_finger_is_held_back(bound):
    """A template step with a force pushing on the first finger's tip from the cube moves the
    finger's joints less than the command alone would."""
    _, t = bound
    q = torch.as_tensor(t.qpos0[t.qpos_index].numpy()[None])
    cmd = torch.zeros_like(q)
    cmd[0, 0] = 1.0  # FFJ3 flexes
    pos, mat = t.link_poses(q)
    tip = pos[:, :1]
    # the reaction of a push the finger gives at its tip, along where the tip goes
    jac = t._link_kin.jacobian(t.full_qpos(q)).body_jacp[0, 0][:, t._dof_index[0]]
    push = -jac / jac.norm()
    load = t.contact_load(q, tip, push[None, None])
    assert load[0, 0] < 0
    free, _ = t.robot_step(q, torch.zeros_like(q), cmd)
    held, _ = t.robot_step(q, torch.zeros_like(q), cmd, load=load)
    assert held[0, 0] < free[0, 0]


def test_servo_load_needs_servo_lag():
    with pytest.raises(ValueError, match="servo_lag"):
        ContactGNConfig(servo_load=True)


def test_servo_load_trains_deploys_without_offsets_and_reloads(tiny_reloaded, acts):
    policy, again = tiny_reloaded(servo_lag=True, robot_state="commanded", servo_load=True)
    assert policy.servo_load
    assert again.servo_load

    def no_offset(p, action):
        assert p.template.servo_kp is not None
        low, high = p.template.act_low, p.template.act_high
        # the targets are the integrated commands: no force offset on top
        target = low + 0.5 * (action.astype(float) + 1.0) * (high - low)
        np.testing.assert_allclose(target, p._targets, atol=1e-5 * (high - low).max())

    acts(again, 3, no_offset)
