"""`python -m benchmarks.diagnostics.object_points`: how many cloud points land on a Meta-World task's object.

The policy's state is the gripper's alone (DP3's 9-d state), so the object it must move is seen only
through the point cloud, and farthest point sampling spreads the cloud's points by surface area, of
which a small object has little. Along the scripted expert's episodes (the demos' reset seeds 0, 1,
...), each frame's distinct points within `--radius` of the object's centre (Meta-World's state
vector, entries 4-6) are counted; distinct, because a crop with fewer points than the cloud's size
is filled by repeating points, which adds no information:

    python -m benchmarks.diagnostics.object_points --tasks=sweep-into-v3,push-wall-v3 --points=1024,2048

Beside the counts, the same count at reset among every valid point of the crop, before sampling (what
the sampling has to choose from), and the largest share of a frame's distinct points within any
`--band` of height (at reset): a scene whose cloud lies mostly on one flat surface above the table, such as sweep-into-v3's
raised platform, puts most points there and few on the object. The env's default cloud drops such
surfaces (`--support_planes=remove`, `lerobot_kanweflow/depth/support_planes.py`); `--support_planes=keep`
counts on the crop box alone (DP3's clouds, and every cloud recorded before the field), whose floor
`--crop_min` can raise above the platform instead:

    python -m benchmarks.diagnostics.object_points --tasks=sweep-into-v3 --support_planes=keep

With `--checkpoint` (a trained policy's pretrained_model directory, one task, its cloud size), also
how many of its point encoder's max-pooled channels the object's points win on those frames: the
encoder's feature of a cloud is, per channel, that of its winning point, so a channel won by a
point on the object carries the object's position and one won elsewhere does not.
"""

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from lerobot_kanweflow.depth.support_planes import SUPPORT_PLANE_MODES

from ..flags import comma_list
from ..saved_policy import load_saved_policy, observation_batch


def densest_height_share(heights: np.ndarray, band: float) -> float:
    """The largest fraction of `heights` (M,) within any half-open interval [h, h + band)."""
    if heights.size == 0:
        return 0.0
    ordered = np.sort(heights)
    ends = np.searchsorted(ordered, ordered + band, side="left")
    return float((ends - np.arange(ordered.size)).max() / ordered.size)


def object_point_counts(
    task: str,
    num_points: int,
    episodes: int,
    episode_length: int,
    radius: float,
    channel_winners: Callable[[dict], np.ndarray] | None = None,
    use_rgb: bool = False,
    crop_min: Sequence[float] | None = None,
    band: float = 0.025,
    support_planes: str | None = None,
) -> dict:
    """{"per_frame": [distinct points within `radius` of the object, every frame], "at_reset": [one per
    episode], "in_crop_at_reset": [the same among every valid point of the crop, before sampling, one per
    episode], "distinct": [distinct points of the whole cloud, every frame], "densest_band_at_reset":
    [`densest_height_share` of the distinct points with `band`, one per episode]}; with `channel_winners`
    (observation -> (F,) index of each channel's winning point in its cloud) also "channels_won":
    [channels whose winner lies within `radius` of the object, every frame]. `use_rgb`: clouds with
    each point's colour, (N, 6), for a policy trained on them (the counts use the positions). `crop_min`:
    the crop box's lower corner in metres (`--env.crop_min`), else the env's. `support_planes`: "remove"
    or "keep" (`--env.support_planes`), else the env's."""
    from lerobot_kanweflow.envs.metaworld_pointcloud import (
        OBJECT_POSITION,
        MetaworldPointCloudEnv,
        metaworld_expert,
    )

    crop = {} if crop_min is None else {"crop_min": tuple(crop_min)}
    if support_planes is not None:
        crop["support_planes"] = support_planes
    env = MetaworldPointCloudEnv(
        task, episode_length=episode_length, num_points=num_points, use_rgb=use_rgb, **crop
    )
    # A cloud of one point per pixel holds every valid point (a short cloud is not sampled).
    pixels = env.cloud_spec.height * env.cloud_spec.width
    whole_crop = MetaworldPointCloudEnv(task, episode_length=episode_length, num_points=pixels, **crop)
    expert = metaworld_expert(task)
    per_frame, at_reset, in_crop, distinct, channels_won, densest_band = [], [], [], [], [], []
    try:
        for seed in range(episodes):
            observation, _ = env.reset(seed=seed)
            every_point = np.unique(whole_crop.reset(seed=seed)[0]["pointcloud"], axis=0)
            centre = env.raw_observation[OBJECT_POSITION]
            in_crop.append(int((np.linalg.norm(every_point - centre, axis=1) < radius).sum()))
            for step in range(episode_length):
                centre = env.raw_observation[OBJECT_POSITION]
                cloud = observation["pointcloud"][:, :3]
                points = np.unique(cloud, axis=0)
                count = int((np.linalg.norm(points - centre, axis=1) < radius).sum())
                per_frame.append(count)
                distinct.append(len(points))
                if channel_winners is not None:
                    on_object = np.linalg.norm(cloud - centre, axis=1) < radius
                    channels_won.append(int(on_object[channel_winners(observation)].sum()))
                if step == 0:
                    at_reset.append(count)
                    densest_band.append(densest_height_share(points[:, 2], band))
                action = np.clip(expert(env), -1.0, 1.0).astype(np.float32)
                observation, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
    finally:
        env.close()
        whole_crop.close()
    counts = {
        "per_frame": per_frame,
        "at_reset": at_reset,
        "in_crop_at_reset": in_crop,
        "distinct": distinct,
        "densest_band_at_reset": densest_band,
    }
    return counts if channel_winners is None else {**counts, "channels_won": channels_won}


