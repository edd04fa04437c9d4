"""Dropping the large horizontal surfaces things stand on (a table, a raised platform) from a cloud.

Farthest point sampling spreads a cloud's N points by surface area, and the point encoder max-pools
over points, so a surface that holds most of the crop (sweep-into-v3's platform: 78% of its valid
points within 2 mm of height; a real table under a crop floor set a little low) takes most of the
samples and most of the encoder's channels, and the small object standing on it gets a few of each.
A fixed crop floor fixes that for one scene only. Here each frame finds its own support planes:

    heights of the frame's valid points --1 mm histogram--> the `SUPPORT_PLANE_THICKNESS_M` window
    holding the most points --at least `SUPPORT_PLANE_SHARE` of the valid points?--> a support plane:
    its points become invalid; repeated on what is left (at most 1 / share planes can exist)

Horizontal means horizontal in the base frame (the crop box's frame): a table the robot stands on,
a platform on the table. Object surfaces stay: at 128 x 128 on Meta-World's medium tier, the largest
horizontal face that is not a support (box-close-v3's lid, hammer-v3's nail box) holds 20% of the
valid points, the platform 78%. A frame whose valid points all lie on support planes keeps them, so
a cloud is never emptied by this step. Only counts, comparisons and an integer histogram: the result
is exact, the same on every device for the same points.
"""

from __future__ import annotations

import torch
from torch import Tensor

SUPPORT_PLANE_MODES = ("remove", "keep")
# Of a frame's valid points, the least share a height window must hold to be a support plane: above
# an object's own largest face (20% on Meta-World's medium tier), below a platform or table (78%).
SUPPORT_PLANE_SHARE = 0.4
# Height of the window: a simulated plane lies within 2 mm (depth in whole millimetres along a slanted
# ray), a depth camera's within its noise at the table's distance, a few millimetres for a
# structured-light sensor at 1 m. An object keeps everything above the window.
SUPPORT_PLANE_THICKNESS_M = 0.01
# Histogram resolution, where the window may start.
_BIN_M = 0.001
_MAX_PLANES = int(1 / SUPPORT_PLANE_SHARE)


def check_support_planes(name: str, value: str) -> None:
    """Raise naming the config field `name` unless `value` is one of `SUPPORT_PLANE_MODES`."""
    if value not in SUPPORT_PLANE_MODES:
        raise ValueError(
            f'`{name}` must be one of {SUPPORT_PLANE_MODES} ("keep": the crop box alone, DP3\'s clouds), got {value!r}.'
        )


def off_support_planes(heights: Tensor, valid: Tensor, floor_m: float, ceiling_m: float) -> Tensor:
    """Valid points that do not lie on a support plane of their frame (module docstring).

    Args:
        heights: (F, P) z of every point in the base frame, metres (any value where not valid).
        valid: (F, P) bool, the points to consider (inside the crop box).
        floor_m, ceiling_m: the crop box's z range, which bounds every valid height.

    Returns:
        (F, P) bool: `valid` without the points of each frame's support planes; a frame left with no
        point keeps `valid`.
    """
    frames = heights.shape[0]
    num_bins = int((ceiling_m - floor_m) / _BIN_M) + 1
    window = min(round(SUPPORT_PLANE_THICKNESS_M / _BIN_M), num_bins)
    # Invalid heights (any value, NaN and infinities included) land in some bin and are never counted;
    # truncation is the floor of the clamped, non-negative positions.
    bins = ((heights - floor_m) / _BIN_M).nan_to_num_(0.0).clamp_(0, num_bins - 1).to(torch.int64)
    total = valid.sum(dim=1)
    keep = valid.clone()
    for _ in range(_MAX_PLANES):
        histogram = torch.zeros(frames, num_bins + 1, dtype=torch.int64, device=heights.device)
        histogram[:, 1:].scatter_add_(1, bins, keep.to(torch.int64))
        cumulative = histogram.cumsum(dim=1)
        # in_window[:, s]: points in bins [s, s + window); max() takes the lowest s of a tie.
        in_window = cumulative[:, window:] - cumulative[:, :-window]
        most, start = in_window.max(dim=1)
        # float32 holds these counts exactly (< 2**24 points per frame).
        is_plane = most.to(torch.float32) >= SUPPORT_PLANE_SHARE * total.to(torch.float32)
        if not bool(is_plane.any()):
            break
        start = start.unsqueeze(1)
        on_plane = (bins >= start) & (bins < start + window) & is_plane.unsqueeze(1)
        keep &= ~on_plane
    return torch.where(keep.any(dim=1, keepdim=True), keep, valid)
