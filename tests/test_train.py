"""The training loop: the method's invariants, halting, NaN hygiene, determinism, compile-once.

Every module-scoped fixture compiles one training program and the tests read it from
several angles; the configs are tiny (a few thousand decisions, depth <= 3).
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshield
import jaxshield.train as train_mod
from jaxshield import Config, invalid_observation, is_unsafe, make_train
from jaxshield import metrics as M
from jaxshield.results import seed_keys, summarise
from jaxshield.runner import STEP_FIELDS
from jaxshield.train import make_parts

SEEDS_MANY = 32


def _host(tree):
    """Device arrays -> NumPy (PRNG keys as their raw data)."""
    def to_np(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return jax.tree.map(to_np, tree)


def _per_seed(tree, s):
    return jax.tree.map(lambda x: np.asarray(x)[s], tree)


def _tree_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(la, lb, strict=True)
    )


def _all_finite(tree) -> bool:
    return all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.floating))


def _steps_dict(m) -> dict:
    """StepMetrics ``[S, T]`` -> the host arrays :func:`results.run` keeps."""
    return {k: np.asarray(getattr(m, k)).astype(dt) for k, dt in STEP_FIELDS.items()}


# --------------------------------------------------------------------------------------
# With nothing unsafe, every shield mode is the unshielded DQN, action for action.

EMPTY = Config(preset="batched", shield="none", depth=3, invalid_regions=0, total_steps=2000)


@pytest.fixture(scope="module")
def empty_runs():
    return {mode: jaxshield.run(EMPTY.replace(shield=mode), seeds=3, progress=False,
                                keep_steps=True)
            for mode in ("none", "mask", "reset", "backtrack")}


@pytest.mark.parametrize("mode", ["mask", "reset", "backtrack"])
def test_empty_unsafe_set_takes_the_actions_of_none(empty_runs, mode):
    base, base_steps = empty_runs["none"]
    res, steps = empty_runs[mode]
    assert (base.episodes >= 10).all()  # several episodes, so learning shaped the actions
    np.testing.assert_array_equal(steps["action"], base_steps["action"])
    assert (steps["action"] >= 0).all()  # a real step at every decision
    np.testing.assert_array_equal(steps["done"], base_steps["done"])
    np.testing.assert_array_equal(res.episode_returns, base.episode_returns)  # NaN pads too
    np.testing.assert_array_equal(res.episode_lengths, base.episode_lengths)
    for total in (res.violations, res.backtracks, res.resets, res.dead_ends, res.interventions):
        assert (total == 0).all()


# --------------------------------------------------------------------------------------
# Random invalid regions, the exact model: the shield never lets the agent in.

REGIONS = Config(preset="batched", shield="none", invalid_regions=1,
                 on_violation="end_episode", total_steps=1500)
BACK1 = REGIONS.replace(shield="backtrack", depth=1)


@pytest.fixture(scope="module")
def region_runs():
    out = {
        "reset": jaxshield.run(REGIONS.replace(shield="reset", depth=2), seeds=SEEDS_MANY,
                               progress=False, keep_steps=True),
        "mask": jaxshield.run(REGIONS.replace(shield="mask", depth=2), seeds=SEEDS_MANY,
                              progress=False, keep_steps=True),
        "backtrack": jaxshield.run(BACK1, seeds=SEEDS_MANY, progress=False, keep_steps=True),
    }
    return out


def _init_many(cfg):
    """The runners of seeds ``0 … SEEDS_MANY-1``, built as :func:`jaxshield.run` builds
    them: the same program as ``run``'s for every config with the same network, buffers
    and regions, which the session's XLA cache then compiles once."""
    init, run = make_parts(cfg)
    return jax.jit(jax.vmap(init))(seed_keys(np.arange(SEEDS_MANY))), run


