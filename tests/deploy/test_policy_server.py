"""`kanweflow-policy-server` on loopback, driven with LeRobot's own client-side messages and client.

Every exchange is bounded: a fixed number of observations, `obs_queue_timeout` of 1 s, 10 s deadlines.
"""

import functools
import logging
import os
import pickle
import shutil
import threading
import time

import numpy as np
import pytest
import torch

pytest.importorskip("grpc")
pytest.importorskip("metaworld")

import grpc  # noqa: E402
from deploy_helpers import SIM_POINTS, checkpoint_root, sim_robot_config  # noqa: E402,F401  (checkpoint_root: a fixture)

from lerobot_kanweflow.robots.metaworld_sim_robot import ACTION_NAMES, STATE_NAMES  # noqa: E402

DEADLINE_S = 10


@pytest.fixture(scope="module")
def lerobot_async(tmp_path_factory):
    """LeRobot's async-inference modules; importing them creates ./logs, so they are imported in a tmp dir."""
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("async_logs"))
    try:
        from lerobot.async_inference import helpers, robot_client
        from lerobot.transport import services_pb2, services_pb2_grpc, utils

        from lerobot_kanweflow.serving import policy_server
    finally:
        os.chdir(cwd)
    return {
        "helpers": helpers,
        "robot_client": robot_client,
        "pb2": services_pb2,
        "grpc": services_pb2_grpc,
        "transport": utils,
        "server": policy_server,
    }


@pytest.fixture(scope="module")
def checkpoint(checkpoint_root):
    return checkpoint_root / "cloud"


@pytest.fixture(scope="module")
def server(lerobot_async, checkpoint_root):
    module = lerobot_async["server"]
    from lerobot_kanweflow.serving.limits import ServerLimits

    # Every test here opens its own client on 127.0.0.1 within seconds: room for all their sessions.
    limits = ServerLimits(max_sessions=32, max_sessions_per_host=32)
    config = module.KANWeFlowPolicyServerConfig(
        fps=10,
        inference_latency=0.0,
        obs_queue_timeout=1.0,
        checkpoint_root=str(checkpoint_root),
        limits=limits,
    )
    grpc_server, servicer, port = module.start_server(config, port=0)
    yield {"servicer": servicer, "address": f"127.0.0.1:{port}"}
    grpc_server.stop(grace=None)


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    from lerobot.robots import make_robot_from_config

    robot = make_robot_from_config(
        sim_robot_config(
            tmp_path_factory.mktemp("server_robot"), use_rgb=False, use_depth=False, pointcloud=True
        )
    )
    robot.connect()
    yield robot
    robot.disconnect()


class Client:
    """One robot client's side of LeRobot's protocol, with LeRobot's messages and helpers."""

    def __init__(self, lerobot_async, address):
        self.m = lerobot_async
        self.channel = grpc.insecure_channel(address, self.m["transport"].grpc_channel_options())
        self.stub = self.m["grpc"].AsyncInferenceStub(self.channel)

    def setup(self, robot, checkpoint, policy_type="kanweflow"):
        helpers = self.m["helpers"]
        self.stub.Ready(self.m["pb2"].Empty(), timeout=DEADLINE_S)
        specs = helpers.RemotePolicyConfig(
            policy_type, str(checkpoint), helpers.map_robot_keys_to_lerobot_features(robot), 3, "cpu"
        )
        self.stub.SendPolicyInstructions(
            self.m["pb2"].PolicySetup(data=pickle.dumps(specs)), timeout=DEADLINE_S
        )

    def send_bytes(self, data: bytes):
        chunks = self.m["transport"].send_bytes_in_chunks(data, self.m["pb2"].Observation)
        self.stub.SendObservations(chunks, timeout=DEADLINE_S)

    def send(self, observation: dict, step: int, task: str = "reach"):
        timed = self.m["helpers"].TimedObservation(
            timestamp=time.time(), timestep=step, observation={**observation, "task": task}, must_go=True
        )
        self.send_bytes(pickle.dumps(timed))

    def actions(self):
        reply = self.stub.GetActions(self.m["pb2"].Empty(), timeout=DEADLINE_S)
        return pickle.loads(reply.data) if reply.data else None

    def close(self):
        self.channel.close()


@functools.cache
def local_policy(checkpoint):
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_kanweflow import KANWeFlowPolicy

    policy = KANWeFlowPolicy.from_pretrained(checkpoint).eval()
    return (policy, *make_pre_post_processors(policy.config, pretrained_path=str(checkpoint)))


