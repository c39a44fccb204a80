"""The environment adapter: gymnax dynamics as a deterministic model, one spec per
environment, and the invalid-state observation.

The shield needs three things from an environment, all pure ``jnp`` functions of a
gymnax ``EnvState``: ``model_step(env, params, state, a) -> (state', reward,
terminated)`` (gymnax ``step_env``, never the auto-resetting ``step``), ``observe(env,
params, state) -> obs`` and the time limit. Nothing in these functions is
CartPole-specific: every supported environment goes through them.

What *is* specific to an environment is data, kept in one :class:`EnvSpec` per id in
:data:`SPECS` and read by everything else (configuration checks, the training loop,
results, studies, plots, benchmarks): the number of actions and the names of the
observation's elements, where random invalid regions are drawn (:class:`RegionRecipe`),
the solve rules (:class:`SolveRules`, CartPole only), the maximum score and a sampler of
random states. A spec is plain data: reading it builds no environment.

>>> spec("CartPole-v1").obs_names
('x', 'x_dot', 'theta', 'theta_dot')
>>> env, params = make_env("CartPole-v1")
>>> env.num_actions == spec("CartPole-v1").num_actions
True
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxshield.catalog import DEFAULT_ENV as DEFAULT_ENV  # (re-exported)
from jaxshield.catalog import SUPPORTED_ENVS
from jaxshield.checks import static_int
from jaxshield.safety import UnsafeSet, is_unsafe

if TYPE_CHECKING:
    from gymnax.environments.environment import Environment, EnvParams

# ``step_env`` of the supported environments ignores its key (no noise by default);
# a fixed one keeps the model a pure function of (state, action).
_MODEL_SEED = 0


def make_env(env_id: str) -> tuple[Environment, EnvParams]:
    """Build a supported gymnax environment (one per id per process).

    The same ``(env, params)`` objects are returned on every call for an id, so that
    functions jitted with ``env`` as a static argument compile once per id.

    Args:
      env_id: one of :data:`SUPPORTED_ENVS`.

    Returns:
      ``(env, env_params)`` as gymnax makes them: ``A = env.num_actions`` discrete
      actions ``0 … A-1``; an ``EnvState`` of scalar leaves (``[]`` each; ``vmap`` for
      ``[N]``), whose observation is float32 ``[obs_dim]`` (:func:`observe`; both sizes
      in :func:`spec`).

    Raises:
      ValueError: unknown id, or an environment without a discrete action space.

    >>> env, params = make_env("CartPole-v1")
    >>> obs, state = env.reset_env(jax.random.key(0), params)
    >>> env.num_actions, obs.shape, state.theta.shape, make_env("CartPole-v1")[0] is env
    (2, (4,), (), True)
    """
    if not isinstance(env_id, str) or env_id not in SUPPORTED_ENVS:
        import gymnax

        why = (
            "has a continuous action space or a stochastic/non-vector model"
            if env_id in getattr(gymnax, "registered_envs", [])
            else "is not a gymnax environment"
        )
        raise ValueError(f"env_id {env_id!r} {why}; supported: {', '.join(SUPPORTED_ENVS)}")
    return _make(env_id)


@functools.cache
def _make(env_id: str):
    # Imported here: gymnax builds arrays at import, which starts the XLA backend, and
    # a process that joins others (``jax.distributed``) must do so before that.
    import gymnax
    from gymnax.environments import spaces

    env, params = gymnax.make(env_id)
    if not isinstance(env.action_space(params), spaces.Discrete):
        raise ValueError(f"env_id {env_id!r} has no discrete action space")
    return env, params


def num_actions(env) -> int:
    return int(env.num_actions)


def obs_dim(env, params) -> int:
    return int(env.observation_space(params).shape[0])


def observe(env, params, state) -> jax.Array:
    """``EnvState -> obs [obs_dim]`` (float32)."""
    return jnp.asarray(env.get_obs(state, params), jnp.float32)


def model_step(env, params, state, action: jax.Array):
    """One deterministic transition: ``(state, action) -> (state', reward, terminated)``.

    ``terminated`` is the natural end (pole down, goal reached), not the time limit.
    """
    _, next_state, reward, _, _ = env.step_env(jax.random.key(_MODEL_SEED), state, action, params)
    return next_state, jnp.asarray(reward, jnp.float32), env.is_terminated(next_state, params)


# A level of at most this many new states steps its actions written out
# (:func:`successors`' ``inline``): for it the loop costs more than its steps.
INLINE_STATES = 1024


def inline_level(states: int) -> bool:
    """Whether a level of ``states`` new states (all roots or seeds together) steps its
    actions written out (:func:`successors`' ``inline``)."""
    return states <= INLINE_STATES


# What :func:`shared_and_per_action` computes once per state when its argument does not
# depend on the action: the trigonometric functions. (XLA rewrites others together with
# what reads them, e.g. exp(a)·exp(b) or 1/sqrt(x); cut from their readers they would
# round differently.)
_SHARED_FUNCTIONS = frozenset({"sin", "cos", "tan"})


def shared_and_per_action(env, params, state):
    """:func:`model_step` cut in two: ``(shared(state) -> residuals, per_action(residuals,
    state, action) -> (state', reward, terminated))``, for one unbatched ``state``.

    ``shared`` computes the step's trigonometric functions whose argument does not
    depend on the action (CartPole's ``cos θ`` and ``sin θ``); ``per_action`` is the
    rest of the step's own jaxpr, unchanged, reading those values instead of computing
    them. Every other operation stays where it was, so XLA simplifies the arithmetic as
    it does in :func:`model_step` and the children have its bits (tested for every
    supported environment). :func:`successors` steps with the two parts, so a state's
    shared values are computed once for all its actions, and only once when they are
    stored before the actions' loop reads them (:func:`action_free`).

    ``state`` gives only the type (tree, shapes, dtypes): the cut is made once per
    environment, parameters and state type and returned again after that (parameters
    that cannot be hashed, arrays, are cut afresh), the same jaxpr either way.
    """
    leaves, tree = jax.tree.flatten(state)
    avals = tuple(jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x),
                                       weak_type=jax.typeof(x).weak_type) for x in leaves)
    try:
        hash(params)
    except TypeError:  # unhashable params (arrays): the split made afresh
        return _step_in_two.__wrapped__(env, params, tree, avals)
    return _step_in_two(env, params, tree, avals)


