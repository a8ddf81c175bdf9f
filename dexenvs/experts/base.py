"""The scripted-expert machinery: a script plans keypoint targets from the true simulator state
and the execution layer's IK turns them into joint targets.

A :class:`Script` is a small state machine over phases (approach, pre-grasp, close, lift, ...).
Each control step it returns a :class:`Plan`: one world-frame target per keypoint of the default
set (palm centre, then the ff/mf/rf/lf/th fingertips), optionally a palm orientation, and
optionally direct targets for some hand joints (a grasp synergy is often easiest said in joint
space). :class:`ExpertPolicy` runs the plan through :class:`~dexenvs.control.ik.IKExecutor`, the
same single-step IK that ``action_mode="keypoints"`` uses, and emits the result as a
``joint_pos`` action, so a recorded demonstration replays exactly in a ``joint_pos`` env.

Scripts read the true state (object poses, joint positions) straight from the env, which is
why an expert must be bound to the env it acts in (:meth:`ExpertPolicy.bind`; the harness does
it). ``speed`` scales the script's clock: 2.0 runs every phase in half the steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

#: The keypoint order of every plan (the default keypoint set).
KEYPOINTS = ("palm", "ff_tip", "mf_tip", "rf_tip", "lf_tip", "th_tip")
FINGERS = KEYPOINTS[1:]


@dataclass
class Plan:
    """What a script wants this step: keypoint targets (6, 3) in :data:`KEYPOINTS` order, an
    optional palm orientation (w-x-y-z), and optional hand-joint targets ``{joint: rad}`` (names
    without the ``rh_`` prefix, e.g. ``"FFJ3"``) that override the IK's result for those
    joints. ``"FFJ1"`` (and MF/RF/LF) is the actuator of the coupled middle and distal joints,
    which the hand model keeps near ``J0 = 1.142 J1``: above ``J1 = 1.376`` the distal joint
    hits its 1.571 limit and the next IK step has no solution (it then holds its command)."""

    targets: np.ndarray
    palm_quat: np.ndarray | None = None
    joints: dict[str, float] = field(default_factory=dict)
    #: hand joints are commanded ``lead`` times as far past their measured positions as the IK
    #: step goes (> 1: the weak finger servos push harder along the planned motion)
    lead: float = 1.0


class Script:
    """One task family's expert behaviour. Subclasses implement :meth:`start` (read the reset
    state) and :meth:`plan` (the targets at script time ``t``, in control steps scaled by the
    speed factor)."""

    #: whether plans carry a palm orientation (the IK then tracks it)
    orientation: bool = False
    #: IK cost of the palm target's position and (with ``orientation``) orientation; the
    #: fingertips weigh 1 each
    palm_cost: tuple[float, float] = (1.0, 0.5)

    def __init__(self, env: DexEnv, speed: float = 1.0) -> None:
        self.env = env
        self.task = env.task
        #: the expert's speed factor (``plan`` already gets a scaled clock; scripts that are not
        #: clocked, such as the sampling planner, scale their rates by it)
        self.speed = float(speed)

    def start(self) -> None:
        """Called after every env reset, before the first plan."""

    def plan(self, t: float) -> Plan:
        raise NotImplementedError

    # ------------------------------------------------------------ helpers for scripts
    def keypoints(self) -> np.ndarray:
        """Current keypoint positions (6, 3) in :data:`KEYPOINTS` order."""
        d, sites = self.env.data, self.env.keypoint_sites
        return np.stack([d.site_xpos[sites[k]] for k in KEYPOINTS])

    def carried(self, palm_target: np.ndarray) -> np.ndarray:
        """Keypoint targets that move the whole hand rigidly so the palm reaches
        ``palm_target`` (fingertips keep their offsets from the palm): for plans whose finger
        joints come from :attr:`Plan.joints`."""
        kp = self.keypoints()
        return kp - kp[0] + np.asarray(palm_target, dtype=float)

    def palm(self) -> np.ndarray:
        return self.env.data.site_xpos[self.env.palm_site].copy()

    def palm_quat(self) -> np.ndarray:
        """The palm site's orientation (w-x-y-z)."""
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, self.env.data.site_xmat[self.env.palm_site])
        return q

    def palm_axes(self) -> np.ndarray:
        """The palm site's frame (3, 3), columns = its axes in world."""
        return self.env.data.site_xmat[self.env.palm_site].reshape(3, 3).copy()


def ramp(t: float, t0: float, t1: float) -> float:
    """0 before ``t0``, 1 after ``t1``, smooth (cubic) in between."""
    if t1 <= t0:
        return float(t >= t0)
    s = min(max((t - t0) / (t1 - t0), 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def lerp(a, b, s: float) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a + (np.asarray(b, dtype=float) - a) * s


def synergy(open_: dict[str, float], closed: dict[str, float], s: float) -> dict[str, float]:
    """Joint targets a fraction ``s`` of the way from ``open_`` to ``closed`` (same keys)."""
    return {j: open_[j] + (closed[j] - open_[j]) * s for j in closed}


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def slerp(q0, q1, s: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (w-x-y-z), shortest way round."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    dot = float(q0 @ q1)
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)
