"""LeRobot's async policy server for KAN-We-Flow, one session per client: `kanweflow-policy-server`
(`scripts/kanweflow_policy_server.py`).

    kanweflow-policy-server --host=127.0.0.1 --port=8080 --fps=30 --inference_latency=0.033 --obs_queue_timeout=1

Same flags, gRPC service and messages as `python -m lerobot.async_inference.policy_server`, so
LeRobot's own `robot_client` drives it (`--policy_type=kanweflow`). What differs from LeRobot's server:

- Plugin discovery runs first, and the server serves `kanweflow` (LeRobot's list of supported
  policies is hard-coded and has no plugins).
- Every client (gRPC peer) gets its own `ClientSession`, LeRobot's `PolicyServer` holding that
  client's state, plus the observation history the policy needs: the last `n_obs_steps` frames by
  the client's control step (`ObservationHistory`). Sessions share the loaded weights. A client that
  disconnects mid-episode leaves its session behind; the next client starts a fresh one on `Ready`.
- Observations are mapped to the features the checkpoint reads, and checked against them (keys,
  dtypes, shapes, point count, image size) before numpy, torch or a processor touches them
  (`observation_spec`); a checked frame then goes through LeRobot's
  `prepare_observation_for_inference` as in `lerobot-rollout` (depth frames stay uint16, no resizing),
  and a robot's `pointcloud` observation is forwarded as `observation.pointcloud`. A session keeps
  only preprocessed frames, never the raw observation.
- Chunk action i of an observation taken after action t is labelled t + 1 + i: the policy's first
  action is the one to take next (LeRobot labels it t, which its client then drops as already done).
- A new observation is planned for unless its control step was planned for already (LeRobot also
  skips observations whose state moved less than 1 unit, which is every step for a state in metres).
- Client messages are decoded by `restricted_pickle`, not `pickle`: only LeRobot's message types,
  numpy arrays of numeric dtypes and tensors rebuilt from checked bytes, plain containers, within
  `DecodeLimits` (`--decode.*`, CPU time included), outside the policy lock. Anything else is
  answered `INVALID_ARGUMENT` and the server goes on.
- Clients are bounded (`ServerLimits`, `--limits.*`): bytes and seconds per observation stream, RPCs
  in flight per host and in all (each with its own worker thread), sessions per host and in all (a
  host is its normalised address: every loopback address is one host); a `Ready` makes room only by
  ending an idle session (`sessions`).
- The client names the checkpoint (LeRobot's protocol), so the server loads only a checkpoint
  directory under `--checkpoint_root` whose processors consist of registered steps, on a device it
  has (`checkpoint_access`), and keeps a bounded number loaded (`policy_cache`).
- The server binds to 127.0.0.1 by default and warns when bound elsewhere; it can require a token
  (`--auth_token_file`) and serve TLS (`--tls_cert`, `--tls_key`) (`transport_security`).
"""

import ipaddress
import logging
import threading
from collections import OrderedDict
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import torch
from torch import Tensor

from lerobot.async_inference.configs import PolicyServerConfig
from lerobot.async_inference.helpers import RemotePolicyConfig, TimedAction, TimedObservation
from lerobot.async_inference.policy_server import PolicyServer
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import prepare_observation_for_inference
from lerobot.transport import services_pb2, services_pb2_grpc  # type: ignore
from lerobot.transport.utils import MAX_MESSAGE_SIZE

from lerobot_kanweflow.constants import OBS_POINTCLOUD, POLICY_TYPE
from lerobot_kanweflow.serving import restricted_pickle
from lerobot_kanweflow.serving.checkpoint_access import (
    REFUSED_CHECKPOINT,
    CheckpointRefused,
    servable_checkpoint,
    validated_device,
)
from lerobot_kanweflow.serving.chunked_receiver import StreamRefused, StreamTooLarge, receive_message
from lerobot_kanweflow.serving.limits import DecodeLimits, ServerLimits
from lerobot_kanweflow.serving.observation_spec import ObservationRefused, ObservationSpec, task_of
from lerobot_kanweflow.serving.policy_cache import LoadedPolicy, PolicyCache
from lerobot_kanweflow.serving.sessions import SessionRegistry, SessionsExhausted
from lerobot_kanweflow.serving.stream_deadlines import StreamDeadlines
from lerobot_kanweflow.serving.transport_security import TokenInterceptor, read_token, server_credentials

