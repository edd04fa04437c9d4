"""Per-control-tick latency of the three deployment paths: `python -m benchmarks.speed.deploy_latency`.

On the sim robot (`kanweflow_sim_metaworld`, RGB camera + state) with a KAN-We-Flow policy (the
paper's widths, random weights, state + one RGB camera; or `--policy_path`), through LeRobot's own
machinery:

- sync: `lerobot-rollout --inference.type=sync`'s `SyncInferenceEngine.get_action` each tick
  (pre-processing, `select_action`, post-processing): most ticks pop a queued action, every
  `n_action_steps`-th runs the network.
- rtc: LeRobot's `RTCInferenceEngine` thread planning while the control loop runs at `--fps`; a tick
  waits only for `get_action` (a queue pop). Also timed: one chunk as that thread computes it
  (frame, pre-processing, `predict_action_chunk` with the previous chunk's prefix, post-processing),
  and the ticks the queue had no action for.
- async: a chunk round trip through `kanweflow-policy-server` on loopback with LeRobot's client
  messages (pickling, gRPC, the server's pre-processing, network and post-processing); LeRobot's
  `robot_client` then pops queued actions each tick.

The simulator's own cost (rendering an observation) is printed apart: it is not the policy's. It
prints median and p90 in milliseconds, with the machine, the commit and the load average (other
processes on the cores inflate every figure).
"""

from __future__ import annotations

import argparse
import math
import os
import pickle  # nosec: the client side of LeRobot's protocol, talking to our own server
import statistics
import tempfile
import time
from pathlib import Path

import torch

from ..figures import hardware, source_revision
from ..saved_policy import load_saved_policy

# LeRobot's async-inference modules create ./logs when imported; keep it out of the caller's directory.
LOG_DIR = Path(tempfile.gettempdir()) / "kanweflow_deploy_latency_logs"
# Actions per chunk the async client asks the server for (the docs' `--actions_per_chunk=3`).
ASYNC_ACTIONS_PER_CHUNK = 3


def quantiles(samples_ms: list[float]) -> tuple[float, float]:
    """(median, p90) of `samples_ms`."""
    ordered = sorted(samples_ms)
    p90 = statistics.quantiles(ordered, n=10, method="inclusive")[-1] if len(ordered) > 1 else ordered[0]
    return statistics.median(ordered), p90


def machine() -> str:
    info = hardware()
    return (
        f"{info['cpu']}, {info['cpu_count']} CPUs, torch {info['torch']} with {info['torch_threads']} threads"
    )


def commit() -> str:
    revision = source_revision()
    if revision["commit"] is None:
        return "unknown (not a git checkout)"
    return revision["commit"][:7] + (" (uncommitted changes)" if revision["dirty"] else "")


