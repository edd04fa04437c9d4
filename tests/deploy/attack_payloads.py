"""Hostile messages for the policy server's tests: known attacks on it, as the bytes a client would send.

Most are built with `pickle` from objects whose `__reduce__` names the attack (`Reduce`); the ones
`pickle` cannot write from live objects (BUILD applied to a global, a dict keyed by a structure that
takes forever to hash) are assembled from opcodes. Nothing here hashes or builds the hostile object
itself, so building a payload is instant.
"""

import math
import pickle
import random
import time
from collections import OrderedDict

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
    values = {
        "timestamp": time.time(),
        "timestep": step,
        "observation": observation,
        "must_go": True,
    } | fields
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
    dtype = Reduce(
        np.dtype, ("V8", False, True), state=(3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 8, 1, 0)
    )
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
    return {
        # Every later observation's get_observation() returns an empty OrderedDict.
        "TimedObservation": build_on_global(
            "lerobot.async_inference.helpers", "TimedObservation", {"get_observation": OrderedDict}
        ),
        # The server's own action pickles lose their fields (`__getstate__` gives an empty state).
        "TimedAction": build_on_global(
            "lerobot.async_inference.helpers", "TimedAction", {"__getstate__": OrderedDict}
        ),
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
        [
            Reduce(
                numpy_reconstruct(),
                (np.ndarray, (0,), b"b"),
                state=(1, (data_bytes // 2,), dtype, False, data),
            )
            for _ in range(copies)
        ],
        protocol=4,
    )


# 5. A dict whose int keys all hash alike: building it takes time quadratic in its size.
def colliding_int_keys(count: int) -> bytes:
    modulus = 2**61 - 1  # hash(k * modulus) == 0 for every int k
    items = b"".join(
        b"\x8a" + bytes([len(key)]) + key + b"N"
        for key in (
            (k * modulus).to_bytes(((k * modulus).bit_length() + 8) // 8, "little", signed=True)
            for k in range(1, count + 1)
        )
    )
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
            del mutated[rng.randrange(1, len(mutated)) :]
        elif kind == "insert":
            at = rng.randrange(len(mutated))
            mutated[at:at] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        else:
            start = rng.randrange(len(mutated))
            piece = mutated[start : start + rng.randint(1, 32)]
            at = rng.randrange(len(mutated))
            mutated[at:at] = piece * rng.randint(1, 4)
        yield kind, bytes(mutated)


# 6. Expansion after decoding: what numpy, torch or LeRobot's frame builder would make of a small message.
def zero_stride_tensor(rows: int = 1 << 25, cols: int = 3):
    """A (rows, cols) float32 tensor with stride (0, 0) over a storage of one element: a few hundred bytes
    that become rows x cols x 4 bytes wherever the tensor is copied."""
    import torch

    return Reduce(
        torch._utils._rebuild_tensor_v2,
        (torch.zeros(1)._typed_storage(), 0, (rows, cols), (0, 0), False, OrderedDict()),
    )


def strided_tensor(storage_elements: int, size: tuple, stride: tuple, offset: int = 0):
    import torch

    return Reduce(
        torch._utils._rebuild_tensor_v2,
        (torch.arange(float(storage_elements))._typed_storage(), offset, size, stride, False, OrderedDict()),
    )


def shared_nested_list(depth: int = 13, fan_out: int = 10) -> list:
    """A list of `fan_out` references to the level below, `depth` deep: fan_out**depth paths, one object
    per level in the pickle (its memo)."""
    value: list = []
    for _ in range(depth):
        value = [value] * fan_out
    return value


def cpu_heavy_stream(nbytes: int) -> bytes:
    """NONE, POP, NONE, POP, ...: nbytes of opcodes that each build nothing, decoded one at a time."""
    return PROTO_2 + b"N0" * (nbytes // 2) + b"N" + STOP


def string_of(nbytes: int) -> bytes:
    """A pickled str of nbytes of UTF-8, one 4-byte character among ASCII: the str takes 4 bytes per character."""
    text = "\U0001f600" + "a" * (nbytes - 4)
    return PROTO_2 + b"\x8d" + len(text.encode()).to_bytes(8, "little") + text.encode() + STOP


# The structure-aware fuzz: valid messages whose values are mutated.
FUZZ_DTYPES = ["i1", "f2", "?", "c8", ">f4", "f8", "i8", "u2"]


def mutated_observations(
    valid: dict, state_names: list[str], cloud_shape: tuple[int, int], count: int, seed: int
):
    """`count` mutations of the observation `valid` (state scalars at `state_names`, a `pointcloud` of
    `cloud_shape`), each one value changed as an attacker would change it: sharing through the memo,
    tensor strides, array sizes and dtypes, missing, renamed or extra keys, values of other types.

    Yields (kind, must_be_refused, observation dict): must_be_refused is True where the checkpoint cannot
    take the observation, False where it is still valid (an extra key, a float64 cloud, ...).
    """
    rng = random.Random(seed)
    points, dims = cloud_shape

    def some_key():
        return rng.choice([rng.choice(state_names), "pointcloud", "extra"])

    def sharing():
        key = some_key()
        shared = rng.choice(
            [
                lambda: shared_nested_list(rng.randint(2, 13), rng.randint(2, 10)),
                lambda: [valid["pointcloud"]] * rng.randint(2, 50),
                lambda: {"a": (shared := list(range(8))), "b": shared},
            ]
        )()
        if rng.random() < 0.3:  # the very array of the cloud, under a second key
            return True, {**valid, "pointcloud": (cloud := valid["pointcloud"].copy()), "extra": cloud}
        return True, {**valid, key: shared}

    def stride():
        elements = rng.choice([1, 4, points * dims])
        size = rng.choice([(points, dims), (elements,), (rng.randint(0, 1 << 20), dims), (1 << 16, 1 << 8)])
        step = tuple(rng.choice([0, 1, dims]) for _ in size)
        extent = sum((n - 1) * s for n, s in zip(size, step, strict=True)) + 1 if all(size) else 0
        if extent > elements:  # a view beyond the storage: refused by the long-standing check
            step = (0,) * len(size)
        # A tensor is never a state value or a cloud, and one of more elements than its storage is refused
        # wherever it is: only a tensor under an extra key that fits its storage is valid.
        key = some_key()
        fits = math.prod(size) <= elements
        return not (key == "extra" and fits), {**valid, key: strided_tensor(elements, size, step)}

    def size():
        shape = rng.choice(
            [
                (0, dims),
                (1, dims),
                (points - 1, dims),
                (points + 1, dims),
                (4 * points, dims),
                (1 << 16, dims),
                (points,),
                (points, dims, 1),
                (points, 6 if dims == 3 else 3),
                (points * dims,),
            ]
        )
        return True, {**valid, "pointcloud": np.zeros(shape, dtype=np.float32)}

    def dtype():
        typestr = rng.choice(FUZZ_DTYPES)
        if rng.random() < 0.5:
            # numpy pickles an array's bytes in its own byte order and the decoder builds it in the native one.
            native = np.dtype(typestr).newbyteorder("=")
            return native not in (np.float32, np.float64), {
                **valid,
                "pointcloud": valid["pointcloud"].astype(typestr),
            }
        value = np.array(1, dtype=typestr)[()] if rng.random() < 0.5 else np.ones(3, dtype=typestr)
        refused = not isinstance(value, np.generic) or value.dtype.kind not in "iuf"
        return refused, {**valid, rng.choice(state_names): value}

    def names():
        mutated = dict(valid)
        kind = rng.randrange(5)
        if kind == 0:
            del mutated[rng.choice([*state_names, "pointcloud"])]
            return True, mutated
        if kind == 1:
            name = rng.choice(state_names)
            mutated[name + ".renamed"] = mutated.pop(name)
            return True, mutated
        if kind == 2:
            mutated |= {f"extra_{i}": float(i) for i in range(rng.randint(1, 1000))}
            return False, mutated
        if kind == 3:
            mutated[rng.choice(state_names)] = rng.choice(
                ["0.5", None, True, [0.5], (0.5,), {"v": 0.5}, b"\x00"]
            )
            return True, mutated
        mutated[rng.choice(state_names)] = rng.choice([2**70, -(2**63), 1e308, float("nan")])
        return False, mutated

    mutators = {"sharing": sharing, "stride": stride, "size": size, "dtype": dtype, "names": names}
    for _ in range(count):
        kind = rng.choice(sorted(mutators))
        refused, observation = mutators[kind]()
        yield kind, refused, observation
