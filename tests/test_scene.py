"""The SO-100 tabletop scene contract: names, cameras, seeds, holding pose, units."""

from __future__ import annotations

import numpy as np
import pytest

from scenes.env import SimUnstableError, TabletopEnv
from scenes.render import CameraRenderer
from scenes.so100 import JOINT_RANGES_RAD, sim_to_so100, so100_limits, so100_to_sim
from scenes.tabletop import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    CAMERAS,
    CONTROL_HZ,
    CUBE_COLORS,
    TCP_SITE,
)


def test_model_compiles_and_everything_is_named(env: TabletopEnv) -> None:
    m = env.model
    for j in range(m.njnt):
        assert m.joint(j).name, f"joint {j} has no name"
    for a in range(m.nu):
        assert m.actuator(a).name
    for c in range(m.ncam):
        assert m.camera(c).name
    assert [m.joint(j).name for j in ARM_JOINTS] == list(ARM_JOINTS)
    assert [m.actuator(a).name for a in ARM_ACTUATORS] == list(ARM_ACTUATORS)
    for cam in CAMERAS:
        m.camera(cam)
    for color in CUBE_COLORS:
        m.body(f"cube_{color}")
        m.geom(f"zone_{color}")
    m.body("bin")
    m.site(TCP_SITE)
    m.key("home")


def test_actuators_are_position_servos_with_force_and_joint_limits(env: TabletopEnv) -> None:
    m = env.model
    for i, a in enumerate(ARM_ACTUATORS):
        act = m.actuator(a)
        assert act.gainprm[0] > 0 and act.biasprm[1] == -act.gainprm[0]  # position servo
        assert act.forcelimited and 0 < act.forcerange[1] <= 10.0  # [N m], servo scale
        np.testing.assert_allclose(act.ctrlrange, JOINT_RANGES_RAD[i])
        assert m.joint(ARM_JOINTS[i]).limited


def test_both_cameras_render_non_constant_images(env: TabletopEnv) -> None:
    r = CameraRenderer(env.model, 128, 128)
    try:
        images = r.render(env.data.qpos.copy(), CAMERAS)
    finally:
        r.close()
    for cam, img in images.items():
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 10, f"camera {cam} rendered a flat image"


def test_same_seed_same_state_other_seed_other_state() -> None:
    a, b = TabletopEnv(), TabletopEnv()
    a.reset(42)
    b.reset(42)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    for _ in range(30):
        a.step()
        b.step()
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    b.reset(43)
    assert not np.allclose(a.cube_pos("red")[:2], b.cube_pos("red")[:2])


def test_arm_holds_home_under_gravity_within_one_degree() -> None:
    env = TabletopEnv()
    home = env.joints()
    for _ in range(3 * CONTROL_HZ):
        env.step()
    err = np.abs(env.joints()[:5] - home[:5])  # [deg]
    assert err.max() < 1.0, f"home pose drooped by {err.round(2)} deg"
    assert env.tcp_pos()[2] > 0.05, "the gripper should stand above the table"


def test_arm_is_upright_on_the_table() -> None:
    env = TabletopEnv()
    z = {b: env.data.body(f"so100/{b}").xpos[2] for b in ("base", "Upper_Arm", "Wrist_Pitch_Roll")}
    assert abs(z["base"]) < 1e-6  # base on the table top (z = 0)
    assert z["Upper_Arm"] > 0.05 and z["Wrist_Pitch_Roll"] > 0.05


def test_joint_mapping_round_trips() -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(JOINT_RANGES_RAD[:, 0], JOINT_RANGES_RAD[:, 1], size=(200, 6))
    q[:, 5] = np.clip(q[:, 5], -0.2, 1.6)  # the gripper's 0..100 spans [-0.2, 1.6] rad
    np.testing.assert_allclose(so100_to_sim(sim_to_so100(q)), q, atol=1e-9)
    x = sim_to_so100(q)
    lim = so100_limits()
    assert np.all(x >= lim[:, 0] - 1e-9) and np.all(x <= lim[:, 1] + 1e-9)
    assert np.all((x[:, 5] >= 0) & (x[:, 5] <= 100))


def test_commanded_target_moves_the_joint() -> None:
    env = TabletopEnv()
    target = env.joints()
    target[0] += 30.0  # [deg] shoulder pan
    for _ in range(2 * CONTROL_HZ):
        env.step(target)
    assert abs(env.joints()[0] - target[0]) < 1.0


def test_bad_target_is_refused() -> None:
    env = TabletopEnv()
    with pytest.raises(ValueError, match="6 finite"):
        env.step(np.full(6, np.nan))


def test_unstable_sim_resets_itself_and_says_so() -> None:
    env = TabletopEnv()
    env.reset(5)
    start = env.data.qpos.copy()
    env.data.qvel[:] = np.nan
    with pytest.raises(SimUnstableError, match="reset"):
        env.step()
    np.testing.assert_array_equal(env.data.qpos, start)
    assert env.tick == 0
