"""DepthCamera on a tiny MuJoCo scene of known geometry (checks the renderer conventions:
metric depth, image orientation, camera pose from data.cam_xpos / cam_xmat), and its cloud against
the policy's depth step on the frame it emits."""

import mujoco
import numpy as np
import pytest
import torch

from lerobot_kanweflow.depth.processor import DepthToPointCloudStep
from lerobot_kanweflow.envs.depth_camera import CloudSpec, DepthCamera
from lerobot_kanweflow.envs.depth_observation import to_millimetres

SCENE = """
<mujoco>
  <visual><map znear="0.01" zfar="50"/></visual>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <geom name="cube" type="box" pos="0.3 0.2 0.1" size="0.1 0.1 0.1" rgba="1 0 0 1"/>
    <camera name="tilted" pos="0 -1.2 1.0" xyaxes="1 0 0 0 0.64 0.77" fovy="50"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _camera(model, flipped=False, **overrides) -> DepthCamera:
    spec = dict(
        camera="tilted", height=48, width=48, box_min=(-5, -5, -1), box_max=(5, 5, 5), num_points=48 * 48
    )
    spec.update(overrides)
    return DepthCamera(model, CloudSpec(**spec), flipped=flipped)


def test_cloud_points_lie_on_the_floor_or_on_the_cube(scene):
    model, data = scene
    camera = _camera(model)
    cloud = camera.point_cloud(data).astype(np.float64)
    camera.close()
    on_floor = np.abs(cloud[:, 2]) < 2e-3
    lo, hi = np.array([0.2, 0.1, 0.0]) - 2e-3, np.array([0.4, 0.3, 0.2]) + 2e-3
    on_cube = np.all((cloud > lo) & (cloud < hi), axis=1)
    assert np.all(on_floor | on_cube)
    assert on_cube.sum() > 20  # the cube is in view, so the check above is not vacuous


def test_crop_box_drops_the_floor_and_keeps_the_cube_with_rgb(scene):
    model, data = scene
    camera = _camera(model, box_min=(-1, -1, 0.01), box_max=(1, 1, 1), num_points=32, use_rgb=True)
    cloud = camera.point_cloud(data)
    camera.close()
    assert cloud.shape == (32, 6) and cloud.dtype == np.float32
    assert np.all(cloud[:, 2] > 0.01) and np.all(cloud[:, 0] > 0.19)
    # Lit red cube: red dominates green and blue in every sampled point's colour.
    assert np.all(cloud[:, 3] > cloud[:, 4]) and np.all(cloud[:, 3] > cloud[:, 5])


def test_unknown_camera_name_lists_the_available_ones(scene):
    model, _ = scene
    with pytest.raises(ValueError, match="tilted"):
        _camera(model, camera="top")


@pytest.mark.parametrize("support_planes", ["remove", "keep"])
@pytest.mark.parametrize("flipped", [False, True])
@pytest.mark.parametrize("use_rgb", [False, True])
def test_a_short_cloud_is_the_depth_steps_cloud_of_the_emitted_frame(scene, flipped, use_rgb, support_planes):
    """The one cloud pipeline: the env's cloud (what it stores and the recorder writes) is the cloud the
    policy's depth step builds from the depth frame the env emits, with the env's calibration. A box
    around the cube's top keeps fewer points than N, so the padding is part of the comparison."""
    model, data = scene
    num_points = 200
    camera = _camera(model, flipped, box_min=(0.2, 0.1, 0.15), box_max=(0.4, 0.3, 0.3), num_points=num_points,
                     use_rgb=use_rgb, support_planes=support_planes)
    rgb_key = "observation.images.tilted"
    try:
        cloud = camera.point_cloud(data)
        calibration = camera.calibration(data, rgb_key=rgb_key if use_rgb else None)
        depth_mm = to_millimetres(camera.render_depth(data))  # (H, W, 1) uint16, as the env emits it
        observation = {calibration["cameras"]["tilted"]["depth_key"]: torch.from_numpy(depth_mm).permute(2, 0, 1)[None]}
        if use_rgb:
            observation[rgb_key] = torch.from_numpy(camera.render_rgb(data)).permute(2, 0, 1)[None]
    finally:
        camera.close()
    step = DepthToPointCloudStep(calibration=calibration, num_points=num_points, use_rgb=use_rgb,
                                 support_planes=support_planes)
    from_step = step.observation(observation)["observation.pointcloud"][0].numpy()
    assert cloud.dtype == np.float32 and cloud.shape == (num_points, 6 if use_rgb else 3)
    np.testing.assert_array_equal(cloud, from_step)
    # Short: every point inside the box once, in pixel order, then the first point again (no zeros).
    distinct = len(np.unique(cloud, axis=0))
    assert 5 < distinct < num_points
    np.testing.assert_array_equal(cloud[distinct:], np.broadcast_to(cloud[0], (num_points - distinct, cloud.shape[1])))
    assert np.all(cloud[:, 2] > 0.15)
