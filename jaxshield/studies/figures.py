"""Figures: the pieces every study draws with, and the paper-form score figure.

Every function draws from arrays it is given; :func:`paper_figure` also returns the
data it drew, so a figure can be checked against the table it came from. Figures are
saved with :func:`save` (PNG at 110 dpi, written atomically).

The paper-form figure has the paper's Figures 6 and 7 layout: per model, the score per
episode of one representative seed (:func:`representative_seed`) with its running
average, the solve score and a linear trend, above the same curves over all seeds
(median and interquartile band).

>>> representative_seed(np.array([30.0, 10.0, 20.0]))  # the median solver
2
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxshield.config import Config  # noqa: E402
from jaxshield.envs import EnvSpec, spec  # noqa: E402
from jaxshield.files import save_figure  # noqa: E402
from jaxshield.metrics import running_mean  # noqa: E402

MODE_COLOURS = {"none": "#1f77b4", "mask": "#ff7f0e", "reset": "#2ca02c",
                "backtrack": "#d62728"}
COLOURS = {"baseline": "#1f77b4", "proposed": "#d62728"}
MIN_SEEDS_FOR_BAND = 3  # episodes reached by fewer seeds are left out of the band


def save(fig: plt.Figure, path: str) -> None:
    """Save ``fig`` as a PNG at 110 dpi (atomically) and close it."""
    save_figure(fig, path, dpi=110)


def mode_colours(modes: Sequence[str]) -> list[str]:
    """The colour of each shield mode (grey for an unknown one)."""
    return [MODE_COLOURS.get(m, "grey") for m in modes]


# --------------------------------------------------------------------------- studies


def boxplot(ax: plt.Axes, data: list[np.ndarray], names: list[str],
            colours: list[str]) -> None:
    """One box per array (NaNs left out; an empty one gets no box) and every point."""
    clean = [d[~np.isnan(d)] for d in data]
    pos = [i for i, d in enumerate(clean) if d.size]
    if pos:
        parts = ax.boxplot([clean[i] for i in pos], positions=pos, widths=0.5, showfliers=False,
                           patch_artist=True)
        for patch, i in zip(parts["boxes"], pos, strict=True):
            patch.set_facecolor(colours[i])
            patch.set_alpha(0.5)
    for i, d in enumerate(clean):
        ax.scatter(np.full(d.size, i) + np.linspace(-0.12, 0.12, max(d.size, 1))[: d.size], d,
                   s=10, color=colours[i], zorder=3)
    ax.set_xticks(range(len(names)), names)
    ax.set_xlim(-0.6, len(names) - 0.4)


def event_bars(ax: plt.Axes, totals: list[dict], names: list[str],
               keys: Sequence[str]) -> None:
    """Grouped bars, one group per case: ``totals[i][key]`` for each of (three) ``keys``."""
    x = np.arange(len(names))
    for j, key in enumerate(keys):
        ax.bar(x + (j - 1) * 0.25, [t[key] for t in totals], width=0.25,
               label=key.replace("_", " "))
    ax.set_xticks(x, names)


# --------------------------------------------------------------------------- the paper's form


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


def _single(ax: plt.Axes, scores: np.ndarray, colour: str, title: str, halt: float | None,
            env: EnvSpec) -> dict:
    """One seed's scores, running average, trend and solve line (and its halt)."""
    scores = scores[~np.isnan(scores)]
    ep = np.arange(1, scores.size + 1)
    avg = running_mean(scores, 10)
    trend = _trend(ep.astype(float), scores)
    marker = "o" if scores.size < 20 else None
    ax.plot(ep, scores, color=colour, lw=1, alpha=0.8, marker=marker, ms=3, label="score")
    ax.plot(ep, avg, color="black", lw=1.5, label="running average (10)")
    ax.plot(ep, trend, color="grey", ls="--", lw=1, label="linear trend")
    ax.axhline(env.solve.score, color="green", ls=":", lw=1.2, label=f"{env.solve.score:g}")
    if halt is not None and not np.isnan(halt):
        ax.axvline(halt, color="black", lw=2)
        ax.annotate("halted", (halt, 0.9 * env.max_score), xytext=(4, 0),
                    textcoords="offset points")
    ax.set_xlim(0, max(10, scores.size + 1))
    ax.set_title(title)
    ax.set_xlabel("episode")
    ax.set_ylabel("score (steps survived)")
    ax.legend(loc="upper left", fontsize=7)
    return {"episode": ep.tolist(), "score": scores.tolist(), "running_average": avg.tolist(),
            "trend": trend.tolist()}


def _quartiles(scores: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per episode: q25, median, q75 over the seeds (NaN where too few reached it)."""
    with warnings.catch_warnings():  # episodes no seed reached give NaN quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        q = np.nanquantile(scores, [0.25, 0.5, 0.75], axis=0)
    few = np.sum(~np.isnan(scores), axis=0) < MIN_SEEDS_FOR_BAND  # one or two seeds say little
    return tuple(np.where(few, np.nan, a) for a in q)


def _band(ax: plt.Axes, scores: np.ndarray, colour: str, title: str,
          halted: np.ndarray | None, env: EnvSpec) -> dict:
    """All seeds: the median and interquartile band (and the share still running)."""
    ep = np.arange(1, scores.shape[1] + 1)
    q25, med, q75 = _quartiles(scores)
    running = np.sum(~np.isnan(scores), axis=0)
    ax.fill_between(ep, q25, q75, color=colour, alpha=0.25, label="interquartile range")
    ax.plot(ep, med, color=colour, lw=1.5,
            label=f"median over {scores.shape[0]} seeds (where ≥ {MIN_SEEDS_FOR_BAND} run)")
    ax.axhline(env.solve.score, color="green", ls=":", lw=1.2, label=f"{env.solve.score:g}")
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
    env: EnvSpec | None = None,
) -> dict:
    """Draw one paper-form figure (baseline | proposed) and save it to ``path``.

    Args:
      path: PNG path.
      title: figure title.
      seeds: ``[S]`` seed numbers (same seeds for both models).
      scores: ``{"baseline": [S, E], "proposed": [S, E]}`` NaN-padded scores.
      seed_index: which seed's curves go in the top row.
      halted_at: optional ``{name: [S]}`` 1-based halt episodes (NaN = none).
      env: the environment's spec, for its solve score and maximum score (default: the
        default configuration's environment).

    Returns:
      The plotted data, ``{name: {"seed": …, "single": {...}, "band": {...}}}``.
    """
    env = env or spec(Config().env_id)
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), constrained_layout=True)
    data = {}
    for col, name in enumerate(("baseline", "proposed")):
        s, seed = scores[name], int(seeds[seed_index])
        halt = None if halted_at is None else halted_at[name]
        data[name] = {
            "seed": seed,
            "single": _single(axes[0, col], s[seed_index], COLOURS[name],
                              f"{name}: seed {seed}",
                              None if halt is None else float(halt[seed_index]), env),
            "band": _band(axes[1, col], s, COLOURS[name], f"{name}: all seeds",
                          None if halt is None else ~np.isnan(halt), env),
        }
    top = max(env.max_score, float(np.nanmax([np.nanmax(v) for v in scores.values()] + [0])))
    for ax in axes.ravel():
        ax.set_ylim(0, top * 1.05)
    fig.suptitle(title)
    save(fig, path)
    return data
