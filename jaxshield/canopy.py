"""The look-ahead carried from one decision to the next: only the new deepest level is
stepped.

After a real step with action ``a`` the next root is the old tree's child ``a``, and the
next tree's levels ``1 … n−1`` are the old subtree under ``a`` (its levels ``2 … n``).
What a decision needs of that subtree is its deepest level: the states of its leaves and,
per leaf path, which of its states were unsafe and which ended the episode. A
:class:`Canopy` holds exactly that, with the per-level flags packed as bits (bit ``l−1``
for level ``l``). Moving to child ``a`` (:func:`follow`) keeps the leaves under ``a`` and
shifts their bits down one level; growing (:func:`grow`) steps every leaf with every
action and sets the new level's bit: ``A**n`` model steps per decision instead of
``A + … + A**n``. :func:`plant` builds a canopy from a root, level by level, with the
same :func:`grow`; :func:`plant_by_paths` builds the same canopy with one compiled level
(a run's first tree).

The leaves are laid out as in :mod:`jaxshield.lookahead` (path ``i`` has first action
``i % A``), so the leaves under ``a`` are every ``A``-th one from ``a`` and a grown
level puts the children under action ``b`` at ``b·A**(n−1) + i``: a followed-and-grown
canopy is laid out exactly as a planted one.

A path is safe when no unsafe state comes at or before its first natural end, the rule of
:func:`jaxshield.lookahead.expand`: with ``u`` its unsafe bits and ``t`` its end bits,
``t ^ (t − 1)`` keeps the levels up to its first end (all of them when it never ends),
and the path is safe iff ``u`` has none of them.

Every state is stepped by :func:`jaxshield.envs.successors`, the real environment's
included, so within one compiled program a followed-and-grown canopy is bit for bit
the canopy planted at the real child (see that function for why the layout matters,
and why nothing is promised across programs).

Under ``vmap`` over seeds, :func:`renew` (a ``custom_vmap``) sees the seed axis: the
seeds that follow their action share one grown level; the seeds that need a new tree (a
reset, a backtrack, an episode's end) are gathered, up to a few rows at a time, and
replanted only when some seed needs it, so one seed's reset does not make every seed
rebuild on every decision. With fewer than :data:`REPLANT_ALL_SEEDS` seeds whose trees
are small together (:data:`REPLANT_ALL_LEAVES`), every row is replanted at once instead,
on the decisions where some seed needs it: cheaper than gathering and scattering the
rows.

>>> import jax, jax.numpy as jnp
>>> from jaxshield import make_env, Boxes, admissible
>>> env, params = make_env("CartPole-v1")
>>> _, state = env.reset_env(jax.random.key(0), params)
>>> pole_right = Boxes(low=jnp.array([[-jnp.inf, -jnp.inf, 0.05, -jnp.inf]]),
...                    high=jnp.array([[jnp.inf, jnp.inf, jnp.inf, jnp.inf]]))
>>> canopy = plant(env, params, state, pole_right, depth=6)
>>> canopy.unsafe.shape
(64,)
>>> (canopy_admissible(canopy, 2) == admissible(env, params, state, pole_right, 6)).all()
Array(True, dtype=bool)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxshield.checks import static_int
from jaxshield.envs import (
    action_free,
    inline_level,
    num_actions,
    siblings_share,
    successors,
    unsafe_judge,
)
from jaxshield.safety import UnsafeSet
from jaxshield.seedwise import rows_where, with_rows

# Bits per path: the deepest look-ahead a canopy can carry.
MAX_DEPTH = 32

# A replanted tree written out with at least this many leaves (all its rows together)
# stores each level's bits (:func:`stored`); in a smaller one the levels' kernels cost
# more than the ancestry its leaves test again.
STORED_LEAVES = 256

# Under ``vmap``, fewer seeds than REPLANT_ALL_SEEDS whose replant is at most
# REPLANT_ALL_LEAVES leaves for all of them together (each seed's tree of ``depth - 1``
# levels) replant every row at once, cheaper than gathering the few rows that need it
# (:func:`renew`). From eight seeds on, a decision more often has some seed to replant,
# and the groups cost less even for small trees (the carried look-ahead alone at depth 4,
# 32 seeds, ``tuned``: 1.15x the whole tree's raw steps, against 1.34x every row; 8
# seeds 1.51x against 1.63x; 1 seed 4.3x against 3.0x).
REPLANT_ALL_SEEDS = 8
REPLANT_ALL_LEAVES = 256

# ``renew``'s ways forward for one seed.
KEEP, FOLLOW, REPLANT = 0, 1, 2


@struct.dataclass
class Canopy:
    """The deepest level of one root's look-ahead tree (``L = A**depth`` leaves)."""

    state: Any  # EnvState, leaves [L, ...]: the state at the end of each path
    unsafe: jax.Array  # uint32 [L]: bit l-1 set iff the path's state at level l is unsafe
    ended: jax.Array  # uint32 [L]: bit l-1 set iff that state is a natural end


