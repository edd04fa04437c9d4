"""Sampling N points from each frame's valid points, batched over frames, in torch.

    points (F, M, D) + valid (F, M) --pack_valid--> packed (F, K, D), counts (F,) --sample_points--> (F, N, D)

Methods (`SAMPLING_METHODS`):
    fps        greedy farthest point sampling on xyz from the first point (DP3's choice), exact.
    random     uniform without replacement.
    voxel      uniform over one point per occupied voxel first, then over the others.
    voxel_fps  farthest point sampling over one point per occupied voxel: deterministic and spatially
               even like `fps`, over far fewer candidates for a large depth map (not the same points
               as `fps`: an approximation of it).

FPS is N sequential steps, each updating every point's distance to the chosen set. Three forms pick
the same points to the bit (`FPS_FORMS`), one for each kind of call:
    loop    a CPU call of few points (a simulated camera's frame, a live frame): the plain greedy loop,
            compiled by numba (`_loop_farthest_point_indices`). The torch forms cost a few operator
            dispatches per step whatever the size, which is most of a small frame's time.
    pruned  a CPU batch of many points (a training batch, a large depth map): the points are grouped
            into small spatially compact chunks, and a step only updates the chunks whose bounding box
            is nearer the new centre than their farthest point's distance to the chosen set, i.e. the
            only chunks where a distance can shrink. After the first steps the chosen set covers most
            of the scene and few chunks are touched, so the work per step falls from all K points to a
            small fraction.
    dense   a GPU: every point's distance at every step, in a handful of whole-array operations.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import Tensor

SAMPLING_METHODS = ("fps", "random", "voxel", "voxel_fps")
FPS_FORMS = ("loop", "pruned", "dense")
# CPU batches of at least this many points (frames x packed width) take the pruned FPS, which can use
# torch's threads; below it, the compiled loop's one pass per step costs less.
PRUNED_FPS_MIN_POINTS = 32768
# Points per chunk of the pruned FPS: a chunk's box must stay tight, and the boxes few.
FPS_CHUNK_POINTS = 64
_MORTON_BITS = 10  # per axis, a 1024^3 grid over each frame's bounding box
_INDEX_MASK = 2**32 - 1  # low half of a farthest-point key: the point index, reversed


def pack_valid(points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Move each frame's valid points to the front, in their order.

    points (F, M, D), valid (F, M) -> packed (F, K, D) with K = the largest valid count (columns past
    a frame's count are zero), counts (F,).
    """
    counts = valid.sum(dim=1)
    width = int(counts.max()) if counts.numel() else 0
    # Invalid points go to a scratch column `width`, dropped afterwards.
    target = torch.where(valid, valid.cumsum(dim=1) - 1, width)
    packed = points.new_zeros(points.shape[0], width + 1, points.shape[2])
    packed.scatter_(1, target.unsqueeze(-1).expand_as(points), points)
    return packed[:, :width], counts


def farthest_point_indices(xyz: Tensor, counts: Tensor, num_samples: int, form: str | None = None) -> Tensor:
    """Greedy farthest point sampling of every frame at once, starting at column 0.

    xyz (F, K, 3) packed points (the first counts[f] columns of frame f are its points);
    returns (F, num_samples) column indices. Each step adds the point farthest (squared Euclidean,
    float32) from those chosen so far, ties to the lowest column, as a plain greedy loop over the
    points in order picks them. Only meaningful for frames with counts > num_samples.

    form: one of `FPS_FORMS`, or None to pick it for the batch: on a CPU the loop below
    `PRUNED_FPS_MIN_POINTS` points and the pruned form from there, on a GPU the dense form (the pruned
    form's per-step `nonzero` would wait for the device every step); all give the same indices.
    """
    if form is None:
        if xyz.device.type != "cpu":
            form = "dense"
        else:
            form = "pruned" if xyz.shape[0] * xyz.shape[1] >= PRUNED_FPS_MIN_POINTS else "loop"
    samplers = {
        "loop": _loop_farthest_point_indices,
        "pruned": _pruned_farthest_point_indices,
        "dense": _dense_farthest_point_indices,
    }
    if form not in samplers:
        raise ValueError(f"FPS form must be one of {FPS_FORMS}, got {form!r}.")
    return samplers[form](xyz.to(torch.float32), counts, num_samples)


