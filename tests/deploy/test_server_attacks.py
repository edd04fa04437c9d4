"""Known attacks on `kanweflow-policy-server`, each through the real gRPC server.

The server runs as `python -m lerobot_kanweflow.scripts.kanweflow_policy_server` in a subprocess on loopback,
one per module (started again before a test if an attack killed or froze it), serving a tiny
checkpoint under its `--checkpoint_root`, with limits small enough that each one is reached in a
moment. Attacks are sent with LeRobot's own gRPC stubs and chunking. After each attack a normal
client (LeRobot's messages, its own session) must still get its actions and the process be alive.
"""

import pickle
import random
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("grpc")
pytest.importorskip("metaworld")

import attack_payloads as payloads  # noqa: E402
import grpc  # noqa: E402
from deploy_helpers import SIM_POINTS, checkpoint_root  # noqa: E402,F401  (checkpoint_root: a fixture)
from lerobot_cli import ENV  # noqa: E402

from lerobot.async_inference.helpers import RemotePolicyConfig  # noqa: E402
from lerobot.transport import services_pb2, services_pb2_grpc  # noqa: E402
from lerobot.transport.utils import MAX_MESSAGE_SIZE, TransferState, send_bytes_in_chunks  # noqa: E402
from lerobot.utils.feature_utils import hw_to_dataset_features  # noqa: E402

from lerobot_kanweflow.robots.metaworld_sim_robot import ACTION_NAMES, STATE_NAMES  # noqa: E402

DEADLINE_S = 10
STARTUP_S = 180
STREAM_TIMEOUT_S = 2
MAX_RPCS_PER_HOST = 6
MAX_SESSIONS = 8
MAX_MESSAGE_BYTES = 4 << 20
SERVER_FLAGS = [
    "--fps=10",
    "--inference_latency=0",
    "--obs_queue_timeout=1",
    f"--limits.max_message_bytes={MAX_MESSAGE_BYTES}",
    f"--limits.stream_timeout_s={STREAM_TIMEOUT_S}",
    "--limits.max_concurrent_rpcs=16",
    f"--limits.max_rpcs_per_host={MAX_RPCS_PER_HOST}",
    f"--limits.max_sessions={MAX_SESSIONS}",
    f"--limits.max_sessions_per_host={MAX_SESSIONS}",
    # No session of this module idles out: the flood test (last) meets sessions that may not be ended.
    "--limits.session_idle_s=600",
    "--limits.max_cached_policies=2",
]
# Peak resident memory a refused allocation attack may add to the server (its own buffers, gRPC's).
MEMORY_SLACK_BYTES = 96 << 20
CHANNEL_OPTIONS = [
    ("grpc.max_send_message_length", MAX_MESSAGE_SIZE),
    ("grpc.max_receive_message_length", MAX_MESSAGE_SIZE),
    ("grpc.enable_retries", 0),
    # Its own connection per channel: channels of one process otherwise share one, and so one gRPC peer.
    ("grpc.use_local_subchannel_pool", 1),
]
FEATURES = hw_to_dataset_features(dict.fromkeys(STATE_NAMES, float), "observation", use_video=False)


def normal_observation(value: float = 0.1) -> dict:
    """A sim robot observation as the robot client sends it: state floats, the cloud, the task."""
    return {
        **dict.fromkeys(STATE_NAMES, value),
        "pointcloud": np.full((SIM_POINTS, 3), value, dtype=np.float32),
        "task": "reach",
    }


