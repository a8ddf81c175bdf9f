"""The ``contact_gn`` trainer end to end at smoke scale: training lowers the residual loss, and
the saved policy loads and acts in the MuJoCo env through the harness."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import trainers  # noqa: E402
from trainers.api import CheckpointError  # noqa: E402

ENV = "dexenvs/CubeTwoFinger-v1"


@pytest.fixture(scope="module")
def trained():
    trainer = trainers.make("contact_gn", solver="adam", learning_rate=1e-3, pool=32, batch=8,
                            horizon=10, consistency_ramp=0.0, test_every=1.0,
                            continue_fraction=0.0)
    policy = trainer.fit(ENV, trainers.Budget(seconds=20), seed=0, progress=False)
    return trainer, policy


def test_smoke_training_lowers_the_held_out_loss(trained):
    trainer, _ = trained
    tests = [p["test_loss"] for p in trainer._curve if p.get("test_loss") is not None]
    assert len(trainer._curve) >= 5 and len(tests) >= 3
    assert tests[-1] < tests[0], tests
    # the logged value is the held-out loss at full consistency
    assert trainer.test_loss() == pytest.approx(tests[-1], rel=1e-9)


def test_gauss_newton_steps_lower_the_loss():
    trainer = trainers.make("contact_gn", solver="gn", pool=8, batch=4, horizon=4,
                            cg_iterations=4, hidden=(16,), consistency_ramp=0.0)
    trainer.fit(ENV, trainers.Budget(seconds=8), seed=1, progress=False)
    curve = trainer._curve
    assert curve and all(p["loss"] <= p["loss_before"] for p in curve)
    assert any(p["loss"] < p["loss_before"] for p in curve)  # at least one step accepted
    lm = trainer.opt
    assert lm.min_damping <= lm.damping <= lm.max_damping


def test_preconditioned_gauss_newton_trains_and_needs_gn():
    """``cg_precondition`` reaches the solver (its diagonal estimate is live after the steps)
    and lowers the loss; with Adam it is refused."""
    trainer = trainers.make("contact_gn", solver="gn", pool=8, batch=4, horizon=4,
                            cg_iterations=4, hidden=(16,), consistency_ramp=0.0,
                            cg_precondition=True, updates=3)
    trainer.fit(ENV, trainers.Budget(seconds=60), seed=1, progress=False)
    assert trainer.opt.precondition and trainer.opt._estimates == 3
    curve = trainer._curve
    assert all(p["loss"] <= p["loss_before"] for p in curve)
    assert any(p["loss"] < p["loss_before"] for p in curve)
    with pytest.raises(ValueError, match="cg_precondition .* needs solver='gn'"):
        trainers.make("contact_gn", solver="adam", cg_precondition=True)


def test_block_krylov_gauss_newton_trains_and_needs_gn():
    """``krylov_block`` reaches the solver (the logged subspace dimension is the block's, not
    a CG iteration count) and lowers the loss; with Adam, or with ``cg_precondition``, it is
    refused."""
    trainer = trainers.make("contact_gn", solver="gn", pool=8, batch=4, horizon=4,
                            hidden=(16,), consistency_ramp=0.0, krylov_block=6,
                            krylov_rounds=2, updates=3)
    trainer.fit(ENV, trainers.Budget(seconds=60), seed=1, progress=False)
    assert trainer.opt.krylov_block == 6 and trainer.opt.krylov_rounds == 2
    curve = trainer._curve
    assert len(curve) == 3
    assert all(p["loss"] <= p["loss_before"] for p in curve)
    assert any(p["loss"] < p["loss_before"] for p in curve)
    assert all(6 < p["cg_iterations"] <= 14 for p in curve)  # 2 rounds of 6 (+1), not CG's 10
    with pytest.raises(ValueError, match="krylov_block .* needs solver='gn'"):
        trainers.make("contact_gn", solver="adam", krylov_block=8)
    with pytest.raises(ValueError, match="one or the other"):
        trainers.make("contact_gn", solver="gn", krylov_block=8, cg_precondition=True)
    with pytest.raises(ValueError, match="krylov_rounds >= 1"):
        trainers.make("contact_gn", solver="gn", krylov_block=8, krylov_rounds=0)


def test_the_saved_policy_loads_and_runs_in_the_env(trained, tmp_path):
    from dexenvs.harness import evaluate

    _, policy = trained
    folder = policy.save(tmp_path / "p")
    loaded = trainers.load_policy(folder)
    result = evaluate(loaded, ENV, episodes=1, max_steps=5)
    assert len(result.episodes) == 1
    with pytest.raises(RuntimeError, match="bind"):
        trainers.load_policy(folder).act(np.zeros(101, np.float32))


def test_bad_config_and_budget_are_refused():
    with pytest.raises(ValueError, match="solver"):
        trainers.make("contact_gn", solver="lbfgs")
    with pytest.raises(ValueError, match="time budget"):
        trainers.make("contact_gn").fit(ENV, trainers.Budget(steps=10))
    with pytest.raises(ValueError, match="friction_model must be stick or coulomb"):
        trainers.make("contact_gn", friction_model="viscous")
    with pytest.raises(ValueError, match="unknown residual weight 'slipp'.*valid:.*slip"):
        trainers.make("contact_gn", weights={"slipp": 1.0})
    with pytest.raises(ValueError, match="weight 'slip' must be a finite number >= 0"):
        trainers.make("contact_gn", weights={"slip": -1.0})


def test_weight_overrides_apply_before_task_scale():
    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, friction_model="coulomb",
                            weights={"slip": 1000.0, "task_rot": 2.0}, task_scale=3.0)
    trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    assert trainer.weights.slip == 1000.0
    assert trainer.weights.task_rot == 6.0  # the override, then task_scale
    assert trainer.weights.gap_force == 100.0  # the others keep their defaults


def test_weights_of_another_shape_are_refused(trained, tmp_path):
    import gymnasium as gym

    _, policy = trained
    policy.save(tmp_path / "p")
    loaded = trainers.load_policy(tmp_path / "p")
    loaded.weights = {k: v[..., :-1] if v.ndim == 2 else v for k, v in loaded.weights.items()}
    env = gym.make(ENV)
    try:
        with pytest.raises(CheckpointError, match="do not fit"):
            loaded.bind(env.unwrapped)
    finally:
        env.close()


def test_in_hand_tasks_have_no_table_partner_and_the_palm_carries_the_cube():
    import gymnasium as gym

    import dexenvs  # noqa: F401  (registers the ids)
    from trainers.contact_gn.trainer import (
        LINKS,
        make_network,
        n_outputs,
        resting_bias,
        template_for,
    )

    env = gym.make("dexenvs/CubeFlipZ-v1")
    try:
        env.reset(seed=0)
        t = template_for(env.unwrapped, LINKS["CubeGrasp"], "float64")
    finally:
        env.close()
    assert t.table_z is None and t.n_pairs == len(LINKS["CubeGrasp"])
    net = make_network(4, n_outputs(t, "proposed"), (8,), torch.float64)
    resting_bias(net, t, 0.1)
    palm_force = net[-1].bias[t.n_joints + 9 * (t.n_pairs - 1) + 8].detach()
    weight = t.mass * 9.81
    assert float(palm_force) * 0.1 * 10 * weight == pytest.approx(weight, rel=1e-3)


def test_the_hinged_wheel_trains_and_its_policy_turns_in_the_env(tmp_path):
    """WheelTurn: the template models the wheel on its hinge (no table partner, no resting
    support), the goal is the wheel turned to the target angle, a few updates run and the saved
    policy acts in MuJoCo."""
    from dexenvs.harness import evaluate

    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=3,
                            hidden=(16,), consistency_ramp=0.0, test_rollouts=2, test_every=0.5)
    policy = trainer.fit("dexenvs/WheelTurn-v1", trainers.Budget(seconds=4), seed=0,
                         progress=False)
    t = trainer.template
    assert t.hinge and t.table_z is None and t.n_pairs == len(t.link_names)
    # the goal quaternion is the start orientation turned by (target - angle) about +z
    g = trainer._pool["gquat"][0]
    start = trainer._pool["oquat"][0]
    turn = 2 * np.arccos(min(1.0, abs(float(np.dot(g, start)))))
    angle = trainer._pool["qpos"][0][t.object_qpos]
    assert turn == pytest.approx(np.pi / 2 - angle, abs=1e-6)
    assert any(p.get("test_loss") is not None for p in trainer._curve)
    folder = policy.save(tmp_path / "wheel")
    result = evaluate(trainers.load_policy(folder), "dexenvs/WheelTurn-v1", episodes=1,
                      max_steps=3)
    assert len(result.episodes) == 1
    with pytest.raises(ValueError, match="penalty.*hinged"):
        trainers.make("contact_gn", contact_model="penalty").fit(
            "dexenvs/WheelTurn-v1", trainers.Budget(seconds=2), progress=False)


def test_an_env_without_a_modelled_object_is_refused():
    with pytest.raises(ValueError, match="free cube.*hinged wheel"):
        trainers.make("contact_gn").fit("dexenvs/Wipe-v2", trainers.Budget(seconds=2),
                                        progress=False)


def test_rollouts_continue_from_where_earlier_ones_ended():
    trainer = trainers.make("contact_gn", solver="adam", pool=16, batch=8, horizon=5,
                            hidden=(16,), test_rollouts=4, continue_fraction=0.5)
    trainer.fit(ENV, trainers.Budget(seconds=6), seed=0, progress=False)
    buf = trainer._continued
    assert buf is not None and 0 < len(buf["age"]) <= 16
    assert set(np.unique(buf["age"])) <= set(range(5, 101, 5))  # multiples of the horizon
    assert buf["age"].max() >= 10  # some batches started from remembered states
    assert all(bool(buf[f].isfinite().all()) for f in ("q", "pos", "quat", "vel", "omega"))
    (state, gpos, _), ages = trainer._batch_start()
    assert state.q.shape[0] == gpos.shape[0] == len(ages) == 8 and (ages > 0).sum() == 4
    off = trainers.make("contact_gn", solver="adam", pool=8, batch=4, horizon=3, hidden=(8,),
                        test_rollouts=2, continue_fraction=0.0)
    off.fit(ENV, trainers.Budget(seconds=3), seed=0, progress=False)
    assert off._continued is None
    with pytest.raises(ValueError, match="continue_fraction"):
        trainers.make("contact_gn", continue_fraction=1.0)


def test_the_whole_hand_must_stay_out_of_the_wheel():
    """For WheelTurn the overlap term also covers the hand's non-contact bodies (palm,
    proximal and middle phalanges, ...): with the wheel moved onto the palm it is positive,
    and without the collision bodies (``collisions="none"``) it is not."""
    import gymnasium as gym

    from trainers.contact_gn.residuals import Contacts, Weights, step_residuals
    from trainers.contact_gn.trainer import LINKS, object_pose, template_for

    env = gym.make("dexenvs/WheelTurn-v1")
    try:
        env.reset(seed=0)
        u = env.unwrapped
        overlap = {}
        for mode in ("auto", "none"):
            t = template_for(u, LINKS["WheelTurn"], "float64", collisions=mode)
            assert bool(t.collision_names) == (mode == "auto")
            assert "rh_palm" in t.collision_names or mode == "none"
            pose = object_pose(t, u)
            s = t.initial_state(u.data.qpos[None], u.data.qvel[None],
                                (pose[0][None], pose[1][None]))
            palm = u.data.xpos[u.model.body("rh_palm").id]
            s.pos = torch.as_tensor(palm[None], dtype=t.dtype)  # the wheel's hub in the palm
            k = t.n_pairs
            zero = torch.zeros(1, k, 3, dtype=t.dtype)
            contacts = Contacts(zero, zero.clone(), zero.clone())
            terms = step_residuals(t, s, s, torch.zeros(1, t.n_joints, dtype=t.dtype),
                                   contacts, None, None, Weights())
            overlap[mode] = float(terms["overlap"].abs().sum())
    finally:
        env.close()
    assert overlap["auto"] > overlap["none"] + 1.0, overlap
    with pytest.raises(ValueError, match="collisions"):
        template_for(u, LINKS["WheelTurn"], "float64", collisions="some")
    with pytest.raises(ValueError, match="collisions must be auto, all or none"):
        trainers.make("contact_gn", collisions="some")


def test_rollouts_start_along_the_expert_demonstrations(tmp_path, monkeypatch):
    """``demo_fraction`` replays the demonstrations at setup: every step of each training
    episode becomes a start state (its age the step index, the object where the dataset
    recorded it), and that share of each batch starts there."""
    pytest.importorskip("minari")
    from dexenvs import demos

    env = "dexenvs/CubeGrasp-v2"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    report = demos.generate(env, 3, seed=0)
    train = demos.load(env, split="train")
    assert report.episodes >= 2 and train and all(d.env_kwargs == {} for d in train)
    trainer = trainers.make("contact_gn", solver="adam", pool=8, batch=8, horizon=3,
                            hidden=(8,), test_rollouts=2, demo_fraction=0.25)
    trainer.fit(env, trainers.Budget(seconds=3), seed=0, progress=False)
    pool = trainer._demo_pool
    assert len(pool["age"]) == sum(len(d) + 1 for d in train)
    first = train[0]
    np.testing.assert_array_equal(pool["age"][:len(first) + 1], np.arange(len(first) + 1))
    a = trainer.template.object_qpos
    np.testing.assert_allclose(pool["qpos"][0, a:a + 3], first.object_pose[0, 0, :3],
                               atol=1e-12)
    assert np.abs(pool["qpos"][len(first), a:a + 3] - pool["qpos"][0, a:a + 3]).max() > 0.01
    (state, gpos, _), ages = trainer._batch_start()
    assert state.q.shape[0] == gpos.shape[0] == len(ages) == 8
    assert (ages[:6] == 0).all() and len(ages[6:]) == 2
    # the replay is checked against the recorded poses
    moved = first.object_pose.copy()
    moved[5, 0, 2] += 1e-4
    with monkeypatch.context() as patch:
        patch.setattr(demos, "load", lambda *a, **k: [dataclasses.replace(
            first, object_pose=moved)])
        with pytest.raises(ValueError, match="does not reproduce it.*step 5"):
            trainers.make("contact_gn", pool=4, batch=4, hidden=(8,), test_rollouts=2,
                          demo_fraction=0.5).fit(env, trainers.Budget(seconds=1), seed=0,
                                                 progress=False)
    # a dataset recorded with other env kwargs is refused, and so is a missing one
    with pytest.raises(ValueError, match="env kwargs"):
        trainers.make("contact_gn", pool=4, batch=4, hidden=(8,), test_rollouts=2,
                      demo_fraction=0.5).fit(env, trainers.Budget(seconds=1), seed=0,
                                             env_kwargs={"reward_type": "sparse"},
                                             progress=False)
    with pytest.raises(FileNotFoundError, match="dexenvs demos generate"):
        trainers.make("contact_gn", pool=4, batch=4, hidden=(8,), test_rollouts=2,
                      demo_fraction=0.5, demo_dataset="nope").fit(
            env, trainers.Budget(seconds=1), seed=0, progress=False)
    for bad in ({"demo_fraction": 1.0}, {"demo_fraction": -0.1},
                {"demo_fraction": 0.5, "continue_fraction": 0.5}):
        with pytest.raises(ValueError, match="demo_fraction"):
            trainers.make("contact_gn", **bad)
    # demo_min_step keeps the states from that step on, and refuses to keep none
    late = trainers.make("contact_gn", solver="adam", pool=4, batch=4, horizon=2, hidden=(8,),
                         test_rollouts=2, demo_fraction=0.5, demo_min_step=90)
    late.fit(env, trainers.Budget(seconds=1), seed=0, progress=False)
    ages = late._demo_pool["age"]
    assert ages.min() == 90 and len(ages) == sum(len(d) + 1 - 90 for d in train)
    np.testing.assert_array_equal(late._demo_pool["qpos"], pool["qpos"][pool["age"] >= 90])
    with pytest.raises(ValueError, match="demo_min_step=500 leaves no state"):
        trainers.make("contact_gn", pool=4, batch=4, hidden=(8,), test_rollouts=2,
                      demo_fraction=0.5, demo_min_step=500).fit(
            env, trainers.Budget(seconds=1), seed=0, progress=False)
    with pytest.raises(ValueError, match="demo_min_step must be >= 0"):
        trainers.make("contact_gn", demo_min_step=-1)
    with pytest.raises(TypeError, match="demo_min_step' must be int"):
        trainers.make("contact_gn", demo_min_step=1.5)


def test_a_policy_binds_to_an_env_mid_episode(trained):
    """The table partner comes from the model, not the current state: binding after the
    cube has left the table gives the network the policy was trained with."""
    import gymnasium as gym
    import mujoco

    _, policy = trained
    env = gym.make(ENV, action_mode="joint_pos")
    try:
        env.reset(seed=3)
        u = env.unwrapped
        b = u.model.body("cube").id
        a = u.model.jnt_qposadr[u.model.body_jntadr[b]]
        u.data.qpos[a + 2] += 0.05  # lifted off the table
        mujoco.mj_forward(u.model, u.data)
        policy.bind(u)
        assert policy.template.table_z is not None
        assert env.action_space.contains(policy.act(None))
    finally:
        env.close()


def test_a_budget_in_updates_makes_runs_repeatable(caplog):
    kw = dict(solver="adam", pool=8, batch=4, horizon=3, hidden=(8,), test_rollouts=2,
              consistency_start=0.01, consistency_ramp=0.5, updates=6, test_every_updates=2)

    def run(seed, seconds=60.0):
        trainer = trainers.make("contact_gn", **kw)
        policy = trainer.fit(ENV, trainers.Budget(seconds=seconds), seed=seed, progress=False)
        return trainer, policy

    a, pa = run(0)
    b, pb = run(0)
    _, pc = run(1)
    assert [p["updates"] for p in a._curve] == list(range(1, 7))  # exactly the steps asked
    for key, w in pa.weights.items():
        np.testing.assert_array_equal(w, pb.weights[key])  # bit for bit, whatever the clock
    assert any(not np.array_equal(w, pc.weights[key]) for key, w in pa.weights.items())
    # the consistency ramp follows the step count: 0.01 ** (1 - k / 3), then 1
    want = [0.01 ** (1 - k / 3) for k in range(3)] + [1.0] * 3
    assert [p["consistency"] for p in a._curve] == pytest.approx(want, rel=1e-12)
    assert [p["consistency"] for p in b._curve] == [p["consistency"] for p in a._curve]
    # held-out points at step 1 and every second step, the same in both runs
    tested = [p["updates"] for p in a._curve if "test_loss" in p]
    assert tested == [1, 2, 4, 6]
    assert ([p["test_loss"] for p in a._curve if "test_loss" in p]
            == [p["test_loss"] for p in b._curve if "test_loss" in p])
    # a time budget that runs out first stops the run short, and says so
    with caplog.at_level("WARNING", logger="trainers"):
        short = trainers.make("contact_gn", **{**kw, "updates": 10**6})
        short.fit(ENV, trainers.Budget(seconds=1), seed=0, progress=False)
    assert short._updates < 10**6
    assert "updates asked for" in caplog.text
    with pytest.raises(ValueError, match="updates must be >= 0"):
        trainers.make("contact_gn", updates=-1)


def test_keep_best_deploys_the_parameters_of_the_lowest_held_out_loss():
    """``keep_best``: the deployed weights are those at the held-out evaluation with the lowest
    loss (here update 2 of 5), marked in the curve; without it, the last ones. The held-out
    values are scripted so that the best is not the last; the weights are the run's own."""
    kw = dict(solver="adam", learning_rate=1e-2, pool=8, batch=4, horizon=3, hidden=(8,),
              test_rollouts=2, updates=5, test_every_updates=1)
    for keep in (True, False):
        trainer = trainers.make("contact_gn", keep_best=keep, **kw)
        losses = iter([5.0, 1.0, 3.0, 4.0, 6.0])
        trainer.test_loss = lambda terms=None, losses=losses: next(losses)
        seen: list = []  # the parameters after each update

        def snap(info, trainer=trainer, seen=seen):
            seen.append({k: v.detach().double().numpy().copy()
                         for k, v in trainer.net.state_dict().items()})

        policy = trainer.fit(ENV, trainers.Budget(seconds=60), seed=0, progress=False,
                             callback=snap)
        assert len(seen) == 5
        want = seen[1] if keep else seen[-1]
        for key, w in policy.weights.items():
            np.testing.assert_array_equal(w, want[key])
        assert any(not np.array_equal(seen[1][k], seen[-1][k]) for k in want)
        marked = [p["updates"] for p in policy.loss_curve if p.get("deployed")]
        assert marked == ([2] if keep else [])


