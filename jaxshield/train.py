"""Shielded DQN training: one decision per ``lax.scan`` iteration, seeds by ``vmap``.

``make_train(cfg)`` binds the static sizes once and returns ``train(key) -> (runner,
metrics)``, a pure function to ``jit`` and ``vmap`` over keys. One iteration is one
agent decision (DESIGN §2)::

    look-ahead -> mask -> ε-greedy over allowed actions -> real step | backtrack | reset
      -> push on history and replay -> one learning step when due

The keys of iteration ``t`` are ``fold_in(runner.key, t)``, so a run cut into chunks
(:func:`make_parts`) draws exactly the numbers of one long scan.

>>> import jax
>>> from jaxshield import Config, make_train
>>> cfg = Config(preset="paper", shield="backtrack", depth=2, total_steps=50)
>>> runner, metrics = jax.jit(make_train(cfg))(jax.random.key(0))
>>> metrics.reward.shape
(50,)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxshield import ring
from jaxshield.config import Config
from jaxshield.dqn import QNetwork, epsilon, make_optimizer, td_loss
from jaxshield.envs import (
    invalid_observation,
    is_truncated,
    make_env,
    model_step,
    num_actions,
    observe,
    spec,
)
from jaxshield.lookahead import admissible
from jaxshield.safety import Boxes, is_unsafe, random_boxes, union
from jaxshield.shield import Transition, Visit, backtrack, decide


@struct.dataclass
class Runner:
    """Everything one seed's training carries from one decision to the next."""

    params: Any  # Q-network parameters
    target_params: Any  # target network (a copy of params when there is none)
    opt_state: Any
    env_state: Any  # gymnax EnvState of the real environment
    banned: jax.Array  # bool [A], actions banned at the current state
    history: ring.Ring  # of Visit, capacity memory
    replay: ring.Ring  # of Transition, capacity buffer_size
    unsafe: Any  # this seed's unsafe set
    key: jax.Array  # base key; iteration t uses fold_in(key, t)
    t: jax.Array  # int32, decisions made
    updates: jax.Array  # int32, learning steps made
    episode: jax.Array  # int32, episodes finished
    ep_return: jax.Array  # float32, return of the current (surviving) trajectory
    ep_length: jax.Array  # int32, real steps taken this episode (undone ones too)
    ep_backtracks: jax.Array  # int32
    halted: jax.Array  # bool, a violation under on_violation="halt" stopped the run


@struct.dataclass
class StepMetrics:
    """Per-decision outputs of the scan (leading axis: decisions)."""

    action: jax.Array  # int32, action taken in the real env, -1 when none
    reward: jax.Array  # float32, the env's reward of the real step (0 when none)
    done: jax.Array  # bool, an episode ended at this decision
    score: jax.Array  # float32, the episode's return when done, else 0
    length: jax.Array  # int32, the episode's real steps when done, else 0
    violation: jax.Array  # bool, the real step entered the unsafe set
    backtrack: jax.Array  # bool
    reset: jax.Array  # bool, a dead end (or spent backtrack budget) reset the episode
    dead_end: jax.Array  # bool
    intervention: jax.Array  # bool
    halted: jax.Array  # bool, the run is halted after this decision
    loss: jax.Array  # float32, TD loss of this decision's learning step (0 when none)
    epsilon: jax.Array  # float32


def _seed_unsafe(cfg: Config, key: jax.Array, obs_dim: int):
    """The unsafe set of one seed: the fixed ``cfg.unsafe`` plus its random regions."""
    fixed = cfg.unsafe
    if cfg.invalid_regions == 0:
        return fixed if fixed is not None else Boxes.empty(obs_dim)
    regions = random_boxes(key, cfg.invalid_regions, *spec(cfg.env_id).regions.arrays())
    return union(fixed, regions)


