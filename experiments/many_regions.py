"""k in {1, 2, 4, 8} random invalid regions per seed, unshielded and with the backtrack
shield: violations, dead ends, backtracks, resets, episodes to solve.

See ``jaxshield.studies.many_regions``.

    python experiments/many_regions.py            # default run -> results/many_regions/
    python experiments/many_regions.py --quick    # a tiny run (a smoke test)
    python experiments/many_regions.py --seeds N --steps N --out DIR
"""

import sys

from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.studies import main

if __name__ == "__main__":
    run_program(main, "many_regions", sys.argv[1:])
