"""Look-ahead depth n in {0, 1, 2, 4, 6, 8, 10, 12} with the backtrack shield (cost per
decision against 2^(n+1)), then a memory x thresh grid at depth 2.

See ``jaxshield.studies.sweep_depth``.

    python experiments/sweep_depth.py            # default run -> results/sweep_depth/
    python experiments/sweep_depth.py --quick    # a tiny run (a smoke test)
    python experiments/sweep_depth.py --seeds N --steps N --out DIR
"""

import sys

from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.studies import main

if __name__ == "__main__":
    run_program(main, "sweep_depth", sys.argv[1:])
