"""The scripted experts: they run on every env, solve their tasks on a few seeds, and go
through the trainer API and the harness like any other policy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import dexenvs
import trainers
from dexenvs.experts import HAND_LIMIT_MARGIN, NO_EXPERT, SCRIPTS, Expert, script_class
from dexenvs.harness import evaluate
from trainers.api import CheckpointError
from trainers.expert import ExpertPolicy

#: seeds each expert solves (a regression check: the experts are deterministic; one flip covers
#: the three and CubeReorient, which share the planner and its settings); the leaderboard has
#: every expert's rate on the 100 frozen seeds.
SOLVED = {
    "dexenvs/CubeGrasp-v2": (1_000_000, 1_000_001),
    "dexenvs/CubeTwoFinger-v1": (1_000_000,),
    "dexenvs/CubeFlipZ-v1": (1_000_002,),
    "dexenvs/WheelTurn-v1": (1_000_000, 1_000_001),
    "dexenvs/PickPlace-v2": (1_000_000,),
    "dexenvs/Wipe-v2": (1_000_000,),
    "dexenvs/BottleOpen-v2": (1_000_000,),
    "dexenvs/BottleCap-v2": (1_000_000,),
}


def _rollout(env, expert, seed):
    env.reset(seed=seed)
    expert.reset()
    steps, info = 0, {}
    while True:
        action = expert.act()
        assert action.shape == env.action_space.shape and action.dtype == np.float32
        assert np.all(np.abs(action) <= 1.0)
        _obs, _r, term, trunc, info = env.step(action)
        steps += 1
        if term or trunc:
            return info, steps


def _task_name(env_id: str) -> str:
    env = gym.make(env_id)
    try:
        return type(env.unwrapped.task).__name__
    finally:
        env.close()


WITH_EXPERT = [e for e in dexenvs.ENV_IDS if _task_name(e) not in NO_EXPERT]


def test_every_env_has_an_expert_or_says_why_not():
    for env_id in dexenvs.ENV_IDS:
        name = _task_name(env_id)
        assert (name in SCRIPTS) != (name in NO_EXPERT), env_id
        if name in NO_EXPERT:
            env = gym.make(env_id)
            try:
                with pytest.raises(ValueError, match="no scripted expert"):
                    Expert(env.unwrapped)
            finally:
                env.close()
    assert not NO_EXPERT  # every task family has an expert now


def _monitored(env, seed: int):
    """An expert and the harness's safety monitor on ``env``, reset at ``seed``."""
    from dexenvs.harness.safety import SafetyMonitor

    expert = Expert(env.unwrapped)
    monitor = SafetyMonitor(env.unwrapped)
    env.reset(seed=seed)
    expert.reset()
    monitor.reset()
    return expert, monitor


@pytest.mark.parametrize("env_id", WITH_EXPERT)
def test_expert_runs_within_the_limits(env_id):
    env = gym.make(env_id)
    try:
        expert, monitor = _monitored(env, 1_000_000)
        u = env.unwrapped
        hand = np.array([i for i in u.active_actuators if "_A_" in u.actuator_names[i]])
        low = u.ctrl_low[hand] + HAND_LIMIT_MARGIN - 1e-5  # float32 actions
        high = u.ctrl_high[hand] - HAND_LIMIT_MARGIN + 1e-5
        for _ in range(40):
            _obs, _r, term, trunc, info = env.step(expert.act())
            monitor.check()
            assert not info["sim_unstable"]
            # the hand's commands keep their margin from the joint stops
            ctrl = u.data.ctrl[hand]
            assert np.all((ctrl >= low) & (ctrl <= high)), ctrl
            if term or trunc:
                break
        assert expert.last_plan is not None and expert.last_plan.targets.shape == (6, 3)
        assert monitor.violation is None, monitor.violation.describe()
    finally:
        env.close()


@pytest.mark.parametrize("env_id", sorted(SOLVED))
def test_expert_solves_known_seeds(env_id):
    env = gym.make(env_id)
    try:
        expert = Expert(env.unwrapped)
        for seed in SOLVED[env_id]:
            info, _ = _rollout(env, expert, seed)
            assert info["is_success"], f"{env_id} seed {seed}: {info}"
    finally:
        env.close()


def test_expert_is_deterministic():
    env = gym.make("dexenvs/CubeGrasp-v2")
    try:
        expert = Expert(env.unwrapped)
        np.testing.assert_array_equal(_actions(env, expert, 5), _actions(env, expert, 5))
    finally:
        env.close()


def _actions(env, expert, seed, n=30):
    env.reset(seed=seed)
    expert.reset()
    out = []
    for _ in range(n):
        a = expert.act()
        out.append(a)
        env.step(a)
    return np.array(out)


