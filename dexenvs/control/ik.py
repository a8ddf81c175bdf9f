"""Single-step IK with mink: keypoint targets to joint commands under the robot's limits."""

from __future__ import annotations

import warnings
from typing import Any

import mink
import mujoco
import numpy as np

from dexenvs.control.keypoints import KeypointCommand, keypoint_sites
from dexenvs.control.posture import MOUNT_STD, PosturePrior
from dexenvs.control.robot import RobotModel, build_robot_model, movable_keypoints

SOLVERS = ("daqp", "quadprog", "clarabel", "osqp")


class _CouplingTask(mink.Task):
    """The Shadow hand's coupled distal joints: sum_i c_i q_i = 0 for each coupling tendon."""

    def __init__(self, couplings: list[tuple[np.ndarray, np.ndarray]], nv: int):
        super().__init__(cost=np.ones(len(couplings)), gain=1.0)
        self.k = len(couplings)
        self._jac = np.zeros((self.k, nv))
        self._rows = []
        for i, (dofs, coefs) in enumerate(couplings):
            self._jac[i, dofs] = coefs
            self._rows.append((dofs, coefs))

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        q = configuration.q
        return np.array([float(q[d] @ c) for d, c in self._rows])

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        return self._jac


class _PositionFrameTask(mink.FrameTask):
    """A ``FrameTask`` on a site's position only: the error and Jacobian come straight from the
    site position and ``mj_jacSite`` (3 rows) instead of the 6-row SE(3) log map, which is the
    same objective at a fraction of the cost when the orientation cost is zero."""

    def __init__(self, site: str, model: mujoco.MjModel, position_cost: float = 1.0):
        super().__init__(site, "site", position_cost=position_cost, orientation_cost=0.0)
        self._sid = model.site(site).id
        self._jac = np.zeros((3, model.nv))
        self._w = np.full(3, position_cost)
        self._target = np.zeros(3)

    def set_target(self, transform_target_to_world: mink.SE3) -> None:
        super().set_target(transform_target_to_world)
        self._target = transform_target_to_world.translation().copy()

    def set_position_cost(self, position_cost) -> None:
        super().set_position_cost(position_cost)
        self._w = np.broadcast_to(np.asarray(position_cost, dtype=float), (3,)).copy()

    def set_position(self, position: np.ndarray) -> None:
        """Cheaper than ``set_target`` when only the position matters."""
        self._target = np.asarray(position, dtype=float)
        self.transform_target_to_world = True  # marks the target as set

    def _error_and_jacobian(self, configuration: mink.Configuration):
        data = configuration.data
        mujoco.mj_jacSite(configuration.model, data, self._jac, None, self._sid)
        return self._target - data.site_xpos[self._sid], self._jac

    def compute_qp_residual(self, configuration: mink.Configuration):
        err, jac = self._error_and_jacobian(configuration)
        # minimise |J dq - e|^2: the residual form mink stacks (cost * J, cost * gain * e)
        return self._w[:, None] * jac, self._w * (self.gain * err), 0.0

    def compute_qp_objective(self, configuration: mink.Configuration):
        w_jac, w_err, _ = self.compute_qp_residual(configuration)
        return mink.tasks.Objective(w_jac.T @ w_jac, -w_err @ w_jac)


class _CollisionLimit(mink.CollisionAvoidanceLimit):
    """mink's collision-avoidance limit with its bound in the units of the QP variable.

    mink 1.3 solves for the configuration step dq (``VelocityLimit`` bounds it by
    ``v_max * dt``) but bounds the approach of two geoms by ``gain * (d - d_min) / dt``, a
    velocity, which at our 40 ms control step lets a geom travel 25 times its clearance in one
    step (the hand went 4 cm into the table). Scaling the bound by ``dt`` gives
    ``n . J dq <= gain * (d - d_min)``, the velocity-damper constraint it is meant to be. It
    also keeps the pairs mink's parent/child heuristic would drop (see below)."""

    def _construct_geom_id_pairs(self, geom_pairs):
        # mink drops pairs whose weld groups are "parent and child", which also drops every geom
        # of a robot whose first joint sits on the world (the floating mount's forearm and
        # palm) against the table, itself welded to the world. Keep every pair of different
        # weld groups that MuJoCo would let collide.
        from mink.limits.collision_avoidance_limit import (
            _is_pass_contype_conaffinity_check,
            _is_welded_together,
        )

        out = []
        for group_a, group_b in self._collision_pairs_to_geom_id_pairs(geom_pairs):
            for a in group_a:
                for b in group_b:
                    if (not _is_welded_together(self.model, a, b)
                            and _is_pass_contype_conaffinity_check(self.model, a, b)):
                        out.append((min(a, b), max(a, b)))
        return list(dict.fromkeys(out))

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float):
        con = super().compute_qp_inequalities(configuration, dt)
        if con.h is not None:
            finite = np.isfinite(con.h)
            con.h[finite] *= dt
        return con


