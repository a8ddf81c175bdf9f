"""TorchKinematics against MuJoCo: poses, Jacobians, autograd, dtypes, batching, errors."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch

import dexenvs  # noqa: F401  (registers the ids)
from dexenvs.kinematics import TorchKinematics
from dexenvs.scene.hand import KEYPOINT_SITES, hand_spec

# Every joint type, a body with two joints (each about its own anchor, one with a ref), a ball
# followed by a slide, a welded body between jointed ones, a free body with a jointed child, a
# mocap body with a jointed child, and sites on the world, on welds and with their own rotation.
TEST_XML = """
<mujoco model="kinematics_test">
  <compiler angle="radian"/>
  <worldbody>
    <site name="world_site" pos="0.1 0.2 0.3" euler="0.3 -0.2 0.1"/>
    <body name="base" pos="0.1 -0.2 0.3" euler="0.1 0.2 0.3">
      <joint name="slide" type="slide" axis="1 0.5 0" ref="0.1" range="-0.2 0.3"/>
      <geom size="0.05"/>
      <body name="arm" pos="0 0 0.2" quat="0.9 0.1 -0.2 0.3">
        <joint name="hinge_a" axis="0 1 0" pos="0.02 0 -0.05" range="-1 1" ref="0.3"/>
        <joint name="hinge_b" axis="1 0 1" pos="0 0.03 0.01" range="-1.5 1.5"/>
        <geom size="0.03"/>
        <site name="arm_tip" pos="0.1 0 0.2" quat="0.7 0.7 0 0"/>
        <body name="weld" pos="0.05 0.05 0.1" euler="0.3 0 0.5">
          <geom size="0.02"/>
          <site name="weld_site" pos="0 0.1 0"/>
          <body name="wrist" pos="0 0 0.1">
            <joint name="ball" type="ball" pos="0.01 0.02 0.03"/>
            <joint name="after_ball" type="slide" axis="0 0.6 0.8"/>
            <geom size="0.02"/>
            <site name="wrist_site" pos="0.03 -0.02 0.05" euler="0.2 0.4 0.6"/>
          </body>
        </body>
      </body>
    </body>
    <body name="puck" pos="0.5 0 0.1" quat="0.5 0.5 0.5 0.5">
      <freejoint name="puck_free"/>
      <geom size="0.04"/>
      <site name="puck_site" pos="0.02 0.03 0.04"/>
      <body name="puck_child" pos="0.1 0 0">
        <joint name="puck_hinge" axis="0 0 1" pos="0.01 0 0"/>
        <geom size="0.01"/>
        <site name="puck_child_site" pos="0.05 0 0"/>
      </body>
    </body>
    <body name="target" mocap="true" pos="0.3 0.3 0.3" quat="0.8 0 0.6 0">
      <geom size="0.01" contype="0" conaffinity="0"/>
      <site name="target_site" pos="0.01 0 0"/>
      <body name="on_target" pos="0 0 0.1">
        <joint name="on_target_hinge" axis="1 0 0"/>
        <geom size="0.01"/>
        <site name="on_target_site" pos="0 0.1 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

TOL = 1e-9
MODEL_NAMES = ("hand", "ur5e_hand", "handmade")


@pytest.fixture(scope="module")
def models():
    env = gym.make("dexenvs/CubeGrasp-v2", mount="ur5e")
    out = {"hand": hand_spec().compile(), "ur5e_hand": env.unwrapped.model,
           "handmade": mujoco.MjModel.from_xml_string(TEST_XML)}
    env.close()
    return out


def random_qpos(model: mujoco.MjModel, rng: np.random.Generator, n: int) -> np.ndarray:
    """Joint values within their ranges (+-pi or +-0.5 m unlimited), random unit quaternions."""
    q = np.tile(model.qpos0, (n, 1))
    for j in range(model.njnt):
        adr, jtype = model.jnt_qposadr[j], model.jnt_type[j]
        if jtype in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL):
            if jtype == mujoco.mjtJoint.mjJNT_FREE:
                q[:, adr:adr + 3] += rng.uniform(-0.3, 0.3, (n, 3))
                adr += 3
            quat = rng.normal(size=(n, 4))
            q[:, adr:adr + 4] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
            continue
        if model.jnt_limited[j]:
            lo, hi = model.jnt_range[j]
        else:
            lim = np.pi if jtype == mujoco.mjtJoint.mjJNT_HINGE else 0.5
            lo, hi = -lim, lim
        q[:, adr] = rng.uniform(lo, hi, n)
    return q


