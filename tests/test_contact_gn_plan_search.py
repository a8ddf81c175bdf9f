"""The open-loop problem of a full trainer config (``OpenLoop.for_config``), its consistency
continuation, and ``leaderboards.plan_search``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from trainers.contact_gn.openloop import OpenLoop, geometric_ramp

ENV = "dexenvs/CubeTwoFinger-v1"
#: the faithful CubeTwoFinger template of trainers/contact_gn/STUDY.md, shortened
FAITHFUL = dict(horizon=3, force_model="cone", passive_table=True, task_scale=30.0,
                robot_state="commanded", link_torsion=True, servo_lag=True, gap_gate=0.02,
                gap_gate_ramp=True, collisions="all", dense_overlap=True, table_torsion=True,
                passive_face=True, passive_face_ramp=True, friction_model="coulomb",
                pusher_limit=True, weights={"gap_force": 3000, "slip": 3000, "reach": 300})


@pytest.fixture(scope="module")
def faithful():
    from leaderboards.plan_search import prepared_trainer

    return prepared_trainer(ENV, {**FAITHFUL, "hidden": (16,), "batch": 3})


def test_for_config_reproduces_the_trainers_residual(faithful):
    """Fed the network's own outputs along the trainer's rollout, the open-loop problem of the
    trainer's config gives the trainer's residual, bit for bit, at a consistency weight where
    every ramp (gap gate, passive face) is part-way."""
    tr = faithful
    t = tr.template
    rec = tr._records()
    env = tr.make_env()
    try:
        for s in (11, 12, 13):
            env.reset(seed=s)
            tr._snapshot(env.unwrapped, rec)
    finally:
        env.close()
    pool = tr._pool_arrays(rec)
    idx = np.arange(3)
    outs = []
    hook = tr.net.register_forward_hook(lambda _m, _i, o: outs.append(o.detach().clone()))
    try:
        c = 0.05
        want = tr.residual_fn(idx, c, pool=pool)().detach()
    finally:
        hook.remove()
    assert len(outs) == tr.config.horizon
    start = tr._initial(pool, idx)
    gpos = torch.as_tensor(pool["gpos"], dtype=t.dtype)
    gquat = torch.as_tensor(pool["gquat"], dtype=t.dtype)
    problem = OpenLoop.for_config(t, tr.config, start, gpos, gquat)
    assert problem.pusher and problem.passive_table and problem.gap_gate_ramp
    raw = torch.stack(outs, 1)
    problem.consistency = c
    got = problem.residual(raw).detach()
    assert got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # at full consistency the same outputs weigh differently (the ramps matter)
    problem.consistency = 1.0
    assert not torch.equal(problem.residual(raw).detach(), want)


def _two_step_problem(tr) -> OpenLoop:
    """The open-loop problem of ``tr``'s config from its first pool state, 2 steps long."""
    t = tr.template
    start = tr._initial(tr._pool, np.array([0]))
    return OpenLoop.for_config(t, tr.config, start,
                               torch.as_tensor(tr._pool["gpos"], dtype=t.dtype),
                               torch.as_tensor(tr._pool["gquat"], dtype=t.dtype), horizon=2)


def test_geometric_ramp_and_optimise_restore_the_weight(faithful):
    w = geometric_ramp(0.01, 10, 0.5)
    assert w(0) == pytest.approx(0.01) and w(5) == 1.0 and w(9) == 1.0
    assert all(w(i) < w(i + 1) for i in range(4))
    assert geometric_ramp(0.01, 10, 0.0)(0) == 1.0
    with pytest.raises(ValueError, match="start"):
        geometric_ramp(0.0, 10, 0.5)
    with pytest.raises(ValueError, match="fraction"):
        geometric_ramp(0.1, 10, 1.5)
    tr = faithful
    t = tr.template
    problem = _two_step_problem(tr)
    seen = []
    raw = torch.zeros(1, 2, problem.n_out, dtype=t.dtype)
    problem.optimise(raw, iterations=3, consistency=lambda it: 0.1 * (it + 1),
                     callback=lambda it, x: seen.append(problem.consistency))
    assert seen == pytest.approx([0.1, 0.2, 0.3])
    assert problem.consistency == 1.0
    # the loss history: adam's of each step's outputs, gn's at the start and after each step
    for solver, n in (("adam", 3), ("gn", 4)):
        history: list = []
        x = problem.optimise(raw, solver, iterations=3, learning_rate=1e-3, cg_iterations=3,
                             history=history)
        assert len(history) == n and problem.iterations_done == 3
        times = [h[0] for h in history]
        assert times == sorted(times)
        assert history[0][1] == pytest.approx(problem.evaluate(raw).loss)
        if solver == "gn":  # Levenberg-Marquardt keeps only what lowers the loss
            assert history[-1][1] == pytest.approx(problem.evaluate(x).loss)
            assert all(b[1] <= a[1] for a, b in zip(history, history[1:], strict=False))
    problem.optimise(raw, iterations=1000, seconds=0.2)
    assert 0 < problem.iterations_done < 1000
    with pytest.raises(ValueError, match="seconds"):
        problem.optimise(raw, iterations=1, seconds=0)
    with pytest.raises(TypeError, match="consistency"):
        problem.optimise(raw, iterations=1, consistency=0.5)


