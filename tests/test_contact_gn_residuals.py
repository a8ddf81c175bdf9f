"""Residual terms of the contact-proposal trainer (:mod:`trainers.contact_gn.residuals`): each is
zero on a hand-built physically consistent configuration and positive on one violating it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
from trainers.contact_gn.residuals import (  # noqa: E402
    Contacts,
    Weights,
    orientation_error,
    step_residuals,
    task_residuals,
)
from trainers.contact_gn.template import State, TemplateModel  # noqa: E402

LINKS = ["rh_ffdistal", "rh_thdistal"]
F64 = torch.float64


@pytest.fixture(scope="module")
def parts(hand_model):
    m, joints = hand_model
    probe = TemplateModel(m, joints, LINKS, "cube", table_z=None)
    q0 = 0.5 * (probe.q_low + probe.q_high)
    link_pos, _ = probe.link_poses(q0[None])
    table_z = float(link_pos[0, :, 2].min()) - 0.2  # well below every link
    t = TemplateModel(m, joints, LINKS, "cube", table_z=table_z)
    t.dt = 0.04
    return t, q0, link_pos[0]


def _resting(t, q0, link_pos):
    """The cube resting on the table 0.5 m from the links, the table carrying its weight,
    the links proposing points on their surfaces with zero force."""
    h = float(t.object_half[0])
    centre = link_pos.mean(0) + torch.tensor([0.5, 0.0, 0.0], dtype=F64)
    pos = torch.stack([centre[0], centre[1], torch.tensor(t.table_z + h, dtype=F64)])[None]
    state = State(q=q0[None].clone(), pos=pos, quat=torch.tensor([[1.0, 0, 0, 0]], dtype=F64),
                  vel=torch.zeros(1, 3, dtype=F64), omega=torch.zeros(1, 3, dtype=F64))
    obj = torch.tensor([[[h, 0, 0], [-h, 0, 0], [0, 0, -h]]], dtype=F64)
    partner = []
    for shapes in t.link_shapes:
        s = shapes[0]  # the distal capsule: a point on its side
        partner.append(s.pos + s.mat @ np.array([s.size[0], 0.0, 0.0]))
    partner.append([float(pos[0, 0]), float(pos[0, 1]), t.table_z])
    forces = torch.zeros(1, 3, 3, dtype=F64)
    forces[0, 2, 2] = -t.mass * float(t.gravity[2])
    contacts = Contacts(obj, torch.tensor(np.array(partner), dtype=F64)[None], forces)
    return state, contacts, torch.zeros(1, t.n_joints, dtype=F64)


DEFAULT = Weights()


def _terms(t, state, contacts, qdot, goal_pos=None, goal_quat=None, weights=DEFAULT):
    pts = state.pos.unsqueeze(1) + contacts.obj_points  # identity orientation in these tests
    nxt = t.step(state, qdot, pts, contacts.forces)
    gp = nxt.pos.detach() if goal_pos is None else goal_pos
    gq = nxt.quat.detach() if goal_quat is None else goal_quat
    return step_residuals(t, state, nxt, qdot, contacts, gp, gq, weights)


def _norms(terms):
    return {k: float(v.abs().max()) for k, v in terms.items()}


def test_every_term_vanishes_on_a_consistent_configuration(parts):
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    norms = _norms(_terms(t, state, contacts, qdot))
    assert set(norms) == {"gap_force", "force", "overlap", "table", "cone", "outside", "slip",
                          "joint_limit", "command", "task_pos", "task_rot"}
    for name, value in norms.items():
        if name == "force":  # the table carries the weight: only the regulariser is non-zero
            assert value == pytest.approx(Weights().force * t.mass * 9.81, rel=1e-6)
        else:
            assert value < 1e-9, (name, value)
    # with no forces at all (free flight) the force term vanishes too
    free = Contacts(contacts.obj_points, contacts.partner_points,
                    torch.zeros_like(contacts.forces))
    assert _norms(_terms(t, state, free, qdot))["force"] == 0.0


def _violate(name, t, state, contacts, qdot, link_pos):
    obj, partner, forces = (contacts.obj_points.clone(), contacts.partner_points.clone(),
                            contacts.forces.clone())
    q, pos = state.q.clone(), state.pos.clone()
    if name == "gap_force":
        partner[0, 2, 0] += 0.01             # the table point 1 cm off the cube's point
    elif name == "force":
        forces[0, 0] = torch.tensor([0.0, 0.0, 0.5])
    elif name == "overlap":
        pos = link_pos[0:1].clone()          # the cube around the first fingertip
    elif name == "cone":
        forces[0, 2, 0] = 2.0 * forces[0, 2, 2]  # far more tangential than the cone allows
    elif name == "outside":
        obj[0, 0, 0] = 0.05                  # 3 cm outside the 2 cm half-size cube
    elif name == "slip":
        obj[0, 0] = torch.tensor([0.0, 0.0, -float(t.object_half[2])])
        forces[0, 0] = torch.tensor([0.0, 0.0, 0.3])  # the finger pushes while it moves
        qdot = torch.full_like(qdot, 0.5)
    elif name == "joint_limit":
        q = t.q_high[None] + 0.2
    elif name == "command":
        qdot = torch.full_like(qdot, 0.3)
    state = dataclasses.replace(state, q=q, pos=pos)
    return state, Contacts(obj, partner, forces), qdot


@pytest.mark.parametrize("name", ["gap_force", "force", "overlap", "table", "cone", "outside",
                                  "slip", "joint_limit", "command", "task_pos", "task_rot"])
def test_each_term_is_positive_on_a_configuration_violating_it(parts, name):
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    state, contacts, qdot = _violate(name, t, state, contacts, qdot, link_pos)
    goal_pos = goal_quat = None
    old = t.table_z
    if name == "table":
        t.table_z = float(link_pos[:, 2].max()) + 0.01  # the table top above the fingertips
    try:
        if name == "task_pos":
            goal_pos = state.pos + torch.tensor([[0.05, 0.0, 0.0]], dtype=F64)
        if name == "task_rot":
            goal_quat = torch.tensor([[np.cos(0.3), 0.0, 0.0, np.sin(0.3)]], dtype=F64)
        norms = _norms(_terms(t, state, contacts, qdot, goal_pos, goal_quat))
    finally:
        t.table_z = old
    assert norms[name] > 1e-3, norms


def test_orientation_error_is_sign_invariant_and_zero_only_at_the_goal():
    q = torch.tensor([[np.cos(0.2), np.sin(0.2), 0.0, 0.0]], dtype=F64)
    assert torch.allclose(orientation_error(q, q), torch.zeros(1, 3, dtype=F64), atol=1e-15)
    assert torch.allclose(orientation_error(-q, q), torch.zeros(1, 3, dtype=F64), atol=1e-15)
    ident = torch.tensor([[1.0, 0, 0, 0]], dtype=F64)
    assert float(orientation_error(q, ident).norm()) == pytest.approx(np.sin(0.2))


def test_the_consistency_scale_multiplies_only_the_physical_terms(parts):
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    state, contacts, qdot = _violate("outside", t, state, contacts, qdot, link_pos)
    qdot = torch.full_like(qdot, 0.3)
    pts = state.pos.unsqueeze(1) + contacts.obj_points
    nxt = t.step(state, qdot, pts, contacts.forces)
    full = step_residuals(t, state, nxt, qdot, contacts, None, None, Weights(), 1.0)
    tenth = step_residuals(t, state, nxt, qdot, contacts, None, None, Weights(), 0.1)
    assert torch.allclose(tenth["outside"], 0.1 * full["outside"])
    assert torch.equal(tenth["command"], full["command"])


def _sliding(t, q0, link_pos, along: float):
    """The resting cube sliding at 1 m/s along +x on the table, whose friction is at the
    cone's edge: against the motion (``along=-1``) or with it (``along=+1``). (At 1 m/s the
    friction impulse of one 40 ms step, 0.31 m/s, leaves it sliding the same way.) The support
    point sits ``-along * mu * h`` off the bottom face's centre, where the friction's torque
    about the centre is balanced by the weight's, so the cube does not tip."""
    state, contacts, qdot = _resting(t, q0, link_pos)
    state = dataclasses.replace(state, vel=torch.tensor([[1.0, 0.0, 0.0]], dtype=F64))
    forces, obj = contacts.forces.clone(), contacts.obj_points.clone()
    partner = contacts.partner_points.clone()
    forces[0, 2, 0] = along * DEFAULT.friction * forces[0, 2, 2]
    shift = -along * DEFAULT.friction * float(t.object_half[0])
    obj[0, 2, 0] += shift
    partner[0, 2, 0] += shift
    return state, Contacts(obj, partner, forces), qdot


