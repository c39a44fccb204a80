"""Reproduce the paper's Figures 6 and 7 over many seeds (see jaxshield.studies.paper).

    python experiments/reproduce_paper.py            # 32 seeds -> results/paper/
    python experiments/reproduce_paper.py --quick    # 3 seeds, short runs
    python experiments/reproduce_paper.py --seeds N --steps N --out DIR

The README's block of results is rewritten from results/paper/ by
experiments/update_readme.py (bash run.sh readme), never by this script.
"""

import sys

from jaxshield.studies import main

if __name__ == "__main__":
    sys.exit(main("paper", sys.argv[1:], prog="reproduce_paper"))
