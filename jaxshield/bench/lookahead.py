"""Benchmark: the look-ahead decision against the raw cost of its model steps (as a ratio).

For each depth ``n`` it times one jitted ``jaxshield.admissible`` decision (CartPole-v1,
random boxes from the CartPole region recipe), unbatched and ``vmap``-ped over 32 roots,
beside the raw cost of the same work done flat: one jitted ``vmap`` of ``model_step`` over
``2**(n+1) - 2`` distinct random states (times 32 for the batch) followed by the unsafe
check of every resulting observation. The ratio ``look-ahead / raw`` is the overhead of
the tree's layout; it is measured in one process, never asserted as a timed test.

A call pays its dispatch (about 15–40 µs here, more for more arguments and for a larger
program, a conditional's untaken branch included), which a decision inside training
does not. So one root is also timed as training runs it: :data:`BATCH` decisions in one
``lax.scan`` (:func:`whole_in_scan`, :func:`carried_in_scan`, the carried tree passed
from one decision to the next), against a scan over as many sets of distinct states
(:func:`raw_in_scan`), per decision (the ``scan_*`` keys).

    python experiments/bench_lookahead.py [--depths 4 6 8 10 12 14] [--repeats 30]
                                          [--out results/bench_lookahead.json]

Beside the timings, what the compiled programs run, whatever the machine's speed: the
kernels one call launches and the sines and cosines it evaluates, the tree's against its
raw steps' (:mod:`jaxshield.bench.compiled`; the ``kernels`` and ``trig`` keys).

``jaxshield bench`` includes these rows (:func:`lookahead_rows`).
"""

from __future__ import annotations

import json
import os
import statistics
import time

import jax
import jax.numpy as jnp

import jaxshield
from jaxshield.args import Parser, UsageError, path, positive_int
from jaxshield.bench import bracketed, machine, quartiles, script_main, with_quartiles
from jaxshield.bench.compiled import evaluated, launches
from jaxshield.canopy import FOLLOW, canopy_admissible, plant, renew
from jaxshield.envs import DEFAULT_ENV, model_step, observe, spec
from jaxshield.lookahead import check_fits
from jaxshield.outputs import write_or_rescue
from jaxshield.safety import is_unsafe

ENV_ID = DEFAULT_ENV
BATCH = 32
NUM_BOXES = 4


def _calls_per_repeat(fn, args, min_repeat_s: float) -> int:
    """Warm ``fn`` up (compile) and pick how many calls one timed repeat makes."""
    jax.block_until_ready(fn(*args))
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    once = max(time.perf_counter() - t0, 1e-7)
    return max(1, int(min_repeat_s / once))


def _time_pair(f, f_args, g, g_args, repeats: int, min_repeat_s: float = 2e-3):
    """Median seconds per call of ``f`` and of ``g``, and the quartiles of their ratio.

    Repeats run ``g, f, g, f, …, g``: each repeat of ``f`` sits between two of ``g``, and
    its ratio is its time over their mean (:func:`jaxshield.bench.bracketed`), so load
    from other processes on the machine lands on both alike.
    """
    nf = _calls_per_repeat(f, f_args, min_repeat_s)
    ng = _calls_per_repeat(g, g_args, min_repeat_s)

    def one(fn, args, number):
        t0 = time.perf_counter()
        for _ in range(number):
            out = fn(*args)
        jax.block_until_ready(out)
        return (time.perf_counter() - t0) / number

    tf, tg = [], [one(g, g_args, ng)]
    for _ in range(repeats):
        tf.append(one(f, f_args, nf))
        tg.append(one(g, g_args, ng))
    (ratios,) = bracketed([tf], [[tg[r], tg[r + 1]] for r in range(repeats)])
    return statistics.median(tf), statistics.median(tg), quartiles(ratios)


def _boxes(key, k: int):
    return jaxshield.random_boxes(key, k, *spec(ENV_ID).regions.arrays())


def _random_states(env, params, key, n: int):
    """``n`` distinct random states (the environment spec's sampler)."""
    return spec(ENV_ID).sample_states(env, params, key, n)


