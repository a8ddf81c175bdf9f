"""Matrix-free Gauss-Newton / Levenberg-Marquardt for a stacked residual vector ``r(theta)``.

The loss is ``L(theta) = 0.5 * |r(theta)|^2`` with ``theta`` the parameters of a torch module
(a list of tensors). A Gauss-Newton step solves

    (J^T J + lambda I) delta = -J^T r

by conjugate gradient without ever forming ``J``: each product ``(J^T J + lambda I) v`` is one
forward-mode-equivalent product ``J v`` and one reverse-mode product ``J^T (J v)``. ``J v``
comes from double backward (``g(u) = J^T u`` is built once per step with ``create_graph``; it is
linear in ``u``, so ``d(g . v)/du = J v``), which on CPU was 10-50x faster than
``torch.func.jvp`` for rollouts of many small operations (FACTS.md). The damping ``lambda`` is
adapted by the ratio of the actual to the predicted loss reduction (Levenberg-Marquardt), kept
within ``[min_damping, max_damping]`` (an unclamped halving rule drove it to 1e-67 on a toy).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

Tensors = list[torch.Tensor]


def _dot(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor]) -> torch.Tensor:
    return sum((x * y).sum() for x, y in zip(a, b, strict=True))


def _axpy(alpha, x: Sequence[torch.Tensor], y: Sequence[torch.Tensor]) -> Tensors:
    return [alpha * xi + yi for xi, yi in zip(x, y, strict=True)]


class GaussNewtonProduct:
    """``v -> (J^T J + damping * I) v`` at the current parameters, matrix-free.

    Built from one evaluation of the residual (``r = residual()``, a 1-D tensor depending on
    ``params``); ``gradient`` is ``J^T r``. Each call of the object costs one double-backward
    product and one backward product through the residual's graph. A residual closure with a
    ``jvp`` attribute (``v -> J v`` by forward mode, e.g. through compiled code, which double
    backward cannot go through) has ``J v`` from it instead."""

    def __init__(self, residual: Callable[[], torch.Tensor], params: Sequence[torch.Tensor],
                 damping: float = 0.0) -> None:
        self.params = list(params)
        r = residual()
        if r.ndim != 1:
            raise ValueError(f"the residual must be a 1-D tensor, got shape {tuple(r.shape)}")
        self.r = r
        self.damping = float(damping)
        self._forward = getattr(residual, "jvp", None)
        if self._forward is not None:
            grad = torch.autograd.grad(r, self.params, grad_outputs=r.detach(),
                                       retain_graph=True, allow_unused=True)
            self.gradient = [torch.zeros_like(p) if g is None else g
                             for g, p in zip(grad, self.params, strict=True)]
            return
        # g(u) = J^T u, differentiable w.r.t. u (it is linear in u)
        self._u = torch.zeros_like(r, requires_grad=True)
        self._g = torch.autograd.grad(r, self.params, grad_outputs=self._u, create_graph=True,
                                      allow_unused=True)
        self._g = [torch.zeros_like(p) if g is None else g
                   for g, p in zip(self._g, self.params, strict=True)]
        grad = torch.autograd.grad(r, self.params, grad_outputs=r.detach(), retain_graph=True,
                                   allow_unused=True)
        self.gradient = [torch.zeros_like(p) if g is None else g
                         for g, p in zip(grad, self.params, strict=True)]

    def jvp(self, v: Sequence[torch.Tensor]) -> torch.Tensor:
        """``J v`` (one double-backward product, or the residual's forward-mode one)."""
        if self._forward is not None:
            return self._forward(v)
        live = [(g, vi) for g, vi in zip(self._g, v, strict=True) if g.requires_grad]
        if not live:
            return torch.zeros_like(self.r)
        (jv,) = torch.autograd.grad([g for g, _ in live], [self._u],
                                    grad_outputs=[vi for _, vi in live], retain_graph=True)
        return jv

    def vjp(self, w: torch.Tensor) -> Tensors:
        """``J^T w`` (one backward product)."""
        out = torch.autograd.grad(self.r, self.params, grad_outputs=w, retain_graph=True,
                                  allow_unused=True)
        return [torch.zeros_like(p) if g is None else g
                for g, p in zip(out, self.params, strict=True)]

    def jvp_block(self, v: Sequence[torch.Tensor]) -> torch.Tensor:
        """``J V`` for ``K`` directions at once: ``v`` holds one tensor ``(K, *p.shape)`` per
        parameter; returns ``(K, len(r))``. One batched double-backward pass (vmap over the
        graph), which on CPU costs far less than ``K`` single products: the time of a
        rollout of many small operations is per-operation overhead, paid once here."""
        k = v[0].shape[0]
        if self._forward is not None:  # one forward-mode product per direction
            return torch.stack([self._forward([vi[j] for vi in v]) for j in range(k)])
        live = [(g, vi) for g, vi in zip(self._g, v, strict=True) if g.requires_grad]
        if not live:
            return self.r.new_zeros((k, self.r.numel()))
        (jv,) = torch.autograd.grad([g for g, _ in live], [self._u],
                                    grad_outputs=[vi for _, vi in live], retain_graph=True,
                                    is_grads_batched=True)
        return jv

    def vjp_block(self, w: torch.Tensor) -> Tensors:
        """``J^T W`` for ``K`` residual-space vectors ``w`` (``(K, len(r))``) at once: one
        tensor ``(K, *p.shape)`` per parameter."""
        if self._forward is not None:  # compiled backward: one product per vector
            rows = [self.vjp(wj) for wj in w]
            return [torch.stack([row[i] for row in rows]) for i in range(len(self.params))]
        out = torch.autograd.grad(self.r, self.params, grad_outputs=w, retain_graph=True,
                                  allow_unused=True, is_grads_batched=True)
        k = w.shape[0]
        return [p.new_zeros((k,) + p.shape) if g is None else g
                for g, p in zip(out, self.params, strict=True)]

    def __call__(self, v: Sequence[torch.Tensor]) -> Tensors:
        jtjv = self.vjp(self.jvp(v))
        if self.damping:
            jtjv = _axpy(self.damping, v, jtjv)
        return [x.detach() for x in jtjv]


@dataclass
class CGResult:
    x: Tensors
    iterations: int
    residual_norm: float


def conjugate_gradient(matvec: Callable[[Tensors], Tensors], b: Sequence[torch.Tensor],
                       x0: Sequence[torch.Tensor] | None = None, max_iter: int = 20,
                       tol: float = 1e-10,
                       inverse_diagonal: Sequence[torch.Tensor] | None = None) -> CGResult:
    """Solve ``A x = b`` for a symmetric positive (semi)definite ``A`` given as ``matvec``.

    Stops after ``max_iter`` iterations or when ``|r| <= tol * |b|``; a direction of
    non-positive curvature ends the iteration (the iterate so far is returned).
    ``inverse_diagonal``: a positive elementwise preconditioner ``M^-1`` (tensors shaped like
    ``b``), for preconditioned CG; ``None`` is plain CG."""
    b = [bi.detach() for bi in b]
    if inverse_diagonal is not None:
        inverse_diagonal = [m.detach() for m in inverse_diagonal]
        if len(inverse_diagonal) != len(b) or any(
                m.shape != bi.shape for m, bi in zip(inverse_diagonal, b, strict=True)):
            raise ValueError("inverse_diagonal must hold one tensor shaped like each of b's")
        if any(bool((m <= 0).any()) or not bool(torch.isfinite(m).all())
               for m in inverse_diagonal):
            raise ValueError("inverse_diagonal must be positive and finite")

    def precondition(v: Tensors) -> Tensors:
        if inverse_diagonal is None:
            return list(v)
        return [m * vi for m, vi in zip(inverse_diagonal, v, strict=True)]

    x = [torch.zeros_like(bi) for bi in b] if x0 is None else [xi.detach().clone() for xi in x0]
    r = list(b) if x0 is None else _axpy(-1.0, matvec(x), b)
    z = precondition(r)
    p = list(z)
    rz = _dot(r, z)
    bnorm = float(torch.sqrt(_dot(b, b)))
    it = 0
    while it < max_iter and float(torch.sqrt(_dot(r, r))) > tol * max(bnorm, 1e-300):
        ap = matvec(p)
        curvature = _dot(p, ap)
        if float(curvature) <= 0:
            break
        alpha = rz / curvature
        x = _axpy(alpha, p, x)
        r = _axpy(-alpha, ap, r)
        z = precondition(r)
        rz_new = _dot(r, z)
        p = _axpy(rz_new / rz, p, z)
        rz = rz_new
        it += 1
    return CGResult(x=x, iterations=it, residual_norm=float(torch.sqrt(_dot(r, r))))


def _flat(ts: Sequence[torch.Tensor], batched: bool = False) -> torch.Tensor:
    """Concatenate tensors into one vector (``batched``: keep the leading block dimension)."""
    if batched:
        return torch.cat([t.reshape(t.shape[0], -1) for t in ts], dim=1)
    return torch.cat([t.reshape(-1) for t in ts])


def _unflat(flat: torch.Tensor, like: Sequence[torch.Tensor]) -> Tensors:
    """Split ``flat`` (``(n,)`` or ``(K, n)``) into tensors shaped like ``like``."""
    out, i = [], 0
    for p in like:
        n = p.numel()
        piece = flat[..., i:i + n]
        out.append(piece.reshape(flat.shape[:-1] + p.shape))
        i += n
    return out


@dataclass
class KrylovResult:
    x: Tensors
    dimension: int
    """The dimension of the subspace the step was taken in."""
    curvature: float
    """``x^T J^T J x`` (undamped), from the projected system: no further product needed."""


def block_krylov_solve(op: GaussNewtonProduct, b: Sequence[torch.Tensor], block: int,
                       rounds: int, x0: Sequence[torch.Tensor] | None = None,
                       rtol: float = 1e-7) -> KrylovResult:
    """Minimise the damped Gauss-Newton model ``-b^T x + 0.5 x^T (J^T J + lambda I) x`` over an
    *enlarged* block Krylov subspace, ``K = block`` directions at a time.

    The right-hand side ``b`` is split into ``K`` pieces over contiguous runs of the flattened
    parameters (as enlarged Krylov methods split it over subdomains; Grigori, Moufawad and
    Nataf, SIAM J. Matrix Anal. Appl. 2016), plus ``x0`` (the previous step) as one more
    direction when given. Each round applies ``A = J^T J + lambda I`` to the whole block with
    one batched double-backward and one batched backward pass (:meth:`GaussNewtonProduct.
    jvp_block`), orthonormalises the result against the basis so far, and the step is the
    exact minimiser of the model over the ``rounds`` blocks (a Galerkin projection, solved by
    an eigendecomposition of the small projected matrix). The subspace contains the ordinary
    Krylov space of ``b`` of dimension ``rounds`` (the pieces sum to ``b``), so the step is at
    least as good as that many CG iterations from zero, in exact arithmetic. Directions that
    are (numerically) in the span already are dropped (``rtol``)."""
    if block < 1 or rounds < 1:
        raise ValueError(f"block and rounds must be >= 1, got {block}, {rounds}")
    params = op.params
    dtype = torch.float64
    bf = _flat([bi.detach() for bi in b]).to(dtype)
    n = bf.numel()
    k = min(block, n)
    edges = torch.linspace(0, n, k + 1).round().long().tolist()
    start = bf.new_zeros((n, k))
    for j in range(k):
        start[edges[j]:edges[j + 1], j] = bf[edges[j]:edges[j + 1]]
    if x0 is not None:
        start = torch.cat([start, _flat([xi.detach() for xi in x0]).to(dtype)[:, None]], dim=1)
    basis: list[torch.Tensor] = []   # orthonormal blocks Q_i, (n, k_i)
    images: list[torch.Tensor] = []  # A Q_i
    current = start
    for _ in range(rounds):
        # a direction counts as new if what is left of it after projecting out the basis so
        # far is more than rtol of the block's largest column
        reference = float(torch.linalg.vector_norm(current, dim=0).max())
        for _ in range(2):  # project out the basis so far (twice: re-orthogonalisation)
            for q in basis:
                current = current - q @ (q.T @ current)
        u, s, _ = torch.linalg.svd(current, full_matrices=False)
        keep = s > rtol * reference
        if not bool(keep.any()):
            break
        q = u[:, keep]
        v = _unflat(q.T.to(params[0].dtype), params)
        jq = op.jvp_block(v)
        aq = _flat(op.vjp_block(jq), batched=True).T.to(dtype)
        if op.damping:
            aq = aq + op.damping * q
        basis.append(q)
        images.append(aq)
        current = aq
    like = [p.detach() for p in params]
    if not basis:  # b = 0 (and no previous step): the model's minimiser is 0
        return KrylovResult(x=[torch.zeros_like(p) for p in like], dimension=0, curvature=0.0)
    q_all = torch.cat(basis, dim=1)
    aq_all = torch.cat(images, dim=1)
    h = q_all.T @ aq_all
    h = 0.5 * (h + h.T)
    evals, evecs = torch.linalg.eigh(h)
    floor = max(op.damping, 1e-12 * float(evals.abs().max()))
    evals = evals.clamp(min=floor)  # A is at least lambda I; round-off must not flip a sign
    rhs = q_all.T @ bf
    a = evecs @ ((evecs.T @ rhs) / evals)
    x = q_all @ a
    curvature = float(a @ (h @ a)) - op.damping * float(a @ a)
    return KrylovResult(x=[xi.to(p.dtype) for xi, p in zip(_unflat(x, like), like, strict=True)],
                        dimension=int(q_all.shape[1]), curvature=max(curvature, 0.0))


@dataclass
class StepInfo:
    loss: float
    new_loss: float
    predicted: float
    ratio: float
    accepted: bool
    damping: float
    cg_iterations: int
    """CG iterations taken, or with ``krylov_block`` the dimension of the step's subspace."""


class LevenbergMarquardt:
    """Levenberg-Marquardt on ``0.5 |r(theta)|^2`` with matrix-free CG inner solves.

    ``step(residual)`` evaluates ``residual()`` (which must read the current parameter values),
    solves for the step with ``cg_iterations`` CG iterations (warm-started from the previous
    step when ``warm_start``), tries it, and keeps it if the loss fell; the damping then moves
    by the actual/predicted reduction ratio: divided by ``decrease`` when the ratio is above
    0.75, multiplied by ``increase`` when it is below 0.25 (or the step was rejected).

    ``precondition=True``: preconditioned CG with the diagonal ``M = (diag(J^T J) + lambda)^p``
    (``p`` = ``precondition_power``, 0.75 as in Martens' Hessian-free optimisation). The
    diagonal is estimated without forming ``J``: for a random sign vector ``z``,
    ``E[(J^T z)^2] = diag(J^T J)`` (Hutchinson's estimator), one backward product per step,
    averaged over the steps with decay ``precondition_decay`` (bias-corrected, as Adam's
    moments are). The signs come from the optimiser's own generator (``seed``), so the global
    torch random stream is untouched.

    ``krylov_block=K`` (> 0): instead of CG, take the step that minimises the damped model
    over an enlarged block Krylov subspace of ``krylov_rounds`` blocks of ``K`` directions
    (:func:`block_krylov_solve`), each round one batched product pair; ``cg_iterations`` is
    then unused. Not combined with ``precondition``."""

    def __init__(self, params: Sequence[torch.Tensor], damping: float = 0.1,
                 cg_iterations: int = 10, warm_start: bool = True, step_scale: float = 1.0,
                 min_damping: float = 1e-6, max_damping: float = 1e6, decrease: float = 3.0,
                 increase: float = 2.0, precondition: bool = False,
                 precondition_power: float = 0.75, precondition_decay: float = 0.95,
                 seed: int = 0, krylov_block: int = 0, krylov_rounds: int = 2) -> None:
        if not damping > 0 or not 0 < min_damping <= damping <= max_damping:
            raise ValueError(f"need 0 < min_damping <= damping <= max_damping, got "
                             f"{min_damping}, {damping}, {max_damping}")
        if cg_iterations < 1 or not step_scale > 0:
            raise ValueError("cg_iterations must be >= 1 and step_scale > 0")
        self.params = list(params)
        self.damping = float(damping)
        self.cg_iterations = int(cg_iterations)
        self.warm_start = warm_start
        self.step_scale = float(step_scale)
        self.min_damping, self.max_damping = float(min_damping), float(max_damping)
        self.decrease, self.increase = float(decrease), float(increase)
        if not 0 < precondition_power <= 1 or not 0 <= precondition_decay < 1:
            raise ValueError(f"need 0 < precondition_power <= 1 and 0 <= precondition_decay < 1, "
                             f"got {precondition_power}, {precondition_decay}")
        if krylov_block < 0 or krylov_rounds < 1:
            raise ValueError(f"need krylov_block >= 0 (0: CG) and krylov_rounds >= 1, got "
                             f"{krylov_block}, {krylov_rounds}")
        if krylov_block and precondition:
            raise ValueError("krylov_block replaces the CG solve that precondition "
                             "preconditions: use one or the other")
        self.krylov_block, self.krylov_rounds = int(krylov_block), int(krylov_rounds)
        self.precondition = bool(precondition)
        self.precondition_power = float(precondition_power)
        self.precondition_decay = float(precondition_decay)
        self._generator = torch.Generator().manual_seed(int(seed))
        self._diagonal: Tensors | None = None  # running estimate of diag(J^T J)
        self._estimates = 0
        self._previous: Tensors | None = None

    def diagonal_estimate(self, op: GaussNewtonProduct) -> Tensors:
        """Update and return the running, bias-corrected estimate of ``diag(J^T J)``: one
        Hutchinson sample ``(J^T z)^2``, ``z`` random signs, folded in with decay
        ``precondition_decay``."""
        z = torch.randint(0, 2, op.r.shape, generator=self._generator).to(op.r.dtype) * 2 - 1
        sample = [g.detach() ** 2 for g in op.vjp(z)]
        beta = self.precondition_decay
        if self._diagonal is None:
            self._diagonal = [torch.zeros_like(s) for s in sample]
        self._diagonal = [beta * d + (1 - beta) * s
                          for d, s in zip(self._diagonal, sample, strict=True)]
        self._estimates += 1
        correction = 1 - beta ** self._estimates
        return [d / correction for d in self._diagonal]

    def step(self, residual: Callable[[], torch.Tensor]) -> StepInfo:
        op = GaussNewtonProduct(residual, self.params, self.damping)
        loss = 0.5 * float((op.r.detach() ** 2).sum())
        neg_grad = [-g.detach() for g in op.gradient]
        x0 = self._previous if (self.warm_start and self._previous is not None) else None
        inverse = None
        if self.precondition:
            inverse = [(d + self.damping) ** -self.precondition_power
                       for d in self.diagonal_estimate(op)]
        if self.krylov_block:
            kr = block_krylov_solve(op, neg_grad, self.krylov_block, self.krylov_rounds, x0=x0)
            delta = [self.step_scale * d for d in kr.x]
            iterations = kr.dimension
            # predicted reduction of the quadratic model (undamped J^T J), from the projection
            predicted = -(float(_dot(op.gradient, delta))
                          + 0.5 * self.step_scale ** 2 * kr.curvature)
        else:
            cg = conjugate_gradient(op, neg_grad, x0=x0, max_iter=self.cg_iterations,
                                    inverse_diagonal=inverse)
            delta = [self.step_scale * d for d in cg.x]
            iterations = cg.iterations
            # predicted reduction of the quadratic model (undamped J^T J)
            jd = op.jvp(delta).detach()
            predicted = -(float(_dot(op.gradient, delta)) + 0.5 * float((jd ** 2).sum()))
        del op
        with torch.no_grad():
            saved = [p.detach().clone() for p in self.params]
            for p, d in zip(self.params, delta, strict=True):
                p.add_(d)
            new_loss = 0.5 * float((residual().detach() ** 2).sum())
        accepted = new_loss < loss
        ratio = (loss - new_loss) / predicted if predicted > 0 else -1.0
        if not accepted:
            with torch.no_grad():  # exactly the old values (p + d - d may differ in the ulp)
                for p, q in zip(self.params, saved, strict=True):
                    p.copy_(q)
            self._previous = None
        else:
            self._previous = [d / self.step_scale for d in delta]
        if accepted and ratio > 0.75:
            self.damping /= self.decrease
        elif not accepted or ratio < 0.25:
            self.damping *= self.increase
        self.damping = min(max(self.damping, self.min_damping), self.max_damping)
        return StepInfo(loss=loss, new_loss=new_loss if accepted else loss,
                        predicted=predicted, ratio=ratio, accepted=accepted,
                        damping=self.damping, cg_iterations=iterations)
