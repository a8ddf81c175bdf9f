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