class Client:
    """One client of LeRobot's protocol on its own channel (one gRPC peer, one session)."""

    def __init__(self, address: str):
        self.channel = grpc.insecure_channel(address, CHANNEL_OPTIONS)
        self.stub = services_pb2_grpc.AsyncInferenceStub(self.channel)
        self.step = 0

    def ready(self, timeout=DEADLINE_S):
        self.stub.Ready(services_pb2.Empty(), timeout=timeout)

    def instructions(self, data: bytes, timeout=DEADLINE_S):
        self.stub.SendPolicyInstructions(services_pb2.PolicySetup(data=data), timeout=timeout)

    def setup(self, checkpoint, device="cpu"):
        self.ready()
        self.instructions(pickle.dumps(RemotePolicyConfig("kanweflow", checkpoint, FEATURES, 3, device)))

    def send_bytes(self, data: bytes, timeout=DEADLINE_S):
        self.stub.SendObservations(send_bytes_in_chunks(data, services_pb2.Observation), timeout=timeout)

    def actions(self):
        reply = self.stub.GetActions(services_pb2.Empty(), timeout=DEADLINE_S)
        return pickle.loads(reply.data) if reply.data else None

    def assert_served(self, observation: dict | None = None):
        """An observation at a new control step gets the 3 actions after it."""
        self.step += 1
        self.send_bytes(payloads.observation_pickle(observation or normal_observation(), step=self.step))
        chunk = self.actions()
        assert chunk is not None, "no actions for a normal observation"
        assert [a.get_timestep() for a in chunk] == [self.step + 1, self.step + 2, self.step + 3]
        assert all(a.get_action().shape == (len(ACTION_NAMES),) for a in chunk)

    def close(self):
        self.channel.close()


def refusal(call, *args, **kwargs) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as refused:
        call(*args, **kwargs)
    return refused.value


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class ServerProcess:
    """`kanweflow-policy-server` in a subprocess, with a `normal` and an `attacker` client set up on it."""

    def __init__(self, root: Path, workdir: Path):
        self.root, self.workdir = root, workdir
        self.proc = None
        self.starts = 0

    def start(self):
        self.starts += 1
        port = free_port()
        self.address = f"127.0.0.1:{port}"
        self.log_path = self.workdir / f"server_{self.starts}.log"
        with open(self.log_path, "w") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "lerobot_kanweflow.scripts.kanweflow_policy_server",
                    f"--port={port}",
                    f"--checkpoint_root={self.root}",
                    *SERVER_FLAGS,
                ],
                cwd=self.workdir,
                stdout=log,
                stderr=subprocess.STDOUT,
                env={**ENV, "OMP_NUM_THREADS": "1"},
            )
        deadline = time.monotonic() + STARTUP_S
        while True:
            assert self.alive(), f"the server exited at start:\n{self.log()[-4000:]}"
            probe = grpc.insecure_channel(self.address)
            try:
                grpc.channel_ready_future(probe).result(timeout=1)
                break
            except grpc.FutureTimeoutError:
                assert time.monotonic() < deadline, f"the server did not start:\n{self.log()[-4000:]}"
            finally:
                probe.close()
        self.normal, self.attacker = Client(self.address), Client(self.address)
        self.normal.setup(str(self.root / "cloud"))
        self.attacker.setup(str(self.root / "cloud"))

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def reset_peak_memory(self) -> int:
        """Restart the count of the process's peak resident memory (Linux: "5" to clear_refs); the peak now."""
        Path(f"/proc/{self.proc.pid}/clear_refs").write_text("5")
        return self.peak_memory()

    def peak_memory(self) -> int:
        """The process's peak resident memory since the last reset (VmHWM), in bytes."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
        raise AssertionError("no VmHWM in /proc/<pid>/status")

    def assert_serving(self):
        """The process is alive and a normal client is served."""
        assert self.alive(), f"the server died (exit status {self.proc.returncode}):\n{self.log()[-3000:]}"
        self.normal.assert_served()

    def ensure_serving(self):
        """Start the server again if the previous test left it dead or frozen; the attacker's session set up."""
        if self.alive():
            try:
                self.normal.assert_served()
                self.attacker.setup(str(self.root / "cloud"))
                return
            except Exception:  # noqa: BLE001 - any way the last attack left it broken: start afresh
                pass
        self.stop()
        self.start()

    def stop(self):
        if self.proc is not None:
            for client in (getattr(self, "normal", None), getattr(self, "attacker", None)):
                if client is not None:
                    client.close()
            self.proc.kill()
            self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def server(checkpoint_root, tmp_path_factory):
    process = ServerProcess(checkpoint_root, tmp_path_factory.mktemp("server"))
    process.start()
    yield process
    process.stop()


@pytest.fixture(autouse=True)
def serving(server):
    server.ensure_serving()
    return server


