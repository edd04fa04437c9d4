"""Small calibrations and depth scenes for the depth tests, plus a hand-written pinhole reference."""

import copy

import numpy as np
import torch

from lerobot.configs.types import FeatureType, PolicyFeature

FORMAT = "kanweflow-depth-calibration/1"
DEPTH_KEY = "observation.images.top_depth"
RGB_KEY = "observation.images.top"


def rotation_z(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def rotation_x(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def transform(rotation: np.ndarray, translation) -> list[list[float]]:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix.tolist()


# A camera 1 m above the base origin looking straight down (OpenCV: +z along the view, +y image-down),
# yawed by 30 degrees so that no axis of the extrinsic is trivial.
TOP_DOWN = transform(rotation_z(30) @ np.diag([1.0, -1.0, -1.0]), [0.05, -0.02, 1.0])


def camera(height=8, width=10, **overrides) -> dict:
    entry = {
        "depth_key": DEPTH_KEY,
        "rgb_key": RGB_KEY,
        "width": width,
        "height": height,
        "fx": 9.0,
        "fy": 8.0,
        "cx": (width - 1) / 2,
        "cy": (height - 1) / 2,
        "camera_to_base": TOP_DOWN,
        "depth_unit": "mm",
    }
    entry.update(overrides)
    return entry


def calibration(cameras=None, crop_min=(-1.0, -1.0, -0.05), crop_max=(1.0, 1.0, 0.9)) -> dict:
    return {
        "format": FORMAT,
        "cameras": copy.deepcopy(cameras) if cameras is not None else {"top": camera()},
        "crop_min": list(crop_min),
        "crop_max": list(crop_max),
    }


def pinhole_point(v: int, u: int, depth_m: float, cam: dict) -> np.ndarray:
    """The base-frame point of pixel (row v, col u) at depth z: x = (u - cx) z / fx, y = (v - cy) z / fy."""
    point_camera = np.array(
        [(u - cam["cx"]) * depth_m / cam["fx"], (v - cam["cy"]) * depth_m / cam["fy"], depth_m, 1.0]
    )
    return (np.asarray(cam["camera_to_base"]) @ point_camera)[:3]


def tabletop_depth_mm(height=8, width=10, seed=0) -> np.ndarray:
    """(H, W) integer millimetres between 0.70 and 0.95 m, all distinct (no sampling ties)."""
    rng = np.random.default_rng(seed)
    return (
        rng.choice(np.arange(700, 950), size=height * width, replace=False)
        .reshape(height, width)
        .astype(np.float64)
    )


def depth_features(height=8, width=10, with_rgb=True, state_dim=9) -> dict[str, PolicyFeature]:
    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
        DEPTH_KEY: PolicyFeature(FeatureType.VISUAL, (1, height, width)),
    }
    if with_rgb:
        features[RGB_KEY] = PolicyFeature(FeatureType.VISUAL, (3, height, width))
    return features


def as_uint16(depth_mm: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(depth_mm.astype(np.uint16))


# Looking straight down from 1 m: camera +z is base -z, camera +y (image down) is base -y.
LOOKING_DOWN = [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0], [0.0, 0.0, 0.0, 1.0]]


def boxes_on_a_table(frames: int, size: int, seed: int = 0) -> tuple[torch.Tensor, dict]:
    """Depth maps of a table 1 m below a square camera with six boxes on it, and their calibration.

    Returns uint16 millimetres (F, 1, size, size): flat faces at whole millimetres, so that many points
    are exactly as far from a chosen point as others (FPS ties), and 2% holes (0); the crop box keeps
    about half of the pixels.
    """
    generator = torch.Generator().manual_seed(seed)
    side = size // 6
    depth = torch.full((frames, 1, size, size), 1000.0)
    for f in range(frames):
        for _ in range(6):
            v, u = torch.randint(0, size - side, (2,), generator=generator).tolist()
            depth[f, 0, v : v + side, u : u + side] -= float(torch.rand((), generator=generator)) * 200
    depth[torch.rand(depth.shape, generator=generator) < 0.02] = 0
    focal = size * 1.2
    half = 0.72 * size / 2 / focal  # of the view's half-extent at 1 m
    cam = camera(
        height=size,
        width=size,
        fx=focal,
        fy=focal,
        cx=(size - 1) / 2,
        cy=(size - 1) / 2,
        camera_to_base=LOOKING_DOWN,
        rgb_key=None,
    )
    return depth.to(torch.uint16), calibration(
        {"top": cam}, crop_min=(-half, -half, -0.01), crop_max=(half, half, 0.5)
    )
