"""Scripted experts, one per task family, built on the execution layer.

::

    import gymnasium as gym
    import dexenvs
    from dexenvs.experts import Expert

    env = gym.make("dexenvs/CubeGrasp-v2")          # joint_pos, the expert's action mode
    expert = Expert(env.unwrapped)                  # reads the true state of this env
    obs, info = env.reset(seed=0)
    expert.reset()
    while True:
        obs, r, term, trunc, info = env.step(expert.act())
        if term or trunc:
            break

Each step the task's :class:`~dexenvs.experts.base.Script` plans keypoint targets (palm centre
and five fingertips; sometimes a palm orientation and a few direct finger-joint targets) from
the simulator state; :class:`~dexenvs.control.ik.IKExecutor` turns them into joint targets
under the robot's joint, velocity and collision limits, and the expert returns them as a
``joint_pos`` action. ``expert.last_plan`` holds the keypoint targets of the last step (the
demonstration recorder stores them). The trainer ``expert`` (``trainers.expert``) wraps this
as a saved, harness-evaluated policy.

Most scripts are hand-written phase machines. CubeTwoFinger, CubeReorient and the CubeFlips,
which no hand-written stroke solves, are planned instead: :mod:`dexenvs.experts.sampling` runs
predictive sampling over the hand's joint targets on a copy of the simulator each step (about
0.25 s a step on one core).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

import numpy as np

from dexenvs.control.keypoints import KeypointCommand
from dexenvs.experts.base import KEYPOINTS, Plan, Script

if TYPE_CHECKING:
    from dexenvs.core.env import DexEnv

#: rad/s^2: the most the expert lets an arm joint's command velocity change per second (the
#: harness's safety rule allows 15 for the measured acceleration)
MOUNT_ACCELERATION = 8.0
#: rad: the expert keeps every hand command this far inside its actuator's range. A command at a
#: joint's limit lets contact push the joint past it (PickPlace's thumb went 2-4 mrad past
#: THJ0's stop while placing the box; the harness allows 1 mrad)
HAND_LIMIT_MARGIN = 0.02

#: task class name -> (module, script class) of its expert
SCRIPTS: dict[str, tuple[str, str]] = {
    "CubeGrasp": ("dexenvs.experts.cube", "GraspScript"),
    "CubeTwoFinger": ("dexenvs.experts.sampling", "TwoFingerSampling"),
    "CubeReorient": ("dexenvs.experts.sampling", "ReorientSampling"),
    "CubeFlip": ("dexenvs.experts.sampling", "ReorientSampling"),
    "WheelTurn": ("dexenvs.experts.wheel", "WheelScript"),
    "BottleOpen": ("dexenvs.experts.bottle", "BottleScript"),
    "BottleCap": ("dexenvs.experts.bottle", "CapScript"),
    "PickPlace": ("dexenvs.experts.pick_place", "PickPlaceScript"),
    "Wipe": ("dexenvs.experts.wipe", "WipeScript"),
}

__all__ = ["HAND_LIMIT_MARGIN", "KEYPOINTS", "NO_EXPERT", "SCRIPTS", "Expert", "Plan", "Script",
           "script_class"]


#: task families without an expert, and why (none at present; kept so a new task can say so)
NO_EXPERT: dict[str, str] = {}


def script_class(task_name: str) -> type[Script]:
    if task_name in NO_EXPERT:
        raise ValueError(f"no scripted expert for task {task_name!r}: {NO_EXPERT[task_name]}")
    if task_name not in SCRIPTS:
        raise ValueError(f"no scripted expert for task {task_name!r}; experts exist for: "
                         f"{', '.join(SCRIPTS)}")
    module, cls = SCRIPTS[task_name]
    return getattr(importlib.import_module(module), cls)


class Expert:
    """Runs a task's script through the IK executor on one env (``env.unwrapped``).

    The env must use ``action_mode="joint_pos"``; ``speed`` (> 0) scales the script's clock."""

    def __init__(self, env: DexEnv, speed: float = 1.0, solver: str = "daqp") -> None:
        from dexenvs.control.ik import IKExecutor

        env = getattr(env, "unwrapped", env)
        if env.action_mode != "joint_pos":
            raise ValueError(f"the expert emits joint_pos actions; make the env with "
                             f"action_mode='joint_pos' (got {env.action_mode!r})")
        if not (np.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a finite number > 0, got {speed!r}")
        self.env = env
        self.speed = float(speed)
        self.script = script_class(type(env.task).__name__)(env, self.speed)
        self.ik = IKExecutor(env, "default", solver, orientation=self.script.orientation)
        if self.ik.keypoints and self.ik.keypoints[0] == "palm":
            palm_task = self.ik.frame_tasks[0]
            palm_task.set_position_cost(self.script.palm_cost[0])
            if self.ik.orientation:
                palm_task.set_orientation_cost(self.script.palm_cost[1])
        # the plan's rows the IK can act on (a palm on a fixed mount with frozen wrist joints,
        # or fingers the task does not drive, are not movable)
        self._rows = np.array([KEYPOINTS.index(k) for k in self.ik.keypoints], dtype=int)
        # hand joint name (no prefix) -> actuator index, for the plans' joint overrides
        self._joint_act = {}
        for i, name in enumerate(env.actuator_names):
            short = name.split("_A_", 1)[1] if "_A_" in name else None
            if short is not None:
                self._joint_act[short] = i
        self._hand_act = np.array(sorted(self._joint_act.values()), dtype=int)
        self._mount_act = np.array([i for i, n in enumerate(env.actuator_names)
                                    if n in env.mount_info.joints], dtype=int)
        self._low, self._span = env._act_low, env._act_span
        # command window of every actuator: the hand's narrowed by HAND_LIMIT_MARGIN
        self._ctrl_low = env.ctrl_low.copy()
        self._ctrl_high = env.ctrl_high.copy()
        hand = self._hand_act
        margin = np.minimum(HAND_LIMIT_MARGIN,
                            0.25 * (self._ctrl_high[hand] - self._ctrl_low[hand]))
        self._ctrl_low[hand] += margin
        self._ctrl_high[hand] -= margin
        self._active = env.active_actuators
        self._t = 0
        self.last_plan: Plan | None = None

    def reset(self) -> None:
        """Call after every ``env.reset``: re-reads the initial state."""
        self.ik.reset()
        self._prev_ctrl = self.env.data.ctrl.copy()
        self._prev_vel = np.zeros_like(self._prev_ctrl)
        self._t = 0
        self.script.start()
        self.last_plan = None

    def act(self) -> np.ndarray:
        plan = self.script.plan(self._t * self.speed)
        self._t += 1
        self.last_plan = plan
        targets = np.asarray(plan.targets, dtype=float)
        if targets.shape != (len(KEYPOINTS), 3):
            raise ValueError(f"a plan has one target per keypoint {KEYPOINTS}: shape "
                             f"({len(KEYPOINTS)}, 3), got {targets.shape}")
        if len(self._rows):
            quat = None
            if self.ik.orientation:  # no orientation in the plan: hold the current one
                quat = self.script.palm_quat() if plan.palm_quat is None else plan.palm_quat
            cmd = KeypointCommand(targets[self._rows], quat, horizon=self.env.control_dt)
            ctrl, _info = self.ik.solve(cmd)
            if plan.lead != 1.0:
                q = self.ik.config.q[self.ik.robot.actuator_dof]
                hand = self._hand_act
                ctrl[hand] = q[hand] + plan.lead * (ctrl[hand] - q[hand])
        else:
            ctrl = self.env.data.ctrl.copy()
        for joint, value in plan.joints.items():
            i = self._joint_act.get(joint)
            if i is None:
                raise ValueError(f"plan names joint {joint!r}, which has no actuator; hand "
                                 f"actuators: {', '.join(self._joint_act)}")
            ctrl[i] = value
        ctrl = self._smooth_mount(np.clip(ctrl, self._ctrl_low, self._ctrl_high))
        self.ik.hold(ctrl)  # a later QP failure holds this, overrides included
        a = 2.0 * (ctrl[self._active] - self._low) / self._span - 1.0
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def _smooth_mount(self, ctrl: np.ndarray) -> np.ndarray:
        """Limit how fast the mount's (arm's) command velocity may change, to
        :data:`MOUNT_ACCELERATION` (the IK bounds joint speed, not acceleration; without this a
        joint stopping at its command window's edge jolts its neighbours)."""
        dt = self.env.control_dt
        m = self._mount_act
        if len(m):
            vel = (ctrl[m] - self._prev_ctrl[m]) / dt
            dv = MOUNT_ACCELERATION * dt
            vel = np.clip(vel, self._prev_vel[m] - dv, self._prev_vel[m] + dv)
            # slow down ahead of the command window's edges, so a joint never stops dead there
            room_hi = np.maximum(self.env.ctrl_high[m] - self._prev_ctrl[m], 0.0)
            room_lo = np.maximum(self._prev_ctrl[m] - self.env.ctrl_low[m], 0.0)
            vel = np.clip(vel, -np.sqrt(2.0 * MOUNT_ACCELERATION * room_lo),
                          np.sqrt(2.0 * MOUNT_ACCELERATION * room_hi))
            ctrl[m] = np.clip(self._prev_ctrl[m] + vel * dt, self.env.ctrl_low[m],
                              self.env.ctrl_high[m])
            self._prev_vel[m] = (ctrl[m] - self._prev_ctrl[m]) / dt
        self._prev_ctrl = ctrl.copy()
        return ctrl