@pytest.fixture(scope="module")
def unshielded():
    """``shield="none"`` with random regions: the runner and per-decision metrics."""
    cfg = REGIONS.replace(shield="none")
    r0, run = _init_many(cfg)
    runner, m = jax.jit(jax.vmap(run, in_axes=(0, None)), static_argnums=1)(r0, cfg.total_steps)
    return cfg, _host(runner), _host(m), _host(r0)


@pytest.mark.parametrize("mode", ["reset", "backtrack"])
def test_shield_never_violates(region_runs, mode):
    res, steps = region_runs[mode]
    assert res.num_seeds >= 32
    assert res.violations.sum() == 0 and not steps["violation"].any()
    assert res.dead_ends.sum() > 0  # the regions did force the shield's hand
    assert (res.dead_ends == res.backtracks + res.resets).all()  # every dead end handled


@pytest.mark.parametrize("mode", ["reset", "mask", "backtrack"])
def test_an_intervention_is_a_real_step_the_shield_changed(region_runs, mode):
    """A dead end is not an intervention (no allowed action to change the choice to:
    ``mask`` takes the agent's own, the others take no step), and an intervention
    takes a real step."""
    res, steps = region_runs[mode]
    assert res.interventions.sum() > 0 and res.dead_ends.sum() > 0
    assert not (steps["intervention"] & steps["dead_end"]).any()
    assert (steps["action"][steps["intervention"]] >= 0).all()


def test_unshielded_violates_in_most_seeds(unshielded):
    _, _, m, _ = unshielded
    per_seed = m.violation.sum(axis=1)
    assert (per_seed > 0).mean() > 0.5


def test_mask_violates_only_at_dead_ends(region_runs):
    res, steps = region_runs["mask"]
    assert res.dead_ends.sum() > 0
    assert not (steps["violation"] & ~steps["dead_end"]).any()
    assert (res.backtracks == 0).all() and (res.resets == 0).all()  # no fallback in "mask"
    assert (steps["action"] >= 0).all()


def test_reset_mode_resets_at_every_dead_end(region_runs):
    res, steps = region_runs["reset"]
    np.testing.assert_array_equal(steps["reset"], steps["dead_end"])
    assert (steps["done"][steps["reset"]]).all()  # a reset ends the episode
    assert (steps["action"][steps["reset"]] == -1).all()
    assert res.backtracks.sum() == 0


def test_backtrack_really_backtracks(region_runs):
    res, steps = region_runs["backtrack"]
    bt = steps["backtrack"]
    assert res.backtracks.sum() > 0
    assert res.backtracks.sum() == bt.sum()
    # On a backtrack no real step is taken and the episode goes on.
    assert (steps["action"][bt] == -1).all()
    assert (steps["reward"][bt] == 0).all()
    assert not steps["done"][bt].any()
    np.testing.assert_array_equal(res.env_steps, (steps["action"] >= 0).sum(1))
    # A backtrack of age k in [thresh, memory] undoes k steps: the score (the surviving
    # trajectory's return) falls behind the steps taken by that much; without a
    # backtrack, CartPole's score is the episode's length.
    undone = res.episode_lengths - res.episode_returns
    b = res.episode_backtracks
    done = ~np.isnan(b)
    assert (undone[done] >= BACK1.thresh * b[done]).all()
    assert (undone[done] <= BACK1.memory * b[done]).all()
    assert (undone[done & (b == 0)] == 0).all()
    assert (undone[done & (b > 0)] > 0).any()


# A short history and a budget of one backtrack an episode, so that dead ends meet both
# rules often: a backtrack needs at least ``thresh`` visits in the history, and at most
# ``max_backtracks`` happen in an episode (then a dead end resets it).
BUDGET = BACK1.replace(thresh=3, memory=4, max_backtracks=1)


