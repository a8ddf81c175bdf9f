"""The contact-proposal trainer's template model (:mod:`trainers.contact_gn.template`): the
object's free fall and a pushed cube against closed-form motion, kinematics against MuJoCo."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
from trainers.contact_gn.template import (  # noqa: E402
    State,
    TemplateModel,
    box_sdf,
    capsule_distance,
    quat_to_mat,
)

LINKS = ["rh_ffdistal", "rh_thdistal", "rh_palm"]


@pytest.fixture(scope="module")
def env():
    e = gym.make("dexenvs/CubeTwoFinger-v1")
    e.reset(seed=0)
    yield e.unwrapped
    e.close()


@pytest.fixture(scope="module")
def template(env):
    m = env.model
    joints = [m.joint(j).name for j in range(m.njnt) if m.joint(j).name.startswith("rh_")]
    return TemplateModel(m, joints, LINKS, "cube", table_z=0.0)


def _rest(template, batch=1):
    z = torch.zeros(batch, 3, dtype=template.dtype)
    quat = torch.tensor([[1.0, 0, 0, 0]] * batch, dtype=template.dtype)
    return State(q=torch.zeros(batch, template.n_joints, dtype=template.dtype), pos=z.clone(),
                 quat=quat, vel=z.clone(), omega=z.clone())


def test_mass_inertia_and_shape_come_from_the_model(env, template):
    m = env.model
    body = m.body("cube").id
    assert template.mass == pytest.approx(float(m.body_mass[body]))
    assert torch.allclose(torch.diagonal(template.inertia),
                          torch.as_tensor(m.body_inertia[body]), rtol=1e-12)
    half = torch.as_tensor(m.geom_size[m.geom("cube_geom").id])
    assert torch.allclose(template.object_half, half)
    assert template.n_pairs == len(LINKS) + 1


def test_free_fall_matches_closed_form(template):
    template.dt = 0.01
    s = _rest(template)
    n = 50
    for _ in range(n):
        s = template.step(s, torch.zeros(1, template.n_joints, dtype=template.dtype),
                          torch.zeros(1, template.n_pairs, 3, dtype=template.dtype),
                          torch.zeros(1, template.n_pairs, 3, dtype=template.dtype))
    g = float(template.gravity[2])
    t = n * template.dt
    assert float(s.vel[0, 2]) == pytest.approx(g * t, rel=1e-12)
    # semi-implicit Euler: z_n = g dt^2 n (n + 1) / 2
    assert float(s.pos[0, 2]) == pytest.approx(g * template.dt ** 2 * n * (n + 1) / 2, rel=1e-12)
    assert torch.allclose(s.quat, torch.tensor([[1.0, 0, 0, 0]], dtype=template.dtype))


def test_a_pushed_cube_accelerates_and_spins_as_newton_euler_says(template):
    template.dt = 0.001
    s = _rest(template)
    f = torch.zeros(1, template.n_pairs, 3, dtype=template.dtype)
    p = torch.zeros(1, template.n_pairs, 3, dtype=template.dtype)
    f[0, 0] = torch.tensor([0.2, 0.0, 0.0], dtype=torch.float64)  # a push along x ...
    p[0, 0] = torch.tensor([0.0, 0.01, 0.0], dtype=torch.float64)  # ... 1 cm off centre in y
    f[0, 1, 2] = -template.mass * float(template.gravity[2])  # support cancels gravity
    n = 100
    for _ in range(n):
        s = template.step(s, torch.zeros(1, template.n_joints, dtype=template.dtype),
                          p + s.pos.unsqueeze(1), f)
    t = n * template.dt
    assert float(s.vel[0, 0]) == pytest.approx(0.2 / template.mass * t, rel=1e-9)
    assert abs(float(s.vel[0, 2])) < 1e-12
    izz = float(template.inertia[2, 2])
    # torque r x F = (0, 0.01, 0) x (0.2, 0, 0) = (0, 0, -0.002)
    assert float(s.omega[0, 2]) == pytest.approx(-0.002 / izz * t, rel=1e-6)
    angle = 2 * np.arctan2(float(s.quat[0, 3]), float(s.quat[0, 0]))
    assert angle == pytest.approx(-0.002 / izz * template.dt ** 2 * n * (n + 1) / 2, rel=1e-3)


def test_link_poses_match_mujoco(env, template):
    m, d = env.model, mujoco.MjData(env.model)
    rng = np.random.default_rng(0)
    q = rng.uniform(template.q_low.numpy(), template.q_high.numpy())
    d.qpos[:] = m.qpos0
    d.qpos[template.qpos_index.numpy()] = q
    mujoco.mj_kinematics(m, d)
    pos, mat = template.link_poses(torch.as_tensor(q[None]))
    for i, name in enumerate(LINKS):
        b = m.body(name).id
        assert np.allclose(pos[0, i].numpy(), d.xpos[b], atol=1e-12)
        assert np.allclose(mat[0, i].numpy().reshape(-1), d.xmat[b], atol=1e-12)


def test_initial_state_turns_the_body_angular_velocity_to_world(env, template):
    m = env.model
    qpos, qvel = m.qpos0.copy(), np.zeros(m.nv)
    a, dof = template.object_qpos, template.object_dof
    qpos[a + 3:a + 7] = [np.cos(0.4), np.sin(0.4), 0, 0]  # rotated 0.8 rad about x
    qvel[dof + 3:dof + 6] = [0, 0, 1.0]                   # spinning about body z
    s = template.initial_state(qpos[None], qvel[None])
    rot = quat_to_mat(s.quat)[0].numpy()
    assert np.allclose(s.omega[0].numpy(), rot @ [0, 0, 1.0])


def test_distance_helpers():
    half = torch.tensor([0.02, 0.02, 0.02], dtype=torch.float64)
    pts = torch.tensor([[0.0, 0, 0], [0.03, 0, 0], [0.03, 0.03, 0]], dtype=torch.float64)
    assert torch.allclose(box_sdf(pts, half), torch.tensor([-0.02, 0.01, np.sqrt(2) * 0.01],
                                                           dtype=torch.float64))
    cap = capsule_distance(torch.tensor([[0.0, 0.01, 0.0], [0.0, 0.0, 0.05]],
                                        dtype=torch.float64), 0.005, 0.02)
    assert torch.allclose(cap, torch.tensor([0.005, 0.025], dtype=torch.float64))


# ------------------------------------------------------------------------ the hinged wheel
@pytest.fixture(scope="module")
def wheel():
    e = gym.make("dexenvs/WheelTurn-v1")
    e.reset(seed=3)
    u = e.unwrapped
    m = u.model
    joints = [m.joint(j).name for j in range(m.njnt) if m.joint(j).name.startswith("rh_")]
    t = TemplateModel(m, joints, ["rh_ffdistal", "rh_thdistal"], "wheel", table_z=None)
    yield u, t
    e.close()


def _wheel_state(u, t):
    body = u.model.body("wheel").id
    pose = (u.data.xpos[body][None], u.data.xquat[body][None])
    return t.initial_state(u.data.qpos[None], u.data.qvel[None], pose)


def test_the_hinge_comes_from_the_model(wheel):
    u, t = wheel
    m = u.model
    j = m.joint("wheel_hinge")
    assert t.hinge and t.object_half is None
    assert t.hinge_damping == pytest.approx(float(m.dof_damping[j.dofadr[0]]))
    assert t.hinge_friction == pytest.approx(float(m.dof_frictionloss[j.dofadr[0]]))
    # inertia about the axis plus the armature; the wheel is a disc-like body: I_zz is largest
    body = m.body("wheel").id
    assert t.hinge_inertia == pytest.approx(float(m.body_inertia[body].max()
                                                  + m.dof_armature[j.dofadr[0]]), rel=1e-9)
    assert len(t.object_geoms) == 16  # hub, three spokes, twelve rim segments
    with pytest.raises(ValueError, match="object_pose"):
        t.initial_state(u.data.qpos[None], u.data.qvel[None])


def test_a_wheel_under_constant_torque_settles_where_friction_and_damping_say(wheel):
    u, t = wheel
    t.dt = 0.04
    s = _wheel_state(u, t)
    axis = quat_to_mat(s.quat)[0] @ t.axis_local
    assert torch.allclose(axis, torch.tensor([0.0, 0.0, 1.0], dtype=t.dtype), atol=1e-12)
    # a tangential 1 N at 9 cm: 0.09 N m against 0.03 N m of dry friction and 0.1 N m s/rad
    arm = torch.tensor([[0.09, 0.0, 0.0]], dtype=t.dtype)
    point = (s.pos + arm).unsqueeze(1)
    force = torch.tensor([[[0.0, 1.0, 0.0]]], dtype=t.dtype)
    zero = torch.zeros(1, t.n_joints, dtype=t.dtype)
    angle = 0.0
    for _ in range(50):
        nxt = t.step(s, zero, point, force)
        angle += float(nxt.omega[0, 2]) * t.dt
        s = nxt
    assert float(s.omega[0, 2]) == pytest.approx((0.09 - 0.03) / 0.1, rel=0.02)
    assert torch.allclose(s.pos, _wheel_state(u, t).pos) and torch.all(s.vel == 0)
    # the orientation turned about the axis by the integrated rate
    q0 = _wheel_state(u, t).quat[0]
    rel = (q0[0] * s.quat[0, 0] + (q0[1:] * s.quat[0, 1:]).sum()).clamp(-1, 1)
    assert 2 * float(torch.arccos(rel.abs())) == pytest.approx(angle, rel=1e-3)
    # no force: a wheel at rest stays at rest; a push opposite turns it the other way
    rest = t.step(_wheel_state(u, t), zero, point, torch.zeros_like(force))
    assert float(rest.omega.abs().max()) == 0.0
    back = t.step(_wheel_state(u, t), zero, point, -force)
    assert float(back.omega[0, 2]) < 0.0


def test_the_wheel_shape_is_the_union_of_its_geoms(wheel):
    u, t = wheel
    shape = t.object_shape
    m = u.model
    rim = m.geom("wheel_rim0").id
    centre = torch.as_tensor(m.geom_pos[rim], dtype=t.dtype)
    r = float(m.geom_size[rim, 0])
    hub_r, hub_h = (float(v) for v in m.geom_size[m.geom("wheel_hub").id, :2])
    pts = torch.stack([centre,                                   # inside the rim tube
                       centre + torch.tensor([0, 0, r], dtype=t.dtype),      # on its surface
                       centre + torch.tensor([0, 0, r + 0.01], dtype=t.dtype),  # 1 cm above it
                       torch.tensor([0.0, 0.0, 0.0], dtype=t.dtype),           # hub centre
                       torch.tensor([0.0, 0.0, hub_h + 0.02], dtype=t.dtype),  # above the hub
                       torch.tensor([0.0, 0.3, 0.0], dtype=t.dtype)])          # far away
    sdf = shape.sdf(pts)
    assert float(sdf[0]) == pytest.approx(-r, abs=2e-6)  # the sqrt is smoothed by 1e-12
    assert abs(float(sdf[1])) < 1e-6
    assert float(sdf[2]) == pytest.approx(0.01, abs=1e-6)
    assert float(sdf[3]) == pytest.approx(-min(hub_r, hub_h), abs=1e-6)
    assert float(sdf[4]) == pytest.approx(0.02, abs=1e-6)
    assert float(sdf[5]) > 0.1
    near = shape.clamp(pts)
    assert torch.allclose(near[0], pts[0])                       # inside: the point itself
    assert torch.allclose(near[2], pts[1], atol=1e-9)            # above the tube: onto it
    assert torch.allclose(near[4], torch.tensor([0, 0, hub_h], dtype=t.dtype), atol=1e-9)
    assert abs(float(shape.sdf(near[5:6])[0])) < 1e-6           # far: onto the surface
    n = shape.normal(pts)
    assert torch.allclose(n.norm(dim=-1), torch.ones(6, dtype=t.dtype), atol=1e-9)
    assert torch.allclose(n[2], torch.tensor([0, 0, 1.0], dtype=t.dtype), atol=1e-9)
    assert float(shape.outside(pts[:2]).max()) < 1e-9
    assert float(shape.outside(pts[2:3])) == pytest.approx(0.01, abs=1e-6)
