"""Outputs checked before any work starts, and results never lost when it ends.

Every command that writes a file checks its path first: not empty, not a folder, not a
user's file this package did not write (unless ``--force``), in a writable folder, and
an interrupted run's checkpoint never overwritten without ``--resume`` or ``--force``.
If writing the results still fails at the end, they are saved to a fresh temporary
file and the command says where.
"""

from __future__ import annotations

import os
import sys
import tempfile

from jaxshield.args import UsageError, writable_folder
from jaxshield.files import (
    UnreadableFile,
    folder_of,
    holds_results,
    name_too_long,
    read_npz,
    write_atomic,
    written_by_us,
)


def in_checkout(record: str) -> str:
    """The real path of ``record`` (a path under this checkout's root, e.g.
    ``results/bench.json``) in this checkout."""
    checkout = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return os.path.realpath(os.path.join(checkout, record))


def is_record(path: str, record: str) -> bool:
    """Whether ``path`` is the committed ``record`` (a path under this checkout's root,
    e.g. ``results/bench.json``), reached from the working folder or from the checkout.

    Another name of the same file (a link, or another spelling on a file system that
    ignores case) is the record too.

    >>> is_record("results/../results/bench.json", "results/bench.json")
    True
    """
    if os.path.realpath(path) in {os.path.realpath(record), in_checkout(record)}:
        return True
    try:
        return any(os.path.exists(r) and os.path.exists(path) and os.path.samefile(path, r)
                   for r in (record, in_checkout(record)))
    except OSError:
        return False


# The folders of results/ that hold a committed record: each study's and the
# reliability checks' (tests keep it equal to the studies' names).
RECORD_FOLDERS = ("backtrack_timeline", "compare_modes", "many_regions", "other_envs",
                  "paper", "reliability", "sweep_depth")


def record_holding(path: str) -> str | None:
    """The committed record folder (``results/<study>`` of this checkout,
    :data:`RECORD_FOLDERS`) that ``path`` is in or is, from the working folder or from
    the checkout (None: none). Only its own command writes a record: a run's results or
    a sweep there would mix with it.

    >>> record_holding("results/paper/run.npz"), record_holding("results/train.npz")
    ('results/paper', None)
    """
    real = os.path.realpath(path)
    for name in RECORD_FOLDERS:
        record = os.path.join("results", name)
        for folder in {os.path.realpath(record), in_checkout(record)}:
            if real == folder or real.startswith(folder + os.sep):
                return record
    return None


def check_output_file(path: str, force: bool, flag: str = "--out", ours=written_by_us,
                      what: str = "a results file of jaxshield",
                      force_flag: str = "--force", example: str = "run.npz") -> str:
    """Refuse, before any work, an output path that would fail or destroy a user's file.

    An empty path, a folder, or an existing file this package did not write (``ours``
    says; unless ``force``, the command's ``force_flag``) is a :class:`UsageError`
    (suggesting a path like ``example``); the folder it goes in must be writable.
    """
    if not path.strip():
        raise UsageError(f"jaxshield: error: {flag} is empty; give a file path such as "
                         f"{example}")
    if os.path.isdir(path) or os.path.basename(path) in ("", os.curdir, os.pardir):
        raise UsageError(f"jaxshield: error: {flag} {path!r} is a folder; give a file "
                         f"path such as {example}")
    if os.path.exists(path) and not force and not ours(path):
        raise UsageError(f"jaxshield: error: {flag} {path!r} exists and is not {what}; "
                         f"choose another path or pass {force_flag} to replace it")
    why = name_too_long(path)  # before its folder is made: refused, nothing is left
    if why is not None:
        raise UsageError(f"jaxshield: error: {flag} {path!r} is invalid: {why}; choose a "
                         "shorter name")
    writable_folder(folder_of(path))
    return path


def check_checkpoint_name(path: str) -> None:
    """A :class:`UsageError` for a checkpoint path whose name is too long to write
    (:func:`jaxshield.files.name_too_long`), said as ``--out``'s fault."""
    why = name_too_long(path)
    if why is not None:
        raise UsageError(f"jaxshield: error: the checkpoint path {path!r} is invalid: {why}; "
                         "choose a shorter --out")


