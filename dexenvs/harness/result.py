"""The evaluation result: one JSON file per evaluated run, checked against a JSON Schema.

``RESULT_SCHEMA`` (JSON Schema draft 2020-12) is checked with ``jsonschema`` when a result is
written and when it is read; on top of the schema every number must be finite (no NaN or inf),
and ``episodes`` must hold one record per entry of ``eval_seeds``, in the same order. Any
problem raises :class:`ResultError`, whose ``field`` names the offending field (a dotted path
such as ``success_at_end`` or ``episodes[3].return``).

Results are append-only: :func:`write_result` puts each run in a new file
``<root>/<env name>/<trainer>/<UTC timestamp>-<8 hex>.json`` and can never replace an existing
file (the content goes to a temporary file ``.<name>.tmp`` in the same folder, which is then
hard-linked into place: ``link`` fails rather than overwrite, so concurrent writers can't
collide, and a crash mid-write leaves at most a hidden ``.tmp`` file, never a partial result).
Readers should take ``*.json`` files only.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import secrets
import socket
import subprocess
import tempfile
from dataclasses import MISSING, dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_INT_OR_NULL = {"type": ["integer", "null"], "minimum": 0}
_RATE = {"type": "number", "minimum": 0.0, "maximum": 1.0}
_CI = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_RATE_CI = {"type": "array", "items": _RATE, "minItems": 2, "maxItems": 2}

#: Safety rules an episode's ``unsafe_reason`` may name (see ``dexenvs.harness.safety``).
_RULES = ["joint_range", "table_penetration", "velocity", "acceleration"]

EPISODE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["seed", "return", "length", "success_at_end", "success_once",
                 "time_to_success", "safe"],
    "properties": {
        "seed": {"type": "integer", "minimum": 0},
        "return": _NUM,
        "length": {"type": "integer", "minimum": 0},
        "success_at_end": {"type": "boolean"},
        "success_once": {"type": "boolean"},
        "time_to_success": {"type": ["number", "null"], "minimum": 0},
        "safe": {"type": "boolean"},
        "unsafe_reason": {"enum": [*_RULES, None]},
        "unsafe_step": _INT_OR_NULL,
        "unsafe_detail": {"type": ["string", "null"]},
        "terminated": {"type": "boolean"},
        "sim_unstable": {"type": "boolean"},
        "imitation_error": {"type": ["number", "null"], "minimum": 0},
        "final_metrics": {"type": "object",
                          "additionalProperties": {"type": ["number", "boolean", "null"]}},
    },
    "additionalProperties": True,
}

RESULT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://example.invalid/dexenvs/result-v1.schema.json",
    "title": "dexenvs evaluation result",
    "type": "object",
    "required": ["schema_version", "env_id", "env_kwargs", "trainer", "trainer_config",
                 "policy_path", "training", "eval_seeds", "episodes", "success_at_end",
                 "success_at_end_ci", "success_once", "success_once_ci", "mean_return",
                 "mean_return_ci", "median_time_to_success", "safe_deploy_rate",
                 "imitation_error", "learning_curve", "provenance"],
    "additionalProperties": False,
    "properties": {
        "schema_version": {"const": SCHEMA_VERSION},
        "env_id": {"type": "string", "pattern": "^[^/]+/[^/]+$"},
        "env_kwargs": {"type": "object"},
        "trainer": {"type": "string", "minLength": 1},
        "trainer_config": {"type": "object"},
        "policy_path": {"type": ["string", "null"]},
        "training": {
            "type": "object",
            "required": ["env_steps", "wall_seconds", "cpu_threads"],
            "properties": {
                "env_steps": _INT_OR_NULL,
                "wall_seconds": {"type": ["number", "null"], "minimum": 0},
                "cpu_threads": {"type": ["integer", "null"], "minimum": 1},
            },
        },
        "eval_seeds": {"type": "array", "items": {"type": "integer", "minimum": 0},
                       "minItems": 1},
        "episodes": {"type": "array", "items": EPISODE_SCHEMA, "minItems": 1},
        "success_at_end": _RATE,
        "success_at_end_ci": _RATE_CI,
        "success_once": _RATE,
        "success_once_ci": _RATE_CI,
        "mean_return": _NUM,
        "mean_return_ci": _CI,
        "median_time_to_success": {"type": ["number", "null"], "minimum": 0},
        "safe_deploy_rate": _RATE,
        "imitation_error": {"type": ["number", "null"], "minimum": 0},
        "imitation_episodes": {"type": ["integer", "null"], "minimum": 0},
        "learning_curve": {
            "type": ["array", "null"],
            "items": {
                "type": "object",
                "required": ["env_steps"],
                "properties": {"env_steps": {"type": "integer", "minimum": 0},
                               "wall_seconds": _NUM_OR_NULL,
                               "success_at_end": {"type": ["number", "null"], "minimum": 0,
                                                  "maximum": 1},
                               "mean_return": _NUM_OR_NULL},
                "additionalProperties": {"type": ["number", "null"]},
            },
        },
        "provenance": {
            "type": "object",
            "required": ["git_revision", "packages", "cpu_model", "cpu_count", "python",
                         "date", "hostname"],
            "properties": {
                "git_revision": {"type": "string", "minLength": 1},
                "packages": {"type": "object", "additionalProperties": {"type": "string"}},
                "cpu_model": {"type": "string"},
                "cpu_count": {"type": ["integer", "null"], "minimum": 1},
                "python": {"type": "string"},
                "date": {"type": "string", "minLength": 1},
                "hostname": {"type": "string"},
            },
        },
    },
}


class ResultError(ValueError):
    """A malformed result; ``field`` names the offending field (dotted path)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"result field {field!r}: {message}" if field else
                         f"result: {message}")


