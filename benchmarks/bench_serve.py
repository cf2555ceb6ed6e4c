"""Serving an Imagine-RL checkpoint with ``lerobot-imagine serve`` on loopback: the
round-trip latency per chunk, quiet and under load, and the control rate LeRobot's robot client
keeps on piper_sim.

    python benchmarks/bench_serve.py [--checkpoint PATH] [--queries 30] [--seconds 20] [--fps 30] \
        [--chunk_size_threshold 0.5] [--aggregate_fn_name weighted_average] \
        [--load_seconds 180] [--intruders 2] [--session_queries 5]

Policy: ``--checkpoint`` (an ``imagine_rl`` checkpoint for piper_sim), else random weights
at the CPU presets' sizes (``configs/imagine_rl/cpu.json`` over a ``flow_base`` of
``configs/flow_base/cpu.json``), acting with ``action_mode=sample`` (the world model is not
read when acting, so DSRL and Imagine-RL checkpoints cost the same here).  Robot: piper_sim,
PressButton, three 128 × 128 cameras.  The server and the clients share this machine's CPUs.

Rows:
- "round trip": LeRobot's client calls one by one (``SendObservations`` then
  ``GetActions``, pickled as LeRobot's client pickles them, the chunk read as
  ``lerobot-imagine robot-client`` reads it) for one real piper_sim observation, timed at the
  client; "in process": the same checkpoint's preprocessor, ``predict_action_chunk`` and
  postprocessor without gRPC.
- "under load": for ``--load_seconds``, sessions one after the other, each a fresh piper_sim
  episode of ``--session_queries`` chunks that ends politely or by dropping mid-call, while
  ``--intruders`` other clients keep connecting, trying a call (``Ready``, an observation, an
  action request, garbage, an upload dropped half-way) and disconnecting.  The round trips of the
  sessions' chunks, and whether every session's chunks equal those of the same episode served
  quietly (the server reseeds each session).
- "control rate": LeRobot's ``RobotClient`` (its control loop and action receiver, as
  ``python -m lerobot.async_inference.robot_client`` runs them) driving piper_sim for
  ``--seconds`` from its first action on: actions executed per second, and the share of
  control ticks that found the action queue empty.
"""

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import torch
from lerobot.async_inference.configs import RobotClientConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation, map_robot_keys_to_lerobot_features
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies import make_pre_post_processors
from lerobot.processor import make_default_pre_post_processors
from lerobot.transport import services_pb2, services_pb2_grpc
from lerobot.transport.utils import send_bytes_in_chunks

from lerobot_imagine.configs import find_preset
from lerobot_imagine.envs import CAMERAS
from lerobot_imagine.envs.piper_env import HOME_ARM, HOME_GRIPPER
from lerobot_imagine.policies.flow_base import FlowBaseConfig, FlowBasePolicy
from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy
from lerobot_imagine.policies.imagine_rl.processor_imagine_rl import make_imagine_rl_pre_post_processors
from lerobot_imagine.recording.features import with_torque_column
from lerobot_imagine.robots import PiperSim, PiperSimConfig
from lerobot_imagine.serving.wire import WireFormat, read_actions, write_observation, write_policy_setup

TASK, IMAGE, EPISODE_SEED = "PressButton", 128, 7
#: The server's --session_timeout: a session whose client went away silently is free this soon.
SESSION_TIMEOUT = 1.0
#: gRPC channel options for a connection of the channel's own (the server tells clients apart by it).
OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]


def preset_policy_fields(preset: str, config_class) -> dict:
    known = {f for f in config_class.__dataclass_fields__}
    return {k: v for k, v in json.loads(find_preset(preset).read_text())["policy"].items() if k in known and k != "type"}


def with_features(config):
    config.input_features = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, IMAGE, IMAGE))
                             for c in CAMERAS}
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (14,))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (14,))}
    return config


