"""Depth calibration: the JSON format is validated field by field, against the policy's features too,
and every refusal happens when the config / policy is built, naming the field."""

import copy
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from scenes import DEPTH_KEY, RGB_KEY, calibration, camera, depth_features, transform
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.feature_utils import dataset_to_policy_features, hw_to_dataset_features

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy, make_kanweflow_pre_post_processors
from lerobot_kanweflow.depth.calibration import CalibrationError, parse_calibration, save_calibration_file
from lerobot_kanweflow.depth.config import DepthConfig

ACTION = {"action": PolicyFeature(FeatureType.ACTION, (4,))}


def build_policy(calib=None, inputs=None, **depth):
    """The tiny policy with a depth calibration; `depth`: fields of `DepthConfig`."""
    cfg = KANWeFlowConfig(
        **TINY_POLICY_KWARGS, depth=DepthConfig(**{"num_points": 32, **depth, "calibration": calib})
    )
    cfg.input_features = inputs if inputs is not None else depth_features()
    cfg.output_features = dict(ACTION)
    return KANWeFlowPolicy(cfg)


def edited(path: str, value):
    """The default calibration with the field at dotted `path` set to `value` (or deleted for ...)."""
    calib = calibration()
    *parents, last = path.split(".")
    node = calib
    for name in parents:
        node = node[name]
    if value is Ellipsis:
        del node[last]
    else:
        node[last] = value
    return calib


SHEARED = np.eye(4)
SHEARED[0, 1] = 0.2
SCALED = np.diag([1000.0, 1000.0, 1000.0, 1.0])  # e.g. millimetres instead of metres
MIRRORED = np.diag([1.0, 1.0, -1.0, 1.0])  # orthonormal, det -1
BAD_LAST_ROW = np.eye(4)
BAD_LAST_ROW[3, 0] = 0.1


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        ("format", "kanweflow-depth-calibration/2", r"`format` must be 'kanweflow-depth-calibration/1'"),
        ("crop_max", ..., r"missing field `crop_max`"),
        ("cameras.top.fx", ..., r"missing field `cameras.top.fx`"),
        ("cameras.top.camera_to_base", ..., r"missing field `cameras.top.camera_to_base`"),
        ("cameras.top.fx", 0.0, r"`cameras.top.fx` must be a positive number, got 0.0"),
        ("cameras.top.fy", -3, r"`cameras.top.fy` must be a positive number"),
        ("cameras.top.width", 0, r"`cameras.top.width` must be a positive integer"),
        ("cameras.top.height", 8.5, r"`cameras.top.height` must be a positive integer"),
        ("cameras.top.cx", 40.0, r"`cameras.top.cx` must be inside the image"),
        ("cameras.top.cy", float("nan"), r"`cameras.top.cy` must be a finite number"),
        (
            "cameras.top.camera_to_base",
            SHEARED.tolist(),
            r"`cameras.top.camera_to_base` must be a rigid transform.*orthonormal",
        ),
        (
            "cameras.top.camera_to_base",
            SCALED.tolist(),
            r"`cameras.top.camera_to_base` must be a rigid transform",
        ),
        ("cameras.top.camera_to_base", MIRRORED.tolist(), r"`cameras.top.camera_to_base`.*det\(R\) = -1"),
        (
            "cameras.top.camera_to_base",
            BAD_LAST_ROW.tolist(),
            r"`cameras.top.camera_to_base`.*last row is \[0, 0, 0, 1\]",
        ),
        (
            "cameras.top.camera_to_base",
            np.eye(3).tolist(),
            r"`cameras.top.camera_to_base` must be a 4x4 matrix",
        ),
        ("cameras.top.depth_unit", "cm", r"`cameras.top.depth_unit` must be one of \['mm', 'm'\]"),
        ("cameras.top.max_depth_m", 0, r"`cameras.top.max_depth_m` must be a positive number"),
        ("cameras.top.max_depth", 2.0, r"unknown fields \['max_depth'\] in `cameras.top`"),
        ("crop_min", [1.0, -1.0, -0.05], r"crop box is empty along x"),
        ("crop_max", [1.0, 1.0, -0.05], r"crop box is empty along z"),
        ("crop_min", [0, 0], r"`crop_min` must be a list of 3 numbers"),
        ("cameras", {}, r"`cameras` must be a non-empty object"),
    ],
)
def test_each_invalid_field_is_refused_by_name_when_the_config_is_built(path, value, match):
    with pytest.raises(CalibrationError, match=match):
        DepthConfig(calibration=edited(path, value))


