"""many_regions: ``k`` random invalid regions per seed, unshielded and shielded:
violations, dead ends, backtracks, resets and episodes to solve as ``k`` grows.

:func:`run` runs the cases; :func:`report` draws the table, the figure and
``summary.md`` from the CSV files alone.

>>> [(labels["regions"], labels["shield"]) for labels, _ in cases(QUICK)]
[(1, 'none'), (1, 'backtrack'), (4, 'none'), (4, 'backtrack')]
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from jaxshield import metrics as M
from jaxshield.envs import EnvSpec, spec
from jaxshield.files import write_atomic
from jaxshield.studies import figures
from jaxshield.studies.cases import (
    EVENTS_NOTE,
    PRESET,
    Case,
    aggregate,
    base_config,
    events,
    run_cases,
    writes_folder,
)
from jaxshield.studies.figures import MODE_COLOURS, plt
from jaxshield.studies.tables import column, fmt, markdown, read_csv, select

DESCRIPTION = "k random invalid regions per seed, unshielded and shielded."


# Every study module has the same interface (Settings, DEFAULT, QUICK, cases, run,
# report) and imports: the registry in jaxshield.studies relies on it, so the shape of
# these lines repeats across the study modules on purpose.
@dataclass(frozen=True)
class Settings:
    """many_regions: k random invalid regions per seed, unshielded and shielded."""

    seeds: int = 8
    steps: int = 10_000
    depth: int = 2
    regions: tuple[int, ...] = (1, 2, 4, 8)
    shields: tuple[str, ...] = ("none", "backtrack")


DEFAULT = Settings()
QUICK = Settings(seeds=3, steps=1_000, regions=(1, 4))


def cases(s: Settings) -> list[Case]:
    """One case per (regions, shield), labelled ``{"regions": k, "shield": sh}``."""
    return [({"regions": k, "shield": sh}, base_config(s.steps, shield=sh, depth=s.depth,
                                                       invalid_regions=k))
            for k in s.regions for sh in s.shields]


@writes_folder("many_regions", DEFAULT)
def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """``k`` random invalid regions per seed, without and with the shield."""
    run_cases(out, s, cases(s), progress)
    return report(out, s)


def report(out: str, s: Settings) -> dict:
    """Table, figure and ``summary.md`` of :func:`run`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    env = spec(cases(s)[0][1].env_id)
    agg = {(k, sh): aggregate(select(rows, regions=k, shield=sh))
           for k in s.regions for sh in s.shields}
    draw(os.path.join(out, "many_regions.png"), rows, agg, s, env)
    text = summary(agg, s, env)
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "summary": agg, "text": text, "out": out}


def table(agg: dict[tuple[int, str], dict]) -> str:
    """One row per (regions, shield)."""
    head = ["regions k", "shield", "violations (total)", "seeds violating",
            "dead ends", "backtracks", "resets",
            "solved at: median (IQR)", "solved"]
    return markdown(head, [
        [k, sh, fmt(a["violations"]), f"{a['seeds_violating']}/{a['seeds']}",
         events(a, "dead_ends"), events(a, "backtracks"), events(a, "resets"), a["solved"],
         f"{a['fraction_solved']:.0%}"] for (k, sh), a in agg.items()])


def summary(agg: dict[tuple[int, str], dict], s: Settings, env: EnvSpec) -> str:
    """The text of ``summary.md``."""
    return (
        f"# Many invalid regions: {s.seeds} seeds, {s.steps} decisions each\n\n"
        f"{env.env_id}, `{PRESET}` preset, look-ahead depth {s.depth}, `k` random invalid regions "
        f"per seed (drawn from the seed's key, the same for both shields), "
        f"`on_violation=\"end_episode\"`. Solved = the paper's rule. {EVENTS_NOTE}\n\n"
        f"{table(agg)}\n\n"
        f"![regions](many_regions.png)\n"
    )


# --------------------------------------------------------------------------- the figure


def _solved_band(ax: plt.Axes, rows: list[dict], agg: dict, ks: np.ndarray, sh: str,
                 s: Settings, colour: str) -> None:
    """One shield's median episode to solve against k, its IQR band and solved share."""
    ax.plot(ks, [agg[k, sh]["solved_median"] for k in s.regions], "o-", color=colour,
            label=f"{sh}: median")
    sol = [M.spread(column(select(rows, regions=k, shield=sh), "solved_at"))
           for k in s.regions]
    ax.fill_between(ks, [v["q25"] for v in sol], [v["q75"] for v in sol], color=colour,
                    alpha=0.2)
    for x, k in zip(ks, s.regions, strict=True):
        if not np.isnan(agg[k, sh]["solved_median"]):
            ax.annotate(f"{agg[k, sh]['fraction_solved']:.0%}",
                        (x, agg[k, sh]["solved_median"]), xytext=(4, 4),
                        textcoords="offset points", fontsize=7, color=colour)


def _events_panel(ax: plt.Axes, agg: dict, ks: np.ndarray, s: Settings) -> None:
    """Dead ends, backtracks and resets of every shield that looks ahead, against k."""
    for sh in [sh for sh in s.shields if sh != "none"]:
        for key, style in (("dead_ends", "o-"), ("backtracks", "s--"), ("resets", "^:")):
            ax.plot(ks, [agg[k, sh][key] for k in s.regions], style,
                    label=f"{sh}: {key.replace('_', ' ')}")
    ax.set_yscale("symlog")
    ax.set_title("shield events (total over seeds)")
    ax.legend(fontsize=8)


def draw(path: str, rows: list[dict], agg: dict[tuple[int, str], dict], s: Settings,
         env: EnvSpec) -> None:
    """Violations, shield events and episodes to solve against the number of regions."""
    ks = np.arange(len(s.regions), dtype=float)  # evenly spaced, labelled with k
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    for sh in s.shields:
        c = MODE_COLOURS.get(sh, "grey")
        ax[0].plot(ks, [agg[k, sh]["violations"] for k in s.regions], "o-", color=c, label=sh)
        _solved_band(ax[2], rows, agg, ks, sh, s, c)
    ax[0].set_yscale("symlog")
    ax[0].set_title("violations (total over seeds)")
    ax[0].legend(fontsize=8)
    _events_panel(ax[1], agg, ks, s)
    ax[2].set_title("episodes to solve (paper rule, IQR band; seeds that solve, "
                    "share marked)", fontsize=9)
    ax[2].legend(fontsize=8)
    for a in ax:
        a.set_xticks(ks, [str(k) for k in s.regions])
        a.set_xlabel("random invalid regions per seed")
    fig.suptitle(f"Many regions: {env.env_id.split('-')[0]}, {PRESET} preset, depth {s.depth}, "
                 f"{s.seeds} seeds × {s.steps} decisions")
    figures.save(fig, path)
