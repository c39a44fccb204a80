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
"""

from __future__ import annotations

import os
import sys

from jaxshield.args import Parser, UsageError
from jaxshield.files import write_atomic


def replace_block(doc: str, name: str, body: str) -> str | None:
    """``doc`` with ``body`` between its ``name`` markers; ``None`` if it has no such block."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    if begin not in doc or end not in doc:
        return None
    head, rest = doc.split(begin, 1)
    return f"{head}{begin}\n{body.strip()}\n{end}{rest.split(end, 1)[1]}"


def paper_block(summary: str, paper: str, readme: str) -> str:
    """The figures' links and the summary without its heading."""
    rel = os.path.relpath(paper, os.path.dirname(os.path.abspath(readme)))
    body = summary.split("\n", 2)[2]  # drop the heading and the blank line after it
    return f"![Figure 6]({rel}/fig6.png)\n\n![Figure 7]({rel}/fig7.png)\n\n{body}"


def read(path: str) -> str | None:
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return f.read()


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="update_readme", description="Rewrite the README's generated blocks.")
    p.add_argument("--readme", default="README.md", help="the README to rewrite")
    p.add_argument("--paper", default="results/paper", help="the reproduction's folder")
    p.add_argument("--bench", default="results/bench.md", help="the benchmark report")
    try:
        args = p.parse_args(argv)
        doc = read(args.readme)
        if doc is None:
            raise UsageError(f"update_readme: error: no README at {args.readme!r}")
    except UsageError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    before = doc
    summary, bench = read(os.path.join(args.paper, "summary.md")), read(args.bench)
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
