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
