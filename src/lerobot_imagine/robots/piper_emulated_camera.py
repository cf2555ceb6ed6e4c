"""LeRobot camera type ``piper_emulated``: a camera of the emulated PIPER workcell.

With ``--robot.can_interface=virtual`` the ``piper`` robot runs its arms in the MuJoCo
simulator behind an emulated CAN bus (:mod:`lerobot_imagine.robots.piper_emulator`);
these cameras render that same simulation, so an emulated robot sees what its arms do.
The ``piper`` robot uses them by default in emulation; on hardware use ``opencv`` or
``intelrealsense`` cameras.  Frames are RGB, ``height × width`` (default 128 × 128).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lerobot.cameras import Camera, CameraConfig

from lerobot_imagine.envs import CAMERAS


@CameraConfig.register_subclass("piper_emulated")
@dataclass
class PiperEmulatedCameraConfig(CameraConfig):
    """A simulated camera of an emulated PIPER workcell.

    Fields:
        camera: the simulator's camera, ``left_wrist``, ``right_wrist`` or ``top``.
        workcell: id of the emulated ``piper`` robot whose simulation it renders (its ``--robot.id``).
        fps / width / height: LeRobot's camera fields (30 Hz, 128 × 128 by default).
    """

    camera: str = "top"
    workcell: str = "piper"

    def __post_init__(self):
        if self.camera not in CAMERAS:
            raise ValueError(f"piper_emulated camera {self.camera!r} does not exist; choose from {list(CAMERAS)}.")
        self.fps = 30 if self.fps is None else self.fps
        self.width = 128 if self.width is None else self.width
        self.height = 128 if self.height is None else self.height


class PiperEmulatedCamera(Camera):
    def __init__(self, config: PiperEmulatedCameraConfig):
        super().__init__(config)
        self.config = config
        self._workcell = None

    @property
    def is_connected(self) -> bool:
        return self._workcell is not None

    @staticmethod
    def find_cameras() -> list[dict]:
        from .piper_emulator import WORKCELLS

        return [{"type": "piper_emulated", "workcell": robot_id, "camera": camera}
                for robot_id in WORKCELLS for camera in CAMERAS]

    def connect(self, warmup: bool = True) -> None:
        from .piper_emulator import WORKCELLS

        workcell = WORKCELLS.get(self.config.workcell)
        if workcell is None:
            raise ConnectionError(
                f"piper_emulated camera {self.config.camera!r} renders the emulated PIPER with robot id "
                f"{self.config.workcell!r}, and none is running (running: {sorted(WORKCELLS)}). Connect the "
                f"piper robot with --robot.can_interface=virtual first."
            )
        self._workcell = workcell

    def read(self) -> np.ndarray:
        if self._workcell is None:
            raise ConnectionError(f"piper_emulated camera {self.config.camera!r} is not connected.")
        return self._workcell.render(self.config.camera, self.config.height, self.config.width)

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        """Rendering is on demand: the frame of the simulation's state now."""
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        self._workcell = None
