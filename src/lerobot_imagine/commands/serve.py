"""``lerobot-imagine serve``: LeRobot's async-inference policy server, serving the project's
policy types too (:class:`~lerobot_imagine.serving.ImaginePolicyServer`; what it changes in
LeRobot's server is documented in :mod:`lerobot_imagine.serving`).  The flags are LeRobot's
``PolicyServerConfig``'s and ``--seed``; SIGINT, SIGTERM and SIGHUP stop it (one it was started
ignoring, as under ``nohup``, stays ignored).  (No
``from __future__ import annotations``: ``draccus.wrap`` reads ``serve``'s annotation as a class.)

    lerobot-imagine serve --host=127.0.0.1 --port=8080 --fps=30
"""

import logging
import signal
import threading
from dataclasses import asdict
from pprint import pformat

import draccus

from lerobot_imagine.serving import ServeConfig, start_server
from lerobot_imagine.signals import not_ignored


@draccus.wrap()
def serve(cfg: ServeConfig) -> None:
    logging.info(pformat(asdict(cfg)))
    server, policy_server = start_server(cfg)
    stopping = threading.Event()

    def stop(signum, _frame):
        policy_server.logger.info(f"{signal.Signals(signum).name}: stopping the server")
        stopping.set()

    for signum in not_ignored((signal.SIGINT, signal.SIGTERM, signal.SIGHUP)):
        signal.signal(signum, stop)
    stopping.wait()
    policy_server.stop()
    server.stop(grace=1.0).wait()
    policy_server.logger.info("Server terminated")


def main() -> None:
    serve()