def encoder_channel_winners(checkpoint: Path) -> tuple[Callable[[dict], np.ndarray], int]:
    """(winners, F) for a saved policy: `winners` maps one env observation to the (F,) index of the
    point that wins each max-pooled channel of its acting network's point encoder, on the cloud as
    the policy's preprocessor hands it over (normalised)."""
    import torch

    from lerobot_kanweflow.model.point_encoder import winning_points

    policy, preprocessor, _ = load_saved_policy(checkpoint)
    encoder = policy.acting_model.observation_encoder.pointcloud_encoder
    if encoder is None:
        raise SystemExit(f"--checkpoint: {checkpoint} has no point-cloud encoder")

    def winners(observation: dict) -> np.ndarray:
        batch = observation_batch(observation, preprocessor)
        with torch.inference_mode():
            features = encoder.point_mlp(batch["observation.pointcloud"])  # (1, N, F)
        return winning_points(features)[0].cpu().numpy()

    return winners, encoder.point_mlp[-3].out_features


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.diagnostics.object_points",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--tasks", default="sweep-into-v3,push-wall-v3", help="comma list of Meta-World tasks"
    )
    parser.add_argument("--points", default="1024", help="comma list of cloud sizes")
    parser.add_argument(
        "--episodes", type=int, default=5, help="expert episodes per task (reset seeds 0, 1, ...)"
    )
    parser.add_argument("--episode_length", type=int, default=200)
    parser.add_argument("--radius", type=float, default=0.03, help="metres from the object's centre")
    parser.add_argument(
        "--band", type=float, default=0.025, help="metres of height for the densest-band share"
    )
    parser.add_argument(
        "--checkpoint", type=Path, help="a policy's pretrained_model directory (one task and size)"
    )
    parser.add_argument(
        "--use_rgb", action="store_true", help="clouds with colour, for a --checkpoint trained on them"
    )
    parser.add_argument(
        "--crop_min",
        help="x,y,z: the crop box's lower corner in metres (--env.crop_min), "
        "else the env's; for a --checkpoint trained on such clouds",
    )
    parser.add_argument(
        "--support_planes",
        choices=SUPPORT_PLANE_MODES,
        help="drop the clouds' support planes "
        'or keep them (--env.support_planes), else the env\'s; "keep" for a --checkpoint trained on '
        "clouds recorded with it or before the field",
    )
    args = parser.parse_args(argv)
    crop_min = comma_list(args.crop_min, "--crop_min", float)
    if crop_min is not None and len(crop_min) != 3:
        raise SystemExit(f"--crop_min: expected x,y,z in metres, got {args.crop_min!r}")
    sizes = comma_list(args.points, "--points", int)
    if args.episodes < 1 or args.episode_length < 1 or args.radius <= 0 or args.band <= 0:
        raise SystemExit("--episodes, --episode_length, --radius and --band must be positive")
    tasks = comma_list(args.tasks, "--tasks")
    winners, channels = None, None
    if args.checkpoint is not None:
        if len(tasks) != 1 or len(sizes) != 1:
            raise SystemExit("--checkpoint: give one task (--tasks) and its policy's cloud size (--points)")
        if not (args.checkpoint / "config.json").is_file():
            raise SystemExit(
                f"--checkpoint: no config.json in {args.checkpoint} (expected a pretrained_model directory)"
            )
        winners, channels = encoder_channel_winners(args.checkpoint)
    rows = []
    won_header = (
        f" | encoder channels won by the object (of {channels}): median | 10th percentile | frames with none won"
        if winners
        else ""
    )
    print(
        "| task | points | on the object, per frame: median | 10th percentile | frames with none | at reset "
        "| at reset, of the whole crop: median | distinct points in the cloud: median "
        f"| in the densest {100 * args.band:g} cm of height, at reset: median share{won_header} |"
    )
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|" + ("---:|---:|---:|" if winners else ""))
    for task in tasks:
        for num_points in sizes:
            counts = object_point_counts(
                task,
                num_points,
                args.episodes,
                args.episode_length,
                args.radius,
                winners,
                args.use_rgb,
                crop_min,
                args.band,
                args.support_planes,
            )
            frames = np.asarray(counts["per_frame"])
            row = {
                "task": task,
                "points": num_points,
                "median": float(np.median(frames)),
                "p10": float(np.percentile(frames, 10)),
                "none": float((frames == 0).mean()),
                "at_reset": counts["at_reset"],
                "in_crop": float(np.median(counts["in_crop_at_reset"])),
                "distinct": float(np.median(counts["distinct"])),
                "densest_band": float(np.median(counts["densest_band_at_reset"])),
            }
            line = (
                f"| {task} | {num_points} | {row['median']:.0f} | {row['p10']:.0f} | {100 * row['none']:.0f}% "
                f"| {', '.join(map(str, row['at_reset']))} | {row['in_crop']:g} | {row['distinct']:.0f} "
                f"| {100 * row['densest_band']:.0f}% |"
            )
            if winners:
                won = np.asarray(counts["channels_won"])
                row.update(
                    won_median=float(np.median(won)),
                    won_p10=float(np.percentile(won, 10)),
                    won_none=float((won == 0).mean()),
                )
                line += f" {row['won_median']:.0f} | {row['won_p10']:.0f} | {100 * row['won_none']:.0f}% |"
            rows.append(row)
            print(line, flush=True)
    return rows


if __name__ == "__main__":
    main()