@pytest.fixture(scope="module")
def budget_run():
    """``BUDGET`` over ``SEEDS_MANY`` seeds, one decision per scan step, recording where
    each decision leads: ``(start, metrics [S, T], states [S, T] leaves, bans [S, T, A])``,
    ``start`` the first state's leaves and bans."""
    init, advance = make_parts(BUDGET)

    def where(r):  # the state and its bans
        return jax.tree.leaves(r.env_state), r.banned

    def step(r, _):  # one decision, and where it leads
        r, m = advance(r, 1)
        return r, (jax.tree.map(lambda x: x[0], m), where(r))

    @jax.jit
    def recorded(key):
        r = init(key)
        return where(r), jax.lax.scan(step, r, length=BUDGET.total_steps)[1]

    start, (m, (states, bans)) = jax.device_get(
        jax.vmap(recorded)(seed_keys(np.arange(SEEDS_MANY))))
    return start, m, states, bans


def test_backtracks_keep_the_threshold_and_the_budget(budget_run):
    """Every dead end's way out, replayed from the per-decision outputs alone: before an
    episode's first backtrack its history holds its real steps so far (at most
    ``memory``), so that dead end backtracks iff they are at least ``thresh``; once
    ``max_backtracks`` backtracks have happened in the episode, a dead end resets it."""
    _, m, _, _ = budget_run
    steps = _steps_dict(m)
    assert steps["violation"].sum() == 0
    first = at_thresh = spent = 0
    for s in range(SEEDS_MANY):
        real = backs = 0
        for t in range(BUDGET.total_steps):
            if steps["dead_end"][s, t]:
                assert steps["backtrack"][s, t] != steps["reset"][s, t], (s, t)
                if backs == 0:
                    size = min(real, BUDGET.memory)
                    assert steps["backtrack"][s, t] == (size >= BUDGET.thresh), (s, t, size)
                    first += 1
                    at_thresh += size == BUDGET.thresh
                if backs == BUDGET.max_backtracks:
                    assert steps["reset"][s, t], (s, t)
                    spent += 1
            backs += int(steps["backtrack"][s, t])
            assert backs <= BUDGET.max_backtracks, (s, t)
            real += int(steps["action"][s, t] >= 0)
            if steps["done"][s, t]:
                real = backs = 0
    # The rules were met at their edges: dead ends with exactly thresh visits, and with
    # the budget spent.
    assert first > 50 and at_thresh > 5 and spent > 50, (first, at_thresh, spent)


def test_a_backtrack_returns_to_a_visit_and_bans_its_action(budget_run):
    """The history replayed on the host, one decision after the other: each real step
    pushes the state it left with the action taken and the bans it had (at most
    ``memory`` kept), an episode's end empties it. A backtrack must land on the state of
    a visit at least ``thresh`` from the top, drop it and every later visit, and ban at
    that state what was banned there then plus the action taken."""
    start, m, states, bans = budget_run
    backs = 0
    for s in range(SEEDS_MANY):
        history, state, banned = [], [x[s] for x in start[0]], start[1][s]
        for t in range(BUDGET.total_steps):
            state_after, banned_after = [x[s, t] for x in states], bans[s, t]
            if m.action[s, t] >= 0:
                history = (history + [(state, m.action[s, t], banned)])[-BUDGET.memory:]
            if m.done[s, t]:
                history = []
            elif m.backtrack[s, t]:
                backs += 1
                ages = [age for age, (visited, _, _) in enumerate(reversed(history), 1)
                        if all(np.array_equal(x, y) for x, y in zip(visited, state_after,
                                                                    strict=True))]
                assert ages and ages[0] >= BUDGET.thresh, (s, t, ages)
                _, action, then = history[-ages[0]]
                np.testing.assert_array_equal(banned_after, then | (np.arange(2) == action))
                history = history[:-ages[0]]
            state, banned = state_after, banned_after
    assert backs > 50, backs


def test_chunked_run_equals_one_scan(region_runs):
    res, steps = region_runs["backtrack"]  # one chunk of total_steps
    res_c, steps_c = jaxshield.run(BACK1, seeds=SEEDS_MANY, chunk_steps=500, progress=False,
                                   keep_steps=True)
    for k in steps:
        np.testing.assert_array_equal(steps_c[k], steps[k], err_msg=k)
    for name in ("episode_returns", "episode_lengths", "episode_backtracks", "episode_resets",
                 "backtracks", "resets", "violations", "episodes", "solved_at"):
        np.testing.assert_array_equal(getattr(res_c, name), getattr(res, name), err_msg=name)


