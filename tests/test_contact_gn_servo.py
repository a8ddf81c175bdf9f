"""``contact_gn``'s ``servo_lag``: the template's joints follow their targets with the
first-order lag of MuJoCo's position servos."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from trainers.contact_gn.trainer import (  # noqa: E402
    DEFAULT_LINKS,
    n_features,
    servo_time_constants,
    template_for,
)

ENV = "dexenvs/CubeGrasp-v2"


@pytest.fixture(scope="module")
def env():
    e = gym.make(ENV)
    e.reset(seed=0)
    yield e.unwrapped
    e.close()


def test_time_constants_are_the_servos_damping_over_their_gain(env):
    """The UR5e's joints: (2 + 560) / 12000 s and so on; the Shadow hand's: 0.1 / 1 s."""
    tau = servo_time_constants(env)
    m = env.model
    names = [m.joint(int(j)).name for j in m.actuator_trnid[env.active_actuators, 0]]
    by_name = dict(zip(names, tau, strict=True))
    assert by_name["ur5e/shoulder_pan"] == pytest.approx(562.0 / 12000.0)
    assert by_name["ur5e/wrist_3"] == pytest.approx(6.7 / 135.0)
    assert by_name["rh_FFJ2"] == pytest.approx(0.1)
    assert by_name["rh_WRJ1"] == pytest.approx(0.1)


def test_robot_step_integrates_the_lag_exactly():
    """``robot_step`` against a fine Euler integration of ``tau q' = r - q`` with the target
    ramping at the command; a held command settles at ``lag = u tau``; without ``servo_tau``
    the joints integrate the command."""
    e = gym.make(ENV)
    try:
        e.reset(seed=0)
        t = template_for(e.unwrapped, DEFAULT_LINKS, "float64", servo_lag=True)
    finally:
        e.close()
    n = t.n_joints
    gen = torch.Generator().manual_seed(0)
    q = torch.rand(2, n, generator=gen, dtype=t.dtype)
    lag = 0.1 * torch.randn(2, n, generator=gen, dtype=t.dtype)
    u = torch.randn(2, n, generator=gen, dtype=t.dtype)
    q1, lag1 = t.robot_step(q, lag, u)
    fine_q, target, h = q.clone(), q + lag, t.dt / 4000
    for _ in range(4000):
        target = target + h * u
        fine_q = fine_q + h * (target - fine_q) / t.servo_tau
    torch.testing.assert_close(q1, fine_q, atol=1e-4, rtol=0)
    torch.testing.assert_close(lag1, target - fine_q, atol=1e-4, rtol=0)
    for _ in range(200):
        q, lag = t.robot_step(q, lag, u)
    torch.testing.assert_close(lag, u * t.servo_tau, atol=1e-9, rtol=0)
    t.servo_tau = None
    q2, none = t.robot_step(q, lag, u)
    assert none is None
    torch.testing.assert_close(q2, q + lag * 0 + t.dt * u)


def test_the_lag_model_predicts_mujocos_joints_better_than_the_targets(env):
    """A ramp of every hand joint that stays inside its range, in the air from reset: the lag
    model's joints are nearer MuJoCo's than the targets are, by more than half for the fingers'
    middle joints (the joints whose servos bear only their own damping)."""
    env.reset(seed=0)
    t = template_for(env, DEFAULT_LINKS, "float64", servo_lag=True)
    d = env.data
    targets = d.ctrl[env.active_actuators].copy()
    state = t.initial_state(d.qpos[None], d.qvel[None])
    q, lag = state.q, state.lag
    u = torch.zeros(1, t.n_joints, dtype=t.dtype)
    middle = [i for i, name in enumerate(t.joint_names) if name.endswith("J2")
              and not name.startswith("rh_TH")]
    u[0, middle] = 1.0
    for _ in range(5):
        targets = targets + t.dt * u[0].numpy()
        env.step((2.0 * (targets - t.act_low) / (t.act_high - t.act_low) - 1.0).astype(np.float32))
        q, lag = t.robot_step(q, lag, u)
    real = d.qpos[t.qpos_index.numpy()][middle]
    model_err = np.abs(q[0].numpy()[middle] - real)
    target_err = np.abs(targets[middle] - real)
    assert np.all(target_err > 0.05)  # the servos do lag
    assert np.all(model_err < 0.5 * target_err)


def test_a_servo_lag_policy_sees_its_joints_lag(reloaded, deployed):
    """The network gets one more input per joint (its lag); deployed ``commanded``, the robot it
    sees is the lag model driven by its commands from the measured joints and lag of the first
    step; deployed ``measured``, its lag is its own
    targets minus MuJoCo's positions. It survives a save and load; penalty contacts refuse it."""
    tiny = {"solver": "adam", "pool": 4, "batch": 2, "horizon": 2, "hidden": (8,),
            "test_rollouts": 2, "servo_lag": True}
    trainer = trainers.make("contact_gn", robot_state="commanded", **tiny)
    policy = trainer.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    t = trainer.template
    assert t.servo_tau is not None
    assert n_features(t) == trainer.net[0].in_features
    plain = trainers.make("contact_gn", **{**tiny, "servo_lag": False})
    plain.fit(ENV, trainers.Budget(seconds=1), seed=0, progress=False)
    assert n_features(t) == n_features(plain.template) + t.n_joints

    def lags(loaded):
        lt = loaded.template
        d = loaded._env.data
        loaded.reset()
        q = torch.as_tensor(d.qpos[lt.qpos_index][None].copy())
        # at the first step the measured lag: the servos' targets minus their positions
        lag = torch.as_tensor(d.ctrl[loaded._env.active_actuators][None]) - q
        for _ in range(4):
            loaded._env.step(loaded.act(None))
            q, lag = lt.robot_step(q, lag, loaded._command)
            q = torch.minimum(torch.maximum(q, lt.q_low), lt.q_high)
            seen = loaded._observe(loaded._command)[0]
            torch.testing.assert_close(seen.q, q, atol=1e-12, rtol=0)
            torch.testing.assert_close(seen.lag, lag, atol=1e-12, rtol=0)

    loaded, _ = reloaded(policy, ENV, lags)
    assert loaded.servo_lag and loaded.robot_state == "commanded"

    measured = trainers.make("contact_gn", **tiny).fit(ENV, trainers.Budget(seconds=2), seed=0,
                                                       progress=False)
    with deployed(measured, ENV) as e:
        seen = measured._observe(measured._command)[0]
        qpos = e.data.qpos[measured.template.qpos_index]
        np.testing.assert_allclose(seen.lag[0].numpy(), measured._targets - qpos, atol=1e-12)
    with pytest.raises(ValueError, match="servo_lag models the joints"):
        trainers.make("contact_gn", contact_model="penalty", servo_lag=True)


def test_the_servo_lag_script_measures_both_models(tmp_path, capsys):
    """``leaderboards.servo_lag``: per joint group, the lag model is nearer MuJoCo's joints than
    the targets over the default random-command rollouts (6 x 25 steps); the JSON is written;
    bad sizes exit 2."""
    import json

    from leaderboards import servo_lag

    out = tmp_path / "lag.json"
    assert servo_lag.main(["--env", "CubeGrasp-v2", "--episodes", "6", "--steps", "25",
                           "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res) == {"arm", "wrist", "fingers", "thumb"}
    assert sum(r["joints"] for r in res.values()) == 26
    for r in res.values():
        assert 0 < r["model"] < r["target"]
    assert "lag model" in capsys.readouterr().out
    assert servo_lag.main(["--env", "CubeGrasp-v2", "--speed", "2"]) == 2