# 1. Memory corruption through numpy's constructors.
@pytest.mark.parametrize("key", [STATE_NAMES[0], "pointcloud"])
@pytest.mark.parametrize("name", sorted(payloads.MEMORY_CORRUPTION))
def test_numpy_memory_corruption_is_refused(server, name, key):
    """Sent as a state value or as the cloud of an observation. An unpickler that builds these arrays with
    numpy's own constructors lets reading them into the policy's frame crash the process (SIGSEGV) or
    read heap memory."""
    hostile = payloads.observation_pickle({**normal_observation(), key: payloads.MEMORY_CORRUPTION[name]()})
    refused = refusal(server.attacker.send_bytes, hostile)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    server.assert_serving()


# 2. A freeze from under a kilobyte.
def test_a_dict_keyed_by_a_memo_shared_tuple_is_refused_at_once(server):
    """Hashing the 30-deep, fan-out-10 tuple visits 10**30 paths; the server must refuse the key, not hash it."""
    hostile = payloads.dict_keyed_by_shared_tuple()
    assert len(hostile) < 1024
    refused = refusal(server.attacker.instructions, hostile, timeout=5)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    hostile = payloads.observation_pickle(normal_observation(), step=payloads.shared_nested_tuple())
    refused = refusal(
        server.attacker.send_bytes, hostile, timeout=5
    )  # a timestep the server would put in a set
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    server.assert_serving()


# 3. BUILD on a class or function of the server process.
@pytest.mark.parametrize("target", ["TimedObservation", "TimedAction", "_rebuild_tensor_v2"])
def test_build_on_a_class_or_function_is_refused_and_changes_nothing(server, target):
    """An unpickler that refuses the message only after its BUILD ran leaves the change in place: every
    later observation (or the server's own action pickles, or every tensor) breaks, for every client."""
    refused = refusal(server.attacker.send_bytes, payloads.mutations_of_globals()[target])
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    # A normal observation, with a tensor in it, still decodes; the actions sent back still have their fields.
    server.normal.assert_served({**normal_observation(), "extra": torch.arange(3.0)})
    server.assert_serving()


# 4. Allocation from tiny messages.
ALLOCATIONS = {
    "bytearray_512MiB": lambda: payloads.huge_bytearray(512 << 20),
    "reconstruct_64GiB": lambda: payloads.huge_reconstructed_array(64 << 30),
    "ndarray_64GiB": lambda: payloads.huge_ndarray(64 << 30),
    "one_bytes_in_2000_arrays": lambda: payloads.shared_bytes_arrays(100_000, 2000),
}


@pytest.mark.parametrize("name", sorted(ALLOCATIONS))
def test_allocation_from_a_small_message_is_refused(server, name):
    """Each asks for far more memory than its own size; refused with INVALID_ARGUMENT (not UNKNOWN from a
    MemoryError) before the memory is taken."""
    hostile = ALLOCATIONS[name]()
    assert len(hostile) < MAX_MESSAGE_BYTES // 8
    before = server.reset_peak_memory()
    refused = refusal(server.attacker.send_bytes, hostile)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert server.peak_memory() - before < MEMORY_SLACK_BYTES
    server.assert_serving()


