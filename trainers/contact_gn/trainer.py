"""Trainer ``contact_gn``: a policy network that proposes contacts, trained on the template model
for task goals and physical consistency together (the contact-proposal method).

Per template step the network maps the state features (commanded joint positions, the object's
position relative to the palm and its rotation in the 6-D continuous representation, its
velocity, the goal rotation, the goal offset, and the gap from each contact link's nearest
point to the object) to joint velocity commands and, for every contact pair (each contact link
with the object, the object with the table), a point on the object (object frame), a point on
the partner (link frame; for the table an offset from the object point, projected onto the
table plane) and a force on the object (world frame), each output scaled by ``output_scale``.

Three choices of parametrisation make the optimisation start somewhere useful (all measured on
CubeTwoFinger, see the closing notes of issue 8):

* link pairs propose their points as offsets from the nearest points of link and object
  (:func:`~trainers.contact_gn.residuals.surface_anchors`), not as absolute points: absolute
  points start at the object's centre with zero force, a saddle of the bilinear gap-force and
  torque terms;
* forces are in units of the object's weight (:func:`force_unit`): a 36 g cube under newton
  units made the initial force noise comparable to its weight and the first rollouts chaotic;
* the table pair starts at the bottom face carrying the weight (:func:`resting_bias`).

A batch of randomised rollouts from the env's own reset distribution (training seeds) runs on
:class:`~trainers.contact_gn.template.TemplateModel`; their residuals
(:mod:`trainers.contact_gn.residuals`) are stacked into one vector and minimised with
matrix-free Levenberg-Marquardt (``solver="gn"``), Adam or gradient descent. The consistency
weight ramps from ``consistency_start`` to 1 over the first ``consistency_ramp`` of the budget
(continuation): of the wall-clock budget left after the first update by default, of a fixed
number of steps with ``updates=N``, which makes a run repeatable. Every ``test_every`` seconds (or
``test_every_updates`` steps) the loss of held-out rollouts at full consistency is logged (the
curve ``leaderboards/bench_contact_gn.py`` compares solvers on). No MuJoCo call is made in the
loop.

The object is the task's free cube, or WheelTurn's wheel on its hinge: the template then turns
it about the hinge axis only, its pose comes from the simulator (its stand is a mocap body), the
goal is the wheel turned to the target angle, and there is no table partner or resting support.

``contact_model="penalty"`` is the paper's differentiable-physics baseline instead: the network
outputs joint velocities only and the object moves under soft penalty contacts
(:mod:`trainers.contact_gn.penalty`); the residual is the task, joint-limit and command terms.
It models a free box only, so it refuses WheelTurn.

Deployment (:class:`ContactGNPolicy`, acting in ``joint_pos``): each env step the policy reads
the true state from the env (``bind``), integrates the commanded velocities into joint
targets, and turns each proposed link force into a small position offset of that link into
the object (``f / stiffness``, mapped to joint offsets by the link's Jacobian), because a
kinematic policy never squeezes on its own.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from dexenvs.harness.safety import ARM_ACCELERATION_LIMIT, HAND_ACCELERATION_LIMIT
from trainers.api import BasePolicy, CheckpointError, Trainer, logger, register

COMMAND_MARGIN = 0.7
"""Fraction of the harness's joint speed and acceleration limits the commands may use."""

LINKS = {
    "CubeTwoFinger": ("rh_ffdistal", "rh_thdistal"),
    "CubeGrasp": ("rh_ffdistal", "rh_mfdistal", "rh_rfdistal", "rh_lfdistal", "rh_thdistal",
                  "rh_palm"),
    # the wheel is turned with the fingers (the palm above the wheel plane stays clear)
    "WheelTurn": ("rh_ffdistal", "rh_mfdistal", "rh_rfdistal", "rh_lfdistal", "rh_thdistal"),
}
#: the bodies contact_gn can model as its object: free cubes and the hinged wheel
OBJECT_BODIES = ("cube", "wheel")
DEFAULT_LINKS = LINKS["CubeGrasp"]


def _task_name(env_id: str) -> str:
    return env_id.rsplit("/", maxsplit=1)[-1].rsplit("-v", 1)[0]


