"""Point sampling: FPS (compiled loop, pruned and dense forms) against a plain loop, the three forms
equal on depth scenes full of exact ties, voxel_fps against a plain loop over the voxels, random
and voxel pick valid points without replacement, short clouds are padded so that they encode like
their valid points."""

import numpy as np
import pytest
import torch
from scenes import boxes_on_a_table

from lerobot_kanweflow.depth.calibration import parse_calibration
from lerobot_kanweflow.depth.pointcloud import back_project, depth_to_metres, inside_box, valid_pixels
from lerobot_kanweflow.depth.sampling import (
    FPS_FORMS,
    PRUNED_FPS_MIN_POINTS,
    farthest_point_indices,
    pack_valid,
    sample_points,
)
from lerobot_kanweflow.model.point_encoder import PointCloudEncoder


def reference_fps(points: np.ndarray, num_samples: int) -> list[int]:
    """Greedy farthest point sampling, written out: start at point 0, then the farthest from the chosen set."""
    chosen = [0]
    distance = [float("inf")] * len(points)
    while len(chosen) < num_samples:
        last = points[chosen[-1]]
        best, best_distance = 0, -1.0
        for i, p in enumerate(points):
            d = float(np.sum((p - last) ** 2))
            distance[i] = min(distance[i], d)
            if distance[i] > best_distance:
                best, best_distance = i, distance[i]
        chosen.append(best)
    return chosen


def masked_batch(counts, width=None, dim=3, seed=0):
    """Points (F, M, dim) with a random validity mask holding `counts[f]` valid points per frame."""
    rng = np.random.default_rng(seed)
    width = width or max(counts) + 7
    points = rng.uniform(-1, 1, size=(len(counts), width, dim)).astype(np.float32)
    valid = np.zeros((len(counts), width), dtype=bool)
    for f, count in enumerate(counts):
        valid[f, rng.choice(width, size=count, replace=False)] = True
    return torch.from_numpy(points), torch.from_numpy(valid)


@pytest.mark.parametrize("form", FPS_FORMS)
def test_fps_equals_a_plain_loop_for_every_frame_of_a_masked_batch(form):
    counts, num_samples = [150, 97, 120], 24
    points, valid = masked_batch(counts)
    packed, packed_counts = pack_valid(points, valid)
    assert packed_counts.tolist() == counts
    indices = farthest_point_indices(packed.contiguous(), packed_counts, num_samples, form=form)
    cloud = packed.gather(1, indices.unsqueeze(-1).expand(-1, -1, 3))
    np.testing.assert_array_equal(
        sample_points(packed, packed_counts, num_samples, "fps").numpy(), cloud.numpy()
    )
    for f in range(len(counts)):
        frame_points = points[f][valid[f]].numpy()  # the valid points, in their order
        plain = frame_points[reference_fps(frame_points.astype(np.float64), num_samples)]
        np.testing.assert_array_equal(cloud[f].numpy(), plain)


