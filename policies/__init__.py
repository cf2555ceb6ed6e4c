"""LeRobot policy types of the project (importable as ``lerobot_imagine.policies``)."""

from . import vtlwm  # noqa: F401
from . import flow_base  # noqa: F401
from . import imagine_rl  # noqa: F401