def test_a_stream_without_transfer_end_stops_at_the_byte_limit(server):
    """Chunks that never say TRANSFER_END: the server keeps at most --limits.max_message_bytes of them."""
    chunk = b"\x00" * (1 << 20)
    stream_bytes = 4 * MAX_MESSAGE_BYTES

    def chunks():
        yield services_pb2.Observation(transfer_state=TransferState.TRANSFER_BEGIN, data=chunk)
        for _ in range(stream_bytes // len(chunk) - 1):
            yield services_pb2.Observation(transfer_state=TransferState.TRANSFER_MIDDLE, data=chunk)

    before = server.reset_peak_memory()
    refused = refusal(server.attacker.stub.SendObservations, chunks(), timeout=DEADLINE_S)
    assert refused.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, refused
    assert server.peak_memory() - before < MAX_MESSAGE_BYTES + MEMORY_SLACK_BYTES
    server.assert_serving()


# 5. Denial of service.
def test_held_open_streams_neither_starve_ready_nor_stay_open(server):
    """Streams that send a first chunk and then nothing: at most --limits.max_rpcs_per_host of one host are
    admitted (the rest refused at once), a new client's Ready is still answered, and each held stream is
    cancelled after --limits.stream_timeout_s."""
    release = threading.Event()

    def stalled():
        yield services_pb2.Observation(transfer_state=TransferState.TRANSFER_BEGIN, data=b"\x80")
        release.wait(timeout=60)

    held = MAX_RPCS_PER_HOST + 2
    outcomes = []
    started = time.monotonic()

    def hold():
        try:
            server.attacker.stub.SendObservations(stalled(), timeout=60)
            outcomes.append((grpc.StatusCode.OK, time.monotonic() - started))
        except grpc.RpcError as error:
            outcomes.append((error.code(), time.monotonic() - started))

    threads = [threading.Thread(target=hold, daemon=True) for _ in range(held)]
    for thread in threads:
        thread.start()
    newcomer = Client(server.address)
    try:
        time.sleep(0.5)  # the streams are open
        newcomer.ready(timeout=5)
        for thread in threads:
            thread.join(timeout=STREAM_TIMEOUT_S + 20)
    finally:
        release.set()
        newcomer.close()
    codes = [code for code, _ in outcomes]
    assert len(outcomes) == held
    assert codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED) >= held - MAX_RPCS_PER_HOST, codes
    cancelled = [seconds for code, seconds in outcomes if code == grpc.StatusCode.CANCELLED]
    assert cancelled and max(cancelled) < STREAM_TIMEOUT_S + 15, outcomes
    server.assert_serving()


def test_a_dict_of_colliding_int_keys_is_refused_before_it_is_built(server):
    """20,000 int keys that all hash to 0 take seconds of quadratic probing to insert, the GIL held
    throughout. Such keys (multiples of 2**61 - 1) are wider than 64 bits, which the key rule refuses
    at the first one; an int key that fits is one of at most `max_entries_per_container` (the in-process
    test), so no dict gets large enough for its probing to cost."""
    hostile = payloads.colliding_int_keys(20_000)
    refused = refusal(server.attacker.instructions, hostile, timeout=DEADLINE_S)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert "dict key" in refused.details(), refused.details()
    server.assert_serving()


# 6. The policy cache.
def test_spellings_of_one_checkpoint_share_one_load(server, checkpoint_root):
    """Paths that resolve to one directory load it once (a cache keyed by the path as sent holds a copy per
    spelling)."""
    spellings = [
        str(checkpoint_root / "cloud"),
        "cloud",
        "./cloud",
        "cloud/",
        "cloud/../cloud",
        f"{checkpoint_root}/./cloud",
    ]
    for spelling in spellings:
        server.attacker.setup(spelling)
    loads = [line for line in server.log().splitlines() if "policy cache: loading" in line]
    assert len(loads) == 1, loads
    server.assert_serving()


@pytest.mark.parametrize("device", ["meta", "cpu:0", "cuda:99", "xla", "cuda:-1", "cpu "])
def test_only_devices_the_server_has_are_accepted(server, checkpoint_root, device):
    refused = refusal(server.attacker.setup, str(checkpoint_root / "cloud"), device=device)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    server.assert_serving()


# 7. Which checkpoints are served, and what a refusal tells.
def test_checkpoints_outside_the_root_are_refused_with_one_answer(server, checkpoint_root, tmp_path):
    """A servable checkpoint outside --checkpoint_root, reached directly, by `..` or through a symlink in the
    root, is refused; the answer is the same as for a path that does not exist or is not a checkpoint."""
    outside = tmp_path / "outside_checkpoint"
    shutil.copytree(checkpoint_root / "cloud", outside)
    link = checkpoint_root / "link_to_outside"
    link.symlink_to(outside, target_is_directory=True)
    (checkpoint_root / "not_a_checkpoint").mkdir()
    (checkpoint_root / "a_file").write_text("{}")
    refused_paths = [
        str(outside),
        str(link),
        "link_to_outside",
        f"../{tmp_path.name}/outside_checkpoint",
        str(checkpoint_root / "missing"),
        "not_a_checkpoint",
        "a_file",
        "someone/policy",
        "/etc",
    ]
    try:
        answers = {}
        for path in refused_paths:
            refused = refusal(server.attacker.setup, path)
            assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, (path, refused)
            answers[path] = refused.details()
        assert len(set(answers.values())) == 1, answers
    finally:
        link.unlink()
    server.assert_serving()


