"""Depth cameras to point clouds: the one pipeline every cloud of the plugin comes from.

    calibration.py     the `kanweflow-depth-calibration/1` format: per camera its pinhole intrinsics,
                       camera_to_base extrinsic and depth unit, plus the workspace crop box
    pointcloud.py      depth maps + calibration -> back-projection, validity, crop, merge of cameras
                       -> a fixed-size cloud (`depth_to_pointcloud`)
    support_planes.py  each frame's large horizontal surfaces (a table, a platform), dropped by default
    sampling.py        N points from each frame's valid points (farthest point, random, voxel), and
                       the padding of a short cloud
    processor.py       `DepthToPointCloudStep`, the policy's preprocessor step around `depth_to_pointcloud`
    conversion.py      a dataset's clouds precomputed once with that step

The commands around them live in `scripts/` (`kanweflow-preview-depth`, `kanweflow-depth-to-clouds`,
`kanweflow-set-calibration`, whose checkpoint rewrite is `checkpoint_calibration.py`). The simulated
envs build their clouds with the same `depth_to_pointcloud` from the depth frame they emit and their
camera's calibration (`envs/mujoco_camera_calibration.py`).
"""
