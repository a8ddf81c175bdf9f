"""The trainer API: registry, config overrides, Budget, policy folders (round trip, corruption,
atomic saves), load_policy, the Trainer loop (budget, callback, progress, checkpoints, resume)
and the reference trainers in a real env."""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import gymnasium as gym
import numpy as np
import pytest

import dexenvs  # noqa: F401  (registers the env ids)
import trainers
from trainers import api
from trainers.api import (
    FORMAT,
    FORMAT_VERSION,
    TRAINING_SEED_LIMIT,
    BasePolicy,
    Budget,
    CheckpointError,
    Trainer,
    load_checkpoint,
    save_checkpoint,
)
from trainers.reference import RandomPolicy, ZeroPolicy

ENV = "dexenvs/CubeTwoFinger-v1"


# ------------------------------------------------------------------ a toy trainer for the loop
class FakeClock:
    """Stands in for time.perf_counter; only moves when a test says so."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@dataclass(frozen=True)
class CountConfig:
    chunk: int = 7
    """Env steps per update."""
    lr: float = 0.1
    """A learning rate (only stored)."""
    tag: str | None = None
    """An optional label."""
    flag: bool = False
    """A switch."""
    dims: tuple[int, ...] = (4, 4)
    """Layer sizes."""
    mode: Literal["fast", "slow"] = "fast"
    """One of two modes."""
    tick: float = 1.0
    """Seconds of fake clock each update takes."""


class CountPolicy(BasePolicy):
    def __init__(self, total: int, **info) -> None:
        super().__init__(**info)
        self.total = int(total)

    def reset(self, seed=None) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        return np.full(8, self.total / 1e6, dtype=np.float32)

    def _arrays(self) -> dict:
        return {"total": np.array([self.total], dtype=np.int64)}

    @classmethod
    def _from_checkpoint(cls, manifest, arrays) -> CountPolicy:
        return cls(int(arrays["total"][0]), **cls._common(manifest))


class CountTrainer(Trainer):
    """Counts env steps; every update takes config.chunk steps (fewer at the end of a step
    budget) and moves the module's fake clock by config.tick seconds."""

    name: ClassVar[str] = "count-test"
    Config: ClassVar[type] = CountConfig
    policy_class: ClassVar[type] = CountPolicy
    clock: ClassVar[FakeClock | None] = None
    interrupt_at: ClassVar[int | None] = None

    def _setup(self, env_id, seed) -> None:
        self.total = 0
        self.calls = 0
        self.setup_seed = seed

    def _update(self) -> int:
        n = self.config.chunk
        if self.remaining_steps is not None:
            n = min(n, self.remaining_steps)
        self.total += n
        self.calls += 1
        self.metrics["loss"] = 1.0 / self.calls
        if self.clock is not None:
            self.clock.t += self.config.tick
        if self.interrupt_at is not None and self.calls == self.interrupt_at:
            raise KeyboardInterrupt
        return n

    def _policy(self) -> CountPolicy:
        return CountPolicy(self.total, **self.policy_info())

    def _state(self):
        return {"total": np.array([self.total])}, {"calls": self.calls}

    def _load_state(self, arrays, meta) -> None:
        self.total = int(arrays["total"][0])
        self.calls = int(meta["calls"])


@dataclass(frozen=True)
class EmptyConfig:
    pass


class NoStatePolicy(CountPolicy):
    trainer = None


class NoStateTrainer(CountTrainer):
    """A trainer without _state/_load_state: checkpoints hold the policy only."""

    name: ClassVar[str] = "nostate-test"
    policy_class: ClassVar[type] = NoStatePolicy
    _state = Trainer._state
    _load_state = Trainer._load_state

    def _policy(self) -> NoStatePolicy:
        return NoStatePolicy(self.total, **self.policy_info())


@pytest.fixture
def clock(monkeypatch):
    c = FakeClock()
    monkeypatch.setattr(api, "_clock", c)
    monkeypatch.setattr(CountTrainer, "clock", c)
    return c


@pytest.fixture(autouse=True)
def toy_registered():
    trainers.register(CountTrainer)
    trainers.register(NoStateTrainer)
    yield
    api.unregister(CountTrainer.name)
    api.unregister(NoStateTrainer.name)


def make_checkpoint(path, trainer="count-test", **kw) -> Path:
    args = dict(trainer=trainer, config={"chunk": 7}, env_id=ENV, env_kwargs={},
                action_mode="joint_delta",
                arrays={"w": np.arange(6, dtype=np.float32).reshape(2, 3),
                        "total": np.array([5], dtype=np.int64)},
                extra={"note": "hi"})
    args.update(kw)
    return save_checkpoint(path, **args)


