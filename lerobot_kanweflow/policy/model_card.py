"""The section the plugin adds to LeRobot's model card, on LeRobot 0.6.1 and on its main branch.

A card that only says `kanweflow` would leave a reader of the Hub page unable to load the checkpoint:
LeRobot has no such policy built in, it needs this plugin installed.

LeRobot 0.6.1 renders the card in the policy method `PreTrainedPolicy.generate_model_card`, which
`push_model_to_hub` calls; `KANWeFlowPolicy` overrides it. LeRobot's main branch (0.6.2.dev) drops the
method: its `publish_trained_model` renders the card with the free function
`lerobot.common.train_utils.generate_model_card(model_cfg, cfg, dataset_meta)`, looked up in that module
when it runs, and calls nothing of the policy's. There the section can only come in through that
function, so `add_section_to_lerobot_cards` wraps it.
"""

import functools

from ..configuration_kanweflow import KANWeFlowConfig

PLUGIN_DISTRIBUTION = "lerobot_policy_kanweflow"
PAPER_TITLE = "KAN We Flow? Advancing Robotic Manipulation with 3D Flow Matching via KAN & RWKV"
MODEL_CARD_SECTION = f"""
## KAN-We-Flow

This checkpoint is a KAN-We-Flow policy from the paper *{PAPER_TITLE}*: DP3-style point-cloud and
state encoders condition an RWKV-KAN UNet velocity field, trained with consistency flow matching and
Action Consistency Regularisation; one network evaluation per action chunk.

LeRobot has no built-in `kanweflow` policy: install the plugin `{PLUGIN_DISTRIBUTION}`, which LeRobot
discovers on its own, before loading this checkpoint with `--policy.path` or `from_pretrained`:

```bash
pip install {PLUGIN_DISTRIBUTION}
```
"""

# Marks LeRobot's card function once wrapped, so that importing the plugin again wraps it only once.
_ADDS_SECTION = "_kanweflow_adds_section"


def with_plugin_section(card):
    """LeRobot's rendered `card` (a `huggingface_hub.ModelCard`) with `MODEL_CARD_SECTION` appended."""
    card.text += MODEL_CARD_SECTION
    return card


def add_section_to_lerobot_cards() -> None:
    """Make `lerobot.common.train_utils.generate_model_card`, where LeRobot has it (its main branch),
    add `MODEL_CARD_SECTION` to the card of a KAN-We-Flow config; the cards of other models stay as
    LeRobot renders them. Nothing changes where LeRobot has no such function (0.6.1)."""
    from lerobot.common import train_utils

    render = getattr(train_utils, "generate_model_card", None)
    if render is None or getattr(render, _ADDS_SECTION, False):
        return

    @functools.wraps(render)
    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        card = render(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        return with_plugin_section(card) if isinstance(model_cfg, KANWeFlowConfig) else card

    setattr(generate_model_card, _ADDS_SECTION, True)
    train_utils.generate_model_card = generate_model_card
