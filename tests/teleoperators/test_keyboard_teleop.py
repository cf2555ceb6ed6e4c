"""The keyboard teleoperator, driven headless by synthetic key events."""

import os

import numpy as np
import pytest

from lerobot_imagine.envs import JOINT_NAMES
from lerobot_imagine.robots import PiperSim, PiperSimConfig
from lerobot_imagine.teleoperators import PiperKeyboard, PiperKeyboardConfig


def tool_position(sim, side):
    return sim.env.data.site(f"{side}_tcp").xpos.copy()


@pytest.fixture
def rig():
    sim = PiperSim(PiperSimConfig(task="PressButton", camera_names=[]))
    keyboard = PiperKeyboard(PiperKeyboardConfig(listen=False, linear_speed=0.06))
    keyboard.connect()
    sim.connect()
    yield sim, keyboard
    sim.disconnect()
    keyboard.disconnect()


def drive(sim, keyboard, steps):
    for _ in range(steps):
        sim.get_observation()
        sim.send_action(keyboard.get_action())


def test_held_key_moves_the_active_tool_at_the_configured_speed(rig):
    sim, keyboard = rig
    drive(sim, keyboard, 10)
    start_left, start_right = tool_position(sim, "left"), tool_position(sim, "right")
    keyboard.press("w")  # forward, +x
    drive(sim, keyboard, 30)  # one second
    keyboard.release("w")
    drive(sim, keyboard, 20)  # let the servos settle
    moved = tool_position(sim, "left") - start_left
    assert moved[0] == pytest.approx(0.06, abs=0.01)
    assert abs(moved[1]) < 0.005 and abs(moved[2]) < 0.005
    assert np.linalg.norm(tool_position(sim, "right") - start_right) < 0.003  # the other arm holds


def test_tab_switches_arm_and_space_toggles_its_gripper(rig):
    sim, keyboard = rig
    keyboard.press("tab")
    keyboard.release("tab")
    assert keyboard.active == "right"
    start = tool_position(sim, "right")
    keyboard.press("f")  # down
    drive(sim, keyboard, 15)
    keyboard.release("f")
    keyboard.press("space")
    drive(sim, keyboard, 30)
    assert tool_position(sim, "right")[2] < start[2] - 0.02
    assert sim.env.gripper_opening("right") < 0.005  # closed
    assert sim.env.gripper_opening("left") > 0.03  # untouched


def test_actions_are_joint_targets_inside_the_workspace(rig):
    sim, keyboard = rig
    keyboard.press("r")  # up, for a long time: the workspace box stops it
    for _ in range(200):
        action = keyboard.get_action()
    assert list(action) == [f"{j}.pos" for j in JOINT_NAMES]
    assert all(np.isfinite(list(action.values())))
    assert keyboard.pos["left"][2] == pytest.approx(0.11)


@pytest.mark.skipif(bool(os.environ.get("DISPLAY")), reason="a desktop session is available")
def test_listening_without_a_desktop_is_a_clear_error():
    keyboard = PiperKeyboard(PiperKeyboardConfig(listen=True))
    with pytest.raises(RuntimeError, match="--teleop.listen=false"):
        keyboard.connect()
