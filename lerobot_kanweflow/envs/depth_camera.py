"""A MuJoCo camera that renders RGB + metric depth and turns them into a cropped, sampled cloud.

The cloud is the policy's own: `frame_cloud` runs `depth.pointcloud.depth_to_pointcloud` (the depth
step's function, with its defaults) on the depth frame the camera emits, rounded to whole millimetres
as a LeRobot depth camera gives it, with the camera's calibration (`mujoco_camera_calibration.py`).
So the clouds an env stores and the clouds a depth policy builds from that env's depth frames are
the same arrays, short-cloud padding included.

One instance per env; the GL context behind `mujoco.Renderer` is created in the constructor,
so build it inside the process that renders (LeRobot's async vector envs fork workers; the envs
therefore build their camera lazily on first reset). `mujoco` is imported by the constructor, so
that `CloudSpec` (part of every env config) imports with LeRobot's base install.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from lerobot_kanweflow.depth.calibration import DepthCalibration, parse_calibration
from lerobot_kanweflow.depth.pointcloud import depth_to_pointcloud
from lerobot_kanweflow.envs.depth_observation import to_millimetres
from lerobot_kanweflow.envs.mujoco_camera_calibration import camera_calibration

if TYPE_CHECKING:
    import mujoco


@dataclass(frozen=True)
class CloudSpec:
    """How to build a cloud from one camera.

    camera: MuJoCo camera name. height/width: render size in pixels. box_min/box_max: world-frame
    workspace box (metres) kept by the crop. num_points: N after farthest point sampling.
    use_rgb: append per-point rgb in [0, 1] (cloud shape (N, 6) instead of (N, 3)).
    support_planes: "remove" or "keep" the large horizontal surfaces (`depth/support_planes.py`).
    """

    camera: str
    height: int
    width: int
    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    num_points: int
    use_rgb: bool = False
    support_planes: str = "remove"

    @property
    def point_dim(self) -> int:
        return 6 if self.use_rgb else 3


@contextlib.contextmanager
def _one_torch_thread():
    """torch's intra-op threads set to one inside, restored after.

    A frame's operations (tens of thousands of elements) gain nothing from a second thread, and on a
    busy CPU each parallel operation waits for a descheduled worker: milliseconds per operation.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@_one_torch_thread()
def frame_cloud(
    depth_mm: np.ndarray,
    calibration: DepthCalibration,
    num_points: int,
    rgb: np.ndarray | None = None,
    support_planes: str = "remove",
) -> np.ndarray:
    """The cloud of one frame of a one-camera calibration, as the policy's depth step builds it.

    Args:
        depth_mm: (H, W, 1) uint16 depth in millimetres (`to_millimetres`), as the env emits it.
        calibration: the camera's calibration (its keys are not read, only its geometry).
        num_points: N.
        rgb: (H, W, 3) uint8 image pixel-aligned with the depth map, or None for no colour.
        support_planes: the depth step's `support_planes`.

    Returns:
        (N, 3) or (N, 6) float32 world-frame xyz (+ rgb in [0, 1]): farthest point sampled, a short
        cloud padded by repeating its first point, all zeros when no pixel lands in the crop box.
    """
    (camera,) = calibration.cameras
    depth = torch.from_numpy(np.ascontiguousarray(depth_mm)).permute(2, 0, 1)[None]  # (1, 1, H, W)
    rgbs = None
    if rgb is not None:
        rgbs = {camera.rgb_key: torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None]}
    cloud, _ = depth_to_pointcloud(
        {camera.depth_key: depth}, calibration, num_points, rgbs=rgbs, support_planes=support_planes
    )
    return cloud[0].numpy()


