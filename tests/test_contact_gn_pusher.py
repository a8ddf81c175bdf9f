"""``contact_gn`` ``pusher_limit``: a link pushes the object only as fast as it moves itself."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import trainers  # noqa: E402
from trainers.contact_gn.residuals import Contacts  # noqa: E402
from trainers.contact_gn.template import quat_to_mat, rotate  # noqa: E402
from trainers.contact_gn.trainer import pusher_limit  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"


@pytest.fixture(scope="module")
def setup():
    """A template of ``ENV`` and a reset state of its pool, the cube at rest on the table."""
    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2)
    trainer.env_id = ENV
    trainer._budget_seconds = 10.0
    trainer._setup(ENV, 0)
    t = trainer.template
    state = trainer._initial(trainer._pool, np.array([0]))
    # exactly at rest (the settled reset creeps at micrometres a second)
    state = dataclasses.replace(state, vel=torch.zeros_like(state.vel),
                                omega=torch.zeros_like(state.omega))
    return t, state


def _contacts(t, state, points, forces):
    """Contacts with the links' object points ``points`` (L, 3; object frame) and world forces
    ``forces`` (L, 3), the partners at the link origins, and the table pair carrying the
    cube's weight below its centre."""
    n_links = len(t.link_names)
    k = t.n_pairs
    obj = torch.zeros(1, k, 3, dtype=t.dtype)
    obj[0, :n_links] = torch.as_tensor(np.array(points), dtype=t.dtype)
    obj[0, n_links:, 2] = -float(t.object_shape.half[2])
    partner = torch.zeros(1, k, 3, dtype=t.dtype)
    f = torch.zeros(1, k, 3, dtype=t.dtype)
    f[0, :n_links] = torch.as_tensor(forces, dtype=t.dtype)
    f[0, n_links:, 2] = t.mass * t.gravity_norm / (k - n_links)
    return Contacts(obj, partner, f)


def _separation(t, state, qdot, contacts, link: int) -> float:
    """The rate (m/s) at which link ``link``'s point on the object moves away from the link
    along the contact normal after the template's step under ``contacts``."""
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1),
                                            contacts.obj_points)
    nxt = t.step(state, qdot, world, contacts.forces)
    rot = quat_to_mat(state.quat)[0]
    r = rot @ contacts.obj_points[0, link]
    normal = -rot @ t.object_shape.normal(contacts.obj_points[0, link:link + 1])[0]
    v_obj = nxt.vel[0] + torch.linalg.cross(nxt.omega[0], r, dim=-1)
    pos0, mat0 = t.link_poses(state.q)
    pos1, mat1 = t.link_poses(nxt.q)
    p = contacts.partner_points[0, link]
    v_link = (pos1[0, link] + mat1[0, link] @ p - pos0[0, link] - mat0[0, link] @ p) / t.dt
    return float((v_obj - v_link) @ normal)


def _face_point(t, state, direction, offset):
    """The object-frame point on the face whose outward normal is nearest world
    ``direction``, ``offset`` (object frame) from its centre, and the inward world normal."""
    rot = quat_to_mat(state.quat)[0]
    half = t.object_shape.half
    local = rot.T @ torch.as_tensor(direction, dtype=t.dtype)
    axis = int(local.abs().argmax())
    point = torch.as_tensor(offset, dtype=t.dtype).clone()
    point[axis] = float(half[axis]) * float(torch.sign(local[axis]))
    normal = -rot @ t.object_shape.normal(point[None])[0]
    return point, normal


