"""``compile=true`` of the contact-proposal trainer: the compiled rollout computes the same
residual, gradient and Gauss-Newton products as the eager one (to round-off), and the
template's one-product ``full_qpos`` places each commanded and coupled joint where the model
has it.

Compiling costs tens of seconds to minutes on a cold inductor cache; the products test runs
by default (the feature is correctness-critical: forward mode through compiled code is where
a wrong tangent hid once); the same check with demonstration starts and the imitate term,
and a compiled training run, are marked slow."""

from __future__ import annotations

import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import trainers  # noqa: E402
from trainers.contact_gn.solver import GaussNewtonProduct  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"


def _ready(**overrides):
    """A trainer set up on ``ENV`` without training: its pool drawn, template built."""
    trainer = trainers.make("contact_gn", solver="gn", pool=8, batch=4, horizon=3,
                            hidden=(16,), consistency_ramp=0.0, **overrides)
    trainer.env_id = ENV
    trainer._budget_seconds = 100.0
    trainer._t0 = time.perf_counter()
    trainer._setup(ENV, 0)
    return trainer


def _products(trainer, start, compiled: bool) -> GaussNewtonProduct:
    # the same trainer, network and start states, with the compiled or the eager rollout
    object.__setattr__(trainer.config, "compile", compiled)
    try:
        residual = trainer.residual_fn(None, 0.5, start=start, imitate=trainer._imitate)
    finally:
        object.__setattr__(trainer.config, "compile", True)
    return GaussNewtonProduct(residual, list(trainer.net.parameters()))


def _gap(a, b) -> float:
    return max(float((x - y).abs().max()) for x, y in zip(a, b, strict=True))


def test_compiled_rollout_matches_the_eager_one():
    _check_products(_ready(compile=True))


@pytest.mark.slow
def test_compiled_rollout_matches_the_eager_one_with_the_imitate_term(tmp_path, monkeypatch):
    """With demonstration starts and the ``imitate`` term, which the compiled rollout adds
    outside the compiled step (and its forward-mode product too). Slow: the three expert
    demonstrations alone take about 90 s."""
    from dexenvs import demos

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    demos.generate(ENV, 3, seed=0)
    trainer = _ready(compile=True, demo_fraction=0.5, weights={"imitate": 5.0})
    _check_products(trainer, imitate=True)


def _check_products(trainer, imitate: bool = False) -> None:
    start, _ = trainer._batch_start()
    if imitate:
        assert trainer._imitate is not None and bool(trainer._imitate[2].any())
    compiled = _products(trainer, start, compiled=True)
    eager = _products(trainer, start, compiled=False)
    assert compiled.r.shape == eager.r.shape and float(eager.r.abs().max()) > 1e-3
    assert torch.allclose(compiled.r, eager.r, atol=1e-12, rtol=0)
    # a no-grad call (the solver's trial step) runs the same graph and hands back no graph
    object.__setattr__(trainer.config, "compile", True)
    with torch.no_grad():
        again = trainer.residual_fn(None, 0.5, start=start, imitate=trainer._imitate)()
    assert not again.requires_grad and torch.equal(again, compiled.r.detach())
    scale = max(float(g.abs().max()) for g in eager.gradient)
    assert _gap(compiled.gradient, eager.gradient) < 1e-9 * scale
    gen = torch.Generator().manual_seed(0)
    # several backward products through one compiled graph (retain_graph), as CG takes them
    for _ in range(3):
        w = torch.randn(eager.r.shape, generator=gen, dtype=eager.r.dtype)
        want = eager.vjp(w)
        assert _gap(compiled.vjp(w), want) < 1e-9 * max(float(g.abs().max()) for g in want)
    # forward mode through the compiled step, and the Gauss-Newton product built on it
    v = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in trainer.net.parameters()]
    jv = eager.jvp(v)
    assert float(jv.abs().max()) > 1e-6
    assert torch.allclose(compiled.jvp(v), jv, atol=1e-10 * float(jv.abs().max()), rtol=0)
    want = eager(v)
    assert _gap(compiled(v), want) < 1e-9 * max(float(g.abs().max()) for g in want)


def test_full_qpos_places_commanded_and_coupled_joints():
    """The one-product ``full_qpos`` equals writing each commanded joint into its qpos
    address and each coupled joint as ratio x its driver, over ``qpos0``."""
    trainer = _ready()
    t = trainer.template
    gen = torch.Generator().manual_seed(3)
    q = torch.randn(5, len(t.qpos_index), generator=gen, dtype=t.dtype)
    want = t.qpos0.expand(5, -1).clone()
    want[:, t.qpos_index] = q
    assert len(t.coupled_index)  # the two-finger hand has a coupled distal joint
    want[:, t.coupled_index] = q[:, t.coupled_driver] * t.coupled_ratio
    assert torch.allclose(t.full_qpos(q), want, atol=1e-15, rtol=0)


def test_compile_needs_the_proposed_contact_model():
    with pytest.raises(ValueError, match="compile compiles the proposed-contact step"):
        trainers.make("contact_gn", compile=True, contact_model="penalty")


@pytest.mark.slow
def test_compiled_gauss_newton_training_lowers_the_loss():
    trainer = trainers.make("contact_gn", solver="gn", pool=8, batch=4, horizon=3,
                            cg_iterations=4, hidden=(16,), consistency_ramp=0.0, compile=True,
                            updates=3)
    trainer.fit(ENV, trainers.Budget(seconds=900), seed=1, progress=False)
    curve = trainer._curve
    assert len(curve) == 3 and all(np.isfinite(p["loss"]) for p in curve)
    assert all(p["loss"] <= p["loss_before"] for p in curve)
    assert any(p["loss"] < p["loss_before"] for p in curve)
