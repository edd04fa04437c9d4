"""The depth calibration of a MuJoCo camera, in the policy's JSON format (`depth/calibration.py`).

The format (one file per camera setup; `lerobot_kanweflow.depth.calibration` defines, validates,
reads and writes it) describes, per camera, OpenCV pinhole intrinsics in pixels (pixel (row v,
col u) with depth z back-projects to x = (u - cx) z / fx, y = (v - cy) z / fy), the 4x4 rigid
`camera_to_base` transform from the OpenCV camera frame (+x right, +y down, +z along the optical
axis) to the world / robot-base frame, the unit of floating-point depth input and the range beyond
which depth is invalid; plus the axis-aligned workspace crop box shared by all cameras. This module
only computes those numbers for a MuJoCo camera, whose depth images the envs turn into clouds with
the policy's own pipeline (`depth/pointcloud.py`).

MuJoCo's conventions: a camera looks along its local -z axis with +y up and +x to the right;
`cam_mat` (`data.cam_xmat[cam_id].reshape(3, 3)`) is the camera-to-world rotation; the vertical field
of view `fovy` spans the image height with the principal point at the image centre; depth is the
metric distance along the optical axis and row 0 of the image is the top row. Hence
    fx = fy = H / (2 tan(fovy / 2)),  cx = W / 2 - 0.5,  cy = H / 2 - 0.5   (pixel centres at integers)
    R_opencv = cam_mat @ diag(1, -1, -1)
and an image flipped on both axes (LeRobot shows Meta-World's upside-down `corner2` camera that way)
is the same camera turned 180 degrees about its optical axis: R_opencv @ diag(-1, -1, 1), with the
same cx, cy because the principal point is the image centre.

Numpy only: no simulator is needed to compute or read a calibration.
"""

from __future__ import annotations

import numpy as np

from lerobot_kanweflow.depth.calibration import CALIBRATION_FORMAT, parse_calibration

# Axis change from a MuJoCo camera frame (-z forward, +y up) to OpenCV's (+z forward, +y down).
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
# An image flipped on both axes: the camera rotated by 180 degrees about its optical axis.
FLIP_BOTH_AXES = np.diag([-1.0, -1.0, 1.0])


def focal_length_px(fovy_deg: float, height: int) -> float:
    """Pinhole focal length in pixels, `f = H / (2 tan(fovy / 2))` (MuJoCo's fovy is vertical; DP3's formula)."""
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
    return height / (2.0 * np.tan(np.deg2rad(fovy_deg) / 2.0))


def opencv_camera_to_base(cam_pos, cam_mat, flipped: bool = False) -> np.ndarray:
    """4x4 transform from the OpenCV frame of a MuJoCo camera's image to the world.

    Args:
        cam_pos: (3,) camera position in the world (`data.cam_xpos[cam_id]`).
        cam_mat: (3, 3) camera-to-world rotation in MuJoCo axes (`data.cam_xmat[cam_id]`).
        flipped: the image is flipped on both axes (row 0 is the bottom row of MuJoCo's render).

    Returns:
        (4, 4) float64 rigid transform.
    """
    rotation = np.asarray(cam_mat, dtype=np.float64).reshape(3, 3) @ MUJOCO_TO_OPENCV
    if flipped:
        rotation = rotation @ FLIP_BOTH_AXES
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = np.asarray(cam_pos, dtype=np.float64).reshape(3)
    return transform


def farthest_box_depth(camera_to_base: np.ndarray, box_min, box_max) -> float:
    """Largest depth (metres along the optical axis) of any point of the crop box, from its 8 corners.

    Depth is linear in the point, so its maximum over a box is reached at a corner: a pixel deeper
    than this cannot back-project into the box.
    """
    corners = np.array(np.meshgrid(*zip(box_min, box_max, strict=True), indexing="ij")).reshape(3, -1).T
    rotation, origin = camera_to_base[:3, :3], camera_to_base[:3, 3]
    return float(np.max((corners - origin) @ rotation[:, 2]))


def camera_calibration(
    camera: str,
    height: int,
    width: int,
    fovy: float,
    cam_pos,
    cam_mat,
    crop_min,
    crop_max,
    flipped: bool = False,
    depth_key: str | None = None,
    rgb_key: str | None = None,
) -> dict:
    """The calibration dict of one MuJoCo camera whose depth map is given in millimetres, validated and
    in canonical form (`parse_calibration(...).to_dict()`, what `save_calibration_file` writes).

    Args:
        camera: camera name (the key under "cameras").
        height, width: image size in pixels.
        fovy: vertical field of view in degrees (`model.cam_fovy[cam_id]`).
        cam_pos, cam_mat: camera pose, see `opencv_camera_to_base`.
        crop_min, crop_max: (3,) world-frame workspace box (metres).
        flipped: the depth map (and image) are flipped on both axes.
        depth_key: the depth map's observation key (None: the format's default, `observation.images.<camera>_depth`).
        rgb_key: the pixel-aligned RGB image's key, or None for no colour.

    `max_depth_m` is the farthest depth of the crop box (`farthest_box_depth`) rounded up to the
    millimetre: it drops the far plane (nothing hit) and nothing that the crop would keep.
    """
    focal = focal_length_px(fovy, height)
    camera_to_base = opencv_camera_to_base(cam_pos, cam_mat, flipped)
    max_depth_m = np.ceil(farthest_box_depth(camera_to_base, crop_min, crop_max) * 1000.0) / 1000.0
    calibration = {
        "format": CALIBRATION_FORMAT,
        "cameras": {
            camera: {
                "depth_key": depth_key,
                "rgb_key": rgb_key,
                "width": int(width),
                "height": int(height),
                "fx": float(focal),
                "fy": float(focal),
                "cx": width / 2.0 - 0.5,
                "cy": height / 2.0 - 0.5,
                "camera_to_base": camera_to_base.tolist(),
                "depth_unit": "mm",
                "max_depth_m": float(max_depth_m),
            }
        },
        "crop_min": [float(v) for v in crop_min],
        "crop_max": [float(v) for v in crop_max],
    }
    return parse_calibration(calibration, f"the calibration of camera {camera!r}").to_dict()
