"""Reproduce the paper's Figures 6 and 7 over many seeds (see jaxshield.paper).

    python experiments/reproduce_paper.py            # 32 seeds -> results/paper/
    python experiments/reproduce_paper.py --quick    # 3 seeds, short runs
"""

import sys

from jaxshield.paper import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
