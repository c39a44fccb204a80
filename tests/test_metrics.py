"""Per-decision -> per-episode arrays, solve times and spreads, on hand-computed arrays."""

import itertools
import math

import numpy as np
import pytest

from jaxshield import metrics as M

NAN = np.nan
# Two seeds, six decisions; seed 0 ends episodes at t=1 and t=4 (t=5 is unfinished),
# seed 1 at t=0, t=3 and t=5.
DONE = np.array([[0, 1, 0, 0, 1, 0], [1, 0, 0, 1, 0, 1]], bool)
VALUES = np.array([[1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5, 6]], float)


def test_episode_ids():
    np.testing.assert_array_equal(
        M.episode_ids(DONE), [[0, 0, 1, 1, 1, 2], [0, 1, 1, 1, 2, 2]]
    )


def test_per_episode_sum_pads_with_nan_and_drops_the_unfinished_episode():
    out = M.per_episode_sum(VALUES, DONE)
    np.testing.assert_array_equal(out, [[3, 12, NAN], [1, 9, 11]])
    np.testing.assert_array_equal(M.per_episode_sum(VALUES, DONE, episodes=2), [[3, 12], [1, 9]])
    np.testing.assert_array_equal(
        M.per_episode_sum(VALUES, DONE, episodes=4), [[3, 12, NAN, NAN], [1, 9, 11, NAN]]
    )
    flags = np.array([[True, False, True, True, False, True]])
    np.testing.assert_array_equal(M.per_episode_sum(flags, DONE[:1]), [[1, 2]])


def test_at_episode_end():
    np.testing.assert_array_equal(M.at_episode_end(VALUES, DONE), [[2, 5, NAN], [1, 4, 6]])
    np.testing.assert_array_equal(M.at_episode_end(VALUES, DONE, episodes=1), [[2], [1]])


def test_no_finished_episode_gives_an_empty_axis():
    done = np.zeros((2, 4), bool)
    assert M.per_episode_sum(np.ones((2, 4)), done).shape == (2, 0)
    assert M.at_episode_end(np.ones((2, 4)), done).shape == (2, 0)
    np.testing.assert_array_equal(M.solved_at_paper(np.zeros((2, 0)), 190, 2), [NAN, NAN])


def test_solved_at_paper_is_the_second_score_of_190():
    scores = np.array([
        [100, 190, 50, 200],  # 190 (counts: >=) then 200 -> episode 4
        [190, 190, 10, 10],  # -> 2
        [189, 500, 189, 189],  # only once -> never
        [500, NAN, NAN, NAN],  # NaN padding is not a hit
    ])
    np.testing.assert_array_equal(M.solved_at_paper(scores, 190, 2), [4, 2, NAN, NAN])
    np.testing.assert_array_equal(M.solved_at_paper(scores, threshold=100, times=3),
                                  [4, NAN, 3, NAN])


def test_solved_at_mean_uses_a_trailing_window():
    scores = np.array([[1, 2, 3, 4, 5, 6], [1, 2, 3, NAN, NAN, NAN], [9, 9, NAN, NAN, NAN, NAN]])
    # Seed 0: 3-episode means 2, 3, 4, 5 -> first >= 4 ends at episode 5.
    # Seed 1: mean of its three episodes is 2 -> episode 3. Seed 2: fewer than 3 episodes.
    np.testing.assert_array_equal(M.solved_at_mean(scores, 4.0, window=3), [5, NAN, NAN])
    np.testing.assert_array_equal(M.solved_at_mean(scores, 2.0, window=3), [3, 3, NAN])
    np.testing.assert_array_equal(M.solved_at_mean(scores, 7.0, window=3), [NAN, NAN, NAN])
    # A mean of exactly the threshold counts (CartPole-v0's rule: 100-episode mean >= 195).
    exact = np.tile([190.0, 200.0], 50)[None]
    np.testing.assert_array_equal(M.solved_at_mean(exact, 195.0), [100])
    np.testing.assert_array_equal(M.solved_at_mean(exact[:, :99], 195.0), [NAN])


