"""A MuJoCo camera's calibration: back-projecting with it gives the points of MuJoCo's camera model
(closed forms, and MuJoCo's conventions written out), for the envs' cameras too, flipped and upright;
plain pinhole maths as written in the calibration format."""

import numpy as np
import pytest
import torch

from lerobot_kanweflow.depth.calibration import CALIBRATION_FORMAT, parse_calibration
from lerobot_kanweflow.depth.pointcloud import back_project
from lerobot_kanweflow.envs.adroit_pointcloud import AdroitPointCloudEnv
from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv
from lerobot_kanweflow.envs.mujoco_camera_calibration import (
    camera_calibration,
    farthest_box_depth,
    focal_length_px,
    opencv_camera_to_base,
)

SMALL = {"num_points": 64, "image_size": 40, "include_depth": True}
BIG_BOX = ((-50, -50, -50), (50, 50, 50))


def mujoco_points(depth: np.ndarray, fovy: float, cam_pos, cam_mat) -> np.ndarray:
    """(H*W, 3) world points of a MuJoCo depth image, from MuJoCo's camera model written out: pixel (i, j)
    seen at its centre (j + 0.5, i + 0.5), the principal point at the image centre, f = H / (2 tan(fovy / 2)),
    the camera looking along its -z axis with +y up, `cam_mat` camera-to-world."""
    height, width = depth.shape
    f = height / (2 * np.tan(np.deg2rad(fovy) / 2))
    i, j = np.divmod(np.arange(height * width), width)
    z = depth.reshape(-1)
    points_cam = np.stack([(j + 0.5 - width / 2) / f * z, -(i + 0.5 - height / 2) / f * z, -z], axis=-1)
    return points_cam @ np.asarray(cam_mat).T + np.asarray(cam_pos)


def calibrated_points(depth: np.ndarray, fovy: float, cam_pos, cam_mat, flipped: bool = False) -> np.ndarray:
    """(H*W, 3) points of a depth image (metres) back-projected by the policy with the camera's calibration."""
    height, width = depth.shape
    calibration = camera_calibration("cam", height, width, fovy, cam_pos, cam_mat, *BIG_BOX, flipped=flipped)
    (camera,) = parse_calibration(calibration).cameras
    return back_project(torch.tensor(depth, dtype=torch.float32)[None], camera)[0].double().numpy()


def _rotation(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def test_focal_length_closed_form():
    assert focal_length_px(90.0, 100) == pytest.approx(50.0)  # tan(45 deg) = 1
    with pytest.raises(ValueError, match="fovy"):
        focal_length_px(0.0, 100)


def test_a_camera_looking_straight_down_at_the_floor():
    # Identity rotation: a MuJoCo camera looks along world -z with +y up in the image.
    height, width, fovy, h = 6, 8, 60.0, 3.0
    points = calibrated_points(np.full((height, width), h), fovy, (1.0, 2.0, h), np.eye(3))
    f = height / (2 * np.tan(np.deg2rad(fovy) / 2))
    i, j = np.divmod(np.arange(height * width), width)
    np.testing.assert_allclose(points[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(points[:, 0], 1.0 + (j + 0.5 - width / 2) * h / f, atol=1e-6)
    np.testing.assert_allclose(points[:, 1], 2.0 - (i + 0.5 - height / 2) * h / f, atol=1e-6)


def test_a_tilted_camera_recovers_a_known_plane():
    # Synthetic depth of the plane n.p = c seen by a rotated camera, from the ray equation
    # p = cam_pos + t * R d_cam with d_cam = (u / f, -v / f, -1) (so the depth is t).
    height, width, fovy = 16, 12, 45.0
    rot = _rotation("z", 0.4) @ _rotation("x", 0.7)
    cam_pos = np.array([0.3, -1.2, 2.0])
    normal, offset = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0]), 0.25
    f = height / (2 * np.tan(np.deg2rad(fovy) / 2))
    depth = np.empty((height, width))
    for i in range(height):
        for j in range(width):
            d_cam = np.array([(j + 0.5 - width / 2) / f, -(i + 0.5 - height / 2) / f, -1.0])
            depth[i, j] = (offset - normal @ cam_pos) / (normal @ (rot @ d_cam))
    assert np.all(depth > 0)
    points = calibrated_points(depth, fovy, cam_pos, rot)
    np.testing.assert_allclose(points @ normal, offset, atol=1e-5)
    # The centre ray of the image goes along the camera's -z axis (rot[:, 2] is +z in the world).
    centre = calibrated_points(np.ones((2, 2)), fovy, cam_pos, rot).mean(axis=0)
    np.testing.assert_allclose(centre, cam_pos - rot[:, 2], atol=1e-6)


@pytest.mark.parametrize("flipped", [False, True])
def test_any_pose_back_projects_like_mujocos_camera_model(flipped):
    rng = np.random.default_rng(1)
    height, width, fovy = 12, 16, 45.0
    cam_mat, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    cam_mat *= np.sign(np.linalg.det(cam_mat))
    cam_pos = rng.normal(size=3)
    depth = rng.uniform(0.5, 2.0, size=(height, width))
    reference = mujoco_points(depth, fovy, cam_pos, cam_mat).reshape(height, width, 3)
    if flipped:  # the image shown turned by 180 degrees: pixel (i, j) is MuJoCo's (H-1-i, W-1-j)
        depth, reference = depth[::-1, ::-1].copy(), reference[::-1, ::-1]
    ours = calibrated_points(depth, fovy, cam_pos, cam_mat, flipped=flipped)
    np.testing.assert_allclose(ours, reference.reshape(-1, 3), atol=1e-5)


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


def test_the_env_calibration_back_projects_its_depth_map_like_mujocos_camera_model(env):
    obs = env.observation()
    calibration = env.depth_calibration()
    assert calibration["format"] == CALIBRATION_FORMAT
    camera = calibration["cameras"][env.cloud_spec.camera]
    depth_m = obs[f"images.{env.cloud_spec.camera}_depth"][..., 0].astype(np.float64) / 1000.0
    ours = pinhole_points(depth_m, camera)

    # MuJoCo's camera model takes its unflipped render; the env shows Meta-World's corner2 flipped.
    assert env.image_flipped == isinstance(env, MetaworldPointCloudEnv)
    rendered = depth_m[::-1, ::-1] if env.image_flipped else depth_m
    cam_pos, cam_mat = env._camera.pose(env._env.data)
    reference = mujoco_points(rendered, env._camera.fovy, cam_pos, cam_mat).reshape(*depth_m.shape, 3)
    if env.image_flipped:
        reference = reference[::-1, ::-1]
    np.testing.assert_allclose(ours, reference.reshape(-1, 3), rtol=0, atol=1e-9)

    # The env's own cloud is made of the millimetre depth map's points (float32 coordinates).
    cloud = obs["pointcloud"]
    assert len(np.unique(cloud, axis=0)) > 20
    distance = np.min(np.linalg.norm(cloud[:, None, :] - ours[None], axis=-1), axis=1)
    assert distance.max() < 1e-5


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
