"""The reproduction benchmark and the speed measurements: research tooling that needs this repository.

Not part of the installed `lerobot_kanweflow` package (which never imports it); run from the repository root:

    python -m benchmarks --scale=smoke --output_dir=outputs/benchmark_smoke   # the paper's tables (paper/)
    python -m benchmarks.speed --quick                                         # acting, training, data (speed/)
    python -m benchmarks.speed.deploy_latency                                  # per-tick latency of deploy paths
    python -m benchmarks.diagnostics.object_points                             # cloud points on a task's object

- paper/: the reproduction (scales, arms' runs, ledger, report, learning curves, the paper's figures);
- speed/: one module per measurement, `python -m benchmarks.speed.<module>`;
- diagnostics/: one-question checks of a trained policy or an env;
- beside them what they share: the compared policies (`arms`), their widths (`widths`), a saved policy
  loaded as lerobot-eval loads it (`saved_policy`), flag parsing (`flags`) and the machine/revision record
  of each figure (`figures`); their tests in tests/.
"""
