"""The look-ahead tree against an independent brute force over every action sequence.

The reference enumerates action sequences depth-first in plain Python with gymnasium's
own CartPole-v1 (float64), so it shares no code with ``jaxshield.lookahead``: not the
dynamics, not the unsafe check, not the tree layout. Cases whose outcome could flip by
float rounding (a visited state within ``MARGIN`` of a box face or of a termination
threshold) are left out, and the test checks that few are.
"""

import math
import re

import chex
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshield
from jaxshield import Boxes, admissible, expand, leaf_actions, tree_steps
from jaxshield.bench.compiled import evaluated
from jaxshield.envs import model_step, observe

ENV, PARAMS = jaxshield.make_env("CartPole-v1")
X_THRESHOLD = 2.4
THETA_THRESHOLD = 12 * 2 * math.pi / 360
MARGIN = 1e-4


# --------------------------------------------------------------------------------------
# The reference: gymnasium's CartPole, enumerated depth-first.


class BruteForce:
    """``admissible`` by enumerating every action sequence with gymnasium's CartPole."""

    def __init__(self):
        self.gym = gymnasium.make("CartPole-v1").unwrapped

    def step(self, state: np.ndarray, action: int):
        self.gym.state = np.array(state, np.float64)
        self.gym.steps_beyond_terminated = None  # no "stepping after done" warnings
        _, _, terminated, _, _ = self.gym.step(int(action))
        return np.array(self.gym.state, np.float64), bool(terminated)

    def __call__(self, root, low, high, depth, stop_at_end=True):
        """Returns ``(admissible [2], stats)``; ``stats`` has the smallest margin of any
        visited state to a box face or a termination threshold, and path counts.

        ``stop_at_end=False`` is the wrong semantics (look past a natural end), used only
        to show that the cases tell the two apart."""
        stats = {"margin": math.inf, "ended_early": 0, "failed": 0, "reached_depth": 0}

        def note_margin(s):
            near = np.all((s >= low - MARGIN) & (s <= high + MARGIN), axis=-1)
            if near.any():
                faces = np.minimum(np.abs(s - low), np.abs(s - high))[near]
                stats["margin"] = min(stats["margin"], float(faces.min()))
            stats["margin"] = min(
                stats["margin"],
                abs(abs(s[0]) - X_THRESHOLD),
                abs(abs(s[2]) - THETA_THRESHOLD),
            )

        def safe_after(parent, action, level):
            s, terminated = self.step(parent, action)
            note_margin(s)
            if np.any(np.all((s >= low) & (s <= high), axis=-1)):  # closed boxes
                stats["failed"] += 1
                return False
            if terminated and stop_at_end:  # a natural end: safe from here on
                stats["ended_early"] += level < depth
                return True
            if level == depth:
                stats["reached_depth"] += 1
                return True
            # No short-circuit: every node is visited, so the margin covers them all.
            return any([safe_after(s, a, level + 1) for a in range(2)])

        if depth == 0:
            return np.ones(2, bool), stats
        return np.array([safe_after(np.asarray(root, np.float64), a, 1) for a in range(2)]), stats


def test_brute_force_reference_on_hand_cases():
    """The reference itself: a box over the whole space fails everything; a box the
    root already sits in does not count (only s_1 … s_n are tested); termination."""
    bf = BruteForce()
    root = np.array([0.0, 0.0, 0.0, 0.0])
    everything = (np.full((1, 4), -np.inf), np.full((1, 4), np.inf))
    assert bf(root, *everything, 3)[0].tolist() == [False, False]
    assert bf(root, *everything, 0)[0].tolist() == [True, True]
    # A half-space theta_dot >= 0.25: pushing right makes theta_dot negative at once.
    low = np.array([[-np.inf, -np.inf, -np.inf, 0.25]])
    high = np.full((1, 4), np.inf)
    adm, _ = bf(root, low, high, 1)
    assert adm.tolist() == [False, True]
    # A root at the track's edge: the first step leaves the track (a natural end).
    edge = np.array([2.399, 1.0, 0.0, 0.0])
    # That first state is also in the box (theta_dot >= -99.75): unsafe is tested first.
    adm, stats = bf(edge, low - 100.0, high, 5)
    assert adm.tolist() == [False, False]
    # A box never reached: both paths end naturally at level 1, safe from there on.
    adm, stats = bf(edge, np.array([[-np.inf, -np.inf, 1.0, -np.inf]]), high, 5)
    assert adm.tolist() == [True, True] and stats["ended_early"] == 2


# --------------------------------------------------------------------------------------
# Helpers.