def make_checkpoint(robot, directory: Path, size: str) -> Path:
    """A KAN-We-Flow checkpoint for the robot's state + RGB camera: random weights, unit-range stats."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy, make_kanweflow_pre_post_processors
    from lerobot_kanweflow.robots.metaworld_sim_robot import ACTION_NAMES, STATE_NAMES
    from lerobot_kanweflow.width_presets import WIDTH_PRESETS

    camera = robot.config.camera
    height, width, _ = robot.observation_features[camera]
    widths = {} if size == "paper" else WIDTH_PRESETS["quick"]["rwkv_kan"]
    config = KANWeFlowConfig(device="cpu", **widths)
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (len(STATE_NAMES),)),
        f"observation.images.{camera}": PolicyFeature(FeatureType.VISUAL, (3, height, width)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (len(ACTION_NAMES),))}
    torch.manual_seed(0)
    policy = KANWeFlowPolicy(config)
    unit = {"min": -torch.ones(len(STATE_NAMES)), "max": torch.ones(len(STATE_NAMES))}
    stats = {
        "observation.state": unit,
        f"observation.images.{camera}": {
            "mean": torch.full((3, 1, 1), 0.5),
            "std": torch.full((3, 1, 1), 0.25),
        },
        "action": {"min": -torch.ones(len(ACTION_NAMES)), "max": torch.ones(len(ACTION_NAMES))},
    }
    pre, post = make_kanweflow_pre_post_processors(config, stats)
    for artefact in (policy, pre, post):
        artefact.save_pretrained(directory)
    return directory


def robot_features(robot) -> tuple[dict, dict]:
    """(dataset features of observation + action, observation-only features), as `lerobot-rollout` builds them."""
    from lerobot.utils.feature_utils import hw_to_dataset_features

    observation = hw_to_dataset_features(robot.observation_features, "observation")
    return {**hw_to_dataset_features(robot.action_features, "action"), **observation}, observation


def send(robot, action: torch.Tensor) -> None:
    robot.send_action(dict(zip(robot.action_features, action.tolist(), strict=True)))


def time_sync(robot, checkpoint: Path, ticks: int) -> dict[str, list[float]]:
    from lerobot.rollout.inference import SyncInferenceEngine
    from lerobot.utils.feature_utils import build_dataset_frame

    policy, pre, post = load_saved_policy(checkpoint)
    features, _ = robot_features(robot)
    engine = SyncInferenceEngine(
        policy, pre, post, features, list(robot.action_features), "", "cpu", robot.name
    )
    engine.reset()
    times = {"observation": [], "tick": [], "chunk": []}
    for tick in range(ticks):
        start = time.perf_counter()
        obs = robot.get_observation()
        times["observation"].append((time.perf_counter() - start) * 1e3)
        start = time.perf_counter()
        action = engine.get_action(build_dataset_frame(features, obs, "observation"))
        elapsed = (time.perf_counter() - start) * 1e3
        times["tick"].append(elapsed)
        if tick % policy.config.n_action_steps == 0:
            times["chunk"].append(elapsed)
        send(robot, action)
    return times


def time_rtc(robot, checkpoint: Path, ticks: int, fps: float) -> dict[str, list[float]]:
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.rollout.inference import RTCInferenceEngine
    from lerobot.rollout.robot_wrapper import ThreadSafeRobot
    from lerobot.utils.feature_utils import build_dataset_frame

    policy, pre, post = load_saved_policy(checkpoint)
    _, observation_features = robot_features(robot)
    times = {"tick": [], "chunk": [], "starved": []}

    # One chunk as the RTC thread computes it, with the previous chunk's leftover as the prefix.
    prefix = None
    for _ in range(max(ticks // policy.config.n_action_steps, 3)):
        obs = robot.get_observation()
        start = time.perf_counter()
        with torch.inference_mode():
            batch = prepare_observation_for_inference(
                build_dataset_frame(observation_features, obs, "observation"),
                torch.device("cpu"),
                "",
                robot.name,
            )
            chunk = policy.predict_action_chunk(pre(batch), inference_delay=1, prev_chunk_left_over=prefix)
            actions = post(chunk)
        times["chunk"].append((time.perf_counter() - start) * 1e3)
        prefix = chunk[0, 1:]
        send(robot, actions[0, 0])

    engine = RTCInferenceEngine(
        policy,
        pre,
        post,
        ThreadSafeRobot(robot),
        RTCConfig(),
        observation_features,
        "",
        fps,
        "cpu",
        rtc_queue_threshold=1,
    )
    engine.reset()
    engine.start()
    engine.resume()
    try:
        for _ in range(ticks):
            tick_start = time.perf_counter()
            engine.notify_observation(robot.get_observation())
            start = time.perf_counter()
            action = engine.get_action(None)
            times["tick"].append((time.perf_counter() - start) * 1e3)
            times["starved"].append(float(action is None))
            if action is not None:
                send(robot, action)
            time.sleep(max(0.0, 1.0 / fps - (time.perf_counter() - tick_start)))
    finally:
        engine.stop()
    return times


def time_async(robot, checkpoint: Path, ticks: int) -> dict[str, list[float]]:
    LOG_DIR.mkdir(exist_ok=True)
    cwd = os.getcwd()
    os.chdir(LOG_DIR)
    try:
        import grpc

        from lerobot.async_inference.helpers import (
            RemotePolicyConfig,
            TimedObservation,
            map_robot_keys_to_lerobot_features,
        )
        from lerobot.transport import services_pb2, services_pb2_grpc
        from lerobot.transport.utils import grpc_channel_options, send_bytes_in_chunks

        from lerobot_kanweflow.serving.policy_server import KANWeFlowPolicyServerConfig, start_server
    finally:
        os.chdir(cwd)

    # The server serves only checkpoints under its checkpoint root; this one is in a temporary directory.
    server_config = KANWeFlowPolicyServerConfig(
        inference_latency=0.0, obs_queue_timeout=2.0, checkpoint_root=str(checkpoint.parent)
    )
    server, _, port = start_server(server_config, port=0)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", grpc_channel_options())
    stub = services_pb2_grpc.AsyncInferenceStub(channel)
    times = {"chunk": []}
    try:
        stub.Ready(services_pb2.Empty())
        specs = RemotePolicyConfig(
            "kanweflow",
            str(checkpoint),
            map_robot_keys_to_lerobot_features(robot),
            ASYNC_ACTIONS_PER_CHUNK,
            "cpu",
        )
        stub.SendPolicyInstructions(services_pb2.PolicySetup(data=pickle.dumps(specs)))
        for step in range(max(ticks // ASYNC_ACTIONS_PER_CHUNK, 3)):
            obs = robot.get_observation()
            start = time.perf_counter()
            message = TimedObservation(timestamp=time.time(), timestep=step, observation=obs, must_go=True)
            stub.SendObservations(send_bytes_in_chunks(pickle.dumps(message), services_pb2.Observation))
            chunk = pickle.loads(stub.GetActions(services_pb2.Empty()).data)  # nosec: our own server's reply
            times["chunk"].append((time.perf_counter() - start) * 1e3)
            send(robot, chunk[0].get_action())
    finally:
        channel.close()
        server.stop(grace=None)
    return times


def row(name: str, samples: list[float]) -> str:
    if not samples:
        return f"  {name:<48} -"
    median, p90 = quantiles(samples)
    return f"  {name:<48} median {median:9.3f} ms   p90 {p90:9.3f} ms   ({len(samples)} samples)"


def report_lines(sync: dict, rtc: dict, remote: dict, fps: float) -> list[str]:
    """The table of the three paths from their samples (ms; rtc["starved"]: 1.0 per tick with no action)."""
    return [
        row("robot observation (simulator render, not policy)", sync["observation"]),
        "sync   (lerobot-rollout --inference.type=sync)",
        row("per control tick: get_action", sync["tick"]),
        row("ticks that ran the network", sync["chunk"]),
        f"rtc    (lerobot-rollout --inference.type=rtc, {fps:g} fps)",
        row("per control tick: get_action (queue pop)", rtc["tick"]),
        row("one chunk in the RTC thread", rtc["chunk"]),
        f"  {'ticks with no action queued':<48} {sum(rtc['starved']):.0f} of {len(rtc['starved'])}",
        "async  (kanweflow-policy-server + LeRobot robot_client, loopback)",
        row("chunk round trip: observation -> actions", remote["chunk"]),
        f"  per control tick the client pops a queued action; a chunk of {ASYNC_ACTIONS_PER_CHUNK} lasts "
        f"{ASYNC_ACTIONS_PER_CHUNK / fps * 1e3:.0f} ms at {fps:g} fps",
    ]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--policy_path",
        type=Path,
        default=None,
        help="a kanweflow checkpoint for this robot's state + camera",
    )
    parser.add_argument(
        "--size", choices=("paper", "tiny"), default="paper", help="widths of the generated policy"
    )
    parser.add_argument("--image_size", type=int, default=128, help="the sim robot's camera frames (square)")
    parser.add_argument("--ticks", type=int, default=60, help="control ticks per path")
    parser.add_argument("--fps", type=float, default=10.0, help="control rate of the RTC run")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    os.environ.setdefault("MUJOCO_GL", "egl")

    from lerobot.robots import make_robot_from_config

    from lerobot_kanweflow.robots import MetaworldSimRobotConfig

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        robot = make_robot_from_config(
            MetaworldSimRobotConfig(
                image_size=args.image_size, use_depth=False, calibration_dir=Path(tmp) / "calibration"
            )
        )
        robot.connect()
        try:
            checkpoint = args.policy_path or make_checkpoint(robot, Path(tmp) / "policy", args.size)
            sync = time_sync(robot, checkpoint, args.ticks)
            rtc = time_rtc(robot, checkpoint, args.ticks, args.fps)
            remote = time_async(robot, checkpoint, args.ticks)
        finally:
            robot.disconnect()
    load_after = os.getloadavg()[0]

    print(f"machine: {machine()}")
    print(f"commit: {commit()}")
    print(
        f"1-min load average: {load_before:.2f} before, {load_after:.2f} after (other processes share the cores)"
    )
    print(
        f"policy: {args.policy_path or f'generated, {args.size} widths'}; robot frames {args.image_size}x{args.image_size}"
    )
    print("\n".join(report_lines(sync, rtc, remote, args.fps)))
    if math.isfinite(load_after) and load_after > (os.cpu_count() or 1):
        print("note: the load average exceeds the CPU count; these figures are inflated by other processes")


if __name__ == "__main__":
    main()
