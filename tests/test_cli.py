"""The ``dexenvs`` command line, run as a user runs it: in a subprocess, from a scratch folder.

Most tests go through ``python -m dexenvs.cli``; one checks the ``dexenvs`` console script.
``train``/``eval``/``render`` use the reference trainers (``random``, ``zero``) from
``trainers`` and the harness (``dexenvs.harness``), with episodes capped by ``--max-steps``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import dexenvs

REPO = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).parent / "fixtures" / "results"
ENV = "dexenvs/CubeTwoFinger-v1"  # the smallest action space: the quickest episodes


def run(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO),
                                                       os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, "-m", "dexenvs.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout, check=False)


def assert_user_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit status 2 and exactly one stderr line ``dexenvs: error: ...`` (no traceback)."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("dexenvs: error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# ---------------------------------------------------------------------------- cheap commands
def test_importing_the_cli_loads_no_trainer_harness_torch_or_matplotlib():
    code = ("import sys, dexenvs.cli; "
            "print([m for m in ('trainers', 'dexenvs.harness', 'torch', 'matplotlib', "
            "'mujoco', 'leaderboards.build') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=REPO).stdout.strip()
    assert out == "[]"


@pytest.mark.parametrize("command", [[], ["list"], ["info"], ["train"], ["eval"], ["render"],
                                     ["leaderboard"], ["leaderboard", "build"]])
def test_help_on_every_subcommand(command, tmp_path):
    proc = run(*command, "--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: dexenvs"), proc.stdout
    assert not proc.stderr


def test_list_shows_every_registered_id_with_a_description(tmp_path):
    proc = run("list", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == len(dexenvs.ENV_IDS)
    for env_id, line in zip(dexenvs.ENV_IDS, lines, strict=True):
        first, _, description = line.partition(" ")
        assert first == env_id
        assert len(description.strip()) > 10, line
    assert "lift it" in proc.stdout  # CubeGrasp's docstring summary


def test_info_shows_spaces_observation_layout_reward_terms_and_success_rule(tmp_path):
    env_id = "dexenvs/CubeGrasp-v2"
    proc = run("info", env_id, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    env = gym.make(env_id)
    try:
        layout = env.unwrapped.obs_layout
        assert f"action space: Box shape {env.action_space.shape}" in out
        assert f"observation space: Box shape {env.observation_space.shape}" in out
    finally:
        env.close()
    assert "observation layout:" in out
    for name, sl in layout.items():
        assert any(line.split()[:2] == [name, f"[{sl.start}:{sl.stop}]"]
                   for line in out.splitlines()), name
    assert "reward terms: " in out and "lift" in out
    assert "**Success**" in out  # the task docstring, with its success rule


def test_info_takes_short_names_and_env_kwargs(tmp_path):
    proc = run("info", "CubeGrasp", "mount=floating", "touch=true", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("dexenvs/CubeGrasp-v2\n")
    assert "mount: floating" in proc.stdout and "touch " in proc.stdout


@pytest.mark.parametrize(("args", "needles"), [
    ([], ("no command given",)),
    (["info", "dexenvs/Nope-v0"], ("unknown env id", "Nope")),
    (["info", "dexenvs/CubeGrasp-v1"], ("unknown env id", "did you mean dexenvs/CubeGrasp-v2")),
    (["info", ENV, "mount=moon"], ("mount",)),  # ValueError from the env
    (["info", ENV, "notakeyvalue"], ("key=value",)),
    (["info", ENV, "no_such_kwarg=1"], ("no_such_kwarg",)),  # TypeError from gym.make
    (["info", ENV, "--bogus"], ("unrecognized arguments: --bogus",)),
    (["list", "--bogus"], ("unrecognized arguments",)),
    (["eval", "--episodes", "many", "--policy", "x"], ("--episodes",)),
    (["train", "--trainer", "nope", "--env", ENV], ("unknown trainer", "random", "zero")),
    (["train", "--trainer", "nope", "--help"], ("unknown trainer",)),
    (["train", "--trainer", "random"], ("--env",)),
    (["train", "--trainer", "random", "--env", "dexenvs/Nope-v0"], ("unknown env id",)),
    (["train", "--trainer", "random", "--env", ENV, "no_such_field=1"], ("no_such_field",)),
    (["train", "--trainer", "random", "--env", ENV, "--budget-seconds", "-1"], ("seconds",)),
    (["eval"], ("--policy",)),
    (["eval", "--policy", "missing-folder"], ("missing-folder", "does not exist")),
    (["eval", "--trainer", "random"], ("--env",)),
    (["eval", "--trainer", "nope", "--env", ENV], ("unknown trainer",)),
    (["eval", "--trainer", "random", "--env", ENV, "--seeds", "5"], ("--seeds", "A:B")),
    (["eval", "--trainer", "random", "--env", ENV, "--seeds", "9:3"], ("--seeds",)),
    (["eval", "--trainer", "random", "--env", ENV, "--seeds", "a:b"], ("--seeds",)),
    (["eval", "--trainer", "random", "--env", ENV, "--seeds", "0:3", "--episodes", "5"],
     ("disagrees",)),
    (["render", "dexenvs/Nope-v0", "--out", "x.gif"], ("unknown env id",)),
    (["render", ENV, "--out", "x.avi"], (".gif",)),
    (["render", "--out", "x.gif"], ("env ID",)),
    (["render", "--policy", "missing-folder", "--out", "x.gif"], ("does not exist",)),
    (["leaderboard"], ("build",)),
    (["leaderboard", "build", "--results", "missing-folder"], ("missing-folder",)),
])
def test_user_mistakes_print_one_line_and_exit_2(args, needles, tmp_path):
    assert_user_error(run(*args, cwd=tmp_path), *needles)


def test_a_corrupt_or_foreign_policy_folder_is_a_checkpoint_error(tmp_path):
    bad = tmp_path / "bad-policy"
    bad.mkdir()
    (bad / "manifest.json").write_text("{ not json")
    assert_user_error(run("eval", "--policy", str(bad), cwd=tmp_path), "bad-policy")
    (bad / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    assert_user_error(run("render", "--policy", str(bad), "--out", "x.gif", cwd=tmp_path))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_user_error(run("eval", "--policy", str(empty), cwd=tmp_path), "empty")


# ---------------------------------------------------------------------------- trainers
def test_train_help_lists_the_trainers_config_fields_with_their_docstrings(tmp_path):
    from trainers.api import config_fields

    fields = config_fields("random")
    assert fields, "the random trainer has config fields"
    for flag in ("--help", "--list-config"):
        proc = run("train", "--trainer", "random", flag, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.startswith("usage: dexenvs train")
        assert "config fields of trainer 'random'" in proc.stdout
        for name, _, default, doc in fields:
            assert f"{name} (" in proc.stdout and repr(default) in proc.stdout
            assert doc.split()[0] in proc.stdout
    proc = run("train", "--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert ("trainers: contact_gn, expert, random, sb3_her, sb3_ppo, sb3_sac, sb3_td3, "
            "torchrl_ppo, zero") in proc.stdout, proc.stdout


def test_train_eval_render_and_leaderboard_end_to_end(tmp_path):
    from dexenvs.harness import read_result

    # train: the policy folder goes under the default run folder, and the path is printed
    proc = run("train", "--trainer", "random", "action_mode=joint_pos", "--env", ENV,
               "--budget-steps", "1", "--seed", "3", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    run_dir = Path("outputs") / "random" / "CubeTwoFinger-v1" / "seed3"
    policy = run_dir / "policy"
    assert (tmp_path / policy / "manifest.json").is_file()
    assert str(policy) in proc.stdout
    manifest = json.loads((tmp_path / policy / "manifest.json").read_text())
    assert manifest["trainer"] == "random" and manifest["env_id"] == ENV
    assert manifest["config"]["action_mode"] == "joint_pos"
    # training again into the same folder is refused, not overwritten
    assert_user_error(run("train", "--trainer", "random", "--env", ENV, "--budget-steps", "1",
                          "--seed", "3", cwd=tmp_path), "already exists")

    # eval: a result file under --results, with the seeds asked for and a summary printed
    proc = run("eval", "--policy", str(run_dir), "--seeds", "1000000:1000002", "--max-steps",
               "3", "--results", "res", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    files = sorted((tmp_path / "res").rglob("*.json"))
    assert len(files) == 1 and files[0].parent.parts[-2:] == ("CubeTwoFinger-v1", "random")
    assert "success at end" in proc.stdout and "safe deploy" in proc.stdout
    assert f"wrote res/CubeTwoFinger-v1/random/{files[0].name}" in proc.stdout
    result = read_result(files[0])
    assert result.eval_seeds == [1_000_000, 1_000_001]
    assert result.trainer == "random" and result.env_id == ENV
    assert result.trainer_config["command"].startswith("dexenvs train --trainer random")
    assert result.policy_path is not None and result.policy_path.endswith("policy")

    # --json prints the result; --no-save writes nothing
    proc = run("eval", "--policy", str(policy), "--episodes", "1", "--max-steps", "2", "--json",
               "--no-save", "--results", "res", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["env_id"] == ENV and len(d["episodes"]) == 1
    assert len(list((tmp_path / "res").rglob("*.json"))) == 1

    # render the trained policy
    proc = run("render", "--policy", str(policy), "--out", "policy.gif", "--steps", "3",
               cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "policy.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    assert "policy.gif" in proc.stdout

    # leaderboard build from what eval wrote
    proc = run("leaderboard", "build", "--results", "res", "--out", "lb", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    readme = (tmp_path / "lb" / "README.md").read_text()
    assert f"## {ENV}" in readme and "| random" in readme
    assert (tmp_path / "lb" / "plots" / "CubeTwoFinger-v1_success.png").is_file()


def test_eval_a_reference_trainer_without_a_policy_folder(tmp_path):
    from dexenvs.harness import EVAL_SEEDS

    proc = run("eval", "--trainer", "zero", "--env", ENV, "--episodes", "2", "--max-steps", "2",
               "--json", "--no-save", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["trainer"] == "zero" and d["eval_seeds"] == list(EVAL_SEEDS[:2])
    assert d["policy_path"] is None
    assert not (tmp_path / "leaderboards").exists()  # --no-save


def test_render_random_actions_writes_a_gif(tmp_path):
    # env kwargs may follow the options
    proc = run("render", "CubeTwoFinger", "--out", "clips/random.gif", "--steps", "4",
               "mount=floating", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    gif = tmp_path / "clips" / "random.gif"
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a") and gif.stat().st_size > 5_000
    assert "5 frames" in proc.stdout and "random actions" in proc.stdout
    assert not list(gif.parent.glob(".*")), "temporary files left behind"


def test_leaderboard_build_from_the_fixtures_reports_the_malformed_file(tmp_path):
    proc = run("leaderboard", "build", "--results", str(FIXTURES), "--out", "lb", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "5 result(s) on 2 env(s)" in proc.stdout
    assert "skipped malformed.json: " in proc.stdout
    assert (tmp_path / "lb" / "README.md").is_file()


def test_the_console_script(tmp_path):
    script = shutil.which("dexenvs") or str(Path(sys.executable).with_name("dexenvs"))
    if not Path(script).exists():
        pytest.skip("the `dexenvs` console script is not installed (pip install -e . --no-deps)")
    proc = subprocess.run([script, "list"], cwd=tmp_path, capture_output=True, text=True,
                          check=False, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert dexenvs.ENV_IDS[0] in proc.stdout
    proc = subprocess.run([script, "info", "dexenvs/Nope-v0"], cwd=tmp_path,
                          capture_output=True, text=True, check=False, timeout=120)
    assert_user_error(proc, "unknown env id")
