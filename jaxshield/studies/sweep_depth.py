"""sweep_depth: the backtrack shield at look-ahead depth ``n`` (the cost of a decision
against the ``2**(n+1)`` of the tree, violations, shield events, episodes to solve),
then a memory × threshold grid at a fixed depth.

:func:`run` runs the cases; :func:`report` draws the two tables, the two figures and
``summary.md`` from the CSV files alone.

>>> [(labels["part"], labels["depth"]) for labels, _ in cases(QUICK)]
[('depth', 0), ('depth', 2), ('memory', 2), ('memory', 2)]
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
from matplotlib.ticker import PercentFormatter

from jaxshield.bench import machine_words
from jaxshield.envs import EnvSpec, spec
from jaxshield.files import write_atomic
from jaxshield.lookahead import tree_steps
from jaxshield.studies import figures
from jaxshield.studies.cases import (
    EVENTS,
    EVENTS_NOTE,
    PRESET,
    Case,
    aggregate,
    base_config,
    events,
    lost_share,
    run_cases,
    writes_folder,
)
from jaxshield.studies.figures import plt
from jaxshield.studies.tables import column, fmt, markdown, read_csv, select, share

DESCRIPTION = "Look-ahead depth (cost against 2^(n+1)), then memory and threshold."
COLOUR = "#d62728"


# Every study module has the same interface (Settings, DEFAULT, QUICK, cases, run,
# report) and imports: the registry in jaxshield.studies relies on it, so the shape of
# these lines repeats across the study modules on purpose.
@dataclass(frozen=True)
class Settings:
    """sweep_depth: look-ahead depth, then a memory × thresh grid at a fixed depth."""

    seeds: int = 8
    steps: int = 8_000
    depths: tuple[int, ...] = (0, 1, 2, 4, 6, 8, 10, 12)
    grid_depth: int = 2
    grid: tuple[tuple[int, int], ...] = ((8, 1), (8, 4), (32, 1), (32, 4))  # (memory, thresh)


DEFAULT = Settings()
QUICK = Settings(seeds=3, steps=1_000, depths=(0, 2), grid=((8, 1), (32, 4)))


def cases(s: Settings) -> list[Case]:
    """Each depth at memory 32, thresh 2 (``part="depth"``), then each grid cell."""
    depth = [({"part": "depth", "depth": n, "memory": 32, "thresh": 2},
              base_config(s.steps, shield="backtrack", depth=n)) for n in s.depths]
    grid = [({"part": "memory", "depth": s.grid_depth, "memory": m, "thresh": t},
             base_config(s.steps, shield="backtrack", depth=s.grid_depth, memory=m, thresh=t))
            for m, t in s.grid]
    return depth + grid


@writes_folder("sweep_depth", DEFAULT)
def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """Look-ahead depth ``n`` (cost against ``2**(n+1)``), then memory × thresh."""
    run_cases(out, s, cases(s), progress)
    return report(out, s)


def report(out: str, s: Settings) -> dict:
    """Tables, figures and ``summary.md`` of :func:`run`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    env = spec(cases(s)[0][1].env_id)
    by_depth = {n: aggregate(select(rows, part="depth", depth=n)) for n in s.depths}
    by_cell = {(m, t): aggregate(select(rows, part="memory", memory=m, thresh=t))
               for m, t in s.grid}
    draw_depth(os.path.join(out, "sweep_depth.png"), rows, by_depth, s)
    draw_memory(os.path.join(out, "sweep_memory.png"), rows, by_cell, s)
    text = summary(by_depth, by_cell, s, env)
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "depth": by_depth, "grid": by_cell, "text": text, "out": out}


# --------------------------------------------------------------------------- the tables


def depth_table(by_depth: dict[int, dict], env: EnvSpec) -> str:
    """One row per depth."""
    head = ["depth n", "model steps / decision", "violations (total)", "seeds violating",
            "dead ends", "backtracks", "resets",
            "solved at: median (IQR)", "solved", "µs / decision"]
    return markdown(head, [
        [n, tree_steps(env.num_actions, n), fmt(a["violations"]),
         f"{a['seeds_violating']}/{a['seeds']}", events(a, "dead_ends"),
         events(a, "backtracks"), events(a, "resets"), a["solved"],
         f"{a['fraction_solved']:.0%}", fmt(a["us_per_decision"], 1)]
        for n, a in by_depth.items()])


def grid_table(by_cell: dict[tuple[int, int], dict]) -> str:
    """One row per (memory, thresh) cell."""
    head = ["memory m", "thresh", "dead ends", "backtracks",
            "resets", "steps undone (total, share)", "violations (total)",
            "solved at: median (IQR)", "solved", "µs / decision"]
    return markdown(head, [
        [m, t, events(a, "dead_ends"), events(a, "backtracks"), events(a, "resets"),
         share(a["steps_undone"], a["env_steps"]), fmt(a["violations"]), a["solved"],
         f"{a['fraction_solved']:.0%}", fmt(a["us_per_decision"], 1)]
        for (m, t), a in by_cell.items()])


def growth(by_depth: dict[int, dict]) -> tuple[float, float, float, float]:
    """``(n before last, last n, cost ratio between them, the tree's own ratio)``."""
    depths = sorted(by_depth)
    ns = np.array(depths, float)
    us = np.array([by_depth[n]["us_per_decision"] for n in depths])
    ratio = us[-1] / us[-2] if len(us) > 1 else math.nan
    step = (ns[-1] - ns[-2]) if len(ns) > 1 else math.nan
    return ns[-2], ns[-1], ratio, 2 ** step


