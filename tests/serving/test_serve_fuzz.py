"""A bounded fuzz run against a real ``lerobot-imagine serve`` on loopback: random and truncated
bytes, mutated messages of both wire formats, wrong types in otherwise valid pickles,
observations of the wrong shape, unknown transfer states, oversized messages and uploads, a
torch storage claiming 4 GB.

Every case gets a named gRPC status (OK only for a mutation that left a valid message), never
UNKNOWN, INTERNAL or a dropped connection; the server's memory stays within a bound over the
run; afterwards it serves the chunks ``lerobot-eval`` computes."""

import pickle
import random
import time

import grpc
import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedObservation
from lerobot.transport import services_pb2
from serving_parts import (
    ACTIONS_PER_CHUNK,
    MEMORY_BOUND,
    REFUSALS,
    StubClient,
    assert_serves_like_lerobot_eval,
    sim_observation,
)

from lerobot_imagine.serving.wire import (
    MAGIC,
    WireError,
    WireFormat,
    read_actions,
    read_observation,
    read_policy_setup,
    write_observation,
    write_policy_setup,
)

#: At most this many cases, for at most this long.
CASES, SECONDS = 400, 40.0
#: The least time between two cases: the server's default --max_observation_rate is 100 a second.
PACE = 0.02

TransferState = services_pb2.TransferState
ODD_VALUES = [None, "x", -1, 2**70, 1.5, float("nan"), float("inf"), [], {}, (1,), b"x", True, np.zeros(3),
              np.zeros((2, 2), dtype=np.float32), torch.zeros(2), {"dtype": "float32"}, ["a"] * 3]


class HugeStorage:
    """A torch storage whose bytes claim ``numel`` floats but hold 4 (torch allocates what the
    claim says before it reads the data)."""

    def __init__(self, numel: int):
        tensor = torch.zeros(4)
        storage = torch.storage.TypedStorage(wrap_storage=tensor.untyped_storage(), dtype=tensor.dtype, _internal=True)
        data = storage.__reduce__()[1][0]
        claim = pickle.dumps(numel, protocol=2)[2:-1]  # the LONG1 opcode of numel
        self.data = data.replace(b"cpuq\x03K\x04Ntq", b"cpuq\x03" + claim + b"Ntq")
        assert self.data != data

    def __reduce__(self):
        return torch.storage._load_from_bytes, (self.data,)


def mutated(data: bytes, rng: random.Random) -> bytes:
    data = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        data[rng.randrange(len(data))] = rng.randrange(256)
    return bytes(data)


def random_bytes(rng: random.Random) -> bytes:
    body = rng.randbytes(rng.randint(0, 2048))
    return rng.choice([b"", b"\x80\x04", b"\x80\x02", MAGIC]) + body


class Cases:
    """The fuzz cases, drawn from a seeded generator: ``(category, call, data)`` where ``call``
    is "instructions", "observation" (chunked as LeRobot's client sends it) or "chunks" (a list
    of ``(transfer_state, bytes)`` sent as they are)."""

    def __init__(self, features: dict, observation: dict, rng: random.Random):
        self.rng = rng
        self.features, self.observation = features, observation
        self.timed = TimedObservation(time.time(), 0, {**observation, "task": "press"}, True)
        self.specs = RemotePolicyConfig("imagine_rl", "x", features, ACTIONS_PER_CHUNK, "cpu")
        self.messages = {("observation", f): write_observation(self.timed, f) for f in WireFormat}
        self.messages |= {("instructions", f): write_policy_setup(self.specs, f) for f in WireFormat}

    def valid(self, call: str) -> bytes:
        return self.messages[(call, self.rng.choice(list(WireFormat)))]

    def random_bytes(self):
        return "random bytes", self.rng.choice(["instructions", "observation"]), random_bytes(self.rng)

    def truncated(self):
        call = self.rng.choice(["instructions", "observation"])
        data = self.valid(call)
        return "truncated", call, data[: self.rng.randrange(len(data))]

    def mutated(self):
        call = self.rng.choice(["instructions", "observation"])
        return "mutated", call, mutated(self.valid(call), self.rng)

    def wrong_types(self):
        rng, value = self.rng, self.rng.choice(ODD_VALUES)
        if rng.random() < 0.5:
            fields = {"timestamp": self.timed.timestamp, "timestep": 0, "observation": dict(self.timed.observation),
                      "must_go": True}
            target = rng.choice([*fields, "a joint", "a camera", "a key"])
            if target == "a joint":
                joints = [k for k in self.observation if k.endswith((".pos", ".effort"))]
                fields["observation"][rng.choice(joints)] = value
            elif target == "a camera":
                fields["observation"][rng.choice(["top", "left_wrist", "right_wrist"])] = value
            elif target == "a key":
                fields["observation"][rng.choice([1, (1, 2), None])] = 0.0
            else:
                fields[target] = value
            return "wrong types", "observation", pickle.dumps(TimedObservation(**fields))
        fields = {"policy_type": "imagine_rl", "pretrained_name_or_path": "x", "lerobot_features": dict(self.features),
                  "actions_per_chunk": ACTIONS_PER_CHUNK, "device": "cpu", "rename_map": {}}
        target = rng.choice([*fields, "a feature"])
        if target == "a feature":
            fields["lerobot_features"][rng.choice(list(self.features))] = value
        else:
            fields[target] = value
        return "wrong types", "instructions", pickle.dumps(RemotePolicyConfig(**fields))

    def wrong_shape(self):
        rng = self.rng
        observation = dict(self.timed.observation)
        camera = rng.choice(["top", "left_wrist", "right_wrist"])
        shape = [rng.choice([0, 1, 3, 16, 31, 32, 33, 64]) for _ in range(rng.randint(0, 4))]
        dtype = rng.choice([np.uint8, np.float32, np.int64, np.bool_])
        observation[camera] = np.zeros(shape, dtype=dtype)
        if rng.random() < 0.3:
            observation[rng.choice([k for k in observation if k.endswith(".pos")])] = np.zeros(rng.randint(1, 4))
        if rng.random() < 0.3:
            observation.pop(rng.choice([k for k in observation if k != "task"]))
        timed = TimedObservation(time.time(), rng.randrange(10**6), observation, True)
        return "wrong shape", "observation", write_observation(timed, rng.choice(list(WireFormat)))

    def transfer_states(self):
        rng, data = self.rng, self.valid("observation")
        states = [TransferState.TRANSFER_BEGIN, TransferState.TRANSFER_MIDDLE, TransferState.TRANSFER_END,
                  TransferState.TRANSFER_UNKNOWN, 7, 2**20]
        chunks = [(rng.choice(states), data[i: i + 4096]) for i in range(0, len(data), 4096)]
        return "transfer states", "chunks", chunks[: rng.randint(0, len(chunks))]

    def draw(self, index: int):
        kinds = (self.random_bytes, self.truncated, self.mutated, self.wrong_types, self.wrong_shape,
                 self.transfer_states)
        return kinds[index % len(kinds)]()


