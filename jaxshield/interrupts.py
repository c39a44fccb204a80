"""Ctrl-C in the package's programs: always heeded, always one line, never a crash at
exit; and a closed output outlived.

A program (``jaxshield``, a study's script, ``experiments/reliability.py``) catches
``KeyboardInterrupt`` in its ``main``, says in one line what was kept and returns
:data:`INTERRUPTED`. Two things stood in the way, and :func:`run_program` removes both:

- Python cannot raise an exception out of a garbage-collection callback, a ``__del__``
  or a weak-reference callback: it prints ``Exception ignored in …`` and goes on. JAX
  runs such a callback at every collection, and while a program compiles collections
  are frequent, so a Ctrl-C in those seconds was often lost: the run went on to its end
  and exited 0. :func:`heed_swallowed` delivers such an interrupt again as soon as the
  callback has returned, where it stops the program as any other does.
- XLA's CPU compiler generates machine code on threads of its own, and they may still
  be at it when a compilation interrupted on the Python side returns. A program that
  then exits normally runs the C++ destructors of the process's libraries under those
  threads and can end in a segmentation fault, after its line was written. So an
  interrupted program exits at once (:func:`exit_with`): its streams flushed, every
  file it writes already complete (they are written whole or not at all), nothing of
  the teardown left to run.

A program also outlives its output's reader: piped into ``head -1``, its standard
output closes after a line, and the next progress line raised ``BrokenPipeError``,
which stopped a bench, a study or a sweep before it had written its results.
:func:`run_program` makes both standard streams :func:`outlive_their_reader`: once the
reader has gone they write nowhere, and the work goes on to its files.

``main`` itself returns its status, so tests and other Python code call it as before.

>>> INTERRUPTED
130
"""

from __future__ import annotations

import _thread
import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import NoReturn

# The exit status of a program stopped by Ctrl-C (128 + SIGINT), as shells report it.
INTERRUPTED = 130


# How long after an interrupt was dropped it is delivered again: time for the code that
# dropped it (the hook itself runs inside it) to return.
_AGAIN_S = 0.01


def heed_swallowed() -> None:
    """From now on, a Ctrl-C that lands where Python cannot raise it (a garbage-collection
    callback, a ``__del__``) is raised once that code has returned, instead of being
    printed as ``Exception ignored`` and dropped.

    Installs a ``sys.unraisablehook`` that delivers such an interrupt to the main thread
    again a moment later (``_thread.interrupt_main``, from a thread of its own that
    waits until the hook has returned: raised in the hook, it would be dropped too, and
    the hook itself waits for that thread to start, as long as the machine makes it;
    delivered while the main thread is in such code again, it comes back here) and
    passes every other report to the hook before it. Calling it again changes
    nothing."""
    previous = sys.unraisablehook
    if getattr(previous, "delivers_interrupts", False):
        return
    # True while the hook runs, where the interrupt would be lost again. Cleared by one
    # store, the hook's last statement: no call after it, where Python could raise.
    inside = [False]

    def again() -> None:
        time.sleep(_AGAIN_S)
        while inside[0]:
            time.sleep(_AGAIN_S)
        _thread.interrupt_main()

    def deliver(unraisable) -> None:
        if unraisable.exc_type is None or not issubclass(unraisable.exc_type,
                                                         KeyboardInterrupt):
            previous(unraisable)
            return
        inside[0] = True
        try:
            threading.Thread(target=again, daemon=True).start()
        finally:
            inside[0] = False

    deliver.delivers_interrupts = True
    sys.unraisablehook = deliver


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold a Ctrl-C back while the body runs, and raise it once the body has ended: for
    a few quick steps that must all happen or none (a study's files moved into its
    folder, one rename each). Only the main thread receives it; elsewhere this does
    nothing.

    >>> with deferred():
    ...     moved = "all of it"
    >>> moved
    'all of it'
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list = []
    previous = signal.signal(signal.SIGINT, lambda *frame: held.append(frame))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if held and callable(previous):  # as it would have been delivered, now
            previous(*held[0])
        elif held and previous == signal.SIG_DFL:  # the system's: the process ends
            os.kill(os.getpid(), signal.SIGINT)


def exit_with(status: int) -> NoReturn:
    """End the process with ``status``; an :data:`INTERRUPTED` one at once, its standard
    streams flushed, without the interpreter's teardown (module doc)."""
    if status == INTERRUPTED:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe: nothing more can be said
                pass
        os._exit(status)
    sys.exit(status)


class _Outliving:
    """A standard stream that, once its reader has gone (``BrokenPipeError``), writes to
    the null device: its file descriptor is replaced, so what is still buffered and the
    interpreter's last flush go nowhere too. Everything else is the stream's."""

    def __init__(self, stream):
        self._stream = stream

    def _gone(self) -> None:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, self._stream.fileno())
        finally:
            os.close(null)

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._gone()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._gone()
            self._stream.flush()

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def outlive_their_reader() -> None:
    """From now on ``sys.stdout`` and ``sys.stderr``, when their reader goes away (a
    closed pipe), write nowhere instead of raising ``BrokenPipeError`` (module doc).
    Streams with no file descriptor (a test's capture) are left as they are; calling it
    again changes nothing."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        try:
            stream.fileno()
        except (AttributeError, OSError, ValueError):
            continue
        if not isinstance(stream, _Outliving):
            setattr(sys, name, _Outliving(stream))


def _program_name(prog: str | None) -> str:
    """``prog``, or the name of the script this process runs."""
    return prog or os.path.splitext(os.path.basename(sys.argv[0]))[0] or "python"


@contextlib.contextmanager
def loading(prog: str | None = None) -> Iterator[None]:
    """Around a program's imports, before :func:`run_program` runs it: a Ctrl-C while
    they load (JAX takes seconds) ends the program with the line ``PROG: interrupted``
    and :data:`INTERRUPTED`, as one that ``main`` does not catch, not with a traceback.
    ``prog`` is the program's name (default: the script's). The package itself loads
    only this module and :mod:`jaxshield.rounding` when imported, so everything else a
    program imports can sit inside.

    >>> with loading("example"):
    ...     import json
    """
    heed_swallowed()
    try:
        yield
    except KeyboardInterrupt:
        sys.stderr.write(f"{_program_name(prog)}: interrupted\n")
        exit_with(INTERRUPTED)


def run_program(main: Callable[..., int], *args, prog: str | None = None) -> NoReturn:
    """Run a program's ``main(*args)`` (its exit status) and exit with that status:
    interrupts heeded wherever they land (:func:`heed_swallowed`), the standard
    streams outliving their reader (:func:`outlive_their_reader`), an interrupted
    program ended at once (:func:`exit_with`). An interrupt that ``main`` does not catch
    (one before its work starts) is the line ``PROG: interrupted``, ``prog`` or the
    script's name; one while its modules load is :func:`loading`'s. The entry point of
    every program of the package, e.g. ``run_program(main, sys.argv[1:])``."""
    heed_swallowed()
    outlive_their_reader()
    try:
        status = main(*args)
    except KeyboardInterrupt:
        sys.stderr.write(f"{_program_name(prog)}: interrupted\n")
        status = INTERRUPTED
    exit_with(status)