@dataclass(frozen=True)
class ContactGNConfig:
    solver: str = "gn"
    """Optimiser: gn (matrix-free Levenberg-Marquardt + CG), adam or gd."""
    contact_model: str = "proposed"
    """proposed (the method: the network proposes contacts, residuals enforce consistency) or
    penalty (the paper's differentiable-physics baseline: soft penalty contacts, no
    proposals; see trainers.contact_gn.penalty)."""
    learning_rate: float = 1e-3
    """Step size of adam / gd."""
    lr_decay: bool = False
    """adam / gd with ``updates``: keep ``learning_rate`` while the consistency weight ramps,
    then lower it along a cosine to a hundredth of it at the last step (Adam at a constant
    1e-3 often blew up late on CubeGrasp; a constant 3e-4 did not, but learnt less)."""
    damping: float = 0.1
    """Initial Levenberg-Marquardt damping (gn)."""
    cg_iterations: int = 10
    """Conjugate-gradient iterations per Gauss-Newton step (gn)."""
    cg_precondition: bool = False
    """gn: precondition CG with a running Hutchinson estimate of ``diag(J^T J)``, raised to
    the power 0.75 with the damping added (:class:`~trainers.contact_gn.solver.
    LevenbergMarquardt`); one more backward product per step. Off by default (the committed
    rows were measured without)."""
    krylov_block: int = 0
    """gn: with K > 0, replace CG by the exact minimiser of the damped Gauss-Newton model over
    an enlarged block Krylov subspace, ``K`` directions a round (the gradient split over K
    contiguous runs of the parameters, plus the previous step), ``krylov_rounds`` rounds of
    one batched ``J V`` and one batched ``J^T W`` pass each (:func:`~trainers.contact_gn.
    solver.block_krylov_solve`); ``cg_iterations`` is then unused. 0 (CG) by default."""
    krylov_rounds: int = 2
    """gn with ``krylov_block``: rounds of batched products per step."""
    batch: int = 16
    """Randomised rollouts per optimisation step."""
    horizon: int = 20
    """Template steps per rollout."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the policy network (tanh)."""
    output_scale: float = 0.1
    """Scale of the contact outputs (metres, newtons)."""
    velocity_scale: float = 2.0
    """Scale of the joint velocity outputs (rad/s)."""
    consistency_start: float = 0.01
    """Initial weight of the physical-consistency terms (continuation)."""
    consistency_ramp: float = 0.5
    """Fraction of the budget (of ``updates`` when set, else of the time budget) over which the
    consistency weight ramps to 1. On the clock, the ramp starts after the first update and
    spans that fraction of the budget then left: the setup (drawing the start states,
    replaying demonstrations) and the first update's ``torch.compile`` do not use it up. With
    ``compile=true`` and demonstration starts the first update came 188 s into a 300 s
    budget on CubeTwoFinger, when a ramp over the whole budget was already past its end."""
    pool: int = 256
    """Reset states drawn from the env (training seeds) to sample rollouts from."""
    dtype: str = "float64"
    """float64 or float32 for the network and the template model."""
    threads: int = 1
    """torch threads (the method's claim is one CPU core)."""
    compile: bool = False
    """Compile one template step (observation, network, contacts, template step and its
    residual terms) with ``torch.compile`` (inductor, C++ through the system compiler). The
    rollout is thousands of small tensor operations, so eager torch spends most of its time in
    per-operation overhead; compiled, a step costs several times less. The first call
    compiles (minutes on a cold cache, counted in the time budget; inductor caches the code on
    disk, so later runs compile faster), and each new batch size compiles again. Off by
    default. gn computes ``J v`` by forward mode through the compiled step
    (``torch.func.jvp``), since double backward does not go through compiled code."""
    stiffness: float = 100.0
    """Deployment: N/m turning a proposed force into a position offset of the link."""
    target_limit: bool = False
    """Keep each joint's target (position plus servo lag) inside its actuator's control range:
    a command is cut where it would carry the target past it within the step
    (:func:`limit_command`; in training and deployment alike, saved with the policy). MuJoCo
    clips the targets there and its joints stop at their ranges, which the template's
    kinematic joints otherwise pass at the ``joint_limit`` weight's price: the CubeTwoFinger
    plans that turned the cube in an open-loop search took the thumb's THJ2 0.09-0.10 rad
    past its 0.21 rad limit, and MuJoCo's thumb, held there, never delivered the turn
    (STUDY.md)."""
    servo_load: bool = False
    """The proposed link forces push back on the template's joints (needs ``servo_lag``): each
    joint follows its target against the servo's stiffness ``kp``, so a joint held by a
    contact lags its target by ``J^T f / kp`` (:meth:`TemplateModel.robot_step`). A force then
    needs a target pushed into the object, as in MuJoCo, and a finger that arrives at speed
    carries its lag (``qdot tau``) into the contact, where MuJoCo's servo turns it into force:
    the template sees that force only if it proposes it. In deployment the targets are the
    template's, with no force offset (``stiffness`` unused). Saved with the policy."""
    contact_normals: str = "object"
    """Where each link pair's contact normal comes from (its friction cone, the ``cone`` force
    model's push, the pusher limit's separation, the link torsion's axis): ``object``, the
    outward normal of the object's face nearest its proposed point, or ``link``, the
    link's own surface normal at its proposed point, as MuJoCo's capsule-box contacts take it.
    The two agree on a face; at a box's edge the object's choice of face is a coin toss: on
    CubeTwoFinger the expert's first fingertip presses the cube's side just below its top
    edge, where MuJoCo's normal is the side's and the object's nearest face was the top
    (74 degrees off in the median over its contacts; the capsule's normal at MuJoCo's contact
    point is MuJoCo's, STUDY.md). Saved with the policy."""
    contact_servo: bool = False
    """Deployment: also close each pushing link's gap in MuJoCo. For every link pair whose
    proposed force is at least ``CONTACT_SERVO_FORCE`` (0.02 N), the joint offset moves the
    link's proposed point (on the link, at MuJoCo's link pose) onto the pair's proposed point
    on the object (at MuJoCo's object pose), as well as ``f / stiffness`` on into it, through
    the Jacobian of that point on the link. Without it the offsets carry the force only, and a
    finger that MuJoCo left a few millimetres short of where the plan has it never touches
    (``leaderboards.replan``: in two fifths of the plans' turning segments MuJoCo's links put
    no moment on the cube). Off by default; saved with the policy."""
    offset_rate_limit: bool = True
    """Deployment: let the force offsets change by at most half of what the acceleration
    limits allow per step (the default); ``false`` lets them jump to each step's ``f /
    stiffness`` at once (the template's proposed forces act at once; saved with the policy)."""
    command_margin: float = COMMAND_MARGIN
    """Fraction of the harness's joint speed and acceleration limits the commands may use, in
    training and deployment alike (:func:`limit_command`). The template's joints follow their
    commands at once; MuJoCo's finger servos, commanded at 0.7 of the Shadow hand's 2 rad/s,
    lag their targets by 0.1-0.2 rad, so a reach planned at that speed misses the cube
    (STUDY.md)."""
    robot_state: str = "measured"
    """Deployment: the joint positions the network sees in MuJoCo. ``measured`` (MuJoCo's
    ``qpos``) or ``commanded`` (the template's kinematic robot: the measured positions at the
    episode's first step, then the integral of the commanded velocities; the object's pose and
    velocity are still MuJoCo's). The template never sees a servo's lag, an arm's sag under
    the load or a finger stopped by the object, so ``commanded`` shows the network the robot it
    was trained on (STUDY.md)."""
    collisions: str = "auto"
    """Which hand bodies other than the contact links must stay out of the object (the
    ``overlap`` residual): ``all`` (every robot body with a collision shape), ``none``, or
    ``auto`` (all for a hinged object such as WheelTurn's wheel, none for the cube tasks,
    whose committed rows were measured without)."""
    continue_fraction: float = 0.0
    """Fraction of each batch started from the end states of earlier rollouts (the template
    states the policy reached, up to the env's episode length), so training covers the whole
    episode and not only its first ``horizon`` steps. Off by default: at 0.5, Adam on
    CubeGrasp diverged after 150 s (held-out loss 8 -> 3e4) from the odd states it fed back."""
    demo_fraction: float = 0.0
    """Fraction of each batch started from states along the env's expert demonstrations
    (reference-state initialisation): every step of the ``train`` split of the Minari dataset
    ``demo_dataset`` (:mod:`dexenvs.demos`; make it first with ``dexenvs demos generate --env
    ID --episodes 50``), replayed in the env at setup from each episode's seed. Rollouts of
    ``horizon`` steps from reset never see the middle or the end of the task (the fingers on
    the object, the goal nearly reached); these do. Off by default; the held-out loss stays on
    reset states. The replay is checked against the recorded object poses, and the dataset
    must have been made with the same env kwargs."""
    demo_min_step: int = 0
    """With ``demo_fraction``: draw the demonstration states from this step of each episode on
    (e.g. 70 of CubeGrasp's 100: only the lifted cube), to train holding or finishing a
    manipulation apart from reaching it."""
    demo_dataset: str = "expert"
    """Name of the demonstration dataset ``demo_fraction`` draws from (``dexenvs/<Env>/<name>``)."""
    task_scale: float = 1.0
    """Multiplies the task weights (``Weights.task_pos``, ``Weights.task_rot``)."""
    friction_model: str = "stick"
    """What the ``slip`` residual asks of a contact that transmits a force: ``stick`` (no
    relative motion at all, the product of displacement and force) or ``coulomb`` (no motion,
    or sliding with the friction at the cone's edge and against the motion, as Coulomb's law
    has it; see :func:`trainers.contact_gn.residuals.step_residuals`)."""
    table_pairs: int = 1
    """Contact pairs between the object and the table, for the tasks where it rests on one:
    1 (the bottom face's centre at the start) or more, starting spread on a ring over the
    bottom face, so that their friction resists spinning the object about the vertical (with
    one point nothing does, and a few grams of finger force spin a light cube in the template
    that MuJoCo's face contact holds still; use with ``friction_model=coulomb``)."""
    table_corners: bool = False
    """With ``table_pairs=4``: the table pairs act at the cube's four lowest corners (where
    MuJoCo's box-plane contact puts its contacts) instead of at proposed points, which the
    optimiser otherwise gathers at the face's centre, where they resist no spin. Their
    forces, and the table points' offsets, are still proposed."""
    table_torsion: bool = False
    """Each table pair also proposes a moment about the vertical: the torsional friction of a
    face resting on the table, bounded by ``mu x r x`` its normal force (``r`` the distance of
    the face's corners from its centre, where MuJoCo's box-plane contact puts its points) and,
    with ``friction_model=coulomb``, at that bound against the object's turn when it turns. One
    point otherwise resists no spin at all (see ``table_pairs``); this models the face's
    resistance with one smooth bound instead of four corner pairs."""
    passive_face: bool = False
    """With ``table_torsion``: the table face is passive, not proposed (:func:`face_support`;
    the network's table torsion outputs are unused and its table points are replaced). The
    table pairs act below the object's centre. Their horizontal force is the friction that
    stops the object sliding over the step, up to ``mu f_n``. Their torsion is the static
    moment that stops its turn about the vertical, up to ``mu r f_n``. The face's pressure
    adds the tipping moment that stops it tipping, up to ``f_n`` times its half-width. The
    proposed versions each turned CubeTwoFinger's cube in the template where MuJoCo's did not
    move (STUDY.md): a proposed torsion drives the turn, paying only
    ``slip``; without the tipping moment the table pair's friction tumbled the cube at up to
    20 rad/s, corners through the table; a proposed tangential table force at a corner turned
    it 1.3 rad in one step. Passive, the face resists as far as friction and pressure can and
    never moves the object; with ``friction_model=coulomb`` a sliding turn meets the ``slip``
    term's Coulomb rule by construction. The normal force stays proposed (``passive_table``
    limits it). Saved with the policy."""
    pusher_limit: bool = False
    """A link pushes the object only as fast as it moves itself: each link pair's force is
    scaled down where it would leave its point on the object moving away from the link,
    along the contact normal, faster than the link's own point moves over the step
    (:func:`pusher_limit`; saved with the policy, which deploys the same forces). Without it,
    the faithful CubeTwoFinger template (every table moment passive, cone forces) turned the
    cube by one-step kicks: 0.1-0.2 N at the fingertips spun it to 38 rad/s for one 0.04 s
    step, and MuJoCo's open loop ended 1.05-1.33 rad from those plans (STUDY.md). ``slip`` only
    pays for one step's separation under load, where the task gains
    for the rest of the rollout. With the limit those plans turned nothing (the no-turn
    optimum, 0 % in MuJoCo), and Adam at 1e-3 blew up in 2 of 4 runs. A free object only (not
    WheelTurn's wheel)."""
    pusher_face: bool = False
    """With ``pusher_limit`` and ``passive_face``: the pusher limit counts the passive face's
    hold. Without it the limit moves the object by the links' forces alone, as if the table
    had no friction, so a fingertip pushing the cube round against the face's friction keeps
    only the part of its force that would spin a frictionless cube no faster than the
    fingertip moves (a few per cent of what turns it), and the plans' only turns are flicks
    (STUDY.md). With it each link's force is cut, where needed, so that the object's point
    moves away from the link no faster than the link moves after the whole step, the face's
    friction and moments included (:func:`pusher_limit`). Saved with the policy, which
    deploys the same forces."""
    coupled_face: bool = False
    """With ``passive_face``: the face's sliding friction and its torsion share one bound,
    ``|f| / (mu f_n) + |tau| / (mu r f_n) <= 1``, instead of holding each up to its own
    (:func:`face_support`). MuJoCo's resting cube gives way along about that line: pushed
    and twisted together in equal shares of the two bounds it breaks away at 0.49 of each,
    where the separate bounds hold it to 0.8 of each (the cone's friction), so a single
    fingertip pushing off a face's centre slides and turns the cube in MuJoCo and only slides
    it in the template (``python -m leaderboards.face_limit``; STUDY.md). With
    ``passive_face_ramp`` the torsion's share of the bound ramps as its bound does. Saved
    with the policy."""
    face_friction: str = "cone"
    """With ``passive_face``: the friction coefficient of the table's face. ``cone`` (the
    default): the residual's ``friction``, the links' cone's (0.8 by default); ``mujoco``: the
    env's own sliding friction between the object and the table (its geoms' ``friction[0]``,
    mixed as MuJoCo mixes them: the higher ``priority``'s, else the larger; 1.0 on the cube
    tasks). The face's bounds and the table pairs' cone, slip and torsion terms use it; the
    links' cone keeps ``friction``. With the cone's 0.8 the plans' kicks, loading the face 30 %
    past its bound, load MuJoCo's 4 % past its own, and MuJoCo's cube under the plans' very
    forces turns 0.39 of their turn (``leaderboards.replan --deliver forces``; STUDY.md).
    Saved with the policy."""
    table_creep: bool = False
    """With ``passive_face``: the face's friction lets the object slide and turn on under a
    load below its bound, at the rate MuJoCo's soft friction gives that load (measured on the
    env's own model when the template is built, :func:`~trainers.contact_gn.creep.measure_creep`;
    ``python -m leaderboards.table_creep`` prints it). Without it the face is rigid below its
    bound, and the only turns a plan can make are pushes past it. On CubeTwoFinger MuJoCo's
    cube turns at 17.5 rad/s per N m of moment at light loads: 0.1 rad/s at half the bound
    and 0.3-0.7 rad/s at 0.8 of it, where the rigid face holds it still (STUDY.md). Saved
    with the policy (its template, for ``plan_fidelity``)."""
    passive_face_ramp: bool = False
    """With ``passive_face``: in training the torsion's bound is ``c mu r f_n``, ``c`` the
    consistency weight of the continuation, so early on a light push turns the object and its
    gradient tells the network that pushing turns it; by the end the table resists with its
    full friction. Without it, a push below the bound moves nothing and has no gradient. The
    held-out loss and the deployed policy use the full bound."""
    force_model: str = "free"
    """How a link or table pair's proposed force is parametrised: ``free`` (the method as
    published: any 3-vector, the ``cone`` residual penalising what leaves the friction cone) or
    ``cone`` (inside the cone by construction: a normal force ``f_n >= 0`` along the inward
    normal at the proposed object point and a tangential part of length below ``mu f_n``,
    :func:`cone_forces`; a pair can then neither pull nor carry a load by friction alone, the
    loophole measured on CubeGrasp, where the free forces held the cube up with nearly vertical
    finger forces). Measured there, it does not help: trained on the lifted cube alone the
    fingers' forces stay near zero and the table pair props the cube from a distance (STUDY.md).
    ``push``: the normal force as in ``cone`` (a pair cannot pull), the
    tangential part free in the tangent plane, with the ``cone`` residual keeping it inside the
    cone (a pair can carry a load by friction before its push has grown to hold it, which the
    saturating map of ``cone`` cannot)."""
    link_torsion: bool = False
    """Each link pair also proposes a moment about its contact normal: the torsional friction
    of MuJoCo's condim-4 contacts (the Shadow hand's fingertips and the cube have it), bounded
    by ``mu_t x`` the pair's normal force, ``mu_t`` the model's torsional coefficient (0.005 m
    here), with ``slip`` asking the object not to turn against the link under it. Point
    contacts alone cannot resist a turn about the line through two of them: a cube pinched by
    the thumb and one finger then swings about that line in the template, at up to 3 rad/s in
    a trained CubeGrasp policy's rollouts, where MuJoCo's fingertips hold it still (STUDY.md). Not
    for a hinged object or ``contact_model=penalty``."""
    balance: bool = False
    """The network also proposes the contact wrench on the object (a net force and a moment
    about its centre of mass, six more outputs, starting at the weight's support), and the
    pairs' proposed forces are corrected by the least change that sums to that wrench, a
    pair's share of the change weighted down by its gap (:func:`balance_forces`: a pair
    :data:`BALANCE_GAP` from touching takes half a touching pair's share, one 15 cm away a
    226th). The same motions and forces are reachable as without it (any forces give back
    their own wrench), but the object's motion is set by six outputs directly, and a change of
    the pairs' forces that the consistency terms ask for no longer moves it. Without it, the
    open-loop study found the hold of a lifted cube a narrow valley, and the table pair kept
    carrying the cube from 15 cm below; with it, the fingers carry it (STUDY.md). Not for a hinged
    object, whose hinge takes the rest of the wrench."""
    passive_table: bool = False
    """The table pairs are a passive support: together they push the object up with no more
    than the force that stops its vertical motion over the step (given the weight and the
    links' forces), and any more is taken off their forces (:func:`passive_support`). Without
    it, a proposed table force may launch the object off the table, which only ``slip``
    penalises: with ``balance=true`` and ``task_scale=30`` the template threw CubeGrasp's cube
    7 cm up in two steps from reset (STUDY.md). No effect on the tasks
    without a table pair (the in-hand flips, WheelTurn)."""
    self_collision: bool = False
    """The arm's collision geoms (the UR arm's capsules and cylinders, each cylinder as the
    largest capsule inside it) must keep :data:`~trainers.contact_gn.residuals.SELF_MARGIN` apart,
    pair by pair as MuJoCo would collide them (``Weights.self_collision``, per metre, not
    ramped). The template's kinematic arm otherwise folds through itself: a CubeGrasp policy
    trained from reset folded the UR5e's elbow until its wrist hit the upper arm in MuJoCo,
    where the elbow then pushed at its 150 N m limit and the hand drifted 10 cm off the cube
    (STUDY.md). Needs an arm (not the floating hand)."""
    links: tuple[str, ...] = ()
    """The contact links: the robot bodies that propose a contact pair with the object (saved
    with the policy). Empty: the task's (:data:`LINKS`; each fingertip and the palm on
    CubeGrasp). The bodies left out are collision bodies (``collisions``) and must stay out
    of the object: CubeGrasp's expert holds the lifted cube with the first finger's middle
    phalanx as well as the first and middle fingertips and the thumb's (0.3-1 N each), a
    grasp that the default links with ``collisions=all`` forbid."""
    dense_overlap: bool = False
    """The ``overlap`` residual samples every capsule along its whole axis, at most half its
    radius apart (not only its ends and centre), a contact link's box on a 3 x 3 x 3 grid (not
    only its corners), and also keeps the object's corners, edge midpoints and face centres
    out of the links' and collision bodies' boxes. The sparse samples leave gaps: a cube
    corner 4 mm from a proximal phalanx's axis (radius 1 cm) midway between two of its
    samples (2.25 cm apart), or 5 mm into the palm's broad face between its grid points, is
    not seen (``tests/test_contact_gn_overlap.py``). Off by default (the committed rows were
    measured without)."""
    gap_gate: float = 0.0
    """If > 0 (m): a link pair's force and moment reach the object only near it, scaled by
    ``exp(-(gap / gap_gate)^2)`` of the gap between the link's and the object's nearest points
    (:func:`pair_gaps`; 0.37 at ``gap_gate``, 1e-4 at three times it), before ``balance``
    (whose correction they then share in the same proportion, :func:`balance_forces`) and
    ``passive_table``. The ``gap_force`` residual only penalises a force proposed from
    afar, which the task's gain can outweigh: trained from reset with ``task_scale=30``, the
    template lifted CubeGrasp's cube with the palm and thumb from 8 and 7.5 cm away (STUDY.md).
    Gated, a far link transmits next to nothing, in training and at
    deployment alike. Off by default."""
    gap_gate_ramp: bool = False
    """With ``gap_gate``: in training the gate is ``gap_gate / c``, ``c`` the consistency
    weight of the continuation (``consistency_start`` ramping to 1), so it starts wide (1 m at
    the default start 0.01 and a 1 cm gate) and narrows to ``gap_gate`` as the consistency
    terms reach full weight. Early on, links still move the object from afar, and the task's
    gradient draws them to it; by the end only near ones do. A fixed 1 cm gate left a
    from-reset CubeGrasp policy's fingers 1-5 cm from the cube (STUDY.md). The held-out loss and
    the deployed policy use ``gap_gate`` itself."""
    start_velocity_noise: float = 0.0
    """Standard deviation (m/s) of Gaussian noise added to the object's linear velocity, per
    axis, in every training rollout's start state (not the held-out ones), so the network
    learns what to do with an object that moves in a way its own rollouts never made it move.
    Deployed in MuJoCo, a network trained without it followed the held cube's small motions
    with the arm and carried it down (STUDY.md). Not for a hinged object."""
    start_spin_noise: float = 0.0
    """The same for the object's angular velocity (rad/s, per world axis)."""
    servo_lag: bool = False
    """The template's joints follow their targets (the integrated commands) with the
    first-order lag of MuJoCo's position servos, ``tau = (damping + kv) / kp`` per joint
    (:func:`servo_time_constants`: 0.1 s for the Shadow hand's joints, 0.047 s for the UR5e's),
    instead of at once, and the network also sees each joint's lag (target minus position).
    Measured on CubeGrasp from reset (``python -m leaderboards.servo_lag``: 25-step open-loop
    rollouts of random commands in the air), MuJoCo's joints are 1.3x (fingers) to 2.6x
    (thumb) nearer the lag model than the targets, RMS; joints stopped by a limit or by
    another finger follow neither. Without it a plan that reaches at the speed limit leaves
    MuJoCo's fingers 0.1-0.2 rad behind and short of the cube (STUDY.md).
    In training a reset start's robot is at rest on its targets (zero lag), a demonstration
    start (``demo_fraction``) lags them as the expert's servos did there; deployed with
    ``robot_state=measured`` the network sees the policy's own targets minus MuJoCo's
    positions, with ``commanded`` the lag model's (from the measured lag at the first step).
    Not for ``contact_model=penalty``."""
    weights: dict[str, float] = dataclasses.field(default_factory=dict)
    """Residual weights replacing :class:`~trainers.contact_gn.residuals.Weights` defaults,
    e.g. ``weights='{"slip": 1000}'`` (applied before ``task_scale``)."""
    test_rollouts: int = 32
    """Held-out rollouts (their own reset states) whose loss at full consistency is logged."""
    test_every: float = 10.0
    """Seconds between held-out loss evaluations (also one at the end)."""
    updates: int = 0
    """If > 0, train exactly this many optimisation steps, and ramp the consistency weight
    over ``consistency_ramp`` of them instead of the wall-clock budget, so that a run is
    repeatable (the same seed and config give the same parameters on any machine and under any
    load; with the default 0 both follow the clock, and runs of one command differ). The time
    budget still caps the run: if it runs out first, training stops short and the curve's last
    point says how many steps were taken."""
    test_every_updates: int = 0
    """If > 0, evaluate the held-out loss every this many steps instead of every
    ``test_every`` seconds (also once at the end), so the curve's points are repeatable too
    (save one more wherever a periodic checkpoint lands, every 600 s by default: the
    checkpoint's policy carries the held-out loss of its step)."""
    keep_best: bool = False
    """Deploy the parameters with the lowest held-out loss seen (at any of its evaluations,
    the one at the end included) instead of the last ones, as a best-model checkpoint does.
    The held-out loss is the residual at full consistency on reset states no update saw, so
    it compares points along the continuation schedule. Off by default (the last parameters,
    as before). Compiled Adam runs on CubeTwoFinger blew up after their best: held-out bests
    of 0.066 and 0.17 ended at 9.8e5 and 2983, and the last parameters sent the template's
    cube metres away within 20 steps (STUDY.md)."""

    def __post_init__(self) -> None:
        if self.solver not in ("gn", "adam", "gd"):
            raise ValueError(f"solver must be gn, adam or gd, got {self.solver!r}")
        if self.contact_model not in ("proposed", "penalty"):
            raise ValueError(f"contact_model must be proposed or penalty, got "
                             f"{self.contact_model!r}")
        if self.collisions not in ("auto", "all", "none"):
            raise ValueError(f"collisions must be auto, all or none, got {self.collisions!r}")
        if self.friction_model not in ("stick", "coulomb"):
            raise ValueError(f"friction_model must be stick or coulomb, got "
                             f"{self.friction_model!r}")
        from trainers.contact_gn.residuals import Weights

        known = {f.name for f in dataclasses.fields(Weights)}
        for name, value in self.weights.items():
            if name not in known:
                raise ValueError(f"unknown residual weight {name!r}; valid: "
                                 f"{', '.join(sorted(known))}")
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"weight {name!r} must be a finite number >= 0, got {value!r}")
        if self.weights.get("imitate", 0) > 0 and (self.demo_fraction == 0
                                                   or self.contact_model != "proposed"):
            raise ValueError("the imitate weight compares the commands with the expert's along "
                             "the demonstrations: it needs demo_fraction > 0 and "
                             "contact_model='proposed'")
        if self.force_model not in FORCE_MODELS:
            raise ValueError(f"force_model must be one of {', '.join(FORCE_MODELS)}, got "
                             f"{self.force_model!r}")
        for name in ("start_velocity_noise", "start_spin_noise"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 (m/s, rad/s), got "
                                 f"{value!r}")
        if not (isinstance(self.command_margin, int | float)
                and 0.0 < self.command_margin <= 1.0):
            raise ValueError(f"command_margin must be in (0, 1], got {self.command_margin!r}")
        if self.robot_state not in ROBOT_STATES:
            raise ValueError(f"robot_state must be one of {', '.join(ROBOT_STATES)}, got "
                             f"{self.robot_state!r}")
        if self.contact_model == "penalty" and self.force_model != "free":
            raise ValueError("force_model shapes proposed forces; contact_model='penalty' "
                             "proposes none")
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"dtype must be float64 or float32, got {self.dtype!r}")
        for name in ("batch", "horizon", "pool", "threads", "cg_iterations", "test_rollouts",
                     "table_pairs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("updates", "test_every_updates"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0: follow the clock), got "
                                 f"{getattr(self, name)!r}")
        if self.pusher_limit and self.contact_model != "proposed":
            raise ValueError("pusher_limit limits proposed link forces; contact_model="
                             f"{self.contact_model!r} proposes none")
        if self.compile and self.contact_model != "proposed":
            raise ValueError("compile compiles the proposed-contact step; contact_model="
                             f"{self.contact_model!r} runs eager")
        if self.lr_decay and (self.updates == 0 or self.solver == "gn"):
            raise ValueError("lr_decay lowers the adam / gd step size over a known number of "
                             f"steps: it needs updates=N and solver adam or gd (got updates="
                             f"{self.updates}, solver={self.solver!r})")
        if self.krylov_block < 0 or self.krylov_rounds < 1:
            raise ValueError(f"krylov_block must be >= 0 (0: CG) and krylov_rounds >= 1, got "
                             f"{self.krylov_block!r}, {self.krylov_rounds!r}")
        if self.krylov_block and self.solver != "gn":
            raise ValueError(f"krylov_block is a Gauss-Newton step's subspace: it needs "
                             f"solver='gn', got solver={self.solver!r}")
        if self.krylov_block and self.cg_precondition:
            raise ValueError("krylov_block replaces the CG solve that cg_precondition "
                             "preconditions: use one or the other")
        if self.cg_precondition and self.solver != "gn":
            raise ValueError(f"cg_precondition preconditions Gauss-Newton's CG solve: it needs "
                             f"solver='gn', got solver={self.solver!r}")
        if self.test_every <= 0:
            raise ValueError(f"test_every must be > 0 seconds, got {self.test_every!r}")
        if self.table_corners and self.table_pairs != 4:
            raise ValueError(f"table_corners needs table_pairs=4 (one per corner of the "
                             f"bottom face), got table_pairs={self.table_pairs}")
        if self.passive_face_ramp and not self.passive_face:
            raise ValueError("passive_face_ramp ramps the passive face's torsion: set "
                             "passive_face=true too")
        if self.table_creep and not self.passive_face:
            raise ValueError("table_creep lets the passive face's friction creep: set "
                             "passive_face=true too")
        if self.coupled_face and not self.passive_face:
            raise ValueError("coupled_face couples the passive face's sliding friction and "
                             "torsion: set passive_face=true too")
        check_face_friction(self.face_friction, self.passive_face)
        if self.pusher_face and not (self.pusher_limit and self.passive_face):
            raise ValueError("pusher_face counts the passive face's hold in the pusher limit: "
                             "set pusher_limit=true and passive_face=true too")
        if self.passive_face and not self.table_torsion:
            raise ValueError("passive_face makes the table's torsion (table_torsion) passive: "
                             "set table_torsion=true too")
        if self.table_torsion and self.table_corners:
            raise ValueError("table_torsion models the face's torsional friction at one bound; "
                             "table_corners already resists spin with four corner pairs: "
                             "choose one")
        if not (isinstance(self.gap_gate, int | float) and math.isfinite(self.gap_gate)
                and self.gap_gate >= 0):
            raise ValueError(f"gap_gate must be a finite number >= 0 (m), got "
                             f"{self.gap_gate!r}")
        if self.gap_gate_ramp and self.gap_gate <= 0:
            raise ValueError("gap_gate_ramp narrows the gap gate over training: set "
                             "gap_gate > 0 (m) too")
        check_contact_normals(self.contact_normals)
        if self.servo_load and not self.servo_lag:
            raise ValueError("servo_load lets the contacts push back on the servos that "
                             "servo_lag models: set servo_lag=true too")
        if self.contact_model != "proposed":  # the options of the proposed-contact template
            for on, why in ((self.gap_gate > 0, "gap_gate scales proposed forces"),
                            (self.self_collision, "self_collision is a residual of the "
                             "proposed-contact template"),
                            (self.dense_overlap, "dense_overlap samples the proposed-contact "
                             "template's overlap residual"),
                            (self.servo_lag, "servo_lag models the joints of the "
                             "proposed-contact template"),
                            (self.servo_load, "servo_load loads the joints with proposed "
                             "forces"),
                            (self.link_torsion, "link_torsion adds proposed moments"),
                            (self.balance, "balance corrects proposed forces")):
                if on:
                    raise ValueError(f"{why}; contact_model={self.contact_model!r} proposes "
                                     "none")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be positive layer sizes, got {self.hidden!r}")
        if not 0 <= self.continue_fraction < 1:
            raise ValueError(f"continue_fraction must be in [0, 1), got "
                             f"{self.continue_fraction!r}")
        if not 0 <= self.demo_fraction < 1:
            raise ValueError(f"demo_fraction must be in [0, 1), got {self.demo_fraction!r}")
        if self.demo_min_step < 0:
            raise ValueError(f"demo_min_step must be >= 0, got {self.demo_min_step!r}")
        if self.demo_fraction + self.continue_fraction >= 1:
            raise ValueError(f"demo_fraction + continue_fraction must be < 1 (some rollouts start "
                             f"at reset), got {self.demo_fraction} + {self.continue_fraction}")
        if not 0 < self.consistency_start <= 1 or not 0 <= self.consistency_ramp <= 1:
            raise ValueError("need 0 < consistency_start <= 1 and 0 <= consistency_ramp <= 1")


