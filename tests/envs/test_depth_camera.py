"""The env camera's cloud follows its camera when it moves (the parsed calibration is reused only while
it stays put), and building a cloud leaves torch's thread count as it was."""

import mujoco
import numpy as np
import torch

from lerobot_kanweflow.depth.calibration import parse_calibration
from lerobot_kanweflow.envs.depth_camera import frame_cloud
from lerobot_kanweflow.envs.depth_observation import to_millimetres
from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv


def test_a_moved_camera_gets_the_cloud_of_its_new_calibration_and_the_threads_are_restored():
    env = MetaworldPointCloudEnv("reach-v3", num_points=64, image_size=40)
    env.reset(seed=0)
    camera, sawyer = env.camera, env.sawyer_env
    threads = torch.get_num_threads()
    try:
        for shift in (0.0, 0.05):
            sawyer.model.cam_pos[camera.camera_id, 2] += shift
            mujoco.mj_forward(sawyer.model, sawyer.data)
            depth = camera.render_depth(sawyer.data)
            fresh = parse_calibration(camera.calibration(sawyer.data))
            expected = frame_cloud(to_millimetres(depth), fresh, 64)
            np.testing.assert_array_equal(camera.point_cloud(sawyer.data, depth=depth), expected)
            assert torch.get_num_threads() == threads
    finally:
        env.close()
