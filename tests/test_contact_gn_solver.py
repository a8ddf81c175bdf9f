"""The matrix-free Gauss-Newton solver of the contact-proposal trainer
(:mod:`trainers.contact_gn.solver`)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from trainers.contact_gn.solver import (  # noqa: E402
    GaussNewtonProduct,
    LevenbergMarquardt,
    block_krylov_solve,
    conjugate_gradient,
)


def _tiny(seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.Tanh(),
                              torch.nn.Linear(5, 4)).double()
    x = torch.randn(6, 3, dtype=torch.float64)
    y = torch.randn(6, 4, dtype=torch.float64)
    return net, x, y


def _explicit_jacobian(net, x, y):
    names = [n for n, _ in net.named_parameters()]
    params = [p.detach() for p in net.parameters()]
    sizes = [p.numel() for p in params]

    def residual(theta):
        parts = torch.split(theta, sizes)
        state = {n: t.reshape(p.shape) for n, t, p in zip(names, parts, params, strict=True)}
        return (torch.func.functional_call(net, state, (x,)) - y).reshape(-1)

    theta = torch.cat([p.reshape(-1) for p in params])
    return torch.autograd.functional.jacobian(residual, theta), residual(theta)


def test_matrix_free_product_equals_the_explicit_gauss_newton_matrix():
    net, x, y = _tiny()
    params = list(net.parameters())
    op = GaussNewtonProduct(lambda: (net(x) - y).reshape(-1), params, damping=0.3)
    J, r = _explicit_jacobian(net, x, y)
    for seed in range(3):
        torch.manual_seed(100 + seed)
        v = [torch.randn_like(p) for p in params]
        flat_v = torch.cat([t.reshape(-1) for t in v])
        got = torch.cat([t.reshape(-1) for t in op(v)])
        want = J.T @ (J @ flat_v) + 0.3 * flat_v
        assert torch.allclose(got, want, atol=1e-8, rtol=0), (got - want).abs().max()
        assert torch.allclose(op.jvp(v), J @ flat_v, atol=1e-10, rtol=0)
    grad = torch.cat([g.reshape(-1) for g in op.gradient])
    assert torch.allclose(grad, J.T @ r, atol=1e-10, rtol=0)


def test_conjugate_gradient_solves_an_spd_system():
    torch.manual_seed(1)
    m = torch.randn(20, 20, dtype=torch.float64)
    a = m @ m.T + 0.5 * torch.eye(20, dtype=torch.float64)
    b = torch.randn(20, dtype=torch.float64)
    out = conjugate_gradient(lambda v: [a @ v[0]], [b], max_iter=200, tol=1e-12)
    assert torch.allclose(out.x[0], torch.linalg.solve(a, b), atol=1e-8)
    assert out.iterations <= 200
    # a warm start at the solution needs no iteration
    again = conjugate_gradient(lambda v: [a @ v[0]], [b], x0=out.x, max_iter=5, tol=1e-6)
    assert again.iterations == 0


def test_levenberg_marquardt_lowers_the_loss_and_adapts_the_damping():
    net, x, y = _tiny(2)
    lm = LevenbergMarquardt(list(net.parameters()), damping=1.0, cg_iterations=20)
    first = last = None
    for _ in range(15):
        info = lm.step(lambda: (net(x) - y).reshape(-1))
        first = info.loss if first is None else first
        last = info.new_loss
        assert lm.min_damping <= info.damping <= lm.max_damping
        assert info.new_loss <= info.loss  # a rejected step leaves the parameters unchanged
    assert last < 0.5 * first


def test_a_rejected_step_restores_the_parameters():
    net, x, y = _tiny(3)
    lm = LevenbergMarquardt(list(net.parameters()), damping=1e-6, min_damping=1e-6,
                            cg_iterations=30, step_scale=50.0)  # a wild over-step
    before = [p.detach().clone() for p in net.parameters()]
    info = lm.step(lambda: (net(x) - y).reshape(-1))
    assert not info.accepted and info.new_loss == info.loss
    for p, q in zip(net.parameters(), before, strict=True):
        assert torch.equal(p.detach(), q)
    assert info.damping == 2e-6  # raised by the increase factor


def test_preconditioned_cg_solves_an_ill_conditioned_system_in_fewer_iterations():
    """A diagonal-dominant SPD system with a 1e6 spread of scales: Jacobi-preconditioned CG
    reaches the solution in far fewer iterations than plain CG; a bad preconditioner is
    refused."""
    torch.manual_seed(4)
    n = 40
    scales = torch.logspace(0, 6, n, dtype=torch.float64)
    m = torch.randn(n, n, dtype=torch.float64) * 0.01
    a = torch.diag(scales) + m @ m.T
    b = torch.randn(n, dtype=torch.float64)
    want = torch.linalg.solve(a, b)
    plain = conjugate_gradient(lambda v: [a @ v[0]], [b], max_iter=500, tol=1e-12)
    pre = conjugate_gradient(lambda v: [a @ v[0]], [b], max_iter=500, tol=1e-12,
                             inverse_diagonal=[1.0 / a.diagonal()])
    assert torch.allclose(pre.x[0], want, rtol=1e-6, atol=1e-12)
    assert pre.iterations < plain.iterations / 2, (pre.iterations, plain.iterations)
    with pytest.raises(ValueError, match="positive and finite"):
        conjugate_gradient(lambda v: [a @ v[0]], [b], inverse_diagonal=[-a.diagonal()])
    with pytest.raises(ValueError, match="shaped like"):
        conjugate_gradient(lambda v: [a @ v[0]], [b], inverse_diagonal=[a.diagonal()[:3]])


def test_hutchinson_diagonal_estimates_the_gauss_newton_diagonal():
    """The running estimate of diag(J^T J) over many sign vectors at fixed parameters comes
    within a few per cent of the explicit Jacobian's diagonal (its expectation is exact)."""
    net, x, y = _tiny(5)
    params = list(net.parameters())
    J, _ = _explicit_jacobian(net, x, y)
    want = (J * J).sum(0)
    lm = LevenbergMarquardt(params, precondition=True, precondition_decay=0.999, seed=3)
    op = GaussNewtonProduct(lambda: (net(x) - y).reshape(-1), params)
    for _ in range(3000):
        got = torch.cat([d.reshape(-1) for d in lm.diagonal_estimate(op)])
    assert float((got - want).abs().max() / want.max()) < 0.05
    with pytest.raises(ValueError, match="precondition_power"):
        LevenbergMarquardt(params, precondition=True, precondition_power=0.0)


