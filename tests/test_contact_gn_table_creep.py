"""The creep of MuJoCo's soft friction under the template's passive table face
(``table_creep``): measured on the env's model, and reproduced by the face for sub-bound loads."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import gymnasium as gym  # noqa: E402

import dexenvs  # noqa: E402,F401
from trainers.contact_gn.creep import measure_creep  # noqa: E402
from trainers.contact_gn.residuals import Contacts, Weights  # noqa: E402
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
def scenes():
    env = gym.make(ENV)
    env.reset(seed=3)
    u = env.unwrapped
    qpos = u.data.qpos.copy()
    kw = dict(table_torsion=True, passive_face=True)
    rigid = template_for(u, LINKS["CubeTwoFinger"], "float64", **kw)
    creep = template_for(u, LINKS["CubeTwoFinger"], "float64", table_creep=True, **kw)
    assert np.array_equal(u.data.qpos, qpos)  # measured on a copy
    state = creep.initial_state(u.data.qpos[None], u.data.qvel[None])
    yield u, rigid, creep, state
    env.close()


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


def _twist(t, state, moment: float):
    """Contacts: the first link pushes across the lever at a side face's centre (a moment of
    ``moment`` about the vertical); the table pair carries the weight."""
    n_links = len(t.link_names)
    k = n_links + 1
    half = float(t.object_half[0])
    obj = torch.zeros(1, k, 3, dtype=F64)
    obj[0, 0] = torch.tensor([half, 0.0, 0.0])
    obj[0, -1] = torch.tensor([0.0, 0.0, -half])
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1), obj)
    lever = world[0, 0] - state.pos[0]
    forces = torch.zeros(1, k, 3, dtype=F64)
    forces[0, 0] = (moment / half) * torch.linalg.cross(
        torch.tensor([0.0, 0.0, 1.0], dtype=F64), lever / lever.norm(), dim=-1)
    forces[0, -1, 2] = float(t.mass * -t.gravity[2])
    return Contacts(obj, obj.clone(), forces, torch.zeros(1, 1, dtype=F64))


def _spin_after(t, state, moment: float) -> float:
    c = _twist(t, state, moment)
    (c.obj_points, c.partner_points, c.forces, c.torsion,
     c.support_moment) = face_support(t, state, c, MU)
    world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1), c.obj_points)
    nxt = t.step(state, torch.zeros(1, t.n_joints, dtype=F64), world, c.forces,
                 torque=c.table_torque())
    return float(nxt.omega[0, 2])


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
        assert abs(_spin_after(rigid, state, moment)) < 1e-9
        assert _spin_after(t, state, moment) == pytest.approx(measured, rel=0.02)
        assert _spin_after(t, state, -moment) == pytest.approx(-measured, rel=0.02)


def test_the_turn_grows_with_the_moment_through_the_bound(scenes):
    """No step down where the creep meets Coulomb sliding: the spin after a step is
    continuous and increasing in the moment, from rest to twice the bound."""
    _, _, t, state = scenes
    bound = MU * t.torsion_radius * float(t.mass * -t.gravity[2])
    spins = [_spin_after(t, state, f * bound) for f in np.linspace(0.0, 2.0, 81)]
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


def test_a_table_creep_policy_trains_saves_and_acts(tmp_path):
    import trainers

    tr = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=3, hidden=(8,),
                       test_rollouts=2, table_torsion=True, passive_face=True,
                       table_creep=True, friction_model="coulomb", updates=2)
    policy = tr.fit(ENV, trainers.Budget(seconds=60), seed=0, progress=False)
    assert tr.template.table_creep is not None
    loaded = trainers.load_policy(policy.save(tmp_path / "p"))
    assert loaded.table_creep
    env = gym.make(ENV)
    obs, _ = env.reset(seed=1)
    loaded.bind(env.unwrapped)
    loaded.reset()
    assert loaded.template.table_creep is not None
    for _ in range(2):
        obs, *_ = env.step(loaded.act(obs))
    assert np.all(np.isfinite(obs))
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