def expected_chunk(checkpoint, frames: list[dict], seed: int) -> torch.Tensor:
    """What the policy gives for the window `frames` (oldest first), computed here without the server."""
    policy, pre, post = local_policy(checkpoint)
    processed = []
    for obs in frames:
        raw = {
            "observation.state": torch.tensor([[obs[k] for k in STATE_NAMES]], dtype=torch.float32),
            "observation.pointcloud": torch.from_numpy(np.asarray(obs["pointcloud"], dtype=np.float32))[None],
        }
        processed.append(pre(raw))
    window = {k: torch.stack([p[k] for p in processed], dim=1) for k in policy.observation_keys}
    torch.manual_seed(seed)
    with torch.inference_mode():
        return post(policy.predict_action_chunk(window))[0]


def test_round_trip_with_the_observation_history_kept_per_client(lerobot_async, server, robot, checkpoint):
    client = Client(lerobot_async, server["address"])
    try:
        client.setup(robot, checkpoint)
        sent = []
        for step in range(4):
            sent.append(robot.get_observation())
            client.send(sent[-1], step)
            torch.manual_seed(100 + step)  # the server draws its noise from the global generator
            chunk = client.actions()
            assert [a.get_timestep() for a in chunk] == [step + 1, step + 2, step + 3]
            actions = torch.stack([a.get_action() for a in chunk])
            # The robot's cloud reached the policy, and the window is (previous frame, this frame).
            reference = expected_chunk(checkpoint, [sent[max(step - 1, 0)], sent[step]], seed=100 + step)
            torch.testing.assert_close(actions, reference, rtol=1e-5, atol=1e-5)
            robot.send_action(dict(zip(ACTION_NAMES, actions[0].tolist(), strict=True)))
    finally:
        client.close()


def hand_made_observation(value: float) -> dict:
    return {
        **dict.fromkeys(STATE_NAMES, value),
        "pointcloud": np.full((SIM_POINTS, 3), value, dtype=np.float32),
    }


def test_a_client_that_disconnects_mid_episode_does_not_break_the_next(
    lerobot_async, server, robot, checkpoint
):
    first = Client(lerobot_async, server["address"])
    first.setup(robot, checkpoint)
    for step in range(4):
        first.send(hand_made_observation(0.3 + 0.1 * step), step)
        assert first.actions() is not None
    waiting = threading.Thread(target=lambda: pytest.raises(grpc.RpcError, first.actions), daemon=True)
    waiting.start()
    first.close()  # gone mid-episode, possibly in the middle of a GetActions
    waiting.join(timeout=DEADLINE_S)

    second = Client(lerobot_async, server["address"])
    try:
        second.setup(robot, checkpoint)
        start, later = hand_made_observation(-0.2), hand_made_observation(-0.4)
        # Its windows hold only its own frames: step 1 was not sent, so step 2's window is (step 0, step 2),
        # not the first client's step 1.
        for step, window in ((0, [start, start]), (2, [start, later])):
            second.send(window[-1], step)
            torch.manual_seed(7 + step)
            chunk = second.actions()
            assert [a.get_timestep() for a in chunk] == [step + 1, step + 2, step + 3]
            actions = torch.stack([a.get_action() for a in chunk])
            torch.testing.assert_close(actions, expected_chunk(checkpoint, window, seed=7 + step))
    finally:
        second.close()


