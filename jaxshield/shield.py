"""The shield's decision: which action to take, or where to go when none is safe.

Given the look-ahead mask, the current state's banned actions and the Q-values, one
agent decision is:

1. ``allowed = admissible & ~banned``.
2. If some action is allowed: ε-greedy on Q restricted to ``allowed``.
3. Else (a *dead end*), by mode: ``"backtrack"`` returns to a visited state at least
   ``thresh`` steps back (:func:`jaxshield.memory.backtrack`), or resets when the history
   is too short; ``"reset"`` reverts to an initial state; ``"mask"`` takes the unshielded
   choice anyway; ``"none"`` never looks ahead, so never meets a dead end.

The random numbers drawn do not depend on the mode, so with nothing unsafe every mode
takes exactly the actions of ``"none"``. They are drawn once per decision
(:func:`exploration`) and serve both the shielded choice and the unshielded one that
tells whether the shield intervened.

>>> import jax, jax.numpy as jnp
>>> d = decide("backtrack", jax.random.key(0), jnp.array([1.0, 2.0]),
...            admissible=jnp.array([True, False]), banned=jnp.array([False, False]),
...            epsilon=0.0, can_backtrack=True)
>>> int(d.action), bool(d.intervention), bool(d.dead_end)
(0, True, False)
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from jaxshield.catalog import SHIELD_MODES


@struct.dataclass
class Decision:
    """What one decision does: every field a scalar ``[]`` (``action`` int32, the others
    bool); under ``vmap`` over ``S`` seeds, ``[S]``. Exactly one of ``step``,
    ``backtrack`` and ``reset`` is true.

    >>> import jax, jax.numpy as jnp
    >>> d = decide("mask", jax.random.key(0), jnp.array([1.0, 2.0]), admissible=jnp.zeros(2, bool),
    ...            banned=jnp.zeros(2, bool), epsilon=0.0, can_backtrack=False)
    >>> int(d.action), bool(d.step), bool(d.dead_end), bool(d.intervention)  # greedy anyway
    (1, True, True, False)
    """

    action: jax.Array  # int32 [], the action for the real step (when ``step``)
    step: jax.Array  # bool [], take a real environment step
    backtrack: jax.Array  # bool [], return to a visited state
    reset: jax.Array  # bool [], revert to an initial state
    dead_end: jax.Array  # bool [], no allowed action
    intervention: jax.Array  # bool [], the shield changed the agent's choice


@struct.dataclass
class Exploration:
    """The random numbers of one ε-greedy choice, drawn once per decision."""

    explore: jax.Array  # bool []: take the uniform choice instead of the greedy one
    noise: jax.Array  # float32 [A]: Gumbel noise, whose argmax is a uniform action


def exploration(key: jax.Array, num_actions: int, epsilon) -> Exploration:
    """Draw one decision's :class:`Exploration` from ``key`` (split into explore, pick).

    The uniform choice among the allowed actions is the Gumbel-max sample of
    ``jax.random.categorical`` with logits ``0`` on them and ``-inf`` elsewhere, so its
    noise does not depend on which actions are allowed: one draw serves the shielded
    choice and the unshielded one.
    """
    k_explore, k_pick = jax.random.split(key)
    return Exploration(explore=jax.random.uniform(k_explore) < epsilon,
                       noise=jax.random.gumbel(k_pick, (num_actions,)))


def choose(draw: Exploration, q: jax.Array, allowed: jax.Array) -> jax.Array:
    """ε-greedy over the ``allowed`` actions with the random numbers ``draw``:
    ``q [A], allowed bool [A] -> int32 []`` (a uniform allowed action when
    ``draw.explore``, else the allowed argmax of ``q``)."""
    greedy = jnp.argmax(jnp.where(allowed, q, -jnp.inf))
    uniform = jnp.argmax(draw.noise + jnp.where(allowed, 0.0, -jnp.inf))
    return jnp.where(draw.explore, uniform, greedy).astype(jnp.int32)


def _check_vectors(q: jax.Array, **masks: jax.Array) -> None:
    """``q [A]`` and each mask ``bool [A]``, at trace time (shapes and dtypes are static).

    Raises:
      ValueError: naming the argument of another rank, length or dtype.
    """
    shape = getattr(q, "shape", None)  # a list (of tracers, under jit) has none
    if shape is None or len(shape) != 1:
        raise ValueError(f"q of shape {shape} is invalid: must be an array [A], one value "
                         "per action (vmap for a batch)")
    for name, mask in masks.items():
        got = (getattr(mask, "shape", None), getattr(mask, "dtype", None))
        if got != (shape, jnp.bool_):
            raise ValueError(f"{name} of shape {got[0]} and dtype {got[1]} is invalid: "
                             f"must be an array bool {list(shape)}, one flag per action, "
                             "as q")


@jax.jit
def epsilon_greedy(key: jax.Array, q: jax.Array, allowed: jax.Array, epsilon) -> jax.Array:
    """ε-greedy over the ``allowed`` actions: ``q [A], allowed bool [A] -> int32 []``.

    With probability ε a uniform allowed action (``jax.random.categorical``'s sample),
    else the allowed argmax of ``q``. With every action allowed it is the plain
    ε-greedy choice, for the same key.

    >>> q = jnp.array([1.0, 2.0, 0.0])
    >>> int(epsilon_greedy(jax.random.key(0), q, jnp.array([True, False, True]), 0.0))
    0
    """
    _check_vectors(q=q, allowed=allowed)
    return choose(exploration(key, q.shape[0], epsilon), q, allowed)


def decide(
    mode: str,
    key: jax.Array,
    q: jax.Array,
    admissible: jax.Array,
    banned: jax.Array,
    epsilon: float | jax.Array,
    can_backtrack: bool | jax.Array,
) -> Decision:
    """One shield decision (module doc). ``mode`` is static (checked before it is hashed
    as the jitted decision's static argument).

    Args:
      mode: one of :data:`SHIELD_MODES`.
      key: PRNG key for the ε-greedy choice.
      q: ``[A]`` Q-values of the current observation.
      admissible: ``bool [A]`` from the look-ahead (ignored by ``"none"``).
      banned: ``bool [A]`` actions banned at this state by earlier backtracks.
      epsilon: ``float []`` exploration rate.
      can_backtrack: ``bool []``: the history holds at least ``thresh`` states and the
        episode's backtrack budget is not spent.

    Returns:
      A :class:`Decision` of scalars.

    Raises:
      ValueError: an unknown ``mode``, or ``q``, ``admissible`` or ``banned`` not of
        shape ``[A]`` (the masks bool).

    A dead end (every admissible action banned) with a history to return to:

    >>> import jax, jax.numpy as jnp
    >>> d = decide("backtrack", jax.random.key(0), jnp.array([1.0, 2.0]),
    ...            admissible=jnp.array([False, True]), banned=jnp.array([False, True]),
    ...            epsilon=0.1, can_backtrack=True)
    >>> bool(d.dead_end), bool(d.backtrack), bool(d.step), bool(d.reset)
    (True, True, False, False)
    """
    if not isinstance(mode, str) or mode not in SHIELD_MODES:
        raise ValueError(f"shield mode {mode!r} unknown; allowed: {', '.join(SHIELD_MODES)}")
    return _decide(mode, key, q, admissible, banned, epsilon, can_backtrack)


@functools.partial(jax.jit, static_argnames="mode")
def _decide(mode, key, q, admissible, banned, epsilon, can_backtrack) -> Decision:
    """:func:`decide`, its ``mode`` checked."""
    _check_vectors(q=q, admissible=admissible, banned=banned)
    draw = exploration(key, q.shape[0], epsilon)  # one draw for both choices
    free = choose(draw, q, jnp.ones_like(admissible, bool))
    no = jnp.zeros((), bool)
    if mode == "none":
        return Decision(free, jnp.ones((), bool), no, no, no, no)

    allowed = admissible & ~banned
    dead_end = ~jnp.any(allowed)
    shielded = choose(draw, q, allowed)
    if mode == "mask":
        action = jnp.where(dead_end, free, shielded)
        return Decision(action, jnp.ones((), bool), no, no, dead_end, action != free)
    intervention = ~dead_end & (shielded != free)
    if mode == "reset":
        return Decision(shielded, ~dead_end, no, dead_end, dead_end, intervention)
    back = dead_end & can_backtrack
    return Decision(shielded, ~dead_end, back, dead_end & ~back, dead_end, intervention)
