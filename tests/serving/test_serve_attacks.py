"""Known pickle exploits against a real ``lerobot-imagine serve`` on loopback, and against our
robot client from a rogue server.

Each exploit would, if unpickled with ``pickle.loads``, create a file or start a process.  Sent
on every call of the protocol, each is refused with a status naming what it reached for, nothing
happens (no file, no child process of the server), and the session it was sent in goes on
serving the chunks ``lerobot-eval`` computes."""

import io
import os
import pickle
import subprocess
import time
from concurrent import futures

import grpc
import numpy as np
import psutil
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.transport import services_pb2, services_pb2_grpc
from serving_parts import (
    ACTIONS_PER_CHUNK,
    OUR_CLIENT,
    TASK,
    Episode,
    StubClient,
    assert_chunks_equal,
    local_chunks,
    robot_client,
    sim_observation,
    stop_client,
    wait_for,
)

from lerobot_imagine.envs import make_task
from lerobot_imagine.serving.guarded_pickle import ACTION_GLOBALS, REQUEST_GLOBALS, GuardedPickleError, guarded_loads
from lerobot_imagine.serving.wire import WireError, read_actions


class Reduce:
    """An object that pickles as ``function(*args)``."""

    def __init__(self, function, *args):
        self.function, self.args = function, args

    def __reduce__(self):
        return self.function, self.args


def raw(*parts: bytes) -> bytes:
    """A pickle written opcode by opcode."""
    return b"".join(parts)


def global_call(module: str, name: str, *args) -> bytes:
    """A pickle of ``module.name(*args)``, naming the function as an attacker would: by its name."""
    arguments = pickle.dumps(args, protocol=2)  # PROTO 2, the tuple's opcodes, STOP
    return raw(arguments[:2], f"c{module}\n{name}\n".encode(), arguments[2:-1], b"R.")


def exploits(canary) -> dict[str, tuple[bytes, str]]:
    """Each exploit's pickle, and what the refusal names.  Every one touches ``canary / <name>``
    or starts a process, if it runs."""
    def touch(name: str) -> str:
        return f"touch {canary / name}"

    torch_payload = io.BytesIO()
    torch.save(Reduce(os.system, touch("torch_storage")), torch_payload, _use_new_zipfile_serialization=False)
    _, observation = sim_observation()
    valid = {**observation, "task": "press"}
    return {
        "os.system": (pickle.dumps(Reduce(os.system, touch("os_system"))), "posix.system"),
        "subprocess.Popen": (pickle.dumps(Reduce(subprocess.Popen, ["sleep", "60"])), "subprocess.Popen"),
        "builtins.eval": (pickle.dumps(Reduce(eval, f"__import__('os').system('{touch('eval')}')")), "builtins.eval"),
        "builtins.exec": (pickle.dumps(Reduce(exec, f"import os; os.system('{touch('exec')}')")), "builtins.exec"),
        "builtins.__import__": (pickle.dumps(Reduce(__import__, "os")), "builtins.__import__"),
        # getattr(__import__("os"), "system")("touch ..."), written by hand (protocol 2 with
        # protocol 0's opcodes).
        "a getattr chain": (raw(b"\x80\x02cbuiltins\ngetattr\n(cbuiltins\n__import__\n(Vos\ntRVsystem\ntR(V",
                                touch("getattr").encode(), b"\ntR."), "builtins.getattr"),
        # A dotted name walks attributes from an admitted module: helpers imports os.
        "a dotted-name attribute chain": (raw(b"\x80\x04\x8c\x1flerobot.async_inference.helpers\x8c\x09os.system\x93",
                                              b"\x8c", bytes([len(touch("dotted"))]), touch("dotted").encode(),
                                              b"\x85R."), "lerobot.async_inference.helpers.os.system"),
        # INST: the protocol-0 call of a class, found by find_class too.
        "INST": (raw(b"\x80\x02(V", touch("inst").encode(), b"\nios\nsystem\n."), "os.system"),
        # The module and name come from the memo, not from the strings just before STACK_GLOBAL.
        "a memoized STACK_GLOBAL": (raw(b"\x80\x04\x8c\x05posix\x94\x8c\x06system\x94\x8c\x01x0h\x00h\x01\x93",
                                        b"\x8c", bytes([len(touch("memo"))]), touch("memo").encode(), b"\x85R."),
                                    "posix.system"),
        # The stack shuffled before STACK_GLOBAL (DUP, POP): followed all the same.
        "a shuffled STACK_GLOBAL": (raw(b"\x80\x04\x8c\x05posix\x8c\x06system20\x93\x8c\x01x\x85R."),
                                    "posix.system"),
        # Not code, a crash: CPython hashes a dictionary key of nested tuples recursively in C.
        "a key of a million nested tuples": (raw(b"\x80\x04}K\x01", b"\x85" * 10**6, b"K\x02s."),
                                             "nests values more than 100 deep"),
        # torch's _load_from_bytes calls torch.load(weights_only=False) on bytes it is given.
        "a torch storage gadget": (pickle.dumps(Reduce(torch.storage._load_from_bytes, torch_payload.getvalue())),
                                   "weights_only=True"),
        "torch.load": (global_call("torch.serialization", "load", "checkpoint.pt"), "torch.serialization.load"),
        "numpy's runstring": (pickle.dumps(Reduce(np.testing._private.utils.runstring,
                                                  f"import os; os.system('{touch('runstring')}')", {})),
                              "numpy.testing._private.utils.runstring"),
        "pickle.loads": (global_call("pickle", "loads", pickle.dumps(Reduce(os.system, touch("nested_pickle")))),
                         "pickle.loads"),
        "copyreg's extension registry": (b"\x80\x02\x82\x01.", "EXT1"),
        "a persistent id": (b"\x80\x02K\x01Q.", "BINPERSID"),
        # Nested in objects that are otherwise what the protocol sends.
        "os.system in a valid TimedObservation": (pickle.dumps(TimedObservation(
            time.time(), 0, {**valid, "top": Reduce(os.system, touch("nested_observation"))}, True)), "posix.system"),
        "os.system in an object array of a TimedObservation": (pickle.dumps(TimedObservation(
            time.time(), 0, {**valid, "extra": np.array([Reduce(os.system, touch("object_array"))], dtype=object)},
            True)), "posix.system"),
        "a torch storage gadget in a valid TimedObservation": (pickle.dumps(TimedObservation(
            time.time(), 0, {**valid, "extra": Reduce(torch.storage._load_from_bytes, torch_payload.getvalue())},
            True)), "weights_only=True"),
        "os.system in a valid RemotePolicyConfig": (pickle.dumps(RemotePolicyConfig(
            "imagine_rl", "x", {"observation.state": Reduce(os.system, touch("nested_config"))}, 10)),
            "posix.system"),
    }