def random_checkpoint(folder: Path) -> Path:
    """A random-weight Imagine-RL checkpoint at the CPU presets' sizes over a random flow_base."""
    torch.manual_seed(0)
    base_config = with_features(FlowBaseConfig(**preset_policy_fields("configs/flow_base/cpu.json", FlowBaseConfig)))
    home = torch.tensor([*HOME_ARM, HOME_GRIPPER] * 2)
    stats = {"action": {"mean": home, "std": torch.full((14,), 1e-2)},
             "observation.state": {"mean": home, "std": torch.ones(14)}}
    for part in (FlowBasePolicy(base_config), *make_default_pre_post_processors(base_config, stats)):
        part.save_pretrained(folder / "base")
    fields = preset_policy_fields("configs/imagine_rl/cpu.json", ImagineRLConfig)
    config = with_features(ImagineRLConfig(**fields, use_world_model=False, base_policy_path=str(folder / "base")))
    ImagineRLPolicy(config).save_pretrained(folder / "imagine_rl")
    for processor in make_imagine_rl_pre_post_processors(config):
        processor.save_pretrained(folder / "imagine_rl")
    return folder / "imagine_rl"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Session:
    """One client's session, making LeRobot's robot-client calls one by one."""

    def __init__(self, address: str, checkpoint: Path, robot: PiperSim, actions_per_chunk: int, wait: float = 30):
        self.channel = grpc.insecure_channel(address, OWN_CONNECTION)
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        deadline = time.monotonic() + wait
        while True:  # another client may hold the session for a moment
            try:
                self.stub.Ready(services_pb2.Empty())
                break
            except grpc.RpcError as error:
                if error.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        specs = RemotePolicyConfig("imagine_rl", str(checkpoint), map_robot_keys_to_lerobot_features(robot),
                                   actions_per_chunk, "cpu")
        self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=write_policy_setup(specs, WireFormat.PICKLE)))
        self.robot, self.actions_per_chunk = robot, actions_per_chunk

    def chunk(self, timestep: int) -> tuple[torch.Tensor, float]:
        """The chunk for the robot's observation now, executed, and its round trip in seconds."""
        observation = TimedObservation(time.time(), timestep, self.robot.get_observation(), must_go=True)
        start = time.perf_counter()
        self.stub.SendObservations(send_bytes_in_chunks(write_observation(observation, WireFormat.PICKLE),
                                                        services_pb2.Observation))
        actions = read_actions(self.stub.GetActions(services_pb2.Empty()).data)
        seconds = time.perf_counter() - start
        for action in actions:
            self.robot.send_action(dict(zip(self.robot.action_features, action.get_action().tolist(), strict=True)))
        return torch.stack([a.get_action() for a in actions]), seconds

    def drop(self) -> None:
        """Leave mid-call: an action request cancelled while it waits."""
        waiting = self.stub.GetActions.future(services_pb2.Empty())
        time.sleep(0.2)
        waiting.cancel()

    def close(self) -> None:
        self.channel.close()


def round_trips(address: str, checkpoint: Path, robot: PiperSim, queries: int, actions_per_chunk: int) -> list[float]:
    session = Session(address, checkpoint, robot, actions_per_chunk)
    seconds = [session.chunk(query * actions_per_chunk)[1] for query in range(queries + 1)]
    session.close()
    return seconds[1:]  # the first includes the policy's warm-up


def episode(address: str, checkpoint: Path, queries: int, actions_per_chunk: int,
            drop: bool) -> tuple[list[torch.Tensor], list[float]]:
    """A fresh piper_sim episode of ``queries`` chunks in a session of its own."""
    robot = PiperSim(PiperSimConfig(task=TASK, image_height=IMAGE, image_width=IMAGE, seed=EPISODE_SEED))
    robot.connect()
    session = Session(address, checkpoint, robot, actions_per_chunk)
    try:
        chunks, seconds = zip(*(session.chunk(query * actions_per_chunk) for query in range(queries)), strict=True)
        if drop:
            session.drop()
        return list(chunks), list(seconds)
    finally:
        session.close()
        robot.disconnect()


