"""The ``imitate`` weight of the contact-proposal trainer: the expert's commands along the
demonstrations, and the residual that compares the network's first command with them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("minari")

import trainers  # noqa: E402

ENV = "dexenvs/CubeGrasp-v2"


@pytest.fixture(scope="module")
def demo_trainer(tmp_path_factory):
    from dexenvs import demos

    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))
    try:
        demos.generate(ENV, 3, seed=0)
        train = demos.load(ENV, split="train")
        trainer = trainers.make("contact_gn", solver="adam", pool=8, batch=8, horizon=2,
                                hidden=(8,), test_rollouts=2, demo_fraction=0.5,
                                servo_lag=True, weights={"imitate": 5.0})
        trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
        yield trainer, train
    finally:
        mp.undo()


def test_the_expert_rate_is_its_servo_targets_step_to_step(demo_trainer):
    """Each demonstration state carries the rate of the expert's servo targets to the next
    state (none at an episode's last), and its servos' lag behind those targets."""
    trainer, train = demo_trainer
    pool, t = trainer._demo_pool, trainer.template
    first = len(train[0]) + 1
    assert pool["rate"].shape == (len(pool["age"]), t.n_joints)
    np.testing.assert_allclose(pool["rate"][:first - 1],
                               np.diff(pool["ctrl"][:first], axis=0) / t.dt, atol=1e-12)
    ends = np.cumsum([len(d) + 1 for d in train]) - 1
    assert not pool["rate_valid"][ends].any() and pool["rate_valid"].sum() == len(pool["age"]) \
        - len(train)
    assert np.abs(pool["rate"]).max() > 0.1  # the expert moves
    lag = pool["ctrl"] - pool["qpos"][:, t.qpos_index.numpy()]
    np.testing.assert_allclose(pool["lag"], lag)
    assert np.abs(lag).max() > 0.01
    # the demonstration states start with that lag, the reset states with none
    state = trainer._initial(pool, np.arange(first))
    np.testing.assert_allclose(state.lag.numpy(), lag[:first])
    np.testing.assert_array_equal(trainer._initial(trainer._pool, np.arange(2)).lag.numpy(), 0)


def test_the_imitate_term_is_the_first_commands_error_on_the_demo_rows(demo_trainer):
    trainer, _ = demo_trainer
    start, _ = trainer._batch_start()
    rows, rate, valid = trainer._imitate
    assert rows.tolist() == [4, 5, 6, 7]  # the batch's demonstration half comes last
    terms, end = [], {}
    saved = trainer.config
    trainer.config = dataclasses.replace(saved, horizon=1)  # end: the first step's state
    try:
        trainer.residual_fn(None, 1.0, start=start, terms_out=terms, end_out=end,
                            imitate=trainer._imitate)()
    finally:
        trainer.config = saved
    command = end["state"].qdot[rows]
    expected = 5.0 * valid * (command - rate)
    torch.testing.assert_close(terms[0]["imitate"], expected.to(terms[0]["imitate"].dtype))
    assert float(terms[0]["imitate"].detach().abs().max()) > 0
    # only the first step has it, and only when the rows are given
    terms2 = []
    trainer.residual_fn(None, 1.0, start=start, terms_out=terms2, imitate=trainer._imitate)()
    assert "imitate" in terms2[0] and "imitate" not in terms2[1]
    trainer.residual_fn(None, 1.0, start=start, terms_out=terms2)()
    assert all("imitate" not in step for step in terms2)


def test_imitate_needs_demonstrations():
    with pytest.raises(ValueError, match="imitate.*demo_fraction"):
        trainers.make("contact_gn", weights={"imitate": 1.0})
    with pytest.raises(ValueError, match="imitate.*demo_fraction"):
        trainers.make("contact_gn", demo_fraction=0.5, contact_model="penalty",
                      weights={"imitate": 1.0})
