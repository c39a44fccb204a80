"""compare_modes: every shield mode (none, mask, reset, backtrack) on the same seeds and
the same random regions: violations, shield events, the environment steps each loses,
episodes to solve and the cost of a decision.

:func:`run` runs the cases; :func:`report` draws the table, the figure and
``summary.md`` from the CSV files alone, so it can be rerun on a finished folder.

>>> [labels["mode"] for labels, _ in cases(QUICK)]
['none', 'mask', 'reset', 'backtrack']
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np
from matplotlib.ticker import PercentFormatter

from jaxshield import metrics as M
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
from jaxshield.studies.tables import (
    column,
    fmt,
    markdown,
    read_csv,
    score_rows,
    select,
    share,
    times_word,
)

DESCRIPTION = "Shield modes none, mask, reset and backtrack on the same seeds and regions."


# Every study module has the same interface (Settings, DEFAULT, QUICK, cases, run,
# report) and imports: the registry in jaxshield.studies relies on it, so the shape of
# these lines repeats across the study modules on purpose.
@dataclass(frozen=True)
class Settings:
    """compare_modes: every shield mode on the same seeds and regions."""

    seeds: int = 16
    steps: int = 20_000
    depth: int = 2  # shallow, so that dead ends occur
    modes: tuple[str, ...] = ("none", "mask", "reset", "backtrack")


DEFAULT = Settings()
QUICK = Settings(seeds=3, steps=1_000)


def cases(s: Settings) -> list[Case]:
    """One case per mode, labelled ``{"mode": m}``."""
    return [({"mode": m}, base_config(s.steps, shield=m, depth=s.depth)) for m in s.modes]


@writes_folder("compare_modes", DEFAULT)
def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """Every shield mode on the same seeds and the same random regions."""
    run_cases(out, s, cases(s), progress)
    return report(out, s)


def report(out: str, s: Settings) -> dict:
    """Table, figure and ``summary.md`` of :func:`run`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    episodes = read_csv(os.path.join(out, "episodes.csv"))
    env = spec(cases(s)[0][1].env_id)
    agg = {m: aggregate(select(rows, mode=m)) for m in s.modes}
    draw(os.path.join(out, "compare_modes.png"), rows, episodes, agg, s, env)
    text = summary(agg, s, env)
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "summary": agg, "text": text, "out": out}


# --------------------------------------------------------------------------- the table


def table(agg: dict[str, dict]) -> str:
    """One row per mode."""
    head = ["shield", "violations (total)", "seeds violating", "runs halted",
            "dead ends", "backtracks", "resets",
            "steps undone by backtracks (total, share)", "steps lost to resets (total, share)",
            "solved at: median (IQR)", "solved", "µs / decision"]
    body = [[m, fmt(a["violations"]), f"{a['seeds_violating']}/{a['seeds']}",
             f"{a['halted']}/{a['seeds']}", events(a, "dead_ends"), events(a, "backtracks"),
             events(a, "resets"), share(a["steps_undone"], a["env_steps"]),
             share(a["steps_lost_resets"], a["env_steps"]), a["solved"],
             f"{a['fraction_solved']:.0%}", fmt(a["us_per_decision"], 1)]
            for m, a in agg.items()]
    return markdown(head, body)


def findings(agg: dict[str, dict], s: Settings, env: EnvSpec) -> list[str]:
    """What the table says, one sentence per comparison the modes allow."""
    a_none, a_back = agg.get("none"), agg.get("backtrack")
    said = []
    if a_none and a_back:
        ratio = a_back["us_per_decision"] / a_none["us_per_decision"]
        cost = (f"×{ratio:.1f} the unshielded cost per decision" if ratio > 1.25 else
                f"about the unshielded cost per decision (×{ratio:.2f}: the look-ahead's "
                f"{tree_steps(env.num_actions, s.depth)} model steps are small beside the DQN "
                f"update, within this machine's timing noise)")
        said.append(
            f"- Unshielded, {a_none['seeds_violating']} of {a_none['seeds']} seeds enter "
            f"their region ({fmt(a_none['violations'])} violations in all); with "
            f"`backtrack` there are {fmt(a_back['violations'])}, at the price of "
            f"{fmt(a_back['steps_undone'])} undone steps "
            f"({lost_share(a_back, 'steps_undone'):.1%} of its real steps) and {cost}.")
    if "mask" in agg:
        a = agg["mask"]
        said.append(f"- `mask` has no fallback: at its {fmt(a['dead_ends'])} dead ends (in "
                    f"{a['dead_ends_seeds']} of {a['seeds']} seeds) it takes the agent's action "
                    f"anyway: {fmt(a['violations'])} violations.")
    if "reset" in agg:
        r = agg["reset"]
        said.append(f"- `reset` has {fmt(r['violations'])} violations and throws away "
                    f"{fmt(r['steps_lost_resets'])} steps of episodes cut short by a dead end "
                    f"({lost_share(r, 'steps_lost_resets'):.1%} of its real steps).")
    return said