@functools.cache
def _step_in_two(env, params, tree, avals):
    """:func:`shared_and_per_action` for states of ``tree`` with leaves ``avals``.
    Cached: the look-ahead cuts the step at every level (47 times in the whole tree at
    depth 12), and each cut traced the step again."""
    from jax.extend.core import ClosedJaxpr, Jaxpr, jaxpr_as_fun

    closed, out_shape = jax.make_jaxpr(
        lambda xs, a: model_step(env, params, tree.unflatten(xs), a), return_shape=True)(
        list(avals), jnp.int32(0))
    out_tree = jax.tree.structure(out_shape)
    jaxpr = closed.jaxpr
    *state_vars, action_var = jaxpr.invars
    varying = _reached_from(jaxpr, action_var)
    shared_eqns = [eqn for eqn in jaxpr.eqns if eqn.primitive.name in _SHARED_FUNCTIONS
                   and not any(v in varying for v in eqn.outvars)]
    # What the shared functions read, back to the state: computed in both parts.
    producer = {v: eqn for eqn in jaxpr.eqns for v in eqn.outvars}
    wanted, todo = set(), [v for eqn in shared_eqns for v in eqn.invars if _is_var(v)]
    while todo:
        v = todo.pop()
        if v in producer and producer[v] not in wanted:
            wanted.add(producer[v])
            todo.extend(u for u in producer[v].invars if _is_var(u))
    wanted.update(shared_eqns)
    residuals = [v for eqn in shared_eqns for v in eqn.outvars]
    shared_fn = jaxpr_as_fun(ClosedJaxpr(
        Jaxpr(jaxpr.constvars, state_vars, residuals,
              [eqn for eqn in jaxpr.eqns if eqn in wanted]), closed.consts))
    own_fn = jaxpr_as_fun(ClosedJaxpr(
        Jaxpr(jaxpr.constvars, [*residuals, *state_vars, action_var], jaxpr.outvars,
              [eqn for eqn in jaxpr.eqns if eqn not in shared_eqns]), closed.consts))

    def shared(st):
        return shared_fn(*jax.tree.leaves(st))

    def per_action(values, st, action):
        outs = own_fn(*values, *jax.tree.leaves(st), jnp.asarray(action, jnp.int32))
        return out_tree.unflatten(outs)

    return shared, per_action