logger = logging.getLogger(__name__)

# Frames kept per client: the window reaches back n_obs_steps - 1 control steps from the planned one,
# which may be a little older than the newest frame received.
HISTORY_FRAMES_PER_OBS_STEP = 4


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class KANWeFlowPolicyServerConfig(PolicyServerConfig):
    """LeRobot's `PolicyServerConfig` (same flags), bound to the loopback interface by default, plus where
    checkpoints may come from, optional token and TLS, and the limits on what clients may hold."""

    host: str = field(
        default="127.0.0.1", metadata={"help": "Address to bind to (127.0.0.1: this machine only)"}
    )
    checkpoint_root: str = field(
        default=".",
        metadata={
            "help": "Serve only checkpoints under this directory (a client's relative path is taken from it)"
        },
    )
    auth_token_file: str | None = field(
        default=None,
        metadata={
            "help": "File holding a token every RPC must carry (metadata 'authorization: Bearer <token>')"
        },
    )
    tls_cert: str | None = field(
        default=None, metadata={"help": "PEM certificate chain: serve TLS (with --tls_key)"}
    )
    tls_key: str | None = field(default=None, metadata={"help": "PEM private key of --tls_cert"})
    limits: ServerLimits = field(default_factory=ServerLimits)
    decode: DecodeLimits = field(default_factory=DecodeLimits)

    def __post_init__(self):
        super().__post_init__()
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("give both --tls_cert and --tls_key, or neither")


class ObservationHistory:
    """One client's preprocessed frames by control step, and the policy's (1, n_obs, ...) window at a step.

    The robot client stamps each observation with the step of the last action it executed, so the
    frame of step t - k is the one the policy saw k control ticks earlier in training. A step the
    client sent no frame for takes the newest frame before it; before the first frame, the first
    frame is repeated (as `select_action` does at the start of an episode).
    """

    def __init__(self, n_obs_steps: int):
        self.n_obs_steps = n_obs_steps
        self.max_frames = HISTORY_FRAMES_PER_OBS_STEP * n_obs_steps
        self._frames: OrderedDict[int, dict[str, Tensor]] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, step: int, frame: dict[str, Tensor]) -> None:
        with self._lock:
            self._frames[step] = frame  # a later frame of the same step replaces the earlier one
            self._frames = OrderedDict(sorted(self._frames.items()))
            while len(self._frames) > self.max_frames:
                self._frames.popitem(last=False)

    def window(self, step: int) -> dict[str, Tensor]:
        with self._lock:
            steps = list(self._frames)
            if not steps:
                raise ValueError("no observation received yet")
            chosen = []
            for target in range(step - self.n_obs_steps + 1, step + 1):
                earlier = [s for s in steps if s <= target]
                chosen.append(self._frames[earlier[-1] if earlier else steps[0]])
        return {key: torch.stack([frame[key] for frame in chosen], dim=1) for key in chosen[-1]}


def decode(data: bytes, expected: type, context, limits: DecodeLimits):
    """The `expected` message pickled in `data`, or the RPC answered `INVALID_ARGUMENT`."""
    try:
        message = restricted_pickle.loads(data, limits)
    except restricted_pickle.RefusedMessage as error:
        refusal = str(error)
    except Exception as error:  # a MemoryError or RecursionError is the message's fault too: refuse it
        refusal = f"{type(error).__name__} while decoding"
    else:
        if isinstance(message, expected):
            return message
        refusal = f"expected a {expected.__name__}, got {type(message).__name__}"
    logger.warning("%s: refused a message: %s", context.peer(), refusal)
    context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"refused message: {refusal}")


