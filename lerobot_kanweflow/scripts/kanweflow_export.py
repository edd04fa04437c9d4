"""`kanweflow-export`: write a policy's act path as an ONNX file for `--policy.inference.backend=onnxruntime`.

    kanweflow-export --policy.path=outputs/train/.../pretrained_model
    kanweflow-export --policy.path=DIR --output=policy.onnx --quantize=int8

What the file holds, and the int8 check: `export/onnx_export.py`.
"""

# No `from __future__ import annotations`: lerobot.configs.parser.wrap reads the real config class
# from `export_main`'s annotation.
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from lerobot.configs import parser
from lerobot.utils.utils import init_logging

from lerobot_kanweflow.export.onnx_export import INT8_TOLERANCE, QUANTIZATIONS, default_output, export_onnx
from lerobot_kanweflow.modeling_kanweflow import KANWeFlowPolicy
from lerobot_kanweflow.scripts.policy_path_config import PolicyPathConfig


@dataclass
class ExportConfig(PolicyPathConfig):
    # Where to write; None = `model.onnx` (or `model.int8.onnx` with --quantize=int8) in the checkpoint
    # directory.
    output: str | None = None
    # None (float32, the default) or "int8" (dynamic 8-bit weights; see `export/onnx_export.py`).
    quantize: str | None = None
    # With --quantize=int8: the largest |action difference| from the float graph (normalised units, the
    # chunk lies in [-1, 1]) that the exporter accepts on its sample observations before writing the file.
    int8_tolerance: float = INT8_TOLERANCE

    tool: ClassVar[str] = "kanweflow-export"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.quantize not in QUANTIZATIONS:
            raise ValueError(
                f"--quantize must be one of {QUANTIZATIONS[1:]} or absent, got {self.quantize!r}"
            )
        if not self.int8_tolerance > 0:
            raise ValueError(f"--int8_tolerance must be positive, got {self.int8_tolerance!r}")


@parser.wrap()
def export_main(cfg: ExportConfig) -> Path:
    checkpoint = cfg.policy.pretrained_path
    policy = KANWeFlowPolicy.from_pretrained(checkpoint, config=cfg.policy)
    output = Path(cfg.output) if cfg.output else default_output(checkpoint, cfg.quantize)
    export_onnx(policy, output, cfg.quantize, cfg.int8_tolerance)
    logging.info(
        "Wrote %s; act with it: --policy.inference.backend=onnxruntime --policy.inference.onnx_path=%s",
        output,
        output,
    )
    return output


def main() -> None:
    init_logging()
    export_main()


if __name__ == "__main__":
    main()