def whole_in_scan(env, params, depth: int):
    """``(roots [K, ...], unsafe) -> bool [K, A]``: the whole tree's masks of ``K`` roots,
    one decision after the other in a ``lax.scan`` (jitted)."""
    def masks(roots, unsafe):
        def decide(_, root):
            return None, jaxshield.admissible(env, params, root, unsafe, depth)
        return jax.lax.scan(decide, None, roots)[1]

    return jax.jit(masks)


def carried_in_scan(env, params, depth: int):
    """``(canopy, actions [K], unsafe, root, how) -> bool [K, A]``: ``K`` decisions of
    the carried tree in a ``lax.scan`` (jitted), as the training loop makes them: each
    renews the last one's canopy (:func:`jaxshield.canopy.renew`, ``keeps=False``) with
    its action and ``how`` (``root`` for a replant), then takes its mask. With ``how``
    :data:`jaxshield.canopy.FOLLOW`, mask ``k`` is the whole tree's at the state the
    actions ``0 … k`` reach from the canopy's root."""
    def masks(canopy, actions, unsafe, root, how):
        def decide(canopy, action):
            grown = renew(env, params, canopy, unsafe, root, action, how, depth, keeps=False)
            return grown, canopy_admissible(grown, env.num_actions)
        return jax.lax.scan(decide, canopy, actions)[1]

    return jax.jit(masks)


def raw_steps(env, params):
    """``(states [n, ...], actions [n], unsafe) -> (bad [n], terminated [n])``: one fused
    model step of ``n`` distinct states, each with its own action, and the unsafe test of
    every next observation: the raw cost a look-ahead is measured against (unjitted)."""
    def raw(states, actions, unsafe):
        nxt, _, term = jax.vmap(lambda s, a: model_step(env, params, s, a))(states, actions)
        obs = jax.vmap(lambda s: observe(env, params, s))(nxt)
        bad = jax.vmap(lambda o: is_unsafe(unsafe, o))(obs)
        return bad, term

    return raw


def raw_in_scan(raw):
    """``raw(states [n, ...], actions [n], unsafe) -> (bad [n], terminated [n])`` over
    ``K`` sets one after the other in a ``lax.scan`` (jitted): ``states [K, n, ...]``,
    ``actions [K, n]``."""
    def steps(states, actions, unsafe):
        return jax.lax.scan(lambda _, x: (None, raw(*x, unsafe)), None, (states, actions))[1]

    return jax.jit(steps)


