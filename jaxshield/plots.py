"""Figures in the paper's form: score per episode with running average, the 190 line
and a linear trend, for one representative seed, above the same curves over all seeds
(median and interquartile band).

Every function draws from arrays it is given and returns the data it drew, so a figure
can be checked against the table it came from.
"""

from __future__ import annotations

import warnings

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxshield.metrics import SOLVE_SCORE, running_mean  # noqa: E402

COLOURS = {"baseline": "#1f77b4", "proposed": "#d62728"}
MIN_SEEDS_FOR_BAND = 3  # episodes reached by fewer seeds are left out of the band


def representative_seed(solved_at: np.ndarray) -> int:
    """Index of the seed whose solve episode is the median one (unsolved rank last)."""
    key = np.where(np.isnan(solved_at), np.inf, solved_at)
    order = np.argsort(key, kind="stable")
    return int(order[(len(order) - 1) // 2])


def _trend(episodes: np.ndarray, scores: np.ndarray) -> np.ndarray:
    if scores.size < 2:
        return scores.copy()
    slope, intercept = np.polyfit(episodes, scores, 1)
    return slope * episodes + intercept


def _single(ax, scores: np.ndarray, colour: str, title: str, halt: float | None) -> dict:
    scores = scores[~np.isnan(scores)]
    ep = np.arange(1, scores.size + 1)
    avg = running_mean(scores, 10)
    trend = _trend(ep.astype(float), scores)
    marker = "o" if scores.size < 20 else None
    ax.plot(ep, scores, color=colour, lw=1, alpha=0.8, marker=marker, ms=3, label="score")
    ax.plot(ep, avg, color="black", lw=1.5, label="running average (10)")
    ax.plot(ep, trend, color="grey", ls="--", lw=1, label="linear trend")
    ax.axhline(SOLVE_SCORE, color="green", ls=":", lw=1.2, label="190")
    if halt is not None and not np.isnan(halt):
        ax.axvline(halt, color="black", lw=2)
        ax.annotate("halted", (halt, 0.9 * 500), xytext=(4, 0), textcoords="offset points")
    ax.set_xlim(0, max(10, scores.size + 1))
    ax.set_title(title)
    ax.set_xlabel("episode")
    ax.set_ylabel("score (steps survived)")
    ax.legend(loc="upper left", fontsize=7)
    return {"episode": ep.tolist(), "score": scores.tolist(), "running_average": avg.tolist(),
            "trend": trend.tolist()}


def _band(ax, scores: np.ndarray, colour: str, title: str, halted: np.ndarray | None) -> dict:
    width = scores.shape[1]
    ep = np.arange(1, width + 1)
    with warnings.catch_warnings():  # episodes no seed reached give NaN quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        q25, med, q75 = np.nanquantile(scores, [0.25, 0.5, 0.75], axis=0)
    running = np.sum(~np.isnan(scores), axis=0)
    few = running < MIN_SEEDS_FOR_BAND  # a median of one or two seeds says little
    q25, med, q75 = (np.where(few, np.nan, a) for a in (q25, med, q75))
    ax.fill_between(ep, q25, q75, color=colour, alpha=0.25, label="interquartile range")
    ax.plot(ep, med, color=colour, lw=1.5,
            label=f"median over {scores.shape[0]} seeds (where ≥ {MIN_SEEDS_FOR_BAND} run)")
    ax.axhline(SOLVE_SCORE, color="green", ls=":", lw=1.2, label="190")
    ax.set_title(title)
    ax.set_xlabel("episode")
    ax.set_ylabel("score")
    if halted is not None and halted.any():
        twin = ax.twinx()
        twin.plot(ep, running / scores.shape[0], color="black", lw=1, ls="-.",
                  label="fraction of seeds still running")
        twin.set_ylim(0, 1.05)
        twin.set_ylabel("seeds still running")
        twin.legend(loc="upper right", fontsize=7)
    ax.legend(loc="upper left", fontsize=7)
    return {"episode": ep.tolist(), "median": np.nan_to_num(med, nan=-1).tolist(),
            "q25": np.nan_to_num(q25, nan=-1).tolist(), "q75": np.nan_to_num(q75, nan=-1).tolist(),
            "seeds_running": running.tolist()}


def paper_figure(
    path: str,
    title: str,
    seeds: np.ndarray,
    scores: dict[str, np.ndarray],
    seed_index: int,
    halted_at: dict[str, np.ndarray] | None = None,
) -> dict:
    """Draw one paper-style figure (baseline | proposed) and save it to ``path``.

    Args:
      path: PNG path.
      title: figure title.
      seeds: ``[S]`` seed numbers (same seeds for both models).
      scores: ``{"baseline": [S, E], "proposed": [S, E]}`` NaN-padded scores.
      seed_index: which seed's curves go in the top row.
      halted_at: optional ``{name: [S]}`` 1-based halt episodes (NaN = none).

    Returns:
      The plotted data, ``{name: {"seed": …, "single": {...}, "band": {...}}}``.
    """
    names = ["baseline", "proposed"]
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), constrained_layout=True)
    data = {}
    for col, name in enumerate(names):
        s = scores[name]
        halt = None if halted_at is None else halted_at[name]
        data[name] = {
            "seed": int(seeds[seed_index]),
            "single": _single(
                axes[0, col], s[seed_index], COLOURS[name],
                f"{name}: seed {int(seeds[seed_index])}",
                None if halt is None else float(halt[seed_index]),
            ),
            "band": _band(axes[1, col], s, COLOURS[name], f"{name}: all seeds",
                          None if halt is None else ~np.isnan(halt)),
        }
    top = max(500.0, float(np.nanmax([np.nanmax(v) for v in scores.values()] + [0])))
    for ax in axes.ravel():
        ax.set_ylim(0, top * 1.05)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return data
