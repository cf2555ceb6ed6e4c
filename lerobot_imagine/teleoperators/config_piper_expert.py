"""Configuration of the scripted-expert teleoperator (LeRobot teleoperator type ``piper_expert``)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("piper_expert")
@dataclass
class PiperExpertConfig(TeleoperatorConfig):
    """The task's scripted expert, acting as a teleoperator of a ``piper_sim`` robot.

    Unattended demonstrations are recorded through exactly the path human ones take:
    ``lerobot-record --robot.type=piper_sim --teleop.type=piper_expert ...``.

    Fields a user changes:
        noise: the expert's noise knob (0: clean; about 1: fails often).
        robot_id: id of the ``piper_sim`` robot to drive (its ``--robot.id``).
    """

    noise: float = 0.0
    robot_id: str = "piper_sim"

    def __post_init__(self):
        if not self.noise >= 0:
            raise ValueError(f"--teleop.noise is the expert's noise scale and must be >= 0, got {self.noise}.")
