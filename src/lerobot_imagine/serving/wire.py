"""The messages of LeRobot's async-inference protocol, read and written in either of two wire
formats, and checked field by field whichever it was.

- **pickle**: what LeRobot 0.6.1's stock robot client and policy server exchange (pickled
  ``RemotePolicyConfig``, ``TimedObservation``, ``list[TimedAction]``).  Read only through
  :mod:`lerobot_imagine.serving.guarded_pickle`, never with ``pickle.loads``.
- **safe** (the design of huggingface/lerobot#3048): :data:`MAGIC`, the length of a JSON header
  as 4 little-endian bytes, the JSON header (the message's scalars, strings and layout), then a
  safetensors blob with its arrays.  Nothing in it can name a callable.

A message says which it is by its first bytes: a pickle starts with its ``PROTO`` opcode
(``0x80``), the safe format with :data:`MAGIC`.

Whatever the format, a message is returned as a fresh protocol object built from fields checked
here (types, finite numbers, bounded sizes): what the bytes held beyond those fields is dropped.
A message that fails a check raises :class:`WireError`, naming the field and what was expected.
"""

import enum
import json
import math
import pickle  # nosec: only pickle.dumps, for the stock client; reading goes through guarded_pickle
import reprlib
import struct
from numbers import Real

import numpy as np
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from lerobot_imagine.serving.guarded_pickle import (
    ACTION_GLOBALS,
    NUMERIC_KINDS,
    REQUEST_GLOBALS,
    GuardedPickleError,
    guarded_loads,
)

#: The first bytes of a message in the safe format.
MAGIC = b"LRSAFE1\n"

#: The first byte of a pickle (protocol 2 and later): its ``PROTO`` opcode.
PICKLE_START = b"\x80"

HEADER_LENGTH = struct.Struct("<I")

#: Bounds on what one message may hold.
MAX_STRING = 4096  # policy type, checkpoint path, device, feature and joint names
MAX_TASK = 65536  # a task instruction
MAX_ENTRIES = 4096  # features, joint names, observation entries, actions per chunk
MAX_TIMESTEP = 2**53
MAX_ARRAY_DIMS = 4

_short = reprlib.Repr(maxstring=80, maxother=80, maxlevel=2, maxdict=4, maxlist=4, maxtuple=4)


class WireFormat(enum.Enum):
    PICKLE = "pickle"
    SAFE = "safe"


class WireError(ValueError):
    """A message refused, naming what was wrong with it."""


def message_format(data: bytes, what: str) -> WireFormat:
    """The format of ``data`` from its first bytes."""
    if data.startswith(MAGIC):
        return WireFormat.SAFE
    if data.startswith(PICKLE_START):
        return WireFormat.PICKLE
    raise WireError(f"{what} is neither the safe format (starting {MAGIC!r}) nor a pickle of protocol 2 or later "
                    f"(starting {PICKLE_START!r}); it starts {bytes(data[:8])!r}.")


# ---- field checks -------------------------------------------------------------------------------

def _describe(value) -> str:
    return f"{type(value).__name__} {_short.repr(value)}"


def _string(value, what: str, limit: int = MAX_STRING) -> str:
    if not isinstance(value, str) or len(value) > limit:
        raise WireError(f"{what} must be a string of at most {limit} characters, got {_describe(value)}.")
    return value


