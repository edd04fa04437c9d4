"""Depth-camera calibration: the `kanweflow-depth-calibration/1` JSON format, parsed and validated.

One file describes one robot setup: for every depth camera its OpenCV pinhole intrinsics, image
size, camera-to-robot-base transform and depth unit, plus one workspace crop box in the base frame
(full description: docs/depth.md). LeRobot stores none of this with a dataset, so the policy
carries it: the config keeps it inline and the point-cloud step saves it with the checkpoint.

Every error names the field (e.g. `cameras.corner2.camera_to_base`) and what was expected, so a
bad file is refused when the config is built, before any training step.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot.configs.types import PolicyFeature

CALIBRATION_FORMAT = "kanweflow-depth-calibration/1"
DEPTH_UNITS = ("mm", "m")
# A hand-eye calibration written with 4-6 decimals is orthonormal to about 1e-4; a scaled or sheared
# matrix (a wrong unit, a transposed block, a projection) is off by far more.
RIGID_TOLERANCE = 1e-3

_TOP_FIELDS = {"format", "cameras", "crop_min", "crop_max"}
_REQUIRED_CAMERA_FIELDS = ("width", "height", "fx", "fy", "cx", "cy", "camera_to_base")
_OPTIONAL_CAMERA_FIELDS = ("depth_key", "rgb_key", "depth_unit", "max_depth_m")


class CalibrationError(ValueError):
    """A depth calibration that is malformed or does not fit the policy's features."""


@dataclass(frozen=True)
class CameraCalibration:
    """One depth camera. Intrinsics in pixels (pixel centres at integer coordinates), extrinsic in metres.

    camera_to_base: 4x4 rigid transform from the OpenCV camera frame (+x right, +y down, +z along
    the optical axis) to the robot base. depth_unit: unit of floating-point depth input (integer
    input is always millimetres). max_depth_m: farther pixels are invalid (None: no limit).
    """

    name: str
    depth_key: str
    rgb_key: str | None
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    camera_to_base: tuple[tuple[float, float, float, float], ...]
    depth_unit: str = "mm"
    max_depth_m: float | None = None

    @property
    def depth_shape(self) -> tuple[int, int, int]:
        """(1, H, W): the shape LeRobot gives a depth feature of this camera."""
        return (1, self.height, self.width)

    def to_dict(self) -> dict[str, Any]:
        return {
            "depth_key": self.depth_key,
            "rgb_key": self.rgb_key,
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "camera_to_base": [list(row) for row in self.camera_to_base],
            "depth_unit": self.depth_unit,
            "max_depth_m": self.max_depth_m,
        }


@dataclass(frozen=True)
class DepthCalibration:
    """All depth cameras of a setup (in file order, which is the order their points are merged) and the crop box."""

    cameras: tuple[CameraCalibration, ...]
    crop_min: tuple[float, float, float]
    crop_max: tuple[float, float, float]

    @property
    def depth_keys(self) -> list[str]:
        return [camera.depth_key for camera in self.cameras]

    @property
    def rgb_keys(self) -> list[str]:
        return [camera.rgb_key for camera in self.cameras if camera.rgb_key is not None]

    def to_dict(self) -> dict[str, Any]:
        """The canonical JSON form (defaults filled in); `parse_calibration(c.to_dict()) == c`."""
        return {
            "format": CALIBRATION_FORMAT,
            "cameras": {camera.name: camera.to_dict() for camera in self.cameras},
            "crop_min": list(self.crop_min),
            "crop_max": list(self.crop_max),
        }


