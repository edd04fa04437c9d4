"""The plugin's tests (a package so that `benchmarks/` can import `tests.synthetic_dataset`, the data the speed
benchmarks train on; draccus installs a `tests` package of its own that would otherwise be found first)."""
