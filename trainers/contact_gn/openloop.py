"""Open-loop trajectory optimisation on the template: the contact-proposal residual with free
per-step outputs in place of the policy network.

The trainer asks a network to find, from many states at once, outputs whose rollouts make the
residual small. When no trained policy holds an object, two questions are mixed: does the
residual *prefer* holding it (is a hold its minimum from these states), and can a network and
its optimiser *find* that minimum? This module separates the two. From a batch of template
states it optimises one output vector per rollout and step (the very numbers
:func:`~trainers.contact_gn.trainer.decode` turns into joint velocities and contacts), so
there is no network, no generalisation across states and no continuation: only the residual,
the template's dynamics and a solver.

It also builds the *expert's start*: the contacts MuJoCo made in the same state (the
force-weighted mean point and the summed force of each pair's contacts) put into the
outputs' form, with the forces moved the least distance to static equilibrium (a single
physics substep's contact forces do not balance the object's weight; their average over a
control step does). Rolled out unchanged (the hand still, the forces constant), this is a
hold the residual can score beside whatever the optimiser finds.

``leaderboards/template_hold.py`` runs these starts, and the untrained network's, from the
states along expert demonstrations of the cube tasks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from trainers.contact_gn.residuals import Weights, pair_normals, stack, term_losses
from trainers.contact_gn.template import State, TemplateModel, quat_to_mat, rotate


def equilibrium_forces(forces: np.ndarray, points: np.ndarray, active: np.ndarray,
                       centre: np.ndarray, external: np.ndarray) -> np.ndarray:
    """The forces (K, 3) nearest to ``forces`` (least squares over the ``active`` pairs; the
    others set to 0) under which the object is in static equilibrium: the forces plus
    ``external`` (the object's weight, a force at ``centre``, its centre of mass) sum to
    zero, and so do their moments about ``centre``. With fewer than two active pairs no
    moment balance may exist; the result is then the least-squares compromise."""
    forces = np.asarray(forces, dtype=float)
    active = np.asarray(active, dtype=bool)
    out = np.zeros_like(forces)
    use = np.flatnonzero(active)
    if not len(use):
        return out
    blocks = []
    for i in use:
        r = np.asarray(points[i], dtype=float) - centre
        cross = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
        blocks.append(np.vstack([np.eye(3), cross]))
    a = np.hstack(blocks)  # (6, 3n): net force and net moment of the stacked forces
    f0 = forces[use].reshape(-1)
    target = np.concatenate([-np.asarray(external, dtype=float), np.zeros(3)])
    # least-norm change: f = f0 + A^T y, A A^T y = target - A f0 (pinv for rank < 6)
    f = f0 + a.T @ (np.linalg.pinv(a @ a.T) @ (target - a @ f0))
    out[use] = f.reshape(-1, 3)
    return out


@dataclass
class Rollout:
    """What :meth:`OpenLoop.evaluate` returns."""

    loss: float                 #: 0.5 |r|^2 of the stacked residual (normalised as in training)
    terms: dict[str, float]     #: the same, per residual term
    path: np.ndarray            #: (B, H + 1, 3) the object's centre of mass at each step
    forces: np.ndarray          #: (B, H, K, 3) the proposed world forces on the object


class OpenLoop:
    """The residual of rollouts from ``start`` (a batch of template states) driven by free
    outputs ``raw`` of shape (B, horizon, n_outputs): the network's output layout
    (:func:`~trainers.contact_gn.trainer.n_outputs`), decoded exactly as in training, at
    full consistency unless :attr:`consistency` is set lower. ``table=False`` zeroes the table
    pairs' forces (their points are still proposed), to ask what the links alone would do.
    ``balance``, ``passive_table``, ``gap_gate`` (with ``gap_gate_ramp``), ``passive_face_ramp``
    and ``pusher``: the trainer's options of those names (:class:`~trainers.contact_gn.trainer.
    ContactGNConfig`; ``pusher`` is its ``pusher_limit``), the ramps following
    :attr:`consistency` as the trainer's follow its consistency weight. :meth:`for_config`
    takes them all from a config."""

    def __init__(self, template: TemplateModel, weights: Weights, start: State,
                 goal_pos: torch.Tensor | None, goal_quat: torch.Tensor | None, *,
                 horizon: int, output_scale: float, velocity_scale: float,
                 force_model: str = "free", friction_model: str = "stick",
                 table: bool = True, balance: bool = False, passive_table: bool = False,
                 gap_gate: float = 0.0, gap_gate_ramp: bool = False,
                 passive_face_ramp: bool = False, pusher: bool = False) -> None:
        from trainers.contact_gn.trainer import n_outputs

        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon!r}")
        if not (math.isfinite(gap_gate) and gap_gate >= 0):
            raise ValueError(f"gap_gate must be a finite number >= 0, got {gap_gate!r}")
        self.passive_table, self.pusher = bool(passive_table), bool(pusher)
        self.gap_gate, self.gap_gate_ramp = float(gap_gate), bool(gap_gate_ramp)
        self.passive_face_ramp = bool(passive_face_ramp)
        #: the consistency weight the residual is weighed with (1: full), which the ramps of
        #: the gap gate and the passive face follow; :meth:`optimise` can ramp it
        self.consistency = 1.0
        self.template, self.weights, self.start = template, weights, start
        self.goal_pos, self.goal_quat = goal_pos, goal_quat
        self.horizon = int(horizon)
        self.output_scale, self.velocity_scale = float(output_scale), float(velocity_scale)
        self.force_model, self.friction_model = force_model, friction_model
        self.balance = bool(balance)
        self.n_out = n_outputs(template, "proposed", self.balance)
        self.batch = int(start.q.shape[0])
        mask = torch.ones(self.n_out, dtype=template.dtype)
        n, k = template.n_joints, template.n_pairs
        if not table:
            if template.table_z is None:
                raise ValueError("table=False: this template has no table pair")
            for i in range(len(template.link_names), k):
                mask[n + 9 * i + 6:n + 9 * i + 9] = 0.0
        self._mask = mask
        self._held = None  # (values, mask) of outputs held fixed (:meth:`hold`)
        self._track = None  # (positions, quaternions, weight) to follow (:meth:`track`)

    def track(self, pos, quat, weight: float) -> None:
        """Add a ``track`` term to every step: ``weight`` times the object's offset (m) and
        rotation (rad, the rotation vector) from a reference path, ``pos`` (B, horizon + 1,
        3) and ``quat`` (B, horizon + 1, 4), index 0 the start (e.g. MuJoCo's object under
        the same commands, to ask whether contacts the residual accepts can move the
        template's object that way). ``weight`` 0 removes it."""
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"weight must be a finite number >= 0, got {weight!r}")
        pos = torch.as_tensor(np.asarray(pos, dtype=float), dtype=self.template.dtype)
        quat = torch.as_tensor(np.asarray(quat, dtype=float), dtype=self.template.dtype)
        want = (self.batch, self.horizon + 1)
        if tuple(pos.shape) != (*want, 3) or tuple(quat.shape) != (*want, 4):
            raise ValueError(f"the reference path needs positions {(*want, 3)} and "
                             f"quaternions {(*want, 4)}, got {tuple(pos.shape)} and "
                             f"{tuple(quat.shape)}")
        self._track = None if weight == 0 else (pos, quat, float(weight))

    def hold(self, raw: torch.Tensor | None, which: torch.Tensor | None = None) -> None:
        """Hold the outputs where ``which`` (broadcasting to (B, horizon, n_outputs); bool) is
        true at their values in ``raw``: the rollouts use those whatever outputs they are given,
        so the optimiser moves only the others (their gradient is zero). ``hold(None)`` frees
        them all again. :meth:`hold_commands` holds the joint velocities."""
        if raw is None:
            self._held = None
            return
        self._check(raw)
        which = torch.as_tensor(which, dtype=torch.bool).expand(raw.shape)
        self._held = (raw.detach().clone(), which.clone())

    def hold_commands(self, raw: torch.Tensor) -> None:
        """Hold the joint velocity outputs at their values in ``raw`` (e.g. an expert's
        motion), so that only the contacts are optimised."""
        which = torch.zeros(self.n_out, dtype=torch.bool)
        which[:self.template.n_joints] = True
        self.hold(raw, which)

    @classmethod
    def for_config(cls, template: TemplateModel, config, start: State,
                   goal_pos: torch.Tensor | None, goal_quat: torch.Tensor | None, *,
                   horizon: int | None = None, table: bool = True) -> OpenLoop:
        """The open-loop problem of a :class:`~trainers.contact_gn.trainer.ContactGNConfig`:
        its weights (with ``task_scale``), output scales, force and friction models and step
        options; ``horizon`` defaults to the config's. ``template`` must be built with the
        config's template options (the trainer's ``template``)."""
        from trainers.contact_gn.trainer import residual_weights

        return cls(template, residual_weights(config), start, goal_pos, goal_quat,
                   horizon=config.horizon if horizon is None else horizon,
                   output_scale=config.output_scale, velocity_scale=config.velocity_scale,
                   force_model=config.force_model, friction_model=config.friction_model,
                   table=table, balance=config.balance, passive_table=config.passive_table,
                   gap_gate=config.gap_gate, gap_gate_ramp=config.gap_gate_ramp,
                   passive_face_ramp=config.passive_face_ramp, pusher=config.pusher_limit)

    def _check(self, raw: torch.Tensor) -> None:
        want = (self.batch, self.horizon, self.n_out)
        if tuple(raw.shape) != want:
            raise ValueError(f"raw outputs must have shape (batch, horizon, outputs) = {want}, "
                             f"got {tuple(raw.shape)}")

    def _rollout(self, raw: torch.Tensor):
        terms, path, forces = [], [self.start.pos], []
        for _, contacts, nxt, step_terms in self._steps(raw):
            terms.append(step_terms)
            path.append(nxt.pos)
            forces.append(contacts.forces)
        return terms, path, forces

    def _steps(self, raw: torch.Tensor):
        """Yield ``(state, contacts, next state, terms)`` of each step of the rollout."""
        from trainers.contact_gn.trainer import encode, proposed_step, step_ramps

        t = self.template
        if self._held is not None:
            raw = torch.where(self._held[1], self._held[0], raw)
        raw = raw * self._mask
        c = float(self.consistency)
        gate, face = step_ramps(self.gap_gate, self.gap_gate_ramp, self.passive_face_ramp, c)
        state = self.start
        poses = t.body_poses(state.q)
        for h in range(self.horizon):
            _, anchors = encode(t, state, self.goal_pos, self.goal_quat, poses)
            nxt, poses, step_terms, contacts = proposed_step(
                t, state, poses, raw[:, h], anchors, self.goal_pos, self.goal_quat,
                self.weights, c, output_scale=self.output_scale,
                velocity_scale=self.velocity_scale, force_model=self.force_model,
                friction_model=self.friction_model, balance=self.balance,
                passive_table=self.passive_table, gap_gate=gate, face_scale=face,
                pusher=self.pusher)
            if self._track is not None:
                step_terms = {**step_terms, "track": self._track_term(nxt, h + 1)}
            yield state, contacts, nxt, step_terms
            state = nxt

    def _track_term(self, state: State, k: int) -> torch.Tensor:
        """(B, 6) the weighted offset and rotation vector of ``state``'s object from the
        reference path's pose ``k``."""
        from trainers.contact_gn.residuals import orientation_error

        pos, quat, w = self._track
        # the task term's error quaternion (body frame, the short way round): its vector part
        # is sin(angle / 2) times the axis; scaled to angle times the axis, smooth at zero
        vec = orientation_error(state.quat, quat[:, k])
        norm = vec.norm(dim=-1, keepdim=True)
        angle = 2.0 * torch.asin(norm.clamp(max=1.0))
        rotvec = vec * torch.where(norm > 1e-9, angle / norm.clamp_min(1e-12), 2.0)
        return w * torch.cat([state.pos - pos[:, k], rotvec], -1)

    def plan(self, raw: torch.Tensor) -> list:
        """The rollout of ``raw`` step by step, without gradients: a list of ``(state,
        contacts, next state)``, batched as the start (the next state's ``qdot`` is the step's
        joint velocity command)."""
        self._check(raw)
        with torch.no_grad():
            return [(s, c, n) for s, c, n, _ in self._steps(raw)]

    def residual(self, raw: torch.Tensor) -> torch.Tensor:
        """The stacked residual (1-D), normalised by ``sqrt(batch * horizon)`` as in training."""
        self._check(raw)
        terms, _, _ = self._rollout(raw)
        return stack(terms) / math.sqrt(self.batch * self.horizon)

    def evaluate(self, raw: torch.Tensor) -> Rollout:
        self._check(raw)
        with torch.no_grad():
            terms, path, forces = self._rollout(raw)
            r = stack(terms) / math.sqrt(self.batch * self.horizon)
        scale = self.batch * self.horizon
        return Rollout(loss=0.5 * float((r * r).sum()),
                       terms={k: v / scale for k, v in term_losses(terms).items()},
                       path=torch.stack(path, 1).numpy(), forces=torch.stack(forces, 1).numpy())

    def repeat(self, out: torch.Tensor) -> torch.Tensor:
        """(B, n_outputs) outputs held over the horizon: (B, horizon, n_outputs)."""
        if tuple(out.shape) != (self.batch, self.n_out):
            raise ValueError(f"outputs must have shape ({self.batch}, {self.n_out}), got "
                             f"{tuple(out.shape)}")
        return out.detach().unsqueeze(1).repeat(1, self.horizon, 1).clone()

    def expert_outputs(self, forces: np.ndarray, points: np.ndarray,
                       active: np.ndarray, moments: np.ndarray | None = None,
                       link_points: np.ndarray | None = None) -> torch.Tensor:
        """(B, n_outputs) outputs proposing, for each pair, the world ``forces`` (B, K, 3) at
        the world ``points`` (B, K, 3) on both bodies, where ``active`` (B, K); inactive pairs
        get no force and their anchors' points; joint velocities 0. A table pair's point is
        the object's point (its partner point on the table plane is derived from it, as in
        training). ``force_model="free"`` takes a world force as it is; ``"cone"`` and
        ``"push"`` take the numbers that map to it (:func:`~trainers.contact_gn.trainer.
        cone_outputs`: a pull becomes no force, and under ``cone`` a force outside the cone
        moves onto its edge; the decoded forces say what was kept).

        ``moments`` (B, K, 3): pure world moments on the object besides the forces' (e.g. what
        a pair's spread contacts add to the moment of their summed force at one point). With
        the template's ``link_torsion`` a link pair's part along its contact normal becomes its
        torsion, and with ``table_torsion`` the table pairs' vertical part is shared among
        their torsions; the rest cannot be proposed and is dropped. With ``balance`` the
        proposed contact wrench is the forces' own (so the correction leaves them be).
        ``link_points`` (B, L, 3): the link pairs' world points on their links where these
        differ from their points on the object (default: the same points)."""
        from trainers.contact_gn.trainer import (
            cone_outputs,
            encode,
            force_unit,
            n_link_torsions,
            n_torsions,
            wrench_index,
        )

        t, s, k = self.template, self.start, self.template.n_pairs
        n, n_links = t.n_joints, len(t.link_names)
        want = (self.batch, k)
        if np.shape(forces) != (*want, 3) or np.shape(points) != (*want, 3) \
                or np.shape(active) != want:
            raise ValueError(f"forces and points must have shape {(*want, 3)}, active {want}")
        if link_points is not None and np.shape(link_points) != (self.batch, n_links, 3):
            raise ValueError(f"link_points must have shape {(self.batch, n_links, 3)}, got "
                             f"{np.shape(link_points)}")
        if moments is not None and np.shape(moments) != (*want, 3):
            raise ValueError(f"moments must have shape {(*want, 3)}, got {np.shape(moments)}")
        with torch.no_grad():
            _, (obj_anchor, link_anchor) = encode(t, s, self.goal_pos, self.goal_quat)
            link_pos, link_mat = t.link_poses(s.q)
            rot = quat_to_mat(s.quat)
            rot_t = rot.transpose(-1, -2)
        out = torch.zeros(self.batch, self.n_out, dtype=t.dtype)
        unit = self.output_scale * force_unit(t)
        f = torch.as_tensor(np.where(np.asarray(active)[..., None], forces, 0.0), dtype=t.dtype)
        p = torch.as_tensor(np.nan_to_num(np.asarray(points, dtype=float)), dtype=t.dtype)
        on = torch.as_tensor(np.asarray(active, dtype=bool))
        on_link = p[:, :n_links] if link_points is None else torch.as_tensor(
            np.nan_to_num(np.asarray(link_points, dtype=float)), dtype=t.dtype)
        obj_local, link_local = torch.zeros_like(p), torch.zeros_like(p)  # the pairs' frames
        for i in range(k):
            base = n + 9 * i
            p_obj = rotate(rot_t, p[:, i] - s.pos)  # object frame
            if i < n_links:
                q_link = rotate(link_mat[:, i].transpose(-1, -2), on_link[:, i] - link_pos[:, i])
                obj_local[:, i] = torch.where(on[:, i:i + 1], p_obj, obj_anchor[:, i])
                link_local[:, i] = torch.where(on[:, i:i + 1], q_link, link_anchor[:, i])
                d_obj = (p_obj - obj_anchor[:, i]) / self.output_scale
                d_link = (q_link - link_anchor[:, i]) / self.output_scale
            else:  # a table pair: its object point is proposed directly, its table point
                d_obj = p_obj / self.output_scale  # follows it
                d_link = torch.zeros_like(d_obj)
            out[:, base:base + 3] = torch.where(on[:, i:i + 1], d_obj, 0.0)
            out[:, base + 3:base + 6] = torch.where(on[:, i:i + 1], d_link, 0.0)
        # the numbers of the force model (the normals as decode computes them)
        normals = torch.zeros_like(f)
        normals[..., 2] = 1.0
        normals[:, :n_links] = pair_normals(t, s.quat, obj_local[:, :n_links],
                                            link_local[:, :n_links], link_mat)
        if self.force_model == "free":
            numbers = f / unit
        else:
            numbers = cone_outputs(f / unit, normals, self.weights.friction,
                                   saturate=self.force_model == "cone")
        for i in range(k):
            out[:, n + 9 * i + 6:n + 9 * i + 9] = torch.where(on[:, i:i + 1], numbers[:, i], 0.0)
        if moments is not None:
            m = torch.as_tensor(np.where(np.asarray(active)[..., None], moments, 0.0),
                                dtype=t.dtype)
            first = n + 9 * k
            if n_torsions(t):
                share = m[:, n_links:, 2].sum(-1, keepdim=True) / t.table_pairs
                out[:, first:first + n_torsions(t)] = share / (unit * t.torsion_radius)
            if n_link_torsions(t):
                about = (m[:, :n_links] * normals[:, :n_links]).sum(-1)
                mu = torch.as_tensor(t.link_torsion_mu, dtype=t.dtype)
                start = first + n_torsions(t)
                out[:, start:start + n_links] = about / (unit * mu)
        if self.balance:
            w = wrench_index(t)
            lever = float(t.object_half.max())
            out[:, w:w + 3] = f.sum(1) / unit
            out[:, w + 3:w + 6] = torch.linalg.cross(p - s.pos.unsqueeze(1), f,
                                                     dim=-1).sum(1) / (unit * lever)
        return out

    def optimise(self, raw: torch.Tensor, solver: str = "adam", iterations: int = 300,
                 learning_rate: float = 1e-2, damping: float = 0.1,
                 cg_iterations: int = 30, callback=None,
                 consistency=None, history: list | None = None,
                 seconds: float | None = None) -> torch.Tensor:
        """Minimise the residual over ``raw`` (a copy is optimised and returned): ``adam`` at
        ``learning_rate``, or ``gn``, the trainer's Levenberg-Marquardt with ``damping`` and
        ``cg_iterations``. ``callback(iteration, raw)`` after each step. ``consistency``: a
        function of the iteration (0-based) giving the consistency weight of that step (a
        continuation, e.g. :func:`geometric_ramp`); :attr:`consistency` is put back after.
        ``history`` (a list) receives ``(seconds since the start, loss)`` pairs as the losses
        become known, weighed as the step weighs them: adam's of the outputs before each step
        (the last step's result is not evaluated), gn's at the start and after each step (of
        the outputs it keeps). ``seconds``: stop once that much wall time is spent (then
        ``iterations`` is a cap); :attr:`iterations_done` says how many steps ran."""
        import time

        from trainers.contact_gn.solver import LevenbergMarquardt

        self._check(raw)
        if solver not in ("adam", "gn"):
            raise ValueError(f"solver must be adam or gn, got {solver!r}")
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations!r}")
        if consistency is not None and not callable(consistency):
            raise TypeError("consistency must be a function of the iteration or None")
        if seconds is not None and not seconds > 0:
            raise ValueError(f"seconds must be > 0 or None, got {seconds!r}")
        x = raw.detach().clone().requires_grad_(True)
        if solver == "gn":
            opt = LevenbergMarquardt([x], damping=damping, cg_iterations=cg_iterations)
        else:
            opt = torch.optim.Adam([x], lr=learning_rate)
        kept = self.consistency
        t0 = time.perf_counter()
        self.iterations_done = 0
        try:
            for it in range(int(iterations)):
                if seconds is not None and time.perf_counter() - t0 >= seconds:
                    break
                if consistency is not None:
                    self.consistency = float(consistency(it))
                if solver == "gn":
                    info = opt.step(lambda: self.residual(x))
                    if history is not None:
                        if it == 0:
                            history.append((0.0, info.loss))
                        history.append((time.perf_counter() - t0, info.new_loss))
                else:
                    opt.zero_grad()
                    r = self.residual(x)
                    loss = 0.5 * (r * r).sum()
                    if history is not None:  # the loss of the outputs so far, known now
                        history.append((time.perf_counter() - t0, float(loss.detach())))
                    loss.backward()
                    opt.step()
                self.iterations_done = it + 1
                if callback is not None:
                    callback(it + 1, x)
        finally:
            self.consistency = kept
        return x.detach()


def geometric_ramp(start: float, iterations: int, fraction: float):
    """The trainer's consistency schedule over ``iterations`` steps: from ``start`` up to 1
    geometrically over the first ``fraction`` of them, then 1 (a function of the iteration)."""
    if not 0 < start <= 1:
        raise ValueError(f"start must be in (0, 1], got {start!r}")
    if not 0 <= fraction <= 1:
        raise ValueError(f"fraction must be in [0, 1], got {fraction!r}")
    from trainers.contact_gn.trainer import consistency_weight

    def weight(it: int) -> float:
        return consistency_weight(start, it / iterations if iterations else 1.0, fraction)

    return weight