def _slip(t, state, contacts, qdot, model):
    pts = state.pos.unsqueeze(1) + contacts.obj_points
    nxt = t.step(state, qdot, pts, contacts.forces)
    terms = step_residuals(t, state, nxt, qdot, contacts, nxt.pos.detach(),
                           nxt.quat.detach(), DEFAULT, friction_model=model)
    return float(terms["slip"].abs().max()), float(terms["cone"].abs().max())


def test_coulomb_slip_allows_sliding_against_friction_at_the_cone_edge(parts):
    t, q0, link_pos = parts
    state, contacts, qdot = _sliding(t, q0, link_pos, along=-1.0)
    coulomb, cone = _slip(t, state, contacts, qdot, "coulomb")
    stick, _ = _slip(t, state, contacts, qdot, "stick")
    assert cone < 1e-6
    assert coulomb < 1e-5       # Coulomb's law: sliding with kinetic friction is consistent
    assert stick > 1e-2         # the stick model forbids any sliding under a force
    # friction pushing the cube along its motion (a static partner dragging it) is not
    state, contacts, qdot = _sliding(t, q0, link_pos, along=1.0)
    assert _slip(t, state, contacts, qdot, "coulomb")[0] > 1e-2
    # nor is sliding with friction inside the cone (it would stick)
    state, contacts, qdot = _sliding(t, q0, link_pos, along=-0.3)
    assert _slip(t, state, contacts, qdot, "coulomb")[0] > 1e-3


