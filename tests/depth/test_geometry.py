"""Depth -> cloud geometry: pinhole back-projection, units, invalid pixels, crop, multi-camera merge, colours."""

import numpy as np
import pytest
import torch
from scenes import (
    DEPTH_KEY,
    RGB_KEY,
    calibration,
    camera,
    pinhole_point,
    rotation_x,
    tabletop_depth_mm,
    transform,
)

from lerobot_kanweflow.depth.calibration import parse_calibration
from lerobot_kanweflow.depth.pointcloud import depth_to_pointcloud


def nearest(points, reference, tolerance=1e-5) -> np.ndarray:
    """For each point (P, 3) the index of the reference point (R, 3) it equals within `tolerance` metres."""
    distance = np.linalg.norm(
        np.asarray(points, np.float64)[:, None, :3] - np.asarray(reference)[None, :, :3], axis=-1
    )
    assert distance.min(axis=1).max() < tolerance, "a cloud point is not one of the expected points"
    return distance.argmin(axis=1)


def assert_same_point_set(points, reference):
    """Every point is a reference point and every reference point is present."""
    assert set(nearest(points, reference).tolist()) == set(range(len(reference)))


def cloud_of(depth, calib, num_points=64, sampling="fps", rgb=None, **kwargs):
    parsed = parse_calibration(calib)
    rgbs = None if rgb is None else {RGB_KEY: rgb}
    return depth_to_pointcloud({DEPTH_KEY: depth}, parsed, num_points, sampling, rgbs=rgbs, **kwargs)


def test_a_pixel_back_projects_to_the_hand_computed_base_point():
    # Camera 0.3 m up, optical axis tilted 120 degrees about x, so +z_cam points down and forward.
    cam = camera(
        height=4,
        width=6,
        fx=50.0,
        fy=40.0,
        cx=2.5,
        cy=1.5,
        camera_to_base=transform(rotation_x(120), [0.1, 0.2, 0.3]),
    )
    depth = torch.zeros(1, 1, 4, 6)
    depth[0, 0, 3, 1] = 2000.0  # row v = 3, column u = 1, 2 m
    # By hand: camera frame x = (1 - 2.5) * 2 / 50 = -0.06, y = (3 - 1.5) * 2 / 40 = 0.075, z = 2;
    # Rx(120): x' = x, y' = cos120 y - sin120 z, z' = sin120 y + cos120 z; plus t.
    c, s = -0.5, np.sqrt(3) / 2
    expected = np.array([-0.06 + 0.1, c * 0.075 - s * 2 + 0.2, s * 0.075 + c * 2 + 0.3])
    cloud, counts = cloud_of(
        depth, calibration({"top": cam}, crop_min=(-5, -5, -5), crop_max=(5, 5, 5)), num_points=4
    )
    assert counts.tolist() == [1]
    # One valid point: the cloud is that point, repeated.
    np.testing.assert_allclose(cloud[0].numpy(), np.tile(expected, (4, 1)), atol=1e-6)


def test_float_mm_float_m_and_uint16_mm_give_the_same_cloud():
    depth_mm = tabletop_depth_mm()
    calib_mm = calibration({"top": camera(depth_unit="mm")})
    calib_m = calibration({"top": camera(depth_unit="m")})
    as_float_mm, _ = cloud_of(torch.tensor(depth_mm, dtype=torch.float32)[None, None], calib_mm)
    as_float_m, _ = cloud_of(torch.tensor(depth_mm / 1000, dtype=torch.float32)[None, None], calib_m)
    as_uint16, _ = cloud_of(torch.from_numpy(depth_mm.astype(np.uint16))[None, None], calib_mm)
    # uint16 input is millimetres whatever the calibration's float unit says.
    as_uint16_m_calib, _ = cloud_of(torch.from_numpy(depth_mm.astype(np.uint16))[None, None], calib_m)
    for other in (as_float_m, as_uint16, as_uint16_m_calib):
        torch.testing.assert_close(other, as_float_mm, atol=1e-6, rtol=0)
    # And it is the scene: the first point is the first pixel (FPS starts there), by hand.
    np.testing.assert_allclose(
        as_float_mm[0, 0].numpy(), pinhole_point(0, 0, depth_mm[0, 0] / 1000, camera()), atol=1e-6
    )


def test_invalid_pixels_never_reach_the_cloud():
    depth_mm = tabletop_depth_mm()
    depth = torch.tensor(depth_mm, dtype=torch.float32)
    invalid = {
        (0, 0): 0.0,
        (1, 3): float("nan"),
        (2, 5): float("inf"),
        (3, 7): 2500.0,
        (4, 1): 10.0,
        (5, 2): -40.0,
    }
    for (v, u), value in invalid.items():
        depth[v, u] = value
    cam = camera(max_depth_m=2.0)
    # A box large enough to hold the camera centre (depth 0) and the far pixel: only validity drops them.
    big_box = calibration({"top": cam}, crop_min=(-5, -5, -5), crop_max=(5, 5, 5))
    cloud, counts = cloud_of(depth[None, None], big_box, num_points=200)
    assert counts.tolist() == [depth.numel() - len(invalid)]
    expected = [
        pinhole_point(v, u, depth_mm[v, u] / 1000, cam)
        for v in range(8)
        for u in range(10)
        if (v, u) not in invalid
    ]
    assert_same_point_set(cloud[0].numpy(), expected)
    assert torch.isfinite(cloud).all()


