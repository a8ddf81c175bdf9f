"""A bottle with a screw lid, for the threaded-lid tasks (``BottleOpen``, ``BottleCap``).

The bottle is a mocap body (heavy and fixed; the task moves it at reset), built from
cylinders: body, shoulder, neck, and the threaded spigot above the neck that the lid screws
onto. The lid hangs from a second mocap body, ``<lid>_frame``, which sits at the lid's seat and
moves with the bottle (a separate body, so that the lid still collides with the bottle), by a
chain of six joints, all relative to the bottle axis:

``<lid>_x``, ``<lid>_y``, ``<lid>_lift`` (slides along world x, y, z), ``<lid>_tilt_x``,
``<lid>_tilt_y`` (hinges: the lid's tilt) and ``<lid>_turn`` (a hinge about the lid's own axis;
unwrapped, so on the neck its angle counts whole turns; counter-clockwise seen from above is
positive, the way a right-hand thread opens).

Joint equalities (``polycoef`` 0: the joint held at 0) make the thread:

* ``<lid>_axis_x``, ``<lid>_axis_y``, ``<lid>_axis_tilt_x``, ``<lid>_axis_tilt_y``: while the
  lid is on the neck it can only turn about the bottle axis and slide along it;
* ``<lid>_thread``: holds the slide at the seat: the thread, until the lid has turned far
  enough.

The turn joint carries the thread's friction (``frictionloss``) and damping, and the tight stop:
a lower limit at 0, since the lid starts screwed tight. The task switches the equalities at run
time (``MjData.eq_active``) and, once the lid is off the neck, the friction, damping and stop
(the turn joint is then just the lid's spin); see :mod:`dexenvs.tasks._threaded`. With its axis
locks off the lid is an ordinary rigid body. Downward loads on a seated lid go
straight into the neck by contact (the lid rests on it), the others through the locks, which
act on the lid's own joints against a fixed frame: a stiff, well-conditioned mechanism.

The thread's pitch is not modelled (the lid does not rise while it turns); the thread holds
the lid down until it has turned far enough and then lets go at once. The spigot does not
collide with the lid (an ``exclude`` pair): it lies inside the lid, which is a solid cylinder
sitting on the neck. It collides with everything else.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

#: The locks (equalities and the tight stop) are as stiff as the 2 ms step allows: time
#: constant at MuJoCo's two-step minimum, critically damped, impedance 0.9995 (a 50 N pull on a
#: screwed-on lid moves it a fraction of a millimetre; with MuJoCo's default impedance, 0.9-0.95,
#: it rises by millimetres). The thread's friction uses the same, so that a torque below it does
#: not make the lid creep round.
LOCK_SOLREF = (0.004, 1.0)
LOCK_SOLIMP = (0.9995, 0.9995, 0.001, 0.5, 2.0)
#: Rotor-like inertia on the lid's three hinges (kg m^2, per kg of lid): keeps the joint chain
#: well conditioned near its singular orientation (lid on its side with tilt_y = +-90 degrees),
#: at 0.5-3 % of the lids' own moments of inertia.
HINGE_ARMATURE_PER_KG = 2e-6
#: Upper end of the turn joint's range while the tight stop (its lower end, 0) is on: never
#: reached (rad).
STOP_RANGE = 1e4


@dataclass(frozen=True)
class BottleSpec:
    """Sizes (m), masses (kg) and thread parameters of a bottle and its lid."""

    lid: str  # the lid's name: its elements are called ``<lid>``, ``<lid>_geom``, ...
    body_radius: float
    body_height: float
    shoulder_radius: float
    shoulder_height: float
    neck_radius: float
    neck_height: float
    thread_radius: float  # the spigot above the neck, inside the lid
    thread_length: float  # how far the lid must rise off its seat to leave the thread
    lid_radius: float
    lid_height: float
    lid_mass: float
    release_angle: float  # rad of counter-clockwise turn after which the thread lets go
    turn_friction: float  # N m, the thread's dry friction about the axis
    turn_damping: float  # N m s / rad
    lid_friction: tuple[float, float, float] = (1.2, 0.01, 0.0001)
    #: contact softness of the lid's geom (None: MuJoCo's defaults); a small stiff cap needs a
    #: stiffer contact, or its grip creeps (soft contacts slip at a rate set by the force)
    lid_solref: tuple[float, float] | None = None
    lid_solimp: tuple[float, float, float] | None = None
    body_rgba: tuple[float, float, float, float] = (0.55, 0.35, 0.2, 0.8)
    lid_rgba: tuple[float, float, float, float] = (0.15, 0.3, 0.75, 1.0)

    @property
    def neck_top(self) -> float:
        """Height of the neck top above the table (the lid's seat)."""
        return self.body_height + self.shoulder_height + self.neck_height

    @property
    def seat_height(self) -> float:
        """Height of the seated lid's centre above the table."""
        return self.neck_top + 0.5 * self.lid_height

    @property
    def lid_top(self) -> float:
        return self.neck_top + self.lid_height


LID_JOINTS = ("x", "y", "lift", "tilt_x", "tilt_y", "turn")
AXIS_LOCKS = ("x", "y", "tilt_x", "tilt_y")


def _cyl(body: mujoco.MjsBody, name: str, radius: float, z0: float, z1: float, rgba,
         collide: bool = True, **kw) -> mujoco.MjsGeom:
    geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                         size=[radius, 0.5 * (z1 - z0), 0.0], pos=[0.0, 0.0, 0.5 * (z0 + z1)],
                         rgba=list(rgba), **kw)
    if not collide:
        geom.contype = 0
        geom.conaffinity = 0
        geom.group = 1
        geom.mass = 0.0
    return geom