def mujoco_reference(model, qpos, mocap_pos=None, mocap_quat=None):
    """Per configuration: xpos, xmat, site_xpos, site_xmat and all body/site Jacobians."""
    data = mujoco.MjData(model)
    out = {k: [] for k in ("xpos", "xmat", "site_xpos", "site_xmat", "bjp", "bjr", "sjp", "sjr")}
    for i, q in enumerate(qpos):
        data.qpos[:] = q
        if mocap_pos is not None:
            data.mocap_pos[:] = mocap_pos[i]
            data.mocap_quat[:] = mocap_quat[i]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)  # mj_jac* read cdof and subtree_com
        out["xpos"].append(data.xpos.copy())
        out["xmat"].append(data.xmat.reshape(-1, 3, 3).copy())
        out["site_xpos"].append(data.site_xpos.copy())
        out["site_xmat"].append(data.site_xmat.reshape(-1, 3, 3).copy())
        for key, count, fn in (("b", model.nbody, mujoco.mj_jacBody),
                               ("s", model.nsite, mujoco.mj_jacSite)):
            jp, jr = np.zeros((count, 3, model.nv)), np.zeros((count, 3, model.nv))
            for k in range(count):
                fn(model, data, jp[k], jr[k], k)
            out[key + "jp"].append(jp)
            out[key + "jr"].append(jr)
    return {k: np.stack(v) for k, v in out.items()}


def max_err(a: torch.Tensor, b) -> float:
    b = b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else np.asarray(b)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.max(np.abs(a.detach().cpu().numpy() - b), initial=0.0))


def assert_near(a: torch.Tensor, b, atol: float) -> None:
    err = max_err(a, b)
    assert err <= atol, f"max abs error {err:.3g} > {atol:.3g}"


@pytest.mark.parametrize("strategy", ["matmul", "jumps", "levels", "auto"])
@pytest.mark.parametrize("name", MODEL_NAMES)
def test_forward_and_jacobians_match_mujoco(models, name, strategy):
    model = models[name]
    qpos = random_qpos(model, np.random.default_rng(0), 6)
    ref = mujoco_reference(model, qpos)
    kin = TorchKinematics(model)
    kin.strategy = strategy
    fk, jac = kin.forward_jacobian(torch.as_tensor(qpos))
    assert max_err(fk.body_pos, ref["xpos"]) < TOL
    assert max_err(fk.body_mat, ref["xmat"]) < TOL
    assert max_err(fk.site_pos, ref["site_xpos"]) < TOL
    assert max_err(fk.site_mat, ref["site_xmat"]) < TOL
    assert max_err(jac.body_jacp, ref["bjp"]) < TOL
    assert max_err(jac.body_jacr, ref["bjr"]) < TOL
    assert max_err(jac.site_jacp, ref["sjp"]) < TOL
    assert max_err(jac.site_jacr, ref["sjr"]) < TOL
    fk_only = kin.forward(torch.as_tensor(qpos))
    assert torch.equal(fk_only.site_pos, fk.site_pos)
    assert torch.equal(kin.jacobian(torch.as_tensor(qpos)).site_jacp, jac.site_jacp)


def test_selected_bodies_and_sites(models):
    model = models["ur5e_hand"]
    qpos = torch.as_tensor(random_qpos(model, np.random.default_rng(1), 4))
    full = TorchKinematics(model)
    sites = list(KEYPOINT_SITES.values())
    kin = TorchKinematics(model, bodies=["rh_ffdistal", "table", 0], sites=sites)
    assert kin.site_names == tuple(sites) and kin.body_names == ("rh_ffdistal", "table", "world")
    fk, jac = kin.forward_jacobian(qpos)
    fk_all, jac_all = full.forward_jacobian(qpos)
    bids = [model.body(b).id for b in ("rh_ffdistal", "table", "world")]
    sids = [model.site(s).id for s in sites]
    assert_near(fk.body_pos, fk_all.body_pos[:, bids], 1e-12)
    assert_near(fk.site_mat, fk_all.site_mat[:, sids], 1e-12)
    assert_near(jac.site_jacp, jac_all.site_jacp[:, sids], 1e-12)
    assert_near(jac.body_jacr, jac_all.body_jacr[:, bids], 1e-12)
    # the cube's free joint is not an ancestor of any of these: its columns are exactly zero
    (free,) = np.flatnonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
    cube_dofs = slice(model.jnt_dofadr[free], model.jnt_dofadr[free] + 6)
    assert not jac.site_jacp[..., cube_dofs].any() and not jac.site_jacr[..., cube_dofs].any()
    none = TorchKinematics(model, bodies=[], sites=[])
    fk0, jac0 = none.forward_jacobian(qpos)
    assert fk0.site_pos.shape == (4, 0, 3) and jac0.body_jacp.shape == (4, 0, 3, model.nv)
    with pytest.raises(KeyError, match="no site named 'nope'"):
        TorchKinematics(model, sites=["nope"])


