"""What every test process shares (offline, headless rendering, two CPU threads) and the tiers of the tests.

A test is in exactly one tier; each has its own time limit per test, so a hang fails its test, not the run:
- unit (60 s): in-process checks of seconds each, `make test-unit`;
- integration (300 s): runs LeRobot's or the plugin's command-line tools as subprocesses, a whole training
  or evaluation, or a simulated robot (`INTEGRATION` below, by module), `make test-integration`;
- slow (900 s): marked `@pytest.mark.slow` where they are, left out of `make test`, `make test-slow`.
A test's own `@pytest.mark.timeout` wins over its tier's limit.
"""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(2)

TIER_TIMEOUT_S = {"unit": 60, "integration": 300, "slow": 900}

# Modules (or single tests, `path::name`) of the integration tier, relative to the repository root.
INTEGRATION = (
    "tests/plugin/test_train_eval_cli.py",
    "tests/reliability/test_resume.py",
    "tests/reliability/test_data_parallel.py",
    "tests/depth/test_recorded_depth.py",
    "tests/export/test_onnx_export.py",
    "tests/deploy/test_policy_server.py",
    "tests/deploy/test_rollout.py",
    "tests/deploy/test_rollout_depth.py",
    "tests/deploy/test_server_attacks.py",
    "tests/deploy/test_set_calibration.py",
    "tests/deploy/test_sim_robot.py",
    "tests/envs/test_lean_install.py",
    # Whole recordings, conversions and rollouts of the simulated envs.
    "tests/envs/test_record.py",
    "tests/envs/test_record_depth.py",
    "tests/envs/test_metaworld_env.py",
    "tests/envs/test_minari_conversion.py",
    "tests/envs/test_depth_observation.py",
    "tests/envs/test_view_cloud.py",
    "tests/deploy/test_rtc.py::test_chunk_boundaries_are_smoother_with_rtc_on_the_sim_robot",
    # A fresh interpreter.
    "tests/plugin/test_factory.py::test_factory_resolves_kanweflow_after_plugin_discovery_in_fresh_interpreter",
    "tests/plugin/test_lerobot_main_paths.py::test_the_hub_card_of_lerobot_mains_publish_carries_the_install_section",
    # The benchmarks' commands run end to end.
    "benchmarks/tests/test_speed.py::test_quick_run_reports_every_figure_and_the_backends_agree",
    "benchmarks/tests/test_object_points.py",
    "benchmarks/tests/test_expert_gap.py",
    "benchmarks/tests/test_training_step.py",
    "benchmarks/tests/test_deploy_latency.py::test_a_run_times_each_path_where_its_row_says",
    "benchmarks/tests/test_data_path.py::test_the_layout_comparison_reports_both_layouts_and_their_ratios",
    "benchmarks/tests/test_cli.py::test_efficiency_only_run_and_its_cache",
)


def pytest_configure(config):
    missing = [entry for entry in INTEGRATION if not (config.rootpath / entry.split("::")[0]).is_file()]
    if missing:
        raise pytest.UsageError(f"conftest.py INTEGRATION: no such test module {missing}")


def tier(item: pytest.Item, root) -> str:
    if item.get_closest_marker("slow") is not None:
        return "slow"
    path = item.path.relative_to(root).as_posix()
    name = f"{path}::{getattr(item, 'originalname', item.name)}"
    return "integration" if path in INTEGRATION or name in INTEGRATION else "unit"


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Mark each test with its tier and the tier's time limit, before `-m` selects among them."""
    for item in items:
        name = tier(item, config.rootpath)
        if name != "slow":
            item.add_marker(getattr(pytest.mark, name))
        if item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(TIER_TIMEOUT_S[name]))