class ClientSession(PolicyServer):
    """LeRobot's `PolicyServer` state for one client, with KAN-We-Flow's observation handling."""

    def __init__(
        self,
        config: KANWeFlowPolicyServerConfig,
        policies: PolicyCache,
        checkpoint_root: Path,
        deadlines: StreamDeadlines,
    ):
        super().__init__(config)
        self._policies = policies
        self._checkpoint_root = checkpoint_root
        self._deadlines = deadlines
        self._shared: LoadedPolicy | None = None
        self.observation_spec: ObservationSpec | None = None
        self.history: ObservationHistory | None = None

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        specs = decode(request.data, RemotePolicyConfig, context, self.config.decode)
        if specs.policy_type != POLICY_TYPE:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"this server serves `{POLICY_TYPE}` policies, got policy_type={specs.policy_type[:40]!r}; serve "
                "other policies with LeRobot's own policy server",
            )
        try:
            device = validated_device(specs.device)
        except ValueError as error:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
        if specs.actions_per_chunk < 1 or not all(
            type(v) is str for v in (*specs.rename_map, *specs.rename_map.values())
        ):
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                "actions_per_chunk must be >= 1 and rename_map a dict of str",
            )
        loaded = self._load(specs, device, context.peer())
        if loaded is None:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, REFUSED_CHECKPOINT)
        checkpoint, shared, processors = loaded
        try:
            spec = observation_spec(shared.policy.config, specs)
        except ObservationRefused as error:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"policy instructions: {error}")
        self._shared, (self.preprocessor, self.postprocessor) = shared, processors
        self.policy = shared.policy
        self.device = device
        self.policy_type = specs.policy_type
        self.actions_per_chunk = specs.actions_per_chunk
        self.observation_spec = spec
        self.history = ObservationHistory(self.policy.config.n_obs_steps)
        session_bytes = self.history.max_frames * spec.frame_bytes
        self.logger.info(
            f"{context.peer()}: serving {checkpoint} on {device}; an observation's checked values take at most "
            f"{spec.raw_bytes} bytes, the session's {self.history.max_frames} preprocessed frames {session_bytes}, "
            f"a host with every session on this checkpoint at most "
            f"{host_memory_bound(self.config.limits, self.config.decode, session_bytes)}"
        )
        return services_pb2.Empty()

    def _load(self, specs: RemotePolicyConfig, device: str, peer: str):
        """(checkpoint, shared policy, processors) for `specs`, or None (the reason logged) if refused."""
        checkpoint = specs.pretrained_name_or_path
        try:
            checkpoint = servable_checkpoint(self._checkpoint_root, specs.pretrained_name_or_path)
            shared = self._policies.get(checkpoint, device)
            device_override = {"device": device}
            processors = make_pre_post_processors(
                shared.policy.config,
                pretrained_path=str(checkpoint),
                preprocessor_overrides={
                    "device_processor": device_override,
                    "rename_observations_processor": {"rename_map": specs.rename_map},
                },
                postprocessor_overrides={"device_processor": device_override},
            )
        except CheckpointRefused as reason:
            logger.warning("%s: refused a checkpoint: %s", peer, reason)
            return None
        except Exception as error:  # a checkpoint that passed the checks and does not load is refused alike
            logger.warning("%s: could not load %s on %s: %r", peer, checkpoint, device, error)
            return None
        return checkpoint, shared, processors

    def SendObservations(self, request_iterator, context):  # noqa: N802
        if self.history is None:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "send the policy instructions first")
        data = self._receive(request_iterator, context)
        if data is None:  # cancelled: the stream's time limit, or the client went away
            return services_pb2.Empty()
        observation = decode(data, TimedObservation, context, self.config.decode)
        step = observation.get_timestep()
        try:
            frame = self._policy_frame(observation.get_observation())
        except ObservationRefused as error:
            refusal = f"observation #{step}: {error}"
        except Exception as error:  # whatever checked values still make torch or the processors raise
            refusal = f"observation #{step}: {type(error).__name__}: {str(error)[:200]}"
        else:
            self.history.add(step, frame)
            # The planner needs only the step and time; the raw values stay out of the session's queue.
            self._enqueue_observation(
                TimedObservation(observation.get_timestamp(), step, {}, must_go=observation.must_go)
            )
            return services_pb2.Empty()
        logger.warning("%s: refused %s", context.peer(), refusal)
        context.abort(grpc.StatusCode.INVALID_ARGUMENT, refusal)

    def _receive(self, request_iterator, context) -> bytes | None:
        """The stream's message within `--limits.max_message_bytes` and `--limits.stream_timeout_s`, None if
        the RPC was cancelled; a stream past a limit is answered with an error."""
        limits = self.config.limits
        try:
            with self._deadlines.limit(context, limits.stream_timeout_s):
                return receive_message(request_iterator, limits.max_message_bytes)
        except grpc.RpcError:
            logger.warning(
                "%s: observation stream cancelled (client gone or past --limits.stream_timeout_s=%s)",
                context.peer(),
                limits.stream_timeout_s,
            )
            return None
        except StreamRefused as error:
            refused = error
        logger.warning("%s: refused an observation stream: %s", context.peer(), refused)
        too_large = isinstance(refused, StreamTooLarge)
        context.abort(
            grpc.StatusCode.RESOURCE_EXHAUSTED if too_large else grpc.StatusCode.INVALID_ARGUMENT,
            str(refused),
        )

    def _obs_sanity_checks(self, obs: TimedObservation, previous_obs: TimedObservation) -> bool:
        with self._predicted_timesteps_lock:
            return obs.get_timestep() not in self._predicted_timesteps

    def _policy_frame(self, raw: dict) -> dict[str, Tensor]:
        """A robot observation as one preprocessed (1, ...) frame, mapped as `lerobot-rollout` maps it once
        `observation_spec` has checked it; raises `ObservationRefused` naming the key."""
        frame = self.observation_spec.frame(raw)
        frame = prepare_observation_for_inference(frame, torch.device(self.device), task_of(raw))
        with torch.inference_mode():
            processed = self.preprocessor(frame)
        return {key: processed[key] for key in self.policy.observation_keys if key in processed}

    def _predict_action_chunk(self, observation_t: TimedObservation) -> list[TimedAction]:
        window = self.history.window(observation_t.get_timestep())
        with self._shared.lock, torch.inference_mode():
            chunk = self.policy.predict_action_chunk(window)
            actions = self.postprocessor(chunk)
        self.last_processed_obs = observation_t
        actions = actions.squeeze(0)[: self.actions_per_chunk].detach().cpu()
        return self._time_action_chunk(
            observation_t.get_timestamp() + self.config.environment_dt,
            list(actions),
            observation_t.get_timestep() + 1,
        )


