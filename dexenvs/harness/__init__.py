"""The evaluation harness: every trainer's policy scored the same way.

    from dexenvs.harness import evaluate, write_result

    result = evaluate(policy_or_folder, "dexenvs/CubeGrasp-v2", episodes=100, workers=4)
    path = write_result(result)          # leaderboards/results/CubeGrasp-v2/<trainer>/....json

* :func:`evaluate` (``dexenvs.harness.evaluate``): the episode protocol, the per-episode
  records and the aggregates with bootstrap CIs, on the frozen :data:`EVAL_SEEDS`.
* :class:`Result`, :func:`validate_result`, :func:`write_result`, :func:`read_result`
  (``dexenvs.harness.result``): the result JSON, its schema, append-only writing.
* ``dexenvs.harness.safety``: the per-episode safety rules behind ``safe_deploy_rate``.
* ``dexenvs.harness.video``: GIF/MP4 writing.

Not imported by ``import dexenvs``; importing it loads no MuJoCo model and no torch.
"""

from dexenvs.harness.evaluate import EVAL_SEEDS, bootstrap_ci, evaluate
from dexenvs.harness.result import (
    RESULT_SCHEMA,
    EpisodeRecord,
    Result,
    ResultError,
    read_result,
    validate_result,
    write_result,
)

__all__ = ["EVAL_SEEDS", "RESULT_SCHEMA", "EpisodeRecord", "Result", "ResultError",
           "bootstrap_ci", "evaluate", "read_result", "validate_result", "write_result"]
