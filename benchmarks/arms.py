"""The benchmark's arms: which LeRobot policy, with which `--policy.*` overrides, on which observations.

Every arm trains on the same demos with the same budget. An arm is a policy type plus config overrides;
the same overrides build the policy for the efficiency tables (`efficiency.py`) and become
`lerobot-train` flags (`policy_flags`), so what is timed is what is trained.

- `kanweflow`: the paper's model, defaults of `KANWeFlowConfig`.
- `flowpolicy`: FlowPolicy reproduced on DP3's ConditionalUnet1D (`backbone=unet`) with FlowPolicy's
  own objective (`compute_loss` of zql-kk/FlowPolicy): its time-sampling and segment-end rule
  (`time_sampling=flowpolicy`), the online network as its own consistency target
  (`consistency_target=online`), and no ACR.
- `diffusion`: LeRobot's own Diffusion Policy on images of the same episodes, the baseline a LeRobot
  user would pick: random-init ResNet18 (nothing can be downloaded), 84x84 images as the paper, the
  paper's observation and execution lengths (2 and 3) so every arm acts on the same chunks; horizon 8,
  the shortest LeRobot's 3-stage UNet accepts (a multiple of 2**3).
- Table IV rows (component ablation; every row but the full model has ACR off, as in the paper) and
  Table V rows (RWKV replaced with a CNN / MHSA block, GroupKAN with plain KAN / MLP), plus `no_acr`.
- The objective study (`docs/objective.md`): KAN-We-Flow with and without ACR under
  FlowPolicy's time rule (`kanweflow_fp_rule`, `no_acr_fp_rule`; the paper-rule pair is `kanweflow`,
  `no_acr`), FlowPolicy's whole objective on the RWKV-KAN network (`no_acr_fp_objective`: separates
  the backbone from the objective in the FlowPolicy comparison, and the EMA target from the online
  one), KAN-We-Flow with the online target (`kanweflow_online_target`: whether that target would be
  a better default with ACR on), and the literal loss reduction (`literal_reduction`).
- Evaluation variants: an arm that trains nothing and evaluates another arm's checkpoints with extra
  `lerobot-eval` flags, so both read the same training run. `kanweflow_online_weights` acts with the
  online weights of `kanweflow`'s run instead of their EMA (`--policy.acting_ema.enable=false`): the acting
  EMA's effect, same data, steps and optimizer trajectory.
"""

import json
from dataclasses import dataclass, field, replace

POINTCLOUD_INPUTS = ("observation.state", "observation.pointcloud")
IMAGE_INPUTS = ("observation.state", "observation.image")


@dataclass(frozen=True)
class Arm:
    name: str
    label: str
    policy_type: str
    overrides: dict = field(default_factory=dict)
    inputs: tuple[str, ...] = POINTCLOUD_INPUTS
    # An evaluation variant: the arm whose training runs it evaluates (it trains nothing itself) and the
    # `lerobot-eval` flags it adds. None: the arm trains its own runs.
    evaluates: str | None = None
    eval_flags: tuple[str, ...] = ()
    # True: the paper's widths (the config defaults) whatever widths the scale sets, e.g. to compare
    # the paper's model with the scale's reduced one at equal wall-clock.
    paper_widths: bool = False

    @property
    def uses_images(self) -> bool:
        return "observation.image" in self.inputs

    @property
    def family(self) -> str:
        """Which width overrides of a scale apply: "rwkv_kan", "unet" or "diffusion"."""
        if self.policy_type == "diffusion":
            return "diffusion"
        return self.overrides.get("backbone", "rwkv_kan")


_NO_ACR = {"acr_weight": 0.0}
_FLOWPOLICY_RULE = {"time_sampling": "flowpolicy"}
# FlowPolicy's compute_loss: its time rule, the online network as target, no ACR.
_FLOWPOLICY_OBJECTIVE = {**_FLOWPOLICY_RULE, "consistency_target": "online", **_NO_ACR}

# Arms that differ from `kanweflow` only in how they are trained: the same network acts, so an
# efficiency table would repeat its row.
TRAINING_ONLY_ARMS = (
    "kanweflow_fp_rule",
    "no_acr_fp_rule",
    "no_acr_fp_objective",
    "kanweflow_online_target",
    "literal_reduction",
)


def evaluation_variant(base: Arm, name: str, label: str, eval_flags: tuple[str, ...]) -> Arm:
    """An arm that evaluates `base`'s checkpoints with `eval_flags` added: the same network and
    training, so its config and widths are `base`'s."""
    if base.evaluates is not None:
        raise ValueError(
            f"arm {name!r}: {base.name!r} is itself a variant of {base.evaluates!r}; name that arm"
        )
    return replace(base, name=name, label=label, evaluates=base.name, eval_flags=tuple(eval_flags))