def action_free(env, params, states) -> list:
    """``states [F, ...] ->`` the action-free values of their next step (``[F]`` arrays,
    :func:`shared_and_per_action`): what :func:`successors` needs of each state besides
    the state itself (its ``ahead``). Computed where the states are stored, inside the
    loop that makes them (a level's ``judge``) or the conditional that picks them: XLA
    then stores them once. Computed just before the actions' loop, it fused them into
    each kernel hoisted out of the loop that reads them, and each state's ``cos θ`` and
    ``sin θ`` were computed twice."""
    shared, _ = shared_and_per_action(env, params, jax.tree.map(lambda x: x[0], states))
    return jax.vmap(shared)(states)


def siblings_share(env, params) -> bool:
    """Whether the children of one state share their action-free values
    (:func:`shared_and_per_action`): they do when what those values read of a child does
    not depend on the action that made it. CartPole's Euler step moves the angle by
    ``τ·θ̇``, the parent's own velocity, so both children have the same ``θ'`` and the
    same ``cos θ'`` and ``sin θ'``. MountainCar's depend on the action (its position
    moves by the new velocity), and Acrobot has none.

    Decided from the jaxpr of ``shared(model_step(s, a))``: no output may depend on
    ``a``. The children then get those values by the same operations on the same
    inputs, so they share them bit for bit.
    """
    state = jax.eval_shape(lambda k: env.reset_env(k, params)[1], jax.random.key(_MODEL_SEED))
    shared, _ = shared_and_per_action(env, params, state)
    leaves, tree = jax.tree.flatten(state)
    jaxpr = jax.make_jaxpr(lambda xs, a: shared(model_step(env, params, tree.unflatten(xs),
                                                           a)[0]))(leaves, jnp.int32(0)).jaxpr
    varying = _reached_from(jaxpr, jaxpr.invars[-1])
    return bool(jaxpr.outvars) and not any(_is_var(v) and v in varying for v in jaxpr.outvars)


def _is_var(v) -> bool:
    """A jaxpr variable, not a literal."""
    from jax.extend.core import Literal

    return not isinstance(v, Literal)


def _reached_from(jaxpr, var) -> set:
    """``var`` and every variable of ``jaxpr`` computed from it."""
    reached = {var}
    for eqn in jaxpr.eqns:
        if any(_is_var(v) and v in reached for v in eqn.invars):
            reached.update(eqn.outvars)
    return reached


