"""Arguments checked before anything is traced: static sizes and PRNG keys.

A size (a depth, a capacity, a count) fixes array shapes, so it must be a Python int
when a function is called: a NumPy integer is taken as the int it holds, a traced
value is refused with a line that says so. A key must be one PRNG key; under ``vmap``
or ``jit`` its shape and dtype are known, so a batch of keys or a seed in its place is
refused there too.

>>> static_int("depth", np.int64(3), 0)
3
>>> static_int("depth", -1, 0)
Traceback (most recent call last):
...
ValueError: depth=-1 is invalid: must be an int >= 0
"""

from __future__ import annotations

import jax
import numpy as np


def static_int(name: str, value, lo: int, hi: int | None = None) -> int:
    """``value`` as a Python int in ``[lo, hi]`` (``hi`` None: no upper bound).

    Raises:
      ValueError: naming ``name`` and ``value``: not an int (bools refused), traced, or
        out of range.
    """
    allowed = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
    if isinstance(value, jax.core.Tracer):
        raise ValueError(f"{name}={value!r} is invalid: it sets array shapes, so it must be "
                         f"a static Python int {allowed}, not a traced value (pass it as "
                         "a static argument of jit, or outside the traced function)")
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name}={value!r} is invalid: must be an int {allowed}")
    v = int(value)
    if v < lo or (hi is not None and v > hi):
        raise ValueError(f"{name}={v!r} is invalid: must be an int {allowed}")
    return v


def is_one_key(key) -> bool:
    """Whether ``key`` is one PRNG key: a typed key ``[]`` (``jax.random.key``) or a raw
    ``uint32 [2]`` one (``jax.random.PRNGKey``), concrete or traced."""
    shape, dtype = getattr(key, "shape", None), getattr(key, "dtype", None)
    if shape is None or dtype is None:
        return False
    if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return tuple(shape) == ()
    return dtype == np.uint32 and tuple(shape) == (2,)


def short(value, limit: int = 60) -> str:
    """``repr(value)`` on one line (an array's rows joined), cut to ``limit`` characters,
    for an error message.

    >>> short(np.zeros((2, 2)))
    'array([[0., 0.], [0., 0.]])'
    """
    text = " ".join(repr(value).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
