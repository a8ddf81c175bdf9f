"""Sampling-based experts: predictive sampling (the simplest planner of MuJoCo MPC) in the space
of the hand's joint targets, for the cube tasks that no hand-written stroke solves
(CubeTwoFinger, whose stroke script was capped at 12 % by the tips' reach, and the in-hand
CubeFlips).

Each control step the planner rolls a few candidate plans forward on a private copy of the
simulator state (:class:`mujoco.MjData` of a copy of the env's model, optionally with a
coarser time step) and keeps the cheapest:

* a plan is ``horizon`` control steps of joint targets for the driven hand actuators;
* the candidates are the nominal plan (last step's best, shifted by one step) and
  ``samples - 1`` perturbations of it: each adds one Gaussian increment per actuator to every
  step's change (so a candidate drifts steadily in one direction over the horizon), then the
  changes are rate-limited (:attr:`SamplingScript.RATE`, times the expert's speed factor:
  the planner has no clock to scale) and the
  targets kept :data:`~dexenvs.experts.HAND_LIMIT_MARGIN` inside the actuator ranges;
* a candidate's cost sums, over its steps, the task cost (:meth:`SamplingScript.cost`, from
  the true object state) and penalties on what the harness's safety rules flag: joint speed
  above :attr:`SamplingScript.SPEED_FRACTION` of its limit, joint acceleration above
  :attr:`SamplingScript.ACCELERATION`, joints within :attr:`SamplingScript.RANGE_MARGIN` of
  their ranges' ends.

The first step of the cheapest plan is executed (as a :class:`~dexenvs.experts.base.Plan` of
joint targets, whose keypoint targets are where that step takes the keypoints in the planning
model; a mount, if the env drives one, is not planned: it holds the palm). The planner is
deterministic: its noise is seeded from the reset state, so a seed replays exactly
(demonstrations rely on it). It costs ``samples x horizon`` simulated control steps per env
step: 32 x 10 at twice the env's time step for CubeTwoFinger, 48 x 10 at four times it for
the flips, about 0.25 s on one core here, so a 100-step episode takes about 25 s.
"""

from __future__ import annotations

import copy
import hashlib

import mujoco
import numpy as np

from dexenvs.core.rotations import quat_angle, quat_yaw, wrap_angle
from dexenvs.experts.base import KEYPOINTS, Plan, Script
from dexenvs.tasks.cube_reorient import POS_THRESHOLD, ROT_THRESHOLD