def bench_depth(env, params, depth: int, repeats: int, key, carried: bool = True,
                scanned: bool = True) -> dict:
    """The whole tree's decision at ``depth`` (1 and :data:`BATCH` roots) against the raw
    cost of its steps, its compile seconds and, with ``carried``, the carried tree's
    decision (the ``regrow_*`` keys) against the raw cost of its new level. With
    ``scanned``, one root's decisions also inside a scan (module doc; the ``scan_*``
    and ``regrow_scan_*`` keys), per decision."""
    k_root, k_box, k_raw, k_rawb, k_act = jax.random.split(key, 5)
    boxes = _boxes(k_box, NUM_BOXES)
    roots = jax.vmap(lambda k: env.reset_env(k, params)[1])(jax.random.split(k_root, BATCH))
    root = jax.tree.map(lambda x: x[0], roots)

    decide1 = jax.jit(lambda s, u: jaxshield.admissible(env, params, s, u, depth))
    decideb = jax.jit(jax.vmap(lambda s, u: jaxshield.admissible(env, params, s, u, depth),
                               in_axes=(0, None)))

    raw = raw_steps(env, params)
    raw_scanned = raw_in_scan(raw)
    raw = jax.jit(raw)
    compile_s, hlo1 = _compiled(decide1, root, boxes)
    compile_batch_s, hlob = _compiled(decideb, roots, boxes)
    steps = jaxshield.tree_steps(env.num_actions, depth)
    states1 = _random_states(env, params, k_raw, steps)
    statesb = _random_states(env, params, k_rawb, steps * BATCH)
    acts1 = jax.random.randint(k_act, (steps,), 0, env.num_actions)
    actsb = jax.random.randint(k_act, (steps * BATCH,), 0, env.num_actions)
    counted = {**_counts("", hlo1), **_counts("raw_", _compiled(raw, states1, acts1, boxes)[1]),
               **_counts("batch_", hlob),
               **_counts("batch_raw_", _compiled(raw, statesb, actsb, boxes)[1])}

    t1, r1, q1 = _time_pair(decide1, (root, boxes), raw, (states1, acts1, boxes), repeats)
    tb, rb, qb = _time_pair(decideb, (roots, boxes), raw, (statesb, actsb, boxes), repeats)
    row = {
        "depth": depth,
        "steps": steps,
        "us_per_decision": t1 * 1e6,
        "raw_us": r1 * 1e6,
        "ratio": q1[1],
        "ratio_quartiles": [q1[0], q1[2]],
        "batch": BATCH,
        "batch_us": tb * 1e6,
        "batch_us_per_root": tb * 1e6 / BATCH,
        "batch_raw_us": rb * 1e6,
        "batch_ratio": qb[1],
        "batch_ratio_quartiles": [qb[0], qb[2]],
        "raw_steps_per_s": steps / r1,
        "batch_raw_steps_per_s": steps * BATCH / rb,
        "compile_s": compile_s,
        "compile_batch_s": compile_batch_s,
        **counted,
    }
    # BATCH sets of ``steps`` distinct states: the batch's, one set per decision.
    per_decision = lambda tree, n: jax.tree.map(  # noqa: E731
        lambda x: x[:BATCH * n].reshape(BATCH, n, *x.shape[1:]), tree)
    if scanned:
        row.update(_per_decision_keys("scan", _time_pair(
            whole_in_scan(env, params, depth), (roots, boxes), raw_scanned,
            (per_decision(statesb, steps), per_decision(actsb, steps), boxes), repeats)))
    if not carried:
        return row

    # The carried tree's decision as the training loop makes it: its renewal (follow one
    # action, grow the new deepest level; the replant's conditional on a traced ``how``,
    # never taken here) and the mask. It returns the mask and a sum over the new states
    # (which the training loop keeps), not the states themselves: a call's dispatch
    # costs per output buffer.
    def regrow(canopy, action, unsafe, start, how):
        grown = renew(env, params, canopy, unsafe, start, action, how, depth, keeps=False)
        kept = sum(jnp.sum(x) for x in jax.tree.leaves(grown))
        return canopy_admissible(grown, env.num_actions), kept

    leaves = env.num_actions**depth
    canopy1 = jax.jit(lambda s, u: plant(env, params, s, u, depth))(root, boxes)
    canopyb = jax.jit(jax.vmap(lambda s, u: plant(env, params, s, u, depth),
                               in_axes=(0, None)))(roots, boxes)
    regrow1 = jax.jit(regrow)
    regrowb = jax.jit(jax.vmap(regrow, in_axes=(0, 0, None, 0, 0)))
    acts = jax.random.randint(k_act, (BATCH,), 0, env.num_actions)
    follows = jnp.full((BATCH,), FOLLOW, jnp.int32)
    first = lambda tree, n: jax.tree.map(lambda x: x[:n], tree)  # noqa: E731
    g1, gr1, gq1 = _time_pair(regrow1, (canopy1, acts[0], boxes, root, follows[0]), raw,
                              (first(states1, leaves), acts1[:leaves], boxes), repeats)
    gb, grb, gqb = _time_pair(regrowb, (canopyb, acts, boxes, roots, follows), raw,
                              (first(statesb, leaves * BATCH), actsb[:leaves * BATCH],
                               boxes), repeats)
    if scanned:
        row.update(_per_decision_keys("regrow_scan", _time_pair(
            carried_in_scan(env, params, depth), (canopy1, acts, boxes, root, follows[0]),
            raw_scanned, (per_decision(statesb, leaves), per_decision(actsb, leaves), boxes),
            repeats)))
    return {
        **row,
        "regrow_steps": leaves,
        "regrow_us": g1 * 1e6,
        "regrow_raw_us": gr1 * 1e6,
        "regrow_ratio": gq1[1],
        "regrow_ratio_quartiles": [gq1[0], gq1[2]],
        "regrow_batch_us": gb * 1e6,
        "regrow_batch_raw_us": grb * 1e6,
        "regrow_batch_ratio": gqb[1],
        "regrow_batch_ratio_quartiles": [gqb[0], gqb[2]],
    }