def test_expert_needs_joint_pos_and_a_known_task():
    env = gym.make("dexenvs/CubeGrasp-v2", action_mode="joint_delta")
    try:
        with pytest.raises(ValueError, match="joint_pos"):
            Expert(env.unwrapped)
    finally:
        env.close()
    with pytest.raises(ValueError, match="no scripted expert"):
        script_class("Juggle")
    env = gym.make("dexenvs/CubeGrasp-v2")
    try:
        with pytest.raises(ValueError, match="speed"):
            Expert(env.unwrapped, speed=0.0)
    finally:
        env.close()


def test_speed_factor_shortens_the_script():
    env = gym.make("dexenvs/CubeGrasp-v2")
    try:
        slow, fast = Expert(env.unwrapped, speed=1.0), Expert(env.unwrapped, speed=2.0)
        a_fast = _actions(env, fast, 3, n=20)
        a_slow = _actions(env, slow, 3, n=40)
        assert not np.array_equal(a_fast, a_slow[:20])
    finally:
        env.close()


@pytest.mark.parametrize("speed", [0.7, 1.4])
def test_cap_twist_runs_in_real_time(speed):
    """BottleCap's strokes run on the control clock whatever the speed factor (only the
    approach is scaled), so slow and fast demonstrations still release the cap in time."""
    from dexenvs.harness.safety import SafetyMonitor

    env = gym.make("dexenvs/BottleCap-v2")
    try:
        expert, monitor = Expert(env.unwrapped, speed=speed), SafetyMonitor(env.unwrapped)
        env.reset(seed=1_000_001)
        expert.reset()
        monitor.reset()
        while True:
            _obs, _r, term, trunc, info = env.step(expert.act())
            monitor.check()
            if term or trunc:
                break
        assert info["is_success"] and info["free"], info
        assert monitor.violation is None, monitor.violation.describe()
    finally:
        env.close()


# ------------------------------------------------------------------ trainer and harness
def test_expert_trainer_policy_round_trip(tmp_path):
    trainer = trainers.make("expert", speed=1.0)
    policy = trainer.fit("dexenvs/CubeGrasp-v2", trainers.Budget(steps=1))
    assert isinstance(policy, ExpertPolicy) and policy.action_mode == "joint_pos"
    with pytest.raises(RuntimeError, match="bind"):
        policy.act(None)
    path = policy.save(tmp_path / "expert")
    loaded = trainers.load_policy(path)
    assert isinstance(loaded, ExpertPolicy) and loaded.speed == 1.0
    env = gym.make("dexenvs/CubeGrasp-v2")
    try:
        for p in (policy, loaded):
            p.bind(env)
        env.reset(seed=7)
        policy.reset(7)
        a = policy.act(None)
        env.reset(seed=7)
        loaded.reset(7)
        np.testing.assert_array_equal(a, loaded.act(None))
    finally:
        env.close()


def test_expert_manifest_is_checked(tmp_path):
    import json

    policy = trainers.make("expert").fit("dexenvs/CubeGrasp-v2", trainers.Budget(steps=1))
    path = policy.save(tmp_path / "expert")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["extra"]["solver"] = "magic"
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="solver"):
        trainers.load_policy(path)


def test_harness_binds_the_expert_and_workers_agree(tmp_path):
    policy = trainers.make("expert").fit("dexenvs/CubeGrasp-v2", trainers.Budget(steps=1))
    one = evaluate(policy, "dexenvs/CubeGrasp-v2", episodes=2, max_steps=60)
    path = policy.save(tmp_path / "expert")
    two = evaluate(str(path), "dexenvs/CubeGrasp-v2", episodes=2, max_steps=60, workers=2)
    assert one.trainer == two.trainer == "expert"
    assert [e["return"] for e in one.episodes] == [e["return"] for e in two.episodes]
    assert one.safe_deploy_rate == 1.0


# ------------------------------------------------------------------ the sampling planner
def test_sampling_planner_follows_its_cost_within_the_rate_limit():
    """A planner whose cost rewards flexing FFJ2 drives FFJ2's target up at the rate limit and
    keeps every target inside the margin; the same seed replays the same actions."""
    from dexenvs.experts.sampling import SamplingScript

    class Flex(SamplingScript):
        SAMPLES, HORIZON = 6, 3

        def start(self):
            super().start()
            self._j = self.env.model.joint("rh_FFJ2").qposadr[0]

        def cost(self, d):
            return -float(d.qpos[self._j])

    env = gym.make("dexenvs/CubeTwoFinger-v1")
    try:
        u = env.unwrapped
        expert = Expert(u)
        expert.script = Flex(u)
        act = u.actuator_names.index("rh_A_FFJ2")
        runs = []
        for _ in range(2):
            env.reset(seed=7)
            expert.reset()
            ctrl = [u.data.ctrl[act]]
            actions = []
            for _ in range(8):
                actions.append(expert.act())
                env.step(actions[-1])
                ctrl.append(u.data.ctrl[act])
            runs.append(np.array(actions))
        steps = np.diff(ctrl)
        limit = Flex.RATE * u.control_dt
        assert np.all(steps <= limit + 1e-4) and steps.sum() > 0.8 * 8 * limit, steps
        assert ctrl[-1] <= u.ctrl_high[act] - HAND_LIMIT_MARGIN + 1e-5
        np.testing.assert_array_equal(runs[0], runs[1])
    finally:
        env.close()