def test_two_cameras_reading_the_same_depth_feature_are_refused():
    with pytest.raises(CalibrationError, match="same depth feature"):
        parse_calibration(calibration({"a": camera(), "b": camera()}))


def test_a_calibration_file_is_read_once_and_kept_inline(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(calibration()))
    depth = KANWeFlowConfig(depth=DepthConfig(calibration_path=str(path))).depth
    assert depth.calibration_path is None
    assert depth.cameras == parse_calibration(calibration())
    # Defaults are written out: the depth key is given, the unit and max range are filled in.
    assert depth.calibration["cameras"]["top"]["max_depth_m"] is None
    path.unlink()
    assert DepthConfig(calibration=depth.calibration).calibration == depth.calibration


def test_a_bad_calibration_file_names_the_file_and_the_field(tmp_path):
    path = tmp_path / "calibration.json"
    with pytest.raises(CalibrationError, match="no calibration file"):
        DepthConfig(calibration_path=str(path))
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        DepthConfig(calibration_path=str(path))
    path.write_text(json.dumps(edited("cameras.top.fx", -1)))
    with pytest.raises(CalibrationError, match=rf"{path}: `cameras.top.fx`"):
        DepthConfig(calibration_path=str(path))
    path.write_text(json.dumps(calibration()))
    with pytest.raises(ValueError, match="one of `depth.calibration_path` and `depth.calibration`"):
        DepthConfig(calibration_path=str(path), calibration=calibration())


def test_saving_writes_the_canonical_form_and_refuses_a_bad_calibration_before_writing(tmp_path):
    path = save_calibration_file(calibration(), tmp_path / "meta" / "calibration.json")
    written = json.loads(path.read_text())
    assert (
        written == parse_calibration(calibration()).to_dict()
        and written["cameras"]["top"]["max_depth_m"] is None
    )
    assert DepthConfig(calibration_path=str(path)).calibration == written
    bad = tmp_path / "bad.json"
    with pytest.raises(
        CalibrationError, match=rf"{bad}: `cameras.top.camera_to_base` must be a rigid transform"
    ):
        save_calibration_file(edited("cameras.top.camera_to_base", SCALED.tolist()), bad)
    assert not bad.exists()


def test_an_image_size_that_does_not_match_the_depth_feature_is_refused_before_training():
    with pytest.raises(CalibrationError, match=r"`cameras.top.width`/`height`.*\(1, 8, 10\).*\(1, 16, 20\)"):
        build_policy(calibration(), depth_features(height=16, width=20))


def test_a_depth_feature_without_a_camera_and_a_camera_without_a_feature_are_refused():
    inputs = {
        **depth_features(),
        "observation.images.wrist_depth": PolicyFeature(FeatureType.VISUAL, (1, 8, 10)),
    }
    with pytest.raises(CalibrationError, match=r"\['observation.images.wrist_depth'\] have no camera"):
        build_policy(calibration(), inputs)
    two_cameras = calibration(
        {"top": camera(), "side": camera(depth_key="observation.images.side_depth", rgb_key=None)}
    )
    with pytest.raises(
        CalibrationError, match=r"`cameras.side` reads the depth feature `observation.images.side_depth`"
    ):
        build_policy(two_cameras)


def test_colour_needs_an_aligned_rgb_feature():
    with pytest.raises(CalibrationError, match=r"`cameras.top.rgb_key` is needed with depth.use_rgb"):
        build_policy(edited("cameras.top.rgb_key", None), use_rgb=True)
    with pytest.raises(CalibrationError, match=r"`cameras.top.rgb_key`.*not an input feature"):
        build_policy(calibration(), depth_features(with_rgb=False), use_rgb=True)
    misaligned = {**depth_features(), RGB_KEY: PolicyFeature(FeatureType.VISUAL, (3, 16, 20))}
    with pytest.raises(CalibrationError, match=r"pixel-aligned with the depth map, shape \(3, 8, 10\)"):
        build_policy(calibration(), misaligned, use_rgb=True)


def test_depth_maps_without_a_calibration_are_refused_and_never_reach_the_image_encoder():
    with pytest.raises(ValueError, match=r"depth maps.*--policy.depth.calibration_path=<calibration.json>"):
        build_policy(None)
    # Without a calibration a depth map is recognised by LeRobot's `<camera>_depth` name or the
    # dataset's is_depth_map flag (which `make_policy` passes in).
    cfg = KANWeFlowConfig(**TINY_POLICY_KWARGS)
    cfg.input_features = {"observation.images.front_z": PolicyFeature(FeatureType.VISUAL, (1, 8, 10))}
    cfg.output_features = dict(ACTION)
    cfg.set_dataset_feature_metadata(
        {"observation.images.front_z": {"dtype": "image", "info": {"is_depth_map": True}}}
    )
    with pytest.raises(ValueError, match=r"\['observation.images.front_z'\] are depth maps"):
        KANWeFlowPolicy(cfg)


