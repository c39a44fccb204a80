"""Reproduce the paper's Figures 6 and 7 over many seeds and test its claims (see
jaxshield.studies.paper).

    python experiments/reproduce_paper.py            # 32 seeds -> results/paper/
    python experiments/reproduce_paper.py --quick    # 3 seeds, short -> results/quick/paper/
    python experiments/reproduce_paper.py --seeds N --steps N --out DIR

Only the default run writes the committed record results/paper/: a quick run, or one
with other --seeds/--steps, goes to results/quick/paper/ unless --out names a folder
(and even then never to results/paper/). The README's block of results is rewritten
from results/paper/ by experiments/update_readme.py (bash run.sh readme), never by this
script.
"""

from __future__ import annotations

import sys

from jaxshield.args import UsageError
from jaxshield.interrupts import loading, run_program

with loading():
    from jaxshield.studies import STUDIES, command, main, paper


def with_out(argv: list[str]) -> list[str]:
    """``argv``, with ``--out results/quick/paper`` added when it would write the committed
    record with settings other than the defaults (a mistake is left for ``main``).

    >>> with_out(["--quick"])
    ['--quick', '--out', 'results/quick/paper']
    >>> with_out([]), with_out(["--quick", "--out", "/tmp/x"])
    ([], ['--quick', '--out', '/tmp/x'])
    """
    if "-h" in argv or "--help" in argv:
        return argv
    study = STUDIES["paper"]
    try:
        args = command.parser(study).parse_args(argv)
    except UsageError:
        return argv
    out = paper.output_folder(args.out, command.settings(study, args))
    return argv if out == args.out else [*argv, "--out", out]


if __name__ == "__main__":
    run_program(main, "paper", with_out(sys.argv[1:]), prog="reproduce_paper")
