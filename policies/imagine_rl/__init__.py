"""Imagine-RL (LeRobot policy type ``imagine_rl``): noise-space SAC over a frozen base
policy with a world-model-augmented action critic."""
