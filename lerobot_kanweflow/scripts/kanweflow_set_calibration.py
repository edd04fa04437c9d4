"""`kanweflow-set-calibration`: attach or replace the depth calibration of a trained checkpoint.

    kanweflow-set-calibration --policy.path=<checkpoint> --calibration=<calibration.json> --output=<new checkpoint>

Writes a new checkpoint directory; `--policy.depth.sampling`, `--policy.depth.voxel_size_m`,
`--policy.depth.min_valid_m`, `--policy.depth.max_empty_frames` and `--policy.depth.support_planes`
may change the depth step's settings on the way. What is checked and rewritten: `checkpoint_calibration.py`.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the real config class
# from `set_calibration_main`'s annotation.
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from lerobot.configs import parser
from lerobot.utils.utils import init_logging

from lerobot_kanweflow.checkpoint_calibration import set_calibration
from lerobot_kanweflow.scripts.policy_path_config import PolicyPathConfig


@dataclass
class SetCalibrationConfig(PolicyPathConfig):
    # The calibration JSON file (`kanweflow-depth-calibration/1`).
    calibration: str | None = None
    # The new checkpoint directory; must not exist.
    output: str | None = None

    tool: ClassVar[str] = "kanweflow-set-calibration"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.calibration or not self.output:
            raise ValueError(
                f"{self.tool} needs `--calibration=<calibration.json>` and `--output=<new directory>`."
            )


@parser.wrap()
def set_calibration_main(cfg: SetCalibrationConfig) -> Path:
    checkpoint = cfg.policy.pretrained_path
    # As saved: the config of the new directory must not point at the old one.
    cfg.policy.pretrained_path = None
    return set_calibration(checkpoint, cfg.calibration, cfg.output, config=cfg.policy)


def main() -> None:
    init_logging()
    set_calibration_main()


if __name__ == "__main__":
    main()