def seedling(state) -> Canopy:
    """The canopy of depth 0: the root itself, one leaf, no flags."""
    zero = jnp.zeros((1,), jnp.uint32)
    return Canopy(state=jax.tree.map(lambda x: jnp.asarray(x)[None], state), unsafe=zero,
                  ended=zero)


def grow(env, params, canopy: Canopy, unsafe: UnsafeSet | None, level: int,
         inline: bool = False, ahead: list | None = None) -> Canopy:
    """Step every leaf with every action: the canopy one level deeper (``level``, static).

    ``[L] -> [A·L]`` leaves; bit ``level − 1`` marks the new states that are unsafe or
    end the episode. The children come from :func:`jaxshield.envs.successors`, as in
    :func:`jaxshield.lookahead.expand` (whose module doc says why it is a loop);
    ``inline`` (static) writes its actions out. The carried tree's one new level is
    written out when it is small, by the whole tree's rule
    (:func:`jaxshield.envs.inline_level`, over all the seeds' new states;
    :func:`renew`), and so is the tree of the few rows :func:`renew` replants at once
    when its deepest level is small. :func:`plant` loops every level, even small ones:
    each level's bits are OR-ed into the last, and written out XLA fuses that chain
    into the leaves' kernels, which step the ancestors again. For a small tree that
    costs less than a loop per level (at depth 8, about 60 kernels per replanted group
    of rows instead of about 220); at depth 12 it cost more (``tuned``, 32 seeds:
    4.15× the unshielded run against 3.7× looped). A replanted tree written out with
    :data:`STORED_LEAVES` leaves or more keeps its chain apart (:func:`stored`):
    one more kernel per level, each level tested once. ``ahead``: the leaves'
    :func:`jaxshield.envs.action_free` values, if computed already.
    """
    bit, zero, n_act = jnp.uint32(1 << (level - 1)), jnp.uint32(0), num_actions(env)
    nxt, _, term, bad = successors(env, params, canopy.state,  # [A·L, ...]
                                   judge=unsafe_judge(env, params, unsafe), inline=inline,
                                   flat=True, ahead=ahead)
    return Canopy(
        state=nxt,
        unsafe=jnp.tile(canopy.unsafe, n_act) | jnp.where(bad, bit, zero),
        ended=jnp.tile(canopy.ended, n_act) | jnp.where(term, bit, zero),
    )


def stored(canopy: Canopy) -> Canopy:
    """``canopy`` as it is, its bits computed by a reduction (an OR with zero) so that
    XLA stores them.

    Written out, each level's bits are its parents' tiled and OR-ed with its own
    tests, and XLA's CPU fusion merges that chain into the one kernel that writes the
    deepest level's: every leaf then steps and tests its whole ancestry again (a tree
    replanted at depth 8 tested each of its 128 leaves' 6 ancestors, and computed
    their sines: as many tests as the grown level of 32 seeds). A reduction is a kernel
    XLA does not merge into one that reads its elements more than once, so each
    level's bits are computed once, from its stored parents; both flags in one kernel.
    (``optimization_barrier`` does not do it: the CPU pipeline drops it before fusion.)
    ``unsafe`` and ``ended`` keep their shape ``[L]``; the states are untouched.

    >>> bits = jnp.array([1, 4, 5], jnp.uint32)
    >>> kept = stored(Canopy(state=jnp.zeros(3), unsafe=bits, ended=bits << 1))
    >>> kept.unsafe.tolist(), kept.ended.tolist()
    ([1, 4, 5], [2, 8, 10])
    """
    zero = jnp.uint32(0)
    unsafe, ended = jax.lax.reduce(
        tuple(jnp.stack([bits, jnp.zeros_like(bits)]) for bits in (canopy.unsafe, canopy.ended)),
        (zero, zero), lambda x, y: (x[0] | y[0], x[1] | y[1]), (0,))
    return canopy.replace(unsafe=unsafe, ended=ended)