# ------------------------------------------------------------------------ env -> template
def template_for(env, links, dtype, collisions: str = "auto", table_pairs: int = 1,
                 table_corners: bool = False, table_torsion: bool = False,
                 link_torsion: bool = False, command_margin: float = COMMAND_MARGIN,
                 servo_lag: bool = False, self_collision: bool = False,
                 dense_overlap: bool = False, passive_face: bool = False,
                 target_limit: bool = False, servo_load: bool = False,
                 contact_normals: str = "object", table_creep: bool = False,
                 pusher_face: bool = False, coupled_face: bool = False,
                 face_friction: str = "cone"):
    """The template model of an env (unwrapped DexEnv) with the given contact links;
    ``collisions`` says which other hand bodies must stay out of the object: ``all`` (every
    robot body with a collision shape), ``none``, or ``auto`` (all for a hinged object, none
    for the cube tasks, whose committed rows were measured without); ``table_pairs``: contact
    pairs between the object and the table, where there is one; ``table_corners``: those
    four pairs act at the box's lowest corners; ``table_torsion``: the table pairs also
    propose a torsional moment; ``link_torsion``: so do the link pairs, about their contact
    normals; ``command_margin``: the fraction of the harness's joint speed and acceleration
    limits the commands may use; ``servo_lag``: the joints lag their targets as MuJoCo's
    servos do; ``self_collision``: the arm's links must keep apart; ``dense_overlap``: the
    overlap residual's denser samples; ``passive_face``: the table face's friction and
    moments are passive; ``target_limit``: the commands keep the joints' targets inside the
    actuators' ranges; ``servo_load``: the proposed forces load the servos (needs
    ``servo_lag``); ``contact_normals``: where the link pairs' normals come from;
    ``table_creep``: the passive face lets the object creep as MuJoCo's soft friction does,
    measured on the env's model with the object in its model pose; ``pusher_face``: the
    pusher limit counts the passive face's hold (needs ``passive_face``); ``coupled_face``:
    the face's sliding friction and torsion share one bound (needs ``passive_face``);
    ``face_friction``: ``cone`` or ``mujoco``, the face's friction coefficient (needs
    ``passive_face`` for ``mujoco``; all of them: see :class:`ContactGNConfig`)."""
    import mujoco
    import torch

    from dexenvs.control.robot import build_robot_model
    from dexenvs.scene.world import TABLE_TOP
    from trainers.contact_gn.template import TemplateModel

    m = env.model
    found = [b for b in OBJECT_BODIES if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) >= 0]
    if not found:
        raise ValueError(f"contact_gn models a free cube (CubeTwoFinger, CubeGrasp, CubeReorient, "
                         f"CubeFlipX/Y/Z) or a hinged wheel (WheelTurn); "
                         f"{env.spec.id if env.spec else env!r} has no body named "
                         f"{' or '.join(repr(b) for b in OBJECT_BODIES)}")
    obj = found[0]
    act_joint = [m.joint(int(j)).name for j in m.actuator_trnid[env.active_actuators, 0]]
    robot = build_robot_model(env)
    couplings = []
    for dofs, coefs in robot.couplings:
        follower, driver = (env.robot_joints[int(d)] for d in dofs)
        if driver in act_joint and follower not in act_joint:
            couplings.append((follower, driver, float(-coefs[1] / coefs[0])))
    palm = m.body(m.site_bodyid[env.palm_site]).name
    # The table is a partner when the cube rests on it in the model's initial pose (not for
    # the in-hand tasks); the model's, not the current state's, so that a policy bound to an
    # env mid-episode (the cube lifted) has the network it was trained with.
    # Its plane sits 1 mm below the top: MuJoCo's soft contact lets a resting cube sink about
    # 0.7 mm, which would otherwise count as overlap in every reset state.
    # A hinged object hangs on its hinge: no table partner either.
    body = m.body(obj).id
    table_z = None
    if obj == "cube":
        z0 = float(m.qpos0[m.jnt_qposadr[m.body_jntadr[body]] + 2])
        bottom = z0 - float(m.geom_size[m.body_geomadr[body], 2])
        table_z = TABLE_TOP - 1e-3 if abs(bottom - TABLE_TOP) < 5e-3 else None
    if collisions not in ("auto", "all", "none"):
        raise ValueError(f"collisions must be auto, all or none, got {collisions!r}")
    if collisions == "all" or (collisions == "auto" and obj != "cube"):
        geoms = set(robot.collision_geoms)
        bodies = [m.body(int(m.geom_bodyid[g])).name for g in range(m.ngeom)
                  if m.geom(g).name in geoms]
        collide = list(dict.fromkeys(b for b in bodies if b not in links))
    else:
        collide = []
    arm = ([m.body(int(m.jnt_bodyid[m.joint(j).id])).name for j in env.mount_info.joints]
           if self_collision else [])
    t = TemplateModel(m, act_joint, list(links), obj, table_z,
                      qpos0=env.data.qpos.copy(),
                      dtype=torch.float64 if dtype == "float64" else torch.float32,
                      couplings=couplings, extra_bodies=[palm], collision_bodies=collide,
                      self_collision_bodies=arm)
    if self_collision and not len(t.self_pairs["body"]):
        raise ValueError(f"self_collision keeps an arm's links apart; the "
                         f"{env.mount_info.name!r} mount of "
                         f"{env.spec.id if env.spec else env!r} has no pair of capsule, "
                         f"cylinder or sphere geoms that could collide")
    t.dense_overlap = bool(dense_overlap)
    t.contact_normals = check_contact_normals(contact_normals)
    t.table_pairs = int(table_pairs)
    t.table_corners = bool(table_corners) and table_z is not None
    if t.table_corners and (t.table_pairs != 4 or t.object_half is None):
        raise ValueError("table_corners needs table_pairs=4 and a box object")
    t.table_torsion = bool(table_torsion) and table_z is not None
    if passive_face and not t.table_torsion:
        raise ValueError("passive_face needs table_torsion and an object resting on the "
                         "table")
    t.passive_face = bool(passive_face)
    t.table_creep = None
    if table_creep:
        if not t.passive_face:
            raise ValueError("table_creep lets the passive face's friction creep: set "
                             "passive_face=true too")
        from trainers.contact_gn.creep import measure_creep

        t.table_creep = measure_creep(m, env.data, m.body(obj).id, t.torsion_radius,
                                      int(round(env.control_dt / m.opt.timestep)))
    if pusher_face and not t.passive_face:
        raise ValueError("pusher_face counts the passive face's hold in the pusher limit: set "
                         "passive_face=true too")
    t.pusher_face = bool(pusher_face)
    if coupled_face and not t.passive_face:
        raise ValueError("coupled_face couples the passive face's sliding friction and "
                         "torsion: set passive_face=true too")
    t.coupled_face = bool(coupled_face)
    check_face_friction(face_friction, t.passive_face)
    #: the face's friction coefficient, or None for the residual's (the links' cone's)
    t.face_friction = (object_table_friction(m, t.object_geoms)
                       if face_friction == "mujoco" else None)
    t.link_torsion = bool(link_torsion)
    t.link_torsion_mu = None
    if t.link_torsion:
        if t.hinge:
            raise ValueError("link_torsion adds moments to a free object's motion; a hinged "
                             "object's turn is set by its hinge")
        t.link_torsion_mu = t._t(_torsional_friction(m, t.object_geoms, links))
    t.dt = float(env.control_dt)
    if servo_lag:
        t.servo_tau = t._t(servo_time_constants(env))
    if servo_load:
        if not servo_lag:
            raise ValueError("servo_load needs servo_lag (the servos it loads)")
        t.servo_kp = t._t(m.actuator_gainprm[env.active_actuators, 0])
    t.act_low = env.ctrl_low[env.active_actuators].copy()
    t.act_high = env.ctrl_high[env.active_actuators].copy()
    #: (low, high) tensors of the targets' range where the commands keep them inside it
    t.target_range = (t._t(t.act_low), t._t(t.act_high)) if target_limit else None
    # the harness's speed and acceleration rules, with a margin for the actuators' lag: the
    # commands are limited to these in training and deployment alike (limit_command)
    mount = set(env.mount_info.joints)
    vel = dict(zip(env.robot_joints, np.asarray(env.robot_velocity_limits, float), strict=True))
    margin = float(command_margin)
    if not 0.0 < margin <= 1.0:
        raise ValueError(f"command_margin must be in (0, 1], got {command_margin!r}")
    t.vel_limit = t._t([margin * vel[j] for j in act_joint])
    t.acc_limit = t._t([margin * (ARM_ACCELERATION_LIMIT if j in mount
                                          else HAND_ACCELERATION_LIMIT) for j in act_joint])
    return t


FACE_FRICTIONS = ("cone", "mujoco")


def check_face_friction(value, passive_face: bool, error: type[Exception] = ValueError) -> str:
    """``value`` if it is one of :data:`FACE_FRICTIONS` (``mujoco`` only with a passive face),
    else ``error`` saying what is expected."""
    if value not in FACE_FRICTIONS:
        raise error(f"face_friction must be one of {', '.join(FACE_FRICTIONS)}, got {value!r}")
    if value == "mujoco" and not passive_face:
        raise error("face_friction=mujoco sets the passive face's friction: set "
                    "passive_face=true too")
    return value


def object_table_friction(model, object_geoms) -> float:
    """MuJoCo's sliding friction coefficient between the object's colliding geoms and the
    table's (the body named ``table``), mixed as MuJoCo mixes a pair's: the geom of higher
    ``priority`` gives it, else the larger of the two; the largest over the pairs."""
    table = [g for g in range(model.ngeom)
             if model.body(int(model.geom_bodyid[g])).name == "table"
             and (model.geom_contype[g] or model.geom_conaffinity[g])]
    if not table:
        raise ValueError("face_friction=mujoco needs the scene's table (a body named 'table' "
                         "with a colliding geom)")
    mus = []
    for a in object_geoms:
        for b in table:
            pa, pb = int(model.geom_priority[a]), int(model.geom_priority[b])
            fa, fb = float(model.geom_friction[a, 0]), float(model.geom_friction[b, 0])
            mus.append(fa if pa > pb else fb if pb > pa else max(fa, fb))
    return max(mus)


def _check_links(env, links) -> tuple[str, ...]:
    """``links`` if each names a distinct robot body with a collision geom of ``env`` (an
    unwrapped DexEnv), else a ValueError that lists the valid names."""
    from dexenvs.control.robot import build_robot_model

    m = env.model
    geoms = set(build_robot_model(env).collision_geoms)
    valid = list(dict.fromkeys(m.body(int(m.geom_bodyid[g])).name for g in range(m.ngeom)
                               if m.geom(g).name in geoms))
    bad = [name for name in links if name not in valid]
    if bad or len(set(links)) != len(links):
        raise ValueError(f"links must name distinct robot bodies with a collision geom; "
                         f"{'unknown: ' + ', '.join(map(repr, bad)) if bad else 'repeated'}; "
                         f"valid: {', '.join(valid)}")
    return tuple(links)


def servo_time_constants(env) -> np.ndarray:
    """(n,) s: the first-order time constant of each active actuator's joint following its
    target, ``(joint damping + kv) / kp`` of MuJoCo's position servo (``gainprm[0] = kp``,
    ``biasprm = (0, -kp, -kv)``, gear 1): the servo torque ``kp (target - q) - kv qdot``
    against the joint's damping, its inertia neglected (the Shadow hand's finger joints: 2 ms²
    of inertia against 0.1 N·m·s/rad of damping, the faster pole 2.6x the slower). A
    ValueError names an actuator that is no such servo."""
    import mujoco

    m = env.model
    tau = []
    for a in env.active_actuators:
        kp, (b0, b1, b2) = float(m.actuator_gainprm[a, 0]), m.actuator_biasprm[a, :3]
        joint = int(m.actuator_trnid[a, 0])
        if (int(m.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT)
                or kp <= 0 or b0 != 0 or abs(b1 + kp) > 1e-9 * kp
                or abs(float(m.actuator_gear[a, 0]) - 1.0) > 1e-12):
            raise ValueError(f"servo_lag models position servos on joints (kp > 0, bias (0, "
                             f"-kp, -kv), gear 1); actuator {m.actuator(int(a)).name!r} has "
                             f"gain {kp}, bias {tuple(float(b) for b in (b0, b1, b2))}, gear "
                             f"{float(m.actuator_gear[a, 0])}")
        damping = float(m.dof_damping[m.jnt_dofadr[joint]]) - float(b2)
        if damping <= 0:
            raise ValueError(f"servo_lag needs a damped servo; actuator "
                             f"{m.actuator(int(a)).name!r} has no damping")
        tau.append(damping / kp)
    return np.array(tau)


def limit_command(template, qdot, previous, q=None, lag=None):
    """Joint velocity commands within the speed limits and changing by at most the
    acceleration limits times ``dt`` from ``previous`` (the last command). Where the template
    has a ``target_range`` (``target_limit``) and the joints ``q`` (and their servo ``lag``,
    None: none) are given, a command is further cut so that the target ``q + lag`` stays in
    that range over the step (MuJoCo clips the targets there); this last cut may exceed the
    acceleration limit, as the range's edge stops MuJoCo's joint."""
    import torch

    v = template.vel_limit
    qdot = torch.maximum(torch.minimum(qdot, v), -v)
    step = template.acc_limit * template.dt
    qdot = previous + torch.maximum(torch.minimum(qdot - previous, step), -step)
    bounds = getattr(template, "target_range", None)
    if bounds is None or q is None:
        return qdot
    target = q if lag is None else q + lag
    low = torch.minimum((bounds[0] - target) / template.dt, torch.zeros_like(target))
    high = torch.maximum((bounds[1] - target) / template.dt, torch.zeros_like(target))
    return torch.maximum(torch.minimum(qdot, high), low)


