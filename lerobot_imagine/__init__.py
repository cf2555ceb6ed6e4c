"""lerobot-imagine: Imagine-RL for LeRobot.

Importing the package registers everything the project adds to LeRobot: the PIPER
simulator (gym ids ``piper/<Task>-v0``, env type ``piper``) and, as they land, the
policy types.  ``envs/`` and ``policies/`` at the top of the repository are installed as
``lerobot_imagine.envs`` and ``lerobot_imagine.policies``.
"""

from . import envs, policies  # noqa: F401

__version__ = "0.1.0"
