"""``python -m lerobot_gstvla.bench``: the benchmark driver (``gstvla-bench``)."""

from lerobot_gstvla.bench.cli import main

main()