def test_running_mean():
    np.testing.assert_allclose(M.running_mean(np.array([1, 2, 3, 4.0]), 2), [1, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(M.running_mean(np.array([1, 2, 3, 4.0]), 3), [1, 1.5, 2, 3])
    np.testing.assert_array_equal(M.running_mean(np.array([1, NAN, 3.0]), 2), [1, 1, 3])
    np.testing.assert_array_equal(M.running_mean(np.array([NAN, NAN, 1.0]), 2), [NAN, NAN, 1])
    both = M.running_mean(np.array([[1, 2, 3.0], [3, 2, 1.0]]), 2)  # along the last axis
    np.testing.assert_allclose(both, [[1, 1.5, 2.5], [3, 2.5, 1.5]])


def test_bootstrap_ci_contains_the_median_and_shrinks_with_data():
    small = np.arange(1.0, 11.0)  # median 5.5
    lo, hi = M.bootstrap_ci(small)
    assert lo <= 5.5 <= hi and lo < hi
    big_lo, big_hi = M.bootstrap_ci(np.tile(small, 10))
    assert big_lo <= 5.5 <= big_hi
    assert big_hi - big_lo < hi - lo
    assert M.bootstrap_ci(small) == (lo, hi)  # seeded: reproducible
    assert M.bootstrap_ci(np.append(small, NAN)) == (lo, hi)  # NaN = a missing seed
    mean_lo, mean_hi = M.bootstrap_ci(small, stat=np.mean)
    assert mean_lo <= 5.5 <= mean_hi
    assert all(np.isnan(M.bootstrap_ci(np.array([NAN]))))
    assert M.bootstrap_ci(np.full(5, 3.0)) == (3.0, 3.0)


def test_spread():
    s = M.spread(np.array([1.0, 2.0, 3.0, 4.0, NAN]))
    assert s["n"] == 4
    assert s["median"] == 2.5 and s["q25"] == 1.75 and s["q75"] == 3.25
    assert s["ci_low"] <= 2.5 <= s["ci_high"]
    assert 1.0 <= s["ci_low"] and s["ci_high"] <= 4.0
    empty = M.spread(np.array([NAN, NAN]))
    assert empty["n"] == 0 and np.isnan(empty["median"]) and np.isnan(empty["ci_low"])


@pytest.mark.parametrize("seed", [0, 1])
def test_sums_and_ends_agree_on_random_episodes(seed):
    rng = np.random.default_rng(seed)
    done = rng.random((3, 200)) < 0.1
    values = rng.integers(0, 5, (3, 200)).astype(float)
    sums, ends = M.per_episode_sum(values, done), M.at_episode_end(values, done)
    for s in range(3):
        cut = np.flatnonzero(done[s])
        starts = np.concatenate([[0], cut[:-1] + 1])
        want_sums = [values[s, a: b + 1].sum() for a, b in zip(starts, cut, strict=True)]
        np.testing.assert_array_equal(sums[s, : cut.size], want_sums)
        np.testing.assert_array_equal(ends[s, : cut.size], values[s, cut])
        assert np.isnan(sums[s, cut.size:]).all() and np.isnan(ends[s, cut.size:]).all()


# --------------------------------------------------------------------------- comparisons


def _pairs_u(x, y) -> float:
    """U of x by brute force: pairs with x > y, plus half the ties."""
    x, y = np.asarray(x, float)[:, None], np.asarray(y, float)[None, :]
    return float(np.sum(x > y) + 0.5 * np.sum(x == y))


def _permutation_us(x, y) -> np.ndarray:
    """U of every way of splitting the pooled sample into groups of len(x) and len(y)."""
    pooled = np.concatenate([x, y]).astype(float)
    picks = np.array(list(itertools.combinations(range(pooled.size), len(x))))
    out = np.empty(len(picks))
    for i, pick in enumerate(picks):
        mask = np.zeros(pooled.size, bool)
        mask[pick] = True
        out[i] = _pairs_u(pooled[mask], pooled[~mask])
    return out


def test_midranks_share_ties_and_refuse_nan():
    np.testing.assert_array_equal(M.midranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1, 3.5, 2])
    np.testing.assert_array_equal(M.midranks(np.array([np.inf, 5.0, np.inf])), [2.5, 1, 2.5])
    with pytest.raises(ValueError, match="NaN"):
        M.midranks(np.array([1.0, NAN]))
    np.testing.assert_array_equal(M.missing_last(np.array([NAN, 2.0])), [np.inf, 2.0])


def test_mann_whitney_u_hand_computed_without_ties():
    # x entirely below y: U_x = 0, U_y = 9; mean 4.5, var = 3·3/12 · 7 = 5.25.
    r = M.mann_whitney_u(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]))
    assert (r.u, r.u_y, r.n_x, r.n_y) == (0.0, 9.0, 3, 3)
    z = -(4.5 - 0.5) / math.sqrt(5.25)
    assert r.sd == pytest.approx(math.sqrt(5.25))
    assert r.z == pytest.approx(z)
    assert r.p == pytest.approx(math.erfc(abs(z) / math.sqrt(2)))
    assert r.p == pytest.approx(0.0809, abs=1e-4)
    assert r.effect == 0.0
    # The test is symmetric: swapping the samples swaps U and the sign of z, not p.
    s = M.mann_whitney_u(np.array([4.0, 5.0, 6.0]), np.array([1.0, 2.0, 3.0]))
    assert (s.u, s.u_y, s.z, s.p) == (9.0, 0.0, pytest.approx(-z), pytest.approx(r.p))