@pytest.mark.parametrize("path", [123, ["cloud"], b"cloud", None])
def test_a_checkpoint_path_that_is_not_a_str_is_invalid_argument(server, path):
    specs = RemotePolicyConfig("kanweflow", path, FEATURES, 3, "cpu")
    refused = refusal(server.attacker.instructions, pickle.dumps(specs))
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    server.assert_serving()


# 8. Expansion after decoding: what numpy, torch or LeRobot's frame builder would make of a small message.
EXPANSION_KEYS = ["extra", "pointcloud", STATE_NAMES[0]]


@pytest.mark.parametrize("key", EXPANSION_KEYS)
def test_a_zero_stride_tensor_is_refused_wherever_it_is(server, key):
    """(2**25, 3) float32 with stride (0, 0) over one element: well under a kilobyte of message, 384 MiB kept
    by the session once copied into its frame. Refused by the decoder whatever key holds it."""
    hostile = payloads.observation_pickle({**normal_observation(), key: payloads.zero_stride_tensor()})
    before = server.reset_peak_memory()
    refused = refusal(server.attacker.send_bytes, hostile)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert "more elements than its storage" in refused.details(), refused.details()
    assert server.peak_memory() - before < MEMORY_SLACK_BYTES
    server.assert_serving()


@pytest.mark.parametrize("key", EXPANSION_KEYS)
def test_a_memo_shared_structure_is_refused_at_once(server, key):
    """A list of 10 references to the level below, 13 deep (675 bytes): 10**13 paths for np.asarray or
    LeRobot's build_dataset_frame, which froze every client. Refused by the decoder whatever key holds it."""
    hostile = payloads.observation_pickle({**normal_observation(), key: payloads.shared_nested_list(13, 10)})
    refused = refusal(server.attacker.send_bytes, hostile, timeout=5)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert "twice" in refused.details(), refused.details()
    server.assert_serving()


def test_feature_names_are_as_many_as_the_checkpoints_and_distinct(server):
    """One state name listed 2000 times, then a 512 KiB array under that name: LeRobot's frame builder copies
    the array once per listed name (+1 GB). The instructions are refused naming the feature; the array under
    a name of the checkpoint's state is refused naming the key, its memory never multiplied."""
    names = [STATE_NAMES[0]] * 2000
    features = {"observation.state": {"dtype": "float32", "shape": (len(names),), "names": names}}
    specs = RemotePolicyConfig("kanweflow", str(server.root / "cloud"), features, 3, "cpu")
    refused = refusal(server.attacker.instructions, pickle.dumps(specs))
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert "observation.state" in refused.details(), refused.details()
    for duplicated in (STATE_NAMES[:-1] + STATE_NAMES[:1], STATE_NAMES + STATE_NAMES[:1]):
        features = {
            "observation.state": {"dtype": "float32", "shape": (len(duplicated),), "names": duplicated}
        }
        specs = RemotePolicyConfig("kanweflow", str(server.root / "cloud"), features, 3, "cpu")
        assert (
            refusal(server.attacker.instructions, pickle.dumps(specs)).code()
            == grpc.StatusCode.INVALID_ARGUMENT
        )
    hostile = payloads.observation_pickle(
        {**normal_observation(), STATE_NAMES[0]: np.ones(1 << 17, np.float32)}
    )
    before = server.reset_peak_memory()
    refused = refusal(server.attacker.send_bytes, hostile)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert repr(STATE_NAMES[0]) in refused.details(), refused.details()
    assert server.peak_memory() - before < MEMORY_SLACK_BYTES
    server.assert_serving()


