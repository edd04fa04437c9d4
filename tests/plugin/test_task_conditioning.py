"""Task conditioning (`--policy.task_conditioning=true`): one policy tells tasks apart by the batch's `task`.

The reference for "conditioned" is behavioural: with the same observations and noise, the chunk changes
when (and only when) the task string does; a single-task policy ignores the string.
"""

import numpy as np
import pandas as pd
import pytest
import torch
from tiny_policy import fixed_noise, make_config, stats

from lerobot.configs.policies import PreTrainedConfig

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy
from lerobot_kanweflow.constants import OBS_TASK_INDEX
from lerobot_kanweflow.policy.task_vocabulary import dataset_task_vocabulary, task_indices
from lerobot_kanweflow.processor_kanweflow import make_kanweflow_pre_post_processors

TASKS = ["Push the puck to the goal.", "Open the drawer.", "Sweep the puck into the hole."]


def conditioned_policy(seed: int = 0, **overrides) -> KANWeFlowPolicy:
    torch.manual_seed(seed)
    return KANWeFlowPolicy(make_config(task_conditioning=True, tasks=list(TASKS), **overrides)).eval()


def raw_frames(batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Unnormalised observations as LeRobot's env processors hand them to the preprocessor, (B, ...)."""
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.state": torch.rand(batch, 9, generator=g) * 2 - 1,
        "observation.pointcloud": torch.rand(batch, 32, 3, generator=g) - 0.5,
    }


def chunk_for(policy, preprocessor, tasks, seed: int = 0) -> torch.Tensor:
    """The executed chunk (B, n_action, A) of one preprocessed frame with the given task strings."""
    policy.reset()
    batch = preprocessor({**raw_frames(len(tasks), seed), "task": list(tasks)})
    return policy.predict_action_chunk(batch, noise=fixed_noise(len(tasks)))


def test_the_task_string_changes_the_action_and_nothing_else_does():
    policy = conditioned_policy()
    preprocessor, _ = make_kanweflow_pre_post_processors(policy.config, stats())
    first = chunk_for(policy, preprocessor, [TASKS[0], TASKS[0]])
    torch.testing.assert_close(chunk_for(policy, preprocessor, [TASKS[0], TASKS[0]]), first, rtol=0, atol=0)
    other = chunk_for(policy, preprocessor, [TASKS[1], TASKS[2]])
    # Every element moves: the same observation and noise under another task give another chunk.
    assert (other - first).abs().amax(dim=(1, 2)).min() > 1e-3
    # Per element: element 0's task change does not move element 1 and vice versa.
    mixed = chunk_for(policy, preprocessor, [TASKS[0], TASKS[2]])
    torch.testing.assert_close(mixed[0], first[0], rtol=0, atol=0)
    torch.testing.assert_close(mixed[1], other[1], rtol=0, atol=0)


def test_a_single_task_policy_ignores_the_task_string():
    torch.manual_seed(0)
    policy = KANWeFlowPolicy(make_config()).eval()
    preprocessor, _ = make_kanweflow_pre_post_processors(policy.config, stats())
    torch.testing.assert_close(
        chunk_for(policy, preprocessor, [TASKS[0]]),
        chunk_for(policy, preprocessor, ["anything else"]),
        rtol=0,
        atol=0,
    )


def test_one_task_string_applies_to_every_element_of_the_batch():
    policy = conditioned_policy()
    preprocessor, _ = make_kanweflow_pre_post_processors(policy.config, stats())
    batch = preprocessor({**raw_frames(3), "task": TASKS[2]})
    assert batch[OBS_TASK_INDEX].tolist() == [[2], [2], [2]]


def test_an_unknown_or_missing_task_is_refused_naming_the_known_ones():
    policy = conditioned_policy()
    preprocessor, _ = make_kanweflow_pre_post_processors(policy.config, stats())
    with pytest.raises(
        ValueError, match=r"'Close the drawer\.' is not one this policy was trained on; it knows \["
    ):
        preprocessor({**raw_frames(1), "task": ["Close the drawer."]})
    with pytest.raises(ValueError, match="needs its `task` string"):
        preprocessor(raw_frames(1))
    with pytest.raises(ValueError, match="2 task strings for a batch of 3"):
        preprocessor({**raw_frames(3), "task": TASKS[:2]})


def test_an_index_outside_the_vocabulary_is_refused_by_the_policy():
    policy = conditioned_policy()
    batch = {
        "observation.state": torch.zeros(1, 2, 9),
        "observation.pointcloud": torch.zeros(1, 2, 32, 3),
        OBS_TASK_INDEX: torch.full((1, 2, 1), len(TASKS)),
    }
    with pytest.raises(ValueError, match="observation.task_index"):
        policy.predict_action_chunk(batch, noise=fixed_noise(1))