def test_a_still_finger_cannot_kick_the_cube_but_a_squeeze_stands(setup):
    """A 0.5 N push at a face point off its centre from a link that does not move spins the
    cube away from it; the limit takes that push to zero, whatever the table proposes against
    it. Two equal pushes on opposite
    faces through the centre (a squeeze) move no point away and are left whole."""
    t, state = setup
    qdot = torch.zeros_like(state.q)
    point, normal = _face_point(t, state, [1.0, 0.0, 0.0], [0.0, 0.012, 0.0])
    forces = np.zeros((len(t.link_names), 3))
    forces[0] = 0.5 * normal.numpy()
    kick = _contacts(t, state, [point.numpy(), [0, 0, 0]], forces)
    assert _separation(t, state, qdot, kick, 0) > 0.05  # unlimited: the cube flies off
    limited = pusher_limit(t, state, qdot, _contacts(t, state, [point.numpy(), [0, 0, 0]],
                                                      forces))
    assert float(limited.forces[0, 0].norm()) == pytest.approx(0.0, abs=1e-12)
    assert _separation(t, state, qdot, limited, 0) == pytest.approx(0.0, abs=1e-9)
    assert torch.equal(limited.forces[0, 2:], kick.forces[0, 2:])  # the table is not touched
    # a proposed table moment and friction against the kick do not buy it back: only the
    # table's vertical push counts (a passive face replaces the rest after the limit)
    bought = _contacts(t, state, [point.numpy(), [0, 0, 0]], forces)
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1),
                                            kick.obj_points)
    turn = float(torch.sign(t.step(state, qdot, world, kick.forces).omega[0, 2]))
    assert turn != 0
    bought.torsion = torch.full((1, t.n_pairs - len(t.link_names)), -turn, dtype=t.dtype)
    bought.forces[0, 2, :2] = -kick.forces[0, 0, :2]
    bought = pusher_limit(t, state, qdot, bought)
    assert float(bought.forces[0, 0].norm()) == pytest.approx(0.0, abs=1e-12)

    p0, n0 = _face_point(t, state, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    p1, n1 = _face_point(t, state, [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    squeeze = np.stack([0.5 * n0.numpy(), 0.5 * n1.numpy()])
    held = pusher_limit(t, state, qdot, _contacts(t, state, [p0.numpy(), p1.numpy()],
                                                   squeeze))
    np.testing.assert_allclose(held.forces[0, :2].numpy(), squeeze, atol=1e-12)


def test_a_moving_finger_pushes_the_cube_exactly_as_fast_as_it_moves(setup):
    """A link moving into a face: a small push is left whole (the face still falls behind
    the link), a large one is cut to the force after which the face's point moves away from
    the link at exactly the link's speed, zero separation."""
    t, state = setup
    link = 0
    qdot = torch.zeros_like(state.q)
    qdot[0, :] = 0.3  # every joint at 0.3 rad/s: the first finger's link moves
    pos0, _ = t.link_poses(state.q)
    pos1, _ = t.link_poses(state.q + t.dt * qdot)
    v_link = (pos1[0, link] - pos0[0, link]) / t.dt
    assert float(v_link.norm()) > 0.01
    point, normal = _face_point(t, state, (-v_link).numpy(), [0.0, 0.0, 0.0])
    approach = float(v_link @ normal)
    assert approach > 0  # the link moves into the face it pushes
    for newtons, whole in ((1e-4, True), (5.0, False)):
        forces = np.zeros((len(t.link_names), 3))
        forces[link] = newtons * normal.numpy()
        c = pusher_limit(t, state, qdot, _contacts(t, state, [point.numpy(), [0, 0, 0]],
                                                    forces))
        got = float(c.forces[0, link].norm())
        if whole:
            assert got == pytest.approx(newtons, rel=1e-12)
            assert _separation(t, state, qdot, c, link) < 0
        else:
            assert 0 < got < newtons
            assert _separation(t, state, qdot, c, link) == pytest.approx(0.0, abs=1e-9)


def test_pusher_limit_trains_deploys_and_is_refused_where_it_cannot_apply(tmp_path):
    policy = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                           hidden=(8,), test_rollouts=2, pusher_limit=True).fit(
        ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    assert policy.pusher_limit
    policy.save(tmp_path / "p")
    again = trainers.load_policy(tmp_path / "p")
    assert again.pusher_limit
    with pytest.raises(ValueError, match="pusher_limit limits proposed link forces"):
        trainers.make("contact_gn", contact_model="penalty", pusher_limit=True)
    with pytest.raises(ValueError, match="pusher_limit moves a free object"):
        trainers.make("contact_gn", pusher_limit=True, pool=2, batch=2, horizon=2,
                      hidden=(8,), test_rollouts=2).fit(
            "dexenvs/WheelTurn-v1", trainers.Budget(seconds=1), seed=0, progress=False)


@pytest.fixture(scope="module")
def face_setup():
    """``ENV``'s template with the passive face and the pusher limit counting it, and a
    reset state, the cube at rest."""
    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, table_torsion=True,
                            passive_face=True, passive_table=True, pusher_limit=True,
                            pusher_face=True, force_model="cone")
    trainer.env_id = ENV
    trainer._budget_seconds = 10.0
    trainer._setup(ENV, 0)
    t = trainer.template
    assert t.pusher_face and t.passive_face
    state = trainer._initial(trainer._pool, np.array([0]))
    state = dataclasses.replace(state, vel=torch.zeros_like(state.vel),
                                omega=torch.zeros_like(state.omega))
    return t, state


def _whole_step_separation(t, state, qdot, contacts, link: int) -> float:
    """:func:`_separation` after the whole step: the table's push limited, then the passive
    face's friction and moments, as ``decode`` does after the pusher limit (the first
    link's, ``leaderboards.pusher_cut.whole_step``)."""
    from leaderboards.pusher_cut import whole_step

    assert link == 0
    return whole_step(t, state, qdot, contacts, 0.8)[0]


@pytest.mark.parametrize("offset", [0.0, 0.012])
def test_pusher_face_keeps_what_the_face_holds_and_cuts_past_it_at_the_link_speed(
        face_setup, offset):
    """A finger moving slowly (a few mm/s) into a face. Without ``pusher_face`` the limit
    treats the cube as frictionless and keeps a few per cent of even a light push, which
    the face then holds: nothing moves. With it a push the face holds is left whole, and a
    push past the bound is cut to the force after which the face's point leaves the link
    exactly as fast as the link moves (found by bisection here): the face slides at the
    link's pace."""
    from trainers.contact_gn.trainer import pusher_limit

    t, state = face_setup
    link = 0
    qdot = torch.zeros_like(state.q)
    qdot[0, :] = 0.05
    pos0, _ = t.link_poses(state.q)
    pos1, _ = t.link_poses(state.q + t.dt * qdot)
    v_link = (pos1[0, link] - pos0[0, link]) / t.dt
    point, normal = _face_point(t, state, (-v_link).numpy(), [0.0, offset, 0.0])
    assert 0 < float(v_link @ normal) < 0.01  # the link moves slowly into the face
    others = [[0.0, 0.0, 0.0]] * (len(t.link_names) - 1)

    def contacts(newtons, frac=1.0):
        forces = np.zeros((len(t.link_names), 3))
        forces[link] = frac * newtons * normal.numpy()
        return _contacts(t, state, [point.numpy()] + others, forces)

    def kept(newtons, face):
        t.pusher_face = face
        try:
            c = pusher_limit(t, state, qdot, contacts(newtons), passive_table=True)
        finally:
            t.pusher_face = True
        return float(c.forces[0, link].norm()) / newtons, c

    bound = 0.8 * t.mass * t.gravity_norm  # the face's sliding bound
    light = 0.5 * bound
    assert kept(light, False)[0] < 0.05
    whole, c = kept(light, True)
    assert whole == pytest.approx(1.0, abs=1e-12)
    assert _whole_step_separation(t, state, qdot, c, link) < 0  # held: the link gains on it
    for newtons in (2 * bound, 5.0):
        assert _whole_step_separation(t, state, qdot, contacts(newtons), link) > 0.05
        lo, hi = 0.0, 1.0  # the fraction at which the point leaves at the link's speed
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if _whole_step_separation(t, state, qdot, contacts(newtons, mid), link) > 0:
                hi = mid
            else:
                lo = mid
        frac, c = kept(newtons, True)
        assert frac == pytest.approx(lo, rel=1e-6)
        assert abs(_whole_step_separation(t, state, qdot, c, link)) <= 1e-6
        assert kept(newtons, False)[0] < 0.1 * lo


def test_pusher_face_and_coupled_face_need_the_face_and_are_saved_with_the_policy(tmp_path):
    for kw in ({"pusher_face": True}, {"pusher_face": True, "pusher_limit": True},
               {"pusher_face": True, "passive_face": True, "table_torsion": True}):
        with pytest.raises(ValueError, match="pusher_face counts the passive face's hold"):
            trainers.make("contact_gn", **kw)
    with pytest.raises(ValueError, match="coupled_face couples the passive face's"):
        trainers.make("contact_gn", coupled_face=True)
    policy = trainers.make("contact_gn", solver="gn", pool=4, batch=2, horizon=2,
                           hidden=(8,), test_rollouts=2, cg_iterations=2,
                           table_torsion=True, passive_face=True, passive_table=True,
                           pusher_limit=True, pusher_face=True, coupled_face=True,
                           force_model="cone").fit(
        ENV, trainers.Budget(seconds=3), seed=0, progress=False)
    assert policy.pusher_face and policy.coupled_face
    policy.save(tmp_path / "p")
    again = trainers.load_policy(tmp_path / "p")
    assert again.pusher_face and again.coupled_face
    import gymnasium as gym

    env = gym.make(ENV)
    obs, _ = env.reset(seed=0)
    again.bind(env.unwrapped)
    again.reset()
    action = again.act(obs)
    assert env.action_space.contains(np.asarray(action, dtype=env.action_space.dtype))
    assert again.template.pusher_face and again.template.coupled_face  # acts through them
    env.close()


def test_the_pusher_cut_script_agrees_with_the_limit(capsys):
    """``leaderboards.pusher_cut`` prints, per load, the fraction each limit keeps: with
    ``pusher_face`` the exact fraction, and the cube then slides at the link's pace."""
    from leaderboards import pusher_cut

    assert pusher_cut.main(["--loads", "0.5", "2"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[2:]]
    (load1, free1, face1, exact1, speed1, spin1), (load2, free2, face2, exact2, speed2, _) = rows
    assert float(face1) == float(exact1) == 1.0 and float(free1) < 0.05
    assert float(speed1) == 0.0 and float(spin1) == 0.0  # held by the face
    assert float(face2) == pytest.approx(float(exact2), abs=2e-4) and float(free2) < 0.01
    assert float(speed2) > 1.0  # mm/s: moving with the link
    assert pusher_cut.main(["--loads", "0"]) == 2


def test_coupled_face_gives_way_where_mujocos_cube_does(face_setup):
    """A push and a twist together in equal shares of their bounds: MuJoCo's resting cube
    gives way at about half of each (``|F| / (mu N) + |M| / (mu N r)`` near 1), where the
    face with separate bounds holds it to the whole of each; ``coupled_face`` gives way on
    that line. Pure pushes and twists give way at the bound either way."""
    import math

    from leaderboards.face_limit import template_breakaway
    from trainers.contact_gn.creep import breakaway

    t, state = face_setup
    directions = [0.0, math.pi / 4, math.pi / 2]
    separate = template_breakaway(t, state, directions, mu=1.0, friction=1.0, coupled=False)
    coupled = template_breakaway(t, state, directions, mu=1.0, friction=1.0, coupled=True)
    np.testing.assert_allclose(separate, [1.0, math.sqrt(2), 1.0], rtol=1e-6)
    np.testing.assert_allclose(coupled, [1.0, 1 / math.sqrt(2), 1.0], rtol=1e-6)
    import gymnasium as gym

    env = gym.make(ENV)
    env.reset(seed=0)
    u = env.unwrapped
    m = u.model
    n_sub = int(round(u.control_dt / m.opt.timestep))
    (diagonal,) = breakaway(m, u.data, m.body(t.object_body).id, t.torsion_radius, n_sub,
                            [math.pi / 4])
    env.close()
    assert diagonal == pytest.approx(1 / math.sqrt(2), rel=0.05)  # measured: 0.695


def test_one_step_response_past_the_bound_in_mujoco_and_the_template(face_setup):
    """After one step from rest under a pure twist: the template's coupled face holds the cube
    up to its bound and past it turns it by exactly the excess moment over the step
    (``(s - 1) mu N r dt / I``); MuJoCo's resting cube, held by the twist at half its bound,
    already turns under 0.9 of it and turns faster the larger the load (measured: 0.09, 7.5,
    22.8 rad/s at 0.5, 0.9, 1.2), where with an elliptic cone it holds (0.08 and 7.1 rad/s
    at 0.9 and 1.2)."""
    import math

    import gymnasium as gym

    from leaderboards.face_limit import template_response
    from trainers.contact_gn.creep import step_response

    t, state = face_setup
    kept = t.coupled_face
    t.coupled_face = True
    unit = t.mass * t.gravity_norm * t.torsion_radius  # mu 1
    inertia = float(t.inertia[2, 2])
    try:
        held = template_response(t, state, 0.0, 0.9 * unit, 1.0)
        past = template_response(t, state, 0.0, 1.2 * unit, 1.0)
    finally:
        t.coupled_face = kept
    assert held == (0.0, 0.0)
    assert past[1] == pytest.approx(0.2 * unit * t.dt / inertia, rel=1e-6)
    env = gym.make(ENV)
    env.reset(seed=0)
    u = env.unwrapped
    m = u.model
    n_sub = int(round(u.control_dt / m.opt.timestep))
    (_, half), (_, under), (_, over) = step_response(
        m, u.data, m.body(t.object_body).id, t.torsion_radius, n_sub,
        [(0.5, math.pi / 2), (0.9, math.pi / 2), (1.2, math.pi / 2)])
    assert abs(half) < 0.5 and under > 2.0 and over > under
    # the env's pyramidal cone: the twisted cube hops off the table and turns under 0.9 of
    # the bound; with an elliptic cone (a copy of the model) it holds there, as the template's
    # face does, and gives way past the bound
    import copy

    import mujoco

    elliptic = copy.deepcopy(m)
    elliptic.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    (_, under), (_, over) = step_response(elliptic, u.data, m.body(t.object_body).id,
                                          t.torsion_radius, n_sub,
                                          [(0.9, math.pi / 2), (1.2, math.pi / 2)])
    env.close()
    assert abs(under) < 0.5 and over > 2.0
