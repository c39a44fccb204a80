"""Cases: a study's configurations, run on the same seeds, as tidy rows and totals.

A study is a list of *cases*, ``(labels, Config)`` pairs whose labels (e.g.
``{"mode": "reset"}``) become the first columns of its CSV files. :func:`run_cases`
writes ``config.json``, runs every case through :func:`jaxshield.run` on the same seeds
(so a seed's random regions are the same in every case) and rewrites ``seeds.csv``
(:func:`seed_rows`) and ``episodes.csv`` (:func:`episode_rows`) as each case ends, so a
later failure loses nothing already computed. :func:`aggregate` adds up the rows of
one case, read back from ``seeds.csv``, to the numbers its table row shows.

>>> cfg = base_config(1_000, shield="backtrack", depth=2)
>>> (cfg.invalid_regions, cfg.on_violation, label({"mode": "backtrack", "depth": 2}))
(1, 'end_episode', 'mode=backtrack, depth=2')
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from jaxshield.config import Config
from jaxshield.files import write_json
from jaxshield.results import EPISODE_COLUMNS, Results, run
from jaxshield.studies.tables import column, fmt, median, median_iqr, read_csv, write_csv

Case = tuple[dict, Config]

# The columns of seeds.csv after the case's labels (steps lost: the package doc).
SEED_FIELDS = ("seed", "violations", "halted", "resets", "backtracks", "dead_ends",
               "interventions", "episodes", "env_steps", "steps_undone", "steps_lost_resets",
               "solved_at", "us_per_decision", "wall_time_s", "compile_time_s")
# The shield's events, totalled per case with the number of seeds that had any.
EVENTS = ("dead_ends", "backtracks", "resets")
EVENTS_NOTE = ("Dead ends, backtracks and resets: the total over all seeds, with the number "
               "of seeds that had any.")


# The studies' learner: the published network and schedule with one batch step per
# decision (the ``batched`` preset), several times cheaper than the published sequence
# of 20 single-sample steps; the studies are about the shield, not the learner.
PRESET = "batched"


def base_config(steps: int, **kw) -> Config:
    """The studies' common configuration: the :data:`PRESET`, one region, violations
    end the episode (``kw`` overrides any of it)."""
    kw = {"invalid_regions": 1, **kw}
    return Config(preset=PRESET, total_steps=steps, on_violation="end_episode", **kw)


def label(labels: dict) -> str:
    """A case's name in progress lines: ``key=value, …``."""
    return ", ".join(f"{k}={v}" for k, v in labels.items())


def seed_rows(labels: dict, res: Results, steps_lost: bool = True) -> list[dict]:
    """One tidy row per seed: the ``labels``, then :data:`SEED_FIELDS`.

    ``steps_lost=False`` leaves the steps undone and lost to resets empty (NaN), for
    environments whose score is not a count of steps.
    """
    rows = []
    us = 1e6 / res.steps_per_second
    for i, seed in enumerate(res.seeds):
        n = int(res.episodes[i])
        score, length = res.episode_returns[i, :n], res.episode_lengths[i, :n]
        reset_ep = res.episode_resets[i, :n] > 0
        undone = float(np.sum(length - score)) if steps_lost else math.nan
        lost = float(np.sum(score[reset_ep])) if steps_lost else math.nan
        rows.append({
            **labels, "seed": int(seed), "violations": int(res.violations[i]),
            "halted": int(res.halted[i]), "resets": int(res.resets[i]),
            "backtracks": int(res.backtracks[i]), "dead_ends": int(res.dead_ends[i]),
            "interventions": int(res.interventions[i]), "episodes": n,
            "env_steps": int(res.env_steps[i]), "steps_undone": undone,
            "steps_lost_resets": lost, "solved_at": float(res.solved_at[i]),
            "us_per_decision": us, "wall_time_s": res.wall_time,
            "compile_time_s": res.compile_time,
        })
    return rows


def episode_rows(labels: dict, res: Results) -> list[dict]:
    """One tidy row per finished episode: the ``labels``, then ``EPISODE_COLUMNS``."""
    return [{**labels, **{k: row[k] for k in EPISODE_COLUMNS}} for row in res.episodes_table()]


def write_config(out: str, settings: object, cases: list[Case]) -> None:
    """``config.json``: the settings and every case's labels and configuration."""
    write_json(os.path.join(out, "config.json"), {
        "settings": dataclasses.asdict(settings),
        "cases": [{"labels": labels, "config": cfg.to_dict()} for labels, cfg in cases],
    }, indent=2)


def run_cases(out: str, settings: object, cases: list[Case], progress: bool = True,
              steps_lost: bool = True) -> list[dict]:
    """Write ``config.json``, run every case on seeds ``0 … settings.seeds - 1`` and
    rewrite ``seeds.csv`` and ``episodes.csv`` as each ends.

    Returns the rows of ``seeds.csv`` read back.
    """
    write_config(out, settings, cases)
    seeds = list(range(settings.seeds))
    label_fields = tuple(cases[0][0])
    per_seed, per_episode = [], []
    for labels, cfg in cases:
        name = label(labels)
        if progress:
            print(f"[{name}] {len(seeds)} seeds × {cfg.total_steps} decisions", flush=True)
        res = run(cfg, seeds, progress=progress, label=name)
        per_seed.extend(seed_rows(labels, res, steps_lost))
        per_episode.extend(episode_rows(labels, res))
        write_csv(os.path.join(out, "seeds.csv"), per_seed, label_fields + SEED_FIELDS)
        write_csv(os.path.join(out, "episodes.csv"), per_episode,
                  label_fields + EPISODE_COLUMNS)
    return read_csv(os.path.join(out, "seeds.csv"))


def aggregate(rows: list[dict]) -> dict:
    """What one case's per-seed rows add up to: the numbers every table draws from."""
    solved = column(rows, "solved_at")
    return {
        "seeds": len(rows),
        "violations": float(column(rows, "violations").sum()),
        "seeds_violating": int((column(rows, "violations") > 0).sum()),
        "halted": int(column(rows, "halted").sum()),
        **{k: float(column(rows, k).sum()) for k in EVENTS},
        **{f"{k}_seeds": int((column(rows, k) > 0).sum()) for k in EVENTS},
        "env_steps": float(column(rows, "env_steps").sum()),
        "steps_undone": float(column(rows, "steps_undone").sum()),
        "steps_lost_resets": float(column(rows, "steps_lost_resets").sum()),
        "solved": median_iqr(solved),
        "solved_median": median(solved),
        "fraction_solved": float(np.mean(~np.isnan(solved))),
        "us_per_decision": float(column(rows, "us_per_decision")[0]),
        "wall_time_s": float(column(rows, "wall_time_s")[0]),
    }


def events(agg: dict, key: str) -> str:
    """A shield event's cell, ``total (seeds with any/seeds)``, from :func:`aggregate`.

    >>> events({"resets": 12.0, "resets_seeds": 3, "seeds": 8}, "resets")
    '12 (3/8)'
    """
    return f"{fmt(agg[key])} ({agg[key + '_seeds']}/{agg['seeds']})"


def lost_share(agg: dict, key: str) -> float:
    """``agg[key]`` as a share of the case's real environment steps."""
    return agg[key] / max(agg["env_steps"], 1)