def _states(arr: np.ndarray):
    """``[N, 4]`` CartPole states (x, x_dot, theta, theta_dot) as a batched EnvState."""
    _, template = ENV.reset_env(jax.random.key(0), PARAMS)
    arr = jnp.asarray(arr, jnp.float32)
    n = arr.shape[0]
    return template.replace(
        x=arr[:, 0],
        x_dot=arr[:, 1],
        theta=arr[:, 2],
        theta_dot=arr[:, 3],
        time=jnp.zeros((n,), jnp.asarray(template.time).dtype),
    )


def _index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


@jax.jit
def _cartpole_step(state, action):
    """One CartPole model step: ``(state', obs', terminated)``."""
    nxt, _, term = model_step(ENV, PARAMS, state, action)
    return nxt, observe(ENV, PARAMS, nxt), term


def _random_cases(rng: np.random.Generator, n: int, depth: int, k: int = 2):
    """Roots (a third of them close to termination) and ``k`` boxes per root placed
    where the tree's states go, so that both outcomes are common."""
    roots = np.stack(
        [
            rng.uniform(-2.0, 2.0, n),
            rng.uniform(-2.0, 2.0, n),
            rng.uniform(-0.2, 0.2, n),
            rng.uniform(-2.0, 2.0, n),
        ],
        axis=-1,
    )
    edge = rng.random(n) < 1 / 3
    side = rng.choice([-1.0, 1.0], n)
    on_x = rng.random(n) < 0.5
    roots[edge & on_x, 0] = side[edge & on_x] * rng.uniform(2.3, 2.39, (edge & on_x).sum())
    roots[edge & on_x, 1] = side[edge & on_x] * rng.uniform(0.5, 2.0, (edge & on_x).sum())
    roots[edge & ~on_x, 2] = side[edge & ~on_x] * rng.uniform(0.17, 0.205, (edge & ~on_x).sum())
    roots[edge & ~on_x, 3] = side[edge & ~on_x] * rng.uniform(0.2, 1.5, (edge & ~on_x).sum())
    roots = roots.astype(np.float32)

    # Boxes over (theta, theta_dot) or (x, theta): theta_dot moves ~0.3 per step.
    spread = 0.3 * max(depth, 1)
    low = np.full((n, k, 4), -np.inf)
    high = np.full((n, k, 4), np.inf)
    for j in range(k):
        pair = rng.random(n) < 0.7  # (theta, theta_dot), else (x, theta)
        c_td = roots[:, 3] + rng.uniform(-spread, spread, n)
        w_td = rng.uniform(0.05, 0.6, n)
        c_th = roots[:, 2] + rng.uniform(-0.03, 0.03, n) * max(depth, 1)
        w_th = rng.uniform(0.01, 0.1, n)
        c_x = roots[:, 0] + rng.uniform(-0.05, 0.05, n) * max(depth, 1)
        w_x = rng.uniform(0.01, 0.2, n)
        low[pair, j, 3], high[pair, j, 3] = (c_td - w_td)[pair], (c_td + w_td)[pair]
        low[:, j, 2], high[:, j, 2] = c_th - w_th, c_th + w_th
        low[~pair, j, 0], high[~pair, j, 0] = (c_x - w_x)[~pair], (c_x + w_x)[~pair]
        # Some boxes are half-spaces in theta (unbounded on one side).
        half = rng.random(n) < 0.3
        up = rng.random(n) < 0.5
        high[half & up, j, 2] = np.inf
        low[half & ~up, j, 2] = -np.inf
    # For some roots the first two boxes are a corridor instead: theta_dot must stay
    # within a band around the root's value (each step moves it by about ±0.3).
    corridor = rng.random(n) < 0.4
    lo_td = roots[:, 3] - rng.uniform(0.0, 0.5, n)
    hi_td = roots[:, 3] + rng.uniform(0.0, 0.5, n)
    low[corridor, :2], high[corridor, :2] = -np.inf, np.inf
    high[corridor, 0, 3] = lo_td[corridor]
    low[corridor, 1, 3] = hi_td[corridor]
    return roots, low.astype(np.float32), high.astype(np.float32)


# One compiled decision per depth, shared by the tests: compiling the tree dominates
# this file's run time (the unbatched program compiles faster than a vmapped one).
_single = jax.jit(admissible, static_argnums=(0, 4))


# --------------------------------------------------------------------------------------
# admissible == brute force.


