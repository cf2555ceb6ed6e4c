"""Serving a checkpoint over LeRobot's async-inference protocol (``lerobot-imagine serve``):
:mod:`.server` is the policy server."""

from .server import ImaginePolicyServer, ServeConfig, policy_observation, start_server

__all__ = ["ImaginePolicyServer", "ServeConfig", "policy_observation", "start_server"]