def check_depth(depth: int) -> None:
    """Refuse a depth a canopy cannot carry (more levels than bits)."""
    static_int("depth", depth, 0, MAX_DEPTH)  # more levels than a canopy's bits


def plant(env, params, state, unsafe: UnsafeSet | None, depth: int) -> Canopy:
    """The canopy of the full tree of ``depth`` levels (static) from root ``state``.

    ``A + … + A**depth`` model steps; leaves ``[A**depth]``. Pure; ``vmap`` for many roots.
    """
    check_depth(depth)
    canopy = seedling(state)
    for level in range(1, depth + 1):
        canopy = grow(env, params, canopy, unsafe, level)
    return canopy


def plant_by_paths(env, params, state, unsafe: UnsafeSet | None, depth: int) -> Canopy:
    """:func:`plant`'s canopy, each leaf stepped along its own path in one buffer.

    The ``A**depth`` leaves start at the root; level ``l`` steps every leaf with every
    action (:func:`jaxshield.envs.successors`, as :func:`grow` does) and keeps the
    child of the leaf's own ``l``-th action, digit ``l − 1`` of its index. One level
    body in a ``fori_loop``, so the program compiles in about the time of one level
    whatever the depth, at ``depth · A**(depth+1)`` model steps instead of
    ``A + … + A**depth``: for a tree built once (a run's first state), not per decision.
    Leaf for leaf the states and flags of :func:`plant`.

    >>> import jax
    >>> from jaxshield import make_env
    >>> env, params = make_env("CartPole-v1")
    >>> _, state = env.reset_env(jax.random.key(0), params)
    >>> by_paths, by_levels = (f(env, params, state, None, 3) for f in (plant_by_paths, plant))
    >>> by_paths.unsafe.shape, bool((by_paths.state.theta == by_levels.state.theta).all())
    ((8,), True)
    """
    check_depth(depth)
    if depth == 0:
        return seedling(state)
    n_act = num_actions(env)
    paths = jnp.arange(n_act**depth, dtype=jnp.uint32)
    start = seedling(state)
    start = jax.tree.map(lambda x: jnp.repeat(x, n_act**depth, axis=0), start)

    judge = unsafe_judge(env, params, unsafe)

    def level(i, canopy):  # i = l - 1
        i = jnp.asarray(i, jnp.uint32)
        own = (paths // jnp.uint32(n_act) ** i) % jnp.uint32(n_act)  # the l-th action
        nxt, _, term, bad = successors(env, params, canopy.state, judge=judge)  # [A, L, ...]
        pick = lambda x: jnp.take_along_axis(  # noqa: E731  child own[j] of leaf j
            x, own.astype(jnp.int32).reshape(1, -1, *(1,) * (x.ndim - 2)), axis=0)[0]
        bit, zero = jnp.uint32(1) << i, jnp.uint32(0)
        return Canopy(
            state=jax.tree.map(pick, nxt),
            unsafe=canopy.unsafe | jnp.where(pick(bad), bit, zero),
            ended=canopy.ended | jnp.where(pick(term), bit, zero),
        )

    return jax.lax.fori_loop(0, depth, level, start)


def follow(canopy: Canopy, action: jax.Array, num_actions: int) -> Canopy:
    """The subtree under first action ``action``, one level shorter: ``[L] -> [L / A]``.

    Its leaves are the old ones whose path starts with ``action``, in their order, and
    their bits move down one level (the old level 1 is the new root, never tested).
    ``action`` is one of ``0 … A−1``. The leaves are picked by a select over the ``A``
    strided slices, an elementwise kernel, not a gather by a per-seed index.
    """
    def under(x):
        rows = x.reshape(x.shape[0] // num_actions, num_actions, *x.shape[1:])
        picked = rows[:, 0]
        for a in range(1, num_actions):
            picked = jnp.where(action == a, rows[:, a], picked)
        return picked

    return Canopy(state=jax.tree.map(under, canopy.state), unsafe=under(canopy.unsafe) >> 1,
                  ended=under(canopy.ended) >> 1)


def canopy_admissible(canopy: Canopy, num_actions: int) -> jax.Array:
    """``bool [A]``: some safe path of the canopy starts with action ``a``.

    A path is safe when none of its unsafe bits comes at or before its first end bit
    (module doc). For a canopy of depth 0 (one leaf) every action is admissible.
    """
    if canopy.unsafe.shape[-1] == 1:
        return jnp.ones((num_actions,), bool)
    up_to_end = canopy.ended ^ (canopy.ended - jnp.uint32(1))
    safe = (canopy.unsafe & up_to_end) == 0
    return jnp.any(safe.reshape(-1, num_actions), axis=0)


def canopy_bytes(num_actions: int, obs_dim: int, depth: int) -> int:
    """Memory one carried canopy holds: ``A**depth`` states (about ``obs_dim + 1`` words
    each: the observation's elements and a step counter) and two words of flags."""
    return num_actions**depth * (obs_dim + 3) * 4


# ----------------------------------------------------------------------------- renew


def rows_at_once(seeds: int) -> int:
    """How many seeds :func:`renew` replants at a time: an eighth of them (at least
    one), in as many such groups as the seeds that need a new tree fill (unless it
    replants every row at once, :data:`REPLANT_ALL_SEEDS`)."""
    return max(1, seeds // 8)


def _renewal(env, params, depth: int, keeps: bool):
    """:func:`renew` for one environment and depth: a ``custom_vmap`` (module doc).
    ``keeps`` (static): some seed may :data:`KEEP` its canopy; without it no row is
    selected between the old canopy and the new.

    ``params`` stay constants of the computation, as in :func:`plant` and the real
    step: a batched copy would compile to other roundings (XLA rewrites a division by a
    constant as a multiplication), and the carried tree would drift from the fresh one.
    """
    n_act = num_actions(env)

    def shorter(state, unsafe, rows=1):
        """The tree's levels ``1 … depth-1`` from a root, of ``rows`` roots grown at
        once under ``vmap``: written out when its deepest level is small (the whole
        tree's rule, over all the rows' leaves), each level's bits :func:`stored` when
        it is not tiny, else every level looped (see :func:`grow`)."""
        leaves = rows * n_act**(depth - 1)
        inline = inline_level(leaves)
        store = inline and leaves >= STORED_LEAVES
        canopy = seedling(state)
        for level in range(1, depth):
            canopy = grow(env, params, canopy, unsafe, level, inline=inline)
            if store and level < depth - 1:
                canopy = stored(canopy)
        return canopy

    # The base (depth - 1 levels) is A blocks of sibling leaves, A**(depth-2) each:
    # where siblings share their action-free values, those of the first block.
    family = n_act**(depth - 2) if depth >= 2 and siblings_share(env, params) else None

    def with_ahead(base):
        """The base and its leaves' action-free values, computed where the base is
        stored (a conditional's output): computed after it, XLA put them into every
        kernel of the grown level that reads them, so each was computed twice. With a
        ``family`` size, the values of the base's first block of siblings (:func:`repeat`
        makes them the leaves'): stored by the conditional, each is computed once per
        family (repeated before they are stored, XLA computed them once per copy)."""
        leaves = base.state if family is None else jax.tree.map(lambda x: x[:family],
                                                                base.state)
        return base, action_free(env, params, leaves)

    def repeat(ahead, axis=0):
        """``with_ahead``'s values for every leaf of the base."""
        if family is None:
            return ahead
        return [jnp.concatenate([v] * n_act, axis=axis) for v in ahead]

    @jax.custom_batching.custom_vmap
    def renewal(unsafe, canopy, root, action, how):
        base, ahead = jax.lax.cond(how == REPLANT, lambda: with_ahead(shorter(root, unsafe)),
                                   lambda: with_ahead(follow(canopy, action, n_act)))
        grown = grow(env, params, base, unsafe, depth, inline=inline_level(n_act**depth),
                     ahead=repeat(ahead))
        if not keeps:
            return grown
        return jax.tree.map(lambda old, new: jnp.where(how == KEEP, old, new), canopy, grown)

    @renewal.def_vmap
    def _batched(seeds, in_batched, unsafe, canopy, root, action, how):
        unsafe, canopy, root, action, how = with_rows(
            seeds, (unsafe, canopy, root, action, how), in_batched)
        replant = how == REPLANT
        followed = jax.vmap(lambda c, a: follow(c, a, n_act))(canopy, action)

        def replant_groups():
            """As many groups of ``few`` rows as some seed needs, gathered, replanted and
            scattered back."""
            few = rows_at_once(seeds)
            groups = -(-seeds // few)
            # The rows to replant first, then ``seeds`` (no row) up to whole groups.
            rows = jnp.nonzero(replant, size=groups * few, fill_value=seeds)[0]

            def replant_group(g, base):
                at = jax.lax.dynamic_slice_in_dim(rows, g * few, few)
                take = lambda x: x[jnp.minimum(at, seeds - 1)]  # noqa: E731
                fresh = jax.vmap(lambda s, u: shorter(s, u, few))(jax.tree.map(take, root),
                                                                  jax.tree.map(take, unsafe))
                return jax.tree.map(lambda old, new: old.at[at].set(new, mode="drop"), base,
                                    fresh)

            return jax.lax.fori_loop(0, -(-jnp.sum(replant) // few), replant_group, followed)

        def replant_all():
            """Every row replanted, kept where it needs it: small trees."""
            fresh = jax.vmap(lambda s, u: shorter(s, u, seeds))(root, unsafe)
            return rows_where(replant, fresh, followed)

        every_row = (seeds < REPLANT_ALL_SEEDS
                     and seeds * n_act**(depth - 1) <= REPLANT_ALL_LEAVES)
        replanted = replant_all if every_row else replant_groups
        # Only on decisions where some seed replants, behind a conditional: with one
        # seed the groups' loop row is a constant, and XLA moved its whole body (a tree)
        # out of the loop, to run at every decision (tuned, depth 12: 3x the time).
        base, ahead = jax.lax.cond(
            jnp.any(replant),
            lambda: jax.vmap(with_ahead)(replanted()),
            lambda: jax.vmap(with_ahead)(followed))
        # Written out only when small: a large level written out is fused into what
        # reads it (the KEEP select, the masks), each kernel stepping the leaves again.
        inline = inline_level(seeds * n_act**depth)
        grown = jax.vmap(lambda c, u, r: grow(env, params, c, u, depth, inline, r))(
            base, unsafe, repeat(ahead, axis=1))
        out = rows_where(how == KEEP, canopy, grown) if keeps else grown
        return out, jax.tree.map(lambda _: True, out)

    return renewal


def renew(env, params, canopy: Canopy, unsafe: UnsafeSet | None, root, action: jax.Array,
          how: jax.Array, depth: int, keeps: bool = True) -> Canopy:
    """The canopy of the next decision's root (``depth >= 1``, static).

    ``how`` (int32): :data:`KEEP` the root did not move (the canopy is returned as it
    is); :data:`FOLLOW` the root is the old root's child ``action`` (follow it, grow one
    level: ``A**depth`` model steps); :data:`REPLANT` the root is ``root``, anywhere (a
    reset, a backtrack, a new episode: the whole tree). Under ``vmap`` the seeds share
    the grown level and only the rows that need it are replanted (module doc). Unless
    ``how`` is ``KEEP``, the result is ``plant(env, params, root, unsafe, depth)``
    (bit for bit within one program) when ``root`` is the old root's child ``action``.
    ``keeps`` (static): ``False`` promises that ``how`` is never ``KEEP`` (a run that
    cannot halt), and no seed's canopy is selected between old and new.
    """
    renewal = _renewal(env, params, depth, keeps)
    return renewal(unsafe, canopy, root, jnp.asarray(action, jnp.int32),
                   jnp.asarray(how, jnp.int32))
