"""`python -m benchmarks`: the reproduction benchmark's command line (`cli.py`)."""

from .cli import main

main()