def test_the_clock_ramp_starts_after_the_first_update(monkeypatch):
    """On the clock the consistency ramp starts after the first update, over the budget then
    left: a slow first update (compiling, here a 1.5 s sleep in a 3 s budget) does not use
    up the ramp. Over the whole budget the second update would be at 0.01 ** 0.5 = 0.1."""
    import time as clock

    trainer = trainers.make("contact_gn", solver="adam", pool=8, batch=4, horizon=2,
                            hidden=(8,), test_rollouts=2, consistency_start=0.01,
                            consistency_ramp=1.0, test_every=100.0)
    first = trainer._batch_start
    calls = []

    def slow(*a, **kw):
        calls.append(1)
        if len(calls) == 1:
            clock.sleep(1.5)
        return first(*a, **kw)

    monkeypatch.setattr(trainer, "_batch_start", slow)
    trainer.fit(ENV, trainers.Budget(seconds=3), seed=0, progress=False)
    c = [p["consistency"] for p in trainer._curve]
    assert len(c) >= 10 and c[0] == pytest.approx(0.01, rel=1e-12)
    assert c[1] < 0.03, c[:3]  # the ramp had just begun
    assert all(b >= a for a, b in zip(c, c[1:], strict=False))  # it only rises
    assert c[-1] > 0.3, c[-3:]  # and spans the budget left


