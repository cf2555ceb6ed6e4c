"""The dual-arm PIPER MuJoCo simulator (importable as ``lerobot_imagine.envs``).

Importing this package makes headless rendering work by default (``MUJOCO_GL=egl``
unless the user set it), sends MuJoCo's warnings to the Python logger
``lerobot_imagine.envs.mujoco`` (MuJoCo would otherwise append them to a
``MUJOCO_LOG.TXT`` in whatever folder a command runs from; a handler the user installed
with ``mujoco.set_mju_user_warning`` is kept), and registers the gym ids
``piper/<Task>-v0`` and LeRobot's env type ``piper``.
"""

from __future__ import annotations

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402

MUJOCO_LOGGER = logging.getLogger(__name__ + ".mujoco")

if mujoco.get_mju_user_warning() is None:
    mujoco.set_mju_user_warning(lambda message: MUJOCO_LOGGER.warning("MuJoCo: %s", message.strip()))

from .configuration_piper import PiperEnvConfig  # noqa: E402
from .operators import DEFAULT_OPERATOR, OPERATORS, OperatorProfile, check_operator  # noqa: E402
from .piper_env import CAMERAS, JOINT_NAMES, TORQUE_NAMES, PiperEnv  # noqa: E402
from .tasks import TASKS, make_task  # noqa: E402

GYM_NAMESPACE = "piper"

for _name, _task in TASKS.items():
    _id = f"{GYM_NAMESPACE}/{_name}-v0"
    if _id not in gym.registry:
        gym.register(
            id=_id,
            entry_point="lerobot_imagine.envs.piper_env:PiperEnv",
            kwargs={"task": _name},
            max_episode_steps=_task.max_episode_steps,
        )

__all__ = ["CAMERAS", "DEFAULT_OPERATOR", "GYM_NAMESPACE", "JOINT_NAMES", "OPERATORS", "TASKS", "TORQUE_NAMES",
           "OperatorProfile", "PiperEnv", "PiperEnvConfig", "check_operator", "make_task"]
