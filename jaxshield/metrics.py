"""From per-decision outputs to per-episode arrays, solve times and spreads across seeds.

Everything here runs on the host with NumPy, after training. An episode's entries are
the decisions from the one after the previous episode end up to and including its own
end; decisions after the last end belong to an unfinished episode and are dropped from
per-episode arrays (they still count in per-seed totals).

>>> import numpy as np
>>> done = np.array([[0, 1, 0, 0, 1, 0]], bool)
>>> flag = np.array([[1, 0, 1, 1, 0, 1]])
>>> per_episode_sum(flag, done)
array([[1., 2.]])
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


def episode_ids(done: np.ndarray) -> np.ndarray:
    """``[S, T] -> [S, T]``: the episode each decision belongs to (0-based)."""
    done = np.asarray(done, bool)
    return np.cumsum(done, axis=-1) - done


def per_episode_sum(values: np.ndarray, done: np.ndarray, episodes: int | None = None):
    """Sum ``values [S, T]`` within each finished episode: ``-> float [S, E]`` NaN-padded."""
    values, done = np.asarray(values, float), np.asarray(done, bool)
    n_done = done.sum(axis=-1)
    width = int(n_done.max(initial=0)) if episodes is None else episodes
    out = np.full((values.shape[0], width), np.nan)
    ids = episode_ids(done)
    for s in range(values.shape[0]):
        keep = ids[s] < min(n_done[s], width)
        sums = np.bincount(ids[s][keep], weights=values[s][keep], minlength=n_done[s])
        out[s, : min(n_done[s], width)] = sums[: min(n_done[s], width)]
    return out


def at_episode_end(values: np.ndarray, done: np.ndarray, episodes: int | None = None):
    """The value of ``values [S, T]`` at each episode's last decision: ``-> [S, E]``."""
    values, done = np.asarray(values, float), np.asarray(done, bool)
    n_done = done.sum(axis=-1)
    width = int(n_done.max(initial=0)) if episodes is None else episodes
    out = np.full((values.shape[0], width), np.nan)
    for s in range(values.shape[0]):
        v = values[s][done[s]][:width]
        out[s, : v.size] = v
    return out


def solved_at_paper(scores: np.ndarray, threshold: float, times: int) -> np.ndarray:
    """``[S, E] -> [S]``: first episode (1-based) by which ``score >= threshold`` has
    occurred ``times`` times; NaN if never. The paper's rule for CartPole is
    ``threshold=190, times=2`` (``jaxshield.envs.spec(env_id).solve``)."""
    scores = np.asarray(scores, float)
    if scores.shape[-1] == 0:  # no finished episode: never solved (argmax needs one)
        return np.full(scores.shape[:-1], np.nan)
    hits = np.cumsum(np.nan_to_num(scores, nan=-np.inf) >= threshold, axis=-1)
    reached = hits >= times
    first = np.argmax(reached, axis=-1).astype(float) + 1
    return np.where(reached.any(axis=-1), first, np.nan)


def solved_at_mean(scores: np.ndarray, threshold: float, window: int = 100) -> np.ndarray:
    """``[S, E] -> [S]``: first episode (1-based) whose trailing ``window``-episode mean
    is ``>= threshold`` (needs ``window`` finished episodes); NaN if never."""
    scores = np.asarray(scores, float)
    out = np.full(scores.shape[0], np.nan)
    for s in range(scores.shape[0]):
        row = scores[s][~np.isnan(scores[s])]
        if row.size < window:
            continue
        # Sum, then divide: exact for integer scores, so a mean of exactly the threshold
        # counts (weights of 1/window would round 4.0 down to 3.999…).
        means = np.convolve(row, np.ones(window), mode="valid") / window
        idx = np.flatnonzero(means >= threshold)
        if idx.size:
            out[s] = idx[0] + window
    return out


def running_mean(x: np.ndarray, window: int = 10) -> np.ndarray:
    """Trailing mean over up to ``window`` entries along the last axis (NaN-aware)."""
    x = np.asarray(x, float)
    out = np.full_like(x, np.nan)
    for i in range(x.shape[-1]):
        chunk = x[..., max(0, i - window + 1): i + 1]
        with np.errstate(all="ignore"):
            cnt = np.sum(~np.isnan(chunk), axis=-1)
            out[..., i] = np.where(cnt > 0, np.nansum(chunk, axis=-1) / np.maximum(cnt, 1),
                                   np.nan)
    return out


def bootstrap_ci(values: np.ndarray, stat=np.median, n_boot: int = 2000, level: float = 0.95,
                 seed: int = 0) -> tuple[float, float]:
    """A percentile bootstrap interval of ``stat`` over seeds (NaNs dropped)."""
    v = np.asarray(values, float)
    v = v[~np.isnan(v)]
    if v.size == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    stats = stat(rng.choice(v, size=(n_boot, v.size), replace=True), axis=-1)
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def spread(values: np.ndarray) -> dict:
    """Median, IQR and 95 % bootstrap interval of a per-seed quantity (NaN = missing)."""
    v = np.asarray(values, float)
    finite = v[~np.isnan(v)]
    if finite.size == 0:
        nan = float("nan")
        return {"median": nan, "q25": nan, "q75": nan, "ci_low": nan, "ci_high": nan, "n": 0}
    lo, hi = bootstrap_ci(finite)
    q25, med, q75 = np.quantile(finite, [0.25, 0.5, 0.75])
    return {"median": float(med), "q25": float(q25), "q75": float(q75),
            "ci_low": lo, "ci_high": hi, "n": int(finite.size)}


