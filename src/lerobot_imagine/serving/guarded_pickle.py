"""Reading the pickles of LeRobot's async-inference protocol without running code from them.

LeRobot 0.6.1's robot client and policy server exchange pickled objects (huggingface/lerobot#3047):
a ``RemotePolicyConfig`` and ``TimedObservation`` s from the robot, lists of ``TimedAction`` from
the server.  ``pickle.loads`` on such bytes runs whatever callable the pickle names.  Here a pickle
is read as Python's documentation recommends ("Restricting Globals"), in two steps:

1. its opcodes are read without executing any (``pickletools.genops``, the stack followed as
   ``pickletools`` describes each opcode) and every global it names (``GLOBAL``, ``INST``,
   ``STACK_GLOBAL``) is checked against an allow-list; a pickle naming anything else, naming a
   global in a way that cannot be read statically, using the opcodes that reach objects outside
   the pickle (extension registry, persistent ids), or nesting values deeper than
   :data:`MAX_NESTING` is refused before a single object is built;
2. only then is it unpickled, by an unpickler whose ``find_class`` returns allow-listed objects
   only (the check that holds even if step 1 missed something).

The allow-lists admit exactly the protocol's classes and the array rebuilders they need:

- :data:`REQUEST_GLOBALS` (what a server reads from a robot client): ``RemotePolicyConfig``,
  ``TimedObservation``, ``PolicyFeature`` and ``FeatureType``, NumPy's array and scalar rebuilders,
  torch's tensor rebuilders;
- :data:`ACTION_GLOBALS` (what a robot client reads from a server): ``TimedAction`` and torch's
  tensor rebuilders.

The rebuilders are admitted as guarded versions: torch's ``_load_from_bytes`` (which calls
``torch.load(weights_only=False)`` on bytes inside the pickle, a gadget of its own) is replaced by
``torch.load(weights_only=True, map_location="cpu")``; a tensor may not view more elements than its
storage holds (no zero-stride blow-up) nor carry hooks; NumPy's ``_reconstruct`` only starts an
empty array, as NumPy's own pickles do; NumPy scalars are numbers or booleans.  What a pickle
builds is therefore made of plain containers, numbers, strings, bytes, arrays and the protocol's
dataclasses, never bigger than a small multiple of its own size; whether their fields make sense
is the reader's to check (:mod:`lerobot_imagine.serving.wire`).
"""

import io
import math
import pickle  # nosec: only ever through GuardedUnpickler, after check_opcodes
import pickletools
from collections import OrderedDict
from collections.abc import Mapping

import numpy as np
import torch
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature

#: NumPy dtype kinds an array or scalar from the network may have: booleans, integers, floats.
NUMERIC_KINDS = frozenset("biuf")

#: The widest NumPy scalar admitted, in bytes (longdouble).
MAX_SCALAR_BYTES = 16

#: Opcodes that push a string whose value genops reports (operands of ``STACK_GLOBAL``).
STRING_OPCODES = frozenset({"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE"})

#: Opcodes that store the top of the stack in the memo, without changing the stack.
MEMO_PUT_OPCODES = frozenset({"PUT", "BINPUT", "LONG_BINPUT"})

#: Opcodes that push a memo entry.
MEMO_GET_OPCODES = frozenset({"GET", "BINGET", "LONG_BINGET"})

#: Opcodes that put what they take into the first item they take, and leave that item.
IN_PLACE_OPCODES = frozenset({"APPEND", "APPENDS", "SETITEM", "SETITEMS", "ADDITEMS", "BUILD"})

#: How deeply what a pickle builds may nest (the protocol's messages nest less than 10 deep).
MAX_NESTING = 100

_MARK, _UNKNOWN = object(), object()

#: Opcodes that reach objects outside the pickle: copyreg's extension registry, persistent ids.
REFUSED_OPCODES = frozenset({"EXT1", "EXT2", "EXT4", "PERSID", "BINPERSID"})


class GuardedPickleError(ValueError):
    """A pickle refused, naming why."""


def _refused_global(module: str, name: str, admitted: Mapping) -> GuardedPickleError:
    return GuardedPickleError(
        f"the pickle names {module}.{name}, which is not one of the protocol's classes or array rebuilders "
        f"(admitted: {', '.join(sorted(f'{m}.{n}' for m, n in admitted))})")


# ---- guarded rebuilders -------------------------------------------------------------------------