class RunsCode:
    """A pickle whose loading runs a shell command (here: creating a marker file)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickle_that_would_run_code_is_refused_and_the_server_keeps_serving(
    lerobot_async, server, robot, checkpoint, tmp_path
):
    client = Client(lerobot_async, server["address"])
    marker = tmp_path / "code_ran"
    try:
        client.setup(robot, checkpoint)
        for send in (
            client.send_bytes,
            lambda data: client.stub.SendPolicyInstructions(
                lerobot_async["pb2"].PolicySetup(data=data), timeout=DEADLINE_S
            ),
        ):
            with pytest.raises(grpc.RpcError) as refused:
                send(pickle.dumps(RunsCode(marker)))
            assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "posix.system" in refused.value.details()
        assert not marker.exists()
        client.send(robot.get_observation(), step=0)
        assert len(client.actions()) == 3
    finally:
        client.close()
    assert not marker.exists()


def test_only_local_checkpoints_of_registered_processor_steps_are_loaded(
    lerobot_async, server, robot, checkpoint, checkpoint_root, tmp_path
):
    """The client names the checkpoint; LeRobot's pipeline loader would import and call any `"class"` a
    processor JSON names (here `subprocess.Popen`, creating a marker file), and a hub id would let the
    client choose that JSON. Both are refused before anything is loaded, with the one answer every
    refused checkpoint gets, and the server keeps serving."""
    import json
    import shutil

    marker = tmp_path / "code_ran"
    trojan = checkpoint_root / "trojan"
    shutil.copytree(checkpoint, trojan)
    processor = trojan / "policy_preprocessor.json"
    pipeline = json.loads(processor.read_text())
    pipeline["steps"].insert(0, {"class": "subprocess.Popen", "config": {"args": ["touch", str(marker)]}})
    processor.write_text(json.dumps(pipeline))
    refused_text = lerobot_async["server"].REFUSED_CHECKPOINT
    client = Client(lerobot_async, server["address"])
    try:
        for name in (trojan, "trojan", "someone/policy"):
            with pytest.raises(grpc.RpcError) as refused:
                client.setup(robot, name)
            assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert refused.value.details() == refused_text
        assert not marker.exists()
        client.setup(robot, checkpoint)
        client.send(robot.get_observation(), step=0)
        assert len(client.actions()) == 3
    finally:
        client.close()
    assert not marker.exists()


def test_the_server_serves_kanweflow_only(lerobot_async, server, robot, checkpoint):
    client = Client(lerobot_async, server["address"])
    try:
        with pytest.raises(grpc.RpcError) as refused:
            client.setup(robot, checkpoint, policy_type="act")
        assert (
            refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            and "kanweflow" in refused.value.details()
        )
    finally:
        client.close()


def test_a_task_conditioned_checkpoint_acts_on_the_clients_task_and_refuses_another(
    lerobot_async, robot, tmp_path
):
    from deploy_helpers import task_conditioned_cloud_checkpoint

    module = lerobot_async["server"]
    shutil.copytree(task_conditioned_cloud_checkpoint(), tmp_path / "root" / "cloud_task")
    config = module.KANWeFlowPolicyServerConfig(
        fps=10, inference_latency=0.0, obs_queue_timeout=1.0, checkpoint_root=str(tmp_path / "root")
    )
    grpc_server, _, port = module.start_server(config, port=0)
    client = Client(lerobot_async, f"127.0.0.1:{port}")
    try:
        client.setup(robot, tmp_path / "root" / "cloud_task")
        client.send(robot.get_observation(), 0, task="reach the point")
        chunk = client.actions()
        assert [a.get_timestep() for a in chunk] == [1, 2, 3]
        with pytest.raises(grpc.RpcError) as refused:
            client.send(robot.get_observation(), 1, task="push the block")
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "'push the block' is not one this policy was trained on" in refused.value.details()
    finally:
        client.close()
        grpc_server.stop(grace=None)


def test_lerobot_robot_client_drives_the_sim_robot(lerobot_async, server, checkpoint, tmp_path):
    """LeRobot's own `RobotClient` (what `python -m lerobot.async_inference.robot_client` runs), for 3 s,
    against the hardened server with its default limits."""
    robot_client = lerobot_async["robot_client"]
    from lerobot.async_inference.configs import RobotClientConfig

    config = RobotClientConfig(
        policy_type="kanweflow",
        pretrained_name_or_path=str(checkpoint),
        robot=sim_robot_config(tmp_path, use_rgb=False, use_depth=False, pointcloud=True),
        actions_per_chunk=3,
        server_address=server["address"],
        fps=10,
    )
    client = robot_client.RobotClient(config)
    performed = []
    send_action = client.robot.send_action
    client.robot.send_action = lambda action: performed.append(action) or send_action(action)
    assert client.start()
    # As LeRobot's `async_client`: actions are received in a thread, the control loop runs in the thread
    # that connected the robot (its renderer's GL context is current there).
    receiver = threading.Thread(target=client.receive_actions, daemon=True)
    receiver.start()
    timer = threading.Timer(3.0, client.shutdown_event.set)
    timer.start()
    try:
        client.control_loop(task="reach")
    finally:
        timer.cancel()
        client.stop()
    receiver.join(timeout=DEADLINE_S)
    assert not receiver.is_alive()
    assert len(performed) >= 5 and set(performed[0]) == set(ACTION_NAMES)


@pytest.mark.slow
def test_a_depth_checkpoint_is_served_from_the_robots_depth_frames(lerobot_async, tmp_path):
    """A depth checkpoint reads the robot's `corner2_depth` (H, W, 1) uint16 frames and builds its cloud in
    its own preprocessor; the robot's RGB frame, which it does not read, is left alone, and a depth frame of
    another size is refused naming the key."""
    import shutil

    from deploy_helpers import SIM_IMAGE_SIZE, depth_checkpoint

    from lerobot.robots import make_robot_from_config

    module = lerobot_async["server"]
    root = tmp_path / "root"
    shutil.copytree(depth_checkpoint(), root / "depth")
    config = module.KANWeFlowPolicyServerConfig(
        fps=10, inference_latency=0.0, obs_queue_timeout=1.0, checkpoint_root=str(root)
    )
    grpc_server, _, port = module.start_server(config, port=0)
    robot = make_robot_from_config(sim_robot_config(tmp_path, use_rgb=True, use_depth=True))
    robot.connect()
    client = Client(lerobot_async, f"127.0.0.1:{port}")
    try:
        client.setup(robot, root / "depth")
        for step in range(3):
            observation = robot.get_observation()
            assert observation["corner2_depth"].shape == (SIM_IMAGE_SIZE, SIM_IMAGE_SIZE, 1)
            client.send(observation, step=step)
            assert len(client.actions()) == 3
        observation["corner2_depth"] = np.zeros((2 * SIM_IMAGE_SIZE, SIM_IMAGE_SIZE, 1), np.uint16)
        with pytest.raises(grpc.RpcError) as refused:
            client.send(observation, step=3)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "'corner2_depth'" in refused.value.details(), refused.value.details()
    finally:
        client.close()
        robot.disconnect()
        grpc_server.stop(grace=None)


def test_binds_to_loopback_by_default_and_warns_elsewhere(lerobot_async, caplog):
    module = lerobot_async["server"]
    assert module.KANWeFlowPolicyServerConfig().host == "127.0.0.1"
    assert module.is_loopback("127.0.0.1") and module.is_loopback("::1") and module.is_loopback("localhost")
    assert not module.is_loopback("0.0.0.0") and not module.is_loopback("192.168.1.5")
    # TEST-NET-1 is never a local address, so nothing is exposed: the bind fails after the warning.
    with caplog.at_level(logging.WARNING), pytest.raises(RuntimeError):
        module.start_server(module.KANWeFlowPolicyServerConfig(host="192.0.2.1"), port=0)
    assert "not a loopback address" in caplog.text


def test_a_server_bound_to_localhost_counts_this_machine_as_one_host(lerobot_async, checkpoint_root):
    """`--host=localhost` listens on 127.0.0.1 and ::1: clients through either are one host, so they share
    --limits.max_sessions_per_host (counted by address spelling, one machine got twice the sessions)."""
    import socket

    module, pb2, stubs = lerobot_async["server"], lerobot_async["pb2"], lerobot_async["grpc"]
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback on this machine")
    from lerobot_kanweflow.serving.limits import ServerLimits

    limits = ServerLimits(max_sessions=8, max_sessions_per_host=1)
    config = module.KANWeFlowPolicyServerConfig(
        host="localhost", checkpoint_root=str(checkpoint_root), limits=limits
    )
    grpc_server, _, port = module.start_server(config, port=0)
    channels = [grpc.insecure_channel(f"{address}:{port}") for address in ("127.0.0.1", "[::1]")]
    try:
        stubs.AsyncInferenceStub(channels[0]).Ready(pb2.Empty(), timeout=DEADLINE_S)
        with pytest.raises(grpc.RpcError) as refused:
            stubs.AsyncInferenceStub(channels[1]).Ready(pb2.Empty(), timeout=DEADLINE_S)
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, refused.value
        assert "host loopback" in refused.value.details()
    finally:
        for channel in channels:
            channel.close()
        grpc_server.stop(grace=None)


def test_observation_history_windows_follow_the_control_steps(lerobot_async):
    history = lerobot_async["server"].ObservationHistory(n_obs_steps=2)
    frames = {step: {"x": torch.full((1, 1), float(step))} for step in (0, 1, 3)}
    for step, frame in frames.items():
        history.add(step, frame)

    def window(step):
        return history.window(step)["x"].flatten().tolist()

    assert window(0) == [0.0, 0.0]  # before the first frame: the first frame again
    assert window(1) == [0.0, 1.0]
    assert window(3) == [1.0, 3.0]  # step 2 was not sent: the newest frame before it
    history.add(3, {"x": torch.full((1, 1), 3.5)})  # a later frame of the same step replaces it
    assert window(3) == [1.0, 3.5]


def test_the_command_takes_lerobots_policy_server_flags(lerobot_async, monkeypatch, capsys):
    import dataclasses

    from lerobot.async_inference.configs import PolicyServerConfig

    from lerobot_kanweflow.scripts.kanweflow_policy_server import serve

    monkeypatch.setattr("sys.argv", ["kanweflow-policy-server", "--help"])
    with pytest.raises(SystemExit) as done:
        serve()
    assert done.value.code == 0
    usage = capsys.readouterr().out
    for flag in (field.name for field in dataclasses.fields(PolicyServerConfig)):
        assert f"--{flag}" in usage
    for flag in (
        "checkpoint_root",
        "auth_token_file",
        "tls_cert",
        "tls_key",
        "limits.max_message_bytes",
        "limits.stream_timeout_s",
        "limits.max_sessions_per_host",
        "decode.max_depth",
    ):
        assert f"--{flag}" in usage


@pytest.mark.parametrize("failure", [MemoryError, RecursionError, ValueError])
def test_every_decode_failure_is_answered_invalid_argument(
    lerobot_async, server, robot, checkpoint, monkeypatch, failure
):
    """Whatever decoding raises (a MemoryError under a memory cap, a RecursionError), the client is told
    INVALID_ARGUMENT, not UNKNOWN, and the server serves the next message."""
    from lerobot_kanweflow.serving import restricted_pickle

    def failing_loads(data, limits=None):
        raise failure()

    client = Client(lerobot_async, server["address"])
    loads = restricted_pickle.loads
    try:
        client.setup(robot, checkpoint)
        monkeypatch.setattr(restricted_pickle, "loads", failing_loads)
        with pytest.raises(grpc.RpcError) as refused:
            client.send(hand_made_observation(0.1), step=0)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        monkeypatch.setattr(restricted_pickle, "loads", loads)
        client.send(hand_made_observation(0.1), step=0)
        assert len(client.actions()) == 3
    finally:
        client.close()


def self_signed_certificate(directory):
    """A certificate and key for 127.0.0.1 / localhost, made with the openssl command."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a certificate")
    cert, key = directory / "cert.pem", directory / "key.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            str(key),
            "-out",
            str(cert),
            "-days",
            "1",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1",
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return cert, key


