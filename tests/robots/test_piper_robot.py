"""The real ``piper`` robot code, through the real piper_sdk, on python-can's virtual bus,
against the CAN firmware emulator with MuJoCo physics: connect and disconnect, readings,
targets; hardware cameras from LeRobot's camera configs."""

import time

import draccus
import numpy as np
import pytest
from lerobot.cameras.opencv import OpenCVCamera
from support.piper_emulation import connected_robot, efforts, hold_for, positions, robot_config

from lerobot_imagine.envs import JOINT_NAMES
from lerobot_imagine.envs.piper_env import HOME_ARM, HOME_GRIPPER
from lerobot_imagine.envs.scene import ARM_SIDES
from lerobot_imagine.robots import Piper, PiperConfig
from lerobot_imagine.robots.piper_emulator import CTRL_MODE_CAN, WORKCELLS
from lerobot_imagine.robots.piper_protocol import MILLIDEGREES_PER_RAD


def test_connect_enables_both_arms_and_disconnect_rests_and_disables_them():
    robot = connected_robot(rest_on_disconnect=True)
    workcell = robot.emulator.workcell
    assert WORKCELLS[robot.config.id] is workcell
    for side in ARM_SIDES:
        assert workcell.arms[side].enabled.all() and workcell.arms[side].ctrl_mode == CTRL_MODE_CAN
    robot.disconnect()
    assert not robot.is_connected and robot.config.id not in WORKCELLS
    for side in ARM_SIDES:
        arm = workcell.arms[side]
        assert not arm.enabled.any() and arm.disables >= 1
        np.testing.assert_allclose(workcell.state(side)[0], 0.0, atol=0.02)  # folded at the zero pose
    # The SDK keeps one interface per CAN name: a second connect on the same names works.
    again = Piper(robot.config)
    again.connect()
    assert again.emulator.workcell.arms["left"].enabled.all()
    again.disconnect()


def test_readings_are_the_simulated_arms_in_sim_units():
    robot = connected_robot()
    try:
        time.sleep(0.1)
        observation = robot.get_observation()
        sim = np.concatenate([robot.emulator.workcell.state(side)[0] for side in ARM_SIDES])
        sim_effort = np.concatenate([robot.emulator.workcell.state(side)[2] for side in ARM_SIDES])
        # Home pose in rad and m per finger, to the frames' resolution (0.001 deg, 0.001 mm of stroke).
        np.testing.assert_allclose(positions(observation), sim, atol=2e-3)
        np.testing.assert_allclose(positions(observation), np.tile([*HOME_ARM, HOME_GRIPPER], 2), atol=0.02)
        # Efforts in N·m: joints 2 and 3 hold the arm up (a few N·m), to the current's resolution
        # (the feedback is up to one frame older than the sim: the settling grippers differ more).
        arm_joints = [i for i, joint in enumerate(JOINT_NAMES) if not joint.endswith("gripper")]
        np.testing.assert_allclose(efforts(observation)[arm_joints], sim_effort[arm_joints], atol=0.05)
        np.testing.assert_allclose(efforts(observation), sim_effort, atol=0.5)
        shoulder = JOINT_NAMES.index("left_joint2")
        assert 1.0 < abs(efforts(observation)[shoulder]) < 8.0
        for camera in ("left_wrist", "right_wrist", "top"):
            assert observation[camera].shape == (32, 32, 3) and observation[camera].dtype == np.uint8
    finally:
        robot.disconnect()


def test_targets_reach_the_arm_and_it_follows_them():
    robot = connected_robot()
    try:
        action = {f"{joint}.pos": v for joint, v in zip(JOINT_NAMES, positions(robot.get_observation()), strict=True)}
        action["left_joint1.pos"] += 0.2
        action["right_gripper.pos"] = 0.01
        applied = hold_for(robot, action, 20)
        assert applied["left_joint1.pos"] == pytest.approx(action["left_joint1.pos"])
        arm = robot.emulator.workcell.arms["left"]
        # The firmware received the target in 0.001 deg.
        assert arm.target[0] == pytest.approx(action["left_joint1.pos"], abs=1 / MILLIDEGREES_PER_RAD)
        reached = positions(robot.get_observation())
        assert reached[JOINT_NAMES.index("left_joint1")] == pytest.approx(action["left_joint1.pos"], abs=0.01)
        assert reached[JOINT_NAMES.index("right_gripper")] == pytest.approx(0.01, abs=0.003)
    finally:
        robot.disconnect()


def test_a_missing_or_non_finite_target_is_refused_before_anything_is_sent():
    robot = connected_robot()
    try:
        action = {f"{joint}.pos": v for joint, v in zip(JOINT_NAMES, positions(robot.get_observation()), strict=True)}
        target_before = robot.emulator.workcell.arms["left"].target.copy()
        with pytest.raises(ValueError, match="missing \\['left_joint1.pos'\\]"):
            robot.send_action({k: v for k, v in action.items() if k != "left_joint1.pos"})
        with pytest.raises(ValueError, match="NaN or inf targets for \\['right_joint3'\\]"):
            robot.send_action({**action, "right_joint3.pos": float("nan")})
        time.sleep(0.05)
        np.testing.assert_array_equal(robot.emulator.workcell.arms["left"].target, target_before)
    finally:
        robot.disconnect()


def test_config_names_what_is_wrong():
    with pytest.raises(ValueError, match="must name exactly the cameras"):
        robot_config(can_interface="socketcan")
    with pytest.raises(ValueError, match="two interfaces, both are 'can0'"):
        robot_config(left_can="can0", right_can="can0")
    with pytest.raises(ValueError, match="effort_stop needs 7 positive values"):
        robot_config(effort_stop=[1.0, 2.0])


def test_hardware_cameras_come_from_lerobot_camera_configs_and_keep_the_sim_image_size():
    cfg = draccus.parse(PiperConfig, args=[
        "--cameras={left_wrist: {type: opencv, index_or_path: 4, width: 640, height: 480, fps: 30}, "
        "right_wrist: {type: opencv, index_or_path: 6, width: 640, height: 480, fps: 30}, "
        "top: {type: opencv, index_or_path: /dev/video8, width: 640, height: 480, fps: 30}}",
        "--image_height=32", "--image_width=32"])
    robot = Piper(cfg)  # nothing is opened before connect
    assert all(isinstance(robot.cameras[name], OpenCVCamera) for name in ("left_wrist", "right_wrist", "top"))
    assert robot.observation_features["top"] == (32, 32, 3)