def _storage_from_bytes(data: bytes):
    """``torch.storage._load_from_bytes`` without its ``weights_only=False``: torch's own restricted
    loader, on the CPU whatever device the bytes name."""
    if not isinstance(data, bytes):
        raise GuardedPickleError(f"a torch storage must be rebuilt from bytes, got {type(data).__name__}")
    try:
        storage = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except Exception as error:
        raise GuardedPickleError(f"a torch storage in the pickle does not load with weights_only=True "
                                 f"({type(error).__name__}: {str(error)[:200]})") from None
    if not isinstance(storage, torch.storage.TypedStorage):
        raise GuardedPickleError(f"torch storage bytes held a {type(storage).__name__}, not a storage")
    return storage


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _rebuild_tensor(storage, storage_offset, size, stride, requires_grad, backward_hooks, metadata=None):
    """``torch._utils._rebuild_tensor_v2`` for a tensor that views at most its storage's elements
    and carries no hooks or metadata."""
    if not isinstance(storage, torch.storage.TypedStorage):
        raise GuardedPickleError(f"a tensor must be rebuilt over a torch storage, got {type(storage).__name__}")
    shape_ok = isinstance(size, tuple) and isinstance(stride, tuple) and len(size) == len(stride)
    if not (shape_ok and all(_is_int(v) and v >= 0 for v in (*size, *stride)) and _is_int(storage_offset)):
        raise GuardedPickleError("a tensor's size, stride and offset must be non-negative integers")
    if math.prod(size) > storage._size():
        raise GuardedPickleError(f"a tensor of shape {size} views more elements than its storage's "
                                 f"{storage._size()}")
    if backward_hooks or metadata or not isinstance(requires_grad, bool):
        raise GuardedPickleError("a tensor from the network carries no backward hooks or metadata")
    return torch._utils._rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, OrderedDict())


def _numeric_dtype(dtype) -> np.dtype:
    if not isinstance(dtype, np.dtype) or dtype.kind not in NUMERIC_KINDS or dtype.subdtype is not None:
        raise GuardedPickleError(f"an array or scalar from the network holds booleans or numbers, got dtype "
                                 f"{dtype!r}"[:300])
    return dtype


def _reconstruct(subtype, shape, dtype):
    """NumPy's ``_reconstruct``, which its pickles call only to start an empty ndarray that the next
    opcode fills (``ndarray.__setstate__`` checks the data against the shape)."""
    if subtype is not np.ndarray or shape != (0,):
        raise GuardedPickleError("a NumPy array is rebuilt empty, as NumPy pickles it")
    return np.ndarray.__new__(np.ndarray, (0,), dtype)


def _scalar(dtype, data=None):
    """A NumPy scalar of a numeric dtype (``numpy.float32(0.5)`` pickles through this)."""
    dtype = _numeric_dtype(dtype)
    if dtype.itemsize > MAX_SCALAR_BYTES or not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise GuardedPickleError(f"a NumPy {dtype} scalar must come with its {dtype.itemsize} bytes")
    return np.frombuffer(data, dtype=dtype)[0]


def _frombuffer(buffer, dtype, shape, order):
    """NumPy's ``_frombuffer`` (its protocol-5 pickles): a numeric array over the pickle's bytes."""
    dtype = _numeric_dtype(dtype)
    if not isinstance(buffer, (bytes, bytearray)) or not isinstance(shape, tuple) or order not in ("C", "F"):
        raise GuardedPickleError("a protocol-5 NumPy array is rebuilt from bytes, a shape and an order")
    return np.frombuffer(buffer, dtype=dtype).reshape(shape, order=order)


NUMPY_GLOBALS = {
    **{(module, "_reconstruct"): _reconstruct for module in ("numpy._core.multiarray", "numpy.core.multiarray")},
    **{(module, "scalar"): _scalar for module in ("numpy._core.multiarray", "numpy.core.multiarray")},
    **{(module, "_frombuffer"): _frombuffer for module in ("numpy._core.numeric", "numpy.core.numeric")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
}

TORCH_GLOBALS = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
    ("collections", "OrderedDict"): OrderedDict,
}


def _protocol_classes(*classes) -> dict:
    return {(cls.__module__, cls.__qualname__): cls for cls in classes}


#: What a policy server reads from a robot client.
REQUEST_GLOBALS = {
    **_protocol_classes(RemotePolicyConfig, TimedObservation, PolicyFeature, FeatureType),
    **NUMPY_GLOBALS,
    **TORCH_GLOBALS,
}

#: What a robot client reads from a policy server.
ACTION_GLOBALS = {**_protocol_classes(TimedAction), **TORCH_GLOBALS}


# ---- the two steps ------------------------------------------------------------------------------

def _stack_effect(opcode) -> tuple[bool, int]:
    """Whether ``opcode`` takes the items above the last mark (and the mark), and how many items
    it takes below them (all it takes, for the others)."""
    before = opcode.stack_before
    if pickletools.markobject in before:
        return True, before.index(pickletools.markobject)
    return False, len(before)


STACK_EFFECTS = {opcode.name: _stack_effect(opcode) for opcode in pickletools.opcodes}


