"""What the serving tests share: tiny checkpoints, ``lerobot-imagine serve`` as a subprocess on
loopback, a client making LeRobot's robot-client calls one by one on a real channel, and the
chunks the same checkpoint gives under ``lerobot-eval`` for the same observations."""

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import psutil
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.utils import preprocess_observation
from lerobot.policies import make_pre_post_processors
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks
from lerobot.utils.constants import OBS_STR
from lerobot.utils.feature_utils import hw_to_dataset_features
from lerobot.utils.random_utils import set_seed
from support import tiny_parts
from support.console import BIN, ENV, as_from_a_terminal

from lerobot_imagine.envs import JOINT_NAMES, PiperEnv, make_task
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.processor_imagine_rl import make_imagine_rl_pre_post_processors
from lerobot_imagine.robots import PiperSim, PiperSimConfig
from lerobot_imagine.serving.security import BearerToken
from lerobot_imagine.serving.wire import WireFormat, read_actions, write_observation, write_policy_setup

SIZE, TASK, EPISODE_SEED, SEED, ACTIONS_PER_CHUNK = 32, "PressButton", 5, 1000, 10
ROBOT_FLAGS = ["--robot.type=piper_sim", f"--robot.task={TASK}", f"--robot.image_height={SIZE}",
               f"--robot.image_width={SIZE}", f"--robot.seed={EPISODE_SEED}"]
#: A session of the test servers ends this soon after its client's last call.
SESSION_TIMEOUT = 1.0
#: How much the server's resident memory may grow over a fuzz or load run (its uploads are capped
#: at --max_observation_bytes, 32 MiB by default).
MEMORY_BOUND = 256 * 2**20
#: gRPC channel options for a connection of the channel's own.
OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]
#: The statuses a refused request may get; never UNKNOWN or INTERNAL.
REFUSALS = {grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.PERMISSION_DENIED,
            grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.UNAUTHENTICATED}