def _path(parts) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _check_finite(obj: Any, parts: tuple = ()) -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ResultError(_path(parts), f"{obj} is not a finite number")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, (*parts, k))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _check_finite(v, (*parts, i))


def validate_result(d: dict) -> None:
    """Check ``d`` against :data:`RESULT_SCHEMA` plus the finiteness and seed/episode
    consistency rules; raises :class:`ResultError` naming the first bad field."""
    import jsonschema

    if not isinstance(d, dict):
        raise ResultError("", f"must be a JSON object, got {type(d).__name__}")
    validator = jsonschema.Draft202012Validator(RESULT_SCHEMA)
    errors = sorted(validator.iter_errors(d), key=lambda e: (
        [(0, p) if isinstance(p, int) else (1, str(p)) for p in e.absolute_path],
        str(e.validator)))
    if errors:
        err = errors[0]
        parts = list(err.absolute_path)
        if err.validator == "required":
            missing = [k for k in err.validator_value if k not in err.instance]
            parts.append(missing[0] if missing else "?")
            raise ResultError(_path(parts), "is missing")
        if err.validator == "additionalProperties" and isinstance(err.instance, dict):
            allowed = err.schema.get("properties", {})
            extra = [k for k in err.instance if k not in allowed]
            parts.append(extra[0] if extra else "?")
            raise ResultError(_path(parts), "is not a known field")
        raise ResultError(_path(parts), err.message)
    _check_finite(d)
    seeds = d["eval_seeds"]
    if len(d["episodes"]) != len(seeds):
        raise ResultError("episodes", f"has {len(d['episodes'])} records for "
                          f"{len(seeds)} eval_seeds")
    for i, (ep, seed) in enumerate(zip(d["episodes"], seeds, strict=True)):
        if ep["seed"] != seed:
            raise ResultError(f"episodes[{i}].seed", f"is {ep['seed']}, but eval_seeds[{i}] "
                              f"is {seed}")