def _spinning(t, q0, link_pos, spin: float, torsion: float):
    """The resting cube turning about the vertical at ``spin`` rad/s, its table pair carrying
    its weight and proposing the moment ``torsion`` (a fraction of the bound ``mu r f_n``,
    signed: negative opposes a positive spin). At 40 rad/s the bound's impulse over one 40 ms
    step (about 33 rad/s for the 36 g cube) leaves it turning the same way."""
    state, contacts, qdot = _resting(t, q0, link_pos)
    state = dataclasses.replace(state, omega=torch.tensor([[0.0, 0.0, spin]], dtype=F64))
    bound = DEFAULT.friction * t.torsion_radius * float(contacts.forces[0, 2, 2])
    tau = torch.tensor([[torsion * bound]], dtype=F64)
    return state, dataclasses.replace(contacts, torsion=tau), qdot


def _torsion_terms(t, state, contacts, qdot, model):
    pts = state.pos.unsqueeze(1) + contacts.obj_points
    nxt = t.step(state, qdot, pts, contacts.forces, torque=contacts.torque())
    terms = step_residuals(t, state, nxt, qdot, contacts, nxt.pos.detach(),
                           nxt.quat.detach(), DEFAULT, friction_model=model)
    return nxt, float(terms["slip"].abs().max()), float(terms["cone"].abs().max())


