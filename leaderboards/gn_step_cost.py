"""What one Gauss-Newton step of ``contact_gn`` costs, and what it buys, against Adam steps.

    python -m leaderboards.gn_step_cost [KEY=VALUE ...] --env CubeTwoFinger-v1 [--steps 4] \\
        [--batch 16] [--json OUT] [--adam-settings compile=true] \\
        [--settings "cg_iterations=10" "krylov_block=16 krylov_rounds=3"]

``KEY=VALUE`` options (before ``--settings``, which takes the rest of the line) apply to every
run, Adam's too.

For each setting (``key=value`` options of the trainer's config, space-separated in one
string) the script builds the trainer on the env (seed 0, one thread, the consistency weight
at 1), fixes one batch of training rollouts, and takes ``--steps`` Levenberg-Marquardt steps
on it, timing each. It times the same number of Adam steps (forward and backward of the same
residual) in the same process, so every figure is a ratio measured in one run: a GN step's
seconds over an Adam step's, and the loss each reaches on that batch. The first step of each
is timed on its own (``first_step_seconds``: with ``compile=true`` it compiles the step) and
the per-step figures average the others (all of them when ``--steps 1``). The loss is that of the
fixed batch, so it says how much a step of each kind lowers the residual, not how a policy
generalises (the trainers' held-out curves, ``leaderboards.bench_contact_gn``, say that)."""

from __future__ import annotations

import argparse
import sys
import time

DEFAULT_SETTINGS = ("cg_iterations=10", "krylov_block=16 krylov_rounds=3")


def _parse(setting: str) -> dict:
    from dexenvs.cli import parse_kv

    return parse_kv(setting.split(), "--settings") if setting.strip() else {}


def _trainer(env_id: str, batch: int, solver: str, options: dict):
    import numpy as np

    import trainers

    options = {"consistency_ramp": 0.0, "threads": 1, **options}
    tr = trainers.make("contact_gn", solver=solver, batch=batch, **options)
    tr.env_id, tr.env_kwargs = env_id, {}
    tr._setup(env_id, 0)
    return tr, tr.residual_fn(np.arange(batch), 1.0)


def _per_step(times: list[float]) -> float:
    # the steps after the first (which may compile); the one step if there is only one
    rest = times[1:] or times
    return sum(rest) / len(rest)


def _adam_row(env_id: str, batch: int, options: dict, steps: int) -> dict:
    tr, residual = _trainer(env_id, batch, "adam", options)
    times, losses = [], []
    for _ in range(steps):  # every step timed, as Gauss-Newton's below
        t = time.perf_counter()
        tr.opt.zero_grad()
        r = residual()
        loss = 0.5 * (r ** 2).sum()
        loss.backward()
        tr.opt.step()
        times.append(time.perf_counter() - t)
        losses.append(float(loss.detach()))
    return {"seconds_per_step": _per_step(times), "first_step_seconds": times[0],
            "loss_first": losses[0],
            "loss_after": float(0.5 * (residual().detach() ** 2).sum()), "steps": steps}


def measure(env_id: str, settings=DEFAULT_SETTINGS, steps: int = 4, batch: int = 16,
            common: dict | None = None, adam_settings=()) -> dict:
    """``{"adam": {...}, setting: {...}}``: seconds per step, the losses before and after, and
    for each Gauss-Newton setting its step's seconds over an Adam step's. ``common``: config
    options for every run (Adam's too), e.g. ``{"horizon": 5}``. Each of ``adam_settings``
    (e.g. ``"compile=true"``) adds a row ``"adam SETTING"`` of Adam steps with those options,
    its ``speedup`` the plain Adam step's seconds over its own."""
    common = dict(common or {})
    if steps < 1 or batch < 1:
        raise ValueError(f"steps and batch must be >= 1, got {steps}, {batch}")
    full = env_id if "/" in env_id else f"dexenvs/{env_id}"
    out = {"adam": _adam_row(full, batch, common, steps)}
    for setting in adam_settings:
        row = _adam_row(full, batch, {**common, **_parse(setting)}, steps)
        row["speedup"] = out["adam"]["seconds_per_step"] / row["seconds_per_step"]
        out[f"adam {setting}"] = row
    adam_step = out["adam"]["seconds_per_step"]
    for setting in settings:
        tr, residual = _trainer(full, batch, "gn", {**common, **_parse(setting)})
        times, infos = [], []
        for _ in range(steps):
            t = time.perf_counter()
            infos.append(tr.opt.step(residual))
            times.append(time.perf_counter() - t)
        out[setting] = {"seconds_per_step": _per_step(times), "first_step_seconds": times[0],
                        "loss_first": infos[0].loss,
                        "loss_after": infos[-1].new_loss, "steps": steps,
                        "accepted": sum(i.accepted for i in infos),
                        "subspace": [i.cg_iterations for i in infos],
                        "adam_steps_per_step": _per_step(times) / adam_step}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="CubeTwoFinger-v1")
    ap.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS),
                    help="Gauss-Newton settings, each one string of key=value options")
    ap.add_argument("--adam-settings", nargs="+", default=[],
                    help="more Adam settings to time in the same process, e.g. compile=true")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    ap.add_argument("common", nargs="*", help="key=value config for every run (Adam's too)")
    args = ap.parse_args(argv)
    from dexenvs.cli import parse_kv

    res = measure(args.env, args.settings, args.steps, args.batch,
                  parse_kv(args.common, "a config option"), args.adam_settings)
    a = res["adam"]
    print(f"{args.env}, batch {args.batch}, one thread")
    print(f"  adam: {a['seconds_per_step']:.3f} s/step (first {a['first_step_seconds']:.1f} s); "
          f"loss {a['loss_first']:.4g} -> "
          f"{a['loss_after']:.4g} after {a['steps']} steps")
    for setting in args.adam_settings:
        b = res[f"adam {setting}"]
        print(f"  adam {setting}: {b['seconds_per_step']:.3f} s/step (first "
              f"{b['first_step_seconds']:.1f} s) = {b['speedup']:.1f}x faster than adam")
    for setting in args.settings:
        g = res[setting]
        print(f"  gn {setting}: {g['seconds_per_step']:.3f} s/step "
              f"(first {g['first_step_seconds']:.1f} s) = "
              f"{g['adam_steps_per_step']:.1f} Adam steps; loss {g['loss_first']:.4g} -> "
              f"{g['loss_after']:.4g} after {g['steps']} steps ({g['accepted']} accepted; "
              f"subspace / CG iterations {g['subspace']})")
    if args.json:
        from dexenvs.io import write_json

        write_json(args.json, {"env": args.env, "batch": args.batch, "results": res})
    return 0


if __name__ == "__main__":
    sys.exit(main())