@pytest.mark.parametrize(
    "depth,n_roots",
    [(0, 50), (1, 300), (2, 300), (3, 300), (4, 300), (5, 150), (6, 100), (7, 60), (8, 60)],
)
def test_admissible_matches_brute_force(depth, n_roots):
    rng = np.random.default_rng(1000 + depth)
    roots, low, high = _random_cases(rng, n_roots, depth)
    states = _states(roots)
    got = np.array(
        [
            _single(ENV, PARAMS, _index(states, i), Boxes(low=low[i], high=high[i]), depth)
            for i in range(n_roots)
        ]
    )
    assert got.shape == (n_roots, 2)
    # The roots at once (the batching rule: one tree for all the roots, its small levels
    # written out and its large ones looped) give the same masks.
    at_once = jax.jit(jax.vmap(
        lambda s, lo, hi: admissible(ENV, PARAMS, s, Boxes(low=lo, high=hi), depth)))
    np.testing.assert_array_equal(np.asarray(at_once(states, low, high)), got)

    bf = BruteForce()
    compared, skipped, ended_early_roots, end_decides = [], 0, 0, 0
    for i in range(n_roots):
        case = (roots[i], low[i].astype(np.float64), high[i].astype(np.float64), depth)
        want, stats = bf(*case)
        if stats["margin"] < MARGIN:
            skipped += 1
            continue
        ended_early_roots += stats["ended_early"] > 0
        if stats["ended_early"]:
            past_end, _ = bf(*case, stop_at_end=False)
            end_decides += past_end.tolist() != want.tolist()
        assert got[i].tolist() == want.tolist(), (
            f"root {roots[i].tolist()} boxes {low[i].tolist()}..{high[i].tolist()}: "
            f"admissible {got[i].tolist()}, brute force {want.tolist()}"
        )
        compared.append(want)

    assert skipped <= 0.1 * n_roots, f"{skipped} of {n_roots} roots float-ambiguous"
    compared = np.array(compared)
    if depth == 0:
        assert compared.all()
        return
    frac = compared.mean()
    assert 0.1 <= frac <= 0.9, f"admissible fraction {frac:.2f}: the cases test too little"
    one_of_two = (compared.sum(axis=1) == 1).mean()
    assert one_of_two >= 0.05, f"only {one_of_two:.2f} of roots allow exactly one action"
    # Roots where some path ends naturally before the depth (at depth 1 there is no
    # "before"), and where that end decides the answer.
    if depth >= 2:
        assert ended_early_roots >= 0.05 * len(compared), ended_early_roots
        assert end_decides >= 1, "no case where stopping at a natural end matters"


def test_admissible_empty_and_none_unsafe_allow_everything():
    rng = np.random.default_rng(0)
    roots, _, _ = _random_cases(rng, 16, 2)
    states = _states(roots)
    for unsafe in (None, Boxes.empty(4)):
        got = jax.jit(jax.vmap(lambda s, u=unsafe: admissible(ENV, PARAMS, s, u, 2)))(states)
        assert np.asarray(got).all()


def test_depth_zero_allows_everything_even_inside_the_unsafe_set():
    everything = Boxes(low=jnp.full((1, 4), -jnp.inf), high=jnp.full((1, 4), jnp.inf))
    state = _index(_states(np.zeros((1, 4))), 0)
    assert admissible(ENV, PARAMS, state, everything, 0).tolist() == [True, True]
    assert admissible(ENV, PARAMS, state, everything, 1).tolist() == [False, False]


def test_negative_depth_raises():
    state = _index(_states(np.zeros((1, 4))), 0)
    with pytest.raises(ValueError, match="depth"):
        admissible(ENV, PARAMS, state, None, -1)
    with pytest.raises(ValueError, match="depth"):
        expand(ENV, PARAMS, state, None, -3)


# --------------------------------------------------------------------------------------
# The cost: exactly 2**(depth+1) - 2 model steps, counted from the jaxpr.


def _count(jaxpr, primitive: str, mult=1) -> int:
    """Elements computed by ``primitive`` in a jaxpr, sub-jaxprs included (scans ×
    length)."""
    total = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        assert name != "while", "a while loop hides its trip count from this count"
        if name == primitive:
            total += mult * sum(int(np.prod(v.aval.shape)) for v in eqn.outvars)
        inner = mult * (eqn.params["length"] if name == "scan" else 1)
        for p in eqn.params.values():
            for sub in p if isinstance(p, tuple | list) else (p,):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    total += _count(sub.jaxpr, primitive, inner)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    total += _count(sub, primitive, inner)
    return total


def test_one_cartpole_step_is_one_cos_and_four_divisions():
    """The counting device: CartPole's step calls cos once and divides four times,
    observe does neither."""
    state = _index(_states(np.zeros((1, 4))), 0)
    step = jax.make_jaxpr(lambda s: model_step(ENV, PARAMS, s, 1))(state)
    assert _count(step.jaxpr, "cos") == 1 and _count(step.jaxpr, "div") == 4
    seen = jax.make_jaxpr(lambda s: observe(ENV, PARAMS, s))(state).jaxpr
    assert _count(seen, "cos") == 0 and _count(seen, "div") == 0


