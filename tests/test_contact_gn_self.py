"""``contact_gn``'s ``self_collision``: the template's arm links keep apart, pair by pair as
MuJoCo would collide them."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import dexenvs  # noqa: E402,F401
import trainers  # noqa: E402
from trainers.contact_gn.residuals import (  # noqa: E402
    SELF_MARGIN,
    Weights,
    self_collision_residual,
)
from trainers.contact_gn.template import segment_distance  # noqa: E402
from trainers.contact_gn.trainer import DEFAULT_LINKS, template_for  # noqa: E402

ENV = "dexenvs/CubeGrasp-v2"


@pytest.fixture(scope="module")
def arm():
    env = gym.make(ENV)
    env.reset(seed=0)
    u = env.unwrapped
    yield u, template_for(u, DEFAULT_LINKS, "float64", self_collision=True)
    env.close()


def test_segment_distance_is_the_closest_points_distance():
    """Against a dense sampling of both segments, for random, parallel and point segments."""
    gen = torch.Generator().manual_seed(0)
    p1, q1, p2, q2 = (torch.randn(64, 3, generator=gen, dtype=torch.float64) for _ in range(4))
    q2[:8] = p2[:8] + (q1[:8] - p1[:8])  # parallel
    q1[8:16] = p1[8:16]  # a point
    got = segment_distance(p1, q1, p2, q2)
    s = torch.linspace(0, 1, 401, dtype=torch.float64)
    a = p1[:, None] + s[None, :, None] * (q1 - p1)[:, None]
    b = p2[:, None] + s[None, :, None] * (q2 - p2)[:, None]
    brute = (a[:, :, None] - b[:, None]).norm(dim=-1).flatten(1).min(-1).values
    assert torch.all(got <= brute + 1e-9)
    assert float((brute - got).max()) < 2e-3 * float(brute.max())
    # crossing segments touch
    x = torch.tensor([[-1.0, 0, 0]], dtype=torch.float64)
    y = torch.tensor([[0, -1.0, 0]], dtype=torch.float64)
    assert float(segment_distance(x, -x, y, -y)) < 1e-6


def test_the_arms_pairs_match_mujocos_distances(arm):
    """The UR5e's 34 pairs (all on its links); over random arm poses, every pair within 10 cm
    of touching is at least as far apart in the template as in MuJoCo, and at most 5 cm
    farther (the cylinders are the capsules inside them), 1-3 cm on average."""
    u, t = arm
    m = u.model
    d = mujoco.MjData(m)
    d.qpos[:] = u.data.qpos
    names = {m.body(int(m.geom_bodyid[g])).name for g in t.self_pairs["geoms"].ravel()}
    assert names <= set(t.self_names) and all(n.startswith("ur5e/") for n in names)
    assert len(t.self_pairs["body"]) == 34
    rng = np.random.default_rng(0)
    idx = t.qpos_index.numpy()[:6]
    near = []
    for trial in range(8):
        if trial:
            d.qpos[idx] = u.data.qpos[idx] + rng.normal(0, 0.5, 6)
        mujoco.mj_forward(m, d)
        st = t.initial_state(d.qpos[None], d.qvel[None])
        dist = t.self_distances(*t.body_poses(st.q))[0].numpy()
        for k, (g1, g2) in enumerate(t.self_pairs["geoms"]):
            ref = mujoco.mj_geomDistance(m, d, int(g1), int(g2), 0.5, None)
            if ref < 0.1:
                near.append(dist[k] - ref)
    assert len(near) > 20
    print(f"template - MuJoCo over {len(near)} pairs: {min(near):.4f} .. {max(near):.4f}, "
          f"mean {np.mean(near):.4f}")
    assert -1e-4 < min(near) and max(near) < 0.05
    assert 0.01 < np.mean(near) < 0.03


def test_the_residual_is_zero_at_reset_and_counts_a_folded_elbow(arm):
    """Nothing at reset; with the elbow folded until MuJoCo puts the wrist into the upper arm,
    the ``self_collision`` term is positive there (the template puts the pair inside the
    margin)."""
    u, t = arm
    m = u.model
    d = mujoco.MjData(m)
    d.qpos[:] = u.data.qpos
    st = t.initial_state(d.qpos[None], d.qvel[None])
    assert float(self_collision_residual(t, *t.body_poses(st.q), Weights()).abs().max()) == 0
    elbow = int(m.jnt_qposadr[m.joint("ur5e/elbow").id])
    tube = m.geom("ur5e/upper_arm_tube_collision").id
    wrist = m.geom("ur5e/wrist_2_housing_collision").id
    for angle in np.linspace(d.qpos[elbow], np.pi, 200):
        d.qpos[elbow] = angle
        mujoco.mj_forward(m, d)
        if mujoco.mj_geomDistance(m, d, tube, wrist, 0.5, None) < 0:
            break
    else:
        pytest.fail("the elbow never folds the wrist into the upper arm")
    st = t.initial_state(d.qpos[None], d.qvel[None])
    res = self_collision_residual(t, *t.body_poses(st.q), Weights())[0]
    k = [i for i, (g1, g2) in enumerate(t.self_pairs["geoms"]) if {g1, g2} == {tube, wrist}]
    assert len(k) == 1 and float(res[k[0]]) > 0
    assert float(res[k[0]]) < Weights().self_collision * SELF_MARGIN


def test_self_collision_trains_and_needs_an_arm():
    """A tiny training logs the term; the fixed-mount hand and penalty contacts refuse it."""
    tr = trainers.make("contact_gn", solver="adam", pool=4, batch=2, horizon=2, hidden=(8,),
                       test_rollouts=2, self_collision=True)
    tr.fit(ENV, trainers.Budget(seconds=2), seed=0, progress=False)
    terms = {}
    tr.test_loss(terms)
    assert "self_collision" in terms
    fixed = trainers.make("contact_gn", solver="adam", pool=2, batch=1, horizon=1, hidden=(4,),
                          test_rollouts=1, self_collision=True)
    with pytest.raises(ValueError, match="self_collision keeps an arm's links apart"):
        fixed.fit("dexenvs/CubeTwoFinger-v1", trainers.Budget(seconds=1), seed=0,
                  progress=False)
    with pytest.raises(ValueError, match="self_collision is a residual"):
        trainers.make("contact_gn", contact_model="penalty", self_collision=True)
