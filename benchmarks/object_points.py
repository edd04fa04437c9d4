"""`python -m benchmarks.object_points`: how many cloud points land on a Meta-World task's object.

The policy's state is the gripper's alone (DP3's 9-d state), so the object it must move is seen only
through the point cloud, and farthest point sampling spreads the cloud's points by surface area, of
which a small object has little. Along the scripted expert's episodes (the demos' reset seeds 0, 1,
...), each frame's distinct points within `--radius` of the object's centre (Meta-World's state
vector, entries 4-6) are counted; distinct, because a crop with fewer points than the cloud's size
is filled by repeating points, which adds no information:

    python -m benchmarks.object_points --tasks=sweep-into-v3,push-wall-v3 --points=1024,2048
"""

import argparse

import numpy as np


def object_point_counts(task: str, num_points: int, episodes: int, episode_length: int, radius: float) -> dict:
    """{"per_frame": [distinct points within `radius` of the object, every frame], "at_reset": [one per
    episode], "distinct": [distinct points of the whole cloud, every frame]}."""
    from lerobot_kanweflow.envs.metaworld_pointcloud import MetaworldPointCloudEnv, metaworld_expert

    env = MetaworldPointCloudEnv(task, episode_length=episode_length, num_points=num_points)
    expert = metaworld_expert(task)
    per_frame, at_reset, distinct = [], [], []
    try:
        for seed in range(episodes):
            observation, _ = env.reset(seed=seed)
            for step in range(episode_length):
                centre = env.raw_observation[4:7]
                points = np.unique(observation["pointcloud"][:, :3], axis=0)
                count = int((np.linalg.norm(points - centre, axis=1) < radius).sum())
                per_frame.append(count)
                distinct.append(len(points))
                if step == 0:
                    at_reset.append(count)
                action = np.clip(expert(env), -1.0, 1.0).astype(np.float32)
                observation, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
    finally:
        env.close()
    return {"per_frame": per_frame, "at_reset": at_reset, "distinct": distinct}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.object_points", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="sweep-into-v3,push-wall-v3", help="comma list of Meta-World tasks")
    parser.add_argument("--points", default="1024", help="comma list of cloud sizes")
    parser.add_argument("--episodes", type=int, default=5, help="expert episodes per task (reset seeds 0, 1, ...)")
    parser.add_argument("--episode_length", type=int, default=200)
    parser.add_argument("--radius", type=float, default=0.03, help="metres from the object's centre")
    args = parser.parse_args(argv)
    try:
        sizes = [int(n) for n in args.points.split(",")]
    except ValueError:
        raise SystemExit(f"--points: expected a comma list of integers, got {args.points!r}") from None
    if args.episodes < 1 or args.episode_length < 1 or args.radius <= 0:
        raise SystemExit("--episodes, --episode_length and --radius must be positive")
    rows = []
    print("| task | points | on the object, per frame: median | 10th percentile | frames with none | at reset "
          "| distinct points in the cloud: median |")
    print("|---|---:|---:|---:|---:|---|---:|")
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        for num_points in sizes:
            counts = object_point_counts(task, num_points, args.episodes, args.episode_length, args.radius)
            frames = np.asarray(counts["per_frame"])
            row = {
                "task": task,
                "points": num_points,
                "median": float(np.median(frames)),
                "p10": float(np.percentile(frames, 10)),
                "none": float((frames == 0).mean()),
                "at_reset": counts["at_reset"],
                "distinct": float(np.median(counts["distinct"])),
            }
            rows.append(row)
            print(f"| {task} | {num_points} | {row['median']:.0f} | {row['p10']:.0f} | {100 * row['none']:.0f}% "
                  f"| {', '.join(map(str, row['at_reset']))} | {row['distinct']:.0f} |", flush=True)
    return rows


if __name__ == "__main__":
    main()