def save_checkpoints(root: Path) -> dict[str, Path]:
    """A sampling Imagine-RL checkpoint (DSRL) over a flow_base with real normalization
    statistics, and a flow_base of a 7-joint robot."""
    base = tiny_parts.save_tiny_flow_base(root / "base", size=SIZE)
    torch.manual_seed(2)
    config = tiny_parts.features(ImagineRLConfig(
        device="cpu", push_to_hub=False, use_world_model=False, base_policy_path=str(base), image_size=SIZE,
        feature_dim=32, num_critics=2, attention_width=32, attention_heads=1, attention_head_dim=32, head_hidden=32,
        noise_bound=1.0), SIZE)
    ImagineRLPolicy(config).save_pretrained(root / "imagine_rl")
    for processor in make_imagine_rl_pre_post_processors(config):
        processor.save_pretrained(root / "imagine_rl")

    other = FlowBaseConfig(device="cpu", push_to_hub=False, image_size=SIZE)
    tiny_parts.features(other, SIZE)
    other.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (7,))
    other.output_features["action"] = PolicyFeature(FeatureType.ACTION, (7,))
    FlowBasePolicy(other).save_pretrained(root / "seven_joints")
    for processor in make_pre_post_processors(other):
        processor.save_pretrained(root / "seven_joints")
    return {"imagine_rl": root / "imagine_rl", "seven_joints": root / "seven_joints"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(condition, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"Timed out waiting for {what}.")
        time.sleep(0.2)


class Served:
    """``lerobot-imagine serve --policy_path=<checkpoint> <flags>`` as a subprocess on loopback,
    its output in a file; with ``wait``, once a gRPC channel (``credentials`` for TLS) connects
    (else call :meth:`wait_ready`: servers started together import their modules together)."""

    def __init__(self, folder: Path, checkpoint: Path, *flags: str, port: int | None = None,
                 credentials: grpc.ChannelCredentials | None = None, wait: bool = True):
        folder.mkdir(parents=True, exist_ok=True)
        self.log, self.port, self.credentials = folder / "server.log", port or free_port(), credentials
        self.process = subprocess.Popen(
            [str(BIN / "lerobot-imagine"), "serve", "--host=127.0.0.1", f"--port={self.port}", "--fps=30",
             "--inference_latency=0", "--obs_queue_timeout=2", f"--seed={SEED}", f"--policy_path={checkpoint}",
             f"--session_timeout={SESSION_TIMEOUT}", *flags],
            cwd=folder, stdout=self.log.open("w"), stderr=subprocess.STDOUT, env={**ENV, "OMP_NUM_THREADS": "1"})
        if wait:
            self.wait_ready()

    def wait_ready(self) -> None:
        with self.channel() as channel:
            ready = grpc.channel_ready_future(channel)
            wait_for(lambda: ready.done() or self.process.poll() is not None, "the server to listen")
        assert self.process.poll() is None, self.output()[-3000:]

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def channel(self, credentials: grpc.ChannelCredentials | None = None) -> grpc.Channel:
        """A channel of its own connection (gRPC shares one between the channels of a process
        otherwise, and the server tells clients apart by their connection)."""
        credentials = credentials or self.credentials
        if credentials is None:
            return grpc.insecure_channel(self.address, OWN_CONNECTION)
        return grpc.secure_channel(self.address, credentials, OWN_CONNECTION)

    def output(self) -> str:
        return self.log.read_text()

    def memory(self) -> int:
        """The server's resident memory, in bytes."""
        return psutil.Process(self.process.pid).memory_info().rss

    def children(self) -> list[psutil.Process]:
        return psutil.Process(self.process.pid).children(recursive=True)

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(timeout=30)

    def close(self) -> None:
        """Stop it, checking it stops cleanly."""
        if self.process.poll() is None:
            assert self.stop() == 0, self.output()[-3000:]
        assert "Server terminated" in self.output(), self.output()[-3000:]


def robot_features(robot) -> dict:
    """What LeRobot's robot client tells the server about the robot."""
    return hw_to_dataset_features(robot.observation_features, OBS_STR, use_video=False)


def sim_observation() -> tuple[dict, dict]:
    """A piper_sim's features (as the robot client sends them) and one raw observation."""
    robot = PiperSim(PiperSimConfig(task=TASK, image_height=SIZE, image_width=SIZE))
    robot.connect()
    try:
        return robot_features(robot), robot.get_observation()
    finally:
        robot.disconnect()


class StubClient:
    """The calls LeRobot's robot client makes, one by one, on a real channel, in ``wire_format``;
    ``channel`` from :meth:`Served.channel` (TLS) and ``token`` added to every call if given."""

    def __init__(self, server: Served, wire_format: WireFormat = WireFormat.PICKLE, token: str | None = None,
                 channel: grpc.Channel | None = None):
        self.channel = channel or server.channel()
        if token is not None:
            self.channel = grpc.intercept_channel(self.channel, BearerToken(token))
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        self.wire_format = wire_format

    def ready(self, wait: float = 5 * SESSION_TIMEOUT) -> None:
        """``Ready``, retried for ``wait`` seconds while another client's session lasts."""
        deadline = time.monotonic() + wait
        while True:
            try:
                self.stub.Ready(services_pb2.Empty())
                return
            except grpc.RpcError as error:
                if error.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def start(self, policy_type: str, checkpoint, features: dict, wait: float = 5 * SESSION_TIMEOUT) -> None:
        """A session (:meth:`ready`) and the policy instructions."""
        self.ready(wait)
        self.instruct(policy_type, checkpoint, features)

    def instruct(self, policy_type: str, checkpoint, features: dict, device: str = "cpu") -> None:
        specs = RemotePolicyConfig(policy_type, str(checkpoint), features, ACTIONS_PER_CHUNK, device)
        self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=write_policy_setup(specs, self.wire_format)))

    def send_bytes(self, data: bytes) -> None:
        self.stub.SendObservations(send_bytes_in_chunks(data, services_pb2.Observation))

    def send(self, observation, timestep: int = 0) -> None:
        timed = TimedObservation(timestamp=time.time(), timestep=timestep, observation=observation, must_go=True)
        self.send_bytes(write_observation(timed, self.wire_format))

    def actions(self) -> torch.Tensor:
        """The next chunk, read as our robot client reads it (guarded, checked)."""
        reply = self.stub.GetActions(services_pb2.Empty())
        assert reply.data, "no chunk: the server's observation queue was empty"
        return torch.stack([a.get_action() for a in read_actions(reply.data)])

    def chunk(self, observation, timestep: int = 0) -> torch.Tensor:
        self.send(observation, timestep)
        return self.actions()

    def close(self) -> None:
        self.channel.close()


def local_chunks(checkpoint, observations: list[dict], task: str) -> list[torch.Tensor]:
    """The chunks of ``checkpoint`` as ``lerobot-eval`` computes them, seeded once loaded."""
    policy = ImagineRLPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    set_seed(SEED)
    policy.reset()
    chunks = []
    for observation in observations:
        batch = pre({**preprocess_observation(observation), "task": [task]})
        chunks.append(torch.cat([post(policy.select_action(batch)) for _ in range(ACTIONS_PER_CHUNK)]))
    return chunks


