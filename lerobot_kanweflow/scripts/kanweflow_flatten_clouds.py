"""`kanweflow-flatten-clouds`: rewrite a dataset recorded with (N, D) clouds to the flat layout.

    kanweflow-flatten-clouds --root=DIR --output_root=NEW_DIR

What is written, and why clouds are stored flat: `cloud_layout.py`.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the real config class
# from `flatten_main`'s annotation.
from dataclasses import dataclass
from pathlib import Path

from lerobot.configs import parser
from lerobot.utils.utils import init_logging

from lerobot_kanweflow.cloud_layout import flatten_cloud_dataset
from lerobot_kanweflow.constants import OBS_POINTCLOUD


@dataclass
class FlattenCloudsConfig:
    # The dataset folder (LeRobotDataset v3) with (N, D) clouds; it is only read.
    root: str | None = None
    # A new folder for the converted dataset.
    output_root: str | None = None
    # The cloud feature.
    key: str = OBS_POINTCLOUD

    def __post_init__(self) -> None:
        if not self.root or not self.output_root:
            raise ValueError(
                "kanweflow-flatten-clouds needs `--root=<dataset folder>` and `--output_root=<new folder>`."
            )


@parser.wrap()
def flatten_main(cfg: FlattenCloudsConfig) -> Path:
    return flatten_cloud_dataset(cfg.root, cfg.output_root, cfg.key)


def main() -> None:
    init_logging()
    flatten_main()


if __name__ == "__main__":
    main()