def test_table_torsion_follows_coulombs_law_for_a_turning_face(parts):
    t, q0, link_pos = parts
    h = float(t.object_half[0])
    assert t.torsion_radius == pytest.approx(np.sqrt(2.0) * h)  # the face's corners
    # at rest, a moment inside its bound is consistent under either friction model
    for model in ("stick", "coulomb"):
        state, contacts, qdot = _spinning(t, q0, link_pos, spin=0.0, torsion=0.0)
        nxt, slip, cone = _torsion_terms(t, state, contacts, qdot, model)
        assert slip < 1e-9 and cone < 1e-9, (model, slip, cone)
    # turning with the moment at its bound against the turn: Coulomb's law holds
    state, contacts, qdot = _spinning(t, q0, link_pos, spin=40.0, torsion=-1.0)
    nxt, slip, cone = _torsion_terms(t, state, contacts, qdot, "coulomb")
    assert 0.0 < float(nxt.omega[0, 2]) < 40.0  # it slows the turn
    assert slip < 1e-6 and cone < 1e-6, (slip, cone)
    assert _torsion_terms(t, state, contacts, qdot, "stick")[1] > 1e-3  # stick: no turning
    # ... but not a moment inside the bound (it would stick), nor one along the turn
    for torsion in (-0.3, 1.0):
        state, contacts, qdot = _spinning(t, q0, link_pos, spin=40.0, torsion=torsion)
        assert _torsion_terms(t, state, contacts, qdot, "coulomb")[1] > 1e-3, torsion
    # and a moment beyond the bound leaves the cone
    state, contacts, qdot = _spinning(t, q0, link_pos, spin=40.0, torsion=-2.0)
    assert _torsion_terms(t, state, contacts, qdot, "coulomb")[2] > 1e-3


def test_a_pure_moment_turns_the_free_cube_as_euler_says(parts):
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    contacts = dataclasses.replace(contacts, torsion=torch.tensor([[0.002]], dtype=F64))
    pts = state.pos.unsqueeze(1) + contacts.obj_points
    nxt = t.step(state, qdot, pts, contacts.forces, torque=contacts.torque())
    izz = float(t.inertia[2, 2])
    assert float(nxt.omega[0, 2]) == pytest.approx(t.dt * 0.002 / izz, rel=1e-9)
    assert float(nxt.omega[0, :2].abs().max()) < 1e-12


def test_the_reach_term_is_off_by_default_and_measures_each_links_gap(parts):
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    assert "reach" not in _terms(t, state, contacts, qdot)
    w = dataclasses.replace(DEFAULT, reach=10.0)
    gap = _terms(t, state, contacts, qdot, weights=w)["reach"].reshape(len(LINKS), 3) / 10.0
    # the cube sits 0.5 m along +x from the links' mean: each gap is under that, less the
    # cube's half width and the links' radii, and points from the link to the cube
    dist = gap.norm(dim=-1)
    assert torch.all((dist > 0.4) & (dist < 0.5)), dist
    assert torch.all(gap[:, 0] > 0.3)


def test_overlap_margin_forgives_that_depth_of_the_links(parts):
    """``overlap_margin`` takes its depth off every link sample's penetration: the deepest
    overlap falls by exactly the margin, and a margin deeper than it leaves none."""
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    state, contacts, qdot = _violate("overlap", t, state, contacts, qdot, link_pos)
    w = Weights()
    deepest = _norms(_terms(t, state, contacts, qdot))["overlap"] / w.overlap
    assert deepest > 1e-3
    half = dataclasses.replace(w, overlap_margin=0.5 * deepest)
    assert _norms(_terms(t, state, contacts, qdot, weights=half))["overlap"] == pytest.approx(
        w.overlap * 0.5 * deepest, rel=1e-9)
    deep = dataclasses.replace(w, overlap_margin=1.01 * deepest)
    assert _norms(_terms(t, state, contacts, qdot, weights=deep))["overlap"] == 0.0


def test_the_spin_term_is_off_by_default_and_counts_only_speed_above_its_limit(parts):
    """``spin`` is the object's angular speed at the step reached, less ``spin_limit``, where
    positive: absent by default, zero for a slow turn, the excess (times the weight) for a
    fast one."""
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    assert "spin" not in _terms(t, state, contacts, qdot)
    w = dataclasses.replace(DEFAULT, spin=10.0, spin_limit=3.0)

    def spin(omega):
        turning = dataclasses.replace(state, omega=torch.tensor([omega], dtype=F64))
        return float(_terms(t, turning, contacts, qdot, weights=w)["spin"].abs().max())

    assert spin([0.0, 0.0, 0.0]) == 0.0
    assert spin([0.0, 2.0, 2.0]) == 0.0            # 2.83 rad/s: under the limit
    # 5 rad/s about z (the table's friction torque and gravity change it by far less in a step)
    assert spin([0.0, 0.0, 5.0]) == pytest.approx(10.0 * 2.0, rel=1e-2)


