"""Task families. Each file defines one :class:`~dexenvs.core.task.Task` subclass.

This module stays import-light (no mujoco, no task modules) because ``import dexenvs`` reads
:data:`TASKS` to register every environment id.
"""

from __future__ import annotations

import importlib
import inspect
from typing import TYPE_CHECKING, Any, NamedTuple

if TYPE_CHECKING:
    from dexenvs.core.task import Task


class TaskEntry(NamedTuple):
    env_name: str  # the registered id is f"dexenvs/{env_name}-v{version}"
    module: str
    cls: str
    kwargs: dict[str, Any]
    max_episode_steps: int
    version: int = 0


#: task name -> registration entry; ``dexenvs/__init__.py`` registers one id per entry.
TASKS: dict[str, TaskEntry] = {
    "cube_grasp": TaskEntry("CubeGrasp", "dexenvs.tasks.cube_grasp", "CubeGrasp", {}, 100, 2),
    "cube_reorient": TaskEntry("CubeReorient", "dexenvs.tasks.cube_reorient", "CubeReorient",
                               {}, 100, 1),
    "cube_flip_x": TaskEntry("CubeFlipX", "dexenvs.tasks.cube_reorient", "CubeFlip",
                             {"axis": "x"}, 100, 1),
    "cube_flip_y": TaskEntry("CubeFlipY", "dexenvs.tasks.cube_reorient", "CubeFlip",
                             {"axis": "y"}, 100, 1),
    "cube_flip_z": TaskEntry("CubeFlipZ", "dexenvs.tasks.cube_reorient", "CubeFlip",
                             {"axis": "z"}, 100, 1),
    "cube_two_finger": TaskEntry("CubeTwoFinger", "dexenvs.tasks.cube_two_finger",
                                 "CubeTwoFinger", {}, 100, 1),
    "wheel_turn": TaskEntry("WheelTurn", "dexenvs.tasks.wheel_turn", "WheelTurn", {}, 150, 1),
    "bottle_open": TaskEntry("BottleOpen", "dexenvs.tasks.bottle_open", "BottleOpen", {}, 400, 2),
    "bottle_cap": TaskEntry("BottleCap", "dexenvs.tasks.bottle_cap", "BottleCap", {}, 300, 2),
    "pick_place": TaskEntry("PickPlace", "dexenvs.tasks.pick_place", "PickPlace", {}, 200, 2),
    "wipe": TaskEntry("Wipe", "dexenvs.tasks.wipe", "Wipe", {}, 300, 2),
}


def task_class(name: str) -> type[Task]:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    entry = TASKS[name]
    return getattr(importlib.import_module(entry.module), entry.cls)


def make_task(name: str, **kwargs: Any) -> Task:
    """A fresh task instance by name (no state is shared between envs)."""
    cls = task_class(name)
    fixed = TASKS[name].kwargs
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    valid = [p for p, prm in inspect.signature(cls.__init__).parameters.items()
             if p != "self" and p not in fixed and prm.kind in kinds]
    for key in kwargs:
        if key in fixed:
            raise ValueError(f"task {name!r}: {key}={fixed[key]!r} is fixed by its env id")
        if key not in valid:
            raise ValueError(f"task {name!r} got an unknown keyword argument {key!r}; valid: "
                             f"{', '.join(valid) if valid else 'none'}")
    return cls(**{**fixed, **kwargs})
