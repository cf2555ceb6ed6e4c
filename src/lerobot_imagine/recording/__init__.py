"""Recording PIPER camera and torque streams as LeRobotDatasets."""

from .features import OUTCOME_FEATURES, check_observation, episode_outcomes, piper_dataset_features

__all__ = ["OUTCOME_FEATURES", "check_observation", "episode_outcomes", "piper_dataset_features"]