def assert_nothing_ran(canary, server=None) -> None:
    assert sorted(os.listdir(canary)) == []
    if server is not None:
        assert server.children() == []


def test_the_guarded_unpickler_refuses_every_exploit_before_building_anything(tmp_path):
    for what, (data, named) in exploits(tmp_path).items():
        with pytest.raises(GuardedPickleError) as refused:
            guarded_loads(data, REQUEST_GLOBALS)
        assert named in str(refused.value), (what, str(refused.value))
        with pytest.raises(GuardedPickleError):
            guarded_loads(data, ACTION_GLOBALS)
    assert_nothing_ran(tmp_path)
    # A global whose name is not a string the pickle wrote cannot be checked: refused.
    with pytest.raises(GuardedPickleError, match="not strings it wrote"):
        guarded_loads(b"\x80\x04K\x01\x8c\x06system\x93.", REQUEST_GLOBALS)
    # What the protocol sends still reads, as every pickle protocol from 3 on writes it.
    _, observation = sim_observation()
    for protocol in range(3, pickle.HIGHEST_PROTOCOL + 1):
        sent = TimedObservation(1.5, 7, {**observation, "t": torch.arange(3.0), "n": np.float32(2)}, True)
        read = guarded_loads(pickle.dumps(sent, protocol=protocol), REQUEST_GLOBALS)
        assert read.timestep == 7 and np.array_equal(read.observation["top"], observation["top"])
        assert torch.equal(read.observation["t"], sent.observation["t"]) and read.observation["n"] == 2
        chunk = [TimedAction(0.1 * i, i, a) for i, a in enumerate(torch.randn(4, 14))]
        assert torch.equal(read_actions(pickle.dumps(chunk, protocol=protocol))[3].action, chunk[3].action)