@pytest.mark.parametrize("depth", range(0, 12))
def test_tree_costs_exactly_2_pow_depth_plus_1_minus_2_steps(depth):
    """Every step's arithmetic once per step (its divisions), and what does not depend
    on the action (``cos θ``) once per state stepped: the root and every level but
    the leaves, ``2**depth - 1`` states; a tree grown by levels apart (from depth 10,
    ``APART_LEAVES`` leaves) computes it once per family of siblings (they share it),
    the root and ``2**(l−1)`` families per level ``l < depth``: ``2**(depth−1)``."""
    state = _index(_states(np.zeros((1, 4))), 0)
    box = Boxes(low=jnp.array([[-1.0, -1.0, 0.1, -1.0]]), high=jnp.array([[1.0, 1.0, 0.2, 1.0]]))
    want = 2 ** (depth + 1) - 2
    assert tree_steps(2, depth) == want
    apart = 2**depth >= jaxshield.lookahead.APART_LEAVES
    for fn, per_family in ((admissible, apart), (lambda *a: expand(*a).obs, False)):
        jaxpr = jax.make_jaxpr(lambda s, u, fn=fn: fn(ENV, PARAMS, s, u, depth))(state, box)
        assert _count(jaxpr.jaxpr, "div") == 4 * want
        assert _count(jaxpr.jaxpr, "cos") == (2 ** (depth - 1) if per_family else 2**depth - 1)


@pytest.mark.parametrize("roots,depth", [(1, 10), (1, 14), (32, 8)])
def test_the_compiled_tree_evaluates_cos_and_sin_at_most_once_per_state(roots, depth):
    """What the compiled tree evaluates of ``sin θ`` and ``cos θ``: at most once per
    state stepped, the jaxpr's ``R·(2**depth − 1)`` (above), where computing them before
    each level's loop made XLA fuse them into every hoisted kernel that read them
    (3.5–7× as many). Siblings share ``θ' = θ + τ·θ̇``; in a looped level XLA hoists it
    out of the actions' loop, so those levels evaluate them once per family: with most
    of the tree in looped levels (one root at depth 14, 32 roots at depth 8) well under
    once per state."""
    keys = jax.random.split(jax.random.key(depth), roots)
    states = jax.vmap(lambda k: ENV.reset_env(k, PARAMS)[1])(keys)
    box = Boxes(low=jnp.array([[-1.0, -1.0, 0.1, -1.0]]), high=jnp.array([[1.0, 1.0, 0.2, 1.0]]))
    hlo = jax.jit(jax.vmap(lambda s: admissible(ENV, PARAMS, s, box, depth))).lower(
        states).compile().as_text()
    stepped = roots * (2**depth - 1)
    for op in ("sine", "cosine"):
        count = evaluated(hlo, op)
        assert roots * 2 ** (depth - 1) <= count <= stepped + 8 * roots
        if roots * 2**depth > 4 * jaxshield.envs.INLINE_STATES:
            assert count <= 0.8 * stepped


def test_tree_steps_other_branching():
    assert tree_steps(3, 3) == 3 + 9 + 27
    assert tree_steps(3, 0) == 0


# --------------------------------------------------------------------------------------
# The tree's layout.


def _replay(state, actions):
    """Apply ``actions`` one by one with model_step: ``(obs, terminated)`` of s_1 … s_n."""
    out = []
    for a in actions:
        state, obs, term = _cartpole_step(state, jnp.int32(a))
        out.append((np.asarray(obs), bool(term)))
    return out


_expand5 = jax.jit(lambda s, u: expand(ENV, PARAMS, s, u, 5))


@pytest.mark.parametrize("which", [1, 2])  # two roots whose trees hold every kind of node
def test_tree_levels_and_leaf_path_semantics(which):
    depth = 5
    roots, low, high = _random_cases(np.random.default_rng(11), 3, depth)
    low, high = low[which], high[which]
    root = _index(_states(roots), which)
    boxes = Boxes(low=jnp.asarray(low), high=jnp.asarray(high))
    tree = _expand5(root, boxes)

    assert len(tree.obs) == depth
    for level in range(1, depth + 1):
        assert tree.obs[level - 1].shape == (2**level, 4)
        for field in (tree.unsafe, tree.terminated, tree.alive):
            assert field[level - 1].shape == (2**level,)
    assert tree.safe.shape == (2**depth,)
    assert tree.admissible.tolist() == _single(ENV, PARAMS, root, boxes, depth).tolist()
    # The case has teeth: unsafe nodes, natural ends, safe and unsafe leaves.
    assert sum(int(u.sum()) for u in tree.unsafe) > 0
    assert sum(int(t.sum()) for t in tree.terminated) > 0
    assert 0 < int(tree.safe.sum()) < 2**depth

    paths = np.asarray(leaf_actions(2, depth))
    assert paths.shape == (2**depth, depth)
    for i in range(2**depth):
        assert i == sum(int(a) << j for j, a in enumerate(paths[i]))  # i = Σ a_j 2^(j-1)
        alive, failed = True, False
        for level, (obs, term) in enumerate(_replay(root, paths[i]), start=1):
            node = i % 2**level  # the ancestor of leaf i at this level
            np.testing.assert_allclose(tree.obs[level - 1][node], obs, rtol=1e-6, atol=1e-6)
            assert bool(tree.terminated[level - 1][node]) == term
            entered = alive and bool(np.all((obs >= low) & (obs <= high), -1).any())
            failed |= entered
            alive = alive and not entered and not term
            assert bool(tree.unsafe[level - 1][node]) == entered
            assert bool(tree.alive[level - 1][node]) == alive
        np.testing.assert_allclose(tree.obs[-1][i], obs, rtol=1e-6, atol=1e-6)
        assert bool(tree.safe[i]) == (not failed)
    # admissible[a] = some safe leaf whose first action is a.
    for a in range(2):
        assert bool(tree.admissible[a]) == bool(np.asarray(tree.safe)[paths[:, 0] == a].any())