class IKExecutor:
    """Turns a :class:`KeypointCommand` into position-actuator targets, one QP per step.

    The QP (mink): one position ``FrameTask`` per keypoint, an optional palm orientation task, a
    posture task weighted by the prior's 1/std, joint limits (``ConfigurationLimit``), velocity
    limits (``VelocityLimit``), table collision avoidance (mink's ``CollisionAvoidanceLimit``
    between every robot collision geom and ``table_top``, with two corrections, see
    ``_CollisionLimit``; gain 0.3, 5 mm margin), and the hand's joint couplings plus the
    joints the task does not drive as equality constraints. If the QP has no solution the last
    feasible command is held and ``info["ik_failed"]`` is set; commands are always clipped into
    the actuator ranges.
    """

    def __init__(self, env, keypoints: str = "default", solver: str = "daqp",
                 orientation: bool = False, prior: PosturePrior | None = None,
                 posture_weight: float = 0.003, damping: float = 1e-4,
                 robot: RobotModel | None = None) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; valid solvers: {', '.join(SOLVERS)}")
        self.env = env
        self.solver = solver
        self.robot = robot or build_robot_model(env)
        model = self.robot.model
        self.config = mink.Configuration(model)
        sites = keypoint_sites(keypoints)
        self.keypoints = movable_keypoints(self.robot, sites)
        self.sites = {k: sites[k] for k in self.keypoints}
        self.orientation = orientation and "palm" in self.keypoints
        self.frame_tasks: list[mink.FrameTask] = []
        for name in self.keypoints:
            if name == "palm" and self.orientation:
                self.frame_tasks.append(mink.FrameTask(self.sites[name], "site",
                                                       position_cost=1.0, orientation_cost=0.5))
            else:
                self.frame_tasks.append(_PositionFrameTask(self.sites[name], model))
        prior = prior or default_prior(env)
        mean, std = prior.for_joints(self.robot.joints)
        self.posture = mink.PostureTask(model, cost=posture_weight / std)
        self.posture.set_target(mean)
        self.limits = [
            mink.ConfigurationLimit(model),
            mink.VelocityLimit(model, dict(zip(self.robot.joints, self.robot.velocity_limits,
                                               strict=True))),
        ]
        if self.robot.collision_geoms:
            self.limits.append(_CollisionLimit(
                model, [(list(self.robot.collision_geoms), ["table_top"])],
                gain=0.3, minimum_distance_from_collisions=0.005,
                collision_detection_distance=0.1))
        self.constraints: list[mink.Task] = []
        if self.robot.couplings:
            self.constraints.append(_CouplingTask(self.robot.couplings, model.nv))
        if len(self.robot.frozen_dofs):
            self.constraints.append(mink.DofFreezingTask(model, self.robot.frozen_dofs.tolist()))
        self.damping = damping
        self.dt = env.control_dt
        self._act = env.active_actuators
        self._last = env.data.ctrl.copy()
        self._q = np.zeros(model.nq)
        self.n_failed = 0

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        self._last = self.env.data.ctrl.copy()
        self.n_failed = 0

    def hold(self, ctrl: np.ndarray) -> None:
        """Make ``ctrl`` the command held when a later solve fails (e.g. after a caller
        overrode some joints of the last solution)."""
        self._last = np.asarray(ctrl, dtype=float).copy()

    def sync(self) -> None:
        """Load the env's measured robot joint positions into the planner's configuration."""
        self._q[self.robot.qadr] = self.env.data.qpos[self.robot.env_qadr]
        self.config.update(self._q)

    def current_keypoints(self) -> np.ndarray:
        d = self.env.data
        return np.stack([d.site_xpos[self.env.model.site(s).id] for s in self.sites.values()])

    # ------------------------------------------------------------------ solve
    def solve(self, command: KeypointCommand) -> tuple[np.ndarray, dict[str, Any]]:
        """Actuator targets (all env actuators) for ``command``; never raises on QP failure."""
        command = command.validated(len(self.keypoints))
        self.sync()
        for task, target in zip(self.frame_tasks, command.positions, strict=True):
            if isinstance(task, _PositionFrameTask):
                task.set_position(target)
                continue
            rot = mink.SO3.identity()
            if command.palm_quat is not None:
                rot = mink.SO3(command.palm_quat)
            task.set_target(mink.SE3.from_rotation_and_translation(rot, target))
        tasks = [*self.frame_tasks, self.posture]
        failed = False
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # qpsolvers' dense-to-sparse notices
                v = mink.solve_ik(self.config, tasks, self.dt, self.solver, self.damping,
                                  limits=self.limits, constraints=self.constraints)
            q = self.config.integrate(v, self.dt)
            if not np.isfinite(q).all():
                raise mink.NoSolutionFound(self.solver)
        except (mink.NoSolutionFound, ValueError, np.linalg.LinAlgError):
            failed = True
        if failed:
            self.n_failed += 1
            return self._last.copy(), {"ik_failed": True}
        ctrl = self._last.copy()
        targets = q[self.robot.actuator_dof]
        ctrl[self._act] = np.clip(targets[self._act], self.env.ctrl_low[self._act],
                                  self.env.ctrl_high[self._act])
        self._last = ctrl
        return ctrl.copy(), {"ik_failed": False}


def default_prior(env) -> PosturePrior:
    """The shipped hand prior plus the mount joints around the env's home posture."""
    hand = PosturePrior.default_hand()
    n = len(env.mount_info.joints)
    if n == 0:
        return hand
    mount = PosturePrior(tuple(env.robot_joints[:n]), env.robot_home[:n],
                         np.full(n, MOUNT_STD))
    return hand.merged(mount)
