"""The functional ring buffer: wrap-around with increasing counters, rewind, sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxshield import Transition, ring


def _filled(values, capacity, example=None):
    buf = ring.init(jnp.zeros((), jnp.float32) if example is None else example, capacity)
    for v in values:
        buf = ring.push(buf, jnp.float32(v))
    return buf


def _ages(buf):
    """Entries newest first: ``[get(1), …, get(size)]``."""
    return [float(ring.get(buf, k)) for k in range(1, int(buf.size) + 1)]


def test_init_is_empty_with_zeroed_storage():
    buf = ring.init({"a": jnp.zeros((3,), jnp.int32), "b": jnp.zeros(())}, 5)
    assert buf.capacity == 5
    assert int(buf.size) == 0 and int(buf.pos) == 0
    assert buf.data["a"].shape == (5, 3) and buf.data["a"].dtype == jnp.int32
    assert buf.data["b"].shape == (5,)
    assert not np.asarray(buf.data["a"]).any()


@pytest.mark.parametrize("capacity", [0, -3, 2.0, "4", None])
def test_init_rejects_bad_capacity(capacity):
    with pytest.raises(ValueError, match="capacity"):
        ring.init(jnp.zeros(()), capacity)


@pytest.mark.parametrize("capacity,n", [(1, 5), (4, 4), (4, 11), (7, 30)])
def test_wrap_around_with_increasing_counters(capacity, n):
    buf = _filled(range(n), capacity)
    assert int(buf.size) == min(n, capacity)
    assert int(buf.pos) == n
    # get(age) is the entry pushed `age` pushes ago: n - age.
    assert _ages(buf) == [float(n - age) for age in range(1, int(buf.size) + 1)]
    # The storage holds exactly the newest `capacity` values.
    assert sorted(np.asarray(buf.data).tolist()) == sorted(
        float(v) for v in range(max(0, n - capacity), n)
    )


def test_partially_filled():
    buf = _filled([10, 11, 12], 8)
    assert int(buf.size) == 3
    assert _ages(buf) == [12.0, 11.0, 10.0]


@pytest.mark.parametrize("n", [5, 13])  # before and after wrapping (capacity 8)
def test_rewind(n):
    capacity = 8
    buf = _filled(range(n), capacity)
    before = _ages(buf)
    size = int(buf.size)
    for k in range(0, size + 1):
        back = ring.rewind(buf, k)
        assert int(back.size) == size - k
        assert int(back.pos) == n - k
        assert _ages(back) == before[k:]  # get(1) after rewind(k) = old get(k + 1)
    # Push after rewind overwrites the dropped entries, the rest stays.
    back = ring.rewind(buf, 3)
    back = ring.push(back, jnp.float32(100.0))
    back = ring.push(back, jnp.float32(101.0))
    assert _ages(back) == [101.0, 100.0, *before[3:]]
    assert int(back.size) == size - 1
    # Rewinding more than the size clamps to empty; negative is no rewind.
    empty = ring.rewind(buf, size + 5)
    assert int(empty.size) == 0 and int(empty.pos) == n - size
    assert _ages(ring.rewind(buf, -2)) == before
    refill = ring.push(empty, jnp.float32(7.0))
    assert _ages(refill) == [7.0]


def test_rewind_after_wrap_then_refill_keeps_order():
    buf = _filled(range(20), 6)  # holds 14..19
    buf = ring.rewind(buf, 4)  # holds 14, 15
    for v in (50, 51, 52, 53, 54, 55, 56):
        buf = ring.push(buf, jnp.float32(v))
    assert _ages(buf) == [56.0, 55.0, 54.0, 53.0, 52.0, 51.0]
    assert int(buf.size) == 6


def test_clear():
    buf = ring.clear(_filled(range(9), 4))
    assert int(buf.size) == 0
    buf = ring.push(buf, jnp.float32(3.0))
    assert _ages(buf) == [3.0]


def test_push_where_false_changes_nothing():
    buf = _filled([1, 2, 3], 4)
    same = ring.push(buf, jnp.float32(9.0), where=False)
    assert int(same.size) == 3 and int(same.pos) == 3
    np.testing.assert_array_equal(same.data, buf.data)
    pushed = ring.push(buf, jnp.float32(9.0), where=jnp.array(True))
    assert _ages(pushed) == [9.0, 3.0, 2.0, 1.0]


@pytest.mark.parametrize("n", [6, 23])  # partly filled, and after wrapping (capacity 16)
def test_sample_only_returns_stored_entries_roughly_uniformly(n):
    capacity = 16
    values = np.arange(1, n + 1, dtype=np.float32) * 10.0  # distinct, positive
    buf = _filled(values, capacity)  # storage starts as zeros: an empty slot reads 0
    stored = set(values[-capacity:].tolist())
    draws = np.asarray(
        jax.jit(ring.sample, static_argnums=2)(buf, jax.random.key(n), 20000)
    )
    assert set(draws.tolist()) <= stored  # never an empty slot (0) nor an overwritten one
    counts = np.array([(draws == v).sum() for v in sorted(stored)])
    assert counts.min() > 0  # every stored entry appears
    expected = draws.size / len(stored)
    chi2 = ((counts - expected) ** 2 / expected).sum()
    # dof = len(stored) - 1 ≤ 15: the 99.99 % point of chi² is below 45.
    assert chi2 < 45.0, (chi2, counts)


def test_sample_after_rewind_skips_dropped_entries():
    buf = ring.rewind(_filled([1, 2, 3, 4, 5], 8), 2)  # holds 1, 2, 3
    draws = np.asarray(ring.sample(buf, jax.random.key(0), 3000))
    assert set(draws.tolist()) == {1.0, 2.0, 3.0}


def test_sample_keys_matter():
    buf = _filled(range(1, 9), 8)
    a = ring.sample(buf, jax.random.key(0), 64)
    b = ring.sample(buf, jax.random.key(1), 64)
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, ring.sample(buf, jax.random.key(0), 64))


def _transition(i):
    return Transition(
        obs=jnp.full((4,), i, jnp.float32),
        action=jnp.int32(i % 2),
        reward=jnp.float32(-i),
        next_obs=jnp.full((4,), i + 1, jnp.float32),
        done=jnp.bool_(i % 3 == 0),
    )


def test_pytree_items_dict_and_transition():
    buf = ring.init({"x": jnp.zeros(2), "n": jnp.int32(0)}, 3)
    for i in range(5):
        buf = ring.push(buf, {"x": jnp.array([i, -i], jnp.float32), "n": jnp.int32(i)})
    item = ring.get(buf, 2)
    assert int(item["n"]) == 3 and item["x"].tolist() == [3.0, -3.0]

    replay = ring.init(_transition(0), 4)
    for i in range(1, 7):
        replay = ring.push(replay, _transition(i))
    t = ring.get(replay, 1)
    assert isinstance(t, Transition)
    assert t.obs.tolist() == [6.0] * 4 and int(t.action) == 0 and float(t.reward) == -6.0
    assert t.next_obs.tolist() == [7.0] * 4 and bool(t.done)
    batch = ring.sample(replay, jax.random.key(0), 50)
    assert batch.obs.shape == (50, 4) and batch.action.shape == (50,)
    # Fields of one sampled entry come from the same transition.
    np.testing.assert_array_equal(batch.next_obs[:, 0], batch.obs[:, 0] + 1)
    np.testing.assert_array_equal(batch.reward, -batch.obs[:, 0])
    assert set(np.asarray(batch.obs[:, 0]).tolist()) <= {3.0, 4.0, 5.0, 6.0}


def test_jitted_push_rewind_agree_with_eager():
    push = jax.jit(ring.push)
    rewind = jax.jit(ring.rewind)
    eager = jitted = ring.init(_transition(0), 5)
    ops = [("push", i) for i in range(7)] + [("rewind", 3)] + [("push", i) for i in range(9, 12)]
    ops += [("rewind", 10), ("push", 20)]
    for op, arg in ops:
        if op == "push":
            eager, jitted = ring.push(eager, _transition(arg)), push(jitted, _transition(arg))
        else:
            eager, jitted = ring.rewind(eager, arg), rewind(jitted, jnp.int32(arg))
        assert int(eager.size) == int(jitted.size) and int(eager.pos) == int(jitted.pos)
        for a, b in zip(jax.tree.leaves(eager.data), jax.tree.leaves(jitted.data), strict=True):
            np.testing.assert_array_equal(a, b)
    assert int(eager.size) == 1 and float(ring.get(eager, 1).reward) == -20.0


def test_ring_under_vmap():
    """One buffer per seed: vmapped pushes with per-seed conditions and rewinds."""
    bufs = jax.vmap(lambda _: ring.init(jnp.zeros(()), 4))(jnp.arange(3))
    for v in range(6):
        where = jnp.array([True, v % 2 == 0, False])
        bufs = jax.vmap(ring.push)(bufs, jnp.full((3,), float(v)), where)
    bufs = jax.vmap(ring.rewind)(bufs, jnp.array([1, 0, 2]))
    assert bufs.size.tolist() == [3, 3, 0]
    newest = jax.vmap(ring.get)(bufs, jnp.array([1, 1, 1]))
    assert newest[:2].tolist() == [4.0, 4.0]


# ------------------------------------------------ sampling distinct entries

_distinct = jax.jit(ring.distinct_indices, static_argnums=2)
_many_distinct = jax.jit(
    jax.vmap(ring.distinct_indices, in_axes=(0, None, None)), static_argnums=2
)


@pytest.mark.parametrize("n,k", [(20, 20), (21, 20), (50, 20), (100_000, 20), (7, 1)])
def test_distinct_indices_are_distinct_and_in_range(n, k):
    draws = np.asarray(_many_distinct(jax.random.split(jax.random.key(n), 500), n, k))
    assert draws.shape == (500, k) and draws.dtype == np.int32
    assert draws.min() >= 0 and draws.max() < n
    assert all(len(set(row)) == k for row in draws.tolist())


def test_distinct_indices_uniform_over_ordered_samples():
    """n = 5, k = 3: all 60 ordered samples equally likely (order included)."""
    n, k, draws = 5, 3, 30_000
    rows = np.asarray(_many_distinct(jax.random.split(jax.random.key(0), draws), n, k))
    codes = (rows * np.array([n * n, n, 1])).sum(1)
    counts = np.bincount(codes, minlength=n**3)
    valid = [a * n * n + b * n + c for a in range(n) for b in range(n) for c in range(n)
             if len({a, b, c}) == 3]
    assert counts.sum() == counts[valid].sum()  # only distinct triples
    expected = draws / len(valid)
    chi2 = ((counts[valid] - expected) ** 2 / expected).sum()
    assert chi2 < 110.0, chi2  # dof 59: the 99.99 % point is about 107


def test_distinct_indices_each_position_uniform_for_a_large_range():
    """n = 40, k = 20: every position (first, middle, last) is uniform over [0, n), so
    is the pool of all positions, and two positions are in random order."""
    n, k, draws = 40, 20, 4_000
    rows = np.asarray(_many_distinct(jax.random.split(jax.random.key(1), draws), n, k))
    for pos in (0, k // 2, k - 1):
        counts = np.bincount(rows[:, pos], minlength=n)
        expected = draws / n
        assert ((counts - expected) ** 2 / expected).sum() < 85.0  # dof 39, 99.99 %: ~80
    counts = np.bincount(rows.ravel(), minlength=n)  # k/n per draw, less spread than
    expected = draws * k / n  # a multinomial: the same bound holds with room to spare
    assert ((counts - expected) ** 2 / expected).sum() < 85.0
    # pairs of positions are not correlated: P(row[0] < row[1]) = 1/2
    assert abs((rows[:, 0] < rows[:, 1]).mean() - 0.5) < 0.035


def test_distinct_indices_below_k_stays_in_range():
    for n in (0, 1, 3, 19):
        x = np.asarray(_distinct(jax.random.key(n), n, 20))
        assert x.min() >= 0 and x.max() < max(n, 1)


def test_distinct_indices_rejects_bad_k():
    for k in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match=r"k=.* is invalid: must be an int >= 1"):
            ring.distinct_indices(jax.random.key(0), 10, k)


def test_distinct_ages_cost_does_not_grow_with_capacity():
    """No intermediate of the draw is as large as the replay: O(k²) work, not O(capacity)."""
    replay = ring.init(_transition(0), 100_000)
    replay = replay.replace(pos=jnp.int32(250_000), size=jnp.int32(100_000))
    jaxpr = jax.make_jaxpr(ring.distinct_ages, static_argnums=2)(replay, jax.random.key(0), 20)

    def shapes(jx):
        for eqn in jx.eqns:
            for v in eqn.outvars:
                yield getattr(v.aval, "shape", ())
            for sub in jax.core.jaxprs_in_params(eqn.params):
                yield from shapes(sub)

    assert max(max(s, default=1) for s in shapes(jaxpr.jaxpr)) <= 20 * 20


@pytest.mark.parametrize("n", [23, 40])  # capacity 16: after wrapping; and with a rewind
def test_sample_distinct_returns_distinct_stored_entries(n):
    capacity = 16
    values = np.arange(1, n + 1, dtype=np.float32) * 10.0
    buf = _filled(values, capacity)
    if n == 40:
        buf = ring.rewind(buf, 3)  # drops 400, 390, 380
    stored = set(np.asarray([ring.get(buf, a) for a in range(1, int(buf.size) + 1)]).tolist())
    k = 10
    sample = jax.jit(jax.vmap(ring.sample_distinct, in_axes=(None, 0, None)), static_argnums=2)
    draws = np.asarray(sample(buf, jax.random.split(jax.random.key(n), 3000), k))
    assert all(len(set(row)) == k and set(row) <= stored for row in draws.tolist())
    counts = np.array([(draws == v).sum() for v in sorted(stored)])
    expected = draws.size / len(stored)
    assert np.abs(counts - expected).max() < 5 * np.sqrt(expected)
    # The ages give the same entries, in the same order.
    key = jax.random.key(7)
    ages = ring.distinct_ages(buf, key, k)
    np.testing.assert_array_equal(ring.sample_distinct(buf, key, k), ring.get(buf, ages))
    assert set(np.asarray(ages).tolist()) <= set(range(1, int(buf.size) + 1))


def test_sample_distinct_under_vmap_with_per_seed_sizes():
    bufs = jax.vmap(lambda _: ring.init(jnp.zeros(()), 64))(jnp.arange(3))
    for v in range(1, 41):
        where = jnp.array([True, v <= 25, v <= 30])
        bufs = jax.vmap(ring.push)(bufs, jnp.full((3,), float(v)), where)
    keys = jax.random.split(jax.random.key(0), 3)
    ages = np.asarray(jax.vmap(ring.distinct_ages, in_axes=(0, 0, None))(bufs, keys, 25))
    for row, size in zip(ages, (40, 25, 30), strict=True):
        assert len(set(row.tolist())) == 25 and row.min() >= 1 and row.max() <= size
