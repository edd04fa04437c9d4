"""The section `KANWeFlowPolicy.generate_model_card` adds to LeRobot's model card.

A card that only says `kanweflow` would leave a reader of the Hub page unable to load the checkpoint:
LeRobot has no such policy built in, it needs this plugin installed.
"""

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


def kanweflow_model_card(lerobot_card_method, config, dataset_repo_id, model_type, license, tags, cfg, dataset_meta):
    """LeRobot's card plus `MODEL_CARD_SECTION`, on LeRobot 0.6.1 and on its main branch.

    LeRobot 0.6.1 renders the card in `PreTrainedPolicy.generate_model_card` (`lerobot_card_method`, bound;
    `push_model_to_hub` calls it with all six arguments). LeRobot's main branch (0.6.2.dev) drops the
    method for a free function `lerobot.common.train_utils.generate_model_card(model_cfg, cfg,
    dataset_meta)` and calls the policy's own `generate_model_card(dataset_repo_id, model_type, license,
    tags)` when the class defines one (pass `lerobot_card_method=None` there).
    """
    if lerobot_card_method is not None:
        card = lerobot_card_method(dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta)
    else:
        from lerobot.common.train_utils import generate_model_card

        card = generate_model_card(config, cfg=cfg, dataset_meta=dataset_meta)
    card.text += MODEL_CARD_SECTION
    return card
