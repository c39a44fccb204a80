"""The environment adapter: supported ids, CartPole against gymnasium, the NaN observation."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshield
from jaxshield import Boxes, NonFinite, invalid_observation, make_env
from jaxshield.envs import SPECS, model_step, num_actions, obs_dim, observe, spec


@pytest.mark.parametrize("env_id", jaxshield.SUPPORTED_ENVS)
def test_make_env_supported(env_id):
    env, params = make_env(env_id)
    assert num_actions(env) >= 2
    _, state = env.reset_env(jax.random.key(0), params)
    assert observe(env, params, state).shape == (obs_dim(env, params),)
    assert observe(env, params, state).dtype == jnp.float32
    # The spec (plain data, read without building the environment) agrees with it.
    sp = spec(env_id)
    assert sp.num_actions == num_actions(env) and len(sp.action_names) == sp.num_actions
    assert sp.obs_dim == obs_dim(env, params)
    assert len(sp.regions.obs_low) == sp.obs_dim
    states = sp.sample_states(env, params, jax.random.key(1), 64)
    values = np.stack([np.asarray(getattr(states, f)) for f in sp.state_fields], -1)
    assert values.shape == (64, len(sp.state_fields))
    assert np.all(values >= np.array(sp.state_low)) and np.all(values <= np.array(sp.state_high))
    assert len(np.unique(values[:, 0])) == 64  # distinct states
    assert np.all(np.asarray(states.time) == 0)


def test_specs_cover_exactly_the_supported_envs():
    assert tuple(SPECS) == jaxshield.SUPPORTED_ENVS
    with pytest.raises(ValueError, match="Pendulum-v1"):
        spec("Pendulum-v1")
    cartpole = spec("CartPole-v1")
    assert cartpole.max_score == 500 and cartpole.solve.score == 190
    assert cartpole.obs_names == ("x", "x_dot", "theta", "theta_dot")
    assert spec("Acrobot-v1").solve is None  # CartPole's rules do not fit its scores


def test_make_env_cartpole():
    env, params = make_env("CartPole-v1")
    assert env.num_actions == 2
    assert obs_dim(env, params) == 4
    assert params.max_steps_in_episode == 500


@pytest.mark.parametrize("env_id", ["Nope-v0", "Pendulum-v1", "MountainCarContinuous-v0"])
def test_make_env_rejects_unsupported_ids_naming_them(env_id):
    with pytest.raises(ValueError) as err:
        make_env(env_id)
    msg = str(err.value)
    assert env_id in msg
    for supported in jaxshield.SUPPORTED_ENVS:
        assert supported in msg


def test_make_env_says_why_a_known_env_is_refused():
    with pytest.raises(ValueError, match="continuous"):
        make_env("Pendulum-v1")
    with pytest.raises(ValueError, match="not a gymnax environment"):
        make_env("Nope-v0")


# --------------------------------------------------------------------------------------
# CartPole's model step against gymnasium's reference implementation.


def test_cartpole_model_step_matches_gymnasium():
    env, params = make_env("CartPole-v1")
    rng = np.random.default_rng(0)
    n = 400
    states = np.stack(
        [
            rng.uniform(-2.0, 2.0, n),
            rng.uniform(-2.0, 2.0, n),
            rng.uniform(-0.2, 0.2, n),
            rng.uniform(-2.0, 2.0, n),
        ],
        axis=-1,
    ).astype(np.float32)
    # Some states right at the edges, so that both termination outcomes occur often.
    states[:60, 0] = rng.choice([-1.0, 1.0], 60) * rng.uniform(2.35, 2.4, 60)
    states[60:120, 2] = rng.choice([-1.0, 1.0], 60) * rng.uniform(0.2, 0.209, 60)
    actions = rng.integers(0, 2, n)

    _, template = env.reset_env(jax.random.key(0), params)

    @jax.jit
    def step(s, a):
        state = template.replace(x=s[0], x_dot=s[1], theta=s[2], theta_dot=s[3])
        nxt, reward, term = model_step(env, params, state, a)
        return observe(env, params, nxt), reward, term, nxt.time

    got_obs, got_rew, got_term, got_time = jax.vmap(step)(jnp.asarray(states), jnp.asarray(actions))

    gym = gymnasium.make("CartPole-v1").unwrapped
    want_obs, want_term = [], []
    for s, a in zip(states, actions, strict=True):
        gym.state = np.array(s, np.float64)
        gym.steps_beyond_terminated = None
        obs, _, terminated, truncated, _ = gym.step(int(a))
        assert not truncated
        want_obs.append(obs)
        want_term.append(terminated)
    want_obs, want_term = np.array(want_obs), np.array(want_term)

    np.testing.assert_allclose(np.asarray(got_obs), want_obs, rtol=1e-5, atol=1e-5)
    # Termination is a threshold on the next state: compare where float32 rounding
    # cannot flip it.
    thr = np.array([2.4, 12 * 2 * np.pi / 360])
    margin = np.abs(np.abs(want_obs[:, [0, 2]]) - thr).min(axis=1)
    clear = margin > 1e-5
    assert clear.mean() > 0.95
    np.testing.assert_array_equal(np.asarray(got_term)[clear], want_term[clear])
    assert 0.1 < want_term[clear].mean() < 0.5  # both outcomes are exercised
    np.testing.assert_array_equal(np.asarray(got_rew), 1.0)  # the root was never terminal
    np.testing.assert_array_equal(np.asarray(got_time), 1)


def test_model_step_is_deterministic_and_ignores_time_limit():
    env, params = make_env("CartPole-v1")
    _, state = env.reset_env(jax.random.key(3), params)
    state = state.replace(time=params.max_steps_in_episode + 10)  # past the limit
    a, _, term_a = model_step(env, params, state, 1)
    b, _, term_b = model_step(env, params, state, 1)
    np.testing.assert_array_equal(observe(env, params, a), observe(env, params, b))
    assert not bool(term_a) and not bool(term_b)  # the time limit is not a termination
    assert int(a.time) == params.max_steps_in_episode + 11  # no auto-reset happened


# --------------------------------------------------------------------------------------
# The invalid-state observation.


def _pole_box():
    # Unsafe: theta in [0.05, 0.1] (any x, x_dot, theta_dot).
    return Boxes(
        low=jnp.array([[-jnp.inf, -jnp.inf, 0.05, -jnp.inf]]),
        high=jnp.array([[jnp.inf, jnp.inf, 0.1, jnp.inf]]),
    )


@pytest.mark.parametrize("index", [0, 2, 3])
def test_invalid_observation_nan_exactly_at_index_iff_unsafe(index):
    box = _pole_box()
    rng = np.random.default_rng(index)
    obs = rng.uniform(-0.2, 0.2, (500, 4)).astype(np.float32)
    obs[:10, 2] = 0.05  # on the closed face: unsafe
    obs[10:20, 2] = 0.1
    seen = np.asarray(jax.vmap(lambda o: invalid_observation(o, box, index))(jnp.asarray(obs)))
    unsafe = (obs[:, 2] >= 0.05) & (obs[:, 2] <= 0.1)
    assert 0.1 < unsafe.mean() < 0.9
    nan = np.isnan(seen)
    np.testing.assert_array_equal(nan[:, index], unsafe)
    assert not np.delete(nan, index, axis=1).any()  # no other element is touched
    np.testing.assert_array_equal(seen[~nan], obs[~nan])  # the rest passes unchanged


def test_invalid_observation_with_no_unsafe_set_is_identity():
    obs = jnp.array([0.1, -0.2, 0.3, jnp.inf])
    np.testing.assert_array_equal(invalid_observation(obs, None, 1), obs)


def test_invalid_observation_with_nonfinite_set():
    obs = jnp.array([0.1, -0.2, jnp.inf, 0.4])
    seen = invalid_observation(obs, NonFinite(), 0)
    assert np.isnan(seen[0]) and np.isinf(seen[2]) and seen[1] == obs[1]


@pytest.mark.parametrize("env_id", sorted(SPECS))
@pytest.mark.parametrize("n", [1, 9, 3000])
def test_successors_written_out_or_looped_are_the_same_steps(env_id, n):
    """Both forms of ``successors`` give, bit for bit, the same children, rewards, ends
    and unsafe tests, and those are each state's own gymnax step (checked one state and
    action at a time, to float rounding: that is another program)."""
    from jaxshield.envs import successors, unsafe_judge

    env, params = make_env(env_id)
    key_states, key_boxes = jax.random.split(jax.random.key(n))
    states = spec(env_id).sample_states(env, params, key_states, n)
    boxes = jaxshield.random_boxes(key_boxes, 3, *spec(env_id).regions.arrays())
    judge = unsafe_judge(env, params, boxes)
    both = jax.jit(lambda s: (successors(env, params, s, judge=judge),
                              successors(env, params, s, judge=judge, inline=True)))
    looped, written = both(states)
    for a, b in zip(jax.tree.leaves(looped), jax.tree.leaves(written), strict=True):
        assert a.shape[:2] == (num_actions(env), n)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Flat, child a of state i at a·n + i: in one program, and over a batch of rows
    # (under vmap, where the looped form writes each action's children in place).
    flat = jax.jit(lambda s: [successors(env, params, s, judge=judge, flat=True, inline=w)
                              for w in (False, True)])
    rows = jax.tree.map(lambda x: x.reshape(n, 1, *x.shape[1:]), states)  # n rows of 1
    by_rows = jax.jit(jax.vmap(lambda s: successors(env, params, s, judge=judge, flat=True)))
    for got in (*flat(states), jax.tree.map(lambda x: x.swapaxes(0, 1).reshape(
            -1, *x.shape[2:]), by_rows(rows))):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(looped), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b).reshape(a.shape))

    one = jax.jit(lambda s, a: model_step(env, params, s, a))
    nxt, reward, term, bad = looped
    at = lambda tree, *index: jax.tree.map(lambda x: x[index], tree)  # noqa: E731
    for i in np.random.default_rng(n).choice(n, size=min(n, 5), replace=False):
        for a in range(num_actions(env)):
            want_state, want_reward, want_term = one(at(states, i), jnp.int32(a))
            child = at(nxt, a, i)
            for got, want in zip(jax.tree.leaves(child), jax.tree.leaves(want_state),
                                 strict=True):
                np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6,
                                           atol=1e-6)
            assert float(reward[a, i]) == pytest.approx(float(want_reward))
            assert bool(term[a, i]) == bool(want_term)
            # The unsafe test of that very child.
            assert bool(bad[a, i]) == bool(jaxshield.is_unsafe(boxes, observe(env, params, child)))


@pytest.mark.parametrize("env_id,share", [("Acrobot-v1", False), ("CartPole-v1", True),
                                          ("MountainCar-v0", False)])
def test_siblings_share_their_action_free_values_only_where_they_are_equal(env_id, share):
    """CartPole's children of one state get the same ``cos θ'`` and ``sin θ'``, bit for
    bit (``θ' = θ + τ·θ̇``); MountainCar's ``cos 3x'`` differs between its children (its
    position moves by the new velocity), and Acrobot's step has no action-free values."""
    from jaxshield.envs import action_free, siblings_share, successors

    env, params = make_env(env_id)
    assert siblings_share(env, params) is share
    states = spec(env_id).sample_states(env, params, jax.random.key(4), 200)
    children = jax.jit(lambda s: successors(env, params, s)[0])(states)  # [A, F, ...]
    values = [jax.jit(lambda s: action_free(env, params, s))(jax.tree.map(lambda x, a=a: x[a],
                                                                          children))
              for a in range(num_actions(env))]
    if env_id == "Acrobot-v1":
        assert values[0] == []
        return
    equal = all(np.array_equal(np.asarray(u), np.asarray(v))
                for other in values[1:] for u, v in zip(values[0], other, strict=True))
    assert equal is share


