"""Rewrite the README's generated blocks from the results on disk.

    python experiments/update_readme.py            # or: bash run.sh readme
    python experiments/update_readme.py --readme README.md --paper results/paper \
                                        --bench results/bench.md

Each block lies between ``<!-- name:begin -->`` and ``<!-- name:end -->``:

- ``paper-summary``: the paper's figures (``fig6.png``, ``fig7.png`` of the ``--paper``
  folder, linked relative to the README) and its ``summary.md`` without the heading;
- ``bench``: the benchmark report ``--bench`` (``jaxshield bench`` writes it).

It writes what the files hold, so run it after the default runs (``bash run.sh
reproduce``, ``bash run.sh bench``). A block whose source file is missing is left as it
is; nothing outside the blocks changes. The reproduction and the benchmarks never
touch the README themselves.

Only the default reproduction goes into the README: if the ``--paper`` folder's
``config.json`` holds settings other than the reproduction's defaults (a ``--quick``
run, other ``--seeds`` or ``--steps``), or says the run did not finish, or its
``summary.md`` does not quote the run's time that ``config.json`` records (the summary
is then another run's), nothing is written and the exit status is 2,
with one line saying why; the same for a ``--bench`` report whose JSON twin beside it
says it is a ``--quick`` bench's. A folder without ``config.json``, or a report
without its twin, is checked by what it says itself (that is said): the summary's
heading must name the default seeds and decisions, and the report must open as
``jaxshield bench`` opens one and not be a quick bench's; a summary without its
heading is refused either way.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

from jaxshield.args import Parser, UsageError
from jaxshield.files import write_atomic
from jaxshield.interrupts import loading

with loading():
    from jaxshield.studies import paper as paper_study


def replace_block(doc: str, name: str, body: str) -> str | None:
    """``doc`` with ``body`` between its ``name`` markers; ``None`` if it has no such block."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    if begin not in doc or end not in doc:
        return None
    head, rest = doc.split(begin, 1)
    return f"{head}{begin}\n{body.strip()}\n{end}{rest.split(end, 1)[1]}"


def paper_block(summary: str, paper: str, readme: str) -> str:
    """The figures' links and the summary without its heading (:func:`check_heading`)."""
    rel = os.path.relpath(paper, os.path.dirname(os.path.abspath(readme)))
    body = summary.split("\n", 2)[2]  # drop the heading and the blank line after it
    return f"![Figure 6]({rel}/fig6.png)\n\n![Figure 7]({rel}/fig7.png)\n\n{body}"


def check_heading(path: str, summary: str) -> str:
    """The heading of the reproduction's summary (its first line, ``# …``, then a blank
    line), which the README leaves out.

    Raises:
      UsageError: the summary does not open so (one line).
    """
    lines = summary.split("\n", 2)
    if len(lines) < 3 or not lines[0].startswith("# ") or lines[1].strip():
        raise UsageError(f"update_readme: error: {path!r} does not open with a heading and a "
                         "blank line, as the reproduction's summary.md does; give that file")
    return lines[0]


def check_default_heading(heading: str, path: str) -> None:
    """A summary that cannot be checked against its ``config.json`` must at least name
    the default seeds and decisions in its heading.

    Raises:
      UsageError: it names others (one line).
    """
    default = paper_study.DEFAULT
    says = f"{default.seeds} seeds, {default.steps} decisions each"
    if says not in heading:
        raise UsageError(f"update_readme: error: {path!r} is not the default reproduction's "
                         f"summary (its heading {heading!r} does not say {says!r}): run "
                         "'bash run.sh reproduce' without --quick, --seeds or --steps first")


def read(path: str, what: str) -> str | None:
    """The text of ``what`` at ``path`` (None: no file there).

    Raises:
      UsageError: a folder, or a file that cannot be read as text (one line).
    """
    if not os.path.exists(path):
        return None
    if os.path.isdir(path):
        raise UsageError(f"update_readme: error: {what} {path!r} is a folder; give a file")
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"update_readme: error: cannot read {what} {path!r}: {e}") from None


def check_source(path: str, text: str, readme: str) -> None:
    """A block's source must be another file than the README and hold no block marker:
    either would write the README (or pieces of it) into itself.

    Raises:
      UsageError: naming the file (one line).
    """
    if os.path.samefile(path, readme) or "<!-- " in text and ":begin -->" in text:
        raise UsageError(f"update_readme: error: {path!r} is the README or holds its "
                         "block markers; give the results file the block is made from")