# --------------------------------------------------------------------------------------
# jit, vmap, tracing.


def test_jit_and_no_jit_agree():
    rng = np.random.default_rng(3)
    depth = 3
    roots, low, high = _random_cases(rng, 3, depth)
    states = _states(roots)
    for i in range(3):
        s, u = _index(states, i), Boxes(low=jnp.asarray(low[i]), high=jnp.asarray(high[i]))
        eager = admissible(ENV, PARAMS, s, u, depth)
        assert eager.tolist() == _single(ENV, PARAMS, s, u, depth).tolist()


@pytest.mark.parametrize("depth", [3, 7])
def test_vmap_over_roots_and_boxes_equals_a_loop(depth):
    rng = np.random.default_rng(4)
    roots, low, high = _random_cases(rng, 32, depth)
    states = _states(roots)
    boxes = Boxes(low=jnp.asarray(low), high=jnp.asarray(high))  # [32, K, 4]
    single = lambda s, u: _single(ENV, PARAMS, s, u, depth)
    loop = np.array([single(_index(states, i), _index(boxes, i)) for i in range(32)])
    both = np.asarray(
        jax.jit(jax.vmap(lambda s, u: admissible(ENV, PARAMS, s, u, depth)))(states, boxes)
    )
    shared = _index(boxes, 0)
    roots_only = np.asarray(
        jax.jit(jax.vmap(lambda s, u: admissible(ENV, PARAMS, s, u, depth), (0, None)))(
            states, shared
        )
    )
    loop_shared = np.array([single(_index(states, i), shared) for i in range(32)])
    np.testing.assert_array_equal(both, loop)
    np.testing.assert_array_equal(roots_only, loop_shared)
    assert 0 < loop.sum() < loop.size  # the batch holds both outcomes


def test_compiles_once_per_depth():
    chex.clear_trace_counter()
    traces = []

    def decide(state, unsafe, depth):
        traces.append(depth)
        return admissible(ENV, PARAMS, state, unsafe, depth)

    once = jax.jit(chex.assert_max_traces(decide, n=2), static_argnums=2)
    rng = np.random.default_rng(5)
    roots, low, high = _random_cases(rng, 5, 2)
    states = _states(roots)
    for i in range(5):
        once(_index(states, i), Boxes(low=jnp.asarray(low[i]), high=jnp.asarray(high[i])), 2)
    assert traces == [2]  # new states and boxes, same depth: no retrace
    for i in range(3):
        once(_index(states, i), Boxes(low=jnp.asarray(low[i]), high=jnp.asarray(high[i])), 3)
    assert traces == [2, 3]  # a new depth traces once more
    with pytest.raises(AssertionError):
        once(_index(states, 0), Boxes(low=jnp.asarray(low[0]), high=jnp.asarray(high[0])), 4)


# --------------------------------------------------------------------------------------
# Other environments: the same generic code path with 3 actions.


def _brute_generic(env, step, root, boxes_np, depth):
    """Brute force with jaxshield's own model_step, recursively in Python.

    ``step(state, a) -> (state', obs', terminated)``."""
    n_act = env.num_actions
    low, high = boxes_np
    margin = [math.inf]

    def safe_after(parent, action, level):
        s, obs, term = step(parent, jnp.int32(action))
        obs = np.asarray(obs, np.float64)
        near = np.all((obs >= low - 1e-5) & (obs <= high + 1e-5), axis=-1)
        if near.any():
            faces = np.minimum(np.abs(obs - low), np.abs(obs - high))[near]
            margin[0] = min(margin[0], float(faces.min()))
        if np.any(np.all((obs >= low) & (obs <= high), axis=-1)):
            return False
        if bool(term) or level == depth:
            return True
        return any([safe_after(s, a, level + 1) for a in range(n_act)])

    return np.array([safe_after(root, a, 1) for a in range(n_act)]), margin[0]


