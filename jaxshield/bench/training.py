"""Benchmark: shielded against unshielded training, per environment step (ratios in one process).

For each preset and seed count it compiles one chunk of training decisions
(``jaxshield.train.make_parts``: ``jit(vmap(run))`` over seeds, as ``jaxshield.run`` does)
for the unshielded DQN and for the backtracking shield at each look-ahead depth, all with
one random invalid region per seed, and times the compiled chunks (compile excluded).
Each call continues from the runner the previous one returned (donated: no call copies
the replay). In each repeat every shielded variant runs once, between two runs of the
unshielded chunk from the same runner (:meth:`_Chunk.trial`: the same work each time),
so all of them are at the same point of training; the shield's cost is the median over
repeats of each shielded run's time over the mean of the two unshielded runs around it
(:func:`jaxshield.bench.bracketed`), which cancels a drift of the machine's speed to
first order, with the quartiles of those ratios as its spread (target: <= 1.2x at depth
8, 32 seeds). Each repeat also times the raw cost of one decision's whole tree for all
the seeds (as many distinct states stepped as one fused step, :class:`_WholeTreeRaw`),
which the shield's share of a decision and the look-ahead's share within it are
measured against, repeat by repeat. The shield's share is a shielded run's time less the
mean of the unshielded runs around it (:func:`jaxshield.bench.bracketed_excess`); the
look-ahead's share is that less the same excess of the shield at depth 0, run in the
same repeats: its bookkeeping (the history, the backtracks, the masks) with no tree,
every action admissible. That run acts as the unshielded one does (nothing keeps it out
of the region), not as the shielded ones. Being differences of whole runs' times, these
shares are noisy; so the look-ahead of each carried run is also timed alone, in a scan
of that run's own decisions (its follows and replants), between two runs of the raw
steps (:class:`_CarriedDecisions`).

It also times one DQN learning call (:func:`jaxshield.train.learn`: the preset's ``G``
batches drawn from the replay, then ``G`` steps of ``td_loss`` with its gradient and the
preset's optimiser) beside the floor: ``G`` bare jitted ``optax.adam`` updates of the same
``QNetwork`` on fixed batches with fixed targets (and, between the two,
``dqn.fit_sequence`` on the same fixed batches: the ``G`` TD steps without the replay
sample). All run as a ``lax.scan`` of many calls so that dispatch is not timed.

    python experiments/bench_train.py [--seeds 1 8 32] [--steps 1000] [--depths 4 8 12]
                                      [--presets paper tuned] [--repeats 3]
                                      [--out results/bench_train.json]

``jaxshield bench`` includes these rows (:func:`training_report`).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxshield import Config, random_boxes, ring
from jaxshield.args import Parser, UsageError, nonnegative_int, path, positive_int
from jaxshield.bench import (
    _bracket_means,
    bracketed,
    bracketed_excess,
    lookahead,
    quartiles,
    script_main,
)
from jaxshield.canopy import REPLANT, canopy_admissible, renew
from jaxshield.config import PRESETS
from jaxshield.dqn import fit_sequence
from jaxshield.envs import make_env, spec
from jaxshield.lookahead import tree_steps
from jaxshield.memory import Transition
from jaxshield.outputs import write_or_rescue
from jaxshield.results import seed_keys
from jaxshield.runner import check_memory, init_runner, make_loop
from jaxshield.train import can_halt, learn, make_parts, way_forward

LEARN_STEPS = 2000  # learning steps per timed scan
RAW_STATES = 1 << 16  # states per timed scan of the whole tree's raw steps (at least 8 sets)


class _Chunk:
    """One compiled chunk of ``steps`` decisions for ``n_seeds`` seeds; each call goes on
    from the runner the last call returned (donated, so no call copies the replay)."""

    def __init__(self, cfg: Config, n_seeds: int, steps: int, reuse_tree: bool = True):
        self.cfg = cfg
        init, run = make_parts(cfg, reuse_tree=reuse_tree)
        self.runner = jax.jit(jax.vmap(init))(seed_keys(np.arange(n_seeds)))
        self.steps, self.clock = steps, 0  # the clock: decisions so far, as `run` takes it
        chunk = jax.jit(jax.vmap(run, in_axes=(0, None, None)), static_argnums=1,
                        donate_argnums=0)
        t0 = time.perf_counter()
        self.fn = chunk.lower(self.runner, steps, np.int32(0)).compile()
        self.compile_s = time.perf_counter() - t0
        self()  # warm-up (first-call allocations)

    def __call__(self):
        self.runner, metrics = self.fn(self.runner, np.int32(self.clock))
        self.clock += self.steps
        return self.runner, metrics

    def trial(self) -> float:
        """Seconds of the chunk the next call will run, from a copy of the runner (made
        before the clock starts): the chunk does not advance, so trials repeat the same
        work."""
        runner = jax.block_until_ready(jax.tree.map(jnp.copy, self.runner))
        return _timed(self.fn, runner, np.int32(self.clock))

    def moves(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The moves of the chunk the next call will run, from a copy of the runner (the
        chunk does not advance): ``(action, done, halted)``, each ``[seeds, steps]``, the
        action ``-1`` where no real step was taken."""
        runner = jax.tree.map(jnp.copy, self.runner)
        _, metrics = self.fn(runner, np.int32(self.clock))
        return tuple(np.asarray(x) for x in (metrics.action, metrics.done, metrics.halted))


