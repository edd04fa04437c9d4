"""The env's depth calibration against `back_project` (the projection its clouds are built with),
with plain pinhole maths as written in the calibration format, for flipped and upright images."""

import numpy as np
import pytest

from lerobot_kanweflow.envs.adroit_pointcloud import AdroitPointCloudEnv
from lerobot_kanweflow.depth_calibration import CALIBRATION_FORMAT
from lerobot_kanweflow.envs.depth_calibration import (
    camera_calibration,
    farthest_box_depth,
    opencv_camera_to_base,
)
from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv
from lerobot_kanweflow.envs.pointcloud import back_project

SMALL = dict(num_points=64, image_size=40, include_depth=True)


def pinhole_points(depth_m: np.ndarray, camera: dict) -> np.ndarray:
    """(H*W, 3) base-frame points of a depth map, by the format's definition (row v, column u)."""
    height, width = depth_m.shape
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    z = depth_m
    x = (u - camera["cx"]) * z / camera["fx"]
    y = (v - camera["cy"]) * z / camera["fy"]
    points_cam = np.stack([x, y, z, np.ones_like(z)], axis=-1).reshape(-1, 4)
    return (points_cam @ np.asarray(camera["camera_to_base"]).T)[:, :3]


@pytest.fixture(params=["metaworld", "adroit"])
def env(request):
    if request.param == "metaworld":
        env = MetaworldPointCloudEnv("reach-v3", **SMALL)
    else:
        env = AdroitPointCloudEnv("door", **SMALL)
    env.reset(seed=3)
    yield env
    env.close()


def test_calibration_back_projects_the_depth_map_like_back_project(env):
    obs = env.observation()
    calibration = env.depth_calibration()
    assert calibration["format"] == CALIBRATION_FORMAT
    camera = calibration["cameras"][env.cloud_spec.camera]
    depth_m = obs[f"images.{env.cloud_spec.camera}_depth"][..., 0].astype(np.float64) / 1000.0
    ours = pinhole_points(depth_m, camera)

    # back_project takes MuJoCo's unflipped render; the env shows Meta-World's corner2 flipped.
    assert env.image_flipped == isinstance(env, MetaworldPointCloudEnv)
    rendered = depth_m[::-1, ::-1] if env.image_flipped else depth_m
    cam_pos, cam_mat = env._camera.pose(env._env.data)
    reference = back_project(rendered, env._camera.fovy, cam_pos, cam_mat).reshape(*depth_m.shape, 3)
    if env.image_flipped:
        reference = reference[::-1, ::-1]
    np.testing.assert_allclose(ours, reference.reshape(-1, 3), rtol=0, atol=1e-9)

    # The env's own cloud (from the unrounded depth) lies on the millimetre depth map's points.
    cloud = obs["pointcloud"][np.any(obs["pointcloud"] != 0, axis=1)]  # without DP3's zero padding
    assert len(cloud) > 20
    distance = np.min(np.linalg.norm(cloud[:, None, :] - ours[None], axis=-1), axis=1)
    assert distance.max() < 1e-3  # 0.5 mm rounding of depth, times the ray length per unit depth


def camera_box(calibration):
    return np.asarray(calibration["crop_min"]), np.asarray(calibration["crop_max"])


def test_max_depth_keeps_every_point_of_the_box_and_drops_the_far_plane(env):
    calibration = env.depth_calibration()
    camera = calibration["cameras"][env.cloud_spec.camera]
    transform = np.asarray(camera["camera_to_base"])
    lo, hi = camera_box(calibration)
    points = np.random.default_rng(0).uniform(lo, hi, size=(20000, 3))
    depth = (points - transform[:3, 3]) @ transform[:3, 2]  # z of the OpenCV camera frame
    assert depth.max() <= camera["max_depth_m"] < depth.max() + 0.05
    far_plane_mm = env._env.model.vis.map.zfar * env._env.model.stat.extent * 1000
    depth_map = env.observation()[f"images.{env.cloud_spec.camera}_depth"]
    assert camera["max_depth_m"] * 1000 < min(far_plane_mm, depth_map.max())


def test_intrinsics_and_axes_hand_computed():
    # fovy 90 deg: f = H / 2. A camera at (1, 2, 3) looking straight down (MuJoCo: -z is forward,
    # +y up in the image) has OpenCV +x = world +x, +y (down in the image) = world -y, +z = world -z.
    calibration = camera_calibration("top", 4, 6, 90.0, (1, 2, 3), np.eye(3), (-1, -1, -1), (2, 3, 2.5))
    camera = calibration["cameras"]["top"]
    assert (camera["fx"], camera["fy"], camera["cx"], camera["cy"]) == pytest.approx((2.0, 2.0, 2.5, 1.5))
    assert camera["depth_key"] == "observation.images.top_depth" and camera["depth_unit"] == "mm"
    expected = [[1, 0, 0, 1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]]
    np.testing.assert_allclose(camera["camera_to_base"], expected, atol=1e-15)
    # Pixel (row 0, col 0) at depth 2 m: x = (0 - 2.5) * 2 / 2, y = (0 - 1.5) * 2 / 2 in the camera.
    point = pinhole_points(np.full((4, 6), 2.0), camera)[0]
    np.testing.assert_allclose(point, [1 - 2.5, 2 + 1.5, 3 - 2])
    # The box's farthest depth is its bottom face, z = -1: 4 m below the camera (rounded up to the mm).
    assert 4.0 <= camera["max_depth_m"] <= 4.001
    flipped = opencv_camera_to_base((0, 0, 0), np.eye(3), flipped=True)
    np.testing.assert_array_equal(flipped[:3, :3], np.diag([-1.0, 1.0, -1.0]))
    assert farthest_box_depth(flipped, (-1, -1, -1), (1, 1, 0.5)) == pytest.approx(1.0)
