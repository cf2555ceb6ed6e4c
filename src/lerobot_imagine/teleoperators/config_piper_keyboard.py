"""Configuration of the keyboard teleoperator (LeRobot teleoperator type ``piper_keyboard``)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("piper_keyboard")
@dataclass
class PiperKeyboardConfig(TeleoperatorConfig):
    """Drive either PIPER arm's gripper in Cartesian space from the keyboard.

    Keys: ``w``/``s`` forward/back, ``a``/``d`` left/right, ``r``/``f`` up/down,
    ``q``/``e`` turn the gripper, ``space`` opens/closes it, ``tab`` switches arms.
    Held keys move the tool at ``linear_speed`` (m/s) or ``yaw_speed`` (rad/s); inverse
    kinematics turns the tool pose into the 14 joint targets.

    Fields a user changes: linear_speed, yaw_speed, fps (the control rate it integrates
    at, 30 Hz like the robot).  ``listen=false`` takes key events only from
    :meth:`PiperKeyboard.press` / :meth:`PiperKeyboard.release` (scripts, tests); with
    ``listen=true`` it reads the desktop keyboard through pynput.
    """

    linear_speed: float = 0.08
    yaw_speed: float = 1.0
    fps: int = 30
    listen: bool = True
