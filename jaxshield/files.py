"""Writing files so that a crash never leaves half of one.

Every file the package writes (results, checkpoints, CSVs, figures, summaries, the
benchmark report) goes through :func:`write_atomic`: the content is written to a fresh
temporary file in the destination's folder, flushed to disk, then renamed over the
destination. A run killed at any moment leaves the old file or the new one, never a
partial file under the final name, and concurrent writers never share a temporary name.
Asked not to replace a file (``overwrite=False``), it links the finished file to its name
instead of renaming it, which fails if a file took the name meanwhile.

>>> import os, tempfile
>>> path = os.path.join(tempfile.mkdtemp(), "note.txt")
>>> write_atomic(path, "hello\\n")
>>> open(path).read()
'hello\\n'
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import os
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import IO, Any

Content = str | bytes | Callable[[IO[bytes]], None]


def folder_of(path: str | os.PathLike) -> str:
    """The folder a file at ``path`` goes in, as the system will resolve it: ``..`` is
    not collapsed (``f/../x`` is not ``x`` when ``f`` is a file).

    >>> folder_of("run.npz"), folder_of("a/b/run.npz"), folder_of("f/../run.npz")
    ('.', 'a/b', 'f/..')
    """
    return os.path.dirname(os.fspath(path)) or os.curdir


def write_atomic(path: str | os.PathLike, content: Content, overwrite: bool = True) -> None:
    """Write ``content`` to ``path`` atomically (module doc).

    Args:
      path: the destination; its folder is created if needed. A symbolic link is
        written through: the file it points to is replaced, the link kept.
      content: text (written as UTF-8), bytes, or a function that writes to the binary
        file object it is given (e.g. ``lambda f: np.savez(f, **arrays)``).
      overwrite: with ``False``, a file already at ``path`` is never replaced, not even
        one that appeared while the content was written: the finished file is linked
        to its name, which fails if the name is taken (:func:`publish`).

    Raises:
      FileExistsError: ``overwrite`` is ``False`` and a file is at ``path``.
    """
    path = os.fspath(path)
    if not overwrite and os.path.exists(path):  # before any work
        raise _taken(path)
    if os.path.islink(path):  # the user's link stays; its target gets the content
        path = os.path.realpath(path)
    folder = folder_of(path)
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.",
                               suffix=".partial")
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(content):
                content(f)
            else:
                f.write(content.encode() if isinstance(content, str) else content)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # as open() would make it (mkstemp makes 0600)
        if overwrite:
            os.replace(tmp, path)
        else:
            publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _taken(path: str) -> FileExistsError:
    return FileExistsError(errno.EEXIST, f"{path!r} exists and would be replaced; pass "
                           "overwrite=True to replace it, or choose another path", path)


def publish(tmp: str, path: str) -> None:
    """Give the finished file ``tmp`` the name ``path``, never replacing a file there.

    A hard link fails when the name is taken, in one step; the temporary name is then
    removed. On a file system without hard links, the name is checked just before a
    rename instead (a file appearing in between would be replaced).

    Raises:
      FileExistsError: a file is at ``path``.
    """
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise _taken(path) from None
    except OSError:  # no hard links here
        if os.path.lexists(path):
            raise _taken(path) from None
        os.replace(tmp, path)
    else:
        os.remove(tmp)


# How much longer than a file's name its temporary file's is (:func:`write_atomic`):
# ``.<name>.`` and ``.partial`` around mkstemp's 8 random characters.
TEMPORARY_EXTRA = len("..") + 8 + len(".partial")


def name_too_long(path: str | os.PathLike) -> str | None:
    """Why :func:`write_atomic` cannot write ``path`` for the length of its name (None:
    it can, or the folder's file system does not say; a folder not made yet, that of
    the nearest one above it that is): its temporary file's name,
    :data:`TEMPORARY_EXTRA` bytes longer, must fit the file system's limit.

    >>> name_too_long("run.npz") is None
    True
    """
    name = os.fsencode(os.path.basename(os.fspath(path)))
    folder = folder_of(path)
    while not os.path.isdir(folder):  # not made yet: the file system it will be on
        above = os.path.dirname(folder) or os.curdir
        if above == folder:
            break
        folder = above
    try:
        limit = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return None
    most = limit - TEMPORARY_EXTRA
    if len(name) <= most:
        return None
    return (f"its name is {len(name)} bytes long, at most {most} are allowed here (the file "
            f"system's {limit}, less {TEMPORARY_EXTRA} for the temporary file written first)")


class Busy(ValueError):
    """Another process holds the lock of the output it would write, or a file that is
    not a lock is where the lock goes (:func:`sole_writer`)."""


@contextlib.contextmanager
def sole_writer(lock: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold the lock file ``lock`` while the body runs: the one run writing ``what``.

    A second run asking for the same lock meanwhile gets :class:`Busy` at once (a
    ``ValueError`` naming ``what``), where it would have written over the first one's
    results and removed its checkpoint. The lock is the operating system's
    (``flock``), held by the open file: it ends with the process however that ends, so
    a killed run never leaves a stale lock. The file is removed when the body ends; a
    run that locked it just as the run before removed it locks the file now at the path
    instead, so two runs never hold locks on two files of the same name. Anything else
    at ``lock`` (a file with content, a link, a folder) is a user's, which the end would
    remove: :class:`Busy` too, before the body runs.

    >>> import tempfile
    >>> lock = os.path.join(tempfile.mkdtemp(), "run.npz.lock")
    >>> with sole_writer(lock, "run.npz"):
    ...     try:
    ...         with sole_writer(lock, "run.npz"):
    ...             pass
    ...     except Busy as e:
    ...         print(str(e).split(";")[0])
    run.npz is being written by another run
    """
    import fcntl

    lock = os.fspath(lock)
    os.makedirs(folder_of(lock), exist_ok=True)
    if not _lock_or_nothing(lock):  # the lock file is removed at the end: never a user's
        raise Busy(f"{lock!r}, where the run writing {what} keeps its lock, holds a file "
                   "jaxshield did not write (a lock file is empty); move it away, or "
                   "choose another path")
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise Busy(f"{what} is being written by another run; wait for it to end, or "
                       "choose another path") from None
        if _same_file(fd, lock):
            break
        # The run before removed the file between our open and our lock: ours locks a
        # file no other run can find. Lock the one at the path now.
        os.close(fd)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.remove(lock)
        os.close(fd)