def _fit(lm, net, x, y, steps=15):
    """``steps`` Levenberg-Marquardt steps on the tiny problem: each never raises the loss,
    and together they halve it. Returns the steps' infos."""
    infos = [lm.step(lambda: (net(x) - y).reshape(-1)) for _ in range(steps)]
    assert all(info.new_loss <= info.loss for info in infos)
    assert infos[-1].new_loss < 0.5 * infos[0].loss
    return infos


def test_preconditioned_levenberg_marquardt_lowers_the_loss():
    net, x, y = _tiny(2)
    _fit(LevenbergMarquardt(list(net.parameters()), damping=1.0, cg_iterations=20,
                            precondition=True), net, x, y)


def _model(J, r, damping, x):
    """The damped Gauss-Newton model ``g^T x + 0.5 x^T (J^T J + lambda I) x``."""
    g = J.T @ r
    return float(g @ x + 0.5 * (x @ (J.T @ (J @ x)) + damping * x @ x))


def test_batched_products_equal_the_explicit_jacobian():
    net, x, y = _tiny(3)
    params = list(net.parameters())
    op = GaussNewtonProduct(lambda: (net(x) - y).reshape(-1), params)
    J, _ = _explicit_jacobian(net, x, y)
    torch.manual_seed(7)
    v = [torch.randn((5,) + p.shape, dtype=p.dtype) for p in params]
    flat = torch.cat([t.reshape(5, -1) for t in v], dim=1)
    assert torch.allclose(op.jvp_block(v), flat @ J.T, atol=1e-10, rtol=0)
    w = torch.randn(5, J.shape[0], dtype=torch.float64)
    got = torch.cat([t.reshape(5, -1) for t in op.vjp_block(w)], dim=1)
    assert torch.allclose(got, w @ J, atol=1e-10, rtol=0)


def test_block_krylov_step_is_exact_on_the_whole_space_and_beats_cg_on_a_part():
    """With as many pieces as parameters the subspace is everything, and the step is the
    damped Gauss-Newton step itself; on a smaller subspace the step's model value is no worse
    than that of as many CG iterations as there are rounds (the subspace contains theirs)."""
    net, x, y = _tiny(4)
    params = list(net.parameters())
    damping = 0.2
    op = GaussNewtonProduct(lambda: (net(x) - y).reshape(-1), params, damping=damping)
    J, r = _explicit_jacobian(net, x, y)
    n = J.shape[1]
    neg_grad = [-g for g in op.gradient]
    want = torch.linalg.solve(J.T @ J + damping * torch.eye(n, dtype=torch.float64), -(J.T @ r))
    full = block_krylov_solve(op, neg_grad, block=n, rounds=1)
    got = torch.cat([t.reshape(-1) for t in full.x])
    assert full.dimension == n
    assert torch.allclose(got, want, atol=1e-8, rtol=0), (got - want).abs().max()
    assert full.curvature == pytest.approx(float((J @ got) @ (J @ got)), rel=1e-8)
    for rounds in (1, 2, 3):
        part = block_krylov_solve(op, neg_grad, block=4, rounds=rounds)
        cg = conjugate_gradient(op, neg_grad, max_iter=rounds, tol=0.0)
        xb = torch.cat([t.reshape(-1) for t in part.x])
        xc = torch.cat([t.reshape(-1) for t in cg.x])
        assert part.dimension <= 4 * rounds
        assert _model(J, r, damping, xb) <= _model(J, r, damping, xc) + 1e-12
        assert _model(J, r, damping, xb) < 0
    zero = block_krylov_solve(op, [torch.zeros_like(g) for g in neg_grad], block=4, rounds=2)
    assert zero.dimension == 0 and all(bool((t == 0).all()) for t in zero.x)
    with pytest.raises(ValueError, match="block and rounds"):
        block_krylov_solve(op, neg_grad, block=0, rounds=2)


def test_block_krylov_levenberg_marquardt_lowers_the_loss():
    net, x, y = _tiny(2)
    infos = _fit(LevenbergMarquardt(list(net.parameters()), damping=1.0, krylov_block=4,
                                    krylov_rounds=2), net, x, y)
    # the subspace: 2 blocks of 4 pieces, + the last step
    assert all(1 <= info.cg_iterations <= 10 for info in infos)
    with pytest.raises(ValueError, match="one or the other"):
        LevenbergMarquardt(list(net.parameters()), krylov_block=4, precondition=True)
