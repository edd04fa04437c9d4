"""Depth maps -> DP3-style point clouds in torch, batched over frames, on the tensors' device.

    depth (*lead, 1, H, W) per camera --metres, back-project, camera_to_base--> (F, H*W, 3) base-frame xyz
        [+ rgb from the aligned RGB image] --drop invalid pixels, crop to the box, merge cameras,
        drop the support planes (`support_planes.py`; unless "keep")--> valid points (F, M_f, D)
        --sample (`sampling.py`)--> (*lead, N, D)

The one cloud pipeline of the plugin: the policy's depth step, the simulated envs (and so the
recorder and the sim robot) and the depth tools all build clouds with `depth_to_pointcloud`. DP3's
recipe (back-project, crop strictly inside the box, farthest point sampling starting at the first
point) with OpenCV pinhole intrinsics and a 4x4 extrinsic from a calibration (`calibration.py`), so
a real RGB-D camera and a simulated one (`envs/mujoco_camera_calibration.py`) give clouds the same
way. Points keep pixel order (row-major, cameras in calibration order) up to sampling, so "the first
valid point" is well defined.

Fewer valid points than N (a short cloud): all of them are kept, in pixel order, and the cloud is
padded by repeating its first point. The point encoder max-pools over points, so the padded cloud
encodes exactly like its valid points alone, at any N. DP3 pads with zeros instead
(`gym_util/mjpc_wrapper.py: point_cloud_sampling`), which adds a point at the base origin that no
camera saw: after the per-coordinate normalisation it is an ordinary location (on Adroit's table
top, just outside Meta-World's box), and it changes the encoding of exactly the clouds that have it.
A frame with no valid point at all comes back as zeros with a count of 0; the caller decides
(the processor step refuses it in training and can hold the last cloud on a live stream).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import torch
from torch import Tensor

from lerobot.configs.video import DEFAULT_DEPTH_MIN

from .calibration import CameraCalibration, DepthCalibration
from .sampling import pack_valid, sample_points
from .support_planes import check_support_planes, off_support_planes

MM_PER_METRE = 1000.0
# Absolute slack (metres) on the near-depth threshold: far below a millimetre, far above float32 rounding.
_NEAR_SLACK_M = 1e-6


def depth_to_metres(depth: Tensor, float_unit: str) -> Tensor:
    """Depth of any dtype -> float32 metres. Integer input (uint16 from a live camera) is millimetres,
    floating-point input is in `float_unit` ("mm" or "m")."""
    if depth.dtype == torch.bool or depth.is_complex():
        raise ValueError(
            f"depth must be an integer (millimetres) or floating-point tensor, got dtype {depth.dtype}."
        )
    if depth.is_floating_point() and float_unit == "m":
        return depth.to(torch.float32)
    # uint16 has few kernels in torch: widen before arithmetic.
    widened = (
        depth.to(torch.float32) if depth.is_floating_point() else depth.to(torch.int32).to(torch.float32)
    )
    return widened / MM_PER_METRE


def pixel_rays(camera: CameraCalibration, device: torch.device | str | None = None) -> Tensor:
    """(H*W, 3) camera-frame rays ((u - cx) / fx, (v - cy) / fy, 1), row-major: pixel (v, u) at row v * W + u."""
    v, u = torch.meshgrid(
        torch.arange(camera.height, device=device, dtype=torch.float32),
        torch.arange(camera.width, device=device, dtype=torch.float32),
        indexing="ij",
    )
    rays = torch.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, torch.ones_like(u)], dim=-1)
    return rays.reshape(-1, 3)


@functools.lru_cache(maxsize=32)
def _camera_geometry(camera: CameraCalibration, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """(pixel rays (H*W, 3), rotation^T (3, 3), translation (3,)) of `camera` on `device`.

    Built once per camera and device rather than at every frame (the rays are an H*W grid); never
    modified in place. Made outside inference mode, so that a training step may use them after acting.
    """
    with torch.inference_mode(False):
        transform = torch.tensor(camera.camera_to_base, dtype=torch.float32, device=device)
        return pixel_rays(camera, device), transform[:3, :3].T.contiguous(), transform[:3, 3].contiguous()


def back_project(depth_m: Tensor, camera: CameraCalibration) -> Tensor:
    """depth_m (F, H, W) metres along the optical axis -> (F, H*W, 3) points in the robot-base frame."""
    rays, rotation_t, translation = _camera_geometry(camera, depth_m.device)
    points_camera = depth_m.reshape(depth_m.shape[0], -1, 1) * rays
    return points_camera @ rotation_t + translation


def valid_pixels(depth_m: Tensor, min_valid_depth_m: float, max_depth_m: float | None) -> Tensor:
    """(F, H, W) -> (F, H*W) bool: finite, farther than `min_valid_depth_m`, not beyond `max_depth_m`."""
    valid = torch.isfinite(depth_m) & (depth_m > min_valid_depth_m + _NEAR_SLACK_M)
    if max_depth_m is not None:
        valid &= depth_m <= max_depth_m
    return valid.reshape(depth_m.shape[0], -1)


def inside_box(xyz: Tensor, box_min, box_max) -> Tensor:
    """(..., 3) -> (...) bool, strictly inside the axis-aligned box."""
    low = torch.as_tensor(box_min, dtype=xyz.dtype, device=xyz.device)
    high = torch.as_tensor(box_max, dtype=xyz.dtype, device=xyz.device)
    return ((xyz > low) & (xyz < high)).all(dim=-1)


def _frames(
    value: Tensor, key: str, channels: int, height: int, width: int
) -> tuple[Tensor, tuple[int, ...]]:
    """(*lead, C, H, W) -> ((F, C, H, W), lead), checking C, H and W."""
    if not isinstance(value, Tensor):
        raise ValueError(f"`{key}` must be a torch.Tensor, got {type(value).__name__}.")
    if value.dim() < 3 or tuple(value.shape[-3:]) != (channels, height, width):
        raise ValueError(
            f"`{key}` must have shape (..., {channels}, {height}, {width}) as in the depth calibration, got "
            f"{tuple(value.shape)}."
        )
    lead = tuple(value.shape[:-3])
    return value.reshape(-1, channels, height, width), lead


def _colours(rgb: Tensor, key: str) -> Tensor:
    """(F, 3, H, W) uint8 or float in [0, 1] -> (F, H*W, 3) float32 in [0, 1]."""
    if rgb.dtype == torch.uint8:
        colours = rgb.to(torch.float32) / 255.0
    elif rgb.is_floating_point():
        colours = rgb.to(torch.float32)
        if colours.numel() and not bool(((colours >= 0) & (colours <= 1)).all()):
            raise ValueError(
                f"`{key}` must hold colours in [0, 1] (float) or 0..255 (uint8); got values in "
                f"[{float(colours.min())}, {float(colours.max())}]."
            )
    else:
        raise ValueError(f"`{key}` must be a uint8 or floating-point image, got dtype {rgb.dtype}.")
    return colours.flatten(2).transpose(1, 2)


def depth_to_pointcloud(
    depths: Mapping[str, Tensor],
    calibration: DepthCalibration,
    num_points: int,
    sampling: str = "fps",
    rgbs: Mapping[str, Tensor] | None = None,
    voxel_size_m: float = 0.01,
    min_valid_depth_m: float = DEFAULT_DEPTH_MIN,
    support_planes: str = "remove",
) -> tuple[Tensor, Tensor]:
    """Build one merged cloud per frame from every calibrated depth camera.

    Args:
        depths: depth_key -> (*lead, 1, H, W) depth map of each camera (uint16 mm, or float in the
            camera's `depth_unit`); the same leading dims for every camera, e.g. (B,) or (B, n_obs).
        calibration: the cameras (intrinsics, camera_to_base) and the crop box.
        num_points: N.
        sampling: one of `SAMPLING_METHODS`: "fps", "random", "voxel", "voxel_fps" (see `sampling.py`).
        rgbs: rgb_key -> (*lead, 3, H, W) image aligned with the depth map (float in [0, 1] or
            uint8); given: (N, 6) clouds xyz + rgb, else (N, 3).
        voxel_size_m: voxel edge for "voxel" and "voxel_fps" sampling.
        min_valid_depth_m: pixels at or nearer than this are invalid (LeRobot stores a missing
            reading, 0, as its quantiser's depth_min, 0.01 m by default).
        support_planes: "remove": also drop each frame's large horizontal surfaces (a table, a
            platform; `support_planes.py`) from the merged cameras' points; "keep": the crop box alone.

    Returns:
        cloud (*lead, N, 3|6) float32 in the base frame, metres; counts (*lead,) the number of
        valid points each frame had before sampling (0: the cloud is all zeros).
    """
    lead = None
    points, valid = [], []
    for camera in calibration.cameras:
        if camera.depth_key not in depths:
            raise ValueError(
                f"Missing depth feature `{camera.depth_key}` (camera `{camera.name}` of the depth calibration); got "
                f"{sorted(depths)}."
            )
        frames, camera_lead = _frames(
            depths[camera.depth_key], camera.depth_key, 1, camera.height, camera.width
        )
        if lead is None:
            lead = camera_lead
        elif camera_lead != lead:
            raise ValueError(
                f"`{camera.depth_key}` has leading dims {camera_lead} but the other depth cameras {lead}; every camera "
                "must give one frame per observation."
            )
        depth_m = depth_to_metres(frames[:, 0], camera.depth_unit)
        xyz = back_project(depth_m, camera)
        ok = valid_pixels(depth_m, min_valid_depth_m, camera.max_depth_m)
        ok &= inside_box(xyz, calibration.crop_min, calibration.crop_max)
        if rgbs is not None:
            if camera.rgb_key is None or camera.rgb_key not in rgbs:
                raise ValueError(
                    f"Colouring the cloud needs the RGB image of camera `{camera.name}` (`rgb_key` "
                    f"{camera.rgb_key!r}); got {sorted(rgbs)}."
                )
            rgb, rgb_lead = _frames(rgbs[camera.rgb_key], camera.rgb_key, 3, camera.height, camera.width)
            if rgb_lead != lead:
                raise ValueError(f"`{camera.rgb_key}` has leading dims {rgb_lead}, its depth map {lead}.")
            xyz = torch.cat([xyz, _colours(rgb.to(xyz.device), camera.rgb_key)], dim=-1)
        points.append(xyz)
        valid.append(ok)
    check_support_planes("support_planes", support_planes)
    points, valid = torch.cat(points, dim=1), torch.cat(valid, dim=1)
    if support_planes == "remove":
        valid = off_support_planes(points[..., 2], valid, calibration.crop_min[2], calibration.crop_max[2])
    packed, counts = pack_valid(points, valid)
    cloud = sample_points(packed, counts, num_points, sampling, voxel_size_m, calibration.crop_min)
    return cloud.reshape(*lead, num_points, cloud.shape[-1]), counts.reshape(lead)
