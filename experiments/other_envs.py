"""Acrobot-v1 and MountainCar-v0 through the same code path as CartPole: the shield's
guarantee (no violation with reset/backtrack) and its cost per decision.

See ``jaxshield.studies.other_envs``.

    python experiments/other_envs.py            # default run -> results/other_envs/
    python experiments/other_envs.py --quick    # a tiny run (a smoke test)
    python experiments/other_envs.py --seeds N --steps N --out DIR
"""

import sys

from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.studies import main

if __name__ == "__main__":
    run_program(main, "other_envs", sys.argv[1:])
