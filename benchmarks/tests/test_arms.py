"""Arms: every arm is a valid LeRobot config, and its command-line flags say what the config says."""

import json

import pytest

import lerobot_kanweflow  # noqa: F401  (registers the `kanweflow` policy type with LeRobot)
from benchmarks.arms import (
    ARMS,
    arm_overrides,
    policy_flags,
    resolve_arms,
)
from benchmarks.paper.efficiency import ACTION_FEATURE, METAWORLD_FEATURES
from benchmarks.paper.scales import get_scale
from benchmarks.widths import CPU_WIDTHS

SHAPES = {key: tuple(ft.shape) for key, ft in METAWORLD_FEATURES.items()}


@pytest.mark.parametrize("name", sorted(ARMS))
def test_every_arm_builds_a_valid_config(name):
    from lerobot.policies.factory import make_policy_config

    arm = ARMS[name]
    config = make_policy_config(
        arm.policy_type,
        input_features={k: METAWORLD_FEATURES[k] for k in arm.inputs},
        output_features=dict(ACTION_FEATURE),
        **arm_overrides(arm, CPU_WIDTHS),
    )
    for key, value in arm.overrides.items():
        assert getattr(config, key) == value
    # Every arm acts on the same chunks: two observation steps, three executed actions.
    assert (config.n_obs_steps, config.n_action_steps) == (2, 3)


def test_flags_name_the_type_the_overrides_and_the_inputs():
    flags = policy_flags(ARMS["flowpolicy"], arm_overrides(ARMS["flowpolicy"], CPU_WIDTHS), SHAPES)
    assert flags[0] == "--policy.type=kanweflow"
    assert "--policy.backbone=unet" in flags
    assert "--policy.acr_weight=0.0" in flags
    # FlowPolicy's own objective: its time rule and the online network as its consistency target.
    assert "--policy.time_sampling=flowpolicy" in flags
    assert "--policy.consistency_target=online" in flags
    assert "--policy.unet_down_dims=[128,256,512]" in flags
    inputs = json.loads(next(f for f in flags if f.startswith("--policy.input_features=")).split("=", 1)[1])
    # The image of a shared dataset is not fed to a point-cloud arm.
    assert inputs == {
        "observation.state": {"type": "STATE", "shape": [9]},
        "observation.pointcloud": {"type": "STATE", "shape": [1024, 3]},
    }

    diffusion = policy_flags(ARMS["diffusion"], arm_overrides(ARMS["diffusion"], {}), SHAPES)
    assert "--policy.pretrained_backbone_weights=null" in diffusion
    assert "--policy.resize_shape=[84,84]" in diffusion


def test_the_arm_override_wins_over_the_scale_width():
    overrides = arm_overrides(ARMS["kanweflow"], {"rwkv_kan": {"down_dims": (8, 16, 32)}})
    assert overrides == {"down_dims": (8, 16, 32)}
    assert arm_overrides(ARMS["flowpolicy"], CPU_WIDTHS)["backbone"] == "unet"


def test_bad_arm_names_and_missing_features_are_explained():
    with pytest.raises(ValueError, match=r"--arms: unknown arm\(s\) \['nope'\]"):
        resolve_arms(["kanweflow", "nope"])
    with pytest.raises(ValueError, match="needs dataset features \\['observation.image'\\]"):
        policy_flags(
            ARMS["diffusion"],
            {},
            {"observation.state": (9,), "observation.pointcloud": (1024, 3)},
        )


def test_scales():
    smoke = get_scale("smoke")
    assert smoke.tasks == ("reach-v3",) and smoke.seeds == (0,) and len(smoke.arms) == 2
    paper = get_scale("paper")
    assert paper.seeds == (0, 42, 100) and paper.epochs == 3000 and paper.batch_size == 128
    # 3000 epochs of a 1000-frame dataset at batch 128: 8 batches per epoch.
    assert paper.steps_for(1000) == (24000, 1600)
    # The curves' FlowPolicy arm trains for its own number of steps; every other arm for the scale's.
    curves = get_scale("curves")
    assert curves.steps_for(500, "flowpolicy") == (10_000, 2_000)
    assert curves.steps_for(500, "kanweflow") == curves.steps_for(500) == (20_000, 2_000)
    assert len(paper.tasks) == 50
    assert smoke.with_overrides(seeds=[1, 2]).seeds == (1, 2)
    assert curves.num_points is None and curves.with_overrides(num_points=4096).num_points == 4096
    with pytest.raises(ValueError, match="--num_points"):
        curves.with_overrides(num_points=0)
    with pytest.raises(ValueError, match="--scale"):
        get_scale("huge")


