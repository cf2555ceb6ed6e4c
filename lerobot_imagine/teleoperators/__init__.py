"""LeRobot teleoperator types of the project: ``piper_expert`` and ``piper_keyboard``."""

from .config_piper_expert import PiperExpertConfig
from .config_piper_keyboard import PiperKeyboardConfig
from .piper_expert import PiperExpert
from .piper_keyboard import PiperKeyboard

__all__ = ["PiperExpert", "PiperExpertConfig", "PiperKeyboard", "PiperKeyboardConfig"]