def make_parts(cfg: Config) -> tuple[Callable, Callable]:
    """``(init(key) -> Runner, run(runner, steps, clock=None) -> (Runner, StepMetrics))``.

    ``steps`` is static: ``run`` jits once per chunk length. ``train`` is ``run`` of
    ``init`` for ``cfg.total_steps``.

    ``clock``, when given, must equal ``runner.t``: the decisions made so far, one
    scalar for every seed, since the seeds of a run decide in lockstep. Passed
    unbatched under ``vmap`` (``in_axes=None``), it lets the decisions on which no
    learning step can be due (``train_every > 1``) skip that step's computation, not
    only its result; the outputs are the same either way.
    """
    h = cfg.hyper()
    env, params = make_env(cfg.env_id)
    n_act = num_actions(env)
    net = QNetwork(hidden=h.hidden, num_actions=n_act)
    total_updates = max(cfg.total_steps // h.train_every, 1)
    tx = make_optimizer(h, total_updates)
    has_target = h.target_every > 0

    def agent_view(obs, unsafe):
        """What the agent sees (NaN inside U when realised), made finite for the network."""
        seen = invalid_observation(obs, unsafe, cfg.nan_index) if cfg.realise_unsafe else obs
        return jnp.where(jnp.isfinite(seen), seen, 0.0)

    def init(key: jax.Array) -> Runner:
        k_net, k_env, k_regions, k_loop = jax.random.split(key, 4)
        _, env_state = env.reset_env(k_env, params)
        obs = observe(env, params, env_state)
        net_params = net.init(k_net, obs)
        visit = Visit(
            state=env_state, obs=obs, action=jnp.int32(0),
            banned=jnp.zeros((n_act,), bool), replay_pos=jnp.int32(0),
            episode_return=jnp.float32(0),
        )
        transition = Transition(
            obs=obs, action=jnp.int32(0), reward=jnp.float32(0), next_obs=obs,
            done=jnp.zeros((), bool),
        )
        return Runner(
            params=net_params,
            target_params=net_params,
            opt_state=tx.init(net_params),
            env_state=env_state,
            banned=jnp.zeros((n_act,), bool),
            history=ring.init(visit, cfg.memory),
            replay=ring.init(transition, h.buffer_size),
            unsafe=_seed_unsafe(cfg, k_regions, obs.shape[0]),
            key=k_loop,
            t=jnp.int32(0),
            updates=jnp.int32(0),
            episode=jnp.int32(0),
            ep_return=jnp.float32(0),
            ep_length=jnp.int32(0),
            ep_backtracks=jnp.int32(0),
            halted=jnp.zeros((), bool),
        )

    def learn(runner: Runner, key: jax.Array):
        """One TD step on a replay batch: ``-> (params, opt_state, loss)``."""
        batch = ring.sample(runner.replay, key, h.batch_size)
        target = runner.target_params if has_target else jax.lax.stop_gradient(runner.params)
        loss, grads = jax.value_and_grad(
            lambda p: td_loss(net.apply, h, p, target, batch)
        )(runner.params)
        updates, opt_state = tx.update(grads, runner.opt_state, runner.params)
        return optax.apply_updates(runner.params, updates), opt_state, loss

    def decision(runner: Runner, clock: jax.Array | None) -> tuple[Runner, StepMetrics]:
        key = jax.random.fold_in(runner.key, runner.t)
        k_act, k_back, k_reset, k_learn = jax.random.split(key, 4)
        state, unsafe = runner.env_state, runner.unsafe
        active = ~runner.halted  # a halted run stands still: nothing changes but the clock
        obs = observe(env, params, state)
        obs_agent = agent_view(obs, unsafe)
        q = net.apply(runner.params, obs_agent)
        eps = epsilon(h, runner.t, runner.updates)
        if cfg.shield == "none":
            mask = jnp.ones((n_act,), bool)
        else:
            mask = admissible(env, params, state, unsafe, cfg.depth)
        can_back = (runner.history.size >= cfg.thresh) & (
            runner.ep_backtracks < cfg.max_backtracks
        )
        d = decide(cfg.shield, k_act, q, mask, runner.banned, eps, can_back)
        stepped, backed, reset = d.step & active, d.backtrack & active, d.reset & active

        # The real step (taken when `stepped`).
        next_state, env_reward, terminated = model_step(env, params, state, d.action)
        truncated = is_truncated(env, params, next_state)
        next_obs = observe(env, params, next_state)
        violation = stepped & is_unsafe(unsafe, next_obs)
        next_agent = agent_view(next_obs, unsafe)
        fails = terminated | (truncated & h.truncation_is_terminal)
        reward = env_reward
        if h.terminal_reward is not None:
            reward = jnp.where(fails, h.terminal_reward, reward)
        reward = jnp.where(violation, cfg.fail_reward, reward)
        transition = Transition(
            obs=obs_agent, action=d.action, reward=reward.astype(jnp.float32),
            next_obs=next_agent, done=fails | violation,
        )
        visit = Visit(
            state=state, obs=obs_agent, action=d.action, banned=runner.banned,
            replay_pos=runner.replay.pos, episode_return=runner.ep_return,
        )
        halt = violation & (cfg.on_violation == "halt")
        ends = (stepped & (terminated | truncated | violation)) | reset

        # The backtrack (taken when `backed`): only counters move in the buffers.
        back_visit, _, back_history, back_replay, penalty = backtrack(
            k_back, runner.history, runner.replay, cfg.thresh, cfg.fail_reward
        )
        history = _move(runner.history, back_history, backed)
        history = ring.push(history, visit, where=stepped)
        history = history.replace(size=jnp.where(ends, 0, history.size))  # new episode
        replay = _move(runner.replay, back_replay, backed)
        replay = ring.push(
            replay,
            jax.tree.map(lambda p, tr: jnp.where(backed, p, tr), penalty, transition),
            where=stepped | backed,
        )

        _, reset_state = env.reset_env(k_reset, params)
        def choose(cur, stepped_to, backed_to, reset_to):
            moved = jnp.where(backed, backed_to, jnp.where(stepped, stepped_to, cur))
            return jnp.where(ends, reset_to, moved)

        env_state = jax.tree.map(choose, state, next_state, back_visit.state, reset_state)
        no_ban = jnp.zeros((n_act,), bool)
        banned = jnp.where(
            backed, back_visit.banned | (jnp.arange(n_act) == back_visit.action),
            jnp.where(stepped | ends, no_ban, runner.banned),
        )
        ep_return = runner.ep_return + jnp.where(stepped, env_reward, 0.0)
        ep_length = runner.ep_length + stepped.astype(jnp.int32)

        # One learning step when due (the replay changed above; its sample is fresh).
        due = (
            (replay.size >= max(h.learning_starts, h.batch_size))
            & (runner.t % h.train_every == 0)
            & active & ~halt
        )
        def learned():
            new_params, opt_state, loss = learn(runner.replace(replay=replay), k_learn)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(due, a, b), new, old)
            return keep(new_params, runner.params), keep(opt_state, runner.opt_state), loss

        if clock is None or h.train_every == 1:
            new_params, opt_state, loss = learned()
        else:  # `due` is False for every seed off the schedule: skip the whole step
            new_params, opt_state, loss = jax.lax.cond(
                clock % h.train_every == 0, learned,
                lambda: (runner.params, runner.opt_state, jnp.zeros((), jnp.float32)),
            )
        target_params = runner.target_params
        if has_target:
            copy = (runner.t + 1) % h.target_every == 0
            target_params = jax.tree.map(
                lambda p, tp: jnp.where(copy & active, p, tp), new_params, target_params
            )

        new = runner.replace(
            params=new_params,
            target_params=target_params,
            opt_state=opt_state,
            env_state=env_state,
            banned=banned,
            history=history,
            replay=replay,
            t=runner.t + 1,
            updates=runner.updates + due.astype(jnp.int32),
            episode=runner.episode + ends.astype(jnp.int32),
            ep_return=jnp.where(
                ends, 0.0, jnp.where(backed, back_visit.episode_return, ep_return)
            ),
            ep_length=jnp.where(ends, 0, ep_length),
            ep_backtracks=jnp.where(ends, 0, runner.ep_backtracks + backed),
            halted=runner.halted | halt,
        )
        metrics = StepMetrics(
            action=jnp.where(stepped, d.action, -1),
            reward=jnp.where(stepped, env_reward, 0.0),
            done=ends,
            score=jnp.where(ends, ep_return, 0.0),
            length=jnp.where(ends, ep_length, 0),
            violation=violation,
            backtrack=backed,
            reset=reset,
            dead_end=d.dead_end & active,
            intervention=d.intervention & active,
            halted=new.halted,
            loss=jnp.where(due, loss, 0.0),
            epsilon=eps,
        )
        return new, metrics

    def run(runner: Runner, steps: int, clock: jax.Array | int | None = None,
            ) -> tuple[Runner, StepMetrics]:
        clocks = None if clock is None else clock + jnp.arange(steps, dtype=jnp.int32)
        return jax.lax.scan(decision, runner, clocks, length=steps)

    return init, run


def _move(ring_now: ring.Ring, ring_moved: ring.Ring, cond: jax.Array) -> ring.Ring:
    """``ring_moved``'s counters where ``cond``, else ``ring_now`` (storage untouched)."""
    return ring_now.replace(
        pos=jnp.where(cond, ring_moved.pos, ring_now.pos),
        size=jnp.where(cond, ring_moved.size, ring_now.size),
    )


def make_train(cfg: Config) -> Callable[[jax.Array], tuple[Runner, StepMetrics]]:
    """``train(key) -> (runner, metrics)``: the whole run for one seed, pure.

    ``metrics`` fields have a leading axis of ``cfg.total_steps`` decisions. ``jit``
    it, and ``vmap`` it over a batch of keys for many seeds.
    """
    init, run = make_parts(cfg)

    def train(key: jax.Array):
        return run(init(key), cfg.total_steps, clock=0)

    return train
