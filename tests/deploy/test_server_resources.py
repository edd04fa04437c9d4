"""The policy server's bounded resources and checkpoint rules, unit by unit (the server-level attacks are
in test_server_attacks.py): the policy cache, the session registry, the chunk receiver, checkpoint access."""

import json
import shutil
import threading

import pytest

pytest.importorskip("grpc")

from lerobot.transport import services_pb2  # noqa: E402
from lerobot.transport.utils import TransferState, send_bytes_in_chunks  # noqa: E402

from lerobot_kanweflow.serving.checkpoint_access import (  # noqa: E402
    CheckpointRefused,
    servable_checkpoint,
    validated_device,
)
from lerobot_kanweflow.serving.chunked_receiver import StreamRefused, StreamTooLarge, receive_message  # noqa: E402
from lerobot_kanweflow.serving.limits import ServerLimits  # noqa: E402
from lerobot_kanweflow.serving.policy_cache import PolicyCache  # noqa: E402
from lerobot_kanweflow.serving.sessions import SessionRegistry, SessionsExhausted, peer_host  # noqa: E402


def test_the_policy_cache_loads_each_key_once_keeps_capacity_and_never_blocks_other_keys(tmp_path):
    """A slow load of one checkpoint holds up neither loads of another nor lookups; concurrent requests
    for one checkpoint share its single load; at most `capacity` entries are kept (least recent dropped)."""
    started, release = threading.Event(), threading.Event()
    loads = []

    def load(checkpoint, device):
        loads.append(checkpoint.name)
        if checkpoint.name == "slow":
            started.set()
            assert release.wait(timeout=30)
        return f"policy of {checkpoint.name}"

    cache = PolicyCache(capacity=2, load=load)
    slow = [threading.Thread(target=lambda: cache.get(tmp_path / "slow", "cpu")) for _ in range(3)]
    fast = {}
    meanwhile = threading.Thread(
        target=lambda: fast.setdefault("loaded", cache.get(tmp_path / "fast", "cpu"))
    )
    try:
        for thread in slow:
            thread.start()
        assert started.wait(timeout=30)
        meanwhile.start()
        meanwhile.join(timeout=5)
        assert fast["loaded"].policy == "policy of fast", "another checkpoint waited for a load"
    finally:
        release.set()
        for thread in [*slow, meanwhile]:
            if thread.ident is not None:
                thread.join(timeout=30)
    assert loads.count("slow") == 1
    assert cache.get(tmp_path / "slow", "cpu") is cache.get(tmp_path / "slow", "cpu")
    cache.get(tmp_path / "third", "cpu")
    assert len(cache) == 2
    cache.get(tmp_path / "fast", "cpu")  # dropped as the least recently asked for: loaded again
    assert loads.count("fast") == 2


def test_a_failed_load_is_not_cached(tmp_path):
    calls = []

    def load(checkpoint, device):
        calls.append(checkpoint)
        raise OSError("unreadable weights")

    cache = PolicyCache(capacity=2, load=load)
    for _ in range(2):
        with pytest.raises(OSError):
            cache.get(tmp_path / "broken", "cpu")
    assert len(calls) == 2 and len(cache) == 0


