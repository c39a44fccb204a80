"""Micro-benchmark: the published learning call (20 sequential batch-1 steps) against
one batch-20 step, under ``vmap`` over seeds.

    JAX_PLATFORMS=cpu python experiments/bench_learner.py [--seeds 1 8 32] [--calls 64]
                                                          [--repeats 5] [--capacity 100000]

Both use the published pieces (Glorot-uniform kernels, Keras's MSE over outputs,
Keras's Adam, 20 distinct transitions drawn from a full replay). Each timed program
is one jitted ``lax.scan`` of ``--calls`` learning calls per seed, as in training;
compilation is excluded (one warm-up run), and the best of ``--repeats`` runs is
reported per learning call, with and without the draw from the replay.
"""

from __future__ import annotations

import dataclasses
import sys
import time

from jaxshield.interrupts import loading, run_program

with loading():
    import jax
    import jax.numpy as jnp

    from jaxshield import ring
    from jaxshield.args import Parser, UsageError, positive_int
    from jaxshield.config import PRESET_HYPER
    from jaxshield.dqn import QNetwork, fit_sequence, make_optimizer, sample_batches
    from jaxshield.memory import Transition

PUBLISHED = dataclasses.replace(
    PRESET_HYPER["paper"], batch_size=1, gradient_steps=20, sample_distinct=True,
    learn_on_terminal=False, kernel_init="glorot_uniform", optimizer="keras_adam",
    adam_eps=1e-7, loss="mse_outputs",
)
ONE_BATCH = dataclasses.replace(PUBLISHED, batch_size=20, gradient_steps=1)


def _replay(key, capacity):
    k1, k2, k3 = jax.random.split(key, 3)
    data = Transition(
        obs=jax.random.normal(k1, (capacity, 4)),
        action=jax.random.randint(k2, (capacity,), 0, 2, jnp.int32),
        reward=jnp.ones((capacity,)),
        next_obs=jax.random.normal(k3, (capacity, 4)),
        done=(jnp.arange(capacity) % 25) == 24,
    )
    return ring.Ring(data=data, pos=jnp.int32(capacity), size=jnp.int32(capacity))


def _program(h, calls, with_draw):
    net = QNetwork(hidden=h.hidden, num_actions=2, kernel_init=h.kernel_init)
    tx = make_optimizer(h, calls)

    def one_seed(key, replay, fixed):
        params = net.init(key, jnp.zeros(4))

        def body(carry, k):
            p, s = carry
            batches = sample_batches(h, replay, k) if with_draw else fixed
            p, s, loss = fit_sequence(net.apply, h, tx, p, s, None, batches)
            return (p, s), loss

        (p, _), losses = jax.lax.scan(body, (params, tx.init(params)),
                                      jax.random.split(key, calls))
        return losses.sum() + sum(x.sum() for x in jax.tree.leaves(p))

    return jax.jit(jax.vmap(one_seed))


def _time(fn, args, repeats):
    fn(*args).block_until_ready()  # compile
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = Parser(prog="bench_learner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=positive_int, nargs="+", default=[1, 8, 32],
                    help="seed counts, each run side by side under vmap")
    ap.add_argument("--calls", type=positive_int, default=64,
                    help="learning calls per seed in one timed scan")
    ap.add_argument("--repeats", type=positive_int, default=5,
                    help="timed runs, the best reported")
    ap.add_argument("--capacity", type=positive_int, default=100_000,
                    help="the replay's size, full, drawn from")
    try:
        a = ap.parse_args(argv)
    except UsageError as e:  # one line, exit status 2
        sys.stderr.write(f"{e}\n")
        return 2
    print(f"device: {jax.devices()[0].device_kind}; {a.calls} learning calls per seed "
          f"per run; best of {a.repeats}; µs per learning call (all seeds)")
    print(f"{'seeds':>5} {'draw':>5} {'20 x batch-1':>13} {'1 x batch-20':>13} {'ratio':>6}")
    for n in a.seeds:
        keys = jax.random.split(jax.random.key(0), n)
        replays = jax.vmap(lambda k: _replay(k, a.capacity))(keys)
        for with_draw in (True, False):
            row = []
            for h in (PUBLISHED, ONE_BATCH):
                fixed = jax.vmap(lambda r, k, h=h: sample_batches(h, r, k))(replays, keys)
                fn = _program(h, a.calls, with_draw)
                row.append(_time(fn, (keys, replays, fixed), a.repeats) / a.calls * 1e6)
            print(f"{n:>5} {'yes' if with_draw else 'no':>5} {row[0]:>13.0f} {row[1]:>13.0f} "
                  f"{row[0] / row[1]:>6.2f}", flush=True)
    return 0


if __name__ == "__main__":
    run_program(main, sys.argv[1:])
