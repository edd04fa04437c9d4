"""The server's decoder: LeRobot's async-inference messages load as with `pickle`; nothing else runs, and
hostile messages are refused before they build anything harmful."""

import os
import pickle
import subprocess
import time

import attack_payloads as payloads
import numpy as np
import pytest
import torch

from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_kanweflow.serving import restricted_pickle

PROTOCOLS = range(2, pickle.HIGHEST_PROTOCOL + 1)


def observation_message():
    raw = {
        "shoulder_pan.pos": 1.5,
        "gripper.pos": np.float32(0.25),
        "front": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
        "front_depth": np.array([[[0], [1200]], [[65535], [7]]], dtype=np.uint16),
        "pointcloud": np.linspace(-1, 1, 12, dtype=np.float32).reshape(4, 3),
        "mask": np.array([True, False]),
        "extra": torch.arange(3.0),
        "task": "pick up the cube",
    }
    return TimedObservation(timestamp=time.time(), timestep=7, observation=raw, must_go=True)


def assert_same(a, b):
    assert type(a) is type(b)
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif hasattr(a, "__dict__"):
        assert_same(vars(a), vars(b))
    else:
        assert a == b


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_the_protocol_messages_load_as_with_pickle(protocol):
    features = hw_to_dataset_features(
        {"shoulder_pan.pos": float, "front": (2, 3, 3), "front_depth": (2, 2, 1)},
        "observation",
        use_video=False,
    )
    features["typed"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 2, 3))
    messages = [
        observation_message(),
        RemotePolicyConfig("kanweflow", "user/checkpoint", features, 3, "cpu", {"a": "b"}),
        [TimedAction(timestamp=1.0, timestep=i, action=torch.randn(4)) for i in range(3)],
        {
            "set": {1, 2},
            "frozen": frozenset({"x"}),
            "complex": 1 + 2j,
            "bytes": b"\x00\xff",
            "array": bytearray(b"ab"),
        },
    ]
    for message in messages:
        data = pickle.dumps(message, protocol=protocol)
        assert_same(restricted_pickle.loads(data), pickle.loads(data))


class RunsCommand:
    def __init__(self, function, *args):
        self.call = (function, args)

    def __reduce__(self):
        return self.call


class TensorStorageTrojan:
    """A 'tensor storage' whose bytes are a pickle that runs code (torch loads storages with full pickle)."""

    def __init__(self, inner: bytes):
        self.inner = inner

    def __reduce__(self):
        return torch.storage._load_from_bytes, (self.inner,)


# torch's weights_only loader warns about the protocol of the trojan's inner pickle before refusing it.
@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_pickles_that_would_run_code_are_refused(tmp_path):
    marker = tmp_path / "code_ran"
    command = f"touch {marker}"
    attacks = [
        RunsCommand(os.system, command),
        RunsCommand(subprocess.call, ["touch", str(marker)]),
        RunsCommand(eval, f"open({str(marker)!r}, 'w')"),
        RunsCommand(exec, f"open({str(marker)!r}, 'w')"),
        TensorStorageTrojan(pickle.dumps(RunsCommand(os.system, command))),
        # Hidden inside an allowed message.
        TimedObservation(timestamp=0.0, timestep=0, observation={"front": RunsCommand(os.system, command)}),
    ]
    for attack in attacks:
        for protocol in PROTOCOLS:
            with pytest.raises(pickle.UnpicklingError):
                restricted_pickle.loads(pickle.dumps(attack, protocol=protocol))
    assert not marker.exists()
    # The same bytes do run code with plain pickle: the attacks are real.
    pickle.loads(pickle.dumps(attacks[0]))
    assert marker.exists()


def test_classes_outside_the_protocol_are_refused():
    from lerobot.configs.default import WandBConfig

    with pytest.raises(pickle.UnpicklingError, match="WandBConfig"):
        restricted_pickle.loads(pickle.dumps(WandBConfig()))


# Hostile messages: the decoder refuses each before it builds anything harmful.


def limits(**overrides):
    from lerobot_kanweflow.serving.limits import DecodeLimits

    return DecodeLimits(**overrides)


