"""Decoding LeRobot's async-inference messages from client pickles without trusting the bytes.

LeRobot's policy server and robot client exchange pickles (`lerobot/async_inference`), and
`pickle.loads` runs whatever callable a pickle names; even an allow-list of globals
(`Unpickler.find_class`) leaves numpy's array constructors, which read and dereference memory the
pickle points them at, and BUILD, which sets attributes on any object, classes and functions
included. `loads` runs the pickle on `PickleMachine` with the constructors below and nothing else:

- LeRobot's message dataclasses (`TimedObservation`, `TimedAction`, `RemotePolicyConfig`,
  `PolicyFeature`) with their fields type-checked, and `FeatureType` (`protocol_types`);
- numpy arrays and scalars of bool and numeric dtypes, and torch tensors, rebuilt from checked
  (shape, dtype, bytes) (`array_constructors`);
- dicts, lists, tuples, str, bytes, numbers, and `OrderedDict`, `set`, `frozenset`, `complex`,
  `bytearray` as `pickle` writes them (below).

Anything else raises `RefusedMessage` (a `pickle.UnpicklingError`) before it is built, as does a
message past its `DecodeLimits` (its CPU time included) and one that reaches anything but an atom
twice; every other failure while decoding is raised as `RefusedMessage` too.
"""

import io
import time
from collections import OrderedDict

from lerobot_kanweflow.serving import array_constructors, protocol_types
from lerobot_kanweflow.serving.limits import DecodeLimits
from lerobot_kanweflow.serving.pickle_machine import (
    Budget,
    Constructor,
    PickleMachine,
    RefusedMessage,
    describe,
    expect_args,
)

__all__ = ["RefusedMessage", "loads"]


def _set_from_list(cls):
    def call(machine, args):
        if not args:
            return cls()
        (items,) = expect_args(args, 1, cls.__name__)
        if type(items) is not list:
            raise RefusedMessage(f"{cls.__name__} is unpickled from a list, got {describe(items)}")
        return cls(machine.set_elements(items, cls.__name__))

    return call


def _complex(machine, args):
    real, imag = expect_args(args, 2, "complex")
    if type(real) not in (int, float) or type(imag) not in (int, float):
        raise RefusedMessage("complex is unpickled from two numbers")
    return complex(real, imag)


def _bytearray(machine, args):
    if not args:
        return bytearray()
    (data,) = expect_args(args, 1, "bytearray")
    if type(data) is not bytes:
        raise RefusedMessage(f"bytearray is unpickled from bytes, got {describe(data)}")
    machine.budget.charge(len(data), "a bytearray")
    return bytearray(data)


def _empty_bytes(machine, args):
    expect_args(args, 0, "bytes")  # protocol 2 writes b"" as bytes(); other bytes as _codecs.encode
    return b""


def _latin1_encode(machine, args):
    text, encoding = expect_args(args, 2, "_codecs.encode")
    if type(text) is not str or type(encoding) is not str or encoding not in ("latin1", "latin-1"):
        raise RefusedMessage("_codecs.encode is unpickled as protocol 2 writes bytes: (str, 'latin1')")
    machine.budget.charge(len(text), "bytes")
    return text.encode("latin1")


def _ordered_dict(machine, args):
    expect_args(args, 0, "OrderedDict")  # its items follow as SETITEMS
    return OrderedDict()


BUILTIN_CONSTRUCTORS = {
    **{
        (module, name): Constructor(name, call=call)
        # Protocol 2 names the builtins module `__builtin__`.
        for module in ("builtins", "__builtin__")
        for name, call in {
            "set": _set_from_list(set),
            "frozenset": _set_from_list(frozenset),
            "complex": _complex,
            "bytearray": _bytearray,
            "bytes": _empty_bytes,
        }.items()
    },
    ("_codecs", "encode"): Constructor("_codecs.encode", call=_latin1_encode),
    ("collections", "OrderedDict"): Constructor("collections.OrderedDict", call=_ordered_dict),
}
CONSTRUCTORS = {**BUILTIN_CONSTRUCTORS, **array_constructors.CONSTRUCTORS, **protocol_types.CONSTRUCTORS}
# Immutable values a message may reach more than once: enum members are singletons, and numpy scalars
# are copied by value wherever they go.
SHAREABLE_TYPES = frozenset({*protocol_types.SHAREABLE_TYPES, *array_constructors.SCALAR_TYPES})


def loads(data: bytes, limits: DecodeLimits | None = None):
    """The message `data` pickles, built only from LeRobot's protocol types within `limits`.

    Raises `RefusedMessage` for anything else, and for every failure while decoding (a `MemoryError`
    included): the caller answers the client and goes on serving.
    """
    limits = limits or DecodeLimits()
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise RefusedMessage(f"a message is bytes, got {describe(data)}")
    budget = Budget(
        limits.allocation_budget(len(data)),
        limits.max_entries,
        time.thread_time() + limits.max_cpu_s,
        limits.max_cpu_s,
    )
    machine = PickleMachine(
        CONSTRUCTORS, limits, budget, protocol_types.FIELDED_TYPES, shareable_types=SHAREABLE_TYPES
    )
    try:
        return machine.load(io.BytesIO(data))
    except RefusedMessage:
        raise
    except Exception as error:  # genops' ValueError for a malformed stream, IndexError for a short stack, ...
        raise RefusedMessage(f"not a valid message ({type(error).__name__}: {str(error)[:200]})") from error
