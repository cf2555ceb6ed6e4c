"""The CAN firmware emulator answers piper_sdk the way the arm's firmware does: periodic
feedback at its rate, motors enabled and disabled by 0x471, joint targets followed only in
CAN joint control (0x151), held after an emergency stop (0x150)."""

import time
import uuid

import can
import numpy as np
import pytest

from lerobot_imagine.robots.piper import close_arm, open_arm
from lerobot_imagine.robots.piper_emulator import EmulatedPiper
from lerobot_imagine.robots.piper_protocol import joints_to_millidegrees, millidegrees_to_rad


@pytest.fixture
def emulated():
    tag = uuid.uuid4().hex[:8]
    channels = {"left": f"fw-left-{tag}", "right": f"fw-right-{tag}"}
    emulator = EmulatedPiper(f"fw-{tag}", "PressButton", channels, feedback_hz=100.0)
    arm = open_arm(channels["left"], "virtual")
    while arm.GetArmJointMsgs().time_stamp == 0:
        time.sleep(0.01)
    yield emulator, arm, channels["left"]
    close_arm(channels["left"], arm)
    emulator.stop()


def joints(arm) -> np.ndarray:
    state = arm.GetArmJointMsgs().joint_state
    return millidegrees_to_rad([state.joint_1, state.joint_2, state.joint_3, state.joint_4, state.joint_5,
                                state.joint_6])


def test_feedback_comes_at_the_configured_rate(emulated):
    emulator, _, channel = emulated
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        counts, deadline = {}, time.monotonic() + 0.5
        while time.monotonic() < deadline:
            message = listener.recv(0.05)
            if message is not None:
                counts[message.arbitration_id] = counts.get(message.arbitration_id, 0) + 1
    finally:
        listener.shutdown()
    for can_id in (0x2A1, 0x2A5, 0x2A6, 0x2A7, 0x2A8, 0x251, 0x256):
        assert 35 <= counts.get(can_id, 0) <= 60, (hex(can_id), counts)  # 100 Hz for 0.5 s
    assert 3 <= counts.get(0x261, 0) <= 6  # the low-speed driver frames at a tenth of the rate


def test_targets_move_the_arm_only_when_enabled_and_in_can_joint_control(emulated):
    _, arm, _ = emulated
    home = joints(arm)
    goal = home + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    arm.JointCtrl(*joints_to_millidegrees(goal))  # standby and disabled: ignored
    time.sleep(0.3)
    np.testing.assert_allclose(joints(arm), home, atol=2e-3)
    while not all(arm.GetArmEnableStatus()):
        arm.EnableArm(7)
        time.sleep(0.02)
    arm.JointCtrl(*joints_to_millidegrees(goal))  # enabled, still in standby: ignored
    time.sleep(0.3)
    np.testing.assert_allclose(joints(arm), home, atol=2e-3)
    for _ in range(15):
        arm.MotionCtrl_2(0x01, 0x01, 50, 0x00)
        arm.JointCtrl(*joints_to_millidegrees(goal))
        time.sleep(1 / 30)
    assert joints(arm)[0] == pytest.approx(goal[0], abs=0.01)
    assert arm.GetArmStatus().arm_status.ctrl_mode.value == 0x01
    arm.EmergencyStop(0x01)  # stopped: it holds where it is
    time.sleep(0.05)
    stopped_at = joints(arm)
    for _ in range(10):
        arm.JointCtrl(*joints_to_millidegrees(home))
        time.sleep(1 / 30)
    np.testing.assert_allclose(joints(arm), stopped_at, atol=3e-3)
    assert arm.GetArmStatus().arm_status.arm_status.value == 0x01
    arm.DisableArm(7)
    # The enable flags come back in the 10 Hz driver-state frames: wait for the next ones
    # (a fixed 0.1 s missed them on busy cores).
    deadline = time.monotonic() + 2.0
    while any(arm.GetArmEnableStatus()) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not any(arm.GetArmEnableStatus())