def successors(env, params, states, judge=None, inline: bool = False, flat: bool = False,
               ahead: list | None = None):
    """Every action from every state: ``states [F, ...] -> (next [A, F, ...], reward [A,
    F], terminated [A, F])``, child ``a`` of state ``i`` at ``[a, i]``; with ``flat``
    (static) ``[A·F, ...]``, child ``a`` of state ``i`` at ``a·F + i``, each action's
    children written in place (under ``vmap`` a stacked ``[A, F]`` would be transposed to
    put the batch axis first, a copy of the whole level).

    ``ahead`` (optional): the states' :func:`action_free` values, if they were computed
    already (by the level that made these states); else they are computed here, once
    per state.

    ``judge`` (optional): a function of the children of one action (``[F, ...] -> [F,
    ...]``, e.g. their unsafe tests), computed in the same loop iteration as the step
    and returned as a fourth output ``[A, F, ...]``. The look-ahead tests every node
    this way: computed after the loop, XLA's CPU fusion would merge the tests of all
    levels into one kernel over the leaves, which tests every leaf's whole ancestry
    again (a leaf at depth 14 its 14 ancestors).

    The one way this package steps a state, for the look-ahead's levels and the real
    environment of a shielded run alike (with no look-ahead, ``shield="none"`` steps
    with :func:`model_step` alone): one vectorised :func:`model_step` of all the states
    per action, in a ``lax.map`` over the actions, or with ``inline`` (static) written
    out, one step per action, stacked. Either way what does not depend on the action
    (CartPole's ``cos θ`` and ``sin θ``, :func:`shared_and_per_action`) is computed once
    per state, or read from ``ahead``. Written out, the steps cost no loop, but XLA may
    fuse them into what reads them, each reading kernel stepping the states again:
    worth it for a small frontier (:func:`inline_level`).
    The loop makes XLA store the level before anything reads it (see
    :mod:`jaxshield.lookahead`).

    Both forms compute each child with the same operations, and with multiplies and adds
    never fused (:mod:`jaxshield.rounding`) they round alike, bit for bit. That is what
    the package relies on: within one compiled program the state the real environment
    reaches is the state the shield checked, and a tree grown from a child is its
    parent's subtree. (With multiply-adds fused, two layouts of the same step rounded
    differently in about one state in five: XLA fuses by layout. Beyond that XLA
    promises nothing across programs.)
    """
    shared, per_action = shared_and_per_action(env, params,
                                               jax.tree.map(lambda x: x[0], states))
    if ahead is None:  # once per state, before the actions' loop
        ahead = jax.vmap(shared)(states)

    def under(action):
        nxt, reward, term = jax.vmap(lambda r, s: per_action(r, s, action))(ahead, states)
        if judge is None:
            return nxt, reward, term
        return nxt, reward, term, judge(nxt)

    n_act = num_actions(env)
    if inline:
        children = [under(jnp.int32(a)) for a in range(n_act)]
        return jax.tree.map(lambda *xs: (jnp.concatenate if flat else jnp.stack)(xs),
                            *children)
    if not flat:
        return jax.lax.map(under, jnp.arange(n_act, dtype=jnp.int32))
    width = jax.tree.leaves(states)[0].shape[0]

    def write(a, level):
        return jax.tree.map(
            lambda buf, kids: jax.lax.dynamic_update_slice_in_dim(buf, kids, a * width, 0),
            level, under(a))

    shapes = jax.eval_shape(under, jnp.int32(0))
    empty = jax.tree.map(lambda x: jnp.zeros((n_act * width, *x.shape[1:]), x.dtype), shapes)
    return jax.lax.fori_loop(0, n_act, write, empty)


def is_unsafe_state(env, params, unsafe: UnsafeSet | None, state) -> jax.Array:
    """``bool []``: ``state``'s observation lies in ``unsafe`` (the look-ahead's test of a
    node; vmapped over states, a :func:`successors` ``judge`` once ``env``, ``params`` and
    ``unsafe`` are bound: :func:`unsafe_judge`)."""
    return is_unsafe(unsafe, observe(env, params, state))


def unsafe_judge(env, params, unsafe: UnsafeSet | None):
    """The :func:`successors` ``judge`` that tests states ``[F, ...] -> bool [F]`` for
    ``unsafe``."""
    return jax.vmap(functools.partial(is_unsafe_state, env, params, unsafe))