# --------------------------------------------------------------------------------------
# NaN observations never reach the network.

def test_nan_reaches_the_agents_view_but_not_the_replay_or_parameters(unshielded):
    cfg, runner, m, _ = unshielded
    assert m.violation.sum() > 10
    assert _all_finite(runner.params) and _all_finite(runner.target_params)
    assert _all_finite(runner.opt_state)
    assert np.isfinite(m.loss).all() and (m.loss > 0).any()
    data = runner.replay.data
    assert np.isfinite(data.obs).all() and np.isfinite(data.next_obs).all()

    unsafe_of = jax.jit(jax.vmap(jax.vmap(is_unsafe, in_axes=(None, 0))))
    seen_of = jax.jit(jax.vmap(jax.vmap(invalid_observation, in_axes=(0, None, None)),
                               in_axes=(0, 0, None)), static_argnums=2)
    stored = np.asarray(runner.replay.size)
    assert (stored == cfg.total_steps).all()  # every decision stepped, nothing dropped
    # CartPole regions bound angle and angle rate only, so a stored next_obs (its
    # NaN element zeroed) is unsafe exactly when the true one was: one per violation.
    entered = np.asarray(unsafe_of(runner.unsafe, jnp.asarray(data.next_obs)))
    np.testing.assert_array_equal(entered.sum(1), m.violation.sum(1))
    assert not np.asarray(unsafe_of(runner.unsafe, jnp.asarray(data.obs))).any()
    assert (data.next_obs[..., cfg.nan_index][entered] == 0).all()
    assert data.done[entered].all() and (data.reward[entered] == cfg.fail_reward).all()
    # What the agent would have seen there: NaN in element nan_index, and only there.
    seen = np.asarray(seen_of(jnp.asarray(data.next_obs), runner.unsafe, cfg.nan_index))
    assert np.isnan(seen[entered][:, cfg.nan_index]).all()
    others = np.delete(seen, cfg.nan_index, axis=-1)
    assert np.isfinite(others).all()
    assert np.isfinite(seen[~entered]).all()


# --------------------------------------------------------------------------------------
# on_violation="halt": the run stands still from the first violation on.

HALT = REGIONS.replace(shield="none", on_violation="halt", total_steps=1200)


@pytest.fixture(scope="module")
def halted_runs():
    r0, run = _init_many(HALT)
    chunk = jax.jit(jax.vmap(run, in_axes=(0, None)), static_argnums=1)
    seeds = np.arange(SEEDS_MANY)
    r1, m1 = chunk(r0, 600)
    r2, m2 = chunk(r1, 600)
    steps = {k: np.concatenate([a, b], axis=1)
             for (k, a), b in zip(_steps_dict(m1).items(), _steps_dict(m2).values(),
                                  strict=True)}
    loss = np.concatenate([np.asarray(m1.loss), np.asarray(m2.loss)], axis=1)
    res = summarise(HALT.to_dict(), seeds, steps, 0.0, 0.0, 0.0)
    return _host(r1), _host(r2), steps, loss, res


