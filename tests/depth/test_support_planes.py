"""Support-plane removal: a table, a raised platform and a small object on it, seen from above."""

import numpy as np
import pytest
import torch
from scenes import DEPTH_KEY, LOOKING_DOWN, calibration, camera, pinhole_point

from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow.depth.calibration import parse_calibration
from lerobot_kanweflow.depth.config import DepthConfig
from lerobot_kanweflow.depth.pointcloud import depth_to_pointcloud
from lerobot_kanweflow.depth.processor import DepthToPointCloudStep
from lerobot_kanweflow.depth.support_planes import off_support_planes

SIZE = 100  # pixels a side; the camera looks straight down from 1 m (`LOOKING_DOWN`)
FOCAL = 80.0
# (height of the top face in metres, half-extent in x and y, centre): the table fills the view.
TABLE = (0.0, 10.0, (0.0, 0.0))
PLATFORM = (0.04, 0.45, (0.05, 0.0))
OBJECT = (0.09, 0.03, (0.1, 0.05))  # a 6 cm cube standing on the platform


def scene_camera() -> dict:
    return camera(
        height=SIZE,
        width=SIZE,
        fx=FOCAL,
        fy=FOCAL,
        cx=(SIZE - 1) / 2,
        cy=(SIZE - 1) / 2,
        camera_to_base=LOOKING_DOWN,
        rgb_key=None,
    )


def scene_depth_mm(surfaces) -> np.ndarray:
    """(H, W) millimetres: at each pixel the highest top face whose rectangle the pixel's ray meets at that height."""
    cam = scene_camera()
    depth = np.zeros((SIZE, SIZE))
    for v in range(SIZE):
        for u in range(SIZE):
            for height, half, centre in sorted(surfaces, reverse=True):
                x, y, _ = pinhole_point(v, u, 1.0 - height, cam)
                if abs(x - centre[0]) < half and abs(y - centre[1]) < half:
                    depth[v, u] = round((1.0 - height) * 1000)
                    break
    return depth


def object_points(depth_mm: np.ndarray) -> np.ndarray:
    """(K, 3) the base-frame points of the pixels that see the object's top face, by the pinhole formula."""
    cam = scene_camera()
    rows, cols = np.nonzero(depth_mm == round((1.0 - OBJECT[0]) * 1000))
    return np.stack(
        [pinhole_point(v, u, depth_mm[v, u] / 1000, cam) for v, u in zip(rows, cols, strict=True)]
    )


def cloud(depth_mm: np.ndarray, crop_floor: float, num_points: int, support_planes: str) -> np.ndarray:
    calib = parse_calibration(
        calibration({"top": scene_camera()}, crop_min=(-1, -1, crop_floor), crop_max=(1, 1, 0.5))
    )
    depth = torch.from_numpy(depth_mm.astype(np.uint16))[None, None]
    points, _ = depth_to_pointcloud({DEPTH_KEY: depth}, calib, num_points, support_planes=support_planes)
    return points[0].numpy()


def on_object(points: np.ndarray, reference: np.ndarray) -> int:
    """How many distinct cloud points are object points (within a micrometre of one)."""
    distinct = np.unique(points, axis=0)
    distance = np.linalg.norm(distinct[:, None] - reference[None], axis=-1).min(axis=1)
    return int((distance < 1e-6).sum())


@pytest.mark.parametrize("crop_floor", [-0.02, 0.005])  # the table inside the crop, or cut by the floor
def test_the_object_on_a_platform_keeps_every_point_when_the_support_planes_go(crop_floor):
    depth = scene_depth_mm([TABLE, PLATFORM, OBJECT])
    reference = object_points(depth)
    num_points = 128
    assert len(reference) >= 20

    kept = cloud(depth, crop_floor, num_points, "remove")
    assert on_object(kept, reference) == len(reference)
    # Nothing of the table or the platform is left: every distinct point is the object's.
    assert len(np.unique(kept, axis=0)) == len(reference)

    # The plain crop spreads the same N points over the platform (and table): the object gets a few.
    plain = cloud(depth, crop_floor, num_points, "keep")
    assert on_object(plain, reference) < len(reference) / 3


def test_a_surface_below_the_share_of_a_support_stays():
    # A broad box (a lid, a nail box) on a cropped-away table: the largest face of an object, not a support.
    depth = scene_depth_mm([TABLE, PLATFORM, (0.09, 0.25, (0.1, 0.05))])
    heights = torch.from_numpy(
        np.array(
            [
                pinhole_point(v, u, depth[v, u] / 1000, scene_camera())[2]
                for v in range(SIZE)
                for u in range(SIZE)
            ],
            dtype=np.float32,
        )
    )[None]
    valid = heights > 0.005
    share = float((heights > 0.06).sum() / valid.sum())
    assert 0.3 < share < 0.4
    kept = off_support_planes(heights, valid, 0.005, 0.5)
    assert torch.equal(kept, heights > 0.06)


def test_a_frame_of_a_plane_alone_keeps_it_and_frames_are_independent():
    depth = np.stack([scene_depth_mm([TABLE]), scene_depth_mm([TABLE, PLATFORM, OBJECT])])
    heights = torch.from_numpy(1.0 - depth.reshape(2, -1) / 1000).to(torch.float32)
    valid = torch.ones_like(heights, dtype=torch.bool)
    valid[:, ::7] = False
    together = off_support_planes(heights, valid, -0.02, 0.5)
    assert torch.equal(together[0], valid[0])  # all on the table: nothing else to keep
    assert torch.equal(together[1], valid[1] & (heights[1] > 0.05))
    for frame in range(2):
        alone = off_support_planes(heights[frame : frame + 1], valid[frame : frame + 1], -0.02, 0.5)
        assert torch.equal(alone[0], together[frame])


