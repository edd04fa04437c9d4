"""What a Hub push uploads, and that a snapshot of it loads offline.

`lerobot-train --policy.push_to_hub=true` ends with `policy.push_model_to_hub(cfg, dataset_meta=...)`
then `preprocessor.push_to_hub(repo_id)` and `postprocessor.push_to_hub(repo_id)`. The test makes the
same three calls with `HfApi.create_repo` / `HfApi.upload_folder` replaced by a fake Hub that copies
each uploaded folder (filtered by the call's allow/ignore patterns, with huggingface_hub's own
filter) into one directory per repo, later uploads overwriting earlier files as a Hub commit does.
`ModelCard.validate` (a POST to huggingface.co) is replaced too: nothing touches the network.
"""

import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from huggingface_hub import HfApi, ModelCard
from huggingface_hub.utils import filter_repo_objects
from safetensors.torch import load_file
from tiny_policy import TINY_POLICY_KWARGS

from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy

REPO_ID = "someone/kanweflow_tiny"
PAPER = "KAN We Flow? Advancing Robotic Manipulation with 3D Flow Matching via KAN & RWKV"


class FakeHub:
    def __init__(self, root: Path):
        self.root = root
        self.calls: list[tuple[str, str]] = []

    def install(self, monkeypatch):
        hub = self

        def create_repo(api, repo_id, **kwargs):
            hub.calls.append(("create_repo", repo_id))
            (hub.root / repo_id).mkdir(parents=True, exist_ok=True)
            return SimpleNamespace(repo_id=repo_id, url=f"https://huggingface.co/{repo_id}")

        def upload_folder(
            api,
            *,
            repo_id,
            folder_path,
            allow_patterns=None,
            ignore_patterns=None,
            path_in_repo=None,
            delete_patterns=None,
            **kwargs,
        ):
            hub.calls.append(("upload_folder", repo_id))
            folder = Path(folder_path)
            files = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()]
            target = hub.root / repo_id / (path_in_repo or "")
            for name in filter_repo_objects(
                files, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns
            ):
                (target / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(folder / name, target / name)
            return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))

        monkeypatch.setattr(HfApi, "create_repo", create_repo)
        monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
        monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: hub.calls.append(("validate", "")))

    def repo(self, repo_id: str) -> Path:
        return self.root / repo_id


@pytest.fixture
def pushed(tiny_dataset, tmp_path, monkeypatch):
    """(policy, preprocessor, postprocessor, fake hub) after the push `lerobot-train` does at the end."""
    hub = FakeHub(tmp_path / "hub")
    hub.install(monkeypatch)
    torch.manual_seed(0)
    config = KANWeFlowConfig(**TINY_POLICY_KWARGS, repo_id=REPO_ID)
    policy = make_policy(config, ds_meta=tiny_dataset.meta)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=tiny_dataset.meta.stats)
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=tiny_dataset.repo_id, root=str(tiny_dataset.root)),
        policy=policy.config,
        output_dir=tmp_path / "out",
    )
    policy.push_model_to_hub(cfg, dataset_meta=tiny_dataset.meta)
    pre.push_to_hub(REPO_ID)
    post.push_to_hub(REPO_ID)
    return policy, pre, post, hub


def test_push_uploads_config_weights_processors_and_a_card_naming_paper_and_plugin(pushed):
    policy, _, _, hub = pushed
    repo = hub.repo(REPO_ID)
    files = sorted(p.name for p in repo.iterdir())
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "README.md",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= set(files), files
    # The stateful processor steps (state/action min-max, per-coordinate cloud stats) travel as safetensors.
    assert any(f.startswith("policy_preprocessor_step_") and "pointcloud_normalizer" in f for f in files), (
        files
    )
    assert any(f.startswith("policy_postprocessor_step_") and f.endswith(".safetensors") for f in files), (
        files
    )
    assert ("create_repo", REPO_ID) in hub.calls and hub.calls.count(("upload_folder", REPO_ID)) == 3
    # The weights users download: the online network only (the EMA target is training state).
    pushed = load_file(str(repo / "model.safetensors"))
    assert pushed.keys() == {k for k in policy.state_dict() if k.startswith("model.")}
    card = (repo / "README.md").read_text()
    assert PAPER in card
    assert "lerobot_policy_kanweflow" in card and "pip install lerobot_policy_kanweflow" in card
    assert "kanweflow" in ModelCard(card).data.tags  # LeRobot's part of the card is still there


def test_a_snapshot_of_the_pushed_repo_loads_offline_and_acts_like_the_pushed_policy(
    pushed, tiny_dataset, tmp_path, monkeypatch
):
    """Lay the pushed files out as huggingface_hub's cache does after a download, then load by repo id offline."""
    import huggingface_hub.constants

    policy, pre, post, hub = pushed
    assert huggingface_hub.constants.HF_HUB_OFFLINE, (
        "conftest sets HF_HUB_OFFLINE=1 before huggingface_hub is imported"
    )
    cache = tmp_path / "hf_cache"
    revision = "0123456789abcdef0123456789abcdef01234567"
    repo_cache = cache / f"models--{REPO_ID.replace('/', '--')}"
    shutil.copytree(hub.repo(REPO_ID), repo_cache / "snapshots" / revision)
    (repo_cache / "refs").mkdir()
    (repo_cache / "refs" / "main").write_text(revision)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))

    loaded = KANWeFlowPolicy.from_pretrained(REPO_ID, cache_dir=cache).eval()
    loaded_pre, loaded_post = make_pre_post_processors(loaded.config, pretrained_path=REPO_ID)

    frame = tiny_dataset[5]
    observation = {k: frame[k] for k in policy.config.input_features}
    noise = torch.randn(
        1,
        policy.config.horizon,
        policy.config.action_feature.shape[0],
        generator=torch.Generator().manual_seed(3),
    )
    policy.eval()
    expected = post(
        policy.predict_action_chunk(
            _stack_obs(pre(dict(observation)), policy.config.n_obs_steps), noise=noise
        )
    )
    got = loaded_post(
        loaded.predict_action_chunk(
            _stack_obs(loaded_pre(dict(observation)), policy.config.n_obs_steps), noise=noise
        )
    )
    assert torch.equal(expected, got)
    state = policy.state_dict()
    assert all(torch.equal(state[k], v) for k, v in loaded.state_dict().items())


def _stack_obs(batch: dict, n_obs: int) -> dict:
    """(1, ...) observation features -> (1, n_obs, ...) by repeating the single step (as `select_action` does at reset)."""
    return {
        k: v.unsqueeze(1).expand(-1, n_obs, *v.shape[1:])
        for k, v in batch.items()
        if k.startswith("observation.")
    }