def _farthest_point_loop(planes: np.ndarray, counts: np.ndarray, num_samples: int) -> np.ndarray:
    """The greedy loop, for numba: planes (F, 3, K) float32 coordinates, counts (F,) -> (F, num_samples) int64.

    The arithmetic of the torch forms, ((dx^2 + dy^2) + dz^2) in float32, in that order, and the first
    column at the largest distance. numba compiles without fastmath, so neither contraction into fused
    multiply-adds nor reordering changes a rounding: the same bits on any CPU. The distances are kept as
    their int32 bits, which order like the float32 values >= 0: the minimum and the running maximum then
    vectorise, which over floats they do only under fastmath. One plane per coordinate, for the same reason.
    """
    frames = planes.shape[0]
    chosen = np.zeros((frames, num_samples), dtype=np.int64)
    for f in range(frames):
        x, y, z = planes[f, 0], planes[f, 1], planes[f, 2]
        count = counts[f]
        if count == 0:
            continue
        squared = np.empty(count, dtype=np.float32)
        squared_bits = squared.view(np.int32)
        distance_bits = np.full(count, np.inf, dtype=np.float32).view(np.int32)
        farthest = 0
        for step in range(num_samples):
            chosen[f, step] = farthest
            cx, cy, cz = x[farthest], y[farthest], z[farthest]
            for i in range(count):
                dx, dy, dz = x[i] - cx, y[i] - cy, z[i] - cz
                squared[i] = (dx * dx + dy * dy) + dz * dz
            largest = np.int32(-1)
            for i in range(count):
                nearest = min(distance_bits[i], squared_bits[i])
                distance_bits[i] = nearest
                largest = max(largest, nearest)
            farthest = 0
            while distance_bits[farthest] != largest:
                farthest += 1
    return chosen


@functools.cache
def _compiled_farthest_point_loop():
    # numba is imported and the loop compiled (or read from numba's cache) on the first loop-form call,
    # not when the plugin is imported.
    import numba

    return numba.njit(cache=True, nogil=True)(_farthest_point_loop)


def _loop_farthest_point_indices(xyz: Tensor, counts: Tensor, num_samples: int) -> Tensor:
    """FPS as the plain loop, compiled: K work per step without torch's per-operation dispatch."""
    planes = xyz.detach().permute(0, 2, 1).contiguous().cpu().numpy()
    chosen = _compiled_farthest_point_loop()(planes, counts.cpu().numpy().astype(np.int64), num_samples)
    return torch.from_numpy(chosen).to(xyz.device)


def _squared_distance(planes: Tensor, centre: Tensor) -> Tensor:
    """planes (3, *shape) coordinates, centre (3, ...) broadcastable -> (*shape) squared distance.

    One arithmetic for the torch forms and the loop, ((dx^2 + dy^2) + dz^2) in float32, so that they
    agree to the bit. Four whole-array operations, whose dispatch is most of a small frame's step.
    """
    squared = torch.sub(planes, centre).square_()
    return squared[0].add_(squared[1]).add_(squared[2])


def _dense_farthest_point_indices(xyz: Tensor, counts: Tensor, num_samples: int) -> Tensor:
    """FPS updating every point's distance at every step: F x K work per step, in a handful of operations."""
    frames, width, _ = xyz.shape
    # One contiguous (F, K) plane per coordinate: each step reads each plane once.
    planes = xyz.permute(2, 0, 1).contiguous()
    columns = torch.arange(width, device=xyz.device)
    # Distance to the chosen set; -1 keeps padding columns from ever being the farthest.
    distance = torch.where(columns < counts[:, None], torch.inf, -1.0).to(xyz.dtype)
    farthest = torch.zeros(frames, 1, dtype=torch.long, device=xyz.device)
    chosen = []
    for _ in range(num_samples):
        chosen.append(farthest)
        centre = planes.gather(2, farthest.expand(3, frames, 1))  # (3, F, 1)
        torch.minimum(distance, _squared_distance(planes, centre), out=distance)
        farthest = distance.argmax(dim=1, keepdim=True)
    return torch.cat(chosen, dim=1)


def _morton_codes(cells: Tensor) -> Tensor:
    """(..., 3) int64 grid cells in [0, 2^10) -> (...) Z-order codes: nearby codes are nearby cells."""

    def spread(value: Tensor) -> Tensor:  # bit i of a 10-bit value -> bit 3i
        value = (value | (value << 16)) & 0x030000FF
        value = (value | (value << 8)) & 0x0300F00F
        value = (value | (value << 4)) & 0x030C30C3
        return (value | (value << 2)) & 0x09249249

    return spread(cells[..., 0]) | (spread(cells[..., 1]) << 1) | (spread(cells[..., 2]) << 2)


