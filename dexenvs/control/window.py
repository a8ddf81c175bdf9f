"""Windowed trajectory QP: joint trajectories over N keyframes against time-stamped keypoint
goals, under joint, velocity, acceleration and table-collision limits (sequential QP)."""

from __future__ import annotations

import warnings
from typing import Any

import mujoco
import numpy as np
import qpsolvers
import scipy.sparse as sp

from dexenvs.control.ik import default_prior
from dexenvs.control.keypoints import KeypointCommand, keypoint_sites
from dexenvs.control.posture import PosturePrior
from dexenvs.control.robot import RobotModel, build_robot_model, movable_keypoints

SOLVERS = ("clarabel", "osqp", "proxqp")
#: Acceleration limit used for every robot joint (rad/s^2 or m/s^2); the arms' datasheets give
#: none, this is what their controllers allow for smooth motion.
ACCELERATION_LIMIT = 15.0
#: Backend settings (override with ``solver_options``): clarabel's tolerances relaxed to 1e-5,
#: far below what the actuators resolve (about 20% faster than its defaults here).
SOLVER_OPTIONS: dict[str, dict] = {
    "clarabel": {"tol_gap_abs": 1e-5, "tol_gap_rel": 1e-5, "tol_feas": 1e-5},
}
#: Table clearance: every robot collision geom within COLLISION_DETECTION (m) of the table is
#: kept COLLISION_MARGIN away from it, the linearized bound scaled by COLLISION_GAIN (the same
#: geom-distance constraint as the single-step IK's).
COLLISION_DETECTION = 0.1
COLLISION_MARGIN = 0.005
COLLISION_GAIN = 0.5


