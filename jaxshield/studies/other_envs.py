"""other_envs: Acrobot and MountainCar through the same code path as CartPole: the
shield's guarantee (no violation with ``reset``/``backtrack``, the model being exact)
and its cost per decision.

Their scores are not counts of steps, so ``seeds.csv`` leaves the steps lost empty.
:func:`run` runs the cases; :func:`report` draws the table, the figure and
``summary.md`` from the CSV files alone.

>>> [(labels["env"], labels["shield"]) for labels, _ in cases(QUICK)][:2]
[('Acrobot-v1', 'none'), ('Acrobot-v1', 'backtrack')]
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from jaxshield.bench import machine_words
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
from jaxshield.studies.figures import plt
from jaxshield.studies.tables import column, fmt, markdown, median, read_csv, select

DESCRIPTION = "The shield's guarantee and cost on Acrobot-v1 and MountainCar-v0."


# Every study module has the same interface (Settings, DEFAULT, QUICK, cases, run,
# report) and imports: the registry in jaxshield.studies relies on it, so the shape of
# these lines repeats across the study modules on purpose.
@dataclass(frozen=True)
class Settings:
    """other_envs: Acrobot and MountainCar through the same code path."""

    seeds: int = 8
    steps: int = 5_000
    depth: int = 4
    envs: tuple[str, ...] = ("Acrobot-v1", "MountainCar-v0")
    shields: tuple[str, ...] = ("none", "reset", "backtrack")


DEFAULT = Settings()
QUICK = Settings(seeds=3, steps=1_000, depth=2, shields=("none", "backtrack"))


def cases(s: Settings) -> list[Case]:
    """One case per (environment, shield), labelled ``{"env": e, "shield": sh}``."""
    return [({"env": e, "shield": sh}, base_config(s.steps, env_id=e, shield=sh, depth=s.depth))
            for e in s.envs for sh in s.shields]


@writes_folder("other_envs", DEFAULT)
def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """The shield's guarantee and cost on Acrobot and MountainCar (same code path)."""
    run_cases(out, s, cases(s), progress, steps_lost=False)
    return report(out, s)


def report(out: str, s: Settings) -> dict:
    """Table, figure and ``summary.md`` of :func:`run`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    agg = {(e, sh): aggregate(select(rows, env=e, shield=sh))
           for e in s.envs for sh in s.shields}
    draw(os.path.join(out, "other_envs.png"), rows, agg, s)
    text = summary(rows, agg, s)
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "summary": agg, "text": text, "out": out}


def table(rows: list[dict], agg: dict[tuple[str, str], dict]) -> str:
    """One row per (environment, shield), with its cost against the unshielded run."""
    head = ["environment", "shield", "violations (total)", "seeds violating",
            "dead ends", "backtracks", "resets",
            "episodes (median)", "µs / decision", "× unshielded"]
    body = []
    for (e, sh), a in agg.items():
        base = agg.get((e, "none"))
        slow = a["us_per_decision"] / base["us_per_decision"] if base else math.nan
        body.append([e, sh, fmt(a["violations"]), f"{a['seeds_violating']}/{a['seeds']}",
                     events(a, "dead_ends"), events(a, "backtracks"), events(a, "resets"),
                     fmt(median(column(select(rows, env=e, shield=sh), "episodes"))),
                     fmt(a["us_per_decision"], 1), f"{slow:.2f}"])
    return markdown(head, body)


def findings(agg: dict[tuple[str, str], dict], s: Settings) -> list[str]:
    """Per environment: the unshielded violations against each fallback shield's."""
    shielded = [sh for sh in s.shields if sh in ("reset", "backtrack")]
    said = []
    for e in s.envs:
        if "none" in s.shields:
            a = agg[e, "none"]
            said.append(f"- {e}: unshielded, {a['seeds_violating']} of {a['seeds']} seeds "
                        f"enter their region ({fmt(a['violations'])} violations); "
                        + "; ".join(f"`{sh}`: {fmt(agg[e, sh]['violations'])} violations, "
                                    f"{fmt(agg[e, sh]['us_per_decision'], 1)} µs per decision"
                                    for sh in shielded)
                        + f" (unshielded {fmt(a['us_per_decision'], 1)} µs).")
    return said


def summary(rows: list[dict], agg: dict[tuple[str, str], dict], s: Settings) -> str:
    """The text of ``summary.md``."""
    return (
        f"# Other environments: {s.seeds} seeds, {s.steps} decisions each\n\n"
        f"The same code path as CartPole (gymnax `step_env` as the exact model, one random "
        f"region per seed from `jaxshield.envs.spec(env_id).regions`), `{PRESET}` preset, "
        f"look-ahead depth {s.depth}, `on_violation=\"end_episode\"`. Learning need not "
        f"succeed here: the point is the guarantee (no violation with `reset`/`backtrack`, "
        f"since the model is exact) and its cost. µs / decision = 1 / "
        f"`Results.steps_per_second` (all seeds vmapped, compile excluded, on "
        f"{machine_words()}). {EVENTS_NOTE}\n\n"
        + table(rows, agg) + "\n\n" + "\n".join(findings(agg, s))
        + "\n\n![envs](other_envs.png)\n"
    )


def draw(path: str, rows: list[dict], agg: dict[tuple[str, str], dict], s: Settings) -> None:
    """Per environment: violations per seed over the cost of a decision, per shield."""
    fig, ax = plt.subplots(2, len(s.envs), figsize=(6 * len(s.envs), 8), squeeze=False,
                           constrained_layout=True)
    names, colours = list(s.shields), figures.mode_colours(s.shields)
    for j, e in enumerate(s.envs):
        figures.boxplot(ax[0, j], [column(select(rows, env=e, shield=sh), "violations")
                                   for sh in names], names, colours)
        ax[0, j].set_title(f"{e}: violations per seed")
        ax[1, j].bar(range(len(names)), [agg[e, sh]["us_per_decision"] for sh in names],
                     color=colours)
        ax[1, j].set_xticks(range(len(names)), names)
        ax[1, j].set_title(f"{e}: µs per decision (depth {s.depth})")
    fig.suptitle(f"Other environments: {PRESET} preset, one random region, {s.seeds} seeds × "
                 f"{s.steps} decisions")
    figures.save(fig, path)