def host_memory_bound(limits: ServerLimits, decode_limits: DecodeLimits, session_bytes: int) -> int:
    """Bytes one host's clients may make the server hold, for sessions that keep `session_bytes` each: the
    frames of its sessions, and for each RPC it may have in flight a stream (its chunks, then joined) and
    what decoding it may build."""
    message = limits.max_message_bytes
    per_rpc = 2 * message + decode_limits.allocation_budget(message)
    return limits.max_sessions_per_host * session_bytes + limits.max_rpcs_per_host * per_rpc


def observation_spec(config, specs: RemotePolicyConfig) -> ObservationSpec:
    """What the checkpoint of `config` reads from the client's robot; raises `ObservationRefused`."""
    # With a depth calibration the policy builds its cloud from depth and ignores a stored one.
    ignored = frozenset({OBS_POINTCLOUD}) if config.depth.calibration is not None else frozenset()
    return ObservationSpec(
        config.input_features, config.observation_features, specs.rename_map, specs.lerobot_features, ignored
    )


def load_policy(checkpoint: Path, device: str) -> PreTrainedPolicy:
    # Through LeRobot's registry, as LeRobot's own server loads policies: serving sits below the policy.
    return get_policy_class(POLICY_TYPE).from_pretrained(checkpoint).to(device).eval()


