"""The policy's observation encoder: DP3's state MLP and point encoder, plus optional image encoders,
applied to every observation step and concatenated into the UNet's global condition.

Per step: [point feature (pointcloud_out_dim), state feature (state_hidden_dims[-1]),
image features (image_out_dim each, in `image_shapes` order)], DP3's order (point cloud, then state).
The state MLP is DP3's `create_mlp(S, 64, [64], ReLU)`: Linear(S, 64) -> ReLU -> Linear(64, 64).
With a Meta-World input (1024 x 3 cloud, 9-d state, n_obs_steps = 2) the output is 2 * 128 = 256.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lerobot_kanweflow.model.image_encoder import ImageEncoder
from lerobot_kanweflow.model.point_encoder import PointCloudEncoder

STATE_KEY = "observation.state"
POINTCLOUD_KEY = "observation.pointcloud"


def _state_mlp(state_dim: int, hidden_dims: Sequence[int]) -> nn.Sequential:
    hidden_dims = list(hidden_dims)
    if not hidden_dims:
        raise ValueError("state_hidden_dims: expected at least one width")
    layers: list[nn.Module] = []
    width = state_dim
    for hidden in hidden_dims[:-1]:
        layers += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    layers.append(nn.Linear(width, hidden_dims[-1]))
    return nn.Sequential(*layers)


class ObservationEncoder(nn.Module):
    """obs dict -> (B, n_obs * feature_dim).

    obs holds, for the modalities given at construction, "observation.state" (B, n_obs, S),
    "observation.pointcloud" (B, n_obs, N, 3|6) and each image key (B, n_obs, C, H, W).
    The observation steps are folded into the batch, so each encoder runs once.
    """

    def __init__(
        self,
        state_dim: int | None,
        pointcloud_shape: tuple[int, int] | None,
        image_shapes: dict[str, tuple[int, int, int]] | None = None,
        state_hidden_dims: Sequence[int] = (64, 64),
        pointcloud_hidden_dims: Sequence[int] = (64, 128, 256),
        pointcloud_out_dim: int = 64,
        image_out_dim: int = 64,
        image_resize: tuple[int, int] = (84, 84),
        image_backbone: str | None = None,
    ):
        super().__init__()
        image_shapes = dict(image_shapes or {})
        if state_dim is None and pointcloud_shape is None and not image_shapes:
            raise ValueError(
                "ObservationEncoder: expected at least one of state_dim, pointcloud_shape, image_shapes"
            )
        self.feature_dim = 0
        self.pointcloud_encoder = None
        if pointcloud_shape is not None:
            if len(pointcloud_shape) != 2:
                raise ValueError(f"pointcloud_shape: expected (num_points, 3 | 6), got {pointcloud_shape}")
            self.pointcloud_encoder = PointCloudEncoder(
                pointcloud_shape[1], pointcloud_hidden_dims, pointcloud_out_dim
            )
            self.feature_dim += pointcloud_out_dim
        self.state_encoder = None
        if state_dim is not None:
            if state_dim < 1:
                raise ValueError(f"state_dim: expected >= 1, got {state_dim}")
            self.state_encoder = _state_mlp(state_dim, state_hidden_dims)
            self.state_dim = state_dim
            self.feature_dim += list(state_hidden_dims)[-1]
        self.image_keys = list(image_shapes)
        self.image_encoders = nn.ModuleDict()
        for index, (key, shape) in enumerate(image_shapes.items()):
            if len(shape) != 3:
                raise ValueError(f"image_shapes[{key!r}]: expected (C, H, W), got {shape}")
            # ModuleDict keys may not contain '.', so encoders are stored by position.
            self.image_encoders[str(index)] = ImageEncoder(
                shape[0], image_out_dim, image_resize, image_backbone
            )
            self.feature_dim += image_out_dim

    def _get(self, obs: dict[str, Tensor], key: str, trailing_dims: int) -> Tensor:
        if key not in obs:
            raise KeyError(f"{key}: missing from the observation batch (have {sorted(obs)})")
        value = obs[key]
        if value.ndim != 2 + trailing_dims:
            raise ValueError(
                f"{key}: expected (B, n_obs, ...) with {trailing_dims} feature axes, got {tuple(value.shape)}"
            )
        return value

    def forward(self, obs: dict[str, Tensor]) -> Tensor:
        """obs: see the class docstring -> (B, n_obs * feature_dim)."""
        features = []
        batch_steps = None
        if self.pointcloud_encoder is not None:
            points = self._get(obs, POINTCLOUD_KEY, 2)
            batch_steps = points.shape[:2]
            features.append(self.pointcloud_encoder(points.flatten(0, 1)))
        if self.state_encoder is not None:
            state = self._get(obs, STATE_KEY, 1)
            if state.shape[-1] != self.state_dim:
                raise ValueError(
                    f"{STATE_KEY}: expected last dimension {self.state_dim}, got {tuple(state.shape)}"
                )
            batch_steps = batch_steps or state.shape[:2]
            features.append(self.state_encoder(state.flatten(0, 1)))
        for index, key in enumerate(self.image_keys):
            images = self._get(obs, key, 3)
            batch_steps = batch_steps or images.shape[:2]
            features.append(self.image_encoders[str(index)](images.flatten(0, 1)))
        # Compared pairwise rather than collected in a set: under torch.export a dynamic batch size is
        # a symbolic int, which cannot be hashed (the ONNX export traces this forward).
        rows = [f.shape[0] for f in features]
        if any(row != rows[0] for row in rows[1:]):
            raise ValueError(f"observation keys disagree on batch * n_obs: {rows}")
        batch, steps = batch_steps
        return torch.cat(features, dim=-1).reshape(batch, steps * self.feature_dim)