def test_the_vocabulary_comes_from_the_dataset_in_task_index_order():
    class Meta:
        tasks = pd.DataFrame({"task_index": [1, 0, 2]}, index=[TASKS[1], TASKS[0], TASKS[2]])

    assert dataset_task_vocabulary(Meta) == TASKS
    config = make_config(task_conditioning=True)
    policy = KANWeFlowPolicy(config, dataset_meta=Meta)
    assert policy.config.tasks == TASKS and config.tasks == TASKS
    assert policy.model.task_embedding.embedding.num_embeddings == 3


def test_task_indices_against_a_plain_lookup():
    vocabulary = ["a", "b", "c"]
    tasks = ["c", "a", "c", "b"]
    assert task_indices(tasks, vocabulary) == [vocabulary.index(t) for t in tasks]
    assert task_indices("b", vocabulary, batch_size=3) == [1, 1, 1]


def test_the_vocabulary_is_saved_with_the_checkpoint_and_acts_the_same_after_loading(tmp_path):
    policy = conditioned_policy()
    preprocessor, postprocessor = make_kanweflow_pre_post_processors(policy.config, stats())
    for artefact in (policy, preprocessor, postprocessor):
        artefact.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path)
    assert config.task_conditioning and config.tasks == TASKS
    loaded = KANWeFlowPolicy.from_pretrained(tmp_path).eval()
    from lerobot.processor import PolicyProcessorPipeline

    loaded_pre = PolicyProcessorPipeline.from_pretrained(tmp_path, "policy_preprocessor.json")
    tasks = [TASKS[2], TASKS[0]]
    torch.testing.assert_close(chunk_for(loaded, loaded_pre, tasks), chunk_for(policy, preprocessor, tasks))


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"tasks": ["a"]}, "set --policy.task_conditioning=true"),
        ({"task_conditioning": True, "tasks": ["a", "a"]}, r"names \['a'\] more than once"),
        ({"task_conditioning": True, "tasks": []}, "at least one task"),
        ({"task_conditioning": True, "task_embedding_dim": 0}, "task_embedding_dim"),
    ],
)
def test_config_rejects_bad_task_settings(overrides, match):
    with pytest.raises(ValueError, match=match):
        KANWeFlowConfig(device="cpu", **overrides)


def test_a_conditioned_policy_without_a_vocabulary_says_how_to_get_one():
    with pytest.raises(ValueError, match="lerobot-train fills it from the dataset"):
        KANWeFlowPolicy(make_config(task_conditioning=True))


def test_lerobot_make_policy_and_a_training_step_on_a_two_task_dataset(tmp_path):
    """LeRobot's own path: make_policy passes the dataset's metadata, the dataloader's batch carries
    `task`, the preprocessor turns it into indices, and the loss backpropagates into the embedding."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    features = {
        "observation.state": {"dtype": "float32", "shape": (9,), "names": None},
        "observation.pointcloud": {"dtype": "float32", "shape": (32, 3), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    dataset = LeRobotDataset.create(
        "local/two_tasks", fps=10, root=tmp_path / "data", features=features, use_videos=False
    )
    rng = np.random.default_rng(0)
    for task in TASKS[:2]:
        for _ in range(12):
            dataset.add_frame(
                {
                    "observation.state": rng.uniform(-1, 1, 9).astype(np.float32),
                    "observation.pointcloud": rng.uniform(-0.5, 0.5, (32, 3)).astype(np.float32),
                    "action": rng.uniform(-1, 1, 4).astype(np.float32),
                    "task": task,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    dataset = LeRobotDataset("local/two_tasks", root=tmp_path / "data")

    policy = make_policy(make_config(task_conditioning=True), ds_meta=dataset.meta)
    assert policy.config.tasks == TASKS[:2]
    preprocessor, _ = make_pre_post_processors(policy.config, dataset_stats=dataset.meta.stats)
    dataset = LeRobotDataset(
        "local/two_tasks",
        root=tmp_path / "data",
        delta_timestamps=resolve_delta_timestamps(policy.config, dataset.meta),
    )
    batch = next(
        iter(
            torch.utils.data.DataLoader(
                dataset, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0)
            )
        )
    )
    assert set(batch["task"]) <= set(TASKS[:2])
    batch = preprocessor(batch)
    assert batch[OBS_TASK_INDEX].shape == (8, 1)
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    assert policy.model.task_embedding.embedding.weight.grad.abs().sum() > 0
