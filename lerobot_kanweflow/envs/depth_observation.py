"""Depth maps in the layout of a LeRobot depth camera, from the env to the policy.

A LeRobot robot's depth camera emits `<cam>_depth` as an (H, W, 1) uint16 array in millimetres, and
`lerobot-rollout` (`lerobot.policies.utils.prepare_observation_for_inference`) hands it to the policy
as a uint16 (1, 1, H, W) tensor under `observation.images.<cam>_depth`. The envs emit the same array
(`to_millimetres`); in `lerobot-eval`, `preprocess_observation` passes it through as float32
(B, H, W, 1), and `DepthCameraFrameStep` (the env preprocessor of the point-cloud env types) turns
that back into the uint16 (B, 1, H, W) tensor a deployed policy gets. Millimetre integers up to
65535 are exact in float32, so the round trip loses nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep

UINT16_MAX = 65535


def to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) depth in metres -> (H, W, 1) uint16 millimetres, rounded, saturating at 65.535 m."""
    depth_mm = np.rint(np.asarray(depth_m, dtype=np.float64) * 1000.0)
    return np.clip(depth_mm, 0, UINT16_MAX).astype(np.uint16)[..., None]


@dataclass
class DepthCameraFrameStep(ObservationProcessorStep):
    """float32 (B, H, W, 1) millimetres -> uint16 (B, 1, H, W), for each key in `depth_keys`."""

    depth_keys: list[str] = field(default_factory=list)

    def observation(self, observation):
        for key in self.depth_keys:
            depth = observation[key]
            if depth.ndim != 4 or depth.shape[-1] != 1:
                raise ValueError(
                    f"{key}: expected a (B, H, W, 1) depth batch, got shape {tuple(depth.shape)}"
                )
            depth = depth.permute(0, 3, 1, 2).round().clamp(0, UINT16_MAX)
            observation[key] = depth.to(torch.uint16).contiguous()
        return observation

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        # The policy features of the depth keys are already channel-first (1, H, W).
        return features
