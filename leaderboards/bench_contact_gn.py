"""Measures the contact-proposal trainer (``contact_gn``) against its targets, per task:

1. trains it with each solver (Gauss-Newton, Adam and gradient descent at several learning
   rates) for the same wall-clock budget on one CPU thread each (``threads=1``), seed 0 (or
   every seed of ``--seeds``), through ``dexenvs train`` (so every run is a normal policy
   folder with its command recorded);
2. prints the speed ratio: the time Adam takes to reach its best held-out loss divided by the
   time Gauss-Newton takes to reach that same loss (the target is >= 3; "never" when GN does not
   get there), and the same ratio at the best loss GN reaches (``ratio_at_gn_best``; "never"
   when Adam does not get there). The held-out loss is the same residual at full consistency
   on rollouts from reset states no update saw, logged every ``test_every`` seconds, so it is
   comparable across solvers and along the continuation schedule. With several ``--seeds``
   it prints the ratio of every seed and the pooled one (:func:`pooled_ratio`: medians over
   the seeds, so that one lucky or unlucky run does not decide it). Each ``adam:LR`` listed
   is compared with GN the same way, and the Adam setting with the lowest median best is
   named (the fairest baseline listed);
3. plots held-out loss against wall-clock minutes for all solvers, as the paper's Fig. 5 does
   (``leaderboards/plots/contact_gn_<env>.png``);
4. evaluates the GN and Adam policies (and the ``penalty`` soft-contact baseline when listed)
   with the harness on the frozen seeds (the leaderboard rows, written to ``--results``) and
   measures, for the better of GN and Adam, the agreement between its
   proposed contact forces and MuJoCo's;
5. with ``--fidelity N`` (default 10), scores every proposed-contact policy's template plan
   on the first N frozen seeds beside MuJoCo's open and closed loop, over the episode
   (:mod:`leaderboards.plan_fidelity`: success in the plan against success in MuJoCo, and the
   table's share of the plan's positive work on the object);
6. writes everything to ``leaderboards/plots/contact_gn_<env>.json`` and prints one line per
   task: ``<env> ratio=<r> gn=<success> adam=<success>``.

    python -m leaderboards.bench_contact_gn --envs CubeTwoFinger-v1 --seconds 300
    python -m leaderboards.bench_contact_gn --envs CubeFlipZ-v1 --solvers gn adam
    python -m leaderboards.bench_contact_gn --seconds 20 --solvers gn adam --eval 5  # quick look
    python -m leaderboards.bench_contact_gn --solvers gn adam --gn-overrides batch=256 \
        cg_iterations=30 --tag gn_b256_cg30  # GN with 256 rollouts and 30 CG iterations a step
    python -m leaderboards.bench_contact_gn --envs CubeTwoFinger-v1 --solvers gn adam \
        --seeds 0 1 2 --eval 0 --tag seeds3  # the ratio over three seeds, no harness scoring

Runs go two at a time by default (``--parallel``), one per core, each on one thread.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ENVS = ("CubeTwoFinger-v1", "CubeGrasp-v2")
# Adam at 1e-3 is the trainer's default; at 3e-4 and 1e-4 it goes lower on CubeTwoFinger
# (trainers/contact_gn/STUDY.md), so the default comparison lists them too. The committed
# untagged runs predate them.
DEFAULT_SOLVERS = ("gn", "adam", "adam:0.0003", "adam:0.0001", "gd:0.001", "penalty",
                   "gd:0.0001")
SCORED = ("gn", "adam", "penalty", "penalty:adam")  # evaluated in MuJoCo with the harness


def _spec(solver: str) -> tuple[str, dict]:
    """``"gd:0.01"`` -> (label, config overrides); ``"penalty"`` is the soft-contact baseline
    (``contact_model=penalty``) solved with Gauss-Newton, ``"penalty:adam"`` the same solved
    with Adam."""
    if solver in ("penalty", "penalty:adam"):
        return solver.replace(":", "-"), {"solver": "adam" if solver.endswith("adam") else "gn",
                                          "contact_model": "penalty", "threads": 1}
    name, _, lr = solver.partition(":")
    if name not in ("gn", "adam", "gd"):
        raise SystemExit(f"unknown solver {solver!r}: use gn, adam[:LR], gd[:LR], penalty or "
                         f"penalty:adam")
    overrides = {"solver": name, "threads": 1}
    if lr:
        overrides["learning_rate"] = float(lr)
    return solver.replace(":", "-lr"), overrides


def time_to_reach(curve: list[dict], level: float) -> float | None:
    """Wall seconds of the first held-out evaluation at or below ``level`` (None: never)."""
    for p in curve:
        if p.get("test_loss") is not None and p["test_loss"] <= level:
            return float(p["wall_seconds"])
    return None


def speed_ratio(gn: list[dict], adam: list[dict]) -> dict:
    """The target's ratio: Adam's time to its best held-out loss over GN's time to that loss."""
    tests = [p for p in adam if p.get("test_loss") is not None]
    if not tests:
        raise ValueError("the Adam curve has no held-out loss")
    best = min(p["test_loss"] for p in tests)
    t_adam = time_to_reach(adam, best)
    t_gn = time_to_reach(gn, best)
    gn_best = min((p["test_loss"] for p in gn if p.get("test_loss") is not None), default=None)
    out = {"adam_best": best, "adam_seconds": t_adam, "gn_seconds": t_gn, "gn_best": gn_best,
           "ratio": (t_adam / t_gn) if t_gn else None}
    if gn_best is not None:  # the same comparison at the level GN does reach
        t_gn_own, t_adam_gn = time_to_reach(gn, gn_best), time_to_reach(adam, gn_best)
        out.update({"gn_seconds_to_gn_best": t_gn_own, "adam_seconds_to_gn_best": t_adam_gn,
                    "ratio_at_gn_best": (t_adam_gn / t_gn_own) if t_adam_gn and t_gn_own
                    else None})
    return out