@pytest.mark.parametrize(
    "shape", [(1 << 18, 3), (SIM_POINTS + 1, 3), (SIM_POINTS - 1, 3), (SIM_POINTS, 6), (SIM_POINTS,)]
)
def test_a_cloud_of_another_size_than_the_checkpoints_is_refused(server, shape):
    """A 256 K-point cloud (3 MiB) was kept as a frame and took seconds of GetActions under the policy lock
    every client of the checkpoint shares; any cloud but the checkpoint's (N, 3) is refused naming the key."""
    hostile = payloads.observation_pickle({**normal_observation(), "pointcloud": np.zeros(shape, np.float32)})
    refused = refusal(server.attacker.send_bytes, hostile)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert "'pointcloud'" in refused.details() and f"({SIM_POINTS}, 3)" in refused.details(), (
        refused.details()
    )
    server.assert_serving()


def test_keys_the_checkpoint_does_not_read_are_not_converted(server):
    """A 3 MiB camera frame the cloud checkpoint does not read, declared in the client's features as a
    robot with that camera declares it, with every observation: served, and the frame is never converted
    (LeRobot's frame builder takes every declared camera, which then becomes a 12 MiB float32 frame and a
    permuted copy of it). The peak memory grows by the message, its join and its decoded copy only."""
    camera = (1024, 1024, 3)
    features = {
        **FEATURES,
        "observation.images.front": {
            "dtype": "image",
            "shape": camera,
            "names": ["height", "width", "channels"],
        },
    }
    server.attacker.instructions(
        pickle.dumps(RemotePolicyConfig("kanweflow", str(server.root / "cloud"), features, 3, "cpu"))
    )
    frame_bytes = int(np.prod(camera))
    before = server.reset_peak_memory()
    for _ in range(4):
        server.attacker.step += 1
        observation = {**normal_observation(), "front": np.zeros(camera, np.uint8)}
        server.attacker.send_bytes(payloads.observation_pickle(observation, step=server.attacker.step))
    grown = server.peak_memory() - before
    print(
        f"\npeak memory growth {grown / (1 << 20):.1f} MiB for {frame_bytes / (1 << 20):.0f} MiB camera frames"
    )
    assert grown < 10 * frame_bytes, grown
    server.assert_serving()