class FakeSession:
    def __init__(self):
        self.stopped = False

    def stop(self):
        self.stopped = True


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_ready_calls_end_only_idle_sessions():
    clock = Clock()
    limits = ServerLimits(max_sessions=4, max_sessions_per_host=2, session_idle_s=10, max_rpcs_per_host=2)
    registry = SessionRegistry(limits, FakeSession, clock)
    working = registry.open("ipv4:10.0.0.1:1000")
    other = registry.open("ipv4:10.0.0.1:1001")
    # The host is full and neither session is idle: a third peer of that host is refused.
    with pytest.raises(SessionsExhausted, match="host 10.0.0.1 "):
        registry.open("ipv4:10.0.0.1:1002")
    # Another host has its own allowance.
    registry.open("ipv4:10.0.0.2:1000")
    clock.now = 5.0
    with registry.admit("ipv4:10.0.0.1:1000") as session:
        assert session is working
        clock.now = 30.0  # `working` has an RPC in flight: never idle while it does
        newcomer = registry.open("ipv4:10.0.0.1:1003")
    assert other.stopped and not working.stopped
    # A peer's own Ready replaces its session, even with its host full.
    assert registry.open("ipv4:10.0.0.1:1003") is not newcomer and newcomer.stopped
    # The server-wide limit: with every session active in the last 10 s, a Ready from a new host is refused;
    # once one has been idle that long, it makes room.
    with registry.admit("ipv4:10.0.0.2:1000"):
        pass
    registry.open("ipv4:10.0.0.3:1000")
    with pytest.raises(SessionsExhausted, match="the server has 4 sessions"):
        registry.open("ipv4:10.0.0.4:1000")
    clock.now = 40.0
    with registry.admit("ipv4:10.0.0.1:1000"), registry.admit("ipv4:10.0.0.3:1000"):
        registry.open("ipv4:10.0.0.4:1000")
    assert len(registry) == 4 and not working.stopped


def test_rpcs_in_flight_are_bounded_per_host():
    registry = SessionRegistry(ServerLimits(max_rpcs_per_host=2), FakeSession)
    first, second = registry.admit("ipv4:10.0.0.1:1"), registry.admit("ipv4:10.0.0.1:2")
    with pytest.raises(SessionsExhausted, match="RPCs in flight"):
        registry.admit("ipv4:10.0.0.1:3")
    with registry.admit("ipv6:[::1]:5") as session:  # another host; no Ready yet: no session
        assert session is None
    with first:
        pass  # ends: one more may come in
    with registry.admit("ipv4:10.0.0.1:3"), second:
        pass
    assert peer_host("unix:/tmp/s") == "unix:/tmp/s"


def test_hosts_are_counted_by_normalised_address():
    """One machine is one host however its address is spelled: a server bound to `localhost` listens on
    127.0.0.1 and ::1, and a dual-stack socket reports IPv4 peers as IPv4-mapped IPv6."""
    loopback = [
        "ipv4:127.0.0.1:5000",
        "ipv6:[::1]:5001",
        "ipv6:%5B::1%5D:5002",
        "ipv6:[::ffff:127.0.0.1]:5003",
        "ipv4:127.0.0.2:5004",
    ]
    assert {peer_host(peer) for peer in loopback} == {"loopback"}
    assert peer_host("ipv6:[::ffff:10.0.0.1]:1") == peer_host("ipv4:10.0.0.1:2") == "10.0.0.1"
    assert peer_host("ipv6:[2001:DB8:0::1]:1") == peer_host("ipv6:[2001:db8::1]:2") == "2001:db8::1"
    assert peer_host("ipv4:10.0.0.1:1") != peer_host("ipv4:10.0.0.2:1")
    registry = SessionRegistry(ServerLimits(max_sessions_per_host=2, session_idle_s=10), FakeSession, Clock())
    registry.open(loopback[0])
    registry.open(loopback[1])
    with pytest.raises(SessionsExhausted, match="host loopback has 2 sessions"):
        registry.open(loopback[3])


def test_a_token_file_open_to_group_or_others_is_refused(tmp_path):
    from lerobot_kanweflow.serving.transport_security import read_token

    token = tmp_path / "token"
    token.write_text("s3cret\n")
    for mode in (0o644, 0o640, 0o604, 0o660, 0o620):
        token.chmod(mode)
        with pytest.raises(ValueError, match="group or others"):
            read_token(str(token))
    token.chmod(0o600)
    assert read_token(str(token)) == b"s3cret"
    token.chmod(0o400)
    assert read_token(str(token)) == b"s3cret"


def chunks_of(data: bytes):
    return list(send_bytes_in_chunks(data, services_pb2.Observation))


