"""`python -m benchmarks`: the reproduction benchmark's command line (`cli.py`)."""

from .paper.cli import main

main()
