"""LeRobot policy types of the project (importable as ``lerobot_imagine.policies``)."""
