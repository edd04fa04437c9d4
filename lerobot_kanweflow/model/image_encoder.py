"""A compact image encoder for the 2D variant: random initialisation, works offline.

Images of any resolution are resized (bilinear) to `resize` (DP3 / the paper use 84 x 84), then a
four-layer ReLU CNN (32-64-128-128 channels, three stride-2 convolutions), global average pooling
and Linear + LayerNorm to `out_dim` (the same output head as the point encoder). A torchvision
backbone can be asked for by name (`backbone="resnet18"`): it is only constructed then, with
`backbone_weights=None` (random) unless weights are named explicitly, since nothing can be
downloaded at run time here.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


def _torchvision_trunk(name: str, weights: str | None) -> tuple[nn.Module, int]:
    """A torchvision classifier without its last layer, and the width of its pooled features."""
    import torchvision  # only imported when a backbone is requested

    model = torchvision.models.get_model(name, weights=weights)
    if hasattr(model, "fc"):
        width = model.fc.in_features
        model.fc = nn.Identity()
    elif hasattr(model, "classifier"):
        last = [m for m in model.classifier.modules() if isinstance(m, nn.Linear)][0]
        width = last.in_features
        model.classifier = nn.Identity()
    else:
        raise ValueError(f"image_backbone: {name!r} has neither `fc` nor `classifier` to remove")
    return model, width


class ImageEncoder(nn.Module):
    """(B, C, H, W) float images -> (B, out_dim)."""

    def __init__(
        self,
        in_channels: int = 3,
        out_dim: int = 64,
        resize: tuple[int, int] = (84, 84),
        backbone: str | None = None,
        backbone_weights: str | None = None,
    ):
        super().__init__()
        if len(resize) != 2 or min(resize) < 8:
            raise ValueError(f"image_resize: expected (height, width) of at least 8 pixels, got {resize}")
        self.in_channels = in_channels
        self.resize = (int(resize[0]), int(resize[1]))
        if backbone is None:
            widths = (32, 64, 128, 128)
            strides = (2, 2, 2, 1)
            layers: list[nn.Module] = []
            channels = in_channels
            for width, stride in zip(widths, strides, strict=True):
                layers += [nn.Conv2d(channels, width, 3, stride=stride, padding=1), nn.ReLU()]
                channels = width
            self.trunk = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
            feature_width = channels
        else:
            if in_channels != 3:
                raise ValueError(f"image channels: a torchvision backbone expects 3, got {in_channels}")
            self.trunk, feature_width = _torchvision_trunk(backbone, backbone_weights)
        self.projection = nn.Sequential(nn.Linear(feature_width, out_dim), nn.LayerNorm(out_dim))

    def forward(self, images: Tensor) -> Tensor:
        """images: (B, C, H, W) -> (B, out_dim)."""
        if images.ndim != 4 or images.shape[1] != self.in_channels:
            raise ValueError(
                f"images: expected shape (B, {self.in_channels}, H, W), got {tuple(images.shape)}"
            )
        if tuple(images.shape[-2:]) != self.resize:
            images = F.interpolate(images, size=self.resize, mode="bilinear", align_corners=False)
        return self.projection(self.trunk(images))