def _lock_or_nothing(path: str) -> bool:
    """Whether ``path`` holds nothing, or a lock file a run left (an empty file, not a
    link): what :func:`sole_writer` may lock and then remove."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return True
    return stat.S_ISREG(st.st_mode) and st.st_size == 0


def _same_file(fd: int, path: str) -> bool:
    """Whether the open file ``fd`` is the file at ``path`` (not one removed since)."""
    try:
        here = os.stat(path)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (here.st_dev, here.st_ino) == (mine.st_dev, mine.st_ino)


def drop_leftovers(path: str | os.PathLike) -> None:
    """Remove the temporary files of :func:`write_atomic` for ``path`` that a writer
    killed mid-write left behind (``.<name>.<random>.partial``, possibly large). Only
    while holding ``path``'s :func:`sole_writer` lock: no other run writes it then."""
    path = os.fspath(path)
    folder, name = folder_of(path), os.path.basename(path)
    with contextlib.suppress(OSError):
        for entry in os.listdir(folder):
            if entry.startswith(f".{name}.") and entry.endswith(".partial"):
                with contextlib.suppress(OSError):
                    os.remove(os.path.join(folder, entry))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json(path: str | os.PathLike, obj: Any, **dump_kw: Any) -> None:
    """``json.dumps(obj, **dump_kw)`` written atomically."""
    write_atomic(path, json.dumps(obj, **dump_kw))


def csv_text(rows: Iterable[dict], fields: Sequence[str]) -> str:
    """``rows`` as CSV text with a header of ``fields`` (``csv`` module defaults)."""
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=list(fields))
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 110) -> None:
    """Save a matplotlib figure as PNG atomically, then close it."""
    import matplotlib.pyplot as plt

    try:
        write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
    finally:
        plt.close(fig)


class UnreadableFile(ValueError):
    """A file that is not (or no longer) one the package wrote: truncated, empty, foreign."""


def read_npz(path: str | os.PathLike, what: str, arrays: bool = True) -> tuple[dict, dict]:
    """``(meta, arrays)`` of an ``.npz`` this package wrote (its JSON ``__meta__`` and
    the other arrays), never unpickling anything.

    Every member's CRC-32 is checked (``ZipFile.testzip``) before NumPy reads it: a
    flipped byte in the data is an error here, never a wrong value. ``arrays=False`` reads the
    metadata only (``{}`` for the arrays): a quick look at a large file.

    Raises:
      TypeError: ``path`` is not a path.
      FileNotFoundError: no file at ``path``.
      UnreadableFile: anything else, in one line naming ``what`` and ``path``.
    """
    import zipfile

    import numpy as np

    try:
        path = os.fspath(path)
    except TypeError:
        raise TypeError(f"{what} path {path!r} is invalid: give a file path (str or "
                        "os.PathLike)") from None
    if not os.path.exists(path):
        raise FileNotFoundError(f"{what} {path!r} does not exist")

    def unreadable(reason: str) -> UnreadableFile:
        return UnreadableFile(f"{what} {path!r} is not a file jaxshield wrote, or it is "
                              f"truncated or corrupt ({reason})")

    if os.path.isdir(path):
        raise unreadable("it is a folder")
    if not os.path.isfile(path):  # a pipe would wait for a writer, forever
        raise unreadable("it is not a regular file")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise unreadable(e.strerror or type(e).__name__) from None
    if not head:
        raise unreadable("it is empty")
    if head != b"PK\x03\x04":  # every .npz is a zip archive; np.load would try pickle
        raise unreadable("it is not an .npz archive")
    try:
        if arrays:  # every member's CRC-32, however much of it NumPy would read
            with zipfile.ZipFile(path) as z:
                bad = z.testzip()
            if bad is not None:
                raise ValueError(f"{bad} fails its CRC check")
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["__meta__"]))
            arrays = {k: data[k] for k in data.files if k != "__meta__"} if arrays else {}
        if not isinstance(meta, dict):
            raise ValueError("its metadata is not a JSON object")
    except Exception as e:  # noqa: BLE001 - whatever garbage makes zipfile or NumPy raise
        # (a flipped flag bit: NotImplementedError; a flipped method: zlib.error; …)
        reason = "no metadata" if isinstance(e, KeyError) else (
            str(e).splitlines()[0] if str(e) else type(e).__name__)
        if "pickle" in reason:  # never suggest unpickling a file to the user
            reason = "it holds Python objects, which jaxshield never writes"
        raise unreadable(reason) from None
    return meta, arrays


def holds_results(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a results file of this package (``Results.save``'s: its
    metadata names a configuration and no checkpoint's identity, and it reads whole)."""
    try:
        meta, _ = read_npz(path, "file", arrays=False)
        if "config" not in meta or "identity" in meta:
            return False
        read_npz(path, "file")  # no Python objects inside
    except UnreadableFile:
        return False
    return True


def written_by_us(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an ``.npz`` this package wrote (results or a checkpoint)."""
    try:
        meta, _ = read_npz(path, "file", arrays=False)
    except (UnreadableFile, FileNotFoundError, TypeError):
        return False
    return "config" in meta or "identity" in meta