def _per_decision_keys(prefix: str, timed) -> dict:
    """A scanned pair's :func:`_time_pair` result as row keys, per decision (one scan
    makes :data:`BATCH` of them): ``{prefix}_us``, ``{prefix}_raw_us``, ``{prefix}_ratio``
    and its quartiles."""
    scanned, raw, (low, ratio, high) = timed
    return {f"{prefix}_us": scanned * 1e6 / BATCH, f"{prefix}_raw_us": raw * 1e6 / BATCH,
            f"{prefix}_ratio": ratio, f"{prefix}_ratio_quartiles": [low, high]}


def _compiled(fn, *args) -> tuple[float, str]:
    """Seconds to trace and compile ``fn`` for ``args`` (each depth is a new program), and
    the compiled program's HLO text."""
    t0 = time.perf_counter()
    program = fn.lower(*args).compile()
    return time.perf_counter() - t0, program.as_text()


def _counts(prefix: str, hlo: str) -> dict:
    """What a compiled decision runs, whatever the machine's speed: its kernels per call
    and the sines and cosines it evaluates (:mod:`jaxshield.bench.compiled`), as the row
    keys ``{prefix}kernels`` and ``{prefix}trig``."""
    return {f"{prefix}kernels": launches(hlo),
            f"{prefix}trig": evaluated(hlo, "sine") + evaluated(hlo, "cosine")}


def _targets(rows) -> dict:
    """The look-ahead's targets: within 1.2x of its raw cost unbatched and 1.3x for the
    batch of roots at every depth measured, and depth 14 under 0.35 ms unbatched."""
    out = {}
    if rows:
        worst = max(r["ratio"] for r in rows)
        out["worst_ratio"] = {"max": 1.2, "got": worst, "met": worst <= 1.2}
        worst_batch = max(r["batch_ratio"] for r in rows)
        out["worst_batch_ratio"] = {"max": 1.3, "got": worst_batch, "met": worst_batch <= 1.3}
    by_depth = {r["depth"]: r for r in rows}
    if 14 in by_depth:
        got = by_depth[14]["us_per_decision"]
        out["depth14_us"] = {"max": 350.0, "got": got, "met": got < 350.0}
    return out


def lookahead_rows(depths=(4, 6, 8, 10, 12, 14), repeats: int = 30,
                   carried: bool = True, scanned: bool = True) -> list[dict]:
    """One row per depth (see :func:`bench_depth`; without ``carried``, the whole
    tree's columns alone; without ``scanned``, no decisions in a scan)."""
    env, params = jaxshield.make_env(ENV_ID)
    key = jax.random.key(0)
    rows = []
    for depth in depths:
        key, sub = jax.random.split(key)
        rows.append(bench_depth(env, params, depth, repeats, sub, carried, scanned))
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| depth | steps | µs/decision | raw µs | ratio | batch-32 µs | µs/root "
             "| batch raw µs | batch ratio | compile s (1 / 32 roots) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['depth']} | {r['steps']} | {r['us_per_decision']:.1f} | {r['raw_us']:.1f} "
            f"| {with_quartiles(r, 'ratio')} | {r['batch_us']:.1f} | {r['batch_us_per_root']:.2f} "
            f"| {r['batch_raw_us']:.1f} | {with_quartiles(r, 'batch_ratio')} "
            f"| {r['compile_s']:.2f} / {r['compile_batch_s']:.2f} |"
        )
    return "\n".join(lines)


def counts_markdown(rows: list[dict]) -> str:
    """The kernels one call of a decision runs and the sines and cosines it evaluates,
    the whole tree's against its raw steps', for one root and for the batch."""
    lines = ["| depth | steps | kernels | raw kernels | sin + cos | raw sin + cos "
             f"| {BATCH} roots: kernels | raw kernels | sin + cos | raw sin + cos |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['depth']} | {r['steps']} | {r['kernels']} | {r['raw_kernels']} "
            f"| {r['trig']:,} | {r['raw_trig']:,} | {r['batch_kernels']} "
            f"| {r['batch_raw_kernels']} | {r['batch_trig']:,} | {r['batch_raw_trig']:,} |"
        )
    return "\n".join(lines)


