"""`kanweflow-record`: record point-cloud demonstrations into a LeRobotDataset (v3).

    kanweflow-record --env.type=metaworld_pointcloud --env.task=reach-v3 \
        --dataset.repo_id=local/reach_pc --dataset.root=DIR --dataset.num_episodes=10
    kanweflow-record --env.type=adroit_pointcloud --env.task=door --source=minari \
        --minari.dataset_path=~/.minari/datasets/D4RL/door/expert-v2 \
        --dataset.repo_id=local/door_pc --dataset.root=DIR --dataset.num_episodes=10

Sources, the dataset's features, `--resume` and the recording log: `record.py`.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the real config class
# from `record_main`'s annotation.
from pathlib import Path

from lerobot.configs import parser
from lerobot.utils.utils import init_logging

from lerobot_kanweflow.record import RecordConfig, record


@parser.wrap()
def record_main(cfg: RecordConfig) -> Path:
    return record(cfg)


def main() -> None:
    init_logging()
    record_main()


if __name__ == "__main__":
    main()
