"""``lerobot-imagine serve``: LeRobot's async-inference policy server, serving the project's
policy types too, and fit to be reached over a network
(:class:`~lerobot_imagine.serving.ImaginePolicyServer`; what it changes in LeRobot's server is
documented in :mod:`lerobot_imagine.serving.server`).  The flags are LeRobot's
``PolicyServerConfig``'s, the checkpoints served (``--policy_path``, ``--policy_paths``),
``--seed``, and the server's protections (``--tls_cert``, ``--tls_key``, ``--tls_client_ca``,
``--token_file``, ``--allow_insecure_remote``, ``--accept_pickle``, the ``--max_*`` limits,
``--session_timeout``).  A flag it refuses, a checkpoint that is not there, or an address other
machines can reach without TLS and client checks ends it with the reason and exit code 2.
SIGINT, SIGTERM and SIGHUP stop it (one it was started ignoring, as under ``nohup``, stays ignored).

    lerobot-imagine serve --host=127.0.0.1 --port=8080 --fps=30 --policy_path=outputs/imagine_rl/train
"""

import logging
import signal
import sys
import threading
from dataclasses import asdict
from pprint import pformat

from lerobot_imagine.config_parsing import parse_or_exit
from lerobot_imagine.serving import ServeConfig, start_server
from lerobot_imagine.signals import not_ignored


def serve(cfg: ServeConfig) -> None:
    logging.info(pformat(asdict(cfg)))
    try:
        server, policy_server = start_server(cfg)
    except ValueError as error:
        print(f"{sys.argv[0]}: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    except OSError as error:
        print(f"{sys.argv[0]}: {error}", file=sys.stderr)
        raise SystemExit(1) from None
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
    serve(parse_or_exit(ServeConfig))
