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
    """One replay entry."""

    obs: jax.Array  # [obs_dim] what the agent saw (finite)
    action: jax.Array  # int32 []
    reward: jax.Array  # float32 []
    next_obs: jax.Array  # [obs_dim] (finite; zeros where the agent saw NaN)
    done: jax.Array  # bool [], no bootstrap from next_obs


@struct.dataclass
class Visit:
    """One history entry: a visited state, what was done there, what is banned there."""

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
    key: jax.Array, history: ring.Ring, replay: ring.Ring, thresh: int, fail_reward
) -> tuple[Visit, jax.Array, ring.Ring, ring.Ring, Transition]:
    """Return to a visited state chosen uniformly at least ``thresh`` steps back.

    The state of age ``k`` is taken from the history; it and everything newer are
    dropped from the history, and every replay entry pushed since it was visited is
    dropped from the replay (both by moving the write pointer back). The caller
    restores the environment to ``visit.state`` with ``banned = visit.banned`` plus
    ``visit.action``, and pushes ``penalty`` so that ``Q(s_-k, a_-k)`` is recalculated.

    Returns:
      ``(visit, k, history, replay, penalty)``.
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
