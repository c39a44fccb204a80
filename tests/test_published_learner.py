"""The learner of the published code, checked against an independent NumPy reference.

The published DQN (Keras 2) learns, on each non-terminal step once its memory holds 20
transitions, by drawing 20 distinct transitions and fitting them one at a time: for
each, ``y = Q(s)`` with ``y[a] = r`` (terminal) or ``r + γ·max Q(s')`` taken with the
current weights, then one Adam step of batch size 1 on Keras's MSE over the outputs.
The reference below does exactly that in float64 with hand-written forward and
backward passes and Keras's Adam; the JAX building blocks must follow it.
"""

import collections
import dataclasses
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import stats

from jaxshield import ring
from jaxshield.config import PRESET_HYPER
from jaxshield.dqn import (
    Dense,
    KerasAdamState,
    QNetwork,
    fit_sequence,
    keras_adam,
    make_optimizer,
    ordered_mean,
    ordered_sum,
    sample_batches,
    td_loss,
    update_rounds_alike,
)
from jaxshield.envs import make_env, model_step, observe
from jaxshield.memory import Transition

PUBLISHED = PRESET_HYPER["paper"]  # the published learner, as the preset spells it
assert (PUBLISHED.batch_size, PUBLISHED.gradient_steps, PUBLISHED.optimizer) == (
    1, 20, "keras_adam")
CALL = PUBLISHED.gradient_steps * PUBLISHED.batch_size  # transitions per learning call


def _net(h):
    return QNetwork(hidden=h.hidden, num_actions=2, kernel_init=h.kernel_init)


# --------------------------------------------------------------------- the data


def _cartpole_transitions(n: int, seed: int = 0) -> Transition:
    """``n`` CartPole-v1 transitions under a uniform random policy, episodes restarting
    when the pole falls; the reward is the published baseline's (+1, −1 when terminal)."""
    env, params = make_env("CartPole-v1")

    def step(state, key):
        k_act, k_reset = jax.random.split(key)
        action = jax.random.randint(k_act, (), 0, 2, jnp.int32)
        nxt, _, terminated = model_step(env, params, state, action)
        tr = Transition(
            obs=observe(env, params, state), action=action,
            reward=jnp.where(terminated, -1.0, 1.0).astype(jnp.float32),
            next_obs=observe(env, params, nxt), done=terminated,
        )
        _, fresh = env.reset_env(k_reset, params)
        return jax.tree.map(lambda a, b: jnp.where(terminated, a, b), fresh, nxt), tr

    @jax.jit
    def roll(key):
        k0, k_steps = jax.random.split(key)
        _, state = env.reset_env(k0, params)
        return jax.lax.scan(step, state, jax.random.split(k_steps, n))[1]

    return roll(jax.random.key(seed))


@pytest.fixture(scope="module")
def transitions():
    trs = _cartpole_transitions(520)
    done = np.asarray(trs.done)
    assert 15 <= done.sum() <= 60 and not done[:CALL].all()  # many episodes, terminals in
    return trs


# ------------------------------------------------------- the NumPy reference