def refused(data: bytes, **limit_overrides) -> str:
    with pytest.raises(restricted_pickle.RefusedMessage) as error:
        restricted_pickle.loads(data, limits(**limit_overrides))
    return str(error.value)


def watch_numpy_constructors(monkeypatch) -> list[str]:
    """numpy's array constructors replaced by recorders; returns the names of those reached."""
    from numpy._core import multiarray, numeric

    calls = []

    def recorder(name):
        def record(*args, **kwargs):
            calls.append(name)
            raise AssertionError(f"numpy's {name} was reached")

        return record

    for module, name in [
        (np, "ndarray"),
        (np, "frombuffer"),
        (np, "empty"),
        (multiarray, "_reconstruct"),
        (multiarray, "scalar"),
        (numeric, "_frombuffer"),
    ]:
        monkeypatch.setattr(module, name, recorder(name))
    return calls


@pytest.mark.parametrize("name", sorted(payloads.MEMORY_CORRUPTION))
def test_crashing_arrays_are_refused_before_numpy_builds_anything(name, monkeypatch):
    """The payloads that made the server crash (SIGSEGV) or read heap memory: refused with no call to
    numpy's array constructors, so no array over the attacker's bytes (or dtype) ever exists."""
    data = payloads.observation_pickle({"state": payloads.MEMORY_CORRUPTION[name]()})
    reached = watch_numpy_constructors(monkeypatch)
    message = refused(data)
    assert reached == [], reached
    assert "numpy" in message


@pytest.mark.parametrize("target", ["TimedObservation", "TimedAction", "_rebuild_tensor_v2"])
def test_build_on_a_global_is_refused_and_changes_nothing(target):
    before = {
        name: vars(cls).copy()
        for name, cls in (("TimedObservation", TimedObservation), ("TimedAction", TimedAction))
    }
    defaults = torch._utils._rebuild_tensor_v2.__defaults__
    assert "BUILD" in refused(payloads.mutations_of_globals()[target])
    assert {
        name: vars(cls)
        for name, cls in (("TimedObservation", TimedObservation), ("TimedAction", TimedAction))
    } == before
    assert torch._utils._rebuild_tensor_v2.__defaults__ == defaults
    # BUILD twice on one message, or on a finished one, is refused too.
    twice = pickle.dumps(TimedAction(timestamp=0.0, timestep=0, action=torch.zeros(1)), protocol=2)
    assert twice.endswith(b"b.")
    assert "BUILD" in refused(twice[:-1] + pickle.dumps({}, protocol=2)[2:-1] + b"b.")


def test_keys_are_atomic_so_hashing_cannot_freeze():
    """The 761-byte freeze (a memo-shared tuple of 10**30 paths as a dict key) is refused before it is
    hashed, as is any key or set element that is not a str, 64-bit int, float, bool or None."""
    assert "dict key" in refused(payloads.dict_keyed_by_shared_tuple())  # refused before it is hashed
    for key in [(1, 2), frozenset({1}), 2**64, b"bytes", np.int64(3)]:
        assert "dict key" in refused(pickle.dumps({key: 0}))
        assert "set element" in refused(pickle.dumps({key}))
    # The message types' own fields keep a tuple out of places the server hashes (timesteps go in sets).
    assert "timestep" in refused(payloads.observation_pickle({}, step=payloads.shared_nested_tuple()))


def test_dict_and_set_entries_are_bounded():
    """Per container (colliding keys cost quadratic time in one) and per message."""
    assert refused(pickle.dumps(dict.fromkeys(range(20_000))), max_entries_per_container=1024).count("1024")
    assert "max_entries_per_container" in refused(pickle.dumps(set(range(2000))))
    assert "max_entries_per_container" in refused(pickle.dumps(frozenset(range(2000))))
    many_small = pickle.dumps([dict.fromkeys(range(100)) for _ in range(50)])
    assert "--decode.max_entries" in refused(many_small, max_entries=2000)
    assert len(restricted_pickle.loads(many_small)) == 50
    assert "dict key" in refused(
        payloads.colliding_int_keys(20_000)
    )  # refused at the first key, none inserted


