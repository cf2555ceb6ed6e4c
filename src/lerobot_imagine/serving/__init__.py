"""Serving a checkpoint over LeRobot's async-inference protocol (``lerobot-imagine serve``), safe
to reach over a network: :mod:`.server` is the policy server, :mod:`.client` a robot client for
it, :mod:`.wire` the messages in both wire formats, :mod:`.guarded_pickle` the restricted
unpickler, :mod:`.security` TLS and tokens, :mod:`.checkpoints` the allow-list, :mod:`.limits`
the bounds on what a client may send.

The server's names are imported on first use: importing LeRobot's policy server makes its logger
write a ``logs/`` folder into the working directory, which a robot client or a reader of the wire
format has no use for.
"""

import importlib

__all__ = ["ImaginePolicyServer", "ServeConfig", "policy_observation", "start_server"]


def __getattr__(name: str):
    if name in __all__:
        return getattr(importlib.import_module("lerobot_imagine.serving.server"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