def test_the_receiver_reads_lerobots_chunks_within_the_byte_limit():
    message = bytes(range(256)) * 20_000  # 5 MB: three of LeRobot's 2 MB chunks
    assert len(chunks_of(message)) == 3
    assert receive_message(iter(chunks_of(message)), max_bytes=len(message)) == message
    assert receive_message(iter(chunks_of(b"small")), max_bytes=10) == b"small"
    with pytest.raises(StreamTooLarge):
        receive_message(iter(chunks_of(message)), max_bytes=len(message) - 1)
    begin = services_pb2.Observation(transfer_state=TransferState.TRANSFER_BEGIN, data=b"x" * 10)
    with pytest.raises(StreamRefused, match="TRANSFER_END"):
        receive_message(iter([begin]), max_bytes=100)
    # A BEGIN restarts the message but not the stream's byte count.
    with pytest.raises(StreamTooLarge):
        receive_message(iter([begin] * 11), max_bytes=100)
    with pytest.raises(StreamRefused, match="unknown transfer state"):
        receive_message(iter([services_pb2.Observation(transfer_state=0, data=b"x")]), max_bytes=100)


@pytest.fixture
def checkpoint_tree(tmp_path):
    """root/ok: a minimal servable checkpoint layout (the files the check reads), and a directory outside."""
    root = tmp_path / "root"
    ok = root / "ok"
    ok.mkdir(parents=True)
    (ok / "config.json").write_text("{}")
    (ok / "model.safetensors").write_bytes(b"")
    (ok / "normalizer.safetensors").write_bytes(b"")
    for name in ("policy_preprocessor", "policy_postprocessor"):
        steps = [{"registry_name": "normalizer_processor", "state_file": "normalizer.safetensors"}]
        (ok / f"{name}.json").write_text(json.dumps({"steps": steps}))
    outside = tmp_path / "outside"
    shutil.copytree(ok, outside)
    return root.resolve(), ok, outside


def test_only_checkpoints_under_the_root_are_servable(checkpoint_tree):
    root, ok, outside = checkpoint_tree
    assert servable_checkpoint(root, "ok") == ok.resolve()
    assert servable_checkpoint(root, str(ok)) == ok.resolve()
    assert servable_checkpoint(root, "ok/../ok/") == ok.resolve()
    (root / "link").symlink_to(outside, target_is_directory=True)
    (root / "inner_link").symlink_to(ok, target_is_directory=True)
    assert servable_checkpoint(root, "inner_link") == ok.resolve()
    for path in [str(outside), "../outside", "link", "missing", "", "ok/config.json", 7, None, "ok\x00"]:
        with pytest.raises(CheckpointRefused):
            servable_checkpoint(root, path)
    # A file of the checkpoint that leads outside the root, or a state file named by path.
    (ok / "model.safetensors").unlink()
    (ok / "model.safetensors").symlink_to(outside / "model.safetensors")
    with pytest.raises(CheckpointRefused, match="outside the checkpoint root"):
        servable_checkpoint(root, "ok")
    (ok / "model.safetensors").unlink()
    (ok / "model.safetensors").write_bytes(b"")
    processor = ok / "policy_preprocessor.json"
    processor.write_text(
        json.dumps({"steps": [{"registry_name": "x", "state_file": "../../outside/x.safetensors"}]})
    )
    with pytest.raises(CheckpointRefused, match="state file"):
        servable_checkpoint(root, "ok")


def test_devices_are_ones_the_machine_has():
    import torch

    assert validated_device("cpu") == "cpu"
    refused = ["meta", "cpu:0", "cuda:99", "xla", "cuda:-1", "cuda:01", "CPU", ""]
    if not torch.backends.mps.is_available():
        refused.append("mps")
    for device in refused:
        with pytest.raises(ValueError, match="not one this server has"):
            validated_device(device)
    if torch.cuda.is_available():
        assert validated_device("cuda") == f"cuda:{torch.cuda.current_device()}"
        assert validated_device("cuda:0") == "cuda:0"


def test_stream_deadlines_cancel_only_the_rpcs_still_open():
    import time

    from lerobot_kanweflow.serving.stream_deadlines import StreamDeadlines

    class Context:
        def __init__(self):
            self.cancelled = threading.Event()

        def cancel(self):
            self.cancelled.set()

    deadlines = StreamDeadlines()
    quick, stalled = Context(), Context()
    with deadlines.limit(quick, 0.2):
        pass
    started = time.monotonic()
    with deadlines.limit(stalled, 0.2):
        assert stalled.cancelled.wait(timeout=10)
    assert time.monotonic() - started >= 0.2
    time.sleep(0.3)
    assert not quick.cancelled.is_set()