def _lock(spec: mujoco.MjSpec, name: str, joint: str) -> None:
    eq = spec.add_equality(name=name, type=mujoco.mjtEq.mjEQ_JOINT,
                           objtype=mujoco.mjtObj.mjOBJ_JOINT, name1=joint)
    eq.data = [0.0] * len(eq.data)  # polycoef 0: the joint held at 0
    eq.solref = list(LOCK_SOLREF)
    eq.solimp = list(LOCK_SOLIMP)


def add_bottle(spec: mujoco.MjSpec, b: BottleSpec, pos=(0.0, 0.0, 0.0)) -> None:
    """Add the bottle (mocap body ``bottle`` standing at ``pos``, its base on the table), the
    lid's frame (mocap body ``<lid>_frame`` at the seat) and the lid, screwed on, to ``spec``;
    see the module docstring for the mechanism."""
    lid = b.lid
    bottle = spec.worldbody.add_body(name="bottle", pos=list(pos), mocap=True)
    z = 0.0
    _cyl(bottle, "bottle_body", b.body_radius, z, z + b.body_height, b.body_rgba,
         friction=[1.0, 0.005, 0.0001])
    _cyl(bottle, "bottle_label", b.body_radius + 0.0005, 0.25 * b.body_height,
         0.7 * b.body_height, (0.92, 0.92, 0.88, 1.0), collide=False)
    z += b.body_height
    _cyl(bottle, "bottle_shoulder", b.shoulder_radius, z, z + b.shoulder_height, b.body_rgba)
    z += b.shoulder_height
    _cyl(bottle, "bottle_neck", b.neck_radius, z, z + b.neck_height, b.body_rgba)
    z += b.neck_height

    # the threaded spigot: its own static body, so the lid can be excluded from it alone
    thread = bottle.add_body(name="bottle_thread", pos=[0.0, 0.0, z])
    _cyl(thread, "bottle_thread", b.thread_radius, 0.0, b.thread_length, b.body_rgba)
    n_rings = 3
    for i in range(n_rings):
        zc = (i + 0.5) * b.thread_length / n_rings
        _cyl(thread, f"bottle_thread_ring{i}", b.thread_radius + 0.0008, zc - 0.0006,
             zc + 0.0006, (0.45, 0.28, 0.15, 1.0), collide=False)

    frame = spec.worldbody.add_body(name=f"{lid}_frame", mocap=True,
                                    pos=[pos[0], pos[1], pos[2] + b.seat_height])
    frame.add_site(name=f"{lid}_seat", size=[0.003, 0, 0], group=4)
    body = frame.add_body(name=lid)
    armature = HINGE_ARMATURE_PER_KG * b.lid_mass
    for name, axis in zip(LID_JOINTS, ((1, 0, 0), (0, 1, 0), (0, 0, 1)) * 2, strict=True):
        hinge = name.startswith(("tilt", "turn"))
        joint = body.add_joint(name=f"{lid}_{name}", axis=list(axis),
                               type=mujoco.mjtJoint.mjJNT_HINGE if hinge
                               else mujoco.mjtJoint.mjJNT_SLIDE,
                               armature=armature if hinge else 0.0)
        if name == "turn":
            joint.frictionloss = b.turn_friction
            joint.damping = [b.turn_damping, 0.0, 0.0]  # linear damping only
            joint.solref_friction = list(LOCK_SOLREF)
            joint.solimp_friction = list(LOCK_SOLIMP)
            joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE  # the tight stop (see module doc)
            joint.range = [0.0, STOP_RANGE]
            joint.solref_limit = list(LOCK_SOLREF)
            joint.solimp_limit = list(LOCK_SOLIMP)
    h = 0.5 * b.lid_height
    geom = body.add_geom(name=f"{lid}_geom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                         size=[b.lid_radius, h, 0.0], mass=b.lid_mass, rgba=list(b.lid_rgba),
                         condim=4, friction=list(b.lid_friction), priority=1)
    if b.lid_solref is not None:
        geom.solref = list(b.lid_solref)
    if b.lid_solimp is not None:
        geom.solimp = [*b.lid_solimp, 0.5, 2.0]
    # a white stripe across the top shows how far the lid has turned
    mark = body.add_geom(name=f"{lid}_mark", type=mujoco.mjtGeom.mjGEOM_BOX,
                         size=[0.8 * b.lid_radius, 0.12 * b.lid_radius, 0.0005],
                         pos=[0.0, 0.0, h], rgba=[0.95, 0.95, 0.95, 1.0])
    mark.contype, mark.conaffinity, mark.group, mark.mass = 0, 0, 1, 0.0
    body.add_site(name=f"{lid}_centre", size=[0.003, 0, 0], group=4)
    spec.add_exclude(name=f"{lid}_thread_exclude", bodyname1=lid, bodyname2="bottle_thread")

    for name in AXIS_LOCKS:
        _lock(spec, f"{lid}_axis_{name}", f"{lid}_{name}")
    _lock(spec, f"{lid}_thread", f"{lid}_lift")