def test_allocation_is_bounded_by_the_message_size():
    """A message cannot build objects of more than allocation_ratio x its size (or min_allocation_bytes),
    counted before each allocation: tiny pickles asking for huge arrays and one bytes object shared by
    many arrays are refused, with little memory taken while refusing."""
    import tracemalloc

    hostile = [
        payloads.huge_bytearray(2 << 30),
        payloads.huge_reconstructed_array(16 << 30),
        payloads.huge_ndarray(16 << 30),
        payloads.shared_bytes_arrays(100_000, 2000),
    ]
    decode_limits = limits()
    for data in hostile:
        tracemalloc.start()
        try:
            with pytest.raises(restricted_pickle.RefusedMessage):
                restricted_pickle.loads(data, decode_limits)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert peak < 2 * decode_limits.allocation_budget(len(data)), (len(data), peak)
    # A large array of real data is within the budget of its own message.
    big = pickle.dumps({"image": np.ones((480, 640, 3), dtype=np.uint8)})
    assert restricted_pickle.loads(big, limits(min_allocation_bytes=1))["image"].shape == (480, 640, 3)
    assert "allocation" in refused(big, min_allocation_bytes=1, allocation_ratio=1.5)
    assert "allocation" in refused(big, max_allocation_bytes=len(big) // 2)


def test_nesting_and_cycles_are_refused():
    nested = []
    for _ in range(40):
        nested = [nested]
    assert "max_depth" in refused(pickle.dumps(nested))
    assert len(restricted_pickle.loads(pickle.dumps(nested), limits(max_depth=64))) == 1
    cycle = []
    cycle.append(cycle)
    assert "cycle" in refused(pickle.dumps(cycle))
    holder = {"a": {}}
    holder["a"]["back"] = holder
    assert "cycle" in refused(pickle.dumps(holder))


def test_anything_but_an_atom_reached_twice_is_refused():
    """A list of 10 references to the level below, 13 deep, is 675 bytes and one object per level, and
    10**13 paths for np.asarray or LeRobot's frame builder: refused, as is any container, array or tensor
    reached twice. Atoms (str, numbers, None, enum members, numpy scalars) and flat tuples of them (a
    shape) may be shared."""
    hostile = payloads.observation_pickle({"state": payloads.shared_nested_list(13, 10)})
    assert len(hostile) < 1024
    started = time.process_time()
    assert "twice" in refused(hostile)
    assert time.process_time() - started < 1
    array, tensor = np.arange(3.0), torch.arange(3.0)
    inner = [1.0, 2.0]
    for value in (
        [inner, inner],
        {"a": inner, "b": [inner]},
        (inner, inner),
        [array, array],
        {"a": tensor, "b": tensor},
        [{"x": 1}] * 2,
        {"a": {"k": 1}, "b": None, "c": None},
    ):
        if not isinstance(value, dict) or len(value) != 3:
            for protocol in PROTOCOLS:
                assert "twice" in refused(pickle.dumps(value, protocol=protocol)), value
    atoms = ["a str", 2**40, 0.5, None, True, np.float32(0.25), FeatureType.STATE, b"bytes", (1, "two", None)]
    # One (3,) object in every feature: a shape constant, as a robot's or LeRobot's code may share it.
    shared_atoms = {"list": atoms * 3, "features": [PolicyFeature(FeatureType.STATE, (3,)) for _ in range(3)]}
    for protocol in PROTOCOLS:
        data = pickle.dumps(shared_atoms, protocol=protocol)
        assert data.count(pickle.BINGET) + data.count(pickle.LONG_BINGET) >= 8
        assert_same(restricted_pickle.loads(data), pickle.loads(data))
    assert "twice" in refused(pickle.dumps([((1, 2),)] * 3))  # a tuple holding a tuple is not flat


def test_a_tensor_view_of_more_elements_than_its_storage_is_refused():
    """(2**25, 3) float32 with stride (0, 0) over one element: a 780-byte message that torch.stack or
    numpy turns into 384 MiB. A view of at most its storage's elements (any strides inside it) loads."""
    hostile = payloads.observation_pickle({"cloud": payloads.zero_stride_tensor()})
    assert len(hostile) < 1024
    assert "more elements than its storage" in refused(hostile)
    assert "more elements than its storage" in refused(pickle.dumps(payloads.strided_tensor(4, (5,), (0,))))
    for size, stride in [((4,), (0,)), ((2, 2), (0, 1)), ((2, 2), (2, 1)), ((0, 7), (0, 0))]:
        loaded = restricted_pickle.loads(pickle.dumps(payloads.strided_tensor(4, size, stride)))
        assert loaded.shape == size and loaded.stride() == stride


def test_strings_are_charged_before_they_are_built():
    """A BINUNICODE8 of 1 MiB of UTF-8 with one 4-byte character is a 4 MiB str: refused under a 2 MiB
    budget before the str (or the bytes it is decoded from) exists."""
    import tracemalloc

    data = payloads.string_of(1 << 20)
    tracemalloc.start()
    try:
        message = refused(data, min_allocation_bytes=2 << 20, max_allocation_bytes=2 << 20)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "allocation" in message and "a str of" in message
    assert peak < 1 << 20, peak
    # Charged at its largest (4 bytes per byte) before it is read, at its own size once built.
    assert len(restricted_pickle.loads(data, limits(allocation_ratio=5))) == (1 << 20) - 3
    # A length past the message's end is refused before anything is read.
    assert "allocation" in refused(b"\x80\x02\x8d" + (1 << 40).to_bytes(8, "little") + b"abc.")
    assert "ends inside" in refused(b"\x80\x02\x8d" + (100).to_bytes(8, "little") + b"abc.")


def test_decoding_stops_at_its_cpu_deadline():
    """8 MiB of opcodes that build nothing take seconds of pure-Python decoding: cut at --decode.max_cpu_s
    of the thread's CPU time, however the message is made."""
    data = payloads.cpu_heavy_stream(8 << 20)
    started = time.thread_time()
    assert "max_cpu_s" in refused(data, max_cpu_s=0.05, max_allocation_bytes=1 << 30, allocation_ratio=16)
    assert time.thread_time() - started < 1.0
    assert restricted_pickle.loads(pickle.dumps(observation_message()), limits(max_cpu_s=0.05)).timestep == 7


def test_message_fields_are_type_checked():
    observation = TimedObservation(timestamp=1.0, timestep=0, observation={}, must_go=True)
    for field_name, value in [
        ("timestep", "7"),
        ("timestep", 2**70),
        ("observation", [1]),
        ("must_go", 1),
        ("timestamp", "now"),
    ]:
        hostile = TimedObservation(**{**vars(observation), field_name: value})
        assert field_name in refused(pickle.dumps(hostile))
    for path in [123, None, b"path", ["a"]]:
        specs = RemotePolicyConfig("kanweflow", path, {}, 3, "cpu")
        assert "pretrained_name_or_path" in refused(pickle.dumps(specs))
    observation.extra = "an attribute that is not a field"
    assert "fields" in refused(pickle.dumps(observation))


def test_message_fields_are_lerobots_dataclass_fields():
    import dataclasses

    from lerobot_kanweflow.serving.protocol_types import MESSAGE_FIELDS

    for cls, checked in MESSAGE_FIELDS.items():
        assert {field.name for field in dataclasses.fields(cls)} == set(checked), cls


def test_other_pickle_features_are_refused():
    """Out-of-band buffers, protocols 0 and 1, extension codes, persistent ids, a truncated stream."""
    array = np.arange(4.0)
    buffers = []
    out_of_band = pickle.dumps(array, protocol=5, buffer_callback=buffers.append)
    assert buffers and "NEXT_BUFFER" in refused(out_of_band)
    for protocol in (0, 1):
        assert "protocol 2" in refused(pickle.dumps({"a": 1}, protocol=protocol))
    assert "EXT1" in refused(b"\x80\x02\x82\x01.")
    assert "persistent" in refused(b"\x80\x02X\x01\x00\x00\x00aQ.")
    assert "STOP" in refused(pickle.dumps({"a": np.arange(3)})[:-1])
    assert "not a valid message" in refused(b"not a pickle at all")


DTYPES = [
    "?",
    "i1",
    "i2",
    "i4",
    "i8",
    "u1",
    "u2",
    "u4",
    "u8",
    "f2",
    "f4",
    "f8",
    "c8",
    "c16",
    ">f4",
    ">i8",
    "<u2",
]


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_arrays_and_tensors_of_every_supported_kind_load_as_with_pickle(protocol):
    rng = np.random.default_rng(0)
    base = rng.normal(size=(3, 4, 5)) * 100
    values = {dtype: (base > 0 if dtype == "?" else base.astype(dtype)) for dtype in DTYPES}
    values |= {
        "fortran": np.asfortranarray(base.astype(np.float32)),
        "strided": base.astype(np.float32)[:, ::2, 1:],
        "empty": np.zeros((0, 3), dtype=np.float32),
        "zero_d": np.array(3.5),
        "scalars": [np.float32(0.25), np.int64(-3), np.bool_(True), np.uint8(7), np.complex64(1 + 2j)],
        "tensor_bf16": torch.arange(6.0).reshape(2, 3).to(torch.bfloat16),
        "tensor_view": torch.arange(24.0).reshape(4, 6)[1:, ::2],
        "tensor_bool": torch.tensor([True, False]),
        "tensor_int": torch.arange(5),
        "tensor_empty": torch.zeros(0, 2),
        "tensor_grad": torch.ones(3, requires_grad=True),
        "tensor_0d": torch.tensor(2.5),
    }
    data = pickle.dumps(values, protocol=protocol)
    decoded, expected = restricted_pickle.loads(data), pickle.loads(data)
    assert_same(decoded, expected)
    for key, value in decoded.items():
        if isinstance(value, np.ndarray):
            assert value.flags.writeable and value.flags.owndata, key  # a copy, never a view of the message
        elif isinstance(value, torch.Tensor):
            assert value.requires_grad == expected[key].requires_grad
            assert value.shape == expected[key].shape and value.stride() == expected[key].stride()


def test_array_data_must_fill_its_shape_exactly(monkeypatch):
    """Shape x itemsize is checked against the bytes present before numpy is called; a tensor's size,
    stride and offset against its storage's elements before torch is."""
    from collections import OrderedDict

    from numpy._core.numeric import _frombuffer

    short = [
        payloads.Reduce(
            payloads.numpy_reconstruct(),
            (np.ndarray, (0,), b"b"),
            state=(1, (100,), np.dtype("f4"), False, b"A" * 8),
        ),
        payloads.Reduce(_frombuffer, (bytearray(8), np.dtype("f4"), (100,), "C")),
        payloads.Reduce(_frombuffer, (bytearray(800), np.dtype("f4"), (100,), "C")),
    ]
    data = [pickle.dumps(value, protocol=protocol) for value in short for protocol in PROTOCOLS]
    reached = watch_numpy_constructors(monkeypatch)
    for message in data:
        assert "bytes of data" in refused(message)
    assert reached == []
    storage = torch.arange(4.0)._typed_storage()  # what a tensor's pickle holds
    for size, stride, offset in [((100,), (1,), 0), ((2,), (3,), 2), ((1,), (1,), 4), ((2, 2), (2, 1), 1)]:
        beyond = payloads.Reduce(
            torch._utils._rebuild_tensor_v2, (storage, offset, size, stride, False, OrderedDict())
        )
        assert "beyond its 4 elements" in refused(pickle.dumps(beyond))
    inside = payloads.Reduce(torch._utils._rebuild_tensor_v2, (storage, 1, (3,), (1,), False, OrderedDict()))
    assert restricted_pickle.loads(pickle.dumps(inside)).tolist() == [1.0, 2.0, 3.0]


def test_opcodes_that_only_grow_the_stack_are_charged_too():
    """DUP (one byte, one stack slot) or MARK (one byte, one list) repeated: bounded like any object."""
    for opcode in (b"2", b"("):
        data = b"\x80\x02N" + opcode * 2_000_000 + b"."
        assert "allocation" in refused(data, max_cpu_s=600)
