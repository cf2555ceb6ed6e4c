"""Imagine-RL (LeRobot policy type ``imagine_rl``): noise-space SAC over a frozen base
policy with a world-model-augmented action critic."""

from .configuration_imagine_rl import ImagineRLConfig
from .modeling_imagine_rl import ImagineRLPolicy
from .processor_imagine_rl import make_imagine_rl_pre_post_processors

__all__ = ["ImagineRLConfig", "ImagineRLPolicy", "make_imagine_rl_pre_post_processors"]
