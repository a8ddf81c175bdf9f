import os

# Offscreen rendering for the render checks; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def hand_model():
    """``(model, joints)``: CubeTwoFinger-v1's MjModel (reset with seed 0) and the Shadow
    hand's joint names, for template models built by hand."""
    import gymnasium as gym

    import dexenvs  # noqa: F401

    env = gym.make("dexenvs/CubeTwoFinger-v1")
    env.reset(seed=0)
    m = env.unwrapped.model
    yield m, [m.joint(j).name for j in range(m.njnt) if m.joint(j).name.startswith("rh_")]
    env.close()


@pytest.fixture(scope="module")
def two_finger_env():
    """CubeTwoFinger-v1 reset with seed 0 (the unwrapped env), for templates bound to it;
    closed after the module."""
    import gymnasium as gym

    import dexenvs  # noqa: F401

    env = gym.make("dexenvs/CubeTwoFinger-v1")
    env.reset(seed=0)
    try:
        yield env.unwrapped
    finally:
        env.close()


@pytest.fixture(scope="module")
def scene(request):
    """``(env, template, state)`` for the contact_gn tests: the requesting module's ``ENV``
    reset with seed 3, its contact_gn template model (the task's contact links) and the
    template state at that reset."""
    pytest.importorskip("torch")
    import gymnasium as gym

    import dexenvs  # noqa: F401
    from trainers.contact_gn.trainer import DEFAULT_LINKS, LINKS, _task_name, template_for

    env_id = request.module.ENV
    env = gym.make(env_id)
    env.reset(seed=3)
    u = env.unwrapped
    t = template_for(u, LINKS.get(_task_name(env_id), DEFAULT_LINKS), "float64")
    state = t.initial_state(u.data.qpos[None], u.data.qvel[None])
    yield env, t, state
    env.close()


@pytest.fixture
def reloaded(tmp_path):
    """A function ``(policy, env_id, check=None) -> (loaded policy, its forces)``: save a
    trained contact_gn ``policy``, load it back, and assert that both propose the same forces
    at their first act in the env reset with seed 0; ``check(loaded)`` runs while that env is
    still open (the policy bound to it)."""
    import gymnasium as gym
    import numpy as np

    import trainers

    def run(policy, env_id, check=None):
        loaded = trainers.load_policy(policy.save(tmp_path / "p"))
        env = gym.make(env_id)
        try:
            env.reset(seed=0)
            loaded.bind(env.unwrapped)
            assert np.all(np.isfinite(loaded.act(None)))
            forces = loaded.last_forces
            policy.bind(env.unwrapped)
            policy.reset()
            env.reset(seed=0)
            policy.act(None)
            np.testing.assert_allclose(forces, policy.last_forces, atol=1e-12)
            if check is not None:
                check(loaded)
        finally:
            env.close()
        return loaded, forces

    return run


@pytest.fixture
def tiny_reloaded(tmp_path):
    """A function ``(**options) -> (policy, loaded)``: a contact_gn policy of ``options``
    trained for 2 s on CubeTwoFinger-v1 (Adam, a tiny network, 2-step rollouts), and the same
    policy saved and loaded back."""
    import trainers

    def run(**options):
        policy = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2,
                               hidden=(8,), test_rollouts=2, **options).fit(
            "dexenvs/CubeTwoFinger-v1", trainers.Budget(seconds=2), seed=0, progress=False)
        policy.save(tmp_path / "p")
        return policy, trainers.load_policy(tmp_path / "p")

    return run


@pytest.fixture
def acts():
    """A function ``(policy, steps=3, each=None)``: bind ``policy`` to CubeTwoFinger-v1 reset
    with seed 1 and let it act ``steps`` times, asserting each action's shape and range;
    ``each(policy, action)`` runs on every action before the env steps with it."""
    import gymnasium as gym
    import numpy as np

    def run(policy, steps: int = 3, each=None):
        env = gym.make("dexenvs/CubeTwoFinger-v1")
        try:
            obs, _ = env.reset(seed=1)
            policy.bind(env.unwrapped)
            policy.reset(1)
            for _ in range(steps):
                action = policy.act(obs)
                assert action.shape == env.action_space.shape and np.all(np.abs(action) <= 1.0)
                if each is not None:
                    each(policy, action)
                obs, *_ = env.step(action)
        finally:
            env.close()

    return run


@pytest.fixture
def refused():
    """A function ``(penalty=True, **option)``: assert that contact_gn refuses ``option`` with
    ``contact_model="penalty"`` (unless ``penalty=False``) and on WheelTurn's hinged wheel,
    each with a reason."""
    import trainers

    def check(penalty: bool = True, **option):
        if penalty:
            with pytest.raises(ValueError, match="proposes none"):
                trainers.make("contact_gn", contact_model="penalty", **option)
        hinged = trainers.make("contact_gn", solver="adam", pool=2, batch=1, horizon=1,
                               hidden=(4,), test_rollouts=1, **option)
        with pytest.raises(ValueError, match="hinge"):
            hinged.fit("dexenvs/WheelTurn-v1", trainers.Budget(seconds=1), seed=0,
                       progress=False)

    return check


@pytest.fixture
def deployed():
    """A context manager ``(policy, env_id, steps=3)``: bind a contact_gn ``policy`` to a fresh
    env reset with seed 0, act and step ``steps`` times, and yield the unwrapped env (closed
    on exit)."""
    import contextlib

    import gymnasium as gym

    @contextlib.contextmanager
    def run(policy, env_id, steps: int = 3):
        env = gym.make(env_id)
        try:
            env.reset(seed=0)
            policy.bind(env.unwrapped)
            for _ in range(steps):
                env.step(policy.act(None))
            yield env.unwrapped
        finally:
            env.close()

    return run
