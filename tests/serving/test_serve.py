"""``lerobot-imagine serve`` on loopback: LeRobot's own gRPC service and robot client, a real
piper_sim, a tiny Imagine-RL checkpoint over a tiny flow_base.

The served chunks are compared with the chunks of the same checkpoint run the way
``lerobot-eval`` runs it (``preprocess_observation`` on the simulator's observation, the
checkpoint's processors, ``select_action``), for the same observations and seed."""

import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest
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
from support.console import as_from_a_terminal

from lerobot_imagine.envs import JOINT_NAMES, PiperEnv, make_task
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.processor_imagine_rl import make_imagine_rl_pre_post_processors
from lerobot_imagine.robots import PiperSim, PiperSimConfig

BIN = Path(sys.executable).parent
SIZE, TASK, EPISODE_SEED, SEED, ACTIONS_PER_CHUNK = 32, "PressButton", 5, 1000, 10
ROBOT_FLAGS = ["--robot.type=piper_sim", f"--robot.task={TASK}", f"--robot.image_height={SIZE}",
               f"--robot.image_width={SIZE}", f"--robot.seed={EPISODE_SEED}"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """A sampling Imagine-RL checkpoint (DSRL) over a flow_base with real normalization
    statistics, and a flow_base of a 7-joint robot."""
    root = tmp_path_factory.mktemp("checkpoints")
    base = tiny_parts.save_tiny_flow_base(root / "base", size=SIZE)
    torch.manual_seed(2)
    config = tiny_parts.features(ImagineRLConfig(
        device="cpu", push_to_hub=False, use_world_model=False, base_policy_path=str(base), image_size=SIZE,
        feature_dim=32, num_critics=2, attention_width=32, attention_heads=1, attention_head_dim=32, head_hidden=32,
        noise_bound=1.0), SIZE)
    policy = ImagineRLPolicy(config)
    policy.save_pretrained(root / "imagine_rl")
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


class Served:
    """``lerobot-imagine serve`` as a subprocess, its output in a file."""

    def __init__(self, folder: Path, port: int):
        folder.mkdir(parents=True, exist_ok=True)
        self.log = folder / "server.log"
        self.port = port
        self.process = subprocess.Popen(
            [str(BIN / "lerobot-imagine"), "serve", "--host=127.0.0.1", f"--port={port}", "--fps=30",
             "--inference_latency=0", "--obs_queue_timeout=0.5", f"--seed={SEED}"],
            cwd=folder, stdout=self.log.open("w"), stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
        with grpc.insecure_channel(self.address) as channel:
            ready = grpc.channel_ready_future(channel)
            wait_for(lambda: ready.done() or self.process.poll() is not None, "the server to listen")
        assert self.process.poll() is None, self.output()[-3000:]

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def output(self) -> str:
        return self.log.read_text()

    def stop(self) -> int:
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(timeout=30)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    served = Served(tmp_path_factory.mktemp("server"), free_port())
    yield served
    if served.process.poll() is None:
        assert served.stop() == 0, served.output()[-3000:]
    assert "Server terminated" in served.output()


def robot_features(robot) -> dict:
    """What LeRobot's robot client tells the server about the robot."""
    return hw_to_dataset_features(robot.observation_features, OBS_STR, use_video=False)


class StubClient:
    """The calls LeRobot's robot client makes, one by one, on a real channel."""

    def __init__(self, address: str):
        self.channel = grpc.insecure_channel(address)
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)

    def start(self, policy_type: str, checkpoint, features: dict) -> None:
        self.stub.Ready(services_pb2.Empty())
        self.instruct(policy_type, checkpoint, features)

    def instruct(self, policy_type: str, checkpoint, features: dict) -> None:
        specs = RemotePolicyConfig(policy_type, str(checkpoint), features, ACTIONS_PER_CHUNK, "cpu")
        self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(specs)))

    def send(self, observation, timestep: int = 0) -> None:
        timed = TimedObservation(timestamp=time.time(), timestep=timestep, observation=observation, must_go=True)
        self.stub.SendObservations(send_bytes_in_chunks(pickle.dumps(timed), services_pb2.Observation))

    def chunk(self, observation, timestep: int = 0) -> torch.Tensor:
        self.send(observation, timestep)
        actions = pickle.loads(self.stub.GetActions(services_pb2.Empty()).data)
        return torch.stack([a.get_action() for a in actions])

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


