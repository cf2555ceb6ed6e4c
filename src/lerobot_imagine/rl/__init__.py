"""The online side of Imagine-RL: query-level rewards and episode collection with a
frozen base steered by a noise source (the base alone, or the noise actor)."""

from .collect import CollectedEpisode, collect_episode, env_observation_to_batch
from .rewards import QueryRewards

__all__ = ["CollectedEpisode", "QueryRewards", "collect_episode", "env_observation_to_batch"]
