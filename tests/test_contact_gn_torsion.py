"""``contact_gn``'s ``link_torsion`` option: each link pair also proposes a moment about its
contact normal, MuJoCo's condim-4 torsional friction, which a pinch about a line off the
object's centre of mass needs to hold it still."""

from __future__ import annotations

import dataclasses

import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from trainers.contact_gn.residuals import Contacts, Weights, step_residuals  # noqa: E402
from trainers.contact_gn.trainer import (  # noqa: E402
    DEFAULT_LINKS,
    LINKS,
    _task_name,
    balance_forces,
    n_outputs,
    template_for,
    wrench_index,
)

ENV = "dexenvs/CubeGrasp-v2"
F64 = torch.float64
FF, TH = 0, 4  # rh_ffdistal and rh_thdistal in CubeGrasp's links


@pytest.fixture(scope="module")
def pinch(scene):
    """``(template with link_torsion, state lifted 10 cm, object points, inward normals)``:
    the first finger on the cube's +x face and the thumb on its -x face, both 1.5 cm off the
    centre along +y (so the line through them misses the centre of mass); the other links'
    points on the top face."""
    env, _, state = scene
    u = env.unwrapped
    t = template_for(u, LINKS.get(_task_name(ENV), DEFAULT_LINKS), "float64",
                     link_torsion=True)
    lifted = dataclasses.replace(state, pos=state.pos + torch.tensor([0.0, 0.0, 0.1],
                                                                     dtype=F64),
                                 quat=torch.tensor([[1.0, 0, 0, 0]], dtype=F64))
    h = float(t.object_half[0])
    n_links = len(t.link_names)
    obj = torch.zeros(1, t.n_pairs, 3, dtype=F64)
    obj[0, :, 2] = h
    obj[0, FF] = torch.tensor([h, 0.015, 0.0])
    obj[0, TH] = torch.tensor([-h, 0.015, 0.0])
    obj[0, n_links:] = torch.tensor([0.0, 0.0, -h])
    normals = -t.object_shape.normal(obj[:, :n_links])  # identity orientation: world = object
    return t, lifted, obj, normals


def test_the_models_fingertips_have_torsional_friction(pinch, scene):
    t, *_ = pinch
    assert n_outputs(t, "proposed", True) == n_outputs(scene[1], "proposed", True) + 6
    assert wrench_index(t) == wrench_index(scene[1]) + len(t.link_names)
    torch.testing.assert_close(t.link_torsion_mu, torch.full((6,), 0.005, dtype=F64))


def test_only_the_links_moments_hold_a_pinch_off_the_centre(pinch):
    """Carrying the weight with zero moment about the centre needs a moment about the pinch
    line, which forces at two points on it cannot give: the forces-only correction makes it
    with the pairs that do not touch (the other links 5 cm away, the table 10 cm below). With
    the links' moments the correction meets the wrench to 1e-8 with the pinch's two moments,
    within their condim-4 bound for a 2 N squeeze, and the far pairs' forces drop to under a
    third."""
    t, state, obj, normals = pinch
    n_links = len(t.link_names)
    world = state.pos.unsqueeze(1) + obj
    forces = torch.zeros(1, t.n_pairs, 3, dtype=F64)
    forces[0, FF], forces[0, TH] = 2.0 * normals[0, FF], 2.0 * normals[0, TH]
    weight = -t.mass * float(t.gravity[2])
    wrench = torch.tensor([[0.0, 0.0, weight, 0.0, 0.0, 0.0]], dtype=F64)
    gaps = torch.full((1, t.n_pairs), 0.05, dtype=F64)
    gaps[0, FF] = gaps[0, TH] = 0.0
    gaps[0, n_links:] = 0.1  # the table 10 cm below
    far = [i for i in range(t.n_pairs) if i not in (FF, TH)]
    alone = balance_forces(t, state, world, forces, wrench, gaps)
    axes = normals.clone()
    zero = torch.zeros(1, n_links, dtype=F64)
    f2, tau = balance_forces(t, state, world, forces, wrench, gaps,
                             twists=(axes, zero))
    total = torch.cat([f2.sum(1), torch.linalg.cross(world - state.pos.unsqueeze(1), f2,
                                                     dim=-1).sum(1)
                       + (tau.unsqueeze(-1) * axes).sum(1)], -1)
    torch.testing.assert_close(total, wrench, atol=1e-8, rtol=0)
    fn = (f2[:, :n_links] * axes).sum(-1)
    # the far pairs no longer make the moment: they keep little more than their share of
    # the weight
    assert float(f2[0, far].norm(dim=-1).sum()) < 0.3 * float(alone[0, far].norm(dim=-1).sum())
    assert float(f2[0, far].norm(dim=-1).max()) < 0.03 * weight
    for i in (FF, TH):
        assert 0.0 < float(tau[0, i].abs()) <= 0.005 * float(fn[0, i])


def _terms(t, state, obj, normals, spin: float, torsion: float):
    """The residual terms of one step of the pinch squeezing 2 N, each pinching link's moment
    ``torsion`` times its bound (opposite signs about opposite normals: no net moment), the
    cube turning about x at ``spin`` rad/s; nothing else moves."""
    n_links = len(t.link_names)
    state = dataclasses.replace(state, omega=torch.tensor([[spin, 0.0, 0.0]], dtype=F64))
    forces = torch.zeros(1, t.n_pairs, 3, dtype=F64)
    forces[0, FF], forces[0, TH] = 2.0 * normals[0, FF], 2.0 * normals[0, TH]
    tau = torch.zeros(1, n_links, dtype=F64)
    tau[0, FF] = tau[0, TH] = torsion * 0.005 * 2.0
    contacts = Contacts(obj, torch.zeros_like(obj), forces, link_torsion=tau,
                        link_axes=normals)
    qdot = torch.zeros(1, t.n_joints, dtype=F64)
    world = state.pos.unsqueeze(1) + obj
    nxt = t.step(state, qdot, world, forces, torque=contacts.torque())
    terms = step_residuals(t, state, nxt, qdot, contacts, None, None, Weights())
    return nxt, terms["cone"][0, -n_links:], terms["slip"][0, -n_links:]


def test_the_torsion_terms_bound_the_moment_and_forbid_a_turn_under_load(pinch):
    t, state, obj, normals = pinch
    nxt, cone, turn = _terms(t, state, obj, normals, spin=0.0, torsion=0.9)
    torch.testing.assert_close(nxt.omega, torch.zeros_like(nxt.omega), atol=1e-12, rtol=0)
    assert float(cone.abs().max()) < 1e-9 and float(turn.abs().max()) < 1e-9
    _, cone, _ = _terms(t, state, obj, normals, spin=0.0, torsion=1.5)
    assert float(cone[FF]) > 0.5 * 2.0 * 0.4 and float(cone[TH]) > 0.5 * 2.0 * 0.4
    _, _, turn = _terms(t, state, obj, normals, spin=5.0, torsion=0.0)
    # the cube turns about the pinch line under the 2 N squeeze: both pinching links count
    # it, the links without force do not
    assert float(turn[FF].abs()) > 1e-3 and float(turn[TH].abs()) > 1e-3
    others = [i for i in range(len(t.link_names)) if i not in (FF, TH)]
    assert float(turn[others].abs().max()) < 1e-12


def test_a_link_torsion_policy_trains_saves_and_acts(reloaded, refused):
    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, balance=True, link_torsion=True)
    policy = trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    loaded, _ = reloaded(policy, ENV)
    assert loaded.link_torsion is True and loaded.template.link_torsion
    refused(link_torsion=True)
