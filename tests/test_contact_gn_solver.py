"""The matrix-free Gauss-Newton solver of the contact-proposal trainer
(:mod:`trainers.contact_gn.solver`)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from trainers.contact_gn.solver import (  # noqa: E402
    GaussNewtonProduct,
    LevenbergMarquardt,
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


def test_preconditioned_levenberg_marquardt_lowers_the_loss():
    net, x, y = _tiny(2)
    lm = LevenbergMarquardt(list(net.parameters()), damping=1.0, cg_iterations=20,
                            precondition=True)
    first = last = None
    for _ in range(15):
        info = lm.step(lambda: (net(x) - y).reshape(-1))
        first = info.loss if first is None else first
        last = info.new_loss
        assert info.new_loss <= info.loss
    assert last < 0.5 * first
