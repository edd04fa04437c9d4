"""The reproduction benchmark and the speed measurements: research tooling that needs this repository.

Not part of the installed `lerobot_kanweflow` package (which never imports it); run from the repository root:

    python -m benchmarks --scale=smoke --output_dir=outputs/benchmark_smoke   # the paper's tables (cli.py)
    python -m benchmarks.speed --quick                                         # acting, training and data speed
    python -m benchmarks.speed.deploy_latency                                        # per-tick latency of the deploy paths
    python -m benchmarks.speed.depth_speed                                           # depth -> point cloud per frame
"""
