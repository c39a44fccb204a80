"""A functional ring buffer: the history of visited states and the DQN replay.

The buffer is a pytree whose leaves are ``[capacity, ...]`` arrays plus two counters:
``pos``, the logical write position (pushes minus rewinds, so it only ever goes back
through :func:`rewind`), and ``size``, how many entries are stored. The physical slot
of the next write is ``pos % capacity``; the entry of age ``k`` (``k = 1`` is the
newest) sits in slot ``(pos - k) % capacity``. Rewinding ``k`` entries moves ``pos``
back by ``k`` in O(1): the dropped entries are simply overwritten later.

Every function is jitted (sizes static), so each is fast when called eagerly and is
inlined into an enclosing ``jit``/``scan``/``vmap``.

>>> import jax, jax.numpy as jnp
>>> ring = init(jnp.zeros(()), capacity=3)
>>> for x in range(5):
...     ring = push(ring, jnp.float32(x))
>>> int(ring.size), float(get(ring, 1)), float(get(ring, 3))
(3, 4.0, 2.0)
>>> float(get(rewind(ring, 1), 1))
3.0
"""

from __future__ import annotations

import functools
import math
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

from jaxshield.checks import static_int


@struct.dataclass
class Ring:
    """Storage and counters of a ring buffer (see the module doc)."""

    data: Any  # pytree, leaves [capacity, ...]
    pos: jax.Array  # int32 [], logical write position
    size: jax.Array  # int32 [], entries stored (<= capacity)

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def init(example: Any, capacity: int) -> Ring:
    """An empty buffer for items shaped like ``example`` (a pytree of arrays)."""
    capacity = static_int("capacity", capacity, 1)
    _check_fits(example, capacity)
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity, *jnp.shape(x)), jnp.asarray(x).dtype), example
    )
    return Ring(data=data, pos=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def _check_fits(example: Any, capacity: int) -> None:
    """Refuse, before anything is allocated, a buffer that does not fit in memory."""
    from jaxshield.lookahead import refuse_beyond_memory  # (it imports this module)

    row = sum(math.prod(jnp.shape(x)) * jnp.result_type(x).itemsize
              for x in jax.tree.leaves(example))
    refuse_beyond_memory(capacity * row, f"capacity={capacity} is invalid: a buffer of "
                         f"{capacity} items of {row} bytes needs")


@jax.jit
def push(ring: Ring, item: Any, where: jax.Array | bool = True) -> Ring:
    """Write ``item`` as the newest entry, overwriting the oldest when full.

    With ``where`` false the buffer is left as it was. The choice costs one row, not a
    copy of the storage: inside a jitted loop (and under ``vmap``) prefer
    ``push(ring, item, cond)`` over ``jnp.where(cond, push(ring, item), ring)``, which
    selects between two whole buffers.
    """
    chex.assert_trees_all_equal_structs(ring.data, item)
    jax.tree.map(lambda buf, x: chex.assert_shape(x, buf.shape[1:]), ring.data, item)
    where = jnp.asarray(where, bool)
    slot = ring.pos % ring.capacity
    data = jax.tree.map(
        lambda buf, x: buf.at[slot].set(jnp.where(where, x, buf[slot])), ring.data, item
    )
    grow = where.astype(ring.pos.dtype)
    return ring.replace(
        data=data, pos=ring.pos + grow, size=jnp.minimum(ring.size + grow, ring.capacity)
    )


@jax.jit
def get(ring: Ring, age: jax.Array) -> Any:
    """The entry of ``age`` ``(1 = newest … size)``; ages outside that are undefined."""
    slot = (ring.pos - age) % ring.capacity
    return jax.tree.map(lambda buf: buf[slot], ring.data)


@jax.jit
def rewind(ring: Ring, k: jax.Array) -> Ring:
    """Drop the ``k`` newest entries (clamped to ``[0, size]``) by moving ``pos`` back."""
    k = jnp.clip(jnp.asarray(k, jnp.int32), 0, ring.size)
    return ring.replace(pos=ring.pos - k, size=ring.size - k)


def clear(ring: Ring) -> Ring:
    """Forget every entry (O(1))."""
    return rewind(ring, ring.size)


@functools.partial(jax.jit, static_argnames="batch")
def sample(ring: Ring, key: jax.Array, batch: int) -> Any:
    """``batch`` entries drawn uniformly with replacement from the stored ones.

    Only stored entries are ever returned; on an empty buffer the result is undefined
    (callers gate on ``size``).
    """
    age = jax.random.randint(key, (batch,), 1, jnp.maximum(ring.size, 1) + 1)
    slot = (ring.pos - age) % ring.capacity
    return jax.tree.map(lambda buf: buf[slot], ring.data)


def distinct_indices(key: jax.Array, n: jax.Array, k: int) -> jax.Array:
    """``k`` distinct integers of ``[0, n)``, uniform over ordered ``k``-samples: ``int32 [k]``.

    Every ``k``-subset is equally likely and so is every order of it (what Python's
    ``random.sample(range(n), k)`` draws). ``k`` is static, ``n`` may be traced; the cost
    is O(k²) whatever ``n``: Floyd's algorithm, in its ordered form, takes one uniform
    draw per element and inserts it into the sequence built so far. With ``n < k`` the
    result repeats integers of ``[0, max(n, 1))`` (callers gate on ``n >= k``).

    >>> sorted(distinct_indices(jax.random.key(0), 5, 5).tolist())
    [0, 1, 2, 3, 4]
    """
    k = static_int("k", k, 1)
    n = jnp.asarray(n, jnp.int32)
    m = jnp.maximum(n, k)  # the algorithm needs m >= k; the excess is folded back below
    # Step i (j = m-k+i) draws t uniform in [0, j]. A new t goes to the front; a t
    # already in the sequence puts j (never in it: every earlier element is < j) just
    # after t. By induction the sequence is a uniform ordered (i+1)-sample of [0, j].
    tops = m - k + jnp.arange(k, dtype=jnp.int32)
    draws = jax.random.randint(key, (k,), 0, tops + 1, jnp.int32)
    slots = jnp.arange(k)

    def insert(i, seq):
        t = draws[i]
        hit = (seq == t) & (slots < i)
        seen = jnp.any(hit)
        at = jnp.where(seen, jnp.argmax(hit) + 1, 0)
        new = jnp.where(seen, tops[i], t)
        return jnp.where(slots < at, seq, jnp.where(slots == at, new, jnp.roll(seq, 1)))

    seq = jax.lax.fori_loop(0, k, insert, jnp.zeros((k,), jnp.int32))
    return jnp.where(seq < n, seq, seq % jnp.maximum(n, 1))


def distinct_ages(ring: Ring, key: jax.Array, k: int) -> jax.Array:
    """The ages (``1 = newest … size``) of ``k`` distinct stored entries: ``int32 [k]``.

    Uniform over the ordered ``k``-samples of the stored entries (:func:`distinct_indices`),
    at a cost independent of the capacity. Needs ``size >= k`` to be distinct; below
    that, entries repeat, but only stored ones are returned (undefined when empty).
    """
    return distinct_indices(key, ring.size, k) + 1


@functools.partial(jax.jit, static_argnames="k")
def sample_distinct(ring: Ring, key: jax.Array, k: int) -> Any:
    """``k`` distinct stored entries in random order (ages from :func:`distinct_ages`).

    Like ``random.sample(buffer, k)``; the same key gives the entries of
    ``get(ring, distinct_ages(ring, key, k))``.
    """
    return get(ring, distinct_ages(ring, key, k))