@pytest.mark.parametrize("form", FPS_FORMS)
def test_fps_breaks_exact_ties_to_the_lowest_index_like_a_plain_loop(form):
    # A shuffled 6x6x6 lattice (exact in float32 and float64): most steps have several farthest points.
    lattice = np.stack(np.meshgrid(*[np.arange(6) * 0.5] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    lattice = lattice[np.random.default_rng(5).permutation(len(lattice))].astype(np.float32)
    xyz = torch.from_numpy(lattice)[None]
    indices = farthest_point_indices(xyz, torch.tensor([len(lattice)]), 60, form=form)
    assert indices[0].tolist() == reference_fps(lattice.astype(np.float64), 60)


def tabletop_points(frames: int, size: int = 64):
    """Points and validity of synthetic tabletop depth maps: flat surfaces at whole millimetres, so that
    points are often exactly as far from the chosen set as others (in a 64 x 64 frame, more than half
    of the first 400 FPS steps have several farthest points)."""
    depth, calib = boxes_on_a_table(frames, size)
    calib = parse_calibration(calib)
    (camera,) = calib.cameras
    depth_m = depth_to_metres(depth[:, 0], "mm")
    xyz = back_project(depth_m, camera)
    valid = valid_pixels(depth_m, 0.01, None) & inside_box(xyz, calib.crop_min, calib.crop_max)
    return xyz, valid


@pytest.mark.parametrize("form", ["loop", "pruned"])
def test_the_cpu_forms_pick_the_dense_fps_points_on_depth_scenes_with_short_and_empty_frames(form):
    xyz, valid = tabletop_points(frames=4)
    valid[1, 300:] = False  # a short frame, fewer points than samples
    valid[2] = False  # no point at all
    packed, counts = pack_valid(xyz, valid)
    assert counts[0] > 1000 and counts[1] == valid[1].sum() and counts[2] == 0
    dense = farthest_point_indices(packed, counts, 400, form="dense")
    indices = farthest_point_indices(packed, counts, 400, form=form)
    for f in (0, 3):  # the frames with more points than samples: the indices FPS defines
        assert torch.equal(indices[f], dense[f])
    for f in (1, 2):  # unused by the sampler, but columns of the frame
        assert ((indices[f] >= 0) & (indices[f] < packed.shape[1])).all()


def test_a_single_frame_and_a_training_batch_sample_a_frame_alike():
    """A simulated camera's frame takes the loop, the same frame in a training batch the pruned form
    (`PRUNED_FPS_MIN_POINTS`): an env's stored cloud is the cloud the depth step builds in training."""
    xyz, valid = tabletop_points(frames=16)
    packed, counts = pack_valid(xyz, valid)
    assert counts[0] < PRUNED_FPS_MIN_POINTS <= packed.shape[0] * packed.shape[1]
    batch = sample_points(packed, counts, 256)
    for f in (0, 7, 15):
        single = sample_points(packed[f : f + 1, : int(counts[f])], counts[f : f + 1], 256)
        assert torch.equal(single[0], batch[f])


@pytest.mark.parametrize("method", ["random", "voxel", "voxel_fps"])
def test_random_and_voxel_sampling_pick_distinct_valid_points(method):
    counts, num_samples = [300, 64, 200], 64
    points, valid = masked_batch(counts, width=400, seed=1)
    packed, packed_counts = pack_valid(points, valid)
    torch.manual_seed(0)
    cloud = sample_points(
        packed, packed_counts, num_samples, method, voxel_size_m=0.5, voxel_origin=(-1, -1, -1)
    )
    for f in range(len(counts)):
        frame_points = points[f][valid[f]].numpy()
        # Each sampled point is a valid point; no valid point twice.
        match = (cloud[f].numpy()[:, None, :] == frame_points[None]).all(-1)
        assert (match.sum(1) == 1).all()
        assert len(set(match.argmax(1).tolist())) == num_samples


def test_voxel_sampling_takes_one_point_per_voxel_before_any_second_one():
    """With more occupied voxels than N, no two sampled points share a voxel (a loop assigns the voxels)."""
    rng = np.random.default_rng(2)
    # 4x4x4 voxels of 0.5 m over [-1, 1)^3; many points crowd into one corner voxel.
    spread = rng.uniform(-1, 1, size=(200, 3))
    crowd = rng.uniform(-1, -0.6, size=(600, 3))
    points = torch.tensor(np.concatenate([crowd, spread]), dtype=torch.float32)[None]
    valid = torch.ones(1, 800, dtype=torch.bool)
    voxels = {tuple(np.floor((p + 1) / 0.5).astype(int)) for p in points[0].numpy()}
    num_samples = len(voxels) - 3
    for seed in range(3):
        torch.manual_seed(seed)
        packed, counts = pack_valid(points, valid)
        cloud = sample_points(
            packed, counts, num_samples, "voxel", voxel_size_m=0.5, voxel_origin=(-1, -1, -1)
        )
        sampled_voxels = [tuple(np.floor((p + 1) / 0.5).astype(int)) for p in cloud[0].numpy()]
        assert len(set(sampled_voxels)) == num_samples
    # Random sampling of the same cloud does land twice in the crowded voxel.
    torch.manual_seed(0)
    cloud = sample_points(packed, counts, num_samples, "random")
    assert len({tuple(np.floor((p + 1) / 0.5).astype(int)) for p in cloud[0].numpy()}) < num_samples


def test_voxel_fps_is_fps_over_the_first_point_of_each_voxel_or_over_all_points_with_too_few_voxels():
    rng = np.random.default_rng(6)
    crowd = rng.uniform(-1, -0.5, size=(300, 3))  # one corner: few voxels, many points
    spread = rng.uniform(-1, 1, size=(100, 3))
    points = torch.tensor(np.concatenate([crowd, spread])[rng.permutation(400)], dtype=torch.float32)
    size, origin = 0.5, (-1.0, -1.0, -1.0)
    first = {}
    for i, p in enumerate(points.numpy()):  # the first point of each voxel, in point order
        first.setdefault(tuple(np.floor((p - np.asarray(origin)) / size).astype(int)), i)
    candidates = points[sorted(first.values())].numpy()
    counts = torch.tensor([400])
    num_samples = len(candidates) - 4
    cloud = sample_points(
        points[None], counts, num_samples, "voxel_fps", voxel_size_m=size, voxel_origin=origin
    )
    np.testing.assert_array_equal(
        cloud[0].numpy(), candidates[reference_fps(candidates.astype(np.float64), num_samples)]
    )
    # More samples than occupied voxels: farthest point sampling over all the points.
    cloud = sample_points(
        points[None], counts, len(candidates) + 5, "voxel_fps", voxel_size_m=size, voxel_origin=origin
    )
    np.testing.assert_array_equal(
        cloud[0].numpy(), sample_points(points[None], counts, len(candidates) + 5, "fps")[0].numpy()
    )


@pytest.mark.parametrize("method", ["fps", "random", "voxel", "voxel_fps"])
def test_short_clouds_keep_all_points_in_order_padded_with_the_first(method):
    counts, num_samples = [5, 12, 0], 8
    points, valid = masked_batch(counts, width=20, seed=3)
    packed, packed_counts = pack_valid(points, valid)
    cloud = sample_points(packed, packed_counts, num_samples, method)
    short = points[0][valid[0]]
    torch.testing.assert_close(cloud[0], torch.cat([short, short[:1].expand(3, 3)]))
    assert torch.equal(cloud[2], torch.zeros(num_samples, 3))  # no valid point at all


def test_a_padded_short_cloud_encodes_exactly_like_its_valid_points():
    """The reason for padding by repetition: the max-pooling point encoder cannot tell it apart."""
    torch.manual_seed(0)
    encoder = PointCloudEncoder(3).eval()
    points, valid = masked_batch([40], width=60, seed=4)
    packed, counts = pack_valid(points, valid)
    padded = sample_points(packed, counts, 256, "fps")
    with torch.no_grad():
        torch.testing.assert_close(encoder(padded), encoder(points[0][valid[0]][None]))
        # DP3's zero padding adds the base origin as a point, which changes the encoding.
        zero_padded = torch.cat([points[0][valid[0]], torch.zeros(256 - 40, 3)])[None]
        assert not torch.allclose(encoder(zero_padded), encoder(padded))
