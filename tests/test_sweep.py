"""Sweeps: local worker processes and a local Ray instance, each job its own result file."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from dexenvs.harness import read_result
from dexenvs.harness.sweep import SweepJob, grid, sweep


def _jobs(tmp_path, **kw):
    return grid(["random", "zero"], ["dexenvs/CubeTwoFinger-v1"], [0], budget_steps=1,
                episodes=2, max_steps=5, results=str(tmp_path), **kw)


def test_local_sweep_writes_one_result_per_job(tmp_path):
    records = sweep(_jobs(tmp_path), workers=2)
    assert [r["job"]["trainer"] for r in records] == ["random", "zero"]
    paths = [r["result"] for r in records]
    assert len(set(paths)) == 2
    for rec in records:
        res = read_result(rec["result"])
        assert res.trainer == rec["job"]["trainer"] and len(res.episodes) == 2


def test_a_failing_job_loses_nothing_else(tmp_path):
    jobs = [*_jobs(tmp_path), SweepJob("random", "dexenvs/NoSuchEnv-v0", 0, budget_steps=1,
                                       episodes=2, results=str(tmp_path))]
    records = sweep(jobs, workers=1)
    assert "error" in records[2] and "NoSuchEnv" in records[2]["error"]
    assert all("result" in r for r in records[:2])


def test_ray_sweep_on_a_local_instance(tmp_path):
    pytest.importorskip("ray", reason="the ray extra is part of the dev extra; CI installs it")
    records = sweep(_jobs(tmp_path), ray_address="local",
                    ray_init_kwargs={"num_cpus": 2, "include_dashboard": False})
    assert all("result" in r for r in records), records
    assert len({r["result"] for r in records}) == 2


def test_cli_sweep(tmp_path):
    out = subprocess.run([sys.executable, "-m", "dexenvs.cli", "sweep", "--trainers", "zero",
                          "--envs", "CubeTwoFinger-v1", "--seeds", "0", "1", "--episodes", "2",
                          "--max-steps", "4", "--results", str(tmp_path)],
                         capture_output=True, text=True, check=True)
    assert "2 of 2 jobs succeeded" in out.stdout
    files = sorted(tmp_path.rglob("*.json"))
    assert len(files) == 2 and all(json.loads(f.read_text())["trainer"] == "zero" for f in files)
    bad = subprocess.run([sys.executable, "-m", "dexenvs.cli", "sweep", "--trainers", "nope",
                          "--envs", "CubeTwoFinger-v1"], check=False, capture_output=True,
                         text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("dexenvs: error:")