def test_a_token_and_tls_when_configured(lerobot_async, checkpoint_root, tmp_path):
    """With --auth_token_file every RPC needs `authorization: Bearer <token>` (UNAUTHENTICATED otherwise);
    with --tls_cert/--tls_key the port speaks TLS only (gRPC's SSL credentials)."""
    module, pb2, stubs = lerobot_async["server"], lerobot_async["pb2"], lerobot_async["grpc"]
    token_file = tmp_path / "token"
    token_file.write_text("s3cret-token\n")
    cert, key = self_signed_certificate(tmp_path)

    def start(**security):
        config = module.KANWeFlowPolicyServerConfig(checkpoint_root=str(checkpoint_root), **security)
        return module.start_server(config, port=0)

    token_file.chmod(0o644)  # readable by every local user: whoever reads it could drive the robot
    with pytest.raises(ValueError, match="group or others"):
        start(auth_token_file=str(token_file))
    token_file.chmod(0o600)

    def ready(channel, **call):
        try:
            stubs.AsyncInferenceStub(channel).Ready(pb2.Empty(), timeout=DEADLINE_S, **call)
            return grpc.StatusCode.OK
        except grpc.RpcError as error:
            return error.code()
        finally:
            channel.close()

    plain, _, plain_port = start(auth_token_file=str(token_file))
    tls, _, tls_port = start(auth_token_file=str(token_file), tls_cert=str(cert), tls_key=str(key))
    try:
        address = f"127.0.0.1:{plain_port}"
        assert ready(grpc.insecure_channel(address)) == grpc.StatusCode.UNAUTHENTICATED
        assert ready(grpc.insecure_channel(address), metadata=[("authorization", "Bearer wrong")]) == (
            grpc.StatusCode.UNAUTHENTICATED
        )
        assert ready(grpc.insecure_channel(address), metadata=[("authorization", "Bearer s3cret-token")]) == (
            grpc.StatusCode.OK
        )

        address = f"127.0.0.1:{tls_port}"
        ssl = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        assert ready(grpc.insecure_channel(address)) == grpc.StatusCode.UNAVAILABLE  # no TLS: no connection
        assert ready(grpc.secure_channel(address, ssl)) == grpc.StatusCode.UNAUTHENTICATED
        with_token = grpc.composite_channel_credentials(
            ssl, grpc.access_token_call_credentials("s3cret-token")
        )
        assert ready(grpc.secure_channel(address, with_token)) == grpc.StatusCode.OK
    finally:
        plain.stop(grace=None)
        tls.stop(grace=None)
