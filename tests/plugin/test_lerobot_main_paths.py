"""The plugin called the way LeRobot's main branch (0.6.2.dev) calls it, faked on the installed 0.6.1.

Main changes three call paths: `publish_trained_model` renders the Hub card with the free function
`lerobot.common.train_utils.generate_model_card(model_cfg, cfg, dataset_meta)` and calls no method of
the policy; `save_checkpoint` calls `save_pretrained` on every rank and leaves the main-process gate to
`_save_pretrained(save_directory)`, whose rule is `torch.distributed`'s rank 0; and `--ema.enable`
keeps diffusers' `EMAModel` over `policy.parameters()`, stepped right after `policy.update()`, and
swaps its weights in to write `pretrained_model_ema/`. The tests make those calls as main's
`common/train_utils.py` and `scripts/lerobot_train.py` make them; a non-main rank is this process as
rank 1 of a process group of two (torch's fake backend, whose collectives do nothing).
"""

import json
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest
import tiny_policy
import torch
import torch.distributed as dist
from safetensors.torch import load_file
from torch.testing._internal.distributed.fake_pg import FakeStore

from lerobot.utils.constants import PRETRAINED_MODEL_DIR, TRAINING_STATE_DIR

from lerobot_kanweflow import KANWeFlowPolicy
from lerobot_kanweflow.configuration_kanweflow import ActingEMAConfig
from lerobot_kanweflow.policy import weight_averages
from lerobot_kanweflow.policy.checkpoint import ONLINE_STATE_FILE, TARGET_STATE_FILE

REPO_ROOT = Path(__file__).resolve().parents[2]

# LeRobot main before the plugin is imported (its tools discover plugins at run time, after importing
# `train_utils`): no policy method for the card, the free function instead. Then the plugin is imported
# as LeRobot's discovery imports it, and the cards of a KAN-We-Flow config and of ACT are rendered as
# `publish_trained_model` renders the README.md it uploads; again after the plugin wraps the function
# a second time, as a second import would.
MAIN_CARD_SCRIPT = r"""
import json, sys
from pathlib import Path
from huggingface_hub import ModelCard
import lerobot.common.train_utils as train_utils
from lerobot.policies.pretrained import PreTrainedPolicy

def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
    return ModelCard(f"---\nlicense: apache-2.0\ntags:\n- lerobot\n---\n\n# Model Card for {model_cfg.type}\n")

del PreTrainedPolicy.generate_model_card
train_utils.generate_model_card = generate_model_card

sys.path.insert(0, "tests")
import lerobot_policy_kanweflow
import lerobot_kanweflow.modeling_kanweflow as modeling
import tiny_policy
from lerobot.policies.act.configuration_act import ACTConfig

def publish_cards(out):
    cards = {}
    for name, model_cfg in (("kanweflow", tiny_policy.make_config()), ("act", ACTConfig())):
        card = train_utils.generate_model_card(model_cfg, cfg=None, dataset_meta=None)
        card.save(str(out / f"{name}.md"))
        cards[name] = (out / f"{name}.md").read_text()
    return cards

out = Path(sys.argv[1])
after_import = publish_cards(out)
modeling.add_section_to_lerobot_cards()
print(json.dumps([after_import, publish_cards(out)]))
"""


def test_the_hub_card_of_lerobot_mains_publish_carries_the_install_section(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", MAIN_CARD_SCRIPT, str(tmp_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    cards, cards_again = json.loads(proc.stdout.strip().splitlines()[-1])
    assert cards_again == cards
    kanweflow, act = cards["kanweflow"], cards["act"]
    assert "# Model Card for kanweflow" in kanweflow and "license: apache-2.0" in kanweflow
    assert kanweflow.count("pip install lerobot_policy_kanweflow") == 1
    assert kanweflow.count("## KAN-We-Flow") == 1
    assert (
        "# Model Card for act" in act and "KAN-We-Flow" not in act and "lerobot_policy_kanweflow" not in act
    )


@pytest.fixture
def rank(request):
    """This process as rank `request.param` of a process group of two."""
    dist.init_process_group("fake", rank=request.param, world_size=2, store=FakeStore())
    try:
        yield request.param
    finally:
        dist.destroy_process_group()


# What LeRobot main's `save_checkpoint` uses of its accelerator (under DDP the unwrapped policy is the
# policy); its rank gates read `torch.distributed`, not the accelerator.
ACCELERATOR = SimpleNamespace(unwrap_model=lambda model: model, wait_for_everyone=lambda: None)


def save_checkpoint_as_lerobot_main(checkpoint_dir: Path, policy, accelerator) -> None:
    """The policy's part of LeRobot main's `save_checkpoint`, which runs on every rank: `save_pretrained`
    of the unwrapped policy (`HubMixin.save_pretrained`: mkdir, then `_save_pretrained(save_directory)`),
    then `training_state/`, which every rank creates; LeRobot's own files are written under
    `is_main_process()` and are not the plugin's."""
    pretrained_dir = checkpoint_dir / PRETRAINED_MODEL_DIR
    pretrained_dir.mkdir(parents=True, exist_ok=True)
    accelerator.unwrap_model(policy)._save_pretrained(pretrained_dir)
    (checkpoint_dir / TRAINING_STATE_DIR).mkdir(parents=True, exist_ok=True)
    accelerator.wait_for_everyone()


def train(policy, steps: int, after_update=lambda: None):
    """`steps` SGD steps of LeRobot's loop: the optimizer step, `policy.update()`, then `after_update()`."""
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=1e-2)
    for k in range(steps):
        torch.manual_seed(k)
        loss, _ = policy.forward(tiny_policy.training_batch(seed=k))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        after_update()
    return policy


