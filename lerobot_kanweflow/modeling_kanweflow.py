"""KAN-We-Flow policy ("KAN We Flow? Advancing Robotic Manipulation with 3D Flow Matching via KAN & RWKV").

`KANWeFlowPolicy` is the LeRobot surface: the training loss, the two weight averages `update()` moves
(the consistency target and the EMA the policy acts with), and action selection with observation and
action queues. `KANWeFlowModel` is the network: DP3-style observation encoders that condition a
velocity field v_theta(a_t, t | obs) over the action chunk (the RWKV-KAN UNet, or DP3's
ConditionalUnet1D as the FlowPolicy control arm). The objective (multi-segment consistency flow matching
against an EMA target + Action Consistency Regularisation) is in `model/flow_matching.py` (its options
in `docs/objective.md`); acting is one network evaluation per chunk. Checkpoint layout, inference
backends, Real-Time Chunking and the model card are in `policy/`.
"""

import logging
import math
from collections import deque
from pathlib import Path

import torch
from torch import Tensor, nn

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION

from .configuration_kanweflow import KANWeFlowConfig
from .constants import OBS_TASK_INDEX, POLICY_TYPE
from .model.conditional_unet1d import ConditionalUnet1D
from .model.flow_matching import ConsistencyFlowMatching, TrainingPair
from .model.observation_encoder import ObservationEncoder
from .model.rwkv_kan_unet import RWKVKANUNet
from .model.task_embedding import TaskEmbedding
from .observation_checks import check_observations
from .policy import real_time_chunking
from .policy.backends import make_chunk_backend
from .policy.checkpoint import load_policy_weights, save_policy_weights, writes_checkpoints
from .policy.model_card import add_section_to_lerobot_cards, with_plugin_section
from .policy.task_vocabulary import dataset_task_vocabulary
from .policy.weight_averages import WeightAverages

# Normalised observations are clamped to [-B, B]. Training data lie in [-1, 1] (min-max) or within a
# few std (mean-std), so this changes nothing the network was trained on; it stops a raw value far
# outside the dataset's range (a sensor glitch, zero-variance stats) from overflowing float32 in the
# FiLM-modulated blocks (normalised states of 1e10 gave NaN actions) and keeps actions finite.
NORMALISED_INPUT_BOUND = 10.0


def loss_logs_for_lerobot(logs: dict[str, float]) -> dict[str, float]:
    """The objective's logs (`ConsistencyFlowMatching.loss`) as `lerobot-train` should print them.

    LeRobot prints every value a policy logs with three decimals (`MetricsTracker.update_metrics`
    registers each new key as ':.3f'), and after a few hundred steps the consistency terms are of
    order 1e-4: printed raw they read `cfm_loss:0.000`. Their base-10 logarithms keep about three
    significant digits at any size (`log10_cfm_loss:-3.398` is 4.00e-4; an exact 0 is -inf); over a
    log window LeRobot averages them, i.e. it shows the geometric mean. "loss" is kept as it is
    (LeRobot logs the total itself, from the returned loss).
    """
    return {
        "loss": logs["loss"],
        **{
            f"log10_{name}": math.log10(value) if value > 0 else -math.inf
            for name, value in logs.items()
            if name != "loss"
        },
    }