class KANWeFlowPolicyServer(services_pb2_grpc.AsyncInferenceServicer):
    """The gRPC servicer: routes each RPC to the `ClientSession` of its peer (created by `Ready`)."""

    def __init__(self, config: KANWeFlowPolicyServerConfig):
        self.config = config
        self.checkpoint_root = Path(config.checkpoint_root).resolve(strict=True)
        self.policies = PolicyCache(config.limits.max_cached_policies, load_policy)
        deadlines = StreamDeadlines()
        self.sessions = SessionRegistry(
            config.limits, lambda: ClientSession(config, self.policies, self.checkpoint_root, deadlines)
        )

    def Ready(self, request, context):  # noqa: N802
        try:
            session = self.sessions.open(context.peer())
        except SessionsExhausted as error:
            logger.warning("%s: refused a Ready: %s", context.peer(), error)
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(error))
        return session.Ready(request, context)

    def SendPolicyInstructions(self, request, context):  # noqa: N802
        return self._on_session(context, lambda session: session.SendPolicyInstructions(request, context))

    def SendObservations(self, request_iterator, context):  # noqa: N802
        return self._on_session(context, lambda session: session.SendObservations(request_iterator, context))

    def GetActions(self, request, context):  # noqa: N802
        return self._on_session(context, lambda session: session.GetActions(request, context))

    def _on_session(self, context, call):
        """`call(session)` for the peer's session, as one RPC admitted by `SessionRegistry.admit`."""
        try:
            admission = self.sessions.admit(context.peer())
        except SessionsExhausted as error:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(error))
        with admission as session:
            if session is None:
                context.abort(grpc.StatusCode.FAILED_PRECONDITION, "unknown client: call Ready first")
            return call(session)


def start_server(
    config: KANWeFlowPolicyServerConfig, port: int | None = None
) -> tuple[grpc.Server, KANWeFlowPolicyServer, int]:
    """Start the gRPC server on `config.host` and `port` (default `config.port`; 0 picks a free one).

    Returns the running gRPC server, its servicer and the port it is bound to.
    """
    tls = config.tls_cert is not None
    if not is_loopback(config.host):
        logger.warning(
            "kanweflow-policy-server is bound to %s, not a loopback address: anyone who reaches that port can "
            "drive the robot%s. Use 127.0.0.1 with an SSH tunnel, or a firewalled network.",
            config.host,
            ""
            if config.auth_token_file
            else " (the server has no authentication; it decodes only the protocol's own types)",
        )
        if config.auth_token_file and not tls:
            logger.warning("the token travels in clear text without --tls_cert/--tls_key")
    servicer = KANWeFlowPolicyServer(config)
    interceptors = [TokenInterceptor(read_token(config.auth_token_file))] if config.auth_token_file else []
    workers = config.limits.max_concurrent_rpcs
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="kanweflow-rpc"),
        interceptors=interceptors,
        options=[("grpc.max_receive_message_length", MAX_MESSAGE_SIZE)],
        # As many RPCs as threads: beyond that gRPC answers RESOURCE_EXHAUSTED instead of queueing them.
        maximum_concurrent_rpcs=workers,
    )
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    address = f"{config.host}:{config.port if port is None else port}"
    if tls:
        bound = server.add_secure_port(address, server_credentials(config.tls_cert, config.tls_key))
    else:
        bound = server.add_insecure_port(address)
    server.start()
    logger.info("kanweflow-policy-server listening on %s:%d%s", config.host, bound, " (TLS)" if tls else "")
    return server, servicer, bound
