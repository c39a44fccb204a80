r"""Per-seed choices under ``vmap`` over seeds: compute a branch only when some seed takes it.

Inside a function ``vmap``-ped over seeds, ``lax.cond`` on a per-seed predicate becomes
a select: both branches are computed for every seed on every decision. For work that
seeds need rarely (a backtrack, a learning call on its schedule, a replanted tree) that
costs the rare branch at every decision. :func:`where_some` builds the function that
computes ``then(*args)`` where its predicate holds and ``otherwise(*args)`` elsewhere, as
a ``jax.custom_batching.custom_vmap``: alone it is a ``lax.cond``; batched it is one
``lax.cond`` on *any* seed's predicate, whose taken branch computes ``then`` for all the
seeds and keeps it where the predicate holds. The values are exactly the select's; the
rare branch is skipped on the decisions where no seed takes it.

Two rules make a function round alike alone and beside other seeds. Under ``vmap`` over
one seed XLA drops the batch axis of size 1 and compiles what is left as a program of
its own, which may round otherwise than both the lone program and the batched one (on
CPU a ``dot`` whose operand it first transposes and hands to another library).
:func:`as_alone` computes that seed's row unbatched, the lone program, which is right
for work whose batched program computes row after row as the lone one does (XLA's CPU
``dot``\ s). :func:`in_rows` computes a lone row, batched or not, as one of two rows, the
batched program itself, which is right for anything but costs the work twice (for
cheap work whose lone program rounds otherwise: ``optax.adam``'s update, on this CPU).

:func:`with_rows` and :func:`rows_where` are the two steps every such rule takes: give
every argument the seed axis, and pick rows between two results. :func:`zeros_of` is the
``otherwise`` of a branch whose result is only read where it was computed.

>>> import jax, jax.numpy as jnp
>>> halve_where = where_some(lambda x: x / 2, lambda x: x)
>>> jax.vmap(halve_where)(jnp.array([True, False]), jnp.array([4.0, 4.0]))
Array([2., 4.], dtype=float32)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp


def with_rows(seeds: int, args: Any, in_batched: Any) -> Any:
    """``args`` (a tuple of pytrees) with every leaf that ``in_batched`` marks unbatched
    broadcast to a leading axis of ``seeds``: the arguments of a ``custom_vmap`` rule,
    all with the seed axis."""
    return tuple(
        jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (seeds, *jnp.shape(x))),
                     arg, batched)
        for arg, batched in zip(args, in_batched, strict=True)
    )


def rows_where(cond: jax.Array, a: Any, b: Any) -> Any:
    """Row ``s`` of ``a`` where ``cond[s]``, else of ``b`` (pytrees, leading axis ``[S]``)."""
    return jax.tree.map(lambda x, y: jnp.where(cond.reshape(-1, *(1,) * (x.ndim - 1)), x, y),
                        a, b)


def where_some(then: Callable[..., Any], otherwise: Callable[..., Any]) -> Callable[..., Any]:
    """``f(pred, *args)``: ``then(*args)`` where ``pred`` (bool ``[]``), else
    ``otherwise(*args)``; under ``vmap``, ``then`` is computed only when some row's
    ``pred`` holds (module doc).

    ``then`` and ``otherwise`` return pytrees of the same structure, shapes and dtypes.
    Keep ``otherwise`` cheap: batched, it is computed on every call. Only the leading
    (seed) axis is special: nested ``vmap`` axes are batched by ``jax.vmap`` inside.
    """
    @jax.custom_batching.custom_vmap
    def f(pred, *args):
        return jax.lax.cond(pred, lambda: then(*args), lambda: otherwise(*args))

    @f.def_vmap
    def _batched(seeds, in_batched, pred, *args):
        pred, *args = with_rows(seeds, (pred, *args), in_batched)

        def some():
            return rows_where(pred, jax.vmap(then)(*args), jax.vmap(otherwise)(*args))

        out = jax.lax.cond(jnp.any(pred), some, lambda: jax.vmap(otherwise)(*args))
        return out, jax.tree.map(lambda _: True, out)

    return f


def _vmap_unless_one(f: Callable[..., Any], one: Callable[..., Any]) -> Callable[..., Any]:
    """``jax.vmap(f)`` over ``S ≥ 2`` seeds; over one seed ``one(*rows)``, its arguments
    and result with a leading axis of 1; alone ``one`` on the arguments given that axis."""
    @jax.custom_batching.custom_vmap
    def g(*args):
        rows = jax.tree.map(lambda x: jnp.asarray(x)[None], args)
        return jax.tree.map(lambda y: y[0], one(*rows))

    @g.def_vmap
    def _batched(seeds, in_batched, *args):
        args = with_rows(seeds, args, in_batched)
        out = one(*args) if seeds == 1 else jax.vmap(f)(*args)
        return out, jax.tree.map(lambda _: True, out)

    return g


def as_alone(f: Callable[..., Any]) -> Callable[..., Any]:
    """``f``, computed under ``vmap`` over one seed as it is alone (module doc).

    Over ``S ≥ 2`` seeds it is ``jax.vmap(f)``; over one seed it is ``f`` on that seed's
    row, the seed axis put back on its result, so XLA never sees a batch axis of size 1.
    Alone it is ``f``. ``f`` takes and returns pytrees of arrays; only the leading (seed)
    axis is special.

    >>> jax.vmap(as_alone(lambda x: x @ x))(jnp.ones((1, 3)))
    Array([3.], dtype=float32)
    """
    def unbatched(*rows):
        out = f(*jax.tree.map(lambda x: x[0], rows))
        return jax.tree.map(lambda y: jnp.asarray(y)[None], out)

    return _vmap_unless_one(f, unbatched)


def in_rows(f: Callable[..., Any]) -> Callable[..., Any]:
    """``f``, computed as a row of a ``vmap`` over at least two rows.

    Alone, and under ``vmap`` over one seed, the row is duplicated and ``f`` ``vmap``-ped
    over the two; over ``S ≥ 2`` seeds it is ``jax.vmap(f)``. Either way a seed's result is
    the one it gets beside other seeds, bit for bit (module doc). ``f`` takes and returns
    pytrees of arrays; only the leading (seed) axis is special.

    >>> jax.vmap(in_rows(lambda x: x @ x))(jnp.ones((1, 3)))
    Array([3.], dtype=float32)
    """
    def first_of_two(*rows):  # leading axis 1 -> 2 (the row and its copy) -> 1
        twice = jax.tree.map(lambda x: jnp.concatenate([x, x]), rows)
        return jax.tree.map(lambda y: y[:1], jax.vmap(f)(*twice))

    return _vmap_unless_one(f, first_of_two)


def zeros_of(f: Callable[..., Any]) -> Callable[..., Any]:
    """``otherwise`` for :func:`where_some` when the caller selects those rows away:
    ``f``'s result shapes and dtypes, all zeros, computing nothing of ``f``.

    >>> zeros_of(lambda x: (x, x.sum()))(jax.numpy.ones(3))
    (Array([0., 0., 0.], dtype=float32), Array(0., dtype=float32))
    """
    def zeros(*args):
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(f, *args))

    return zeros