def goal_of(task, env, template=None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(goal position, goal quaternion) of the task in its current state. A hinged object's
    goal is a hinge angle (shape (1,), WheelTurn's); with its ``template`` it becomes the pose
    the object reaches turned from where it is now to that angle."""
    g = np.asarray(task.desired_goal(env), dtype=float)
    if g.shape == (7,):
        return g[:3], g[3:]
    if g.shape == (3,):
        return g, None
    if g.shape == (1,) and template is not None and template.hinge:
        import mujoco

        d = env.data
        body = env.model.body(template.object_body).id
        turn = float(g[0]) - float(d.qpos[template.object_qpos])
        mat = d.xmat[body].reshape(3, 3)
        axis = mat @ template.axis_local.numpy()
        rot = np.zeros(4)
        mujoco.mju_axisAngle2Quat(rot, axis, turn)
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, rot, d.xquat[body])
        return d.xpos[body].copy(), quat
    raise ValueError(f"contact_gn supports goals of a position (3), a pose (7) or, for a hinged "
                     f"object, a hinge angle (1), got {g.shape}")


def object_pose(template, env) -> tuple[np.ndarray, np.ndarray] | None:
    """The object body's world (position, quaternion) when the template needs it (a hinged
    object, whose pose its mocap parent sets); None for a free object (qpos has it)."""
    if not template.hinge:
        return None
    body = env.model.body(template.object_body).id
    return env.data.xpos[body].copy(), env.data.xquat[body].copy()


def n_features(template) -> int:
    lag = template.n_joints if getattr(template, "servo_tau", None) is not None else 0
    return 2 * template.n_joints + 3 + 6 + 6 + 6 + 3 + 3 * len(template.link_names) + lag


def encode(template, state, goal_pos, goal_quat, poses=None):
    """``(network input (B, F), anchors)`` of a template state and goal (torch).

    ``poses``: the state's :meth:`~trainers.contact_gn.template.TemplateModel.body_poses` if
    already computed; ``anchors``: the links' nearest points to the object
    (:func:`~trainers.contact_gn.residuals.surface_anchors`), which :func:`decode` takes. The
    input holds the commanded joints, the object relative to the palm, its rotation (6-D),
    velocities, the goal rotation (6-D), the goal offset, and the gap from each link's nearest
    point to the object's (world frame), and with ``servo_lag`` each joint's lag."""
    import torch

    from trainers.contact_gn.residuals import surface_anchors
    from trainers.contact_gn.template import quat_to_mat, rotate

    pos, mat = template.body_poses(state.q) if poses is None else poses
    palm = pos[:, len(template.link_names)]  # the first extra body
    n_links = len(template.link_names)
    link_pos, link_mat = pos[:, :n_links], mat[:, :n_links]
    anchors = surface_anchors(template, state, link_pos, link_mat)
    rot = quat_to_mat(state.quat)
    gaps = (state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), anchors[0])
            - link_pos - rotate(link_mat, anchors[1]))
    six = torch.cat([rot[..., 0], rot[..., 1]], -1)
    if goal_quat is not None:
        grot = quat_to_mat(goal_quat)
        gsix = torch.cat([grot[..., 0], grot[..., 1]], -1)
    else:
        gsix = torch.zeros_like(six)
    goff = (goal_pos - state.pos) if goal_pos is not None else torch.zeros_like(state.pos)
    parts = [state.q, state.qdot, state.pos - palm, six, state.vel, state.omega * 0.1,
             gsix, goff, 10.0 * gaps.flatten(1)]
    if getattr(template, "servo_tau", None) is not None:
        parts.append(10.0 * (state.lag if state.lag is not None
                             else torch.zeros_like(state.q)))
    return torch.cat(parts, -1), anchors


def make_network(n_in: int, n_out: int, hidden, dtype):
    import torch

    layers, size = [], n_in
    for h in hidden:
        layers += [torch.nn.Linear(size, h), torch.nn.Tanh()]
        size = h
    layers.append(torch.nn.Linear(size, n_out))
    net = torch.nn.Sequential(*layers).to(dtype)
    with torch.no_grad():  # start near "no motion, no force"
        net[-1].weight.mul_(0.01)
        net[-1].bias.zero_()
    return net


def _torsional_friction(model, object_geoms, links) -> np.ndarray:
    """(L,) m: MuJoCo's torsional friction coefficient of each link's contact with the object
    (the larger of the two geoms' ``friction[1]``, as MuJoCo mixes them), where the pair has
    ``condim`` >= 4; a ValueError names the links whose contacts have none."""
    obj = [int(g) for g in object_geoms]
    mu, missing = [], []
    for name in links:
        body = model.body(name).id
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body
                 and (model.geom_contype[g] or model.geom_conaffinity[g])]
        condim = max((max(int(model.geom_condim[g]), int(model.geom_condim[o]))
                      for g in geoms for o in obj), default=0)
        if condim < 4:
            missing.append(name)
            continue
        mu.append(max(float(model.geom_friction[g, 1]) for g in geoms + obj))
    if missing:
        raise ValueError("link_torsion models MuJoCo's torsional friction, which a contact "
                         f"has only with condim >= 4; the contacts of {', '.join(missing)} "
                         "with the object have less")
    return np.array(mu)


def n_link_torsions(template) -> int:
    """The link pairs' torsional moments the network proposes (0 without ``link_torsion``)."""
    return len(template.link_names) if getattr(template, "link_torsion", False) else 0


def n_torsions(template) -> int:
    """The table pairs' torsional moments the network proposes (0 without ``table_torsion``)."""
    return template.table_pairs if template.table_torsion else 0


def n_outputs(template, contact_model: str, balance: bool = False) -> int:
    """Joint velocities, plus 9 numbers per contact pair (and one torsional moment per table
    pair with ``table_torsion`` and per link pair with ``link_torsion``, and the six numbers of
    the contact wrench with ``balance``)
    when the network proposes contacts."""
    if contact_model != "proposed":
        return template.n_joints
    return (template.n_joints + 9 * template.n_pairs + n_torsions(template)
            + n_link_torsions(template) + 6 * bool(balance))


def force_unit(template) -> float:
    """Newtons per scaled force output: ten object weights, so a raw network output of 1 at
    the default ``output_scale`` 0.1 is one weight (a 36 g cube weighs 0.36 N; a fixed
    newton scale made the initial force noise comparable to it and the first rollouts
    chaotic). A hinged object's weight rests on its hinge, so its unit is ten times the force
    at its outer edge that its hinge friction plus damping at 1 rad/s resist (WheelTurn's
    wheel: 0.13 N m at about 0.1 m, so about 12 N)."""
    if template.hinge:
        resist = template.hinge_friction + template.hinge_damping * 1.0
        return 10.0 * max(resist, 1e-3) / template.object_shape.extent
    return 10.0 * template.mass * template.gravity_norm


FORCE_MODELS = ("free", "cone", "push")
CONTACT_NORMALS = ("object", "link")
"""Where a link pair's contact normal comes from (``ContactGNConfig.contact_normals``)."""


def check_contact_normals(value: str, error: type[Exception] = ValueError) -> str:
    """``value`` if it is one of :data:`CONTACT_NORMALS`, else ``error`` naming them."""
    if value not in CONTACT_NORMALS:
        raise error(f"contact_normals must be one of {', '.join(CONTACT_NORMALS)}, got "
                    f"{value!r}")
    return value
ROBOT_STATES = ("measured", "commanded")
"""The parametrisations of a pair's proposed force (``ContactGNConfig.force_model``)."""

CONE_EPS = 1e-2
"""``force_model="cone"`` or ``"push"``: the normal force is the smooth absolute value ``sqrt(raw^2
+ eps^2) - eps`` of its output (in the scaled force unit): zero at zero, so an untrained pair
starts without force, and of slope near 1 once ``|raw| >> eps``, so a pair whose force the
optimiser drove to zero can come back (a softplus flattens out there). Its slope vanishes within
``eps`` of zero, so the pairs start away from it (:data:`CONE_START`)."""


CONE_START = 0.1
"""``force_model="cone"`` or ``"push"``: the normal output every pair but the support starts at (a
push of about 0.09 object weights): at zero its smooth absolute value is flat, and a pair started
there never pushed (CubeGrasp trained on the expert's lifted states: the fingers stayed at zero
force and the cube fell)."""


def _smooth_abs_inverse(y: float) -> float:
    return float(np.sqrt((y + CONE_EPS) ** 2 - CONE_EPS ** 2))


def tangent_basis(normals):
    """Two unit tangents ``(e1, e2)`` (each like ``normals``, (..., 3) unit vectors) of each
    normal's tangent plane, right-handed with it: the world axis least aligned with the normal,
    made orthogonal to it, and ``n x e1``. :func:`cone_forces` writes its tangential numbers in
    this basis."""
    import torch

    ax = torch.zeros_like(normals)
    least = normals.abs().argmin(-1, keepdim=True)
    ax.scatter_(-1, least, 1.0)
    e1 = ax - (ax * normals).sum(-1, keepdim=True) * normals
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    return e1, torch.linalg.cross(normals, e1)


def cone_outputs(forces, normals, friction: float, saturate: bool = True,
                 edge: float = 0.999):
    """The inverse of :func:`cone_forces`: the three numbers per pair (in the scaled force
    unit) whose cone force is ``forces`` (B, K, 3, in that unit), for ``normals`` (B, K, 3).
    What the map cannot give is moved to the nearest force it can: a pull (``f . n <= 0``)
    becomes no force, and with ``saturate`` a force outside the cone, or on its edge, keeps
    its normal part and gets the tangential part ``edge`` times ``mu f_n`` long, in its own
    direction."""
    import torch

    e1, e2 = tangent_basis(normals)
    fn = (forces * normals).sum(-1).clamp_min(0.0)
    t1, t2 = (forces * e1).sum(-1), (forces * e2).sum(-1)
    raw_n = ((fn + CONE_EPS) ** 2 - CONE_EPS ** 2).sqrt()
    if not saturate:
        pulled = (forces * normals).sum(-1) <= 0
        return torch.stack([torch.where(pulled, 0.0, t1), torch.where(pulled, 0.0, t2), raw_n],
                           -1)
    tan = (t1 * t1 + t2 * t2).sqrt()
    # |t| = mu f_n |u| / sqrt(1 + |u|^2), so |u| = rho / sqrt(1 - rho^2) for rho = |t| / mu f_n
    rho = torch.where(fn > 0, tan / (friction * fn).clamp_min(1e-300), 0.0).clamp(max=edge)
    length = rho / (1.0 - rho * rho).sqrt()
    scale = torch.where(tan > 0, length / tan.clamp_min(1e-300), 0.0)
    return torch.stack([scale * t1, scale * t2, raw_n], -1)


def cone_forces(raw, normals, friction: float, saturate: bool = True):
    """Forces inside the friction cone from the network's three numbers per pair: ``raw``
    (B, K, 3) = (two tangential, one normal), ``normals`` (B, K, 3) unit inward normals
    (pushing into the object). Returns (B, K, 3) ``f_n n + t`` with ``f_n = sqrt(raw_2^2 +
    CONE_EPS^2) - CONE_EPS >= 0`` and ``t`` in the tangent plane, ``|t| = mu f_n |u| / sqrt(1 +
    |u|^2) < mu f_n`` for ``u`` = the two tangential numbers: every output is a push inside the
    cone, and the map is smooth, so the optimiser moves through the cone's interior.

    ``saturate=False`` (``force_model="push"``): ``t = u`` instead, linear and unbounded (so a
    pair can carry a load by friction before its normal force has grown to hold it; the
    ``cone`` residual then keeps ``|t| <= mu f_n``), the push ``f_n >= 0`` still hard."""

    fn = raw[..., 2].pow(2).add(CONE_EPS ** 2).sqrt() - CONE_EPS
    e1, e2 = tangent_basis(normals)
    u = raw[..., :2]
    if not saturate:
        return fn.unsqueeze(-1) * normals + u[..., :1] * e1 + u[..., 1:] * e2
    shrink = friction / (1.0 + u.pow(2).sum(-1, keepdim=True)).sqrt()
    t = shrink * (u[..., :1] * e1 + u[..., 1:] * e2)
    return fn.unsqueeze(-1) * (normals + t)


def resting_bias(net, template, output_scale: float, force_model: str = "free",
                 balance: bool = False) -> None:
    """Start the network at static equilibrium: the object's support (the table pairs, or the
    palm pair for an in-hand task) proposes forces carrying the object's weight, one table pair
    at the bottom face's centre (several: evenly spread on a ring of half the face's
    half-width, sharing the weight), so the first rollouts do not drop the object (a fall of
    metres over a rollout dwarfs every other residual and the optimiser spends its first steps
    undoing it). The other pairs start at zero force; with ``force_model="cone"`` (or
    ``"push"``) at a normal output of ``CONE_START`` instead (:data:`CONE_EPS` says why). With
    ``balance`` the proposed contact wrench carries the weight instead, and the support pairs
    start at their points without force: :func:`balance_forces` then gives the weight to
    whichever pairs touch (the table at rest, the fingers holding a lifted object)."""
    import torch

    n, k = template.n_joints, len(template.link_names)
    if force_model in ("cone", "push"):
        with torch.no_grad():
            for i in range(template.n_pairs):
                net[-1].bias[n + 9 * i + 8] = CONE_START
    if template.hinge:  # the hinge carries the object
        return
    weight = -template.mass * float(template.gravity[2])
    if balance:
        with torch.no_grad():
            net[-1].bias[wrench_index(template) + 2] = weight / (output_scale
                                                                 * force_unit(template))
    if template.table_z is not None:
        bases = [n + 9 * (k + i) for i in range(template.table_pairs)]
        share = weight / template.table_pairs
    elif template.link_names[-1].endswith("palm"):
        bases, share = [n + 9 * (k - 1)], weight
    else:
        return
    half = template.object_half.detach().numpy()
    with torch.no_grad():
        bias = net[-1].bias
        for i, base in enumerate(bases):
            if template.table_z is not None:
                if len(bases) > 1:
                    a = 2.0 * np.pi * (i + 0.5) / len(bases)
                    bias[base + 0] = 0.5 * half[0] * np.cos(a) / output_scale
                    bias[base + 1] = 0.5 * half[1] * np.sin(a) / output_scale
                bias[base + 2] = -float(half[2]) / output_scale
            if balance:  # the wrench carries the weight; the pairs near the object take it
                continue
            share_raw = share / (output_scale * force_unit(template))
            if force_model in ("cone", "push"):  # the normal's number, pushing up (cone_forces)
                share_raw = _smooth_abs_inverse(share_raw)
            bias[base + 8] = share_raw


BALANCE_GAP = 0.01
"""``balance``: the gap (m) at which a pair takes half the share of the balancing change that a
touching pair takes (:func:`balance_forces`)."""
GATE_FLOOR = 1e-3
"""``balance`` with ``gap_gate``: the least gate a link pair's share of the balancing change is
scaled by (:func:`balance_forces`)."""


def wrench_index(template) -> int:
    """Where the proposed contact wrench's six outputs start (``balance``)."""
    return (template.n_joints + 9 * template.n_pairs + n_torsions(template)
            + n_link_torsions(template))


def pair_gaps(template, state, anchors, link_poses):
    """(B, K) the distance of each pair's bodies: a link's nearest point to the object
    (``anchors``, :func:`encode`) from the object's, and for the table pairs the height of
    the object's lowest corner above the table (0 when below)."""
    import torch

    from trainers.contact_gn.residuals import _geometry
    from trainers.contact_gn.template import quat_to_mat, rotate

    rot = quat_to_mat(state.quat)
    link_pos, link_mat = link_poses
    obj_anchor, link_anchor = anchors
    d = (state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), obj_anchor)
         - link_pos - rotate(link_mat, link_anchor))
    gaps = [d.pow(2).sum(-1).add(1e-12).sqrt()]
    n_table = template.n_pairs - len(template.link_names)
    if n_table:
        low = (state.pos[:, 2:3] + rotate(rot.unsqueeze(1), _geometry(template).corners)[..., 2]
               ).min(-1, keepdim=True).values
        gaps.append(torch.relu(low - template.table_z).expand(-1, n_table))
    return torch.cat(gaps, 1)


def balance_forces(template, state, points, forces, wrench, gaps, torque=None, twists=None,
                   gate=None):
    """The forces (B, K, 3) nearest to ``forces`` whose net force and moment about the object's
    centre of mass (plus ``torque`` (B, 3), a moment already acting, e.g. the table's torsion)
    are ``wrench`` (B, 6): the change of pair ``k`` is weighted by ``1 + (gap_k /
    BALANCE_GAP)^2`` (``gaps`` (B, K), :func:`pair_gaps`), so the pairs in contact take it and
    one far from the object next to none. ``points`` (B, K, 3): the world points on the object
    where the forces act. The moment rows are scaled by the object's size, and a ridge of
    1e-9 of the system's mean diagonal keeps the 6 x 6 solve regular when the points are
    collinear (the wrench is then met as nearly as they allow).

    ``twists = (axes (B, L, 3), moments (B, L))``: the first ``L`` pairs (the links) also
    transmit a moment about their unit ``axes``, corrected with their forces at their pair's
    weight, a moment counted as the force that makes it at the object's size (so a touching
    link's moment is changed before a far pair's force); returns ``(forces, moments)`` then.

    ``gate`` (B, L): the link pairs' gap gates (``gap_gate``); their shares of the change are
    multiplied by it, down to :data:`GATE_FLOOR`, so a far link takes only what the pairs
    near the object cannot make (a moment the table's one point cannot, say). Without the
    floor (or with the forces gated after the correction instead), an untrained CubeGrasp
    network's held-out loss at full consistency was 1e6 against 600 ungated: the template's
    cube slid away within ten steps."""
    import torch

    lever = template.object_half_max
    r = (points - state.pos.unsqueeze(1)) / lever
    zero = torch.zeros_like(r[..., 0])
    skew = torch.stack([torch.stack([zero, -r[..., 2], r[..., 1]], -1),
                        torch.stack([r[..., 2], zero, -r[..., 0]], -1),
                        torch.stack([-r[..., 1], r[..., 0], zero], -1)], -2)  # r x . (B,K,3,3)
    eye = torch.eye(3, dtype=r.dtype).expand_as(skew)
    g = torch.cat([eye, skew], -2)  # (B, K, 6, 3): force and scaled moment of each pair
    inv_w = 1.0 / (1.0 + (gaps / BALANCE_GAP).pow(2))
    if gate is not None:
        inv_w = torch.cat([inv_w[:, :gate.shape[1]] * gate.clamp_min(GATE_FLOOR),
                           inv_w[:, gate.shape[1]:]], 1)
    target = torch.cat([wrench[:, :3], wrench[:, 3:] / lever], -1)
    if torque is not None:
        target = target - torch.cat([torch.zeros_like(torque), torque / lever], -1)
    have = torch.einsum("bkij,bkj->bi", g, forces)
    m = torch.einsum("bk,bkij,bklj->bil", inv_w, g, g)
    if twists is not None:
        axes, moments = twists
        n_tw = axes.shape[1]
        # a moment's column, for the moment / lever: no force, the axis
        col = torch.cat([torch.zeros_like(axes), axes], -1)  # (B, L, 6)
        have = have + torch.einsum("bli,bl->bi", col, moments / lever)
        m = m + torch.einsum("bl,bli,blj->bij", inv_w[:, :n_tw], col, col)
    ridge = 1e-9 * m.diagonal(dim1=-2, dim2=-1).mean(-1)
    m = m + ridge[:, None, None] * torch.eye(6, dtype=r.dtype)
    lam = torch.linalg.solve(m, (target - have).unsqueeze(-1)).squeeze(-1)
    forces = forces + inv_w.unsqueeze(-1) * torch.einsum("bkij,bi->bkj", g, lam)
    if twists is None:
        return forces
    return forces, moments + lever * inv_w[:, :n_tw] * torch.einsum("bli,bi->bl", col, lam)


def passive_support(template, state, forces):
    """``forces`` (B, K, 3) with the table pairs' forces scaled down, where needed, so that
    their summed vertical part is at most the support that brings the object's vertical
    velocity to zero over one step, given its weight and the links' vertical forces: a passive
    table can stop the object, not throw it. A table pulling down is left to the ``cone``
    residual. The object is treated as a point mass here (its spin is not counted)."""
    import torch

    n_links = len(template.link_names)
    table = forces[:, n_links:]
    up = table[..., 2].sum(-1)
    other = forces[:, :n_links, 2].sum(-1)
    need = torch.relu(-template.mass * state.vel[:, 2] / template.dt
                      - template.mass * template.gravity[2] - other)
    scale = torch.where(up > need, need / up.clamp_min(1e-12), torch.ones_like(up))
    return torch.cat([forces[:, :n_links], table * scale[:, None, None]], 1)


def pusher_limit(template, state, qdot, contacts, link_poses=None, *,
                 passive_table: bool = False, friction: float = 0.8,
                 face_scale: float = 1.0):
    """``contacts`` with each link pair's force (and torsion) scaled by a factor in [0, 1],
    where needed, so that the link's push leaves its point on the object moving away from the
    link, along the contact normal, no faster than the link's own point moves over the step.
    A kinematic fingertip pushes an object point only as fast as it moves itself (an
    inelastic push, the velocity level of a unilateral contact); a larger proposed force would
    break the contact within the step. Without it, the template's fingertips spun
    CubeTwoFinger's 36 g cube to 38 rad/s with 0.1-0.2 N in one 0.04 s step, a kick MuJoCo's
    position-servoed fingers cannot give (STUDY.md).

    Per link ``k`` (inward normal ``n_k``, :func:`~trainers.contact_gn.residuals.pair_normals`,
    ``r_k`` from the centre of mass): the separation rate after the step is ``a_k + s_k b_k``,
    where ``a_k`` is that of the object moved by gravity, the table pairs and the other links'
    forces, less the link point's velocity (from the joints after ``qdot``), and ``b_k`` the
    part of link ``k``'s own force along ``n_k``. Of the table pairs only their vertical push
    counts: their friction and moments can only hold the object back (``passive_face``
    recomputes them after this limit from the links' forces) or are a loophole of their own
    (proposed ones), and counting the proposed ones let a network buy a fingertip kick with a
    large opposing table torsion that ``passive_face`` then replaced. A pushing link with
    ``a_k + b_k > 0`` gets ``s_k = clip(-a_k / b_k, 0, 1)``: one pass, each link against the
    others' unscaled forces. Both choices err towards less force. Pulls (``f . n_k < 0``) are
    left to the ``cone`` residual and slip along the face to ``slip``. A free object only.

    With the template's ``pusher_face`` (and its ``passive_face``) the separation rate is
    that after the whole step instead: the table's push limited as ``passive_table`` says
    (:func:`passive_support`), then the face's friction and moments (:func:`face_support`,
    with ``friction`` and ``face_scale``) computed from the links' forces, so that a push the
    face holds moves nothing. The rate is then no longer linear in ``s_k``: it stays put
    while the face holds and rises once the load passes the face's bound, from where the
    face's friction stays at its bound and the rate rises, faster once a second bound (the
    torsion's after the sliding's, say) gives way. A pushing link whose point would leave it
    with every force whole gets the ``s_k`` where the rate after the whole step, with link
    ``k``'s force scaled by ``s_k`` and the others whole, reaches zero: bracketed on a grid
    of fractions, bisected, and taken from a chord or the rising part's secant
    (:func:`_face_scale`; five batched evaluations of the step's support, one of them with
    gradients), and 0 where the point leaves the link even without its push (or the link
    leaves a held object). On a fingertip pushing CubeTwoFinger's resting cube at 3.5 mm/s
    the plain limit keeps 0.07-1.5 % of the push, this one the exact fraction
    (``leaderboards.pusher_cut``)."""
    import torch

    from trainers.contact_gn.residuals import pair_normals
    from trainers.contact_gn.template import quat_to_mat, rotate

    t = template
    n_links = len(t.link_names)
    if link_poses is None:
        link_poses = t.link_poses(state.q)
    q_next, _ = t.robot_step(state.q, state.lag, qdot)
    pos_n, mat_n = t.link_poses(q_next)
    partner = contacts.partner_points[:, :n_links]
    v_link = (pos_n + rotate(mat_n, partner) - link_poses[0]
              - rotate(link_poses[1], partner)) / t.dt
    rot = quat_to_mat(state.quat)
    r = rotate(rot.unsqueeze(1), contacts.obj_points)  # (B, K, 3) from the centre of mass
    normals = pair_normals(t, state.quat, contacts.obj_points[:, :n_links], partner,
                           link_poses[1])
    f = contacts.forces
    f_links = f[:, :n_links]
    rl = r[:, :n_links]
    pushing = (f_links * normals).sum(-1) > 0
    if getattr(t, "pusher_face", False):  # (the template has a passive face)
        limited, whole = _face_scale(t, state, qdot, contacts, rl, normals, v_link,
                                     passive_table, friction, face_scale)
        scale = torch.where(pushing & (whole > 0), limited, torch.ones_like(whole))
    else:
        inertia = rot @ t.inertia @ rot.transpose(-1, -2)
        inv = torch.linalg.inv(inertia)

        def spin(moment):  # the angular velocity change over the step of a moment
            shape = (inv.shape[0],) + (1,) * (moment.dim() - 2) + (3, 3)
            return t.dt * (inv.reshape(shape) @ moment.unsqueeze(-1)).squeeze(-1)

        own_moment = torch.linalg.cross(rl, f_links, dim=-1)  # (B, L, 3)
        if contacts.link_torsion is not None:
            own_moment = own_moment + contacts.link_torsion.unsqueeze(-1) * contacts.link_axes
        gyro = torch.linalg.cross(state.omega, rotate(inertia, state.omega), dim=-1)
        # the object's velocities after the step under everything but the links (of the
        # table pairs, only their vertical push), then each link's own part
        support = torch.zeros_like(state.vel)
        support[:, 2] = f[:, n_links:, 2].sum(-1)
        vel = state.vel + t.dt * (t.gravity + support / t.mass)
        omega = state.omega - spin(gyro)
        dv = t.dt * f_links / t.mass  # (B, L, 3)
        dw = spin(own_moment)  # (B, L, 3)
        all_v, all_w = vel + dv.sum(1), omega + dw.sum(1)
        others_v = all_v.unsqueeze(1) - dv  # (B, L, 3): everything but link k itself
        others_w = all_w.unsqueeze(1) - dw
        a = ((others_v + torch.linalg.cross(others_w, rl, dim=-1) - v_link) * normals).sum(-1)
        b = ((dv + torch.linalg.cross(dw, rl, dim=-1)) * normals).sum(-1)
        cap = pushing & (b > 1e-12) & (a + b > 0)
        scale = torch.where(cap, (-a / b.clamp_min(1e-12)).clamp(0.0, 1.0),
                            torch.ones_like(a))
    contacts.forces = torch.cat([f_links * scale.unsqueeze(-1), f[:, n_links:]], 1)
    if contacts.link_torsion is not None:
        contacts.link_torsion = contacts.link_torsion * scale
    return contacts


