"""The trainer API: policies, policy folders (checkpoints), the ``Trainer`` base class and the
registry that ``dexenvs train --trainer NAME`` reads.

A **policy** maps observations to actions in ``[-1, 1]`` for one env id and action mode, and
saves to a folder (:func:`save_checkpoint`)::

    <folder>/manifest.json   format, format_version, trainer, config, env_id, env_kwargs,
                             action_mode, versions, created (ISO UTC), weights {file, sha256}, extra
    <folder>/weights.npz     the arrays, written with ``np.savez`` and read with
                             ``allow_pickle=False``

Loading never runs code from the folder: the manifest is JSON, the arrays are plain npz and
their sha256 is checked against the manifest. Every problem with a folder raises
:class:`CheckpointError` saying what is wrong and what was expected. A folder is written into
a temporary folder beside its final path and renamed into place, so a crash mid-save leaves
the previous folder (if any) intact and nothing half-written under the final name.

A **trainer** subclasses :class:`Trainer`, names a frozen config dataclass (every field with a
default and a docstring right under it) and a policy class, and implements ``_setup``,
``_update`` and ``_policy`` (plus ``_state``/``_load_state`` to support resume). The base class
owns the loop: the budget (wall-clock seconds and/or env steps), progress output, the callback,
periodic checkpoints and resume. ``@register`` adds it to the registry.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import inspect
import json
import logging
import math
import os
import platform
import re
import shutil
import sys
import tempfile
import textwrap
import time
import types
import typing
import zipfile
from collections.abc import Callable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol, Union, runtime_checkable

import numpy as np

logger = logging.getLogger("trainers")

FORMAT = "dexenvs-policy"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
WEIGHTS = "weights.npz"
#: Trainers draw every env seed below this; evaluation seeds (``dexenvs.harness.EVAL_SEEDS``)
#: are >= it, so no policy is ever scored on a seed it was trained on.
TRAINING_SEED_LIMIT = 1_000_000
#: Entry-point group through which installed packages can add trainers to the registry.
ENTRY_POINT_GROUP = "dexenvs.trainers"

_clock = time.perf_counter  # module attribute so tests can drive the loop with a fake clock
_NAME_RE = re.compile(r"^[a-z][a-z0-9_\-]*$")
_KEY_RE = re.compile(r"^[A-Za-z0-9_.\-/]+$")
_REQUIRED = {"trainer": str, "config": dict, "env_id": str, "env_kwargs": dict,
             "action_mode": str, "weights": dict}


class CheckpointError(ValueError):
    """A policy folder or training checkpoint is missing, corrupt, or not what was asked for."""


# ---------------------------------------------------------------------------------- budget
@dataclasses.dataclass(frozen=True)
class Budget:
    """How long a trainer may train: wall-clock ``seconds`` and/or environment ``steps``.

    At least one must be set; training stops at whichever runs out first. On resume the budget
    counts the steps and seconds already spent in the checkpoint (it is a total, so rerunning
    the same command after a crash finishes the same run)."""

    seconds: float | None = None
    """Wall-clock limit in seconds (> 0), or None for no time limit."""
    steps: int | None = None
    """Environment-step limit (> 0), or None for no step limit."""

    def __post_init__(self) -> None:
        if self.seconds is None and self.steps is None:
            raise ValueError("Budget needs seconds and/or steps; got neither "
                             "(e.g. Budget(seconds=600) or Budget(steps=100_000))")
        if self.seconds is not None:
            s = self.seconds
            if isinstance(s, bool) or not isinstance(s, int | float | np.integer | np.floating) \
                    or not math.isfinite(s) or s <= 0:
                raise ValueError(f"Budget.seconds must be a finite number > 0 or None; "
                                 f"got {s!r}")
            object.__setattr__(self, "seconds", float(s))
        if self.steps is not None:
            n = self.steps
            if isinstance(n, bool) or not isinstance(n, int | np.integer) or n <= 0:
                raise ValueError(f"Budget.steps must be an int > 0 or None; got {n!r}")
            object.__setattr__(self, "steps", int(n))

    def spent(self, steps: int, seconds: float) -> bool:
        """True once ``steps`` env steps or ``seconds`` wall seconds reach the budget."""
        return ((self.steps is not None and steps >= self.steps)
                or (self.seconds is not None and seconds >= self.seconds))

    def fraction(self, steps: int, seconds: float) -> float:
        """How much of the budget is used, in [0, 1] (the larger of the two fractions)."""
        parts = []
        if self.steps is not None:
            parts.append(steps / self.steps)
        if self.seconds is not None:
            parts.append(seconds / self.seconds)
        return min(1.0, max(parts))

    def to_dict(self) -> dict:
        return {"seconds": self.seconds, "steps": self.steps}



# ---------------------------------------------------------------------------------- policy
@runtime_checkable
class Policy(Protocol):
    """What the harness needs from a policy."""

    action_mode: str
    env_id: str
    env_kwargs: dict

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, obs) -> np.ndarray: ...

    def save(self, path) -> Path: ...


class BasePolicy:
    """A policy that saves to and loads from a policy folder.

    Subclasses implement :meth:`reset`, :meth:`act`, :meth:`_arrays` (the weights) and
    :meth:`_from_checkpoint`; :meth:`_extra` adds JSON data to the manifest. ``trainer`` is
    filled in by :func:`register` from the trainer whose ``policy_class`` this is.

    Attributes every policy carries: ``env_id``, ``env_kwargs`` (without ``action_mode``),
    ``action_mode``, ``trainer``, ``config`` (the trainer config as a JSON dict) and ``usage``
    (``{"env_steps", "wall_seconds", "cpu_threads"}`` of the training run, or None)."""

    trainer: ClassVar[str | None] = None

    def __init__(self, *, env_id: str, action_mode: str, env_kwargs: Mapping | None = None,
                 config: Mapping | None = None, usage: Mapping | None = None) -> None:
        self.env_id = env_id
        self.action_mode = action_mode
        self.env_kwargs = dict(env_kwargs or {})
        self.config = dict(config or {})
        self.usage = dict(usage) if usage is not None else None

    # -- to implement
    def reset(self, seed: int | None = None) -> None:
        raise NotImplementedError

    def act(self, obs) -> np.ndarray:
        raise NotImplementedError

    def _arrays(self) -> dict[str, np.ndarray]:
        """The weights to save (plain numeric arrays)."""
        raise NotImplementedError

    def _extra(self) -> dict:
        """JSON-serialisable data saved in the manifest's ``extra`` (besides ``usage``)."""
        return {}

    @classmethod
    def _from_checkpoint(cls, manifest: dict, arrays: dict[str, np.ndarray]) -> BasePolicy:
        """Build the policy from a loaded manifest and its arrays."""
        raise NotImplementedError

    # -- provided
    @staticmethod
    def _common(manifest: dict) -> dict:
        """The keyword arguments of :class:`BasePolicy` read back from a manifest."""
        return {"env_id": manifest["env_id"], "action_mode": manifest["action_mode"],
                "env_kwargs": manifest["env_kwargs"], "config": manifest["config"],
                "usage": manifest.get("extra", {}).get("usage")}

    def _checkpoint_kwargs(self) -> dict:
        if self.trainer is None:
            raise TypeError(f"{type(self).__name__}.trainer is not set; register the trainer "
                            "whose policy_class it is (@trainers.register)")
        extra = dict(self._extra())
        if self.usage is not None:
            extra["usage"] = dict(self.usage)
        return {"trainer": self.trainer, "config": self.config, "env_id": self.env_id,
                "env_kwargs": self.env_kwargs, "action_mode": self.action_mode,
                "arrays": self._arrays(), "extra": extra}

    def save(self, path, overwrite: bool = False) -> Path:
        """Write this policy to the folder ``path`` (atomically); returns the path."""
        return save_checkpoint(path, **self._checkpoint_kwargs(), overwrite=overwrite)

    @classmethod
    def load(cls, path) -> BasePolicy:
        """Load a policy folder written by this policy's trainer (or one of its checkpoints)."""
        manifest, arrays = load_checkpoint(path, trainer=cls.trainer)
        return cls._from_checkpoint(manifest, _policy_arrays(manifest, arrays))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(env_id={self.env_id!r}, "
                f"action_mode={self.action_mode!r})")


