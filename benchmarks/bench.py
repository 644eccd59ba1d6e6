"""Benchmark qbins against SB3 / sbx on this machine: ``python benchmarks/bench.py`` == ``qbins bench``."""

import sys

from qbins.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