_TRAINED_ARMS = {
    arm.name: arm
    for arm in (
        Arm("kanweflow", "KAN-We-Flow", "kanweflow"),
        Arm("kanweflow_paper_widths", "KAN-We-Flow at the paper's widths", "kanweflow", paper_widths=True),
        Arm(
            "flowpolicy",
            "FlowPolicy (its CFM + DP3 UNet)",
            "kanweflow",
            {"backbone": "unet", **_FLOWPOLICY_OBJECTIVE},
        ),
        Arm(
            "diffusion",
            "Diffusion Policy (LeRobot, images)",
            "diffusion",
            {
                "n_obs_steps": 2,
                "horizon": 8,
                "n_action_steps": 3,
                "drop_n_last_frames": 0,
                "pretrained_backbone_weights": None,
                "resize_shape": (84, 84),
            },
            IMAGE_INPUTS,
        ),
        # Table IV.
        Arm(
            "baseline",
            "T4 baseline (no TM/CM/GroupKAN/ACR)",
            "kanweflow",
            {
                "use_time_mixing": False,
                "use_channel_mixing": False,
                "channel_calibration": "none",
                **_NO_ACR,
            },
        ),
        Arm(
            "tm",
            "T4 + time mixing",
            "kanweflow",
            {"use_channel_mixing": False, "channel_calibration": "none", **_NO_ACR},
        ),
        Arm(
            "tm_cm",
            "T4 + time & channel mixing",
            "kanweflow",
            {"channel_calibration": "none", **_NO_ACR},
        ),
        Arm(
            "tm_gkan",
            "T4 + time mixing + GroupKAN",
            "kanweflow",
            {"use_channel_mixing": False, **_NO_ACR},
        ),
        Arm(
            "cm_gkan",
            "T4 + channel mixing + GroupKAN",
            "kanweflow",
            {"use_time_mixing": False, **_NO_ACR},
        ),
        Arm("no_acr", "KAN-We-Flow without ACR", "kanweflow", dict(_NO_ACR)),
        # Table V.
        Arm("conv_mixer", "T5 RWKV -> CNN block", "kanweflow", {"mixer": "conv"}),
        Arm(
            "attention_mixer",
            "T5 RWKV -> MHSA block",
            "kanweflow",
            {"mixer": "attention"},
        ),
        Arm("kan_calibration", "T5 GroupKAN -> KAN", "kanweflow", {"channel_calibration": "kan"}),
        Arm("mlp_calibration", "T5 GroupKAN -> MLP", "kanweflow", {"channel_calibration": "mlp"}),
        # The objective study.
        Arm(
            "kanweflow_fp_rule",
            "KAN-We-Flow, FlowPolicy's t rule",
            "kanweflow",
            dict(_FLOWPOLICY_RULE),
        ),
        Arm(
            "no_acr_fp_rule",
            "KAN-We-Flow without ACR, FlowPolicy's t rule",
            "kanweflow",
            {**_FLOWPOLICY_RULE, **_NO_ACR},
        ),
        Arm(
            "no_acr_fp_objective",
            "RWKV-KAN net, FlowPolicy's objective (t rule, online target, no ACR)",
            "kanweflow",
            dict(_FLOWPOLICY_OBJECTIVE),
        ),
        Arm(
            "kanweflow_online_target",
            "KAN-We-Flow, online network as consistency target",
            "kanweflow",
            {"consistency_target": "online"},
        ),
        Arm(
            "literal_reduction",
            "KAN-We-Flow, literal loss reduction",
            "kanweflow",
            {"loss_reduction": "paper"},
        ),
    )
}
ARMS = {
    **_TRAINED_ARMS,
    "kanweflow_online_weights": evaluation_variant(
        _TRAINED_ARMS["kanweflow"],
        "kanweflow_online_weights",
        "KAN-We-Flow, acting with the online weights (no EMA)",
        ("--policy.acting_ema.enable=false",),
    ),
}


def training_arm(arm: Arm) -> Arm:
    """The arm whose `lerobot-train` runs `arm` evaluates: its base for a variant, else itself."""
    return arm if arm.evaluates is None else ARMS[arm.evaluates]


def resolve_arms(names: list[str]) -> list[Arm]:
    unknown = [n for n in names if n not in ARMS]
    if unknown:
        raise ValueError(f"--arms: unknown arm(s) {unknown}; expected a comma list of {sorted(ARMS)}")
    return [ARMS[n] for n in names]


def arm_overrides(arm: Arm, width_overrides: dict[str, dict]) -> dict:
    """The arm's config overrides with the scale's widths for its family (the arm's own keys win)."""
    widths = {} if arm.paper_widths else width_overrides.get(arm.family, {})
    return {**widths, **arm.overrides}


def override_flags(overrides: dict) -> list[str]:
    """`--policy.<key>=<value>` for each config override, its value written as draccus parses it."""
    return [f"--policy.{key}={_flag_value(value)}" for key, value in overrides.items()]


def _flag_value(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (tuple, list)):
        return "[" + ",".join(str(v) for v in value) + "]"
    return str(value)


def policy_flags(arm: Arm, overrides: dict, feature_shapes: dict[str, tuple]) -> list[str]:
    """`lerobot-train` flags selecting the arm: type, overrides, and the input features it reads.

    The inputs are given explicitly because one dataset may hold both clouds and images: without them
    LeRobot would feed every `observation.*` key of the dataset to the policy.
    """
    missing = [k for k in arm.inputs if k not in feature_shapes]
    if missing:
        raise ValueError(
            f"arm {arm.name!r} needs dataset features {missing}; the dataset has {sorted(feature_shapes)}"
        )
    inputs = {
        key: {
            "type": "VISUAL" if key == "observation.image" else "STATE",
            "shape": list(feature_shapes[key]),
        }
        for key in arm.inputs
    }
    return [
        f"--policy.type={arm.policy_type}",
        *override_flags(overrides),
        f"--policy.input_features={json.dumps(inputs)}",
    ]
