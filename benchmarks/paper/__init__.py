"""The paper's reproduction: `python -m benchmarks --scale=...` trains and evaluates each arm with LeRobot's tools
and writes the paper's tables beside ours (`cli.py`); `curves.py` keeps the published learning curves."""