def test_invalid_heights_are_ignored():
    heights = torch.tensor([[0.04] * 6 + [0.09, float("nan"), float("inf"), -float("inf")]])
    valid = torch.tensor([[True] * 7 + [False] * 3])
    assert off_support_planes(heights, valid, 0.005, 0.5).tolist() == [[False] * 6 + [True] + [False] * 3]


def test_the_field_is_checked_by_name():
    with pytest.raises(ValueError, match="depth.support_planes"):
        DepthConfig(support_planes="drop")
    with pytest.raises(ValueError, match="`support_planes`"):
        DepthToPointCloudStep(calibration=calibration(), support_planes="drop")
    with pytest.raises(ValueError, match="support_planes"):
        depth_to_pointcloud(
            {DEPTH_KEY: torch.zeros(1, 1, 8, 10)}, parse_calibration(calibration()), 4, support_planes="yes"
        )


def test_a_step_saved_without_the_field_keeps_the_crop_box_and_a_new_one_saves_it():
    calib = calibration({"top": scene_camera()}, crop_min=(-1, -1, 0.005), crop_max=(1, 1, 0.5))
    saved = DepthToPointCloudStep(calibration=calib, num_points=64).get_config()
    old = {key: value for key, value in saved.items() if key != "support_planes"}
    step = DepthToPointCloudStep(**old)  # what the registry builds from an older preprocessor JSON
    depth = torch.from_numpy(scene_depth_mm([TABLE, PLATFORM, OBJECT]).astype(np.uint16))[None, None]
    expected, _ = depth_to_pointcloud({DEPTH_KEY: depth}, parse_calibration(calib), 64, support_planes="keep")
    assert torch.equal(step.observation({DEPTH_KEY: depth})["observation.pointcloud"], expected)

    config = DepthConfig(calibration=calib)
    assert config.support_planes == "remove"
    from lerobot_kanweflow.depth.processor import depth_step_from_config

    assert depth_step_from_config(config).get_config()["support_planes"] == "remove"


def test_the_env_field_is_checked_by_name_and_reaches_the_env():
    from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig

    with pytest.raises(ValueError, match="env.support_planes"):
        MetaworldPointCloudEnvConfig(support_planes="off")
    assert MetaworldPointCloudEnvConfig().gym_kwargs["support_planes"] == "remove"
    assert MetaworldPointCloudEnvConfig(support_planes="keep").gym_kwargs["support_planes"] == "keep"


def test_sweep_into_the_platform_leaves_the_default_cloud_and_the_object_gains_points():
    pytest.importorskip("metaworld")
    from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig
    from lerobot_kanweflow.envs.metaworld_pointcloud import OBJECT_POSITION

    on_platform, near_object = {}, {}
    for mode in ("remove", "keep"):
        env = MetaworldPointCloudEnvConfig(task="sweep-into-v3", support_planes=mode).make_task_env(
            "sweep-into-v3"
        )
        try:
            observation, _ = env.reset(seed=0)
            centre = env.raw_observation[OBJECT_POSITION]
        finally:
            env.close()
        points = np.unique(observation["pointcloud"], axis=0)
        on_platform[mode] = float((np.abs(points[:, 2] - 0.05) < 0.005).mean())  # its top is at z = 0.05
        near_object[mode] = int((np.linalg.norm(points - centre, axis=1) < 0.03).sum())
    assert on_platform["keep"] > 0.5 and on_platform["remove"] < 0.02
    assert near_object["remove"] > 2 * near_object["keep"]


@pytest.mark.parametrize("saved_before_the_field", [True, False])
def test_recalibrating_a_depth_checkpoint_keeps_how_it_builds_its_clouds(tmp_path, saved_before_the_field):
    import json

    from scenes import depth_features
    from tiny_policy import TINY_POLICY_KWARGS

    from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy, make_kanweflow_pre_post_processors
    from lerobot_kanweflow.checkpoint_calibration import PREPROCESSOR_FILE, set_calibration

    calib = calibration()
    config = KANWeFlowConfig(**TINY_POLICY_KWARGS, depth=DepthConfig(calibration=calib, num_points=32))
    config.input_features = depth_features()
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    checkpoint = tmp_path / "depth_policy"
    KANWeFlowPolicy(config).save_pretrained(checkpoint)
    state = {"min": np.full(9, -1.0), "max": np.full(9, 1.0)}
    for pipeline in make_kanweflow_pre_post_processors(config, {"observation.state": state, "action": state}):
        pipeline.save_pretrained(checkpoint)

    def depth_entries(directory):
        config_json = json.loads((directory / "config.json").read_text())
        pipeline = json.loads((directory / PREPROCESSOR_FILE).read_text())
        (step,) = [s for s in pipeline["steps"] if s["registry_name"] == "kanweflow_depth_to_pointcloud"]
        return config_json, pipeline, step

    if saved_before_the_field:
        config_json, pipeline, step = depth_entries(checkpoint)
        del config_json["depth"]["support_planes"], step["config"]["support_planes"]
        (checkpoint / "config.json").write_text(json.dumps(config_json))
        (checkpoint / PREPROCESSOR_FILE).write_text(json.dumps(pipeline))
    moved = calibration()
    moved["cameras"]["top"]["cx"] += 0.5
    config_json, _, step = depth_entries(set_calibration(checkpoint, moved, tmp_path / "recalibrated"))
    expected = "keep" if saved_before_the_field else "remove"
    assert step["config"]["support_planes"] == config_json["depth"]["support_planes"] == expected
    assert step["config"]["calibration"]["cameras"]["top"]["cx"] == moved["cameras"]["top"]["cx"]