def best_loss(curve: list[dict]) -> float | None:
    """The lowest held-out loss of a run (None: it logged none)."""
    return min((p["test_loss"] for p in curve if p.get("test_loss") is not None), default=None)


def median_time(times: list[float | None]) -> float | None:
    """The median of times to reach a level, a run that never reaches it counting as
    infinitely late (None: the median itself is never)."""
    if not times:
        raise ValueError("no runs")
    xs = sorted(math.inf if t is None else float(t) for t in times)
    n = len(xs)
    m = xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])
    return None if math.isinf(m) else m


def pooled_ratio(gn: list[list[dict]], adam: list[list[dict]]) -> dict:
    """The target's ratio over several seeds. The level is the median of Adam's per-seed best
    held-out losses (the best loss a typical Adam run reaches); each solver's time is the
    median over its runs of the time to reach that level, a run that never does counting as
    infinitely late; the ratio is Adam's median time over GN's (None: GN's median run never
    gets there). The same at the median of GN's per-seed bests (``ratio_at_gn_best``), and at
    the median of Adam's last held-out losses (``ratio_at_adam_final``: a looser reading of
    "the final loss Adam reaches", higher than its best where Adam's loss jumps). Use an
    odd number of seeds: with an even one the median of the times averages the two middle
    runs, and one of them may never get there."""
    if not gn or not adam:
        raise ValueError("need at least one run of each solver")
    adam_bests = [best_loss(c) for c in adam]
    gn_bests = [best_loss(c) for c in gn]
    if None in adam_bests or None in gn_bests:
        raise ValueError("every run needs a held-out loss")
    adam_finals = [next(p["test_loss"] for p in reversed(c) if p.get("test_loss") is not None)
                   for c in adam]
    out: dict = {"runs": {"gn": len(gn), "adam": len(adam)},
                 "adam_bests": adam_bests, "gn_bests": gn_bests, "adam_finals": adam_finals}
    for name, bests in (("", adam_bests), ("_at_gn_best", gn_bests),
                        ("_at_adam_final", adam_finals)):
        level = float(statistics.median(bests))
        t_adam = median_time([time_to_reach(c, level) for c in adam])
        t_gn = median_time([time_to_reach(c, level) for c in gn])
        out.update({f"level{name}": level, f"adam_seconds{name}": t_adam,
                    f"gn_seconds{name}": t_gn,
                    f"ratio{name}": (t_adam / t_gn) if t_adam and t_gn else None})
    return out