def image_spec(**overrides):
    """The observation spec of a state + RGB camera + depth camera checkpoint (a robot client's features)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_kanweflow.serving.observation_spec import ObservationSpec

    inputs = {
        "observation.state": PolicyFeature(FeatureType.STATE, (3,)),
        "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 4, 5)),
        "observation.images.wrist_depth": PolicyFeature(FeatureType.VISUAL, (1, 4, 5)),
    }
    client = {"observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]}}
    arguments = {
        "input_features": inputs,
        "processed": inputs,
        "rename_map": {"observation.images.front": "observation.image"},
        "client_features": client,
    } | overrides
    return ObservationSpec(**arguments)


def test_observations_are_checked_against_the_checkpoints_features():
    """Keys, dtypes and shapes come from the checkpoint; a value is checked before anything copies it, and
    every refusal names the key."""
    import numpy as np

    from lerobot_kanweflow.serving.observation_spec import ObservationRefused

    spec = image_spec()
    good = {
        "a": 1.0,
        "b": np.float32(2.0),
        "c": 3,
        "front": np.zeros((4, 5, 3), np.uint8),
        "wrist_depth": np.zeros((4, 5, 1), np.uint16),
        "ignored": np.zeros((4000, 4000), np.uint8),
    }
    frame = spec.frame(good)
    # LeRobot's dataset keys, as its frame builder gives them: the preprocessor renames them.
    assert sorted(frame) == [
        "observation.images.front",
        "observation.images.wrist_depth",
        "observation.state",
    ]
    np.testing.assert_array_equal(frame["observation.state"], np.array([1, 2, 3], np.float32))
    assert frame["observation.images.front"] is good["front"]  # checked, not copied
    assert spec.frame_bytes == 4 * (3 + 3 * 4 * 5 + 4 * 5)
    assert spec.raw_bytes == 4 * 3 + 4 * (3 * 4 * 5) + 4 * (4 * 5)
    bad = {
        "a": [np.zeros(1 << 17, np.float32)] * 2,  # a state entry that is not a number
        "b": True,
        "c": "3",
        "front": np.zeros((480, 640, 3), np.uint8),  # another image size
        "wrist_depth": np.zeros((4, 5, 1), np.float64),
    }
    for key, value in bad.items():
        with pytest.raises(ObservationRefused, match=repr(key)):
            spec.frame({**good, key: value})
        missing = dict(good)
        del missing[key]
        with pytest.raises(ObservationRefused, match=f"no {key!r}"):
            spec.frame(missing)
    with pytest.raises(ObservationRefused, match="'front' must be a numpy array"):
        spec.frame({**good, "front": [[0] * 3] * 20})


def test_policy_instructions_are_checked_against_the_checkpoint():
    """The client names the state's entries (the checkpoint stores no names), but exactly as many as the
    checkpoint's state has, distinct; everything else about the features is the checkpoint's."""
    from lerobot_kanweflow.serving.observation_spec import ObservationRefused

    state = {"dtype": "float32", "shape": (2000,)}
    refused_names = [
        ["a"] * 2000,
        ["a"] * 3,
        ["a", "b"],
        ["a", "b", "c", "d"],
        ["a", "b", 3],
        ["a", "b", ""],
        "abc",
        None,
        ["a", "b", "x" * 300],
    ]
    for names in refused_names:
        with pytest.raises(ObservationRefused, match="observation.state"):
            image_spec(client_features={"observation.state": {**state, "names": names}})
    for client in [{}, None, {"observation.state": "names"}, {"observation.state": {"shape": (3,)}}]:
        with pytest.raises(ObservationRefused, match="observation.state"):
            image_spec(client_features=client)
    with pytest.raises(ObservationRefused, match="observation.image, which no robot camera gives"):
        image_spec(rename_map={})
    with pytest.raises(ObservationRefused, match="maps both"):
        image_spec(
            rename_map={
                "observation.images.front": "observation.image",
                "observation.images.side": "observation.image",
            }
        )
