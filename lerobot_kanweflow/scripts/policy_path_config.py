"""`PolicyPathConfig`: the base config of the tools that read a trained checkpoint (`--policy.path`)."""

# No `from __future__ import annotations`: draccus reads the real field types of the subclasses.
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig

from lerobot_kanweflow.constants import POLICY_TYPE


@dataclass
class PolicyPathConfig:
    """`--policy.path=DIR`, a checkpoint's `pretrained_model` directory, loaded as `lerobot-eval` loads it.

    The saved config is read with every `--policy.<field>=...` flag applied on top (say
    `--policy.device=cpu`), and `policy.pretrained_path` is the directory. The directory itself is
    only read. Subclasses set `tool` (their command, for the error messages) and call
    `super().__post_init__()` first.
    """

    # Filled from `--policy.path=DIR` and the `--policy.*` overrides; never given directly.
    policy: PreTrainedConfig | None = None

    tool: ClassVar[str] = "this tool"

    def __post_init__(self) -> None:
        path = parser.get_path_arg("policy")
        if not path:
            raise ValueError(
                f"{self.tool} needs `--policy.path=DIR` (a checkpoint's pretrained_model directory)."
            )
        overrides = parser.get_yaml_overrides("policy") + (parser.get_cli_overrides("policy") or [])
        self.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
        self.policy.pretrained_path = Path(path)
        if self.policy.type != POLICY_TYPE:
            raise ValueError(
                f"--policy.path: {self.tool} reads `{POLICY_TYPE}` policies; {path} holds a "
                f"{self.policy.type!r} policy."
            )

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]