def compare(curves: dict[str, list[list[dict]]], seeds: list[int]):
    """The comparisons of one task's runs (``curves[label][k]``: the run of ``seeds[k]``):
    per seed, GN against Adam (``speed_ratio``, with each run's update count); pooled over
    the seeds when there are several (``pooled_ratio``); the same against every other Adam
    learning rate listed (labels ``adam-lr…``); and, when there are such, the Adam setting
    with the lowest median held-out best (the fairest baseline among those listed)."""
    for label in ("gn", "adam"):
        if len(curves.get(label, ())) != len(seeds):
            raise ValueError(f"need one {label} run per seed ({len(seeds)}), got "
                             f"{len(curves.get(label, ()))}")
    several = len(seeds) > 1
    per_seed = [{"seed": seed, "ratio": speed_ratio(curves["gn"][k], curves["adam"][k]),
                 "updates": {label: (c[k][-1]["updates"] if c[k] else 0)
                             for label, c in curves.items()}}
                for k, seed in enumerate(seeds)]
    pooled = pooled_ratio(curves["gn"], curves["adam"]) if several else None
    others = {label: {"per_seed": [speed_ratio(g, a) for g, a in
                                   zip(curves["gn"], runs, strict=True)],
                      "pooled": pooled_ratio(curves["gn"], runs) if several else None}
              for label, runs in curves.items() if label.startswith("adam-lr")}
    best_adam = None
    if others:
        medians = {label: statistics.median(best_loss(c) for c in curves[label])
                   for label in ("adam", *others)}
        best = min(medians, key=medians.get)
        best_adam = {"label": best, "median_best": medians[best], "median_bests": medians}
    return per_seed, pooled, others, best_adam


def pool_summaries(summaries: list[dict]) -> dict:
    """Pools summaries this script wrote (one seed or several each) of one task and one
    configuration into a several-seed summary: the runs of every seed, their per-seed ratios
    and :func:`pooled_ratio`. Refuses summaries of different tasks, budgets, overrides or env
    kwargs, and a seed given twice."""
    if not summaries:
        raise ValueError("no summaries to pool")
    keys = ("env_id", "seconds", "overrides", "gn_overrides", "env_kwargs")
    first = summaries[0]
    for d in summaries[1:]:
        differ = [k for k in keys if d.get(k) != first.get(k)]
        if differ:
            raise ValueError(f"cannot pool runs that differ in {', '.join(differ)}: "
                             + "; ".join(f"{k}={first.get(k)!r} vs {d.get(k)!r}"
                                         for k in differ))
    seeds, gn, adam = [], [], []
    for d in summaries:
        if "seeds" in d:
            seeds += d["seeds"]
            gn += d["curves"]["gn"]
            adam += d["curves"]["adam"]
        else:
            seeds.append(d["seed"])
            gn.append(d["curves"]["gn"])
            adam.append(d["curves"]["adam"])
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"a seed is pooled twice: {seeds}")
    return {**{k: first.get(k) for k in keys}, "seeds": seeds,
            "ratio": pooled_ratio(gn, adam),
            "per_seed": [{"seed": s, "ratio": speed_ratio(g, a)}
                         for s, g, a in zip(seeds, gn, adam, strict=True)],
            "curves": {"gn": gn, "adam": adam}}


def _train(env_id: str, label: str, overrides: dict, seconds: float, out: Path,
           evaluate: int, results: Path, extra: list[str],
           env_kwargs: list[str] = (), seed: int = 0) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "dexenvs.cli", "train", "--trainer", "contact_gn",
           "--env", f"dexenvs/{env_id}", "--budget-seconds", str(seconds), "--seed", str(seed),
           "--out", str(out / label)]
    for kv in env_kwargs:
        cmd += ["--env-kwarg", kv]
    if evaluate:
        cmd += ["--eval", str(evaluate), "--results", str(results)]
    cmd += [f"{k}={v}" for k, v in overrides.items()] + list(extra)
    log = open(out / f"{label}.log", "w")  # noqa: SIM115  (closed by the caller via the Popen)
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    proc.log = log
    return proc


