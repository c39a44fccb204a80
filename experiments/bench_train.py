"""Benchmark: shielded against unshielded training, per decision, and one learning step.

    python experiments/bench_train.py [--seeds 1 8 32] [--steps 1000] [--depths 4 8 12]
                                      [--presets paper tuned] [--repeats 3]
                                      [--out results/bench_train.json]

The implementation is jaxshield.bench.training (shared with ``jaxshield bench``).
"""

import sys

from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.bench.training import main

if __name__ == "__main__":
    run_program(main, sys.argv[1:])