PUSHER_GRID = (0.0, 1.0 / 128, 1.0 / 64, 1.0 / 32, 1.0 / 16, 0.125, 0.25, 0.5)
"""The fractions of a link's force, besides the whole of it, at which :func:`pusher_limit`
with ``pusher_face`` first evaluates the step to bracket the force it keeps."""
PUSHER_BISECTIONS = 3
"""Bisections of that bracket before its chord is taken."""


def _face_rates(t, state, qdot, contacts, rl, normals, v_link, keep, passive_table: bool,
                friction: float, face_scale):
    """For :func:`pusher_limit` with ``pusher_face``: the rate (V, B, L) at which each
    link's point on the object (``rl`` (B, L, 3) from the centre of mass, inward normals
    ``normals``) moves away from the link (``v_link`` (B, L, 3)) after the whole step, in
    each of ``V`` variants of it with the links' forces and torsions scaled by ``keep``
    (V, B, L): one batch through :func:`passive_support` (with ``passive_table``) and
    :func:`face_support`, then the template's step."""
    import torch

    from trainers.contact_gn.residuals import Contacts
    from trainers.contact_gn.template import State, quat_to_mat, rotate

    n_links = len(t.link_names)
    variants, batch = keep.shape[0], state.pos.shape[0]

    def rep(x):
        if x is None:
            return None
        return x.unsqueeze(0).expand(variants, *x.shape).reshape(variants * batch,
                                                                 *x.shape[1:])

    f = contacts.forces
    links = f[:, :n_links].unsqueeze(0) * keep.unsqueeze(-1)
    table = f[:, n_links:].unsqueeze(0).expand(variants, *f[:, n_links:].shape)
    forces = torch.cat([links, table], 2).reshape(variants * batch, *f.shape[1:])
    link_torsion = contacts.link_torsion
    if link_torsion is not None:
        link_torsion = (link_torsion.unsqueeze(0) * keep).reshape(variants * batch, n_links)
    st = State(q=rep(state.q), pos=rep(state.pos), quat=rep(state.quat), vel=rep(state.vel),
               omega=rep(state.omega), qdot=rep(state.qdot), lag=rep(state.lag))
    c = Contacts(rep(contacts.obj_points), rep(contacts.partner_points), forces,
                 rep(contacts.torsion), link_torsion, rep(contacts.link_axes))
    if passive_table and t.table_z is not None:
        c.forces = passive_support(t, st, c.forces)
    (c.obj_points, c.partner_points, c.forces, c.torsion,
     c.support_moment) = face_support(t, st, c, friction, face_scale)
    world = st.pos.unsqueeze(1) + rotate(quat_to_mat(st.quat).unsqueeze(1), c.obj_points)
    nxt = t.step(st, rep(qdot), world, c.forces, torque=c.torque())
    vel = nxt.vel.reshape(variants, batch, 1, 3)
    omega = nxt.omega.reshape(variants, batch, 1, 3).expand(variants, batch, n_links, 3)
    return ((vel + torch.linalg.cross(omega, rl.unsqueeze(0).expand_as(omega), dim=-1)
             - v_link.unsqueeze(0)) * normals.unsqueeze(0)).sum(-1)


def _face_scale(t, state, qdot, contacts, rl, normals, v_link, passive_table: bool,
                friction: float, face_scale):
    """``(scale (B, L), whole (B, L))``: :func:`pusher_limit`'s factor per link with
    ``pusher_face``, and the separation rate with every force whole (:func:`_face_rates`).
    The rate of link ``k``'s point, with its force scaled by ``s`` and the others whole, is
    evaluated at ``s`` in :data:`PUSHER_GRID`, 1 and 2 to bracket its zero in ``[0, 1]``,
    and the bracket ``[lo, hi]`` halved :data:`PUSHER_BISECTIONS` times. The rate is
    non-decreasing and convex in ``s``: flat while the face holds, rising once the load
    passes a bound. Where the rate at ``lo`` is already rising, the chord across the bracket
    is taken (it crosses zero no later than the rate does, towards less force). Where ``lo``
    is still held, the kink lies inside the bracket and that chord would stop short of it
    (and the face would hold the whole push); then the rising part is extrapolated back to
    zero along the secant through ``hi`` and the next fraction evaluated above it, which is
    exact where the rate rises linearly from the kink on (one bound passed) and may
    overshoot by the curvature of a second. The bracketing runs on detached copies (its
    choices are discrete); the three points are evaluated again with gradients, so the
    factor has the derivative of the zero it takes."""
    import dataclasses

    import torch

    from trainers.contact_gn.template import State

    n_links = len(t.link_names)
    batch = state.pos.shape[0]
    dtype = state.pos.dtype
    ones = torch.ones(1, batch, n_links, dtype=dtype)
    eye = torch.eye(n_links, dtype=dtype).unsqueeze(1)  # (L, 1, L)

    def detach(x):
        return None if x is None else x.detach()

    st_d = State(**{k: detach(getattr(state, k)) for k in
                    ("q", "pos", "quat", "vel", "omega", "qdot", "lag")})
    c_d = dataclasses.replace(contacts, **{k: detach(getattr(contacts, k)) for k in (
        "obj_points", "partner_points", "forces", "torsion", "link_torsion", "link_axes",
        "support_moment")})
    args_d = (rl.detach(), normals.detach(), v_link.detach())

    def own(fracs, st, c, args):  # link k's rate with its force at fracs (N, B, L)[., k]
        keep = ones.unsqueeze(0) - (1.0 - fracs.transpose(1, 2).unsqueeze(-1)) * eye
        # (N, L, B, L): in row (n, k) link k at fracs[n, :, k], the others whole
        keep = keep.reshape(-1, batch, n_links)
        sep = _face_rates(t, st, qdot.detach() if st is st_d else qdot, c, *args, keep,
                          passive_table, friction, face_scale)
        sep = sep.reshape(fracs.shape[0], n_links, batch, n_links)
        return torch.diagonal(sep, dim1=1, dim2=3)  # (N, B, L)

    # the grid, the whole force, and twice it (only for the slope past the whole force)
    grid = torch.tensor(PUSHER_GRID + (1.0, 2.0), dtype=dtype)
    whole_at = len(PUSHER_GRID)
    fracs = grid.reshape(-1, 1, 1).expand(-1, batch, n_links)
    rates = own(fracs, st_d, c_d, args_d)  # (G + 2, B, L)
    # the first fraction past zero (used only where the whole force is past it)
    right = (rates[:whole_at + 1] > 0).to(dtype).argmax(0).clamp_min(1)
    lo, hi, hi2 = grid[right - 1], grid[right], grid[right + 1]
    for _ in range(PUSHER_BISECTIONS):
        mid = 0.5 * (lo + hi)
        past = own(mid.unsqueeze(0), st_d, c_d, args_d)[0] > 0
        lo, hi, hi2 = (torch.where(past, lo, mid), torch.where(past, mid, hi),
                       torch.where(past, hi, hi2))
    ends = own(torch.stack([lo, hi, hi2]), state, contacts, (rl, normals, v_link))
    r_lo, r_hi, r_hi2 = ends[0], ends[1], ends[2]
    chord = lo + (hi - lo) * (-r_lo / (r_hi - r_lo).clamp_min(1e-12)).clamp(0.0, 1.0)
    # lo still held (its rate that without the push): the rate rises from a kink between lo
    # and hi, so extrapolate the rising part, through hi and hi2, back to zero instead
    slope = (r_hi2 - r_hi) / (hi2 - hi).clamp_min(1e-12)
    back = torch.minimum(torch.maximum(hi - r_hi / slope.clamp_min(1e-12), lo), hi)
    held = (r_lo.detach() <= rates[0] + 1e-12) & (slope > 0)
    scale = torch.where(held, back, chord)
    # the object's point leaves the link even without its push: no force
    scale = torch.where(rates[0] > 0, torch.zeros_like(scale), scale)
    return scale, rates[whole_at]


def face_support(template, state, contacts, friction: float, torsion_scale: float = 1.0):
    """The table face's passive friction and moments on the object: ``(obj_points (B, K, 3),
    partner_points (B, K, 3), forces (B, K, 3), torsion (B, P), tipping (B, 3))``.

    The table pairs act at the point of the face below the object's centre (its centre for
    a box resting on a face; on the table plane for their partners): where the face's
    pressure acts is passive, and the tipping moment below stands for it. First the table
    pairs' horizontal forces are replaced by the friction that stops the object sliding over
    the step, given the links' horizontal forces, its length clipped to ``friction x f_n``
    (``f_n`` the table pairs' summed normal force; ``friction`` is the template's
    ``face_friction`` where it has one) and shared evenly: a proposed tangential
    table force at a point off the face's centre would otherwise turn the object by itself.
    Then the moment that brings the object's turn to rest over the step, given the moments
    of all the pairs' forces (at their points) and of the links'
    torsion, is split in two. Its vertical part, the torsional friction,
    is clipped to ``+- torsion_scale x friction x torsion_radius x f_n`` and shared evenly
    among the table pairs (``torsion_scale``: ``passive_face_ramp``). Its horizontal part,
    the tipping moment of the face's pressure, has its length clipped to ``f_n x`` the
    object's least half-width (the centre of pressure stays within the face). Exact for an
    object whose inertia is the same about every axis (the cube), whose gyroscopic moment is
    then zero. With the template's ``coupled_face`` the sliding friction and the torsion
    share one bound instead of one each: where the sliding force and the moment that would
    stop the object pass ``|f| / (friction f_n) + |tau| / (torsion_scale x friction x
    torsion_radius x f_n) <= 1``, both are scaled down by one factor onto it (MuJoCo's
    resting box gives way along about that line, ``leaderboards.face_limit``).
    With the template's ``table_creep`` (:mod:`~trainers.contact_gn.creep`) the
    sliding friction and the torsion hold back a little less than that, by the factor that
    leaves the object sliding and turning on at MuJoCo's measured creep rate for that load,
    before they are clipped to their bounds."""
    import torch

    from trainers.contact_gn.creep import hold_factor
    from trainers.contact_gn.template import quat_to_mat, rotate

    n_links = len(template.link_names)
    forces = contacts.forces
    pairs = forces.shape[1] - n_links
    rot = quat_to_mat(state.quat)
    below = state.pos.clone()
    below[:, 2] = below[:, 2] - template.object_half_min
    obj_table = torch.einsum("bji,bj->bi", rot, below - state.pos)  # object frame
    obj_points = torch.cat([contacts.obj_points[:, :n_links],
                            obj_table.unsqueeze(1).expand(-1, pairs, 3)], 1)
    on_table = torch.cat([below[:, :2], torch.full_like(below[:, 2:], template.table_z)], -1)
    partner_points = torch.cat([contacts.partner_points[:, :n_links],
                                on_table.unsqueeze(1).expand(-1, pairs, 3)], 1)
    points = state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), obj_points)
    fn = torch.relu(forces[:, n_links:, 2].sum(-1))
    slide = -(template.mass * state.vel[:, :2] / template.dt + forces[:, :n_links, :2].sum(1))
    length = slide.pow(2).sum(-1).add(1e-30).sqrt()
    creep = getattr(template, "table_creep", None)
    if creep is not None:  # MuJoCo's soft friction: the object slides on at its creep rate
        slide = slide * hold_factor(creep["slide"], length, fn, template.mass / template.dt
                                    ).unsqueeze(-1)
        length = slide.pow(2).sum(-1).add(1e-30).sqrt()
    face = getattr(template, "face_friction", None)
    friction = friction if face is None else face
    slide_bound = friction * fn
    inertia = rot @ template.inertia @ rot.transpose(-1, -2)
    spin_bound = (torsion_scale * friction * template.torsion_radius) * fn
    coupled = getattr(template, "coupled_face", False)
    if coupled:
        # one bound for both: the vertical moment that stops the turn does not depend on the
        # face's sliding friction (it acts below the centre of mass), so take it first
        moment = torch.linalg.cross(points[:, :n_links] - state.pos.unsqueeze(1),
                                    forces[:, :n_links], dim=-1).sum(1)
        if contacts.link_torsion is not None:
            moment = moment + (contacts.link_torsion.unsqueeze(-1)
                               * contacts.link_axes).sum(1)
        hold = -(torch.einsum("bij,bj->bi", inertia, state.omega)[:, 2] / template.dt
                 + moment[:, 2])
        if creep is not None:
            hold = hold * hold_factor(creep["torsion"], hold.abs(),
                                      template.torsion_radius * fn,
                                      inertia[:, 2, 2] / template.dt)
        used = (length / slide_bound.clamp_min(1e-30)
                + hold.pow(2).add(1e-30).sqrt() / spin_bound.clamp_min(1e-30))
        share = 1.0 / torch.maximum(used, torch.ones_like(used))
        slide = slide * share.unsqueeze(-1)
        tau = hold * share
    else:
        slide = slide * (slide_bound / torch.maximum(length, slide_bound.clamp_min(1e-30))
                         ).unsqueeze(-1)
    table = torch.cat([(slide / pairs).unsqueeze(1).expand(-1, pairs, 2),
                       forces[:, n_links:, 2:]], -1)
    forces = torch.cat([forces[:, :n_links], table], 1)
    moment = torch.linalg.cross(points - state.pos.unsqueeze(1), forces, dim=-1).sum(1)
    if contacts.link_torsion is not None:
        moment = moment + (contacts.link_torsion.unsqueeze(-1) * contacts.link_axes).sum(1)
    need = -(torch.einsum("bij,bj->bi", inertia, state.omega) / template.dt + moment)
    if not coupled:
        hold = need[:, 2]
        if creep is not None:  # and turns on at its creep rate
            hold = hold * hold_factor(creep["torsion"], hold.abs(),
                                      template.torsion_radius * fn,
                                      inertia[:, 2, 2] / template.dt)
        tau = torch.minimum(torch.maximum(hold, -spin_bound), spin_bound)
    tip = need[:, :2]
    tip_bound = template.object_half_min * fn
    length = tip.pow(2).sum(-1).add(1e-30).sqrt()
    tip = tip * (tip_bound / torch.maximum(length, tip_bound.clamp_min(1e-30))).unsqueeze(-1)
    tipping = torch.cat([tip, torch.zeros_like(tip[:, :1])], -1)
    return (obj_points, partner_points, forces,
            (tau / pairs).unsqueeze(-1).expand(-1, pairs).clone(), tipping)


def decode(template, out, state, output_scale, velocity_scale, anchors, *,
           force_model: str = "free", friction: float = 0.8, balance: bool = False,
           link_poses=None, passive_table: bool = False, gap_gate: float = 0.0,
           face_scale: float = 1.0, pusher: bool = False):
    """Network output -> (joint velocities, Contacts). Link pairs' points are offsets from the
    nearest points of link and object (``anchors``, from :func:`encode`). ``force_model``: as
    :class:`ContactGNConfig` has it; ``friction``: the cone's ``mu`` (``Weights.friction``);
    ``balance``: correct the forces to the proposed contact wrench (:func:`balance_forces`),
    with the contact links' ``link_poses`` (positions, rotations) when already computed;
    ``gap_gate``: scale the link pairs' forces and moments by their gaps (see
    :class:`ContactGNConfig`); ``passive_table``: then limit the table's push
    (:func:`passive_support`); ``face_scale``: the passive face's torsion bound factor
    (:func:`face_support`); ``pusher``: limit each link's push to its own motion
    (:func:`pusher_limit`, before the passive table). With the template's ``link_torsion`` the
    contacts also carry each link's moment about its contact normal (``Contacts.link_torsion``,
    ``link_axes``), which ``balance`` corrects too."""
    import torch

    from trainers.contact_gn.residuals import Contacts, pair_normals
    from trainers.contact_gn.template import quat_to_mat, rotate

    n, k = template.n_joints, template.n_pairs
    n_links = len(template.link_names)
    qdot = limit_command(template, velocity_scale * out[:, :n], state.qdot, state.q, state.lag)
    c = output_scale * out[:, n:n + 9 * k].reshape(-1, k, 9)
    torsion = None
    if n_torsions(template):  # in units of the force's unit times the lever
        torsion = (output_scale * force_unit(template) * template.torsion_radius) * \
            out[:, n + 9 * k:n + 9 * k + n_torsions(template)]
    obj, partner, force = c[..., 0:3], c[..., 3:6], c[..., 6:9] * force_unit(template)
    obj_anchor, link_anchor = anchors
    table_obj = obj[:, n_links:]
    if template.table_corners:
        # the four corners lowest in the world (a piecewise-constant choice)
        from trainers.contact_gn.residuals import _geometry

        corners = _geometry(template).corners  # (8, 3), object frame
        low = rotate(quat_to_mat(state.quat).unsqueeze(1), corners)[..., 2]  # (B, 8)
        idx = low.topk(4, dim=-1, largest=False).indices
        table_obj = corners[idx]
    obj = torch.cat([obj[:, :n_links] + obj_anchor, table_obj], 1)
    partner = torch.cat([partner[:, :n_links] + link_anchor, partner[:, n_links:]], 1)
    if template.table_z is not None:
        # table points: each object point's world position plus an offset, on the table plane
        rot = quat_to_mat(state.quat)
        p_world = state.pos.unsqueeze(1) + rotate(rot.unsqueeze(1), obj[:, n_links:])
        xy = p_world[..., :2] + partner[:, n_links:, :2]
        z = torch.full_like(xy[..., :1], template.table_z) + partner[:, n_links:, 2:3]
        partner = torch.cat([partner[:, :n_links], torch.cat([xy, z], -1)], 1)
    inward = None  # the link pairs' contact normals, where a step needs them
    if force_model in ("cone", "push") or n_link_torsions(template):
        link_mat = None
        if getattr(template, "contact_normals", "object") == "link":
            if link_poses is None:
                link_poses = template.link_poses(state.q)
            link_mat = link_poses[1]
        inward = pair_normals(template, state.quat, obj[:, :n_links], partner[:, :n_links],
                              link_mat)
    if force_model in ("cone", "push"):
        normals = inward
        if template.table_z is not None:
            up = torch.zeros_like(normals[:, :1]).expand(-1, k - n_links, 3).clone()
            up[..., 2] = 1.0
            normals = torch.cat([normals, up], 1)
        raw = out[:, n:n + 9 * k].reshape(-1, k, 9)[..., 6:9]
        force = (output_scale * force_unit(template)) * cone_forces(
            raw, normals, friction, saturate=force_model == "cone")
    elif force_model not in FORCE_MODELS:
        raise ValueError(f"force_model must be one of {', '.join(FORCE_MODELS)}, got "
                         f"{force_model!r}")
    contacts = Contacts(obj, partner, force, torsion)
    if n_link_torsions(template):  # in units of the force's unit times each link's mu
        start = n + 9 * k + n_torsions(template)
        contacts.link_torsion = (output_scale * force_unit(template)) * \
            template.link_torsion_mu * out[:, start:start + n_links]
        contacts.link_axes = inward
    gate = gaps = None
    # a tensor gate (the ramped gate of a compiled step) is on: only a positive gap_gate ramps
    gated = isinstance(gap_gate, torch.Tensor) or gap_gate > 0
    if gated or balance:
        if link_poses is None:
            link_poses = template.link_poses(state.q)
        gaps = pair_gaps(template, state, anchors, link_poses)
    if gated:  # the links' proposals reach the object only near it
        gate = torch.exp(-(gaps[:, :n_links] / gap_gate).pow(2))
        contacts.forces = torch.cat([contacts.forces[:, :n_links] * gate.unsqueeze(-1),
                                     contacts.forces[:, n_links:]], 1)
        if contacts.link_torsion is not None:
            contacts.link_torsion = contacts.link_torsion * gate
    if balance:
        if template.hinge:
            raise ValueError("balance needs a free object: a hinge takes part of the wrench")
        w = out[:, wrench_index(template):wrench_index(template) + 6]
        unit = output_scale * force_unit(template)
        wrench = torch.cat([unit * w[:, :3],
                            (unit * template.object_half_max) * w[:, 3:]], -1)
        world = state.pos.unsqueeze(1) + rotate(quat_to_mat(state.quat).unsqueeze(1), obj)
        if contacts.link_torsion is None:
            contacts.forces = balance_forces(template, state, world, contacts.forces, wrench,
                                             gaps, contacts.torque(), gate=gate)
        else:
            contacts.forces, contacts.link_torsion = balance_forces(
                template, state, world, contacts.forces, wrench, gaps, contacts.table_torque(),
                twists=(contacts.link_axes, contacts.link_torsion), gate=gate)
    if pusher:
        contacts = pusher_limit(template, state, qdot, contacts, link_poses,
                                passive_table=passive_table, friction=friction,
                                face_scale=face_scale)
    if passive_table and template.table_z is not None:
        contacts.forces = passive_support(template, state, contacts.forces)
    if getattr(template, "passive_face", False):
        (contacts.obj_points, contacts.partner_points, contacts.forces, contacts.torsion,
         contacts.support_moment) = face_support(template, state, contacts, friction,
                                                 face_scale)
    return qdot, contacts