def build_velocity_net(config: KANWeFlowConfig, action_dim: int, global_cond_dim: int) -> nn.Module:
    """The velocity network `net(a_t (B, T, A), t (B,), cond (B, global_cond_dim)) -> (B, T, A)`."""
    if config.backbone == "unet":
        return ConditionalUnet1D(
            action_dim=action_dim,
            global_cond_dim=global_cond_dim,
            down_dims=config.unet_down_dims,
            kernel_size=config.unet_kernel_size,
            n_groups=config.unet_n_groups,
            time_embed_dim=config.time_embed_dim,
            time_scale=config.time_scale,
        )
    return RWKVKANUNet(
        action_dim=action_dim,
        global_cond_dim=global_cond_dim,
        down_dims=config.down_dims,
        blocks_per_stage=config.blocks_per_stage,
        time_embed_dim=config.time_embed_dim,
        time_scale=config.time_scale,
        mixer=config.mixer,
        use_time_mixing=config.use_time_mixing,
        use_channel_mixing=config.use_channel_mixing,
        channel_hidden_ratio=config.channel_mixing_hidden_ratio,
        attention_heads=config.attention_heads,
        calibration=config.channel_calibration,
        kan_groups=config.kan_groups,
        kan_grid_size=config.kan_grid_size,
        kan_spline_order=config.kan_spline_order,
        kan_hidden_ratio=config.kan_hidden_ratio,
        kan_layers=config.kan_layers,
        affinity_reduction=config.channel_affinity_reduction,
        drop_path=config.drop_path,
    )


class KANWeFlowModel(nn.Module):
    """Observation encoder (+ task embedding with `task_conditioning`) + velocity network."""

    def __init__(self, config: KANWeFlowConfig):
        super().__init__()
        state = config.robot_state_feature
        cloud = config.pointcloud_feature
        self.observation_encoder = ObservationEncoder(
            state_dim=state.shape[0] if state is not None else None,
            pointcloud_shape=tuple(cloud.shape) if cloud is not None else None,
            image_shapes={key: tuple(ft.shape) for key, ft in config.image_features.items()},
            state_hidden_dims=config.state_hidden_dims,
            pointcloud_hidden_dims=config.pointcloud_hidden_dims,
            pointcloud_out_dim=config.pointcloud_feature_dim,
            image_out_dim=config.image_feature_dim,
            image_resize=config.image_resize_shape,
            image_backbone=config.image_backbone,
        )
        global_cond_dim = config.n_obs_steps * self.observation_encoder.feature_dim
        self.task_embedding = None
        if config.task_conditioning:
            if not config.tasks:
                raise ValueError(
                    "task_conditioning needs `tasks`, the task strings to tell apart: lerobot-train fills it from the "
                    "dataset; elsewhere pass --policy.tasks='[\"...\", ...]'."
                )
            self.task_embedding = TaskEmbedding(len(config.tasks), config.task_embedding_dim)
            global_cond_dim += config.task_embedding_dim
        self.velocity_net = build_velocity_net(config, config.action_feature.shape[0], global_cond_dim)

    def encode(self, observations: dict[str, Tensor]) -> Tensor:
        """observations with (B, n_obs, ...) tensors -> global condition (B, n_obs * feature_dim), followed
        by the task's vector (B, task_embedding_dim) with task conditioning."""
        condition = self.observation_encoder(observations)
        if self.task_embedding is None:
            return condition
        return torch.cat([condition, self.task_embedding(observations[OBS_TASK_INDEX])], dim=-1)

    def velocity(self, actions: Tensor, time: Tensor, condition: Tensor) -> Tensor:
        """v(a_t, t | obs): actions (B, T, A), time (B,) in [0, 1], condition (B, D) -> (B, T, A)."""
        return self.velocity_net(actions, time, condition)

    def sample_chunk(
        self,
        observations: dict[str, Tensor],
        noise: Tensor,
        sampler: ConsistencyFlowMatching,
        num_steps: int,
        clip: bool,
        start_time: float | Tensor | None = None,
    ) -> Tensor:
        """The act path: encode, integrate the flow from `noise` (B, T, A) with `num_steps` Euler steps of
        `sampler`, and clip to [-1, 1] when `clip` (Eq. 26's projection). -> normalised chunk (B, T, A).

        observations: (B, n_obs, ...) tensors. start_time: where the flow starts (None: eps), with `noise`
        then a point of the path (Real-Time Chunking); a float, or a (B,) / (1,) tensor as in the graph
        `kanweflow-export` exports, which is this whole computation with the start time as an input.
        """
        condition = self.encode(observations)
        chunk = sampler.sample(
            lambda a, t: self.velocity(a, t, condition), noise, num_steps=num_steps, start_time=start_time
        )
        if not clip:
            return chunk
        # Non-finite values pass through unclipped (clamp would turn inf into 1), so that the caller's
        # finiteness check still sees a broken network.
        return torch.where(torch.isfinite(chunk), chunk.clamp(-1.0, 1.0), chunk)


