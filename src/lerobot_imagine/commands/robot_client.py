"""``lerobot-imagine robot-client``: LeRobot's robot client, speaking to the policy server in the
safe wire format and reading its actions without unpickling anything freely
(:class:`~lerobot_imagine.serving.client.ImagineRobotClient`).  The flags are LeRobot's
``RobotClientConfig``'s, with ``--wire_format``, ``--tls_ca``, ``--tls_cert``, ``--tls_key``,
``--token_file`` and ``--allow_insecure_remote``.  Ctrl-C stops it.

    lerobot-imagine robot-client --robot.type=piper_sim --robot.task=PressButton \\
        --server_address=gpu-host:8080 --tls_ca=ca.pem --token_file=~/.config/policy_token \\
        --policy_type=imagine_rl --pretrained_name_or_path=<checkpoint the server serves> --actions_per_chunk=10
"""

import logging
import sys
import threading
from dataclasses import asdict
from pprint import pformat

from lerobot_imagine.config_parsing import parse_or_exit
from lerobot_imagine.serving.client import ImagineRobotClient, ImagineRobotClientConfig


def robot_client(cfg: ImagineRobotClientConfig) -> None:
    logging.info(pformat(asdict(cfg)))
    try:
        client = ImagineRobotClient(cfg)
    except ValueError as error:  # an exposed address, an unreadable token or certificate
        print(f"{sys.argv[0]}: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    if not client.start():
        client.stop()
        raise SystemExit(1)
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    receiver.start()
    try:
        client.control_loop(task=cfg.task)
    except KeyboardInterrupt:
        client.logger.info("Ctrl-C: stopping the client")
    finally:
        client.stop()
        receiver.join()
        client.logger.info("Client stopped")


def main() -> None:
    robot_client(parse_or_exit(ImagineRobotClientConfig))