class KerasReference:
    """The published learner in float64 NumPy: weights, Keras Adam, the replay deque."""

    def __init__(self, flax_params, capacity, gamma, lr=1e-3, eps=1e-7):
        layers = flax_params["params"]
        names = sorted(layers, key=lambda name: int(name.split("_")[1]))
        self.W = [np.asarray(layers[n]["kernel"], np.float64) for n in names]
        self.b = [np.asarray(layers[n]["bias"], np.float64) for n in names]
        self.m = [np.zeros_like(p) for p in self.W + self.b]
        self.v = [np.zeros_like(p) for p in self.W + self.b]
        self.t = 0
        self.memory = collections.deque(maxlen=capacity)
        self.gamma, self.lr, self.eps = gamma, lr, eps

    def forward(self, s):
        """Q-values and the hidden activations (input first)."""
        acts = [s]
        x = s
        for W, b in zip(self.W[:-1], self.b[:-1], strict=True):
            x = np.maximum(x @ W + b, 0.0)
            acts.append(x)
        return x @ self.W[-1] + self.b[-1], acts

    def fit(self, s, a, r, s_next, terminal):
        """``model.fit(s, y)`` on one sample, ``y`` built as the published code does."""
        target = r if terminal else r + self.gamma * np.max(self.forward(s_next)[0])
        q, acts = self.forward(s)
        y = q.copy()
        y[a] = target
        n_out = q.shape[0]
        loss = np.mean((q - y) ** 2)  # Keras "mean_squared_error", one sample
        d = 2.0 * (q - y) / n_out
        grads_W, grads_b = [None] * len(self.W), [None] * len(self.W)
        for i in reversed(range(len(self.W))):
            grads_W[i] = np.outer(acts[i], d)
            grads_b[i] = d
            if i > 0:
                d = (self.W[i] @ d) * (acts[i] > 0)
        self._adam(grads_W + grads_b)
        return loss

    def _adam(self, grads):
        """Keras 2's Adam: ε added to √v, the bias correction folded into the rate."""
        b1, b2 = 0.9, 0.999
        self.t += 1
        lr_t = self.lr * np.sqrt(1.0 - b2**self.t) / (1.0 - b1**self.t)
        params = self.W + self.b
        for i, (p, g) in enumerate(zip(params, grads, strict=True)):
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g
            p -= lr_t * self.m[i] / (np.sqrt(self.v[i]) + self.eps)  # in place

    def observe(self, tr):
        """Store one transition: does a learning call follow (not terminal, memory full)?"""
        self.memory.append(tr)
        if tr[4] or len(self.memory) < CALL:
            return False
        return True

    def learn(self, ages):
        """The published learning call on the entries of ``ages`` (1 = newest)."""
        n = len(self.memory)
        assert len(set(ages)) == len(ages) and all(1 <= k <= n for k in ages)
        batch = [self.memory[n - k] for k in ages]
        return np.mean([self.fit(*tr) for tr in batch])

    def params(self):
        return self.W + self.b


def _run_jax(h, params, trs: Transition, key, capacity, dtype):
    """Push each transition and learn as the published loop does, in one scan.

    Returns the final parameters and, per step, the sampled ages, whether a learning
    call was made and its loss.
    """
    net = _net(h)
    tx = make_optimizer(h, 1_000)
    cast = lambda t: jax.tree.map(lambda x: x.astype(dtype), t)
    params = cast(params)
    example = jax.tree.map(lambda x: x[0], trs)
    example = example.replace(obs=example.obs.astype(dtype), next_obs=example.obs.astype(dtype),
                              reward=example.reward.astype(dtype))

    def body(carry, inp):
        params, opt_state, replay = carry
        tr, k = inp
        tr = tr.replace(obs=tr.obs.astype(dtype), next_obs=tr.next_obs.astype(dtype),
                        reward=tr.reward.astype(dtype))
        replay = ring.push(replay, tr)
        due = ~tr.done & (replay.size >= CALL)
        batches = sample_batches(h, replay, k)
        new_params, new_state, loss = fit_sequence(
            net.apply, h, tx, params, opt_state, None, batches
        )
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(due, a, b), new, old)
        ages = ring.distinct_ages(replay, k, CALL)
        # the batches are the entries of those ages, in that order
        same = jnp.all(batches.obs.reshape(CALL, -1) == ring.get(replay, ages).obs)
        return (keep(new_params, params), keep(new_state, opt_state), replay), (
            ages, due, loss, same
        )

    @jax.jit
    def run(params, trs, key):
        init = (params, tx.init(params), ring.init(example, capacity))
        keys = jax.random.split(key, trs.done.shape[0])
        return jax.lax.scan(body, init, (trs, keys))

    (params, opt_state, _), out = run(params, trs, key)
    return params, opt_state, jax.tree.map(np.asarray, out)