class KANWeFlowPolicy(PreTrainedPolicy):
    """KAN-We-Flow as a LeRobot policy (`--policy.type=kanweflow`)."""

    config_class = KANWeFlowConfig
    name = POLICY_TYPE

    def __init__(self, config: KANWeFlowConfig, dataset_meta=None, **kwargs):
        """dataset_meta: the training dataset's metadata, which LeRobot's `make_policy` passes; with
        `task_conditioning` and no `tasks` yet, its task list becomes the policy's vocabulary."""
        super().__init__(config)
        if config.task_conditioning and config.tasks is None and dataset_meta is not None:
            config.tasks = dataset_task_vocabulary(dataset_meta)
        config.validate_features()
        self.config = config
        # The online network, trained by the optimizer.
        self.model = KANWeFlowModel(config)
        # theta^- (`target_model`, Eq. 17-18) and the acting EMA (`ema_model`), copies of the whole model.
        self.averages = WeightAverages(self, config)
        self.objective = ConsistencyFlowMatching(
            num_segments=config.num_segments,
            delta_t=config.delta_t,
            velocity_weight=config.velocity_loss_weight,
            eps=config.time_eps,
            segment_weights=config.segment_weights,
            acr_weight=config.acr_weight,
            time_sampling=config.time_sampling,
            loss_reduction=config.loss_reduction,
        )
        # What the network reads after the preprocessor (with a depth calibration: the cloud, not the depth maps).
        # Computed once: `config.observation_features` re-derives it (and re-parses a depth calibration) per call.
        self.observation_features = config.observation_features
        self.observation_keys = sorted(self.observation_features)
        self._queues: dict[str, deque] = {}
        self.chunk_backend = make_chunk_backend(self)
        self.reset()

    @property
    def acting_model(self) -> KANWeFlowModel:
        """The network `predict_action_chunk` and `select_action` run: the EMA when on, else the online one."""
        return self.model if self.ema_model is None else self.ema_model

    # --- LeRobot training hooks.
    def get_optim_params(self):
        return self.model.parameters()

    def train(self, mode: bool = True):
        # The averages are never trained: keep them deterministic (no dropout/drop-path).
        super().train(mode)
        for average in self.averages.modules():
            average.eval()
        return self

    def update(self) -> None:
        """Move the weight averages towards the online weights; `lerobot-train` calls it after each
        optimizer step. Returns once they have moved (`policy/weight_averages.py`)."""
        self.averages.update()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Training loss L_MFM + lambda_ACR * L_ACR (Eq. 26) and its parts for logging.

        batch: observation features (B, n_obs, ...), `action` (B, horizon, A), optional `action_is_pad`
        (B, horizon). The batch is not modified. The logs are "loss" and the base-10 logarithms of the
        terms, "log10_cfm_loss", "log10_endpoint_loss", "log10_velocity_loss", "log10_acr_loss" (see
        `loss_logs_for_lerobot`).
        """
        observations = self._checked(batch, leading_dims=2)
        if ACTION not in batch:
            raise ValueError(f"The training batch needs `{ACTION}` of shape (B, {self.config.horizon}, A).")
        actions = batch[ACTION]
        expected = (self.config.horizon, self.config.action_feature.shape[0])
        if actions.ndim != 3 or tuple(actions.shape[1:]) != expected:
            raise ValueError(
                f"`{ACTION}` must have shape (B, {expected[0]}, {expected[1]}), got {tuple(actions.shape)}."
            )
        pair = self.objective.training_pair(actions, batch.get("action_is_pad"))
        v_t, v_r = self._velocities(observations, pair)
        loss, logs = self.objective.pair_loss(pair, v_t, v_r, self.config.executed_window)
        return loss, loss_logs_for_lerobot(logs)

    def _velocities(self, observations: dict[str, Tensor], pair: TrainingPair) -> tuple[Tensor, Tensor]:
        """The online network's velocity at (a_t, t) and the target's at (a_r, r), each (B, T, A)."""
        online = self.model
        if self.target_model is None:
            # consistency_target="online": the objective differentiates the online model through both.
            condition = online.encode(observations)
            return online.velocity(pair.a_t, pair.t, condition), online.velocity(pair.a_r, pair.r, condition)
        with self.averages.target_velocity(observations, pair.a_r, pair.r) as target_velocity:
            v_t = online.velocity(pair.a_t, pair.t, online.encode(observations))
        return v_t, target_velocity.result()

    # --- Saving and loading (policy/checkpoint.py: acting weights apart from the training state).
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Write config.json and model.safetensors (the acting weights); the rest goes to training_state/.

        Writes on rank 0 only in a process group: LeRobot's main branch calls this on every rank.
        state_dict: a pre-gathered full state dict (LeRobot 0.6.1 passes one under FSDP); default: this policy's.
        """
        if not writes_checkpoints():
            return
        self.config._save_pretrained(Path(save_directory))
        save_policy_weights(self.state_dict() if state_dict is None else state_dict, save_directory)

    @classmethod
    def _load_as_safetensor(cls, model: "KANWeFlowPolicy", model_file: str, map_location: str, strict: bool):
        """Load model.safetensors and the training state beside it (`load_policy_weights`).

        Loads on the CPU (`map_location` is not used); `from_pretrained` then moves the policy to its device.
        """
        state = load_policy_weights(
            model_file, with_target=model.target_model is not None, with_ema=model.ema_model is not None
        )
        missing, unexpected = model.load_state_dict(state, strict=strict)
        if missing or unexpected:
            logging.warning(f"Loading {model_file}: missing keys {missing}, unexpected keys {unexpected}.")
        return model

    # --- Hub.
    def generate_model_card(
        self,
        dataset_repo_id: str | None,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg=None,
        dataset_meta=None,
    ):
        """LeRobot 0.6.1's model card plus a section naming the paper and this plugin (policy/model_card.py).

        LeRobot's main branch has no such method and renders the card without the policy: there the
        section comes in through `add_section_to_lerobot_cards`, called when this module is imported.
        """
        card = super().generate_model_card(
            dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta
        )
        return with_plugin_section(card)

    # --- Acting.
    def reset(self) -> None:
        """Clear the observation and action queues; call on every `env.reset()`."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self.observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    def supports_rtc(self) -> bool:
        """Real-Time Chunking (`lerobot-rollout --inference.type=rtc`): see `predict_action_chunk`."""
        return True

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
    ) -> Tensor:
        """The executed actions of one chunk, (B, n_action_steps, A), from one network evaluation.

        batch: observation features with a time dim, (B, n_obs, ...), or the current frame alone,
            (B, ...), as LeRobot's RTC engine and policy server pass it; a frame joins the observation
            history first (`_observation_window`).
        noise: optional (B, horizon, A) standard normal draw the flow starts from.
        inference_delay, prev_chunk_left_over: Real-Time Chunking, as LeRobot's RTC engine passes them.
            prev_chunk_left_over: the previous chunk's not yet executed (normalised) actions, (K, A) or
            (B, K, A), row 0 being this chunk's first step; trailing all-zero rows are the engine's
            padding. The flow then starts from them, partially noised (`policy/real_time_chunking.py`),
            and the first `inference_delay` of them, executed while this chunk is computed, are
            returned unchanged.
        """
        if inference_delay is not None and inference_delay < 0:
            raise ValueError(f"`inference_delay` must be >= 0, got {inference_delay}.")
        batch = self._observation_window(batch)
        observations = self._checked(batch, leading_dims=2)
        first = next(iter(observations.values()))
        batch_size = first.shape[0]
        shape = (batch_size, self.config.horizon, self.config.action_feature.shape[0])
        if noise is None:
            noise = torch.randn(shape, device=first.device, dtype=next(self.acting_model.parameters()).dtype)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"`noise` must have shape {shape}, got {tuple(noise.shape)}.")
        prefix = real_time_chunking.leftover_prefix(
            prev_chunk_left_over, batch_size, self.config.action_feature.shape[0], like=noise
        )
        start, start_time = real_time_chunking.flow_start(
            noise, prefix, self.config.executed_window[0], self.config.inference.rtc_start_time
        )
        chunk = self.chunk_backend(observations, start, start_time)
        if not torch.isfinite(chunk).all():
            raise RuntimeError("The velocity network produced non-finite actions; the weights are corrupt.")
        window_start, window_stop = self.config.executed_window
        chunk = chunk[:, window_start:window_stop]
        if prefix is not None and inference_delay:
            kept = min(inference_delay, prefix.shape[1], chunk.shape[1])
            chunk[:, :kept] = prefix[:, :kept]
        return chunk

    def _observation_window(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """`batch` with (B, n_obs, ...) windows: as given, or built from the observation history.

        A batch without the time dim is one frame (B, ...). It joins the history `select_action` keeps
        (the first frame fills all of it, as there), unless it equals the newest frame there, as when
        LeRobot's RTC engine plans again before the next control tick; the window is the last n_obs frames.
        """
        key = next((k for k in self.observation_keys if k in batch), None)
        if key is None or batch[key].ndim == len(self.observation_features[key].shape) + 2:
            return batch
        frame = self._checked(batch, leading_dims=1)
        is_newest = all(
            self._queues[k] and torch.equal(self._queues[k][-1], value) for k, value in frame.items()
        )
        if not is_newest:
            populate_queues(self._queues, frame)
        return {k: torch.stack(list(self._queues[k]), dim=1) for k in self.observation_keys}

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, A) for the current env step; runs the network once every `n_action_steps` calls.

        batch: the current observation, (B, ...) per feature (LeRobot's env processors add the batch dim).
        The first call fills the observation queue with copies of the first observation.
        """
        observation = self._checked(batch, leading_dims=1)
        populate_queues(self._queues, observation)
        if not self._queues[ACTION]:
            stacked = {key: torch.stack(list(self._queues[key]), dim=1) for key in self.observation_keys}
            chunk = self.predict_action_chunk(stacked, noise=noise)
            self._queues[ACTION].extend(chunk.transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _checked(self, batch: dict[str, Tensor], leading_dims: int) -> dict[str, Tensor]:
        observations = {key: batch[key] for key in self.observation_keys if key in batch}
        task_index = observations.get(OBS_TASK_INDEX)
        if task_index is not None and leading_dims == 2 and task_index.ndim == 2:
            # The preprocessor gives one index per batch element, (B, 1); a window repeats it per step.
            steps = next((v.shape[1] for k, v in observations.items() if k != OBS_TASK_INDEX), 1)
            observations[OBS_TASK_INDEX] = task_index.unsqueeze(1).expand(-1, steps, -1)
        checked = check_observations(observations, self.observation_features, leading_dims)
        task_index = checked.get(OBS_TASK_INDEX)
        if task_index is not None and (
            task_index.is_floating_point()
            or not bool(((task_index >= 0) & (task_index < len(self.config.tasks))).all())
        ):
            raise ValueError(
                f"`{OBS_TASK_INDEX}` must hold integer positions in `tasks` (0..{len(self.config.tasks) - 1}); the "
                "preprocessor sets it from the batch's `task` strings."
            )
        return {
            key: value.clamp(-NORMALISED_INPUT_BOUND, NORMALISED_INPUT_BOUND)
            if value.is_floating_point()
            else value
            for key, value in checked.items()
        }


# LeRobot imports the plugin before it trains or publishes anything.
add_section_to_lerobot_cards()