class SamplingScript(Script):
    """Predictive sampling over the env's driven hand actuators; subclasses give
    :meth:`cost`."""

    SAMPLES = 16  # candidate plans per control step (the nominal one included)
    HORIZON = 10  # control steps each candidate looks ahead
    NOISE = 0.03  # rad per control step: std of a candidate's extra increment per actuator
    RATE = 1.5  # rad/s: the most a joint target changes (times the speed factor)
    SPEED_FRACTION = 0.9  # joint speeds above this fraction of their limit are penalised
    ACCELERATION = 40.0  # rad/s^2: joint accelerations above this are penalised (the hand's
    # safety limit is 60)
    SAFETY_WEIGHT = 10.0  # cost per unit of excess speed (rad/s) or acceleration/10
    #: cost per rad that a joint is inside RANGE_MARGIN of a stop: steep, 1 mrad weighs as 1 rad
    #: of task error (at 10 per rad, contact still pushed a thumb joint 1 mrad past THJ3's stop
    #: in 1 of 100 CubeTwoFinger episodes)
    RANGE_WEIGHT = 1000.0
    PERTURBED = None  # how many actuators a candidate perturbs (None: all)
    #: rad: joints closer than this to their range's ends are penalised (without it, contact
    #: pushed CubeTwoFinger's thumb joints 1-4 mrad past their stops in 5 of 100 episodes,
    #: and a flip's LFJ4 1.2 mrad past; the harness allows 1)
    RANGE_MARGIN = 0.005
    TERMINAL = 1.0  # weight of the last step's task cost (the others weigh 1)
    COARSE = 1  # the planning model's time step is this many times the env's (fewer substeps)

    def start(self) -> None:
        from dexenvs.experts import HAND_LIMIT_MARGIN

        env, m = self.env, self.env.model
        self._model = copy.copy(m)
        if env.n_substeps % self.COARSE:
            raise ValueError(f"COARSE={self.COARSE} must divide the env's {env.n_substeps} "
                             f"substeps")
        self._model.opt.timestep = m.opt.timestep * self.COARSE
        self._substeps = env.n_substeps // self.COARSE
        self._data = mujoco.MjData(self._model)
        # the driven hand actuators; a mount's (floating or arm) are not planned: they hold
        # their commands in the rollouts, and the IK keeps the palm at the planned keypoint
        acts = [i for i in env.active_actuators if "_A_" in env.actuator_names[i]]
        self._acts = np.asarray(acts, dtype=int)
        self._names = [env.actuator_names[i].split("_A_", 1)[1] for i in acts]
        low, high = env.ctrl_low[self._acts], env.ctrl_high[self._acts]
        margin = np.minimum(HAND_LIMIT_MARGIN, 0.25 * (high - low))
        self._low, self._high = low + margin, high - margin
        self._sites = env.keypoint_sites
        self._dof = np.asarray(env.robot_dofadr, dtype=int)
        self._qadr = np.asarray(env.robot_qadr, dtype=int)
        jids = [m.joint(j).id for j in env.robot_joints]
        limited = m.jnt_limited[jids].astype(bool)
        inner = np.asarray(env.robot_joint_range) + [self.RANGE_MARGIN, -self.RANGE_MARGIN]
        self._range = np.where(limited[:, None], inner, [-np.inf, np.inf])
        self._vmax = self.SPEED_FRACTION * np.asarray(env.robot_velocity_limits, dtype=float)
        ctrl = env.data.ctrl[self._acts].copy()
        self._nominal = np.repeat(ctrl[None], self.HORIZON, axis=0)
        # noise seeded from the reset state: the same seed gives the same plans
        digest = hashlib.sha256(env.data.qpos.tobytes() + env.data.qvel.tobytes()).digest()
        self._rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
        self.last_cost = float("nan")

    # -------------------------------------------------------------- task cost (subclasses)
    def cost(self, d: mujoco.MjData) -> float:
        """The task cost of the simulated state ``d`` (lower is better)."""
        raise NotImplementedError

    # ----------------------------------------------------------------------- planning
    def plan(self, t: float) -> Plan:
        best, keypoints = self._search(self.speed)
        self._nominal = np.vstack([best[1:], best[-1:]])
        joints = {n: float(v) for n, v in zip(self._names, best[0], strict=True)}
        return Plan(keypoints, None, joints)

    def _search(self, speed: float) -> tuple[np.ndarray, np.ndarray]:
        """The cheapest plan (H, A) and the keypoints (6, 3) its first step reaches in the
        planning model (the plan's keypoint targets, which demonstrations record)."""
        env = self.env
        current = env.data.ctrl[self._acts].copy()
        step = self.RATE * env.control_dt * speed
        base = np.diff(np.vstack([current, self._nominal]), axis=0)  # (H, A) changes
        best, best_cost, best_kp = None, np.inf, None
        for k in range(self.SAMPLES):
            changes = base if k == 0 else base + self.NOISE * speed * self._noise()
            plan = np.clip(current + np.cumsum(np.clip(changes, -step, step), axis=0),
                           self._low, self._high)
            c, kp = self._rollout(plan)
            if c < best_cost:
                best, best_cost, best_kp = plan, c, kp
        self.last_cost = float(best_cost)
        return best, best_kp

    def _noise(self) -> np.ndarray:
        n = len(self._acts)
        z = self._rng.standard_normal(n)
        if self.PERTURBED is not None and self.PERTURBED < n:
            keep = np.zeros(n)
            keep[self._rng.choice(n, size=self.PERTURBED, replace=False)] = 1.0
            z *= keep
        return z

    def _rollout(self, plan: np.ndarray) -> tuple[float, np.ndarray]:
        """The cost of ``plan`` and the keypoints after its first step."""
        env, m, d = self.env, self._model, self._data
        mujoco.mj_copyData(d, m, env.data)
        dt, total = env.control_dt, 0.0
        vel = d.qvel[self._dof].copy()
        for i, targets in enumerate(plan):
            d.ctrl[self._acts] = targets
            for _ in range(self._substeps):
                mujoco.mj_step(m, d)
            new = d.qvel[self._dof]
            q = d.qpos[self._qadr]
            excess = (np.maximum(np.abs(new) - self._vmax, 0.0).sum()
                      + 0.1 * np.maximum(np.abs(new - vel) / dt - self.ACCELERATION, 0.0).sum())
            past = (np.maximum(q - self._range[:, 1], 0.0).sum()
                    + np.maximum(self._range[:, 0] - q, 0.0).sum())
            vel = new.copy()
            if i == 0:
                first = np.stack([d.site_xpos[self._sites[k]] for k in KEYPOINTS])
            weight = self.TERMINAL if i == len(plan) - 1 else 1.0
            total += (weight * self.cost(d) + self.SAFETY_WEIGHT * excess
                      + self.RANGE_WEIGHT * past)
        return total, first

    # ------------------------------------------------------------------------ helpers
    def _cube_pose(self, d: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        adr = self.task.cube_qadr
        return d.qpos[adr:adr + 3], d.qpos[adr + 3:adr + 7]


class TwoFingerSampling(SamplingScript):
    """CubeTwoFinger: turn the cube on the table to the goal yaw with first finger and thumb.

    Cost per step: yaw error (rad) + 10 x horizontal drift (m) + 100 x drift beyond 2.5 cm (the
    success rule allows 3) + 30 x lift above 3 mm (the cube must stay on the table) + 2 x mean
    distance of the two fingertips to the cube centre (keeps them at the cube).

    32 candidates with a planning model at 4 ms steps (the env's 2 ms: 10 substeps instead of
    20), the cost of 16 at 2 ms. On development seeds 0-39 it solved 38 of 40; its two
    failures stopped 0.27-0.29 rad short with the cube at the drift hinge."""

    SAMPLES, COARSE = 32, 2
    #: m: beyond this horizontal drift the cost is steep (success allows 3 cm). At 2 cm, most
    #: of the 14 failures on the frozen seeds stopped at it with the cube not yet turned
    DRIFT = 0.025

    def start(self) -> None:
        super().start()
        env = self.env
        self._tips = [env.keypoint_sites["ff_tip"], env.keypoint_sites["th_tip"]]

    def cost(self, d: mujoco.MjData) -> float:
        task = self.task
        pos, quat = self._cube_pose(d)
        yaw = abs(wrap_angle(quat_yaw(quat) - task.goal_yaw))
        drift = float(np.hypot(*(pos[:2] - task.start[:2])))
        lift = max(0.0, float(pos[2] - task.start[2]) - 0.003)
        tips = np.mean([np.linalg.norm(d.site_xpos[s] - pos) for s in self._tips])
        return (yaw + 10.0 * drift + 100.0 * max(0.0, drift - self.DRIFT) + 30.0 * lift
                + 2.0 * tips)


class ReorientSampling(SamplingScript):
    """The CubeFlips (and any CubeReorient goal): turn the cube in the upturned palm to the
    goal orientation.

    Cost per step: orientation error (rad) + 10 x distance to the target position (m) + 100 x
    that distance beyond 1.8 cm (the success rule allows 2) + 100 x how far the cube's centre
    is below the palm centre less 1 cm (it is dropping) - 1 when the step meets the success
    rule with a small margin; the last step of a plan counts 3 times. Candidates perturb 4 of
    the 20 actuators each (random, so the search is not lost in 20 dimensions), and the
    planning model takes 8 ms steps (the env's 2 ms: 5 substeps
    instead of 20), which buys 48 candidates for the time of 12. On FlipZ's development seeds
    0-15, 48 candidates at 8 ms solved 8 (mean final error 0.22 rad) against 5 (0.54 rad) for
    24 at 4 ms, the same cost; 48 at 4 ms (twice the cost) solved 2 of the first 8, and 60 at
    10 ms 4 of the first 12. A position cost of 10 per m instead of 3 keeps the cube nearer
    its target while it turns, so that fewer turns end stalled at the 1.8 cm hinge: on the
    development seeds 0-15 of FlipX / FlipY / FlipZ it solved 7 / 10 / 9 of 16, against
    5 / 6 / 8 at 3 per m (26 of 48 against 19; FlipX at 6 / 14 per m: 5 / 2; FlipZ at 20: 7).
    The success bonus of 1 then solved 7 / 11 / 10 of them (a bonus of 3: FlipX 6).

    Registered for CubeReorient and the CubeFlip family. CubeReorient's goals are drawn over
    all rotations (2.2 rad from the start on average, against the flips' 1.57), so within the
    4 s episode it solves fewer of them (the leaderboard has the rates)."""

    POSITION = 10.0  # cost per metre from the target position
    SLACK = 0.018  # m: beyond this distance from the target the position cost is steep
    #: taken off a step's cost when it meets the success rule with a margin (orientation
    #: error under 0.09 rad, distance under 1.9 cm; the rule's are 0.1 and 2), so that a plan
    #: finishing the turn within the horizon wins over one only nearing it
    SUCCESS_BONUS = 1.0
    SAMPLES, PERTURBED, NOISE, RATE, TERMINAL, COARSE = 48, 4, 0.06, 2.0, 3.0, 4

    def start(self) -> None:
        super().start()
        self._palm_z = float(self.env.data.site_xpos[self.env.palm_site][2])

    def cost(self, d: mujoco.MjData) -> float:
        task = self.task
        pos, quat = self._cube_pose(d)
        rot = quat_angle(quat, task.goal_quat)
        err = float(np.linalg.norm(pos - task.target_pos))
        drop = max(0.0, self._palm_z - 0.01 - float(pos[2]))
        cost = rot + self.POSITION * err + 100.0 * max(0.0, err - self.SLACK) + 100.0 * drop
        if rot < ROT_THRESHOLD - 0.01 and err < POS_THRESHOLD - 0.001:
            cost -= self.SUCCESS_BONUS
        return cost
