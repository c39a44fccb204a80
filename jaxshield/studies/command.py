"""The one command line of every study: ``--seeds``, ``--steps``, ``--out``, ``--quick``.

``python experiments/<study>.py`` runs the study's default settings into
``results/<study>/``; ``--quick`` starts from its quick settings instead, and
``--seeds N`` / ``--steps N`` replace the number of seeds and the decisions per seed of
either. A mistake (a value that is not a positive integer, settings that no
configuration accepts, a case whose trees do not fit in memory, a folder that cannot be
written, that holds files no study wrote, another study's results or record, or this
study's results of other settings without ``--force``) ends in one line on stderr and
exit status 2, before anything runs; a non-default run asked to
write the committed record writes ``results/quick/<study>/``
(:func:`jaxshield.studies.cases.output_folder`). A failure
or an interrupt during the run ends in one line too (exit status 1 or 130): the output
folder is as it was, the files written so far kept beside it
(:func:`jaxshield.studies.cases.writes_folder`). ``--cpu-devices N`` splits the CPU into ``N``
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
import os
import sys
import time
import traceback
from typing import TYPE_CHECKING

from jaxshield.args import (
    Parser,
    UsageError,
    cpu_cores,
    cpu_device_count,
    in_command_words,
    path,
    positive_int,
    seed_count,
    split_cpu,
    writable_folder,
)
from jaxshield.files import Busy
from jaxshield.interrupts import INTERRUPTED
from jaxshield.runner import check_memory
from jaxshield.studies.cases import (
    FORCE,
    FORCE_OPTION,
    UNFINISHED_MARK,
    check_output_folder,
    output_folder,
    unfinished_folder,
)

if TYPE_CHECKING:
    from jaxshield.studies import Study


def parser(study: Study, prog: str | None = None) -> Parser:
    """The parser of ``study``'s command line (errors raise ``UsageError``)."""
    d, q = study.default, study.quick
    p = Parser(prog=prog or study.name, description=study.description)
    p.add_argument("--seeds", type=seed_count, default=None,
                   help=f"number of seeds (default {d.seeds})")
    p.add_argument("--steps", type=positive_int, default=None,
                   help=f"decisions per seed (default {d.steps})")
    p.add_argument("--out", type=path, default=f"results/{study.name}", help="output folder")
    p.add_argument("--quick", action="store_true",
                   help=f"tiny run: {q.seeds} seeds × {q.steps} decisions")
    p.add_argument("--force", action="store_true",
                   help="replace the results of this study's run with other settings in "
                        "--out (default: stop with an error naming the difference)")
    p.add_argument("--cpu-devices", type=cpu_device_count, metavar="N", default=None,
                   help="split the CPU into N devices (N <= 1024) and run N cases at once, "
                        "each on a device with all its seeds (the same results; default: "
                        f"one device per core, {cpu_cores()} here)")
    return p


def settings(study: Study, args: argparse.Namespace) -> object:
    """The default (or quick) settings with the seeds and steps asked for."""
    s = study.quick if args.quick else study.default
    return dataclasses.replace(s, seeds=args.seeds or s.seeds, steps=args.steps or s.steps)


# The fields a study's errors name that its command line sets: every case builds
# ``total_steps`` from --steps (their depths and other fields are the study's own).
STUDY_OPTIONS = {"total_steps": "--steps", "out": "--out"}


def main(study: Study, argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run ``study`` as its command line says; print its summary. Exit status 0; 2 for a
    usage error (one line, before any run); 1 for an error during the runs and
    :data:`~jaxshield.interrupts.INTERRUPTED` for Ctrl-C (one line: the output folder is as
    it was, what was done beside it). A fault of the program itself (any other
    exception: a bug) prints its traceback, then that line."""
    prog = prog or study.name
    try:
        args = parser(study, prog).parse_args(argv)
        s = settings(study, args)
        out = output_folder(study.name, args.out, s, study.default)
        try:
            check_cases(study.cases(s), s.seeds)  # built and checked before any run
            check_output_folder(out, study.name, s, args.force)
        except ValueError as e:  # a case's configuration (--steps is the user's), --out
            said = in_command_words(str(e), STUDY_OPTIONS, spreads=False).replace(
                FORCE, FORCE_OPTION)  # (spreads: a case per device)
            raise UsageError(f"{prog}: error: {said}") from None
        # One device per core unless asked, if JAX has not started yet.
        split_cpu(args.cpu_devices or cpu_cores(), prog, required=args.cpu_devices is not None)
        # Where it works until its files are all written (beside --out), and --out if
        # it is there: --out itself is made only when the files move into it.
        writable_folder(os.path.dirname(unfinished_folder(out)) or os.curdir, prog)
        if os.path.isdir(out):
            writable_folder(out, prog)
    except UsageError as e:  # one line, exit status 2
        sys.stderr.write(f"{e}\n")
        return 2
    start = time.perf_counter()
    try:
        result = study.run(out, s, force=args.force)
    except Busy as e:  # another run writes --out: nothing ran
        sys.stderr.write(f"{prog}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted; {kept(out)}\n")
        return INTERRUPTED
    except (OSError, ValueError) as e:  # one line; the files written so far stay
        sys.stderr.write(f"{prog}: error: {e}; {kept(out)}\n")
        return 1
    except Exception as e:  # a fault of the program: its traceback, then where the work is
        traceback.print_exc()
        sys.stderr.write(f"{prog}: error: {type(e).__name__}: {e}; {kept(out)}\n")
        return 1
    print(result["text"])
    print(f"wrote {result.get('out', out)}/ in {time.perf_counter() - start:.0f} s")
    return 0


def kept(out: str) -> str:
    """What a study that stopped left, in words: ``out`` as it was, and the files of
    its cases where it worked (:func:`unfinished_folder`), if it wrote any there."""
    work = unfinished_folder(out)
    try:
        written = set(os.listdir(work)) - {UNFINISHED_MARK, "config.json"}
    except OSError:
        written = set()
    return (f"what was done is in {work}/, " if written else "") + f"{out}/ is as it was"


def check_cases(cases: object, seeds: int) -> None:
    """Refuse, before anything runs, a case whose look-ahead trees or runners do not fit
    in memory with every seed on one device, as a study runs each of its cases when it
    runs several at once (a study of one case, or on one device, lays the seeds over
    the devices: this check is then on the safe side), without starting JAX's backend
    (:func:`jaxshield.runner.check_memory`, a ``ValueError``)."""
    configs = cases.values() if isinstance(cases, dict) else [cfg for _, cfg in cases]
    for cfg in configs:
        check_memory(cfg, seeds)
