"""Configuration of the simulated dual-arm PIPER robot (LeRobot robot type ``piper_sim``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.robots import RobotConfig

from lerobot_imagine.envs import CAMERAS, make_task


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
        make_task(self.task)  # an unknown task fails here, before anything is recorded
        unknown = [c for c in self.camera_names if c not in CAMERAS]
        if unknown:
            raise ValueError(f"Unknown camera(s) {unknown} for robot type 'piper_sim'; choose from {list(CAMERAS)}.")
        check_image_size(self.image_height, self.image_width, "--robot.image_height and --robot.image_width")
        check_seed(self.seed, "--robot.seed")


def check_image_size(height: int, width: int, options: str) -> None:
    if height < 1 or width < 1:
        raise ValueError(f"{options} must be at least 1 pixel, got {height} × {width}.")


def check_seed(seed: int, option: str) -> None:
    if seed < 0:
        raise ValueError(f"{option} must be >= 0 (numpy seeds), got {seed}.")
