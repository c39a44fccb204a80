"""The benchmarks' estimators: bracketed ratios, their spread, and the run order."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxshield import Config
from jaxshield.bench import bracketed, quartiles, training
from jaxshield.checkpoint import host_array


def test_a_bracket_cancels_a_linear_drift_of_the_machine():
    # The machine slows linearly over time: run j takes (1 + 0.1 j) times its work.
    # Two variants costing 2x and 3x the baseline, run B V1 B V2 B per repeat.
    speed = lambda j: 1 + 0.1 * j  # noqa: E731
    repeats, k = 3, 2
    baseline, variants = [], [[] for _ in range(k)]
    j = 0
    for _ in range(repeats):
        runs = []
        for i in range(k):
            runs.append(speed(j))
            variants[i].append((2.0, 3.0)[i] * speed(j + 1))
            j += 2
        runs.append(speed(j))
        j += 1
        baseline.append(runs)
    got = bracketed(variants, baseline)
    assert np.allclose(got, [[2.0] * repeats, [3.0] * repeats])
    # Against the baseline run before it alone, the drift would show.
    assert variants[1][0] / baseline[0][1] > 3.1


def test_bracketed_by_hand():
    assert bracketed([[2.0, 3.0], [4.0, 9.0]], [[1.0, 1.0, 3.0], [3.0, 1.0, 3.0]]) == [
        [2.0, 1.5], [2.0, 4.5]]
    with pytest.raises(ValueError):  # one baseline bracket per repeat
        bracketed([[2.0, 3.0]], [[1.0, 1.0]])


def test_quartiles_by_hand():
    assert quartiles([5.0, 1.0, 4.0, 2.0, 3.0]) == (2.0, 3.0, 4.0)
    assert quartiles([1.0, 2.0]) == (1.25, 1.5, 1.75)
    assert quartiles([7.0]) == (7.0, 7.0, 7.0)


def test_the_throughput_bench_brackets_every_shielded_run_at_the_same_point(monkeypatch):
    log = []

    class FakeChunk:
        def __init__(self, cfg, n_seeds, steps, reuse_tree=True):
            self.cfg, self.runner = cfg, None
            self.name = ("none" if cfg.shield == "none" else
                         f"{cfg.shield}{cfg.depth}{'' if reuse_tree else 'w'}")
            self.cost = (1.0 if self.name == "none" else 1.5 if not cfg.depth
                         else 2.0 if reuse_tree else 3.0)
            self.clock, self.steps, self.compile_s = 0, steps, 0.0

        # The machine slows down from repeat to repeat (1, 2, 3× at clocks 0, 10, 20).
        def __call__(self):
            log.append((self.name, self.clock))
            self.clock += self.steps
            return self.cost * self.clock / self.steps

        def trial(self):
            log.append((self.name + " trial", self.clock))
            return self.cost * (self.clock / self.steps + 1)

        def moves(self):
            log.append((self.name + " moves", self.clock))
            return self.name

    class FakeRaw:
        def __init__(self, n_seeds, depth):
            # Before and after the look-ahead alone in each repeat.
            self.depth, self.times = depth, iter([4e-6, 4e-6, 1e-6, 3e-6, 2e-6, 2e-6])

        def __call__(self):
            log.append((f"raw{self.depth}", None))
            return next(self.times)

    class FakeLook:
        replanting, replants = 0.25, 0.5

        def __init__(self, cfg, runner, moves):
            assert (cfg.depth, moves) == (4, "backtrack4")  # the carried run's own moves
            self.times = iter([2e-6, 1e-6, 3e-6])

        def __call__(self):
            log.append(("look4", None))
            return next(self.times)

    monkeypatch.setattr(training, "_Chunk", FakeChunk)
    monkeypatch.setattr(training, "_WholeTreeRaw", FakeRaw)
    monkeypatch.setattr(training, "_CarriedDecisions", FakeLook)
    monkeypatch.setattr(training, "_timed", lambda chunk: chunk())
    rows = training.bench_throughput("tuned", 2, 10, depths=(4,), repeats=3)
    assert log == [("backtrack4 moves", 0)] + [run for clock in (0, 10, 20) for run in (
        ("none trial", clock), ("backtrack0", clock), ("none trial", clock),
        ("backtrack4", clock), ("none trial", clock), ("backtrack4w", clock),
        ("none", clock), ("raw4", None), ("look4", None), ("raw4", None))]
    by = {(r["shield"], r["depth"], r["reuse_tree"]): r for r in rows}
    assert len(by) == len(rows) == 4
    assert by["backtrack", 0, True]["ratio_vs_unshielded"] == 1.5
    assert by["backtrack", 0, True]["whole_tree_raw_us"] is None
    assert by["backtrack", 0, True]["ratio_vs_rebuild"] is None
    # The depth-0 shield adds (1.5 - 1)·f s per 10 decisions: 5e4·f µs, its median 1e5.
    assert by["backtrack", 0, True]["shield_share_us"] == pytest.approx(1e5)
    by = {(r["depth"], r["reuse_tree"]): r for r in rows if r["shield"] == "none" or r["depth"]}
    assert by[4, True]["ratio_vs_unshielded"] == 2.0
    assert by[4, False]["ratio_vs_unshielded"] == 3.0
    assert by[4, True]["ratio_vs_rebuild"] == pytest.approx(2 / 3)
    assert by[4, True]["ratio_quartiles"] == [2.0, 2.0]
    assert by[0, True]["steps_per_second"] == 10.0  # 20 decisions over the median 2 s
    # The raw cost is the median of the repeats' (µs), on both rows of the depth.
    assert by[4, True]["whole_tree_raw_us"] == by[4, False]["whole_tree_raw_us"] == 2.0
    # The shield's share in repeat r (slowed f = 1, 2, 3): (2 - 1)·f s per 10 decisions,
    # 1e5·f µs, its median 2e5; over that repeat's raw 4, 1, 2 µs: 25,000, 200,000,
    # 150,000. The look-ahead's: (2 - 1.5)·f s, 5e4·f µs; over raw 12,500, 100,000,
    # 75,000. (Medians of the shares over the median raw would give 1e5 and 5e4.)
    assert by[4, True]["shield_share_over_raw"] == [87500.0, 150000.0, 175000.0]
    assert by[4, True]["lookahead_share_over_raw"] == [43750.0, 75000.0, 87500.0]
    # The look-ahead alone (2, 1, 3 µs) over the raw runs around it (4, 2, 2 µs).
    assert by[4, True]["lookahead_alone_over_raw"] == [0.5, 0.5, 1.0]
    assert by[4, True]["lookahead_alone_us"] == pytest.approx(2.0)
    assert by[4, True]["lookahead_alone_raw_us"] == pytest.approx(2.0)
    assert by[4, True]["replanting_decisions"] == 0.25
    assert "lookahead_alone_us" not in by[4, False]
    (line,) = training.alone_markdown(rows).splitlines()[2:]
    assert line == "| tuned | 2 | 4 | 0.25 | 0.50 | 2.0 | 2.0 | 0.50 (0.50–1.00) |"
    (line,) = [ln for ln in training.reuse_markdown(rows).splitlines() if ln.startswith("| tuned")]
    assert line.split(" | ")[-5:] == ["200,000", "100,000", "2", "150000.00 (87500.00–175000.00)",
                                      "75000.00 (43750.00–87500.00) |"]
    # The throughput and compile tables show the unshielded run, not the depth-0 shield.
    table = training.markdown(rows, [], (4,)).splitlines()[2]
    assert table.startswith("| tuned | 2 | 10 | 5 (2.00×")
    compiled = training.compile_markdown(rows, (4,)).splitlines()[2]
    assert compiled == "| tuned | 2 | 0.0 | 0.0 (0.0) |"


def test_the_whole_trees_raw_steps_are_as_many_distinct_states_as_its_seeds_trees():
    """One set per decision: ``seeds · (2^(n+1) − 2)`` states, all distinct, at least 8
    sets in a scan; a call is a positive time per set."""
    raw = training._WholeTreeRaw(3, 2)
    assert raw.states_per_set == 3 * 6
    assert raw.sets == training.RAW_STATES // 18
    states, actions, boxes = raw.args
    assert states.x.shape == actions.shape == (raw.sets, 18)
    rows = np.stack([np.asarray(v).ravel() for v in (states.x, states.x_dot, states.theta,
                                                       states.theta_dot)], axis=1)
    assert len(np.unique(rows, axis=0)) == rows.shape[0]
    assert 0 < raw() < 1e-2
    assert training._WholeTreeRaw(32, 12).sets == 8


def test_a_trial_repeats_the_next_chunk_without_advancing_it():
    cfg = Config(preset="tuned", shield="backtrack", depth=2, invalid_regions=1,
                 total_steps=40)
    chunk = training._Chunk(cfg, 2, 20)
    before = [host_array(x) for x in jax.tree.leaves(chunk.runner)]
    clock = chunk.clock
    assert chunk.trial() > 0
    assert chunk.clock == clock
    after = [host_array(x) for x in jax.tree.leaves(chunk.runner)]
    assert all(np.array_equal(a, b) for a, b in zip(before, after, strict=True))
    chunk()  # the runner was not donated by the trial
    assert chunk.clock == clock + 20


def test_the_look_ahead_alone_renews_each_tree_with_its_runs_moves():
    """:class:`_CarriedDecisions` replays a chunk's moves (:meth:`_Chunk.moves`, which
    does not advance the chunk): its masks are the whole tree's at the states gymnax's
    own step reaches from each seed's start along the actions taken, and at the start
    state again after each replant (its stand-in root)."""
    from jaxshield import admissible, make_env

    cfg = Config(preset="tuned", shield="backtrack", depth=2, invalid_regions=1,
                 total_steps=200)
    chunk = training._Chunk(cfg, 2, 60)
    start, clock = jax.tree.map(jnp.copy, chunk.runner), chunk.clock
    action, done, halted = moves = chunk.moves()
    assert chunk.clock == clock and action.shape == done.shape == halted.shape == (2, 60)
    _, metrics = chunk()  # the chunk the moves describe
    assert np.array_equal(action, host_array(metrics.action))
    assert np.array_equal(done, host_array(metrics.done))

    look = training._CarriedDecisions(cfg, start, moves)
    masks = host_array(look.fn(*look.args))  # [decisions, seeds, A]
    followed = (action >= 0) & ~done
    assert followed.any() and (~followed).any()  # both follows and replants happen
    assert look.decisions == 60
    assert look.replanting == pytest.approx((~followed).any(axis=0).mean())
    assert look.replants == pytest.approx((~followed).sum(axis=0).mean())
    env, params = make_env(cfg.env_id)
    for seed in range(2):
        first = jax.tree.map(lambda x: x[seed], start.env_state)  # noqa: B023
        unsafe = jax.tree.map(lambda x: x[seed], start.unsafe)  # noqa: B023
        state = first
        for k in range(60):
            if followed[seed, k]:
                _, state, _, _, _ = env.step_env(jax.random.key(0), state,
                                                 int(action[seed, k]), params)
            else:
                state = first
            want = admissible(env, params, state, unsafe, cfg.depth)
            assert np.array_equal(masks[k, seed], host_array(want)), (seed, k)


def test_the_thread_tables_rows_skip_the_carried_tree(monkeypatch):
    """Without ``carried`` a look-ahead row has the whole tree's columns (what the
    threads table shows) and times nothing of the carried tree; with it, both, the
    carried decision made by the training loop's renewal (a run that cannot halt)."""
    from jaxshield.bench import lookahead

    planted, renewed = [], []
    real_plant, real_renew = lookahead.plant, lookahead.renew
    monkeypatch.setattr(lookahead, "plant", lambda *a: planted.append(a) or real_plant(*a))
    monkeypatch.setattr(lookahead, "renew",
                        lambda *a, **k: renewed.append(k) or real_renew(*a, **k))
    (whole,) = lookahead.lookahead_rows(depths=(2,), repeats=1, carried=False,
                                        scanned=False)
    assert not planted and not any(k.startswith(("regrow", "scan")) for k in whole)
    for key in ("us_per_decision", "raw_us", "ratio", "batch_us", "batch_raw_us",
                "batch_ratio"):
        assert whole[key] > 0
    # The raw steps evaluate a sine and a cosine per step at least, in a few kernels; the
    # tree (its levels' kernels) runs more of them.
    assert whole["raw_trig"] >= 2 * whole["steps"] and whole["trig"] > 0
    assert whole["kernels"] > whole["raw_kernels"] >= 1
    assert whole["batch_raw_trig"] >= 2 * whole["steps"] * lookahead.BATCH
    assert "| 2 | 6 |" in lookahead.counts_markdown([whole])
    (both,) = lookahead.lookahead_rows(depths=(2,), repeats=1)
    assert planted and both.keys() >= whole.keys() | {"regrow_us", "regrow_ratio"}
    assert renewed and all(k == {"keeps": False} for k in renewed)
    for key in ("scan_us", "scan_raw_us", "regrow_scan_us", "regrow_scan_raw_us"):
        assert both[key] > 0
    assert "| 2 |" in lookahead.scan_markdown([both])


