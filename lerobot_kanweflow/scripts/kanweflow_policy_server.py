"""`kanweflow-policy-server`: LeRobot's async policy server for KAN-We-Flow, one session per client.

    kanweflow-policy-server --host=127.0.0.1 --port=8080 --fps=30 --inference_latency=0.033 \
        --obs_queue_timeout=1

Same flags as `python -m lerobot.async_inference.policy_server`, plus `--checkpoint_root`,
`--auth_token_file`, `--tls_cert`/`--tls_key`, `--limits.*` and `--decode.*`; what the server does
differently from LeRobot's: `serving/policy_server.py`.
"""

# No `from __future__ import annotations`: draccus.wrap reads the real config class from `serve`'s annotation.
import draccus

from lerobot.utils.import_utils import register_third_party_plugins

from lerobot_kanweflow.serving.policy_server import KANWeFlowPolicyServerConfig, start_server


@draccus.wrap()
def serve(cfg: KANWeFlowPolicyServerConfig) -> None:
    server, _, _ = start_server(cfg)
    server.wait_for_termination()


def main() -> None:
    # LeRobot's discovery, as its own commands run it, so that other plugins' steps and types are known too.
    register_third_party_plugins()
    serve()


if __name__ == "__main__":
    main()