def summary(by_depth: dict[int, dict], by_cell: dict[tuple[int, int], dict], s: Settings,
            env: EnvSpec) -> str:
    """The text of ``summary.md``."""
    n0, n1, ratio, tree = growth(by_depth)
    return (
        f"# Look-ahead depth, memory and threshold: {s.seeds} seeds, {s.steps} decisions "
        f"each\n\n"
        f"{env.env_id}, `{PRESET}` preset, `shield=\"backtrack\"`, one random invalid region per "
        f"seed, `on_violation=\"end_episode\"`. Depth 0 means the shield is on but looks "
        f"nowhere: every action is admissible, so it never meets a dead end. µs / decision "
        f"= 1 / `Results.steps_per_second` (one whole training decision, DQN step included, "
        f"all seeds vmapped, compile excluded, on {machine_words()}); a look-ahead of "
        f"depth n costs 2^(n+1) − 2 model steps. {EVENTS_NOTE}\n\n"
        f"## Depth (memory 32, thresh 2)\n\n{depth_table(by_depth, env)}\n\n"
        f"From n = {n0:.0f} to n = {n1:.0f} the cost grows ×{ratio:.1f} "
        f"(the tree alone: ×{tree:.0f}); at small n the DQN's own work dominates. "
        f"Timings come from one run on a shared machine: the memory × thresh rows below, "
        f"whose cost should barely differ, show its noise.\n\n"
        f"![depth](sweep_depth.png)\n\n"
        f"## Memory and threshold (depth {s.grid_depth})\n\n{grid_table(by_cell)}\n\n"
        f"![memory](sweep_memory.png)\n"
    )


# --------------------------------------------------------------------------- the figures


def _cost_panel(ax: plt.Axes, ns: np.ndarray, us: np.ndarray, depths: list[int]) -> None:
    """µs per decision against depth, beside a 2^(n+1) line through the largest n."""
    ax.plot(ns, us, "o-", color=COLOUR, label="measured (training decision)")
    line = us[-1] * 2.0 ** (ns - ns[-1])  # c · 2^(n+1), scaled to the largest n
    ax.plot(ns, line, "--", color="grey", label="∝ 2^(n+1), through the largest n")
    if 0 in depths:  # the look-ahead's own share: what a decision costs beyond depth 0
        extra = np.where(us - us[0] > 0, us - us[0], np.nan)
        ax.plot(ns[1:], extra[1:], "s:", color="#9467bd", label="minus depth 0 (look-ahead)")
    ax.set_yscale("log")
    ax.set_xlabel("look-ahead depth n")
    ax.set_ylabel("µs per decision")
    ax.set_title("cost of one decision (all seeds vmapped)")
    ax.legend(fontsize=8)


def draw_depth(path: str, rows: list[dict], by_depth: dict[int, dict], s: Settings) -> None:
    """Cost, violations and events, and episodes to solve, against depth."""
    depths = sorted(s.depths)
    ns = np.array(depths, float)
    us = np.array([by_depth[n]["us_per_decision"] for n in depths])
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    _cost_panel(ax[0], ns, us, depths)
    for key, lab in (("violations", "violations"), ("dead_ends", "dead ends"),
                     ("backtracks", "backtracks"), ("resets", "resets")):
        ax[1].plot(ns, [by_depth[n][key] for n in depths], "o-", label=lab)
    ax[1].set_yscale("symlog")
    ax[1].set_xlabel("look-ahead depth n")
    ax[1].set_title("violations and shield events (total over seeds)")
    ax[1].legend(fontsize=8)
    solved = [column(select(rows, part="depth", depth=n), "solved_at") for n in depths]
    figures.boxplot(ax[2], solved, [str(n) for n in depths], [COLOUR] * len(depths))
    ax[2].set_xlabel("look-ahead depth n")
    ax[2].set_title("episodes to solve (paper rule; unsolved left out)")
    fig.suptitle(f"Depth sweep: backtrack shield, one region, {s.seeds} seeds × "
                 f"{s.steps} decisions (depth 0: shield on, every action admissible)")
    figures.save(fig, path)


def draw_memory(path: str, rows: list[dict], by_cell: dict[tuple[int, int], dict],
                s: Settings) -> None:
    """Events, steps undone and episodes to solve per (memory, thresh) cell."""
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    names = [f"m={m}\nthresh={t}" for m, t in s.grid]
    x = np.arange(len(names))
    figures.event_bars(ax[0], [by_cell[c] for c in s.grid], names, EVENTS)
    ax[0].set_title("shield events (total over seeds)")
    ax[0].legend(fontsize=8)
    ax[1].bar(x, [lost_share(by_cell[c], "steps_undone") for c in s.grid], color=COLOUR)
    ax[1].set_xticks(x, names)
    ax[1].yaxis.set_major_formatter(PercentFormatter(1.0))
    ax[1].set_title("share of real steps undone by backtracks")
    figures.boxplot(ax[2], [column(select(rows, part="memory", memory=m, thresh=t), "solved_at")
                            for m, t in s.grid], names, [COLOUR] * len(names))
    ax[2].set_title("episodes to solve (paper rule)")
    fig.suptitle(f"Memory m and threshold at depth {s.grid_depth} (backtrack shield, one "
                 f"region, {s.seeds} seeds × {s.steps} decisions)")
    figures.save(fig, path)
