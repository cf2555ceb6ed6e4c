"""The emulated dual-arm PIPER for the ``test_piper_*`` tests: robot and leader configs on
fresh virtual CAN channels (so tests never hear each other), small images."""

from __future__ import annotations

import threading
import time
import uuid

import numpy as np

from lerobot_imagine.envs import JOINT_NAMES
from lerobot_imagine.robots import Piper, PiperConfig
from lerobot_imagine.teleoperators import PiperLeaderConfig

IMAGE_SIZE = 32


def robot_config(**overrides) -> PiperConfig:
    tag = uuid.uuid4().hex[:8]
    kwargs = dict(id=f"piper-{tag}", can_interface="virtual", left_can=f"left-{tag}", right_can=f"right-{tag}",
                  image_height=IMAGE_SIZE, image_width=IMAGE_SIZE)
    return PiperConfig(**{**kwargs, **overrides})


def leader_config(robot: PiperConfig, **overrides) -> PiperLeaderConfig:
    kwargs = dict(can_interface="virtual", left_can=f"leader-{robot.left_can}", right_can=f"leader-{robot.right_can}",
                  outcome_keys="none", robot_id=robot.id)
    return PiperLeaderConfig(**{**kwargs, **overrides})


def connected_robot(**overrides) -> Piper:
    """A connected emulated robot in its home pose; it does not fold to the rest pose on
    disconnect unless asked (``rest_on_disconnect=True``), which keeps tests short."""
    robot = Piper(robot_config(**{"rest_on_disconnect": False, **overrides}))
    robot.connect()
    robot.reset()
    return robot


def positions(observation: dict) -> np.ndarray:
    return np.array([observation[f"{joint}.pos"] for joint in JOINT_NAMES])


def efforts(observation: dict) -> np.ndarray:
    return np.array([observation[f"{joint}.effort"] for joint in JOINT_NAMES])


def hold_for(robot: Piper, action: dict, steps: int) -> dict:
    """Send ``action`` for ``steps`` control steps (30 Hz); returns the last applied targets."""
    for _ in range(steps):
        applied = robot.send_action(action)
        time.sleep(1 / 30)
    return applied


def when(condition, then) -> threading.Thread:
    """Run ``then()`` once ``condition()`` holds (polled from a thread)."""
    def watch():
        while not condition():
            time.sleep(0.005)
        then()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread
