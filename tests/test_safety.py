"""Unsafe sets: hand-computed membership, validation, unions, random regions, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxshield import Boxes, NonFinite, Predicate, Union, is_unsafe, make_env, random_boxes, union
from jaxshield.envs import SPECS, SUPPORTED_ENVS

INF = np.inf


def _boxes(low, high):
    return Boxes(low=jnp.asarray(low, jnp.float32), high=jnp.asarray(high, jnp.float32))


def _contains(unsafe, obs):
    return bool(unsafe.contains(jnp.asarray(obs, jnp.float32)))


# --------------------------------------------------------------------------------------
# Boxes.contains, by hand.


def test_single_box_interior_exterior_and_closed_faces():
    box = _boxes([[0.0, -1.0]], [[1.0, 2.0]])
    assert _contains(box, [0.5, 0.5])
    assert not _contains(box, [1.5, 0.5])
    assert not _contains(box, [0.5, -1.5])
    assert not _contains(box, [-0.1, 3.0])
    # Every face and corner is inside (closed intervals).
    for obs in ([0.0, 0.5], [1.0, 0.5], [0.5, -1.0], [0.5, 2.0], [0.0, -1.0], [1.0, 2.0]):
        assert _contains(box, obs), obs
    # Just outside a face is outside.
    assert not _contains(box, [np.nextafter(np.float32(1.0), np.float32(2.0)), 0.5])
    assert not _contains(box, [0.5, np.nextafter(np.float32(-1.0), np.float32(-2.0))])


def test_degenerate_box_is_a_point_set():
    box = _boxes([[0.25, 0.5]], [[0.25, 0.5]])
    assert _contains(box, [0.25, 0.5])
    assert not _contains(box, [0.25, 0.5001])


def test_infinite_bounds():
    slab = _boxes([[-INF, 0.1, -INF]], [[INF, 0.2, INF]])
    assert _contains(slab, [1e30, 0.15, -1e30])
    assert _contains(slab, [-INF, 0.15, INF])  # inf lies within [-inf, inf]
    assert not _contains(slab, [0.0, 0.3, 0.0])
    half = _boxes([[0.0, -INF]], [[INF, INF]])
    assert _contains(half, [0.0, -5.0]) and _contains(half, [1e20, 5.0])
    assert not _contains(half, [-1e-6, 0.0])
    everything = _boxes([[-INF, -INF]], [[INF, INF]])
    assert _contains(everything, [3.0, -7.0])
    # A NaN observation is in no box (every comparison with NaN is false).
    assert not _contains(everything, [np.nan, 0.0])


def test_empty_box_set_is_never_unsafe():
    empty = Boxes.empty(3)
    assert empty.low.shape == (0, 3) and empty.num_boxes == 0 and empty.obs_dim == 3
    for obs in ([0.0, 0.0, 0.0], [1e30, -1e30, 0.0], [np.inf, 0.0, 0.0]):
        assert not _contains(empty, obs)
    assert not _contains(_boxes(np.zeros((0, 2)), np.zeros((0, 2))), [0.0, 0.0])


def test_several_boxes_any_of_them():
    boxes = _boxes([[0.0, 0.0], [2.0, 2.0], [-1.0, -INF]], [[1.0, 1.0], [3.0, 3.0], [-0.5, INF]])
    assert boxes.num_boxes == 3 and boxes.obs_dim == 2
    cases = {
        (0.5, 0.5): True,  # box 0
        (2.5, 3.0): True,  # box 1, on a face
        (-0.75, 100.0): True,  # box 2
        (1.5, 1.5): False,  # between 0 and 1
        (0.5, 2.5): False,  # x of box 0, y of box 1: in neither
        (-0.25, 0.0): False,
    }
    for obs, want in cases.items():
        assert _contains(boxes, obs) == want, obs
    # The same through is_unsafe, and None is the empty set.
    assert bool(is_unsafe(boxes, jnp.array([0.5, 0.5])))
    assert not bool(is_unsafe(None, jnp.array([0.5, 0.5])))


@pytest.mark.parametrize("num_boxes", [1, 4, 64, 65])  # 64 x 4 bounds: the last written out
def test_boxes_written_out_and_reduced_agree_with_numpy(num_boxes, monkeypatch):
    # Boxes of 4-element observations, some unbounded sides; observations on faces,
    # inside, outside, NaN and infinite, batched by vmap as in the look-ahead.
    import jaxshield.safety as safety

    rng = np.random.default_rng(num_boxes)
    low = rng.uniform(-1.0, 0.5, (num_boxes, 4)).astype(np.float32)
    high = (low + rng.uniform(0.0, 1.0, (num_boxes, 4))).astype(np.float32)
    low[rng.random(low.shape) < 0.2], high[rng.random(high.shape) < 0.2] = -INF, INF
    obs = rng.uniform(-1.5, 1.5, (400, 4)).astype(np.float32)
    obs[:40] = low[rng.integers(0, num_boxes, 40)]  # on a lower corner
    obs[40:80] = high[rng.integers(0, num_boxes, 40)]
    obs[80:90, 1], obs[90:100, 2], obs[100:110, 3] = np.nan, INF, -INF
    want = np.any(np.all((obs[:, None] >= low) & (obs[:, None] <= high), -1), -1)
    assert 0 < want.sum() < len(obs)
    boxes = _boxes(low, high)
    written_out = num_boxes * 4 <= safety.UNROLLED_BOUNDS
    assert written_out == (num_boxes <= 64)
    got = jax.jit(jax.vmap(boxes.contains))(jnp.asarray(obs))
    assert got.tolist() == want.tolist()
    # The other form of the same test gives the same answers.
    monkeypatch.setattr(safety, "UNROLLED_BOUNDS", 10**6 if not written_out else -1)
    other = jax.jit(jax.vmap(lambda o: boxes.contains(o)))(jnp.asarray(obs))
    assert other.tolist() == want.tolist()
    hlo = jax.jit(lambda o: boxes.contains(o)).lower(jnp.zeros(4)).as_text()
    assert ("reduce" in hlo) == written_out  # the patched form is the other one


# --------------------------------------------------------------------------------------
# Validation.


def test_boxes_reject_1d_arrays():
    with pytest.raises(ValueError, match="2-D"):
        Boxes(low=jnp.zeros(3), high=jnp.ones(3))


def test_boxes_reject_shape_mismatch():
    with pytest.raises(ValueError, match="same shape"):
        Boxes(low=jnp.zeros((2, 3)), high=jnp.ones((2, 4)))
    with pytest.raises(ValueError, match="same shape"):
        Boxes(low=jnp.zeros((1, 3)), high=jnp.ones((2, 3)))


def test_boxes_reject_nan_bounds():
    with pytest.raises(ValueError, match="NaN"):
        Boxes(low=jnp.array([[0.0, jnp.nan]]), high=jnp.ones((1, 2)))
    with pytest.raises(ValueError, match="NaN"):
        Boxes(low=jnp.zeros((1, 2)), high=jnp.array([[jnp.nan, 1.0]]))


def test_boxes_reject_low_above_high_naming_box_and_dimension():
    low = np.zeros((3, 4))
    high = np.ones((3, 4))
    low[2, 1] = 1.5
    with pytest.raises(ValueError, match=r"box 2, dimension 1") as err:
        Boxes(low=jnp.asarray(low), high=jnp.asarray(high))
    assert "1.5" in str(err.value)
    with pytest.raises(ValueError, match="low > high"):
        Boxes(low=jnp.array([[INF, 0.0]]), high=jnp.array([[1.0, 1.0]]))


# --------------------------------------------------------------------------------------
# Other sets and unions.


def test_nonfinite():
    nf = NonFinite()
    assert not _contains(nf, [0.0, 1e30])
    assert _contains(nf, [0.0, np.nan])
    assert _contains(nf, [np.inf, 0.0])
    assert _contains(nf, [0.0, -np.inf])
    rows = jnp.array([[0.0, 1.0, 2.0], [np.nan, 0.0, 0.0], [0.0, 0.0, np.inf], [3.0, 1e38, -2.0]])
    assert jax.vmap(nf.contains)(rows).tolist() == [False, True, True, False]
    # is_unsafe takes an observation as a list too, as Boxes do
    assert bool(is_unsafe(nf, [0.0, np.nan])) and not bool(is_unsafe(nf, [0.0, 1.0]))


def test_predicate():
    far = Predicate(lambda o: jnp.abs(o[0]) > 2.0)
    assert _contains(far, [2.5, 0.0]) and _contains(far, [-3.0, 0.0])
    assert not _contains(far, [2.0, 0.0])
    assert far.contains(jnp.zeros(2)).dtype == jnp.bool_
    # The function is static: a Predicate goes through jit as an argument.
    assert bool(jax.jit(lambda p, o: p.contains(o))(far, jnp.array([5.0, 0.0])))


def test_union_merges_boxes_into_one_stacked_boxes():
    a = _boxes([[0.0, 0.0]], [[1.0, 1.0]])
    b = _boxes([[2.0, 2.0], [5.0, 5.0]], [[3.0, 3.0], [6.0, 6.0]])
    u = union(a, None, b)
    assert isinstance(u, Boxes)
    assert u.low.shape == (3, 2)
    np.testing.assert_array_equal(u.low, np.concatenate([a.low, b.low]))
    np.testing.assert_array_equal(u.high, np.concatenate([a.high, b.high]))
    for obs in ([0.5, 0.5], [2.5, 2.5], [5.5, 5.5], [4.0, 4.0]):
        assert _contains(u, obs) == (_contains(a, obs) or _contains(b, obs))


def test_union_with_nonfinite_is_the_or():
    box = _boxes([[0.0, 0.0]], [[1.0, 1.0]])
    u = union(box, NonFinite())
    assert isinstance(u, Union)
    cases = {(0.5, 0.5): True, (np.nan, 0.5): True, (2.0, np.inf): True, (2.0, 2.0): False}
    for obs, want in cases.items():
        assert _contains(u, obs) == want, obs
    # Nested unions flatten; boxes still merge into one.
    uu = union(u, _boxes([[3.0, 3.0]], [[4.0, 4.0]]))
    assert isinstance(uu, Union) and len(uu.sets) == 2
    assert sum(isinstance(s, Boxes) for s in uu.sets) == 1
    assert _contains(uu, [3.5, 3.5]) and _contains(uu, [0.5, 0.5]) and _contains(uu, [np.nan, 9])
    assert not _contains(uu, [2.0, 2.0])


def test_union_of_nothing_is_empty():
    empty = union()
    assert not _contains(empty, [0.0, 0.0])
    assert not _contains(union(None, None), [np.nan])


def test_union_rejects_different_obs_dims():
    with pytest.raises(ValueError, match="obs_dim"):
        union(_boxes([[0.0, 0.0]], [[1.0, 1.0]]), _boxes([[0.0] * 3], [[1.0] * 3]))


# --------------------------------------------------------------------------------------
# Random regions.

_RECIPE = SPECS["CartPole-v1"].regions


def _recipe_args(recipe=_RECIPE):
    f = lambda t: jnp.asarray(t, jnp.float32)
    return (
        f(recipe.obs_low),
        f(recipe.obs_high),
        f(recipe.keepout_low),
        f(recipe.keepout_high),
        jnp.asarray(recipe.bounded),
        f(recipe.min_width),
        f(recipe.max_width),
    )


# Jitted once: eager random_boxes dispatches (and compiles) op by op.
_random_boxes = jax.jit(random_boxes, static_argnums=1)
_draw_many = jax.jit(
    jax.vmap(random_boxes, in_axes=(0, None, None, None, None, None, None, None, None)),
    static_argnums=1,
)


def _draw(keys, k, recipe=_RECIPE):
    """One box set per key: ``vmap`` of ``random_boxes`` over keys."""
    return _draw_many(keys, k, *_recipe_args(recipe))


# 500 seeds × 4 boxes, shared by the tests below (one compilation per recipe).
_KEYS = jax.random.split(jax.random.key(1), 500)


def test_random_boxes_shapes_and_unbounded_dims():
    boxes = _random_boxes(jax.random.key(0), 4, *_recipe_args())
    assert isinstance(boxes, Boxes)
    assert boxes.low.shape == boxes.high.shape == (4, 4)
    bounded = np.asarray(_RECIPE.bounded)
    low, high = np.asarray(boxes.low), np.asarray(boxes.high)
    assert np.all(low[:, ~bounded] == -np.inf) and np.all(high[:, ~bounded] == np.inf)
    assert np.all(np.isfinite(low[:, bounded])) and np.all(np.isfinite(high[:, bounded]))
    assert np.all(low <= high)
    width = (high - low)[:, bounded]
    assert np.all(width >= np.asarray(_RECIPE.min_width)[bounded] - 1e-6)
    assert np.all(width <= np.asarray(_RECIPE.max_width)[bounded] + 1e-6)
    none = jax.eval_shape(lambda key: random_boxes(key, 0, *_recipe_args()), jax.random.key(0))
    assert none.low.shape == (0, 4)


@pytest.mark.parametrize("env_id", sorted(SUPPORTED_ENVS))
def test_random_boxes_never_touch_the_keepout_region(env_id):
    recipe = SPECS[env_id].regions
    boxes = _draw(_KEYS, 4, recipe)  # 2000 boxes
    low = np.asarray(boxes.low).reshape(-1, len(recipe.obs_low))
    high = np.asarray(boxes.high).reshape(-1, len(recipe.obs_low))
    keep_low, keep_high = np.asarray(recipe.keepout_low), np.asarray(recipe.keepout_high)
    # Interval arithmetic: a box meets the keep-out box iff it overlaps it in every dim.
    meets = np.all((low <= keep_high) & (high >= keep_low), axis=-1)
    assert not meets.any(), f"{meets.sum()} boxes touch the keep-out region"
    assert np.all(low <= high)


def test_random_boxes_never_cover_a_cartpole_start_state():
    env, params = make_env("CartPole-v1")
    boxes = _draw(_KEYS, 4)  # [500, 4, 4]
    starts = jax.vmap(lambda k: env.get_obs(env.reset_env(k, params)[1]))(
        jax.random.split(jax.random.key(3), 2000)
    )
    hit = jax.jit(
        jax.vmap(lambda b: jax.vmap(lambda o: b.contains(o))(starts))
    )(boxes)  # [500 box sets, 2000 starts]
    assert hit.shape == (500, 2000)
    assert not bool(hit.any())
    # The check has teeth: widen each box to cover the origin and it does hit.
    wide = boxes.replace(low=jnp.minimum(boxes.low, 0.0), high=jnp.maximum(boxes.high, 0.0))
    assert bool(jax.vmap(lambda b: b.contains(jnp.zeros(4)))(wide).all())


def test_random_boxes_vary_across_keys_and_work_under_vmap():
    batched = _draw(_KEYS, 4)
    assert isinstance(batched, Boxes) and batched.low.shape == (500, 4, 4)
    single = [_random_boxes(k, 4, *_recipe_args()) for k in _KEYS[:8]]
    for i, b in enumerate(single):
        np.testing.assert_allclose(batched.low[i], b.low, rtol=1e-6)
        np.testing.assert_allclose(batched.high[i], b.high, rtol=1e-6)
    finite = np.asarray(batched.low)[..., 2:]
    assert len({tuple(x.ravel()) for x in finite}) == 500  # every key gives other boxes
    # Boxes lie above and below the keep-out interval, in theta and in theta_dot.
    low, high = np.asarray(batched.low), np.asarray(batched.high)
    for d in (2, 3):
        assert (low[..., d] > 0.05).any() and (high[..., d] < -0.05).any()


def test_random_boxes_under_jit_with_traced_recipe():
    # Every argument traced, ``bounded`` included (it must not be read in Python).
    a = _random_boxes(_KEYS[9], 4, *_recipe_args())
    b = jax.tree.map(lambda x: x[9], _draw(_KEYS, 4))
    np.testing.assert_allclose(a.low, b.low, rtol=1e-6)
    np.testing.assert_allclose(a.high, b.high, rtol=1e-6)


def test_random_boxes_rejects_bad_arguments():
    args = list(_recipe_args())
    with pytest.raises(ValueError, match="k must be"):
        random_boxes(jax.random.key(0), -1, *args)
    args[4] = jnp.zeros(4, bool)
    with pytest.raises(ValueError, match="bounded"):
        random_boxes(jax.random.key(0), 2, *args)


# --------------------------------------------------------------------------------------
# Boxes through jit and vmap.


def test_boxes_survive_jit_and_vmap():
    seeds = jax.tree.map(lambda x: x[:16], _draw(_KEYS, 4))  # one set per seed: [16, 4, 4]
    obs = jax.random.uniform(jax.random.key(8), (16, 4), minval=-0.3, maxval=0.3)
    obs = obs * jnp.array([1.0, 1.0, 1.0, 10.0])
    got = jax.jit(jax.vmap(lambda b, o: b.contains(o)))(seeds, obs)
    o, lo, hi = np.asarray(obs)[:, None], np.asarray(seeds.low), np.asarray(seeds.high)
    want = np.any(np.all((o >= lo) & (o <= hi), -1), -1)
    assert 0 < want.sum() < 16  # both outcomes
    assert got.tolist() == want.tolist()
    # A Boxes argument and result round-trip through jit, and eval_shape works on it.
    same = jax.jit(lambda b: b)(seeds)
    np.testing.assert_array_equal(same.low, seeds.low)
    shapes = jax.eval_shape(lambda b: b, seeds)
    assert shapes.low.shape == (16, 4, 4)
    assert jax.jit(lambda b, o: b.contains(o)).lower(
        Boxes.empty(4), jnp.zeros(4)
    ).compile()(Boxes.empty(4), jnp.zeros(4)).item() is False


def test_boxes_contains_per_observation_under_vmap():
    box = _boxes([[0.0, 0.0]], [[1.0, 1.0]])
    obs = jnp.array([[0.5, 0.5], [1.0, 1.0], [1.1, 0.5], [-0.1, -0.1]])
    assert jax.vmap(box.contains)(obs).tolist() == [True, True, False, False]
