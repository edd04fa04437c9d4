"""Checks and cleaning of the observations a KAN-We-Flow policy receives (batches and env steps).

Bad input must fail loudly with the feature's name and the expected shape, never become NaN
actions. The one thing repaired rather than refused is a cloud with *some* non-finite points
(depth holes, sensor dropouts): each such point is replaced by a copy of a finite point of the same
cloud. The DP3 point encoder max-pools over points, so a duplicated point changes nothing: the
result equals encoding the finite points alone. A cloud with no finite point is refused.

For the same reason the encoder accepts any number of points: a cloud with fewer (or more) points
than the configured N is encoded as it is (no resampling needed); a warning says so once.
Images of any height and width are accepted too (the image encoder resizes every frame to
`image_resize_shape` anyway, so a policy trained on 84x84 frames acts on a 480x480 camera); only
their channel count must match the checkpoint's.
"""

import logging
from collections.abc import Iterable

import torch
from torch import Tensor

from lerobot.configs.types import FeatureType, PolicyFeature

from .constants import OBS_POINTCLOUD, is_image_key

_warned_point_counts: set[tuple[int, int]] = set()


def check_observations(
    observations: dict[str, Tensor], features: dict[str, PolicyFeature], leading_dims: int
) -> dict[str, Tensor]:
    """Validate `observations` against `features` and return a cleaned shallow copy.

    Args:
        observations: feature key -> tensor of shape (*leading, *feature.shape); the input is not mutated.
        features: the policy's input features.
        leading_dims: number of leading batch/time dims: 2 for (B, n_obs, ...), 1 for (B, ...).

    Raises:
        ValueError: naming the feature, when one is missing, has the wrong shape or non-finite values.
    """
    missing = sorted(k for k in features if k not in observations)
    if missing:
        expected = {k: tuple(features[k].shape) for k in missing}
        raise ValueError(f"Missing observation features {missing}; expected shapes (per step) {expected}.")
    cleaned = dict(observations)
    for key, feature in features.items():
        value = observations[key]
        if not isinstance(value, Tensor):
            raise ValueError(f"`{key}` must be a torch.Tensor, got {type(value).__name__}.")
        expected = tuple(feature.shape)
        got = tuple(value.shape[leading_dims:])
        if key == OBS_POINTCLOUD:
            if len(got) != 2 or got[1] != expected[1] or got[0] < 1:
                raise ValueError(
                    f"`{key}` must have shape (..., N, {expected[1]}) (configured N={expected[0]}), got "
                    f"{tuple(value.shape)}."
                )
            if got[0] != expected[0] and (got[0], expected[0]) not in _warned_point_counts:
                _warned_point_counts.add((got[0], expected[0]))
                logging.warning(
                    f"`{key}` has {got[0]} points, the policy was configured with {expected[0]}; the point "
                    "encoder max-pools over points, so the cloud is used as it is."
                )
            cleaned[key] = replace_non_finite_points(value, key)
            continue
        if is_image_key(key) or feature.type is FeatureType.VISUAL:
            if len(got) != 3 or got[0] != expected[0]:
                raise ValueError(
                    f"`{key}` must have shape (..., {expected[0]}, H, W) ({expected[0]} channels, any height and "
                    f"width), got {tuple(value.shape)}."
                )
        elif got != expected:
            raise ValueError(
                f"`{key}` must have shape (..., {', '.join(map(str, expected))}), got {tuple(value.shape)}."
            )
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise ValueError(f"`{key}` contains NaN or infinite values; expected finite values.")
    return cleaned


def check_trailing_shapes(
    observations: dict[str, Tensor], shapes: dict[str, tuple[int, ...]], image_keys: Iterable[str] = ()
) -> None:
    """Check that each present feature ends with its per-step shape (any leading batch/time dims).

    For the cloud only the values per point are checked (any point count is accepted); for the
    features in `image_keys`, (C, H, W) images, only the channel count (any height and width).
    Missing features are left for `check_observations` to report. Raises ValueError naming the feature.
    """
    image_keys = set(image_keys)
    for key, expected in shapes.items():
        value = observations.get(key)
        if not isinstance(value, Tensor):
            continue
        expected = tuple(expected)
        if key == OBS_POINTCLOUD:
            ok, wanted = value.dim() >= 2 and value.shape[-1] == expected[-1], f"(..., N, {expected[-1]})"
        elif key in image_keys:
            ok = value.dim() >= 3 and value.shape[-3] == expected[0]
            wanted = f"(..., {expected[0]}, H, W) ({expected[0]} channels, any height and width)"
        else:
            ok = (
                value.dim() >= len(expected) and tuple(value.shape[value.dim() - len(expected) :]) == expected
            )
            wanted = f"(..., {', '.join(map(str, expected))})"
        if not ok:
            raise ValueError(
                f"`{key}` has shape {tuple(value.shape)}, but this policy was trained with {wanted}; the data or "
                "environment does not provide the observations the checkpoint expects."
            )


def replace_non_finite_points(cloud: Tensor, key: str = OBS_POINTCLOUD) -> Tensor:
    """Replace points with any non-finite coordinate by the first finite point of their cloud.

    cloud: (..., N, D) -> (..., N, D). Raises ValueError if some cloud has no finite point.
    """
    finite = torch.isfinite(cloud).all(dim=-1)  # (..., N)
    if bool(finite.all()):
        return cloud
    if not bool(finite.any(dim=-1).all()):
        raise ValueError(f"`{key}` contains a cloud in which no point is finite; cannot encode it.")
    first_finite = finite.int().argmax(dim=-1, keepdim=True)  # (..., 1)
    fill = torch.gather(cloud, -2, first_finite.unsqueeze(-1).expand(*first_finite.shape, cloud.shape[-1]))
    return torch.where(finite.unsqueeze(-1), cloud, fill)