def outcome(call) -> grpc.StatusCode:
    try:
        call()
    except grpc.RpcError as error:
        assert error.code() in REFUSALS, (error.code(), error.details())
        assert error.details(), error.code()
        return error.code()
    return grpc.StatusCode.OK


def test_fuzzed_messages_get_named_statuses_and_the_server_stays_bounded(server, checkpoints):
    features, observation = sim_observation()
    client = StubClient(server)
    rng = random.Random(3047)
    cases = Cases(features, observation, rng)
    seen: dict[str, dict[grpc.StatusCode, int]] = {}
    try:
        client.start("imagine_rl", checkpoints["imagine_rl"], features)
        client.send(observation)  # the server's memory after its first observation and chunk
        client.actions()
        baseline = peak = server.memory()

        def send(call, data):
            if call == "instructions":
                return lambda: client.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=data))
            if call == "observation":
                return lambda: client.send_bytes(data)
            return lambda: client.stub.SendObservations(iter(
                [services_pb2.Observation(transfer_state=state, data=part) for state, part in data]))

        # Oversized: one message past --max_message_bytes (gRPC's own limit), and an upload of
        # 2 MiB chunks past --max_observation_bytes (the server's).
        huge = [(TransferState.TRANSFER_MIDDLE, bytes(2 * 2**20))] * 20 + [(TransferState.TRANSFER_END, b"")]
        claim = pickle.dumps(TimedObservation(time.time(), 0, {**observation, "extra": HugeStorage(10**9)}, True))
        for category, call, data in (("oversized message", "instructions", bytes(5 * 2**20)),
                                     ("oversized upload", "chunks", huge),
                                     ("a storage claiming 4 GB", "observation", claim)):
            code = outcome(send(call, data))
            assert code == (grpc.StatusCode.INVALID_ARGUMENT if "storage" in category
                            else grpc.StatusCode.RESOURCE_EXHAUSTED), category
            seen.setdefault(category, {})[code] = 1
        start = time.monotonic()
        for index in range(CASES):
            if time.monotonic() - start > SECONDS:
                break
            begun = time.monotonic()
            category, call, data = cases.draw(index)
            counts = seen.setdefault(category, {})
            code = outcome(send(call, data))
            counts[code] = counts.get(code, 0) + 1
            peak = max(peak, server.memory())
            time.sleep(max(0.0, PACE - (time.monotonic() - begun)))
        assert server.process.poll() is None
    finally:
        client.close()
    ran = sum(sum(counts.values()) for counts in seen.values())
    print(f"{ran} cases in {time.monotonic() - start:.0f} s, peak server memory {peak / 2**20:.0f} MiB "
          f"(+{(peak - baseline) / 2**20:.0f}):",
          {category: {code.name: n for code, n in counts.items()} for category, counts in seen.items()})
    assert len(seen) == 9 and ran >= 9 + 6
    for category in ("random bytes", "truncated", "wrong types", "wrong shape", "transfer states"):
        assert grpc.StatusCode.INVALID_ARGUMENT in seen[category], category
    assert peak - baseline < MEMORY_BOUND, f"the server grew by {(peak - baseline) / 2**20:.0f} MiB"
    assert "Exception calling application" not in server.output()  # no handler failed unexpectedly
    assert_serves_like_lerobot_eval(server, checkpoints["imagine_rl"], queries=2)


@pytest.mark.filterwarnings("ignore::DeprecationWarning:pickletools")  # its decoding of protocol-0 strings
@pytest.mark.parametrize("seed", range(3))
def test_the_wire_readers_refuse_fuzz_with_a_wire_error_only(seed):
    """The same kinds of bytes, in process and many more of them: the readers raise only
    ``WireError`` (never another exception), whatever the bytes."""
    features, observation = sim_observation()
    rng = random.Random(seed)
    cases = Cases(features, observation, rng)
    deadline = time.monotonic() + 10
    for index in range(3000):
        if time.monotonic() > deadline:
            break
        _category, call, data = cases.draw(index)
        if call == "chunks":
            continue
        for read in (read_policy_setup, read_observation, read_actions):
            try:
                read(data)
            except WireError:
                pass
