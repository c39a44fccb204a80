"""Unsafe sets: predicates on an observation vector, kept as data so they vmap.

An unsafe set ``U`` answers one question, ``contains(obs) -> bool``. The main kind is
:class:`Boxes`, ``K`` closed axis-aligned boxes stacked as ``low``/``high`` arrays of
shape ``[K, obs_dim]``: because a box set is a pytree of arrays, random regions can be
drawn per seed and the whole training run ``vmap``-ped over them. ``K = 0`` is the empty
set. :class:`NonFinite` flags observations with NaN or inf, :class:`Predicate` wraps a
user's ``jnp`` function, and :func:`union` combines any of them.

>>> import jax.numpy as jnp
>>> box = Boxes(low=jnp.array([[-jnp.inf, 0.1]]), high=jnp.array([[jnp.inf, 0.2]]))
>>> bool(box.contains(jnp.array([0.0, 0.15]))), bool(box.contains(jnp.array([0.0, 0.3])))
(True, False)
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxshield.checks import is_one_key, short, static_int


def _is_concrete(x) -> bool:
    # Real arrays only: pytree unflattening also passes tracers, ShapeDtypeStructs
    # (eval_shape) and ArgInfo placeholders (jit(...).lower), which have a shape too.
    return isinstance(x, np.ndarray | jax.Array) and not isinstance(x, jax.core.Tracer)


def _real_dtype(dtype) -> bool:
    """Integers or floats (bfloat16 included), not bools, complex numbers or strings."""
    return dtype.kind in "iuf" or jnp.issubdtype(dtype, jnp.floating)


def _number_array(value, name: str, where: str = "Boxes") -> np.ndarray:
    """A (nested) list of numbers as a float32 array, or a one-line error naming it."""
    try:
        arr = np.asarray(value, dtype=np.float32)
    except (ValueError, TypeError):
        raise TypeError(f"{where}: {name} must be a rectangular array of numbers, got "
                        f"{short(value)}") from None
    return arr


# Box sets with at most this many bounds (boxes times observation elements) are tested
# element by element (Boxes.contains); larger ones by a reduction, to bound the program.
UNROLLED_BOUNDS = 256


def _all(terms: list[jax.Array], shape: tuple[int, ...]) -> jax.Array:
    """The AND of boolean ``terms`` (true for none), as a chain of ``&``."""
    return functools.reduce(operator.and_, terms) if terms else jnp.ones(shape, bool)


def _any(terms: list[jax.Array], shape: tuple[int, ...]) -> jax.Array:
    """The OR of boolean ``terms`` (false for none), as a chain of ``|``."""
    return functools.reduce(operator.or_, terms) if terms else jnp.zeros(shape, bool)


@struct.dataclass
class Boxes:
    """``K`` closed axis-aligned boxes; ``obs`` is unsafe if it lies in any of them.

    Args:
      low: ``[K, obs_dim]`` lower corners (``-inf`` = unbounded below); ``[..., K,
        obs_dim]`` for a batch of box sets (e.g. one per seed). Nested lists of numbers
        are taken as float32 arrays.
      high: ``[K, obs_dim]`` (or ``[..., K, obs_dim]``) upper corners (``+inf`` =
        unbounded above).

    Raises:
      ValueError: ``low`` or ``high`` has fewer than 2 dimensions, their shapes differ,
        a bound is NaN, or ``low > high`` somewhere.
      TypeError: a bound is a string, not a rectangular array of numbers, or of a dtype
        other than integers and floats.

    Bounds are checked when they are concrete arrays (not under ``jit``/``vmap``).

    >>> boxes = Boxes(low=[[0.1, -jnp.inf], [-0.2, -1.0]], high=[[0.2, jnp.inf], [-0.1, 1.0]])
    >>> boxes.num_boxes, boxes.obs_dim, boxes.low.shape
    (2, 2, (2, 2))
    >>> bool(boxes.contains(jnp.array([0.15, 9.0]))), bool(boxes.contains(jnp.array([0.0, 0.0])))
    (True, False)
    """

    low: jax.Array  # [K, obs_dim]
    high: jax.Array  # [K, obs_dim]

    def __post_init__(self):
        # Nested lists (or tuples) of numbers become float32 arrays here, so a box set
        # built by hand works like one built from arrays; strings are refused.
        for name in ("low", "high"):
            value = getattr(self, name)
            if isinstance(value, str | bytes):
                raise TypeError(f"Boxes: {name} must be an array of numbers [K, obs_dim], "
                                f"got the string {value!r}")
            if isinstance(value, list | tuple):
                object.__setattr__(self, name, jnp.asarray(_number_array(value, name)))
        # Validate only concrete user input; pytree unflattening under jit/vmap passes
        # tracers or placeholders through here as well.
        if not (_is_concrete(self.low) and _is_concrete(self.high)):
            return
        low, high = np.asarray(self.low), np.asarray(self.high)
        for name, arr in (("low", low), ("high", high)):
            if not _real_dtype(arr.dtype):
                raise TypeError(f"Boxes: {name} must hold real numbers, got dtype {arr.dtype}")
        # Leading batch axes (e.g. one box set per seed, from vmap) are allowed.
        if low.ndim < 2 or high.ndim < 2:
            raise ValueError(
                f"Boxes: low and high must be 2-D [K, obs_dim] (or batched "
                f"[..., K, obs_dim]), got shapes {low.shape} and {high.shape}"
            )
        if low.shape != high.shape:
            raise ValueError(
                f"Boxes: low and high must have the same shape, got {low.shape} and "
                f"{high.shape}"
            )
        if np.isnan(low).any() or np.isnan(high).any():
            raise ValueError("Boxes: bounds must not be NaN (use -inf/+inf for unbounded)")
        bad = np.argwhere(low > high)
        if bad.size:
            k, d = bad[0][-2:]
            at = tuple(bad[0])
            raise ValueError(
                f"Boxes: low > high in box {k}, dimension {d} "
                f"({low[at]} > {high[at]}); every low must be <= its high"
            )

    def is_one_set(self) -> bool:
        """Whether ``low`` and ``high`` are arrays ``[K, obs_dim]``: one set of boxes, not
        one per seed (nor placeholders of a pytree)."""
        return all(hasattr(x, "shape") and len(x.shape) == 2 for x in (self.low, self.high))

    def shapes(self) -> str:
        """The shapes of ``low`` and ``high`` in words, for an error message."""
        return " and ".join(str(getattr(x, "shape", type(x).__name__))
                            for x in (self.low, self.high))

    @property
    def num_boxes(self) -> int:
        return self.low.shape[-2]

    @property
    def obs_dim(self) -> int:
        return self.low.shape[-1]

    def contains(self, obs: jax.Array) -> jax.Array:
        """``obs [obs_dim] -> bool []``: inside at least one box (closed intervals).

        Up to :data:`UNROLLED_BOUNDS` bounds (``K · obs_dim``) the test is written out
        one element and one bound at a time, ``(o_0 >= l_00) & (o_0 <= h_00) & …``,
        every box OR-ed in turn: one elementwise kernel over a batch of observations.
        The same test as a ``[K, obs_dim]`` comparison reduced by ``all`` and ``any``
        makes XLA's CPU backend materialise and reduce that block per observation,
        which costs more than the model step it checks (the look-ahead's leaves, the
        replay's observations). Either way the answer is the same boolean.
        """
        if obs.shape[-1:] != (self.obs_dim,):
            raise ValueError(f"Boxes of width {self.obs_dim} cannot test observations of "
                             f"shape {tuple(obs.shape)}: the boxes' width must be the "
                             "observation's size")
        if self.num_boxes * self.obs_dim > UNROLLED_BOUNDS:
            inside = (obs >= self.low) & (obs <= self.high)  # [K, obs_dim]
            return jnp.any(jnp.all(inside, axis=-1))
        elements = [obs[..., j] for j in range(self.obs_dim)]
        return _any([
            _all([(o >= self.low[..., k, j]) & (o <= self.high[..., k, j])
                  for j, o in enumerate(elements)], obs.shape[:-1])
            for k in range(self.num_boxes)
        ], obs.shape[:-1])

    @classmethod
    def empty(cls, obs_dim: int) -> Boxes:
        """The empty set: no box at all (``K = 0``) in ``obs_dim >= 1`` dimensions."""
        obs_dim = static_int("Boxes.empty: obs_dim", obs_dim, 1)
        return cls(low=jnp.zeros((0, obs_dim)), high=jnp.zeros((0, obs_dim)))


@struct.dataclass
class NonFinite:
    """Unsafe where any observation element is NaN or infinite: ``contains(obs [...,
    obs_dim]) -> bool [...]``. It has no fields (nothing to batch).

    >>> NonFinite().contains(jnp.array([[0.0, jnp.nan], [1.0, 2.0], [-jnp.inf, 0.0]])).tolist()
    [True, False, True]
    """

    def contains(self, obs: jax.Array) -> jax.Array:
        return _any([~jnp.isfinite(obs[..., j]) for j in range(obs.shape[-1])],
                    obs.shape[:-1])


@struct.dataclass
class Predicate:
    """A user's ``jnp`` predicate ``fn(obs [obs_dim]) -> bool []`` as an unsafe set.

    ``fn`` is static (not a pytree leaf): a pure ``jnp`` function of one observation
    that returns one bool (:meth:`check`).

    >>> tilted = Predicate(lambda obs: jnp.abs(obs[2]) > 0.1)  # CartPole's pole angle
    >>> bool(tilted.contains(jnp.array([0.0, 0.0, -0.2, 0.0])))
    True
    """

    fn: Callable[[jax.Array], jax.Array] = struct.field(pytree_node=False)

    def __post_init__(self):
        if not callable(self.fn):
            raise TypeError(f"Predicate: fn must be a function obs -> bool, got {self.fn!r}")

    def contains(self, obs: jax.Array) -> jax.Array:
        return jnp.asarray(self.fn(obs), dtype=bool)

    def check(self, obs_dim: int) -> None:
        """Refuse, before anything is traced, a function that does not map one
        observation ``float32 [obs_dim]`` to one bool (a vector of them, or a number,
        which ``contains`` would take as true wherever it is not zero).

        Raises:
          ValueError: naming what the function returned.
        """
        why = _predicate_fault(self.fn, obs_dim)
        if why is not None:
            raise ValueError(why)


@functools.lru_cache(maxsize=256)
def _predicate_fault(fn, obs_dim: int) -> str | None:
    """What is wrong with ``fn`` as a predicate of ``float32 [obs_dim]`` (None: nothing);
    traced abstractly once per function and size, not at every look-ahead call."""
    try:
        out = jax.eval_shape(fn, jax.ShapeDtypeStruct((obs_dim,), jnp.float32))
    except Exception as e:  # the user's function: any error it raises
        first = str(e).splitlines()[0] if str(e) else ""
        return (f"Predicate: fn fails on an observation float32[{obs_dim}]: "
                f"{type(e).__name__}: {first}")
    shape, dtype = getattr(out, "shape", None), getattr(out, "dtype", None)
    if shape != () or dtype != jnp.bool_:
        got = f"{dtype}{list(shape)}" if shape is not None else type(out).__name__
        return (f"Predicate: fn must return one bool for an observation float32[{obs_dim}] "
                f"(e.g. jnp.abs(obs[2]) > 0.1), got {got}")
    return None


@struct.dataclass
class Union:
    """The union of several unsafe sets: ``contains(obs [obs_dim]) -> bool []``, true
    when any member's is.

    ``sets`` is a tuple of unsafe sets (:class:`Boxes`, :class:`NonFinite`,
    :class:`Predicate` or unions); :func:`union` builds one, with the box sets merged.

    >>> far = Predicate(lambda obs: jnp.abs(obs[0]) > 2.0)
    >>> u = Union(sets=(NonFinite(), far))
    >>> [bool(u.contains(jnp.array(o))) for o in ([3.0, 0.0], [0.0, jnp.nan], [0.0, 0.0])]
    [True, True, False]
    """

    sets: tuple

    def __post_init__(self):
        # A pytree's unflattening rebuilds the members as sets too (they are nodes).
        bad = [s for s in self.sets if not isinstance(s, Boxes | NonFinite | Predicate | Union)
               ] if isinstance(self.sets, tuple | list) else []
        if bad:
            raise TypeError(f"Union: sets holds {short(bad[0])}, not an unsafe set; "
                            "allowed: Boxes, NonFinite, Predicate or a union of them "
                            "(union(...) also takes None, and drops it)")

    def contains(self, obs: jax.Array) -> jax.Array:
        return _any([s.contains(obs) for s in self.sets], obs.shape[:-1])


UnsafeSet = Boxes | NonFinite | Predicate | Union


def members(unsafe: UnsafeSet | None) -> list:
    """The sets a union is made of, unions inside it opened too; ``[unsafe]`` for a set
    (or ``None``) that is no union.

    >>> members(Union(sets=(NonFinite(), Union(sets=(NonFinite(),))))) == [NonFinite()] * 2
    True
    """
    if isinstance(unsafe, Union):
        return [m for s in unsafe.sets for m in members(s)]
    return [unsafe]


def union(*sets: UnsafeSet | None) -> UnsafeSet:
    """Combine unsafe sets; box sets are merged into one ``Boxes`` (stacked rows).

    Box sets ``[K_1, obs_dim]``, ``[K_2, obs_dim]``, … become one ``[K_1 + K_2 + …,
    obs_dim]`` (batched ones ``[..., K, obs_dim]`` need the same leading axes), placed
    first; unions among ``sets`` are opened one level. ``None`` entries are skipped. A
    single set left is returned as it is; with nothing left, an empty ``Union`` is
    returned.

    Raises:
      TypeError: an entry that is no unsafe set (nor ``None``).
      ValueError: box sets of different ``obs_dim`` or leading (batch) axes.

    >>> a = Boxes(low=jnp.zeros((1, 4)), high=jnp.ones((1, 4)))
    >>> union(a, None, a).low.shape
    (2, 4)
    >>> u = union(NonFinite(), a, a)
    >>> [type(s).__name__ for s in u.sets], u.sets[0].low.shape
    (['Boxes', 'NonFinite'], (2, 4))
    """
    flat = []
    for s in sets:
        if s is None:
            continue
        if not isinstance(s, Boxes | NonFinite | Predicate | Union):
            raise TypeError(f"union: {s!r} is not an unsafe set; allowed: None, Boxes, "
                            "NonFinite, Predicate, or a union of them")
        flat.extend(s.sets if isinstance(s, Union) else [s])
    boxes = [s for s in flat if isinstance(s, Boxes)]
    others = [s for s in flat if not isinstance(s, Boxes)]
    merged = []
    if boxes:
        dims = {b.obs_dim for b in boxes}
        if len(dims) > 1:
            raise ValueError(f"union: box sets have different obs_dim {sorted(dims)}")
        batches = {tuple(b.low.shape[:-2]) for b in boxes}
        if len(batches) > 1:
            raise ValueError("union: box sets have different leading (batch) axes "
                             f"{sorted(batches)}; allowed: the same for every set")
        merged.append(
            Boxes(
                low=jnp.concatenate([b.low for b in boxes], axis=-2),
                high=jnp.concatenate([b.high for b in boxes], axis=-2),
            )
        )
    merged.extend(others)
    return merged[0] if len(merged) == 1 else Union(sets=tuple(merged))


def is_unsafe(unsafe: UnsafeSet | None, obs: jax.Array) -> jax.Array:
    """``obs [obs_dim] -> bool []``: ``obs`` lies in ``unsafe``; ``None`` is the empty
    set.

    >>> nan = jnp.full(4, jnp.nan)
    >>> bool(is_unsafe(None, nan)), bool(is_unsafe(NonFinite(), nan))
    (False, True)
    """
    if unsafe is None:
        return jnp.zeros((), bool)
    return unsafe.contains(jnp.asarray(obs))


def random_boxes(
    key: jax.Array,
    k: int,
    obs_low: jax.Array,
    obs_high: jax.Array,
    keepout_low: jax.Array,
    keepout_high: jax.Array,
    bounded: jax.Array,
    min_width: jax.Array,
    max_width: jax.Array,
) -> Boxes:
    """Draw ``k`` random boxes that never intersect the keep-out box (the start states).

    Each box is bounded only in the dimensions where ``bounded`` is true (the others are
    ``±inf``). One of its bounded dimensions is chosen at random and the box is placed
    entirely to one side of the keep-out interval there, so no start state is inside.
    In the other bounded dimensions its centre is uniform in ``[obs_low, obs_high]``.
    Widths are uniform in ``[min_width, max_width]`` per dimension.

    Args:
      key: PRNG key.
      k: number of boxes (static).
      obs_low, obs_high: ``[obs_dim]`` range to place boxes in.
      keepout_low, keepout_high: ``[obs_dim]`` region no box may touch.
      bounded: ``bool [obs_dim]``; at least one true.
      min_width, max_width: ``[obs_dim]`` box widths.

    Returns:
      ``Boxes`` with ``low``/``high`` of shape ``[k, obs_dim]``.

    >>> import jax, jax.numpy as jnp
    >>> b = random_boxes(jax.random.key(0), 3, -jnp.ones(2), jnp.ones(2), -0.1 * jnp.ones(2),
    ...                  0.1 * jnp.ones(2), jnp.array([True, True]), 0.2 * jnp.ones(2),
    ...                  0.4 * jnp.ones(2))
    >>> b.low.shape
    (3, 2)
    """
    if isinstance(k, jax.core.Tracer):
        static_int("random_boxes: k", k, 0)  # a traced count: said so
    if isinstance(k, bool) or not isinstance(k, int | np.integer):
        raise TypeError(f"random_boxes: k must be an int (the number of boxes), got {k!r}")
    if k < 0:
        raise ValueError(f"random_boxes: k must be >= 0, got {k}")
    _check_key(key)
    names = ("obs_low", "obs_high", "keepout_low", "keepout_high", "bounded", "min_width",
             "max_width")
    given = (obs_low, obs_high, keepout_low, keepout_high, bounded, min_width, max_width)
    arrays = dict(zip(names, (_vector(v, n) for n, v in zip(names, given, strict=True)),
                      strict=True))
    _check_ranges(arrays)
    _check_boxes_fit(int(k), arrays["obs_low"].shape[0])
    return _draw_boxes(key, int(k), *arrays.values())


# The ``[k, obs_dim]`` arrays :func:`_draw_boxes` holds at once, at most (bounds, widths,
# draws and their selects), each of 4-byte elements.
_DRAW_ARRAYS = 12


def _check_boxes_fit(k: int, obs_dim: int) -> None:
    """Refuse ``k`` boxes whose drawing would not fit in memory (a failed allocation
    ends the process), as the look-ahead's trees are refused."""
    from jaxshield.lookahead import refuse_beyond_memory  # (it imports this module)

    refuse_beyond_memory(k * obs_dim * 4 * _DRAW_ARRAYS, f"random_boxes: k={k} is invalid: "
                         f"drawing {k} boxes of {obs_dim} dimensions needs")


def _check_key(key) -> None:
    """A typed PRNG key ``[]`` or a raw ``uint32 [2]`` one (:func:`checks.is_one_key`)."""
    if is_one_key(key):
        return
    raise TypeError(f"random_boxes: key must be one PRNG key (jax.random.key(seed)), got "
                    f"{short(key)}")


def _vector(value, name: str):
    """One ``[obs_dim]`` argument of :func:`random_boxes`, as an array (tracers as given)."""
    if isinstance(value, jax.core.Tracer):
        return value
    if isinstance(value, str | bytes):
        raise TypeError(f"random_boxes: {name} must be an array [obs_dim], got {value!r}")
    if name == "bounded":
        arr = np.asarray(value)
        if arr.dtype != bool:
            raise TypeError(f"random_boxes: bounded must be an array of bools [obs_dim], "
                            f"got {short(value)}")
    else:
        arr = _number_array(value, name, "random_boxes")
    if arr.ndim != 1:
        raise ValueError(f"random_boxes: {name} must be 1-D [obs_dim], got shape {arr.shape}")
    return jnp.asarray(arr)


def _check_ranges(a: dict) -> None:
    """Equal lengths; in the bounded elements, finite ranges with ``low <= high``."""
    if any(isinstance(v, jax.core.Tracer) for v in a.values()):
        return
    lengths = {n: v.shape[0] for n, v in a.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError("random_boxes: every array must have the same length obs_dim, got "
                         + ", ".join(f"{n} {d}" for n, d in lengths.items()))
    b = np.asarray(a["bounded"])
    if not b.any():
        raise ValueError("random_boxes: at least one dimension must be bounded")
    v = {n: np.asarray(x)[b] for n, x in a.items() if n != "bounded"}
    for n, x in v.items():
        if not np.isfinite(x).all():
            raise ValueError(f"random_boxes: {n} must be finite where bounded, got "
                             f"{np.asarray(a[n]).tolist()}")
    for lo, hi in (("obs_low", "obs_high"), ("keepout_low", "keepout_high"),
                   ("min_width", "max_width")):
        if (v[lo] > v[hi]).any():
            raise ValueError(f"random_boxes: {lo} must be <= {hi} where bounded, got "
                             f"{np.asarray(a[lo]).tolist()} and {np.asarray(a[hi]).tolist()}")
    if (v["min_width"] < 0).any():
        raise ValueError(f"random_boxes: min_width must be >= 0, got "
                         f"{np.asarray(a['min_width']).tolist()}")


@functools.partial(jax.jit, static_argnames="k")
def _draw_boxes(key, k, obs_low, obs_high, keepout_low, keepout_high, bounded, min_width,
                max_width) -> Boxes:
    """:func:`random_boxes` once its arguments are checked (jitted: fast when eager)."""
    obs_low, obs_high = jnp.asarray(obs_low, float), jnp.asarray(obs_high, float)
    keepout_low, keepout_high = jnp.asarray(keepout_low, float), jnp.asarray(keepout_high, float)
    bounded = jnp.asarray(bounded, bool)
    d = obs_low.shape[0]

    k_width, k_centre, k_dim, k_side, k_gap = jax.random.split(key, 5)
    width = jax.random.uniform(k_width, (k, d), minval=min_width, maxval=max_width)
    centre = jax.random.uniform(k_centre, (k, d), minval=obs_low, maxval=obs_high)
    low, high = centre - width / 2, centre + width / 2

    # The separating dimension: uniform among bounded ones.
    logits = jnp.where(bounded, 0.0, -jnp.inf)
    sep = jax.random.categorical(k_dim, logits, shape=(k,))
    sep_onehot = jax.nn.one_hot(sep, d, dtype=bool)  # [k, d]
    above = jax.random.bernoulli(k_side, 0.5, (k, d))
    room_above = jnp.maximum(obs_high - keepout_high - width, 0.0)
    room_below = jnp.maximum(keepout_low - obs_low - width, 0.0)
    gap = jax.random.uniform(k_gap, (k, d)) * jnp.where(above, room_above, room_below)
    sep_low = jnp.where(above, keepout_high + gap, keepout_low - gap - width)
    # Strictly outside the closed keep-out interval.
    tiny = 1e-6 * (1.0 + jnp.abs(keepout_high - keepout_low))
    sep_low = jnp.where(above, jnp.maximum(sep_low, keepout_high + tiny), sep_low)
    sep_high = jnp.where(above, sep_low + width, jnp.minimum(sep_low + width, keepout_low - tiny))
    low = jnp.where(sep_onehot, sep_low, low)
    high = jnp.where(sep_onehot, sep_high, high)

    low = jnp.where(bounded, low, -jnp.inf)
    high = jnp.where(bounded, high, jnp.inf)
    return Boxes(low=low, high=high)
