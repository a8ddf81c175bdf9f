"""dexenvs: dexterous Shadow-hand manipulation environments on MuJoCo.

Importing the package registers every environment id with Gymnasium (one loop over the task
table) and does nothing else: no torch, no MuJoCo model compiled, nothing touched on disk::

    import gymnasium as gym
    import dexenvs  # noqa: F401

    env = gym.make("dexenvs/CubeGrasp-v2", render_mode="rgb_array")

``ENV_IDS`` lists the registered ids, read back from Gymnasium's registry.

On Linux without a display, ``MUJOCO_GL`` defaults to ``egl`` (offscreen rendering) unless it is
already set; this only takes effect when dexenvs is imported before mujoco.
"""

from __future__ import annotations

import os
import sys

if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                             or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from dexenvs.tasks import TASKS  # noqa: E402

__version__ = "0.1.0"
NAMESPACE = "dexenvs"


def _register_all() -> None:
    for task_name, entry in TASKS.items():
        env_id = f"{NAMESPACE}/{entry.env_name}-v{entry.version}"
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point="dexenvs.core.env:DexEnv",
                     kwargs={"task": task_name}, max_episode_steps=entry.max_episode_steps)


_register_all()

#: Every registered dexenvs id, derived from Gymnasium's registry (never a hand-kept list).
ENV_IDS: tuple[str, ...] = tuple(sorted(k for k in gym.registry if k.startswith(f"{NAMESPACE}/")))

__all__ = ["ENV_IDS", "NAMESPACE", "__version__"]