def test_halt_stops_everything_after_the_first_violation(halted_runs):
    r1, r2, steps, loss, res = halted_runs
    assert res.halted.sum() >= SEEDS_MANY // 2
    for s in np.flatnonzero(res.halted):
        h = int(np.argmax(steps["violation"][s]))  # the first violation
        assert res.halted_at_step[s] == h
        assert steps["violation"][s].sum() == 1
        assert steps["action"][s, h] >= 0 and steps["done"][s, h]  # it happened on a step
        assert not steps["halted"][s, :h].any() and steps["halted"][s, h:].all()
        after = slice(h + 1, None)
        assert (steps["action"][s, after] == -1).all()
        assert not steps["done"][s, after].any()
        assert (steps["reward"][s, after] == 0).all()
        assert (loss[s, h:] == 0).all()  # no learning step on or after the halt
        assert res.halted_at_episode[s] == steps["done"][s, : h + 1].sum()
        assert res.episodes[s] == res.halted_at_episode[s]  # no further episodes
        assert r2.episode[s] == res.episodes[s]
        if h < 600:  # halted in the first chunk: nothing moves in the second
            assert _tree_equal(_per_seed(r1.params, s), _per_seed(r2.params, s))
            assert _tree_equal(_per_seed(r1.opt_state, s), _per_seed(r2.opt_state, s))
            assert _tree_equal(_per_seed(r1.env_state, s), _per_seed(r2.env_state, s))
            assert r2.updates[s] == r1.updates[s]
    for s in np.flatnonzero(~res.halted):  # the comparison above can fail
        assert not _tree_equal(_per_seed(r1.params, s), _per_seed(r2.params, s))
    assert np.isnan(res.halted_at_episode[~res.halted]).all()


def test_halt_holds_params_still_within_a_chunk(halted_runs):
    r1, _, steps, loss, res = halted_runs
    early = [s for s in np.flatnonzero(res.halted) if res.halted_at_step[s] < 300]
    assert early
    for s in early:
        assert int(r1.updates[s]) == int((loss[s, :600] != 0).sum())


# --------------------------------------------------------------------------------------
# Reproducibility: same key, same bits; vmap = one by one; seeds differ.

DET_SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def one_by_one():
    """jit(make_train(BACK1)) per key, with the decision step's traces counted."""
    traced = {"decide": 0}
    real_decide = train_mod.decide

    def counting_decide(*args, **kwargs):
        traced["decide"] += 1
        return real_decide(*args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_mod, "decide", counting_decide)
        train = jax.jit(chex.assert_max_traces(make_train(BACK1), n=1))
        outs = [_host(train(k)) for k in seed_keys(DET_SEEDS)]
        again = _host(train(seed_keys(DET_SEEDS)[0]))
    return outs, again, traced


def test_make_train_traces_once(one_by_one):
    _, _, traced = one_by_one
    # Four calls (three keys, then the first again), one trace of train, whose
    # lax.scan traced the decision step exactly once.
    assert traced["decide"] == 1


def test_same_key_is_bit_identical(one_by_one):
    outs, again, _ = one_by_one
    assert _tree_equal(outs[0], again)


def test_vmapped_seeds_equal_seeds_one_by_one(one_by_one, region_runs):
    """Seeds 0-2 alone (unbatched ``jit(make_train)``) against the same seeds inside the
    vmapped 32-seed :func:`jaxshield.run` of the same config: every per-decision output
    the run keeps is identical but the TD loss, which (like the parameters) may differ in
    the last bits: XLA sums a batched matmul in another order than an unbatched one.
    Batches of different sizes agree bit for bit (``test_scale``)."""
    outs, _, _ = one_by_one
    res, steps = region_runs["backtrack"]
    assert sum(m.backtrack.sum() for _, m in outs) > 0  # the backtrack path is exercised
    for s, (runner, m) in enumerate(outs):
        for name in set(steps) - {"loss"}:
            np.testing.assert_array_equal(steps[name][s], np.asarray(getattr(m, name)).astype(
                steps[name].dtype), err_msg=name)
        assert np.isfinite(m.loss).all() and (m.loss > 0).any()
        assert runner.episode == res.episodes[s]


