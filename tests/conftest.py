import os

# Offscreen rendering for the render checks; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")


import pytest  # noqa: E402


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