def regrow_markdown(rows: list[dict]) -> str:
    """The carried tree's decision (follow, grow one level, mask) against the raw cost
    of its ``A**n`` model steps and against the whole tree's decision."""
    lines = ["| depth | new steps | µs (1 root) | raw µs | ratio | whole tree / carried "
             "| batch-32 µs | batch raw µs | batch ratio | whole tree / carried (32) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['depth']} | {r['regrow_steps']} | {r['regrow_us']:.1f} "
            f"| {r['regrow_raw_us']:.1f} | {with_quartiles(r, 'regrow_ratio')} "
            f"| {r['us_per_decision'] / r['regrow_us']:.2f} | {r['regrow_batch_us']:.1f} "
            f"| {r['regrow_batch_raw_us']:.1f} | {with_quartiles(r, 'regrow_batch_ratio')} "
            f"| {r['batch_us'] / r['regrow_batch_us']:.2f} |"
        )
    return "\n".join(lines)


def scan_markdown(rows: list[dict]) -> str:
    """One root's decisions inside a scan (per decision): the whole tree and the carried
    tree against the raw cost of their steps, and the carried decision against the
    whole tree's raw cost."""
    lines = ["| depth | whole tree µs | raw µs | ratio | carried µs | raw µs (A^n steps) "
             "| ratio | carried / whole tree's raw |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['depth']} | {r['scan_us']:.1f} | {r['scan_raw_us']:.1f} "
            f"| {with_quartiles(r, 'scan_ratio')} | {r['regrow_scan_us']:.1f} "
            f"| {r['regrow_scan_raw_us']:.1f} | {with_quartiles(r, 'regrow_scan_ratio')} "
            f"| {r['regrow_scan_us'] / r['scan_raw_us']:.2f} |"
        )
    return "\n".join(lines)


def _parse(argv):
    ap = Parser(prog="bench_lookahead", description=__doc__.split("\n\n")[0])
    ap.add_argument("--depths", type=positive_int, nargs="+", default=[4, 6, 8, 10, 12, 14],
                    help="look-ahead depths")
    ap.add_argument("--repeats", type=positive_int, default=30,
                    help="timed repeats of every pair")
    ap.add_argument("--out", type=path, default="results/bench_lookahead.json",
                    help="the report (JSON)")
    ap.add_argument("--force", action="store_true",
                    help="replace --out even if it is not a look-ahead benchmark")
    return ap.parse_args(argv)


def _check(args) -> None:
    """Every depth's trees (``BATCH`` roots at once) fit in memory, before any runs."""
    env = spec(ENV_ID)
    for depth in args.depths:
        try:
            check_fits(env.num_actions, env.obs_dim, depth, trees=BATCH, carried=True)
        except ValueError as e:
            raise UsageError(f"bench_lookahead: error: {e}") from None


def _run(args) -> str:
    rows = lookahead_rows(args.depths, args.repeats)
    result = {
        "env": ENV_ID,
        "num_boxes": NUM_BOXES,
        "repeats": args.repeats,
        "machine": {**machine(), "load_average": list(os.getloadavg())},
        "depths": {str(r["depth"]): r for r in rows},
        "targets": _targets(rows),
    }
    where = write_or_rescue(str(args.out), json.dumps(result, indent=2), ".json")

    m = result["machine"]
    print(f"look-ahead benchmark, {ENV_ID}, jax {m['jax']}, {m['device']}, "
          f"{m['cpu_count']} CPUs (load {m['load_average'][0]:.1f}); median of "
          f"{args.repeats} interleaved repeats; ratio = median (quartiles) of each "
          "repeat's time over the mean of the raw repeats around it")
    print()
    print(markdown(rows))
    print()
    print(counts_markdown(rows))
    print()
    print(regrow_markdown(rows))
    print()
    print(scan_markdown(rows))
    for name, t in result["targets"].items():
        print(f"target {name}: {t['got']:.2f} (limit {t['max']}) {'met' if t['met'] else 'MISSED'}")
    print(f"\nwritten to {where}")
    return where


def main(argv=None) -> int:
    """The standalone script (``experiments/bench_lookahead.py``): its ``--out`` is
    checked before any work (:func:`jaxshield.bench.script_main`)."""
    return script_main(_parse, _run, "depths", "a look-ahead benchmark of jaxshield", argv,
                       check=_check)


if __name__ == "__main__":
    import sys

    from jaxshield.interrupts import run_program

    run_program(main, sys.argv[1:])