def test_mocap_poses(models):
    model = models["handmade"]
    rng = np.random.default_rng(2)
    qpos = random_qpos(model, rng, 5)
    mpos = rng.normal(size=(5, 1, 3))
    mquat = rng.normal(size=(5, 1, 4))
    mquat /= np.linalg.norm(mquat, axis=-1, keepdims=True)
    ref = mujoco_reference(model, qpos, mpos, mquat)
    kin = TorchKinematics(model)
    fk, jac = kin.forward_jacobian(torch.as_tensor(qpos), torch.as_tensor(mpos),
                                   torch.as_tensor(mquat))
    assert max_err(fk.body_pos, ref["xpos"]) < TOL and max_err(fk.body_mat, ref["xmat"]) < TOL
    assert max_err(fk.site_pos, ref["site_xpos"]) < TOL
    assert max_err(jac.site_jacp, ref["sjp"]) < TOL
    # position only: the rotation stays at the model pose; mocap broadcasts over the batch
    fk_pos = kin.forward(torch.as_tensor(qpos), mocap_pos=torch.as_tensor(mpos[0]))
    tid = model.body("target").id
    assert_near(fk_pos.body_pos[:, tid], np.broadcast_to(mpos[0, 0], (5, 3)), 1e-15)
    assert_near(fk_pos.body_mat[:, tid], kin.forward(qpos).body_mat[:, tid], 1e-15)
    # gradients reach the mocap pose
    mp = torch.as_tensor(mpos, dtype=torch.float64).requires_grad_()
    site = kin.forward(torch.as_tensor(qpos), mp).site_pos[:, model.site("target_site").id]
    site.sum().backward()
    assert_near(mp.grad, np.ones(mp.shape), 1e-15)
    with pytest.raises(ValueError, match="nmocap=1"):
        kin.forward(torch.as_tensor(qpos), mocap_pos=torch.zeros(5, 2, 3))


def _fd_columns(model):
    """qvel columns of hinge and slide dofs (where d qpos = d qvel)."""
    return [int(model.jnt_dofadr[j]) for j in range(model.njnt)
            if model.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)]


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_jacobian_matches_finite_differences(models, name):
    model = models[name]
    kin = TorchKinematics(model)
    qpos = torch.as_tensor(random_qpos(model, np.random.default_rng(3), 2))
    jac = kin.jacobian(qpos)
    mat_t = kin.forward(qpos).site_mat.transpose(-1, -2)
    eps = 1e-6
    dof_to_q = {int(model.jnt_dofadr[j]): int(model.jnt_qposadr[j]) for j in range(model.njnt)}
    for col in _fd_columns(model):
        step = torch.zeros(model.nq, dtype=torch.float64)
        step[dof_to_q[col]] = eps
        hi, lo = kin.forward(qpos + step), kin.forward(qpos - step)
        dpos = (hi.site_pos - lo.site_pos) / (2 * eps)
        dbody = (hi.body_pos - lo.body_pos) / (2 * eps)
        drot = (hi.site_mat - lo.site_mat) / (2 * eps) @ mat_t  # [omega]x = dR R^T
        omega = torch.stack([drot[..., 2, 1], drot[..., 0, 2], drot[..., 1, 0]], dim=-1)
        assert_near(dpos, jac.site_jacp[..., col], 1e-8)
        assert_near(dbody, jac.body_jacp[..., col], 1e-8)
        assert_near(omega, jac.site_jacr[..., col], 1e-8)


def _autograd_jacobians(kin, q):
    """jacp, jacr of all sites w.r.t. qvel, from autograd of forward and the velocity map."""
    def fk(x):
        out = kin.forward(x)
        return out.site_pos, out.site_mat

    dpos, dmat = torch.autograd.functional.jacobian(fk, q, vectorize=True)
    vmap = kin.velocity_map(q)
    jacp = dpos @ vmap                                         # (n_sites, 3, nv)
    dmat_v = torch.einsum("sijq,qv->svij", dmat, vmap)          # d R / d qvel_v
    omega = dmat_v @ fk(q)[1].transpose(-1, -2)[:, None]       # [w]x = dR R^T
    jacr = torch.stack([omega[..., 2, 1], omega[..., 0, 2], omega[..., 1, 0]], dim=-1)
    return jacp, jacr.transpose(1, 2)


@pytest.mark.parametrize("name", ["handmade", "ur5e_hand"])
def test_autograd_through_forward_equals_analytic_jacobian(models, name):
    model = models[name]
    kin = TorchKinematics(model)
    for q in torch.as_tensor(random_qpos(model, np.random.default_rng(4), 2)):
        jacp, jacr = _autograd_jacobians(kin, q)
        jac = kin.jacobian(q)
        assert_near(jacp, jac.site_jacp, 1e-10)
        assert_near(jacr, jac.site_jacr, 1e-10)