def _timed(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


class _WholeTreeRaw:
    """The raw cost of the whole tree's model steps of one decision of ``n_seeds`` seeds
    at ``depth``: ``n_seeds · (2^(n+1) − 2)`` distinct random states stepped as one fused
    step and tested against one region (:func:`jaxshield.bench.lookahead.raw_steps`), one
    set per decision in a ``lax.scan`` (:func:`jaxshield.bench.lookahead.raw_in_scan`), as
    training makes its decisions: no call's dispatch. A call returns seconds per set."""

    def __init__(self, n_seeds: int, depth: int):
        env, params = make_env(lookahead.ENV_ID)
        env_spec = spec(lookahead.ENV_ID)
        self.states_per_set = n_seeds * tree_steps(env.num_actions, depth)
        self.sets = max(RAW_STATES // self.states_per_set, 8)
        k_states, k_actions, k_box = jax.random.split(jax.random.key(0), 3)
        n = self.sets * self.states_per_set
        states = env_spec.sample_states(env, params, k_states, n)
        self.args = (
            jax.tree.map(lambda x: x.reshape(self.sets, self.states_per_set, *x.shape[1:]),
                         states),
            jax.random.randint(k_actions, (self.sets, self.states_per_set), 0,
                               env.num_actions),
            random_boxes(k_box, 1, *env_spec.regions.arrays()),
        )
        self.fn = lookahead.raw_in_scan(lookahead.raw_steps(env, params))
        jax.block_until_ready(self.fn(*self.args))  # compile and warm up

    def __call__(self) -> float:
        return _timed(self.fn, *self.args) / self.sets


class _CarriedDecisions:
    """The look-ahead's own part of one chunk of carried decisions: every seed's tree
    renewed with the chunk's moves and its mask taken, one decision after the other in
    a ``lax.scan``, nothing else of the loop. A call returns seconds per decision (all
    the seeds).

    ``moves`` are a chunk's (:meth:`_Chunk.moves`), ``runner`` the runner it starts
    from: its seeds' carried trees and unsafe sets. A decision renews the trees as the
    training loop does (:func:`jaxshield.canopy.renew` under ``vmap`` over the seeds,
    with the loop's environment and ``keeps`` rule): a seed that took a real step and
    goes on follows its action, one that reset, backtracked or ended its episode
    replants, a halted one keeps its tree. A replant grows the tree of the seed's state
    at the chunk's start (where the loop grows it at the state it moved to: the same
    steps, and a tree's cost does not depend on its root).
    """

    def __init__(self, cfg: Config, runner, moves):
        loop = make_loop(cfg)
        env, params, depth, keeps = loop.env, loop.env_params, cfg.depth, can_halt(cfg)
        action, done, halted = moves
        # Halted before the decision: the runner's flag, then each decision's own.
        before = np.concatenate([np.asarray(runner.halted)[:, None], halted[:, :-1]], 1)
        how = np.asarray(way_forward(cfg, (action >= 0) & ~done, ~before))
        self.decisions = action.shape[1]
        replanting = how == REPLANT
        self.replanting = float(replanting.any(axis=0).mean())  # decisions with a replant
        self.replants = float(replanting.sum(axis=0).mean())  # seeds replanted a decision

        def decisions(canopy, unsafe, roots, moves):
            def decide(canopy, move):
                act, how = move
                grown = jax.vmap(lambda c, u, s, a, h: renew(env, params, c, u, s, a, h,
                                                              depth, keeps=keeps))(
                    canopy, unsafe, roots, act, how)
                return grown, jax.vmap(lambda c: canopy_admissible(c, loop.num_actions))(grown)

            return jax.lax.scan(decide, canopy, moves)[1]

        moves_by_decision = (jnp.asarray(np.maximum(action, 0).T, jnp.int32),
                             jnp.asarray(how.T, jnp.int32))  # [steps, seeds]
        self.fn = jax.jit(decisions)
        # Copies: the chunk donates its runner when it advances.
        self.args = (*jax.tree.map(jnp.copy, (runner.canopy, runner.unsafe, runner.env_state)),
                     moves_by_decision)
        jax.block_until_ready(self.fn(*self.args))  # compile and warm up

    def __call__(self) -> float:
        return _timed(self.fn, *self.args) / self.decisions


def bench_throughput(preset: str, n_seeds: int, steps: int, depths, repeats: int) -> list[dict]:
    """Decisions per second of the unshielded run and of each shielded depth, the tree
    carried from one decision to the next (the default) and grown whole every decision.

    ``ratio_vs_unshielded``: median over repeats of a shielded run's time over the mean
    of the unshielded runs around it (:func:`jaxshield.bench.bracketed`),
    ``ratio_quartiles`` its spread; ``ratio_vs_rebuild`` (carried rows): the same
    median of the carried run's bracketed ratio over the whole-tree run's at the same
    depth; ``whole_tree_raw_us`` (shielded rows with a tree): the median over the same
    repeats of one decision's whole tree of raw steps for all the seeds
    (:class:`_WholeTreeRaw`). The first shielded row is the shield at depth 0: its
    bookkeeping (history, backtracks, masks) with no look-ahead, every action
    admissible.

    ``shield_share_us`` (shielded rows): the median over repeats of the time a run adds
    to the unshielded runs around it, µs per decision of all the seeds
    (:func:`jaxshield.bench.bracketed_excess`); ``lookahead_share_us`` (rows with a
    tree): the median of that less the depth-0 shield's in the same repeat. Each
    ``…_over_raw`` is the median and quartiles, over repeats, of that share over the
    same repeat's raw cost of the whole tree (:func:`reuse_markdown`).

    Those shares are differences of whole runs' times, a few hundred µs in decisions
    of several ms: noisy. So each carried row also times the look-ahead alone
    (:class:`_CarriedDecisions`, with the moves of the first chunk the row times),
    between two runs of the whole tree's raw steps in each repeat: the ``lookahead_alone_…``
    keys and the replant counts (:func:`_alone`, :func:`alone_markdown`).
    """
    base_cfg = Config(preset=preset, shield="none", invalid_regions=1, total_steps=steps)
    variants = [("backtrack", 0, True)] + [("backtrack", d, reuse) for d in depths
                                           for reuse in (True, False)]
    unshielded = _Chunk(base_cfg, n_seeds, steps)
    built = [(name, d, reuse, _Chunk(base_cfg.replace(shield=name, depth=d), n_seeds, steps,
                                     reuse_tree=reuse))
             for name, d, reuse in variants]
    raws = {d: _WholeTreeRaw(n_seeds, d) for d in depths}
    # The look-ahead alone, with the moves of the first chunk the carried runs will time.
    looks = {d: _CarriedDecisions(chunk.cfg, chunk.runner, chunk.moves())
             for _, d, reuse, chunk in built if d and reuse}
    times, baseline = [[] for _ in built], []
    raw_times, look_times, raw_after = ({d: [] for d in depths} for _ in range(3))
    for _ in range(repeats):  # unshielded, variant 1, unshielded, …, variant k, unshielded
        runs = []
        for i, (_, _, _, chunk) in enumerate(built):
            runs.append(unshielded.trial())
            times[i].append(_timed(chunk))
        runs.append(_timed(unshielded))  # the same work as its trials; it advances
        baseline.append(runs)
        for d in depths:  # the whole trees' raw steps around the look-ahead alone
            raw_times[d].append(raws[d]())
            look_times[d].append(looks[d]())
            raw_after[d].append(raws[d]())
    ratios = bracketed(times, baseline)
    added = [[1e6 * e / steps for e in run] for run in bracketed_excess(times, baseline)]
    raw_us = {d: [1e6 * t for t in raw_times[d]] for d in depths}
    all_baseline = [t for runs in baseline for t in runs]
    rows = [{
        "preset": preset, "seeds": n_seeds, "shield": "none", "depth": 0, "reuse_tree": True,
        "tree_steps": 0, "steps_per_second": n_seeds * steps / statistics.median(all_baseline),
        "us_per_decision": 1e6 * statistics.median(all_baseline) / (n_seeds * steps),
        "ratio_vs_unshielded": 1.0, "ratio_quartiles": [1.0, 1.0], "ratio_vs_rebuild": None,
        "compile_s": unshielded.compile_s, "times_s": baseline,
    }]
    for i, (name, d, reuse, chunk) in enumerate(built):
        t = statistics.median(times[i])
        low, mid, high = quartiles(ratios[i])
        rows.append({
            "preset": preset, "seeds": n_seeds, "shield": name, "depth": d,
            "reuse_tree": reuse,
            "tree_steps": tree_steps(spec(base_cfg.env_id).num_actions, d),
            "steps_per_second": n_seeds * steps / t,
            "us_per_decision": 1e6 * t / (n_seeds * steps),
            "ratio_vs_unshielded": mid,
            "ratio_quartiles": [low, high],
            "ratio_vs_rebuild": (statistics.median(
                c / w for c, w in zip(ratios[i], ratios[i + 1], strict=True)) if reuse and d
                else None),
            "compile_s": chunk.compile_s,
            "times_s": times[i],
            "whole_tree_raw_us": statistics.median(raw_us[d]) if d else None,
            "shield_share_us": statistics.median(added[i]),
            **(_shares(added[i], added[0], raw_us[d]) if d else {}),
            **(_alone(looks[d], look_times[d], raw_times[d], raw_after[d])
               if d and reuse else {}),
        })
    return rows


def _alone(look: _CarriedDecisions, times: list[float], before: list[float],
           after: list[float]) -> dict:
    """A carried row's look-ahead timed alone (:class:`_CarriedDecisions`; seconds per
    decision, one per repeat) against the whole tree's raw steps timed just before and
    after it in the same repeat: how often its decisions replant, its µs per decision and
    the raw runs' around it (medians), and its bracketed ratio to the raw cost (median
    and quartiles)."""
    pairs = [[b, a] for b, a in zip(before, after, strict=True)]
    (ratios,), (around,) = bracketed([times], pairs), _bracket_means([times], pairs)
    return {"replanting_decisions": look.replanting, "replants_per_decision": look.replants,
            "lookahead_alone_us": 1e6 * statistics.median(times),
            "lookahead_alone_raw_us": 1e6 * statistics.median(around),
            "lookahead_alone_over_raw": list(quartiles(ratios))}


def _shares(shielded: list[float], bare: list[float], raw: list[float]) -> dict:
    """A shielded row's shares of a decision (µs, all seeds, one value per repeat): the
    look-ahead's (the run's excess less the depth-0 shield's) and both over the raw cost
    of the whole tree in the same repeat; medians, with quartiles for the ratios."""
    look = [s - b for s, b in zip(shielded, bare, strict=True)]

    def over_raw(share):
        return list(quartiles([x / r for x, r in zip(share, raw, strict=True)]))

    return {"lookahead_share_us": statistics.median(look),
            "shield_share_over_raw": over_raw(shielded),
            "lookahead_share_over_raw": over_raw(look)}


# Long because the three timed scans (the loop's learning call, the same without the
# replay sample, a bare Adam step) must share one replay and one set of parameters.
def bench_learn(preset: str, repeats: int) -> dict:
    """One learning call (:func:`jaxshield.train.learn`, ``G = h.gradient_steps`` steps)
    against ``G`` bare adam updates."""
    cfg = Config(preset=preset)
    loop = make_loop(cfg)
    h, net, n_act, obs_dim = loop.h, loop.net, loop.num_actions, spec(cfg.env_id).obs_dim
    k_init, k_data, k_learn = jax.random.split(jax.random.key(0), 3)

    # A replay ring holding 1000 random transitions (capacity as in the preset).
    n = 1000
    kd = jax.random.split(k_data, 4)
    data = Transition(
        obs=jax.random.normal(kd[0], (n, obs_dim)),
        action=jax.random.randint(kd[1], (n,), 0, n_act),
        reward=jnp.ones((n,)), next_obs=jax.random.normal(kd[2], (n, obs_dim)),
        done=jax.random.bernoulli(kd[3], 0.05, (n,)),
    )
    runner = init_runner(loop, k_init)
    replay = jax.lax.fori_loop(
        0, n, lambda i, r: ring.push(r, jax.tree.map(lambda x: x[i], data)), runner.replay
    )
    runner = runner.replace(replay=replay)
    params = runner.params

    def learned(r, k):  # the training loop's learning call
        p, opt_state, loss = learn(loop, r, k)
        return r.replace(params=p, opt_state=opt_state), loss

    g, b = h.gradient_steps, h.batch_size
    # The call's G batches of B, fixed: [G, B, ...].
    fixed = jax.tree.map(lambda x: x[: g * b].reshape(g, b, *x.shape[1:]), data)

    def fitted(r, _):  # the learning call without the replay sample: its G TD steps alone
        target = r.target_params if loop.has_target else None
        p, opt_state, loss = fit_sequence(net.apply, h, loop.tx, r.params, r.opt_state,
                                          target, fixed)
        return r.replace(params=p, opt_state=opt_state), loss

    y = jnp.ones((b,))
    bare_tx = optax.adam(h.lr)

    def bare(carry, _):  # the floor: G adam steps, one per fixed batch, fixed targets
        def one(c, batch):
            p, opt_state = c

            def loss_fn(q):
                qa = jnp.take_along_axis(net.apply(q, batch.obs), batch.action[:, None],
                                         -1)[:, 0]
                return jnp.mean(jnp.square(qa - y))

            loss, grads = jax.value_and_grad(loss_fn)(p)
            updates, opt_state = bare_tx.update(grads, opt_state, p)
            return (optax.apply_updates(p, updates), opt_state), loss

        carry, losses = jax.lax.scan(one, carry, fixed)
        return carry, jnp.mean(losses)

    keys = jax.random.split(k_learn, LEARN_STEPS)
    learn_fn = jax.jit(lambda c: jax.lax.scan(learned, c, keys))
    fixed_fn = jax.jit(lambda c: jax.lax.scan(fitted, c, None, length=LEARN_STEPS))
    bare_fn = jax.jit(lambda c: jax.lax.scan(bare, c, None, length=LEARN_STEPS))
    learn_in = runner
    bare_in = (params, bare_tx.init(params))
    for fn, x in ((learn_fn, learn_in), (fixed_fn, learn_in), (bare_fn, bare_in)):
        jax.block_until_ready(fn(x))
    t_learn, t_fixed, t_bare = [], [], []
    for _ in range(max(repeats, 3)):
        t_learn.append(_timed(learn_fn, learn_in))
        t_fixed.append(_timed(fixed_fn, learn_in))
        t_bare.append(_timed(bare_fn, bare_in))
    us = lambda t: 1e6 * statistics.median(t) / LEARN_STEPS
    return {
        "preset": preset, "batch_size": b, "gradient_steps": g, "hidden": list(h.hidden),
        "double": h.double, "loss": h.loss,
        "learn_us": us(t_learn), "learn_fixed_batch_us": us(t_fixed), "floor_us": us(t_bare),
        "ratio": statistics.median(a / b for a, b in zip(t_learn, t_bare, strict=True)),
    }


def markdown(rows: list[dict], learn: list[dict], depths) -> str:
    head = ["preset", "seeds", "unshielded steps/s"] + [f"depth {d} steps/s (×)" for d in depths]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys = sorted({(r["preset"], r["seeds"]) for r in rows}, key=lambda k: (k[0], k[1]))
    for preset, n in keys:
        mine = {r["depth"]: r for r in _runs(rows, preset, n) if r.get("reuse_tree", True)}
        cells = [preset, str(n), f"{mine[0]['steps_per_second']:,.0f}"]
        cells += [f"{mine[d]['steps_per_second']:,.0f} ({mine[d]['ratio_vs_unshielded']:.2f}×; "
                  f"{mine[d]['ratio_quartiles'][0]:.2f}–{mine[d]['ratio_quartiles'][1]:.2f})"
                  for d in depths]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| preset | batch | steps per call | learning call (µs) "
              "| … on fixed batches (µs) | as many bare adam steps (µs) | call / bare |",
              "|---|---|---|---|---|---|---|"]
    for r in learn:
        lines.append(f"| {r['preset']} | {r['batch_size']} | {r['gradient_steps']} | "
                     f"{r['learn_us']:.1f} | "
                     f"{r['learn_fixed_batch_us']:.1f} | {r['floor_us']:.1f} | "
                     f"{r['ratio']:.2f}× |")
    return "\n".join(lines)


def compile_markdown(rows: list[dict], depths) -> str:
    """Seconds to compile one chunk of training, per preset, seed count and depth: the
    carried tree (the default), the whole tree in brackets."""
    head = ["preset", "seeds", "unshielded s"] + [f"depth {d} s (whole tree)" for d in depths]
    lines = ["| " + " | ".join(head) + " |", "|---|---:|" + "---:|" * (len(head) - 2)]
    for preset, n in sorted({(r["preset"], r["seeds"]) for r in rows}):
        mine = {(r["depth"], r["reuse_tree"]): r["compile_s"] for r in _runs(rows, preset, n)}
        cells = [preset, str(n), f"{mine[0, True]:.1f}"]
        cells += [f"{mine[d, True]:.1f} ({mine[d, False]:.1f})" for d in depths]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _runs(rows: list[dict], preset: str, n_seeds: int) -> list[dict]:
    """The rows of one preset and seed count that the throughput and compile tables show:
    the unshielded run and the shielded runs with a tree (not the depth-0 shield)."""
    return [r for r in rows if r["preset"] == preset and r["seeds"] == n_seeds
            and (r["shield"] == "none" or r["depth"])]


def reuse_markdown(rows: list[dict]) -> str:
    """The carried tree against the whole tree inside training, with the shield's share
    of a carried decision (the time it adds to the unshielded runs around it, all seeds),
    the look-ahead's share within it (that less the depth-0 shield's: the same shield
    with no tree), and both against the raw cost of the whole tree's model steps for
    those seeds (``whole_tree_raw_us``), each paired repeat by repeat: medians, the
    ratios with their quartiles (:func:`bench_throughput`)."""
    lines = ["| preset | seeds | depth | carried steps/s | whole tree steps/s | carried / whole "
             "time | shield's share µs | look-ahead's share µs | whole tree raw µs "
             "| shield's share / raw | look-ahead's share / raw |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if not r["depth"] or not r["reuse_tree"]:
            continue
        whole = next(w for w in rows if w["preset"] == r["preset"] and w["seeds"] == r["seeds"]
                     and w["depth"] == r["depth"] and not w["reuse_tree"])
        shield, look = (f"{mid:.2f} ({low:.2f}–{high:.2f})" for low, mid, high in
                        (r["shield_share_over_raw"], r["lookahead_share_over_raw"]))
        lines.append(f"| {r['preset']} | {r['seeds']} | {r['depth']} | "
                     f"{r['steps_per_second']:,.0f} | {whole['steps_per_second']:,.0f} | "
                     f"{r['ratio_vs_rebuild']:.2f} | {r['shield_share_us']:,.0f} | "
                     f"{r['lookahead_share_us']:,.0f} | {r['whole_tree_raw_us']:,.0f} | "
                     f"{shield} | {look} |")
    return "\n".join(lines)


def alone_markdown(rows: list[dict]) -> str:
    """The look-ahead of the carried rows timed alone (:func:`_alone`): how often a
    decision replants some seed's tree, the seeds replanted per decision, its µs per
    decision of all the seeds against the whole tree's raw steps, and the ratio."""
    lines = ["| preset | seeds | depth | decisions replanting | seeds replanted per decision "
             "| look-ahead µs | whole tree raw µs | look-ahead / raw |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "lookahead_alone_us" not in r:
            continue
        low, mid, high = r["lookahead_alone_over_raw"]
        lines.append(f"| {r['preset']} | {r['seeds']} | {r['depth']} | "
                     f"{r['replanting_decisions']:.2f} | {r['replants_per_decision']:.2f} | "
                     f"{r['lookahead_alone_us']:,.1f} | {r['lookahead_alone_raw_us']:,.1f} | "
                     f"{mid:.2f} ({low:.2f}–{high:.2f}) |")
    return "\n".join(lines)


# A plain DQN with PureJaxRL's CartPole hyperparameters: 120-84 MLP, batch 128, lr 2.5e-4,
# buffer 10 000, learning from 10 000 transitions, one update every 10 steps, a target
# copy every 500, ε linear from 1 to 0.05 over half the run, γ = 0.99, MSE.
def plain_config(steps: int) -> Config:
    """The unshielded loop with the plain DQN's hyperparameters (same learner)."""
    return Config(preset="tuned", shield="none", total_steps=steps, hidden=(120, 84),
                  batch_size=128, lr=2.5e-4, lr_end=2.5e-4, buffer_size=10_000,
                  learning_starts=10_000, train_every=10, target_every=500, double=False,
                  loss="mse", max_grad_norm=math.inf, gamma=0.99, eps_schedule="linear",
                  eps_start=1.0, eps_end=0.05, eps_steps=max(steps // 2, 1))


def plain_dqn(cfg: Config):
    """``(init(key) -> carry, advance(carry, t0, steps))``: a bare DQN scan, written the
    way a plain JAX DQN is (gymnax's auto-resetting ``step``, one replay push, ε-greedy,
    a learning step under ``lax.cond`` every ``train_every``, a target copy): the floor
    for the shield-free training loop. Same network, optimiser, sampling and loss."""
    loop = make_loop(cfg)
    h, env, env_params, net, tx = loop.h, loop.env, loop.env_params, loop.net, loop.tx

    def init(key):
        runner = init_runner(loop, key)
        obs = env.get_obs(runner.env_state, env_params)
        return (runner.params, runner.params, runner.opt_state, runner.env_state, obs,
                runner.replay, runner.key)

    def step(carry, t):
        params, target, opt, state, obs, replay, key = carry
        k_eps, k_act, k_env, k_learn = jax.random.split(jax.random.fold_in(key, t), 4)
        eps = h.eps_start + jnp.minimum(t / h.eps_steps, 1.0) * (h.eps_end - h.eps_start)
        a = jnp.where(jax.random.uniform(k_eps) < eps,
                      jax.random.randint(k_act, (), 0, loop.num_actions),
                      jnp.argmax(net.apply(params, obs))).astype(jnp.int32)
        next_obs, state, r, done, _, _ = env.step(k_env, state, a, env_params)
        replay = ring.push(replay, Transition(obs=obs, action=a, reward=r, next_obs=next_obs,
                                              done=done))

        def learned():
            batch = jax.tree.map(lambda x: x[None], ring.sample(replay, k_learn, h.batch_size))
            p, o, _ = fit_sequence(net.apply, h, tx, params, opt, target, batch)
            return p, o

        # On the schedule once the replay holds learning_starts transitions (t + 1 of them
        # after the push), as PureJaxRL's is_learn_time: t is shared by the seeds, so
        # this is a cond, and no learning step runs before learning starts.
        learn_now = (t % h.train_every == 0) & (t + 1 >= h.learning_starts)
        params, opt = jax.lax.cond(learn_now, learned, lambda: (params, opt))
        target = jax.tree.map(lambda p, q: jnp.where(t % h.target_every == 0, p, q), params,
                              target)
        return (params, target, opt, state, next_obs, replay, key), r

    def advance(carry, t0, steps: int):
        return jax.lax.scan(step, carry, t0 + jnp.arange(steps, dtype=jnp.int32))

    return init, advance


def _between(variant, reference, repeats: int) -> tuple[list, list, list]:
    """``(variant seconds [repeats], reference seconds [repeats + 1], ratios [repeats])``:
    runs ``reference, variant, reference, …, reference`` (each a chunk, :func:`_timed`),
    each variant run's time over the mean of the two reference runs around it
    (:func:`jaxshield.bench.bracketed`)."""
    times, around = [], [_timed(reference)]
    for _ in range(repeats):
        times.append(_timed(variant))
        around.append(_timed(reference))
    return times, around, bracketed([times], [around[r:r + 2] for r in range(repeats)])[0]


class _PlainChunk:
    """One compiled chunk of ``steps`` decisions of :func:`plain_dqn` for ``n_seeds``
    seeds, vmapped; each call goes on from the carry the last call returned (donated)
    and returns the chunk's rewards."""

    def __init__(self, cfg: Config, n_seeds: int, steps: int):
        init, advance = plain_dqn(cfg)
        self.fn = jax.jit(jax.vmap(advance, in_axes=(0, None, None)), static_argnums=2,
                          donate_argnums=0)
        self.carry = jax.jit(jax.vmap(init))(seed_keys(np.arange(n_seeds)))
        self.steps, self.clock = steps, 0

    def __call__(self):
        self.carry, rewards = self.fn(self.carry, np.int32(self.clock), self.steps)
        self.clock += self.steps
        return rewards


def bench_plain(seeds=(1, 8, 32), steps: int = 2000, repeats: int = 11,
                warm: int = 10_000) -> list[dict]:
    """Decisions per second of the shield-free loop against :func:`plain_dqn`, seeds
    vmapped, both past ``warm`` decisions (learning has started). Each run of the loop
    sits between two runs of the plain scan; ``ratio`` is the plain scan's time over the
    loop's (the mean of the two around it, :func:`jaxshield.bench.bracketed`): the median
    over the repeats and ``ratio_quartiles``."""
    cfg = plain_config(warm + steps * (repeats + 2))
    rows = []
    for n in seeds:
        plain = _PlainChunk(cfg, n, steps)
        ours = _Chunk(cfg, n, steps)  # compiled, and one chunk run
        while plain.clock < warm:  # the same chunk length throughout: nothing timed compiles
            plain()
            if ours.clock < warm:
                ours()
        t_ours, t_plain, over = _between(ours, plain, repeats)
        # The loop's time over the plain scan's around it, inverted: above 1, ours is faster.
        low, mid, high = quartiles([1 / x for x in over])
        rows.append({"seeds": n, "plain_per_second": n * steps / statistics.median(t_plain),
                     "ours_per_second": n * steps / statistics.median(t_ours),
                     "ratio": mid, "ratio_quartiles": [low, high]})
    return rows


def bench_learners(seeds=(1, 8, 32), steps: int = 1000, repeats: int = 7,
                   presets=("paper", "batched")) -> list[dict]:
    """Decisions per second of the unshielded loop with each learner (the published
    sequence of 20 single-sample steps, one batch step); ``ratio`` is the first preset's
    time over the second's, each run of the first between two of the second
    (:func:`jaxshield.bench.bracketed`): the median over the repeats and
    ``ratio_quartiles``."""
    rows = []
    for n in seeds:
        first, second = [_Chunk(Config(preset=p, shield="none", invalid_regions=1,
                                       total_steps=steps * (repeats + 2)), n, steps)
                         for p in presets]
        times, around, over = _between(first, second, repeats)
        low, mid, high = quartiles(over)
        rows.append({"seeds": n, f"{presets[0]}_per_second": n * steps / statistics.median(times),
                     f"{presets[1]}_per_second": n * steps / statistics.median(around),
                     "ratio": mid, "ratio_quartiles": [low, high],
                     "compile_s": [first.compile_s, second.compile_s]})
    return rows


def training_report(presets=("paper", "tuned"), seeds=(1, 8, 32), steps: int = 1000,
                    depths=(4, 8, 12), repeats: int = 3) -> tuple[list[dict], list[dict]]:
    """``(throughput rows, learn-step rows)`` for every preset and seed count."""
    rows, learn = [], []
    for preset in presets:
        for n in seeds:
            done = bench_throughput(preset, n, steps, depths, repeats)
            rows += done
            print(f"{preset:6s} {n:3d} seeds: "
                  + ", ".join(f"{r['shield']}/{r['depth']}{'' if r['reuse_tree'] else ' whole'} "
                              f"{r['steps_per_second']:,.0f}/s "
                              f"({r['ratio_vs_unshielded']:.2f}×)" for r in done), flush=True)
        learn.append(bench_learn(preset, repeats))
    return rows, learn


def _parse(argv):
    p = Parser(prog="bench_train", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=positive_int, nargs="+", default=[1, 8, 32],
                   help="seed counts, each run side by side under vmap")
    p.add_argument("--steps", type=positive_int, default=1000,
                   help="decisions per timed chunk")
    p.add_argument("--depths", type=nonnegative_int, nargs="+", default=[4, 8, 12],
                   help="look-ahead depths of the shielded runs")
    p.add_argument("--presets", nargs="+", choices=PRESETS, default=["paper", "tuned"],
                   help="learner presets")
    p.add_argument("--repeats", type=positive_int, default=3,
                   help="timed rounds of every variant")
    p.add_argument("--out", type=path, default="results/bench_train.json",
                   help="the report (JSON)")
    p.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a training benchmark")
    return p.parse_args(argv)


def _check(args) -> None:
    """Every configuration the bench will train, and its seeds' memory, before any runs."""
    for preset in args.presets:
        for depth in args.depths:
            try:
                check_memory(Config(preset=preset, shield="backtrack", depth=depth,
                                    invalid_regions=1, total_steps=args.steps),
                             max(args.seeds))
            except ValueError as e:
                raise UsageError(f"bench_train: error: {e}") from None


def _run(args) -> str:
    start = time.perf_counter()
    rows, learn = training_report(args.presets, args.seeds, args.steps, args.depths,
                                  args.repeats)
    table = markdown(rows, learn, args.depths)
    out = {
        "meta": {
            "jax": jax.__version__, "device": str(jax.devices()[0]),
            "platform": platform.platform(), "cpu_count": os.cpu_count(),
            "steps": args.steps, "repeats": args.repeats, "env_id": Config().env_id,
            "invalid_regions": 1, "wall_s": time.perf_counter() - start,
            "ratio": "median over repeats of a shielded chunk's time over the mean of the "
                     "two unshielded runs around it (the same work each), with quartiles",
        },
        "throughput": rows,
        "depth8_target": {
            "ratio_at_most": 1.2,
            "met": {f"{r['preset']}/{r['seeds']}": r["ratio_vs_unshielded"] <= 1.2
                    for r in rows if r["depth"] == 8 and r["reuse_tree"] and r["seeds"] == 32},
        },
        "learn": learn,
        "markdown": table,
    }
    print(table)
    where = write_or_rescue(args.out, json.dumps(out, indent=2, allow_nan=False), ".json")
    print(f"\nwrote {where} in {time.perf_counter() - start:.0f} s")
    return where


def main(argv=None) -> int:
    """The standalone script (``experiments/bench_train.py``): its ``--out`` is checked
    before any work (:func:`jaxshield.bench.script_main`)."""
    return script_main(_parse, _run, "throughput", "a training benchmark of jaxshield", argv,
                       check=_check)


if __name__ == "__main__":
    import sys

    from jaxshield.interrupts import run_program

    run_program(main, sys.argv[1:])
