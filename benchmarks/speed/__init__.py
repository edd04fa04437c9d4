"""Speed measurements: acting, training and the data path (`python -m benchmarks.speed`, `overview.py`), and one
module per narrower question (a deploy tick, an env step, depth to cloud, a training step)."""
