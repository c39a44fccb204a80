"""Command-line argument helpers shared by every command (the ``jaxshield`` CLI, the
paper reproduction, the studies, the benchmarks).

A user's mistake on a command line ends in one line on stderr and exit status 2, never
a traceback: :class:`Parser` raises :class:`UsageError` instead of exiting, and the
value parsers below name what they expected.

>>> positive_int("3")
3
>>> int_list("2,4")
[2, 4]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from collections.abc import Callable, Sequence


class UsageError(Exception):
    """A user mistake: reported in one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors raise :class:`UsageError` (one line, exit 2)."""

    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message}")


def bounded_int(text: str, lo: int, what: str) -> int:
    """``int(text)`` if it is ``>= lo``, else an ``ArgumentTypeError`` naming ``what``."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
    return v


def positive_int(text: str) -> int:
    return bounded_int(text, 1, "a positive integer")


def nonnegative_int(text: str) -> int:
    return bounded_int(text, 0, "an integer >= 0")


def int_list(text: str) -> list[int]:
    """Comma-separated integers, none of them empty."""
    items = [x.strip() for x in text.split(",")]
    try:
        if "" in items:
            raise ValueError
        return [int(x) for x in items]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None


def str_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """A parser of comma-separated names, each one of ``choices``."""
    def parse(text: str) -> list[str]:
        items = [x.strip() for x in text.split(",")]
        bad = [x for x in items if x not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(
                f"invalid choice {', '.join(map(repr, bad)) or repr(text)} (choose from "
                f"{', '.join(choices)})")
        return items
    return parse


def writable_folder(path: str, prog: str = "jaxshield") -> str:
    """Create ``path`` if needed and check that files can be written in it."""
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):  # a fresh name: processes never collide
            pass
    except OSError as e:
        raise UsageError(f"{prog}: error: cannot write to {path!r}: {e.strerror or e}") from None
    return path


def host_port(text: str) -> str:
    """``HOST:PORT`` with a port in ``[1, 65535]``."""
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (a port in 1-65535), got {text!r}")
    return text