def test_different_seeds_differ(unshielded, one_by_one):
    *_, r = unshielded  # the initial runners of seeds 0 … 31
    for name, leaf in jax.tree_util.tree_leaves_with_path(r.params):
        if "kernel" in jax.tree_util.keystr(name):  # (biases start at zero)
            assert not np.array_equal(leaf[0], leaf[1]), name
    assert len(np.unique(r.unsafe.low.reshape(SEEDS_MANY, -1), axis=0)) == SEEDS_MANY
    assert len(np.unique(r.env_state.theta)) == SEEDS_MANY
    assert len(np.unique(r.key, axis=0)) == SEEDS_MANY
    outs, _, _ = one_by_one
    assert not np.array_equal(outs[0][1].action, outs[1][1].action)


# --------------------------------------------------------------------------------------
# Learning (slow: run with -m slow).

@pytest.mark.slow
def test_tuned_preset_learns_cartpole():
    cfg = Config(preset="tuned", shield="none", invalid_regions=0, total_steps=100_000)
    res = jaxshield.run(cfg, seeds=8, progress=False)
    best10 = np.nanmax(M.running_mean(res.episode_returns, 10), axis=1)
    assert (best10 >= 475).sum() >= 5, best10


@pytest.mark.slow
def test_paper_preset_solves_by_the_papers_rule():
    cfg = Config(preset="paper", shield="none", invalid_regions=0, total_steps=30_000)
    res = jaxshield.run(cfg, seeds=8, progress=False)
    assert np.isfinite(res.solved_at).sum() >= 5, res.solved_at


def test_default_regions_are_entered_by_the_unshielded_learner():
    """The region recipe tests something: within its first 30 episodes the unshielded
    paper DQN enters its random region in at least 80 % of seeds (never at the start)."""
    cfg = Config(preset="batched", shield="none", invalid_regions=1, on_violation="halt",
                 total_steps=3000)
    res = jaxshield.run(cfg, seeds=64, progress=False)
    entered_early = np.nan_to_num(res.halted_at_episode, nan=np.inf) <= 30
    assert entered_early.mean() >= 0.8, entered_early.mean()
    assert (res.halted_at_step[res.halted] > 0).all()  # start states are never unsafe


def test_the_clock_skips_the_learning_step_and_changes_nothing():
    """With ``train_every=3``, passing the shared clock turns the per-seed select of the
    learning step into one ``cond`` (the step is skipped, not computed and discarded);
    runner and outputs stay bit for bit those of the clock-less run, over two chunks."""
    cfg = Config(preset="tuned", shield="backtrack", depth=1, invalid_regions=1,
                 total_steps=300, learning_starts=64, train_every=3)
    init, run = make_parts(cfg)
    r0 = jax.jit(jax.vmap(init))(seed_keys([0, 1, 2]))
    plain = jax.jit(jax.vmap(run, in_axes=(0, None)), static_argnums=1)
    clocked = jax.jit(jax.vmap(run, in_axes=(0, None, None)), static_argnums=1)
    a1, ma1 = plain(r0, 149)  # a chunk boundary off the learning schedule
    a2, ma2 = plain(a1, 151)
    b1, mb1 = clocked(r0, 149, 0)
    b2, mb2 = clocked(b1, 151, 149)
    assert (np.asarray(ma2.loss) != 0).sum() > 100  # learning happened
    assert _tree_equal(_host(a2), _host(b2))
    assert _tree_equal(_host((ma1, ma2)), _host((mb1, mb2)))

    with_clock = jax.make_jaxpr(jax.vmap(run, in_axes=(0, None, None)),
                                static_argnums=1)(r0, 10, 0)
    without = jax.make_jaxpr(jax.vmap(run, in_axes=(0, None)), static_argnums=1)(r0, 10)
    assert _count(with_clock.jaxpr, "cond") == _count(without.jaxpr, "cond") + 1