def edit_manifest(folder: Path, **changes) -> None:
    m = json.loads((folder / "manifest.json").read_text())
    m.update(changes)
    (folder / "manifest.json").write_text(json.dumps(m))


def reseal(folder: Path) -> None:
    """Make the manifest's sha256 match whatever weights.npz now holds."""
    m = json.loads((folder / "manifest.json").read_text())
    m["weights"]["sha256"] = api._sha256(folder / "weights.npz")
    (folder / "manifest.json").write_text(json.dumps(m))


# ------------------------------------------------------------------------------- registry
def test_registry_names_make_and_unknown_name():
    assert {"random", "zero", "count-test"} <= set(trainers.names())
    assert trainers.names() == sorted(trainers.names())
    t = trainers.make("random")
    assert isinstance(t, trainers.reference.RandomTrainer)
    assert t.config.action_mode == "joint_delta"
    assert trainers.get("zero") is trainers.reference.ZeroTrainer
    with pytest.raises(ValueError, match="unknown trainer 'nope'; known trainers: ") as e:
        trainers.make("nope")
    assert "random" in str(e.value) and "zero" in str(e.value)


def test_register_rejects_malformed_trainers():
    @dataclass
    class Mutable:
        x: int = 1
        """doc"""

    @dataclass(frozen=True)
    class NoDoc:
        x: int = 1

    @dataclass(frozen=True)
    class NoDefault:
        x: int
        """doc"""

    def trainer(name, cfg, pol=CountPolicy):
        return type("T", (Trainer,), {"name": name, "Config": cfg, "policy_class": pol})

    with pytest.raises(TypeError, match="frozen dataclass"):
        trainers.register(trainer("t1", Mutable))
    with pytest.raises(TypeError, match="field 'x' needs a docstring"):
        trainers.register(trainer("t1", NoDoc))
    with pytest.raises(TypeError, match="field 'x' needs a default"):
        trainers.register(trainer("t1", NoDefault))
    with pytest.raises(TypeError, match="lower-case name"):
        trainers.register(trainer("Bad Name", CountConfig))
    with pytest.raises(TypeError, match="policy_class must be a BasePolicy subclass"):
        trainers.register(trainer("t1", CountConfig, pol=object))
    with pytest.raises(TypeError, match="already belongs to trainer 'count-test'"):
        trainers.register(trainer("t2", CountConfig))
    with pytest.raises(TypeError, match="Trainer subclass"):
        trainers.register(object)
    other = type("Other", (CountTrainer,), {"name": "count-test", "policy_class": CountPolicy})
    other.__module__ = "elsewhere"
    with pytest.raises(ValueError, match="'count-test' is already registered by"):
        trainers.register(other)
    assert "t1" not in trainers.names() and "t2" not in trainers.names()


# ------------------------------------------------------------------------ config & overrides
def test_config_fields_read_docstrings_types_defaults():
    fields = trainers.config_fields(CountTrainer)
    assert [f[0] for f in fields] == ["chunk", "lr", "tag", "flag", "dims", "mode", "tick"]
    by_name = {f[0]: f for f in fields}
    assert by_name["chunk"][1:] == (int, 7, "Env steps per update.")
    assert by_name["lr"][1] is float and by_name["lr"][2] == 0.1
    assert by_name["tag"][3] == "An optional label."
    assert trainers.config_fields("count-test") == fields
    assert trainers.config_fields(CountConfig) == fields
    (name, tp, default, doc), = trainers.config_fields("random")
    assert (name, tp, default) == ("action_mode", str, "joint_delta")
    assert "joint_delta" in doc
    with pytest.raises(TypeError, match="expected a trainer name"):
        trainers.config_fields(42)


def test_parse_overrides_types():
    got = trainers.parse_overrides(CountTrainer, [
        "chunk=1_000", "lr=3e-4", "tag=none", "flag=yes", "dims=64,32", "mode=slow"])
    assert got == {"chunk": 1000, "lr": 3e-4, "tag": None, "flag": True, "dims": (64, 32),
                   "mode": "slow"}
    assert type(got["chunk"]) is int and type(got["lr"]) is float
    assert trainers.parse_overrides("count-test", ["tag=abc", "chunk=1e3", "dims=[8]",
                                                   "flag=0"]) == {
        "tag": "abc", "chunk": 1000, "dims": (8,), "flag": False}
    assert trainers.parse_overrides("count-test", []) == {}


