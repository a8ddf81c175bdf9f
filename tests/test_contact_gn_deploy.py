"""``contact_gn``'s deployment and robustness options: ``robot_state`` (the joint positions the
deployed network sees) and the start-state kicks ``start_velocity_noise`` /
``start_spin_noise``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402

ENV = "dexenvs/CubeGrasp-v2"


def _tiny(**kw):
    return trainers.make("contact_gn", **{"solver": "adam", "pool": 4, "batch": 2, "horizon": 2,
                                          "hidden": (8,), "test_rollouts": 2, **kw})


def test_a_commanded_robot_is_the_integral_of_the_commands(reloaded, deployed):
    """With ``robot_state="commanded"`` the network sees the measured joints at the first step
    and after that the template's kinematic robot (the commands integrated, within the joint
    limits), not MuJoCo's lagging ``qpos``; the option survives a save and load, and the
    default ``measured`` sees ``qpos``."""
    policy = _tiny(robot_state="commanded").fit(ENV, trainers.Budget(seconds=2), seed=0,
                                                progress=False)

    def integrates(loaded):
        t = loaded.template
        d = loaded._env.data
        loaded.reset()
        expect = torch.as_tensor(d.qpos[t.qpos_index][None].copy())
        for _ in range(4):
            seen = loaded._observe(loaded._command if loaded._targets is not None else
                                   torch.zeros(1, t.n_joints, dtype=t.dtype))[0].q
            if loaded._targets is not None:
                torch.testing.assert_close(seen, expect, atol=1e-12, rtol=0)
            loaded._env.step(loaded.act(None))
            expect = torch.minimum(torch.maximum(expect + t.dt * loaded._command, t.q_low),
                                   t.q_high)
        # the servo lags the kinematic robot: what MuJoCo measures is elsewhere
        measured = torch.as_tensor(d.qpos[t.qpos_index][None])
        assert float((measured - expect).abs().max()) > 1e-4

    loaded, _ = reloaded(policy, ENV, integrates)
    assert loaded.robot_state == "commanded"

    measured = _tiny().fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    with deployed(measured, ENV) as env:
        seen = measured._observe(measured._command)[0].q
        np.testing.assert_array_equal(seen[0].numpy(),
                                      env.data.qpos[measured.template.qpos_index])
    with pytest.raises(ValueError, match="robot_state must be one of measured, commanded"):
        trainers.make("contact_gn", robot_state="target")


def test_start_kicks_move_the_training_rollouts_only(refused):
    """The kicks give the training batches' object the asked spread of linear and angular
    velocity and leave the held-out loss alone; a negative size or a hinged object is refused."""
    base = _tiny(batch=64)
    base.fit(ENV, trainers.Budget(seconds=1), seed=0, progress=False)
    kicked = _tiny(batch=64, start_velocity_noise=0.05, start_spin_noise=0.3)
    kicked.fit(ENV, trainers.Budget(seconds=1), seed=0, progress=False)
    (still, _, _), _ = base._batch_start()
    (moving, _, _), _ = kicked._batch_start()
    # the cube rests on the table at reset: all but the same velocity in every state
    assert float(still.vel.std(0).max()) < 1e-3 and float(still.omega.std(0).max()) < 1e-2
    spread = (moving.vel - still.vel.mean(0)).std().item()
    spin = (moving.omega - still.omega.mean(0)).std().item()
    assert 0.04 < spread < 0.06 and 0.24 < spin < 0.36
    assert kicked.test_loss() == pytest.approx(kicked.test_loss())
    held_out = kicked._initial(kicked._test_pool, np.arange(2))
    assert float((held_out.vel - still.vel.mean(0)).abs().max()) < 1e-3
    with pytest.raises(ValueError, match="start_velocity_noise must be a finite number >= 0"):
        trainers.make("contact_gn", start_velocity_noise=-0.1)
    refused(penalty=False, start_spin_noise=0.1)


def test_follow_plan_executes_the_templates_commands_open_loop():
    """``follow_plan(n)``: the next ``n`` actions carry the template plan's joint commands
    (the first equal to the closed loop's, from the same state); then the network acts again;
    ``reset`` drops a plan, and a bad length or an unbound policy is refused."""
    policy = _tiny(balance=True).fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    with pytest.raises(RuntimeError, match="bind"):
        policy.follow_plan(3)
    env = gym.make(ENV)
    try:
        env.reset(seed=0)
        policy.bind(env.unwrapped)
        policy.reset()
        closed = policy.act(None)
        env.reset(seed=0)
        policy.reset()
        policy.follow_plan(3)
        plan = [q.clone() for q, _ in policy._plan]
        first = policy.act(None)
        np.testing.assert_allclose(first, closed, atol=1e-6)
        torch.testing.assert_close(policy._command, plan[0])
        for k in (1, 2):
            env.step(policy.act(None))
            torch.testing.assert_close(policy._command, plan[k])
        assert policy._plan == []
        assert np.all(np.isfinite(policy.act(None)))  # the network again
        policy.follow_plan(2)
        policy.reset()
        assert policy._plan == []
        with pytest.raises(ValueError, match="steps must be an int >= 1"):
            policy.follow_plan(0)
    finally:
        env.close()


def test_command_margin_scales_the_command_limits_in_training_and_deployment(reloaded):
    """``command_margin``: the commands' speed and acceleration limits are that fraction of
    the harness's, in the trainer's template and in the saved policy's; out of (0, 1] is
    refused."""
    from trainers.contact_gn.trainer import COMMAND_MARGIN

    slow = _tiny(command_margin=0.3)
    policy = slow.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    base = _tiny()
    base.fit(ENV, trainers.Budget(seconds=1), seed=0, progress=False)
    ratio = 0.3 / COMMAND_MARGIN
    torch.testing.assert_close(slow.template.vel_limit, ratio * base.template.vel_limit)
    torch.testing.assert_close(slow.template.acc_limit, ratio * base.template.acc_limit)

    def limited(loaded):
        torch.testing.assert_close(loaded.template.vel_limit, slow.template.vel_limit)

    loaded, _ = reloaded(policy, ENV, limited)
    assert loaded.command_margin == 0.3
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match=r"command_margin must be in \(0, 1\]"):
            trainers.make("contact_gn", command_margin=bad)


def test_the_plan_clearance_script_measures_plan_and_mujoco_alike(tmp_path, capsys):
    """``leaderboards.plan_clearance``: per hand body and step, MuJoCo's side is the geom
    distance to the cube after that step of the same policy; at the first step the plan's
    distances are within a centimetre of MuJoCo's (the hand has barely moved); a hinged
    object and bad sizes are refused."""
    import json

    import mujoco

    from dexenvs.harness import EVAL_SEEDS
    from leaderboards import plan_clearance

    policy = _tiny().fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    folder = tmp_path / "policy"
    policy.save(folder)
    out = tmp_path / "clear.json"
    assert plan_clearance.main(["--policy", str(folder), "--env", "CubeGrasp-v2", "--steps",
                                "2", "--within", "0.3", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["0"]
    assert "rh_palm" in res and "rh_thdistal" in res
    assert all(len(r["plan"]) == len(r["mujoco"]) == 2 for r in res.values())
    env = gym.make(ENV)
    try:
        env.reset(seed=0)
        m, d = env.unwrapped.model, env.unwrapped.data
        again = trainers.load_policy(folder)
        again.bind(env.unwrapped)
        again.reset()
        env.step(again.act(None))
        mujoco.mj_kinematics(m, d)  # the geoms where the step left the joints
        cube = next(g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("cube").id)
        palm = [g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body("rh_palm").id
                and (m.geom_contype[g] or m.geom_conaffinity[g])]
        want = min(mujoco.mj_geomDistance(m, d, g, cube, 0.3, None) for g in palm)
    finally:
        env.close()
    assert res["rh_palm"]["mujoco"][0] == pytest.approx(want, abs=1e-9)
    for body, r in res.items():
        assert abs(r["plan"][0] - r["mujoco"][0]) < 0.01, body
    assert "plan | MuJoCo" in capsys.readouterr().out
    assert plan_clearance.main(["--policy", str(folder), "--steps", "0"]) == 2
    assert plan_clearance.main(["--policy", str(folder), "--within", "-1"]) == 2
    # --frozen N: the harness's first N frozen seeds
    assert plan_clearance.main(["--policy", str(folder), "--env", "CubeGrasp-v2", "--steps",
                                "1", "--frozen", "1", "--json", str(out)]) == 0
    assert list(json.loads(out.read_text())) == [str(EVAL_SEEDS[0])]
    assert plan_clearance.main(["--policy", str(folder), "--frozen", "0"]) == 2


def test_chosen_contact_links_train_deploy_and_leave_the_collision_bodies(reloaded):
    """``links``: the chosen bodies propose the pairs (the rest, with ``collisions=all``, are
    collision bodies), the policy saves them and deploys with them; unknown or repeated names
    are refused with the valid ones."""
    links = ("rh_ffdistal", "rh_thdistal", "rh_palm", "rh_ffmiddle")
    trainer = _tiny(links=links, collisions="all")
    policy = trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    t = trainer.template
    assert t.link_names == links and "rh_ffmiddle" not in t.collision_names
    assert "rh_mfmiddle" in t.collision_names and t.n_pairs == len(links) + 1  # and the table
    loaded, _ = reloaded(policy, ENV)
    assert tuple(loaded.links) == links and loaded.template.link_names == links
    for bad, why in ((("rh_ffdistal", "cube"), "unknown: 'cube'"),
                     (("rh_ffdistal", "rh_ffdistal"), "repeated")):
        with pytest.raises(ValueError, match=f"links must name.*{why}.*valid: .*rh_ffmiddle"):
            _tiny(links=bad).fit(ENV, trainers.Budget(seconds=1), seed=0, progress=False)


def test_the_plan_fidelity_script_scores_plans_and_balances_the_plans_energy(tmp_path, capsys):
    """``leaderboards.plan_fidelity``: the pairs' work plus gravity's is the change of the
    template cube's kinetic energy over each planned step; a planned state is scored by the
    task's own rule, and MuJoCo's data is left as it was; the script's rates are fractions of
    the seeds; bad sizes are refused."""
    import json

    from dexenvs.core.rotations import quat_yaw
    from leaderboards import plan_fidelity
    from trainers.contact_gn.template import quat_to_mat

    env_id = "dexenvs/CubeTwoFinger-v1"
    policy = _tiny().fit(env_id, trainers.Budget(seconds=2), seed=0, progress=False)
    folder = tmp_path / "policy"
    policy.save(folder)
    env = gym.make(env_id)
    try:
        env.reset(seed=3)
        base = env.unwrapped
        again = trainers.load_policy(folder)
        again.bind(base)
        again.reset()
        t = again.template
        states, work, n_links = plan_fidelity._plan(again, 4)
        assert work.shape == (4, t.n_pairs) and n_links == len(t.link_names)
        assert np.abs(work).max() > 1e-6  # the untrained network's forces move the cube
        # the same rollout, its velocities: sum of work + gravity's = the kinetic energy's change
        state, gp, gq = again._rollout_start("imagine", 4)
        for k, (st, _, _, nxt) in enumerate(again.template_rollout(state, gp, gq, 4)):
            def energy(s):
                inertia = quat_to_mat(s.quat)[0] @ t.inertia @ quat_to_mat(s.quat)[0].T
                return float(0.5 * t.mass * s.vel[0] @ s.vel[0]
                             + 0.5 * s.omega[0] @ inertia @ s.omega[0])
            gravity = float(t.mass * t.gravity @ (0.5 * (st.vel[0] + nxt.vel[0]))) * t.dt
            change = energy(nxt) - energy(st)
            assert work[k].sum() + gravity == pytest.approx(change, rel=1e-6, abs=1e-12), k
            assert states[k][1] == pytest.approx(nxt.pos[0].numpy())
            assert states[k][3] == pytest.approx(float(nxt.omega[0].norm()))
        # the env's own state, scored as a plan, is scored as the task scores it; data kept
        qpos = base.data.qpos.copy()
        a = t.object_qpos
        own = (qpos.copy(), qpos[a:a + 3].copy(), qpos[a + 3:a + 7].copy(), 0.0)
        base.task.goal_yaw = quat_yaw(own[2])  # the cube is where its goal is
        assert base.task.evaluate(base).success
        assert plan_fidelity._score_plan(base, t, [own]) == [True]
        np.testing.assert_array_equal(base.data.qpos, qpos)
        w, x, y, z = own[2]  # the same cube a half turn about the vertical: no success
        turned = (own[0], own[1], np.array([-z, -y, x, w]), 0.0)
        assert plan_fidelity._score_plan(base, t, [turned]) == [False]
        assert base.task.evaluate(base).success
    finally:
        env.close()
    out = tmp_path / "fid.json"
    assert plan_fidelity.main(["--policy", str(folder), "--env", "CubeTwoFinger-v1", "--seeds",
                               "0", "1", "--steps", "3", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert sorted(res["seeds"]) == ["0", "1"]
    s = res["summary"]
    assert s["seeds"] == 2 and all(s[f"{k}_end"] in (0.0, 0.5, 1.0)
                                   for k in ("plan", "open", "closed"))
    assert s["table_positive"] is None or 0.0 <= s["table_positive"] <= 1.0
    assert s["median_link_positive"] >= 0.0 and s["median_table_positive"] >= 0.0
    for side in ("plan", "open"):
        peaks = [r["peak_spin"][side] for r in res["seeds"].values()]
        assert s[f"max_peak_spin_{side}"] == max(peaks) >= s[f"median_peak_spin_{side}"] >= 0
    assert 0 <= s["opposite_turns"] <= 2
    assert all(-np.pi <= r["turn"][k] <= np.pi for r in res["seeds"].values()
               for k in ("plan", "open"))
    assert "the table's share" in capsys.readouterr().out
    assert plan_fidelity.main(["--policy", str(folder), "--steps", "0"]) == 2
    assert plan_fidelity.main(["--policy", str(folder), "--frozen", "0"]) == 2
    # the bench scores each proposed-contact run's plan on the first frozen seeds (a penalty
    # run proposes no contacts and has no plan)
    from leaderboards import bench_contact_gn as bench

    policy.save(tmp_path / "run" / "adam" / "policy")
    specs = [(s, *bench._spec(s)) for s in ("adam", "penalty")]
    fid = bench._fidelity("CubeTwoFinger-v1", specs, [tmp_path / "run"], [7], 1)
    assert list(fid) == ["adam"] and list(fid["adam"]) == ["7"]
    assert fid["adam"]["7"]["seeds"] == 1
    assert "MuJoCo open loop" in bench._fidelity_text(fid["adam"]["7"])


def test_yaw_turn_is_the_signed_turn_about_the_vertical():
    from leaderboards.plan_fidelity import yaw_turn

    def about_z(a, tilt=0.0):  # a turn about z after a tilt about x
        qz = np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])
        qx = np.array([np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0])
        w1, x1, y1, z1 = qz
        w2, x2, y2, z2 = qx
        return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                         w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                         w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])

    assert yaw_turn(about_z(0.3), about_z(1.1)) == pytest.approx(0.8)
    assert yaw_turn(about_z(1.1), about_z(0.3)) == pytest.approx(-0.8)
    assert yaw_turn(about_z(3.0), about_z(-3.0)) == pytest.approx(2 * np.pi - 6.0)  # wraps
    assert yaw_turn(about_z(0.2, 0.4), about_z(0.9, 0.4)) == pytest.approx(0.7)
