"""Width presets: their flags parse, as lerobot-train parses them, to the preset's config; the small network's size."""

import draccus
import pytest

from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_kanweflow import KANWeFlowConfig, KANWeFlowPolicy
from lerobot_kanweflow.width_presets import WIDTH_PRESETS, policy_flags

PRESETS = [(name, backbone) for name, by_backbone in WIDTH_PRESETS.items() for backbone in by_backbone]


@pytest.mark.parametrize("name,backbone", PRESETS)
def test_the_flags_parse_to_the_presets_widths(name, backbone):
    args = [flag.replace("--policy.", "--", 1) for flag in policy_flags(name, backbone)]
    parsed = draccus.parse(KANWeFlowConfig, args=[*args, f"--backbone={backbone}", "--device=cpu"])
    built = KANWeFlowConfig(**WIDTH_PRESETS[name][backbone], backbone=backbone, device="cpu")
    assert parsed == built
    defaults = KANWeFlowConfig(backbone=backbone, device="cpu")
    assert all(getattr(defaults, key) != value for key, value in WIDTH_PRESETS[name][backbone].items())


def test_the_small_network_is_6_2m_parameters_on_metaworld_clouds():
    config = KANWeFlowConfig(**WIDTH_PRESETS["small"]["rwkv_kan"], device="cpu")
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (9,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (1024, 3)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    # The trainable ones: the weight averages (the consistency target, the acting EMA) are frozen copies.
    parameters = sum(p.numel() for p in KANWeFlowPolicy(config).parameters() if p.requires_grad)
    assert round(parameters / 1e6, 1) == 6.2


def test_an_unknown_preset_or_backbone_is_refused_by_name():
    with pytest.raises(ValueError, match="preset: expected one of"):
        policy_flags("huge")
    with pytest.raises(ValueError, match="backbone: expected one of"):
        policy_flags("small", "transformer")