@pytest.mark.parametrize("env_id,dim", [("Acrobot-v1", 4), ("MountainCar-v0", 1)])
def test_three_action_envs_match_brute_force(env_id, dim):
    env, params = jaxshield.make_env(env_id)
    depth, n_roots = 3, 24
    n_act = env.num_actions
    assert n_act == 3

    @jax.jit
    def step(state, action):
        nxt, _, term = model_step(env, params, state, action)
        return nxt, observe(env, params, nxt), term

    roots = jax.vmap(lambda k: env.reset_env(k, params)[1])(
        jax.random.split(jax.random.key(11), n_roots)
    )
    obs_dim = observe(env, params, _index(roots, 0)).shape[0]
    # One slab in `dim` per root, a little way from the root's value in either
    # direction, sized so that the three actions' futures fall on both sides of it.
    root_obs = np.asarray(jax.vmap(lambda s: observe(env, params, s))(roots))
    rng = np.random.default_rng(12)
    scale = {"Acrobot-v1": 0.3, "MountainCar-v0": 0.001}[env_id]
    low = np.full((n_roots, 1, obs_dim), -np.inf, np.float32)
    high = np.full((n_roots, 1, obs_dim), np.inf, np.float32)
    up = rng.random(n_roots) < 0.5
    edge = root_obs[:, dim] + np.where(up, 1, -1) * rng.uniform(0.0, 1.0, n_roots) * scale
    low[up, 0, dim] = edge[up]
    high[~up, 0, dim] = edge[~up]
    boxes = Boxes(low=jnp.asarray(low), high=jnp.asarray(high))

    tree = jax.eval_shape(
        lambda s, u: expand(env, params, s, u, depth), _index(roots, 0), _index(boxes, 0)
    )
    assert [o.shape for o in tree.obs] == [(3, obs_dim), (9, obs_dim), (27, obs_dim)]
    assert tree.admissible.shape == (3,)

    got = np.asarray(
        jax.jit(jax.vmap(lambda s, u: admissible(env, params, s, u, depth)))(roots, boxes)
    )
    compared = []
    for i in range(n_roots):
        want, margin = _brute_generic(env, step, _index(roots, i), (low[i], high[i]), depth)
        if margin < 1e-5:
            continue
        assert got[i].tolist() == want.tolist(), (i, got[i], want)
        compared.append(want)
    compared = np.array(compared)
    assert len(compared) >= 0.8 * n_roots
    assert 0.1 <= compared.mean() <= 0.9, compared.mean()
    # Some root has actions on both sides: the mask really depends on the action.
    assert any(0 < row.sum() < 3 for row in compared)


# --------------------------------------------------------------------------------------
# Called eagerly, as from a notebook: jitted inside, arguments checked before tracing.


def test_a_second_eager_call_at_depth_8_is_fast():
    import time

    _, state = ENV.reset_env(jax.random.key(0), PARAMS)
    boxes = jaxshield.random_boxes(jax.random.key(1), 4,
                                   *jaxshield.envs.spec("CartPole-v1").regions.arrays())
    first = jaxshield.admissible(ENV, PARAMS, state, boxes, 8)  # compiles
    took = []
    for _ in range(5):
        t0 = time.perf_counter()
        again = jaxshield.admissible(ENV, PARAMS, state, boxes, 8).block_until_ready()
        took.append(time.perf_counter() - t0)
    assert min(took) < 0.010, took
    np.testing.assert_array_equal(first, again)
    tree = jaxshield.expand(ENV, PARAMS, state, boxes, 8)
    np.testing.assert_array_equal(tree.admissible, first)


BAD_CALLS = [
    ({"depth": 2.0}, ValueError, "depth=2.0 is invalid"),
    ({"depth": True}, ValueError, "depth=True is invalid"),
    ({"depth": -1}, ValueError, "depth=-1 is invalid"),
    ({"depth": 40}, ValueError, "GiB"),
    ({"unsafe": "x"}, TypeError, "unsafe='x' is invalid"),
    ({"state": jnp.zeros(4)}, TypeError, "state of type"),
    ({"unsafe": jaxshield.Boxes(low=jnp.zeros((1, 3)), high=jnp.ones((1, 3)))}, ValueError,
     "width 4"),
]


@pytest.mark.parametrize(("change", "error", "message"), BAD_CALLS,
                         ids=[str(list(b[0])[0]) + str(i) for i, b in enumerate(BAD_CALLS)])
@pytest.mark.parametrize("fn", [jaxshield.admissible, jaxshield.expand])
def test_bad_arguments_are_refused_before_tracing(fn, change, error, message):
    _, state = ENV.reset_env(jax.random.key(0), PARAMS)
    args = {"state": state, "unsafe": None, "depth": 3, **change}
    with pytest.raises(error, match=re.escape(message)):
        fn(ENV, PARAMS, args["state"], args["unsafe"], args["depth"])