def _wait_all(procs: list[subprocess.Popen]) -> None:
    failed = []
    for p in procs:
        rc = p.wait()
        p.log.close()
        if rc:
            failed.append(f"exit {rc}, see {p.log.name}")
    if failed:
        raise SystemExit("training run failed: " + "; ".join(failed))


def _newest_result(results: Path, env_id: str, since: float, label: str,
                   env_kwargs: dict | None = None, policy: Path | None = None) -> dict | None:
    """The newest harness result of run ``label`` written since ``since`` whose env kwargs
    (besides the action mode) are ``env_kwargs`` and, when ``policy`` is given, that scored
    that policy folder (so a reused run folder, or two runs of one solver, get their own)."""
    folder = results / env_id / "contact_gn"
    config_of_run = _spec(label)[1]
    solver, model = config_of_run["solver"], config_of_run.get("contact_model", "proposed")
    best = None
    for path in folder.glob("*.json") if folder.is_dir() else []:
        if path.stat().st_mtime < since:
            continue
        d = json.loads(path.read_text())
        config = d.get("trainer_config") or {}
        kwargs = {k: v for k, v in (d.get("env_kwargs") or {}).items() if k != "action_mode"}
        if kwargs != (env_kwargs or {}):
            continue
        if policy is not None and (not d.get("policy_path") or Path(d["policy_path"]).resolve()
                                   != Path(policy).resolve()):
            continue
        if config.get("solver") == solver and config.get("contact_model",
                                                          "proposed") == model:
            if best is None or path.stat().st_mtime > best[0]:
                best = (path.stat().st_mtime, d, path)
    if best is None:
        return None
    d = best[1]
    return {"path": str(best[2].relative_to(ROOT) if best[2].is_relative_to(ROOT) else best[2]),
            "success_at_end": d["success_at_end"], "success_once": d["success_once"],
            "safe_deploy_rate": d["safe_deploy_rate"], "episodes": len(d["episodes"])}


def plot(env_id: str, curves: dict[str, list[dict] | list[list[dict]]], path: Path,
         note: str = "", gn_overrides: list[str] = (), level: float | None = None) -> None:
    """Held-out loss against wall-clock minutes per run; ``note`` (e.g. the env kwargs) goes
    into the title, ``gn_overrides`` into the Gauss-Newton run's legend entry. A label may map
    to one curve or to a list of curves (one per seed, drawn thin in one colour); ``level``
    (the pooled ratio's level) is drawn as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {label: (c if c and isinstance(c[0], list) else [c]) for label, c in curves.items()}
    several = any(len(r) > 1 for r in runs.values())
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for i, (label, seeded) in enumerate(runs.items()):
        text = (f"{label} baseline (its task terms only)" if label.startswith("penalty")
                else label)
        if label == "gn" and gn_overrides:
            text += f" ({', '.join(gn_overrides)})"
        if several:
            text += f" ({len(seeded)} seeds)"
        if any(p.get("diverged") for curve in seeded for p in curve):
            text += " (diverged)"
        for j, curve in enumerate(seeded):
            pts = [(p["wall_seconds"] / 60, p["test_loss"]) for p in curve
                   if p.get("test_loss") is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), color=f"C{i}", marker="" if several else ".",
                        lw=1.0 if several else 1.5, label=None if j else text)
    if level is not None:
        ax.axhline(level, color="0.4", ls="--", lw=0.8, label=f"Adam's median best ({level:.3g})")
    ax.set_yscale("log")
    # a diverged run would stretch the axis over orders of magnitude: cut at 10x the largest
    # first held-out loss of the method's solvers
    firsts = [p["test_loss"] for name in ("gn", "adam") for curve in runs.get(name, [])
              for p in curve[:1] if p.get("test_loss") is not None]
    if firsts:
        ax.set_ylim(top=10 * max(firsts))
    ax.set_xlabel("wall-clock minutes (one CPU thread)")
    ax.set_ylabel("held-out loss (full consistency)")
    ax.set_title(f"contact_gn on {env_id}" + (f"\n{note}" if note else ""), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def _fmt(x: float | None) -> str:
    return "never" if x is None else f"{x:.2f}"


def _seed_line(env_id: str, r: dict, seed: int | None = None) -> str:
    """One line for :func:`speed_ratio`'s result (of training seed ``seed`` when given)."""
    which = "" if seed is None else f" seed={seed}"
    return (f"{env_id}{which} ratio={_fmt(r['ratio'])} "
            f"ratio_at_gn_best={_fmt(r.get('ratio_at_gn_best'))} "
            f"adam_best={r['adam_best']:.4g} gn_best={r['gn_best']:.4g}")