def _spatial_chunks(xyz: Tensor, counts: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
    """Group each frame's points into chunks of `chunk` nearby points: the Z-order of a grid over the
    frame's bounding box, cut into runs of `chunk`.

    Returns columns (F, C, chunk): the packed column of each slot (a padding slot repeats the last
    column), and slot_valid (F, C, chunk): the slot holds one of the frame's points.
    """
    frames, width, _ = xyz.shape
    columns = torch.arange(width, device=xyz.device)
    valid = columns < counts[:, None]
    low = torch.where(valid[..., None], xyz, torch.inf).amin(dim=1, keepdim=True)
    high = torch.where(valid[..., None], xyz, -torch.inf).amax(dim=1, keepdim=True)
    cells_per_axis = 2**_MORTON_BITS
    # A frame without points has an infinite box; its cells clamp to 0 and are never used.
    scaled = (xyz - low) / (high - low).clamp_min(1e-9) * (cells_per_axis - 1)
    cells = scaled.clamp(0, cells_per_axis - 1).long()
    padding_code = 1 << (3 * _MORTON_BITS)  # after every real code
    order = (torch.where(valid, _morton_codes(cells), padding_code) * width + columns).argsort(dim=1)
    num_chunks = -(-width // chunk)
    order = torch.nn.functional.pad(order, (0, num_chunks * chunk - width), value=width)
    order = order.reshape(frames, num_chunks, chunk)
    return order.clamp_max(width - 1), order < counts[:, None, None]


def _pruned_farthest_point_indices(xyz: Tensor, counts: Tensor, num_samples: int) -> Tensor:
    """FPS updating only the chunks where a distance can shrink (module docstring); same result as the dense form.

    A chunk is skipped when the squared distance from the new centre to its bounding box is at least its
    largest distance to the chosen set: every point of it is then at least as far from the centre as
    from the chosen set, so the dense form's update leaves it unchanged. The boxes are widened by a
    margin far above float32 rounding, so that rounding never skips a chunk that the dense form would
    update (a chunk updated in vain changes nothing).
    """
    frames, width, _ = xyz.shape
    chunk = FPS_CHUNK_POINTS
    device = xyz.device
    columns, slot_valid = _spatial_chunks(xyz, counts, chunk)
    num_chunks = columns.shape[1]
    # Flat over (frame, chunk) rows of `chunk` slots, and over frame-major point indices.
    offsets = torch.arange(frames, device=device) * width
    points = xyz.reshape(frames * width, 3)
    slot_point = (columns + offsets[:, None, None]).reshape(frames * num_chunks, chunk)
    slot_valid = slot_valid.reshape(frames * num_chunks, chunk)
    planes = points[slot_point].permute(2, 0, 1).contiguous()  # (3, F*C, S)
    margin = 1e-5 * max(1.0, float(xyz.abs().amax()))
    box_low = torch.where(slot_valid, planes, torch.inf).amin(dim=2).reshape(3, frames, num_chunks) - margin
    box_high = torch.where(slot_valid, planes, -torch.inf).amax(dim=2).reshape(3, frames, num_chunks) + margin
    distance = torch.where(slot_valid, torch.inf, -1.0).to(xyz.dtype)  # (F*C, S), -1: no point
    chunk_max = distance.amax(dim=1)  # (F*C,)
    # The farthest point is the first maximum: the largest distance, then the lowest point index. One
    # int64 key orders both (a float32 >= 0 orders like its bits; -1 marks slots without a point, below
    # every distance), so that an amax finds it.
    slot_rank = _INDEX_MASK - slot_point
    chunk_key = _farthest_keys(distance, slot_rank).amax(dim=1)
    chunk_frame = torch.arange(frames, device=device).repeat_interleave(num_chunks)
    frame_max, frame_key = chunk_max.view(frames, num_chunks), chunk_key.view(frames, num_chunks)
    farthest = offsets
    chosen = []
    for _ in range(num_samples):
        chosen.append(farthest)
        centre = points.index_select(0, farthest).T.unsqueeze(2)  # (3, F, 1)
        gap = centre.clamp(box_low, box_high).sub_(
            centre
        )  # (3, F, C): centre to the nearest point of each box
        to_box = gap[0].square().addcmul_(gap[1], gap[1]).addcmul_(gap[2], gap[2])
        active = (to_box < frame_max).view(-1).nonzero().squeeze(1)
        active_centre = centre[..., 0].index_select(1, chunk_frame.index_select(0, active)).unsqueeze(2)
        updated = torch.minimum(
            distance.index_select(0, active), _squared_distance(planes.index_select(1, active), active_centre)
        )
        distance.index_copy_(0, active, updated)
        chunk_max.index_copy_(0, active, updated.amax(dim=1))
        chunk_key.index_copy_(
            0, active, _farthest_keys(updated, slot_rank.index_select(0, active)).amax(dim=1)
        )
        farthest = _INDEX_MASK - (frame_key.amax(dim=1) & _INDEX_MASK)
    return torch.stack(chosen, dim=1) - offsets[:, None]


def _farthest_keys(distance: Tensor, rank: Tensor) -> Tensor:
    """float32 distances (..., S) and int64 ranks in [0, 2^32) -> int64 keys ordered by distance, then rank."""
    return (distance.view(torch.int32).long() << 32) | rank


def voxel_first_points(xyz: Tensor, counts: Tensor, voxel_size_m: float, origin) -> Tensor:
    """(F, K) bool: the first point (in column order) of each occupied voxel of each frame.

    The grid has cubic voxels of `voxel_size_m` anchored at `origin` (the crop box's minimum corner,
    so it is the same grid for every frame). Padding columns are False.
    """
    frames, width, _ = xyz.shape
    valid = torch.arange(width, device=xyz.device) < counts[:, None]
    cells = torch.floor(
        (xyz - torch.as_tensor(origin, dtype=xyz.dtype, device=xyz.device)) / voxel_size_m
    ).long()
    cells = cells.clamp_min(0)
    extent = cells.amax(dim=(0, 1)) + 1 if width else torch.ones(3, dtype=torch.long, device=xyz.device)
    if frames * float(extent.double().prod()) >= 2.0**62:
        raise ValueError(
            f"voxel_size_m={voxel_size_m} is too fine for the crop box: the voxel ids overflow int64."
        )
    frame_index = torch.arange(frames, device=xyz.device)[:, None].expand(frames, width)
    voxel_id = ((frame_index * extent[0] + cells[..., 0]) * extent[1] + cells[..., 1]) * extent[2] + cells[
        ..., 2
    ]
    flat_id, flat_pos = voxel_id[valid], torch.nonzero(valid.reshape(-1)).squeeze(1)
    first = torch.zeros(frames * width, dtype=torch.bool, device=xyz.device)
    if flat_id.numel():
        _, group = torch.unique(flat_id, return_inverse=True)
        earliest = torch.full((int(group.max()) + 1,), frames * width, dtype=torch.long, device=xyz.device)
        earliest.scatter_reduce_(0, group, flat_pos, reduce="amin")
        first[earliest] = True
    return first.reshape(frames, width)


def sample_points(
    packed: Tensor,
    counts: Tensor,
    num_points: int,
    method: str = "fps",
    voxel_size_m: float = 0.01,
    voxel_origin=(0.0, 0.0, 0.0),
) -> Tensor:
    """Sample `num_points` of each frame's valid points: packed (F, K, D), counts (F,) -> (F, N, D).

    "fps": farthest point sampling on xyz (deterministic). "random": uniform without replacement.
    "voxel": uniform over the first points of the occupied voxels, then (if there are fewer voxels
    than N) uniform over the remaining points. "voxel_fps": farthest point sampling over the first
    points of the occupied voxels (in column order, from the first), or over all points in a frame
    with fewer occupied voxels than N. Short frames (counts <= N) keep all their points in order,
    padded with their first point (why: `pointcloud.py`); empty frames are zeros.
    """
    if method not in SAMPLING_METHODS:
        raise ValueError(f"sampling method must be one of {SAMPLING_METHODS}, got {method!r}.")
    frames, width, dim = packed.shape
    if width == 0:
        return packed.new_zeros(frames, num_points, dim)
    if method == "voxel_fps" and width > num_points:
        first = voxel_first_points(packed[..., :3], counts, voxel_size_m, voxel_origin)
        valid = torch.arange(width, device=packed.device) < counts[:, None]
        enough = first.sum(dim=1, keepdim=True) >= num_points
        packed, counts = pack_valid(packed, torch.where(enough, first, valid))
        width = packed.shape[1]
    slots = torch.arange(num_points, device=packed.device)
    # Short frames: every point once, then the first point again.
    indices = torch.where(slots < counts[:, None], slots, 0)
    if width > num_points:
        if method in ("fps", "voxel_fps"):
            sampled = farthest_point_indices(packed[..., :3].contiguous(), counts, num_points)
        else:
            valid = torch.arange(width, device=packed.device) < counts[:, None]
            # Uniform keys; the N smallest are a uniform sample without replacement. Voxel-first points
            # get keys in [0, 1) and the others [1, 2), so they are taken first; padding never (3).
            keys = torch.rand(frames, width, device=packed.device)
            if method == "voxel":
                keys = keys + (~voxel_first_points(packed[..., :3], counts, voxel_size_m, voxel_origin)).to(
                    keys.dtype
                )
            keys = torch.where(valid, keys, 3.0)
            sampled = keys.topk(num_points, dim=1, largest=False).indices
        indices = torch.where(counts[:, None] > num_points, sampled, indices)
    return packed.gather(1, indices.unsqueeze(-1).expand(frames, num_points, dim))