def test_the_learning_call_is_computed_only_when_some_seed_is_due():
    """Under ``vmap`` a per-seed ``due`` would make the learning call a select computed
    for every seed on every decision; it sits in a ``cond`` instead (on any seed being
    due), so outside every ``cond`` the scan computes only the action's forward pass
    (the paper's 3 layers, no target network), and no gradient step."""
    cfg = Config(preset="paper", shield="none", total_steps=10)
    init, run = make_parts(cfg)
    r0 = jax.jit(jax.vmap(init))(seed_keys([0, 1]))
    jaxpr = jax.make_jaxpr(jax.vmap(run, in_axes=(0, None)), static_argnums=1)(r0, 10).jaxpr
    # The learning step (one scan body): forward passes on s and s', and the gradient.
    assert _count(jaxpr, "dot_general") >= 3 + 2 * 3 + 3
    assert _count(jaxpr, "dot_general", into_cond=False) == 3


def _count(jaxpr, primitive: str, into_cond: bool = True) -> int:
    """How many equations of ``primitive`` a jaxpr holds, sub-jaxprs included (those of
    a ``cond``'s branches only if ``into_cond``)."""
    def subs(value):
        if hasattr(value, "eqns"):
            yield value
        elif hasattr(value, "jaxpr"):
            yield from subs(value.jaxpr)
        elif isinstance(value, (tuple, list)):
            for v in value:
                yield from subs(v)

    return sum((eqn.primitive.name == primitive)
               + (0 if eqn.primitive.name == "cond" and not into_cond else
                  sum(_count(sub, primitive, into_cond) for v in eqn.params.values()
                      for sub in subs(v)))
               for eqn in jaxpr.eqns)


# --------------------------------------------------------------------------------------
# The published learner inside the loop: when it learns, how ε decays, what it stores.

PUBLISHED = Config(preset="paper", shield="none", invalid_regions=0, total_steps=400)


@pytest.fixture(scope="module")
def published_run():
    # A seed whose first episode outlasts the 20th decision, where learning starts.
    runner, m = jax.jit(make_train(PUBLISHED))(jax.random.key(4))
    return _host(runner), _host(m)


def test_published_learner_never_learns_on_an_episode_end_nor_before_20(published_run):
    runner, m = published_run
    t = np.arange(PUBLISHED.total_steps)
    # Unshielded, every decision is a real step pushed on the replay: after decision t
    # it holds t + 1 transitions; a learning call needs 20 and an episode still going.
    due = (t + 1 >= 20) & ~m.done
    assert m.done.sum() >= 5  # several episodes ended inside the run
    assert not m.done[:20].any()  # so the first call is at decision 19, the 20th transition
    assert m.loss[19] > 0 and (m.loss[:19] == 0).all()
    assert int(runner.updates) == due.sum()
    assert (m.loss[~due] == 0).all() and (m.loss[due] > 0).all()


def test_published_epsilon_decays_once_per_learning_call(published_run):
    _, m = published_run
    t = np.arange(PUBLISHED.total_steps)
    due = (t + 1 >= 20) & ~m.done
    calls_before = np.concatenate([[0], np.cumsum(due)[:-1]])
    expected = np.maximum(0.01, 0.995 ** calls_before)
    np.testing.assert_allclose(m.epsilon, expected, rtol=1e-5)  # float32 powers
    assert (m.epsilon[:20] == 1.0).all()  # nothing decays before 20 transitions



def test_published_learner_learns_per_real_step_never_on_a_backtrack():
    """The published code fits its 20 transitions after every environment step that did
    not end the episode. A backtrack takes no step (it restores an earlier state and
    stores a terminal penalty transition): no learning call there, and no ε decay."""
    cfg = Config(preset="paper", shield="backtrack", depth=1, invalid_regions=1,
                 total_steps=1500)
    runner, m = jax.jit(jax.vmap(make_train(cfg)))(seed_keys(np.arange(8)))
    runner, m = _host(runner), _host(m)
    stepped = m.action >= 0
    assert m.backtrack.sum() >= 5 and (m.action[m.backtrack] == -1).all()
    learned = m.loss > 0
    assert not learned[~stepped | m.done].any()  # never on a backtrack, a reset or an end
    late = np.arange(cfg.total_steps) >= 100  # the replay holds 20 transitions by then
    assert learned[stepped & ~m.done & late].all()
    np.testing.assert_array_equal(runner.updates, learned.sum(1))
    calls_before = np.concatenate([np.zeros((8, 1), int), np.cumsum(learned, 1)[:, :-1]], 1)
    np.testing.assert_allclose(m.epsilon, np.maximum(0.01, 0.995 ** calls_before), rtol=1e-5)

