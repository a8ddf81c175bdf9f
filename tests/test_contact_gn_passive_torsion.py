"""The passive table face of the contact-proposal template (``passive_face``): the table's
torsional friction and tipping moment are the static moments that stop the cube's turn, up
to their bounds, and never drive it; with ``table_creep`` they let it creep on as MuJoCo's
soft friction does, measured on the env's model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import gymnasium as gym  # noqa: E402

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from leaderboards.table_creep import template_spin  # noqa: E402
from trainers.contact_gn.creep import measure_creep  # noqa: E402
from trainers.contact_gn.residuals import Contacts, Weights, step_residuals  # noqa: E402
from trainers.contact_gn.template import quat_to_mat, rotate  # noqa: E402
from trainers.contact_gn.trainer import (  # noqa: E402
    LINKS,
    ContactGNConfig,
    face_support,
    template_for,
)

ENV = "dexenvs/CubeTwoFinger-v1"
F64 = torch.float64
MU = Weights().friction


@pytest.fixture(scope="module")
def table_scene():
    env = gym.make(ENV)
    env.reset(seed=3)
    u = env.unwrapped
    t = template_for(u, LINKS["CubeTwoFinger"], "float64", table_torsion=True,
                     passive_face=True)
    state = t.initial_state(u.data.qpos[None], u.data.qvel[None])
    yield u, t, state
    env.close()


def _push(t, state, tangential: float, support: float | None = None):
    """Contacts: the first link pushes at the centre of one side face
    of the cube, horizontally and across the lever (a moment of ``half x tangential`` about
    the vertical); the table pair, under the bottom face's centre, carries the weight (or
    ``support``)."""
    n_links = len(t.link_names)
    k = n_links + 1
    half = float(t.object_half[0])
    obj = torch.zeros(1, k, 3, dtype=F64)
    obj[0, 0] = torch.tensor([half, 0.0, 0.0])
    obj[0, -1] = torch.tensor([0.0, 0.0, -half])
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1), obj)
    lever = world[0, 0] - state.pos[0]
    assert abs(float(lever[2])) < 1e-6  # the cube rests on a face
    forces = torch.zeros(1, k, 3, dtype=F64)
    forces[0, 0] = tangential * torch.linalg.cross(torch.tensor([0.0, 0.0, 1.0], dtype=F64),
                                                   lever / lever.norm(), dim=-1)
    forces[0, -1, 2] = float(t.mass * -t.gravity[2]) if support is None else support
    return Contacts(obj, obj.clone(), forces, torch.zeros(1, 1, dtype=F64))


def _support(t, state, c, scale: float = 1.0):
    """Apply the passive face to contacts ``c`` in place; returns their world points."""
    (c.obj_points, c.partner_points, c.forces, c.torsion,
     c.support_moment) = face_support(t, state, c, MU, scale)
    return state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1), c.obj_points)


def test_within_its_bound_the_table_stops_the_turn(table_scene):
    _, t, state = table_scene
    bound = MU * t.torsion_radius * float(t.mass * -t.gravity[2])
    half = float(t.object_half[0])
    for push in (0.2 * bound / half, -0.7 * bound / half):  # moments of 0.2 and 0.7 bound
        c = _push(t, state, push)
        world = _support(t, state, c)
        assert abs(float(c.torsion[0, 0])) < bound
        nxt = t.step(state, torch.zeros(1, t.n_joints, dtype=F64), world, c.forces,
                     torque=c.table_torque())
        assert abs(float(nxt.omega[0, 2])) < 1e-9
        # spinning already: the table also stops a slow turn within its bound
        spinning = dataclasses.replace(state, omega=torch.tensor([[0.0, 0.0, 0.05]], dtype=F64))
        world = _support(t, spinning, c)
        nxt = t.step(spinning, torch.zeros(1, t.n_joints, dtype=F64), world, c.forces,
                     torque=c.table_torque())
        assert abs(float(nxt.omega[0, 2])) < 1e-9


def test_a_proposed_table_friction_off_the_centre_turns_nothing(table_scene):
    """The table pair's own tangential force, proposed at a bottom corner, is replaced by the
    passive friction (none: nothing else pushes), so the cube neither slides nor turns."""
    _, t, state = table_scene
    c = _push(t, state, 0.0)
    half = float(t.object_half[0])
    c.obj_points[0, -1] = torch.tensor([half, half, -half], dtype=F64)
    c.forces[0, -1, :2] = torch.tensor([0.1, -0.1], dtype=F64)
    world = _support(t, state, c)
    assert float(c.forces[0, -1, :2].abs().max()) < 1e-4  # what stops the settled drift
    nxt = t.step(state, torch.zeros(1, t.n_joints, dtype=F64), world, c.forces,
                 torque=c.table_torque())
    assert float(nxt.omega[0].norm()) < 1e-9 and float(nxt.vel[0, :2].norm()) < 1e-9


def test_beyond_its_bound_the_cube_turns_against_the_full_friction(table_scene):
    """A push whose moment is twice the bound turns the cube, the table resisting with the
    whole bound; the Coulomb ``slip`` term of that turn is then zero, and a lifted cube (no
    table force) gets no torsion at all."""
    _, t, state = table_scene
    weight = float(t.mass * -t.gravity[2])
    bound = MU * t.torsion_radius * weight
    half = float(t.object_half[0])
    c = _push(t, state, 2.0 * bound / half)
    world = _support(t, state, c)
    assert float(c.torsion[0, 0]) == pytest.approx(-bound, rel=1e-9)
    nxt = t.step(state, torch.zeros(1, t.n_joints, dtype=F64), world, c.forces,
                 torque=c.table_torque())
    assert float(nxt.omega[0, 2]) > 0.0
    w = Weights()
    res = step_residuals(t, state, nxt, torch.zeros(1, t.n_joints, dtype=F64), c, None, None,
                         w, 1.0, friction_model="coulomb")
    spin = float(res["slip"][0, -1])
    # each of its two parts is w.slip x bound x turn; they cancel up to the smooth |s|
    part = w.slip * bound * float(nxt.omega[0, 2]) * t.dt
    assert abs(spin) < 1e-5 * part
    c0 = _push(t, state, 2.0 * bound / half, support=0.0)
    _, _, _, tors0, tip0 = face_support(t, state, c0, MU)
    assert float(tors0.abs().max()) == 0.0 and float(tip0.abs().max()) == 0.0


def test_the_face_holds_a_tipping_push_up_to_its_edge(table_scene):
    """A horizontal push at the top face's centre tips the cube about a horizontal axis
    (a moment of ``half x`` the push): the face's pressure holds it still while that is below
    ``f_n x half``, and resists with exactly that moment beyond (the cube then tips). A
    downward push on a side face's centre never tips it: the table's pressure grows with it."""
    _, t, state = table_scene
    half = float(t.object_half[0])
    weight = float(t.mass * -t.gravity[2])
    zero = torch.zeros(1, t.n_joints, dtype=F64)
    for push, tips in ((0.3 * weight, False), (3.0 * weight, True)):
        c = _push(t, state, 0.0)
        c.obj_points[0, 0] = torch.tensor([0.0, 0.0, half], dtype=F64)  # top face centre
        c.forces[0, 0] = torch.tensor([push, 0.0, 0.0], dtype=F64)
        c.forces[0, -1, :2] = 0.0
        world = _support(t, state, c)
        nxt = t.step(state, zero, world, c.forces, torque=c.table_torque())
        tilt = float(nxt.omega[0, :2].norm())
        if tips:
            assert tilt > 1e-3
            assert float(c.support_moment[0, :2].norm()) == pytest.approx(half * weight,
                                                                         rel=1e-9)
        else:
            assert tilt < 1e-9
        assert float(c.support_moment[0, 2]) == 0.0
    c = _push(t, state, 0.0)
    c.forces[0, 0, 2] = -3.0 * weight
    c.forces[0, -1, 2] = 4.0 * weight
    world = _support(t, state, c)
    nxt = t.step(state, zero, world, c.forces, torque=c.table_torque())
    assert float(nxt.omega[0, :2].norm()) < 1e-9


def test_the_ramp_scales_the_torsion_bound(table_scene, monkeypatch):
    """``passive_face_ramp``: the torsion's bound is scaled (``torsion_scale``), and training
    passes the consistency weight as that scale while the held-out loss uses the full bound."""
    import trainers.contact_gn.trainer as module

    _, t, state = table_scene
    bound = MU * t.torsion_radius * float(t.mass * -t.gravity[2])
    half = float(t.object_half[0])
    c = _push(t, state, 2.0 * bound / half)
    _, _, _, tors, _ = face_support(t, state, c, MU, torsion_scale=0.25)
    assert float(tors[0, 0]) == pytest.approx(-0.25 * bound, rel=1e-9)
    seen = []
    real = module.face_support

    def spy(*args, **kw):
        seen.append(args[4] if len(args) > 4 else kw.get("torsion_scale", 1.0))
        return real(*args, **kw)

    monkeypatch.setattr(module, "face_support", spy)
    tr = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2, hidden=(8,),
                       test_rollouts=2, table_torsion=True, passive_face=True,
                       passive_face_ramp=True, consistency_start=0.1, updates=1,
                       test_every_updates=1)
    tr.fit(ENV, trainers.Budget(seconds=60), seed=0, progress=False)
    assert seen and min(seen) == pytest.approx(0.1) and max(seen) == 1.0
    with pytest.raises(ValueError, match="set passive_face=true too"):
        trainers.make("contact_gn", table_torsion=True, passive_face_ramp=True)


def test_passive_face_is_refused_without_the_table_torsion(tmp_path):
    with pytest.raises(ValueError, match="set table_torsion=true too"):
        trainers.make("contact_gn", passive_face=True)
    env = gym.make("dexenvs/CubeFlipZ-v1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="resting on the table"):
        template_for(env.unwrapped, LINKS.get("CubeFlipZ", ("rh_ffdistal",)), "float64",
                     table_torsion=True, passive_face=True)
    env.close()


@pytest.mark.parametrize("creep", [False, True], ids=["rigid", "table_creep"])
def test_a_passive_face_policy_trains_saves_and_acts(tmp_path, creep):
    tr = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=3, hidden=(8,),
                       test_rollouts=2, table_torsion=True, passive_face=True,
                       table_creep=creep, friction_model="coulomb", updates=2)
    policy = tr.fit(ENV, trainers.Budget(seconds=60), seed=0, progress=False)
    assert (tr.template.table_creep is not None) == creep
    loaded = trainers.load_policy(policy.save(tmp_path / "p"))
    assert loaded.passive_face and loaded.table_creep == creep
    env = gym.make(ENV)
    obs, _ = env.reset(seed=1)
    loaded.bind(env.unwrapped)
    loaded.reset()
    assert loaded.template.passive_face
    assert (loaded.template.table_creep is not None) == creep
    for _ in range(2):
        obs, *_ = env.step(loaded.act(obs))
    assert np.all(np.isfinite(obs))
    env.close()


def test_link_torsion_outputs_are_not_read_as_the_table_torsion():
    """With ``table_torsion`` and ``link_torsion`` both on (and no passive face to replace
    the table's moment), each group of outputs drives its own moment: a link's torsion
    output once also turned the table's torsion, as the latter read every output after the
    pairs' nine."""
    from trainers.contact_gn.trainer import decode, encode, n_outputs, n_torsions

    env = gym.make(ENV)
    try:
        env.reset(seed=3)
        u = env.unwrapped
        t = template_for(u, LINKS["CubeTwoFinger"], "float64", table_torsion=True,
                         link_torsion=True)
        state = t.initial_state(u.data.qpos[None], u.data.qvel[None])
    finally:
        env.close()
    n, k = t.n_joints, t.n_pairs
    _, anchors = encode(t, state, torch.zeros(1, 3, dtype=F64), torch.tensor([[1.0, 0, 0, 0]],
                                                                             dtype=F64))
    out = torch.zeros(1, n_outputs(t, "proposed"), dtype=F64)
    first_link = n + 9 * k + n_torsions(t)
    out[0, first_link:] = 1.0  # every link's torsion, no table torsion
    _, c = decode(t, out, state, 0.1, 2.0, anchors)
    assert c.torsion.shape == (1, t.table_pairs)
    assert float(c.torsion.abs().max()) == 0.0
    assert float(c.link_torsion.abs().min()) > 0.0
    out[0, first_link:] = 0.0
    out[0, n + 9 * k] = 1.0  # the table's torsion alone
    _, c = decode(t, out, state, 0.1, 2.0, anchors)
    assert float(c.torsion[0, 0]) > 0.0 and float(c.link_torsion.abs().max()) == 0.0


# ----------------------------------------------- table_creep: MuJoCo's soft friction creeps
@pytest.fixture(scope="module")
def scenes(table_scene):
    """The passive-face scene with a ``table_creep`` template beside the rigid one."""
    u, rigid, _ = table_scene
    qpos = u.data.qpos.copy()
    creep = template_for(u, LINKS["CubeTwoFinger"], "float64", table_torsion=True,
                         passive_face=True, table_creep=True)
    assert np.array_equal(u.data.qpos, qpos)  # measured on a copy
    state = creep.initial_state(u.data.qpos[None], u.data.qvel[None])
    return u, rigid, creep, state


def test_mujoco_creeps_below_the_bound(scenes):
    """The measured law: a rate proportional to the load at light loads, growing faster than
    the load towards the bound, never zero below it."""
    _, _, t, _ = scenes
    for name in ("torsion", "slide"):
        c = t.table_creep[name]
        assert c.k > 0 and c.mu_model == pytest.approx(1.0)
        assert all(r > 0 for r in c.rates)
        assert c.rates[-1] > 3 * c.rates[0]
        assert all(b >= a for a, b in zip(c.profile, c.profile[1:], strict=False))
        assert c.profile[0] == pytest.approx(1.0)
        assert c.profile[-1] > 1.5  # superlinear near the bound
    # rad/s per N m at light loads, CubeTwoFinger's 36 g cube on the table (measured 17.5)
    assert 5.0 < t.table_creep["torsion"].k < 60.0


def test_the_face_turns_the_cube_at_mujocos_creep_rate(scenes):
    """Below the bound the rigid face holds the cube still; with ``table_creep`` it turns at
    the measured rate for that moment (2 % of it: the step's own inertia term)."""
    _, rigid, t, state = scenes
    c = t.table_creep["torsion"]
    weight = float(t.mass * -t.gravity[2])
    for frac, measured in zip(c.fractions, c.rates, strict=True):
        moment = frac * c.mu_model * t.torsion_radius * weight
        if moment >= MU * t.torsion_radius * weight:
            continue  # the template's own bound (its friction, 0.8) comes first
        assert abs(template_spin(rigid, state, moment)) < 1e-9
        assert template_spin(t, state, moment) == pytest.approx(measured, rel=0.02)
        assert template_spin(t, state, -moment) == pytest.approx(-measured, rel=0.02)


def test_the_turn_grows_with_the_moment_through_the_bound(scenes):
    """No step down where the creep meets Coulomb sliding: the spin after a step is
    continuous and increasing in the moment, from rest to twice the bound."""
    _, _, t, state = scenes
    bound = MU * t.torsion_radius * float(t.mass * -t.gravity[2])
    spins = [template_spin(t, state, f * bound) for f in np.linspace(0.0, 2.0, 81)]
    assert spins[0] == pytest.approx(0.0, abs=1e-9)  # the settled state's own drift
    assert all(b >= a - 1e-9 for a, b in zip(spins, spins[1:], strict=False))
    assert max(abs(b - a) for a, b in zip(spins, spins[1:], strict=False)) < 0.1 * spins[-1]


def test_table_creep_needs_the_passive_face(scenes):
    u = scenes[0]
    with pytest.raises(ValueError, match="passive_face"):
        template_for(u, LINKS["CubeTwoFinger"], "float64", table_torsion=True,
                     table_creep=True)
    with pytest.raises(ValueError, match="passive_face"):
        ContactGNConfig(table_creep=True)


def test_measure_creep_refuses_a_hinged_object():
    env = gym.make("dexenvs/WheelTurn-v1")
    env.reset(seed=0)
    u = env.unwrapped
    m = u.model
    wheel = next(b for b in range(m.nbody) if "wheel" in m.body(b).name
                 and int(m.body_jntadr[b]) >= 0)
    with pytest.raises(ValueError, match="free object"):
        measure_creep(m, u.data, wheel, 0.01, 20)
    env.close()


def test_the_table_creep_script_prints_mujoco_and_the_template(capsys):
    from leaderboards.table_creep import main

    assert main(["--yaws", "0"]) == 0
    out = capsys.readouterr().out
    rows = [ln.split() for ln in out.splitlines()[2:]]
    lines = {(r[0] if r[0] == "template" else r[1]): (r[1:9] if r[0] == "template" else r[2:10])
             for r in rows}
    assert set(lines) == {"torsion", "slide", "template"}
    # below the template's own bound (0.8 of MuJoCo's) its face creeps as MuJoCo measured
    for mujoco_rate, template_rate in list(zip(lines["torsion"], lines["template"],
                                               strict=True))[:5]:
        assert float(template_rate) == pytest.approx(float(mujoco_rate), rel=0.05)
    assert main(["--env", "NoSuchEnv-v0"]) == 2
