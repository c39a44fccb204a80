"""jaxshield.seedwise: a per-seed branch under vmap computes the select's values, and its
rare side only when some seed takes it; the training loop's rare draws sit behind it."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxshield import Config
from jaxshield.runner import init_runner, make_loop
from jaxshield.seedwise import as_alone, in_rows, rows_where, where_some, with_rows, zeros_of
from jaxshield.train import decision


def _then(x, y):
    return {"sum": x + y, "scaled": 3.0 * x}


def _otherwise(x, y):
    return {"sum": x - y, "scaled": -x}


def test_alone_it_is_the_branch_of_its_predicate():
    f = jax.jit(where_some(_then, _otherwise))
    x, y = jnp.float32(2.0), jnp.float32(5.0)
    assert f(True, x, y) == {"sum": 7.0, "scaled": 6.0}
    assert f(False, x, y) == {"sum": -3.0, "scaled": -2.0}


@pytest.mark.parametrize("pred", [[True, False, True, False], [False] * 4, [True] * 4])
def test_under_vmap_it_is_the_select_row_by_row(pred):
    pred = jnp.array(pred)
    x = jnp.arange(4, dtype=jnp.float32)
    y = jnp.float32(10.0)  # unbatched: broadcast to the rows
    got = jax.jit(jax.vmap(where_some(_then, _otherwise), in_axes=(0, 0, None)))(pred, x, y)
    want = {"sum": jnp.where(pred, x + y, x - y), "scaled": jnp.where(pred, 3.0 * x, -x)}
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])


def test_under_vmap_the_branch_runs_only_when_some_row_takes_it():
    calls = []

    def then(x):
        jax.debug.callback(lambda v: calls.append(np.asarray(v)), x)
        return x + 1.0

    f = jax.jit(jax.vmap(where_some(then, lambda x: x)))
    x = jnp.zeros(8)
    jax.block_until_ready(f(jnp.zeros(8, bool), x))
    assert calls == []  # no row: skipped
    out = f(jnp.arange(8) == 3, x)
    jax.block_until_ready(out)
    assert calls  # one row: computed (for all rows), kept in that row only
    np.testing.assert_array_equal(out, (jnp.arange(8) == 3).astype(jnp.float32))


def test_zeros_of_is_shaped_as_the_result_and_computes_nothing():
    def f(x):
        return x.astype(jnp.int32), jnp.stack([x, x]).sum(0, keepdims=True)

    z = zeros_of(f)(jnp.ones((3,), jnp.float32))
    assert [(a.shape, a.dtype) for a in z] == [((3,), jnp.int32), ((1, 3), jnp.float32)]
    assert all(not a.any() for a in z)
    assert "add" not in str(jax.make_jaxpr(zeros_of(f))(jnp.ones(3)))


def test_with_rows_and_rows_where():
    a, b = with_rows(3, (jnp.float32(1.0), jnp.arange(3.0)), (False, True))
    np.testing.assert_array_equal(a, [1.0, 1.0, 1.0])
    picked = rows_where(jnp.array([True, False, True]), {"v": jnp.ones((3, 2))},
                        {"v": jnp.zeros((3, 2))})
    np.testing.assert_array_equal(picked["v"], [[1, 1], [0, 0], [1, 1]])


DRAWS = {"random_bits", "random_split", "random_fold_in", "threefry2x32"}


def _draws_outside_conditionals(jaxpr) -> int:
    """The random draws (each a ``threefry`` hash) a jaxpr makes whatever its
    conditionals decide."""
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name in DRAWS
        if eqn.primitive.name == "cond":
            continue
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            n += _draws_outside_conditionals(sub)
    return n


def _equations(jaxpr):
    """Every equation of a jaxpr and of the jaxprs inside it."""
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from _equations(sub)


def test_the_backtrack_and_the_reset_draw_only_when_some_seed_needs_them():
    # The shielded decision, vmapped over seeds, draws no more numbers on every decision
    # than the unshielded one: its backtrack's age, like every seed's reset state, is
    # drawn behind a conditional on some seed needing it.
    def counted(shield):
        cfg = Config(preset="tuned", shield=shield, depth=3, invalid_regions=1,
                     total_steps=100)
        loop = make_loop(cfg)
        runners = jax.vmap(lambda k: init_runner(loop, k))(jax.random.split(jax.random.key(0), 4))
        jaxpr = jax.make_jaxpr(jax.vmap(lambda r: decision(loop, r, None)))(runners).jaxpr
        return _draws_outside_conditionals(jaxpr)

    unshielded, shielded = counted("none"), counted("backtrack")
    assert shielded == unshielded
    assert unshielded >= 3  # the test sees draws at all: the keys' and the action's


def _gradient(params, batch, scale):
    """A small MLP's loss and gradient: the dots and sums a learning call rounds."""
    def loss(p):
        h = jax.nn.relu(batch @ p["w1"] + p["b1"])
        return jnp.mean((h @ p["w2"]) ** 2) * scale
    return jax.value_and_grad(loss)(params)