@pytest.mark.parametrize("env_id,shared_values", [("Acrobot-v1", 0), ("CartPole-v1", 2),
                                                   ("MountainCar-v0", 1)])
def test_the_step_cut_in_two_is_the_step(env_id, shared_values):
    """``per_action(shared(s), s, a)`` is ``model_step(s, a)``; the shared part holds
    the action-free trigonometric values (CartPole: ``cos θ`` and ``sin θ``; Acrobot's
    depend on the torque), and a wrong cut (values swapped) changes the children."""
    from jaxshield.envs import shared_and_per_action

    env, params = make_env(env_id)
    states = spec(env_id).sample_states(env, params, jax.random.key(3), 500)
    shared, per_action = shared_and_per_action(env, params, jax.tree.map(lambda x: x[0], states))
    values = jax.jit(jax.vmap(shared))(states)
    assert len(values) == shared_values
    if env_id == "CartPole-v1":
        np.testing.assert_allclose(np.asarray(values[0]), np.cos(np.asarray(states.theta)),
                                   rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(np.asarray(values[1]), np.sin(np.asarray(states.theta)),
                                   rtol=1e-6, atol=1e-7)
    for a in range(num_actions(env)):
        cut = jax.jit(jax.vmap(lambda s, a=a: per_action(shared(s), s, a)))(states)
        whole = jax.jit(jax.vmap(lambda s, a=a: model_step(env, params, s, a)))(states)
        for got, want in zip(jax.tree.leaves(cut), jax.tree.leaves(whole), strict=True):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        if shared_values == 2:
            swapped = jax.jit(jax.vmap(
                lambda s, a=a: per_action(shared(s)[::-1], s, a)))(states)
            assert not np.array_equal(np.asarray(swapped[0].theta_dot),
                                      np.asarray(whole[0].theta_dot))


def test_the_step_is_cut_once_per_state_type():
    """The look-ahead cuts the step at every level: the cut is made once per environment,
    parameters and state type (the same functions again, not a new trace of the step),
    anew for another state type, and parameters that cannot be hashed (arrays) are cut
    afresh each time, with the same children."""
    from jaxshield.envs import shared_and_per_action

    env, params = make_env("CartPole-v1")
    states = spec("CartPole-v1").sample_states(env, params, jax.random.key(4), 8)
    one = jax.tree.map(lambda x: x[0], states)
    first = shared_and_per_action(env, params, one)
    assert shared_and_per_action(env, params, jax.tree.map(lambda x: x[1], states)) is first
    traced = []
    jax.jit(lambda s: traced.append(shared_and_per_action(env, params, s)))(one)
    assert traced[0] is first  # a tracer of the same type: the same cut
    wide = jax.tree.map(lambda x: jnp.asarray(x, jnp.float16) if x.dtype == jnp.float32 else x,
                        one)
    assert shared_and_per_action(env, params, wide) is not first
    as_arrays = params.replace(force_mag=jnp.float32(params.force_mag))
    with pytest.raises(TypeError):
        hash(as_arrays)
    again = shared_and_per_action(env, as_arrays, one)
    assert again is not first
    for a in range(num_actions(env)):
        got = jax.jit(jax.vmap(lambda s, a=a: again[1](again[0](s), s, a)))(states)
        want = jax.jit(jax.vmap(lambda s, a=a: model_step(env, params, s, a)))(states)
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
