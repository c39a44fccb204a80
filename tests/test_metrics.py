"""Per-decision -> per-episode arrays, solve times and spreads, on hand-computed arrays."""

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