def test_one_hosts_memory_stays_within_the_bound_the_server_states(server):
    """The server logs what one host may make it hold (docs/deploy.md: its sessions' frames, and per RPC
    in flight a stream and what decoding may build); --limits.max_rpcs_per_host observations of nearly
    --limits.max_message_bytes at once, each building all its decoder allows, stay within it."""
    import re

    from lerobot_kanweflow.serving.limits import DecodeLimits, ServerLimits
    from lerobot_kanweflow.serving.policy_server import host_memory_bound

    stated = [
        int(n)
        for n in re.findall(r"a host with every session on this checkpoint at most (\d+)", server.log())
    ]
    limits = ServerLimits(
        max_message_bytes=MAX_MESSAGE_BYTES,
        max_rpcs_per_host=MAX_RPCS_PER_HOST,
        max_sessions_per_host=MAX_SESSIONS,
    )
    frame_bytes = 4 * (len(STATE_NAMES) + SIM_POINTS * 3)
    assert stated and set(stated) == {host_memory_bound(limits, DecodeLimits(), 8 * frame_bytes)}, stated
    # Big-endian, so that the decoder builds a new array from the bytes it read (its largest allocation).
    observation = {**normal_observation(), "extra": np.ones(MAX_MESSAGE_BYTES // 2 - (64 << 10), ">u2")}
    clients = [Client(server.address) for _ in range(MAX_RPCS_PER_HOST - 2)]  # the normal client's two RPCs
    codes = []
    before = server.reset_peak_memory()
    try:
        for client in clients:
            client.setup(str(server.root / "cloud"))
        messages = [payloads.observation_pickle(observation, step=1) for _ in clients]
        threads = [
            threading.Thread(target=lambda c=c, m=m: codes.append(refusal_or_ok(c.send_bytes, m)))
            for c, m in zip(clients, messages, strict=True)
        ]
        for thread in threads:
            thread.start()
        server.assert_serving()
        for thread in threads:
            thread.join(timeout=DEADLINE_S * 3)
    finally:
        for client in clients:
            client.close()
    assert codes == [grpc.StatusCode.OK] * len(clients), codes
    grown = server.peak_memory() - before
    print(f"\npeak memory growth {grown / (1 << 20):.0f} MiB, stated bound {stated[-1] / (1 << 20):.0f} MiB")
    assert grown < stated[-1]
    server.assert_serving()


def refusal_or_ok(call, *args) -> grpc.StatusCode:
    try:
        call(*args)
        return grpc.StatusCode.OK
    except grpc.RpcError as error:
        return error.code()


def test_decoding_stops_at_its_cpu_deadline(server):
    """A stream of opcodes that build nothing took seconds of pure-Python decoding (16 MiB: ~6 s), outside
    every deadline; cut at --decode.max_cpu_s."""
    hostile = payloads.cpu_heavy_stream(MAX_MESSAGE_BYTES - (64 << 10))
    refused = refusal(server.attacker.send_bytes, hostile)
    assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, refused
    assert "max_cpu_s" in refused.details(), refused.details()
    server.assert_serving()


# Random mutations of a valid observation.
def test_mutated_observations_are_each_answered_and_the_server_keeps_serving(server):
    """300 seeded mutations (byte flips, truncations, insertions, repeated slices) of a robot client's
    observation pickle: each is answered OK or INVALID_ARGUMENT within the deadline, never UNKNOWN."""
    server.attacker.setup(str(server.root / "cloud"))
    valid = payloads.observation_pickle(normal_observation(0.2), step=1)
    answers: dict[str, int] = {}
    for kind, mutated in payloads.mutations(valid, count=300, seed=0):
        try:
            server.attacker.send_bytes(mutated, timeout=5)
            code = grpc.StatusCode.OK
        except grpc.RpcError as error:
            code = error.code()
        assert code in (grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT), (kind, code, mutated)
        answers[code.name] = answers.get(code.name, 0) + 1
    assert answers.get("INVALID_ARGUMENT", 0) > 100, answers
    server.assert_serving()


def test_structure_aware_mutations_are_each_answered_as_expected(server):
    """200 seeded observations, each a valid one with a value mutated (memo sharing, tensor strides, cloud
    sizes and dtypes, missing, renamed and extra keys, values of other types): each answered within the
    deadline, INVALID_ARGUMENT where the checkpoint cannot take it and OK where it can, with the server's
    peak memory bounded; then 40 mutated policy instructions, each refused."""
    server.attacker.setup(str(server.root / "cloud"))
    valid = normal_observation(0.3)
    started = time.monotonic()
    before = server.reset_peak_memory()
    answers: dict[str, int] = {}
    for kind, must_be_refused, observation in payloads.mutated_observations(
        valid, STATE_NAMES, (SIM_POINTS, 3), count=200, seed=1
    ):
        server.attacker.step += 1
        try:
            server.attacker.send_bytes(
                payloads.observation_pickle(observation, step=server.attacker.step), timeout=5
            )
            code = grpc.StatusCode.OK
        except grpc.RpcError as error:
            code = error.code()
        expected = grpc.StatusCode.INVALID_ARGUMENT if must_be_refused else grpc.StatusCode.OK
        assert code == expected, (kind, code, {k: type(v).__name__ for k, v in observation.items()})
        answers[kind] = answers.get(kind, 0) + 1
        assert time.monotonic() - started < 120, "the fuzz ran past its time bound"
    assert server.peak_memory() - before < MEMORY_SLACK_BYTES
    assert len(answers) == 5, answers
    rng = random.Random(2)
    cloud = str(server.root / "cloud")
    for _ in range(40):
        names = list(STATE_NAMES)
        mutation = rng.randrange(5)
        if mutation == 0:
            names = names[: rng.randrange(len(names))] + names[rng.randrange(len(names)) + 1 :] * rng.randint(
                0, 50
            )
        elif mutation == 1:
            names[rng.randrange(len(names))] = rng.choice([3, None, "", b"x", ("a",), "x" * 1000])
        elif mutation == 2:
            names[rng.randrange(len(names))] = names[rng.randrange(len(names))]
            if len(set(names)) == len(names):
                names[0] = names[1]
        state = {"dtype": "float32", "shape": (len(names),), "names": names}
        if mutation == 3:
            features = {"observation.state": state, "observation.other": state}  # one dict reached twice
        elif mutation == 4:
            features = {"observation.state": {**state, "names": names * rng.randint(2, 200)}}
        else:
            features = {"observation.state": state}
        specs = RemotePolicyConfig("kanweflow", cloud, features, 3, "cpu")
        refused = refusal(server.attacker.instructions, pickle.dumps(specs))
        assert refused.code() == grpc.StatusCode.INVALID_ARGUMENT, (mutation, names[:12], refused)
    server.assert_serving()


# Four clients of the attacker's host decoding at once, within --limits.max_rpcs_per_host with the normal
# client's RPCs (loopback: one host).
HOSTILE_STREAMS = 4
# What a normal client's round trip (an observation, then its actions) may take with them at work: the
# hostile decoders share the interpreter with it, each message cut at --decode.max_cpu_s.
HOSTILE_LATENCY_BOUND_S = 1.0


@pytest.mark.slow
def test_a_normal_clients_latency_under_a_hostile_neighbour(server):
    """A normal client's round trips, alone and while HOSTILE_STREAMS clients send streams that decode for
    as long as they may (each refused at --decode.max_cpu_s), back to back. Prints the figures
    (docs/deploy.md); the bound on the 90th percentile is the feature's, well above them."""

    def round_trips(count: int) -> list[float]:
        seconds = []
        for _ in range(count):
            started = time.monotonic()
            server.normal.assert_served()
            seconds.append(time.monotonic() - started)
        return seconds

    def summary(seconds: list[float]) -> str:
        ordered = sorted(seconds)
        return (
            f"median {1000 * ordered[len(ordered) // 2]:.0f} ms, p90 {1000 * ordered[int(0.9 * len(ordered))]:.0f} "
            f"ms, max {1000 * ordered[-1]:.0f} ms"
        )

    alone = round_trips(40)
    hostile = payloads.cpu_heavy_stream(MAX_MESSAGE_BYTES - (64 << 10))
    stop = threading.Event()
    answers: list[grpc.StatusCode] = []

    def attack():
        client = Client(server.address)
        try:
            client.setup(str(server.root / "cloud"))
            for _ in range(1000):
                if stop.is_set():
                    break
                answers.append(refusal(client.send_bytes, hostile).code())
        finally:
            client.close()

    threads = [threading.Thread(target=attack, daemon=True) for _ in range(HOSTILE_STREAMS)]
    for thread in threads:
        thread.start()
    try:
        time.sleep(2)  # the attack under way
        loaded = round_trips(40)
    finally:
        stop.set()
        for thread in threads:
            thread.join(timeout=60)
    print(
        f"\nnormal round trip alone: {summary(alone)}\nwith {HOSTILE_STREAMS} hostile streams: {summary(loaded)}; "
        f"{len(answers)} hostile messages refused meanwhile"
    )
    assert set(answers) == {grpc.StatusCode.INVALID_ARGUMENT}, set(answers)
    assert sorted(loaded)[int(0.9 * len(loaded))] < HOSTILE_LATENCY_BOUND_S, summary(loaded)
    server.assert_serving()


# Last in this module: the sessions it leaves may not be ended (--limits.session_idle_s).
def test_ready_calls_do_not_evict_a_working_client(server):
    """Fresh peers calling Ready fill the free sessions and are then refused; none ends a working client's
    session (with least-recently-used eviction, the eighth would)."""
    server.assert_serving()
    newcomers = [Client(server.address) for _ in range(2 * MAX_SESSIONS)]
    codes = []
    try:
        for newcomer in newcomers:
            try:
                newcomer.ready()
                codes.append(grpc.StatusCode.OK)
            except grpc.RpcError as error:
                codes.append(error.code())
    finally:
        for newcomer in newcomers:
            newcomer.close()
    assert grpc.StatusCode.RESOURCE_EXHAUSTED in codes, codes
    server.assert_serving()
