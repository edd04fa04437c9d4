"""The plugin's command-line tools, one module per command (as LeRobot's `lerobot/scripts/`).

    kanweflow-record            kanweflow_record.py           record point-cloud demonstrations
    kanweflow-view-cloud        kanweflow_view_cloud.py       a cloud (env reset or dataset frame) as a PNG
    kanweflow-preview-depth     kanweflow_preview_depth.py    a recorded frame's cloud, to check a calibration
    kanweflow-depth-to-clouds   kanweflow_depth_to_clouds.py  an RGB-D dataset's clouds precomputed once
    kanweflow-flatten-clouds    kanweflow_flatten_clouds.py   a dataset with (N, D) clouds stored flat
    kanweflow-set-calibration   kanweflow_set_calibration.py  attach or replace a checkpoint's calibration
    kanweflow-export            kanweflow_export.py           a checkpoint's act path as ONNX
    kanweflow-policy-server     kanweflow_policy_server.py    LeRobot's async policy server for KAN-We-Flow

Each is also `python -m lerobot_kanweflow.scripts.<module>`. The tools that read a trained checkpoint
(`--policy.path`) share `PolicyPathConfig`. These modules are the top of the plugin: the library
(`depth/`, `envs/`, `serving/`, `export/`, the policy) never imports them.
"""
