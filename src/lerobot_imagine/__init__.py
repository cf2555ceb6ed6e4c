"""lerobot-imagine: Imagine-RL for LeRobot.

Importing the package registers everything the project adds to LeRobot: the PIPER
simulator (gym ids ``piper/<Task>-v0``, env type ``piper``), the robots (``piper_sim``,
``piper``, the camera type ``piper_emulated``), the teleoperators (``piper_expert``,
``piper_keyboard``, ``piper_leader``), the real robot as env type ``piper_real``, and the
policy types (``vtlwm``, ``flow_base``, ``imagine_rl``).  LeRobot's plugin discovery
imports it through :mod:`lerobot_policy_imagine`.
"""

from . import envs, piper_real_env, robots, teleoperators  # noqa: F401
from .policies import flow_base, imagine_rl, vtlwm  # noqa: F401

__version__ = "0.1.0"