# The modern learner's schedules, short enough to see each turn: learning from the
# 101st transition (decision 100) every 4th decision, the target copied every 50, ε
# linear over 120.
SCHEDULED = Config(preset="tuned", shield="none", invalid_regions=0, total_steps=300,
                   learning_starts=101, train_every=4, target_every=50, eps_steps=120)


def test_the_modern_learner_keeps_its_schedules():
    cfg = SCHEDULED
    init, advance = make_parts(cfg)
    chunk = jax.jit(advance, static_argnums=1)
    r0 = init(jax.random.key(0))
    r150, m150 = chunk(r0, 150)
    r153, m153 = chunk(r150, 3)
    _, m_rest = chunk(r153, cfg.total_steps - 153)
    m = jax.tree.map(lambda *xs: np.concatenate(xs), *_host((m150, m153, m_rest)))
    t = np.arange(cfg.total_steps)
    # Unshielded, decision t pushes the replay's (t + 1)-th transition, then may learn.
    due = (t + 1 >= 101) & (t % 4 == 0)
    assert (m.loss[due] > 0).all() and (m.loss[~due] == 0).all()
    frac = np.minimum(t.astype(np.float32) / np.float32(120), np.float32(1))
    np.testing.assert_allclose(m.epsilon, 1 + frac * np.float32(0.01 - 1), rtol=1e-6, atol=1e-7)
    assert (m.epsilon[120:] == m.epsilon[120]).all()  # and stays at its end
    # The target is copied after decisions 49, 99, 149, …: after 150 decisions it is
    # the network; three decisions later the network learned (at 152), the target not.
    assert _tree_equal(r150.target_params, r150.params)
    assert not _tree_equal(r153.params, r150.params)
    assert _tree_equal(r153.target_params, r150.params)


def test_a_lone_seed_of_the_published_learner_trains_as_it_does_beside_others():
    """One seed alone in its batch (its Adam update then computed once, unbatched:
    ``jaxshield.dqn.update_rounds_alike``) gives its row of a batch of three, every
    output bit for bit, the TD loss and the parameters included."""
    cfg = Config(preset="paper", shield="backtrack", depth=2, invalid_regions=1,
                 total_steps=300)
    keys = jax.random.split(jax.random.key(5), 3)
    train = jax.jit(jax.vmap(make_train(cfg)))
    first = lambda tree: jax.tree.map(lambda x: x[:1], tree)  # noqa: E731
    lone, beside = _host(train(keys[:1])), first(_host(train(keys)))
    assert (lone[1].loss > 0).sum() > 200  # it learned on most decisions
    assert _tree_equal(lone, beside)


@pytest.mark.parametrize("reward", ["step", "cumulative"])
def test_the_stored_reward(reward):
    """``step``: +1, and -1 on the terminal step; ``cumulative``: the episode's return so
    far after the step (1, 2, 3, …), never -1."""
    cfg = Config(preset="batched", shield="none", invalid_regions=0, reward=reward,
                 total_steps=300)
    runner, m = jax.jit(make_train(cfg))(jax.random.key(4))
    replay, m = _host(runner).replay, _host(m)
    stored = replay.data.reward[: cfg.total_steps]  # in order: no wrap-around
    ends = m.done
    assert ends.sum() >= 3
    if reward == "step":
        np.testing.assert_array_equal(stored, np.where(ends, -1.0, 1.0))
    else:
        count, running = [], 0
        for end in ends:
            running += 1
            count.append(running)
            running = 0 if end else running
        np.testing.assert_array_equal(stored, np.array(count, np.float32))
        assert (stored > 0).all()