def test_crop_keeps_exactly_the_points_strictly_inside_the_box():
    depth_mm = tabletop_depth_mm()
    cam = camera()
    points = np.array([pinhole_point(v, u, depth_mm[v, u] / 1000, cam) for v in range(8) for u in range(10)])
    xs, ys = np.sort(points[:, 0]), np.sort(points[:, 1])
    box_min = np.array([(xs[30] + xs[31]) / 2, -1.0, -1.0])
    box_max = np.array([1.0, (ys[60] + ys[61]) / 2, 1.0])
    cloud, counts = cloud_of(
        torch.tensor(depth_mm, dtype=torch.float32)[None, None],
        calibration({"top": cam}, crop_min=box_min, crop_max=box_max),
        num_points=200,
    )
    mask = np.array([all(box_min[a] < p[a] < box_max[a] for a in range(3)) for p in points])
    assert 0 < mask.sum() < len(points)
    assert counts.tolist() == [int(mask.sum())]
    assert_same_point_set(cloud[0].numpy(), points[mask])


def test_a_point_on_the_crop_box_face_is_outside():
    # Identity extrinsic, integer principal point: pixel (2, 3) at 0.5 m is exactly (0, 0, 0.5) in float32.
    cam = camera(height=5, width=7, cx=3.0, cy=2.0, camera_to_base=np.eye(4).tolist())
    depth = torch.zeros(1, 1, 5, 7)
    depth[0, 0, 2, 3], depth[0, 0, 0, 0] = 500.0, 400.0
    _, counts = cloud_of(depth, calibration({"top": cam}, crop_min=(-1, -1, 0.0), crop_max=(1, 1, 0.5)))
    assert counts.tolist() == [1]  # only the 0.4 m pixel; the one on the face z = 0.5 is dropped
    _, counts = cloud_of(depth, calibration({"top": cam}, crop_min=(-1, -1, 0.0), crop_max=(1, 1, 0.50001)))
    assert counts.tolist() == [2]


def two_camera_scene():
    """Two cameras at different poses, each seeing three pixels (the rest invalid)."""
    left = camera(
        depth_key="observation.images.left_depth",
        rgb_key="observation.images.left",
        camera_to_base=transform(rotation_x(150), [-0.3, 0.4, 0.6]),
    )
    right = camera(
        depth_key="observation.images.right_depth",
        rgb_key="observation.images.right",
        camera_to_base=transform(rotation_x(-150) @ np.diag([-1.0, -1.0, 1.0]), [0.3, -0.4, 0.5]),
    )
    pixels = {
        "left": [(1, 2, 0.7), (5, 8, 0.8), (7, 0, 0.9)],
        "right": [(0, 0, 0.6), (4, 4, 0.75), (6, 9, 0.85)],
    }
    depths, rgbs, points, colours = {}, {}, [], []
    rng = np.random.default_rng(3)
    for name, cam in (("left", left), ("right", right)):
        depth = torch.zeros(1, 1, 8, 10)
        rgb = torch.tensor(rng.uniform(0, 1, size=(1, 3, 8, 10)), dtype=torch.float32)
        for v, u, z in pixels[name]:
            depth[0, 0, v, u] = z * 1000
            points.append(pinhole_point(v, u, z, cam))
            colours.append(rgb[0, :, v, u].numpy())
        depths[cam["depth_key"]], rgbs[cam["rgb_key"]] = depth, rgb
    calib = calibration({"left": left, "right": right}, crop_min=(-3, -3, -3), crop_max=(3, 3, 3))
    return parse_calibration(calib), depths, rgbs, np.array(points), np.array(colours)


def test_two_cameras_merge_into_the_union_of_their_points_in_the_base_frame():
    calib, depths, _, expected, _ = two_camera_scene()
    cloud, counts = depth_to_pointcloud(depths, calib, num_points=6)
    assert counts.tolist() == [6]
    assert_same_point_set(cloud[0].numpy(), expected)
    # Fewer samples than points: distinct points of the union.
    cloud, _ = depth_to_pointcloud(depths, calib, num_points=4)
    assert len(set(nearest(cloud[0].numpy(), expected).tolist())) == 4


def test_rgb_colours_land_on_the_points_of_their_pixels():
    calib, depths, rgbs, points, colours = two_camera_scene()
    for sampling in ("fps", "random", "voxel"):
        cloud, _ = depth_to_pointcloud(depths, calib, num_points=6, sampling=sampling, rgbs=rgbs)
        assert cloud.shape == (1, 6, 6)
        np.testing.assert_allclose(
            cloud[0, :, 3:].numpy(), colours[nearest(cloud[0].numpy(), points)], atol=1e-6
        )
    # uint8 images give the same colours /255.
    rgbs_uint8 = {k: (v * 255).round().to(torch.uint8) for k, v in rgbs.items()}
    cloud_uint8, _ = depth_to_pointcloud(depths, calib, num_points=6, rgbs=rgbs_uint8)
    cloud_float, _ = depth_to_pointcloud(
        depths, calib, num_points=6, rgbs={k: v.float() / 255 for k, v in rgbs_uint8.items()}
    )
    torch.testing.assert_close(cloud_uint8, cloud_float)


def test_bad_depth_and_rgb_tensors_are_refused_with_the_key():
    calib = calibration()
    with pytest.raises(ValueError, match=r"observation.images.top_depth.*\(\.\.\., 1, 8, 10\)"):
        cloud_of(torch.zeros(1, 1, 8, 11), calib)
    with pytest.raises(ValueError, match="Missing depth feature `observation.images.top_depth`"):
        depth_to_pointcloud({}, parse_calibration(calib), 8)
    with pytest.raises(ValueError, match=r"observation.images.top.*\[0, 1\]"):
        cloud_of(torch.full((1, 1, 8, 10), 800.0), calib, rgb=torch.full((1, 3, 8, 10), 200.0))
