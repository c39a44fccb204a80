"""The DQN: a Flax MLP Q-network, its TD loss, optimiser and exploration schedule.

Targets never see a NaN: a terminal transition's target is its reward, chosen with
``jnp.where`` (``0 · NaN`` would still be NaN), and observations are finite by the time
they reach the replay.

>>> import jax, jax.numpy as jnp
>>> net = QNetwork(hidden=(8,), num_actions=2)
>>> params = net.init(jax.random.key(0), jnp.zeros(4))
>>> net.apply(params, jnp.zeros((5, 4))).shape
(5, 2)
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from jaxshield.config import Hyper
from jaxshield.memory import Transition


class QNetwork(nn.Module):
    """MLP ``obs [..., obs_dim] -> Q [..., num_actions]``: ReLU layers, linear head."""

    hidden: tuple[int, ...]
    num_actions: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.num_actions)(x)


def make_optimizer(h: Hyper, total_updates: int) -> optax.GradientTransformation:
    """Adam with a linear learning-rate decay ``lr -> lr_end`` and optional clipping."""
    schedule = optax.linear_schedule(h.lr, h.lr_end, max(total_updates, 1))
    adam = optax.adam(schedule)
    if math.isinf(h.max_grad_norm):
        return adam
    return optax.chain(optax.clip_by_global_norm(h.max_grad_norm), adam)


def epsilon(h: Hyper, step: jax.Array, updates: jax.Array) -> jax.Array:
    """Exploration rate after ``step`` decisions and ``updates`` learning steps."""
    if h.eps_schedule == "exp":
        return jnp.maximum(h.eps_end, h.eps_start * h.eps_decay ** updates.astype(jnp.float32))
    frac = jnp.minimum(step.astype(jnp.float32) / h.eps_steps, 1.0)
    return h.eps_start + frac * (h.eps_end - h.eps_start)


def td_loss(apply_fn, h: Hyper, params, target_params, batch: Transition) -> jax.Array:
    """Mean TD loss over a batch (MSE or Huber; optional Double DQN)."""
    q = apply_fn(params, batch.obs)  # [B, A]
    q_taken = jnp.take_along_axis(q, batch.action[:, None], axis=-1)[:, 0]
    q_next_target = apply_fn(target_params, batch.next_obs)  # [B, A]
    if h.double:
        a_next = jnp.argmax(apply_fn(params, batch.next_obs), axis=-1)
        q_next = jnp.take_along_axis(q_next_target, a_next[:, None], axis=-1)[:, 0]
    else:
        q_next = jnp.max(q_next_target, axis=-1)
    target = jnp.where(batch.done, batch.reward, batch.reward + h.gamma * q_next)
    target = jax.lax.stop_gradient(target)
    err = q_taken - target
    if h.loss == "huber":
        return jnp.mean(optax.huber_loss(q_taken, target))
    return jnp.mean(jnp.square(err))
