"""What the training loop remembers, and how a backtrack rewinds it.

Two rings (:mod:`jaxshield.ring`) hold the loop's memory: the **history**, the last
``memory`` states visited in the current episode (:class:`Visit`: the state, what the
agent saw, the action taken and the actions banned there), and the **replay**, the
DQN's transitions (:class:`Transition`). A visit records the replay's write position
before its own transition was pushed, so returning to it can drop from the replay
everything pushed since: :func:`backtrack` moves both rings' write pointers back and
touches no storage.

>>> import jax, jax.numpy as jnp
>>> from jaxshield import ring
>>> v = Visit(state=jnp.zeros(2), obs=jnp.zeros(2), action=jnp.int32(1),
...           banned=jnp.zeros(2, bool), replay_pos=jnp.int32(0))
>>> history = ring.init(v, 8)
>>> for i in range(5):
...     history = ring.push(history, v.replace(replay_pos=jnp.int32(i)))
>>> replay = ring.init(Transition(obs=jnp.zeros(2), action=jnp.int32(0),
...     reward=jnp.float32(0), next_obs=jnp.zeros(2), done=jnp.bool_(False)), 8)
>>> replay = replay.replace(pos=jnp.int32(5), size=jnp.int32(5))
>>> visit, age, history, replay, penalty = backtrack(jax.random.key(0), history, replay,
...                                                  thresh=2, fail_reward=-1.0)
>>> int(history.size) == 5 - int(age), int(replay.size) == int(visit.replay_pos)
(True, True)
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxshield import ring
from jaxshield.checks import static_int


@struct.dataclass
class Transition:
    """One replay entry: ``obs``, ``next_obs`` ``[obs_dim]`` and ``action`` int32,
    ``reward`` float32, ``done`` bool, each ``[]``; in the replay ring (``buffer_size``
    entries) every field has a leading ``[buffer_size]`` axis.

    >>> import jax.numpy as jnp
    >>> t = Transition(obs=jnp.zeros(4), action=jnp.int32(1), reward=jnp.float32(1.0),
    ...                next_obs=jnp.ones(4), done=jnp.bool_(False))
    >>> ring.init(t, 100).data.next_obs.shape, ring.init(t, 100).data.done.shape
    ((100, 4), (100,))
    """

    obs: jax.Array  # [obs_dim] what the agent saw (finite)
    action: jax.Array  # int32 []
    reward: jax.Array  # float32 []
    next_obs: jax.Array  # [obs_dim] (finite; zeros where the agent saw NaN)
    done: jax.Array  # bool [], no bootstrap from next_obs


@struct.dataclass
class Visit:
    """One history entry: a visited state, what was done there, what is banned there.

    ``state`` is one gymnax ``EnvState`` (unbatched leaves), ``obs`` ``[obs_dim]``,
    ``action`` and ``replay_pos`` int32 ``[]``, ``banned`` ``bool [A]`` and
    ``episode_return`` float32 ``[]``; in the history ring (``Config.memory`` entries)
    every field has a leading ``[memory]`` axis.

    >>> import jax.numpy as jnp
    >>> state = {"theta": jnp.float32(0.0)}  # any pytree; in a run, a CartPole EnvState
    >>> v = Visit(state=state, obs=jnp.zeros(4), action=jnp.int32(0), banned=jnp.zeros(2, bool),
    ...           replay_pos=jnp.int32(0), episode_return=jnp.float32(0.0))
    >>> ring.init(v, 32).data.state["theta"].shape, ring.init(v, 32).data.banned.shape
    ((32,), (32, 2))
    """

    state: Any  # gymnax EnvState
    obs: jax.Array  # [obs_dim] the agent's observation of it
    action: jax.Array  # int32 [] the action taken from it
    banned: jax.Array  # bool [A] actions banned there when it was left
    replay_pos: jax.Array  # int32 [] the replay's write position before its transition
    episode_return: jax.Array = 0.0  # float32 [] the episode's return on arrival here


def backtrack_age(key: jax.Array, size: jax.Array, thresh: int) -> jax.Array:
    """An age uniform in ``[thresh, size]`` (``size >= thresh`` is the caller's check)."""
    return jax.random.randint(key, (), thresh, jnp.maximum(size, thresh) + 1)


@functools.partial(jax.jit, static_argnames="thresh")
def backtrack(
    key: jax.Array, history: ring.Ring, replay: ring.Ring, thresh: int,
    fail_reward: float | jax.Array,
) -> tuple[Visit, jax.Array, ring.Ring, ring.Ring, Transition]:
    """Return to a visited state chosen uniformly at least ``thresh`` steps back.

    The state of age ``k`` is taken from the history; it and everything newer are
    dropped from the history, and every replay entry pushed since it was visited is
    dropped from the replay (both by moving the write pointer back). The caller
    restores the environment to ``visit.state`` with ``banned = visit.banned`` plus
    ``visit.action``, and pushes ``penalty`` so that ``Q(s_-k, a_-k)`` is recalculated.

    Args:
      key: PRNG key for the age.
      history: the ring of :class:`Visit` entries, at least ``thresh`` of them stored
        (the caller's check).
      replay: the ring of :class:`Transition` entries.
      thresh: the least age, a static int in ``[1, history.capacity]``.
      fail_reward: ``float []``, the penalty's reward.

    Returns:
      ``(visit, k, history, replay, penalty)``: ``visit`` the entry of age ``k``, one
      :class:`Visit` (leaves as stored, without the ring's axis: ``obs [obs_dim]``,
      ``banned bool [A]``, …); ``k`` int32 ``[]`` in ``[thresh, history.size]``; both
      rings rewound (same storage, counters moved back); ``penalty`` one
      :class:`Transition` (``obs = next_obs = visit.obs [obs_dim]``, ``action =
      visit.action``, ``reward = fail_reward`` float32 ``[]``, ``done = True``).

    >>> v = Visit(state=jnp.zeros(2), obs=jnp.zeros(2), action=jnp.int32(1),
    ...           banned=jnp.zeros(2, bool), replay_pos=jnp.int32(0))
    >>> t = Transition(obs=jnp.zeros(2), action=jnp.int32(0), reward=jnp.float32(0),
    ...                next_obs=jnp.zeros(2), done=jnp.bool_(False))
    >>> out = backtrack(jax.random.key(0), ring.push(ring.push(ring.init(v, 4), v), v),
    ...                 ring.init(t, 4), thresh=2, fail_reward=-1.0)
    >>> int(out[1]), int(out[2].size), float(out[4].reward), bool(out[4].done)
    (2, 0, -1.0, True)
    """
    static_int("thresh", thresh, 1, history.capacity)  # ages 1 … capacity are stored
    age = backtrack_age(key, history.size, thresh)
    visit = ring.get(history, age)
    history = ring.rewind(history, age)
    replay = ring.rewind(replay, replay.pos - visit.replay_pos)
    penalty = Transition(
        obs=visit.obs,
        action=visit.action,
        reward=jnp.asarray(fail_reward, jnp.float32),
        next_obs=visit.obs,
        done=jnp.ones((), bool),
    )
    return visit, age, history, replay, penalty
