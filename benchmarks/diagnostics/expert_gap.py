"""`python -m benchmarks.diagnostics.expert_gap`: where a trained Meta-World policy leaves its scripted expert.

A policy that fits its demos (low training loss) and still fails in closed loop drifts into states
the demos never show. To see where, the checkpoint acts in its env as `lerobot-eval` runs it
(the same processors, one env, `select_action`), and at every step Meta-World's scripted expert is
asked what it would do in that same state (it reads the simulator's 39-d state vector, which the
policy never sees). Per episode: success, how close the hand came to the object (the state vector's
entries 0-2 and 4-6), whether the object moved, and the gap between the two actions while the hand
is far from the object (xy beyond `--near`) and near it, with the agreement on the gripper's
command (the sign of action 3: open or close). Across the episodes, the correlation of the policy's
first x and y actions with the expert's (the object's position is drawn per reset seed and the
hand's start is fixed, so a policy that heads for the object at once varies its first move with the
expert's):

    python -m benchmarks.diagnostics.expert_gap --checkpoint=outputs/.../checkpoints/010000/pretrained_model --task=push-wall-v3

Reset seeds from 1000 by default, those of the curves' evaluations; the expert's own episodes from
the same seeds come first, as the reference.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..saved_policy import load_saved_policy, observation_batch

# The object counts as moved once its centre is this far (m) from where the episode started.
MOVED_M = 0.02


def follow(env, act: Callable[[dict], np.ndarray], expert: Callable, seed: int, near_m: float) -> dict:
    """One episode of `act` (observation -> (4,) action) from `reset(seed)`, the expert asked at every step.

    Returns {"success", "steps", "closest_xy_m", "object_moved", "gap_far", "gap_near", "grip_agreement",
    "first_action", "first_wanted"}: gaps are the mean over those steps of |policy - expert| over the 3
    position actions (None where no step was in that zone); `grip_agreement` the fraction of steps
    whose gripper command has the expert's sign; the last two are the two (4,) actions at the reset state.
    """
    observation, _ = env.reset(seed=seed)
    start = env.raw_observation[4:7].copy()
    success, closest, moved = False, np.inf, False
    gaps: dict[bool, list[float]] = {False: [], True: []}
    agree, first = [], None
    for step in range(env._max_episode_steps):  # noqa: B007 (after the loop: the episode's length)
        state = env.raw_observation
        distance_xy = float(np.linalg.norm(state[0:2] - state[4:6]))
        closest = min(closest, distance_xy)
        moved = moved or float(np.linalg.norm(state[4:7] - start)) > MOVED_M
        wanted = np.clip(expert(env), -1.0, 1.0)
        action = np.asarray(act(observation), dtype=np.float32).reshape(-1)
        first = first or (action.tolist(), wanted.tolist())
        gaps[distance_xy <= near_m].append(float(np.abs(action[:3] - wanted[:3]).mean()))
        agree.append(np.sign(action[3]) == np.sign(wanted[3]))
        observation, _, terminated, truncated, info = env.step(action)
        success = success or bool(info["is_success"])
        if terminated or truncated:
            break
    return {
        "success": success,
        "steps": step + 1,
        "closest_xy_m": closest,
        "object_moved": moved,
        "gap_far": float(np.mean(gaps[False])) if gaps[False] else None,
        "gap_near": float(np.mean(gaps[True])) if gaps[True] else None,
        "grip_agreement": float(np.mean(agree)),
        "first_action": first[0],
        "first_wanted": first[1],
    }


def checkpoint_actor(checkpoint: Path, env_config) -> tuple[Callable[[dict], np.ndarray], Callable[[], None]]:
    """(act, reset) for a saved policy: `act` maps one env observation to one action as `lerobot-eval`
    does (preprocess_observation, the env's and the policy's processors, select_action, back)."""
    import torch

    from lerobot.envs.factory import make_env_pre_post_processors

    policy, pre, post = load_saved_policy(checkpoint)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_config, policy_cfg=policy.config)

    def act(observation: dict) -> np.ndarray:
        batch = observation_batch(observation, pre, env_pre)
        with torch.inference_mode():
            action = post(policy.select_action(batch))
        return env_post({"action": action})["action"][0].cpu().numpy()

    def reset() -> None:
        policy.reset()
        pre.reset()
        post.reset()

    return act, reset


def _mean(values: list) -> str:
    values = [v for v in values if v is not None]
    return f"{np.mean(values):.3f}" if values else "-"


def first_move_correlation(episodes: list[dict], axis: int) -> float | None:
    """Pearson r across episodes of the first action's `axis` component with the expert's (None if either is constant)."""
    ours = np.array([e["first_action"][axis] for e in episodes])
    wanted = np.array([e["first_wanted"][axis] for e in episodes])
    if len(episodes) < 2 or ours.std() == 0 or wanted.std() == 0:
        return None
    return float(np.corrcoef(ours, wanted)[0, 1])


def summary_row(name: str, episodes: list[dict]) -> str:
    successes = sum(e["success"] for e in episodes)
    r = [first_move_correlation(episodes, axis) for axis in (0, 1)]
    return (
        f"| {name} | {successes}/{len(episodes)} | {np.median([e['closest_xy_m'] for e in episodes]) * 100:.1f} "
        f"| {sum(e['object_moved'] for e in episodes)}/{len(episodes)} | {_mean([e['gap_far'] for e in episodes])} "
        f"| {_mean([e['gap_near'] for e in episodes])} | {_mean([e['grip_agreement'] for e in episodes])} "
        f"| {' / '.join('-' if v is None else f'{v:.2f}' for v in r)} |"
    )


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.diagnostics.expert_gap",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--task", required=True, help="the Meta-World task it was trained on")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--first_seed", type=int, default=1000)
    parser.add_argument("--episode_length", type=int, default=200)
    parser.add_argument("--num_points", type=int, default=1024)
    parser.add_argument(
        "--near", type=float, default=0.04, help="hand-object xy distance (m) counted as near"
    )
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.episode_length < 1 or args.near <= 0:
        raise SystemExit("--episodes, --episode_length and --near must be positive")
    if not (args.checkpoint / "config.json").is_file():
        raise SystemExit(
            f"--checkpoint: no config.json in {args.checkpoint} (expected a pretrained_model directory)"
        )
    from lerobot_kanweflow.envs.configs import MetaworldPointCloudEnvConfig

    config = MetaworldPointCloudEnvConfig(
        task=args.task, episode_length=args.episode_length, num_points=args.num_points
    )
    env = config.make_task_env(args.task)
    expert = config.make_expert(args.task)
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    act, reset = checkpoint_actor(args.checkpoint, config)
    results = {"expert": [], "policy": []}
    try:
        for seed in seeds:
            results["expert"].append(
                follow(env, lambda _: np.clip(expert(env), -1.0, 1.0), expert, seed, args.near)
            )
            reset()
            results["policy"].append(follow(env, act, expert, seed, args.near))
    finally:
        env.close()
    print(
        f"{args.task}, {args.checkpoint}, reset seeds {seeds.start}-{seeds.stop - 1}, near = xy within "
        f"{args.near * 100:.0f} cm; gaps: mean |policy - expert| of the 3 position actions (of [-1, 1])"
    )
    print(
        "| acting | success | closest hand-object xy (cm), median | object moved | gap, far | gap, near "
        "| gripper command agrees | first move's r with the expert's, x / y |"
    )
    print("|---|---|---:|---|---:|---:|---:|---|")
    for name, episodes in results.items():
        print(summary_row(name, episodes))
    return results


if __name__ == "__main__":
    main()