def test_launches_counts_kernels_loops_and_the_costlier_branch():
    """Hand-written HLO: two kernels at the top, a loop of 3 trips whose body runs one
    kernel and calls a computation of one more, a conditional whose branches run 1 and 2:
    2 + 3 · 2 + 2 = 10. Parameters, tuples and the loop's condition run none."""
    from jaxshield.bench.compiled import launches

    hlo = """HloModule m, entry_computation_layout={(f32[4]{0})->f32[4]{0}}

%inner (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %s = f32[4]{0} sort(%p), dimensions={0}
}

%bd (b: (s32[], f32[4])) -> (s32[], f32[4]) {
  %b = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%b), index=0
  %x = f32[4]{0} get-tuple-element(%b), index=1
  %f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused
  %c = f32[4]{0} call(%f), to_apply=%inner
  ROOT %t = (s32[], f32[4]{0}) tuple(%i, %c)
}

%cd (c: (s32[], f32[4])) -> pred[] {
  %c = (s32[], f32[4]{0}) parameter(0)
  ROOT %lt = pred[] fusion(%c), kind=kLoop, calls=%fused_lt
}

%one (o: f32[4]) -> f32[4] {
  %o = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(%o)
}

%two (w: f32[4]) -> f32[4] {
  %w = f32[4]{0} parameter(0)
  %e = f32[4]{0} exponential(%w)
  ROOT %l = f32[4]{0} log(%e)
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %k = s32[] constant(0)
  %a = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_a
  %q = pred[] fusion(%a), kind=kLoop, calls=%fused_q
  %i = (s32[], f32[4]{0}) tuple(%k, %a)
  %w = (s32[], f32[4]) while(%i), condition=%cd, body=%bd, backend_config={"known_trip_count":{"n":"3"}}
  %r = f32[4]{0} get-tuple-element(%w), index=1
  ROOT %out = f32[4]{0} conditional(%q, %r, %r), branch_computations={%one, %two}
}
"""  # noqa: E501 (one instruction per line, as XLA prints it)
    assert launches(hlo) == 10


