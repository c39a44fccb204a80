"""What a run will cost and how far it has got: the estimate shown before it starts
(a :class:`Cost`, made by :func:`jaxshield.results.estimate`), the chunk length that
keeps the bar and the checkpoints moving, and the progress bar (``tqdm.auto``: a widget
in notebooks, one line per state in a log file) with its compile-time bookkeeping.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass


class _Lines:
    """A stream for tqdm that puts every state of the bar on a line of its own, so that
    a log file (``2> run.log``) reads as one line per update, not ``\r``-joined text."""

    def __init__(self, stream):
        self.stream = stream
        self.encoding = getattr(stream, "encoding", None) or "utf-8"
        self.last = None

    def write(self, text: str) -> None:
        line = text.replace("\r", "").rstrip()
        if line and line != self.last:  # closing redraws the last state: once is enough
            self.stream.write(line + "\n")
            self.last = line

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return False


def progress_bar(total: int, label: str, enabled: bool = True, initial: int = 0):
    """A ``tqdm.auto`` bar over ``total`` decisions (a widget in notebooks).

    When stderr is not a terminal (a log file), the bar is redrawn at most every 30 s
    (and whenever the run says what it is doing), each state on its own line, so the
    file stays readable. ``initial``: decisions already made (a resumed run); they do
    not count towards the rate, so the ETA is that of the decisions left.
    """
    if not enabled:  # a bar that never shows: no notebook widget to look for
        from tqdm import tqdm as off

        return off(total=total, initial=initial, disable=True)
    from tqdm.auto import tqdm

    widget = "notebook" in tqdm.__module__
    to_file = not widget and not sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=label, unit="decision", unit_scale=True,
                mininterval=30.0 if to_file else 0.1,
                ascii=to_file or None, dynamic_ncols=not to_file,
                file=_Lines(sys.stderr) if to_file else None)


def status(bar, text: str = "") -> None:
    """Say on the bar what the run is doing."""
    bar.set_postfix_str(text, refresh=False)
    bar.refresh()


def compile_done(bar, seconds: float, total: float) -> None:
    """After a compilation of ``seconds`` (``total`` so far): the bar's clock leaves it
    out, so that its rate and ETA are those of the decisions alone."""
    if bar.disable:
        return
    bar.start_t += seconds
    bar.last_print_t = bar._time()
    status(bar, f"compiled in {total:.0f} s")


@dataclass
class Clock:
    """Seconds spent compiling and running, for the results' timings."""

    start: float = dataclasses.field(default_factory=time.perf_counter)
    compile: float = 0.0
    run: float = 0.0

    def timed(self, what: str, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        setattr(self, what, getattr(self, what) + time.perf_counter() - t0)
        return out


# ------------------------------------------------------------------------------ cost

# What one chunk of a long run should take: the bar and the checkpoint move at least
# this often (by the estimate), while a short run stays in as few chunks as before.
_CHUNK_SECONDS = 3.0


@dataclass(frozen=True)
class Cost:
    """What a run will cost, estimated before it starts (see
    :func:`jaxshield.results.estimate`)."""

    shield: str
    depth: int
    leaves: int  # leaves of one look-ahead tree (0: no look-ahead)
    nodes: int  # model steps of a decision that follows the carried tree, per seed
    tree_nodes: int  # model steps of the whole tree (a replant), per seed
    tree_bytes: int  # rough peak memory of one tree
    seeds: int  # seeds of the run (all processes)
    seeds_per_device: int  # the largest block: trees held at once
    memory_limit: int  # what a run may plan to use
    decisions: int  # decisions left to make, per seed
    seconds_per_decision: float  # one decision of the largest block, rough

    @property
    def seconds(self) -> float:
        """The whole run's time, rough, compilation excluded."""
        return self.decisions * self.seconds_per_decision

    def describe(self) -> str:
        """One line: the tree, its memory, and the time it will take (rough)."""
        if self.leaves:
            trees = self.tree_bytes * self.seeds_per_device
            tree = (f"look-ahead depth {self.depth}: {self.leaves:,} paths, {self.nodes:,} "
                    f"model steps per decision and seed ({self.tree_nodes:,} after a reset, "
                    f"a backtrack or a new episode), about {_size(self.tree_bytes)} "
                    f"per seed ({_size(trees)} for {_device_seeds(self.seeds_per_device)}, of "
                    f"{_size(self.memory_limit)} allowed)")
        else:
            tree = "no look-ahead" if self.shield == "none" else "look-ahead depth 0"
        return (f"{tree}; {self.decisions:,} decisions × {counted(self.seeds, 'seed')}: "
                f"{_duration(self.seconds)} of running after compiling (a rough estimate "
                "from the tree's size; the bar measures it)")


def counted(n: int, noun: str) -> str:
    """``n`` and ``noun``, plural unless ``n`` is one.

    >>> counted(1, "seed"), counted(8, "seed"), counted(1200, "decision")
    ('1 seed', '8 seeds', '1,200 decisions')
    """
    return f"{n:,} {noun}" + ("" if n == 1 else "s")


def _device_seeds(n: int) -> str:
    return "the one seed of a device" if n == 1 else f"the {n:,} seeds of a device"


def _size(n: float) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{int(n)} B"


def _duration(s: float) -> str:
    if s < 1:
        return "less than a second"
    if s < 90:
        return f"about {s:.0f} s"
    if s < 90 * 60:
        return f"about {s / 60:.0f} min"
    if s < 48 * 3600:
        return f"about {s / 3600:.1f} h"
    return f"about {s / 86400:.1f} days"


def _dividing(total: int, n: int) -> int:
    """A chunk length near ``n`` (at most ``n``) for ``total`` decisions: one that divides
    ``total`` if one lies in ``[n/2, n]`` (every chunk the same length, so one program
    compiles), else chunks as equal as they come, the last one at most as long."""
    for length in range(n, (n + 1) // 2 - 1, -1):
        if total % length == 0:
            return length
    return -(-total // -(-total // n))


def chunk_length(chunk_steps: int | None, total: int, cost: Cost | None = None) -> int:
    """``chunk_steps``, or by default ``total`` in at most 10 chunks, fewer decisions
    when a chunk would take longer than :data:`_CHUNK_SECONDS` by the estimate; when
    it can, a length that divides ``total``, so that a run compiles one chunk."""
    if chunk_steps is None:
        n = -(-total // 10) if total > 10_000 else total
        if cost is not None and cost.seconds_per_decision * n > _CHUNK_SECONDS:
            n = max(1, int(_CHUNK_SECONDS / cost.seconds_per_decision))
            n = _dividing(total, n)
        return n
    from jaxshield.checks import static_int  # JAX only where a chunk is sized

    return static_int("chunk_steps", chunk_steps, 1)