def check_opcodes(data: bytes, admitted: Mapping) -> None:
    """Step 1: refuse ``data`` unless every global it names is in ``admitted`` and it nests values
    at most :data:`MAX_NESTING` deep, reading its opcodes without executing them.

    The pickle machine's stack is followed as ``pickletools`` describes each opcode's effect, each
    item as (how deeply it nests, its value if a string).  ``STACK_GLOBAL`` takes its module and
    name from the stack: they must be strings the pickle wrote (directly or through the memo).
    The nesting is counted because CPython hashes a tuple by recursing in C: a dictionary key of a
    million nested tuples (a one-megabyte pickle) crashes the process."""
    memo: dict[int, tuple[int, object]] = {}
    stack: list = []  # (nesting, value or _UNKNOWN) per item, _MARK for a mark
    marks: list[int] = []  # where the marks are in the stack
    try:
        for opcode, arg, _position in pickletools.genops(data):
            name = opcode.name
            if name in REFUSED_OPCODES:
                raise GuardedPickleError(f"the pickle uses {name}, which reaches objects outside it")
            if name in ("GLOBAL", "INST"):
                module, _, attribute = arg.partition(" ")
                if (module, attribute) not in admitted:
                    raise _refused_global(module, attribute, admitted)
            if name == "POP" and marks and marks[-1] == len(stack) - 1:
                del stack[marks.pop():]
                continue
            if name in MEMO_PUT_OPCODES:
                if not stack or (marks and marks[-1] == len(stack) - 1):
                    raise GuardedPickleError(f"the pickle's {name} has nothing to store")
                memo[arg] = stack[-1]
                continue
            takes_mark, count = STACK_EFFECTS[name]
            above = []
            if takes_mark:
                if not marks:
                    raise GuardedPickleError(f"the pickle's {name} has no mark to take")
                at = marks.pop()
                above = stack[at + 1:]
                del stack[at:]
            if count > len(stack) - (marks[-1] + 1 if marks else 0):
                raise GuardedPickleError(f"the pickle's {name} takes more than the stack holds")
            consumed = [*stack[len(stack) - count:], *above]
            del stack[len(stack) - count:]
            if name == "STACK_GLOBAL":
                (_, module), (_, attribute) = consumed
                if not (isinstance(module, str) and isinstance(attribute, str)):
                    raise GuardedPickleError("the pickle names a global whose module and name are not strings it "
                                             "wrote")
                if (module, attribute) not in admitted:
                    raise _refused_global(module, attribute, admitted)
            if name == "MARK":
                marks.append(len(stack))
                stack.append(_MARK)
            elif name == "MEMOIZE":
                memo[len(memo)] = consumed[0]
                stack.append(consumed[0])
            elif name in MEMO_GET_OPCODES:
                if arg not in memo:
                    raise GuardedPickleError(f"the pickle's {name} reads memo entry {arg}, never stored")
                stack.append(memo[arg])
            elif name == "DUP":
                stack += consumed * 2
            elif opcode.stack_after:
                if name in IN_PLACE_OPCODES:
                    depth = max([consumed[0][0], *(d + 1 for d, _ in consumed[1:])])
                else:
                    depth = 1 + max((d for d, _ in consumed), default=-1)
                if depth > MAX_NESTING:
                    raise GuardedPickleError(f"the pickle nests values more than {MAX_NESTING} deep")
                stack.append((depth, arg if name in STRING_OPCODES else _UNKNOWN))
    except GuardedPickleError:
        raise
    except Exception as error:  # genops on truncated or malformed bytes
        raise GuardedPickleError(f"not a well-formed pickle ({type(error).__name__}: {str(error)[:200]})") from None


class GuardedUnpickler(pickle.Unpickler):
    """Step 2: an unpickler that finds only ``admitted`` globals."""

    def __init__(self, data: bytes, admitted: Mapping):
        super().__init__(io.BytesIO(data))
        self.admitted = admitted

    def find_class(self, module: str, name: str):
        try:
            return self.admitted[(module, name)]
        except KeyError:
            raise _refused_global(module, name, self.admitted) from None

    def persistent_load(self, pid):
        raise GuardedPickleError("the pickle refers to a persistent object outside it")


def guarded_loads(data: bytes, admitted: Mapping):
    """The object ``data`` pickles, if it names only ``admitted`` globals; else
    :class:`GuardedPickleError`, raised before any object is built."""
    check_opcodes(data, admitted)
    try:
        return GuardedUnpickler(data, admitted).load()
    except GuardedPickleError:
        raise
    except Exception as error:  # admitted rebuilders given arguments they refuse, truncated data, ...
        raise GuardedPickleError(f"does not unpickle ({type(error).__name__}: {str(error)[:200]})") from None
