"""The Gauss-Newton step-cost benchmark (``leaderboards.gn_step_cost``) runs, and its figures
are what it says: timed steps that lower the fixed batch's loss."""

from __future__ import annotations

import pytest

pytest.importorskip("torch")

from leaderboards import gn_step_cost  # noqa: E402


def test_step_cost_measures_both_solvers(tmp_path):
    out = tmp_path / "cost.json"
    assert gn_step_cost.main(["--env", "CubeTwoFinger-v1", "--steps", "2", "--batch", "2",
                              "--settings", "cg_iterations=3", "krylov_block=4 krylov_rounds=2",
                              "--adam-settings", "learning_rate=0.0001",
                              "--json", str(out), "horizon=3", "hidden=[16]", "pool=4",
                              "test_rollouts=2"]) == 0
    import json

    res = json.loads(out.read_text())["results"]
    assert set(res) == {"adam", "adam learning_rate=0.0001", "cg_iterations=3",
                        "krylov_block=4 krylov_rounds=2"}
    assert res["adam learning_rate=0.0001"]["speedup"] > 0
    assert res["adam"]["seconds_per_step"] > 0 and res["adam"]["first_step_seconds"] > 0
    for name in ("cg_iterations=3", "krylov_block=4 krylov_rounds=2"):
        row = res[name]
        assert row["seconds_per_step"] > 0 and row["adam_steps_per_step"] > 0
        assert row["loss_after"] <= row["loss_first"], name  # LM never accepts a rise
    block = res["krylov_block=4 krylov_rounds=2"]
    assert all(4 < d <= 10 for d in block["subspace"])  # 2 rounds of 4 pieces (+ the last step)
    assert res["cg_iterations=3"]["subspace"] == [3, 3]
    with pytest.raises(ValueError, match="steps and batch"):
        gn_step_cost.measure("CubeTwoFinger-v1", steps=0)