def intrude(address: str, observation: bytes, stop: threading.Event, calls: dict, rng: random.Random) -> None:
    """Connect, try one call, disconnect; again until ``stop``.  Counts the statuses."""
    while not stop.is_set():
        channel = grpc.insecure_channel(address, OWN_CONNECTION)
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        what = rng.choice(["Ready", "an observation", "an action request", "garbage", "a dropped upload"])
        code = grpc.StatusCode.OK
        try:
            if what == "Ready":
                stub.Ready(services_pb2.Empty(), timeout=10)
            elif what == "an observation":
                stub.SendObservations(send_bytes_in_chunks(observation, services_pb2.Observation), timeout=10)
            elif what == "an action request":
                stub.GetActions(services_pb2.Empty(), timeout=10)
            elif what == "garbage":
                stub.SendObservations(send_bytes_in_chunks(rng.randbytes(rng.randint(1, 65536)),
                                                           services_pb2.Observation), timeout=10)
            else:
                gate = threading.Event()

                def upload(gate=gate):
                    yield services_pb2.Observation(transfer_state=services_pb2.TransferState.TRANSFER_BEGIN,
                                                   data=observation[: len(observation) // 2])
                    gate.wait(5)

                call = stub.SendObservations.future(upload())
                time.sleep(rng.uniform(0, 0.1))
                call.cancel()
                gate.set()
                code = grpc.StatusCode.CANCELLED
        except grpc.RpcError as error:
            code = error.code()
        finally:
            channel.close()
        calls[(what, code.name)] = calls.get((what, code.name), 0) + 1
        time.sleep(rng.uniform(0, 0.05))


def under_load(address: str, checkpoint: Path, seconds: float, intruders: int, queries: int,
               actions_per_chunk: int) -> tuple[list[float], int, int, dict]:
    """Sessions one after the other for ``seconds`` while ``intruders`` other clients come and go:
    the sessions' round trips, how many sessions there were and how many served exactly the quiet
    session's chunks, and what the other clients got."""
    reference, _ = episode(address, checkpoint, queries, actions_per_chunk, drop=False)
    robot = PiperSim(PiperSimConfig(task=TASK, image_height=IMAGE, image_width=IMAGE, seed=EPISODE_SEED))
    robot.connect()
    observation = write_observation(TimedObservation(time.time(), 0, robot.get_observation(), True), WireFormat.PICKLE)
    robot.disconnect()
    stop, calls = threading.Event(), {}
    threads = [threading.Thread(target=intrude, args=(address, observation, stop, calls, random.Random(i)), daemon=True)
               for i in range(intruders)]
    for thread in threads:
        thread.start()
    trips, sessions, equal, start = [], 0, 0, time.monotonic()
    try:
        while time.monotonic() - start < seconds:
            chunks, times = episode(address, checkpoint, queries, actions_per_chunk, drop=sessions % 2 == 1)
            trips += times
            sessions += 1
            equal += all(torch.equal(a, b) for a, b in zip(chunks, reference, strict=True))
    finally:
        stop.set()
        for thread in threads:
            thread.join(timeout=30)
    return trips, sessions, equal, calls


def in_process(checkpoint: Path, robot: PiperSim, queries: int) -> list[float]:
    from lerobot_imagine.serving import policy_observation  # after the chdir: LeRobot's server module logs to logs/

    policy = ImagineRLPolicy.from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    features = with_torque_column(map_robot_keys_to_lerobot_features(robot))
    seconds = []
    for _ in range(queries + 1):
        raw = robot.get_observation()
        start = time.perf_counter()
        chunk = policy.predict_action_chunk(pre(policy_observation(raw, features, policy.config.input_features)))
        post(chunk[:, 0])
        seconds.append(time.perf_counter() - start)
    return seconds[1:]


def control_rate(address: str, checkpoint: Path, fps: int, seconds: float, actions_per_chunk: int,
                 chunk_size_threshold: float, aggregate_fn_name: str) -> tuple[float, float]:
    from lerobot.async_inference.robot_client import RobotClient

    config = RobotClientConfig(policy_type="imagine_rl", pretrained_name_or_path=str(checkpoint),
                               robot=PiperSimConfig(task=TASK, image_height=IMAGE, image_width=IMAGE),
                               actions_per_chunk=actions_per_chunk, server_address=address, fps=fps,
                               chunk_size_threshold=chunk_size_threshold, aggregate_fn_name=aggregate_fn_name)
    client = RobotClient(config)
    assert client.start(), "the robot client could not start"
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    receiver.start()
    ticks = {"all": 0, "empty": 0, "first": None}
    available = client.actions_available

    def counted() -> bool:
        """The control loop's "is there an action?" at every tick, counted from the first action on."""
        found = available()
        if found and ticks["first"] is None:
            ticks["first"] = time.perf_counter()
            threading.Timer(seconds, client.shutdown_event.set).start()
        if ticks["first"] is not None:
            ticks["all"] += 1
            ticks["empty"] += not found
        return found

    client.actions_available = counted
    client.control_loop(task="")
    elapsed = time.perf_counter() - ticks["first"]
    client.stop()
    receiver.join()
    return (ticks["all"] - ticks["empty"]) / elapsed, ticks["empty"] / ticks["all"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, help="an imagine_rl checkpoint (default: random weights)")
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--actions_per_chunk", type=int, default=10)
    parser.add_argument("--chunk_size_threshold", type=float, default=0.5, help="the client's (LeRobot's default 0.5)")
    parser.add_argument("--aggregate_fn_name", default="weighted_average", help="the client's (LeRobot's default)")
    parser.add_argument("--load_seconds", type=float, default=180.0, help="how long the load lasts (0: none)")
    parser.add_argument("--intruders", type=int, default=2, help="other clients coming and going under load")
    parser.add_argument("--session_queries", type=int, default=5, help="chunks per session under load")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench_serve_"))
    os.chdir(work)  # LeRobot's async-inference loggers write logs/ into the working directory
    checkpoint = args.checkpoint.resolve() if args.checkpoint else random_checkpoint(work)
    port = free_port()
    address = f"127.0.0.1:{port}"
    server = subprocess.Popen([str(Path(sys.executable).parent / "lerobot-imagine"), "serve", "--host=127.0.0.1",
                               f"--port={port}", f"--fps={args.fps}", "--inference_latency=0",
                               f"--policy_path={checkpoint}", f"--session_timeout={SESSION_TIMEOUT}"],
                              stdout=(work / "server.log").open("w"), stderr=subprocess.STDOUT)
    try:
        with grpc.insecure_channel(address) as channel:
            grpc.channel_ready_future(channel).result(timeout=300)
        robot = PiperSim(PiperSimConfig(task=TASK, image_height=IMAGE, image_width=IMAGE))
        robot.connect()
        served = round_trips(address, checkpoint, robot, args.queries, args.actions_per_chunk)
        local = in_process(checkpoint, robot, args.queries)
        step = time.perf_counter()
        for _ in range(30):
            robot.send_action(dict(zip(robot.action_features, np.zeros(14).tolist(), strict=True)))
        sim_ms = (time.perf_counter() - step) / 30 * 1e3
        robot.disconnect()
        loaded = None
        if args.load_seconds > 0:
            loaded = under_load(address, checkpoint, args.load_seconds, args.intruders, args.session_queries,
                                args.actions_per_chunk)
            time.sleep(SESSION_TIMEOUT + 0.5)  # a session an intruder started has ended
        rate, starved = control_rate(address, checkpoint, args.fps, args.seconds, args.actions_per_chunk,
                                     args.chunk_size_threshold, args.aggregate_fn_name)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)

    load = os.getloadavg()[0]
    print(f"\n{'random-weight CPU-preset' if args.checkpoint is None else checkpoint} imagine_rl, piper_sim "
          f"{TASK} with three {IMAGE}² cameras, {args.actions_per_chunk} actions per chunk, "
          f"{os.cpu_count()} CPUs, load average {load:.1f} at the end\n")
    print("| measure | median | 90th percentile | 99th percentile |")
    print("|---|---|---|---|")
    rows = [("round trip per chunk, gRPC on loopback (ms)", served), ("the same chunk in process (ms)", local)]
    if loaded is not None:
        rows.append((f"round trip per chunk under load, {len(loaded[0])} chunks (ms)", loaded[0]))
    for name, values in rows:
        print(f"| {name} | {1e3 * np.median(values):.1f} | {1e3 * np.percentile(values, 90):.1f} | "
              f"{1e3 * np.percentile(values, 99):.1f} |")
    print(f"| piper_sim control step with rendering (ms) | {sim_ms:.1f} | | |")
    if loaded is not None:
        _, sessions, equal, calls = loaded
        print(f"\nUnder load: {args.load_seconds:.0f} s, {args.intruders} other clients coming and going, "
              f"{sessions} sessions of {args.session_queries} chunks (every other one dropped mid-call); "
              f"{equal} of {sessions} served exactly the quiet session's chunks.\n")
        print("| other clients' call | status | calls |")
        print("|---|---|---|")
        for (what, code), count in sorted(calls.items()):
            print(f"| {what} | {code} | {count} |")
    print(f"\n| control rate, target {args.fps} Hz | actions executed per second | control ticks with an empty queue |")
    print("|---|---|---|")
    print(f"| LeRobot's RobotClient, {args.seconds:.0f} s, chunk_size_threshold={args.chunk_size_threshold}, "
          f"{args.aggregate_fn_name} | {rate:.1f} | {100 * starved:.0f} % |")


if __name__ == "__main__":
    main()