def trained_policy(steps: int = 2):
    return train(tiny_policy.make_policy().train(), steps)


@pytest.mark.parametrize("rank", [1], indirect=True)
def test_a_non_main_rank_writes_nothing_when_lerobot_main_saves_on_every_rank(rank, tmp_path):
    policy = trained_policy()
    save_checkpoint_as_lerobot_main(tmp_path / "000002", policy, ACCELERATOR)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


@pytest.mark.parametrize("rank", [0], indirect=True)
def test_the_main_rank_writes_the_checkpoint_that_loads_back(rank, tmp_path):
    policy = trained_policy()
    checkpoint = tmp_path / "000002"
    save_checkpoint_as_lerobot_main(checkpoint, policy, ACCELERATOR)
    written = sorted(p.relative_to(checkpoint).as_posix() for p in checkpoint.rglob("*") if p.is_file())
    assert written == [
        f"{PRETRAINED_MODEL_DIR}/config.json",
        f"{PRETRAINED_MODEL_DIR}/model.safetensors",
        f"{TRAINING_STATE_DIR}/{TARGET_STATE_FILE}",
        f"{TRAINING_STATE_DIR}/{ONLINE_STATE_FILE}",
    ]
    loaded = KANWeFlowPolicy.from_pretrained(checkpoint / PRETRAINED_MODEL_DIR)
    expected = policy.state_dict()
    assert expected.keys() == loaded.state_dict().keys()
    assert all(torch.equal(value, expected[key]) for key, value in loaded.state_dict().items())


def slow_average_updates(monkeypatch, delay_s: float) -> list[str]:
    """Each weight average's update on the no-grad thread takes `delay_s` longer; records each end."""
    done, original = [], weight_averages.update_ema_

    def slow(*args):
        threading.Event().wait(delay_s)
        original(*args)
        done.append("done")

    monkeypatch.setattr(weight_averages, "update_ema_", slow)
    return done


def train_with_lerobot_ema(policy, steps: int):
    """LeRobot main's loop with `--ema.enable` (its defaults): the optimizer step, `policy.update()`,
    then `EMAModel.step(policy.parameters())`. -> the EMA."""
    from diffusers.training_utils import EMAModel

    ema = EMAModel(
        policy.parameters(),
        decay=0.9999,
        min_decay=0.0,
        update_after_step=0,
        use_ema_warmup=True,
        inv_gamma=1.0,
        power=0.75,
    )
    train(policy, steps, lambda: ema.step(policy.parameters()))
    return ema


def test_lerobots_ema_reads_the_averages_after_the_update_on_the_no_grad_thread(monkeypatch):
    """The no-grad thread's update is slowed: LeRobot's EMA must still read what the same loop on one
    thread reads (its copies of the averages, which do not require grad, are the averages themselves)."""
    shadows = {}
    for threaded in (False, True):
        policy = tiny_policy.make_policy().train()
        policy.config.no_grad_thread = threaded
        done = slow_average_updates(monkeypatch, delay_s=0.2) if threaded else None
        ema = train_with_lerobot_ema(policy, steps=3)
        if threaded:
            assert len(done) == 6  # two averages a step: the last read waited for the last update
        names = [name for name, _ in policy.named_parameters()]
        shadows[threaded] = dict(zip(names, ema.shadow_params, strict=True))
        for name, param in policy.named_parameters():
            if not param.requires_grad:
                torch.testing.assert_close(shadows[threaded][name], param.detach(), rtol=0, atol=0, msg=name)
    for name, value in shadows[False].items():
        torch.testing.assert_close(shadows[True][name], value, rtol=1e-5, atol=1e-7, msg=name)


@pytest.mark.parametrize("plugin_ema", [True, False])
def test_pretrained_model_ema_holds_the_plugins_ema_when_on_else_lerobots(plugin_ema, tmp_path):
    """docs/design.md: with `--policy.acting_ema.enable=true` LeRobot's `pretrained_model_ema/` holds the
    plugin's EMA (what `pretrained_model/` holds); with it off, LeRobot's EMA of the online weights."""
    policy = tiny_policy.make_policy(acting_ema=ActingEMAConfig(enable=plugin_ema)).train()
    ema = train_with_lerobot_ema(policy, steps=3)
    live = {k: v.clone() for k, v in policy.state_dict().items()}
    policy.save_pretrained(tmp_path / PRETRAINED_MODEL_DIR)
    # main's `_ema_weights`: LeRobot's EMA swapped in for the save, the live weights back afterwards.
    params = list(policy.parameters())
    ema.store(params)
    ema.copy_to(params)
    try:
        policy.save_pretrained(tmp_path / f"{PRETRAINED_MODEL_DIR}_ema")
    finally:
        ema.restore(params)
    saved = load_file(tmp_path / PRETRAINED_MODEL_DIR / "model.safetensors")
    saved_ema = load_file(tmp_path / f"{PRETRAINED_MODEL_DIR}_ema" / "model.safetensors")
    assert saved.keys() == saved_ema.keys()
    if plugin_ema:
        assert all(torch.equal(saved_ema[k], v) for k, v in saved.items())
    else:
        shadow = dict(zip((name for name, _ in policy.named_parameters()), ema.shadow_params, strict=True))
        assert all(torch.equal(saved_ema[k], shadow[k]) for k in saved if k in shadow)
        assert any(not torch.equal(saved_ema[k], saved[k]) for k in saved)
    assert all(torch.equal(v, live[k]) for k, v in policy.state_dict().items())