def test_every_exploit_on_every_call_is_refused_and_the_session_goes_on(server, checkpoints, tmp_path):
    canary = tmp_path / "canary"
    canary.mkdir()
    corpus = exploits(canary)
    client, outsider = StubClient(server), StubClient(server)
    episode = Episode()
    raw_calls = {"GetActions": client.channel.unary_unary("/transport.AsyncInference/GetActions")}
    try:
        client.start("imagine_rl", checkpoints["imagine_rl"], episode.features)
        for what, (data, named) in corpus.items():
            for call, send in (("policy instructions", lambda d: client.stub.SendPolicyInstructions(
                                    services_pb2.PolicySetup(data=d))),
                               ("an observation", client.send_bytes)):
                with pytest.raises(grpc.RpcError) as refused:
                    send(data)
                assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (what, call)
                assert named in refused.value.details(), (what, call, refused.value.details())
            # From a client without the session: refused before a byte of it is read.
            with pytest.raises(grpc.RpcError) as refused:
                outsider.send_bytes(data)
            assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION, what
            assert_nothing_ran(canary, server)
        # Ready and GetActions take no data: bytes sent as their request are never unpickled.
        # (A Ready from the outsider would start a session of its own; it is refused while
        # the session's client is there.)
        for what, (data, _) in corpus.items():
            with pytest.raises(grpc.RpcError) as refused:
                outsider.channel.unary_unary("/transport.AsyncInference/Ready")(data)
            assert refused.value.code() in (grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.INTERNAL), what
        try:  # the queue is empty: no chunk, after --obs_queue_timeout
            assert len(raw_calls["GetActions"](corpus["os.system"][0], timeout=10)) == 0
        except grpc.RpcError as error:  # or the bytes do not parse as the call's (empty) request
            assert error.code() == grpc.StatusCode.INTERNAL
        time.sleep(1)  # a process an exploit started would have touched its file by now
        assert_nothing_ran(canary, server)

        chunks, observations = [], []
        for query in range(2):
            observations.append(episode.env_observation)
            chunks.append(client.chunk(episode.observation(), query * ACTIONS_PER_CHUNK))
            episode.step(chunks[-1])
        assert_chunks_equal(chunks, local_chunks(checkpoints["imagine_rl"], observations, make_task(TASK).description))
    finally:
        episode.close()
        client.close()
        outsider.close()
    assert server.process.poll() is None
    assert "Exception calling application" not in server.output()  # no handler failed unexpectedly


class RogueServer(services_pb2_grpc.AsyncInferenceServicer):
    """A policy server that answers every action request with one of ``chunks`` in turn."""

    def __init__(self, chunks: list[bytes]):
        self.chunks, self.sent = chunks, 0

    def Ready(self, request, context):  # noqa: N802
        return services_pb2.Empty()

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        return services_pb2.Empty()

    def SendObservations(self, request_iterator, context):  # noqa: N802
        for _ in request_iterator:
            pass
        return services_pb2.Empty()

    def GetActions(self, request, context):  # noqa: N802
        time.sleep(0.05)
        chunk = self.chunks[self.sent % len(self.chunks)]
        self.sent += 1
        return services_pb2.Actions(data=chunk)


def test_our_robot_client_refuses_a_rogue_servers_exploits_and_executes_none(checkpoints, tmp_path):
    canary = tmp_path / "canary"
    canary.mkdir()
    corpus = exploits(canary)
    rogue_chunks = [data for data, _ in corpus.values()]
    rogue_chunks.append(pickle.dumps([TimedAction(0.0, 0, torch.full((14,), float("nan")))]))  # NaN actions
    rogue_chunks.append(pickle.dumps([TimedAction(0.0, 0, torch.zeros(7))]))  # another robot's actions
    for data in rogue_chunks[:-1]:  # the last one reads: the client checks it against its robot
        with pytest.raises(WireError):
            read_actions(data)
    rogue = RogueServer(rogue_chunks)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(rogue, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    process, log = robot_client(OUR_CLIENT, f"127.0.0.1:{port}", checkpoints["imagine_rl"], tmp_path / "client",
                                "--wire_format=pickle")
    try:
        wait_for(lambda: rogue.sent >= 2 * len(rogue_chunks) or process.poll() is not None,
                 "the client to be sent every rogue chunk twice")
        assert process.poll() is None, log.read_text()[-3000:]
        time.sleep(1)
        assert_nothing_ran(canary)
        assert psutil.Process(process.pid).children(recursive=True) == []
        text = log.read_text()
        assert text.count("Refused an action chunk from the server, executing none of it") >= len(rogue_chunks)
        assert "posix.system" in text and "has NaN or infinite values" in text and "the robot has 14 motors" in text
    finally:
        stop_client(process)
        server.stop(grace=None)
    assert "Client stopped" in log.read_text()

