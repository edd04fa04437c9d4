"""KAN-We-Flow: a one-step flow-matching visuomotor policy (RWKV-KAN UNet + ACR) for LeRobot.

Importing the package registers the `kanweflow` policy type, the `metaworld_pointcloud` /
`adroit_pointcloud` env types and the `kanweflow_sim_metaworld` robot type with LeRobot. LeRobot's
tools import it by themselves through the `lerobot_policy_kanweflow` distribution (plugin
discovery), so no extra flags are needed.

It needs LeRobot's base install only: the policy builds, loads and acts without the simulators,
and the env and robot types register without them too (their configs import no simulator); creating
an env or the robot without the `sim` extra raises an ImportError that says `pip install "lerobot_policy_kanweflow[sim]"`.
"""

from . import (
    envs,  # noqa: E402,F401  (registers the point-cloud env types; imports no simulator)
    robots,  # noqa: E402,F401  (registers the kanweflow_sim_metaworld robot type; imports no simulator)
)
from .configuration_kanweflow import KANWeFlowConfig
from .modeling_kanweflow import KANWeFlowPolicy
from .processor_kanweflow import make_kanweflow_pre_post_processors

__all__ = ["KANWeFlowConfig", "KANWeFlowPolicy", "make_kanweflow_pre_post_processors"]
