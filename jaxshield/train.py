"""Shielded DQN training: one decision per ``lax.scan`` iteration, seeds by ``vmap``.

``make_train(cfg)`` binds the static sizes once and returns ``train(key) -> (runner,
metrics)``, a pure function to ``jit`` and ``vmap`` over keys. One iteration is one
agent decision, composed of the small pure functions below, in this order::

    act: look-ahead -> mask -> shield decision (ε-greedy over the allowed actions)
    real_step: the environment step, the reward stored, the transition and the visit
    remember: push on replay (and history) | rewind both; the next state, bans, episode
    learn (when due) -> copy_target -> the decision's metrics

Each takes the :class:`Loop` (everything static: the config, the resolved
hyperparameters, the environment, the network, the optimiser) and pytrees, and returns
pytrees. The learning call is :func:`learn`; a preset that learns differently changes
that one function. The keys of iteration ``t`` are ``fold_in(runner.key, t)``, so a run
cut into chunks (:func:`make_parts`) draws exactly the numbers of one long scan.

>>> import jax
>>> from jaxshield import Config, make_train
>>> cfg = Config(preset="paper", shield="backtrack", depth=2, total_steps=50)
>>> runner, metrics = jax.jit(make_train(cfg))(jax.random.key(0))
>>> metrics.reward.shape
(50,)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxshield import ring
from jaxshield.canopy import FOLLOW, KEEP, REPLANT, canopy_admissible, renew
from jaxshield.checks import is_one_key, short
from jaxshield.config import Config
from jaxshield.dqn import epsilon, fit_sequence, sample_batches
from jaxshield.envs import (
    invalid_observation,
    is_truncated,
    model_step,
    observe,
    spec,
    step_from,
)
from jaxshield.lookahead import admissible, check_fits
from jaxshield.memory import Transition, Visit, backtrack
from jaxshield.runner import Loop, Runner, StepMetrics, init_runner, make_loop
from jaxshield.safety import is_unsafe
from jaxshield.seedwise import where_some, zeros_of
from jaxshield.shield import Decision, decide

# ------------------------------------------------------------------------------- act


def agent_view(cfg: Config, obs: jax.Array, unsafe: Any) -> jax.Array:
    """What the agent sees (NaN inside U when realised), made finite for the network.

    With nothing unsafe (no fixed set, no random regions) the NaN test is left out.
    """
    realised = cfg.realise_unsafe and (cfg.unsafe is not None or cfg.invalid_regions > 0)
    seen = invalid_observation(obs, unsafe, cfg.nan_index) if realised else obs
    return jnp.where(jnp.isfinite(seen), seen, 0.0)


def act(loop: Loop, runner: Runner, key: jax.Array) -> tuple[Decision, jax.Array, jax.Array]:
    """Look ahead, mask and decide: ``-> (decision, what the agent saw, ε)``."""
    cfg, h = loop.cfg, loop.h
    state, unsafe = runner.env_state, runner.unsafe
    obs_agent = agent_view(cfg, observe(loop.env, loop.env_params, state), unsafe)
    q = loop.net.apply(runner.params, obs_agent)
    eps = epsilon(h, runner.t, runner.updates)
    if cfg.shield == "none":
        mask = jnp.ones((loop.num_actions,), bool)
    elif loop.carries_tree:
        mask = canopy_admissible(runner.canopy, loop.num_actions)
    else:
        mask = admissible(loop.env, loop.env_params, state, unsafe, cfg.depth)
    can_back = (runner.history.size >= cfg.thresh) & (
        runner.episode_backtracks < cfg.max_backtracks
    )
    return decide(cfg.shield, key, q, mask, runner.banned, eps, can_back), obs_agent, eps


# ------------------------------------------------------------------------- real step


class Step(NamedTuple):
    """The real environment step of one decision (computed whether or not it is taken)."""

    state: Any  # EnvState after the step
    env_reward: jax.Array  # float32 [], the environment's reward
    terminated: jax.Array  # bool [], the natural end
    truncated: jax.Array  # bool [], the time limit
    violation: jax.Array  # bool [], the step was taken and entered the unsafe set
    transition: Transition  # what the replay stores for it
    visit: Visit  # what the history stores for the state it left


def real_step(loop: Loop, runner: Runner, obs_agent: jax.Array, d: Decision,
              stepped: jax.Array) -> Step:
    """Step the environment with ``d.action``: the stored reward, transition and visit."""
    cfg, h, env, env_params = loop.cfg, loop.h, loop.env, loop.env_params
    state, unsafe = runner.env_state, runner.unsafe
    if cfg.shield == "none":  # no look-ahead to agree with: the step alone
        next_state, env_reward, terminated = model_step(env, env_params, state, d.action)
    else:
        next_state, env_reward, terminated = step_from(env, env_params, state, d.action)
    truncated = is_truncated(env, env_params, next_state)
    next_obs = observe(env, env_params, next_state)
    violation = stepped & is_unsafe(unsafe, next_obs)
    fails = terminated | (truncated & h.truncation_is_terminal)
    reward = env_reward
    if cfg.reward == "cumulative":  # the episode's return so far, this step included
        reward = runner.episode_return + env_reward
    elif h.terminal_reward is not None:
        reward = jnp.where(fails, h.terminal_reward, reward)
    reward = jnp.where(violation, cfg.fail_reward, reward)
    transition = Transition(
        obs=obs_agent, action=d.action, reward=reward.astype(jnp.float32),
        next_obs=agent_view(cfg, next_obs, unsafe), done=fails | violation,
    )
    visit = Visit(
        state=state, obs=obs_agent, action=d.action, banned=runner.banned,
        replay_pos=runner.replay.pos, episode_return=runner.episode_return,
    )
    return Step(next_state, env_reward, terminated, truncated, violation, transition, visit)


# -------------------------------------------------------------------------- remember


def _move(ring_now: ring.Ring, moved: tuple[jax.Array, jax.Array], cond: jax.Array,
          ) -> ring.Ring:
    """The counters ``moved = (pos, size)`` where ``cond``, else ``ring_now``'s (storage
    untouched)."""
    return ring_now.replace(
        pos=jnp.where(cond, moved[0], ring_now.pos),
        size=jnp.where(cond, moved[1], ring_now.size),
    )


def _backtracked_where(loop: Loop) -> Callable:
    """``(backed, key, history, replay) -> (visit, history counters, replay counters,
    penalty)``: :func:`jaxshield.memory.backtrack` where ``backed``, computed only when
    some seed backtracks (:func:`jaxshield.seedwise.where_some`); zeros elsewhere, which
    :func:`rewind` selects away. A backtrack is rare, and its draw of an age (a
    ``randint``: two ``threefry`` loops per decision) cost every seed every decision.
    The rings' storage stays out of the result: only their counters move.
    """
    cfg = loop.cfg

    def back(key, history, replay):
        visit, _, history, replay, penalty = backtrack(key, history, replay, cfg.thresh,
                                                       cfg.fail_reward)
        return visit, (history.pos, history.size), (replay.pos, replay.size), penalty

    return where_some(back, zeros_of(back))


def _reset_where(loop: Loop) -> Callable:
    """``(ends, key) -> state``: a new episode's first state where ``ends``, zeros
    elsewhere (which :func:`remember` selects away), drawn only when some seed's episode
    ends (:func:`jaxshield.seedwise.where_some`): its ``threefry`` draw cost every seed
    every decision."""
    def reset(key):
        return loop.env.reset_env(key, loop.env_params)[1]

    return where_some(reset, zeros_of(reset))


def rewind(loop: Loop, runner: Runner, step: Step, stepped: jax.Array, backed: jax.Array,
           ends: jax.Array, key: jax.Array) -> tuple[ring.Ring, ring.Ring, Any]:
    """The rings after this decision in ``backtrack`` mode, and the visit returned to.

    A backtrack (when ``backed``) only moves the rings' counters and pushes its penalty
    transition; a real step pushes its visit and transition; an episode end empties the
    history. ``-> (history, replay, visit returned to)``.
    """
    back_visit, back_history, back_replay, penalty = _backtracked_where(loop)(
        backed, key, runner.history, runner.replay)
    history = _move(runner.history, back_history, backed)
    history = ring.push(history, step.visit, where=stepped)
    history = history.replace(size=jnp.where(ends, 0, history.size))  # new episode
    replay = _move(runner.replay, back_replay, backed)
    replay = ring.push(
        replay,
        jax.tree.map(lambda p, tr: jnp.where(backed, p, tr), penalty, step.transition),
        where=stepped | backed,
    )
    return history, replay, back_visit


def remember(loop: Loop, runner: Runner, step: Step, stepped: jax.Array, backed: jax.Array,
             ends: jax.Array, keys: tuple[jax.Array, jax.Array],
             ) -> tuple[Runner, tuple[jax.Array, jax.Array]]:
    """Push (or backtrack); then the next state, bans and episode counters.

    ``keys``: ``(backtrack key, reset key)``. Returns the runner with the new rings,
    ``env_state``, ``banned`` and ``episode_*`` fields (nothing else changes), and the
    episode's return and length counted up to and including this decision's step.
    Only the ``backtrack`` mode keeps a history: the other modes never touch it, and
    never compute a backtrack (their ``backed`` is always false).
    """
    k_back, k_reset = keys
    n_act = loop.num_actions
    reset_state = _reset_where(loop)(ends, k_reset)
    episode_return = runner.episode_return + jnp.where(stepped, step.env_reward, 0.0)
    episode_length = runner.episode_length + stepped.astype(jnp.int32)
    no_ban = jnp.zeros((n_act,), bool)
    if loop.cfg.shield != "backtrack":
        replay = ring.push(runner.replay, step.transition, where=stepped)
        moved = jax.tree.map(lambda to, cur: jnp.where(stepped, to, cur), step.state,
                             runner.env_state)
        return runner.replace(
            env_state=jax.tree.map(lambda r, m: jnp.where(ends, r, m), reset_state, moved),
            banned=jnp.where(stepped | ends, no_ban, runner.banned), replay=replay,
            episode_return=jnp.where(ends, 0.0, episode_return),
            episode_length=jnp.where(ends, 0, episode_length),
        ), (episode_return, episode_length)

    history, replay, back = rewind(loop, runner, step, stepped, backed, ends, k_back)

    def choose(cur, stepped_to, backed_to, reset_to):
        moved = jnp.where(backed, backed_to, jnp.where(stepped, stepped_to, cur))
        return jnp.where(ends, reset_to, moved)

    return runner.replace(
        env_state=jax.tree.map(choose, runner.env_state, step.state, back.state, reset_state),
        banned=jnp.where(backed, back.banned | (jnp.arange(n_act) == back.action),
                         jnp.where(stepped | ends, no_ban, runner.banned)),
        history=history, replay=replay,
        episode_return=jnp.where(
            ends, 0.0, jnp.where(backed, back.episode_return, episode_return)
        ),
        episode_length=jnp.where(ends, 0, episode_length),
        episode_backtracks=jnp.where(ends, 0, runner.episode_backtracks + backed),
    ), (episode_return, episode_length)


# ----------------------------------------------------------------------------- learn


def learn(loop: Loop, runner: Runner, key: jax.Array) -> tuple[Any, Any, jax.Array]:
    """One learning call, ``-> (params, opt_state, loss)``: the preset's
    ``gradient_steps`` batches drawn from the replay (:func:`jaxshield.dqn.sample_batches`)
    and fitted one after the other (:func:`jaxshield.dqn.fit_sequence`; a seed learns
    alike alone and beside others)."""
    h = loop.h
    batches = sample_batches(h, runner.replay, key)
    target = runner.target_params if loop.has_target else None
    return fit_sequence(loop.net.apply, h, loop.tx, runner.params, runner.opt_state, target,
                        batches)


def _unchanged(runner: Runner) -> tuple[Any, Any, jax.Array]:
    """A decision without learning: the parameters and optimiser state as they are, loss 0."""
    return runner.params, runner.opt_state, jnp.zeros((), jnp.float32)


def _learned_where_due(loop: Loop) -> Callable:
    """``(due, runner, key) -> (params, opt_state, loss)``: :func:`learn` where ``due``,
    else the parameters unchanged (and loss 0), computed only when some seed is due
    (:func:`jaxshield.seedwise.where_some`): under ``vmap`` over seeds, decisions on
    which no seed learns (all halted, the replay still filling, an episode's last step
    everywhere) skip the learning call.
    """
    return where_some(lambda runner, key: learn(loop, runner, key),
                      lambda runner, key: _unchanged(runner))


def learn_when_due(loop: Loop, runner: Runner, due: jax.Array, key: jax.Array,
                   clock: jax.Array | None) -> tuple[Any, Any, jax.Array]:
    """:func:`learn` where ``due``, else the parameters unchanged (and loss 0).

    The call is computed only on decisions where some seed is due
    (:func:`_learned_where_due`). With ``clock`` (the decisions made so far, one scalar
    shared by every seed) and ``train_every > 1``, a ``lax.cond`` on the schedule skips
    it on the decisions where no seed can be due without looking at the seeds.
    """
    h = loop.h

    def learned():
        return _learned_where_due(loop)(due, runner, key)

    if clock is None or h.train_every == 1:
        return learned()
    return jax.lax.cond(clock % h.train_every == 0, learned, lambda: _unchanged(runner))


def copy_target(loop: Loop, runner: Runner, params: Any, active: jax.Array) -> Any:
    """The target network after this decision: a hard copy every ``target_every``."""
    if not loop.has_target:
        return runner.target_params
    copy = (runner.t + 1) % loop.h.target_every == 0
    return jax.tree.map(lambda p, tp: jnp.where(copy & active, p, tp), params,
                        runner.target_params)


# ------------------------------------------------------------------------ look ahead


def can_halt(cfg: Config) -> bool:
    """Whether a run of ``cfg`` can halt: a violation stops it (``on_violation="halt"``)."""
    return cfg.on_violation == "halt"


def way_forward(cfg: Config, followed: jax.Array, active: jax.Array) -> jax.Array:
    """How each carried tree moves on (:func:`jaxshield.canopy.renew`'s ``how``):
    :data:`~jaxshield.canopy.FOLLOW` where the real step was taken and the episode goes
    on (``followed``), :data:`~jaxshield.canopy.REPLANT` elsewhere, and, in a run that
    can halt, :data:`~jaxshield.canopy.KEEP` where the run was halted (``~active``)."""
    how = jnp.where(followed, FOLLOW, REPLANT)
    if can_halt(cfg):
        how = jnp.where(active, how, KEEP)
    return how


def look_ahead(loop: Loop, runner: Runner, moved: Runner, d: Decision, followed: jax.Array,
               active: jax.Array) -> Any:
    """The carried look-ahead of the next decision's state (``moved.env_state``).

    ``followed``: the real step was taken and the episode goes on, so the new state is
    the old one's child ``d.action`` and the tree only grows one level; a halted run
    keeps its tree; any other move (a reset, a backtrack, a new episode) replants it
    (:func:`jaxshield.canopy.renew`). ``None`` when the loop carries no tree.
    """
    if not loop.carries_tree:
        return runner.canopy
    return renew(loop.env, loop.env_params, runner.canopy, runner.unsafe, moved.env_state,
                 d.action, way_forward(loop.cfg, followed, active), loop.cfg.depth,
                 keeps=can_halt(loop.cfg))


# -------------------------------------------------------------------------- decision


def decision(loop: Loop, runner: Runner, clock: jax.Array | None,
             ) -> tuple[Runner, StepMetrics]:
    """One agent decision (module doc): ``runner -> (runner after it, its metrics)``."""
    cfg, h = loop.cfg, loop.h
    key = jax.random.fold_in(runner.key, runner.t)
    k_act, k_back, k_reset, k_learn = jax.random.split(key, 4)
    # A halted run stands still: nothing changes but the clock. Only a run that can
    # halt tests it (the others never select between a moved and a still runner).
    active = ~runner.halted if can_halt(cfg) else jnp.ones((), bool)
    d, obs_agent, eps = act(loop, runner, k_act)
    stepped, backed, reset = d.step & active, d.backtrack & active, d.reset & active
    step = real_step(loop, runner, obs_agent, d, stepped)
    halt = step.violation & can_halt(cfg)
    ends = (stepped & (step.terminated | step.truncated | step.violation)) | reset
    moved, (episode_return, episode_length) = remember(
        loop, runner, step, stepped, backed, ends, (k_back, k_reset))

    # One learning call when due (the replay changed above; its sample is fresh).
    drawn = h.batch_size * (h.gradient_steps if h.sample_distinct else 1)  # distinct ones
    due = (
        (moved.replay.size >= max(h.learning_starts, drawn))
        & (runner.t % h.train_every == 0)
        & active & ~halt
    )
    if not h.learn_on_terminal:  # the published learner: per real step not ending the
        due = due & stepped & ~ends  # episode (none on a backtrack, which takes no step)
    params, opt_state, loss = learn_when_due(
        loop, runner.replace(replay=moved.replay), due, k_learn, clock)
    new = moved.replace(
        canopy=look_ahead(loop, runner, moved, d, stepped & ~ends, active),
        params=params, target_params=copy_target(loop, runner, params, active),
        opt_state=opt_state, t=runner.t + 1, updates=runner.updates + due.astype(jnp.int32),
        episode=runner.episode + ends.astype(jnp.int32), halted=runner.halted | halt,
    )
    metrics = StepMetrics(
        action=jnp.where(stepped, d.action, -1),
        reward=jnp.where(stepped, step.env_reward, 0.0),
        done=ends,
        episode_return=jnp.where(ends, episode_return, 0.0),
        episode_length=jnp.where(ends, episode_length, 0),
        violation=step.violation, backtrack=backed, reset=reset,
        dead_end=d.dead_end & active, intervention=d.intervention & active,
        halted=new.halted, loss=jnp.where(due, loss, 0.0), epsilon=eps,
    )
    return new, metrics


# ----------------------------------------------------------------------------- parts


class Parts(NamedTuple):
    """A training run as two pure functions (see :func:`make_parts`)."""

    init: Callable[[jax.Array], Runner]
    advance: Callable[..., tuple[Runner, StepMetrics]]


def make_parts(cfg: Config, reuse_tree: bool = True) -> Parts:
    """``Parts(init(key) -> Runner, advance(runner, decisions, clock=None))``.

    ``advance`` scans ``decisions`` (static: it jits once per chunk length) decisions
    and returns ``(runner, metrics)`` with a leading metrics axis of ``decisions``.
    ``make_train``'s ``train`` is ``advance(init(key), cfg.total_steps, clock=0)``.

    ``clock``, when given, must equal ``runner.t``: the decisions made so far, one
    scalar for every seed, since the seeds of a run decide in lockstep. Passed
    unbatched under ``vmap`` (``in_axes=None``), it lets the decisions on which no
    learning call can be due (``train_every > 1``) skip its computation, not only its
    result; the outputs are the same either way.
    """
    loop = make_loop(cfg, reuse_tree)
    if cfg.shield != "none":
        check_fits(loop.num_actions, spec(cfg.env_id).obs_dim, cfg.depth,
                   carried=loop.carries_tree)

    def advance(runner: Runner, decisions: int, clock: jax.Array | int | None = None,
                ) -> tuple[Runner, StepMetrics]:
        clocks = None if clock is None else clock + jnp.arange(decisions, dtype=jnp.int32)
        return jax.lax.scan(lambda r, c: decision(loop, r, c), runner, clocks,
                            length=decisions)

    return Parts(lambda key: init_runner(loop, key), advance)


def make_train(cfg: Config, reuse_tree: bool = True,
               ) -> Callable[[jax.Array], tuple[Runner, StepMetrics]]:
    """``train(key) -> (runner, metrics)``: the whole run for one seed, pure.

    ``metrics`` fields have a leading axis of ``cfg.total_steps`` decisions. ``jit``
    it, and ``vmap`` it over a batch of keys for many seeds. ``reuse_tree``: carry the
    look-ahead from one decision to the next (the default) or grow it whole at every
    decision; the two runs are bit-identical (:func:`jaxshield.runner.make_loop`).

    ``key`` is one PRNG key; every ``metrics`` field is ``[cfg.total_steps]`` (``[S,
    total_steps]`` under ``vmap`` over ``S`` keys). Traced without compiling or
    training, the shapes alone:

    >>> import jax
    >>> train = make_train(Config(preset="batched", depth=4, total_steps=40))
    >>> runner, metrics = jax.eval_shape(train, jax.random.key(0))
    >>> metrics.action.shape, metrics.violation.dtype, runner.history.capacity
    ((40,), dtype('bool'), 32)
    """
    if not isinstance(cfg, Config):
        raise TypeError(f"cfg={cfg!r} is invalid: make_train takes a jaxshield.Config "
                        f"(got {type(cfg).__name__})")
    init, advance = make_parts(cfg, reuse_tree)

    def train(key: jax.Array) -> tuple[Runner, StepMetrics]:
        if not is_one_key(key):  # its shape and dtype are known even under vmap
            raise ValueError(f"key={short(key)} is invalid: train takes one PRNG key "
                             "(jax.random.key(seed)); for several seeds, jax.vmap(train) "
                             "over jax.random.split(key, n) or a stack of keys")
        return advance(init(key), cfg.total_steps, clock=0)

    return train
