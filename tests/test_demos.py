"""Demonstration datasets: Minari round trip, env recovery, replay determinism, splits, safety."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import dexenvs  # noqa: F401
from dexenvs import demos

minari = pytest.importorskip("minari")
pytest.importorskip("h5py")
pytest.importorskip("jax")

ENV = "dexenvs/CubeGrasp-v2"
N_EPISODES = 4


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(path))
    yield path
    mp.undo()


@pytest.fixture(scope="module")
def report(root):
    return demos.generate(ENV, N_EPISODES, seed=0)


def test_generate_reports_kept_and_dropped(report, root):
    assert report.dataset_id == "dexenvs/CubeGrasp/expert-v2"
    assert report.path == root / report.dataset_id
    assert report.episodes + report.dropped == N_EPISODES
    assert report.episodes >= 1
    assert report.steps == 100 * report.episodes  # CubeGrasp never ends early on success
    # no temporary folders left beside the dataset
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


def test_round_trip_through_minari(report):
    ds = minari.load_dataset(report.dataset_id)
    assert ds.total_episodes == report.episodes
    loaded = demos.load(ENV, split="all")
    assert len(loaded) == report.episodes
    metas = list(ds.storage.get_episode_metadata(range(ds.total_episodes)))
    for ep, meta, demo in zip(ds.iterate_episodes(), metas, loaded, strict=True):
        assert meta["seed"] == demo.seed and meta["env_id"] == ENV
        assert meta["seed"] not in report.dropped_seeds
        np.testing.assert_array_equal(ep.observations, demo.observations)
        np.testing.assert_array_equal(ep.actions, demo.actions)
        t = len(ep.actions)
        assert demo.observations.shape[0] == t + 1
        assert demo.keypoint_targets.shape == (t + 1, 6, 3)
        assert demo.robot_qpos.shape == (t + 1, 30) and demo.robot_qvel.shape == (t + 1, 30)
        assert demo.object_pose.shape == (t + 1, 1, 7)
        assert demo.touch.shape == (t + 1, 5) and demo.joint_targets.shape == (t + 1, 26)
        assert np.asarray(ep.infos["is_success"])[-1]  # only successful episodes are kept
        assert np.all((demo.actions >= -1) & (demo.actions <= 1))
        # quaternions are unit, object poses finite
        np.testing.assert_allclose(np.linalg.norm(demo.object_pose[..., 3:], axis=-1), 1.0,
                                   atol=1e-9)


def test_recover_environment_makes_a_working_env(report):
    ds = minari.load_dataset(report.dataset_id)
    env = ds.recover_environment()
    try:
        assert env.spec.id == ENV
        assert env.unwrapped.action_mode == "joint_pos"
        obs, _ = env.reset(seed=0)
        ep = next(ds.iterate_episodes())
        obs, *_ = env.step(ep.actions[0])
        assert obs.shape == ep.observations.shape[1:]
    finally:
        env.close()


def test_replaying_actions_reproduces_the_states(report):
    env = gym.make(ENV, action_mode="joint_pos")
    u = env.unwrapped
    try:
        for demo in demos.load(ENV, split="all"):
            obs, _ = env.reset(seed=demo.seed)
            np.testing.assert_array_equal(obs, demo.observations[0])
            for t, action in enumerate(demo.actions):
                obs, *_ = env.step(action)
                np.testing.assert_array_equal(obs, demo.observations[t + 1])
                np.testing.assert_array_equal(u.data.qpos[u.robot_qadr], demo.robot_qpos[t + 1])
    finally:
        env.close()


def test_same_arguments_give_identical_data(report, root):
    again = demos.generate(ENV, N_EPISODES, seed=0, name="again")
    assert again.episodes == report.episodes
    for a, b in zip(demos.load(ENV, split="all"), demos.load(ENV, split="all", name="again"),
                    strict=True):
        assert a.seed == b.seed
        for field in ("observations", "actions", "keypoint_targets", "robot_qpos",
                      "object_pose", "touch"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_existing_dataset_is_never_replaced_silently(report):
    with pytest.raises(FileExistsError, match="already exists"):
        demos.generate(ENV, 1, seed=0)


def test_splits_are_disjoint_and_deterministic(report):
    train = demos.load(ENV, split="train")
    held = demos.load(ENV, split="heldout")
    n = report.episodes
    if n > 1:
        assert len(held) == min(max(1, math.ceil(0.1 * n)), n - 1)
    assert {d.seed for d in train}.isdisjoint({d.seed for d in held})
    assert [d.seed for d in train + held] == [d.seed for d in demos.load(ENV, split="all")]
    assert [d.seed for d in demos.load(ENV, split="train", episodes=1)] == [train[0].seed]


def test_interrupted_generation_leaves_no_dataset(root, monkeypatch):
    from dexenvs.experts import Expert

    calls = {"n": 0}
    real_act = Expert.act

    def flaky_act(self):
        calls["n"] += 1
        if calls["n"] == 150:  # in the recording pass (the first pass takes 100 steps)
            raise KeyboardInterrupt
        return real_act(self)

    monkeypatch.setattr(Expert, "act", flaky_act)
    with pytest.raises(KeyboardInterrupt):
        demos.generate(ENV, 1, seed=0, name="interrupted")
    assert not (root / "dexenvs/CubeGrasp/interrupted-v2").exists()
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


def test_speed_jitter(root):
    speeds = [demos.speed_factor(s, 0.4) for s in range(200)]
    assert speeds == [demos.speed_factor(s, 0.4) for s in range(200)]
    assert min(speeds) >= 1 / 1.4 - 1e-12 and max(speeds) <= 1.4 + 1e-12
    assert max(speeds) - min(speeds) > 0.5  # spread over the range
    assert demos.speed_factor(3, 0.0) == 1.0
    rep = demos.generate(ENV, 2, seed=0, speed_jitter=0.3)
    assert rep.dataset_id.endswith("expert-jitter-v2")
    for d in demos.load(ENV, split="all", name="expert-jitter"):
        assert d.speed == pytest.approx(demos.speed_factor(d.seed, 0.3))
        assert np.all(d.robot_qpos.shape[0] == len(d.actions) + 1)


def test_bad_arguments_say_what_is_expected(root):
    with pytest.raises(ValueError, match="evaluation seeds"):
        demos.generate(ENV, 10, seed=999_995)
    with pytest.raises(ValueError, match="unknown env id"):
        demos.generate("dexenvs/Nope-v0", 1)
    with pytest.raises(ValueError, match="dataset name"):
        demos.generate(ENV, 1, name="Bad Name")
    with pytest.raises(ValueError, match="speed_jitter"):
        demos.generate(ENV, 1, speed_jitter=2.0)
    with pytest.raises(ValueError, match="episodes"):
        demos.generate(ENV, 0)
    with pytest.raises(ValueError, match="split"):
        demos.load(ENV, split="test")
    with pytest.raises(FileNotFoundError, match="dexenvs demos generate"):
        demos.load("dexenvs/Wipe-v2")


def test_expert_imitation_error_on_its_own_heldout_demos_is_zero(report):
    """The harness rolls the held-out demos' seeds (training seeds) out for the imitation
    error; the expert is deterministic, so against its own demos the error is exactly 0."""
    from dexenvs.harness import evaluate
    from trainers.expert import ExpertPolicy

    held = demos.harness_demos(demos.load(ENV, split="heldout"))
    policy = ExpertPolicy(env_id=ENV, action_mode="joint_pos")
    result = evaluate(policy, ENV, episodes=1, demos=held)
    assert result.imitation_episodes == len(held)
    assert result.imitation_error == 0.0
    assert len(result.episodes) == 1  # the demo rollouts count in no other figure


def test_cli_generate_and_list(root, capsys):
    from dexenvs.cli import main

    assert main(["demos", "generate", "--env", "CubeGrasp", "--episodes", "1", "--seed", "0",
                 "--name", "cli"]) == 0
    out = capsys.readouterr().out
    assert "dexenvs/CubeGrasp/cli-v2: 1 episodes" in out and "0 failed episode(s) dropped" in out
    assert main(["demos", "list"]) == 0
    assert "dexenvs/CubeGrasp/cli-v2  episodes=1" in capsys.readouterr().out
    # a second run refuses to replace it, with a one-line error and exit status 2
    assert main(["demos", "generate", "--env", "CubeGrasp", "--episodes", "1", "--name",
                 "cli"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["demos"]) == 2


def test_handing_a_demonstration_over_to_a_policy(report):
    """``leaderboards.demo_handover``: the replay to the hand-over is the recorded episode, so
    freezing the expert's last targets once the cube is lifted finishes every successful
    demonstration; a policy that lets go (all joints to their lower targets) finishes none."""
    from leaderboards.demo_handover import handover

    ds = demos.load(ENV, split="all")
    still: dict = {}
    frozen = handover(ENV, None, [0.9], ds, freeze=True, drift=still)
    assert frozen[0.9] == [True] * len(ds)
    assert still == {0.9: [0.0] * len(ds)}  # freezing does not move

    class LetGo:
        def reset(self, seed=None):
            pass

        def act(self, obs):
            return -np.ones(act_dim, dtype=np.float32)

        def imagine(self, steps):  # expects the cube to stay 1 m up, wherever it is
            return {"pos": np.tile([0.0, 0.0, 1.0], (steps + 1, 1))}

    act_dim = ds[0].actions.shape[1]
    moved: dict = {}
    seen: dict = {}
    assert handover(ENV, LetGo(), [0.9], ds, drift=moved, imagined=seen) == {
        0.9: [False] * len(ds)}
    for d, (expect, path) in zip(ds, seen[0.9], strict=True):
        k = int(round(0.9 * len(d)))
        assert expect.shape == (len(d) - k + 1, 3) and path.shape == expect.shape
        np.testing.assert_array_equal(expect, np.tile([0.0, 0.0, 1.0], (len(d) - k + 1, 1)))
        np.testing.assert_allclose(path[0], d.object_pose[k, 0, :3], atol=1e-5)  # hand-over
        assert path[-1, 2] < path[0, 2] - 0.02  # let go, the cube falls
    # every step's action is -1 everywhere: the drift is the mean distance of -1 from the
    # frozen targets
    for d, m in zip(ds, moved[0.9], strict=True):
        k = int(round(0.9 * len(d)))
        assert m == pytest.approx(float(np.abs(-1.0 - d.actions[k - 1]).mean()), rel=1e-6)
    with pytest.raises(ValueError, match="0 < f < 1"):
        handover(ENV, None, [1.0], ds, freeze=True)
    with pytest.raises(ValueError, match="imagine"):
        handover(ENV, None, [0.9], ds, freeze=True, imagined={})


def test_demo_handover_command(report, capsys):
    from leaderboards.demo_handover import main

    n = len(demos.load(ENV, split="all"))
    assert main(["--env", "CubeGrasp-v2", "--split", "all", "--fractions", "0.9"]) == 0
    assert f"freeze: 0.90: {n}/{n} [100-100 %]" in capsys.readouterr().out


def test_demo_handover_compares_proposed_and_mujoco_forces(report, tmp_path, capsys):
    """``forces`` / ``--agreement``: per step after the hand-over, the (barely trained) balance
    policy's proposed force per pair and MuJoCo's: at the first step the expert's grip still
    holds the cube in MuJoCo (the thumb pushes), and the proposals carry its weight.
    ``--open-loop`` adds the policy's own plan executed without feedback."""
    import trainers
    from leaderboards.demo_handover import handover, main
    from trainers.contact_gn.agreement import agreement_stats

    policy = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                           hidden=(8,), test_rollouts=2, balance=True).fit(
        ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    ds = demos.load(ENV, split="all")[:1]
    pushed: dict = {}
    handover(ENV, policy, [0.9], ds, forces=pushed)
    names, prop, sim = pushed[0.9]
    steps = len(ds[0]) - int(round(0.9 * len(ds[0])))
    assert names == [*policy.links, "table"]
    assert np.shape(prop) == np.shape(sim) == (steps, len(names), 3)
    assert np.linalg.norm(sim[0][names.index("rh_thdistal")]) > 0.3
    np.testing.assert_allclose(np.sum(prop[0], 0)[2], 0.070875 * 9.81, rtol=0.2)
    stats = agreement_stats(names, np.array(prop), np.array(sim))
    assert stats["steps"] == steps and 0.0 <= stats["pairs"]["rh_thdistal"][
        "contact_agreement"] <= 1.0
    with pytest.raises(ValueError, match="proposes contact forces"):
        handover(ENV, None, [0.9], ds, freeze=True, forces={})
    with pytest.raises(ValueError, match="follow_plan"):
        handover(ENV, None, [0.9], ds, freeze=True, open_loop=True)
    path = policy.save(tmp_path / "p")
    assert main(["--env", "CubeGrasp-v2", "--split", "all", "--episodes", "1",
                 "--fractions", "0.9", "--agreement", "--open-loop", "--policy",
                 str(path)]) == 0
    text = capsys.readouterr().out
    assert "forces per pair" in text and "rh_thdistal:" in text and "table:" in text
    assert f"{path} (open loop): 0.90:" in text


def test_replay_yields_the_recorded_states_and_checks_them(report):
    import dataclasses

    demo = demos.load(ENV, split="all")[0]
    env = gym.make(ENV, action_mode="joint_pos")
    try:
        seen = [(k, obs.copy()) for k, obs in demos.replay(env, demo)]
        assert [k for k, _ in seen] == list(range(len(demo) + 1))
        for k, obs in seen:
            np.testing.assert_array_equal(obs, demo.observations[k])
        assert [k for k, _ in demos.replay(env, demo, steps=3)] == [0, 1, 2, 3]
        moved = demo.object_pose.copy()
        moved[5, 0, 0] += 1e-4
        with pytest.raises(ValueError, match="does not reproduce it.*step 5"):
            list(demos.replay(env, dataclasses.replace(demo, object_pose=moved)))
        with pytest.raises(ValueError, match="steps"):
            list(demos.replay(env, demo, steps=len(demo) + 1))
    finally:
        env.close()


def test_template_hold_states_and_run(report, tmp_path, capsys):
    import json

    from leaderboards.template_hold import demo_states, main, run
    from trainers.contact_gn.trainer import LINKS

    ds = demos.load(ENV, split="all")
    states = demo_states(ENV, ds, 85, LINKS["CubeGrasp"])
    n, k = len(ds), len(LINKS["CubeGrasp"]) + 1
    assert states["qpos"].shape[0] == n and states["forces"].shape == (n, k, 3)
    # the states are the recorded ones at step 85 (the recording holds xpos, which lags qpos
    # by the last physics substep), and the cube is held: no table contact
    for d, qpos in zip(ds, states["qpos"], strict=True):
        np.testing.assert_allclose(qpos[states["template"].object_qpos:][:3],
                                   d.object_pose[85, 0, :3], atol=1e-4)
        assert np.abs(qpos[states["template"].object_qpos:][:3]
                      - d.object_pose[84, 0, :3]).max() > 1e-4
    assert not states["touching"][:, -1].any() and states["touching"][:, :-1].any()
    res = run(states, starts=("network", "bare", "expert"), solver="gn", iterations=2,
              cg_iterations=5, horizon=3)
    for start in ("network", "bare", "expert"):  # Levenberg-Marquardt keeps no step that fails
        assert res[start]["after"]["loss"] <= res[start]["before"]["loss"]
    # the expert's balanced contacts hold the cube over 3 steps; the network start's does not
    # carry it the same way (its support is the table, 8 cm below)
    assert abs(res["expert"]["before"]["height_change"]) < 2e-3
    assert res["expert"]["before"]["vertical_force"][-1] == 0.0
    assert res["network"]["before"]["vertical_force"][-1] > 0.5
    assert set(res["expert"]["before"]["gradient"]) == {"joint_velocities", "points", "forces"}
    assert res["network"]["before"]["gradient"]["forces"] > 0.0
    # the bare start proposes no force: free fall, g dt^2 h (h + 1) / 2 over h = 3 steps
    # (less the demonstration's vertical velocity, a few cm/s at most)
    assert res["bare"]["before"]["vertical_force"] == [0.0] * k
    assert abs(-res["bare"]["before"]["height_change"] - 9.81 * 0.04 ** 2 * 6) < 0.006
    with pytest.raises(ValueError, match="step"):
        demo_states(ENV, ds, 10_000, LINKS["CubeGrasp"])
    with pytest.raises(ValueError, match="starts"):
        run(states, starts=("random",))
    out = tmp_path / "hold.json"
    assert main(["--env", "CubeGrasp-v2", "--split", "all", "--iterations", "1", "--horizon",
                 "2", "--starts", "expert", "--at-rest", "--dt", "0.01", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"{n} states at step 85" in text and "expert optimised" in text
    assert "horizon 2 x 0.01 s" in text
    with pytest.raises(SystemExit):
        main(["--env", "CubeGrasp-v2", "--split", "all", "--dt", "0"])
    assert "--dt must be > 0" in capsys.readouterr().err
    # at rest, the expert's balanced contacts do not move the cube at all
    assert "object at rest" in text and "object height +0.0 cm, farthest 0.0 cm" in text
    saved = json.loads(out.read_text())
    assert saved["states"] == n and set(saved["results"]) == {"expert"}


def test_template_hold_rolls_a_trained_policy_out(report, tmp_path, capsys):
    """``--policy``: a (barely trained) balance policy rolled out in its template from the
    lifted cube: per step and pair a gap and a force; the forces it proposes carry the
    cube's weight (its wrench), and the lifted cube's table pair is far below it."""
    import trainers
    from leaderboards.template_hold import demo_states, main, policy_pairs
    from trainers.contact_gn.trainer import LINKS

    policy = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                           hidden=(8,), test_rollouts=2, balance=True).fit(
        ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    ds = demos.load(ENV, split="all")
    states = demo_states(ENV, ds, 85, LINKS["CubeGrasp"])
    pairs = policy_pairs(policy, states, 3, ENV)
    n, k = len(ds), len(LINKS["CubeGrasp"]) + 1
    assert pairs["gaps"].shape == (3, n, k) and pairs["forces"].shape == (3, n, k, 3)
    assert pairs["height"].shape == (4, n) and np.all(pairs["height"][0] == 0.0)
    assert np.all(pairs["gaps"][0, :, -1] > 0.05)  # the table, 8 cm and more below
    weight = 0.070875 * 9.81
    np.testing.assert_allclose(pairs["forces"][0, ..., 2].sum(-1), weight, rtol=0.2)
    path = policy.save(tmp_path / "p")
    assert main(["--env", "CubeGrasp-v2", "--split", "all", "--horizon", "5",
                 "--policy", str(path)]) == 0
    text = capsys.readouterr().out
    assert "step  4: object" in text and "gap mm" in text and "end: object" in text
    with pytest.raises(ValueError, match="horizon"):
        policy_pairs(policy, states, 0, ENV)