def check_default_run(folder: str, summary: str) -> str | None:
    """Why the reproduction in ``folder`` must not go into the README (``None``: it may).

    Raises:
      UsageError: ``config.json`` holds other settings than the defaults, says the run
        did not finish, or cannot be read, or ``summary`` (its ``summary.md``) does not
        quote the run's time that ``config.json`` records (one line).
    """
    path = os.path.join(folder, "config.json")
    if not os.path.exists(path):
        return f"no {path}: the summary checked by its heading only"
    try:
        with open(path) as f:
            record = json.load(f)
        settings = record["settings"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"update_readme: error: cannot read the settings of {path!r}: "
                         f"{e}") from None
    default = dataclasses.asdict(paper_study.DEFAULT)
    if not isinstance(settings, dict):
        raise UsageError(f"update_readme: error: {path!r} holds no settings")
    differ = [f"{k} missing (default {default[k]!r})" if k not in settings else
              f"{k}={settings[k]!r} (not a setting)" if k not in default else
              f"{k}={settings[k]!r} (default {default[k]!r})"
              for k in sorted(set(default) | set(settings)) if settings.get(k) != default.get(k)]
    if differ:
        raise UsageError(f"update_readme: error: {folder} is not the default reproduction "
                         f"({', '.join(differ)}): run 'bash run.sh reproduce' without "
                         f"--quick, --seeds or --steps first")
    if "wall_s" not in record:  # written once every case has run, just before the summary
        raise UsageError(f"update_readme: error: the reproduction in {folder} did not finish "
                         f"({path} has no wall_s), so its summary.md is another run's: run "
                         "'bash run.sh reproduce' to its end first")
    # The summary is written after that record and quotes its time: one written before
    # it (a run stopped between the two writes) is another run's.
    if not isinstance(record["wall_s"], int | float):
        raise UsageError(f"update_readme: error: {path!r} records wall_s="
                         f"{record['wall_s']!r}, not a number of seconds")
    took = f"all the cases took {record['wall_s']:.0f} s"
    if took not in summary:
        raise UsageError(f"update_readme: error: {folder}/summary.md does not say '{took}' "
                         f"as {path} does, so it is another run's: run 'bash run.sh "
                         "reproduce' to its end first")
    return None


# How ``jaxshield bench``'s Markdown report opens, and what a quick one says of itself.
BENCH_OPENS = "Benchmarks on "
QUICK_SAYS = "A quick bench (`--quick`)"


def check_full_bench(report: str) -> str | None:
    """Why the benchmark report ``report`` (Markdown) must not go into the README
    (``None``: it may), from its JSON twin beside it.

    Raises:
      UsageError: the twin says it is a ``--quick`` bench's, or cannot be read (one line).
    """
    twin = os.path.splitext(report)[0] + ".json"
    if not os.path.exists(twin):
        text = read(report, "the benchmark report") or ""
        if not text.startswith(BENCH_OPENS) or QUICK_SAYS in text:
            raise UsageError(f"update_readme: error: {report!r} is not a full report of "
                             f"jaxshield bench (it does not open with {BENCH_OPENS!r}, or "
                             "says it is a quick bench's): run 'bash run.sh bench' first")
        return f"no {twin}: the report checked by its own words only"
    try:
        with open(twin) as f:
            quick = json.load(f).get("quick")
    except (OSError, ValueError, AttributeError) as e:
        raise UsageError(f"update_readme: error: cannot read {twin!r}: {e}") from None
    if quick:
        raise UsageError(f"update_readme: error: {report} is a quick bench's report "
                         "(--quick): run 'bash run.sh bench' without --quick first")
    if quick is None:
        return f"{twin} does not say whether it is a quick bench's: taken as the full bench's"
    return None


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="update_readme", description="Rewrite the README's generated blocks.")
    p.add_argument("--readme", default="README.md", help="the README to rewrite")
    p.add_argument("--paper", default="results/paper", help="the reproduction's folder")
    p.add_argument("--bench", default="results/bench.md", help="the benchmark report")
    try:
        args = p.parse_args(argv)
        doc = read(args.readme, "the README")
        if doc is None:
            raise UsageError(f"update_readme: error: no README at {args.readme!r}")
        if args.paper and not os.path.isdir(args.paper) and os.path.exists(args.paper):
            raise UsageError(f"update_readme: error: --paper {args.paper!r} is a file; give "
                             "the reproduction's folder")
        summary_path = os.path.join(args.paper, "summary.md")
        summary = read(summary_path, "the summary")
        bench = read(args.bench, "the benchmark report")
        for path, text in ((summary_path, summary), (args.bench, bench)):
            if text is not None:
                check_source(path, text, args.readme)
        heading = None if summary is None else check_heading(summary_path, summary)
        unchecked = [None if summary is None else check_default_run(args.paper, summary),
                     None if bench is None else check_full_bench(args.bench)]
        if heading is not None and unchecked[0] is not None:  # no config.json
            check_default_heading(heading, summary_path)
    except UsageError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    for line in filter(None, unchecked):
        print(line)
    before = doc
    blocks = {"paper-summary": None if summary is None else
              paper_block(summary, args.paper, args.readme), "bench": bench}
    for name, body in blocks.items():
        new = None if body is None else replace_block(doc, name, body)
        if new is None:
            print(f"left the {name} block as it is (no source file, or no such block)")
        else:
            doc = new
            print(f"rewrote the {name} block")
    if doc != before:
        write_atomic(args.readme, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
