"""A robot client for the policy server that runs no code from the network
(``lerobot-imagine robot-client``, :mod:`lerobot_imagine.commands.robot_client`).

:class:`ImagineRobotClient` is LeRobot's ``RobotClient`` (the same control loop, action queue,
aggregation and flags) with:

- its policy instructions and observations written in the safe format
  (:mod:`~lerobot_imagine.serving.wire`), or as LeRobot's pickles with ``--wire_format=pickle``
  for a stock LeRobot policy server;
- every action chunk read through :func:`~lerobot_imagine.serving.wire.read_actions`: the safe
  format, or a pickle through the guarded unpickler (``TimedAction`` and torch's tensor
  rebuilders only); a chunk that is refused, or whose actions do not have one value per motor
  of the robot, is logged and never executed;
- TLS (``--tls_ca``, and ``--tls_cert`` / ``--tls_key`` for a server that checks client
  certificates) and the server's token (``--token_file``) on every call;
- the rule of :func:`~lerobot_imagine.serving.security.check_exposure`: no plaintext connection
  to a server off the loopback unless ``--allow_insecure_remote=true``.
"""

import logging
import time
from dataclasses import dataclass, field

import grpc
from lerobot.async_inference.configs import RobotClientConfig
from lerobot.async_inference.robot_client import RobotClient
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import grpc_channel_options, send_bytes_in_chunks

from lerobot_imagine.serving.security import BearerToken, channel_credentials, check_exposure, read_token
from lerobot_imagine.serving.wire import WireError, WireFormat, read_actions, write_observation, write_policy_setup


@dataclass
class ImagineRobotClientConfig(RobotClientConfig):
    """LeRobot's robot-client flags, the wire format, and how the server is reached."""

    wire_format: str = field(default=WireFormat.SAFE.value, metadata={
        "help": "safe (JSON + safetensors, lerobot-imagine serve) or pickle (a stock LeRobot policy server)"})
    tls_ca: str | None = field(default=None, metadata={
        "help": "connect with TLS, trusting the server certificate this CA (PEM) signed"})
    tls_cert: str | None = field(default=None, metadata={"help": "this client's certificate (PEM), for mutual TLS"})
    tls_key: str | None = field(default=None, metadata={"help": "this client's private key (PEM), for mutual TLS"})
    token_file: str | None = field(default=None, metadata={
        "help": "send the token in this file (readable by its owner only) on every call"})
    allow_insecure_remote: bool = field(default=False, metadata={
        "help": "connect without TLS to a server off the loopback (warns)"})

    def __post_init__(self):
        super().__post_init__()
        if self.wire_format not in {f.value for f in WireFormat}:
            raise ValueError(f"--wire_format must be one of {[f.value for f in WireFormat]}, got {self.wire_format!r}.")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("--tls_cert and --tls_key go together.")
        if self.tls_cert is not None and self.tls_ca is None:
            raise ValueError("--tls_cert and --tls_key need --tls_ca (the CA of the server's certificate).")


def secure_channel(config: ImagineRobotClientConfig) -> grpc.Channel:
    """The channel to the server: TLS if ``--tls_ca``, the token on every call if ``--token_file``;
    a plaintext one off the loopback only with ``--allow_insecure_remote``."""
    warning = check_exposure(config.server_address, tls=config.tls_ca is not None, client_checked=True,
                             allow_insecure=config.allow_insecure_remote, role="client")
    if warning is not None:
        logging.getLogger(__name__).warning(warning)
    options = grpc_channel_options(initial_backoff=f"{config.environment_dt:.4f}s")
    if config.tls_ca is not None:
        credentials = channel_credentials(config.tls_ca, config.tls_cert, config.tls_key)
        channel = grpc.secure_channel(config.server_address, credentials, options)
    else:
        channel = grpc.insecure_channel(config.server_address, options)
    if config.token_file is not None:
        channel = grpc.intercept_channel(channel, BearerToken(read_token(config.token_file)))
    return channel


class ImagineRobotClient(RobotClient):
    """LeRobot's ``RobotClient`` over :func:`secure_channel`, reading actions guarded (see the
    module docstring)."""

    def __init__(self, config: ImagineRobotClientConfig):
        channel = secure_channel(config)  # refuses an exposed address before the robot connects
        super().__init__(config)
        self.channel.close()  # LeRobot's plaintext channel, never used (gRPC connects lazily)
        self.channel, self.stub = channel, services_pb2_grpc.AsyncInferenceStub(channel)
        self.wire_format = WireFormat(config.wire_format)

    def start(self) -> bool:
        """The handshake and the policy instructions, in :attr:`wire_format`."""
        try:
            self.stub.Ready(services_pb2.Empty())
            self.logger.info(f"Sending policy instructions to the policy server ({self.wire_format.value} format)")
            self.stub.SendPolicyInstructions(
                services_pb2.PolicySetup(data=write_policy_setup(self.policy_config, self.wire_format)))
        except grpc.RpcError as error:
            self.logger.error(f"Failed to connect to policy server: {error.code()}: {error.details()}")
            return False
        self.shutdown_event.clear()
        return True

    def send_observation(self, obs) -> bool:
        if not self.running:
            raise RuntimeError("Client not running. Run RobotClient.start() before sending observations.")
        try:
            self.stub.SendObservations(send_bytes_in_chunks(write_observation(obs, self.wire_format),
                                                            services_pb2.Observation, silent=True))
        except grpc.RpcError as error:
            self.logger.error(f"Error sending observation #{obs.get_timestep()}: {error.code()}: {error.details()}")
            return False
        return True

    def receive_actions(self, verbose: bool = False) -> None:
        """LeRobot's action receiver, each chunk read guarded and checked against the robot."""
        self.start_barrier.wait()
        self.logger.info("Action receiving thread starting")
        motors = len(self.robot.action_features)
        while self.running:
            try:
                reply = self.stub.GetActions(services_pb2.Empty())
            except grpc.RpcError as error:
                self.logger.error(f"Error receiving actions: {error.code()}: {error.details()}")
                time.sleep(self.config.environment_dt)
                continue
            if len(reply.data) == 0:
                continue
            try:
                timed_actions = read_actions(reply.data)
                if timed_actions[0].get_action().shape[0] != motors:
                    raise WireError(f"The action chunk has {timed_actions[0].get_action().shape[0]} values per "
                                    f"action; the robot has {motors} motors.")
            except WireError as error:
                self.logger.error(f"Refused an action chunk from the server, executing none of it: {error}")
                continue
            if self.config.client_device != "cpu":
                for timed_action in timed_actions:
                    timed_action.action = timed_action.get_action().to(self.config.client_device)
            self.action_chunk_size = max(self.action_chunk_size, len(timed_actions))
            if verbose:
                self.logger.info(f"Received action chunk for step #{timed_actions[0].get_timestep()} "
                                 f"({len(timed_actions)} actions)")
            self._aggregate_action_queues(timed_actions, self.config.aggregate_fn)
            self.must_go.set()  # after receiving actions, the next empty queue sends a must-go observation