def test_the_decisions_in_a_scan_are_the_whole_trees_at_the_states_reached():
    """The scanned carried tree follows each action from the last decision's tree: its
    masks are the whole tree's at the states the actions reach (stepped one by one here,
    from gymnax's own step). The scanned whole tree's are its roots' masks, in order."""
    from jaxshield import Boxes, admissible, make_env
    from jaxshield.bench import lookahead
    from jaxshield.canopy import FOLLOW, plant

    env, params = make_env("CartPole-v1")
    unsafe = Boxes(low=jnp.array([[-jnp.inf, -jnp.inf, 0.05, -jnp.inf]]),  # pole right
                   high=jnp.full((1, 4), jnp.inf))
    depth = 3
    _, root = env.reset_env(jax.random.key(0), params)
    actions = jnp.array([0, 0, 0, 1, 1, 1, 1, 1, 0, 0], jnp.int32)
    canopy = plant(env, params, root, unsafe, depth)
    got = lookahead.carried_in_scan(env, params, depth)(canopy, actions, unsafe, root,
                                                        jnp.int32(FOLLOW))
    reached, state = [], root
    for a in actions:
        _, state, _, _, _ = env.step_env(jax.random.key(1), state, a, params)
        reached.append(state)
    want = [admissible(env, params, s, unsafe, depth) for s in reached]
    assert np.array_equal(np.asarray(got), np.stack(want))
    assert len({tuple(m.tolist()) for m in want}) > 1  # the masks differ along the way
    roots = jax.tree.map(lambda *xs: jnp.stack(xs), *reached)
    whole = lookahead.whole_in_scan(env, params, depth)(roots, unsafe)
    assert np.array_equal(np.asarray(whole), np.stack(want))


