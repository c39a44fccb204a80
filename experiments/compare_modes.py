"""Shield modes none, mask, reset and backtrack on the same seeds and random regions:
violations, resets, backtracks, environment steps lost, episodes to solve, cost.

See ``jaxshield.studies.compare_modes``.

    python experiments/compare_modes.py            # default run -> results/compare_modes/
    python experiments/compare_modes.py --quick    # a tiny run (a smoke test)
    python experiments/compare_modes.py --seeds N --steps N --out DIR
"""

import sys

from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.studies import main

if __name__ == "__main__":
    run_program(main, "compare_modes", sys.argv[1:])