def summary(agg: dict[str, dict], s: Settings, env: EnvSpec) -> str:
    """The text of ``summary.md``."""
    rule = env.solve
    return (
        f"# Shield modes compared: {s.seeds} seeds, {s.steps} decisions each\n\n"
        f"{env.env_id}, `{PRESET}` preset, look-ahead depth {s.depth}, one random invalid region "
        f"per seed (the same in every mode), `on_violation=\"end_episode\"`, so no run halts "
        f"(a violation ends its episode only). Solved = the paper's rule (a score ≥ "
        f"{rule.score:g} {times_word(rule.times)}), episode number over the seeds that "
        f"solve. µs / decision = 1 / `Results.steps_per_second`, all seeds vmapped, compile "
        f"excluded, on {machine_words()}.\n\n"
        f"Steps lost. *Undone by backtracks*: Σ over finished episodes of `length − score`, "
        f"the real steps taken that are not part of the surviving trajectory. *Lost to "
        f"resets*: Σ of the score (the surviving trajectory) of the episodes that a dead-end "
        f"reset cut short; in `reset` mode that is all their real steps, in `backtrack` "
        f"mode (reset as fallback) their undone steps are already counted in the first. "
        f"Shares are of all real environment steps. {EVENTS_NOTE}\n\n"
        + table(agg) + "\n\n" + "\n".join(findings(agg, s, env)) + "\n\n"
        "![modes](compare_modes.png)\n"
    )


# --------------------------------------------------------------------------- the figure


def _lost_panel(ax: plt.Axes, agg: dict[str, dict], names: list[str],
                colours: list[str]) -> None:
    """The share of real steps undone by backtracks, with those lost to resets on top."""
    x = np.arange(len(names))
    undone = [lost_share(agg[m], "steps_undone") for m in names]
    lost = [lost_share(agg[m], "steps_lost_resets") for m in names]
    ax.bar(x, undone, color=colours, label="undone by backtracks")
    ax.bar(x, lost, bottom=undone, color=colours, alpha=0.4, hatch="//",
           label="lost to resets")
    ax.set_xticks(x, names)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_title("share of environment steps lost")
    ax.legend(fontsize=8)


def _solved_panel(ax: plt.Axes, rows: list[dict], agg: dict[str, dict], names: list[str],
                  colours: list[str]) -> None:
    """Episodes to solve per seed, with the share of seeds that solve."""
    figures.boxplot(ax, [column(select(rows, mode=m), "solved_at") for m in names], names,
                    colours)
    for i, m in enumerate(names):
        ax.annotate(f"{agg[m]['fraction_solved']:.0%} solved", (i, 0), xytext=(0, 4),
                    textcoords="offset points", xycoords=("data", "axes fraction"),
                    ha="center", fontsize=8)
    ax.set_title("episodes to solve (paper rule; unsolved seeds left out)")


def _score_panel(ax: plt.Axes, episodes: list[dict], names: list[str], colours: list[str],
                 env: EnvSpec) -> None:
    """Median score per episode over the seeds (running mean of 10)."""
    for m, c in zip(names, colours, strict=True):
        scores = score_rows(select(episodes, mode=m))
        with warnings.catch_warnings():  # episodes no seed reached: NaN, quietly
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(scores, axis=0)
        med = med[: int(np.sum(np.sum(~np.isnan(scores), axis=0) >= scores.shape[0] / 2))]
        ax.plot(np.arange(1, med.size + 1), M.running_mean(med, 10), color=c, label=m)
    ax.axhline(env.solve.score, color="green", ls=":", lw=1)
    ax.set_xlabel("episode")
    ax.set_title("score: median over seeds (running mean of 10; episodes that at "
                 "least half the seeds reach)", fontsize=9)
    ax.legend(fontsize=8)


def draw(path: str, rows: list[dict], episodes: list[dict], agg: dict[str, dict],
         s: Settings, env: EnvSpec) -> None:
    """The six panels: violations, steps lost, events, solving, cost, scores."""
    fig, ax = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)
    names = list(s.modes)
    colours = figures.mode_colours(names)
    figures.boxplot(ax[0, 0], [column(select(rows, mode=m), "violations") for m in names],
                    names, colours)
    ax[0, 0].set_title("violations per seed")
    _lost_panel(ax[0, 1], agg, names, colours)
    figures.event_bars(ax[0, 2], [agg[m] for m in names], names, EVENTS)
    ax[0, 2].set_yscale("symlog")
    ax[0, 2].set_ylim(bottom=0)
    ax[0, 2].set_title("shield events (total over seeds)")
    ax[0, 2].legend(fontsize=8)
    _solved_panel(ax[1, 0], rows, agg, names, colours)
    ax[1, 1].bar(np.arange(len(names)), [agg[m]["us_per_decision"] for m in names],
                 color=colours)
    ax[1, 1].set_xticks(np.arange(len(names)), names)
    ax[1, 1].set_title("µs per decision (all seeds vmapped, compile excluded)")
    _score_panel(ax[1, 2], episodes, names, colours, env)
    fig.suptitle(f"Shield modes on the same {s.seeds} seeds and regions "
                 f"({env.env_id.split('-')[0]}, {PRESET} preset, depth {s.depth}, one region, "
                 f"violations end the episode)")
    figures.save(fig, path)
