"""``leaderboards.replan``: receding-horizon replanning of the contact-proposal residual from
MuJoCo's state."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch


def test_shifted_advances_the_plan_and_holds_its_last_output():
    from leaderboards.replan import shifted

    raw = torch.arange(2 * 5 * 3, dtype=torch.float64).reshape(2, 5, 3)
    out = shifted(raw, 2)
    assert out.shape == raw.shape
    assert torch.equal(out[:, :3], raw[:, 2:])
    assert torch.equal(out[:, 3], raw[:, 4]) and torch.equal(out[:, 4], raw[:, 4])
    whole = shifted(raw, 5)  # every step executed: the last output over the whole horizon
    assert torch.equal(whole, raw[:, 4:5].repeat(1, 5, 1))
    out[0, 0, 0] = -1.0
    assert raw[0, 2, 0] == 6.0  # a copy, not a view


def test_the_first_segment_runs_the_plan_as_plan_search_does(tmp_path):
    """With a loaded plan and one replan that executes all of it, the loop is plan_search's
    open loop: MuJoCo's cube is where plan_search's run of the same plan leaves it, step by
    step."""
    from leaderboards import plan_search, replan

    plans = tmp_path / "plans.npz"
    searched = tmp_path / "search.json"
    seeds = ["--seeds", "1000000", "1000001"]
    assert plan_search.main(["--env", "CubeTwoFinger-v1", *seeds, "--iterations", "3",
                             "--horizon", "4", "--ramp", "0", "--save-plans", str(plans),
                             "--json", str(searched), "hidden=16"]) == 0
    out = tmp_path / "replan.json"
    assert replan.main(["--env", "CubeTwoFinger-v1", *seeds, "--steps", "4", "--horizon", "4",
                        "--every", "4", "--load-plans", str(plans), "--json", str(out),
                        "hidden=16"]) == 0
    ref = json.loads(searched.read_text())["seeds"]
    res = json.loads(out.read_text())
    assert res["result"]["replans"] == 1
    for s, r in res["result"]["seeds"].items():
        assert len(r["trace"]) == 4 and len(r["segments"]) == 1
        for a, b in zip(r["trace"], ref[s]["trace"]["open"], strict=True):
            assert a["goal_rot"] == pytest.approx(b["goal_rot"], abs=1e-9)
            assert a["goal_pos"] == pytest.approx(b["goal_pos"], abs=1e-9)
        # the segment's predicted turn is the plan's
        assert r["segments"][0]["predicted"] == pytest.approx(ref[s]["turn"]["plan"], abs=1e-6)
        assert r["segments"][0]["realised"] == pytest.approx(r["turn"], abs=1e-9)


def test_forces_delivered_run_the_plan_as_plan_search_applies_them(tmp_path, capsys):
    """With ``--deliver forces`` one replan executing a whole loaded plan is plan_search's
    forces-applied run of it (the reset hand does not reach the cube there), step by step; the
    segment's MuJoCo moment is the applied one. Without the commanded robot state, or with an
    unknown delivery, the script refuses."""
    from leaderboards import plan_search, replan

    plans, searched = tmp_path / "plans.npz", tmp_path / "search.json"
    seeds, config = ["--seeds", "1000000", "1000001"], ["hidden=16", "robot_state=commanded"]
    assert plan_search.main(["--env", "CubeTwoFinger-v1", *seeds, "--iterations", "3",
                             "--horizon", "4", "--ramp", "0", "--save-plans", str(plans),
                             "--json", str(searched), *config]) == 0
    out = tmp_path / "replan.json"
    assert replan.main(["--env", "CubeTwoFinger-v1", *seeds, "--steps", "4", "--horizon", "4",
                        "--every", "4", "--load-plans", str(plans), "--deliver", "forces",
                        "--json", str(out), *config]) == 0
    ref = json.loads(searched.read_text())["seeds"]
    res = json.loads(out.read_text())
    assert res["deliver"] == "forces"
    for s, r in res["result"]["seeds"].items():
        for a, b in zip(r["trace"], ref[s]["trace"]["forced"], strict=True):
            assert a["goal_rot"] == pytest.approx(b["goal_rot"], abs=1e-9)
            assert a["goal_pos"] == pytest.approx(b["goal_pos"], abs=1e-9)
        m = r["segments"][0]["moment"]
        assert m["hand"] == 0.0  # the hand touches nothing
        assert m["links"] == pytest.approx(m["plan"], rel=0.2)  # the plan's, at MuJoCo's pose
        assert r["safe"]
    assert replan.main(["--seeds", "5", "--deliver", "forces", "hidden=16"]) == 2
    assert "set robot_state=commanded" in capsys.readouterr().err
    with pytest.raises(ValueError, match="deliver must be one of fingers, forces"):
        replan.replan("dexenvs/CubeTwoFinger-v1", [5], {}, deliver="hand")


def test_replan_script(tmp_path, capsys):
    """A short replanning run from a fresh first search: the loop replans every ``every``
    steps, reports success, safety and the segments' turns; bad input is refused."""
    from leaderboards import replan

    out = tmp_path / "replan.json"
    rc = replan.main(["--env", "CubeTwoFinger-v1", "--frozen", "2", "--steps", "7",
                      "--horizon", "4", "--every", "3", "--iterations", "2",
                      "--first-iterations", "2", "--json", str(out), "hidden=16"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "3 replans of 4 steps every 3 steps" in text and "over 2 seeds: success" in text
    res = json.loads(out.read_text())
    assert res["result"]["replans"] == 3 and len(res["result"]["loss"]) == 3
    assert len(res["result"]["terms"]) == 3 and "task_rot" in res["result"]["terms"][0]
    for r in res["result"]["seeds"].values():
        assert len(r["trace"]) == 7 and len(r["segments"]) == 3  # 3 + 3 + 1 steps
        assert set(r["success"]) == {"end", "once"} and isinstance(r["safe"], bool)
        assert r["start"]["goal_rot"] > 0.1  # the frozen seeds start away from the goal
        assert r["trace"][-1] == r["end"]
        # the segments' realised turns add up to the episode's
        assert sum(g["realised"] for g in r["segments"]) == pytest.approx(r["turn"], abs=1e-6)
        for g in r["segments"]:  # the links' moments about the vertical, plan and MuJoCo
            assert set(g["moment"]) == {"plan", "links", "hand"}
            assert all(abs(v) < 0.1 for v in g["moment"].values())
            # per step: the turns add up to the segment's, the moments average to its mean
            steps = g["steps"]
            assert len(steps) == (1 if g is r["segments"][-1] else 3)
            assert sum(x["realised"] for x in steps) == pytest.approx(g["realised"], abs=1e-9)
            assert sum(x["predicted"] for x in steps) == pytest.approx(g["predicted"], abs=1e-9)
            assert np.mean([x["plan"] for x in steps]) == pytest.approx(g["moment"]["plan"])
            assert all(x["push"] >= 0 and np.isfinite(x["support"]) for x in steps)
    s = res["summary"]
    assert s["seeds"] == 2 and 0 <= s["success_end"] <= 1 and 0 <= s["safe"] <= 1
    assert np.isfinite(s["median_end_goal_rot"])
    assert replan.main(["--frozen", "1", "--horizon", "3", "--every", "4"]) == 2
    assert replan.main(["--frozen", "1", "--steps", "0"]) == 2
    assert replan.main(["--frozen", "1", "--ramp", "2"]) == 2
    assert replan.main(["--frozen", "1", "--replan-ramp", "-1"]) == 2
    assert replan.main(["--seeds", "5", "--load-plans", str(tmp_path / "none.npz")]) == 2
    bad = tmp_path / "bad.npz"
    np.savez(bad, raw=np.zeros((1, 2, 3)), seeds=np.array([5]))
    assert replan.main(["--seeds", "5", "--horizon", "3", "--every", "1",
                        "--load-plans", str(bad)]) == 2
    assert replan.main(["--seeds", "6", "--load-plans", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "must not exceed the horizon" in err and "steps must be an int >= 1" in err
    assert "--ramp" in err and "replan_ramp must be in [0, 1]" in err
    assert "first plans have shape" in err and "holds plans of seeds" in err


def test_summary_compares_the_predicted_and_realised_turns():
    from leaderboards.replan import summary

    def row(pred, real, end):
        return {"segments": [{"predicted": p, "realised": r}
                             for p, r in zip(pred, real, strict=True)],
                "success": {"end": end, "once": end}, "safe": True,
                "start": {"goal_rot": 1.0, "goal_pos": 0.0},
                "end": {"goal_rot": 0.05 if end else 0.9, "goal_pos": 0.01}}

    # MuJoCo turns half of what each plan predicts: ratio 0.5, one sign, correlation 1
    res = {"seeds": {1: row([0.1, 0.2], [0.05, 0.1], True), 2: row([0.0, 0.0], [0.0, 0.0], False)}}
    s = summary(res)
    assert s["seeds"] == 2 and s["segments"] == 4 and s["turning_segments"] == 2
    assert s["success_end"] == 0.5 and s["safe"] == 1.0
    assert s["realised_over_predicted"] == pytest.approx(0.5)
    assert s["same_sign_share"] == 1.0 and s["correlation"] == pytest.approx(1.0)
    assert s["median_end_goal_rot"] == pytest.approx(0.475)
    # the other way round: negative ratio, no shared sign
    s = summary({"seeds": {1: row([0.1, 0.3], [-0.1, -0.3], False)}})
    assert s["realised_over_predicted"] == pytest.approx(-1.0) and s["same_sign_share"] == 0.0
    assert s["correlation"] == pytest.approx(-1.0)
    # no plan turns: nothing to compare
    s = summary({"seeds": {1: row([0.0, 0.0], [0.1, 0.0], False)}})
    assert s["turning_segments"] == 0 and s["realised_over_predicted"] is None
    assert s["correlation"] is None


def test_plan_moment_sums_the_links_levers_and_torsion():
    """A link's 1 N push along y at 1 cm along the object's x turns it by 0.01 N m about the
    vertical; turned a quarter about z the same object point lies along world y, and the push
    gives -0.01; a link's torsion about the vertical adds to it; the table pair counts not."""
    from types import SimpleNamespace

    from leaderboards.replan import plan_moment

    t = SimpleNamespace(link_names=("a", "b"))
    pts = torch.tensor([[[0.01, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -0.01]]])
    f = torch.tensor([[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    axes = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    c = SimpleNamespace(obj_points=pts, forces=f, link_torsion=torch.tensor([[0.0, 0.002]]),
                        link_axes=axes)
    level = SimpleNamespace(quat=torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    assert plan_moment(t, level, c, 0) == pytest.approx(0.012)
    half = np.sqrt(0.5)
    quarter = SimpleNamespace(quat=torch.tensor([[half, 0.0, 0.0, half]]))
    c.forces = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    c.link_torsion = None
    assert plan_moment(t, quarter, c, 0) == pytest.approx(-0.01)