def test_the_spin_change_term_is_off_by_default_and_weighs_the_step_s_change_of_turn(parts):
    """``spin_change`` is the change of the object's angular velocity over the step (times the
    weight): absent by default, zero for a steady turn that the step keeps, and the step's
    whole change for a turn the table stops (the kick-stop pattern of the template's plans);
    refused without the step's start."""
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    assert "spin_change" not in _terms(t, state, contacts, qdot)
    w = dataclasses.replace(DEFAULT, spin_change=2.0)
    assert float(_terms(t, state, contacts, qdot, weights=w)["spin_change"].abs().max()) == 0.0
    turning = dataclasses.replace(state, omega=torch.tensor([[0.0, 0.0, 4.0]], dtype=F64))
    # a steady turn: the contacts' forces hold no moment, so the step keeps the 4 rad/s
    assert float(_terms(t, turning, contacts, qdot, weights=w)["spin_change"].abs().max()
                 ) == pytest.approx(0.0, abs=1e-9)
    # a step that stops that turn (as the template's face does within a step)
    stopped = dataclasses.replace(turning, omega=torch.zeros(1, 3, dtype=F64))
    gp, gq = stopped.pos.detach(), stopped.quat.detach()
    r = step_residuals(t, turning, stopped, qdot, contacts, gp, gq, w)["spin_change"]
    assert r.detach().numpy() == pytest.approx(np.array([[0.0, 0.0, -8.0]]), abs=1e-12)
    with pytest.raises(ValueError, match="start state"):
        task_residuals(t, stopped, qdot, None, None, w)


def test_the_edge_term_prices_a_link_force_near_an_edge_of_the_box(parts):
    """``edge`` is each link's force times how far its point lies within ``edge_margin`` of
    the nearest edge of its face: absent by default, zero for a push at a face's centre or
    for no force at an edge, the whole margin at an edge and the rest of it nearer in."""
    t, q0, link_pos = parts
    state, contacts, qdot = _resting(t, q0, link_pos)
    assert "edge" not in _terms(t, state, contacts, qdot)
    h = float(t.object_half[0])
    w = dataclasses.replace(DEFAULT, edge=1000.0, edge_margin=0.005)

    def edge(point, force):
        obj = contacts.obj_points.clone()
        obj[0, 0] = torch.tensor(point, dtype=F64)
        f = contacts.forces.clone()
        f[0, 0] = torch.tensor([-force, 0.0, 0.0], dtype=F64)
        c = dataclasses.replace(contacts, obj_points=obj, forces=f)
        return _terms(t, state, c, qdot, weights=w)["edge"][0].detach().numpy()

    assert edge([h, 0.0, 0.0], 0.2) == pytest.approx([0.0, 0.0], abs=1e-12)  # face centre
    assert edge([h, h, 0.0], 0.0) == pytest.approx([0.0, 0.0], abs=1e-5)     # no force
    assert edge([h, h, 0.0], 0.2)[0] == pytest.approx(1000.0 * 0.005 * 0.2, rel=1e-6)
    # 2 mm in from the edge along the face, far from the other edges: 3 mm of the margin
    assert edge([h, h - 0.002, 0.0], 0.2)[0] == pytest.approx(1000.0 * 0.003 * 0.2, rel=1e-6)


def test_the_edge_weight_is_refused_for_an_object_that_is_not_one_box():
    """WheelTurn's wheel has no box edges: the trainer says so when it sets up, before any
    rollout."""
    import trainers

    with pytest.raises(ValueError, match="is not one box"):
        trainers.make("contact_gn", weights={"edge": 10.0}, pool=2, batch=2, horizon=2,
                      hidden=(8,), test_rollouts=2).fit(
            "dexenvs/WheelTurn-v1", trainers.Budget(seconds=1), seed=0, progress=False)