class Episode:
    """A piper_sim episode, and a PiperEnv stepped alongside for the simulator's own observations."""

    def __init__(self):
        self.robot = PiperSim(PiperSimConfig(task=TASK, image_height=SIZE, image_width=SIZE, seed=EPISODE_SEED))
        self.robot.connect()
        self.env = PiperEnv(TASK, cameras=list(tiny_parts.CAMERAS), observation_height=SIZE, observation_width=SIZE)
        self.env_observation, _ = self.env.reset(seed=EPISODE_SEED)
        self.features = robot_features(self.robot)

    def observation(self) -> dict:
        return {**self.robot.get_observation(), "task": self.robot.task_description}

    def step(self, chunk: torch.Tensor) -> None:
        for action in chunk:
            self.robot.send_action({f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, action, strict=True)})
            self.env_observation, *_ = self.env.step(action.numpy().astype("float64"))

    def close(self) -> None:
        self.robot.disconnect()
        self.env.close()


def served_episode(client: StubClient, checkpoint, queries: int,
                   wait: float = 5 * SESSION_TIMEOUT) -> tuple[list[torch.Tensor], list[dict]]:
    """Drive a piper_sim episode through the server for ``queries`` chunks (``wait``: as
    :meth:`StubClient.start`); the simulator's own observations of the same episode for the local run."""
    episode = Episode()
    try:
        client.start("imagine_rl", checkpoint, episode.features, wait=wait)
        chunks, env_observations = [], []
        for query in range(queries):
            env_observations.append(episode.env_observation)
            chunk = client.chunk(episode.observation(), query * ACTIONS_PER_CHUNK)
            chunks.append(chunk)
            episode.step(chunk)
        return chunks, env_observations
    finally:
        episode.close()


def assert_chunks_equal(served: list[torch.Tensor], local: list[torch.Tensor]) -> None:
    assert [c.shape for c in served] == [(ACTIONS_PER_CHUNK, 14)] * len(local)
    for query, (got, expected) in enumerate(zip(served, local, strict=True)):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-6, msg=f"chunk {query}")
    assert not torch.allclose(served[0], served[1])  # the episode moves on and the actor samples


def assert_serves_like_lerobot_eval(server: Served, checkpoint, queries: int = 3, wait: float = 5 * SESSION_TIMEOUT,
                                    **client) -> None:
    """A new session's chunks equal ``lerobot-eval`` 's (``client``: :class:`StubClient` 's options)."""
    stub = StubClient(server, **client)
    try:
        served, observations = served_episode(stub, checkpoint, queries, wait)
    finally:
        stub.close()
    assert_chunks_equal(served, local_chunks(checkpoint, observations, make_task(TASK).description))


def robot_client(command: list[str], server_address: str, checkpoint, folder: Path,
                 *flags: str) -> tuple[subprocess.Popen, Path]:
    """A robot client (``command``: LeRobot's stock one, or ``lerobot-imagine robot-client``) on
    piper_sim, as a subprocess."""
    folder.mkdir(parents=True, exist_ok=True)
    log = folder / "client.log"
    process = subprocess.Popen(
        [*command, *ROBOT_FLAGS, f"--server_address={server_address}", "--policy_type=imagine_rl",
         f"--pretrained_name_or_path={checkpoint}", f"--actions_per_chunk={ACTIONS_PER_CHUNK}",
         "--policy_device=cpu", "--fps=30", *flags],
        cwd=folder, stdout=log.open("w"), stderr=subprocess.STDOUT, env={**ENV, "OMP_NUM_THREADS": "1"},
        preexec_fn=as_from_a_terminal())  # the tests stop it with Ctrl-C's SIGINT
    return process, log


#: LeRobot's stock robot client, and ours.
STOCK_CLIENT = [sys.executable, "-m", "lerobot.async_inference.robot_client"]
OUR_CLIENT = [str(BIN / "lerobot-imagine"), "robot-client"]


def served_timesteps(output: str) -> list[int]:
    return [int(line.split("observation #")[1].split()[0]) for line in output.splitlines()
            if "Running inference for observation #" in line]


def drives_an_episode(server: Served, process: subprocess.Popen, log: Path) -> None:
    """Wait until the client got one piper_sim episode served and the next begun."""
    steps = make_task(TASK).max_episode_steps
    already = len(served_timesteps(server.output()))
    wait_for(lambda: any(t >= steps + 3 * ACTIONS_PER_CHUNK for t in served_timesteps(server.output())[already:])
             or process.poll() is not None, "one piper_sim episode through the server, and the next begun")
    assert process.poll() is None, log.read_text()[-3000:]


def stop_client(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=30)
