"""Look-ahead: every action sequence of length ``depth``, grown level by level.

From a root state the tree is grown level by level. Level ``l`` holds ``A**l`` states;
the next level steps the whole frontier once with each of the ``A`` actions, stacked
along a new leading axis and flattened, so path ``i`` at level ``l`` is the action
sequence whose digits in base ``A`` are ``i = a_1 + a_2·A + … + a_l·A**(l-1)``. Its
first action is ``i % A`` and its ancestor at level ``j`` is ``i % A**j``: moving
between levels needs a broadcast, never a gather. The whole tree costs
``A + A² + … + A**depth`` model steps (``2**(depth+1) - 2`` for CartPole).

The ``A`` children of a large level come from a ``lax.map`` over the actions (each one
vectorised step of the whole frontier; :func:`jaxshield.envs.successors`, the one way
the package steps a state, the real environment included), not from a ``vmap``: the
loop makes XLA store every level before the next one reads it. With a ``vmap``, XLA's
CPU fusion inlines the cheap part of each step (``x + τ·ẋ``) into the next level's
kernels, so every leaf recomputes its ancestry, once per unsafe-set comparison: 5–20×
the raw cost of the steps at depth 10–14. (``lax.optimization_barrier`` does not help:
the CPU pipeline drops it before fusion.) For the same reason each node's unsafe test
runs inside its level's loop (``successors``' ``judge``): tested after the loops, the
tests of every level were fused into one kernel over the leaves that tested each
leaf's whole ancestry again, more than half the decision's time at depth 14. A small
level (at most :data:`jaxshield.envs.INLINE_STATES` new states, all roots together)
costs less than its loop, so its actions are written out (``successors``' ``inline``;
the same bits): the few ancestors recomputed there cost little.

What a step computes that does not depend on the action (CartPole's ``cos θ`` and
``sin θ``; :func:`jaxshield.envs.action_free`) is computed once per state, not once per
step: each level that is stepped again computes it for its children inside its own
loop, where it is stored, and the next level reads it. (Computed outside the loops,
XLA put it into every kernel that reads it, twice per state.) The leaves never need
it, so the program asks for it for the ``A**0 + … + A**(depth−1)`` states it steps.
CartPole's children share their angle (``θ' = θ + τ·θ̇``, whatever the action): in a
looped level that part is invariant in the actions' loop, and XLA hoists it and
computes it once per family; in a written-out level it fuses it into the kernel that
writes both children's values, once per child. The tree costs less than its steps
stepped one by one from distinct states.

Under ``vmap`` over roots, :func:`admissible` grows the roots' trees as one tree
(:func:`admissible_of_roots`, its batching rule): level ``l`` holds the ``R·A**l``
nodes of all the roots, so each level is one step of the whole batch, instead of a loop
per root whose output XLA then transposes to the roots' rows.

A tree of at least :data:`APART_LEAVES` leaves (all its roots together: one root from
depth 10, 32 roots from depth 5) is grown by :func:`levels_apart` instead of the loops:
each level in small programs of their own (:func:`apart`, a conditional XLA keeps),
whose kernels XLA's CPU runtime runs one after the other on the calling thread, and
the siblings' action-free values computed once per family. Grown in one program, a
level's independent kernels were handed out to the other core, and on a small machine
waking a thread costs more than such a kernel: on 2 cores, one root at depths 10–14
took 0.55–0.8× the time grown apart and 32 roots at depths 6–12 0.6–0.8×, for 1–3 s
more compile time per depth. A smaller tree costs less in one program (one root at
depth 8: 1.25× apart; at depth 9, 1.8×). Both ways give the same flags, bit for bit
(tests; a test counts what the compiled tree evaluates: one root at depth 14, about
8,200 sines for its 16,383 states).

A path is *safe* when none of its states ``s_1 … s_depth`` is unsafe; a path that ends
naturally (gymnax ``is_terminated``) before ``depth`` is safe from there on, and a state
is tested for unsafety before its termination. ``admissible[a]`` is true iff some safe
path starts with ``a``. It is reduced from the leaves up (:func:`reduce_safe`): a node
*has a safe continuation* when it is not unsafe and it ended, is a leaf, or has a child
that does; ``admissible`` is that flag at level 1. Each node is read once, ``2·A**depth``
operations in all. (Carrying each path's verdict down to its leaf instead, as
:class:`Tree`'s per-leaf ``safe`` does, makes XLA fuse every level's flags into one kernel
over the leaves that re-derives each leaf's ancestry: a fifth of the decision at depths
10–14.)

>>> import jax, jax.numpy as jnp
>>> from jaxshield import make_env, Boxes
>>> env, params = make_env("CartPole-v1")
>>> _, state = env.reset_env(jax.random.key(0), params)
>>> pole_right = Boxes(low=jnp.array([[-jnp.inf, -jnp.inf, 0.1, -jnp.inf]]),
...                    high=jnp.array([[jnp.inf, jnp.inf, jnp.inf, jnp.inf]]))
>>> admissible(env, params, state, pole_right, depth=4).tolist()
[True, True]
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxshield.canopy import canopy_bytes
from jaxshield.checks import static_int
from jaxshield.envs import (
    action_free,
    flatten_actions,
    inline_level,
    num_actions,
    observe,
    siblings_share,
    successors,
    unsafe_judge,
)
from jaxshield.safety import Boxes, NonFinite, Predicate, Union, UnsafeSet, members
from jaxshield.seedwise import with_rows

if TYPE_CHECKING:
    from gymnax.environments.environment import Environment, EnvParams, EnvState


@struct.dataclass
class Tree:
    """The look-ahead tree from one root (levels ``1 … depth``; see the module doc).

    ``obs[l-1]`` (``[A**l, obs_dim]``), ``unsafe[l-1]``, ``terminated[l-1]`` and
    ``alive[l-1]`` (``bool [A**l]``) describe level ``l`` with ``A**l`` nodes, node ``i``
    the path whose actions are the base-``A`` digits of ``i``; ``alive`` = reached with
    neither an unsafe state nor a natural end on the way (the node itself included).
    ``safe`` is ``bool [A**depth]``, one flag per leaf path, and ``admissible`` ``bool
    [A]``.

    >>> import jax
    >>> from jaxshield import make_env
    >>> env, params = make_env("CartPole-v1")
    >>> tree = expand(env, params, env.reset_env(jax.random.key(0), params)[1], None, depth=3)
    >>> [o.shape for o in tree.obs], tree.safe.shape, tree.admissible.shape
    ([(2, 4), (4, 4), (8, 4)], (8,), (2,))
    """

    obs: tuple  # level l: [A**l, obs_dim]
    unsafe: tuple  # level l: bool [A**l], this node entered U on a live path
    terminated: tuple  # level l: bool [A**l]
    alive: tuple  # level l: bool [A**l]
    safe: jax.Array  # bool [A**depth]: the path through this leaf never enters U
    admissible: jax.Array  # bool [A]


@functools.cache
def _state_template(env) -> tuple[type, tuple, int]:
    """The class of ``env``'s states, the shapes of one state's leaves and the
    observation size (traced once per env)."""
    params = env.default_params
    template = jax.eval_shape(lambda k: env.reset_env(k, params)[1], jax.random.key(0))
    shapes = tuple(x.shape for x in jax.tree.leaves(template))
    return (type(template), shapes,
            jax.eval_shape(lambda s: observe(env, params, s), template).shape[-1])


def check_arguments(env, params, state, unsafe: UnsafeSet | None, depth: int) -> None:
    """Refuse, before anything is traced, arguments :func:`expand` cannot take.

    Raises:
      ValueError: ``depth`` not a static int ``>= 0``, a tree that does not fit in
        memory (:func:`check_fits`), a batch of states (one root per call), ``Boxes``
        of another width than the observation, or a ``Predicate`` that does not return
        one bool.
      TypeError: ``unsafe`` not an unsafe set, ``state`` not a state of ``env``, or
        ``params`` not its parameters.
    """
    depth = static_int("depth", depth, 0)
    if unsafe is not None and not isinstance(unsafe, Boxes | NonFinite | Predicate | Union):
        raise TypeError(f"unsafe={unsafe!r} is invalid: must be None, Boxes, NonFinite, "
                        "Predicate or a union of them")
    if type(params) is not type(env.default_params):
        raise TypeError(f"params of type {type(params).__name__} is invalid: must be this "
                        f"environment's {type(env.default_params).__name__} (make_env returns "
                        "both)")
    state_type, leaf_shapes, obs_dim = _state_template(env)
    if type(state) is not state_type:
        raise TypeError(f"state of type {type(state).__name__} is invalid: must be a "
                        f"{state_type.__module__}.{state_type.__name__} of this environment "
                        "(e.g. from env.reset_env)")
    shapes = tuple(jnp.shape(x) for x in jax.tree.leaves(state))
    if shapes != leaf_shapes:
        raise ValueError(f"state with leaves of shapes {list(shapes)} is invalid: one root "
                         f"has leaves of shapes {list(leaf_shapes)}; for a batch of roots "
                         "use jax.vmap (or admissible_of_roots)")
    for boxes in members(unsafe):
        if isinstance(boxes, Predicate):
            boxes.check(obs_dim)
        if not isinstance(boxes, Boxes):
            continue
        if not boxes.is_one_set():
            raise ValueError(f"unsafe=Boxes of {boxes.shapes()} is invalid: boxes must be two "
                             "arrays [K, obs_dim] (under vmap, one such set per root)")
        if boxes.obs_dim != obs_dim:
            raise ValueError(f"unsafe=Boxes[{boxes.num_boxes}, {boxes.obs_dim}] is invalid: "
                             f"boxes must have width {obs_dim}, the observation size")
    check_fits(num_actions(env), obs_dim, depth)


def expand(env: Environment, params: EnvParams, state: EnvState, unsafe: UnsafeSet | None,
           depth: int) -> Tree:
    """Grow the full look-ahead tree of ``depth`` levels from ``state``.

    Jitted inside (``env`` and ``depth`` static), so an eager call compiles once per
    depth and is fast from the second call on; inside an outer ``jit``/``vmap``/``scan``
    it is inlined. Its arguments are checked first (:func:`check_arguments`).

    Args:
      env, params: a supported gymnax environment (``make_env``).
      state: the root ``EnvState`` (unbatched; ``vmap`` for many roots).
      unsafe: the unsafe set (``None`` = empty).
      depth: look-ahead depth ``n >= 0`` (static).

    Returns:
      A :class:`Tree`: level ``l`` holds ``A**l`` nodes (``obs [A**l, obs_dim]``, flags
      ``bool [A**l]``), ``safe`` is ``bool [A**depth]`` and ``admissible`` ``bool [A]``;
      for ``depth = 0`` its levels are empty and every action is admissible.

    With the pole's angular velocity above 0.2 unsafe, a first push left (action 0)
    spins the pole past it at once; leaf ``i`` is the path ``(i % 2, i // 2)``:

    >>> import jax
    >>> from jaxshield import Predicate, make_env
    >>> env, params = make_env("CartPole-v1")
    >>> _, state = env.reset_env(jax.random.key(0), params)
    >>> expand(env, params, state, Predicate(lambda obs: obs[3] > 0.2), depth=2).safe.tolist()
    [False, True, False, True]
    """
    check_arguments(env, params, state, unsafe, depth)
    return _expand(env, params, state, unsafe, int(depth))


@functools.partial(jax.jit, static_argnums=(0, 4))
def _expand(env, params, state, unsafe: UnsafeSet | None, depth: int) -> Tree:
    """:func:`expand` once its arguments are checked."""
    n_act = num_actions(env)
    over_level = lambda f: jax.vmap(jax.vmap(f))  # noqa: E731  [A, F] nodes
    frontier = jax.tree.map(lambda x: jnp.asarray(x)[None], state)  # [1, ...]
    alive = jnp.ones((1,), bool)
    failed = jnp.zeros((1,), bool)
    levels_obs, levels_unsafe, levels_term, levels_alive, levels_bad = [], [], [], [], []
    judge = unsafe_judge(env, params, unsafe)
    for level in range(1, depth + 1):
        # One step per action, looped or (a small level) written out: [A, F, ...].
        nxt, _, term, bad = successors(env, params, frontier, judge=judge,
                                       inline=inline_level(n_act**level))
        obs = over_level(lambda s: observe(env, params, s))(nxt)
        entered = alive & bad
        level = (nxt, obs, term, bad, entered, failed | entered, alive & ~entered & ~term)
        frontier, obs, term, bad, entered, failed, alive = jax.tree.map(flatten_actions, level)
        levels_bad.append(bad)
        levels_obs.append(obs)
        levels_unsafe.append(entered)
        levels_term.append(term)
        levels_alive.append(alive)

    return Tree(
        obs=tuple(levels_obs),
        unsafe=tuple(levels_unsafe),
        terminated=tuple(levels_term),
        alive=tuple(levels_alive),
        safe=~failed,
        admissible=reduce_safe(n_act, levels_bad, levels_term),
    )


def reduce_safe(num_actions: int, unsafe: list, ended: list) -> jax.Array:
    """``bool [A]``: which level-1 nodes have a safe continuation, from the leaves up.

    ``unsafe[l-1]`` and ``ended[l-1]`` (``bool [A**l]``, in the tree's layout) say which
    nodes of level ``l`` are unsafe and which end the episode, whatever came before
    them. A node has a safe continuation when it is not unsafe and it ended, is a leaf
    or has a child that has one; its children are ``b·A**l + i`` (``b`` the action), so
    they sit at ``i`` in the ``A`` contiguous blocks of level ``l + 1``. The blocks are
    OR-ed as static slices: an elementwise chain that XLA fuses into vectorised
    kernels, where a reduction over a reshaped axis compiles to a scalar loop per node
    (on one core, a tenth to a fifth of the decision at about half the depths and batch
    sizes measured, nothing at the others). With no levels, every action is admissible.

    >>> unsafe = [jnp.array([False, False]), jnp.array([True, False, True, True])]
    >>> ended = [jnp.array([False, True]), jnp.array([False, False, False, False])]
    >>> reduce_safe(2, unsafe, ended).tolist()  # node 0: both children unsafe; 1 ended
    [False, True]
    """
    if not unsafe:
        return jnp.ones((num_actions,), bool)
    ok = ~unsafe[-1]
    for bad, end in zip(reversed(unsafe[:-1]), reversed(ended[:-1]), strict=True):
        n = bad.shape[0]
        children = functools.reduce(jnp.logical_or, [ok[b * n:(b + 1) * n]
                                                     for b in range(num_actions)])
        ok = ~bad & (end | children)
    return ok


def admissible(env: Environment, params: EnvParams, state: EnvState,
               unsafe: UnsafeSet | None, depth: int) -> jax.Array:
    """``bool [A]``: action ``a`` starts some ``depth``-step path that avoids ``unsafe``.

    A pure function of traced ``state``/``unsafe`` with static ``env``/``depth``, jitted
    inside: an eager call compiles once per depth (fast from the second call on), and
    under ``jax.jit`` or ``jax.vmap`` over states (and unsafe sets) it is inlined;
    under ``vmap`` the roots' trees are grown as one (:func:`admissible_of_roots`). It
    computes the mask alone: each level stores only its states and two flags. Its
    arguments are checked first (:func:`check_arguments`). ``state`` is one root (its
    leaves unbatched); ``vmap`` over ``[R, ...]`` roots gives ``bool [R, A]``.

    >>> import jax
    >>> from jaxshield import Predicate, make_env
    >>> env, params = make_env("CartPole-v1")
    >>> _, state = env.reset_env(jax.random.key(0), params)  # the pole turning at -0.003
    >>> spinning = Predicate(lambda obs: obs[3] > 0.2)  # its angular velocity above 0.2
    >>> admissible(env, params, state, spinning, depth=4).tolist()  # a push left: 0.28
    [False, True]
    """
    check_arguments(env, params, state, unsafe, depth)
    return _admissible(env, params, state, unsafe, int(depth))


@functools.partial(jax.jit, static_argnums=(0, 4))
def _admissible(env, params, state, unsafe: UnsafeSet | None, depth: int) -> jax.Array:
    return _admissible_over_roots(env, depth)(params, state, unsafe)


@functools.cache
def _admissible_over_roots(env, depth: int):
    """:func:`admissible` as a ``custom_vmap``: over a batch of roots, their trees are
    grown as one (:func:`admissible_of_roots`) instead of each level's loop running per
    root with its output transposed to the root's rows."""

    def of_one(params, state, unsafe):
        root = jax.tree.map(lambda x: jnp.asarray(x)[None], state)
        return admissible_of_roots(env, params, root, unsafe, depth)[0]

    one_root = jax.custom_batching.custom_vmap(of_one)

    @one_root.def_vmap
    def _batched(roots, in_batched, params, state, unsafe):
        params_batched, _, unsafe_batched = in_batched
        if any(jax.tree.leaves(params_batched)):  # one tree per root, as vmap makes it
            axes = tuple(jax.tree.map(lambda b: 0 if b else None, b) for b in in_batched)
            return jax.vmap(of_one, in_axes=axes)(params, state, unsafe), True
        per_root = any(jax.tree.leaves(unsafe_batched))
        (state,) = with_rows(roots, (state,), in_batched[1:2])
        if per_root:
            (unsafe,) = with_rows(roots, (unsafe,), (unsafe_batched,))
        return admissible_of_roots(env, params, state, unsafe, depth, per_root), True

    return one_root


def admissible_of_roots(env, params, roots, unsafe: UnsafeSet | None, depth: int,
                        per_root: bool = False) -> jax.Array:
    """``bool [R, A]``: :func:`admissible` of ``R`` roots (``[R, ...]``) at once.

    The roots' trees are grown as one: level ``l`` holds the ``R·A**l`` nodes of all the
    roots, node ``i`` of root ``r`` at ``i·R + r``, and each level is one
    :func:`jaxshield.envs.successors` of the whole frontier. ``unsafe`` is shared, or
    with ``per_root`` one set per root (leaves ``[R, ...]``). Each root's mask is the
    one its own tree gives; :func:`admissible` calls this, for one root and, as its
    batching rule, for a ``vmap`` over roots.

    >>> import jax
    >>> from jaxshield import make_env
    >>> env, params = make_env("CartPole-v1")
    >>> keys = jax.random.split(jax.random.key(0), 3)
    >>> roots = jax.vmap(lambda k: env.reset_env(k, params)[1])(keys)
    >>> admissible_of_roots(env, params, roots, None, depth=4).shape
    (3, 2)
    """
    n_act = num_actions(env)
    n_roots = jax.tree.leaves(roots)[0].shape[0]
    if per_root:
        test = jax.vmap(lambda u, rows: unsafe_judge(env, params, u)(rows),
                        in_axes=(0, 1), out_axes=1)

        def judge(states):  # [A**l·R, ...]: root r's nodes at r, R + r, …
            rows = jax.tree.map(lambda x: x.reshape(-1, n_roots, *x.shape[1:]), states)
            return test(unsafe, rows).reshape(-1)
    else:
        judge = unsafe_judge(env, params, unsafe)
    if depth and n_roots * n_act**depth >= APART_LEAVES:
        bads, ends = levels_apart(env, params, roots, judge, depth)
        return reduce_safe(n_act, bads, ends).reshape(n_act, n_roots).T

    def judge_and_ahead(states):  # a level stepped again: its children's next step too
        return judge(states), action_free(env, params, states)

    frontier, ahead, bads, ends = roots, None, [], []
    for level in range(1, depth + 1):
        last = level == depth
        nxt, _, end, tested = successors(env, params, frontier,
                                         judge=judge if last else judge_and_ahead,
                                         inline=inline_level(n_roots * n_act**level),
                                         ahead=ahead)
        bad, ahead = (tested, None) if last else tested
        frontier, ahead = jax.tree.map(flatten_actions, (nxt, ahead))
        bads.append(flatten_actions(bad))
        ends.append(flatten_actions(end))
    if not bads:
        return jnp.ones((n_roots, n_act), bool)
    return reduce_safe(n_act, bads, ends).reshape(n_act, n_roots).T


# A tree with at least this many leaves (all its roots together) grows its levels apart
# (:func:`levels_apart`); a smaller one costs less written out in one program.
APART_LEAVES = 1024


def levels_apart(env, params, roots, judge: Callable, depth: int) -> tuple[list, list]:
    """Each level's unsafe and end flags (``bool [R·A**l]``, :func:`reduce_safe`'s
    inputs) of the tree grown from ``roots [R, ...]``, every level in programs of its own.

    Per level, one program steps the frontier (its children written out,
    :func:`jaxshield.envs.successors`) and a second tests them and computes what their
    own step needs of them (:func:`jaxshield.envs.action_free`; where siblings share
    those values, once per family, from the first action's block, repeated for the
    family's members where the next level reads them: repeated before they are stored,
    XLA computed them once per copy); the leaves are stepped and tested in one. Each
    is :func:`apart`, so XLA stores every level, and each (for CartPole; checked in the
    runtime's log) holds at most eight kernels: XLA's CPU runtime runs such a program's
    kernels one after the other on the calling thread, and the chain of programs (each
    after the last) too. Grown in one program,
    the independent kernels of a level (one per state field) were handed out to the
    other core, and on a small machine waking a thread costs more than the kernel; so
    did the loops' zero-filled outputs. The tests are written in place by blocks
    (:func:`by_blocks`): XLA splits a large elementwise kernel over the cores, an
    in-place update never.
    """
    n_act = num_actions(env)
    share = siblings_share(env, params)

    def children(frontier, ahead):
        if share and ahead is not None:  # the families' values, for each of their members
            ahead = [jnp.concatenate([v] * n_act) for v in ahead]
        nxt, _, end = successors(env, params, frontier, inline=True, flat=True, ahead=ahead)
        return nxt, end

    def tested_leaves(frontier, ahead):
        nxt, end = children(frontier, ahead)
        return by_blocks(judge, nxt, n_act, frontier), end

    def tested(states):
        first = jax.tree.map(lambda x: x[:x.shape[0] // n_act], states) if share else states
        return by_blocks(judge, states, n_act, states), action_free(env, params, first)

    frontier, ahead, after, bads, ends = roots, None, roots, [], []
    for level in range(1, depth + 1):
        if level == depth:
            bad, end = apart(after, tested_leaves, frontier, ahead)
        else:
            frontier, end = apart(after, children, frontier, ahead)
            bad, ahead = apart(frontier, tested, frontier)
            after = ahead or bad
        bads.append(bad)
        ends.append(end)
    return bads, ends


def _some_int(tree: Any) -> jax.Array:
    """``int32 []``: the bits of ``tree``'s first element (a value XLA cannot know)."""
    x = jnp.ravel(jax.tree.leaves(tree)[0])[0]
    return (jax.lax.bitcast_convert_type(x, jnp.int32) if x.dtype == jnp.float32
            else x.astype(jnp.int32))


def by_blocks(fn: Callable, states: Any, n_blocks: int, after: Any) -> jax.Array:
    """``fn(states)`` for a row-wise ``fn`` (``[B·n, ...] -> [B·n, ...]``), computed block
    by block and each block's rows written in place into one buffer.

    Block ``b`` starts at ``b·n + z``, with ``z`` a zero that XLA cannot fold,
    ``(bits & 0xFFFF) >> 16`` of ``after``'s first element: at constant starts XLA
    rewrites the updates into a padding, an elementwise kernel again.

    >>> by_blocks(lambda x: 2 * x, jnp.arange(6.0), 3, jnp.ones(1)).tolist()
    [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
    """
    n = jax.tree.leaves(states)[0].shape[0] // n_blocks
    zero = (_some_int(after) & 0xFFFF) >> 16
    out = None
    for b in range(n_blocks):
        part = fn(jax.tree.map(lambda x, b=b: x[b * n:(b + 1) * n], states))
        if out is None:
            out = jnp.zeros((n_blocks * n, *part.shape[1:]), part.dtype)
        out = jax.lax.dynamic_update_slice_in_dim(out, part, b * n + zero, 0)
    return out


def apart(after: Any, fn: Callable, *operands: Any) -> Any:
    """``fn(*operands)``, computed as a program of its own after ``after`` (any arrays).

    A ``lax.cond`` on a predicate that is true whatever ``after`` holds and that XLA
    cannot fold, ``(bits | 1) != 0`` of its first element; its other branch (zeros) is
    never taken. XLA fuses nothing across it, stores its outputs, and runs its kernels
    in a program of their own. Under ``vmap`` with a batched ``after`` both branches
    are computed and the true one selected: the same values.

    >>> apart(jnp.float32(-0.0), lambda x: x + 1, jnp.arange(3)).tolist()
    [1, 2, 3]
    """
    shapes = jax.eval_shape(fn, *operands)
    return jax.lax.cond((_some_int(after) | 1) != 0, fn,
                        lambda *_: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes),
                        *operands)


def leaf_actions(num_actions: int, depth: int) -> jax.Array:
    """``int [A**depth, depth]``: the action sequence of every leaf path (for plots),
    row ``i`` the actions of leaf ``i`` (first action ``i % A``); ``[1, 0]`` at depth 0,
    the root's empty path.

    >>> leaf_actions(2, 2).tolist()
    [[0, 0], [1, 0], [0, 1], [1, 1]]
    >>> leaf_actions(2, 0).shape
    (1, 0)
    """
    num_actions, depth = static_int("num_actions", num_actions, 1), static_int("depth", depth, 0)
    if depth == 0:
        return jnp.zeros((1, 0), jnp.int32)
    refuse_beyond_memory(num_actions**depth * (depth + 2) * 4,  # rows and indices
                         f"depth={depth} is invalid: the {num_actions}**{depth} leaf paths' "
                         "actions need")
    idx = jnp.arange(num_actions**depth)
    return jnp.stack([(idx // num_actions**j) % num_actions for j in range(depth)], axis=-1)


def tree_steps(num_actions: int, depth: int) -> int:
    """Model steps the tree costs: ``A + A² + … + A**depth`` (0 at depth 0).

    >>> tree_steps(2, 4), tree_steps(3, 2), tree_steps(2, 0)
    (30, 12, 0)
    """
    num_actions, depth = static_int("num_actions", num_actions, 1), static_int("depth", depth, 0)
    return sum(num_actions**level for level in range(1, depth + 1))


# Bytes held per look-ahead node and observation element (state leaves, observation,
# masks and temporaries), measured on the CPU backend.
_BYTES_PER_NODE_PER_DIM = 48


def tree_bytes(num_actions: int, obs_dim: int, depth: int) -> int:
    """Rough peak memory of one look-ahead tree (``A**depth`` leaves dominate)."""
    return num_actions**depth * (obs_dim + 2) * _BYTES_PER_NODE_PER_DIM


def seed_tree_bytes(num_actions: int, obs_dim: int, depth: int, carried: bool = False) -> int:
    """One seed's look-ahead memory: its tree (:func:`tree_bytes`) and, ``carried``, the
    deepest level it carries from one decision to the next
    (:func:`jaxshield.canopy.canopy_bytes`)."""
    return tree_bytes(num_actions, obs_dim, depth) + (
        canopy_bytes(num_actions, obs_dim, depth) if carried else 0)


def memory_limit() -> int:
    """Half the machine's physical memory: what a run may plan to use."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def refuse_beyond_memory(need: int, said: str) -> None:
    """A ``ValueError`` when ``need`` bytes exceed :func:`memory_limit`, saying ``said``
    (what is invalid and what needs the memory) and then how much, against how much is
    available: before anything is allocated (a failed allocation is JAX's
    ``RESOURCE_EXHAUSTED``, or ends the process)."""
    limit = memory_limit()
    if need > limit:
        raise ValueError(f"{said} {gibibytes(need)}, more than the {limit / 2**30:.1f} GiB "
                         "available")


def check_fits(num_actions: int, obs_dim: int, depth: int, trees: int = 1,
               carried: bool = False) -> None:
    """Refuse, before anything is traced, a depth whose trees do not fit in memory.

    Args:
      num_actions, obs_dim: the environment's sizes.
      depth: the look-ahead depth.
      trees: trees held at once (one per seed on a device).
      carried: each seed also carries its tree's deepest level from one decision to
        the next (:func:`jaxshield.canopy.canopy_bytes`).

    Raises:
      ValueError: naming ``depth``, the memory needed and the memory available (and,
        when one seed's tree fits, that fewer seeds on a device would).
    """
    one, limit = seed_tree_bytes(num_actions, obs_dim, depth, carried), memory_limit()
    if trees * one > limit:
        per = f" for {trees} seeds" if trees > 1 else " per seed"
        fewer = " or run fewer seeds on a device" if one <= limit else ""
        raise ValueError(
            f"depth={depth!r} is invalid: a look-ahead of {num_actions}**{depth} states "
            f"needs {gibibytes(trees * one)}{per}, more than the {limit / 2**30:.1f} "
            f"GiB available; lower depth{fewer}"
        )


def gibibytes(n: int) -> str:
    """``n`` bytes in words, however large: ``"about 1.5 GiB"``.

    >>> gibibytes(3 * 2**29), gibibytes(2**2000)
    ('about 1.5 GiB', 'more than 2**1000 bytes')
    """
    return f"about {n / 2**30:.1f} GiB" if n < 2**1000 else "more than 2**1000 bytes"