@pytest.mark.parametrize("script, argv, says", [
    ("training", ["--presets", "paper", "foo"], "invalid choice: 'foo'"),
    ("training", ["--seeds", "0"], "--seeds: expected a positive integer, got 0"),
    ("training", ["--steps", "x"], "--steps: expected a positive integer"),
    ("training", ["--depths", "-1"], "--depths: expected an integer >= 0, got -1"),
    ("training", ["--depths", "4", "40"], "depth=40 is invalid"),
    ("training", ["--repeats", "0"], "--repeats: expected a positive integer, got 0"),
    ("lookahead", ["--depths", "0"], "--depths: expected a positive integer, got 0"),
    ("lookahead", ["--depths", "4", "40"], "depth=40 is invalid"),
    ("lookahead", ["--repeats", "0"], "--repeats: expected a positive integer, got 0"),
])
def test_a_standalone_bench_refuses_bad_arguments_before_any_work(script, argv, says,
                                                                   tmp_path, monkeypatch,
                                                                   capsys):
    """A bad count, preset or depth (one whose trees cannot fit, for every preset and the
    largest seed count) is one line and exit status 2 before any benchmark runs, not a
    traceback after the first ones."""
    import importlib

    module = importlib.import_module(f"jaxshield.bench.{script}")
    ran = []
    monkeypatch.setattr(module, "_run", lambda args: ran.append(args.out) or str(args.out))
    assert module.main([*argv, "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
    assert not ran and not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("script", ["lookahead", "training"])
def test_a_standalone_bench_refuses_a_users_file_before_any_work(script, tmp_path,
                                                                  monkeypatch, capsys):
    """``experiments/bench_lookahead.py`` and ``bench_train.py`` check ``--out`` first: a
    file that is not their report stays as it was, with one line and exit status 2 and
    no benchmark run; their own earlier report is replaced; ``--force`` replaces any."""
    import importlib

    from jaxshield import bench

    module = importlib.import_module(f"jaxshield.bench.{script}")
    ran, afresh = [], []
    monkeypatch.setattr(module, "_run", lambda args: ran.append(args.out) or str(args.out))
    # A run compiles afresh, whatever cache the environment names (not timed loads).
    monkeypatch.setattr(bench, "compile_afresh", lambda: afresh.append(len(ran)))
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}')
    assert module.main(["--out", str(notes)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists and is not a" in err[0] and "--force" in err[0]
    assert notes.read_text() == '{"mine": 1}' and not ran
    assert module.main(["--out", str(notes), "--force"]) == 0 and len(ran) == 1
    key = {"lookahead": "depths", "training": "throughput"}[script]
    report = tmp_path / "report.json"
    report.write_text(f'{{"{key}": []}}')
    assert module.main(["--out", str(report)]) == 0 and len(ran) == 2
    assert module.main(["--bogus"]) == 2 and len(ran) == 2
    assert afresh == [0, 1]  # before each run's work, never for a refused one


def test_the_learners_bench_brackets_each_published_run(monkeypatch):
    """Each ``paper`` chunk runs between two ``batched`` ones, and its ratio is its time
    over their mean: on a machine slowing by 1 s a run, a 2x cost reads 2x exactly."""
    log, clock = [], iter(range(100))

    class FakeChunk:
        def __init__(self, cfg, n_seeds, steps):
            self.name, self.steps, self.compile_s = cfg.preset, steps, 0.5

        def __call__(self):
            log.append(self.name)
            return (2.0 if self.name == "paper" else 1.0) * (10 + next(clock))

    monkeypatch.setattr(training, "_Chunk", FakeChunk)
    monkeypatch.setattr(training, "_timed", lambda chunk: chunk())
    (row,) = training.bench_learners(seeds=(4,), steps=10, repeats=3)
    assert log == ["batched", "paper"] * 3 + ["batched"]
    # paper runs at 11, 13, 15 (2x: 22, 26, 30 s) between batched 10/12, 12/14, 14/16.
    assert row["ratio"] == pytest.approx(26 / 13)
    assert row["ratio_quartiles"] == pytest.approx([2.0, 2.0])
    assert row["paper_per_second"] == pytest.approx(40 / 26)
    assert row["batched_per_second"] == pytest.approx(40 / 13)


def test_the_plain_dqn_bench_brackets_each_run_of_the_loop(monkeypatch):
    """Past the warm-up, each chunk of the shield-free loop runs between two of the plain
    scan, and the ratio is the plain scan's time over the loop's: a loop at half the
    plain scan's cost on a machine slowing by 1 s a run reads 2x (above 1: faster)."""
    log, clock = [], iter(range(100))

    class Fake:
        def __init__(self, cfg, n_seeds, steps):
            self.steps, self.clock, self.compile_s = steps, 0, 0.0

        def __call__(self):
            log.append((self.name, self.clock))
            self.clock += self.steps
            return self.cost * (10 + next(clock))

    class FakePlain(Fake):
        name, cost = "plain", 1.0

    class FakeOurs(Fake):
        name, cost = "ours", 0.5

    monkeypatch.setattr(training, "_PlainChunk", FakePlain)
    monkeypatch.setattr(training, "_Chunk", FakeOurs)
    monkeypatch.setattr(training, "_timed", lambda chunk: chunk())
    (row,) = training.bench_plain(seeds=(2,), steps=10, repeats=3, warm=20)
    assert log == [("plain", 0), ("ours", 0), ("plain", 10), ("ours", 10),  # warm-up
                   ("plain", 20), ("ours", 20), ("plain", 30), ("ours", 30), ("plain", 40),
                   ("ours", 40), ("plain", 50)]
    # Timed: plain 14, 16, 18, 20 s; ours (half) 7.5, 8.5, 9.5 s between them.
    assert row["ratio"] == pytest.approx(2.0)
    assert row["ratio_quartiles"] == pytest.approx([2.0, 2.0])
    assert row["plain_per_second"] == pytest.approx(20 / 17)
    assert row["ours_per_second"] == pytest.approx(20 / 8.5)


def test_the_learner_micro_benchmark_runs_and_refuses_a_bad_count(capsys):
    """``experiments/bench_learner.py`` runs (it once imported a name that had moved) and
    prints one row per seed count and draw; a count of 0 is one line and status 2."""
    import os
    import runpy

    path = os.path.join(os.path.dirname(__file__), os.pardir, "experiments", "bench_learner.py")
    main = runpy.run_path(path)["main"]
    assert main(["--seeds", "1", "--calls", "2", "--repeats", "1", "--capacity", "64"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[2:]]
    assert [row[:2] for row in rows] == [["1", "yes"], ["1", "no"]]
    assert all(float(row[2]) > 0 and float(row[3]) > 0 for row in rows)
    assert main(["--seeds", "0"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "bench_learner: error: argument --seeds: expected a positive integer, got 0"]


def test_the_plain_dqn_scan_learns_on_its_schedule_from_learning_starts():
    """The bench's plain DQN: no learning step before the replay holds
    ``learning_starts`` transitions, then one every ``train_every`` decisions; the
    target copies the network every ``target_every`` (here first at decision 100)."""
    import dataclasses

    cfg = dataclasses.replace(training.plain_config(200), learning_starts=100, batch_size=16,
                              buffer_size=200, target_every=100)
    init, advance = training.plain_dqn(cfg)
    run = jax.jit(advance, static_argnums=2)
    carry = init(jax.random.key(3))
    start = carry[0]
    same = lambda a, b: all(jax.tree.leaves(jax.tree.map(  # noqa: E731
        lambda x, y: bool(jnp.array_equal(x, y)), a, b)))
    for t0 in (0, 50):  # decisions 0 … 99: the replay fills, nothing learns
        carry, _ = run(carry, np.int32(t0), 50)
    assert same(carry[0], start) and same(carry[1], start)
    carry, _ = run(carry, np.int32(100), 50)  # learns at 100, 110, …, 140; copies at 100
    params, target = carry[0], carry[1]
    assert not same(params, start) and not same(target, start)
    assert not same(params, target)  # moved on after the copy


def test_a_report_that_cannot_be_written_is_rescued(monkeypatch, tmp_path, capsys):
    """Minutes of measurement are not lost to a full disk at the end: the report goes
    to the temporary folder, said in one line, and a benchmark script then exits 1."""
    import argparse
    import os

    from jaxshield import outputs
    from jaxshield.bench import script_main

    real = outputs.write_atomic

    def full_disk(path, content):
        if os.fspath(path).startswith(os.fspath(tmp_path)):
            raise OSError(28, "No space left on device")
        real(path, content)

    monkeypatch.setattr(outputs, "write_atomic", full_disk)
    where = outputs.write_or_rescue(os.fspath(tmp_path / "b.json"), '{"a": 1}', ".json")
    try:
        assert where.endswith(".json") and not where.startswith(os.fspath(tmp_path))
        assert open(where).read() == '{"a": 1}'
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "No space left" in err and where in err
    finally:
        os.remove(where)
    rescued = []

    def work(args):
        rescued.append(outputs.write_or_rescue(str(args.out), "{}", ".json"))
        return rescued[-1]

    args = argparse.Namespace(out=tmp_path / "x.json", force=False)
    try:
        assert script_main(lambda argv: args, work, "depths", "a report") == 1
    finally:
        os.remove(rescued[0])
    monkeypatch.setattr(outputs, "write_atomic", real)
    assert script_main(lambda argv: args, work, "depths", "a report") == 0
    assert (tmp_path / "x.json").read_text() == "{}"