def _policy_arrays(manifest: dict, arrays: dict) -> dict:
    """A training checkpoint stores the policy's arrays under ``policy/``; strip the prefix."""
    if "checkpoint" not in manifest.get("extra", {}):
        return arrays
    return {k[len("policy/"):]: v for k, v in arrays.items() if k.startswith("policy/")}


# ------------------------------------------------------------------------------ checkpoints
def _versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("dexenvs", "numpy", "mujoco", "gymnasium"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            mod = sys.modules.get(pkg)
            out[pkg] = getattr(mod, "__version__", None)
    if "torch" in sys.modules:
        out["torch"] = getattr(sys.modules["torch"], "__version__", None)
    return out


def _json_dict(name: str, value: Any) -> dict:
    if not isinstance(value, Mapping):
        raise TypeError(f"{name} must be a dict, got {type(value).__name__}")
    try:
        return json.loads(json.dumps(dict(value), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be JSON-serialisable (str keys; numbers, strings, "
                        f"bools, None, lists, dicts; no NaN): {e}") from None


def _check_arrays(arrays: Mapping) -> dict[str, np.ndarray]:
    if not isinstance(arrays, Mapping):
        raise TypeError(f"arrays must be a dict of name -> np.ndarray, got "
                        f"{type(arrays).__name__}")
    out = {}
    for key, value in arrays.items():
        if not isinstance(key, str) or not _KEY_RE.match(key) \
                or any(part in ("", ".", "..") for part in key.split("/")):
            raise ValueError(f"array name {key!r} is not valid; use letters, digits and _ . - /")
        a = np.asarray(value)
        if a.dtype.hasobject or a.dtype.kind not in "biufc":
            raise TypeError(f"array {key!r} has dtype {a.dtype}; only bool, integer, float and "
                            "complex arrays can be saved (loading never unpickles)")
        out[key] = a
    return out


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_weights(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(path, *, trainer: str, config: dict, env_id: str, env_kwargs: dict,
                    action_mode: str, arrays: dict[str, np.ndarray], extra: dict | None = None,
                    overwrite: bool = False) -> Path:
    """Write a policy folder at ``path`` (see the module docstring for its layout).

    Everything is written into a temporary folder beside ``path`` and renamed into place. An
    existing ``path`` raises ``FileExistsError`` unless ``overwrite=True``, and even then only a
    policy folder (one holding ``manifest.json``) or an empty folder is replaced."""
    path = Path(path)
    for name, value in (("trainer", trainer), ("env_id", env_id), ("action_mode", action_mode)):
        if not isinstance(value, str) or not value:
            raise TypeError(f"{name} must be a non-empty str, got {value!r}")
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "trainer": trainer,
        "config": _json_dict("config", config), "env_id": env_id,
        "env_kwargs": _json_dict("env_kwargs", env_kwargs), "action_mode": action_mode,
        "versions": _versions(),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "weights": {"file": WEIGHTS, "sha256": None},
        "extra": _json_dict("extra", extra or {}),
    }
    arrays = _check_arrays(arrays)
    _check_target(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        _write_weights(tmp / WEIGHTS, arrays)
        manifest["weights"]["sha256"] = _sha256(tmp / WEIGHTS)
        text = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
        with open(tmp / MANIFEST, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; give the usual permissions
        _fsync_dir(tmp)
        _move_into_place(tmp, path, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(path.parent)
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_target(path: Path, overwrite: bool) -> None:
    if not (path.exists() or path.is_symlink()):
        return
    if not overwrite:
        raise FileExistsError(f"{path} already exists; pass overwrite=True to replace it or "
                              "choose another path")
    if not path.is_dir() or path.is_symlink():
        raise FileExistsError(f"{path} exists and is not a folder; refusing to replace it")
    if not (path / MANIFEST).is_file() and any(path.iterdir()):
        raise FileExistsError(f"{path} exists and is not a policy folder (no {MANIFEST}); "
                              "refusing to replace it")


def _move_into_place(tmp: Path, path: Path, overwrite: bool) -> None:
    _check_target(path, overwrite)
    if not path.exists():
        os.rename(tmp, path)
        return
    # POSIX cannot rename a folder over a non-empty one: move the old one aside first, and put
    # it back if the second rename fails.
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
    os.rmdir(old)
    os.rename(path, old)
    try:
        os.rename(tmp, path)
    except BaseException:
        os.rename(old, path)
        raise
    shutil.rmtree(old, ignore_errors=True)


def read_manifest(path) -> dict:
    """The validated manifest of a policy folder (weights not read); raises CheckpointError."""
    path = Path(path)
    expected = (f"expected a policy folder written by save_checkpoint ({MANIFEST} + "
                f"{WEIGHTS})")
    if not path.exists():
        raise CheckpointError(f"no policy folder at {path}; {expected}")
    if not path.is_dir():
        raise CheckpointError(f"{path} is a file, not a folder; {expected}")
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise CheckpointError(f"{path} has no {MANIFEST}; {expected} (a save that crashed "
                              "leaves no folder under the final name, so this is not one)")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{mpath} is not valid JSON ({e}); the folder is corrupt") from None
    if not isinstance(manifest, dict):
        raise CheckpointError(f"{mpath} holds a JSON {type(manifest).__name__}, expected an "
                              "object")
    if manifest.get("format") != FORMAT:
        raise CheckpointError(f"{mpath} has format {manifest.get('format')!r}, expected "
                              f"{FORMAT!r}; this is not a dexenvs policy folder")
    version = manifest.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise CheckpointError(f"{mpath} has format_version {version!r}, expected an int "
                              f"from 1 to {FORMAT_VERSION}")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{path} was written in policy format version {version}, newer "
                              f"than this dexenvs reads (up to {FORMAT_VERSION}); upgrade "
                              "dexenvs to load it")
    for key, kind in _REQUIRED.items():
        if not isinstance(manifest.get(key), kind):
            raise CheckpointError(f"{mpath}: field {key!r} must be a JSON "
                                  f"{'string' if kind is str else 'object'}, got "
                                  f"{manifest.get(key)!r}")
    manifest.setdefault("extra", {})
    if not isinstance(manifest["extra"], dict):
        raise CheckpointError(f"{mpath}: field 'extra' must be a JSON object")
    weights = manifest["weights"]
    file, sha = weights.get("file"), weights.get("sha256")
    if not isinstance(file, str) or not file or Path(file).name != file or file in (".", ".."):
        raise CheckpointError(f"{mpath}: weights.file must be a file name inside the folder, "
                              f"got {file!r}")
    if not isinstance(sha, str) or not re.fullmatch(r"[0-9a-f]{64}", sha):
        raise CheckpointError(f"{mpath}: weights.sha256 must be 64 hex digits, got {sha!r}")
    return manifest


def load_checkpoint(path, trainer: str | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """Read a policy folder: ``(manifest, arrays)``.

    Raises :class:`CheckpointError` for a missing or corrupt manifest, another format, a newer
    format_version, another trainer (when ``trainer`` is given) and missing or corrupt weights
    (sha256 mismatch, unreadable npz, pickled objects)."""
    path = Path(path)
    manifest = read_manifest(path)
    if trainer is not None and manifest["trainer"] != trainer:
        raise CheckpointError(f"{path} holds a policy of trainer {manifest['trainer']!r}, "
                              f"expected {trainer!r}")
    wpath = path / manifest["weights"]["file"]
    if not wpath.is_file():
        raise CheckpointError(f"{path} has no weights file {wpath.name!r} (named in "
                              f"{MANIFEST}); the folder is incomplete")
    sha = _sha256(wpath)
    if sha != manifest["weights"]["sha256"]:
        raise CheckpointError(f"{wpath} is corrupt or was changed after saving: its sha256 is "
                              f"{sha}, {MANIFEST} expects {manifest['weights']['sha256']}")
    try:
        with open(wpath, "rb") as f:  # our own handle: np.load leaks its own on a bad zip
            npz = np.load(f, allow_pickle=False)
            if not isinstance(npz, np.lib.npyio.NpzFile):
                raise ValueError(f"it holds a single {type(npz).__name__}, not an npz archive")
            with npz:
                arrays = {k: npz[k] for k in npz.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise CheckpointError(f"{wpath} cannot be read as plain numeric arrays ({e}); "
                              "expected an npz written by np.savez without object "
                              "arrays") from None
    return manifest, arrays


def load_policy(path) -> Policy:
    """Load any policy folder (or training checkpoint): reads the manifest's trainer and hands
    the folder to that trainer's policy class."""
    manifest = read_manifest(path)
    cls = _lookup(manifest["trainer"], CheckpointError,
                  f"{path} was written by trainer {manifest['trainer']!r}, which is not "
                  "registered")
    return cls.policy_class.load(path)


def latest_checkpoint(out) -> Path | None:
    """The checkpoint with the most env steps under ``out/checkpoints`` (None if none)."""
    root = Path(out) / "checkpoints"
    if not root.is_dir():
        return None
    found = sorted(p for p in root.glob("step-*") if p.is_dir() and (p / MANIFEST).is_file())
    return found[-1] if found else None


# ---------------------------------------------------------------------------------- trainer
class Trainer:
    """Base class of every trainer (template method).

    A subclass sets ``name``, ``Config`` (a frozen dataclass; every field has a default and a
    docstring string literal right under it) and ``policy_class`` (a :class:`BasePolicy`
    subclass), and implements:

    * ``_setup(env_id, seed)``: build envs, networks, optimisers (``self.env_kwargs``,
      ``self.config``, ``self.rng`` and :meth:`make_env` are ready).
    * ``_update() -> int``: one chunk of training; returns the env steps it took. It should
      take at most ``self.remaining_steps`` steps (None: no step budget) so that a step budget
      is honoured exactly; ``self.remaining_seconds`` is the wall-clock budget left (None: no
      time budget), for updates long enough to need stopping early. It may put numbers into
      ``self.metrics`` for the progress output.
    * ``_policy() -> BasePolicy``: the current policy (build it with ``**self.policy_info()``).
    * ``_state() -> (arrays, meta)`` and ``_load_state(arrays, meta)``: everything needed to
      continue training (optimiser state, RNG state, buffers); without them checkpoints hold
      the policy only and ``resume=`` is refused.
    * ``_done() -> bool`` (optional): True when the trainer has nothing left to do.
    * ``_teardown()`` (optional): release worker processes or envs made by ``_setup``.
    """

    name: ClassVar[str]
    Config: ClassVar[type]
    policy_class: ClassVar[type[BasePolicy]]

    def __init__(self, config=None, **overrides) -> None:
        cls = type(self)
        if config is None:
            config = cls.Config()
        elif isinstance(config, Mapping):
            config = _make_config(cls, dict(config))
        elif not isinstance(config, cls.Config):
            raise TypeError(f"config for trainer {cls.name!r} must be a {cls.Config.__name__} "
                            f"or a dict, got {type(config).__name__}")
        if overrides:
            _check_keys(cls, overrides)
            config = dataclasses.replace(config, **_coerce_all(cls, overrides))
        self.config = config
        self.usage: dict = {"env_steps": 0, "wall_seconds": 0.0, "cpu_threads": 0}
        self.metrics: dict[str, float] = {}
        self.env_id: str | None = None
        self.env_kwargs: dict = {}
        self.seed: int = 0
        self.rng: np.random.Generator = np.random.default_rng(0)
        self.remaining_steps: int | None = None
        self.remaining_seconds: float | None = None

    # -- to implement
    def _setup(self, env_id: str, seed: int) -> None:
        raise NotImplementedError

    def _update(self) -> int:
        raise NotImplementedError

    def _policy(self) -> BasePolicy:
        raise NotImplementedError

    def _state(self) -> tuple[dict[str, np.ndarray], dict]:
        raise NotImplementedError

    def _load_state(self, arrays: dict[str, np.ndarray], meta: dict) -> None:
        raise NotImplementedError

    def _done(self) -> bool:
        return False

    def _teardown(self) -> None:
        """Release what ``_setup`` made (worker processes, envs); called once after the
        loop, also after an error or Ctrl-C (the final checkpoint is written first)."""

    # -- helpers for subclasses
    @property
    def resumable(self) -> bool:
        cls = type(self)
        return cls._state is not Trainer._state and cls._load_state is not Trainer._load_state

    def config_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self.config)))

    def action_mode(self) -> str:
        return getattr(self.config, "action_mode", "joint_pos")

    def make_env(self, **kwargs):
        """``gym.make(env_id, action_mode=<config's>, **env_kwargs, **kwargs)``."""
        import gymnasium as gym

        return gym.make(self.env_id, action_mode=self.action_mode(),
                        **{**self.env_kwargs, **kwargs})

    def draw_env_seed(self) -> int:
        """A fresh env seed below :data:`TRAINING_SEED_LIMIT` from ``self.rng``."""
        return int(self.rng.integers(TRAINING_SEED_LIMIT))

    def policy_info(self) -> dict:
        """The :class:`BasePolicy` keyword arguments for the current run."""
        return {"env_id": self.env_id, "action_mode": self.action_mode(),
                "env_kwargs": self.env_kwargs, "config": self.config_dict(),
                "usage": dict(self.usage)}

    def _cpu_threads(self) -> int:
        if "torch" in sys.modules:
            return int(sys.modules["torch"].get_num_threads())
        try:
            return len(os.sched_getaffinity(0))
        except AttributeError:  # not on Linux
            return os.cpu_count() or 1

    # -- the loop
    def fit(self, env_id: str, budget: Budget, seed: int = 0,
            callback: Callable[[dict], bool | None] | None = None, out=None, resume=None, *,
            env_kwargs: Mapping | None = None, progress: bool | None = None,
            log_every: float = 10.0, checkpoint_every_steps: int | None = None,
            checkpoint_every_seconds: float | None = 600.0) -> BasePolicy:
        """Train on ``env_id`` within ``budget``; returns the policy.

        ``callback(progress)`` is called after every update with a dict (``env_steps``,
        ``wall_seconds``, ``updates``, ``fraction``, ``budget``, ``metrics``); returning False
        stops training. With ``out``, checkpoints go to ``out/checkpoints/step-<N>`` every
        ``checkpoint_every_steps`` env steps and/or ``checkpoint_every_seconds`` seconds, and
        once at the end (and on Ctrl-C); the policy itself is only returned (save it with
        ``policy.save``). ``resume`` is a checkpoint folder to continue from: the step count
        and wall time carry on, and the budget is a total. ``progress``: a bar on stderr
        (default: when stderr is a terminal), otherwise a ``logging`` line every ``log_every``
        seconds on the ``trainers`` logger. ``env_kwargs`` go to ``gym.make`` (not
        ``action_mode``, which is the config's)."""
        env_id, env_kwargs = self._check_fit_args(env_id, budget, seed, callback, env_kwargs,
                                                  log_every, checkpoint_every_steps,
                                                  checkpoint_every_seconds)
        self.env_id, self.env_kwargs, self.seed = env_id, env_kwargs, seed
        self.rng = np.random.default_rng(seed)
        self.metrics = {}
        steps, seconds_before, updates = 0, 0.0, 0
        ckpt_state = None
        if resume is not None:
            ckpt_state = self._read_resume(resume, env_id, env_kwargs, seed)
            steps = int(ckpt_state["env_steps"])
            seconds_before = float(ckpt_state["wall_seconds"])
            updates = int(ckpt_state.get("updates", 0))
        self.usage = {"env_steps": steps, "wall_seconds": seconds_before,
                      "cpu_threads": self._cpu_threads()}
        start = _clock()
        try:
            self._setup(env_id, seed)
            if ckpt_state is not None:
                self._load_state(ckpt_state["arrays"], ckpt_state["meta"])
        except BaseException:
            self._teardown()
            raise
        self.usage["cpu_threads"] = self._cpu_threads()
        bar = _Progress(self.name, budget, progress, log_every)
        ckpt_dir = Path(out) / "checkpoints" if out is not None else None
        last_ckpt_steps, last_ckpt_time = steps, _clock()
        interrupted = completed = False
        try:
            while True:
                seconds = seconds_before + (_clock() - start)
                if budget.spent(steps, seconds) or self._done():
                    break
                self.remaining_steps = None if budget.steps is None else budget.steps - steps
                self.remaining_seconds = (None if budget.seconds is None
                                          else budget.seconds - seconds)
                n = self._update()
                if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
                    raise TypeError(f"{type(self).__name__}._update() must return the number "
                                    f"of env steps it took (an int >= 0), got {n!r}")
                steps += int(n)
                updates += 1
                now = _clock()
                seconds = seconds_before + (now - start)
                self.usage.update(env_steps=steps, wall_seconds=seconds)
                info = {"env_steps": steps, "wall_seconds": seconds, "updates": updates,
                        "fraction": budget.fraction(steps, seconds),
                        "budget": budget.to_dict(), "metrics": dict(self.metrics)}
                bar.update(info, now)
                if ckpt_dir is not None and (
                        (checkpoint_every_steps is not None
                         and steps - last_ckpt_steps >= checkpoint_every_steps)
                        or (checkpoint_every_seconds is not None
                            and now - last_ckpt_time >= checkpoint_every_seconds)):
                    self._checkpoint(ckpt_dir, steps, seconds, updates)
                    last_ckpt_steps, last_ckpt_time = steps, _clock()
                if callback is not None and callback(info) is False:
                    logger.info("%s: stopped by the callback after %d env steps", self.name,
                                steps)
                    break
            completed = True
        except KeyboardInterrupt:
            interrupted = True
            raise
        finally:
            seconds = seconds_before + (_clock() - start)
            self.usage.update(env_steps=steps, wall_seconds=seconds)
            bar.close(steps, seconds)
            try:
                if ckpt_dir is not None and (interrupted or completed):
                    path = self._checkpoint(ckpt_dir, steps, seconds, updates)
                    if interrupted:
                        logger.warning("%s: interrupted; checkpoint written to %s (continue "
                                       "with resume=)", self.name, path)
                if completed:
                    policy = self._checked_policy()
            finally:
                self._teardown()
        self.remaining_steps = None
        policy.usage = dict(self.usage)
        return policy

    def _checked_policy(self) -> BasePolicy:
        policy = self._policy()
        if not isinstance(policy, self.policy_class):
            raise TypeError(f"{type(self).__name__}._policy() must return a "
                            f"{self.policy_class.__name__} (its policy_class), got "
                            f"{type(policy).__name__}")
        return policy

    def _check_fit_args(self, env_id, budget, seed, callback, env_kwargs, log_every,
                        every_steps, every_seconds) -> tuple[str, dict]:
        if not isinstance(budget, Budget):
            raise TypeError(f"budget must be a trainers.Budget (e.g. Budget(seconds=600)), got "
                            f"{type(budget).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) \
                or not 0 <= seed < TRAINING_SEED_LIMIT:
            raise ValueError(f"seed must be an int in [0, {TRAINING_SEED_LIMIT}) (seeds from "
                             f"{TRAINING_SEED_LIMIT} up are kept for evaluation), got {seed!r}")
        if callback is not None and not callable(callback):
            raise TypeError(f"callback must be callable or None, got {type(callback).__name__}")
        if not isinstance(log_every, int | float) or log_every < 0:
            raise ValueError(f"log_every must be a number of seconds >= 0, got {log_every!r}")
        if every_steps is not None and (not isinstance(every_steps, int) or every_steps <= 0):
            raise ValueError(f"checkpoint_every_steps must be an int > 0 or None, got "
                             f"{every_steps!r}")
        if every_seconds is not None and (not isinstance(every_seconds, int | float)
                                          or every_seconds <= 0):
            raise ValueError(f"checkpoint_every_seconds must be a number > 0 or None, got "
                             f"{every_seconds!r}")
        env_kwargs = dict(env_kwargs or {})
        if "action_mode" in env_kwargs:
            raise ValueError("env_kwargs must not set action_mode; it comes from the trainer "
                             f"config (trainer {self.name!r})")
        _check_env_id(env_id)
        return env_id, env_kwargs

    def _checkpoint(self, ckpt_dir: Path, steps: int, seconds: float, updates: int) -> Path:
        kw = self._checked_policy()._checkpoint_kwargs()
        arrays = {f"policy/{k}": v for k, v in kw.pop("arrays").items()}
        meta: dict | None = None
        if self.resumable:
            state_arrays, meta = self._state()
            arrays.update({f"state/{k}": v for k, v in state_arrays.items()})
        usage = dict(self.usage, env_steps=steps, wall_seconds=seconds)
        kw["extra"] = dict(kw["extra"], usage=usage, checkpoint={
            "env_steps": steps, "wall_seconds": seconds, "updates": updates, "seed": self.seed,
            "resumable": meta is not None, "state": meta or {}})
        path = save_checkpoint(ckpt_dir / f"step-{steps:012d}", arrays=arrays, overwrite=True,
                               **kw)
        logger.debug("%s: checkpoint %s", self.name, path)
        return path

    def _read_resume(self, resume, env_id: str, env_kwargs: dict, seed: int) -> dict:
        manifest, arrays = load_checkpoint(resume, trainer=self.name)
        ck = manifest["extra"].get("checkpoint")
        if not isinstance(ck, dict):
            raise CheckpointError(f"{resume} is a policy folder, not a training checkpoint; "
                                  "resume from a folder under <out>/checkpoints/")
        if not ck.get("resumable"):
            raise CheckpointError(f"{resume} holds no trainer state (trainer {self.name!r} "
                                  "does not implement _state/_load_state); it cannot be resumed")
        if not self.resumable:
            raise CheckpointError(f"trainer {self.name!r} does not implement _state/_load_state,"
                                  " so it cannot resume")
        if manifest["env_id"] != env_id or manifest["env_kwargs"] != env_kwargs:
            raise CheckpointError(f"{resume} was trained on {manifest['env_id']} with env_kwargs "
                                  f"{manifest['env_kwargs']}, not {env_id} with {env_kwargs}")
        mine = self.config_dict()
        if manifest["config"] != mine:
            diff = sorted(k for k in set(mine) | set(manifest["config"])
                          if mine.get(k) != manifest["config"].get(k))
            shown = ", ".join(f"{k}={manifest['config'].get(k)!r} (here {mine.get(k)!r})"
                              for k in diff)
            raise CheckpointError(f"{resume} was trained with another config: {shown}; make "
                                  "the trainer with the checkpoint's config to resume")
        if ck.get("seed") != seed:
            logger.warning("%s: resuming a run started with seed %s under seed %s", self.name,
                           ck.get("seed"), seed)
        for key in ("env_steps", "wall_seconds"):
            if not isinstance(ck.get(key), int | float) or ck[key] < 0:
                raise CheckpointError(f"{resume}: checkpoint.{key} must be a number >= 0, got "
                                      f"{ck.get(key)!r}")
        state = {k[len("state/"):]: v for k, v in arrays.items() if k.startswith("state/")}
        return {**ck, "arrays": state, "meta": ck.get("state", {})}


def _check_env_id(env_id: str) -> None:
    import gymnasium as gym

    import dexenvs  # registers the ids

    if not isinstance(env_id, str) or env_id not in gym.registry:
        raise ValueError(f"unknown env id {env_id!r}; registered dexenvs ids: "
                         f"{', '.join(dexenvs.ENV_IDS)}")


class _Progress:
    """A progress bar on a terminal (stderr), else a log line every ``log_every`` seconds."""

    def __init__(self, name: str, budget: Budget, progress: bool | None, log_every: float):
        self.name, self.budget, self.log_every = name, budget, log_every
        stream = sys.stderr
        self.stream = stream
        self.tty = bool(progress) if progress is not None else bool(
            getattr(stream, "isatty", lambda: False)())
        self.last = -math.inf
        self.drawn = False

    def _text(self, info: dict) -> str:
        steps, secs = info["env_steps"], info["wall_seconds"]
        parts = [f"{steps}" + (f"/{self.budget.steps}" if self.budget.steps else "") + " steps",
                 f"{secs:.1f}" + (f"/{self.budget.seconds:g}" if self.budget.seconds else "")
                 + " s", f"{info['updates']} updates"]
        if secs > 0 and steps:
            parts.append(f"{steps / secs:.0f} steps/s")
        parts += [f"{k} {v:.4g}" for k, v in info["metrics"].items()
                  if isinstance(v, int | float)]
        return ", ".join(parts)

    def update(self, info: dict, now: float) -> None:
        if self.tty:
            if now - self.last < 0.1:
                return
            frac = info["fraction"]
            filled = int(round(24 * frac))
            bar = "#" * filled + "-" * (24 - filled)
            self.stream.write(f"\r{self.name} [{bar}] {100 * frac:3.0f}% {self._text(info)}"
                              "\x1b[K")
            self.stream.flush()
            self.drawn = True
        elif now - self.last < self.log_every:
            return
        else:
            logger.info("%s: %s", self.name, self._text(info))
        self.last = now

    def close(self, steps: int, seconds: float) -> None:
        if self.tty and self.drawn:
            self.stream.write("\n")
            self.stream.flush()
        logger.info("%s: done, %d env steps in %.1f s", self.name, steps, seconds)


# ---------------------------------------------------------------------------------- config
def _config_cls(obj) -> type:
    if isinstance(obj, str):
        obj = get(obj)
    if isinstance(obj, Trainer):
        obj = type(obj)
    if isinstance(obj, type) and issubclass(obj, Trainer):
        obj = obj.Config
    if not (isinstance(obj, type) and dataclasses.is_dataclass(obj)):
        raise TypeError(f"expected a trainer name, Trainer class or config dataclass, got "
                        f"{obj!r}")
    return obj


def _trainer_label(obj) -> str:
    name = getattr(obj, "name", None)
    if isinstance(obj, str):
        return obj
    return name if isinstance(name, str) else getattr(obj, "__name__", str(obj))


def _field_docs(cfg: type) -> dict[str, str]:
    """Field docstrings (a string literal right under the field) from the class source."""
    docs: dict[str, str] = {}
    for klass in reversed(cfg.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            src = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        tree = ast.parse(src)
        node = next((n for n in tree.body if isinstance(n, ast.ClassDef)), None)
        if node is None:
            continue
        body = node.body
        for stmt, nxt in zip(body, [*body[1:], None], strict=True):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def _hints(cfg: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cfg)
    except Exception:  # unresolved forward references: fall back to the raw annotations
        return {f.name: f.type for f in dataclasses.fields(cfg)}


def config_fields(cls) -> list[tuple[str, Any, Any, str]]:
    """``(name, type, default, help)`` for each config field of a trainer (name, class or
    instance) or config dataclass; ``help`` is the field's docstring ("" when missing)."""
    cfg = _config_cls(cls)
    docs, hints = _field_docs(cfg), _hints(cfg)
    out = []
    for f in dataclasses.fields(cfg):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = dataclasses.MISSING
        out.append((f.name, hints.get(f.name, f.type), default, docs.get(f.name, "")))
    return out


def _type_name(tp) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _check_keys(cls, keys) -> None:
    cfg = _config_cls(cls)
    valid = [f.name for f in dataclasses.fields(cfg)]
    unknown = [k for k in keys if k not in valid]
    if unknown:
        raise ValueError(f"unknown config key{'s' if len(unknown) > 1 else ''} "
                         f"{', '.join(repr(k) for k in unknown)} for trainer "
                         f"{_trainer_label(cls)!r}; valid keys: "
                         f"{', '.join(valid) if valid else '(none)'}")


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _parse(tp, text: str, key: str):
    """Convert the string ``text`` to the type ``tp``; ValueError on failure."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)

    def fail(what: str | None = None):
        return ValueError(f"config key {key!r} expects {what or _type_name(tp)}, got {text!r}")

    if origin in (Union, types.UnionType):
        if type(None) in args and text.strip().lower() in ("none", "null"):
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _parse(arg, text, key)
            except ValueError:
                continue
        raise fail()
    if origin is Literal:
        for choice in args:
            if str(choice) == text:
                return choice
        raise fail("one of " + ", ".join(repr(a) for a in args))
    if tp is bool:
        low = text.strip().lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise fail("a bool (true/false)")
    if tp is int:
        try:
            return int(text.replace("_", ""))
        except ValueError:
            pass
        try:
            value = float(text)
        except ValueError:
            raise fail("an int") from None
        if not value.is_integer():
            raise fail("an int")
        return int(value)
    if tp is float:
        try:
            return float(text)
        except ValueError:
            raise fail("a float") from None
    if tp is str:
        return text
    if origin in (tuple, list) or tp in (tuple, list):
        try:
            items = json.loads(text)
        except json.JSONDecodeError:
            items = [s.strip() for s in text.split(",") if s.strip()]
        if not isinstance(items, list):
            items = [items]
        if args and not (origin is tuple and len(args) == 2 and args[1] is Ellipsis):
            item_types = list(args) if origin is tuple else [args[0]] * len(items)
            if origin is tuple and len(item_types) != len(items):
                raise fail(f"{len(item_types)} comma-separated values")
        else:
            item_types = [args[0] if args else str] * len(items)
        values = [_parse(t, str(v) if not isinstance(v, str) else v, key)
                  for t, v in zip(item_types, items, strict=True)]
        return tuple(values) if (origin or tp) is tuple else values
    if origin is dict or tp is dict:
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            raise fail("a JSON object") from None
        if not isinstance(value, dict):
            raise fail("a JSON object")
        return value
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_overrides(cls, pairs: list[str]) -> dict:
    """``["key=value", ...]`` -> ``{key: typed value}`` for a trainer's config.

    Values are parsed by the field's type (bool: true/false/yes/no/1/0; int; float; str;
    ``X | None``: none/null; Literal; tuple/list: comma-separated or JSON; dict: JSON). Unknown
    keys, missing ``=``, repeated keys and unparsable values raise ValueError."""
    cfg = _config_cls(cls)
    hints = _hints(cfg)
    out: dict[str, Any] = {}
    for pair in pairs:
        if not isinstance(pair, str) or "=" not in pair or pair.startswith("="):
            raise ValueError(f"config override must look like key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        key = key.strip()
        _check_keys(cls, [key])
        if key in out:
            raise ValueError(f"config key {key!r} is given twice")
        out[key] = _parse(hints[key], value, key)
    return out


def _coerce(tp, value, key: str):
    """Check a Python value against a field type; ints become floats for float fields."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, key)
            except TypeError:
                continue
    elif origin is Literal:
        if value in args:
            return value
        raise TypeError(f"config key {key!r} must be one of {', '.join(map(repr, args))}, "
                        f"got {value!r}")
    elif tp is float:
        if isinstance(value, int | float | np.integer | np.floating) \
                and not isinstance(value, bool):
            return float(value)
    elif tp is int:
        if isinstance(value, int | np.integer) and not isinstance(value, bool):
            return int(value)
    elif tp in (bool, str):
        if isinstance(value, tp):
            return value
    elif origin in (tuple, list) and isinstance(value, list | tuple):
        return tuple(value) if origin is tuple else list(value)
    else:
        return value
    raise TypeError(f"config key {key!r} must be {_type_name(tp)}, got {value!r}")


def _coerce_all(cls, values: dict) -> dict:
    hints = _hints(_config_cls(cls))
    return {k: _coerce(hints.get(k, Any), v, k) for k, v in values.items()}


def _make_config(cls, values: dict):
    _check_keys(cls, values)
    return _config_cls(cls)(**_coerce_all(cls, values))


# --------------------------------------------------------------------------------- registry
_REGISTRY: dict[str, type[Trainer]] = {}
_entry_points_loaded = False


def register(cls: type[Trainer]) -> type[Trainer]:
    """Class decorator: add a :class:`Trainer` subclass to the registry under ``cls.name``."""
    if not (isinstance(cls, type) and issubclass(cls, Trainer)):
        raise TypeError(f"register expects a Trainer subclass, got {cls!r}")
    name = cls.__dict__.get("name")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise TypeError(f"{cls.__name__} must set its own name: a lower-case name (letters, "
                        f"digits, _ and -, starting with a letter), got {name!r}")
    cfg = getattr(cls, "Config", None)
    if not (isinstance(cfg, type) and dataclasses.is_dataclass(cfg)
            and cfg.__dataclass_params__.frozen):
        raise TypeError(f"{cls.__name__}.Config must be a frozen dataclass "
                        "(@dataclass(frozen=True))")
    for fname, _tp, default, doc in config_fields(cfg):
        if default is dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.Config field {fname!r} needs a default value")
        if not doc:
            raise TypeError(f"{cls.__name__}.Config field {fname!r} needs a docstring (a "
                            "string literal on the line right under the field)")
    pol = getattr(cls, "policy_class", None)
    if not (isinstance(pol, type) and issubclass(pol, BasePolicy)):
        raise TypeError(f"{cls.__name__}.policy_class must be a BasePolicy subclass")
    if pol.__dict__.get("trainer") is None:
        pol.trainer = name
    elif pol.trainer != name:
        raise TypeError(f"{pol.__name__} already belongs to trainer {pol.trainer!r}; give "
                        f"{cls.__name__} its own policy class")
    old = _REGISTRY.get(name)
    if old is not None and (old.__module__, old.__qualname__) != (cls.__module__,
                                                                  cls.__qualname__):
        raise ValueError(f"trainer name {name!r} is already registered by "
                         f"{old.__module__}.{old.__qualname__}")
    _REGISTRY[name] = cls
    return cls


def unregister(name: str) -> None:
    """Remove a trainer from the registry (mainly for tests)."""
    _REGISTRY.pop(name, None)


#: Modules of the project's own trainers beyond the reference ones, imported by the registry
#: on first use (not by ``import trainers``, which they import themselves).
BUILTIN_MODULES = ("baselines.sb3", "baselines.torchrl", "trainers.contact_gn.trainer")


def _load_entry_points() -> None:
    global _entry_points_loaded  # noqa: PLW0603
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    import importlib
    from importlib import metadata

    for module in BUILTIN_MODULES:
        importlib.import_module(module)

    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as e:  # a broken plug-in must not break the others
            logger.warning("could not load trainer plug-in %s (%s): %s", ep.name, ep.value, e)


def _lookup(name: str, error: type[Exception], prefix: str | None = None) -> type[Trainer]:
    _load_entry_points()
    cls = _REGISTRY.get(name)
    if cls is None:
        head = prefix or f"unknown trainer {name!r}"
        raise error(f"{head}; known trainers: {', '.join(names()) or '(none)'}")
    return cls


def get(name: str) -> type[Trainer]:
    """The registered trainer class called ``name`` (ValueError listing the known ones)."""
    return _lookup(name, ValueError)


def make(name: str, **overrides) -> Trainer:
    """A new trainer ``name`` with its default config and ``overrides`` applied."""
    return get(name)(**overrides)


def names() -> list[str]:
    """The registered trainer names, sorted."""
    _load_entry_points()
    return sorted(_REGISTRY)
