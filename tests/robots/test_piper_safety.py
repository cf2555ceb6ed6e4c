"""Every safety stop of the real ``piper`` robot, on the emulated arms: joint-limit
clipping, the step limit, the effort stop (a severe failure), the feedback watchdog, the
clean disable on Ctrl-C and on an exception, and a dropped bus mid-episode (a clear
error, the episode not saved)."""

import os
import signal
import time

import numpy as np
import pytest
from lerobot.datasets import LeRobotDataset
from support.piper_emulation import connected_robot, hold_for, leader_config, positions, robot_config, when

from lerobot_imagine.envs import JOINT_NAMES
from lerobot_imagine.envs.scene import ARM_SIDES
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, Stopped, record
from lerobot_imagine.robots import Piper, PiperFeedbackLost
from lerobot_imagine.teleoperators import PiperLeader

LEFT_J1, LEFT_J4, LEFT_J6 = (JOINT_NAMES.index(f"left_joint{i}") for i in (1, 4, 6))


def present_action(robot) -> dict:
    return {f"{joint}.pos": v for joint, v in zip(JOINT_NAMES, positions(robot.get_observation()), strict=True)}


def test_targets_are_clipped_to_the_joint_limits():
    robot = connected_robot(max_relative_target=None)
    try:
        action = {**present_action(robot), "left_joint4.pos": 3.0, "left_joint6.pos": -3.0, "right_joint2.pos": -1.0,
                  "right_gripper.pos": 0.1}
        applied = robot.send_action(action)
        # Joint 4 and 6: the firmware's limits (1.745, 2.094 rad) are tighter than the sim's.
        assert applied["left_joint4.pos"] == pytest.approx(1.745)
        assert applied["left_joint6.pos"] == pytest.approx(-2.09439)
        assert applied["right_joint2.pos"] == 0.0 and applied["right_gripper.pos"] == pytest.approx(0.035)
        time.sleep(0.1)
        target = robot.emulator.workcell.arms["left"].target
        assert target[3] == pytest.approx(1.745, abs=1e-4) and target[5] == pytest.approx(-2.09439, abs=1e-4)
    finally:
        robot.disconnect()


def test_a_step_moves_a_joint_at_most_max_relative_target_from_where_it_is():
    robot = connected_robot(max_relative_target=0.1)
    try:
        present = present_action(robot)
        applied = robot.send_action({**present, "left_joint1.pos": present["left_joint1.pos"] + 1.0,
                                     "right_joint5.pos": present["right_joint5.pos"] - 1.0})
        assert applied["left_joint1.pos"] - present["left_joint1.pos"] == pytest.approx(0.1, abs=1e-3)
        assert applied["right_joint5.pos"] - present["right_joint5.pos"] == pytest.approx(-0.1, abs=1e-3)
        time.sleep(0.1)
        assert robot.emulator.workcell.arms["left"].target[0] - present["left_joint1.pos"] < 0.101
    finally:
        robot.disconnect()


def test_an_effort_above_the_threshold_stops_both_arms_and_ends_the_episode_as_a_severe_failure():
    robot = connected_robot()
    try:
        shoulder = JOINT_NAMES.index("left_joint2")
        held = present_action(robot)
        robot.effort_stop[shoulder] = 1.0  # below the ~3 N·m the shoulder holds the arm up with
        robot.get_observation()
        assert robot.stopped and robot.episode_done
        assert robot.outcome["is_severe_failure"] and not robot.outcome["is_success"]
        assert "left_joint2 effort" in robot.outcome["failure"] and "1 N·m stop threshold" in robot.outcome["failure"]
        time.sleep(0.05)
        workcell = robot.emulator.workcell
        assert all(workcell.arms[side].emergency_stop for side in ARM_SIDES)
        # Stopped, the arms take no targets: the action sent is the position held.
        applied = hold_for(robot, {**held, "left_joint1.pos": held["left_joint1.pos"] + 0.1}, 6)
        assert applied["left_joint1.pos"] == pytest.approx(held["left_joint1.pos"], abs=1e-3)
        assert positions(robot.get_observation())[LEFT_J1] == pytest.approx(held["left_joint1.pos"], abs=2e-3)
        # The next episode starts again from the home pose, the arms released.
        robot.effort_stop[shoulder] = 10.0
        robot.reset()
        assert not robot.stopped and not robot.episode_done and not robot.outcome["is_severe_failure"]
        assert not any(workcell.arms[side].emergency_stop for side in ARM_SIDES)
        hold_for(robot, {**held, "left_joint1.pos": held["left_joint1.pos"] + 0.1}, 10)
        assert positions(robot.get_observation())[LEFT_J1] == pytest.approx(held["left_joint1.pos"] + 0.1, abs=0.01)
    finally:
        robot.disconnect()