def load_calibration_file(path: str | Path) -> dict[str, Any]:
    """Read a calibration JSON file into a dict (validate it with `parse_calibration`)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"depth.calibration_path: no calibration file at {str(path)!r}.")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CalibrationError(
            f"depth.calibration_path: {str(path)!r} is not valid JSON ({error})."
        ) from error
    return data


def save_calibration_file(data: Mapping[str, Any], path: str | Path) -> Path:
    """Validate a calibration dict and write its canonical form as JSON (parent folders created); returns the path.

    Raises CalibrationError naming the bad field before anything is written.
    """
    path = Path(path)
    canonical = parse_calibration(data, str(path)).to_dict()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(canonical, indent=1) + "\n")
    return path


def parse_calibration(data: Mapping[str, Any], source: str = "depth.calibration") -> DepthCalibration:
    """Validate a calibration dict (the JSON object) and return it parsed.

    `source` prefixes every error message (a file path or the config field's name).
    Raises CalibrationError naming the first bad field.
    """

    def fail(field: str, expected: str, value: Any = None, show_value: bool = True) -> None:
        got = f", got {value!r}" if show_value else ""
        raise CalibrationError(f"{source}: `{field}` must be {expected}{got}.")

    if not isinstance(data, Mapping):
        raise CalibrationError(
            f"{source}: expected a JSON object with fields {sorted(_TOP_FIELDS)}, got {type(data).__name__}."
        )
    unknown = sorted(set(data) - _TOP_FIELDS)
    if unknown:
        raise CalibrationError(f"{source}: unknown fields {unknown}; expected only {sorted(_TOP_FIELDS)}.")
    for name in sorted(_TOP_FIELDS):
        if name not in data:
            raise CalibrationError(f"{source}: missing field `{name}` (see docs/depth.md for the format).")
    if data["format"] != CALIBRATION_FORMAT:
        fail("format", f"{CALIBRATION_FORMAT!r}", data["format"])

    def number(field: str, value: Any, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail(field, "a finite number", value)
        if positive and value <= 0:
            fail(field, "a positive number", value)
        return float(value)

    def vector3(field: str, value: Any) -> tuple[float, float, float]:
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            fail(field, "a list of 3 numbers [x, y, z] in metres", value)
        return tuple(number(f"{field}[{i}]", v) for i, v in enumerate(value))

    crop_min, crop_max = vector3("crop_min", data["crop_min"]), vector3("crop_max", data["crop_max"])
    for axis, (low, high) in zip("xyz", zip(crop_min, crop_max, strict=True), strict=True):
        if low >= high:
            raise CalibrationError(
                f"{source}: the crop box is empty along {axis}: `crop_min` {list(crop_min)} must be < `crop_max` "
                f"{list(crop_max)} on every axis."
            )

    cameras_data = data["cameras"]
    if not isinstance(cameras_data, Mapping) or not cameras_data:
        fail("cameras", "a non-empty object {camera name: camera calibration}", cameras_data)
    cameras = []
    for name, cam in cameras_data.items():
        prefix = f"cameras.{name}"
        if not isinstance(cam, Mapping):
            fail(prefix, "an object", cam)
        unknown = sorted(set(cam) - set(_REQUIRED_CAMERA_FIELDS) - set(_OPTIONAL_CAMERA_FIELDS))
        if unknown:
            raise CalibrationError(
                f"{source}: unknown fields {unknown} in `{prefix}`; expected {list(_REQUIRED_CAMERA_FIELDS)} and "
                f"optionally {list(_OPTIONAL_CAMERA_FIELDS)}."
            )
        for field in _REQUIRED_CAMERA_FIELDS:
            if field not in cam:
                raise CalibrationError(f"{source}: missing field `{prefix}.{field}`.")
        size = {}
        for field in ("width", "height"):
            value = cam[field]
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                fail(f"{prefix}.{field}", "a positive integer (pixels)", value)
            size[field] = value
        fx = number(f"{prefix}.fx", cam["fx"], positive=True)
        fy = number(f"{prefix}.fy", cam["fy"], positive=True)
        cx, cy = number(f"{prefix}.cx", cam["cx"]), number(f"{prefix}.cy", cam["cy"])
        # A principal point off the image means swapped width/height or intrinsics of another resolution.
        for field, value, extent in (("cx", cx, size["width"]), ("cy", cy, size["height"])):
            if not -0.5 <= value <= extent - 0.5:
                fail(
                    f"{prefix}.{field}",
                    f"inside the image, in [-0.5, {extent - 0.5}] (pixel centres at integers)",
                    value,
                )
        camera_to_base = _rigid_transform(f"{prefix}.camera_to_base", cam["camera_to_base"], fail, number)
        depth_key = cam.get("depth_key")
        if depth_key is None:
            depth_key = f"observation.images.{name}_depth"
        elif not isinstance(depth_key, str) or not depth_key:
            fail(
                f"{prefix}.depth_key",
                "a feature name (string), or null for observation.images.<camera>_depth",
                depth_key,
            )
        rgb_key = cam.get("rgb_key")
        if rgb_key is not None and (not isinstance(rgb_key, str) or not rgb_key):
            fail(f"{prefix}.rgb_key", "a feature name (string) or null", rgb_key)
        depth_unit = cam.get("depth_unit", "mm")
        if depth_unit not in DEPTH_UNITS:
            fail(
                f"{prefix}.depth_unit",
                f"one of {list(DEPTH_UNITS)} (the unit of floating-point depth input)",
                depth_unit,
            )
        max_depth_m = cam.get("max_depth_m")
        if max_depth_m is not None:
            max_depth_m = number(f"{prefix}.max_depth_m", max_depth_m, positive=True)
        cameras.append(
            CameraCalibration(
                name=str(name),
                depth_key=depth_key,
                rgb_key=rgb_key,
                width=size["width"],
                height=size["height"],
                fx=fx,
                fy=fy,
                cx=cx,
                cy=cy,
                camera_to_base=camera_to_base,
                depth_unit=depth_unit,
                max_depth_m=max_depth_m,
            )
        )
    depth_keys = [camera.depth_key for camera in cameras]
    duplicated = sorted({key for key in depth_keys if depth_keys.count(key) > 1})
    if duplicated:
        raise CalibrationError(
            f"{source}: several cameras read the same depth feature {duplicated} (`cameras.*.depth_key`)."
        )
    shared = sorted(set(depth_keys) & {camera.rgb_key for camera in cameras})
    if shared:
        raise CalibrationError(f"{source}: {shared} is both a depth_key and an rgb_key (`cameras.*`).")
    return DepthCalibration(cameras=tuple(cameras), crop_min=crop_min, crop_max=crop_max)


def _rigid_transform(field: str, value: Any, fail, number) -> tuple[tuple[float, float, float, float], ...]:
    """A 4x4 list of lists that is a rotation (orthonormal, det +1) plus a translation, last row [0, 0, 0, 1]."""
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 4
        or any(not isinstance(row, (list, tuple)) or len(row) != 4 for row in value)
    ):
        fail(field, "a 4x4 matrix (list of 4 rows of 4 numbers)", value)
    matrix = tuple(
        tuple(number(f"{field}[{i}][{j}]", v) for j, v in enumerate(row)) for i, row in enumerate(value)
    )
    if any(abs(a - b) > 1e-9 for a, b in zip(matrix[3], (0.0, 0.0, 0.0, 1.0), strict=True)):
        fail(field, "a rigid transform whose last row is [0, 0, 0, 1]", list(matrix[3]))
    rotation = [row[:3] for row in matrix[:3]]
    gram_error = max(
        abs(sum(rotation[k][i] * rotation[k][j] for k in range(3)) - (1.0 if i == j else 0.0))
        for i in range(3)
        for j in range(3)
    )
    r = rotation
    det = (
        r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
    )
    if gram_error > RIGID_TOLERANCE or abs(det - 1.0) > RIGID_TOLERANCE:
        fail(
            field,
            f"a rigid transform: its 3x3 rotation block must be orthonormal with determinant +1 (within "
            f"{RIGID_TOLERANCE}); got max |R^T R - I| = {gram_error:.3g} and det(R) = {det:.6g} (a scale, shear, "
            "mirror or unit error)",
            show_value=False,
        )
    return matrix


def check_calibration_features(
    calibration: DepthCalibration,
    input_features: Mapping[str, PolicyFeature],
    depth_input_keys: set[str],
    use_rgb: bool,
) -> None:
    """Check the calibration against the policy's input features (the dataset's or robot's).

    depth_input_keys: the input features that are depth maps. Every one needs a calibration entry,
    every calibrated camera needs its depth feature with shape (1, height, width), and with
    `use_rgb` its RGB feature with shape (3, height, width) (pixel-aligned with the depth map).
    """
    calibrated = set(calibration.depth_keys)
    uncalibrated = sorted(depth_input_keys - calibrated)
    if uncalibrated:
        raise CalibrationError(
            f"depth.calibration: the input depth features {uncalibrated} have no camera in the calibration "
            f"(its cameras read {sorted(calibrated)}); add a camera for each (`cameras.<name>.depth_key`) or "
            "leave the feature out of --policy.input_features."
        )
    for camera in calibration.cameras:
        prefix = f"cameras.{camera.name}"
        feature = input_features.get(camera.depth_key)
        if feature is None:
            raise CalibrationError(
                f"depth.calibration: `{prefix}` reads the depth feature `{camera.depth_key}`, which is not an input "
                f"feature (inputs: {sorted(input_features)}); record that camera's depth or remove it from the calibration."
            )
        if tuple(feature.shape) != camera.depth_shape:
            raise CalibrationError(
                f"depth.calibration: `{prefix}.width`/`height` give depth maps of shape {camera.depth_shape}, but the "
                f"feature `{camera.depth_key}` has shape {tuple(feature.shape)}; calibrate the camera at the recorded "
                "resolution (the intrinsics scale with it)."
            )
        if not use_rgb:
            continue
        if camera.rgb_key is None:
            raise CalibrationError(
                f"depth.calibration: `{prefix}.rgb_key` is needed with depth.use_rgb=true (the RGB feature aligned "
                "with this depth camera)."
            )
        rgb = input_features.get(camera.rgb_key)
        if rgb is None:
            raise CalibrationError(
                f"depth.calibration: `{prefix}.rgb_key` names `{camera.rgb_key}`, which is not an input feature "
                f"(inputs: {sorted(input_features)})."
            )
        if tuple(rgb.shape) != (3, camera.height, camera.width):
            raise CalibrationError(
                f"depth.calibration: `{prefix}.rgb_key` `{camera.rgb_key}` has shape {tuple(rgb.shape)}; colouring the "
                f"cloud needs an RGB image pixel-aligned with the depth map, shape (3, {camera.height}, {camera.width})."
            )