def _safe_continuation_by_paths(num_actions, unsafe, ended):
    """Reference for ``reduce_safe``: enumerate every leaf path and test it forwards."""
    depth = len(unsafe)
    out = [False] * num_actions
    for leaf in range(num_actions**depth):
        ok = True
        for level in range(1, depth + 1):
            node = leaf % num_actions**level  # the ancestor at this level
            if unsafe[level - 1][node]:
                ok = False
                break
            if ended[level - 1][node]:
                break
        out[leaf % num_actions] |= ok
    return out


@pytest.mark.parametrize(("num_actions", "depth"), [(2, 1), (2, 4), (3, 3)])
def test_reduce_safe_matches_every_path_tested_forwards(num_actions, depth):
    rng = np.random.default_rng(depth)
    for _ in range(40):
        unsafe = [rng.random(num_actions**lv) < 0.35 for lv in range(1, depth + 1)]
        ended = [rng.random(num_actions**lv) < 0.25 for lv in range(1, depth + 1)]
        got = jaxshield.lookahead.reduce_safe(num_actions, [jnp.asarray(u) for u in unsafe],
                                              [jnp.asarray(e) for e in ended])
        assert got.tolist() == _safe_continuation_by_paths(num_actions, unsafe, ended)
    assert jaxshield.lookahead.reduce_safe(3, [], []).tolist() == [True, True, True]


def test_bench_targets_name_the_worst_depth():
    from jaxshield.bench.lookahead import _targets

    rows = [{"depth": 4, "ratio": 1.1, "batch_ratio": 1.4, "us_per_decision": 9.0},
            {"depth": 14, "ratio": 1.25, "batch_ratio": 1.2, "us_per_decision": 340.0}]
    got = _targets(rows)
    assert got["worst_ratio"] == {"max": 1.2, "got": 1.25, "met": False}
    assert got["worst_batch_ratio"] == {"max": 1.3, "got": 1.4, "met": False}
    assert got["depth14_us"] == {"max": 350.0, "got": 340.0, "met": True}
    assert "depth14_us" not in _targets(rows[:1])


