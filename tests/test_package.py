"""Packaging promises: cheap import, ids from the registry, README in sync, quickstart runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from dexenvs.docs import render_readme

REPO = Path(__file__).resolve().parents[1]


def test_import_registers_without_torch_or_mujoco():
    code = ("import sys, gymnasium; import dexenvs; "
            "print(len(dexenvs.ENV_IDS), 'torch' in sys.modules, 'mujoco' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [str(len(__import__("dexenvs").ENV_IDS)), "False", "False"]


def test_readme_env_table_is_generated_from_the_registry():
    text = (REPO / "README.md").read_text()
    assert render_readme(text) == text, "run `python -m dexenvs.docs --write`"


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert f"```bash\n{ci}\n```" in readme


def test_quickstart_trains_evaluates_records_and_ranks(tmp_path):
    out = tmp_path / "qs"
    proc = subprocess.run([sys.executable, "-m", "dexenvs.quickstart", "--budget-seconds", "5",
                           "--episodes", "2", "--workers", "1", "--out", str(out)],
                          check=True, capture_output=True, text=True, cwd=tmp_path)
    from dexenvs.harness import read_result

    results = list((out / "results").rglob("*.json"))
    assert len(results) == 1
    result = read_result(results[0])
    assert result.env_id == "dexenvs/CubeTwoFinger-v1" and len(result.episodes) == 2
    manifest = json.loads((out / "policy" / "contact_gn_CubeTwoFinger-v1" / "manifest.json")
                          .read_text())
    assert manifest["trainer"] == "contact_gn"  # the default: the contact-proposal trainer
    assert (out / "contact_gn_CubeTwoFinger-v1.gif").stat().st_size > 10_000
    board = (out / "leaderboard" / "README.md").read_text()
    assert "CubeTwoFinger-v1" in board and "contact_gn:gn" in board
    assert list((out / "leaderboard" / "plots").glob("*.png"))
    for key in ("policy", "result", "video", "leaderboard"):
        assert key in proc.stdout
    assert not list(out.rglob(".*.tmp*")), "temporary files left behind"


def test_committed_leaderboard_has_reference_rows_for_every_id():
    import dexenvs
    from dexenvs.harness import read_result

    root = REPO / "leaderboards" / "results"
    for env_id in dexenvs.ENV_IDS:
        name = env_id.rsplit("/", maxsplit=1)[-1]
        for trainer in ("random", "zero"):
            files = sorted((root / name / trainer).glob("*.json"))
            assert files, f"no {trainer} result for {env_id}: run leaderboards/run_reference.sh"
            result = read_result(files[-1])
            assert result.env_id == env_id and len(result.episodes) == 100
    assert "dexenvs/Wipe-v2" in (REPO / "leaderboards" / "README.md").read_text()


def test_committed_leaderboard_has_an_expert_row_for_every_id_with_an_expert():
    import gymnasium as gym

    import dexenvs
    from dexenvs.experts import NO_EXPERT
    from dexenvs.harness import read_result

    root = REPO / "leaderboards" / "results"
    for env_id in dexenvs.ENV_IDS:
        env = gym.make(env_id)
        task = type(env.unwrapped.task).__name__
        env.close()
        files = sorted((root / env_id.rsplit("/", maxsplit=1)[-1] / "expert").glob("*.json"))
        if task in NO_EXPERT:
            assert not files, f"{env_id} has expert rows but is listed in NO_EXPERT"
            continue
        assert files, f"no expert result for {env_id}: run leaderboards/run_experts.sh"
        result = read_result(files[-1])
        assert result.env_id == env_id and len(result.episodes) == 100


#: The RL-baseline rows the leaderboard must carry (issue 7): (trainer, env name).
BASELINE_ROWS = [(t, e) for e in ("CubeGrasp-v2", "CubeReorient-v1", "CubeTwoFinger-v1",
                                  "WheelTurn-v1", "PickPlace-v2")
                 for t in ("sb3_ppo", "sb3_sac")] + [("sb3_her", "CubeReorient-v1")]


def test_committed_leaderboard_has_the_rl_baseline_rows():
    from dexenvs.harness import read_result

    root = REPO / "leaderboards" / "results"
    for trainer, name in BASELINE_ROWS:
        files = sorted((root / name / trainer).glob("*.json"))
        assert files, f"no {trainer} row for {name}: run leaderboards/run_baselines.sh"
        result = read_result(files[-1])
        assert len(result.episodes) == 100 and result.eval_seeds[0] == 1_000_000
        assert result.training["wall_seconds"] > 60  # a real training run, not a smoke test
        assert result.learning_curve, f"{trainer} on {name} has no learning curve"
        assert result.trainer_config["command"].startswith(f"dexenvs train --trainer {trainer}")


#: The contact_gn rows (issue 8): the method's two solvers and, on CubeGrasp, the penalty baseline.
CONTACT_GN_ROWS = {"CubeTwoFinger-v1": ("gn", "adam", "penalty"),
                   "CubeGrasp-v2": ("gn", "adam", "penalty"),
                   **{f"CubeFlip{a}-v1": ("gn", "adam") for a in "XYZ"},
                   "WheelTurn-v1": ("gn", "adam")}


def test_committed_leaderboard_has_the_contact_gn_rows_and_their_measurements():
    import json

    from dexenvs.harness import read_result

    root = REPO / "leaderboards"
    for name, wanted in CONTACT_GN_ROWS.items():
        summary = json.loads((root / "plots" / f"contact_gn_{name}.json").read_text())
        assert summary["seconds"] >= 300 and summary["threads"] == 1
        assert {"gn", "adam"} <= set(summary["curves"]) and "ratio" in summary["ratio"]
        assert (root / "plots" / f"contact_gn_{name}.png").is_file()
        for label in wanted:
            row = summary["rows"][label]
            result = read_result(REPO / row["path"])
            assert result.trainer == "contact_gn" and len(result.episodes) == 100
            model = "penalty" if label == "penalty" else "proposed"
            assert result.trainer_config["contact_model"] == model
            assert result.training["wall_seconds"] >= 295
        agreement = summary["agreement"]["pairs"]
        assert agreement and all("contact_agreement" in v for v in agreement.values())
        # a table pair only where the cube rests on the table (not in the hand, not the wheel)
        assert ("table" in agreement) == name.startswith(("CubeTwoFinger", "CubeGrasp"))
