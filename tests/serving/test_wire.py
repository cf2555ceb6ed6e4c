"""The protocol's messages in both wire formats: what one side writes the other reads back as it
was, and a message with a field of the wrong kind is refused naming the field."""

import json
import math
import pickle
import struct
import time
from collections import OrderedDict

import numpy as np
import pytest
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature
from serving_parts import sim_observation

from lerobot_imagine.serving.wire import (
    MAGIC,
    WireError,
    WireFormat,
    read_actions,
    read_observation,
    read_policy_setup,
    write_actions,
    write_observation,
    write_policy_setup,
)


@pytest.fixture(scope="module")
def sim():
    features, observation = sim_observation()
    return features, {**observation, "task": "press the buttons", "scalar": np.float32(0.25), "count": 3,
                      "flag": True, "tensor": torch.arange(6.0).reshape(2, 3)}


@pytest.mark.parametrize("wire_format", list(WireFormat))
def test_what_is_written_reads_back_as_it_was(sim, wire_format):
    features, observation = sim
    specs = RemotePolicyConfig("imagine_rl", "outputs/run", features, 10, "cpu", {"a": "b"})
    read, found = read_policy_setup(write_policy_setup(specs, wire_format))
    assert found is wire_format
    # The features' dtype, shape and names are kept; what else a feature holds ("info") is dropped.
    kept = {key: {"dtype": f["dtype"], "shape": f["shape"], "names": f["names"]} for key, f in features.items()}
    assert read == RemotePolicyConfig("imagine_rl", "outputs/run", kept, 10, "cpu", {"a": "b"})

    timed = TimedObservation(time.time(), 40, observation, must_go=True)
    back = read_observation(write_observation(timed, wire_format))
    assert (back.timestamp, back.timestep, back.must_go) == (timed.timestamp, 40, True)
    assert back.observation.keys() == observation.keys()
    for key, value in observation.items():
        got = back.observation[key]
        if isinstance(value, (np.ndarray, torch.Tensor)):
            assert type(got) is type(value) and got.dtype == value.dtype and np.array_equal(got, value), key
        else:
            assert got == value, key

    chunk = [TimedAction(1.0 + i / 30, 40 + i, action) for i, action in enumerate(torch.randn(10, 14))]
    read_chunk = read_actions(write_actions(chunk, wire_format))
    assert [(a.timestamp, a.timestep) for a in read_chunk] == [(a.timestamp, a.timestep) for a in chunk]
    assert torch.equal(torch.stack([a.action for a in read_chunk]), torch.stack([a.action for a in chunk]))


def test_fields_of_the_wrong_kind_are_refused_by_name(sim):
    features, observation = sim
    good = {"policy_type": "imagine_rl", "pretrained_name_or_path": "x", "lerobot_features": features,
            "actions_per_chunk": 10, "device": "cpu", "rename_map": {}}
    bad_setups = {
        "actions_per_chunk must be an integer in [1, 4096], got int 0": {"actions_per_chunk": 0},
        "actions_per_chunk must be an integer in [1, 4096], got bool True": {"actions_per_chunk": True},
        "policy_type must be a string": {"policy_type": ["imagine_rl"]},
        "lerobot_features['observation.state'] must be a dataset feature": {
            "lerobot_features": {**features, "observation.state": PolicyFeature(FeatureType.STATE, (14,))}},
        "rename_map['a'] must be a string": {"rename_map": {"a": 1}},
    }
    for message, change in bad_setups.items():
        for wire_format in WireFormat:
            if wire_format is WireFormat.SAFE and "PolicyFeature" in repr(change):
                continue  # the safe format cannot carry a PolicyFeature
            with pytest.raises(WireError, match=message.replace("[", r"\[").replace("]", r"\]")):
                read_policy_setup(write_policy_setup(RemotePolicyConfig(**{**good, **change}), wire_format))

    bad_observations = {
        "timestep must be an integer": {"timestep": -1},
        "timestamp must be a finite number": {"timestamp": math.nan},
        "must_go must be a boolean": {"must_go": "yes"},
        "observation\\['top'\\] must be a numeric array": {"observation": {**observation,
                                                                           "top": np.array(["x"], dtype=object)}},
        "observation\\['extra'\\] must be a number, a boolean, a string or a numeric array, got set":
            {"observation": {**observation, "extra": {1, 2}}},
        "observation's observation must be a dict": {"observation": [1, 2]},
    }
    for message, change in bad_observations.items():
        fields = {"timestamp": 1.0, "timestep": 0, "observation": observation, "must_go": True, **change}
        with pytest.raises(WireError, match=message):
            read_observation(pickle.dumps(TimedObservation(**fields)))
    with pytest.raises(WireError, match="action 1 has 7 values, action 0 has 14"):
        read_actions(pickle.dumps([TimedAction(0.0, 0, torch.zeros(14)), TimedAction(0.1, 1, torch.zeros(7))]))
    # A tensor rebuilt over 14 floats, then given 10¹² elements by a zero stride (its __setstate__).
    expanded = pickle.dumps([TimedAction(0.0, 0, Expanded())])
    with pytest.raises(WireError, match="views 1000000000000 elements over a storage of 56 bytes"):
        read_actions(expanded)
    with pytest.raises(WireError, match="views 1000000000000 elements"):
        read_observation(pickle.dumps(TimedObservation(1.0, 0, {**observation, "extra": Expanded()}, True)))


class Expanded:
    """A tensor of 14 floats whose pickle makes it 10¹² elements long (stride 0)."""

    def __reduce__(self):
        storage = torch.zeros(14).untyped_storage()
        typed = torch.storage.TypedStorage(wrap_storage=storage, dtype=torch.float32, _internal=True)
        return (torch._utils._rebuild_tensor_v2, (typed, 0, (14,), (1,), False, OrderedDict()),
                (typed, 0, (10**12,), (0,)))


def test_malformed_safe_messages_are_refused():
    def safe(header: dict | str, blob: bytes = b"", length: int | None = None) -> bytes:
        text = (header if isinstance(header, str) else json.dumps(header)).encode()
        return MAGIC + struct.pack("<I", len(text) if length is None else length) + text + blob

    cases = {
        "announces a 1000-byte header": safe({"message": "observation"}, length=1000),
        "ends before its header length": MAGIC + b"\x01",
        "NaN, which is not JSON": safe('{"message": "observation", "timestamp": NaN}'),
        "header that is not JSON": safe("{not json"),
        "must be a 'observation' message": safe({"message": "actions"}),
        "lacks \\['timestep', 'must_go', 'values', 'arrays'\\]": safe({"message": "observation", "timestamp": 1}),
        "arrays that are not safetensors": safe({"message": "observation", "timestamp": 1.0, "timestep": 0,
                                                 "must_go": True, "values": {}, "arrays": {"top": "numpy"}},
                                                b"garbage"),
        "neither the safe format": b"\x00\x01",
        "nor a pickle of protocol 2 or later": b"cos\nsystem\n(S'true'\ntR.",
    }
    for message, data in cases.items():
        with pytest.raises(WireError, match=message):
            read_observation(data)