def initial_network(template, config, dtype):
    """The untrained policy network of ``config`` for ``template`` (torch ``dtype``): small
    outputs, and with proposed contacts the support carrying the object (:func:`resting_bias`);
    its parameters come from torch's current random state."""
    net = make_network(n_features(template),
                       n_outputs(template, config.contact_model, config.balance),
                       config.hidden, dtype)
    if config.contact_model == "proposed":
        resting_bias(net, template, config.output_scale, config.force_model, config.balance)
    return net


def consistency_weight(start: float, frac: float, ramp: float) -> float:
    """The continuation's consistency weight at ``frac`` of the run: geometric from ``start``
    to 1 over the first ``ramp`` of it, then 1 (the trainer's and the open-loop study's)."""
    if ramp <= 0 or frac >= ramp:
        return 1.0
    return float(start ** (1.0 - frac / ramp))


def step_ramps(gap_gate: float, gap_gate_ramp: bool, passive_face_ramp: bool,
               consistency: float) -> tuple[float, float]:
    """``(gap gate, face scale)`` of a step at the consistency weight ``consistency``: the
    gate widened by 1 / consistency with ``gap_gate_ramp``, the face scaled by it with
    ``passive_face_ramp`` (:class:`ContactGNConfig`)."""
    gate = gap_gate / max(consistency, 1e-6) if gap_gate_ramp else gap_gate
    return gate, (consistency if passive_face_ramp else 1.0)


def residual_weights(config):
    """The :class:`~trainers.contact_gn.residuals.Weights` of ``config``: the defaults, its
    ``weights`` over them, the task weights times its ``task_scale``."""
    from trainers.contact_gn.residuals import Weights

    w = dataclasses.replace(Weights(), **{k: float(v) for k, v in config.weights.items()})
    return dataclasses.replace(w, task_pos=w.task_pos * config.task_scale,
                               task_rot=w.task_rot * config.task_scale)


def link_load(template, q, link_poses, contacts):
    """(B, n) the generalized forces the proposed link contacts put on the robot's joints at
    ``q`` (the reactions of their forces and torsional moments on the links, acting at the
    links' proposed points; ``link_poses``: the links' world positions and rotations at
    ``q``), or None where the template's servos feel no load (no ``servo_load``)."""
    if template.servo_kp is None:
        return None
    from trainers.contact_gn.template import rotate

    n = len(template.link_names)
    pos, mat = link_poses
    points = pos + rotate(mat, contacts.partner_points[:, :n])
    moments = None
    if contacts.link_torsion is not None:
        moments = -contacts.link_torsion.unsqueeze(-1) * contacts.link_axes
    return template.contact_load(q, points, -contacts.forces[:, :n], moments)


def proposed_step(template, state, poses, out, anchors, goal_pos, goal_quat, weights,
                  consistency: float, *, output_scale: float, velocity_scale: float,
                  force_model: str = "free", friction_model: str = "stick",
                  balance: bool = False, passive_table: bool = False,
                  gap_gate: float = 0.0, face_scale: float = 1.0, pusher: bool = False):
    """One step of a contact-proposal rollout from the outputs ``out`` (B, n_outputs) at
    ``state`` (its :meth:`~trainers.contact_gn.template.TemplateModel.body_poses` ``poses``
    and :func:`encode` ``anchors``): decode them, step the template, and weigh the step's
    residual terms (:func:`~trainers.contact_gn.residuals.step_residuals`). Returns ``(next
    state, its body poses, the terms, the contacts)``; training and the open-loop study
    (:mod:`trainers.contact_gn.openloop`) share it."""
    import torch

    from trainers.contact_gn.residuals import self_collision_residual, step_residuals
    from trainers.contact_gn.template import quat_to_mat

    t = template
    n_links = len(t.link_names)
    n_first = n_links + len(t.extra_names)  # the collision bodies' first index
    qdot, contacts = decode(t, out, state, output_scale, velocity_scale, anchors,
                            force_model=force_model, friction=weights.friction,
                            balance=balance, passive_table=passive_table, gap_gate=gap_gate,
                            face_scale=face_scale, pusher=pusher,
                            link_poses=(poses[0][:, :n_links], poses[1][:, :n_links]))
    world = state.pos.unsqueeze(1) + torch.einsum(
        "bij,bkj->bki", quat_to_mat(state.quat), contacts.obj_points)
    nxt = t.step(state, qdot, world, contacts.forces, torque=contacts.torque(),
                 load=link_load(t, state.q, (poses[0][:, :n_links], poses[1][:, :n_links]),
                                contacts))
    poses_next = t.body_poses(nxt.q)
    terms = step_residuals(
        t, state, nxt, qdot, contacts, goal_pos, goal_quat, weights, consistency,
        friction_model=friction_model, anchors=anchors,
        poses=(poses[0][:, :n_links], poses[1][:, :n_links]),
        poses_next=(poses_next[0][:, :n_links], poses_next[1][:, :n_links]),
        collision_poses=(poses[0][:, n_first:], poses[1][:, n_first:]))
    if len(t.self_pairs["body"]):
        terms["self_collision"] = self_collision_residual(t, *poses_next, weights)
    return nxt, poses_next, terms, contacts


# ------------------------------------------------------------------------ the trainer
CONTACT_SERVO_FORCE = 0.02
"""N: the proposed force from which ``contact_servo`` closes a link's gap (about a
twentieth of CubeTwoFinger's cube's weight)."""


class ContactGNPolicy(BasePolicy):
    """Deploys a trained contact-proposal network in the env (``joint_pos`` actions)."""

    def __init__(self, *, weights: dict[str, np.ndarray], links, hidden, output_scale: float,
                 velocity_scale: float, stiffness: float, loss_curve=None,
                 contact_model: str = "proposed", table_pairs: int = 1,
                 table_corners: bool = False, table_torsion: bool = False,
                 force_model: str = "free", friction: float = 0.8, balance: bool = False,
                 passive_table: bool = False, robot_state: str = "measured",
                 link_torsion: bool = False, command_margin: float = COMMAND_MARGIN,
                 servo_lag: bool = False, gap_gate: float = 0.0,
                 passive_face: bool = False, pusher_limit: bool = False,
                 offset_rate_limit: bool = True, contact_servo: bool = False,
                 target_limit: bool = False,
                 servo_load: bool = False, contact_normals: str = "object",
                 table_creep: bool = False, pusher_face: bool = False,
                 coupled_face: bool = False, face_friction: str = "cone", **info) -> None:
        super().__init__(**info)
        self.face_friction = check_face_friction(face_friction, passive_face, CheckpointError)
        self.table_creep = bool(table_creep)
        if pusher_face and not (pusher_limit and passive_face):
            raise CheckpointError("pusher_face needs pusher_limit and passive_face")
        self.pusher_face = bool(pusher_face)
        if coupled_face and not passive_face:
            raise CheckpointError("coupled_face needs passive_face")
        self.coupled_face = bool(coupled_face)
        self.contact_normals = check_contact_normals(contact_normals, CheckpointError)
        self.offset_rate_limit = bool(offset_rate_limit)
        self.contact_servo = bool(contact_servo)
        if servo_load and not servo_lag:
            raise CheckpointError("servo_load needs servo_lag (the servos it loads)")
        self.servo_load = bool(servo_load)
        self.target_limit = bool(target_limit)
        self.passive_face = bool(passive_face)
        self.pusher_limit = bool(pusher_limit)
        if not (isinstance(gap_gate, int | float) and math.isfinite(gap_gate) and gap_gate >= 0):
            raise CheckpointError(f"gap_gate must be a finite number >= 0, got {gap_gate!r}")
        self.gap_gate = float(gap_gate)
        self.link_torsion = bool(link_torsion)
        self.servo_lag = bool(servo_lag)
        if not (isinstance(command_margin, int | float) and 0.0 < command_margin <= 1.0):
            raise CheckpointError(f"command_margin must be a number in (0, 1], got "
                                  f"{command_margin!r}")
        self.command_margin = float(command_margin)
        if robot_state not in ROBOT_STATES:
            raise CheckpointError(f"robot_state must be one of {', '.join(ROBOT_STATES)}, got "
                                  f"{robot_state!r}")
        self.robot_state = robot_state
        self.balance = bool(balance)
        self.passive_table = bool(passive_table)
        if force_model not in FORCE_MODELS:
            raise CheckpointError(f"force_model must be one of {', '.join(FORCE_MODELS)}, got "
                                  f"{force_model!r}")
        if not (isinstance(friction, int | float) and math.isfinite(friction) and friction > 0):
            raise CheckpointError(f"friction must be a finite number > 0, got {friction!r}")
        self.force_model, self.friction = force_model, float(friction)
        if contact_model not in ("proposed", "penalty"):
            raise CheckpointError(f"contact_model must be proposed or penalty, got "
                                  f"{contact_model!r}")
        self.contact_model = contact_model
        if int(table_pairs) < 1:
            raise CheckpointError(f"table_pairs must be >= 1, got {table_pairs!r}")
        self.table_pairs = int(table_pairs)
        self.table_corners = bool(table_corners)
        self.table_torsion = bool(table_torsion)
        self.weights = {k: np.asarray(v) for k, v in weights.items()}
        self.links = tuple(links)
        self.hidden = tuple(int(h) for h in hidden)
        self.output_scale, self.velocity_scale = float(output_scale), float(velocity_scale)
        self.stiffness = float(stiffness)
        self.loss_curve = list(loss_curve or [])  # training loss, not success: kept out of the
        self._env = None                           # result's learning_curve
        self._targets = None
        self._q = None  # the commanded joint positions (robot_state="commanded")
        self._lag = None  # their modelled lag (servo_lag)
        self._plan = []  # follow_plan's remaining (command, contacts)
        self.last_forces = np.zeros((0, 3))  # the forces proposed at the last act() (K, 3)
        self._jac = None

    def bind(self, env) -> None:
        import torch

        self._env = env
        try:
            self.template = template_for(env, self.links, "float64",
                                         table_pairs=self.table_pairs,
                                         table_corners=self.table_corners,
                                         table_torsion=self.table_torsion,
                                         link_torsion=self.link_torsion,
                                         command_margin=self.command_margin,
                                         servo_lag=self.servo_lag,
                                         passive_face=self.passive_face,
                                         target_limit=self.target_limit,
                                         servo_load=self.servo_load,
                                         contact_normals=self.contact_normals,
                                         table_creep=self.table_creep,
                                         pusher_face=self.pusher_face,
                                         coupled_face=self.coupled_face,
                                         face_friction=self.face_friction)
        except ValueError as e:
            raise CheckpointError(f"this contact_gn policy does not fit "
                                  f"{env.spec.id if env.spec else env}: {e}") from None
        n_in = n_features(self.template)
        if self.balance and self.template.hinge:
            raise CheckpointError("a balance policy needs a free object; "
                                  f"{env.spec.id if env.spec else env} has a hinged one")
        n_out = n_outputs(self.template, self.contact_model, self.balance)
        net = make_network(n_in, n_out, self.hidden, torch.float64)
        state = net.state_dict()
        if set(state) != set(self.weights) or any(
                tuple(state[k].shape) != self.weights[k].shape for k in state):
            raise CheckpointError(f"contact_gn weights do not fit a {n_in} -> {self.hidden} -> "
                                  f"{n_out} network for {env.spec.id if env.spec else env}")
        net.load_state_dict({k: torch.as_tensor(v) for k, v in self.weights.items()})
        self.net = net.eval()
        self._targets = None
        self._jac = None

    def reset(self, seed: int | None = None) -> None:
        self._targets = None
        self._q = self._lag = None
        self._plan = []

    def _observe(self, command):
        """``(State, goal_pos, goal_quat)``: the template state of the bound env now (one
        rollout), with ``command`` as the last joint velocity command."""
        import torch

        env, t = self._env, self.template
        d = env.data
        pose = object_pose(t, env)
        state = t.initial_state(d.qpos[None], d.qvel[None],
                                None if pose is None else (pose[0][None], pose[1][None]))
        goal_pos, goal_quat = goal_of(env.task, env, t)
        gp = None if goal_pos is None else torch.as_tensor(goal_pos[None])
        gq = None if goal_quat is None else torch.as_tensor(goal_quat[None])
        if self.robot_state == "commanded" and self._q is not None:
            state = dataclasses.replace(state, q=self._q, lag=self._lag)
        elif t.servo_tau is not None and self._targets is not None:
            # the lag MuJoCo's joints have now behind the targets the policy integrated
            lag = torch.as_tensor(self._targets[None], dtype=t.dtype) - state.q
            state = dataclasses.replace(state, lag=lag)
        return dataclasses.replace(state, qdot=command), gp, gq

    def act(self, obs) -> np.ndarray:
        import torch

        if self._env is None:
            raise RuntimeError("ContactGNPolicy reads the simulator state: call "
                               "policy.bind(env.unwrapped) first (the harness does)")
        env, t = self._env, self.template
        if self._targets is None:  # a new episode: the robot starts at rest
            self._targets = env.data.ctrl[env.active_actuators].copy()
            self._command = torch.zeros(1, t.n_joints, dtype=t.dtype)
            self._offset = np.zeros(t.n_joints)
            self._q = self._lag = None  # the commanded robot starts where the measured one is
        state, gp, gq = self._observe(self._command)
        if self._q is None:
            self._q, self._lag = state.q.clone(), state.lag
        if self._plan:  # follow_plan: the template's commands and forces, open loop
            qdot, contacts = self._plan.pop(0)
        else:
            qdot, contacts = self._decide(state, gp, gq)
        self._command = qdot
        self._targets = np.clip(self._targets + t.dt * qdot[0].numpy(), t.act_low, t.act_high)
        # the template's kinematic robot: its joints integrate the commands (with servo_lag,
        # they follow the integrated targets with the servos' lag)
        if self.robot_state == "commanded":
            load = (link_load(t, state.q, t.link_poses(state.q), contacts)
                    if self.servo_load and contacts is not None else None)
            q, self._lag = t.robot_step(self._q, self._lag, qdot, load=load)
            self._q = torch.minimum(torch.maximum(q, t.q_low), t.q_high)
        if contacts is not None and not self.servo_load:
            self.last_forces = contacts.forces[0].numpy().copy()
            # the push into the object, changing by no more than half the acceleration limit
            # allows per step (offset_rate_limit), or at once
            step = 0.5 * t.acc_limit.numpy() * t.dt ** 2 if self.offset_rate_limit else np.inf
            self._offset += np.clip(self._force_offsets(state, contacts) - self._offset, -step,
                                    step)
        target = np.clip(self._targets + self._offset, t.act_low, t.act_high)
        return (2.0 * (target - t.act_low) / (t.act_high - t.act_low) - 1.0).astype(np.float32)

    def _decide(self, state, gp, gq):
        """``(joint velocity command, contacts or None)`` of the network at ``state``."""
        import torch

        t = self.template
        with torch.no_grad():
            poses = t.body_poses(state.q)  # once, for the features and the contacts
            x, anchors = encode(t, state, gp, gq, poses)
            out = self.net(x)
            if self.contact_model == "penalty":  # joint velocities only; MuJoCo does contact
                return limit_command(t, self.velocity_scale * out[:, :t.n_joints],
                                     state.qdot, state.q, state.lag), None
            n = len(t.link_names)
            return decode(t, out, state, self.output_scale, self.velocity_scale, anchors,
                          force_model=self.force_model, friction=self.friction,
                          balance=self.balance, passive_table=self.passive_table,
                          gap_gate=self.gap_gate, pusher=self.pusher_limit,
                          link_poses=(poses[0][:, :n], poses[1][:, :n]))

    def follow_plan(self, steps: int) -> None:
        """Plan ``steps`` steps from the bound env's current state in the template (as
        :meth:`imagine` does) and make the next ``steps`` calls of :meth:`act` execute that
        plan open loop: the template's joint commands and proposed forces, turned into joint
        targets and force offsets as usual, whatever MuJoCo then does. Comparing it with the
        closed loop separates a plan that does not transfer from feedback that goes wrong
        (``leaderboards.demo_handover --open-loop``). :meth:`reset` drops a plan."""
        state, gp, gq = self._rollout_start("follow_plan", steps)
        self._plan = [(nxt.qdot, c) for _, _, c, nxt in
                      self.template_rollout(state, gp, gq, int(steps))]

    def _rollout_start(self, name: str, steps) -> tuple:
        """The checks of a template rollout of ``steps`` steps by :meth:`imagine` or
        :meth:`follow_plan` (``name``), and its start: the bound env's state now, with the
        joint command the policy last gave (none before its first act)."""
        import torch

        if self._env is None:
            raise RuntimeError(f"ContactGNPolicy.{name} reads the simulator state: call "
                               "policy.bind(env.unwrapped) first")
        if self.contact_model != "proposed":
            raise ValueError(f"{name} rolls out proposed contacts; a contact_model='penalty' "
                             "policy proposes none")
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        t = self.template
        return self._observe(torch.zeros(1, t.n_joints, dtype=t.dtype)
                             if self._targets is None else self._command)

    def imagine(self, steps: int) -> dict[str, np.ndarray]:
        """What the policy expects: its network rolled forward ``steps`` steps in its template
        model from the bound env's current state (the joint command it last gave carried
        over), with no MuJoCo call and without changing the policy's own state. Returns
        ``pos`` (steps + 1, 3) and ``quat`` (steps + 1, 4), the object's pose at each template
        step, and ``forces`` (steps, K, 3), the proposed force of each pair. Comparing it with
        what MuJoCo does from the same state measures the template's mismatch."""
        state, gp, gq = self._rollout_start("imagine", steps)
        pos, quat, forces = [state.pos[0].numpy().copy()], [state.quat[0].numpy().copy()], []
        for _, _, c, nxt in self.template_rollout(state, gp, gq, int(steps)):
            pos.append(nxt.pos[0].numpy().copy())
            quat.append(nxt.quat[0].numpy().copy())
            forces.append(c.forces[0].numpy().copy())
        return {"pos": np.array(pos), "quat": np.array(quat), "forces": np.array(forces)}

    def template_rollout(self, state, goal_pos, goal_quat, steps: int):
        """Roll the network forward ``steps`` steps in the bound template from ``state`` (a
        batch of template states) toward the goal (torch tensors or None), without gradients.
        Yields, per step, ``(state, anchors, contacts, next state)``: the state, its
        :func:`encode` anchors, the decoded contacts, and where the template takes it."""
        import torch

        from trainers.contact_gn.template import quat_to_mat

        t = self.template
        n = len(t.link_names)
        with torch.no_grad():
            for _ in range(int(steps)):
                poses = t.body_poses(state.q)
                x, anchors = encode(t, state, goal_pos, goal_quat, poses)
                qdot, c = decode(t, self.net(x), state, self.output_scale, self.velocity_scale,
                                 anchors, force_model=self.force_model, friction=self.friction,
                                 balance=self.balance, passive_table=self.passive_table,
                                 gap_gate=self.gap_gate, pusher=self.pusher_limit,
                                 link_poses=(poses[0][:, :n], poses[1][:, :n]))
                world = state.pos.unsqueeze(1) + torch.einsum(
                    "bij,bkj->bki", quat_to_mat(state.quat), c.obj_points)
                nxt = t.step(state, qdot, world, c.forces, torque=c.torque(),
                             load=link_load(t, state.q, (poses[0][:, :n], poses[1][:, :n]), c))
                yield state, anchors, c, nxt
                state = nxt

    def _force_offsets(self, state, contacts) -> np.ndarray:
        """Joint offsets pushing each link by ``f / stiffness`` (its reaction on the link is
        ``-f``, so the link moves along ``f`` into the object), through MuJoCo's Jacobian of
        the link's origin at the current state (coupled joints folded into their drivers).
        With ``contact_servo`` each link pushing with at least ``CONTACT_SERVO_FORCE`` also
        moves its proposed point onto the proposed point on the object, both where MuJoCo
        has them now, through the Jacobian at the link's point."""
        import mujoco

        env, t = self._env, self.template
        m, d = env.model, env.data
        if self._jac is None:
            jnt = {int(m.jnt_qposadr[j]): j for j in range(m.njnt)}
            dofs = [int(m.jnt_dofadr[jnt[int(a)]]) for a in t.qpos_index]
            coupled = [(int(m.jnt_dofadr[jnt[int(a)]]), int(drv), float(r))
                       for a, drv, r in zip(t.coupled_index, t.coupled_driver,
                                            t.coupled_ratio, strict=True)]
            bodies = [int(m.body(b).id) for b in t.link_names]
            self._jac = (dofs, coupled, bodies, int(m.body(t.object_body).id),
                         np.zeros((3, m.nv)))
        dofs, coupled, bodies, obj, jacp = self._jac
        offset = np.zeros(t.n_joints)
        for i, body in enumerate(bodies):
            f = contacts.forces[0, i].numpy()
            dx, at = f / self.stiffness, d.xpos[body]
            if self.contact_servo and np.linalg.norm(f) >= CONTACT_SERVO_FORCE:
                at = d.xpos[body] + d.xmat[body].reshape(3, 3) @ \
                    contacts.partner_points[0, i].numpy()
                on_object = d.xpos[obj] + d.xmat[obj].reshape(3, 3) @ \
                    contacts.obj_points[0, i].numpy()
                dx = dx + (on_object - at)
            if not np.any(dx):
                continue
            mujoco.mj_jac(m, d, jacp, None, at, body)
            jac = jacp[:, dofs].copy()
            for follower, driver, ratio in coupled:
                jac[:, driver] += ratio * jacp[:, follower]
            # damped least squares: dq = J^T (J J^T + eps I)^-1 dx
            offset += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(3), dx)
        return offset

    def _arrays(self) -> dict[str, np.ndarray]:
        return {f"net/{k}": v for k, v in self.weights.items()}

    def _extra(self) -> dict:
        return {"links": list(self.links), "hidden": list(self.hidden),
                "output_scale": self.output_scale, "velocity_scale": self.velocity_scale,
                "stiffness": self.stiffness, "loss_curve": self.loss_curve,
                "contact_model": self.contact_model, "table_pairs": self.table_pairs,
                "table_corners": self.table_corners, "table_torsion": self.table_torsion,
                "force_model": self.force_model, "friction": self.friction,
                "balance": self.balance, "passive_table": self.passive_table,
                "robot_state": self.robot_state, "link_torsion": self.link_torsion,
                "command_margin": self.command_margin, "servo_lag": self.servo_lag,
                "gap_gate": self.gap_gate, "passive_face": self.passive_face,
                "pusher_limit": self.pusher_limit, "offset_rate_limit": self.offset_rate_limit,
                "contact_servo": self.contact_servo,
                "target_limit": self.target_limit, "servo_load": self.servo_load,
                "contact_normals": self.contact_normals, "table_creep": self.table_creep,
                "pusher_face": self.pusher_face, "coupled_face": self.coupled_face,
                "face_friction": self.face_friction}

    @classmethod
    def _from_checkpoint(cls, manifest: dict, arrays: dict) -> ContactGNPolicy:
        extra = manifest["extra"]
        try:
            kw = {"links": list(extra["links"]), "hidden": list(extra["hidden"]),
                  "output_scale": float(extra["output_scale"]),
                  "velocity_scale": float(extra["velocity_scale"]),
                  "stiffness": float(extra["stiffness"])}
        except (KeyError, TypeError, ValueError):
            raise CheckpointError("contact_gn manifest: extra needs links, hidden, "
                                  "output_scale, velocity_scale and stiffness") from None
        weights = {k[len("net/"):]: v for k, v in arrays.items() if k.startswith("net/")}
        try:
            table_pairs = int(extra.get("table_pairs", 1))
            friction = float(extra.get("friction", 0.8))
        except (TypeError, ValueError):
            raise CheckpointError("contact_gn manifest: table_pairs must be an integer, "
                                  "friction a number") from None
        return cls(weights=weights, loss_curve=extra.get("loss_curve"),
                   contact_model=str(extra.get("contact_model", "proposed")),
                   table_pairs=table_pairs, table_corners=bool(extra.get("table_corners", False)),
                   table_torsion=bool(extra.get("table_torsion", False)),
                   force_model=str(extra.get("force_model", "free")), friction=friction,
                   balance=bool(extra.get("balance", False)),
                   passive_table=bool(extra.get("passive_table", False)),
                   robot_state=str(extra.get("robot_state", "measured")),
                   link_torsion=bool(extra.get("link_torsion", False)),
                   command_margin=extra.get("command_margin", COMMAND_MARGIN),
                   servo_lag=bool(extra.get("servo_lag", False)),
                   gap_gate=extra.get("gap_gate", 0.0),
                   passive_face=bool(extra.get("passive_face", False)),
                   pusher_limit=bool(extra.get("pusher_limit", False)),
                   offset_rate_limit=bool(extra.get("offset_rate_limit", True)),
                   contact_servo=bool(extra.get("contact_servo", False)),
                   target_limit=bool(extra.get("target_limit", False)),
                   servo_load=bool(extra.get("servo_load", False)),
                   contact_normals=str(extra.get("contact_normals", "object")),
                   table_creep=bool(extra.get("table_creep", False)),
                   pusher_face=bool(extra.get("pusher_face", False)),
                   coupled_face=bool(extra.get("coupled_face", False)),
                   face_friction=extra.get("face_friction", "cone"), **kw,
                   **cls._common(manifest))