@pytest.mark.parametrize(("pairs", "message"), [
    (["chunks=3"], "unknown config key 'chunks' for trainer 'count-test'; valid keys: chunk, "
                   "lr, tag, flag, dims, mode, tick"),
    (["chunk"], "must look like key=value, got 'chunk'"),
    (["=3"], "must look like key=value"),
    (["chunk=abc"], "config key 'chunk' expects an int, got 'abc'"),
    (["chunk=1.5"], "config key 'chunk' expects an int, got '1.5'"),
    (["lr=fast"], "config key 'lr' expects a float, got 'fast'"),
    (["flag=maybe"], "config key 'flag' expects a bool"),
    (["mode=medium"], "config key 'mode' expects one of 'fast', 'slow', got 'medium'"),
    (["dims=a,b"], "config key 'dims' expects an int, got 'a'"),
    (["chunk=1", "chunk=2"], "config key 'chunk' is given twice"),
])
def test_parse_overrides_errors(pairs, message):
    with pytest.raises(ValueError) as e:
        trainers.parse_overrides(CountTrainer, pairs)
    assert message in str(e.value)


def test_make_applies_overrides_with_replace_and_checks_them():
    t = trainers.make("count-test", chunk=3, lr=1)
    assert t.config == CountConfig(chunk=3, lr=1.0)
    assert type(t.config.lr) is float
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.config.chunk = 4
    with pytest.raises(ValueError, match="unknown config key 'chunkk'.*valid keys: chunk, lr"):
        trainers.make("count-test", chunkk=3)
    with pytest.raises(TypeError, match="config key 'chunk' must be int, got 'x'"):
        trainers.make("count-test", chunk="x")
    with pytest.raises(TypeError, match="config key 'flag' must be bool"):
        trainers.make("count-test", flag=1)
    with pytest.raises(TypeError, match="config key 'mode' must be one of 'fast', 'slow'"):
        trainers.make("count-test", mode="x")
    assert CountTrainer({"chunk": 2}).config.chunk == 2
    assert CountTrainer(CountConfig(chunk=9), lr=0.5).config == CountConfig(chunk=9, lr=0.5)
    with pytest.raises(TypeError, match="must be a CountConfig or a dict"):
        CountTrainer(EmptyConfig())
    with pytest.raises(ValueError, match="action_mode='bogus' is not valid"):
        trainers.make("random", action_mode="bogus")
    with pytest.raises(ValueError, match="for the zero trainer"):
        trainers.make("zero", action_mode="joint_pos")


# ---------------------------------------------------------------------------------- budget
def test_budget_validation():
    assert Budget(seconds=2).seconds == 2.0 and Budget(steps=5).steps == 5
    b = Budget(seconds=1.5, steps=np.int64(10))
    assert type(b.steps) is int and b.to_dict() == {"seconds": 1.5, "steps": 10}
    assert b.spent(10, 0.0) and b.spent(0, 1.5) and not b.spent(9, 1.4)
    assert b.fraction(5, 0.3) == 0.5 and b.fraction(50, 0) == 1.0
    with pytest.raises(ValueError, match="needs seconds and/or steps; got neither"):
        Budget()
    for bad in (0, -1, float("nan"), float("inf"), True, "10"):
        with pytest.raises(ValueError, match="Budget.seconds must be a finite number > 0"):
            Budget(seconds=bad)
    for bad in (0, -5, 2.5, True, "10"):
        with pytest.raises(ValueError, match="Budget.steps must be an int > 0"):
            Budget(steps=bad)
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.steps = 3


# ----------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip(tmp_path):
    path = make_checkpoint(tmp_path / "pol")
    assert sorted(p.name for p in path.iterdir()) == ["manifest.json", "weights.npz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pol"]  # no temp folder left
    manifest, arrays = load_checkpoint(path, trainer="count-test")
    assert manifest["format"] == FORMAT and manifest["format_version"] == FORMAT_VERSION
    assert (manifest["trainer"], manifest["env_id"], manifest["action_mode"]) == (
        "count-test", ENV, "joint_delta")
    assert manifest["config"] == {"chunk": 7} and manifest["extra"] == {"note": "hi"}
    assert {"dexenvs", "python", "numpy", "mujoco", "gymnasium"} <= set(manifest["versions"])
    assert manifest["created"].endswith("+00:00")
    assert manifest["weights"]["file"] == "weights.npz"
    assert len(manifest["weights"]["sha256"]) == 64
    assert sorted(arrays) == ["total", "w"]
    assert arrays["w"].dtype == np.float32 and arrays["w"].shape == (2, 3)
    np.testing.assert_array_equal(arrays["w"], np.arange(6).reshape(2, 3))
    assert arrays["total"].dtype == np.int64 and arrays["total"][0] == 5
    assert trainers.read_manifest(path) == manifest