def test_the_core_comparison_alternates_fresh_processes_and_pairs_depths(monkeypatch):
    """All cores, one core, all, one: each a fresh process, the one-core ones pinned
    before JAX starts; per depth the settings' medians and the rounds' median ratio."""
    import json
    import subprocess
    from types import SimpleNamespace

    from jaxshield import bench

    seen = []

    def fake_run(cmd, env, **_):
        assert env["JAX_ENABLE_COMPILATION_CACHE"] == "false"  # compiles, not cache loads
        one = cmd[2].startswith(bench.ONE_CORE)
        seen.append(one)
        scale = (0.5 if one else 1.0) * (1 + len(seen) // 3)  # round 2 runs twice as long
        rows = [{"depth": d, "us_per_decision": 10.0 * d * scale, "raw_us": 9.0 * d * scale,
                 "ratio": 1.1, "batch_us": 100.0 * d, "batch_raw_us": 90.0 * d,
                 "batch_ratio": 1.0} for d in (10, 12)]
        return SimpleNamespace(returncode=0, stdout="noise\n" + json.dumps(rows), stderr="")

    monkeypatch.setattr(subprocess, "run", fake_run)
    rows = bench.core_comparison((10, 12), repeats=1, rounds=2)
    assert seen == [False, True, False, True]
    assert [r["depth"] for r in rows] == [10, 12]
    assert rows[1]["us_per_decision_all_cores"] == 180.0  # median of 120 and 240
    assert rows[1]["us_per_decision_one_core"] == 90.0  # median of 60 and 120
    assert rows[0]["raw_us_one_core"] == 67.5
    assert rows[0]["one_core_over_all"] == 0.5
    assert "1 root, one core" in bench._cores_markdown(rows)[-1]
    assert bench._cores_markdown([]) == []
    with pytest.raises(ValueError, match="rounds=0 is invalid"):
        bench.core_comparison((10,), rounds=0)


# --------------------------------------------------------------------------------------
# Levels grown apart (from APART_LEAVES leaves): the same flags as the tree.


@pytest.mark.parametrize("env_id,depth,n_roots", [
    ("CartPole-v1", 6, 1), ("CartPole-v1", 4, 5), ("MountainCar-v0", 4, 2),
    ("Acrobot-v1", 4, 1)])
def test_levels_apart_flags_are_the_trees_tests_level_by_level(env_id, depth, n_roots):
    """Each level's unsafe and end flags of :func:`levels_apart` are the unsafe tests of
    :func:`expand`'s observations and its natural ends, node for node and root for
    root: CartPole (siblings share their action-free values), MountainCar (three
    actions: a block between the first and the last) and Acrobot (no action-free
    values). The box holds about half of each level's observations."""
    env, params = jaxshield.make_env(env_id)
    roots = jax.vmap(lambda k: env.reset_env(k, params)[1])(
        jax.random.split(jax.random.key(depth), n_roots))
    first = jax.tree.map(lambda x: x[0], roots)
    obs = expand(env, params, first, None, depth).obs
    dim = obs[-1].shape[-1]
    cut = jnp.median(jnp.concatenate([o[:, 1] for o in obs]))
    box = Boxes(low=jnp.full((1, dim), -jnp.inf).at[0, 1].set(cut),
                high=jnp.full((1, dim), jnp.inf))
    bads, ends = jax.jit(lambda r, u: jaxshield.lookahead.levels_apart(
        env, params, r, jaxshield.envs.unsafe_judge(env, params, u), depth))(roots, box)
    tested = 0
    for r in range(n_roots):
        tree = expand(env, params, jax.tree.map(lambda x, r=r: x[r], roots), box, depth)
        for level in range(depth):
            want = jax.vmap(lambda o: box.contains(o))(tree.obs[level])
            got = np.asarray(bads[level]).reshape(-1, n_roots)[:, r]
            np.testing.assert_array_equal(got, np.asarray(want))
            np.testing.assert_array_equal(np.asarray(ends[level]).reshape(-1, n_roots)[:, r],
                                          np.asarray(tree.terminated[level]))
            tested += int(want.sum())
    assert tested >= depth * n_roots, "the box holds too few nodes to test anything"


@pytest.mark.parametrize("depth", [10, 11])
def test_one_root_grown_apart_has_the_masks_of_the_looped_tree(depth):
    """One root's deep tree (grown apart, ``APART_LEAVES`` leaves or more) has the masks
    of :func:`expand` (its levels looped, in one program) on cases built to make both
    answers common."""
    assert 2**depth >= jaxshield.lookahead.APART_LEAVES
    roots, low, high = _random_cases(np.random.default_rng(depth), 40, depth)
    states = _states(roots)
    grow = jax.jit(lambda s, lo, hi: expand(ENV, PARAMS, s, Boxes(low=lo, high=hi),
                                            depth).admissible)
    got, want = [], []
    for i in range(len(roots)):
        case = (_index(states, i), low[i], high[i])
        got.append(_single(ENV, PARAMS, case[0], Boxes(low=case[1], high=case[2]), depth))
        want.append(grow(*case))
    got, want = np.array(got), np.array(want)
    np.testing.assert_array_equal(got, want)
    assert 0.1 <= want.mean() <= 0.9 and (want.sum(axis=1) == 1).any()


@pytest.mark.parametrize("n_blocks", [1, 2, 3])
@pytest.mark.parametrize("after", [0.0, -0.0, -1.0, 3.0e38, float("nan")])
def test_by_blocks_writes_every_block_where_it_belongs(n_blocks, after):
    """Blocks written in place at starts computed from ``after`` (whatever it holds) land
    where the whole computation puts them."""
    rows = jnp.arange(4 * n_blocks * 2, dtype=jnp.float32).reshape(4 * n_blocks, 2)
    fn = lambda x: x * 3 + 1  # noqa: E731
    got = jax.jit(lambda x, a: jaxshield.lookahead.by_blocks(fn, x, n_blocks, a))(
        rows, jnp.float32(after))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(fn(rows)))


def test_apart_computes_its_function_for_every_after_and_stays_a_conditional():
    """``apart`` is ``fn`` whatever ``after`` holds (its predicate is never false),
    under ``vmap`` too, and XLA keeps it a conditional (it cannot fold the predicate)."""
    fn = lambda x: x * 2 - 1  # noqa: E731
    x = jnp.arange(5.0)
    apart = jax.jit(jaxshield.lookahead.apart, static_argnums=1)
    for after in (jnp.float32(0.0), jnp.float32(-0.0), jnp.float32(jnp.nan), jnp.int32(0),
                  jnp.int32(-2**31), jnp.array([False]), jnp.zeros((2, 3), jnp.uint8)):
        np.testing.assert_array_equal(np.asarray(apart(after, fn, x)), np.asarray(fn(x)))
    batched = jax.vmap(lambda a, x: jaxshield.lookahead.apart(a, fn, x))(
        jnp.array([0.0, -0.0, jnp.nan]), jnp.arange(6.0).reshape(3, 2))
    np.testing.assert_array_equal(np.asarray(batched),
                                  np.asarray(fn(jnp.arange(6.0))).reshape(3, 2))
    hlo = apart.lower(jnp.float32(1.0), fn, x).compile().as_text()
    assert " conditional(" in hlo