def _pooled_text(r: dict) -> str:
    """:func:`pooled_ratio`'s result in words, with the median times behind each ratio (a
    time of "never": the median run of that solver does not reach the level)."""
    def seconds(t):
        return "never" if t is None else f"{t:.0f} s"

    def times(k):
        return f"Adam {seconds(r['adam_seconds' + k])}, GN {seconds(r['gn_seconds' + k])}"

    return (f"ratio={_fmt(r['ratio'])} (to Adam's median "
            f"best {r['level']:.4g}: {times('')}) ratio_at_gn_best="
            f"{_fmt(r['ratio_at_gn_best'])} (to GN's median best {r['level_at_gn_best']:.4g}: "
            f"{times('_at_gn_best')}) ratio_at_adam_final={_fmt(r['ratio_at_adam_final'])} "
            f"(to Adam's median final {r['level_at_adam_final']:.4g}: "
            f"{times('_at_adam_final')})")


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float) + "\n")
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=list(DEFAULT_ENVS))
    ap.add_argument("--solvers", nargs="+", default=list(DEFAULT_SOLVERS))
    ap.add_argument("--seconds", type=float, default=300.0, help="training budget per run")
    ap.add_argument("--eval", type=int, default=100, help="harness episodes for gn and adam")
    ap.add_argument("--agreement-seeds", type=int, default=10)
    ap.add_argument("--fidelity", type=int, default=10, metavar="N",
                    help="frozen seeds on which each proposed-contact policy's template plan "
                         "is scored beside MuJoCo (leaderboards.plan_fidelity; 0: none)")
    ap.add_argument("--parallel", type=int, default=2, help="runs at once (one per core)")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_contact_gn")
    ap.add_argument("--results", type=Path, default=ROOT / "leaderboards" / "results")
    ap.add_argument("--plots", type=Path, default=ROOT / "leaderboards" / "plots")
    ap.add_argument("--reuse", type=Path, default=None,
                    help="a run folder of an earlier call (one env): solvers whose policy is "
                         "already there are analysed again instead of retrained")
    ap.add_argument("--env-kwarg", action="append", default=[], metavar="KEY=VALUE",
                    help="env keyword argument for training and evaluation (the policy records "
                         "it, so the agreement rollouts use it too), e.g. "
                         "'task_kwargs={\"pinch_gap\": 0.001}' (CubeTwoFinger's close start)")
    seeds = ap.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, default=None, help="training seed of every run (0)")
    seeds.add_argument("--seeds", type=int, nargs="+", default=None,
                       help="train every solver once per seed and print the ratio of each "
                            "seed and the pooled one (medians over the seeds; use an odd "
                            "number)")
    ap.add_argument("--gn-overrides", nargs="*", default=[], metavar="KEY=VALUE",
                    help="extra config for the Gauss-Newton run only, e.g. batch=256 "
                         "cg_iterations=30 (each solver at its own best setting)")
    ap.add_argument("--pool", type=Path, nargs="+", default=None, metavar="SUMMARY",
                    help="train nothing: pool the summary JSONs of earlier calls (one task "
                         "and configuration, different seeds) and print the per-seed and "
                         "pooled ratios; with --tag also write their plot and summary")
    ap.add_argument("--tag", default="", help="suffix of the plot and summary file names")
    ap.add_argument("overrides", nargs="*", help="extra key=value config for every run")
    args = ap.parse_args(argv)
    if args.pool:
        return _pool_main(args)
    from dexenvs.cli import parse_kv

    env_kwargs = parse_kv(args.env_kwarg, "--env-kwarg")
    suffix = f"_{args.tag}" if args.tag else ""
    if "adam" not in args.solvers or "gn" not in args.solvers:
        raise SystemExit("--solvers must include gn and adam (the ratio compares them)")
    seed_list = args.seeds or [0 if args.seed is None else args.seed]
    if len(set(seed_list)) != len(seed_list):
        raise SystemExit(f"--seeds must differ, got {seed_list}")
    several = len(seed_list) > 1
    args.plots.mkdir(parents=True, exist_ok=True)
    lines = []
    for env_id in args.envs:
        base = args.reuse or args.out / env_id / time.strftime("%Y%m%dT%H%M%S")
        specs = [(s, *_spec(s)) for s in args.solvers]
        from trainers.api import load_policy

        curves: dict[str, list[list[dict]]] = {label: [] for _, label, _ in specs}
        rows: dict[str, list[dict | None]] = {s: [] for s in SCORED if s in args.solvers}
        folders = []
        for seed in seed_list:
            # one seed: the runs sit in the run folder itself (as before --seeds existed)
            out = base / f"seed{seed}" if several else base
            out.mkdir(parents=True, exist_ok=True)
            folders.append(out)
            started = 0.0 if args.reuse else time.time()
            pending = [sp for sp in specs if not (out / sp[1] / "policy").is_dir()]
            while pending:
                batch, pending = pending[:args.parallel], pending[args.parallel:]
                _wait_all([_train(env_id, label, ov, args.seconds, out,
                                  args.eval if s in SCORED else 0, args.results,
                                  args.overrides + (args.gn_overrides if s == "gn" else []),
                                  args.env_kwarg, seed)
                           for s, label, ov in batch])
            for _, label, _ in specs:
                curves[label].append(load_policy(out / label / "policy").loss_curve)
            for s, found in rows.items():
                found.append(_newest_result(args.results, env_id, started, s, env_kwargs,
                                            policy=out / _spec(s)[0] / "policy"))
        per_seed, pooled, others, best_adam = compare(curves, seed_list)
        plot(env_id, curves if several else {k: v[0] for k, v in curves.items()},
             args.plots / f"contact_gn_{env_id}{suffix}.png",
             ", ".join(f"{k}={v}" for k, v in env_kwargs.items()), args.gn_overrides,
             level=pooled["level"] if pooled else None)
        summary = {"env_id": env_id, "seconds": args.seconds, "threads": 1,
                   "env_kwargs": env_kwargs,
                   "solvers": args.solvers, "overrides": args.overrides,
                   "gn_overrides": args.gn_overrides}
        if several:
            summary.update({"seeds": seed_list, "ratio": pooled, "per_seed": per_seed,
                            "rows": rows, "curves": curves})
        else:
            summary.update({"seed": seed_list[0], "ratio": per_seed[0]["ratio"],
                            "rows": {s: r[0] for s, r in rows.items()},
                            "curves": {k: v[0] for k, v in curves.items()},
                            "updates": per_seed[0]["updates"]})
        if others:
            summary.update({"ratio_vs": others, "best_adam": best_adam})
        scored = [(k, s, r) for s, rs in rows.items() if not s.startswith("penalty")
                  for k, r in enumerate(rs) if r]
        if scored and args.agreement_seeds:
            from dexenvs.harness import EVAL_SEEDS
            from trainers.contact_gn.agreement import force_agreement

            k, best, _ = max(scored, key=lambda t: t[2]["success_at_end"])
            seeds = [EVAL_SEEDS[0] + i for i in range(args.agreement_seeds)]
            summary["agreement"] = {"solver": best, "seed": seed_list[k], **force_agreement(
                str(folders[k] / best / "policy"), f"dexenvs/{env_id}", seeds)}
        if args.fidelity:
            summary["fidelity"] = _fidelity(env_id, specs, folders, seed_list, args.fidelity)
        _write_json(args.plots / f"contact_gn_{env_id}{suffix}.json", summary)
        for k, entry in enumerate(per_seed):
            row_text = " ".join(f"{s}={rows[s][k]['success_at_end']:.2f}" for s in rows
                                if rows[s][k])
            line = (_seed_line(env_id, entry["ratio"], entry["seed"] if several else None)
                    + " " + row_text).rstrip()
            print(line, flush=True)
            lines.append(line)
        if pooled:
            line = f"{env_id} pooled over seeds {seed_list}: {_pooled_text(pooled)}"
            print(line, flush=True)
            lines.append(line)
        if others:
            b = summary["best_adam"]
            line = (f"{env_id} best Adam setting listed: {b['label']} (median held-out best "
                    + ", ".join(f"{k} {v:.4g}" for k, v in b["median_bests"].items()) + ")")
            print(line, flush=True)
            lines.append(line)
        for label, per in summary.get("fidelity", {}).items():
            line = f"{env_id} {label} plan fidelity: " + "; ".join(
                f"seed {seed}: {_fidelity_text(f)}" for seed, f in per.items())
            print(line, flush=True)
            lines.append(line)
        for label, vs in others.items():
            line = (f"{env_id} against {label}: per-seed ratios "
                    + ", ".join(_fmt(r["ratio"]) for r in vs["per_seed"])
                    + (f"; pooled: {_pooled_text(vs['pooled'])}" if vs["pooled"] else ""))
            print(line, flush=True)
            lines.append(line)
    print("\n".join(lines))
    return 0