def test_save_refuses_to_clobber(tmp_path):
    path = make_checkpoint(tmp_path / "pol")
    with pytest.raises(FileExistsError, match="already exists; pass overwrite=True"):
        make_checkpoint(path)
    make_checkpoint(path, overwrite=True, extra={"note": "v2"})
    assert load_checkpoint(path)[0]["extra"] == {"note": "v2"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pol"]
    data = tmp_path / "data"
    data.mkdir()
    (data / "precious.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a policy folder"):
        make_checkpoint(data, overwrite=True)
    assert (data / "precious.txt").read_text() == "keep me"
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match="not a folder"):
        make_checkpoint(tmp_path / "file", overwrite=True)
    (tmp_path / "empty").mkdir()
    make_checkpoint(tmp_path / "empty", overwrite=True)
    assert load_checkpoint(tmp_path / "empty")[1]["total"][0] == 5


def test_save_rejects_what_cannot_be_loaded_safely(tmp_path):
    with pytest.raises(TypeError, match="dtype object.*never unpickles"):
        make_checkpoint(tmp_path / "a", arrays={"x": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(TypeError, match="config must be JSON-serialisable"):
        make_checkpoint(tmp_path / "b", config={"f": lambda: 0})
    with pytest.raises(TypeError, match="config must be JSON-serialisable"):
        make_checkpoint(tmp_path / "b", config={"x": float("nan")})
    with pytest.raises(ValueError, match="array name '../x' is not valid"):
        make_checkpoint(tmp_path / "c", arrays={"../x": np.zeros(1)})
    with pytest.raises(TypeError, match="trainer must be a non-empty str"):
        make_checkpoint(tmp_path / "d", trainer="")
    assert list(tmp_path.iterdir()) == []


_EXECUTED: list[str] = []


def _boom():
    _EXECUTED.append("pickle ran")
    return "boom"


class _Evil:
    def __reduce__(self):
        return (_boom, ())


def _corrupt(case: str, path: Path) -> None:
    weights = path / "weights.npz"
    if case == "missing manifest":
        (path / "manifest.json").unlink()
    elif case == "truncated manifest":
        text = (path / "manifest.json").read_text()
        (path / "manifest.json").write_text(text[: len(text) // 2])
    elif case == "manifest not an object":
        (path / "manifest.json").write_text("[1, 2]")
    elif case == "other format":
        edit_manifest(path, format="something-else")
    elif case == "newer format_version":
        edit_manifest(path, format_version=FORMAT_VERSION + 1)
    elif case == "bad format_version":
        edit_manifest(path, format_version="1")
    elif case == "missing field":
        edit_manifest(path, env_id=None)
    elif case == "missing weights":
        weights.unlink()
    elif case == "truncated weights":
        data = weights.read_bytes()
        weights.write_bytes(data[: len(data) // 2])
    elif case == "flipped byte":
        data = bytearray(weights.read_bytes())
        data[len(data) // 2] ^= 0xFF
        weights.write_bytes(bytes(data))
    elif case == "truncated weights, resealed":
        data = weights.read_bytes()
        weights.write_bytes(data[: len(data) // 2])
        reseal(path)
    elif case == "pickled object array, resealed":
        with open(weights, "wb") as f:
            np.savez(f, x=np.array([_Evil()], dtype=object))
        reseal(path)
    elif case == "a single array, resealed":
        with open(weights, "wb") as f:
            np.save(f, np.arange(3))
        reseal(path)
    elif case == "weights outside the folder":
        m = json.loads((path / "manifest.json").read_text())
        m["weights"]["file"] = "../weights.npz"
        (path / "manifest.json").write_text(json.dumps(m))
    elif case == "bad sha field":
        m = json.loads((path / "manifest.json").read_text())
        m["weights"]["sha256"] = "abc"
        (path / "manifest.json").write_text(json.dumps(m))
    else:  # pragma: no cover
        raise AssertionError(case)


@pytest.mark.parametrize(("case", "message"), [
    ("missing manifest", "has no manifest.json; expected a policy folder"),
    ("truncated manifest", "is not valid JSON"),
    ("manifest not an object", "holds a JSON list, expected an object"),
    ("other format", "has format 'something-else', expected 'dexenvs-policy'"),
    ("newer format_version", f"format version {FORMAT_VERSION + 1}, newer than this dexenvs "
                             f"reads (up to {FORMAT_VERSION}); upgrade dexenvs"),
    ("bad format_version", "format_version '1', expected an int"),
    ("missing field", "field 'env_id' must be a JSON string"),
    ("missing weights", "has no weights file 'weights.npz'"),
    ("truncated weights", "is corrupt or was changed after saving"),
    ("flipped byte", "is corrupt or was changed after saving"),
    ("truncated weights, resealed", "cannot be read as plain numeric arrays"),
    ("pickled object array, resealed", "cannot be read as plain numeric arrays"),
    ("a single array, resealed", "holds a single ndarray, not an npz archive"),
    ("weights outside the folder", "weights.file must be a file name inside the folder"),
    ("bad sha field", "weights.sha256 must be 64 hex digits"),
])
def test_corrupt_folders_raise_checkpoint_error(tmp_path, case, message):
    path = make_checkpoint(tmp_path / "pol")
    _corrupt(case, path)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    assert message in str(e.value)
    with pytest.raises(CheckpointError):
        trainers.load_policy(path)
    assert _EXECUTED == []  # loading never ran code from the folder


def test_load_wrong_place_and_wrong_trainer(tmp_path):
    with pytest.raises(CheckpointError, match="no policy folder at"):
        load_checkpoint(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match="is a file, not a folder"):
        load_checkpoint(tmp_path / "file")
    path = make_checkpoint(tmp_path / "pol")
    with pytest.raises(CheckpointError,
                       match="holds a policy of trainer 'count-test', expected 'random'"):
        load_checkpoint(path, trainer="random")
    with pytest.raises(CheckpointError, match="expected 'random'"):
        RandomPolicy.load(path)
    assert issubclass(CheckpointError, ValueError)


def test_atomic_save_survives_a_crash_while_writing_weights(tmp_path, monkeypatch):
    path = make_checkpoint(tmp_path / "pol", extra={"note": "v1"})
    before = {p.name: p.read_bytes() for p in path.iterdir()}
    real_savez = np.savez

    def crash(file, **arrays):
        real_savez(file, **arrays)
        file.truncate(10)  # half-written...
        raise OSError("disk full")  # ...and then the write fails

    monkeypatch.setattr(api.np, "savez", crash)
    with pytest.raises(OSError, match="disk full"):
        make_checkpoint(path, overwrite=True, extra={"note": "v2"})
    with pytest.raises(OSError, match="disk full"):
        make_checkpoint(tmp_path / "new")
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pol"]  # no partial folder, no temp
    assert {p.name: p.read_bytes() for p in path.iterdir()} == before
    assert load_checkpoint(path)[0]["extra"] == {"note": "v1"}


def test_atomic_overwrite_restores_the_old_folder_if_the_swap_fails(tmp_path, monkeypatch):
    path = make_checkpoint(tmp_path / "pol", extra={"note": "v1"})
    real_rename = os.rename
    calls = []

    def flaky(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 2:  # old folder moved aside; moving the new one in fails
            raise OSError("rename failed")
        real_rename(src, dst)

    monkeypatch.setattr(api.os, "rename", flaky)
    with pytest.raises(OSError, match="rename failed"):
        make_checkpoint(path, overwrite=True, extra={"note": "v2"})
    monkeypatch.undo()
    assert len(calls) == 3 and calls[2][1] == "pol"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pol"]
    assert load_checkpoint(path)[0]["extra"] == {"note": "v1"}


def test_load_policy_dispatches_on_the_manifest_trainer(tmp_path):
    p = CountPolicy(42, env_id=ENV, action_mode="joint_delta", config={"chunk": 7})
    p.save(tmp_path / "count")
    q = trainers.load_policy(tmp_path / "count")
    assert type(q) is CountPolicy and q.total == 42 and q.config == {"chunk": 7}
    assert isinstance(q, trainers.Policy)
    z = ZeroPolicy(np.zeros(8), env_id=ENV, action_mode="joint_delta")
    z.save(tmp_path / "zero")
    assert type(trainers.load_policy(tmp_path / "zero")) is ZeroPolicy
    make_checkpoint(tmp_path / "ghost", trainer="ghost")
    with pytest.raises(CheckpointError, match="trainer 'ghost', which is not registered; known "
                                              "trainers: .*random"):
        trainers.load_policy(tmp_path / "ghost")
    with pytest.raises(CheckpointError, match="needs a finite 1-D float array 'low'"):
        make_checkpoint(tmp_path / "badrandom", trainer="random")
        trainers.load_policy(tmp_path / "badrandom")


# ------------------------------------------------------------------------------ the loop
def test_steps_budget_is_honoured_exactly(clock):
    t = trainers.make("count-test", chunk=7)
    policy = t.fit(ENV, Budget(steps=50), seed=3)
    assert t.total == 50 and t.calls == 8  # 7 * 7 + 1
    assert t.usage["env_steps"] == 50 and t.usage["wall_seconds"] == 8.0
    assert t.usage["cpu_threads"] >= 1 and t.setup_seed == 3
    assert type(policy) is CountPolicy and policy.total == 50
    assert policy.usage == t.usage and policy.config["chunk"] == 7 and policy.env_id == ENV


def test_seconds_budget_stops(clock):
    t = trainers.make("count-test", chunk=10, tick=1.0)
    t.fit(ENV, Budget(seconds=5))
    assert t.calls == 5 and t.usage["env_steps"] == 50 and t.usage["wall_seconds"] == 5.0
    t = trainers.make("count-test", chunk=10, tick=1.0)
    t.fit(ENV, Budget(seconds=100, steps=30))  # whichever runs out first
    assert t.calls == 3


def test_callback_sees_progress_and_can_stop(clock):
    seen = []

    def cb(progress):
        seen.append(progress)
        return progress["updates"] < 3 or False

    t = trainers.make("count-test", chunk=4)
    t.fit(ENV, Budget(steps=1000), callback=cb)
    assert t.calls == 3 and t.usage["env_steps"] == 12
    assert [s["env_steps"] for s in seen] == [4, 8, 12]
    assert seen[-1]["fraction"] == pytest.approx(0.012)
    assert seen[-1]["budget"] == {"seconds": None, "steps": 1000}
    assert seen[-1]["metrics"] == {"loss": pytest.approx(1 / 3)}
    assert seen[-1]["wall_seconds"] == 3.0
    t.fit(ENV, Budget(steps=20), callback=lambda p: None)  # None means carry on
    assert t.usage["env_steps"] == 20


def test_fit_argument_errors(clock):
    t = trainers.make("count-test")
    with pytest.raises(TypeError, match="budget must be a trainers.Budget"):
        t.fit(ENV, 100)
    with pytest.raises(ValueError, match=rf"seed must be an int in \[0, {TRAINING_SEED_LIMIT}\)"):
        t.fit(ENV, Budget(steps=1), seed=TRAINING_SEED_LIMIT)
    with pytest.raises(ValueError, match="seed must be an int"):
        t.fit(ENV, Budget(steps=1), seed=-1)
    with pytest.raises(ValueError, match="unknown env id 'dexenvs/Nope-v0'; registered dexenvs "
                                         "ids: .*CubeTwoFinger-v1"):
        t.fit("dexenvs/Nope-v0", Budget(steps=1))
    with pytest.raises(ValueError, match="env_kwargs must not set action_mode"):
        t.fit(ENV, Budget(steps=1), env_kwargs={"action_mode": "joint_pos"})
    with pytest.raises(TypeError, match="callback must be callable"):
        t.fit(ENV, Budget(steps=1), callback=3)
    with pytest.raises(ValueError, match="checkpoint_every_steps must be an int > 0"):
        t.fit(ENV, Budget(steps=1), checkpoint_every_steps=0)

    class Bad(CountTrainer):
        def _update(self):
            return 1.5

    with pytest.raises(TypeError, match=r"Bad._update\(\) must return the number of env steps"):
        Bad().fit(ENV, Budget(steps=10))

    class WrongPolicy(CountTrainer):
        def _policy(self):
            return ZeroPolicy(np.zeros(8), **self.policy_info())

    with pytest.raises(TypeError, match=r"_policy\(\) must return a CountPolicy \(its "
                                        r"policy_class\), got ZeroPolicy"):
        WrongPolicy().fit(ENV, Budget(steps=10))


def test_progress_log_lines_when_not_a_tty(clock, caplog):
    caplog.set_level(logging.INFO, logger="trainers")
    t = trainers.make("count-test", chunk=1, tick=1.0)
    t.fit(ENV, Budget(steps=10), log_every=3.0, progress=False)
    lines = [r.getMessage() for r in caplog.records if r.name == "trainers"]
    progress = [m for m in lines if "steps/s" in m]
    assert len(progress) == 4  # after 1, 4, 7 and 10 s
    assert progress[0] == "count-test: 1/10 steps, 1.0 s, 1 updates, 1 steps/s, loss 1"
    assert lines[-1] == "count-test: done, 10 env steps in 10.0 s"


def test_progress_bar_on_a_tty(clock, monkeypatch, caplog):
    class Tty(io.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    monkeypatch.setattr("sys.stderr", stream)
    caplog.set_level(logging.INFO, logger="trainers")
    trainers.make("count-test", chunk=5).fit(ENV, Budget(steps=20))
    text = stream.getvalue()
    assert text.count("\r") == 4 and text.endswith("\n")
    assert "count-test [" in text and "100% 20/20 steps" in text
    assert not [r for r in caplog.records if "steps/s" in r.getMessage()]  # bar, not log lines


def test_periodic_checkpoints_and_final_one(clock, tmp_path):
    t = trainers.make("count-test", chunk=10)
    t.fit(ENV, Budget(steps=75), out=tmp_path, checkpoint_every_steps=20,
          checkpoint_every_seconds=None)
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["step-000000000020", "step-000000000040", "step-000000000060",
                     "step-000000000075"]
    assert trainers.latest_checkpoint(tmp_path).name == "step-000000000075"
    manifest, arrays = load_checkpoint(tmp_path / "checkpoints" / names[1], "count-test")
    ck = manifest["extra"]["checkpoint"]
    assert ck["env_steps"] == 40 and ck["updates"] == 4 and ck["resumable"] is True
    assert ck["state"] == {"calls": 4} and arrays["state/total"][0] == 40
    policy = trainers.load_policy(tmp_path / "checkpoints" / names[1])  # also a policy
    assert type(policy) is CountPolicy and policy.total == 40
    assert policy.usage["env_steps"] == 40

    t2 = trainers.make("count-test", chunk=10, tick=1.0)
    t2.fit(ENV, Budget(steps=50), out=tmp_path / "timed", checkpoint_every_seconds=2.5)
    names = sorted(p.name for p in (tmp_path / "timed" / "checkpoints").iterdir())
    assert names == ["step-000000000030", "step-000000000050"]  # every 3 updates, and the end
    assert trainers.latest_checkpoint(tmp_path / "nothing") is None


def test_resume_continues_the_step_count(clock, tmp_path):
    t = trainers.make("count-test", chunk=10)
    t.fit(ENV, Budget(steps=30), seed=5, out=tmp_path / "run")
    ckpt = trainers.latest_checkpoint(tmp_path / "run")
    assert ckpt.name == "step-000000000030"
    seen = []
    t2 = trainers.make("count-test", chunk=10)
    policy = t2.fit(ENV, Budget(steps=55), seed=5, out=tmp_path / "run", resume=ckpt,
                    callback=seen.append)
    assert t2.usage["env_steps"] == 55 and t2.total == 55
    assert t2.calls == 6  # 3 restored from the checkpoint + 10, 10, 5
    assert [p["env_steps"] for p in seen] == [40, 50, 55]
    assert [p["updates"] for p in seen] == [4, 5, 6]
    assert t2.usage["wall_seconds"] == 6.0  # 3 s before + 3 s now
    assert policy.total == 55
    assert trainers.latest_checkpoint(tmp_path / "run").name == "step-000000000055"
    t3 = trainers.make("count-test", chunk=10)
    t3.fit(ENV, Budget(steps=30), resume=ckpt)  # budget already spent: nothing to do
    assert t3.usage["env_steps"] == 30 and t3.calls == 3


def test_resume_refuses_mismatches(clock, tmp_path, caplog):
    t = trainers.make("count-test", chunk=10)
    t.fit(ENV, Budget(steps=20), seed=1, out=tmp_path)
    ckpt = trainers.latest_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=r"another config: chunk=10 \(here 5\)"):
        trainers.make("count-test", chunk=5).fit(ENV, Budget(steps=40), seed=1, resume=ckpt)
    with pytest.raises(CheckpointError, match="was trained on dexenvs/CubeTwoFinger-v1"):
        trainers.make("count-test", chunk=10).fit("dexenvs/CubeGrasp-v2", Budget(steps=40),
                                                  seed=1, resume=ckpt)
    with pytest.raises(CheckpointError, match="expected 'nostate-test'"):
        NoStateTrainer(chunk=10).fit(ENV, Budget(steps=40), resume=ckpt)
    policy_dir = t._policy().save(tmp_path / "policy")
    with pytest.raises(CheckpointError, match="is a policy folder, not a training checkpoint"):
        trainers.make("count-test", chunk=10).fit(ENV, Budget(steps=40), resume=policy_dir)
    caplog.set_level(logging.WARNING, logger="trainers")
    trainers.make("count-test", chunk=10).fit(ENV, Budget(steps=30), seed=2, resume=ckpt)
    assert "started with seed 1 under seed 2" in caplog.text


def test_trainer_without_state_checkpoints_the_policy_only(clock, tmp_path):
    t = NoStateTrainer(chunk=10)
    assert not t.resumable and trainers.make("count-test").resumable
    t.fit(ENV, Budget(steps=20), out=tmp_path)
    ckpt = trainers.latest_checkpoint(tmp_path)
    manifest, arrays = load_checkpoint(ckpt)
    assert manifest["extra"]["checkpoint"]["resumable"] is False
    assert sorted(arrays) == ["policy/total"]
    with pytest.raises(CheckpointError, match="holds no trainer state"):
        NoStateTrainer(chunk=10).fit(ENV, Budget(steps=40), resume=ckpt)
    assert trainers.load_policy(ckpt).total == 20


def test_ctrl_c_writes_a_checkpoint_then_reraises(clock, tmp_path, monkeypatch):
    monkeypatch.setattr(CountTrainer, "interrupt_at", 3)
    t = trainers.make("count-test", chunk=10)
    with pytest.raises(KeyboardInterrupt):
        t.fit(ENV, Budget(steps=100), out=tmp_path, checkpoint_every_seconds=None)
    ckpt = trainers.latest_checkpoint(tmp_path)
    assert ckpt.name == "step-000000000020"  # the interrupted third update never counted
    monkeypatch.setattr(CountTrainer, "interrupt_at", None)
    t2 = trainers.make("count-test", chunk=10)
    t2.fit(ENV, Budget(steps=50), resume=ckpt)
    assert t2.usage["env_steps"] == 50


# --------------------------------------------------------------- reference trainers, real env
def test_reference_action_modes_match_the_env():
    from dexenvs.core.env import ACTION_MODES

    assert trainers.reference.ACTION_MODES == ACTION_MODES


def _rollout(policy, env, seed, steps=5):
    policy.reset(seed)
    env.reset(seed=seed)
    actions = []
    for _ in range(steps):
        a = policy.act(None)
        actions.append(a)
        env.step(a)
    return np.array(actions)


def test_random_policy_runs_and_round_trips(tmp_path):
    trainer = trainers.make("random")
    policy = trainer.fit(ENV, Budget(steps=1000), seed=7)
    assert trainer.usage["env_steps"] == 0 and policy.usage["env_steps"] == 0
    env = gym.make(ENV, action_mode="joint_delta")
    try:
        assert policy.action_mode == "joint_delta" and policy.env_kwargs == {}
        first = _rollout(policy, env, seed=11)
        assert first.shape == (5, *env.action_space.shape) and first.dtype == np.float32
        assert all(env.action_space.contains(a) for a in first)
        assert np.unique(first).size > 20  # really random
        assert not np.array_equal(first, _rollout(policy, env, seed=12))
        policy.save(tmp_path / "random")
        loaded = trainers.load_policy(tmp_path / "random")
        assert type(loaded) is RandomPolicy and loaded.seed == 7
        np.testing.assert_array_equal(_rollout(loaded, env, seed=11), first)
        np.testing.assert_array_equal(_rollout(policy, env, seed=11), first)
    finally:
        env.close()


def test_zero_policy_holds_the_initial_targets(tmp_path):
    trainer = trainers.make("zero")
    policy = trainer.fit(ENV, Budget(seconds=60), out=tmp_path / "run")
    assert trainer.usage["env_steps"] == 0
    assert trainers.latest_checkpoint(tmp_path / "run").name == "step-000000000000"
    policy.save(tmp_path / "zero")
    loaded = trainers.load_policy(tmp_path / "zero")
    assert type(loaded) is ZeroPolicy and loaded.config == {"action_mode": "joint_delta"}
    env = gym.make(ENV, action_mode="joint_delta")
    try:
        env.reset(seed=3)
        ctrl0 = env.unwrapped.data.ctrl.copy()
        loaded.reset(3)
        for _ in range(5):
            a = loaded.act(None)
            assert a.shape == env.action_space.shape and a.dtype == np.float32
            assert not a.any()
            env.step(a)
        np.testing.assert_array_equal(env.unwrapped.data.ctrl, ctrl0)
        np.testing.assert_array_equal(_rollout(policy, env, 3), _rollout(loaded, env, 3))
    finally:
        env.close()
