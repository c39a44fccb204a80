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
from typing import Any

import jax
import numpy as np

from jaxshield.files import UnreadableFile, read_npz, write_atomic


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
