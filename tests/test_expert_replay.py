"""``leaderboards.expert_replay``: the scripted expert's MuJoCo steps replayed through the
contact-proposal template, stage by stage."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch")

from leaderboards import expert_replay  # noqa: E402

ARGS = ["servo_lag=true", "robot_state=commanded", "force_model=cone", "passive_table=true",
        "table_torsion=true", "passive_face=true", "link_torsion=true", "pusher_limit=true",
        "gap_gate=0.02", "links=rh_ffdistal,rh_ffmiddle,rh_thdistal", "contact_normals=link"]


def test_mujocos_mean_wrench_moves_the_template_as_mujoco(tmp_path, capsys):
    """MuJoCo's contacts averaged over each step's substeps, applied to the template's object
    as one wrench, give MuJoCo's velocities after the step: the replay and the averages are
    exact. The replayed substeps follow the env's, every stage is scored, and the results
    are written."""
    out = tmp_path / "replay.json"
    assert expert_replay.main(["--seeds", "1000000", "--horizon", "8", "--json", str(out),
                               *ARGS]) == 0
    res = json.loads(out.read_text())
    assert res["replay_error"] == 0.0
    assert res["steps"] == 8
    assert sorted(res["stages"]) == sorted(expert_replay.STAGES)
    wrench = res["stages"]["wrench"]
    assert wrench["velocity_missed"] < 1e-6 and wrench["spin_missed"] < 1e-6
    assert abs(wrench["spin_kept"] - 1.0) < 1e-6
    # the first fingertip pushes the cube over these steps, and the pipeline prices it
    assert res["links"]["rh_ffdistal"]["touching"] > 0
    assert res["own_loss"] > 0 and res["loss"] > 0
    # the per-step prices add up to the total: the dearest step is at most all of it, and
    # the dearest 5 % of the steps carry at least 5 % of it
    spread = res["own_spread"]
    prices = [c for _, _, c in spread["dearest"]]
    assert prices == sorted(prices, reverse=True) and prices[0] >= spread["median"] > 0
    assert prices[0] <= res["own_loss"] * res["steps"] * (1 + 1e-9)
    assert 0.05 <= spread["top5_share"] <= 1.0
    assert 0 < spread["consistency_median"] <= spread["median"]
    assert [s for s, _, _ in spread["dearest"]] == [1000000] * 3
    assert "passive face" in capsys.readouterr().out


def test_the_replay_runs_the_trainers_default_pipeline():
    """With only the servo model asked for (the trainer's defaults otherwise: free forces, no
    torsions, no cuts) every stage is still scored and MuJoCo's wrench is still exact."""
    res = expert_replay.replay("dexenvs/CubeTwoFinger-v1", [1000000], {"servo_lag": True},
                               horizon=8)
    assert sorted(res["stages"]) == sorted(expert_replay.STAGES)
    assert res["stages"]["wrench"]["velocity_missed"] < 1e-6
    assert "outside_cone" in res["links"]["rh_ffdistal"]


def test_the_replay_needs_the_servo_model():
    with pytest.raises(ValueError, match="servo_lag=true"):
        expert_replay.replay("dexenvs/CubeTwoFinger-v1", [1000000], {}, horizon=2)
    with pytest.raises(ValueError, match="horizon"):
        expert_replay.replay("dexenvs/CubeTwoFinger-v1", [1000000], {"servo_lag": True},
                             horizon=0)