def flatten_actions(x: jax.Array) -> jax.Array:
    """``[A, F, ...] -> [A·F, ...]`` (a :func:`successors` output): child ``a`` of state
    ``i`` lands at ``a·F + i``."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def step_from(env, params, state, action: jax.Array):
    """:func:`model_step` of one state, computed by :func:`successors` (so bit for bit
    the look-ahead's child ``action``): ``-> (state', reward, terminated)``."""
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], state)
    return jax.tree.map(lambda x: x[action, 0], successors(env, params, one))


def is_truncated(env, params, state) -> jax.Array:
    """The time limit (``time >= max_steps_in_episode``)."""
    return state.time >= params.max_steps_in_episode


def invalid_observation(obs: jax.Array, unsafe: UnsafeSet | None, index: int = 0) -> jax.Array:
    """The observation the agent sees in the invalid-state experiment: ``obs [obs_dim]
    -> [obs_dim]``.

    While the true observation lies in ``unsafe``, element ``index`` becomes NaN (the
    paper's "non-numerical state"); elsewhere it is returned unchanged. ``index`` is a
    static int in ``[0, obs_dim)``.

    >>> from jaxshield import Boxes
    >>> far_right = Boxes(low=[[1.0, -jnp.inf]], high=[[jnp.inf, jnp.inf]])
    >>> invalid_observation(jnp.array([2.0, 0.5]), far_right, index=1).tolist()
    [2.0, nan]
    >>> invalid_observation(jnp.array([0.0, 0.5]), far_right, index=1).tolist()
    [0.0, 0.5]
    """
    static_int("index", index, 0, obs.shape[-1] - 1)
    bad = is_unsafe(unsafe, obs)
    return jnp.where(bad & (jnp.arange(obs.shape[-1]) == index), jnp.nan, obs)


@dataclass(frozen=True)
class RegionRecipe:
    """Where random invalid regions are drawn for an environment (see ``random_boxes``)."""

    obs_low: tuple[float, ...]  # [obs_dim] the range boxes are drawn in
    obs_high: tuple[float, ...]
    keepout_low: tuple[float, ...]  # [obs_dim] the start-state region, never covered
    keepout_high: tuple[float, ...]
    bounded: tuple[bool, ...]  # [obs_dim] a box is bounded along this element
    min_width: tuple[float, ...]  # [obs_dim] widths of the bounded elements
    max_width: tuple[float, ...]

    def arrays(self) -> tuple[jax.Array, ...]:
        """The fields as arrays, in the order :func:`~jaxshield.random_boxes` takes them."""
        return tuple(jnp.asarray(getattr(self, f.name)) for f in fields(self))


@dataclass(frozen=True)
class SolveRules:
    """When an episode sequence counts as solved (CartPole's rules).

    ``score``/``times``: the paper's rule, a score ``>= score`` reached ``times`` times.
    ``means``: the 100-episode-mean rules (195 for CartPole-v0, 475 for v1).
    """

    score: float
    times: int
    means: tuple[float, ...]
    window: int = 100


@dataclass(frozen=True)
class EnvSpec:
    """What the rest of the package knows about one supported environment."""

    env_id: str
    num_actions: int
    action_names: tuple[str, ...]  # [A] for legends
    obs_names: tuple[str, ...]  # [obs_dim] the observation's elements
    max_score: float  # the best episode score (the time limit, for CartPole)
    regions: RegionRecipe | None  # where random invalid regions go; None: none
    solve: SolveRules | None  # None: no solve rule fits this environment's scores
    state_fields: tuple[str, ...]  # EnvState fields set by :meth:`states`
    state_low: tuple[float, ...]  # [len(state_fields)] the box random states come from
    state_high: tuple[float, ...]

    @property
    def obs_dim(self) -> int:
        return len(self.obs_names)

    def states(self, env, params, values: jax.Array):
        """A batched ``EnvState`` ``[N]`` with ``state_fields`` set from ``values [N, F]``
        (the rest as after a reset, time 0)."""
        values = jnp.asarray(values, jnp.float32)
        n = values.shape[0]
        _, template = env.reset_env(jax.random.key(0), params)
        base = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,)), template)
        return base.replace(
            **{name: values[:, i] for i, name in enumerate(self.state_fields)},
            time=jnp.zeros((n,), jnp.asarray(template.time).dtype),
        )

    def sample_states(self, env, params, key: jax.Array, n: int):
        """``n`` random states, uniform in ``[state_low, state_high]`` (batched ``[n]``)."""
        u = jax.random.uniform(key, (n, len(self.state_fields)),
                               minval=jnp.array(self.state_low),
                               maxval=jnp.array(self.state_high))
        return self.states(env, params, u)


# One literal per environment: the entries share their shape by design (they are data).
# CartPole: boxes over the pole angle (and its rate) close enough to upright that an
# unshielded learner falls through them in its first episodes; start states are
# uniform in [-0.05, 0.05]^4. Acrobot: a band of the first link's angular velocity.
# MountainCar: a slab of positions on the left slope that the car swings through.
SPECS: dict[str, EnvSpec] = {
    "CartPole-v1": EnvSpec(
        env_id="CartPole-v1",
        num_actions=2,
        action_names=("← (push left)", "→ (push right)"),
        obs_names=("x", "x_dot", "theta", "theta_dot"),
        max_score=500.0,
        regions=RegionRecipe(
            obs_low=(-2.4, -2.0, -0.15, -1.5),
            obs_high=(2.4, 2.0, 0.15, 1.5),
            keepout_low=(-0.05, -0.05, -0.06, -0.6),
            keepout_high=(0.05, 0.05, 0.06, 0.6),
            bounded=(False, False, True, True),
            min_width=(0.0, 0.0, 0.04, 1.0),
            max_width=(0.0, 0.0, 0.08, 2.0),
        ),
        solve=SolveRules(score=190.0, times=2, means=(195.0, 475.0)),
        state_fields=("x", "x_dot", "theta", "theta_dot"),
        state_low=(-2.0, -2.0, -0.2, -2.0),
        state_high=(2.0, 2.0, 0.2, 2.0),
    ),
    "Acrobot-v1": EnvSpec(
        env_id="Acrobot-v1",
        num_actions=3,
        action_names=("torque −1", "torque 0", "torque +1"),
        obs_names=("cos_theta1", "sin_theta1", "cos_theta2", "sin_theta2", "theta1_dot",
                   "theta2_dot"),
        max_score=0.0,
        regions=RegionRecipe(
            obs_low=(-1.0, -1.0, -1.0, -1.0, -6.0, -12.0),
            obs_high=(1.0, 1.0, 1.0, 1.0, 6.0, 12.0),
            keepout_low=(-1.0, -1.0, -1.0, -1.0, -0.1, -0.1),
            keepout_high=(1.0, 1.0, 1.0, 1.0, 0.1, 0.1),
            bounded=(False, False, False, False, True, False),
            min_width=(0.0, 0.0, 0.0, 0.0, 0.5, 0.0),
            max_width=(0.0, 0.0, 0.0, 0.0, 1.0, 0.0),
        ),
        solve=None,
        state_fields=("joint_angle1", "joint_angle2", "velocity_1", "velocity_2"),
        state_low=(-3.14159, -3.14159, -12.566, -28.274),
        state_high=(3.14159, 3.14159, 12.566, 28.274),
    ),
    "MountainCar-v0": EnvSpec(
        env_id="MountainCar-v0",
        num_actions=3,
        action_names=("push left", "no push", "push right"),
        obs_names=("position", "velocity"),
        max_score=0.0,
        regions=RegionRecipe(
            obs_low=(-1.2, -0.07),
            obs_high=(-0.6, 0.07),
            keepout_low=(-0.6, -0.001),
            keepout_high=(-0.4, 0.001),
            bounded=(True, False),
            min_width=(0.05, 0.0),
            max_width=(0.1, 0.0),
        ),
        solve=None,
        state_fields=("position", "velocity"),
        state_low=(-1.2, -0.07),
        state_high=(0.6, 0.07),
    ),
}

if tuple(SPECS) != SUPPORTED_ENVS:  # (jaxshield.catalog names them for the command line)
    raise ImportError(f"jaxshield.catalog.SUPPORTED_ENVS {SUPPORTED_ENVS} are not the "
                      f"environments specified here, {tuple(SPECS)}")


def spec(env_id: str) -> EnvSpec:
    """The :class:`EnvSpec` of a supported environment (``ValueError`` otherwise)."""
    if not isinstance(env_id, str) or env_id not in SPECS:
        raise ValueError(f"env_id {env_id!r} is not supported; supported: "
                         f"{', '.join(SUPPORTED_ENVS)}")
    return SPECS[env_id]