def check_checkpoint(path: str, resume: bool, force: bool, start_over: str,
                     resumable=None) -> str | None:
    """Before any work: the checkpoint a run will write, and maybe resume from.

    A folder there is an error, and so are the results of a finished run (a run's
    ``--out`` once named like this one's checkpoint), even with ``force``: the run would
    overwrite and then remove them. An interrupted run's checkpoint is never overwritten
    silently: without ``--resume`` it is an error unless ``force`` (``start_over``
    names the flag that starts over). With ``--resume``, ``resumable(path)`` checks it
    in full against the run asked for and returns the decisions it holds (a
    ``ValueError`` naming any mismatch). Returns the line to show before the run (None:
    nothing to say).
    """
    if os.path.isdir(path):
        raise UsageError(f"jaxshield: error: the checkpoint path {path!r} is a folder; "
                         "move it away or choose another --out")
    check_checkpoint_name(path)
    if os.path.islink(path) and not os.path.exists(path) and not force:
        raise UsageError(f"jaxshield: error: the checkpoint path {path!r} is a link to "
                         f"{os.readlink(path)!r}, which does not exist; remove it, or pass "
                         f"{start_over} to write the checkpoint there")
    if not os.path.exists(path):
        return f"no checkpoint at {path!r} yet: starting from the beginning" if resume else None
    if holds_results(path):
        raise UsageError(f"jaxshield: error: {path!r} holds the results of a finished run, "
                         "not a checkpoint, and the run would overwrite them; move it away "
                         "or choose another --out")
    if resume:
        try:
            done = resumable(path) if resumable is not None else None
        except UnreadableFile as e:
            raise UsageError(f"jaxshield: error: {e}; remove it, or pass {start_over} "
                             "without --resume, to start over") from None
        return f"resuming from {path!r}" + (f" ({done:,} decisions done)" if done else "")
    if force:
        return None
    try:
        meta, _ = read_npz(path, "checkpoint", arrays=False)
    except UnreadableFile:
        raise UsageError(f"jaxshield: error: {path!r} exists and is not a checkpoint "
                         f"jaxshield can read; remove it, or pass {start_over} to replace "
                         "it") from None
    done = meta.get("done_steps")
    what = f" ({done:,} decisions done)" if isinstance(done, int) else ""
    raise UsageError(f"jaxshield: error: {path!r} holds the checkpoint of an interrupted "
                     f"run{what}; pass --resume to continue it, or {start_over} to start "
                     "over")


def save_or_rescue(res, path: str) -> str:
    """``res.save(path)`` (the path checked before the run, a file there replaced); if
    that fails now, save to a fresh file in the temporary folder instead and say where,
    so that nothing computed is lost."""
    try:
        res.save(path, overwrite=True)
        return path
    except (OSError, ValueError) as e:  # (ValueError: a folder made there meanwhile)
        fd, rescue = tempfile.mkstemp(prefix="jaxshield-rescued-", suffix=".npz")
        os.close(fd)
        try:
            res.save(rescue, overwrite=True)  # the empty file mkstemp made
        except OSError:
            os.remove(rescue)  # an empty file, not the results
            raise
        sys.stderr.write(f"jaxshield: could not write {path!r} "
                         f"({getattr(e, 'strerror', None) or e}); the results are saved "
                         f"in {rescue!r}\n")
        return rescue


def write_or_rescue(path: str, content, suffix: str) -> str:
    """:func:`jaxshield.files.write_atomic` of ``content`` to ``path``; if that fails,
    to a fresh file (ending in ``suffix``) in the temporary folder instead, said in one
    line on stderr, so that a measurement of minutes is not lost to a full disk or a
    folder gone read-only. Returns where it was written."""
    try:
        write_atomic(path, content)
        return path
    except OSError as e:
        fd, rescue = tempfile.mkstemp(prefix="jaxshield-rescued-", suffix=suffix)
        os.close(fd)
        try:
            write_atomic(rescue, content)
        except OSError:
            os.remove(rescue)
            raise e from None
        sys.stderr.write(f"jaxshield: could not write {path!r} ({e.strerror or e}); it is "
                         f"saved in {rescue!r}\n")
        return rescue


def save_then_drop(res, path: str, checkpoint: str) -> str:
    """:func:`save_or_rescue`, then remove the run's ``checkpoint`` (written after its
    last chunk too, ``run(..., keep_checkpoint=True)``). If even the rescue cannot be
    written, the checkpoint stays, and the error says that ``--resume`` finishes the run
    from it (or, if it could not be written either, that nothing could be kept)."""
    try:
        saved = save_or_rescue(res, path)
    except OSError as e:
        kept = (f"the checkpoint {checkpoint!r} is kept, and the same command with "
                "--resume finishes the run from it" if os.path.exists(checkpoint) else
                f"no checkpoint could be written either ({checkpoint!r}): the run's "
                "results are lost")
        raise OSError(e.errno, f"{e.strerror or e}: the results could not be written; "
                      f"{kept}") from None
    if os.path.exists(checkpoint):
        os.remove(checkpoint)
    return saved