def test_stale_feedback_stops_both_arms_and_raises():
    robot = connected_robot(feedback_timeout_s=0.1)
    try:
        robot.emulator.arms["left"].mute()  # the arm still obeys; its feedback stops
        time.sleep(0.2)
        with pytest.raises(PiperFeedbackLost, match=f"No feedback from the left PIPER on CAN '{robot.config.left_can}'"):
            robot.get_observation()
        time.sleep(0.05)
        assert all(robot.emulator.workcell.arms[side].emergency_stop for side in ARM_SIDES)
    finally:
        robot.disconnect()


def record_config(robot_cfg, tmp_path, **dataset) -> PiperRecordConfig:
    return PiperRecordConfig(
        robot=robot_cfg, teleop=leader_config(robot_cfg),
        dataset=PiperDatasetConfig(repo_id="local/piper_safety", root=str(tmp_path / "data"), video=False,
                                   **{"num_episodes": 3, "episode_time_s": 0.3, **dataset}),
    )


def assert_disabled_at_rest(robot: Piper) -> None:
    workcell = robot.emulator.workcell
    for side in ARM_SIDES:
        assert not workcell.arms[side].enabled.any()
        np.testing.assert_allclose(workcell.state(side)[0], 0.0, atol=0.02)


def test_ctrl_c_while_recording_rests_and_disables_the_arms(tmp_path):
    cfg = record_config(robot_config(), tmp_path, num_episodes=20)
    robot, teleop = Piper(cfg.robot), PiperLeader(cfg.teleop)
    when(lambda: robot.is_connected and robot._steps >= 3, lambda: os.kill(os.getpid(), signal.SIGINT))
    # Ctrl-C as in a terminal, also when the tests run as a background job (which ignores SIGINT).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(Stopped):
            record(cfg, robot=robot, teleop=teleop)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert not robot.is_connected
    assert_disabled_at_rest(robot)


def test_an_error_while_recording_rests_and_disables_the_arms_and_keeps_only_finished_episodes(tmp_path):
    cfg = record_config(robot_config(), tmp_path)
    robot, teleop = Piper(cfg.robot), PiperLeader(cfg.teleop)
    # The left leader's cable is pulled in the middle of the second episode.
    when(lambda: robot.episode_index == 1 and robot._steps >= 3, lambda: teleop.emulators["left"].drop())
    with pytest.raises(PiperFeedbackLost, match=f"left PIPER leader on CAN '{cfg.teleop.left_can}'"):
        record(cfg, robot=robot, teleop=teleop)
    assert_disabled_at_rest(robot)
    assert LeRobotDataset("local/piper_safety", root=cfg.dataset.root).num_episodes == 1


def test_a_dropped_follower_bus_is_a_clear_error_and_the_episode_is_not_saved(tmp_path):
    cfg = record_config(robot_config(), tmp_path)
    robot = Piper(cfg.robot)
    when(lambda: robot.episode_index == 1 and robot._steps >= 3, lambda: robot.emulator.arms["right"].drop())
    with pytest.raises(PiperFeedbackLost, match=f"No feedback from the right PIPER on CAN '{cfg.robot.right_can}'"):
        record(cfg, robot=robot)
    dataset = LeRobotDataset("local/piper_safety", root=cfg.dataset.root)
    assert dataset.num_episodes == 1 and dataset.num_frames == 9
    assert not robot.is_connected and not robot.emulator.workcell.arms["left"].enabled.any()