class DepthCamera:
    """Renders `spec.camera` of a MuJoCo model and builds DP3-style point clouds from it.

    flipped: the camera's frames are shown flipped on both axes (Meta-World's upside-down `corner2`,
    as LeRobot shows it); every frame, calibration and cloud of this object is then of the flipped image.
    """

    def __init__(self, model: mujoco.MjModel, spec: CloudSpec, flipped: bool = False):
        import mujoco

        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, spec.camera)
        if cam_id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"camera {spec.camera!r} is not in the model; available cameras: {names}")
        self.spec = spec
        self.flipped = flipped
        self._model = model
        self.camera_id = cam_id
        self._renderer = mujoco.Renderer(model, height=spec.height, width=spec.width)
        # Shadows and reflections only change colours, and make CPU (llvmpipe) rendering several times slower.
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._parsed: tuple[tuple, DepthCalibration] | None = (
            None  # (camera placement, its parsed calibration)
        )

    @property
    def fovy(self) -> float:
        """Vertical field of view in degrees (`model.cam_fovy`)."""
        return float(self._model.cam_fovy[self.camera_id])

    def pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(3,) world position and (3, 3) camera-to-world rotation (MuJoCo axes) in `data`."""
        return data.cam_xpos[self.camera_id].copy(), data.cam_xmat[self.camera_id].reshape(3, 3).copy()

    def _as_shown(self, image: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(image[::-1, ::-1]) if self.flipped else image

    def render_rgb(self, data: mujoco.MjData) -> np.ndarray:
        """(H, W, 3) uint8 image, row 0 at the top of the image as shown."""
        self._renderer.disable_depth_rendering()
        self._renderer.update_scene(data, camera=self.camera_id)
        return self._as_shown(self._renderer.render().copy())

    def render_depth(self, data: mujoco.MjData) -> np.ndarray:
        """(H, W) float32 depth in metres along the optical axis (mujoco >= 3 linearises it), aligned with `render_rgb`."""
        self._renderer.enable_depth_rendering()
        self._renderer.update_scene(data, camera=self.camera_id)
        depth = self._renderer.render().copy()
        self._renderer.disable_depth_rendering()
        return self._as_shown(depth)

    def calibration(
        self, data: mujoco.MjData, depth_key: str | None = None, rgb_key: str | None = None
    ) -> dict:
        """The calibration of the frames this camera gives in `data`'s state, in the policy's JSON format.

        depth_key / rgb_key: the observation keys of the depth map and image (None: the format's default
        depth key, no image).
        """
        cam_pos, cam_mat = self.pose(data)
        return camera_calibration(
            camera=self.spec.camera,
            height=self.spec.height,
            width=self.spec.width,
            fovy=self.fovy,
            cam_pos=cam_pos,
            cam_mat=cam_mat,
            crop_min=self.spec.box_min,
            crop_max=self.spec.box_max,
            flipped=self.flipped,
            depth_key=depth_key,
            rgb_key=rgb_key,
        )

    def point_cloud(
        self, data: mujoco.MjData, rgb: np.ndarray | None = None, depth: np.ndarray | None = None
    ) -> np.ndarray:
        """World-frame cloud (N, 3) or (N, 6) float32 for the current `data` (`frame_cloud`).

        `rgb` ((H, W, 3) uint8 from `render_rgb`) and `depth` ((H, W) from `render_depth`) of the same
        state are reused when given, so callers that also want the image or depth map render once.
        """
        if depth is None:
            depth = self.render_depth(data)
        if self.spec.use_rgb and rgb is None:
            rgb = self.render_rgb(data)
        rgb_key = f"observation.images.{self.spec.camera}" if self.spec.use_rgb else None
        calibration = self._parsed_calibration(data, rgb_key)
        return frame_cloud(
            to_millimetres(depth),
            calibration,
            self.spec.num_points,
            rgb if self.spec.use_rgb else None,
            self.spec.support_planes,
        )

    def _parsed_calibration(self, data: mujoco.MjData, rgb_key: str | None) -> DepthCalibration:
        """`calibration` parsed, parsed again only when the camera moved: building and checking it costs
        more than sampling the cloud, and a fixed camera's never changes."""
        cam_pos, cam_mat = self.pose(data)
        placement = (cam_pos.tobytes(), cam_mat.tobytes(), self.fovy, rgb_key)
        if self._parsed is None or self._parsed[0] != placement:
            calibration = self.calibration(data, rgb_key=rgb_key)
            self._parsed = placement, parse_calibration(calibration, f"camera {self.spec.camera!r}")
        return self._parsed[1]

    def close(self) -> None:
        self._renderer.close()