def test_plan_search_script(tmp_path, capsys):
    """A short search on two frozen seeds: the plans are scored in the template and run in
    MuJoCo; bad input is refused with a message."""
    from leaderboards import plan_search

    out = tmp_path / "search.json"
    rc = plan_search.main(["--env", "CubeTwoFinger-v1", "--frozen", "2", "--iterations", "5",
                           "--horizon", "3", "--ramp", "0", "--learning-rate", "1e-3",
                           "--json", str(out),
                           "hidden=16"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "over 2 seeds: plan" in text
    res = json.loads(out.read_text())
    assert len(res["seeds"]) == 2 and res["summary"]["seeds"] == 2
    for r in res["seeds"].values():
        assert set(r["plan"]) == {"end", "once"} and set(r["open"]) == {"end", "once"}
        assert r["start"]["goal_rot"] > 0.1  # the frozen seeds start away from the goal
        assert np.isfinite(r["pos_error"]) and np.isfinite(r["open_end"]["goal_rot"])
        # MuJoCo ran the plan: its cube is where a 3-step open loop leaves it, near the start
        assert abs(r["open_end"]["goal_rot"] - r["start"]["goal_rot"]) < 0.5
        assert len(r["trace"]["plan"]) == len(r["trace"]["open"]) == len(r["trace"]["forced"]) == 3
        assert set(r["forced"]) == {"end", "once"} and r["trace"]["forced"][-1] == r["forced_end"]
        # MuJoCo's servos follow the plan's joints, with a lag of a fraction of a radian
        assert 0 < r["max_joint_error"] < 0.5
        assert r["trace"]["open"][-1] == r["open_end"] and r["trace"]["plan"][-1] == r["plan_end"]
        # per step the forces per pair: proposed (2 links, 1 table pair) and MuJoCo's (those
        # and the rest of the hand); the table carries the resting cube's 0.35 N in both
        plan_f, open_f = r["trace"]["plan_forces"], r["trace"]["open_forces"]
        assert len(plan_f) == len(open_f) == 3
        assert all(len(p) == 3 for p in plan_f) and all(len(f) == 4 for f in open_f)
        assert 0.2 < open_f[0][2] < 0.5
        assert r["deepest"] == min(list(r["clearance"].values()) + [0.01])
        assert all(-0.05 < v < 0.01 for v in r["clearance"].values())
        # the signed turns about the vertical: a 3-step open loop barely turns the cube, and
        # the turn is the heading change whose distance to the goal the trace shows
        assert set(r["turn"]) == {"plan", "open", "forced"}
        assert all(-np.pi < v <= np.pi for v in r["turn"].values())
        assert abs(r["turn"]["open"]) < 0.5
        assert abs(r["turn"]["plan"]) + 1e-6 >= abs(r["plan_end"]["goal_rot"]
                                                    - r["start"]["goal_rot"]) - 0.05
    assert 0 <= res["summary"]["opposite_turns_open"] <= 2
    assert 0 <= res["summary"]["opposite_turns_forced"] <= 2
    # with no ramp the search minimises the very loss it reports
    assert res["loss"]["after"] < res["loss"]["before"]
    # the speed ratio of two searches of one problem
    other = tmp_path / "gn.json"
    assert plan_search.main(["--env", "CubeTwoFinger-v1", "--frozen", "2", "--iterations", "2",
                             "--horizon", "3", "--ramp", "0", "--solver", "gn",
                             "--cg-iterations", "3", "--json", str(other), "hidden=16"]) == 0
    capsys.readouterr()
    assert plan_search.main(["--ratio", str(out), str(other)]) == 0
    assert "Adam's best" in capsys.readouterr().out
    r = plan_search.speed_ratio(res, json.loads(other.read_text()))
    assert r["adam_best"] == min(loss for _, loss in res["history"])
    different = {**res, "problem": {**res["problem"], "horizon": 4}}
    with pytest.raises(ValueError, match="different problems"):
        plan_search.speed_ratio(different, json.loads(other.read_text()))
    assert plan_search.main(["--frozen", "1", "--seconds", "5"]) == 2  # the ramp counts steps
    assert plan_search.main(["--frozen", "1", "--ramp", "2"]) == 2
    assert plan_search.main(["--frozen", "0"]) == 2
    assert plan_search.main(["--frozen", "1", "--iterations", "1",
                             "contact_model=penalty"]) == 2
    assert plan_search.main(["--env", "WheelTurn-v1", "--frozen", "1",
                             "--iterations", "1"]) == 2
    assert plan_search.main(["--frozen", "1", "no_such_option=1"]) == 2
    err = capsys.readouterr().err
    assert "ramp" in err and "proposes none" in err and "hinge" in err and "seconds" in err
    assert "--frozen must be 1.." in err


def test_offset_rate_limit_lets_the_force_offsets_jump(faithful, tmp_path):
    """Deployed, a proposed force becomes a joint offset ``f / stiffness``: by default it
    grows by at most half the acceleration limit's step, with ``offset_rate_limit=false`` at
    once; the option is saved with the policy."""
    import dataclasses

    import trainers
    from leaderboards.plan_clearance import reset_bound

    tr = faithful
    env = tr.make_env()
    try:
        offsets = {}
        for limited in (True, False):
            policy = tr._policy()
            policy.offset_rate_limit = limited
            reset_bound(env, policy, 5, ENV)
            t = policy.template
            state, _, _ = policy._observe(torch.zeros(1, t.n_joints, dtype=t.dtype))
            _, contacts = policy._decide(state, *policy._observe(state.qdot)[1:])
            force = torch.zeros_like(contacts.forces)
            force[0, 0] = torch.tensor([0.0, 2.0, 0.0], dtype=t.dtype)  # 2 N on the first link
            contacts = dataclasses.replace(contacts, forces=force)
            policy._plan = [(torch.zeros(1, t.n_joints, dtype=t.dtype), contacts)]
            full = policy._force_offsets(state, contacts)
            policy.act(None)
            offsets[limited] = (policy._offset.copy(), full)
        step = 0.5 * t.acc_limit.numpy() * t.dt ** 2
        limited, full = offsets[True]
        assert np.abs(full).max() > step.max()  # 2 cm at 100 N/m: more than one step allows
        assert np.all(np.abs(limited) <= step + 1e-12)
        np.testing.assert_allclose(offsets[False][0], offsets[False][1])
        policy.save(tmp_path / "p")
        assert trainers.load_policy(tmp_path / "p").offset_rate_limit is False
    finally:
        env.close()


def test_planned_clearance_measures_a_hand_body_inside_the_cube(faithful):
    """MuJoCo's own distances over planned states: the reset hand is clear of the cube; with
    the cube moved onto the first fingertip, that body is reported inside it."""
    from leaderboards.plan_clearance import planned_clearance

    tr = faithful
    env = tr.make_env()
    try:
        env.reset(seed=3)
        base = env.unwrapped
        t = tr.template
        a = t.object_qpos
        qpos = base.data.qpos.copy()
        resting = (qpos, qpos[a:a + 3].copy(), qpos[a + 3:a + 7].copy())
        assert all(v > -0.002 for v in planned_clearance(base, t, [resting]).values())
        tip = base.data.xpos[base.model.body("rh_ffdistal").id].copy()
        inside = (qpos, tip, qpos[a + 3:a + 7].copy())
        got = planned_clearance(base, t, [resting, inside])
        assert got["rh_ffdistal"] < -0.005
        assert list(got.values()) == sorted(got.values())  # deepest first
        np.testing.assert_array_equal(base.data.qpos, qpos)  # the env's data is untouched
    finally:
        env.close()


def test_plan_search_from_the_experts_commands(tmp_path, capsys):
    """``--expert-start``: the plans start from the scripted expert's joint commands (the rate
    of its servo targets), and each seed reports how the expert itself did."""
    from leaderboards import plan_search
    from leaderboards.plan_search import expert_commands, prepared_trainer

    out, plans = tmp_path / "expert.json", tmp_path / "expert.npz"
    args = ["--env", "CubeTwoFinger-v1", "--frozen", "1", "--iterations", "0", "--horizon",
            "3", "hidden=16", "servo_lag=true"]
    assert plan_search.main(args + ["--expert-start", "--json", str(out),
                                    "--save-plans", str(plans)]) == 0
    assert "the expert over the horizon 0 % / 0 %" in capsys.readouterr().out
    res = json.loads(out.read_text())
    ((seed, r),) = res["seeds"].items()
    assert set(r["expert"]) == {"end", "once", "goal_pos", "goal_rot"}
    assert not r["expert"]["once"] and r["expert"]["goal_rot"] > 0.1  # 3 steps turn nothing
    tr = prepared_trainer(ENV, {"hidden": (16,), "servo_lag": True})
    t = tr.template
    env = tr.make_env()
    try:
        base = env.unwrapped
        env.reset(seed=int(seed))
        ctrl0 = base.data.ctrl[base.active_actuators].copy()
        rates, runs, poses = expert_commands(env, t, [int(seed)], 3)
        # the commands integrate to the expert's servo targets
        np.testing.assert_allclose(ctrl0 + base.control_dt * rates[0].sum(0),
                                   base.data.ctrl[base.active_actuators], atol=1e-9)
    finally:
        env.close()
    assert np.abs(rates).max() > 0.1 and runs[0] == r["expert"]
    # the object's path: its pose at the start and after each of the 3 steps, unit quaternions
    assert poses.shape == (1, 4, 7)
    np.testing.assert_allclose(np.linalg.norm(poses[0, :, 3:], axis=-1), 1.0, atol=1e-9)
    with np.load(plans) as saved:
        np.testing.assert_allclose(saved["raw"][0, :, :t.n_joints] * tr.config.velocity_scale,
                                   rates[0], atol=1e-9)
    assert plan_search.main(args + ["--expert-start", "--load-plans", str(plans)]) == 2
    assert plan_search.main(args + ["--track-expert", "10"]) == 2
    err = capsys.readouterr().err
    assert "not both" in err and "needs expert_start" in err


def test_held_commands_stay_and_the_contacts_move(faithful):
    """``OpenLoop.hold_commands``: the rollouts use the held joint velocities whatever outputs
    they get, so both solvers move only the contacts; ``hold(None)`` frees them again."""
    tr = faithful
    t = tr.template
    problem = _two_step_problem(tr)
    gen = torch.Generator().manual_seed(0)
    raw = 0.1 * torch.randn(1, 2, problem.n_out, dtype=t.dtype, generator=gen)
    n = t.n_joints
    problem.hold_commands(raw)
    other = raw.clone()
    other[..., :n] += 0.5  # other commands: ignored while held
    torch.testing.assert_close(problem.residual(other), problem.residual(raw))
    for solver in ("adam", "gn"):
        x = problem.optimise(raw, solver, iterations=3, learning_rate=1e-2, cg_iterations=3)
        torch.testing.assert_close(x[..., :n], raw[..., :n], rtol=0, atol=0)
        assert (x[..., n:] - raw[..., n:]).abs().max() > 1e-6
        assert problem.evaluate(x).loss < problem.evaluate(raw).loss
    problem.hold(None)
    assert not torch.equal(problem.residual(other), problem.residual(raw))


def test_track_weighs_the_offset_from_a_reference_path(faithful):
    """``OpenLoop.track``: a ``track`` term per step, the weighted offset (m) and rotation
    vector (rad) of the template's object from a reference path: zero along its own rollout,
    the weight times the offset and the turn otherwise."""
    from dexenvs.core.rotations import quat_from_axis_angle, quat_mul

    tr = faithful
    problem = _two_step_problem(tr)
    raw = torch.zeros(1, 2, problem.n_out, dtype=tr.template.dtype)
    states = [problem.start] + [nxt for _, _, nxt in problem.plan(raw)]
    pos = np.stack([s.pos[0].numpy() for s in states])[None]
    quat = np.stack([s.quat[0].numpy() for s in states])[None]
    problem.track(pos, quat, 10.0)
    assert problem.evaluate(raw).terms["track"] < 1e-20
    # the reference 1 cm higher and turned 0.1 rad about the vertical: per step
    # 0.5 (10 * 0.01)^2 + 0.5 (10 * 0.1)^2, the terms averaged over the 2 steps
    turn = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.1)
    ref = np.stack([quat_mul(turn, q) for q in quat[0]])[None]
    problem.track(pos + [0.0, 0.0, 0.01], ref, 10.0)
    assert problem.evaluate(raw).terms["track"] == pytest.approx(0.505, rel=1e-6)
    problem.track(pos, quat, 0.0)
    assert "track" not in problem.evaluate(raw).terms
    with pytest.raises(ValueError, match="reference path"):
        problem.track(pos[:, :2], quat[:, :2], 1.0)
    with pytest.raises(ValueError, match="weight"):
        problem.track(pos, quat, -1.0)