def _compare_with_reference(h, trs, capacity, dtype, atol, seed=0):
    """Run both learners on ``trs``; their sampled entries, losses and final weights agree.

    Keras holds the learning rate as a float32 variable, and so does optax's schedule;
    the reference takes that value.
    """
    net = _net(h)
    params = net.init(jax.random.key(seed), jnp.zeros(4))
    final, opt_state, (ages, due, loss, same) = _run_jax(
        h, params, trs, jax.random.key(seed + 1), capacity, dtype
    )
    ref = KerasReference(params, capacity, h.gamma, float(np.float32(h.lr)), h.adam_eps)
    host = [np.asarray(x) for x in (trs.obs, trs.action, trs.reward, trs.next_obs, trs.done)]
    calls = 0
    for i in range(len(host[0])):
        tr = (host[0][i].astype(np.float64), int(host[1][i]), float(host[2][i]),
              host[3][i].astype(np.float64), bool(host[4][i]))
        learns = ref.observe(tr)
        assert learns == bool(due[i]), i
        if learns:
            assert same[i]
            ref_loss = ref.learn(ages[i].tolist())
            np.testing.assert_allclose(loss[i], ref_loss, rtol=1e-4, atol=1e-7)
            calls += 1
    assert int(opt_state.count) == calls * h.gradient_steps
    layers = final["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[1]))
    got = [layers[n]["kernel"] for n in names] + [layers[n]["bias"] for n in names]
    start = [params["params"][n]["kernel"] for n in names] + [
        params["params"][n]["bias"] for n in names]
    moved = max(np.abs(r - np.asarray(s0)).max() for r, s0 in zip(ref.params(), start,
                                                                     strict=True))
    assert moved > 0.01  # the weights did travel: the agreement is not trivial
    for g, r in zip(got, ref.params(), strict=True):
        np.testing.assert_allclose(np.asarray(g, np.float64), r, rtol=0, atol=atol)
    return calls


def test_published_learner_matches_numpy_reference(transitions):
    """JAX in float64 vs the float64 reference: 500 steps of the published loop, ~480
    learning calls (~9600 Adam steps) on a memory that wraps around, terminal
    transitions included. Agreement to rounding: the procedures are the same."""
    with jax.enable_x64(True):
        calls = _compare_with_reference(PUBLISHED, transitions, capacity=300,
                                        dtype=jnp.float64, atol=1e-10)
    assert calls > 400


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_published_learner_in_float32_matches_reference_for_a_while(seed, transitions):
    """The float32 learner (what training runs) vs the float64 reference, ~29 learning
    calls (~580 Adam steps). Not longer: a ReLU pre-activation within rounding of 0, or
    a first non-zero gradient, makes Adam take a full step (≈ 3·lr, whatever the
    gradient's size) in one precision and not the other, after which the two runs
    part like any chaotic pair; over hundreds of calls they differ by O(1)."""
    short = jax.tree.map(lambda x: x[:50], transitions)
    calls = _compare_with_reference(PUBLISHED, short, capacity=300, dtype=jnp.float32,
                                    atol=1e-5, seed=seed)
    assert calls >= 25


# ----------------------------------------------------- the pieces one by one


def test_glorot_uniform_bounds_and_zero_biases():
    net = QNetwork(hidden=(36, 36), num_actions=2, kernel_init="glorot_uniform")
    pooled = collections.defaultdict(list)
    for seed in range(20):
        layers = net.init(jax.random.key(seed), jnp.zeros(4))["params"]
        for name, layer in layers.items():
            assert not np.asarray(layer["bias"]).any()
            pooled[name].append(np.asarray(layer["kernel"]))
    shapes = {"Dense_0": (4, 36), "Dense_1": (36, 36), "Dense_2": (36, 2)}
    for name, ws in pooled.items():
        fan_in, fan_out = shapes[name]
        assert ws[0].shape == (fan_in, fan_out)
        limit = np.sqrt(6.0 / (fan_in + fan_out))
        w = np.concatenate([x.ravel() for x in ws])
        assert np.abs(w).max() <= limit and np.abs(w).max() > 0.98 * limit
        assert stats.kstest(w, stats.uniform(-limit, 2 * limit).cdf).pvalue > 1e-3


def test_default_kernel_init_is_flax_default_bit_for_bit():
    class Plain(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.relu(nn.Dense(36)(x))
            x = nn.relu(nn.Dense(36)(x))
            return nn.Dense(2)(x)

    for seed in range(3):
        a = QNetwork(hidden=(36, 36), num_actions=2).init(jax.random.key(seed), jnp.zeros(4))
        b = Plain().init(jax.random.key(seed), jnp.zeros(4))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y)


def test_unknown_kernel_init_is_refused():
    with pytest.raises(ValueError, match="kernel_init"):
        QNetwork(hidden=(4,), num_actions=2, kernel_init="he").init(jax.random.key(0), jnp.zeros(4))


def test_mse_outputs_is_keras_mse_over_all_outputs(transitions):
    batch = jax.tree.map(lambda x: x[:32], transitions)
    h = PUBLISHED
    net = _net(h)
    params = net.init(jax.random.key(3), jnp.zeros(4))

    def keras_form(p):
        q = net.apply(p, batch.obs)
        q_next = net.apply(params, batch.next_obs)
        target = jnp.where(batch.done, batch.reward, batch.reward + h.gamma * q_next.max(-1))
        y = jax.lax.stop_gradient(q).at[jnp.arange(32), batch.action].set(target)
        return jnp.mean(jnp.mean(jnp.square(q - y), axis=-1))

    ours = lambda p: td_loss(net.apply, h, p, params, batch)
    (l1, g1), (l2, g2) = jax.value_and_grad(ours)(params), jax.value_and_grad(keras_form)(params)
    np.testing.assert_allclose(l1, l2, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    mse = td_loss(net.apply, dataclasses.replace(h, loss="mse"), params, params, batch)
    np.testing.assert_allclose(l1, mse / 2, rtol=1e-6)


def _numpy_keras_adam(grads, lr, eps, b1=0.9, b2=0.999, p0=0.0):
    p, m, v, out = np.float64(p0), 0.0, 0.0, []
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        p = p - lr * np.sqrt(1 - b2**t) / (1 - b1**t) * m / (np.sqrt(v) + eps)
        out.append(p)
    return np.array(out)


def test_keras_adam_formula_and_how_it_differs_from_optax():
    grads = np.array([0.3, -0.05, 0.2, 0.0, 1.5, -0.7, 0.01, 0.4])
    eps = 0.05  # large, so that where ε enters shows

    def run(tx):
        p = {"w": jnp.zeros(())}
        state, out = tx.init(p), []
        for g in grads:
            updates, state = tx.update({"w": jnp.float32(g)}, state, p)
            p = optax.apply_updates(p, updates)
            out.append(float(p["w"]))
        return np.array(out), state

    keras, state = run(keras_adam(1e-2, eps=eps))
    assert isinstance(state, KerasAdamState) and int(state.count) == len(grads)
    np.testing.assert_allclose(keras, _numpy_keras_adam(grads, 1e-2, eps), rtol=1e-5)
    optax_form, _ = run(optax.adam(1e-2, eps=eps))
    assert np.abs(keras - optax_form).max() > 1e-3  # ε before the bias correction
    # Without ε the two are the same algorithm.
    np.testing.assert_allclose(run(keras_adam(1e-2, eps=0.0))[0],
                               run(optax.adam(1e-2, eps=0.0))[0], rtol=1e-5)
    # A schedule is read at the steps taken before each one, as optax does.
    sched = optax.linear_schedule(1e-2, 0.0, len(grads))
    np.testing.assert_allclose(run(keras_adam(sched, eps=0.0))[0],
                               run(optax.adam(sched, eps=0.0))[0], rtol=1e-5, atol=1e-9)


def test_make_optimizer_choice():
    p = {"w": jnp.ones(3)}
    assert isinstance(make_optimizer(PUBLISHED, 10).init(p), KerasAdamState)
    clipped = dataclasses.replace(PUBLISHED, max_grad_norm=1.0)
    state = make_optimizer(clipped, 10).init(p)
    assert isinstance(state[1], KerasAdamState)
    assert isinstance(make_optimizer(PRESET_HYPER["batched"], 10).init(p)[0],
                      optax.ScaleByAdamState)
    with pytest.raises(ValueError, match="optimizer"):
        make_optimizer(dataclasses.replace(PUBLISHED, optimizer="sgd"), 10)


# ------------------------------------------------ G = 1 is today's single step


def _todays_optimizer(h, total_updates):
    """The optimizer as the training loop built it before gradient_steps existed."""
    schedule = optax.linear_schedule(h.lr, h.lr_end, max(total_updates, 1))
    adam = optax.adam(schedule)
    if np.isinf(h.max_grad_norm):
        return adam
    return optax.chain(optax.clip_by_global_norm(h.max_grad_norm), adam)


def _filled_replay(trs, capacity):
    example = jax.tree.map(lambda x: x[0], trs)
    replay = ring.init(example, capacity)
    n = trs.done.shape[0]
    data = jax.tree.map(lambda buf, x: buf.at[:n].set(x), replay.data, trs)
    return replay.replace(data=data, pos=jnp.int32(n), size=jnp.int32(min(n, capacity)))


@pytest.mark.parametrize("preset", ["batched", "tuned"])
def test_one_gradient_step_is_todays_step_bit_for_bit(preset, transitions):
    """Per seed and under ``vmap`` over seeds (as training runs), six chained calls. Alone,
    the step is today's as a row of a batch (its Adam update rounds so, ``in_rows``)."""
    h = PRESET_HYPER[preset]
    assert h.gradient_steps == 1 and not h.sample_distinct and h.optimizer == "adam"
    has_target = h.target_every > 0
    net = QNetwork(hidden=h.hidden, num_actions=2)
    replay = _filled_replay(transitions, 1024)
    old_tx, new_tx = _todays_optimizer(h, 300), make_optimizer(h, 300)

    def today(params, opt_state, target, key):
        batch = ring.sample(replay, key, h.batch_size)
        tgt = target if has_target else jax.lax.stop_gradient(params)
        loss, grads = jax.value_and_grad(lambda p: td_loss(net.apply, h, p, tgt, batch))(params)
        updates, opt_state = old_tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    def new(params, opt_state, target, key):
        batches = sample_batches(h, replay, key)
        return fit_sequence(net.apply, h, new_tx, params, opt_state,
                            target if has_target else None, batches)

    def as_row(f):  # f as row 0 of a vmap over two copies of its arguments
        def row(*args):
            two = jax.tree.map(lambda x: jnp.stack([x, x]), args)
            return jax.tree.map(lambda y: y[0], jax.vmap(f)(*two))
        return row

    init = lambda k: net.init(k, jnp.zeros(4))
    for batched in (False, True):
        wrap = (lambda f: jax.jit(jax.vmap(f))) if batched else jax.jit
        seeds = jax.random.split(jax.random.key(5), 3)
        params = jax.vmap(init)(seeds) if batched else init(seeds[0])
        target = jax.tree.map(lambda x: x * 0.5, params)
        opt_state = (jax.vmap(old_tx.init) if batched else old_tx.init)(params)
        f_today, f_new = wrap(today if batched else as_row(today)), wrap(new)
        a = b = (params, opt_state)
        for i in range(6):
            key = jax.random.key(100 + i)
            key = jax.random.split(key, 3) if batched else key
            *a, loss_a = f_today(*a, target, key)
            *b, loss_b = f_new(*b, target, key)
            np.testing.assert_array_equal(loss_a, loss_b)
            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
                np.testing.assert_array_equal(x, y)


def test_sequence_is_the_chain_of_single_steps(transitions):
    """G steps in one scan = G calls of one step, each on its batch (optax Adam)."""
    h = dataclasses.replace(PRESET_HYPER["batched"], batch_size=3, gradient_steps=5,
                            sample_distinct=True)
    one = dataclasses.replace(h, gradient_steps=1)
    net = QNetwork(hidden=h.hidden, num_actions=2)
    params = net.init(jax.random.key(1), jnp.zeros(4))
    replay = _filled_replay(transitions, 1024)
    tx = make_optimizer(h, 50)
    batches = sample_batches(h, replay, jax.random.key(2))
    assert batches.obs.shape == (5, 3, 4)
    fused = jax.jit(lambda p, s: fit_sequence(net.apply, h, tx, p, s, None, batches))
    p_seq, s_seq, loss_seq = fused(params, tx.init(params))
    step = jax.jit(lambda p, s, b: fit_sequence(net.apply, one, tx, p, s, None, b))
    p, s, losses = params, tx.init(params), []
    for g in range(5):
        p, s, loss = step(p, s, jax.tree.map(lambda x, g=g: x[g : g + 1], batches))
        losses.append(float(loss))
    np.testing.assert_allclose(float(loss_seq), np.mean(losses), rtol=1e-6)
    for x, y in zip(jax.tree.leaves((p_seq, s_seq)), jax.tree.leaves((p, s)), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


def test_sample_batches_shapes_and_distinctness(transitions):
    replay = _filled_replay(transitions, 1024)
    h = PUBLISHED
    b = sample_batches(h, replay, jax.random.key(0))
    assert b.obs.shape == (20, 1, 4) and b.action.shape == (20, 1) and b.done.shape == (20, 1)
    rows = np.asarray(b.obs).reshape(20, 4)
    assert len({tuple(r) for r in rows}) == 20
    ages = ring.distinct_ages(replay, jax.random.key(0), 20)
    np.testing.assert_array_equal(rows, ring.get(replay, ages).obs)
    with_rep = sample_batches(dataclasses.replace(h, sample_distinct=False), replay,
                              jax.random.key(0))
    np.testing.assert_array_equal(
        np.asarray(with_rep.obs).reshape(20, 4), ring.sample(replay, jax.random.key(0), 20).obs
    )


@pytest.mark.parametrize("preset", ["paper", "batched"])
def test_fit_sequence_gives_a_seed_its_bits_alone_beside_others_and_over_one(preset,
                                                                            transitions):
    h = PRESET_HYPER[preset]
    net = QNetwork(hidden=h.hidden, num_actions=2, kernel_init=h.kernel_init)
    tx = make_optimizer(h, 10)
    replay = _filled_replay(transitions, 1024)
    keys = jax.random.split(jax.random.key(9), 3)

    def one(key):
        params = net.init(key, jnp.zeros(4))
        target = jax.tree.map(lambda x: x * 0.5, params) if h.target_every > 0 else None
        return fit_sequence(net.apply, h, tx, params, tx.init(params), target,
                            sample_batches(h, replay, key))

    batched = jax.jit(jax.vmap(one))(keys)
    for i in range(3):
        single = jax.jit(one)(keys[i])
        over_one = jax.jit(jax.vmap(one))(keys[i:i + 1])
        for x, y, z in zip(jax.tree.leaves(batched), jax.tree.leaves(single),
                           jax.tree.leaves(over_one), strict=True):
            np.testing.assert_array_equal(x[i], y)
            np.testing.assert_array_equal(z[0], y)


@pytest.mark.parametrize("lr_end", [1e-3, 1e-4])  # the paper's constant rate; a decay
def test_the_published_adam_update_rounds_alike_alone_and_in_a_batch(lr_end):
    """What lets a lone seed compute the published learner's update unbatched
    (:func:`update_rounds_alike`): alone it gives each seed's row of a batch of four, bit
    for bit, at step counts from the first to ``2**30`` (the bias terms' powers) with
    random moments."""
    h = dataclasses.replace(PRESET_HYPER["paper"], lr_end=lr_end)
    assert update_rounds_alike(h) and h.optimizer == "keras_adam"
    assert not update_rounds_alike(dataclasses.replace(h, max_grad_norm=1.0))
    assert not update_rounds_alike(PRESET_HYPER["tuned"])  # optax.adam
    tx = make_optimizer(h, 10**6)
    net = QNetwork(hidden=h.hidden, num_actions=2, kernel_init=h.kernel_init)
    seeds = 4
    params = jax.vmap(lambda k: net.init(k, jnp.zeros(4)))(
        jax.random.split(jax.random.key(0), seeds))

    def update(grads, state, p):
        updates, state = tx.update(grads, state, p)
        return optax.apply_updates(p, updates), state

    def noise(key, scale):
        return jax.tree.map(lambda x: scale * jax.random.normal(key, x.shape), params)

    def row(tree, r):
        return jax.tree.map(lambda x: x[r], tree)

    lone, batched = jax.jit(update), jax.jit(jax.vmap(update))
    for i, count in enumerate([0, 1, 2, 9, 99, 1_000, 20_000, 123_457, 10**6, 2**24, 2**30]):
        kg, km, kv = jax.random.split(jax.random.key(100 + i), 3)
        state = KerasAdamState(count=jnp.full((seeds,), count, jnp.int32),
                               mu=noise(km, 0.01), nu=jax.tree.map(jnp.abs, noise(kv, 0.01)))
        grads = noise(kg, 0.05)
        rows = batched(grads, state, params)
        for r in range(seeds):
            alone = lone(row(grads, r), row(state, r), row(params, r))
            for x, y in zip(jax.tree.leaves(alone), jax.tree.leaves(row(rows, r)), strict=True):
                np.testing.assert_array_equal(x, y, err_msg=f"count {count}, seed {r}")


@pytest.mark.parametrize("preset", ["paper", "tuned"])
def test_a_lone_seed_computes_its_update_twice_only_where_it_must(preset, transitions):
    """Under ``vmap`` over one seed, the published learner's update is computed once,
    unbatched; ``optax.adam``'s (``tuned``) as one of two rows, the row concatenated with
    its copy (:func:`jaxshield.seedwise.in_rows`)."""
    h = PRESET_HYPER[preset]
    net = QNetwork(hidden=h.hidden, num_actions=2, kernel_init=h.kernel_init)
    tx = make_optimizer(h, 10)
    batches = sample_batches(h, _filled_replay(transitions, 1024), jax.random.key(1))

    def one(key):
        params = net.init(key, jnp.zeros(4))
        target = params if h.target_every > 0 else None
        return fit_sequence(net.apply, h, tx, params, tx.init(params), target, batches)

    jaxpr = jax.make_jaxpr(jax.vmap(one))(jax.random.split(jax.random.key(0), 1))
    doubled = len(re.findall(r":\w+\[2\b[^\]]*\] = concatenate\[", str(jaxpr)))  # scans too
    leaves = len(jax.tree.leaves(jax.eval_shape(net.init, jax.random.key(0), jnp.zeros(4))))
    if preset == "paper":
        assert doubled == 0
    else:  # each parameter, each moment of each and each gradient
        assert doubled >= 4 * leaves


def test_ordered_sum_halves_pairwise_in_its_fixed_order():
    # [1e8, 1, -1e8, 1, 1]: rows 0+2 and 1+3 first (0 and 2), the odd row 4 carried on,
    # then 0+2 and 1, then 2+1 = 3; summed left to right, 1e8 + 1 rounds the 1 away: 2.
    x = jnp.array([1e8, 1.0, -1e8, 1.0, 1.0], jnp.float32)
    assert float(ordered_sum(x)) == 3.0
    assert float(np.cumsum(np.asarray(x))[-1]) == 2.0
    assert float(ordered_mean(x)) == np.float32(3.0) / 5
    np.testing.assert_array_equal(ordered_sum(jnp.ones((1, 3))), jnp.ones(3))  # one row: itself


def test_a_row_sums_alike_whatever_is_batched_around_it():
    rows = jax.random.normal(jax.random.key(0), (32, 128, 36))
    sums = jax.jit(jax.vmap(ordered_sum))
    alone = np.asarray(sums(rows[:2]))[0]
    for n in (3, 8, 32):
        np.testing.assert_array_equal(np.asarray(sums(rows[:n]))[0], alone)


def test_dense_is_flax_dense_but_for_the_order_of_the_bias_gradient():
    x = jax.random.normal(jax.random.key(1), (33, 5))
    ct = jax.random.normal(jax.random.key(2), (33, 7))
    ours, theirs = Dense(7), nn.Dense(7)
    params = ours.init(jax.random.key(3), x)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(theirs.init(jax.random.key(3), x)),
                    strict=True):
        np.testing.assert_array_equal(a, b)

    def grads(net):
        return jax.jit(jax.grad(lambda p: jnp.sum(net.apply(p, x) * ct)))(params)["params"]

    np.testing.assert_array_equal(ours.apply(params, x), theirs.apply(params, x))
    g, ref = grads(ours), grads(theirs)
    np.testing.assert_array_equal(g["kernel"], ref["kernel"])
    np.testing.assert_array_equal(g["bias"], ordered_sum(ct))  # the cotangent's ordered sum
    np.testing.assert_allclose(g["bias"], ref["bias"], rtol=1e-5, atol=1e-6)
    assert QNetwork(hidden=(4,), num_actions=2).init(jax.random.key(0), jnp.zeros(4))[
        "params"].keys() == {"Dense_0", "Dense_1"}