def test_lr_decay_keeps_the_rate_through_the_ramp_then_lowers_it():
    """``lr_decay``: Adam steps at ``learning_rate`` while the consistency weight ramps, then
    along a cosine down to a hundredth of it at the last step; it needs a step budget."""
    trainer = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                            hidden=(8,), test_rollouts=2, updates=8, consistency_ramp=0.5,
                            learning_rate=1e-3, lr_decay=True)
    seen = []
    trainer.fit(ENV, trainers.Budget(seconds=60), seed=0, progress=False,
                callback=lambda info: seen.append(trainer.opt.param_groups[0]["lr"]))
    assert seen[:5] == [1e-3] * 5  # the full rate through the ramp (4 of the 8 steps) and one more
    assert all(b < a for a, b in zip(seen[4:-1], seen[5:], strict=True))  # then down
    assert seen[-1] == pytest.approx(1e-5)
    for bad in ({"updates": 0}, {"solver": "gn", "updates": 8}):
        with pytest.raises(ValueError, match="lr_decay .* needs updates=N and solver adam"):
            trainers.make("contact_gn", lr_decay=True, **bad)


def test_imagine_rolls_the_policy_out_in_its_template(trained, tmp_path):
    """``imagine`` starts where MuJoCo is (the object's centre of mass), predicts ``steps``
    template steps with the policy's own forces, and leaves the policy's state alone: the
    next ``act`` is the same as without it."""
    import gymnasium as gym

    _, policy = trained
    with pytest.raises(RuntimeError, match="bind"):
        trainers.load_policy(policy.save(tmp_path / "p")).imagine(3)
    env = gym.make(ENV)
    try:
        env.reset(seed=4)
        base = env.unwrapped
        policy.bind(base)
        policy.reset()
        for _ in range(3):
            env.step(policy.act(None))
        # the cube's free joint (its body origin is its centre of mass); xipos would lag the
        # last integration step
        adr = base.model.jnt_qposadr[base.model.body_jntadr[base.model.body("cube").id]]
        com = base.data.qpos[adr:adr + 3].copy()
        seen = policy.imagine(5)
        assert seen["pos"].shape == (6, 3) and seen["quat"].shape == (6, 4)
        assert seen["forces"].shape == (5, len(policy.template.link_names) + 1, 3)
        np.testing.assert_allclose(seen["pos"][0], com, atol=1e-9)
        assert np.all(np.isfinite(seen["pos"])) and np.any(seen["pos"][-1] != seen["pos"][0])
        np.testing.assert_allclose(np.linalg.norm(seen["quat"], axis=-1), 1.0, atol=1e-9)
        again = policy.imagine(5)  # deterministic, and nothing it did stuck
        np.testing.assert_array_equal(seen["pos"], again["pos"])
        a = policy.act(None)
        with pytest.raises(ValueError, match="steps must be an int >= 1"):
            policy.imagine(0)
    finally:
        env.close()
    env = gym.make(ENV)  # the same three steps, then act without imagining in between
    try:
        env.reset(seed=4)
        policy.bind(env.unwrapped)
        policy.reset()
        for _ in range(3):
            env.step(policy.act(None))
        np.testing.assert_array_equal(policy.act(None), a)
    finally:
        env.close()