def test_sampling_planner_speed_factor_scales_its_rate():
    from dexenvs.experts.sampling import SamplingScript

    class Open(SamplingScript):
        SAMPLES, HORIZON = 4, 2

        def cost(self, d):
            return float(d.qpos[self.env.model.joint("rh_THJ4").qposadr[0]])

    env = gym.make("dexenvs/CubeTwoFinger-v1")
    try:
        u = env.unwrapped
        act = u.actuator_names.index("rh_A_THJ4")
        moved = []
        for speed in (1.0, 2.0):
            expert = Expert(u, speed=speed)
            expert.script = Open(u, speed)
            env.reset(seed=3)
            expert.reset()
            before = u.data.ctrl[act]
            for _ in range(3):
                env.step(expert.act())
            moved.append(before - u.data.ctrl[act])
        assert moved[0] > 0 and moved[1] == pytest.approx(2 * moved[0], rel=0.05), moved
    finally:
        env.close()


def test_sampling_planner_keypoint_targets_are_where_its_step_goes():
    """The plan's keypoint targets are the planning model's keypoints after the chosen step:
    near the keypoints the env reaches (the planning model is the env's, at four times its time
    step for the flips)."""
    env = gym.make("dexenvs/CubeFlipZ-v1")
    try:
        expert = Expert(env.unwrapped)
        env.reset(seed=1_000_000)
        expert.reset()
        before = expert.script.keypoints()
        for _ in range(5):
            env.step(expert.act())
        planned = expert.last_plan.targets
        reached = expert.script.keypoints()
        assert np.abs(reached - planned).max() < 2e-3
        assert np.abs(reached - before).max() > 5e-3  # the fingers did move
    finally:
        env.close()


def test_sampling_planner_keeps_contact_from_pushing_a_joint_past_its_stop():
    """Frozen seed 1,000,035 of CubeTwoFinger: with the joint-margin cost as weak as the speed
    terms' (10 per rad), contact pushed THJ3 1 mrad past its stop at step 11 (unsafe in the
    harness); the steep cost (RANGE_WEIGHT) keeps it inside."""
    from dexenvs.experts.sampling import SamplingScript

    assert SamplingScript.RANGE_WEIGHT >= 1000.0
    env = gym.make("dexenvs/CubeTwoFinger-v1")
    try:
        expert, monitor = _monitored(env, 1_000_035)
        for _ in range(16):
            env.step(expert.act())
            monitor.check()
        assert monitor.violation is None, monitor.violation.describe()
    finally:
        env.close()


def test_reorientation_cost_rewards_meeting_the_success_rule():
    """The flips' planner takes SUCCESS_BONUS off a state that meets the success rule with a
    margin, and nothing off one just outside it (0.095 rad from the goal)."""
    import mujoco

    from dexenvs.core.rotations import quat_from_axis_angle, quat_mul
    from dexenvs.experts.sampling import ReorientSampling

    env = gym.make("dexenvs/CubeFlipX-v1")
    try:
        env.reset(seed=0)
        expert = Expert(env.unwrapped)
        expert.reset()
        script, task = expert.script, env.unwrapped.task
        assert isinstance(script, ReorientSampling) and script.SUCCESS_BONUS > 0
        d = mujoco.MjData(env.unwrapped.model)
        mujoco.mj_copyData(d, env.unwrapped.model, env.unwrapped.data)
        adr = task.cube_qadr
        d.qpos[adr:adr + 3] = task.target_pos
        costs = []
        for angle in (0.0, 0.095):
            d.qpos[adr + 3:adr + 7] = quat_mul(quat_from_axis_angle([0.0, 0.0, 1.0], angle),
                                               task.goal_quat)
            costs.append(script.cost(d))
        assert costs[0] == pytest.approx(-script.SUCCESS_BONUS, abs=0.01)
        assert costs[1] == pytest.approx(0.095, abs=0.01)
    finally:
        env.close()
