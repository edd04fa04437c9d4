"""Configuration of the KAN-We-Flow policy ("KAN We Flow?", Chen et al.).

Every default is the paper's (Section IV-C, "Implementation Details") unless the comment names
where it comes from instead: where the paper is silent, the value is that of the closest public
system, DP3 (github.com/YanjieZe/3D-Diffusion-Policy) or FlowPolicy (github.com/zql-kk/FlowPolicy).
Every switch the paper varies in its ablations (Tables IV and V, Fig. 5) is a field here, so an
ablation is one command-line flag, e.g. `--policy.mixer=attention`.
"""

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import PolicyFeature
from lerobot.optim import CosineDecayWithWarmupSchedulerConfig

from .config_compat import OldInferenceNames, OldNames, migrate_old_names, register_encoder
from .constants import POLICY_TYPE
from .depth.config import DepthConfig
from .model.flow_matching import LOSS_REDUCTIONS, TIME_SAMPLINGS
from .model.unet_inputs import check_horizon
from .optim import FusedAdamWConfig
from .policy import features
from .policy.task_vocabulary import check_task_vocabulary

BACKBONES = ("rwkv_kan", "unet")
MIXERS = ("rwkv", "conv", "attention")
CALIBRATIONS = ("group_kan", "kan", "mlp", "none")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
CONSISTENCY_TARGETS = ("ema", "online")
INFERENCE_BACKENDS = ("torch", "onnxruntime")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {choices}, got {value!r}.")


@dataclass
class ActingEMAConfig:
    """The weights the policy acts with and checkpoints: an EMA of the trained weights
    (`--policy.acting_ema.*`).

    DP3 and FlowPolicy evaluate and save `ema_model`, an EMA of the policy's weights stepped after every
    optimizer step, never the raw weights; their success rates are those of the average. The decay
    after k updates follows their warm-up schedule (`model/ema.py`, `warmup_decay`): with
    s = k - update_after_step - 1, decay = 0 for s <= 0, else
    clip(1 - (1 + s / inv_gamma)^-power, min_decay, max_decay). This is not the consistency target
    theta^- (`consistency_target_decay`, a fixed 0.95), which only provides regression targets in training.

    LeRobot releases after 0.6.1 add a trainer-side `--ema.enable`, an EMA of the online weights only;
    with this one on as well it saves the same acting weights twice (docs/design.md, "LeRobot's main
    branch"), so use one of the two.
    """

    enable: bool = True
    update_after_step: int = 0
    inv_gamma: float = 1.0
    power: float = 0.75
    min_decay: float = 0.0
    max_decay: float = 0.9999

    def __post_init__(self):
        if self.update_after_step < 0:
            raise ValueError(f"`acting_ema.update_after_step` must be >= 0, got {self.update_after_step}.")
        if not self.inv_gamma > 0:
            raise ValueError(f"`acting_ema.inv_gamma` must be > 0, got {self.inv_gamma}.")
        if not self.power > 0:
            raise ValueError(f"`acting_ema.power` must be > 0, got {self.power}.")
        if not 0.0 <= self.min_decay <= self.max_decay < 1.0:
            raise ValueError(
                "`acting_ema.min_decay` and `acting_ema.max_decay` must satisfy 0 <= min <= max < 1, got "
                f"{self.min_decay}, {self.max_decay}."
            )


