"""lerobot-imagine: Imagine-RL for LeRobot.

Importing the package registers everything the project adds to LeRobot: the PIPER
simulator (gym ids ``piper/<Task>-v0``, env type ``piper``), the simulated robot
(``piper_sim``), its teleoperators (``piper_expert``, ``piper_keyboard``) and, as they
land, the policy types.  ``envs/`` and ``policies/`` at the top of the repository are installed as
``lerobot_imagine.envs`` and ``lerobot_imagine.policies``.
"""

from . import envs, policies, robots, teleoperators  # noqa: F401

__version__ = "0.1.0"