# --------------------------------------------------------------------------- comparisons


def missing_last(values: np.ndarray) -> np.ndarray:
    """NaN (a seed that never solved, never halted, …) as ``+inf``: above every finite
    value, and tied with every other missing one.

    >>> missing_last(np.array([3.0, np.nan]))
    array([ 3., inf])
    """
    v = np.asarray(values, float)
    return np.where(np.isnan(v), np.inf, v)


def midranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks of ``values`` (1-D, no NaN), tied values sharing their mean rank.

    >>> midranks(np.array([10.0, 20.0, 10.0, np.inf, np.inf]))
    array([1.5, 3. , 1.5, 4.5, 4.5])
    """
    v = np.asarray(values, float).ravel()
    if np.isnan(v).any():
        raise ValueError("midranks: NaN has no rank (map missing values first, e.g. "
                         "missing_last)")
    _, inverse, counts = np.unique(v, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)  # rank of the last member of each group of ties
    return (upper - (counts - 1) / 2.0)[inverse]


class MannWhitney(NamedTuple):
    """A two-sided Mann–Whitney U test of ``x`` against ``y`` (:func:`mann_whitney_u`)."""

    u: float  # U of x: #pairs with x > y, plus half the tied pairs
    u_y: float  # U of y = n_x n_y - u
    z: float  # continuity-corrected standard score of u (0 when there is no spread)
    p: float  # two-sided p-value of the normal approximation
    sd: float  # standard deviation of U under the null, ties corrected
    n_x: int
    n_y: int
    effect: float  # u / (n_x n_y) = P(X > Y) + P(X = Y) / 2 (NaN with an empty sample)


def mann_whitney_u(x: np.ndarray, y: np.ndarray) -> MannWhitney:
    """Two-sided Mann–Whitney U test, normal approximation with tie and continuity
    corrections (as ``scipy.stats.mannwhitneyu(..., method="asymptotic")``).

    ``U_x = R_x - n_x (n_x + 1) / 2`` from the midranks of the pooled sample; under the
    null its mean is ``n_x n_y / 2`` and its variance ``n_x n_y / 12 · ((n + 1) -
    Σ(t³ - t) / (n (n - 1)))`` over the groups of ``t`` tied values. ``z = (|U_x - mean|
    - 1/2) / sd`` (not below 0, with the sign of ``U_x - mean``) and ``p = P(|Z| ≥ |z|)``.
    When every value is tied there is no spread: ``z = 0``, ``p = 1``. Values may be
    ``±inf`` (ranked as values, ties included) but not NaN: say what a missing value
    is, e.g. with :func:`missing_last`.

    >>> r = mann_whitney_u(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, np.inf]))
    >>> r.u, r.u_y, round(r.p, 4)
    (0.0, 9.0, 0.0809)
    """
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    nx, ny = x.size, y.size
    if nx == 0 or ny == 0:
        return MannWhitney(math.nan, math.nan, math.nan, math.nan, math.nan, nx, ny, math.nan)
    pooled = np.concatenate([x, y])
    ranks = midranks(pooled)
    u = float(ranks[:nx].sum() - nx * (nx + 1) / 2.0)
    n = nx + ny
    _, counts = np.unique(pooled, return_counts=True)
    ties = float(np.sum(counts.astype(float) ** 3 - counts))
    var = nx * ny / 12.0 * ((n + 1) - ties / (n * (n - 1))) if n > 1 else 0.0
    mean = nx * ny / 2.0
    if var <= 0:
        z, p = 0.0, 1.0
    else:
        d = u - mean
        z = math.copysign(max(abs(d) - 0.5, 0.0), d) / math.sqrt(var)
        p = min(1.0, math.erfc(abs(z) / math.sqrt(2.0)))
    return MannWhitney(u, float(nx * ny - u), z, p, math.sqrt(max(var, 0.0)), nx, ny,
                       u / (nx * ny))


def percentile_of(value: float, sample: np.ndarray) -> float:
    """Where ``value`` falls in ``sample``, in percent: the share of the sample below it
    plus half the share equal to it (the mid-rank rule, so the median of a sample with
    an odd size is at 50). NaN in ``sample`` counts as ``+inf`` (:func:`missing_last`):
    above every finite value. NaN for an empty sample or a NaN value.

    >>> percentile_of(20.0, np.array([10.0, 20.0, 30.0, np.nan]))
    37.5
    """
    v = missing_last(sample).ravel()
    if v.size == 0 or math.isnan(value):
        return math.nan
    return float(100.0 * (np.sum(v < value) + 0.5 * np.sum(v == value)) / v.size)
