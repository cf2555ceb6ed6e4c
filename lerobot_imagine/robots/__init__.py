"""LeRobot robot types of the project: ``piper_sim``, the simulated dual-arm PIPER."""

from .config_piper_sim import PiperSimConfig
from .piper_sim import PiperSim

__all__ = ["PiperSim", "PiperSimConfig"]
