"""The DQN: a Flax MLP Q-network, its TD loss, optimiser and exploration schedule, and
one learning call (:func:`sample_batches`, then :func:`fit_sequence`).

A learning call takes ``h.gradient_steps`` sequential gradient steps, each on its own
batch. The published learner is the case ``batch_size=1, gradient_steps=20,
sample_distinct=True`` with Keras's pieces: ``kernel_init="glorot_uniform"``,
``loss="mse_outputs"``, ``optimizer="keras_adam"``, ``adam_eps=1e-7``.

Every sum over a batch is taken in one fixed order (:func:`ordered_sum`): the TD loss's
mean and, through :class:`Dense`, the biases' gradients. XLA's own reductions sum in an
order that depends on the shapes around them, so under ``vmap`` over seeds a seed's
gradient would round differently beside 2 or 8 other seeds (seen on AMD EPYC CPUs);
adds in a fixed order round alike wherever they run. For the same reason a lone seed's
learning call is computed as it is alone, never as a batch of one (:func:`fit_sequence`).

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

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from jaxshield import ring
from jaxshield.config import Hyper
from jaxshield.memory import Transition
from jaxshield.seedwise import as_alone, in_rows

KERNEL_INITIALIZERS = {
    "lecun_normal": nn.initializers.lecun_normal(),  # Flax's default
    "glorot_uniform": nn.initializers.glorot_uniform(),  # Keras's default
}


def ordered_sum(x: jax.Array) -> jax.Array:
    """The sum of ``x`` ``[N, ...]`` over its leading axis, in one order fixed by ``N``.

    Pairwise halving: the first half of the rows plus the second (an odd row left over
    joins the next round), until one row is left. Elementwise adds only, so a row sums
    alike whatever is batched around it.

    >>> ordered_sum(jnp.arange(5.0))
    Array(10., dtype=float32)
    """
    while x.shape[0] > 1:
        half = x.shape[0] // 2
        pairs = x[:half] + x[half:2 * half]
        x = jnp.concatenate([pairs, x[2 * half:]]) if x.shape[0] % 2 else pairs
    return x[0]


def ordered_mean(x: jax.Array) -> jax.Array:
    """The mean of ``x`` ``[N, ...]`` over its leading axis: :func:`ordered_sum` ``/ N``."""
    return ordered_sum(x) / x.shape[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def spread(bias: jax.Array, lead: tuple[int, ...]) -> jax.Array:
    """``bias`` ``[F]`` broadcast to ``[*lead, F]``; its gradient is :func:`ordered_sum`
    over the ``lead`` axes (where ``jnp.broadcast_to``'s would be XLA's reduction)."""
    return jnp.broadcast_to(bias, (*lead, bias.shape[-1]))


def _spread_fwd(bias, lead):
    return spread(bias, lead), None


def _spread_bwd(lead, _, g):
    return (ordered_sum(g.reshape(-1, g.shape[-1])),)


spread.defvjp(_spread_fwd, _spread_bwd)


class Dense(nn.Module):
    """``flax.linen.Dense``'s parameters (``kernel`` ``[in, F]``, ``bias`` ``[F]``, float32)
    and forward pass ``x @ kernel + bias``, with the bias's gradient summed over the
    batch by :func:`ordered_sum` (:func:`spread`)."""

    features: int
    kernel_init: Callable = KERNEL_INITIALIZERS["lecun_normal"]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (jnp.shape(x)[-1], self.features),
                            jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        y = jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
        return y + spread(bias, y.shape[:-1])


class QNetwork(nn.Module):
    """MLP ``obs [..., obs_dim] -> Q [..., num_actions]``: ReLU layers, linear head
    (:class:`Dense` layers, named as ``flax.linen.Dense``'s would be: ``Dense_0``, …).

    Kernels drawn by ``kernel_init`` (a key of :data:`KERNEL_INITIALIZERS`), biases zero.
    ``"glorot_uniform"`` is Keras's ``Dense`` default: ``U(-l, l)``, ``l = √(6 / (fan_in +
    fan_out))``.
    """

    hidden: tuple[int, ...]
    num_actions: int
    kernel_init: str = "lecun_normal"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if self.kernel_init not in KERNEL_INITIALIZERS:
            raise ValueError(f"kernel_init {self.kernel_init!r} unknown; allowed: "
                             f"{', '.join(KERNEL_INITIALIZERS)}")
        init = KERNEL_INITIALIZERS[self.kernel_init]
        x = obs
        for width in self.hidden:
            x = nn.relu(Dense(width, kernel_init=init)(x))
        return Dense(self.num_actions, kernel_init=init)(x)


class KerasAdamState(NamedTuple):
    """State of :func:`keras_adam`: steps taken and the two moment estimates."""

    count: jax.Array  # int32 [], gradient steps taken
    mu: optax.Updates  # first moment, like the parameters
    nu: optax.Updates  # second moment, like the parameters


def keras_adam(
    learning_rate: float | optax.Schedule, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-7
) -> optax.GradientTransformation:
    """Adam as Keras 2 computes it, ε added to ``√v`` before the bias correction.

    With ``t`` the step (1 for the first)::

        m ← b1·m + (1 − b1)·g;   v ← b2·v + (1 − b2)·g²
        lr_t = lr · √(1 − b2ᵗ) / (1 − b1ᵗ);   p ← p − lr_t · m / (√v + ε)

    whereas ``optax.adam`` takes ``p ← p − lr · m̂ / (√v̂ + ε)`` with ``m̂ = m / (1 − b1ᵗ)``,
    ``v̂ = v / (1 − b2ᵗ)``: the same but for ε, which acts here as optax's
    ``ε / √(1 − b2ᵗ)`` (≈ 32 ε on the first step, tending to ε). A schedule is called
    with the steps taken before this one, as optax does. Works on any pytree of float
    arrays; the bias terms are computed in the moments' dtype.
    """

    def init(params):
        zeros = jax.tree.map(jnp.zeros_like, params)
        return KerasAdamState(count=jnp.zeros((), jnp.int32), mu=zeros, nu=zeros)

    def update(grads, state, params=None):
        del params
        mu = jax.tree.map(lambda m, g: b1 * m + (1.0 - b1) * g, state.mu, grads)
        nu = jax.tree.map(lambda v, g: b2 * v + (1.0 - b2) * jnp.square(g), state.nu, grads)
        dtype = jnp.result_type(*jax.tree.leaves(mu))
        lr = learning_rate(state.count) if callable(learning_rate) else learning_rate
        t = (state.count + 1).astype(dtype)
        lr_t = jnp.asarray(lr, dtype) * jnp.sqrt(1.0 - b2**t) / (1.0 - b1**t)
        updates = jax.tree.map(lambda m, v: -lr_t * m / (jnp.sqrt(v) + eps), mu, nu)
        count = optax.safe_int32_increment(state.count)
        return updates, KerasAdamState(count=count, mu=mu, nu=nu)

    return optax.GradientTransformation(init, update)


def make_optimizer(h: Hyper, total_updates: int) -> optax.GradientTransformation:
    """Adam with a linear learning-rate decay ``lr -> lr_end`` and optional clipping.

    ``h.optimizer``: ``"adam"`` is ``optax.adam``, ``"keras_adam"`` is :func:`keras_adam`,
    both with ε = ``h.adam_eps``. ``total_updates`` counts learning calls; the decay
    spans their ``h.gradient_steps`` gradient steps each.
    """
    schedule = optax.linear_schedule(
        h.lr, h.lr_end, max(total_updates * h.gradient_steps, 1)
    )
    if h.optimizer == "keras_adam":
        adam = keras_adam(schedule, eps=h.adam_eps)
    elif h.optimizer == "adam":
        adam = optax.adam(schedule, eps=h.adam_eps)
    else:
        raise ValueError(f"optimizer {h.optimizer!r} unknown; allowed: 'adam', 'keras_adam'")
    if math.isinf(h.max_grad_norm):
        return adam
    return optax.chain(optax.clip_by_global_norm(h.max_grad_norm), adam)


def update_rounds_alike(h: Hyper) -> bool:
    """Whether :func:`make_optimizer`'s update for ``h`` rounds alike alone and as a row
    of a batch of seeds, so that a lone seed may compute it unbatched.

    True for :func:`keras_adam` without clipping: elementwise over the parameters, its
    one per-seed scalar (the step size ``lr_t``) only multiplies. ``optax.adam`` divides
    the moments by a per-seed scalar (its bias corrections), and the global-norm clip
    divides the gradients by their norm: alone XLA compiles such a division element by
    element, in a batch as a multiplication by the scalar's reciprocal, and the last bits
    differ; those updates are computed as one of two rows
    (:func:`jaxshield.seedwise.in_rows`), twice the work.

    >>> from jaxshield.config import PRESET_HYPER
    >>> update_rounds_alike(PRESET_HYPER["paper"]), update_rounds_alike(PRESET_HYPER["tuned"])
    (True, False)
    """
    return h.optimizer == "keras_adam" and math.isinf(h.max_grad_norm)


def epsilon(h: Hyper, step: jax.Array, updates: jax.Array) -> jax.Array:
    """Exploration rate after ``step`` decisions and ``updates`` learning steps."""
    if h.eps_schedule == "exp":
        return jnp.maximum(h.eps_end, h.eps_start * h.eps_decay ** updates.astype(jnp.float32))
    frac = jnp.minimum(step.astype(jnp.float32) / h.eps_steps, 1.0)
    return h.eps_start + frac * (h.eps_end - h.eps_start)


def td_loss(apply_fn, h: Hyper, params, target_params, batch: Transition) -> jax.Array:
    """Mean TD loss over a batch (optional Double DQN), the mean by :func:`ordered_mean`.

    ``h.loss``: ``"mse"`` / ``"huber"`` on the taken action's TD error; ``"mse_outputs"``
    is Keras's MSE over all ``A`` outputs with the untaken ones fitted to their own
    values, i.e. ``(Q(s, a) − target)² / A``.
    """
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
        return ordered_mean(optax.huber_loss(q_taken, target))
    if h.loss == "mse_outputs":
        return ordered_mean(jnp.square(err)) / q.shape[-1]
    return ordered_mean(jnp.square(err))


def sample_batches(h: Hyper, replay: ring.Ring, key: jax.Array) -> Transition:
    """The batches of one learning call: a ``Transition`` with leading axes ``[G, B]``.

    ``G = h.gradient_steps``, ``B = h.batch_size``. With ``h.sample_distinct`` all
    ``G·B`` transitions are distinct (:func:`ring.sample_distinct`; the replay must hold
    at least that many), else drawn with replacement; for ``G = 1`` the latter is
    exactly ``ring.sample(replay, key, B)``.
    """
    g, b = h.gradient_steps, h.batch_size
    if h.sample_distinct:
        flat = ring.sample_distinct(replay, key, g * b)
    else:
        flat = ring.sample(replay, key, g * b)
    return jax.tree.map(lambda x: x.reshape(g, b, *x.shape[1:]), flat)


def fit_sequence(
    apply_fn, h: Hyper, tx: optax.GradientTransformation, params, opt_state,
    target_params, batches: Transition,
):
    """``G`` sequential gradient steps, one per batch: ``-> (params, opt_state, loss)``.

    ``batches`` has leading axes ``[G, B]`` (:func:`sample_batches`). Step ``g`` takes
    ``td_loss`` on ``batches[g]`` at the parameters step ``g − 1`` left, its targets from
    ``target_params`` or, when that is ``None`` (no target network), from those same
    parameters; then one ``tx`` update. ``loss`` is the mean of the ``G`` losses, each
    taken before its step. With ``G = 1`` it is exactly one ``value_and_grad(td_loss)``,
    ``tx.update``, ``optax.apply_updates``, rounded as for a row of a batch of seeds.

    Under ``vmap`` over seeds a seed's result is the one it gets alone, bit for bit: over
    one seed the gradient is computed unbatched (:func:`jaxshield.seedwise.as_alone`), and
    so is the update where it rounds alike alone and in a batch
    (:func:`update_rounds_alike`), else as one of two rows
    (:func:`jaxshield.seedwise.in_rows`), so that XLA never compiles the learning call
    for a batch of one.
    """
    @as_alone
    def gradient(p, target, batch):
        target = jax.lax.stop_gradient(p) if target is None else target
        return jax.value_and_grad(lambda q: td_loss(apply_fn, h, q, target, batch))(p)

    @(as_alone if update_rounds_alike(h) else in_rows)
    def update(grads, s, p):
        updates, s = tx.update(grads, s, p)
        return optax.apply_updates(p, updates), s

    def step(carry, batch):
        p, s = carry
        loss, grads = gradient(p, target_params, batch)
        return update(grads, s, p), loss

    if jax.tree.leaves(batches)[0].shape[0] == 1:
        (params, opt_state), loss = step((params, opt_state), jax.tree.map(lambda x: x[0], batches))
        return params, opt_state, loss
    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), batches)
    return params, opt_state, ordered_mean(losses)