def served_episode(client: StubClient, checkpoint, queries: int) -> tuple[list[torch.Tensor], list[dict]]:
    """Drive a piper_sim episode through the server for ``queries`` chunks; the simulator's
    own observations of the same episode (a PiperEnv stepped alongside) for the local run."""
    robot = PiperSim(PiperSimConfig(task=TASK, image_height=SIZE, image_width=SIZE, seed=EPISODE_SEED))
    robot.connect()
    env = PiperEnv(TASK, cameras=list(tiny_parts.CAMERAS), observation_height=SIZE, observation_width=SIZE)
    env_observation, _ = env.reset(seed=EPISODE_SEED)
    try:
        client.start("imagine_rl", checkpoint, robot_features(robot))
        chunks, env_observations = [], []
        for query in range(queries):
            env_observations.append(env_observation)
            chunk = client.chunk({**robot.get_observation(), "task": robot.task_description}, query * ACTIONS_PER_CHUNK)
            chunks.append(chunk)
            for action in chunk:
                robot.send_action({f"{joint}.pos": float(v) for joint, v in zip(JOINT_NAMES, action, strict=True)})
                env_observation, *_ = env.step(action.numpy().astype("float64"))
        return chunks, env_observations
    finally:
        robot.disconnect()
        env.close()


def assert_serves_like_lerobot_eval(server, checkpoints, queries: int = 3) -> None:
    client = StubClient(server.address)
    try:
        served, observations = served_episode(client, checkpoints["imagine_rl"], queries)
    finally:
        client.close()
    task = make_task(TASK).description
    local = local_chunks(checkpoints["imagine_rl"], observations, task)
    assert [c.shape for c in served] == [(ACTIONS_PER_CHUNK, 14)] * queries
    for query, (got, expected) in enumerate(zip(served, local, strict=True)):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-6, msg=f"chunk {query}")
    assert not torch.allclose(served[0], served[1])  # the episode moves on and the actor samples


def test_served_imagine_rl_acts_exactly_as_under_lerobot_eval(server, checkpoints):
    assert_serves_like_lerobot_eval(server, checkpoints)


