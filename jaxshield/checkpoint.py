"""Checkpoints of a run in progress: the runner pytree and the outputs so far, in one npz.

Why an npz and not orbax: the pytree's structure is fixed by the configuration (a
fresh ``init`` rebuilds it), so only its leaves need storing; NumPy writes them with no
extra dependency, and a write to a temporary file in the same folder followed by
``os.replace`` is atomic, so a run killed at any moment leaves either the previous
checkpoint or the new one, never a partial file under the final name. A checkpoint
records the configuration and seeds it belongs to and is refused for any other.

>>> import jax.numpy as jnp, tempfile, os
>>> path = os.path.join(tempfile.mkdtemp(), "c.npz")
>>> save(path, {"w": jnp.ones(2)}, {"x": jnp.zeros(3)}, {"done_steps": 5})
>>> state, steps, meta = restore(path, {"w": jnp.zeros(2)})
>>> float(state["w"][0]), meta["done_steps"]
(1.0, 5)
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from jaxshield.files import (
    UnreadableFile,
    folder_of,
    holds_results,
    name_too_long,
    read_npz,
    write_atomic,
    written_by_us,
)


def is_key(x: Any) -> bool:
    """Whether ``x`` is an array of typed PRNG keys."""
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def host_array(x: Any) -> np.ndarray:
    """A leaf as a NumPy array (a key array as its raw key data)."""
    return np.asarray(jax.random.key_data(x) if is_key(x) else x)


def like_leaf(ref: Any, x: Any) -> Any:
    """``x`` (from :func:`host_array`) as a leaf like ``ref``: key data becomes keys."""
    return jax.random.wrap_key_data(x, impl=jax.random.key_impl(ref)) if is_key(ref) else x


def save(path: str, state: Any, steps: dict[str, np.ndarray], meta: dict) -> None:
    """Write ``state`` (a pytree), per-decision ``steps`` and ``meta`` atomically."""
    arrays = {f"leaf{i}": host_array(leaf) for i, leaf in enumerate(jax.tree.leaves(state))}
    for k, v in steps.items():
        arrays[f"step_{k}"] = np.asarray(v)
    write_atomic(path, lambda f: np.savez(f, __meta__=np.array(json.dumps(meta)), **arrays))


def read(path: str) -> tuple[dict, list[np.ndarray], dict[str, np.ndarray]]:
    """``(meta, leaves, steps)`` of the checkpoint at ``path``, every array read and its
    CRC checked.

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: the file is unreadable (truncated, empty, corrupt, not ours), one line.
    """
    meta, data = read_npz(path, "checkpoint")
    n = sum(k.startswith("leaf") for k in data)
    if "done_steps" not in meta or any(f"leaf{i}" not in data for i in range(n)):
        raise UnreadableFile(f"checkpoint {path!r} is not a checkpoint of jaxshield (its "
                             "metadata or arrays are missing)")
    steps = {k[5:]: data[k] for k in data if k.startswith("step_")}
    return meta, [data[f"leaf{i}"] for i in range(n)], steps


def unpack(path: str, stored: list[np.ndarray], template: Any) -> Any:
    """The stored leaves in the structure of ``template`` (arrays or shape structs),
    checked leaf by leaf: count, shape and dtype (key data: its leading shape)."""
    leaves, treedef = jax.tree.flatten(template)
    if len(stored) != len(leaves):
        raise ValueError(f"checkpoint {path!r} holds {len(stored)} arrays, expected "
                         f"{len(leaves)}")
    restored = []
    for i, (ref, arr) in enumerate(zip(leaves, stored, strict=True)):
        shape, key = tuple(np.shape(ref)), jax.dtypes.issubdtype(ref.dtype,
                                                                 jax.dtypes.prng_key)
        ok = (arr.shape[: len(shape)] == shape and arr.dtype == np.uint32) if key else (
            arr.shape == shape and arr.dtype == np.dtype(ref.dtype))
        if not ok:
            raise ValueError(f"checkpoint {path!r} has array {i} of shape {arr.shape} and "
                             f"dtype {arr.dtype}, expected {shape} and {ref.dtype}")
        restored.append(like_leaf(ref, arr) if isinstance(ref, jax.Array) else arr)
    return jax.tree.unflatten(treedef, restored)


def restore(path: str, template: Any) -> tuple[Any, dict[str, np.ndarray], dict]:
    """Read a checkpoint into the structure of ``template`` (e.g. a fresh runner).

    Returns:
      ``(state, steps, meta)``.

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: the file is unreadable (truncated, empty, not ours) or does not match
        the template's structure, in one line.
    """
    meta, stored, steps = read(path)
    return unpack(path, stored, template), steps, meta


@dataclass(frozen=True)
class Saved:
    """A checkpoint read and checked before a resumed run compiles anything."""

    path: str
    done: int  # decisions made
    leaves: list  # the runner's leaves (real seeds only)
    steps: dict  # per-decision outputs so far, [n_real, done] per field
    run_seconds: float | None = None  # seconds those decisions ran (None: not recorded)
    wall_seconds: float | None = None  # the calls' seconds, compile included (None: idem)
    compile_seconds: float | None = None  # their seconds compiling (None: not recorded)


def config_difference(have: dict, want: dict) -> str | None:
    """The fields in which two ``Config.to_dict()`` differ, ``"name X there, Y asked"``
    (None: none)."""
    want = _jsonable(want)
    fields = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k)
                    and k != "resolved")
    if not fields and have.get("resolved") != want.get("resolved"):
        fields = ["resolved"]
    if not fields:
        return None
    return "; ".join(f"{k} {have.get(k)!r} there, {want.get(k)!r} asked" for k in fields)


def _identity_difference(have, want: dict) -> str | None:
    if not isinstance(have, dict) or set(have) != {"config", "seeds"}:
        return "a checkpoint of another version of jaxshield"
    why = config_difference(have["config"], want["config"])
    if why is None and have["seeds"] != _jsonable(want["seeds"]):
        why = f"seeds {have['seeds']} there, {want['seeds']} asked"
    return why


def read_saved(path: str, identity: dict, template, total: int, n_real: int,
               fields: dict) -> Saved:
    """Read and check the checkpoint at ``path`` against the run asked for: its
    configuration and seeds, the runner's structure (``template``: shape structs), and
    the per-decision outputs it holds (``fields``: name -> dtype). Any mismatch is a
    ``ValueError`` in one line."""
    meta, leaves, steps = read(path)
    why = _identity_difference(meta.get("identity"), identity)
    if why is not None:
        raise ValueError(f"checkpoint {path!r} belongs to another configuration or seed "
                         f"list ({why}); remove it, or resume with the configuration and "
                         "seeds it was written for")
    done = meta.get("done_steps")
    if isinstance(done, bool) or not isinstance(done, int) or not 0 < done <= total:
        raise ValueError(f"checkpoint {path!r} is corrupt: it says {done!r} decisions were "
                         f"made, of {total}")
    unpack(path, leaves, template)  # shapes and dtypes, before anything compiles
    for k, dt in fields.items():
        v = steps.get(k)
        if v is None or v.shape != (n_real, done) or v.dtype != np.dtype(dt):
            raise ValueError(f"checkpoint {path!r} is corrupt: its outputs {k!r} do not "
                             f"cover {done} decisions of {n_real} seeds")
    return Saved(path, done, leaves, {k: steps[k] for k in fields}, seconds_ran(meta),
                 seconds_ran(meta, "wall_seconds"), seconds_ran(meta, "compile_seconds"))


def seconds_ran(meta: dict, key: str = "run_seconds") -> float | None:
    """Seconds a checkpoint records for the calls that made its decisions: by default
    ``run_seconds``, the decisions' own (compile excluded); ``wall_seconds`` and
    ``compile_seconds``, the calls' whole time and its compiling. None where it records
    none (a checkpoint of an earlier version) or no valid number.

    >>> seconds_ran({"run_seconds": 2.5}), seconds_ran({}), seconds_ran({"run_seconds": -1})
    (2.5, None, None)
    """
    seconds = meta.get(key)
    ok = isinstance(seconds, int | float) and not isinstance(seconds, bool)
    return float(seconds) if ok and 0 <= seconds < float("inf") else None


def check_path(path: str, resume: bool = False, restart: bool = False) -> None:
    """A checkpoint path must name a file, not a folder, must not hold a finished
    run's results (the run would overwrite and then remove them), and its folder must
    take new files. A file already there is refused unless the run is to continue it
    (``resume``) or replace it (``restart``): a run writes its checkpoint over it and
    removes it at the end, so a user's file or an interrupted run's checkpoint would be
    lost. ``resume`` still refuses a file jaxshield did not write (it cannot be
    continued)."""
    if not path.strip() or os.path.basename(path) in ("", os.curdir, os.pardir):
        raise ValueError(f"checkpoint={path!r} is invalid: it names no file; give a file "
                         "path such as run.ckpt.npz")
    if os.path.isdir(path):
        raise ValueError(f"checkpoint={path!r} is invalid: it is a folder; give a file path")
    if os.path.isfile(path) and holds_results(path):
        raise ValueError(f"checkpoint={path!r} is invalid: it holds the results of a "
                         "finished run, which the run would overwrite; give another path")
    if os.path.lexists(path) and not restart:
        if not written_by_us(path):
            raise ValueError(f"checkpoint={path!r} is invalid: a file jaxshield did not "
                             "write is there, which the run would overwrite and then remove; "
                             "give another path, or restart=True to replace it")
        if not resume:
            raise ValueError(f"checkpoint={path!r} is invalid: it holds an interrupted "
                             "run's checkpoint, which the run would overwrite; pass "
                             "resume=True to continue it or restart=True to start over")
    folder = folder_of(path)
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise ValueError(f"checkpoint={path!r} is invalid: cannot write to {folder!r} "
                         f"({e.strerror or e})") from None
    why = name_too_long(path)
    if why is not None:
        raise ValueError(f"checkpoint={path!r} is invalid: {why}; give a shorter name")


def _jsonable(x):
    return json.loads(json.dumps(x))
