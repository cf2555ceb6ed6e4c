"""LeRobot policy types of the project (importable as ``lerobot_imagine.policies``)."""

from . import vtlwm  # noqa: F401
