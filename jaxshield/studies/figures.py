"""Figures: the pieces every study draws with, and the paper-form score figure.

Every function draws from arrays it is given; :func:`paper_figure` also returns the
data it drew, so a figure can be checked against the table it came from. Figures are
saved with :func:`save` (PNG at 110 dpi, written atomically).

The paper-form figure has the paper's Figures 6 and 7 layout, one column per case: the
score per episode of one representative seed (:func:`shown_seed`, the rule in
:data:`SEED_RULE`) with its running average, the solve score, a linear trend and, where
it halted, a halt marker, above the same curves over all seeds (median and interquartile
band, and the share of seeds still running where some halt). Legends sit under their
panels, outside the data.

>>> representative_seed(np.array([30.0, 10.0, 20.0]))  # the median solver
2
>>> shown_seed(np.array([np.nan, 40.0, np.nan]), np.array([2.0, np.nan, 5.0]))  # most halt
(2, 'median halt episode (5)')
"""

from __future__ import annotations

import textwrap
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

PANEL_COLOURS = ("#1f77b4", "#d62728", "#9467bd", "#8c564b")  # one per column, in order
HALT_COLOUR = "#ff7f0e"  # the halt marker: no curve of the figure has this colour
SOLVE_COLOUR = "#2ca02c"
SEED_RULE = ("the seed shown for a case is the one with the median halt episode where more "
             "than half of its seeds halt, else the one with the median solve episode "
             "(seeds that never halt, or never solve, rank last; the lower median for an "
             "even number of seeds, ties in seed order)")


def representative_seed(solved_at: np.ndarray) -> int:
    """Index of the seed whose solve episode is the median one (unsolved rank last)."""
    key = np.where(np.isnan(solved_at), np.inf, solved_at)
    order = np.argsort(key, kind="stable")
    return int(order[(len(order) - 1) // 2])


def shown_seed(solved_at: np.ndarray, halted_at: np.ndarray | None = None) -> tuple[int, str]:
    """The seed a single-run panel shows (:data:`SEED_RULE`) and why, as ``(index, reason)``.

    >>> shown_seed(np.array([30.0, 10.0, 20.0]))
    (2, 'median solve episode (20)')
    >>> shown_seed(np.array([np.nan] * 3), np.array([1.0, 6.0, 3.0]))
    (2, 'median halt episode (3)')
    """
    halted_at = None if halted_at is None else np.asarray(halted_at, float)
    if halted_at is not None and np.mean(~np.isnan(halted_at)) > 0.5:
        i = representative_seed(halted_at)
        return i, f"median halt episode ({halted_at[i]:.0f})"
    i = representative_seed(solved_at)
    value = solved_at[i]
    return i, ("median solve episode (never solved)" if np.isnan(value)
               else f"median solve episode ({value:.0f})")


def _trend(episodes: np.ndarray, scores: np.ndarray) -> np.ndarray:
    if scores.size < 2:
        return scores.copy()
    slope, intercept = np.polyfit(episodes, scores, 1)
    return slope * episodes + intercept


def _legend_below(ax: plt.Axes, handles: list, labels: list[str]) -> None:
    """A legend under the axes (outside the data), three entries a row."""
    ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3,
              fontsize=7, frameon=False)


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
    ax.axhline(env.solve.score, color=SOLVE_COLOUR, ls=":", lw=1.2,
               label=f"score {env.solve.score:g}")
    halted = halt is not None and not np.isnan(halt)
    if halted:
        k = int(halt)
        ax.axvline(halt, color=HALT_COLOUR, ls=":", lw=1.5)
        ax.plot([halt], [scores[k - 1] if k <= scores.size else 0.0], ls="none", marker="X",
                ms=11, color=HALT_COLOUR, markeredgecolor="black", zorder=5,
                label=f"halted (entered the region, episode {k})")
    ax.set_xlim(0, max(10, scores.size + 1))
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("episode")
    ax.set_ylabel("score (steps survived)")
    _legend_below(ax, *ax.get_legend_handles_labels())
    return {"episode": ep.tolist(), "score": scores.tolist(), "running_average": avg.tolist(),
            "trend": trend.tolist(), "halt_episode": float(halt) if halted else None}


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
            label=f"median of {scores.shape[0]} seeds (≥ {MIN_SEEDS_FOR_BAND} running)")
    ax.axhline(env.solve.score, color=SOLVE_COLOUR, ls=":", lw=1.2,
               label=f"score {env.solve.score:g}")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("episode")
    ax.set_ylabel("score")
    handles, labels = ax.get_legend_handles_labels()
    if halted is not None and halted.any():
        twin = ax.twinx()
        twin.plot(ep, running / scores.shape[0], color="dimgrey", lw=1.2, ls="-.",
                  label="share of seeds still running (right axis)")
        twin.set_ylim(0, 1.05)
        twin.set_ylabel("share of seeds still running")
        more = twin.get_legend_handles_labels()
        handles, labels = handles + more[0], labels + more[1]
    _legend_below(ax, handles, labels)
    return {"episode": ep.tolist(), "median": np.nan_to_num(med, nan=-1).tolist(),
            "q25": np.nan_to_num(q25, nan=-1).tolist(), "q75": np.nan_to_num(q75, nan=-1).tolist(),
            "seeds_running": running.tolist()}


def paper_figure(
    path: str,
    title: str,
    seeds: np.ndarray,
    scores: dict[str, np.ndarray],
    seed_index: dict[str, int] | int,
    halted_at: dict[str, np.ndarray] | None = None,
    env: EnvSpec | None = None,
    caption: str = "",
) -> dict:
    """Draw one paper-form figure, one column per case, and save it to ``path``.

    Args:
      path: PNG path.
      title: figure title.
      seeds: ``[S]`` seed numbers (the same seeds for every case).
      scores: ``{case: [S, E]}`` NaN-padded scores, one column per case, in order.
      seed_index: which seed's curves go in the top row: one index for every case, or
        ``{case: index}`` (e.g. from :func:`shown_seed`).
      halted_at: optional ``{case: [S]}`` 1-based halt episodes (NaN = none).
      env: the environment's spec, for its solve score and maximum score (default: the
        default configuration's environment).
      caption: a line under the title (e.g. how the shown seeds were chosen).

    Returns:
      The plotted data, ``{case: {"seed": …, "single": {...}, "band": {...}}}``.
    """
    env = env or spec(Config().env_id)
    names = list(scores)
    fig, axes = plt.subplots(2, len(names), figsize=(5.2 * len(names), 8.6),
                             constrained_layout=True, squeeze=False)
    data = {}
    for col, name in enumerate(names):
        colour = PANEL_COLOURS[col % len(PANEL_COLOURS)]
        index = seed_index if isinstance(seed_index, int) else seed_index[name]
        s, seed = scores[name], int(seeds[index])
        halt = None if halted_at is None else halted_at[name]
        data[name] = {
            "seed": seed,
            "single": _single(axes[0, col], s[index], colour, f"{name}: seed {seed}",
                              None if halt is None else float(halt[index]), env),
            "band": _band(axes[1, col], s, colour, f"{name}: all seeds",
                          None if halt is None else ~np.isnan(halt), env),
        }
    top = max(env.max_score, float(np.nanmax([np.nanmax(v) for v in scores.values()] + [0])))
    for ax in axes.ravel():
        ax.set_ylim(0, top * 1.05)
    width = int(fig.get_figwidth() * 72 / 6.5)  # characters of about 10 pt a line
    fig.suptitle("\n".join([title, *textwrap.wrap(caption, width)]), fontsize=10)
    save(fig, path)
    return data
