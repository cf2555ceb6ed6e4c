"""Configuration of the simulated dual-arm PIPER robot (LeRobot robot type ``piper_sim``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.robots import RobotConfig

from lerobot_imagine.envs import CAMERAS


@RobotConfig.register_subclass("piper_sim")
@dataclass
class PiperSimConfig(RobotConfig):
    """The PIPER simulator seen as a LeRobot robot, for ``lerobot-record`` and friends.

    Fields a user changes:
        task: ``SocketPlugIn``, ``PressButton``, ``USBPlugIn`` or ``PegInHole`` (``-v0`` ok).
        camera_names: observed cameras, among ``left_wrist``, ``right_wrist``, ``top``.
        image_height / image_width: camera image size.
        seed: seed of the first episode; each new episode takes the next seed.

    The robot's ``id`` (``--robot.id``, default ``piper_sim``) is how the
    ``piper_expert`` teleoperator finds the simulation it drives.
    """

    task: str = "PressButton"
    camera_names: list[str] = field(default_factory=lambda: list(CAMERAS))
    image_height: int = 128
    image_width: int = 128
    seed: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.id is None:
            self.id = "piper_sim"
        unknown = [c for c in self.camera_names if c not in CAMERAS]
        if unknown:
            raise ValueError(f"Unknown camera(s) {unknown} for robot type 'piper_sim'; choose from {list(CAMERAS)}.")
