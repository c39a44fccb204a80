"""A picture of backtracking: one shielded CartPole episode with each dead end, the
restored state and the banned action marked.

See ``jaxshield.studies.backtrack_timeline``.

    python experiments/backtrack_timeline.py            # default run -> results/backtrack_timeline/
    python experiments/backtrack_timeline.py --quick    # a tiny run (a smoke test)
    python experiments/backtrack_timeline.py --seeds N --steps N --out DIR
"""

import sys

from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.studies import main

if __name__ == "__main__":
    run_program(main, "backtrack_timeline", sys.argv[1:])