def _fidelity(env_id: str, specs, folders, seeds, n: int) -> dict:
    """``{label: {seed: plan_fidelity summary}}`` of every proposed-contact run, on the
    first ``n`` frozen seeds over the episode."""
    from dexenvs.harness import EVAL_SEEDS
    from leaderboards import plan_fidelity

    out: dict = {}
    for solver, label, _ in specs:
        if solver.startswith("penalty"):
            continue  # no proposed contacts, no plan
        out[label] = {str(seed): plan_fidelity.summary(plan_fidelity.measure(
            str(folder / label / "policy"), env_id, [int(s) for s in EVAL_SEEDS[:n]]))
            for seed, folder in zip(seeds, folders, strict=True)}
    return out


def _fidelity_text(f: dict) -> str:
    share = "—" if f["table_positive"] is None else f"{100 * f['table_positive']:.0f} %"
    return (f"plan {100 * f['plan_end']:.0f} %/{100 * f['plan_once']:.0f} %, MuJoCo open loop "
            f"{100 * f['open_end']:.0f} %/{100 * f['open_once']:.0f} %, closed "
            f"{100 * f['closed_end']:.0f} %/{100 * f['closed_once']:.0f} % (end/once), peak "
            f"spin {f['max_peak_spin_plan']:.1f} | {f['max_peak_spin_open']:.1f} rad/s, "
            f"positive work: links {1000 * f['median_link_positive']:.3f} mJ, table "
            f"{1000 * f['median_table_positive']:.3f} mJ ({share})")


def _pool_main(args) -> int:
    try:
        pooled = pool_summaries([json.loads(Path(p).read_text()) for p in args.pool])
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"--pool: {e}") from e
    env_id, r = pooled["env_id"], pooled["ratio"]
    for entry in pooled["per_seed"]:
        print(_seed_line(env_id, entry["ratio"], entry["seed"]))
    print(f"{env_id} pooled over seeds {pooled['seeds']}: {_pooled_text(r)}")
    if args.tag:
        args.plots.mkdir(parents=True, exist_ok=True)
        plot(env_id, pooled["curves"], args.plots / f"contact_gn_{env_id}_{args.tag}.png",
             ", ".join(f"{k}={v}" for k, v in (pooled["env_kwargs"] or {}).items()),
             pooled["gn_overrides"] or [], level=r["level"])
        _write_json(args.plots / f"contact_gn_{env_id}_{args.tag}.json",
                    {**pooled, "pooled_from": [str(p) for p in args.pool]})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
