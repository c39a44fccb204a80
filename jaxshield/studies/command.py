"""The one command line of every study: ``--seeds``, ``--steps``, ``--out``, ``--quick``.

``python experiments/<study>.py`` runs the study's default settings into
``results/<study>/``; ``--quick`` starts from its quick settings instead, and
``--seeds N`` / ``--steps N`` replace the number of seeds and the decisions per seed of
either. A mistake (a value that is not a positive integer, settings that no
configuration accepts, a folder that cannot be written) ends in one line on stderr
and exit status 2, before anything runs. ``--cpu-devices N`` splits the CPU into ``N``
devices (default: one per core, when JAX has not started yet) and the study runs ``N``
of its cases at once, each on one device (:func:`jaxshield.studies.cases.run_each`).

>>> from jaxshield.studies import STUDIES
>>> paper = STUDIES["paper"]
>>> settings(paper, parser(paper).parse_args(["--quick", "--seeds", "2"]))
Settings(seeds=2, steps=1500, shallow_depth=2, deep_depth=10, memory=32, thresh=2)
>>> main(paper, ["--seeds", "0"])  # "paper: error: argument --seeds: …" on stderr
2
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import TYPE_CHECKING

from jaxshield.args import (
    Parser,
    UsageError,
    cpu_cores,
    positive_int,
    split_cpu,
    writable_folder,
)

if TYPE_CHECKING:
    from jaxshield.studies import Study


def parser(study: Study, prog: str | None = None) -> Parser:
    """The parser of ``study``'s command line (errors raise ``UsageError``)."""
    d, q = study.default, study.quick
    p = Parser(prog=prog or study.name, description=study.description)
    p.add_argument("--seeds", type=positive_int, default=None,
                   help=f"number of seeds (default {d.seeds})")
    p.add_argument("--steps", type=positive_int, default=None,
                   help=f"decisions per seed (default {d.steps})")
    p.add_argument("--out", default=f"results/{study.name}", help="output folder")
    p.add_argument("--quick", action="store_true",
                   help=f"tiny run: {q.seeds} seeds × {q.steps} decisions")
    p.add_argument("--cpu-devices", type=positive_int, metavar="N", default=None,
                   help="split the CPU into N devices and run N cases at once, each on a "
                        "device with all its seeds (the same results; default: one device "
                        f"per core, {cpu_cores()} here)")
    return p


def settings(study: Study, args: argparse.Namespace) -> object:
    """The default (or quick) settings with the seeds and steps asked for."""
    s = study.quick if args.quick else study.default
    return dataclasses.replace(s, seeds=args.seeds or s.seeds, steps=args.steps or s.steps)


def main(study: Study, argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run ``study`` as its command line says; print its summary. Exit status 0, or 2."""
    prog = prog or study.name
    try:
        args = parser(study, prog).parse_args(argv)
        s = settings(study, args)
        try:
            study.cases(s)  # every configuration, built (and checked) before any run
        except ValueError as e:
            raise UsageError(f"{prog}: error: {e}") from None
        # One device per core unless asked, if JAX has not started yet.
        split_cpu(args.cpu_devices or cpu_cores(), prog, required=args.cpu_devices is not None)
        writable_folder(args.out, prog)
    except UsageError as e:  # one line, exit status 2
        sys.stderr.write(f"{e}\n")
        return 2
    start = time.perf_counter()
    result = study.run(args.out, s)
    print(result["text"])
    print(f"wrote {result.get('out', args.out)}/ in {time.perf_counter() - start:.0f} s")
    return 0