def test_bad_input_gets_a_clear_error_and_the_server_keeps_serving(server, checkpoints, tmp_path):
    robot = PiperSim(PiperSimConfig(task=TASK, image_height=SIZE, image_width=SIZE))
    robot.connect()
    features, observation = robot_features(robot), robot.get_observation()
    robot.disconnect()
    client = StubClient(server.address)
    try:
        with pytest.raises(grpc.RpcError) as refused:
            client.instruct("no_such_policy", checkpoints["imagine_rl"], features)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "'no_such_policy' is not served" in refused.value.details() and "imagine_rl" in refused.value.details()

        with pytest.raises(grpc.RpcError) as refused:
            client.instruct("imagine_rl", tmp_path / "missing", features)
        assert refused.value.code() == grpc.StatusCode.NOT_FOUND

        with pytest.raises(grpc.RpcError) as refused:
            client.instruct("flow_base", checkpoints["seven_joints"], features)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "reads observation.state of shape (7,)" in refused.value.details()
        assert "sends (14,)" in refused.value.details()

        client.start("imagine_rl", checkpoints["imagine_rl"], features)
        malformed = {
            "a joint missing": ({k: v for k, v in observation.items() if k != "left_joint1.pos"}, "left_joint1.pos"),
            "a NaN effort": ({**observation, "right_joint2.effort": float("nan")}, "NaN"),
            "a camera of another size": ({**observation, "top": observation["top"][:16]}, "'top'"),
            "not an observation": (None, "TimedObservation"),
        }
        for what, (bad, named) in malformed.items():
            with pytest.raises(grpc.RpcError) as refused:
                if bad is None:
                    client.stub.SendObservations(send_bytes_in_chunks(pickle.dumps([1, 2]), services_pb2.Observation))
                else:
                    client.send(bad)
            assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT, what
            assert named in refused.value.details(), (what, refused.value.details())

        # An upload cut off before its last chunk (a client gone mid-send) queues nothing.
        data = pickle.dumps(TimedObservation(time.time(), 0, observation, True))
        first_half = services_pb2.Observation(transfer_state=services_pb2.TransferState.TRANSFER_BEGIN,
                                              data=data[: len(data) // 2])
        with pytest.raises(grpc.RpcError) as refused:
            client.stub.SendObservations(iter([first_half]))
        assert "ended before its last chunk" in refused.value.details()
        assert len(client.stub.GetActions(services_pb2.Empty()).data) == 0  # nothing was queued
    finally:
        client.close()
    assert server.process.poll() is None
    assert_serves_like_lerobot_eval(server, checkpoints, queries=2)


def robot_client(server_address: str, checkpoint, folder: Path) -> tuple[subprocess.Popen, Path]:
    """LeRobot's stock robot client, on piper_sim, as a subprocess."""
    folder.mkdir(parents=True, exist_ok=True)
    log = folder / "client.log"
    process = subprocess.Popen(
        [sys.executable, "-m", "lerobot.async_inference.robot_client", *ROBOT_FLAGS, f"--server_address={server_address}",
         "--policy_type=imagine_rl", f"--pretrained_name_or_path={checkpoint}",
         f"--actions_per_chunk={ACTIONS_PER_CHUNK}", "--policy_device=cpu", "--fps=30"],
        cwd=folder, stdout=log.open("w"), stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=as_from_a_terminal())  # the test stops it with Ctrl-C's SIGINT
    return process, log


def wait_for(condition, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"Timed out waiting for {what}.")
        time.sleep(0.2)


def served_timesteps(output: str) -> list[int]:
    return [int(line.split("observation #")[1].split()[0]) for line in output.splitlines()
            if "Running inference for observation #" in line]


def test_stock_robot_client_drives_an_episode_and_a_client_killed_mid_episode_leaves_the_server_clean(
        server, checkpoints, tmp_path):
    steps = make_task(TASK).max_episode_steps
    already = len(served_timesteps(server.output()))
    process, log = robot_client(server.address, checkpoints["imagine_rl"], tmp_path / "client")
    try:
        wait_for(lambda: any(t >= steps + 3 * ACTIONS_PER_CHUNK for t in served_timesteps(server.output())[already:])
                 or process.poll() is not None, "one piper_sim episode through the server, and the next begun")
        assert process.poll() is None, log.read_text()[-3000:]
    finally:
        process.kill()  # mid-episode, mid-stream
        process.wait(timeout=30)
    assert "Error" not in log.read_text(), log.read_text()[-3000:]
    # The next session is served exactly as a fresh one.
    assert_serves_like_lerobot_eval(server, checkpoints, queries=2)


def test_a_server_restarted_under_a_connected_client_says_so_and_stops_cleanly(checkpoints, tmp_path):
    port = free_port()
    first = Served(tmp_path / "first", port)
    process, log = robot_client(first.address, checkpoints["imagine_rl"], tmp_path / "client")
    second = None
    try:
        wait_for(lambda: len(served_timesteps(first.output())) >= 2, "the client's first chunks")
        assert first.stop() == 0
        assert "SIGTERM: stopping the server" in first.output() and "Server terminated" in first.output()
        second = Served(tmp_path / "second", port)
        wait_for(lambda: "No policy is loaded" in log.read_text(), "the client to hear that no policy is loaded")
        assert served_timesteps(second.output()) == []  # nothing was served without instructions
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
        if second is not None:
            assert second.stop() == 0
    assert "Client stopped" in log.read_text()
