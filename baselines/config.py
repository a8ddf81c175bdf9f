"""Per-task default hyperparameters of the RL baselines, read from ``baselines/configs/``.

One TOML file per trainer (``sb3_ppo.toml``, ``sb3_sac.toml``, ``sb3_td3.toml``,
``sb3_her.toml``, ``torchrl_ppo.toml``). Each has a ``[default]`` table and one table per task
family named like the env id without namespace and version (``[CubeGrasp]``,
``[CubeReorient]``, ...). A task's values are ``default`` updated by its own table, so a task
table lists only what differs. Every table may carry a ``source`` string saying where its
values come from (tuned here, or taken from a known-good setting on a similar task); it is
documentation and never reaches the trainer.

A trainer config field left at ``None`` takes the file's value for the task being trained;
a value given explicitly (``dexenvs train ... learning_rate=1e-4``) wins. The resolved config
is what the policy folder and the result record, so a leaderboard row shows exactly the values
it was trained with.
"""

from __future__ import annotations

import dataclasses
import sys
from functools import cache
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
DOC_KEYS = ("source",)


def task_name(env_id: str) -> str:
    """``"dexenvs/CubeGrasp-v2"`` -> ``"CubeGrasp"``."""
    return env_id.rsplit("/", maxsplit=1)[-1].rsplit("-v", 1)[0]


def config_path(trainer: str) -> Path:
    return CONFIG_DIR / f"{trainer}.toml"


@cache
def read(trainer: str) -> dict[str, dict[str, Any]]:
    """The tables of ``configs/<trainer>.toml`` (ValueError if missing or malformed)."""
    path = config_path(trainer)
    if not path.is_file():
        raise ValueError(f"no hyperparameter file for trainer {trainer!r}: expected {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path} is not valid TOML: {e}") from None
    if "default" not in data:
        raise ValueError(f"{path} needs a [default] table")
    for name, table in data.items():
        if not isinstance(table, dict):
            raise ValueError(f"{path}: top-level key {name!r} must be a table ([{name}])")
    return data


def values(trainer: str, env_id: str) -> dict[str, Any]:
    """The merged ``default`` + task table for ``env_id`` (documentation keys dropped)."""
    data = read(trainer)
    merged = dict(data["default"])
    merged.update(data.get(task_name(env_id), {}))
    return {k: v for k, v in merged.items() if k not in DOC_KEYS}


def check_file(trainer: str, config_cls: type) -> None:
    """Every key in every table of the trainer's file must be a field of ``config_cls``, and
    every task table must name a registered task family."""
    from dexenvs.tasks import TASKS

    known = {f.name for f in dataclasses.fields(config_cls)}
    families = {entry.env_name for entry in TASKS.values()}
    for table, entries in read(trainer).items():
        unknown = sorted(set(entries) - known - set(DOC_KEYS))
        if unknown:
            raise ValueError(f"{config_path(trainer)} [{table}] names unknown field"
                             f"{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; "
                             f"{config_cls.__name__} has: {', '.join(sorted(known))}")
        if table != "default" and table not in families:
            raise ValueError(f"{config_path(trainer)} has a table [{table}] for no task; "
                             f"tasks: {', '.join(sorted(families))}")


def resolve(config, trainer: str, env_id: str, optional: frozenset[str] = frozenset()):
    """``config`` with every ``None`` field filled from the file's values for ``env_id``.

    Fields in ``optional`` may stay None when the file does not set them; any other field
    left None raises ValueError naming the file and table to add it to."""
    check_file(trainer, type(config))
    file_values = values(trainer, env_id)
    hints = {f.name: f for f in dataclasses.fields(config)}
    updates: dict[str, Any] = {}
    for name in hints:
        if getattr(config, name) is not None:
            continue
        if name in file_values:
            value = file_values[name]
            if isinstance(value, list):
                value = tuple(value)
            updates[name] = value
        elif name not in optional:
            raise ValueError(f"trainer {trainer!r}: field {name!r} is not set and "
                             f"{config_path(trainer)} gives no value for it in [default] or "
                             f"[{task_name(env_id)}]")
    return dataclasses.replace(config, **updates)