@dataclass
class EpisodeRecord:
    """One evaluated episode (``to_dict`` gives its JSON form, with ``return`` as the key)."""

    seed: int
    return_: float
    length: int
    success_at_end: bool
    success_once: bool
    time_to_success: float | None
    safe: bool
    unsafe_reason: str | None = None
    unsafe_step: int | None = None
    unsafe_detail: str | None = None
    terminated: bool = False
    sim_unstable: bool = False
    imitation_error: float | None = None
    final_metrics: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["return"] = d.pop("return_")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> EpisodeRecord:
        d = dict(d)
        d["return_"] = d.pop("return")
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class Result:
    """One evaluated run. JSON fields as in :data:`RESULT_SCHEMA`; ``episodes`` holds the
    per-episode records in JSON form (see :class:`EpisodeRecord`, :meth:`records`)."""

    env_id: str
    env_kwargs: dict
    trainer: str
    trainer_config: dict
    policy_path: str | None
    training: dict
    eval_seeds: list[int]
    episodes: list[dict]
    success_at_end: float
    success_at_end_ci: list[float]
    success_once: float
    success_once_ci: list[float]
    mean_return: float
    mean_return_ci: list[float]
    median_time_to_success: float | None
    safe_deploy_rate: float
    imitation_error: float | None
    learning_curve: list | None
    provenance: dict
    schema_version: int = SCHEMA_VERSION
    #: how many demos the imitation error averages over (None without demos); optional in
    #: the JSON (older results lack it)
    imitation_episodes: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps({f.name: getattr(self, f.name) for f in fields(self)}))

    @classmethod
    def from_dict(cls, d: dict) -> Result:
        validate_result(d)
        return cls(**{f.name: d[f.name] for f in fields(cls)
                      if f.name in d or f.default is MISSING})

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    def records(self) -> list[EpisodeRecord]:
        return [EpisodeRecord.from_dict(e) for e in self.episodes]


# ---------------------------------------------------------------------- provenance
def _git_revision(cwd: Path) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True,
                             text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and re.fullmatch(r"[0-9a-f]{40,64}", rev) else "unknown"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


_PACKAGES = ("dexenvs", "numpy", "mujoco", "gymnasium", "gymnasium-robotics", "scipy", "mink",
             "qpsolvers", "torch", "imageio", "jsonschema")


def provenance() -> dict[str, Any]:
    """Where and with what a result was made: the project's git revision (``git rev-parse
    HEAD`` in the checkout dexenvs is imported from, else ``"unknown"``), installed package
    versions, CPU model (``/proc/cpuinfo``, else ``platform``), CPU count, Python version, date
    (ISO 8601, UTC) and hostname."""
    from importlib import metadata

    import dexenvs

    packages = {}
    for name in _PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    packages.setdefault("dexenvs", dexenvs.__version__)
    return {
        "git_revision": _git_revision(Path(dexenvs.__file__).resolve().parents[1]),
        "packages": packages,
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "hostname": socket.gethostname(),
    }


# ---------------------------------------------------------------------- writing and reading
def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._") or "unnamed"


def _new_name() -> str:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    return f"{stamp}-{secrets.token_hex(4)}.json"


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _publish(folder: Path, data: bytes, attempts: int = 20) -> Path:
    """Write ``data`` to a temp file in ``folder``, then hard-link it to a fresh name (which
    fails instead of replacing an existing file); retry with a new name on a collision."""
    fd, tmp = tempfile.mkstemp(prefix=".result.", suffix=".tmp", dir=folder)
    try:
        try:
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        for _ in range(attempts):
            final = folder / _new_name()
            try:
                os.link(tmp, final)
            except FileExistsError:
                continue
            except OSError:  # no hard links here: create exclusively, then write
                final = _publish_exclusive(folder, data)
            return final
        raise FileExistsError(f"could not find a free result name in {folder}")
    finally:
        Path(tmp).unlink(missing_ok=True)


def _publish_exclusive(folder: Path, data: bytes) -> Path:
    while True:
        final = folder / _new_name()
        try:
            fd = os.open(final, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            continue
        try:
            _write_all(fd, data)
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            final.unlink(missing_ok=True)
            raise
        os.close(fd)
        return final


def write_result(result: Result | dict, root: str | os.PathLike = "leaderboards/results") -> Path:
    """Validate ``result`` and write it to a new file
    ``root/<env name>/<trainer>/<UTC timestamp>-<8 hex>.json``; never overwrites. Returns the
    path."""
    d = result.to_dict() if isinstance(result, Result) else json.loads(json.dumps(result))
    validate_result(d)
    data = (json.dumps(d, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()
    env_name = d["env_id"].rsplit("/", 1)[-1]
    folder = Path(root) / _safe_name(env_name) / _safe_name(d["trainer"])
    folder.mkdir(parents=True, exist_ok=True)
    return _publish(folder, data)


def read_result(path: str | os.PathLike) -> Result:
    """Read and validate one result file."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ResultError("", f"{path} is not valid JSON ({e})") from e
    return Result.from_dict(d)
