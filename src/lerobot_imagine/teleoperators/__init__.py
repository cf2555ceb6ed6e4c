"""LeRobot teleoperator types of the project: ``piper_expert``, ``piper_keyboard`` and
``piper_leader`` (two real PIPER leader arms, with the operator's success / failure keys)."""

from .config_piper_expert import PiperExpertConfig
from .config_piper_keyboard import PiperKeyboardConfig
from .config_piper_leader import PiperLeaderConfig
from .human_outcome import HumanOutcome
from .piper_expert import PiperExpert
from .piper_keyboard import PiperKeyboard
from .piper_leader import PiperLeader

__all__ = ["HumanOutcome", "PiperExpert", "PiperExpertConfig", "PiperKeyboard", "PiperKeyboardConfig", "PiperLeader",
           "PiperLeaderConfig"]