@register
class ContactGNTrainer(Trainer):
    """Contact proposals + physical consistency, matrix-free Gauss-Newton (no env steps)."""

    name: ClassVar[str] = "contact_gn"
    Config: ClassVar[type] = ContactGNConfig
    policy_class: ClassVar[type] = ContactGNPolicy

    def action_mode(self) -> str:
        return "joint_pos"

    def fit(self, env_id, budget, seed=0, callback=None, out=None, resume=None, **kw):
        if budget.seconds is None:
            raise ValueError("contact_gn trains on its template model and takes no env steps: "
                             "give it a time budget (Budget(seconds=...), --budget-seconds)")
        self._budget_seconds = float(budget.seconds)
        policy = super().fit(env_id, budget, seed, callback, out, resume, **kw)
        want = self.config.updates
        if want and self._updates < want and self._diverged is None:
            logger.warning("contact_gn: the %.0f s budget ran out after %d of the %d updates "
                           "asked for; the run is not the repeatable one (give more seconds)",
                           budget.seconds, self._updates, want)
        return policy

    def _setup(self, env_id: str, seed: int) -> None:
        import torch

        from trainers.contact_gn.solver import LevenbergMarquardt

        cfg = self.config
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(seed)
        self._dtype = torch.float64 if cfg.dtype == "float64" else torch.float32
        env = self.make_env()
        try:
            base = env.unwrapped
            env.reset(seed=self.draw_env_seed())
            self.links = (_check_links(base, cfg.links) if cfg.links
                          else LINKS.get(_task_name(env_id), DEFAULT_LINKS))
            self.template = template_for(base, self.links, cfg.dtype, cfg.collisions,
                                         cfg.table_pairs, cfg.table_corners,
                                         cfg.table_torsion, cfg.link_torsion,
                                         cfg.command_margin, cfg.servo_lag,
                                         cfg.self_collision, cfg.dense_overlap,
                                         cfg.passive_face, cfg.target_limit,
                                         cfg.servo_load, cfg.contact_normals,
                                         cfg.table_creep, cfg.pusher_face,
                                         cfg.coupled_face, cfg.face_friction)
            if cfg.contact_model == "penalty" and self.template.hinge:
                raise ValueError("contact_model='penalty' models a free box pushed by soft "
                                 "contacts; the hinged object of "
                                 f"{env_id} needs contact_model='proposed'")
            if cfg.pusher_limit and self.template.hinge:
                raise ValueError(f"pusher_limit moves a free object; the wheel of {env_id} "
                                 "turns on a hinge")
            if cfg.balance and self.template.hinge:
                raise ValueError(f"balance proposes the whole contact wrench on a free object; "
                                 f"the hinge of {env_id} takes part of it")
            if (cfg.start_velocity_noise > 0 or cfg.start_spin_noise > 0) and self.template.hinge:
                raise ValueError(f"start_velocity_noise / start_spin_noise kick a free object; "
                                 f"the wheel of {env_id} turns on a hinge")
            if float(cfg.weights.get("edge", 0.0)) > 0 and self.template.object_half is None:
                raise ValueError(f"the edge weight prices forces near a box's edges; the "
                                 f"object of {env_id} is not one box")
            self._pool = self._draw_states(env, cfg.pool)
            self._test_pool = self._draw_states(env, cfg.test_rollouts)
            self._demo_pool = (self._demo_states(env, env_id) if cfg.demo_fraction > 0
                               else None)
            self._imitate = None  # the batch's demonstration rows for ``imitate``
            limit = env.spec.max_episode_steps if env.spec is not None else None
            self._episode_steps = int(limit) if limit else 100
        finally:
            env.close()
        t = self.template
        self.net = initial_network(t, cfg, self._dtype)
        self.params = list(self.net.parameters())
        self.weights = residual_weights(cfg)
        if cfg.solver == "gn":
            self.opt = LevenbergMarquardt(self.params, damping=cfg.damping,
                                          cg_iterations=cfg.cg_iterations,
                                          precondition=cfg.cg_precondition, seed=seed,
                                          krylov_block=cfg.krylov_block,
                                          krylov_rounds=cfg.krylov_rounds)
        elif cfg.solver == "adam":
            self.opt = torch.optim.Adam(self.params, lr=cfg.learning_rate)
        else:
            self.opt = torch.optim.SGD(self.params, lr=cfg.learning_rate)
        self._t0 = time.perf_counter()
        self._curve: list[dict] = []
        self._updates = 0
        self._last_test = -math.inf
        self._diverged: int | None = None
        self._continued: dict | None = None  # end states of earlier rollouts
        self._best: tuple | None = None  # keep_best: (held-out loss, update, parameters)
        self._ramp_clock: tuple | None = None  # (start, seconds) of the clock's ramp
        self._told_best: int | None = None  # the update whose choice the log has told

    def _snapshot(self, base, rec: dict, goal=None) -> None:
        """Append the env's current state to the lists of ``rec``: qpos, qvel, the goal
        (``goal``, else the task's now) and, for a hinged object, its pose."""
        gp, gq = goal_of(base.task, base, self.template) if goal is None else goal
        rec["qpos"].append(base.data.qpos.copy())
        rec["qvel"].append(base.data.qvel.copy())
        rec["ctrl"].append(base.data.ctrl[base.active_actuators].copy())
        rec["gpos"].append(gp)
        rec["gquat"].append(gq)
        pose = object_pose(self.template, base)
        if pose is not None:
            rec["opos"].append(pose[0])
            rec["oquat"].append(pose[1])

    @staticmethod
    def _records() -> dict[str, list]:
        return {k: [] for k in ("qpos", "qvel", "ctrl", "gpos", "gquat", "opos", "oquat")}

    @staticmethod
    def _pool_arrays(rec: dict) -> dict:
        """The pool format (:meth:`_initial`) of the lists of :meth:`_snapshot`."""
        return {"qpos": np.array(rec["qpos"]), "qvel": np.array(rec["qvel"]),
                "ctrl": np.array(rec["ctrl"]), "gpos": np.array(rec["gpos"]),
                "gquat": None if rec["gquat"][0] is None else np.array(rec["gquat"]),
                "opos": np.array(rec["opos"]) if rec["opos"] else None,
                "oquat": np.array(rec["oquat"]) if rec["oquat"] else None}

    def _draw_states(self, env, n: int) -> dict:
        """``n`` reset states (qpos, qvel, goal) of the env from fresh training seeds."""
        rec = self._records()
        for _ in range(n):
            env.reset(seed=self.draw_env_seed())
            self._snapshot(env.unwrapped, rec)
        return self._pool_arrays(rec)

    def _demo_states(self, env, env_id: str) -> dict:
        """The states along the demonstrations of ``config.demo_dataset`` (every step of its
        ``train`` split), in the pool format of :meth:`_draw_states` plus each state's step
        (``age``), by replaying each episode's actions from its seed."""
        from dexenvs import demos as demo_io

        cfg, base = self.config, env.unwrapped
        demos = demo_io.load(env_id, split="train", name=cfg.demo_dataset)
        if not demos:
            raise ValueError(f"the demonstration dataset {cfg.demo_dataset!r} of {env_id} has no "
                             "training episodes")
        want = json.loads(json.dumps(self.env_kwargs, sort_keys=True))
        rec, ages = self._records(), []
        lagging = self.template.servo_tau is not None
        qidx = self.template.qpos_index.numpy()
        for d in demos:
            if d.env_kwargs != want:
                raise ValueError(f"demonstration seed {d.seed} of {cfg.demo_dataset!r} was "
                                 f"recorded with env kwargs {d.env_kwargs}, training uses {want}: "
                                 "make a dataset with the same kwargs (dexenvs demos generate "
                                 "--env-kwarg ... --name ...)")
            goal = None
            for k, _ in demo_io.replay(env, d):
                if goal is None:  # the episode's goal, drawn at its reset
                    goal = goal_of(base.task, base, self.template)
                if k >= cfg.demo_min_step:
                    self._snapshot(base, rec, goal)
                    ages.append(k)
        if not ages:
            raise ValueError(f"demo_min_step={cfg.demo_min_step} leaves no state: the training "
                             f"episodes of {cfg.demo_dataset!r} have at most "
                             f"{max(len(d) for d in demos)} steps")
        pool = {**self._pool_arrays(rec), "age": np.array(ages, dtype=int)}
        # the expert's command at each state: the rate, to the next state of its episode, of
        # what the template's command integrates (the servo targets, or the joints); none at
        # an episode's last state
        path = pool["ctrl"] if lagging else pool["qpos"][:, qidx]
        age = pool["age"]
        pool["rate_valid"] = np.append(age[1:] == age[:-1] + 1, False)
        pool["rate"] = np.where(pool["rate_valid"][:, None],
                                np.diff(path, axis=0, append=path[-1:]), 0.0) / base.control_dt
        if lagging:  # a demonstration moves: its servos lag their targets
            pool["lag"] = pool["ctrl"] - pool["qpos"][:, qidx]
        return pool

    def _initial(self, pool: dict, idx):
        """Template states of the pool entries ``idx`` (with the pool's servo ``lag`` where
        it has one: the demonstrations')."""
        pose = None if pool["opos"] is None else (pool["opos"][idx], pool["oquat"][idx])
        state = self.template.initial_state(pool["qpos"][idx], pool["qvel"][idx], pose)
        if pool.get("lag") is not None and state.lag is not None:
            state = dataclasses.replace(state, lag=self.template._t(pool["lag"][idx]))
        return state

    def test_loss(self, terms: dict | None = None) -> float | None:
        """Loss of the held-out rollouts at full consistency (comparable across solvers and
        along the continuation schedule); None if those rollouts blow up. ``terms`` (a dict)
        receives the loss of each residual term, normalised the same way."""
        import torch

        from trainers.contact_gn.residuals import term_losses

        steps: list = []
        with torch.no_grad():
            r = self.residual_fn(np.arange(self.config.test_rollouts), 1.0,
                                 pool=self._test_pool, terms_out=steps, eager=True)()
        loss = 0.5 * float((r * r).sum())
        if terms is not None:
            scale = self.config.test_rollouts * self.config.horizon
            terms.update({k: v / scale for k, v in term_losses(steps).items()})
        return loss if math.isfinite(loss) else None

    def consistency(self) -> float:
        """The consistency weight of the next step: a geometric ramp from
        ``consistency_start`` to 1 over ``consistency_ramp`` of the budget (of ``updates``
        when set, else of the wall-clock seconds)."""
        cfg = self.config
        if cfg.updates:
            frac = self._updates / cfg.updates
        elif self._ramp_clock is None:  # the first update
            frac = 0.0
        else:
            frac = (time.perf_counter() - self._ramp_clock[0]) / self._ramp_clock[1]
        return consistency_weight(cfg.consistency_start, frac, cfg.consistency_ramp)

    def learning_rate_now(self) -> float:
        """The adam / gd step size of the next step (:attr:`ContactGNConfig.lr_decay`)."""
        cfg = self.config
        if not cfg.lr_decay:
            return cfg.learning_rate
        start = cfg.consistency_ramp * cfg.updates
        frac = min(max((self._updates - start) / max(cfg.updates - 1 - start, 1.0), 0.0), 1.0)
        return cfg.learning_rate * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * frac)))

    def residual_fn(self, idx: np.ndarray, consistency: float, pool: dict | None = None,
                    terms_out: list | None = None, start=None, end_out: dict | None = None,
                    imitate=None, eager: bool = False):
        """A closure computing the stacked residual of the rollouts starting at ``idx`` of the
        training pool (or of ``pool``), or at ``start`` = ``(State, goal_pos, goal_quat)``;
        ``terms_out`` (a list) receives the per-step term dicts of each call and ``end_out``
        (a dict) the final state under ``"state"``; ``imitate`` = ``(rows, rates, valid)``
        adds the ``imitate`` term to the first step: those rollouts' commands against the
        expert's (``Weights.imitate``). ``eager`` runs the rollout uncompiled under
        ``compile=true`` too (the held-out loss: its batch size would compile the step again,
        for a no-grad pass that costs well under a second eager)."""
        import torch

        from trainers.contact_gn.penalty import PENALTY, penalty_step
        from trainers.contact_gn.residuals import stack, task_residuals

        t, cfg = self.template, self.config
        if start is None:
            pool = self._pool if pool is None else pool
            start = self._initial(pool, idx)
            gpos = torch.as_tensor(pool["gpos"][idx], dtype=t.dtype)
            gquat = None if pool["gquat"] is None else torch.as_tensor(pool["gquat"][idx],
                                                                       dtype=t.dtype)
        else:
            start, gpos, gquat = start
        n_rollouts = start.q.shape[0]

        n_links = len(t.link_names)
        penalty = cfg.contact_model == "penalty"

        if cfg.compile and not eager:
            return self._compiled_residual(start, gpos, gquat, consistency, terms_out,
                                           end_out, imitate)

        def residual():
            state, terms = start, []
            poses = t.body_poses(state.q)  # forward kinematics once per state
            for _ in range(cfg.horizon):
                if penalty:
                    x, _ = encode(t, state, gpos, gquat, poses)
                    out = self.net(x)
                    qdot = limit_command(t, cfg.velocity_scale * out, state.qdot, state.q,
                                         state.lag)
                    poses_next = t.body_poses(state.q + t.dt * qdot)
                    nxt = penalty_step(t, state, qdot, (poses[0][:, :n_links],
                                                        poses[1][:, :n_links]),
                                       (poses_next[0][:, :n_links], poses_next[1][:, :n_links]),
                                       PENALTY)
                    terms.append(task_residuals(t, nxt, qdot, gpos, gquat, self.weights,
                                                state))
                    state, poses = nxt, poses_next
                    continue
                state, poses, step_terms = self._advance(
                    None, state, poses, gpos, gquat, consistency,
                    *step_ramps(cfg.gap_gate, cfg.gap_gate_ramp, cfg.passive_face_ramp,
                                consistency))
                if imitate is not None and not terms:
                    rows, rate, valid = imitate
                    step_terms["imitate"] = (self.weights.imitate * valid) * (
                        state.qdot[rows] - rate)
                terms.append(step_terms)
            if terms_out is not None:
                terms_out[:] = terms
            if end_out is not None:
                end_out["state"] = state
            return stack(terms) / math.sqrt(n_rollouts * cfg.horizon)

        return residual

    def _step_constants(self, consistency: float):
        """The per-update inputs of :meth:`_step` (consistency weight, gap gate, face scale):
        tensors where they change during training, so a compiled step is not recompiled."""
        import torch

        cfg, dtype = self.config, self.template.dtype
        c = torch.tensor(float(consistency), dtype=dtype)
        gate = (torch.tensor(cfg.gap_gate / max(consistency, 1e-6), dtype=dtype)
                if cfg.gap_gate_ramp else cfg.gap_gate)
        return c, gate, (c if cfg.passive_face_ramp else 1.0)

    def _advance(self, params, state, poses, gpos, gquat, consistency, gap_gate, face_scale):
        """One proposed-contact step of a training rollout: observe, run the network (the
        module's own parameters, or ``params`` by name through ``torch.func.functional_call``),
        decode, step the template, weigh the terms. Returns ``(next state, its body poses,
        the step's terms)``."""
        import torch

        t, cfg = self.template, self.config
        x, anchors = encode(t, state, gpos, gquat, poses)
        out = (self.net(x) if params is None
               else torch.func.functional_call(self.net, params, (x,)))
        state, poses, terms, _ = proposed_step(
            t, state, poses, out, anchors, gpos, gquat, self.weights, consistency,
            output_scale=cfg.output_scale, velocity_scale=cfg.velocity_scale,
            force_model=cfg.force_model, friction_model=cfg.friction_model,
            balance=cfg.balance, passive_table=cfg.passive_table, gap_gate=gap_gate,
            face_scale=face_scale, pusher=cfg.pusher_limit)
        return state, poses, terms

    def _step(self, params, state, poses, gpos, gquat, consistency, gap_gate, face_scale):
        """:meth:`_advance` and the step's stacked residual vector, the unit
        ``compile=true`` compiles."""
        from trainers.contact_gn.residuals import stack

        state, poses, terms = self._advance(params, state, poses, gpos, gquat, consistency,
                                            gap_gate, face_scale)
        return state, poses, terms, stack([terms])

    def _compiled(self):
        """``(step, step_jvp)``: :meth:`_step` compiled, and its forward-mode product (the
        next state, poses and step residual with their tangents along a parameter direction)
        compiled with ``torch.func.jvp`` inside, built on first use."""
        if getattr(self, "_compiled_fns", None) is None:
            import torch
            import torch._functorch.config

            # Gauss-Newton takes several backward products through one compiled graph
            # (retain_graph), which AOTAutograd's donated buffers forbid. Process-wide: a
            # scoped patch around the compiling call was not enough once a graph compiled
            # for an Adam trainer was reused by a Gauss-Newton one (donated buffers only
            # save memory)
            torch._functorch.config.donated_buffer = False
            step = torch.compile(self._step)

            def step_jvp(params, tangents, state, dstate, poses, dposes, consts):
                def f(p, s, ps):
                    nxt, pn, _, r = self._step(p, s, ps, *consts)
                    return nxt, pn, r

                return torch.func.jvp(f, (params, state, poses), (tangents, dstate, dposes))

            self._compiled_fns = (step, torch.compile(step_jvp))
        return self._compiled_fns

    def _compiled_residual(self, start, gpos, gquat, consistency, terms_out, end_out, imitate):
        """:meth:`residual_fn` with every step compiled (``compile=true``); the closure's
        ``jvp`` attribute gives ``J v`` by forward mode, for Gauss-Newton."""
        import torch

        t, cfg = self.template, self.config
        n_rollouts = start.q.shape[0]
        norm = math.sqrt(n_rollouts * cfg.horizon)
        consts = (gpos, gquat, *self._step_constants(consistency))
        step, step_jvp = self._compiled()

        def imitate_term(qdot):
            rows, rate, valid = imitate
            return (self.weights.imitate * valid) * (qdot[rows] - rate)

        def rollout():
            state, terms, parts = start, [], []
            poses = t.body_poses(state.q)
            for k in range(cfg.horizon):
                state, poses, step_terms, r = step(None, state, poses, *consts)
                parts.append(r)
                if imitate is not None and k == 0:
                    step_terms = {**step_terms, "imitate": imitate_term(state.qdot)}
                    parts.append(step_terms["imitate"].reshape(-1))
                terms.append(step_terms)
            return torch.cat(parts) / norm, terms, state

        def residual():
            if torch.is_grad_enabled():
                r, terms, state = rollout()
            else:
                # a no-grad call (the solver's trial step) runs the compiled training graph
                # and drops its graph: grad mode is part of what a compiled step is
                # specialised on, so a no-grad rollout would compile the step once more
                with torch.enable_grad():
                    r, terms, state = rollout()
                r, terms, state = torch.utils._pytree.tree_map(
                    lambda x: x.detach() if isinstance(x, torch.Tensor) else x,
                    (r, terms, state))
            if terms_out is not None:
                terms_out[:] = terms
            if end_out is not None:
                end_out["state"] = state
            return r

        def jvp(v):
            named = [(n, p) for n, p in self.net.named_parameters()]
            params = {n: p.detach() for n, p in named}
            tangents = {n: vi.detach() for (n, _), vi in zip(named, v, strict=True)}
            # primals and tangents of one layout (forward-mode views need it)
            state = torch.utils._pytree.tree_map(torch.Tensor.contiguous, start)
            poses = tuple(x.contiguous() for x in t.body_poses(state.q))
            dstate = torch.utils._pytree.tree_map(torch.zeros_like, state)
            dposes = tuple(torch.zeros_like(x) for x in poses)
            parts = []
            for k in range(cfg.horizon):
                (state, poses, _), (dstate, dposes, dr) = step_jvp(
                    params, tangents, state, dstate, poses, dposes, consts)
                parts.append(dr)
                if imitate is not None and k == 0:
                    rows, _, valid = imitate
                    parts.append(((self.weights.imitate * valid) * dstate.qdot[rows]).reshape(-1))
            return torch.cat(parts) / norm

        residual.jvp = jvp
        return residual

    def _done(self) -> bool:
        return self._diverged is not None or (
            self.config.updates > 0 and self._updates >= self.config.updates)

    def _batch_start(self):
        """``((State, goal_pos, goal_quat), ages)`` of one batch: reset states from the pool
        and, for ``demo_fraction`` of it, states along the demonstrations and, for
        ``continue_fraction``, end states of earlier rollouts."""
        import torch

        from trainers.contact_gn.template import State

        cfg, t, pool = self.config, self.template, self._pool
        buf = self._continued
        n_cont = int(cfg.batch * cfg.continue_fraction)
        if buf is None or len(buf["age"]) < max(n_cont, 1):
            n_cont = 0
        demo = self._demo_pool
        n_demo = int(cfg.batch * cfg.demo_fraction) if demo is not None else 0
        idx = self.rng.integers(len(pool["qpos"]), size=cfg.batch - n_cont - n_demo)
        state = self._initial(pool, idx)
        gpos = torch.as_tensor(pool["gpos"][idx], dtype=t.dtype)
        gquat = None if pool["gquat"] is None else torch.as_tensor(pool["gquat"][idx],
                                                                   dtype=t.dtype)
        ages = np.zeros(len(idx), dtype=int)
        fields = ("q", "pos", "quat", "vel", "omega", "qdot") + (
            ("lag",) if state.lag is not None else ())

        def join(more, more_gpos, more_gquat, more_ages):
            nonlocal state, gpos, gquat, ages
            state = State(**{f: torch.cat([getattr(state, f), getattr(more, f)])
                             for f in fields})
            gpos = torch.cat([gpos, more_gpos])
            if gquat is not None:
                gquat = torch.cat([gquat, more_gquat])
            ages = np.concatenate([ages, more_ages])

        self._imitate = None
        if n_demo:
            j = self.rng.integers(len(demo["qpos"]), size=n_demo)
            if self.weights.imitate > 0:  # the demonstration rows and the expert's commands
                rows = torch.arange(len(idx), len(idx) + n_demo)
                self._imitate = (rows, t._t(demo["rate"][j]),
                                 t._t(demo["rate_valid"][j].astype(float)).unsqueeze(-1))
            join(self._initial(demo, j), torch.as_tensor(demo["gpos"][j], dtype=t.dtype),
                 None if gquat is None else torch.as_tensor(demo["gquat"][j], dtype=t.dtype),
                 demo["age"][j])
        if n_cont:
            j = torch.as_tensor(self.rng.integers(len(buf["age"]), size=n_cont))
            join(State(**{f: buf[f][j] for f in fields}), buf["gpos"][j],
                 None if gquat is None else buf["gquat"][j], buf["age"][j.numpy()])
        if cfg.start_velocity_noise > 0 or cfg.start_spin_noise > 0:
            kick = torch.as_tensor(self.rng.normal(size=(2, *state.vel.shape)), dtype=t.dtype)
            state = dataclasses.replace(state, vel=state.vel + cfg.start_velocity_noise * kick[0],
                                        omega=state.omega + cfg.start_spin_noise * kick[1])
        return (state, gpos, gquat), ages

    def _remember(self, end, start, ages) -> None:
        """Keep the sane end states (finite, object within 0.3 m of its goal, episode not
        over) of a batch for later batches to start from (a ring of ``pool`` entries)."""
        import torch

        cfg = self.config
        if end is None or cfg.continue_fraction == 0:
            return
        _, gpos, gquat = start
        fields = {f: getattr(end, f).detach()
                  for f in ("q", "pos", "quat", "vel", "omega", "qdot", "lag")
                  if getattr(end, f) is not None}
        ok = torch.stack([v.isfinite().all(-1) for v in fields.values()]).all(0)
        ok &= (fields["pos"] - gpos).norm(dim=-1) < 0.3
        ok &= torch.as_tensor(ages < self._episode_steps)
        if not bool(ok.any()):
            return
        new = {**{f: v[ok] for f, v in fields.items()}, "gpos": gpos[ok],
               "age": ages[ok.numpy()]}
        if gquat is not None:
            new["gquat"] = gquat[ok]
        buf = self._continued
        if buf is None:
            self._continued = new
            return
        for k, v in new.items():
            joined = np.concatenate([buf[k], v]) if k == "age" else torch.cat([buf[k], v])
            buf[k] = joined[-cfg.pool:]

    def _update(self) -> int:
        import torch

        cfg = self.config
        self._update_began = time.perf_counter()
        c = self.consistency()
        start, ages = self._batch_start()
        end: dict = {}
        residual = self.residual_fn(None, c, start=start, end_out=end, imitate=self._imitate)
        extra = {}
        if cfg.solver == "gn":
            info = self.opt.step(residual)
            loss = info.new_loss
            extra = {"loss_before": info.loss, "damping": info.damping,
                     "cg_iterations": info.cg_iterations}
            self.metrics = {"loss": loss, "damping": info.damping}
        else:
            saved = [p.detach().clone() for p in self.params]
            if cfg.lr_decay:
                for group in self.opt.param_groups:
                    group["lr"] = self.learning_rate_now()
            self.opt.zero_grad()
            r = residual()
            lossv = 0.5 * (r * r).sum()
            lossv.backward()
            self.opt.step()
            loss = float(lossv.detach())
            self.metrics = {"loss": loss}
            if not math.isfinite(loss) or not all(
                    bool(p.isfinite().all()) for p in self.params):
                # diverged (e.g. gd with too large a step): keep the last finite parameters
                # and end the run; the curve records where
                with torch.no_grad():
                    for p, q in zip(self.params, saved, strict=True):
                        p.copy_(q)
                self._diverged = self._updates + 1
                self.metrics = {"loss": float("nan"), "diverged_at": self._diverged}
                self._updates += 1
                self._curve.append({"env_steps": 0, "updates": self._updates,
                                    "wall_seconds": round(time.perf_counter() - self._t0, 3),
                                    "loss": None, "consistency": c, "diverged": True})
                return 0
        self._remember(end.get("state"), start, ages + cfg.horizon)
        if self._ramp_clock is None:
            # the clock's ramp starts now, over the budget left (setup and compiling spent)
            spent = time.perf_counter() - self._update_began
            left = (self._budget_seconds if self.remaining_seconds is None
                    else self.remaining_seconds - spent)
            self._ramp_clock = (time.perf_counter(), max(left, 1e-3))
        self._updates += 1
        now = time.perf_counter() - self._t0
        if cfg.test_every_updates:
            due = self._updates % cfg.test_every_updates == 0 or self._updates == 1
        else:
            due = now - self._last_test >= cfg.test_every
        if due:
            terms: dict = {}
            extra["test_loss"] = self.test_loss(terms)
            if extra["test_loss"] is not None:
                extra["test_terms"] = {k: round(v, 6) for k, v in terms.items()}
                self._note_best(extra["test_loss"])
            self._last_test = now
            self.metrics["test_loss"] = extra["test_loss"]
        self._curve.append({"env_steps": 0, "updates": self._updates,
                            "wall_seconds": round(now, 3), "loss": loss, "consistency": c,
                            **extra})
        return 0

    def _note_best(self, test_loss: float) -> None:
        """With ``keep_best``: keep a copy of the parameters if ``test_loss`` (theirs, now) is
        the lowest held-out loss so far."""
        if self.config.keep_best and (self._best is None or test_loss < self._best[0]):
            self._best = (test_loss, self._updates,
                          {k: v.detach().cpu().double().numpy().copy()
                           for k, v in self.net.state_dict().items()})

    def _policy(self) -> ContactGNPolicy:
        cfg = self.config
        if self._curve and "test_loss" not in self._curve[-1]:
            self._curve[-1]["test_loss"] = self.test_loss()
            if self._curve[-1]["test_loss"] is not None:
                self._note_best(self._curve[-1]["test_loss"])
        if self._best is not None and self._best[1] != self._updates:
            if self._best[1] != self._told_best:  # said once per choice
                self._told_best = self._best[1]
                logger.info("contact_gn: keep_best deploys the parameters of update %d "
                            "(held-out loss %.4g), not those of the last update, %d (%s)",
                            self._best[1], self._best[0], self._updates,
                            f"{self._curve[-1]['test_loss']:.4g}" if self._curve
                            and self._curve[-1].get("test_loss") is not None
                            else "blown up")
            weights = {k: v.copy() for k, v in self._best[2].items()}
        else:
            weights = {k: v.detach().cpu().double().numpy().copy()
                       for k, v in self.net.state_dict().items()}
        for point in self._curve:  # the point whose parameters deploy, marked in the curve
            point.pop("deployed", None)
            if self._best is not None and point["updates"] == self._best[1]:
                point["deployed"] = True
        keep = ("env_steps", "updates", "wall_seconds", "loss", "test_loss", "test_terms",
                "consistency", "diverged", "deployed")
        every = max(1, len(self._curve) // 200)
        curve = [{k: v for k, v in p.items() if k in keep}
                 for i, p in enumerate(self._curve)
                 if i % every == 0 or "test_loss" in p or "deployed" in p
                 or i == len(self._curve) - 1]
        return ContactGNPolicy(weights=weights, links=self.links, hidden=cfg.hidden,
                               contact_model=cfg.contact_model, table_pairs=cfg.table_pairs,
                               table_corners=cfg.table_corners, table_torsion=cfg.table_torsion,
                               force_model=cfg.force_model, friction=self.weights.friction,
                               balance=cfg.balance, passive_table=cfg.passive_table,
                               robot_state=cfg.robot_state, link_torsion=cfg.link_torsion,
                               command_margin=cfg.command_margin, servo_lag=cfg.servo_lag,
                               gap_gate=cfg.gap_gate, passive_face=cfg.passive_face,
                               pusher_limit=cfg.pusher_limit,
                               offset_rate_limit=cfg.offset_rate_limit,
                               contact_servo=cfg.contact_servo,
                               target_limit=cfg.target_limit, servo_load=cfg.servo_load,
                               contact_normals=cfg.contact_normals,
                               table_creep=cfg.table_creep, pusher_face=cfg.pusher_face,
                               coupled_face=cfg.coupled_face,
                               face_friction=cfg.face_friction,
                               output_scale=cfg.output_scale,
                               velocity_scale=cfg.velocity_scale, stiffness=cfg.stiffness,
                               loss_curve=curve, **self.policy_info())
