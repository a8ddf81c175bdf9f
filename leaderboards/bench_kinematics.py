"""Batched torch forward kinematics + Jacobians against MuJoCo looped over the batch.

    python -m leaderboards.bench_kinematics [--batches 1 64 1024] [--repeats R] [--dtype float64]

On the UR5e + Shadow hand scene of ``dexenvs/CubeGrasp-v2`` (30 hinges and a free-jointed cube,
nq=37, nv=36) and its six keypoint sites (palm centre and fingertips), one timed call is:

* torch: ``TorchKinematics.forward_jacobian`` on a (B, nq) batch (site poses and site jacp/jacr);
* mujoco: for each of the B configurations, ``mj_kinematics``, ``mj_comPos`` and
  ``mj_jacSite`` for each of the six sites, into one scratch buffer. ``mj_comPos`` is part of
  the reference: ``mj_jac*`` read ``cdof`` and ``subtree_com`` from it and return stale
  Jacobians after ``mj_kinematics`` alone (it adds about 1 us per item).
* mujoco+copy: the same loop also copying the site poses and Jacobians of every item into
  (B, ...) arrays, i.e. producing what torch returns; the copies are Python/numpy overhead.

torch runs under ``torch.no_grad()`` with ``strategy="auto"``. The best of ``--repeats``
interleaved rounds is kept for each; the ratios are torch time over mujoco time (below 1 means
torch is faster), and ``max |diff|`` is the largest difference between the torch results and
MuJoCo's. The last line printed is ``ratio_at_<largest B>=<torch/mujoco>``.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import mujoco
import numpy as np
import torch

import dexenvs  # noqa: F401  (registers the ids)
from dexenvs.kinematics import TorchKinematics

SITES = ("rh_S_palm", "rh_S_fftip", "rh_S_mftip", "rh_S_rftip", "rh_S_lftip", "rh_S_thtip")


def random_qpos(model: mujoco.MjModel, rng: np.random.Generator, batch: int) -> np.ndarray:
    """Configurations within joint ranges (unit quaternions for ball/free joints)."""
    q = np.tile(model.qpos0, (batch, 1))
    for j in range(model.njnt):
        adr, jtype = model.jnt_qposadr[j], model.jnt_type[j]
        if jtype in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL):
            off = 3 if jtype == mujoco.mjtJoint.mjJNT_FREE else 0
            if off:
                q[:, adr:adr + 3] = model.qpos0[adr:adr + 3] + rng.uniform(-0.2, 0.2, (batch, 3))
            quat = rng.normal(size=(batch, 4))
            q[:, adr + off:adr + off + 4] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        else:
            lo, hi = model.jnt_range[j] if model.jnt_limited[j] else (-np.pi, np.pi)
            q[:, adr] = rng.uniform(lo, hi, batch)
    return q


def _best_times(fns, repeats: int) -> list[float]:
    """Best wall time of each function over ``repeats`` interleaved rounds (after a warm-up),
    so that load from other processes hits all of them alike."""
    for fn in fns:
        fn()
    best = [np.inf] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's own choice)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    env = gym.make("dexenvs/CubeGrasp-v2", mount="ur5e")
    model = env.unwrapped.model
    data = mujoco.MjData(model)
    dtype = getattr(torch, args.dtype)
    kin = TorchKinematics(model, bodies=[], sites=SITES, dtype=dtype)
    site_ids = [model.site(s).id for s in SITES]
    site_index = np.array(site_ids)
    scratch_p, scratch_r = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    rng = np.random.default_rng(0)
    print(f"model nq={model.nq} nv={model.nv} nbody={model.nbody}; {len(SITES)} sites; "
          f"torch {torch.__version__} ({args.dtype}, {torch.get_num_threads()} threads, "
          f"{os.cpu_count()} cpus), mujoco {mujoco.__version__}")
    print(f"{'batch':>6} {'torch ms':>9} {'mujoco ms':>10} {'torch/mujoco':>13} "
          f"{'mujoco+copy ms':>15} {'torch/(mujoco+copy)':>20} {'torch us/item':>14} "
          f"{'mujoco us/item':>15} {'max |diff|':>11}")
    ratio = np.nan
    for batch in args.batches:
        qpos_np = random_qpos(model, rng, batch)
        qpos = torch.as_tensor(qpos_np, dtype=dtype)
        # what torch returns, for mujoco+copy to fill: site poses and Jacobians per item
        site_pos = np.zeros((batch, len(SITES), 3))
        site_mat = np.zeros((batch, len(SITES), 9))
        jacp = np.zeros((batch, len(SITES), 3, model.nv))
        jacr = np.zeros((batch, len(SITES), 3, model.nv))
        result = {}

        def run_torch(qpos=qpos, result=result):
            with torch.no_grad():
                result["fk"], result["jac"] = kin.forward_jacobian(qpos)

        # per-item output views made up front: the loop pays only for MuJoCo and the copies
        item_views = [(site_pos[i], site_mat[i], list(zip(jacp[i], jacr[i], strict=True)))
                      for i in range(batch)]

        def run_copy(qpos_np=qpos_np, item_views=item_views):
            for q, (pos_out, mat_out, jac_out) in zip(qpos_np, item_views, strict=True):
                data.qpos[:] = q
                mujoco.mj_kinematics(model, data)
                mujoco.mj_comPos(model, data)
                np.take(data.site_xpos, site_index, axis=0, out=pos_out)
                np.take(data.site_xmat, site_index, axis=0, out=mat_out)
                for sid, (jp, jr) in zip(site_ids, jac_out, strict=True):
                    mujoco.mj_jacSite(model, data, jp, jr, sid)

        def run_mujoco(qpos_np=qpos_np, jp=scratch_p, jr=scratch_r):
            for q in qpos_np:
                data.qpos[:] = q
                mujoco.mj_kinematics(model, data)
                mujoco.mj_comPos(model, data)
                for sid in site_ids:
                    mujoco.mj_jacSite(model, data, jp, jr, sid)

        t_torch, t_copy, t_mj = _best_times([run_torch, run_copy, run_mujoco], args.repeats)
        run_copy()
        fk, jac = result["fk"], result["jac"]
        diff = max(float(np.abs(fk.site_pos.double().numpy() - site_pos).max()),
                   float(np.abs(fk.site_mat.double().numpy().reshape(site_mat.shape)
                                - site_mat).max()),
                   float(np.abs(jac.site_jacp.double().numpy() - jacp).max()),
                   float(np.abs(jac.site_jacr.double().numpy() - jacr).max()))
        ratio = t_torch / t_mj
        print(f"{batch:>6} {1e3 * t_torch:>9.3f} {1e3 * t_mj:>10.3f} {ratio:>13.2f} "
              f"{1e3 * t_copy:>15.3f} {t_torch / t_copy:>20.2f} {1e6 * t_torch / batch:>14.2f} "
              f"{1e6 * t_mj / batch:>15.2f} {diff:>11.1e}")
    env.close()
    print(f"ratio_at_{args.batches[-1]}={ratio:.3f}")


if __name__ == "__main__":
    main()