def test_backward_matches_directional_differences(models):
    """Reverse-mode gradients of poses and of the analytic Jacobian (a gradcheck in a few
    random directions, without the imports torch.autograd.gradcheck pulls in)."""
    model = models["handmade"]
    kin = TorchKinematics(model, sites=["wrist_site", "puck_child_site", "on_target_site"])
    rng = np.random.default_rng(5)
    q = torch.as_tensor(random_qpos(model, rng, 2)).requires_grad_()
    fk, jac = kin.forward_jacobian(q)
    outputs = (fk.site_pos, fk.site_mat, fk.body_pos, jac.site_jacp, jac.site_jacr)
    weights = [torch.as_tensor(rng.normal(size=o.shape)) for o in outputs]

    def loss(x):
        fk, jac = kin.forward_jacobian(x)
        outs = (fk.site_pos, fk.site_mat, fk.body_pos, jac.site_jacp, jac.site_jacr)
        return sum((w * o).sum() for w, o in zip(weights, outs, strict=True))

    (grad,) = torch.autograd.grad(loss(q), q)
    eps = 1e-6
    with torch.no_grad():
        for _ in range(3):
            d = torch.as_tensor(rng.normal(size=q.shape))
            fd = (loss(q + eps * d) - loss(q - eps * d)) / (2 * eps)
            assert abs(float(fd - (grad * d).sum())) < 1e-6 * max(1.0, abs(float(fd)))
    assert torch.isfinite(grad).all()


def test_float32(models):
    model = models["ur5e_hand"]
    qpos = random_qpos(model, np.random.default_rng(6), 8)
    ref = mujoco_reference(model, qpos)
    for strategy in ("matmul", "jumps", "levels"):
        kin = TorchKinematics(model, dtype=torch.float32)
        kin.strategy = strategy
        fk, jac = kin.forward_jacobian(torch.as_tensor(qpos, dtype=torch.float32))
        assert fk.site_pos.dtype == jac.site_jacp.dtype == torch.float32
        assert max_err(fk.body_pos, ref["xpos"]) < 1e-5
        assert max_err(fk.site_mat, ref["site_xmat"]) < 1e-5
        assert max_err(jac.site_jacp, ref["sjp"]) < 1e-5
        assert max_err(jac.body_jacr, ref["bjr"]) < 1e-5
    # float64 input to a float32 instance is converted
    assert kin.forward(torch.as_tensor(qpos)).site_pos.dtype == torch.float32
    with pytest.raises(ValueError, match="dtype"):
        TorchKinematics(model, dtype=torch.int64)


def test_batch_shapes(models):
    model = models["handmade"]
    kin = TorchKinematics(model, bodies=["wrist", "puck"], sites=["arm_tip"])
    qpos = torch.as_tensor(random_qpos(model, np.random.default_rng(7), 6)).reshape(2, 3, -1)
    fk, jac = kin.forward_jacobian(qpos)
    assert fk.body_pos.shape == (2, 3, 2, 3) and fk.body_mat.shape == (2, 3, 2, 3, 3)
    assert fk.site_pos.shape == (2, 3, 1, 3) and fk.site_mat.shape == (2, 3, 1, 3, 3)
    assert jac.body_jacp.shape == (2, 3, 2, 3, model.nv)
    assert jac.site_jacr.shape == (2, 3, 1, 3, model.nv)
    single_fk, single_jac = kin.forward_jacobian(qpos[1, 2])
    assert single_fk.site_pos.shape == (1, 3) and single_jac.body_jacp.shape == (2, 3, model.nv)
    assert_near(single_fk.body_mat, fk.body_mat[1, 2], 1e-14)
    assert_near(single_jac.site_jacp, jac.site_jacp[1, 2], 1e-14)
    assert kin.velocity_map(qpos).shape == (2, 3, model.nq, model.nv)
    # a numpy array is accepted too
    assert kin.forward(qpos.numpy()).site_pos.shape == (2, 3, 1, 3)


def test_wrong_last_dimension_raises(models):
    kin = TorchKinematics(models["ur5e_hand"])
    with pytest.raises(ValueError, match="nq=37"):
        kin.forward(torch.zeros(4, 36, dtype=torch.float64))
    with pytest.raises(ValueError, match="nq=37"):
        kin.jacobian(torch.zeros(38, dtype=torch.float64))


def test_importing_dexenvs_does_not_import_torch():
    code = ("import sys, dexenvs, dexenvs.core.env, dexenvs.scene.hand; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False"]