def test_the_medium_scale_is_lerobots_medium_tier_and_no_scale_but_paper_trains_on_a_reserved_task():
    from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS

    from benchmarks.paper.scales import SCALES

    medium = get_scale("medium")
    assert set(medium.tasks) == set(DIFFICULTY_TO_TASKS["medium"]) and len(medium.tasks) == 11
    assert medium.steps_for(500, "kanweflow") == (12_000, 2_000)
    assert medium.steps_for(500, "flowpolicy") == (6_000, 2_000)
    # door-open-v3 and the hard and very hard tiers are kept for independent checks of the results.
    reserved = {"door-open-v3", *DIFFICULTY_TO_TASKS["hard"], *DIFFICULTY_TO_TASKS["very_hard"]}
    for name in SCALES:
        if name != "paper":
            assert not reserved & set(get_scale(name).tasks), name


def test_objective_scale_trains_every_arm_with_the_demos_budget():
    scale = get_scale("objective")
    assert scale.tasks == ("button-press-v3", "sweep-into-v3") and scale.seeds == (0,)
    assert (scale.num_demos, scale.batch_size, scale.steps, scale.save_every) == (10, 32, 1000, 500)
    assert (scale.eval_episodes, scale.episode_length, scale.num_points, scale.num_workers) == (
        20,
        200,
        512,
        2,
    )
    # Both rules, with and without ACR, FlowPolicy's whole objective on both networks, and the
    # online target with ACR.
    objectives = {
        (
            o.get("time_sampling", "paper"),
            o.get("consistency_target", "ema"),
            o.get("acr_weight", 1.0) > 0,
            o.get("backbone", "rwkv_kan"),
        )
        for o in (ARMS[name].overrides for name in scale.arms)
    }
    assert objectives == {
        ("paper", "ema", True, "rwkv_kan"),
        ("paper", "ema", False, "rwkv_kan"),
        ("flowpolicy", "ema", True, "rwkv_kan"),
        ("flowpolicy", "ema", False, "rwkv_kan"),
        ("flowpolicy", "online", False, "rwkv_kan"),
        ("flowpolicy", "online", False, "unet"),
        ("paper", "online", True, "rwkv_kan"),
    }


def test_the_online_weights_variant_is_kanweflow_acting_without_its_ema(tmp_path):
    from lerobot.configs.parser import get_cli_overrides
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy_config

    from benchmarks.arms import training_arm
    from benchmarks.paper.scales import OBJECTIVE_ARMS, PAPER_ARMS

    variant, base = ARMS["kanweflow_online_weights"], ARMS["kanweflow"]
    assert training_arm(variant) is base and training_arm(base) is base
    assert (variant.policy_type, variant.overrides, variant.inputs) == (
        base.policy_type,
        base.overrides,
        base.inputs,
    )
    assert "kanweflow_online_weights" in OBJECTIVE_ARMS and "kanweflow_online_weights" not in PAPER_ARMS
    # The flags override the saved config as lerobot-eval applies them (`--policy.path` plus `--policy.*`).
    saved = make_policy_config(
        "kanweflow", input_features=dict(METAWORLD_FEATURES), output_features=dict(ACTION_FEATURE)
    )
    assert saved.acting_ema.enable
    saved._save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(
        tmp_path, cli_overrides=get_cli_overrides("policy", variant.eval_flags)
    )
    assert loaded.acting_ema.enable is False
    assert loaded.acting_ema.power == saved.acting_ema.power


def test_the_paper_widths_arm_ignores_the_scales_widths():
    from lerobot.policies.factory import make_policy_config

    from benchmarks.paper.scales import PAPER_ARMS
    from benchmarks.widths import DEMO_WIDTHS

    def config(name):
        return make_policy_config(
            "kanweflow",
            input_features=dict(METAWORLD_FEATURES),
            output_features=dict(ACTION_FEATURE),
            **arm_overrides(ARMS[name], DEMO_WIDTHS),
        )

    defaults = make_policy_config(
        "kanweflow", input_features=dict(METAWORLD_FEATURES), output_features=dict(ACTION_FEATURE)
    )
    paper, demo = config("kanweflow_paper_widths"), config("kanweflow")
    for key, value in DEMO_WIDTHS["rwkv_kan"].items():
        assert getattr(demo, key) == value
        assert getattr(paper, key) == getattr(defaults, key) != value
    # At the paper scale (no width overrides) it would train the kanweflow arm again.
    assert "kanweflow_paper_widths" not in PAPER_ARMS
    curves = get_scale("curves")
    assert curves.steps_for(520, "kanweflow_paper_widths") == (8_000, 2_000)
