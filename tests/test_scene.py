"""Scene composition: the hand comes from gymnasium-robotics, mounts attach where they should."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from dexenvs.scene import (
    EXTENDED_KEYPOINT_SITES,
    MOUNTS,
    TOUCH_SENSORS,
    PalmPose,
    attach_robot,
    hand_spec,
    new_world,
)
from dexenvs.scene.hand import asset_root, palm_in_mount
from dexenvs.scene.mounts import arm_velocity_limits

REPO = Path(__file__).resolve().parents[1]


def test_hand_files_are_not_copied_into_the_repo():
    shipped = {p.name for p in (asset_root() / "stls" / "hand").iterdir()}
    # the repository's own files: a virtual environment inside the checkout (.venv) holds
    # gymnasium-robotics itself and is not part of the repo
    ours = {p.name for p in REPO.rglob("*")
            if not ({".git", "site-packages"} & set(p.parts)
                    or any(part.startswith((".venv", "venv")) for part in p.parts))}
    assert not (shipped & ours), "gymnasium-robotics' hand files must not be in the repo"
    assert "site-packages" in str(asset_root()) or "gymnasium_robotics" in str(asset_root())


def test_hand_spec_compiles_with_the_shipped_structure():
    model = hand_spec().compile()
    assert model.njnt == 24 and model.nu == 20 and model.ntendon > 0
    assert model.nmesh >= 10
    for name in TOUCH_SENSORS:
        assert model.sensor(name.removeprefix("rh_")).id >= 0


def _scene(mount, palm=None):
    palm = palm or PalmPose(pos=(0.0, 0.0, 1.0))
    spec = new_world("t")
    info = attach_robot(spec, mount, palm, arm_base=(-0.7, 0.0, 0.75))
    return spec.compile(), info


@pytest.mark.parametrize("mount", MOUNTS)
def test_mounts_compose_and_name_their_joints(mount):
    model, info = _scene(mount)
    for site in EXTENDED_KEYPOINT_SITES.values():
        assert model.site(site).id >= 0
    assert len(info.joints) == len(info.velocity_limits)
    expected = {"fixed": 0, "floating": 6, "ur5e": 6, "ur10e": 6}[mount]
    assert len(info.joints) == expected
    assert model.nu == 20 + expected
    for j in info.joints:
        assert model.actuator(j).trnid[0] == model.joint(j).id


def test_fixed_mount_puts_the_palm_where_asked():
    palm = PalmPose(pos=(0.1, -0.05, 1.0), normal=(0.0, 0.0, 1.0), fingers=(1.0, 0.0, 0.0))
    model, _ = _scene("fixed", palm)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    sid = model.site("rh_S_palm").id
    np.testing.assert_allclose(data.site_xpos[sid], palm.pos, atol=1e-9)
    rot = data.site_xmat[sid].reshape(3, 3)
    np.testing.assert_allclose(rot @ palm_in_mount()[1].T, palm.rotation(), atol=1e-9)
    # palm normal is -y of the hand frame: the palm faces up, fingers point along +x
    np.testing.assert_allclose(-rot[:, 1], [0.0, 0.0, 1.0], atol=1e-9)


@pytest.mark.parametrize("arm", ["ur5e", "ur10e"])
def test_hand_sits_on_the_arm_flange(arm):
    model, info = _scene(arm)
    data = mujoco.MjData(model)
    data.qpos[:6] = [0.3, -1.2, 1.4, -1.0, 0.5, 0.2]
    mujoco.mj_kinematics(model, data)
    flange = model.site(f"{arm}/flange").id
    mount = model.body("rh_hand_mount").id
    np.testing.assert_allclose(data.xpos[mount], data.site_xpos[flange], atol=1e-9)
    np.testing.assert_allclose(data.xmat[mount], data.site_xmat[flange], atol=1e-9)
    assert info.velocity_limits == arm_velocity_limits(arm)
    assert len(arm_velocity_limits(arm)) == 6


def test_unknown_mount_lists_the_valid_ones():
    with pytest.raises(ValueError, match="fixed, floating, ur5e, ur10e"):
        attach_robot(new_world("t"), "kuka", PalmPose(pos=(0.0, 0.0, 1.0)))