class WindowExecutor:
    """Sequential-QP trajectory optimizer over a sliding window of ``n_keyframes`` keyframes.

    Keyframe k is the robot configuration commanded for time ``k * control_dt`` from now.
    Keyframes 0 and 1 are fixed to the previous plan (so replanning never jumps); keyframes
    2..N-1 are optimized each step by ``sqp_iters`` QPs, each linearizing every keypoint about
    the current iterate. Cost: squared keypoint errors (weight 1 per m^2), the posture prior
    (``posture_weight`` x ((q - mean) / std)^2), and ``smooth_weight`` x squared second
    differences. Constraints: joint limits intersected with a trust region of ``trust`` rad (or
    m) around the iterate; |first differences| <= velocity limit x dt; |second differences| <=
    ``ACCELERATION_LIMIT`` x dt^2; every robot collision geom kept ``COLLISION_MARGIN`` clear of
    the table (geom distance linearized per keyframe); the hand's coupled joints as equalities;
    undriven joints held. The acceleration and collision rows carry non-negative slacks with
    weight ``slack_weight``, so a conflicting problem still returns the closest feasible
    trajectory. The problem goes to qpsolvers as sparse matrices (clarabel by default; osqp and
    proxqp if installed).
    """

    def __init__(self, env, keypoints: str = "default", solver: str = "clarabel",
                 orientation: bool = False, n_keyframes: int = 10, sqp_iters: int = 2,
                 prior: PosturePrior | None = None, posture_weight: float = 1e-4,
                 smooth_weight: float = 1e-3, trust: float = 0.15, slack_weight: float = 1e4,
                 robot: RobotModel | None = None, solver_options: dict | None = None) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; valid solvers: {', '.join(SOLVERS)}")
        if solver not in qpsolvers.available_solvers:
            raise ValueError(f"solver {solver!r} is not installed; installed: "
                             f"{', '.join(s for s in SOLVERS if s in qpsolvers.available_solvers)}")
        if n_keyframes < 3:
            raise ValueError(f"n_keyframes must be >= 3, got {n_keyframes}")
        self.env, self.solver = env, solver
        self.solver_options = dict(SOLVER_OPTIONS.get(solver, {}), **(solver_options or {}))
        self.robot = robot or build_robot_model(env)
        self.model = self.robot.model
        self.data = mujoco.MjData(self.model)
        sites = keypoint_sites(keypoints)
        self.keypoints = movable_keypoints(self.robot, sites)
        self.sites = {k: sites[k] for k in self.keypoints}
        self.orientation = False  # position goals only; documented in the env
        self._site_ids = np.array([self.model.site(s).id for s in self.sites.values()])
        self._pairs = self._collision_pairs()
        self._fromto = np.zeros(6)
        self._normal = np.zeros(3)
        self._cj1 = np.zeros((3, self.model.nv))
        self._cj2 = np.zeros((3, self.model.nv))
        self.N, self.iters, self.dt = n_keyframes, sqp_iters, env.control_dt
        nv = self.model.nv
        self.free = np.setdiff1d(np.arange(nv), self.robot.frozen_dofs)
        self.lo = self.model.jnt_range[:, 0].copy()
        self.hi = self.model.jnt_range[:, 1].copy()
        mean, std = (prior or default_prior(env)).for_joints(self.robot.joints)
        self.prior_mean, self.prior_w = mean, posture_weight / std**2
        self.smooth_w, self.trust, self.slack_w = smooth_weight, trust, slack_weight
        self.vmax = self.robot.velocity_limits * self.dt
        self.amax = np.full(nv, ACCELERATION_LIMIT * self.dt**2)
        self._act = env.active_actuators
        self._D1, self._D1k = self._diff_operator(1)
        self._D2, self._D2k = self._diff_operator(2)
        self.n_failed = 0
        self.last_solve_info: dict[str, Any] = {}
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        q = self.env.data.qpos[self.robot.env_qadr].copy()
        self.plan = np.repeat(q[None], self.N, axis=0)
        self.n_failed = 0

    def current_keypoints(self) -> np.ndarray:
        d = self.env.data
        return np.stack([d.site_xpos[self.env.model.site(s).id] for s in self.sites.values()])

    def _fk(self, q: np.ndarray):
        d = self.data
        d.qpos[:] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)

    def _jac_rows(self, site_ids: np.ndarray) -> np.ndarray:
        out = np.empty((len(site_ids), 3, self.model.nv))
        for i, s in enumerate(site_ids):
            mujoco.mj_jacSite(self.model, self.data, out[i], None, int(s))
        return out

    # ------------------------------------------------------------------ API
    def solve(self, command: KeypointCommand) -> tuple[np.ndarray, dict[str, Any]]:
        """Plan towards ``command`` (its targets hold from ``command.horizon`` on) and return
        the actuator targets for the next control step."""
        command = command.validated(len(self.keypoints))
        first = max(2, int(np.ceil(command.horizon / self.dt - 1e-9)))
        goals = np.repeat(command.positions[None], self.N, axis=0)
        mask = np.arange(self.N) >= first
        return self.track(goals, mask)

    def track(self, goals: np.ndarray, mask: np.ndarray | None = None):
        """Plan against per-keyframe goals ``(N, K, 3)`` (keyframe k at k * dt from now);
        ``mask`` selects the keyframes that carry a goal. Returns (actuator targets, info)."""
        goals = np.asarray(goals, dtype=float)
        if goals.shape != (self.N, len(self.keypoints), 3) or not np.isfinite(goals).all():
            raise ValueError(f"goals must be finite with shape ({self.N}, "
                             f"{len(self.keypoints)}, 3), got {goals.shape}")
        mask = np.ones(self.N, bool) if mask is None else np.asarray(mask, bool)
        # shift the previous plan by one keyframe (keyframes 0, 1 stay fixed to it)
        plan = np.vstack([self.plan[1:], self.plan[-1:]])
        plan[2:] = np.clip(plan[2:], self.lo, self.hi)
        failed = False
        for _ in range(self.iters):
            step = self._qp(plan, goals, mask)
            if step is None:
                failed = True
                break
            plan[2:, self.free] += step
            plan[2:] = np.clip(plan[2:], self.lo, self.hi)
        if failed and not np.isfinite(plan).all():
            plan = np.vstack([self.plan[1:], self.plan[-1:]])
        self.n_failed += failed
        self.plan = plan
        ctrl = self.env.data.ctrl.copy()
        target = plan[1][self.robot.actuator_dof]
        ctrl[self._act] = np.clip(target[self._act], self.env.ctrl_low[self._act],
                                  self.env.ctrl_high[self._act])
        return ctrl, {"ik_failed": bool(failed)}

    # ------------------------------------------------------------------ one SQP iteration
    def _qp(self, plan: np.ndarray, goals: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
        N, f = self.N, self.free
        n = len(f)
        M = N - 2  # optimized keyframes 2..N-1
        nx = M * n
        K = len(self._site_ids)
        P_blocks, q_lin = [], np.zeros(nx)
        G_col, h_col = [], []
        for m in range(M):
            k = m + 2
            self._fk(plan[k])
            Pm = np.zeros((n, n))
            if mask[k]:
                J = self._jac_rows(self._site_ids)[:, :, f].reshape(3 * K, n)
                e = (self.data.site_xpos[self._site_ids] - goals[k]).reshape(-1)
                Pm += J.T @ J
                q_lin[m * n:(m + 1) * n] += J.T @ e
            w = self.prior_w[f]
            Pm[np.diag_indices(n)] += w
            q_lin[m * n:(m + 1) * n] += w * (plan[k, f] - self.prior_mean[f])
            P_blocks.append(Pm)
            rows, bounds = self._collision_rows()
            G_col.append((m, rows[:, f]))
            h_col.append(bounds)
        P = sp.block_diag(P_blocks, format="csc")
        # second-difference smoothness and the difference operators over the whole window
        D1, c1 = self._diff(plan, order=1)
        D2, c2 = self._diff(plan, order=2)
        P = P + self.smooth_w * (D2.T @ D2)
        q_lin += self.smooth_w * (D2.T @ c2)
        n_acc = D2.shape[0]
        ns = 2 * M  # one acceleration and one collision slack per optimized keyframe
        Px = sp.block_diag([P, sp.identity(ns) * (1e-6 * self.slack_w)], format="csc")
        qx = np.concatenate([q_lin, np.full(ns, self.slack_w)])
        vlim = np.tile(self.vmax[f], D1.shape[0] // n)
        alim = np.tile(self.amax[f], n_acc // n)
        Zv = sp.csc_matrix((D1.shape[0], ns))
        # each keyframe's acceleration rows share its slack, and so do its collision rows
        acc_slack = sp.kron(sp.identity(M), np.ones((n, 1)), format="csc")
        I_acc = sp.hstack([acc_slack, sp.csc_matrix((n_acc, M))])
        counts = [g.shape[0] for _, g in G_col]
        Gc = sp.block_diag([g for _, g in G_col], format="csc") if sum(counts) else None
        rows = [sp.hstack([D1, Zv]), sp.hstack([-D1, Zv]),
                sp.hstack([D2, -I_acc]), sp.hstack([-D2, -I_acc])]
        h = [vlim - c1, vlim + c1, alim - c2, alim + c2]
        if Gc is not None:
            # each keyframe's collision rows share that keyframe's slack
            col_slack = sp.block_diag([np.ones((c, 1)) if c else sp.csc_matrix((0, 1))
                                       for c in counts], format="csc")
            I_col = sp.hstack([sp.csc_matrix((sum(counts), M)), col_slack])
            rows.append(sp.hstack([Gc, -I_col]))
            h.append(np.concatenate(h_col))
        G = sp.vstack(rows, format="csc")
        hvec = np.concatenate(h)
        # coupled joints: c . (q + d) = 0 at every optimized keyframe
        A, b = self._couplings(plan)
        if A is not None:
            A = sp.hstack([A, sp.csc_matrix((A.shape[0], ns))], format="csc")
        lb = np.concatenate([np.maximum(self.lo[f] - plan[2:, f], -self.trust).ravel(),
                             np.zeros(ns)])
        ub = np.concatenate([np.minimum(self.hi[f] - plan[2:, f], self.trust).ravel(),
                             np.full(ns, np.inf if self.solver != "clarabel" else 1e3)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                x = qpsolvers.solve_qp(Px, qx, G, hvec, A, b, lb, ub, solver=self.solver,
                                       **self.solver_options)
            except Exception:  # noqa: BLE001 - a backend failure is a failed solve
                x = None
        if x is None or not np.isfinite(x).all():
            return None
        self.last_solve_info = {"n_variables": nx + ns, "n_inequalities": G.shape[0]}
        return x[:nx].reshape(M, n)

    def _collision_pairs(self) -> list[tuple[int, int]]:
        """(robot geom, table) pairs, as the single-step IK uses them."""
        from dexenvs.control.ik import _CollisionLimit

        if not self.robot.collision_geoms:
            return []
        limit = _CollisionLimit(self.model, [(list(self.robot.collision_geoms), ["table_top"])])
        return list(limit.geom_id_pairs)

    def _collision_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Linearized clearance of every robot geom within ``COLLISION_DETECTION`` of the table
        at the current iterate: rows G and bounds h of ``G d <= h`` meaning
        ``dist + grad . d >= COLLISION_MARGIN`` (MuJoCo's geom distance and normal Jacobian)."""
        from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian

        rows, bounds = [], []
        for g1, g2 in self._pairs:
            dist = mujoco.mj_geomDistance(self.model, self.data, g1, g2, COLLISION_DETECTION,
                                          self._fromto)
            if dist >= COLLISION_DETECTION - 1e-12:
                continue
            row = compute_contact_normal_jacobian(self.model, self.data, g1, g2, self._fromto,
                                                  self._normal, self._cj1, self._cj2)
            sign = -1.0 if dist >= 0 else 1.0
            rows.append(sign * row)
            bounds.append(COLLISION_GAIN * (dist - COLLISION_MARGIN))
        if not rows:
            return np.zeros((0, self.model.nv)), np.zeros(0)
        return np.array(rows), np.array(bounds)

    def _diff_operator(self, order: int):
        """First or second differences ending at keyframes 2..N-1: the matrix acting on the
        optimized keyframes' free dofs, and the (row block, coefficient) pairs of the fixed
        keyframes 0 and 1 that enter the constant part."""
        n, M = len(self.free), self.N - 2
        coef = (1.0, -1.0) if order == 1 else (1.0, -2.0, 1.0)
        blocks = [[None] * M for _ in range(M)]
        fixed = []
        eye = sp.identity(n, format="csc")
        for r, k in enumerate(range(2, self.N)):
            for j, a in enumerate(coef):
                kk = k - j
                if kk >= 2:
                    blocks[r][kk - 2] = a * eye
                else:
                    fixed.append((r, kk, a))
        for r in range(M):  # bmat needs a shape in every block row
            if blocks[r][r] is None:
                blocks[r][r] = sp.csc_matrix((n, n))
        return sp.bmat(blocks, format="csc"), fixed

    def _diff(self, plan: np.ndarray, order: int):
        """The difference rows at the current plan: (operator, constant part)."""
        D, fixed = (self._D1, self._D1k) if order == 1 else (self._D2, self._D2k)
        f, n = self.free, len(self.free)
        c = D @ plan[2:, f].ravel()
        for r, kk, a in fixed:
            c[r * n:(r + 1) * n] += a * plan[kk, f]
        return D, c

    def _couplings(self, plan: np.ndarray):
        cps = self.robot.couplings
        if not cps:
            return None, None
        f, n, M = self.free, len(self.free), self.N - 2
        pos = {int(d): i for i, d in enumerate(f)}
        rows, b = [], []
        for m in range(M):
            for dofs, coefs in cps:
                row = np.zeros(M * n)
                for d, c in zip(dofs, coefs, strict=True):
                    row[m * n + pos[int(d)]] = c
                rows.append(row)
                b.append(-float(plan[m + 2, dofs] @ coefs))
        return sp.csc_matrix(np.array(rows)), np.array(b)
