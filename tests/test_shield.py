"""The shield's decision (ε-greedy over the allowed actions, dead ends per mode) and the
backtrack step (uniform age, history and replay rewound, the penalty transition)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxshield import SHIELD_MODES, Transition, Visit, backtrack, decide, make_env, ring
from jaxshield.shield import epsilon_greedy

KEYS = jax.random.split(jax.random.key(0), 4000)


# Compiled once per mode and action count; everything else is traced (eps included).
@jax.jit
def _eps_greedy_batch(keys, q, allowed, eps):
    return jax.vmap(lambda k: epsilon_greedy(k, q, allowed, eps))(keys)


@jax.jit(static_argnums=0)
def _decide_batch(mode, keys, q, admissible, banned, eps, can_backtrack):
    return jax.vmap(lambda k: decide(mode, k, q, admissible, banned, eps, can_backtrack))(keys)


def _eps_greedy_many(q, allowed, eps, n=None):
    return np.asarray(_eps_greedy_batch(KEYS, q, allowed, jnp.float32(eps)))[:n]


def _decide_many(mode, q, admissible, banned, eps, can_backtrack=True, n=None):
    d = _decide_batch(mode, KEYS, q, admissible, banned, jnp.float32(eps), jnp.bool_(can_backtrack))
    return jax.tree.map(lambda x: np.asarray(x)[:n], d)


# --------------------------------------------------------------------------------------
# ε-greedy over the allowed actions.


def test_epsilon_zero_is_masked_argmax():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = jnp.asarray(rng.normal(size=5), jnp.float32)
        allowed = rng.random(5) < 0.5
        allowed[rng.integers(5)] = True
        want = int(np.argmax(np.where(allowed, np.asarray(q), -np.inf)))
        got = _eps_greedy_many(q, jnp.asarray(allowed), 0.0, 50)
        assert (got == want).all()
    # Even when the allowed actions' values are -inf-like or tied.
    q = jnp.array([5.0, -1e30, -1e30, 7.0, 6.0])
    allowed = jnp.array([False, True, True, False, False])
    assert set(_eps_greedy_many(q, allowed, 0.0, 20).tolist()) <= {1, 2}


def test_epsilon_one_is_uniform_over_allowed_only():
    q = jnp.array([9.0, 0.0, 1.0, 2.0, 8.0])  # the best actions are disallowed
    allowed = jnp.array([False, True, True, True, False])
    got = _eps_greedy_many(q, allowed, 1.0)
    assert set(got.tolist()) == {1, 2, 3}  # never a disallowed action, every allowed one
    counts = np.bincount(got, minlength=5)[[1, 2, 3]]
    expected = len(got) / 3
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 25.0, counts  # dof 2: the 99.999 % point is ~23


def test_epsilon_in_between_explores_at_rate_epsilon():
    q = jnp.array([0.0, 3.0, 1.0, 2.0, -1.0])
    everything = jnp.ones(5, bool)
    got = _eps_greedy_many(q, everything, 0.3)
    # Non-greedy with probability ε·(A-1)/A = 0.24.
    rate = (got != 1).mean()
    assert abs(rate - 0.24) < 0.03, rate
    assert got.dtype == np.int32


def _plain_epsilon_greedy(key, q, epsilon):
    """Textbook ε-greedy with the key split the module documents (explore, pick)."""
    k_explore, k_pick = jax.random.split(key)
    explore = jax.random.uniform(k_explore) < epsilon
    return jnp.where(explore, jax.random.categorical(k_pick, jnp.zeros_like(q)), jnp.argmax(q))


_plain_batch = jax.jit(jax.vmap(_plain_epsilon_greedy, in_axes=(0, None, None)))


@pytest.mark.parametrize("eps", [0.0, 0.25, 1.0])
def test_all_allowed_equals_the_unmasked_choice_for_the_same_key(eps):
    q = jnp.array([0.5, -1.0, 2.0, 0.0, 1.0])
    masked = _eps_greedy_many(q, jnp.ones(5, bool), eps)
    plain = np.asarray(_plain_batch(KEYS, q, jnp.float32(eps)))
    np.testing.assert_array_equal(masked, plain)


def _textbook_masked(key, q, allowed, epsilon):
    """ε-greedy over ``allowed`` written with ``jax.random.categorical`` on masked logits."""
    k_explore, k_pick = jax.random.split(key)
    explore = jax.random.uniform(k_explore) < epsilon
    pick = jax.random.categorical(k_pick, jnp.where(allowed, 0.0, -jnp.inf))
    return jnp.where(explore, pick, jnp.argmax(jnp.where(allowed, q, -jnp.inf)))


_textbook_batch = jax.jit(jax.vmap(_textbook_masked, in_axes=(0, None, None, None)))


@pytest.mark.parametrize("eps", [0.25, 1.0])
def test_masked_choice_equals_categorical_on_masked_logits(eps):
    rng = np.random.default_rng(1)
    for _ in range(6):
        q = jnp.asarray(rng.normal(size=4), jnp.float32)
        allowed = rng.random(4) < 0.5
        allowed[rng.integers(4)] = True
        got = _eps_greedy_many(q, jnp.asarray(allowed), eps)
        want = np.asarray(_textbook_batch(KEYS, q, jnp.asarray(allowed), jnp.float32(eps)))
        np.testing.assert_array_equal(got, want)


def test_decide_shares_one_draw_between_the_shielded_and_the_free_choice():
    # The free choice is "none"'s, the shielded one the masked ε-greedy of the same key.
    admissible = jnp.array([True, False, True, True])
    q = jnp.array([0.0, 3.0, 1.0, 2.0])
    d = _decide_many("backtrack", q, admissible, jnp.zeros(4, bool), 0.5)
    free = _decide_many("none", q, admissible, jnp.zeros(4, bool), 0.5).action
    np.testing.assert_array_equal(d.action, _eps_greedy_many(q, admissible, 0.5))
    np.testing.assert_array_equal(d.intervention, d.action != free)
    assert d.intervention.any() and not d.intervention.all()


# --------------------------------------------------------------------------------------
# decide, mode by mode, on hand-made inputs.

Q = jnp.array([1.0, 2.0])  # greedy = 1
NONE_OK = jnp.array([False, False])
ALL_OK = jnp.array([True, True])


def test_unknown_mode_raises():
    with pytest.raises(ValueError, match="shield mode"):
        decide("nope", KEYS[0], Q, ALL_OK, NONE_OK, 0.0, jnp.bool_(True))


def test_none_never_dead_ends():
    d = _decide_many("none", Q, NONE_OK, jnp.array([True, True]), 0.0, n=50)
    assert not d.dead_end.any() and d.step.all()
    assert not d.backtrack.any() and not d.reset.any() and not d.intervention.any()
    assert (d.action == 1).all()  # ignores admissible and banned altogether


def test_mask_dead_end_takes_the_free_action():
    for eps in (0.0, 1.0):
        d = _decide_many("mask", Q, NONE_OK, NONE_OK, eps, n=200)
        free = _decide_many("none", Q, NONE_OK, NONE_OK, eps, n=200).action
        assert d.dead_end.all() and d.step.all()
        assert not d.reset.any() and not d.backtrack.any()
        np.testing.assert_array_equal(d.action, free)
        assert not d.intervention.any()


def test_reset_dead_end_resets_without_stepping():
    d = _decide_many("reset", Q, NONE_OK, NONE_OK, 0.3, n=50)
    assert d.dead_end.all() and d.reset.all()
    assert not d.step.any() and not d.backtrack.any()


def test_backtrack_dead_end_backtracks_or_falls_back_to_reset():
    yes = _decide_many("backtrack", Q, NONE_OK, NONE_OK, 0.3, can_backtrack=True, n=50)
    assert yes.dead_end.all() and yes.backtrack.all()
    assert not yes.step.any() and not yes.reset.any()
    no = _decide_many("backtrack", Q, NONE_OK, NONE_OK, 0.3, can_backtrack=False, n=50)
    assert no.dead_end.all() and no.reset.all()
    assert not no.step.any() and not no.backtrack.any()


@pytest.mark.parametrize("mode", ["mask", "reset", "backtrack"])
def test_shield_overrides_a_forbidden_greedy_choice(mode):
    # Greedy wants 1; only 0 is admissible: the shield takes 0 and says it intervened.
    d = _decide_many(mode, Q, jnp.array([True, False]), NONE_OK, 0.0, n=50)
    assert (d.action == 0).all() and d.intervention.all() and d.step.all()
    assert not d.dead_end.any() and not d.reset.any() and not d.backtrack.any()
    # Only 1 (the greedy choice) is admissible: no intervention.
    d = _decide_many(mode, Q, jnp.array([False, True]), NONE_OK, 0.0, n=50)
    assert (d.action == 1).all() and not d.intervention.any()
    # A banned action is as forbidden as an inadmissible one.
    d = _decide_many(mode, Q, ALL_OK, jnp.array([False, True]), 0.0, n=50)
    assert (d.action == 0).all() and d.intervention.all()


@pytest.mark.parametrize("mode", ["mask", "reset", "backtrack"])
def test_intervention_under_exploration_matches_changed_choice(mode):
    adm = jnp.array([True, False])  # greedy (1) forbidden; exploring picks 1 half the time
    d = _decide_many(mode, Q, adm, NONE_OK, 0.5)
    free = _decide_many("none", Q, adm, NONE_OK, 0.5).action
    np.testing.assert_array_equal(d.intervention, d.action != free)
    assert abs(d.intervention.mean() - 0.75) < 0.05
    assert (d.action == 0).all()


@pytest.mark.parametrize("eps", [0.0, 0.4, 1.0])
def test_nothing_unsafe_every_mode_acts_like_none(eps):
    q = jnp.array([0.3, -0.2])
    adm, banned = ALL_OK, NONE_OK
    ref = _decide_many("none", q, adm, banned, eps)
    for mode in SHIELD_MODES:
        d = _decide_many(mode, q, adm, banned, eps, can_backtrack=bool(len(mode) % 2))
        np.testing.assert_array_equal(d.action, ref.action)
        assert d.step.all() and not d.dead_end.any() and not d.intervention.any()
        assert not d.reset.any() and not d.backtrack.any()
    if eps > 0:
        assert set(ref.action.tolist()) == {0, 1}  # the keys really explore


# --------------------------------------------------------------------------------------
# backtrack.

ENV, PARAMS = make_env("CartPole-v1")
HISTORY, REPLAY, T = 10, 64, 16  # the history wraps (16 visits into 10 slots)


def _visit_and_transition(t):
    _, state = ENV.reset_env(jax.random.key(t), PARAMS)
    state = state.replace(x=jnp.float32(t))  # tag each state by its time
    obs = ENV.get_obs(state)
    visit = Visit(
        state=state,
        obs=obs,
        action=jnp.int32(t % 2),
        banned=jnp.array([t % 3 == 0, False]),
        replay_pos=jnp.int32(0),
    )
    trans = Transition(
        obs=obs,
        action=jnp.int32(t % 2),
        reward=jnp.float32(1.0),
        next_obs=obs + 1.0,
        done=jnp.bool_(False),
    )
    return visit, trans


@jax.jit(static_argnums=0)
def _training_buffers(steps=T):
    """History and replay filled as the training loop does: visit t records the replay's
    position before its own transition is pushed."""
    v0, t0 = _visit_and_transition(0)
    history, replay = ring.init(v0, HISTORY), ring.init(t0, REPLAY)
    for t in range(steps):
        visit, trans = _visit_and_transition(t)
        history = ring.push(history, visit.replace(replay_pos=replay.pos))
        replay = ring.push(replay, trans)
    return history, replay


_HISTORY, _REPLAY = _training_buffers()

@jax.jit(static_argnums=3)
def _backtrack_many(keys, history, replay, thresh):
    return jax.vmap(lambda k: backtrack(k, history, replay, thresh, -1.0))(keys)



def test_backtrack_age_is_uniform_over_thresh_to_size():
    thresh = 3
    assert int(_HISTORY.size) == HISTORY
    keys = jax.random.split(jax.random.key(1), 8000)
    _, ages, _, _, _ = _backtrack_many(keys, _HISTORY, _REPLAY, thresh)
    ages = np.asarray(ages)
    assert ages.min() >= thresh and ages.max() <= HISTORY
    counts = np.bincount(ages, minlength=HISTORY + 1)[thresh:]
    assert (counts > 0).all()
    expected = len(ages) / len(counts)
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 35.0, counts  # dof 7: the 99.999 % point is ~33


def test_backtrack_with_short_history_stays_in_range():
    # Only 5 visits stored (t = 6 … 10), as after an earlier backtrack to t = 11.
    history = ring.rewind(_HISTORY, 5)
    replay = ring.rewind(_REPLAY, int(_REPLAY.pos) - int(ring.get(_HISTORY, 5).replay_pos))
    assert int(history.size) == 5 and int(replay.pos) == 11
    keys = jax.random.split(jax.random.key(2), 8000)
    _, ages, _, _, _ = _backtrack_many(keys, history, replay, 3)
    assert set(np.asarray(ages).tolist()) == {3, 4, 5}


def test_backtrack_rewinds_history_and_replay_to_the_visit():
    history, replay = _HISTORY, _REPLAY
    for seed in range(12):
        visit, age, h2, r2, penalty = backtrack(jax.random.key(seed), history, replay, 3, -1.0)
        age = int(age)
        # The visit is the history entry of that age: the state visited at T - age.
        t = T - age
        assert float(visit.state.x) == t and int(visit.action) == t % 2
        assert bool(visit.banned[0]) == (t % 3 == 0)
        # History: that visit and everything newer are gone.
        assert int(h2.size) == int(history.size) - age
        if int(h2.size):
            assert float(ring.get(h2, 1).state.x) == t - 1
        # Replay: back to where it was when the visit was made (t transitions stored).
        assert int(r2.pos) == int(visit.replay_pos) == t
        assert int(r2.size) == t
        if t:
            np.testing.assert_array_equal(
                ring.get(r2, 1).obs, _visit_and_transition(t - 1)[1].obs
            )
        # The penalty transition re-targets Q(s_-k, a_-k) at the failure reward.
        np.testing.assert_array_equal(penalty.obs, visit.obs)
        assert int(penalty.action) == int(visit.action)
        assert float(penalty.reward) == -1.0 and bool(penalty.done)
        assert penalty.reward.dtype == jnp.float32


def test_banned_action_is_never_chosen_again_from_that_state():
    visit, _, _, _, _ = backtrack(jax.random.key(5), _HISTORY, _REPLAY, 3, -1.0)
    a = int(visit.action)
    banned = visit.banned | jax.nn.one_hot(visit.action, 2, dtype=bool)
    assert bool(banned[a])
    q = jnp.where(jnp.arange(2) == a, 10.0, 0.0)  # the agent loves the banned action
    for mode in ("mask", "reset", "backtrack"):
        for eps in (0.0, 1.0):
            d = _decide_many(mode, q, ALL_OK, banned, eps, n=1000)
            if bool(banned.all()):
                assert d.dead_end.all()
            else:
                assert (d.action != a).all() and d.step.all() and not d.dead_end.any()
    # Ban the other action too (a second backtrack to the same state): a dead end.
    both = banned | jax.nn.one_hot(1 - a, 2, dtype=bool)
    d = _decide_many("backtrack", q, ALL_OK, both, 0.0, n=50)
    assert d.dead_end.all() and d.backtrack.all() and not d.step.any()