def test_lerobot_rgbd_features_give_a_cloud_policy_whose_rgb_camera_is_optional_as_image():
    """The features `lerobot-train` derives from a RealSense-style robot (rgb + `_depth`)."""
    dataset_features = hw_to_dataset_features(
        {"top": (8, 10, 3), "top_depth": (8, 10, 1), "j1": float}, "observation"
    )
    inputs = dataset_to_policy_features(dataset_features)
    assert tuple(inputs[DEPTH_KEY].shape) == (1, 8, 10)
    policy = build_policy(calibration(), inputs)
    assert policy.config.observation_features == {
        "observation.state": inputs["observation.state"],
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (32, 3)),
    }
    assert policy.model.observation_encoder.image_keys == []
    as_image = build_policy(calibration(), inputs, rgb_as_image=True, use_rgb=True)
    assert as_image.model.observation_encoder.image_keys == [RGB_KEY]
    assert as_image.config.pointcloud_feature.shape == (32, 6)


def test_a_dataset_whose_missing_depth_loads_above_the_validity_threshold_is_refused():
    cfg = KANWeFlowConfig(**TINY_POLICY_KWARGS, depth=DepthConfig(calibration=calibration()))
    cfg.input_features, cfg.output_features = depth_features(), dict(ACTION)
    cfg.set_dataset_feature_metadata(
        {DEPTH_KEY: {"dtype": "video", "info": {"is_depth_map": True, "video.depth_min": 0.1}}}
    )
    with pytest.raises(ValueError, match=r"depth_min=0.1 m.*--policy.depth.min_valid_m=0.1"):
        KANWeFlowPolicy(cfg)


@pytest.mark.parametrize(("unit", "largest", "looks_like"), [("m", 4000.0, "mm"), ("mm", 3.5, "m")])
def test_a_depth_unit_that_contradicts_the_dataset_values_is_refused(unit, largest, looks_like):
    cfg = KANWeFlowConfig(
        **TINY_POLICY_KWARGS, depth=DepthConfig(calibration=edited("cameras.top.depth_unit", unit))
    )
    cfg.input_features, cfg.output_features = depth_features(), dict(ACTION)
    stats = {DEPTH_KEY: {"min": np.zeros((1, 1, 1)), "max": np.full((1, 1, 1), largest)}}
    with pytest.raises(ValueError, match=rf"depth_unit` is '{unit}'.*depth in '{looks_like}'"):
        make_kanweflow_pre_post_processors(cfg, stats)
    consistent = {DEPTH_KEY: {"max": np.full((1, 1, 1), largest)}}
    make_kanweflow_pre_post_processors(
        KANWeFlowConfig(
            **TINY_POLICY_KWARGS, depth=DepthConfig(calibration=edited("cameras.top.depth_unit", looks_like))
        ),
        consistent,
    )


def test_the_canonical_form_round_trips():
    calib = calibration(
        {
            "top": camera(max_depth_m=1.5),
            "side": camera(
                depth_key="observation.images.side_depth",
                rgb_key=None,
                depth_unit="m",
                camera_to_base=transform(np.eye(3), [0, 0, 1]),
            ),
        }
    )
    parsed = parse_calibration(calib)
    assert parse_calibration(copy.deepcopy(parsed.to_dict())) == parsed
    assert parsed.depth_keys == [DEPTH_KEY, "observation.images.side_depth"]
    assert torch.tensor(parsed.cameras[1].camera_to_base)[2, 3] == 1


def test_the_example_in_the_docs_is_a_valid_calibration():
    page = (Path(__file__).parents[2] / "docs" / "depth.md").read_text()
    example = re.search(r"```json\n(.*?)```", page, re.S).group(1)
    assert parse_calibration(json.loads(example)).depth_keys == ["observation.images.front_depth"]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("sampling", "grid"),
        ("num_points", 0),
        ("voxel_size_m", 0.0),
        ("min_valid_m", -0.1),
        ("max_empty_frames", -1),
    ],
)
def test_depth_config_fields_are_validated_by_name(field, value):
    with pytest.raises(ValueError, match=f"`depth.{field}`"):
        DepthConfig(**{field: value})