def test_mann_whitney_u_hand_computed_with_ties():
    # Pooled [1, 2, 2 | 2, 3]: ranks 1, 3, 3 | 3, 5, so R_x = 7 and U_x = 7 - 6 = 1
    # (pairs: 1 < 2, 1 < 3, and each x = 2 ties the y = 2 once: 2 · 1/2).
    # mean 3; one group of three ties: var = 6/12 · (6 - 24 / 20) = 2.4.
    r = M.mann_whitney_u(np.array([1.0, 2.0, 2.0]), np.array([2.0, 3.0]))
    assert r.u == 1.0 and r.u_y == 5.0
    assert r.sd == pytest.approx(math.sqrt(2.4))
    z = -(2.0 - 0.5) / math.sqrt(2.4)
    assert r.z == pytest.approx(z) and r.p == pytest.approx(math.erfc(-z / math.sqrt(2)))
    # Unsolved seeds as +inf ties, [3, inf] vs [inf, inf], by pairs: 3 < inf twice (0),
    # inf = inf twice (1/2 each), so U_x = 1.
    r = M.mann_whitney_u(np.array([3.0, np.inf]), np.array([np.inf, np.inf]))
    assert r.u == 1.0 and r.u_y == 3.0


def test_mann_whitney_u_degenerate_samples():
    r = M.mann_whitney_u(np.full(4, np.inf), np.full(3, np.inf))  # every seed unsolved
    assert (r.u, r.z, r.p, r.sd) == (6.0, 0.0, 1.0, 0.0)
    r = M.mann_whitney_u(np.array([1.0, 2.0]), np.array([1.5]))  # |U - mean| < 1/2: z = 0
    assert r.u == 1.0 and r.z == 0.0 and r.p == 1.0
    empty = M.mann_whitney_u(np.zeros(0), np.array([1.0]))
    assert empty.n_x == 0 and np.isnan(empty.p) and np.isnan(empty.u)
    with pytest.raises(ValueError, match="NaN"):
        M.mann_whitney_u(np.array([NAN, 1.0]), np.array([2.0]))


@pytest.mark.parametrize("seed", range(6))
def test_mann_whitney_u_against_the_exact_permutation_distribution(seed):
    rng = np.random.default_rng(seed)
    nx, ny = rng.integers(2, 7, 2)
    x = rng.integers(0, 4, nx).astype(float)  # few values: many ties
    y = rng.integers(1, 5, ny).astype(float)
    x[rng.random(nx) < 0.25] = np.inf  # unsolved seeds, tied at +inf
    y[rng.random(ny) < 0.25] = np.inf
    r = M.mann_whitney_u(x, y)
    assert r.u == _pairs_u(x, y) and r.u + r.u_y == nx * ny
    assert r.effect == pytest.approx(r.u / (nx * ny))
    us = _permutation_us(x, y)
    # The null mean and the tie-corrected variance are exactly the permutation ones.
    assert us.mean() == pytest.approx(nx * ny / 2)
    assert us.std() == pytest.approx(r.sd, abs=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_mann_whitney_p_is_close_to_the_exact_p_on_larger_samples(seed):
    rng = np.random.default_rng(100 + seed)
    x = rng.integers(0, 15, 10).astype(float)
    y = (rng.integers(0, 15, 10) + rng.integers(0, 6)).astype(float)
    x[rng.random(10) < 0.2] = np.inf
    y[rng.random(10) < 0.2] = np.inf
    pooled = np.concatenate([x, y])
    ranks = M.midranks(pooled)  # U of a split = its rank sum - n_x (n_x + 1) / 2
    picks = np.array(list(itertools.combinations(range(20), 10)))
    us = ranks[picks].sum(axis=1) - 55
    r = M.mann_whitney_u(x, y)
    exact = np.mean(np.abs(us - 50) >= abs(r.u - 50) - 1e-9)  # two-sided, exact
    assert r.p == pytest.approx(exact, abs=0.02)


def test_percentile_of_uses_mid_ranks_and_ranks_missing_last():
    sample = np.array([10.0, 20.0, 30.0, 40.0])
    assert M.percentile_of(5.0, sample) == 0.0
    assert M.percentile_of(45.0, sample) == 100.0
    assert M.percentile_of(20.0, sample) == 37.5  # one below, one equal: (1 + 1/2) / 4
    assert M.percentile_of(25.0, sample) == 50.0
    assert M.percentile_of(20.0, np.array([20.0, 20.0])) == 50.0
    # A seed that never solved (NaN) is above every finite value ...
    assert M.percentile_of(1000.0, np.array([10.0, NAN])) == 50.0
    # ... and ties a value of +inf (a paper run that never solved).
    assert M.percentile_of(np.inf, np.array([10.0, NAN])) == 75.0
    assert np.isnan(M.percentile_of(3.0, np.zeros(0)))
    assert np.isnan(M.percentile_of(NAN, sample))
