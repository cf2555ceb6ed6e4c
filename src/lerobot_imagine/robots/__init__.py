"""LeRobot robot types of the project: ``piper_sim``, the simulated dual-arm PIPER, and
``piper``, the real one (with an emulator of its CAN firmware, and the emulator's camera
type ``piper_emulated``); the real one as a gym env with a person's outcome (LeRobot env
type ``piper_real``)."""

from .config_piper import PiperConfig
from .config_piper_sim import PiperSimConfig
from .piper import Piper, PiperFeedbackLost
from .piper_emulated_camera import PiperEmulatedCamera, PiperEmulatedCameraConfig
from .piper_sim import PiperSim

__all__ = ["Piper", "PiperConfig", "PiperEmulatedCamera", "PiperEmulatedCameraConfig", "PiperFeedbackLost",
           "PiperRealEnvConfig", "PiperRobotEnv", "PiperSim", "PiperSimConfig", "make_robot_env"]