def _integer(value, what: str, low: int, high: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise WireError(f"{what} must be an integer in [{low}, {high}], got {_describe(value)}.")
    return int(value)


def _finite(value, what: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Real) or not math.isfinite(value):
        raise WireError(f"{what} must be a finite number, got {_describe(value)}.")
    return float(value)


def _boolean(value, what: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise WireError(f"{what} must be a boolean, got {_describe(value)}.")
    return bool(value)


def _mapping(value, what: str, limit: int = MAX_ENTRIES) -> dict:
    if not isinstance(value, dict) or len(value) > limit:
        raise WireError(f"{what} must be a dict of at most {limit} entries, got {_describe(value)}.")
    for key in value:
        _string(key, f"a key of {what}")
    return value


def _dataset_feature(value, what: str) -> dict:
    """One of LeRobot's dataset features (``hw_to_dataset_features``): dtype, shape, names."""
    if not isinstance(value, dict) or not {"dtype", "shape"} <= set(value):
        raise WireError(f"{what} must be a dataset feature (a dict with dtype, shape and names, as LeRobot's "
                        f"robot client sends), got {_describe(value)}.")
    shape = value["shape"]
    if not isinstance(shape, (tuple, list)) or len(shape) > MAX_ARRAY_DIMS:
        raise WireError(f"{what}['shape'] must be a tuple of at most {MAX_ARRAY_DIMS} sizes, got {_describe(shape)}.")
    names = value.get("names")
    if names is not None and (not isinstance(names, (list, tuple)) or len(names) > MAX_ENTRIES):
        raise WireError(f"{what}['names'] must be a list of at most {MAX_ENTRIES} names, got {_describe(names)}.")
    return {"dtype": _string(value["dtype"], f"{what}['dtype']"),
            "shape": tuple(_integer(size, f"{what}['shape']", 0, 2**31) for size in shape),
            "names": None if names is None else [_string(name, f"a name of {what}") for name in names]}


def checked_policy_setup(specs, what: str = "The policy instructions") -> RemotePolicyConfig:
    """A fresh ``RemotePolicyConfig`` from the checked fields of ``specs``."""
    if not isinstance(specs, RemotePolicyConfig):
        raise WireError(f"{what} must be a RemotePolicyConfig, got {type(specs).__name__}.")
    try:
        fields = {name: getattr(specs, name) for name in (
            "policy_type", "pretrained_name_or_path", "lerobot_features", "actions_per_chunk", "device", "rename_map")}
    except AttributeError as error:
        raise WireError(f"{what} lack a field ({error}).") from None
    features = _mapping(fields["lerobot_features"], f"{what}' lerobot_features")
    rename_map = _mapping(fields["rename_map"], f"{what}' rename_map")
    return RemotePolicyConfig(
        policy_type=_string(fields["policy_type"], f"{what}' policy_type"),
        pretrained_name_or_path=_string(fields["pretrained_name_or_path"], f"{what}' pretrained_name_or_path"),
        lerobot_features={key: _dataset_feature(value, f"lerobot_features[{key!r}]")
                          for key, value in features.items()},
        actions_per_chunk=_integer(fields["actions_per_chunk"], f"{what}' actions_per_chunk", 1, MAX_ENTRIES),
        device=_string(fields["device"], f"{what}' device"),
        rename_map={key: _string(value, f"rename_map[{key!r}]") for key, value in rename_map.items()},
    )


def _check_within_storage(tensor: torch.Tensor, what: str) -> None:
    """Refuse a tensor that views more elements than its storage holds (a pickle can rebuild one
    with zero strides: 10¹² elements over 4 floats, which any reduction would then compute)."""
    if tensor.numel() * tensor.element_size() > tensor.untyped_storage().nbytes():
        raise WireError(f"{what} views {tensor.numel()} elements over a storage of "
                        f"{tensor.untyped_storage().nbytes()} bytes.")


def _array(value, what: str):
    """A numeric NumPy array or torch tensor of at most :data:`MAX_ARRAY_DIMS` dimensions."""
    if isinstance(value, np.ndarray):
        numeric = value.dtype.kind in NUMERIC_KINDS
    elif isinstance(value, torch.Tensor):
        numeric = value.layout == torch.strided and not value.is_quantized and not value.is_complex()
    else:
        numeric = False
    if not numeric or value.ndim > MAX_ARRAY_DIMS:
        raise WireError(f"{what} must be a numeric array of at most {MAX_ARRAY_DIMS} dimensions, got "
                        f"{type(value).__name__} {getattr(value, 'dtype', '')} {tuple(getattr(value, 'shape', ()))}.")
    if isinstance(value, torch.Tensor):
        _check_within_storage(value, what)
    return value


def _observation_value(key: str, value):
    """An entry of a raw robot observation: a number, a boolean, a string or a numeric array."""
    what = f"observation[{key!r}]"
    if isinstance(value, str):
        return _string(value, what, MAX_TASK)
    if isinstance(value, (bool, np.bool_)):
        return value
    if isinstance(value, (int, np.integer)):
        return value
    if isinstance(value, (float, np.floating)):
        return value  # NaN and inf are the server's to name, per feature
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return _array(value, what)
    raise WireError(f"{what} must be a number, a boolean, a string or a numeric array, got {_describe(value)}.")


def checked_observation(observation, what: str = "The observation") -> TimedObservation:
    """A fresh ``TimedObservation`` from the checked fields of ``observation``."""
    if not isinstance(observation, TimedObservation):
        raise WireError(f"{what} must be a TimedObservation, got {type(observation).__name__}.")
    try:
        timestamp, timestep = observation.timestamp, observation.timestep
        raw, must_go = observation.observation, observation.must_go
    except AttributeError as error:
        raise WireError(f"{what} lacks a field ({error}).") from None
    raw = _mapping(raw, f"{what}'s observation")
    return TimedObservation(timestamp=_finite(timestamp, f"{what}'s timestamp"),
                            timestep=_integer(timestep, f"{what}'s timestep", 0, MAX_TIMESTEP),
                            observation={key: _observation_value(key, value) for key, value in raw.items()},
                            must_go=_boolean(must_go, f"{what}'s must_go"))


def checked_actions(actions, what: str = "The action chunk") -> list[TimedAction]:
    """Fresh ``TimedAction`` s from a checked chunk: timed, finite, 1-D float actions of one length."""
    if not isinstance(actions, list) or not 0 < len(actions) <= MAX_ENTRIES:
        raise WireError(f"{what} must be a list of 1 to {MAX_ENTRIES} TimedAction, got {_describe(actions)}.")
    checked = []
    for index, timed in enumerate(actions):
        label = f"{what}'s action {index}"
        if not isinstance(timed, TimedAction):
            raise WireError(f"{label} must be a TimedAction, got {type(timed).__name__}.")
        try:
            timestamp, timestep, action = timed.timestamp, timed.timestep, timed.action
        except AttributeError as error:
            raise WireError(f"{label} lacks a field ({error}).") from None
        if not isinstance(action, torch.Tensor) or action.ndim != 1 or not action.is_floating_point():
            raise WireError(f"{label} must be a 1-D float tensor, got {type(action).__name__} "
                            f"{tuple(getattr(action, 'shape', ()))}.")
        if checked and action.shape != checked[0].action.shape:
            raise WireError(f"{label} has {action.shape[0]} values, action 0 has {checked[0].action.shape[0]}.")
        _check_within_storage(action, label)
        if not torch.isfinite(action).all():
            raise WireError(f"{label} has NaN or infinite values.")
        checked.append(TimedAction(timestamp=_finite(timestamp, f"{label}'s timestamp"),
                                   timestep=_integer(timestep, f"{label}'s timestep", 0, MAX_TIMESTEP),
                                   action=action))
    return checked


# ---- the safe format ----------------------------------------------------------------------------

def _refuse_constant(name: str):
    raise WireError(f"the header holds {name}, which is not JSON")


def _pack(header: dict, tensors: dict[str, torch.Tensor]) -> bytes:
    text = json.dumps(header, allow_nan=False).encode()
    blob = save_tensors({key: tensor.contiguous() for key, tensor in tensors.items()}) if tensors else b""
    return MAGIC + HEADER_LENGTH.pack(len(text)) + text + blob


def _unpack(data: bytes, message: str, what: str) -> tuple[dict, dict[str, torch.Tensor]]:
    """The JSON header and the arrays of a safe-format ``message``."""
    body = memoryview(data)[len(MAGIC):]
    if len(body) < HEADER_LENGTH.size:
        raise WireError(f"{what} ends before its header length.")
    (length,) = HEADER_LENGTH.unpack_from(body)
    if length > len(body) - HEADER_LENGTH.size:
        raise WireError(f"{what} announces a {length}-byte header but holds {len(body) - HEADER_LENGTH.size} bytes.")
    text, blob = body[HEADER_LENGTH.size:HEADER_LENGTH.size + length], body[HEADER_LENGTH.size + length:]
    try:
        header = json.loads(bytes(text).decode(), parse_constant=_refuse_constant)
    except WireError as error:
        raise WireError(f"{what}: {error}.") from None
    except (ValueError, RecursionError) as error:  # not UTF-8, not JSON, nested too deep, too long a number
        raise WireError(f"{what} has a header that is not JSON ({type(error).__name__}: {str(error)[:120]}).") from None
    if not isinstance(header, dict) or header.get("message") != message:
        raise WireError(f"{what} must be a {message!r} message, its header says {_short.repr(header)}.")
    try:
        tensors = load_tensors(bytes(blob)) if len(blob) else {}
    except (SafetensorError, ValueError, RuntimeError) as error:
        raise WireError(f"{what} has arrays that are not safetensors ({type(error).__name__}: "
                        f"{str(error)[:120]}).") from None
    return header, tensors


def _header_fields(header: dict, names: tuple[str, ...], what: str) -> list:
    missing = [name for name in names if name not in header]
    if missing:
        raise WireError(f"{what} lacks {missing} in its header.")
    return [header[name] for name in names]


def _safe_policy_setup(data: bytes, what: str) -> RemotePolicyConfig:
    header, tensors = _unpack(data, "policy_setup", what)
    if tensors:
        raise WireError(f"{what} carry arrays {sorted(tensors)}; policy instructions have none.")
    fields = _header_fields(header, ("policy_type", "pretrained_name_or_path", "lerobot_features",
                                     "actions_per_chunk", "device", "rename_map"), what)
    return checked_policy_setup(RemotePolicyConfig(*fields), what)


def _safe_observation(data: bytes, what: str) -> TimedObservation:
    header, tensors = _unpack(data, "observation", what)
    timestamp, timestep, must_go, values, arrays = _header_fields(
        header, ("timestamp", "timestep", "must_go", "values", "arrays"), what)
    values, arrays = _mapping(values, f"{what}'s values"), _mapping(arrays, f"{what}'s arrays")
    if set(arrays) != set(tensors) or set(arrays) & set(values):
        raise WireError(f"{what} lists arrays {sorted(arrays)[:8]} but carries {sorted(tensors)[:8]} "
                        f"(and values {sorted(values)[:8]}).")
    observation = dict(values)
    for key, kind in arrays.items():
        if kind not in ("numpy", "torch"):
            raise WireError(f"{what}'s arrays[{key!r}] must be 'numpy' or 'torch', got {_short.repr(kind)}.")
        try:
            observation[key] = tensors[key].numpy() if kind == "numpy" else tensors[key]
        except TypeError as error:  # a dtype NumPy lacks (bfloat16)
            raise WireError(f"{what}'s array {key!r} cannot be a NumPy array ({error}).") from None
    return checked_observation(TimedObservation(timestamp, timestep, observation, must_go), what)


def _safe_actions(data: bytes, what: str) -> list[TimedAction]:
    header, tensors = _unpack(data, "actions", what)
    timestamps, timesteps = _header_fields(header, ("timestamps", "timesteps"), what)
    actions = tensors.get("actions")
    if set(tensors) != {"actions"} or actions.ndim != 2:
        raise WireError(f"{what} must carry one 2-D 'actions' array, got {sorted(tensors)}.")
    if not (isinstance(timestamps, list) and isinstance(timesteps, list)
            and len(timestamps) == len(timesteps) == actions.shape[0]):
        raise WireError(f"{what} must time each of its {actions.shape[0]} actions (timestamps and timesteps).")
    return checked_actions([TimedAction(t, i, a) for t, i, a in zip(timestamps, timesteps, actions, strict=True)],
                           what)


# ---- reading and writing ------------------------------------------------------------------------

def _read(data: bytes, formats, what: str, admitted, checked, safe) -> tuple:
    found = message_format(data, what)
    if found not in formats:
        raise WireError(f"{what} is in the {found.value} format, which this server does not accept "
                        f"(accepted: {[f.value for f in formats]}).")
    if found is WireFormat.SAFE:
        return safe(data, what), found
    try:
        sent = guarded_loads(data, admitted)
    except GuardedPickleError as error:
        raise WireError(f"Refused {what[0].lower()}{what[1:]}: {error}.") from None
    return checked(sent, what), found


def read_policy_setup(data: bytes, formats=tuple(WireFormat)) -> tuple[RemotePolicyConfig, WireFormat]:
    """A robot client's policy instructions, and the format they came in."""
    return _read(data, formats, "The policy instructions", REQUEST_GLOBALS, checked_policy_setup,
                 _safe_policy_setup)


def read_observation(data: bytes, formats=tuple(WireFormat)) -> TimedObservation:
    """A robot client's observation."""
    return _read(data, formats, "The observation", REQUEST_GLOBALS, checked_observation, _safe_observation)[0]


def read_actions(data: bytes, formats=tuple(WireFormat)) -> list[TimedAction]:
    """A policy server's action chunk."""
    return _read(data, formats, "The action chunk", ACTION_GLOBALS, checked_actions, _safe_actions)[0]


def write_policy_setup(specs: RemotePolicyConfig, wire_format: WireFormat) -> bytes:
    if wire_format is WireFormat.PICKLE:
        return pickle.dumps(specs)
    lerobot_features = {key: {"dtype": feature["dtype"], "shape": list(feature["shape"]), "names": feature.get("names")}
                        for key, feature in specs.lerobot_features.items()}
    return _pack({"message": "policy_setup", "policy_type": specs.policy_type,
                  "pretrained_name_or_path": specs.pretrained_name_or_path, "lerobot_features": lerobot_features,
                  "actions_per_chunk": specs.actions_per_chunk, "device": specs.device,
                  "rename_map": specs.rename_map}, {})


def _json_scalar(key: str, value):
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    raise WireError(f"observation[{key!r}] cannot be sent: {_describe(value)} is not a number, a boolean, a string "
                    f"or an array.")


def write_observation(observation: TimedObservation, wire_format: WireFormat) -> bytes:
    if wire_format is WireFormat.PICKLE:
        return pickle.dumps(observation)
    values, arrays, tensors = {}, {}, {}
    for key, value in observation.get_observation().items():
        if isinstance(value, np.ndarray):
            arrays[key], tensors[key] = "numpy", torch.from_numpy(np.ascontiguousarray(value))
        elif isinstance(value, torch.Tensor):
            arrays[key], tensors[key] = "torch", value.detach().cpu()
        else:
            values[key] = _json_scalar(key, value)
    return _pack({"message": "observation", "timestamp": observation.timestamp, "timestep": observation.timestep,
                  "must_go": bool(observation.must_go), "values": values, "arrays": arrays}, tensors)


def write_actions(actions: list[TimedAction], wire_format: WireFormat) -> bytes:
    if wire_format is WireFormat.PICKLE:
        return pickle.dumps(actions)
    return _pack({"message": "actions", "timestamps": [a.timestamp for a in actions],
                  "timesteps": [a.timestep for a in actions]},
                 {"actions": torch.stack([a.action.detach().cpu() for a in actions])})