@dataclass
class InferenceConfig(OldInferenceNames):
    """How `predict_action_chunk` / `select_action` compute a chunk (`--policy.inference.*`). Training is
    unaffected. Compiling is set by LeRobot's names, `compile_model` and `compile_mode`, at the top level."""

    # One network evaluation per chunk (the paper's point); more Euler steps are allowed.
    num_inference_steps: int = 1
    # The projection Pi_a onto the action space (Section III-E, after Eq. 26): clip normalised actions
    # to [-1, 1].
    clip_actions: bool = True

    # "torch": this policy's modules; "onnxruntime": the act path (encoders + `num_inference_steps` Euler
    # steps + clip) exported by `kanweflow-export`, run by ONNX Runtime (`pip install
    # lerobot_policy_kanweflow[export]`). The file must come from the weights this policy acts with
    # (checked on the first chunk).
    backend: str = "torch"
    # The exported file; None = `model.onnx` in the checkpoint directory (`--policy.path`), where
    # `kanweflow-export` writes it by default.
    onnx_path: str | None = None
    # ONNX Runtime intra-op threads; None = one per physical core (ONNX Runtime's default).
    onnx_threads: int | None = None
    # Real-Time Chunking (`lerobot-rollout --inference.type=rtc`): the next chunk's flow starts at this
    # time from (1 - t0) noise + t0 * (the previous chunk's unexecuted actions, moved to the new chunk's
    # time steps) instead of from noise at t = time_eps, and one network evaluation decodes it to t = 1;
    # the actions executed while it is computed are kept exactly. With the paper's two segments, 0.5 is
    # where the last segment starts: from there its consistency loss (segment end t = 1) and ACR both
    # train exactly this one-step jump. Larger t0: smoother chunk boundaries, slower reaction to a
    # changed observation. Must lie in the trained range [time_eps, 1 - delta_t].
    rtc_start_time: float = 0.5

    def __post_init__(self):
        _check_choice("inference.backend", self.backend, INFERENCE_BACKENDS)
        if self.num_inference_steps < 1:
            raise ValueError(f"`inference.num_inference_steps` must be >= 1, got {self.num_inference_steps}.")
        if self.onnx_threads is not None and self.onnx_threads < 1:
            raise ValueError(f"`inference.onnx_threads` must be >= 1 or None, got {self.onnx_threads}.")


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class KANWeFlowConfig(PreTrainedConfig, OldNames):
    """KAN-We-Flow: DP3-style encoders + RWKV-KAN UNet velocity field + consistency flow matching + ACR.

    Inputs: `observation.pointcloud` (N, 3|6) and/or camera images (`observation.image`,
    `observation.images.*`), optionally `observation.state`; output `action`. At least one of cloud
    or image is required. With a depth calibration, depth maps (`observation.images.<cam>_depth`)
    are inputs instead of the cloud: the preprocessor turns them into `observation.pointcloud`
    (`observation_features` lists what the network reads after the preprocessor).

    Windows follow LeRobot's diffusion convention: observations at steps `1-n_obs_steps .. 0`,
    actions at `1-n_obs_steps .. horizon-n_obs_steps`; the executed actions (and the ACR window,
    paper Eq. 25) are `[n_obs_steps-1, n_obs_steps-1+n_action_steps)` of the predicted chunk.
    """

    # --- Windows (paper IV-C: horizon 4, observation length 2, action length 3).
    n_obs_steps: int = 2
    horizon: int = 4
    n_action_steps: int = 3

    # The paper normalises state and action to [-1, 1]; the cloud is normalised per x/y/z coordinate
    # (DP3), which the processor builds from LeRobot's per-point-slot stats. Images as LeRobot does.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    # DP3 pads the last frames rather than dropping them; horizon - n_action - n_obs + 1 = 0 here.
    drop_n_last_frames: int = 0

    # --- Observation encoders (DP3: 128 features per observation step: 64 cloud + 64 state).
    pointcloud_hidden_dims: tuple[int, ...] = (64, 128, 256)
    pointcloud_feature_dim: int = 64
    state_hidden_dims: tuple[int, ...] = (64, 64)
    image_feature_dim: int = 64
    # Images of any resolution are resized to this before the (random-init) conv encoder; 84x84 as the paper.
    image_resize_shape: tuple[int, int] = (84, 84)
    # Opt-in torchvision backbone name (e.g. "resnet18"); None = the compact conv encoder.
    image_backbone: str | None = None

    # --- Velocity network backbone.
    # "rwkv_kan": the paper's RWKV-KAN UNet. "unet": DP3/FlowPolicy's ConditionalUnet1D, the control arm
    # that reproduces FlowPolicy under the same objective.
    backbone: str = "rwkv_kan"
    # Widths of the three RWKV-KAN stages: DP3's first two halved, the bottleneck set so the Meta-World
    # policy has the paper's 33.6M parameters (33.7M; see model/rwkv_kan_unet.py).
    down_dims: tuple[int, ...] = (256, 512, 832)
    blocks_per_stage: int = 2
    time_embed_dim: int = 128
    # The network sees t * time_scale (FlowPolicy feeds 99 t to DP3's sinusoidal embedding).
    time_scale: float = 99.0
    # Table IV / V switches.
    mixer: str = "rwkv"  # "rwkv" | "conv" (CNN block) | "attention" (MHSA block)
    use_time_mixing: bool = True
    use_channel_mixing: bool = True
    # Eq. 5-6 give all channel-mixing maps as C x C; RWKV usually uses 4C.
    channel_mixing_hidden_ratio: float = 1.0
    attention_heads: int = 8
    # What calibrates the channels after the RWKV mixer: GroupKAN with channel affinity modulation
    # (Eq. 11-14), a plain KAN, an MLP, or nothing (Tables IV-V).
    channel_calibration: str = "group_kan"  # "group_kan" | "kan" | "mlp" | "none"
    kan_groups: int = 4
    kan_grid_size: int = 5
    kan_spline_order: int = 3
    # Width (as a multiple of the group width) and depth of the KAN inside each group.
    kan_hidden_ratio: float = 1.0
    kan_layers: int = 1
    # Bottleneck of the channel affinity modulation MLP (Eq. 13): C -> C / reduction -> C.
    channel_affinity_reduction: int = 4
    drop_path: float = 0.0
    # The `unet` control arm (DP3 ConditionalUnet1D: ~255M parameters).
    unet_down_dims: tuple[int, ...] = (512, 1024, 2048)
    unet_kernel_size: int = 5
    unet_n_groups: int = 8

    # --- Objective: multi-segment consistency flow matching (Eq. 15-23) + ACR (Eq. 24-26).
    # The two rules, side by side, are in docs/objective.md and model/flow_matching.py.
    num_segments: int = 2
    # Per-segment weights lambda_i of Eq. 23; None = equal weights.
    segment_weights: tuple[float, ...] | None = None
    delta_t: float = 0.01  # FlowPolicy's delta
    velocity_loss_weight: float = 1e-5  # alpha of Eq. 19 / 23; FlowPolicy's value
    # FlowPolicy's eps: the smallest training time (paper rule: t in [eps, 1 - delta_t]; flowpolicy: [eps, 1)).
    time_eps: float = 0.01
    # How t is drawn and segment ends are treated: "paper" = t ~ mu_i of Eq. 23, so t + delta_t stays
    # in its segment; "flowpolicy" = FlowPolicy's compute_loss: t ~ U[eps, 1), t + delta_t kept in t's
    # segment when it crosses the end (velocity term masked there), the exact path point as target
    # where t + delta_t reaches 1.
    time_sampling: str = "paper"
    # The consistency target: "ema" = theta^- of Eq. 17-18, an EMA of the weights (decay below) under
    # no_grad; "online" = FlowPolicy's: the online network itself, with gradients through both branches.
    consistency_target: str = "ema"
    # "mean": every term is a per-element mean (FlowPolicy's reduce_op; it makes ACR `horizon` times
    # heavier relative to L_MFM than the literal Eq. 26); "paper": the literal squared norms (Eq. 21-22
    # summed over the chunk, Eq. 25 per step).
    loss_reduction: str = "mean"
    acr_weight: float = 1.0  # lambda_ACR of Eq. 26 (0 turns ACR off)
    # The decay of theta^-, the EMA of the weights that is the consistency target (paper IV-C: "an EMA
    # decay of 0.95"); unused with consistency_target="online". Not the acting EMA (`acting_ema`).
    consistency_target_decay: float = 0.95
    # On a CPU, run the step's work without gradient on a second thread beside the online network's pass:
    # theta^-'s pass (its encoders and velocity; the intra-op threads split between the two) and the updates of
    # the weight averages after the optimizer step. The same values, in less time on more than one core
    # (policy/no_grad_thread.py, docs/speed.md).
    no_grad_thread: bool = True

    # --- One policy for several tasks (policy/task_conditioning.py; not in the paper, which trains one
    # policy per task). Off: the task string of a frame is ignored, as in the paper.
    task_conditioning: bool = False
    # The task strings the policy tells apart, in the training dataset's task_index order; None until
    # `lerobot-train` fills it from the dataset (saved in config.json, so acting knows the vocabulary).
    tasks: list[str] | None = None
    # Width of the learned task vector appended to the global condition the velocity network reads.
    task_embedding_dim: int = 32

    # --- Depth cameras as the cloud input (see `DepthConfig`).
    depth: DepthConfig = field(default_factory=DepthConfig)

    # --- The weights the policy acts with: an EMA of the trained weights (see `ActingEMAConfig`).
    acting_ema: ActingEMAConfig = field(default_factory=ActingEMAConfig)

    # --- Training presets (paper: AdamW, lr 1e-4; betas / weight decay / warm-up from DP3).
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    # PyTorch's fused AdamW kernel (same update, far faster than the per-tensor loop on a CPU; docs/benchmarks.md).
    optimizer_fused: bool = True
    scheduler_warmup_steps: int = 500
    # Cosine decay length; LeRobot shrinks warm-up and decay to fit shorter runs.
    scheduler_decay_steps: int = 300_000

    # --- How a chunk is computed when acting (deployment; docs/deploy.md, docs/speed.md).
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    # Compile the torch act path (encoders + velocity network + Euler steps) with
    # torch.compile(fullgraph=True, mode=compile_mode) on the first chunk; fullgraph makes a graph break
    # an error, not a silent slowdown. LeRobot's names, as its policies have them: `lerobot-rollout
    # --use_torch_compile=true` sets `compile_model`.
    compile_model: bool = False
    compile_mode: str = "default"  # "default" | "reduce-overhead" | "max-autotune" | ...

    def __post_init__(self):
        migrate_old_names(self)
        super().__post_init__()
        # What the training dataset says of its depth maps (`set_dataset_feature_metadata`): per instance,
        # not a field (never saved), and kept if `__post_init__` runs again.
        if not hasattr(self, "dataset_depth"):
            self.dataset_depth = features.DatasetDepth()
        _check_choice("backbone", self.backbone, BACKBONES)
        _check_choice("mixer", self.mixer, MIXERS)
        _check_choice("channel_calibration", self.channel_calibration, CALIBRATIONS)
        _check_choice("time_sampling", self.time_sampling, TIME_SAMPLINGS)
        _check_choice("consistency_target", self.consistency_target, CONSISTENCY_TARGETS)
        _check_choice("loss_reduction", self.loss_reduction, LOSS_REDUCTIONS)
        _check_choice("compile_mode", self.compile_mode, COMPILE_MODES)
        for name in ("n_obs_steps", "horizon", "n_action_steps", "num_segments"):
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}.")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                "The executed window [n_obs_steps-1, n_obs_steps-1+n_action_steps) must fit in the predicted "
                f"chunk: need n_obs_steps - 1 + n_action_steps <= horizon, got {self.n_obs_steps=}, "
                f"{self.n_action_steps=}, {self.horizon=}."
            )
        check_horizon(
            self.horizon, len(self.down_dims if self.backbone == "rwkv_kan" else self.unet_down_dims)
        )
        if not 0.0 <= self.consistency_target_decay < 1.0:
            raise ValueError(
                f"`consistency_target_decay` must be in [0, 1), got {self.consistency_target_decay}."
            )
        if not 0.0 < self.delta_t < 1.0 / self.num_segments:
            raise ValueError(
                f"`delta_t` must be in (0, 1/num_segments) = (0, {1.0 / self.num_segments}), got {self.delta_t}."
            )
        if self.segment_weights is not None and len(self.segment_weights) != self.num_segments:
            raise ValueError(
                f"`segment_weights` needs one weight per segment ({self.num_segments}), got {self.segment_weights}."
            )
        if self.acr_weight < 0:
            raise ValueError(f"`acr_weight` must be >= 0, got {self.acr_weight}.")
        # Every stage's width is split into channel groups (GroupKAN) or attention heads: check them all
        # here, naming the field, rather than inside the network when the policy is built.
        if self.backbone == "rwkv_kan":
            divisors = {"kan_groups": self.kan_groups} if self.channel_calibration == "group_kan" else {}
            if self.mixer == "attention":
                divisors["attention_heads"] = self.attention_heads
            for name, divisor in divisors.items():
                if divisor < 1 or any(width % divisor != 0 for width in self.down_dims):
                    raise ValueError(
                        f"Every width in `down_dims` {tuple(self.down_dims)} must be divisible by `{name}`={divisor}."
                    )
        if self.task_conditioning:
            if self.task_embedding_dim < 1:
                raise ValueError(f"`task_embedding_dim` must be >= 1, got {self.task_embedding_dim}.")
            if self.tasks is not None:
                check_task_vocabulary(self.tasks)
        elif self.tasks is not None:
            raise ValueError(
                "`tasks` is the vocabulary of `task_conditioning`; set --policy.task_conditioning=true to use it."
            )
        if not self.time_eps <= self.inference.rtc_start_time <= 1.0 - self.delta_t:
            raise ValueError(
                "`inference.rtc_start_time` must lie in the trained time range [time_eps, 1 - delta_t] = "
                f"[{self.time_eps}, {1.0 - self.delta_t}], got {self.inference.rtc_start_time}."
            )

    # --- Features (`policy/features.py`).
    def set_dataset_feature_metadata(self, dataset_features: dict[str, dict]) -> None:
        """LeRobot's `make_policy` calls this with the dataset's features (`adopt_dataset_features`)."""
        features.adopt_dataset_features(self, dataset_features)

    @property
    def depth_input_keys(self) -> set[str]:
        """Input features that are depth maps: named `*_depth`, flagged by the dataset, or calibrated."""
        return features.depth_input_keys(self)

    @property
    def pointcloud_feature(self) -> PolicyFeature | None:
        """The cloud the network reads: built from depth with a calibration, else the `observation.pointcloud` input."""
        return features.pointcloud_feature(self)

    @property
    def image_features(self) -> dict[str, PolicyFeature]:
        """Image encoder inputs: the cameras except depth maps and the RGB ones that only colour the cloud."""
        return features.image_features(self)

    @property
    def observation_features(self) -> dict[str, PolicyFeature]:
        """What the network reads, i.e. the observations after the preprocessor."""
        return features.observation_features(self)

    def validate_features(self) -> None:
        """Check the input/output features once, when the policy is built (names the bad field)."""
        features.check_features(self)

    # --- LeRobot training hooks.
    def get_optimizer_preset(self) -> FusedAdamWConfig:
        return FusedAdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
            fused=self.optimizer_fused,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=0.0,
        )

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    @property
    def executed_window(self) -> tuple[int, int]:
        """[start, stop) of the executed actions in the predicted chunk (also the ACR window, Eq. 25)."""
        start = self.n_obs_steps - 1
        return start, start + self.n_action_steps


register_encoder(KANWeFlowConfig, InferenceConfig)
