"""Hostile messages for the policy server's tests: known attacks on it, as the bytes a client would send.

Most are built with `pickle` from objects whose `__reduce__` names the attack (`Reduce`); the ones
`pickle` cannot write from live objects (BUILD applied to a global, a dict keyed by a structure that
takes forever to hash) are assembled from opcodes. Nothing here hashes or builds the hostile object
itself, so building a payload is instant.
"""

import pickle
import random
import time

import numpy as np
from lerobot.async_inference.helpers import TimedObservation

PROTO_2 = b"\x80\x02"
STOP = b"."


class Reduce:
    """Pickles as `function(*args)`, then BUILD with `state` when given."""

    def __init__(self, function, args, state=None):
        self.function, self.args, self.state = function, args, state

    def __reduce__(self):
        return (self.function, self.args) if self.state is None else (self.function, self.args, self.state)


def numpy_reconstruct():
    from numpy._core.multiarray import _reconstruct

    return _reconstruct


def observation_pickle(observation: dict, step: int = 0, **fields) -> bytes:
    """A `TimedObservation` pickle as LeRobot's client writes it (`pickle.dumps`, default protocol)."""
    values = dict(timestamp=time.time(), timestep=step, observation=observation, must_go=True) | fields
    return pickle.dumps(TimedObservation(**values))


def opcodes_of(value) -> bytes:
    """The opcodes that push `value` (a protocol-2 pickle without its PROTO and STOP)."""
    data = pickle.dumps(value, protocol=2)
    assert data.startswith(PROTO_2) and data.endswith(STOP)
    return data[2:-1]


def global_opcode(module: str, name: str) -> bytes:
    return b"c" + f"{module}\n{name}\n".encode()


# 1. Memory corruption through numpy's constructors (one state value of an observation each).
def object_array_over_bytes():
    """A 0-d object array whose single "object pointer" is the bytes b'AAAAAAAA'."""
    return Reduce(np.ndarray, ((), np.dtype("O"), b"A" * 8))


def offset_past_the_buffer():
    """A float over an 8-byte buffer at an offset that overflows numpy's bounds check."""
    return Reduce(np.ndarray, ((), np.dtype("f8"), b"A" * 8, 2**63 - 4))


def negative_offset():
    """A float that starts 64 bytes before its buffer: heap memory read into the observation."""
    return Reduce(np.ndarray, ((), np.dtype("f8"), b"A" * 8, -64))


def hidden_object_field():
    """A structured dtype with an object field whose has-object flag is cleared in its pickled state,
    then an array of it over raw bytes: numpy takes b'AAAAAAAA' for an object pointer."""
    dtype = Reduce(np.dtype, ("V8", False, True), state=(3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 8, 1, 0))
    return Reduce(numpy_reconstruct(), (np.ndarray, (0,), b"b"), state=(1, (1,), dtype, False, b"A" * 8))


MEMORY_CORRUPTION = {
    "object_array_over_bytes": object_array_over_bytes,
    "offset_past_the_buffer": offset_past_the_buffer,
    "negative_offset": negative_offset,
    "hidden_object_field": hidden_object_field,
}


# 2. A freeze: a structure of 10**30 paths in under a kilobyte, shared through the memo.
def shared_nested_tuple(depth: int = 30, fan_out: int = 10):
    value = ()
    for _ in range(depth):
        value = (value,) * fan_out
    return value


def dict_keyed_by_shared_tuple() -> bytes:
    """{t: None} for `shared_nested_tuple()`: building it hashes t, which visits every path."""
    return PROTO_2 + b"}" + opcodes_of(shared_nested_tuple()) + b"N" + b"s" + STOP


# 3. BUILD on a global: `setattr` on a class or function of the server process.
def build_on_global(module: str, name: str, attributes: dict) -> bytes:
    """The global module.name with BUILD state (None, attributes): setattr(global, key, value) for each."""
    return PROTO_2 + global_opcode(module, name) + opcodes_of((None, attributes)) + b"b" + STOP


def mutations_of_globals():
    from collections import OrderedDict

    return {
        # Every later observation's get_observation() returns an empty OrderedDict.
        "TimedObservation": build_on_global(
            "lerobot.async_inference.helpers", "TimedObservation", {"get_observation": OrderedDict}
        ),
        # The server's own action pickles lose their fields (`__getstate__` gives an empty state).
        "TimedAction": build_on_global("lerobot.async_inference.helpers", "TimedAction", {"__getstate__": OrderedDict}),
        # `metadata` loses its default: every later tensor in a message fails to unpickle.
        "_rebuild_tensor_v2": build_on_global("torch._utils", "_rebuild_tensor_v2", {"__defaults__": ()}),
    }


# 4. Allocation from tiny messages.
def huge_bytearray(nbytes: int) -> bytes:
    """`bytearray(nbytes)`: a zero-filled allocation of nbytes from a ~40-byte pickle."""
    return pickle.dumps(Reduce(bytearray, (nbytes,)), protocol=4)


def huge_reconstructed_array(nbytes: int) -> bytes:
    """numpy's `_reconstruct(ndarray, (nbytes,), b'b')`: an nbytes allocation before any data is read."""
    return pickle.dumps(Reduce(numpy_reconstruct(), (np.ndarray, (nbytes,), b"b")), protocol=4)


def huge_ndarray(nbytes: int) -> bytes:
    return pickle.dumps(Reduce(np.ndarray, ((nbytes,), np.dtype("u1"))), protocol=4)


def shared_bytes_arrays(data_bytes: int, copies: int) -> bytes:
    """`copies` arrays of one memo-shared bytes object of `data_bytes`: copies x data_bytes built from one
    (big-endian, so that numpy copies the bytes into each array rather than pointing into them)."""
    data = b"\x01" * data_bytes
    dtype = np.dtype(">u2")
    return pickle.dumps(
        [Reduce(numpy_reconstruct(), (np.ndarray, (0,), b"b"), state=(1, (data_bytes // 2,), dtype, False, data))
         for _ in range(copies)],
        protocol=4,
    )


# 5. A dict whose int keys all hash alike: building it takes time quadratic in its size.
def colliding_int_keys(count: int) -> bytes:
    modulus = 2**61 - 1  # hash(k * modulus) == 0 for every int k
    items = b"".join(b"\x8a" + bytes([len(key)]) + key + b"N" for key in (
        (k * modulus).to_bytes(((k * modulus).bit_length() + 8) // 8, "little", signed=True) for k in range(1, count + 1)
    ))
    return PROTO_2 + b"}(" + items + b"u" + STOP


# The fuzz test's mutations of a valid message.
def mutations(data: bytes, count: int, seed: int):
    """`count` random mutations of `data`: byte flips, truncations, insertions and repeated slices."""
    rng = random.Random(seed)
    for _ in range(count):
        mutated = bytearray(data)
        kind = rng.choice(("flip", "truncate", "insert", "repeat"))
        if kind == "flip":
            for _ in range(rng.randint(1, 4)):
                mutated[rng.randrange(len(mutated))] = rng.randrange(256)
        elif kind == "truncate":
            del mutated[rng.randrange(1, len(mutated)):]
        elif kind == "insert":
            at = rng.randrange(len(mutated))
            mutated[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        else:
            start = rng.randrange(len(mutated))
            piece = mutated[start:start + rng.randint(1, 32)]
            at = rng.randrange(len(mutated))
            mutated[at:at] = piece * rng.randint(1, 4)
        yield kind, bytes(mutated)
