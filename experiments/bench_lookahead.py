"""Benchmark: the look-ahead decision against the raw cost of its model steps.

    python experiments/bench_lookahead.py [--depths 4 6 8 10 12 14] [--repeats 30]
                                          [--out results/bench_lookahead.json]

The implementation is jaxshield.bench.lookahead (shared with ``jaxshield bench``).
"""

import sys

from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.bench.lookahead import main

if __name__ == "__main__":
    run_program(main, sys.argv[1:])