def _adam(grads, state, params):
    """An ``optax.adam`` update: cheap elementwise work whose lone program rounds otherwise
    (on this CPU)."""
    updates, state = optax.adam(1e-3).update(grads, state, params)
    return optax.apply_updates(params, updates), state


def _lone_beside_alone(f, args, in_axes):
    """``f``'s results for row 0 of ``args``: under ``vmap`` over one row, over two, alone."""
    first = lambda tree: jax.tree.map(lambda x: x[:1], tree)
    row = lambda tree: jax.tree.map(lambda x: x[0], tree)
    batched = jax.jit(jax.vmap(f, in_axes=in_axes))
    lone_args = tuple(a if ax is None else first(a) for a, ax in zip(args, in_axes, strict=True))
    alone_args = tuple(a if ax is None else row(a) for a, ax in zip(args, in_axes, strict=True))
    return batched(*lone_args), batched(*args), jax.jit(f)(*alone_args)


def _assert_a_row_rounds_alike(lone, beside, alone):
    for x, y, z in zip(jax.tree.leaves(lone), jax.tree.leaves(beside), jax.tree.leaves(alone),
                       strict=True):
        assert x.shape[0] == 1 and y.shape[0] == 2 and z.shape == y.shape[1:]
        np.testing.assert_array_equal(x[0], y[0])
        np.testing.assert_array_equal(z, y[0])


def _mlp(keys):
    return {"w1": jax.random.normal(keys[0], (2, 4, 36)), "b1": jnp.zeros((2, 36)),
            "w2": jax.random.normal(keys[1], (2, 36, 2))}


def test_as_alone_gives_a_lone_seed_the_bits_it_gets_beside_others():
    keys = jax.random.split(jax.random.key(0), 4)
    params, batch = _mlp(keys), jax.random.normal(keys[2], (2, 32, 4))
    scale = jnp.float32(0.5)  # unbatched: with_rows gives it the seed axis
    fit = as_alone(_gradient)
    _assert_a_row_rounds_alike(*_lone_beside_alone(fit, (params, batch, scale), (0, 0, None)))
    plain = jax.jit(jax.vmap(_gradient, in_axes=(0, 0, None)))(params, batch, scale)
    beside = jax.jit(jax.vmap(fit, in_axes=(0, 0, None)))(params, batch, scale)
    for x, y in zip(jax.tree.leaves(beside), jax.tree.leaves(plain), strict=True):
        np.testing.assert_array_equal(x, y)  # two rows or more: jax.vmap(f) itself


def test_as_alone_computes_a_lone_row_once_and_unbatched():
    keys = jax.random.split(jax.random.key(0), 4)
    params = jax.tree.map(lambda x: x[:1], _mlp(keys))
    batch = jax.random.normal(keys[2], (1, 32, 4))
    jaxpr = jax.make_jaxpr(jax.vmap(as_alone(_gradient), in_axes=(0, 0, None)))(
        params, batch, jnp.float32(0.5))
    dots = [e for e in _equations(jaxpr.jaxpr) if e.primitive.name == "dot_general"]
    assert len(dots) == 5  # two forward, three backward (no input gradient for the batch)
    for e in dots:
        (_, _), (lhs_batch, rhs_batch) = e.params["dimension_numbers"]
        assert lhs_batch == rhs_batch == ()  # no seed axis, not even one of size 1
        assert all(v.aval.shape[0] != 2 for v in e.invars)  # not a row of two


def test_in_rows_gives_a_lone_seed_the_bits_it_gets_beside_others():
    keys = jax.random.split(jax.random.key(1), 4)
    params = _mlp(keys)
    grads = jax.tree.map(lambda x: 0.01 * jax.random.normal(keys[3], x.shape), params)
    state = jax.vmap(optax.adam(1e-3).init)(params)
    update = in_rows(_adam)
    _assert_a_row_rounds_alike(*_lone_beside_alone(update, (grads, state, params), (0, 0, 0)))
    plain = jax.jit(jax.vmap(_adam))(grads, state, params)
    beside = jax.jit(jax.vmap(update))(grads, state, params)
    for x, y in zip(jax.tree.leaves(beside), jax.tree.leaves(plain), strict=True):
        np.testing.assert_array_equal(x, y)  # two rows or more: jax.vmap(f) itself
