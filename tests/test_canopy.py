"""The carried look-ahead (:mod:`jaxshield.canopy`): exact against the full tree.

The full tree (:func:`jaxshield.admissible`, itself checked against a brute-force
enumerator with gymnasium's CartPole in ``test_lookahead``) is the reference: a canopy
followed and grown decision after decision must give its masks, bit for bit, and a
training run that carries its tree must equal one that grows it whole every decision.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxshield import Config, admissible, envs, expand, make_env, random_boxes
from jaxshield import canopy as canopy_module
from jaxshield.canopy import (
    FOLLOW,
    KEEP,
    REPLANT,
    Canopy,
    canopy_admissible,
    canopy_bytes,
    follow,
    grow,
    plant,
    plant_by_paths,
    renew,
    rows_at_once,
)
from jaxshield.envs import inline_level, observe, spec, step_from
from jaxshield.lookahead import check_fits, memory_limit, tree_bytes
from jaxshield.results import seed_keys
from jaxshield.runner import make_loop
from jaxshield.train import decision, make_parts

ENV, PARAMS = make_env("CartPole-v1")
SPEC = spec("CartPole-v1")


def _roots_and_regions(n: int, seed: int = 0, regions: int = 2):
    keys = jax.random.split(jax.random.key(seed), n)
    roots = jax.vmap(lambda k: SPEC.sample_states(ENV, PARAMS, k, 1))(keys)
    roots = jax.tree.map(lambda x: x[:, 0], roots)
    boxes = jax.vmap(lambda k: random_boxes(k, regions, *SPEC.regions.arrays()))(keys)
    return roots, boxes


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


# ---------------------------------------------------------------------------- rules


def test_the_safe_rule_on_hand_made_bits():
    """Bit ``l-1`` = level ``l``: unsafe at or before the first end fails the path."""
    u = jnp.array([0b0000, 0b0100, 0b0010, 0b0001, 0b1000, 1 << 31, 0b0110], jnp.uint32)
    t = jnp.array([0b0000, 0b0010, 0b0010, 0b0000, 0b0000, 0b0000, 0b0100], jnp.uint32)
    #              safe    ends first  same level  unsafe  unsafe  deepest  unsafe first
    want_safe = np.array([True, True, False, False, False, False, False])
    # Two actions, pair each path with a path that fails, so admissible[a] is its safety.
    fails = jnp.uint32(1)
    for i, safe in enumerate(want_safe):
        canopy = Canopy(state=None, unsafe=jnp.stack([u[i], fails]),
                        ended=jnp.stack([t[i], jnp.uint32(0)]))
        assert canopy_admissible(canopy, 2).tolist() == [bool(safe), False], i


def test_a_planted_canopy_is_the_full_tree():
    """Its masks are ``admissible``'s, its leaves the tree's deepest level, its bits the
    tree's per-level flags, for many roots and random regions.

    The two are different programs, and XLA promises no rounding across programs (even
    with no multiply and add fused, :mod:`jaxshield.rounding`, some leaves differ in
    their last bit), so the leaves are compared to float32 rounding;
    the masks and flags exactly (a flag could only flip for a state within a rounding
    of a box's edge).
    """
    roots, boxes = _roots_and_regions(64)
    for depth in (1, 2, 5, 7):
        canopy = jax.jit(jax.vmap(lambda s, u, d=depth: plant(ENV, PARAMS, s, u, d)))(roots, boxes)
        full = jax.jit(jax.vmap(lambda s, u, d=depth: admissible(ENV, PARAMS, s, u, d)))(
            roots, boxes)
        np.testing.assert_array_equal(jax.vmap(lambda c: canopy_admissible(c, 2))(canopy), full)
        tree = jax.jit(jax.vmap(lambda s, u, d=depth: expand(ENV, PARAMS, s, u, d)))(roots, boxes)
        leaf_obs = jax.vmap(jax.vmap(lambda s: observe(ENV, PARAMS, s)))(canopy.state)
        np.testing.assert_allclose(leaf_obs, tree.obs[-1], rtol=1e-5, atol=1e-6)
        ended = np.asarray(canopy.ended)
        for level in range(1, depth + 1):  # a node ends iff its leaves' bit says so
            term = np.asarray(tree.terminated[level - 1])  # [S, A**level]
            per_leaf = np.tile(term, (1, 2 ** (depth - level)))
            np.testing.assert_array_equal((ended >> (level - 1)) & 1, per_leaf)
    assert 0.05 < 1 - full.mean() < 0.95  # the regions forbid some actions, not all


@pytest.mark.parametrize("depth", [0, 1, 4, 7])
def test_planting_by_paths_is_planting_by_levels(depth):
    """One compiled level run ``depth`` times (every leaf along its own path) gives the
    canopy of the level-by-level plant, states and bits, bit for bit, in one program;
    the regions make some bits set and some not."""
    roots, boxes = _roots_and_regions(64, seed=8)

    @jax.jit
    @jax.vmap
    def both(s, u):
        return plant_by_paths(ENV, PARAMS, s, u, depth), plant(ENV, PARAMS, s, u, depth)

    by_paths, by_levels = both(roots, boxes)
    assert by_paths.unsafe.shape == (64, 2**depth)
    assert _leaves_equal(by_paths, by_levels)
    if depth >= 4:
        bits = np.asarray(by_levels.unsafe | by_levels.ended)
        assert 0 < np.count_nonzero(bits) < bits.size


@pytest.mark.parametrize("depth", [1, 3, 6])
def test_follow_then_grow_is_the_childs_tree(depth):
    """Following action ``a`` and growing one level equals planting at the real child,
    states and bits, bit for bit."""
    roots, boxes = _roots_and_regions(128, seed=3)
    actions = jax.random.bernoulli(jax.random.key(4), 0.5, (128,)).astype(jnp.int32)

    @jax.jit
    @jax.vmap
    def both(s, u, a):
        canopy = plant(ENV, PARAMS, s, u, depth)
        grown = grow(ENV, PARAMS, follow(canopy, a, 2), u, depth)
        child, _, _ = step_from(ENV, PARAMS, s, a)
        return grown, plant(ENV, PARAMS, child, u, depth)

    grown, fresh = both(roots, boxes, actions)
    assert _leaves_equal(grown, fresh)


def test_follow_keeps_the_leaves_under_its_action_on_hand_made_leaves():
    """Three actions, depth 2: leaf ``i`` has first action ``i % 3``; the subtree under
    ``a`` is leaves ``a, a + 3, a + 6`` with their bits one level down, also under
    ``vmap`` with a different action per row."""
    canopy = Canopy(state=jnp.arange(9.0), unsafe=jnp.arange(9, dtype=jnp.uint32) * 2,
                    ended=jnp.full((9,), 3, jnp.uint32))
    for a in range(3):
        sub = follow(canopy, jnp.int32(a), 3)
        assert sub.state.tolist() == [a, a + 3, a + 6]
        assert sub.unsafe.tolist() == [a, a + 3, a + 6]  # 2i >> 1
        assert sub.ended.tolist() == [1, 1, 1]
    rows = jax.tree.map(lambda x: jnp.stack([x, x + 10]), canopy)
    subs = jax.vmap(lambda c, a: follow(c, a, 3))(rows, jnp.array([2, 0], jnp.int32))
    assert subs.state.tolist() == [[2, 5, 8], [10, 13, 16]]


def _renewal_case(seeds: int, depth: int, seed: int):
    """``seeds`` planted canopies and what renewing them takes: ``(planted, canopy,
    boxes, actions, new_roots)``, ``planted`` the jitted batched plant and
    ``new_roots(how)`` each seed's next root (its child under its action, or a state
    anywhere where ``how`` is REPLANT)."""
    roots, boxes = _roots_and_regions(seeds, seed=seed)
    actions = jax.random.bernoulli(jax.random.key(seed + 1), 0.5, (seeds,)).astype(jnp.int32)
    planted = jax.jit(jax.vmap(lambda s, u: plant(ENV, PARAMS, s, u, depth)))
    children = jax.vmap(lambda s, a: step_from(ENV, PARAMS, s, a)[0])(roots, actions)
    anywhere, _ = _roots_and_regions(seeds, seed=seed + 2)

    def new_roots(how):
        return jax.tree.map(lambda f, c: jnp.where(how == REPLANT, f, c), anywhere, children)

    return planted, planted(roots, boxes), boxes, actions, new_roots


@pytest.mark.parametrize("depth,small,stored_from",
                         [(4, 1024, 256), (4, 1024, 8), (6, 1024, 256), (6, 1024, 64),
                          (6, 64, 256)])
def test_renew_under_vmap_takes_every_branch_exactly(depth, small, stored_from,
                                                     monkeypatch):
    """The batched rule (seed axis explicit): no replant, one group of a few rows, two
    groups, every row in groups; each
    seed's canopy is the old one for KEEP and otherwise the tree of its new root, as a
    batched plant computes it and as the unbatched rule does, bit for bit. At depth 4
    the seeds' new level is written out, at depth 6 it is looped; the replanted rows'
    tree is written out unless the written-out size is lowered to ``small = 64``, and
    its levels' bits are stored apart (``canopy.stored``) when ``stored_from`` is at
    most its leaves (at depth 4 also the unbatched rule's tree of 8 leaves)."""
    monkeypatch.setattr(envs, "INLINE_STATES", small)
    monkeypatch.setattr(canopy_module, "STORED_LEAVES", stored_from)
    seeds = 32
    assert rows_at_once(seeds) == 4
    assert inline_level(seeds * 2**depth) == (depth == 4)
    assert inline_level(rows_at_once(seeds) * 2 ** (depth - 1)) == (small == 1024)
    planted, canopy, boxes, actions, new_roots = _renewal_case(seeds, depth, seed=5)
    batched = jax.jit(jax.vmap(lambda c, u, r, a, h: renew(ENV, PARAMS, c, u, r, a, h, depth)))
    never_keeps = jax.jit(jax.vmap(lambda c, u, r, a, h: renew(ENV, PARAMS, c, u, r, a, h,
                                                               depth, keeps=False)))
    one = jax.jit(lambda c, u, r, a, h: renew(ENV, PARAMS, c, u, r, a, h, depth))
    rng = np.random.default_rng(0)
    for replants in (0, 3, 4, 5, 32):
        how = np.full(seeds, FOLLOW)
        how[rng.choice(seeds, replants, replace=False)] = REPLANT
        how[rng.choice(np.flatnonzero(how == FOLLOW), min(2, (how == FOLLOW).sum()),
                       replace=False)] = KEEP
        roots = new_roots(how)
        got = batched(canopy, boxes, roots, actions, jnp.asarray(how))
        want = planted(roots, boxes)
        moved = never_keeps(canopy, boxes, roots, actions,  # KEEP rows follow instead
                            jnp.asarray(np.where(how == KEEP, FOLLOW, how)))
        assert _leaves_equal(moved, want), replants
        for s in range(seeds):
            mine = jax.tree.map(lambda x, i=s: x[i], got)
            ref = jax.tree.map(lambda x, i=s: x[i], canopy if how[s] == KEEP else want)
            assert _leaves_equal(mine, ref), (replants, s, how[s])
            alone = one(jax.tree.map(lambda x, i=s: x[i], canopy),
                        jax.tree.map(lambda x, i=s: x[i], boxes),
                        jax.tree.map(lambda x, i=s: x[i], roots), actions[s], how[s])
            # A separate, unbatched program rounds alike too (jaxshield.rounding).
            assert _leaves_equal(alone, ref), (replants, s, how[s])


@pytest.mark.parametrize("seeds", [1, 4, 8])
def test_renew_under_vmap_replants_every_row_or_groups_exactly(seeds):
    """Below ``REPLANT_ALL_SEEDS`` seeds with small trees every row is replanted when
    one needs it (1 and 4 seeds), from it on only the rows that need it (8): either way
    each seed's canopy is its old one for KEEP and otherwise its new root's tree, bit for
    bit."""
    depth = 4
    assert (seeds < canopy_module.REPLANT_ALL_SEEDS) == (seeds < 8)
    assert seeds * 2 ** (depth - 1) <= canopy_module.REPLANT_ALL_LEAVES
    planted, canopy, boxes, actions, new_roots = _renewal_case(seeds, depth, seed=11)
    batched = jax.jit(jax.vmap(lambda c, u, r, a, h: renew(ENV, PARAMS, c, u, r, a, h, depth)))
    for how in ([FOLLOW] * seeds, [REPLANT] + [FOLLOW] * (seeds - 1),
                [KEEP] + [REPLANT] * (seeds - 1), [REPLANT] * seeds):
        how = np.asarray(how)
        roots = new_roots(how)
        got = batched(canopy, boxes, roots, actions, jnp.asarray(how))
        want = planted(roots, boxes)
        for s in range(seeds):
            ref = canopy if how[s] == KEEP else want
            assert _leaves_equal(jax.tree.map(lambda x, i=s: x[i], got),
                                 jax.tree.map(lambda x, i=s: x[i], ref)), (how, s)


def _one_replant(seeds: int, depth: int, row: int, seed: int):
    """A compiler of the batched renewal of ``seeds`` planted canopies (every seed
    following its action but ``row``, replanted), and its arguments."""
    roots, boxes = _roots_and_regions(seeds, seed=seed)
    planted = jax.jit(jax.vmap(lambda s, u: plant(ENV, PARAMS, s, u, depth)))(roots, boxes)
    actions = jax.random.bernoulli(jax.random.key(seed + 1), 0.5, (seeds,)).astype(jnp.int32)
    how = jnp.asarray(np.where(np.arange(seeds) == row, REPLANT, FOLLOW))
    args = (planted, boxes, roots, actions, how)

    def compiled():
        return jax.jit(jax.vmap(lambda c, u, r, a, h: renew(ENV, PARAMS, c, u, r, a, h, depth))
                       ).lower(*args).compile()

    return compiled, args


@pytest.mark.parametrize("depth", [2, 6])
def test_renew_computes_a_familys_angle_once(depth, monkeypatch):
    """The followed or replanted leaves are ``A`` blocks of siblings, which share ``cos θ``
    and ``sin θ``: the compiled renewal evaluates them for the first block, at least the
    other blocks' worth less than with the sharing turned off, and gives the same bits."""
    from jaxshield.bench.compiled import evaluated

    seeds = 8
    compiled, args = _one_replant(seeds, depth, row=2, seed=3)
    shared = compiled()
    monkeypatch.setattr(canopy_module, "siblings_share", lambda env, params: False)
    each = compiled()
    assert _leaves_equal(shared(*args), each(*args))
    other_blocks = seeds * (2 ** (depth - 1) - 2 ** (depth - 2))
    for op in ("sine", "cosine"):
        assert evaluated(each.as_text(), op) - evaluated(shared.as_text(), op) >= other_blocks


def test_a_depth_beyond_the_bits_is_refused():
    with pytest.raises(ValueError, match="depth=33 is invalid"):
        plant(ENV, PARAMS, SPEC.sample_states(ENV, PARAMS, jax.random.key(0), 1), None, 33)


def test_the_memory_check_counts_the_carried_tree():
    """A depth whose trees fit can be refused once every seed also carries its canopy."""
    limit = memory_limit()
    depth = 20
    per = tree_bytes(2, 4, depth)
    trees = limit // per  # as many full trees as fit ...
    assert trees * per <= limit < trees * (per + canopy_bytes(2, 4, depth))
    check_fits(2, 4, depth, trees=trees)
    with pytest.raises(ValueError, match="depth=20 is invalid"):  # ... not with canopies
        check_fits(2, 4, depth, trees=trees, carried=True)


# ------------------------------------------------------------------------- training

SEEDS = 16  # rows_at_once(16) = 2: one group of rows replanted, and several


def _run(cfg: Config, reuse: bool, seeds: int = SEEDS):
    init, advance = make_parts(cfg, reuse_tree=reuse)
    runners = jax.jit(jax.vmap(init))(seed_keys(np.arange(seeds)))
    return jax.jit(jax.vmap(advance, in_axes=(0, None, None)), static_argnums=1)(
        runners, cfg.total_steps, 0)


def _assert_same_run(carried, c_steps, whole, w_steps) -> None:
    """Every per-decision output and the final runner (the canopy aside) identical."""
    for name in vars(w_steps):
        np.testing.assert_array_equal(getattr(c_steps, name), getattr(w_steps, name),
                                      err_msg=name)
    assert _leaves_equal(carried.replace(canopy=None, key=None),
                         whole.replace(canopy=None, key=None))


BASE = Config(preset="batched", invalid_regions=2, total_steps=1000, memory=8)
CASES = {
    "backtrack": BASE.replace(shield="backtrack", depth=1),
    # 16 seeds' new level of 128 states each, looped (not written out); episode ends.
    "backtrack-deep": BASE.replace(shield="backtrack", depth=7),
    "reset": BASE.replace(shield="reset", depth=2),
    "mask": BASE.replace(shield="mask", depth=2),
    "halt": BASE.replace(shield="mask", depth=1, on_violation="halt", invalid_regions=4,
                         realise_unsafe=False),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_training_with_a_carried_tree_equals_the_full_tree(case):
    """Every per-decision output and the final runner (the canopy aside) are identical,
    with resets, backtracks, dead ends, episode ends and halts happening."""
    cfg = CASES[case]
    carried, c_steps = _run(cfg, True)
    whole, w_steps = _run(cfg, False)
    assert whole.canopy is None and carried.canopy is not None
    _assert_same_run(carried, c_steps, whole, w_steps)
    done = np.asarray(w_steps.done).sum()
    assert done > SEEDS * (2 if case == "halt" else 5)  # many episode ends, each a replant
    if case == "halt":
        assert np.asarray(w_steps.halted[:, -1]).sum() > 0  # halted seeds keep their tree
    elif case == "backtrack-deep":  # seven steps ahead it meets no dead end
        assert not inline_level(SEEDS * 2**cfg.depth)
    else:
        assert np.asarray(w_steps.dead_end).sum() > 0
    if case == "backtrack":
        assert np.asarray(w_steps.backtrack).sum() > 0 and np.asarray(w_steps.reset).sum() > 0


def test_training_one_seed_with_a_carried_tree_equals_the_full_tree():
    """One seed (its replant behind a conditional, not a loop over a constant row):
    the same outputs and runner as the whole tree, with episode ends and dead ends."""
    cfg = CASES["backtrack"].replace(depth=2, invalid_regions=6)
    carried, c_steps = _run(cfg, True, seeds=1)
    whole, w_steps = _run(cfg, False, seeds=1)
    _assert_same_run(carried, c_steps, whole, w_steps)
    assert np.asarray(w_steps.done).sum() > 5 and np.asarray(w_steps.dead_end).sum() > 0


def test_the_carried_mask_is_the_full_trees_at_every_decision():
    """Decision by decision (16 seeds, batched), the mask the run reads from its canopy
    equals ``admissible`` at its state, and the canopy equals a fresh plant there, bit
    for bit (both computed in the program that made the decision)."""
    cfg = CASES["backtrack"].replace(depth=2, invalid_regions=6)
    loop = make_loop(cfg)
    init, _ = make_parts(cfg)
    runner = jax.jit(jax.vmap(init))(seed_keys(np.arange(SEEDS)))

    def check(r):
        fresh = plant(ENV, PARAMS, r.env_state, r.unsafe, cfg.depth)
        mask = canopy_admissible(r.canopy, 2)
        full = admissible(ENV, PARAMS, r.env_state, r.unsafe, cfg.depth)
        pairs = zip(jax.tree.leaves(fresh), jax.tree.leaves(r.canopy), strict=True)
        same = jnp.all(jnp.array([jnp.all(a == b) for a, b in pairs]))
        return jnp.all(mask == full), same

    @jax.jit
    @jax.vmap
    def step(r):
        r, m = decision(loop, r, None)
        return r, m, check(r)

    masks_equal, canopies_equal = jax.jit(jax.vmap(check))(runner)
    assert bool(masks_equal.all())
    moves = {"backtrack": 0, "reset": 0, "dead_end": 0}
    for t in range(400):
        runner, m, (masks_equal, canopies_equal) = step(runner)
        assert bool(masks_equal.all()) and bool(canopies_equal.all()), t
        for k in moves:
            moves[k] += int(np.asarray(getattr(m, k)).sum())
    assert min(moves.values()) > 0, moves


def test_a_replanted_trees_leaves_do_not_test_their_ancestry_again(monkeypatch):
    """Written out, a replanted tree's bits are OR-ed level by level; :func:`stored`
    keeps XLA from merging that chain into the deepest level's kernel, where each leaf
    stepped and tested its ancestry again (and computed its ancestors' sines). Same
    bits; at depth 9 (one row of 256 leaves) at least one comparison per leaf and level
    fewer, and a sine per leaf every other level."""
    from jaxshield.bench.compiled import evaluated

    depth = 9
    compiled, args = _one_replant(8, depth, row=5, seed=5)
    assert canopy_module.STORED_LEAVES <= 2 ** (depth - 1) <= envs.INLINE_STATES
    kept = compiled()
    monkeypatch.setattr(canopy_module, "stored", lambda c: c)
    merged = compiled()
    out = kept(*args)
    assert _leaves_equal(out, merged(*args))
    leaves, levels = 2 ** (depth - 1), depth - 2
    assert (evaluated(merged.as_text(), "sine") - evaluated(kept.as_text(), "sine")
            >= leaves * levels // 2)
    assert (evaluated(merged.as_text(), "compare") - evaluated(kept.as_text(), "compare")
            >= leaves * levels)
