"""`python -m benchmarks.speed`: acting, training and data speed (`overview.py`)."""

from .overview import main

main()
