"""Studies beyond the paper: what each shield mode costs, how depth, memory, threshold
and the number of regions matter, other environments, and a picture of one backtrack.

Each study is a function ``study(out, settings, progress=True) -> dict`` that runs its
configurations through :func:`jaxshield.run` on the same seeds (so a seed's random
regions are the same in every case) and writes, to its own folder, as each piece is
ready:

- ``seeds.csv``: tidy, one row per (case, seed) with the per-seed totals (and, for
  CartPole, the environment steps lost to backtracks and resets, defined below);
  ``episodes.csv``: one row per (case, seed, episode); the timeline writes
  ``timeline.csv`` instead, one row per decision of the episode it draws;
- one or two figures (PNG);
- ``summary.md``: the table(s), computed from the CSV read back, and what they say;
- ``config.json``: the settings and every configuration.

:func:`main` is the command line of every study (``--seeds``, ``--steps``, ``--out``,
``--quick``; a bad argument exits with status 2 and one line); the scripts in
``experiments/`` only call it.

Steps lost (CartPole, where an episode's score is the number of steps of its surviving
trajectory). *Undone by backtracks*: per finished episode, ``length - score``, the real
steps taken that are not part of the surviving trajectory (a backtrack of age ``k``
undoes ``k`` steps). *Lost to resets*: per finished episode ended by a dead-end reset,
its score, the surviving trajectory thrown away (in ``reset`` mode that is every real
step of the episode; in ``backtrack`` mode a reset is the fallback when the history is
too short or the episode's backtrack budget is spent, and its undone steps are already
counted above). Decisions after a seed's last episode end are in no finished episode
and are not counted.

>>> sorted(STUDIES)
['backtrack_timeline', 'compare_modes', 'many_regions', 'other_envs', 'sweep_depth']
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import PercentFormatter  # noqa: E402

from jaxshield import metrics as M  # noqa: E402
from jaxshield.args import Parser, UsageError, positive_int, writable_folder  # noqa: E402
from jaxshield.config import Config  # noqa: E402
from jaxshield.envs import make_env, observe  # noqa: E402
from jaxshield.lookahead import tree_steps  # noqa: E402
from jaxshield.paper import write_atomic  # noqa: E402
from jaxshield.results import Results, run  # noqa: E402
from jaxshield.train import make_parts  # noqa: E402

MODE_COLOURS = {"none": "#1f77b4", "mask": "#ff7f0e", "reset": "#2ca02c",
                "backtrack": "#d62728"}
SEED_FIELDS = ("seed", "violations", "halted", "resets", "backtracks", "dead_ends",
               "interventions", "episodes", "env_steps", "steps_undone", "steps_lost_resets",
               "solved_at", "us_per_decision", "wall_time_s", "compile_time_s")
EPISODE_FIELDS = ("seed", "episode", "score", "length", "violations", "backtracks", "resets",
                  "dead_ends", "interventions")


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class CompareSettings:
    """compare_modes: every shield mode on the same seeds and regions."""

    seeds: int = 16
    steps: int = 20_000
    depth: int = 2  # shallow, so that dead ends occur
    modes: tuple[str, ...] = ("none", "mask", "reset", "backtrack")


@dataclass(frozen=True)
class DepthSettings:
    """sweep_depth: look-ahead depth, then a memory × thresh grid at a fixed depth."""

    seeds: int = 8
    steps: int = 8_000
    depths: tuple[int, ...] = (0, 1, 2, 4, 6, 8, 10, 12)
    grid_depth: int = 2
    grid: tuple[tuple[int, int], ...] = ((8, 1), (8, 4), (32, 1), (32, 4))  # (memory, thresh)


@dataclass(frozen=True)
class RegionSettings:
    """many_regions: k random invalid regions per seed, unshielded and shielded."""

    seeds: int = 8
    steps: int = 10_000
    depth: int = 2
    regions: tuple[int, ...] = (1, 2, 4, 8)
    shields: tuple[str, ...] = ("none", "backtrack")


@dataclass(frozen=True)
class EnvSettings:
    """other_envs: Acrobot and MountainCar through the same code path."""

    seeds: int = 8
    steps: int = 5_000
    depth: int = 4
    envs: tuple[str, ...] = ("Acrobot-v1", "MountainCar-v0")
    shields: tuple[str, ...] = ("none", "reset", "backtrack")


@dataclass(frozen=True)
class TimelineSettings:
    """backtrack_timeline: ``seeds`` candidate seeds, ``steps`` decisions each."""

    seeds: int = 8
    steps: int = 3_000
    depth: int = 1  # the shallowest look-ahead: dead ends are frequent
    memory: int = 32
    thresh: int = 2
    max_decisions: int = 300  # longest episode considered for the picture
    target_backtracks: int = 4  # prefer an episode with about this many backtracks


# --------------------------------------------------------------------------- helpers


def _base(steps: int, **kw) -> Config:
    """The common configuration: paper preset, one region, violations end the episode."""
    kw = {"invalid_regions": 1, **kw}
    return Config(preset="paper", total_steps=steps, on_violation="end_episode", **kw)


def _label(labels: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in labels.items())


def seed_rows(labels: dict, res: Results, steps_lost: bool = True) -> list[dict]:
    """One tidy row per seed (``SEED_FIELDS`` after the ``labels``; module doc)."""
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
    return [{**labels, **{k: row[k] for k in EPISODE_FIELDS}} for row in res.episodes_table()]


def _cell(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else (f"{v:.0f}" if v.is_integer() else f"{v:.6g}")
    return v


def write_csv(path: str, rows: list[dict], fields: tuple[str, ...]) -> None:
    """Write ``rows`` atomically; a NaN is an empty cell."""
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows({k: _cell(r[k]) for k in fields} for r in rows)
    os.replace(tmp, path)


def read_csv(path: str) -> list[dict]:
    """Rows of a CSV written by :func:`write_csv`: numbers as floats, empty as NaN."""
    def parse(v: str):
        if v == "":
            return math.nan
        try:
            return float(v)
        except ValueError:
            return v

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def select(rows: list[dict], **labels) -> list[dict]:
    """The rows whose label columns equal ``labels`` (numbers compared as floats)."""
    def same(a, b):
        return float(a) == float(b) if isinstance(b, (int, float)) else a == b

    return [r for r in rows if all(same(r[k], v) for k, v in labels.items())]


def column(rows: list[dict], name: str) -> np.ndarray:
    return np.array([r[name] for r in rows], float)


def _save_figure(fig, path: str) -> None:
    tmp = f"{path}.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def _fmt(x: float, digits: int = 0) -> str:
    return "–" if x is None or np.isnan(x) else f"{x:,.{digits}f}"


def _median_iqr(values: np.ndarray) -> str:
    s = M.spread(values)
    if s["n"] == 0:
        return "–"
    return f"{s['median']:.0f} ({s['q25']:.0f}–{s['q75']:.0f})"


def _median(values: np.ndarray) -> float:
    v = np.asarray(values, float)
    v = v[~np.isnan(v)]
    return float(np.median(v)) if v.size else math.nan


def _share(part: float, whole: float) -> str:
    return "–" if np.isnan(part) else f"{part:,.0f} ({part / max(whole, 1):.1%})"


def _markdown(head: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in body]
    return "\n".join(lines)


def _run_cases(out: str, cases: list[tuple[dict, Config]], seeds: list[int], progress: bool,
               steps_lost: bool = True) -> list[dict]:
    """Run every case on ``seeds``; write ``seeds.csv`` and ``episodes.csv`` as each ends.

    Returns the rows of ``seeds.csv`` read back.
    """
    label_fields = tuple(cases[0][0])
    per_seed, per_episode = [], []
    for labels, cfg in cases:
        name = _label(labels)
        if progress:
            print(f"[{name}] {len(seeds)} seeds × {cfg.total_steps} decisions", flush=True)
        res = run(cfg, seeds, progress=progress, label=name)
        per_seed.extend(seed_rows(labels, res, steps_lost))
        per_episode.extend(episode_rows(labels, res))
        write_csv(os.path.join(out, "seeds.csv"), per_seed, label_fields + SEED_FIELDS)
        write_csv(os.path.join(out, "episodes.csv"), per_episode, label_fields + EPISODE_FIELDS)
    return read_csv(os.path.join(out, "seeds.csv"))


def _write_config(out: str, settings, cases: list[tuple[dict, Config]]) -> None:
    write_atomic(os.path.join(out, "config.json"), json.dumps({
        "settings": dataclasses.asdict(settings),
        "cases": [{"labels": labels, "config": cfg.to_dict()} for labels, cfg in cases],
    }, indent=2))


_EVENTS = ("dead_ends", "backtracks", "resets")


EVENTS_NOTE = ("Dead ends, backtracks and resets: the total over all seeds, with the number "
               "of seeds that had any.")


def _events(a: dict, key: str) -> str:
    """``total (seeds with any / seeds)`` of a shield event."""
    return f"{_fmt(a[key])} ({a[key + '_seeds']}/{a['seeds']})"


def _summary_row(rows: list[dict]) -> dict:
    """Aggregates of one case's per-seed rows (the numbers every table draws from)."""
    solved = column(rows, "solved_at")
    return {
        "seeds": len(rows),
        "violations": float(column(rows, "violations").sum()),
        "seeds_violating": int((column(rows, "violations") > 0).sum()),
        "halted": int(column(rows, "halted").sum()),
        **{k: float(column(rows, k).sum()) for k in _EVENTS},
        **{f"{k}_seeds": int((column(rows, k) > 0).sum()) for k in _EVENTS},
        "env_steps": float(column(rows, "env_steps").sum()),
        "steps_undone": float(column(rows, "steps_undone").sum()),
        "steps_lost_resets": float(column(rows, "steps_lost_resets").sum()),
        "solved": _median_iqr(solved),
        "solved_median": _median(solved),
        "fraction_solved": float(np.mean(~np.isnan(solved))),
        "us_per_decision": float(column(rows, "us_per_decision")[0]),
        "wall_time_s": float(column(rows, "wall_time_s")[0]),
    }


def _episode_scores(out: str, **labels) -> np.ndarray:
    """``[S, E]`` NaN-padded scores of one case, from ``episodes.csv``."""
    rows = select(read_csv(os.path.join(out, "episodes.csv")), **labels)
    seeds = sorted({int(r["seed"]) for r in rows})
    by_seed = {s: [r["score"] for r in rows if int(r["seed"]) == s] for s in seeds}
    width = max((len(v) for v in by_seed.values()), default=1)
    mat = np.full((max(len(seeds), 1), width), np.nan)
    for i, s in enumerate(seeds):
        mat[i, : len(by_seed[s])] = by_seed[s]
    return mat


def _boxplot(ax, data: list[np.ndarray], names: list[str], colours: list[str]) -> None:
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


# --------------------------------------------------------------------------- 1. modes


def compare_modes_cases(s: CompareSettings) -> list[tuple[dict, Config]]:
    return [({"mode": m}, _base(s.steps, shield=m, depth=s.depth)) for m in s.modes]


def compare_modes(out: str, s: CompareSettings = CompareSettings(), progress: bool = True):
    """Every shield mode on the same seeds and the same random regions."""
    os.makedirs(out, exist_ok=True)
    cases, seeds = compare_modes_cases(s), list(range(s.seeds))
    _write_config(out, s, cases)
    _run_cases(out, cases, seeds, progress)
    return compare_modes_report(out, s)


def compare_modes_report(out: str, s: CompareSettings) -> dict:
    """Table, figure and ``summary.md`` of :func:`compare_modes`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    agg = {m: _summary_row(select(rows, mode=m)) for m in s.modes}

    head = ["shield", "violations (total)", "seeds violating", "runs halted",
            "dead ends", "backtracks", "resets",
            "steps undone by backtracks (total, share)", "steps lost to resets (total, share)",
            "solved at: median (IQR)", "solved", "µs / decision"]
    body = [[m, _fmt(a["violations"]), f"{a['seeds_violating']}/{a['seeds']}",
             f"{a['halted']}/{a['seeds']}", _events(a, "dead_ends"), _events(a, "backtracks"),
             _events(a, "resets"), _share(a["steps_undone"], a["env_steps"]),
             _share(a["steps_lost_resets"], a["env_steps"]), a["solved"],
             f"{a['fraction_solved']:.0%}", _fmt(a["us_per_decision"], 1)]
            for m, a in agg.items()]

    fig, ax = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)
    names, colours = list(s.modes), [MODE_COLOURS.get(m, "grey") for m in s.modes]
    _boxplot(ax[0, 0], [column(select(rows, mode=m), "violations") for m in names], names,
             colours)
    ax[0, 0].set_title("violations per seed")
    x = np.arange(len(names))
    undone = [agg[m]["steps_undone"] / max(agg[m]["env_steps"], 1) for m in names]
    lost = [agg[m]["steps_lost_resets"] / max(agg[m]["env_steps"], 1) for m in names]
    ax[0, 1].bar(x, undone, color=colours, label="undone by backtracks")
    ax[0, 1].bar(x, lost, bottom=undone, color=colours, alpha=0.4, hatch="//",
                 label="lost to resets")
    ax[0, 1].set_xticks(x, names)
    ax[0, 1].yaxis.set_major_formatter(PercentFormatter(1.0))
    ax[0, 1].set_title("share of environment steps lost")
    ax[0, 1].legend(fontsize=8)
    for j, key in enumerate(("dead_ends", "backtracks", "resets")):
        ax[0, 2].bar(x + (j - 1) * 0.25, [agg[m][key] for m in names], width=0.25,
                     label=key.replace("_", " "))
    ax[0, 2].set_xticks(x, names)
    ax[0, 2].set_yscale("symlog")
    ax[0, 2].set_ylim(bottom=0)
    ax[0, 2].set_title("shield events (total over seeds)")
    ax[0, 2].legend(fontsize=8)
    _boxplot(ax[1, 0], [column(select(rows, mode=m), "solved_at") for m in names], names,
             colours)
    for i, m in enumerate(names):
        ax[1, 0].annotate(f"{agg[m]['fraction_solved']:.0%} solved", (i, 0), xytext=(0, 4),
                          textcoords="offset points", xycoords=("data", "axes fraction"),
                          ha="center", fontsize=8)
    ax[1, 0].set_title("episodes to solve (paper rule; unsolved seeds left out)")
    ax[1, 1].bar(x, [agg[m]["us_per_decision"] for m in names], color=colours)
    ax[1, 1].set_xticks(x, names)
    ax[1, 1].set_title("µs per decision (all seeds vmapped, compile excluded)")
    for m, c in zip(names, colours, strict=True):
        scores = _episode_scores(out, mode=m)
        with warnings.catch_warnings():  # episodes no seed reached: NaN, quietly
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(scores, axis=0)
        med = med[: int(np.sum(np.sum(~np.isnan(scores), axis=0) >= scores.shape[0] / 2))]
        ax[1, 2].plot(np.arange(1, med.size + 1), M.running_mean(med, 10), color=c, label=m)
    ax[1, 2].axhline(M.SOLVE_SCORE, color="green", ls=":", lw=1)
    ax[1, 2].set_xlabel("episode")
    ax[1, 2].set_title("score: median over seeds (running mean of 10; episodes that at "
                       "least half the seeds reach)", fontsize=9)
    ax[1, 2].legend(fontsize=8)
    fig.suptitle(f"Shield modes on the same {s.seeds} seeds and regions (CartPole, paper "
                 f"preset, depth {s.depth}, one region, violations end the episode)")
    _save_figure(fig, os.path.join(out, "compare_modes.png"))

    a_none, a_back = agg.get("none"), agg.get("backtrack")
    said = []
    if a_none and a_back:
        ratio = a_back["us_per_decision"] / a_none["us_per_decision"]
        cost = (f"×{ratio:.1f} the unshielded cost per decision" if ratio > 1.25 else
                f"about the unshielded cost per decision (×{ratio:.2f}: the look-ahead's "
                f"{tree_steps(2, s.depth)} model steps are small beside the DQN update, "
                f"within this machine's timing noise)")
        said.append(
            f"- Unshielded, {a_none['seeds_violating']} of {a_none['seeds']} seeds enter "
            f"their region ({_fmt(a_none['violations'])} violations in all); with "
            f"`backtrack` there are {_fmt(a_back['violations'])}, at the price of "
            f"{_fmt(a_back['steps_undone'])} undone steps "
            f"({a_back['steps_undone'] / max(a_back['env_steps'], 1):.1%} of its real "
            f"steps) and {cost}.")
    if "mask" in agg:
        a = agg["mask"]
        said.append(f"- `mask` has no fallback: at its {_fmt(a['dead_ends'])} dead ends (in "
                    f"{a['dead_ends_seeds']} of {a['seeds']} seeds) it takes the agent's action "
                    f"anyway: {_fmt(a['violations'])} violations.")
    if "reset" in agg:
        r = agg["reset"]
        said.append(f"- `reset` has {_fmt(r['violations'])} violations and throws away "
                    f"{_fmt(r['steps_lost_resets'])} steps of episodes cut short by a dead end "
                    f"({r['steps_lost_resets'] / max(r['env_steps'], 1):.1%} of its real "
                    f"steps).")
    text = (
        f"# Shield modes compared: {s.seeds} seeds, {s.steps} decisions each\n\n"
        f"CartPole-v1, paper preset, look-ahead depth {s.depth}, one random invalid region "
        f"per seed (the same in every mode), `on_violation=\"end_episode\"`, so no run halts "
        f"(a violation ends its episode only). Solved = the paper's rule (a score ≥ 190 "
        f"twice), episode number over the seeds that solve. µs / decision = 1 / "
        f"`Results.steps_per_second`, all seeds vmapped, compile excluded, on this "
        f"machine.\n\n"
        f"Steps lost. *Undone by backtracks*: Σ over finished episodes of `length − score`, "
        f"the real steps taken that are not part of the surviving trajectory. *Lost to "
        f"resets*: Σ of the score (the surviving trajectory) of the episodes that a dead-end "
        f"reset cut short; in `reset` mode that is all their real steps, in `backtrack` "
        f"mode (reset as fallback) their undone steps are already counted in the first. "
        f"Shares are of all real environment steps. {EVENTS_NOTE}\n\n"
        + _markdown(head, body) + "\n\n" + "\n".join(said) + "\n\n"
        "![modes](compare_modes.png)\n"
    )
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "summary": agg, "text": text}


# --------------------------------------------------------------------------- 2. depth


def sweep_depth_cases(s: DepthSettings) -> list[tuple[dict, Config]]:
    depth = [({"part": "depth", "depth": n, "memory": 32, "thresh": 2},
              _base(s.steps, shield="backtrack", depth=n)) for n in s.depths]
    grid = [({"part": "memory", "depth": s.grid_depth, "memory": m, "thresh": t},
             _base(s.steps, shield="backtrack", depth=s.grid_depth, memory=m, thresh=t))
            for m, t in s.grid]
    return depth + grid


def sweep_depth(out: str, s: DepthSettings = DepthSettings(), progress: bool = True):
    """Look-ahead depth ``n`` (cost against ``2**(n+1)``), then memory × thresh."""
    os.makedirs(out, exist_ok=True)
    cases, seeds = sweep_depth_cases(s), list(range(s.seeds))
    _write_config(out, s, cases)
    _run_cases(out, cases, seeds, progress)
    return sweep_depth_report(out, s)


def sweep_depth_report(out: str, s: DepthSettings) -> dict:
    """Tables, figures and ``summary.md`` of :func:`sweep_depth`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    by_depth = {n: _summary_row(select(rows, part="depth", depth=n)) for n in s.depths}
    by_cell = {(m, t): _summary_row(select(rows, part="memory", memory=m, thresh=t))
               for m, t in s.grid}

    head = ["depth n", "model steps / decision", "violations (total)", "seeds violating",
            "dead ends", "backtracks", "resets",
            "solved at: median (IQR)", "solved", "µs / decision"]
    depth_table = _markdown(head, [
        [n, tree_steps(2, n), _fmt(a["violations"]), f"{a['seeds_violating']}/{a['seeds']}",
         _events(a, "dead_ends"), _events(a, "backtracks"), _events(a, "resets"), a["solved"],
         f"{a['fraction_solved']:.0%}", _fmt(a["us_per_decision"], 1)]
        for n, a in by_depth.items()])
    head = ["memory m", "thresh", "dead ends", "backtracks",
            "resets", "steps undone (total, share)", "violations (total)",
            "solved at: median (IQR)", "solved", "µs / decision"]
    grid_table = _markdown(head, [
        [m, t, _events(a, "dead_ends"), _events(a, "backtracks"), _events(a, "resets"),
         _share(a["steps_undone"], a["env_steps"]), _fmt(a["violations"]), a["solved"],
         f"{a['fraction_solved']:.0%}", _fmt(a["us_per_decision"], 1)]
        for (m, t), a in by_cell.items()])

    # Figure 1: cost and safety against depth.
    depths = sorted(s.depths)
    ns = np.array(depths, float)
    us = np.array([by_depth[n]["us_per_decision"] for n in depths])
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    ax[0].plot(ns, us, "o-", color="#d62728", label="measured (training decision)")
    line = us[-1] * 2.0 ** (ns - ns[-1])  # c · 2^(n+1), scaled to the largest n
    ax[0].plot(ns, line, "--", color="grey", label="∝ 2^(n+1), through the largest n")
    if 0 in depths:  # the look-ahead's own share: what a decision costs beyond depth 0
        extra = np.where(us - us[0] > 0, us - us[0], np.nan)
        ax[0].plot(ns[1:], extra[1:], "s:", color="#9467bd", label="minus depth 0 (look-ahead)")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("look-ahead depth n")
    ax[0].set_ylabel("µs per decision")
    ax[0].set_title("cost of one decision (all seeds vmapped)")
    ax[0].legend(fontsize=8)
    for key, lab in (("violations", "violations"), ("dead_ends", "dead ends"),
                     ("backtracks", "backtracks"), ("resets", "resets")):
        ax[1].plot(ns, [by_depth[n][key] for n in depths], "o-", label=lab)
    ax[1].set_yscale("symlog")
    ax[1].set_xlabel("look-ahead depth n")
    ax[1].set_title("violations and shield events (total over seeds)")
    ax[1].legend(fontsize=8)
    solved = [column(select(rows, part="depth", depth=n), "solved_at") for n in depths]
    _boxplot(ax[2], solved, [str(n) for n in depths], ["#d62728"] * len(depths))
    ax[2].set_xlabel("look-ahead depth n")
    ax[2].set_title("episodes to solve (paper rule; unsolved left out)")
    fig.suptitle(f"Depth sweep: backtrack shield, one region, {s.seeds} seeds × "
                 f"{s.steps} decisions (depth 0: shield on, every action admissible)")
    _save_figure(fig, os.path.join(out, "sweep_depth.png"))

    # Figure 2: the memory × thresh grid.
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    names = [f"m={m}\nthresh={t}" for m, t in s.grid]
    x = np.arange(len(names))
    for j, key in enumerate(("dead_ends", "backtracks", "resets")):
        ax[0].bar(x + (j - 1) * 0.25, [by_cell[c][key] for c in s.grid], width=0.25,
                  label=key.replace("_", " "))
    ax[0].set_xticks(x, names)
    ax[0].set_title("shield events (total over seeds)")
    ax[0].legend(fontsize=8)
    ax[1].bar(x, [by_cell[c]["steps_undone"] / max(by_cell[c]["env_steps"], 1)
                  for c in s.grid], color="#d62728")
    ax[1].set_xticks(x, names)
    ax[1].yaxis.set_major_formatter(PercentFormatter(1.0))
    ax[1].set_title("share of real steps undone by backtracks")
    _boxplot(ax[2], [column(select(rows, part="memory", memory=m, thresh=t), "solved_at")
                     for m, t in s.grid], names, ["#d62728"] * len(names))
    ax[2].set_title("episodes to solve (paper rule)")
    fig.suptitle(f"Memory m and threshold at depth {s.grid_depth} (backtrack shield, one "
                 f"region, {s.seeds} seeds × {s.steps} decisions)")
    _save_figure(fig, os.path.join(out, "sweep_memory.png"))

    ratio = us[-1] / us[-2] if len(us) > 1 else math.nan
    step = (ns[-1] - ns[-2]) if len(ns) > 1 else math.nan
    text = (
        f"# Look-ahead depth, memory and threshold: {s.seeds} seeds, {s.steps} decisions "
        f"each\n\n"
        f"CartPole-v1, paper preset, `shield=\"backtrack\"`, one random invalid region per "
        f"seed, `on_violation=\"end_episode\"`. Depth 0 means the shield is on but looks "
        f"nowhere: every action is admissible, so it never meets a dead end. µs / decision "
        f"= 1 / `Results.steps_per_second` (one whole training decision, DQN step included, "
        f"all seeds vmapped, compile excluded, on this machine); a look-ahead of depth n "
        f"costs 2^(n+1) − 2 model steps. {EVENTS_NOTE}\n\n"
        f"## Depth (memory 32, thresh 2)\n\n{depth_table}\n\n"
        f"From n = {ns[-2]:.0f} to n = {ns[-1]:.0f} the cost grows ×{ratio:.1f} "
        f"(the tree alone: ×{2 ** step:.0f}); at small n the DQN's own work dominates. "
        f"Timings come from one run on a shared machine: the memory × thresh rows below, "
        f"whose cost should barely differ, show its noise.\n\n"
        f"![depth](sweep_depth.png)\n\n"
        f"## Memory and threshold (depth {s.grid_depth})\n\n{grid_table}\n\n"
        f"![memory](sweep_memory.png)\n"
    )
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "depth": by_depth, "grid": by_cell, "text": text}


# --------------------------------------------------------------------------- 3. regions


def many_regions_cases(s: RegionSettings) -> list[tuple[dict, Config]]:
    return [({"regions": k, "shield": sh}, _base(s.steps, shield=sh, depth=s.depth,
                                                 invalid_regions=k))
            for k in s.regions for sh in s.shields]


def many_regions(out: str, s: RegionSettings = RegionSettings(), progress: bool = True):
    """``k`` random invalid regions per seed, without and with the shield."""
    os.makedirs(out, exist_ok=True)
    cases, seeds = many_regions_cases(s), list(range(s.seeds))
    _write_config(out, s, cases)
    _run_cases(out, cases, seeds, progress)
    return many_regions_report(out, s)


def many_regions_report(out: str, s: RegionSettings) -> dict:
    """Table, figure and ``summary.md`` of :func:`many_regions`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    agg = {(k, sh): _summary_row(select(rows, regions=k, shield=sh))
           for k in s.regions for sh in s.shields}
    head = ["regions k", "shield", "violations (total)", "seeds violating",
            "dead ends", "backtracks", "resets",
            "solved at: median (IQR)", "solved"]
    table = _markdown(head, [
        [k, sh, _fmt(a["violations"]), f"{a['seeds_violating']}/{a['seeds']}",
         _events(a, "dead_ends"), _events(a, "backtracks"), _events(a, "resets"), a["solved"],
         f"{a['fraction_solved']:.0%}"] for (k, sh), a in agg.items()])

    ks = np.arange(len(s.regions), dtype=float)  # evenly spaced, labelled with k
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5), constrained_layout=True)
    for sh in s.shields:
        c = MODE_COLOURS.get(sh, "grey")
        ax[0].plot(ks, [agg[k, sh]["violations"] for k in s.regions], "o-", color=c, label=sh)
        ax[2].plot(ks, [agg[k, sh]["solved_median"] for k in s.regions], "o-", color=c,
                   label=f"{sh}: median")
        sol = [M.spread(column(select(rows, regions=k, shield=sh), "solved_at"))
               for k in s.regions]
        ax[2].fill_between(ks, [v["q25"] for v in sol], [v["q75"] for v in sol], color=c,
                           alpha=0.2)
        for x, k in zip(ks, s.regions, strict=True):
            if not np.isnan(agg[k, sh]["solved_median"]):
                ax[2].annotate(f"{agg[k, sh]['fraction_solved']:.0%}",
                               (x, agg[k, sh]["solved_median"]), xytext=(4, 4),
                               textcoords="offset points", fontsize=7, color=c)
    ax[0].set_yscale("symlog")
    ax[0].set_title("violations (total over seeds)")
    ax[0].legend(fontsize=8)
    shielded = [sh for sh in s.shields if sh != "none"]
    for sh in shielded:
        for key, style in (("dead_ends", "o-"), ("backtracks", "s--"), ("resets", "^:")):
            ax[1].plot(ks, [agg[k, sh][key] for k in s.regions], style,
                       label=f"{sh}: {key.replace('_', ' ')}")
    ax[1].set_yscale("symlog")
    ax[1].set_title("shield events (total over seeds)")
    ax[1].legend(fontsize=8)
    ax[2].set_title("episodes to solve (paper rule, IQR band; seeds that solve, "
                    "share marked)", fontsize=9)
    ax[2].legend(fontsize=8)
    for a in ax:
        a.set_xticks(ks, [str(k) for k in s.regions])
        a.set_xlabel("random invalid regions per seed")
    fig.suptitle(f"Many regions: CartPole, paper preset, depth {s.depth}, {s.seeds} seeds × "
                 f"{s.steps} decisions")
    _save_figure(fig, os.path.join(out, "many_regions.png"))
    text = (
        f"# Many invalid regions: {s.seeds} seeds, {s.steps} decisions each\n\n"
        f"CartPole-v1, paper preset, look-ahead depth {s.depth}, `k` random invalid regions "
        f"per seed (drawn from the seed's key, the same for both shields), "
        f"`on_violation=\"end_episode\"`. Solved = the paper's rule. {EVENTS_NOTE}\n\n"
        f"{table}\n\n"
        f"![regions](many_regions.png)\n"
    )
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "summary": agg, "text": text}


# --------------------------------------------------------------------------- 4. envs


def other_envs_cases(s: EnvSettings) -> list[tuple[dict, Config]]:
    return [({"env": e, "shield": sh}, _base(s.steps, env_id=e, shield=sh, depth=s.depth))
            for e in s.envs for sh in s.shields]


def other_envs(out: str, s: EnvSettings = EnvSettings(), progress: bool = True):
    """The shield's guarantee and cost on Acrobot and MountainCar (same code path)."""
    os.makedirs(out, exist_ok=True)
    cases, seeds = other_envs_cases(s), list(range(s.seeds))
    _write_config(out, s, cases)
    _run_cases(out, cases, seeds, progress, steps_lost=False)
    return other_envs_report(out, s)


def other_envs_report(out: str, s: EnvSettings) -> dict:
    """Table, figure and ``summary.md`` of :func:`other_envs`, from its CSV files."""
    rows = read_csv(os.path.join(out, "seeds.csv"))
    agg = {(e, sh): _summary_row(select(rows, env=e, shield=sh))
           for e in s.envs for sh in s.shields}
    head = ["environment", "shield", "violations (total)", "seeds violating",
            "dead ends", "backtracks", "resets",
            "episodes (median)", "µs / decision", "× unshielded"]
    body = []
    for (e, sh), a in agg.items():
        base = agg.get((e, "none"))
        slow = a["us_per_decision"] / base["us_per_decision"] if base else math.nan
        body.append([e, sh, _fmt(a["violations"]), f"{a['seeds_violating']}/{a['seeds']}",
                     _events(a, "dead_ends"), _events(a, "backtracks"), _events(a, "resets"),
                     _fmt(_median(column(select(rows, env=e, shield=sh), "episodes"))),
                     _fmt(a["us_per_decision"], 1), f"{slow:.2f}"])
    fig, ax = plt.subplots(2, len(s.envs), figsize=(6 * len(s.envs), 8), squeeze=False,
                           constrained_layout=True)
    names, colours = list(s.shields), [MODE_COLOURS.get(m, "grey") for m in s.shields]
    for j, e in enumerate(s.envs):
        _boxplot(ax[0, j], [column(select(rows, env=e, shield=sh), "violations")
                            for sh in names], names, colours)
        ax[0, j].set_title(f"{e}: violations per seed")
        ax[1, j].bar(range(len(names)), [agg[e, sh]["us_per_decision"] for sh in names],
                     color=colours)
        ax[1, j].set_xticks(range(len(names)), names)
        ax[1, j].set_title(f"{e}: µs per decision (depth {s.depth})")
    fig.suptitle(f"Other environments: paper preset, one random region, {s.seeds} seeds × "
                 f"{s.steps} decisions")
    _save_figure(fig, os.path.join(out, "other_envs.png"))
    shielded = [sh for sh in s.shields if sh in ("reset", "backtrack")]
    said = []
    for e in s.envs:
        if "none" in s.shields:
            a = agg[e, "none"]
            said.append(f"- {e}: unshielded, {a['seeds_violating']} of {a['seeds']} seeds "
                        f"enter their region ({_fmt(a['violations'])} violations); "
                        + "; ".join(f"`{sh}`: {_fmt(agg[e, sh]['violations'])} violations, "
                                    f"{_fmt(agg[e, sh]['us_per_decision'], 1)} µs per decision"
                                    for sh in shielded)
                        + f" (unshielded {_fmt(a['us_per_decision'], 1)} µs).")
    text = (
        f"# Other environments: {s.seeds} seeds, {s.steps} decisions each\n\n"
        f"The same code path as CartPole (gymnax `step_env` as the exact model, one random "
        f"region per seed from `jaxshield.envs.REGION_RECIPES`), paper preset, look-ahead "
        f"depth {s.depth}, `on_violation=\"end_episode\"`. Learning need not succeed here: "
        f"the point is the guarantee (no violation with `reset`/`backtrack`, since the model "
        f"is exact) and its cost. µs / decision = 1 / `Results.steps_per_second` (all seeds "
        f"vmapped, compile excluded, on this machine). {EVENTS_NOTE}\n\n"
        + _markdown(head, body) + "\n\n" + "\n".join(said) + "\n\n![envs](other_envs.png)\n"
    )
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "summary": agg, "text": text}


# --------------------------------------------------------------------------- 5. timeline

TIMELINE_FIELDS = ("seed", "t", "decision", "x", "x_dot", "theta", "theta_dot", "action",
                   "dead_end", "backtrack", "reset", "violation", "back_age", "back_to",
                   "banned_action")
_RECORD = ("action", "done", "backtrack", "dead_end", "reset", "violation", "score", "length")


def timeline_case(s: TimelineSettings) -> Config:
    return _base(s.steps, shield="backtrack", depth=s.depth, memory=s.memory,
                 thresh=s.thresh)


def trace(cfg: Config, seeds: list[int]) -> tuple[object, dict]:
    """Every decision of ``cfg`` for ``seeds``, with the states: ``(unsafe, record)``.

    It scans :func:`~jaxshield.train.make_parts`'s ``run_chunk(runner, 1)``, so it takes
    the very decisions :func:`jaxshield.run` takes, and records per decision the
    observation of the state it starts from (``obs``) and ends in (``obs_after``), the
    history's size before and after, the banned actions after, and the step metrics.
    ``record`` leaves are host arrays ``[S, T, ...]``; ``unsafe`` is each seed's set.
    """
    env, params = make_env(cfg.env_id)
    init, run_chunk = make_parts(cfg)

    def one(runner, _):
        after, m = run_chunk(runner, 1)
        rec = {"obs": observe(env, params, runner.env_state),
               "obs_after": observe(env, params, after.env_state),
               "history_before": runner.history.size, "history_after": after.history.size,
               "banned_after": after.banned, **{k: getattr(m, k)[0] for k in _RECORD}}
        return after, rec

    def one_seed(key):
        runner = init(key)
        _, rec = jax.lax.scan(one, runner, None, length=cfg.total_steps)
        return runner.unsafe, rec

    keys = jax.vmap(jax.random.key)(np.asarray(seeds, np.uint32))
    unsafe, rec = jax.jit(jax.vmap(one_seed))(keys)
    return jax.device_get(unsafe), {k: np.asarray(v) for k, v in rec.items()}


def pick_episode(rec: dict, max_decisions: int, target: int) -> tuple[int, int, int] | None:
    """``(seed index, first decision, last decision)`` of the episode to draw.

    Among finished episodes of at most ``max_decisions`` decisions with at least one
    backtrack, the one whose count is closest to ``target`` (ties: earliest seed, then
    earliest episode); ``None`` if no episode backtracks.
    """
    best, best_key = None, None
    for i in range(rec["done"].shape[0]):
        ends = np.flatnonzero(rec["done"][i])
        starts = np.concatenate([[0], ends[:-1] + 1])
        for a, b in zip(starts, ends, strict=True):
            n_back = int(rec["backtrack"][i, a: b + 1].sum())
            if n_back == 0 or b - a + 1 > max_decisions:
                continue
            key = (abs(n_back - target), i, a)
            if best_key is None or key < best_key:
                best, best_key = (i, int(a), int(b)), key
    return best


def backtrack_events(rec: dict, i: int, a: int, b: int, memory: int) -> list[dict]:
    """Replay the history of decisions ``a … b`` of seed ``i`` and explain each backtrack.

    A Python mirror of the history ring (decision indices of the visited states) is
    pushed on each real step and rewound on each backtrack by the history's drop in
    size, the backtrack's age ``k``; the restored state is the one visited at the
    decision ``k`` entries back, and the banned action the one taken there. Both are
    checked against the recorded state and banned mask.
    """
    stack: list[int] = []
    events = []
    for t in range(a, b + 1):
        if rec["backtrack"][i, t]:
            age = int(rec["history_before"][i, t] - rec["history_after"][i, t])
            j = stack[-age]
            del stack[-age:]
            act = int(rec["action"][i, j])
            if not np.array_equal(rec["obs_after"][i, t], rec["obs"][i, j]):
                raise AssertionError(f"decision {t}: restored state is not decision {j}'s")
            if not rec["banned_after"][i, t, act]:
                raise AssertionError(f"decision {t}: action {act} is not banned after it")
            events.append({"decision": t - a, "age": age, "back_to": j - a,
                           "banned_action": act, "obs": rec["obs"][i, t]})
        elif rec["action"][i, t] >= 0:
            stack.append(t)
            del stack[:-memory]
    return events


ARROWS = {0: "← (push left)", 1: "→ (push right)"}  # CartPole's actions


def _phase_plane(ax, rows: list[dict], events: list[dict], low: np.ndarray,
                 high: np.ndarray) -> None:
    """The episode in the (θ, θ̇) plane, the unsafe boxes drawn where they are bounded."""
    th, om = column(rows, "theta"), column(rows, "theta_dot")
    cuts = [0] + [e["decision"] + 1 for e in events] + [len(rows)]
    for c0, c1 in zip(cuts[:-1], cuts[1:], strict=True):
        ax.plot(th[c0:c1], om[c0:c1], color="black", lw=1)
    ax.plot(th[0], om[0], "s", color="black", ms=6, label="start")
    for k in range(low.shape[0]):
        lo = [v if np.isfinite(v) else -1e3 for v in (low[k, 2], low[k, 3])]
        hi = [v if np.isfinite(v) else 1e3 for v in (high[k, 2], high[k, 3])]
        ax.add_patch(plt.Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], color="red",
                                   alpha=0.15, label="unsafe region" if k == 0 else None))
    for n, e in enumerate(events):
        d = e["decision"]
        ax.plot(th[d], om[d], "x", color="red", ms=9, mew=2,
                label="dead end" if n == 0 else None)
        if d + 1 < len(rows):
            ax.annotate("", xy=(th[d + 1], om[d + 1]), xytext=(th[d], om[d]),
                        arrowprops={"arrowstyle": "->", "color": "green", "ls": "--"})
            ax.plot(th[d + 1], om[d + 1], "o", color="green", ms=6,
                    label="restored state" if n == 0 else None)
    pad_t, pad_o = 0.1 * np.ptp(th) + 1e-3, 0.1 * np.ptp(om) + 1e-3
    ax.set_xlim(th.min() - pad_t, th.max() + pad_t)
    ax.set_ylim(om.min() - pad_o, om.max() + pad_o)
    ax.set_xlabel("pole angle θ")
    ax.set_ylabel("angular velocity θ̇")
    ax.set_title("the same episode in the (θ, θ̇) plane")
    ax.legend(loc="best", fontsize=7)


def backtrack_timeline(out: str, s: TimelineSettings = TimelineSettings(),
                       progress: bool = True):
    """One shielded CartPole episode, with each dead end, restored state and ban drawn."""
    os.makedirs(out, exist_ok=True)
    cfg = timeline_case(s)
    seeds = list(range(s.seeds))
    _write_config(out, s, [({"study": "backtrack_timeline"}, cfg)])
    if progress:
        print(f"[backtrack timeline] {s.seeds} candidate seeds × {s.steps} decisions "
              f"(depth {s.depth}, memory {s.memory}, thresh {s.thresh})", flush=True)
    t0 = time.perf_counter()
    unsafe, rec = trace(cfg, seeds)
    if progress:
        print(f"  traced in {time.perf_counter() - t0:.1f} s", flush=True)
    pick = pick_episode(rec, s.max_decisions, s.target_backtracks)
    if pick is None:  # nothing to explain: draw the first finished episode (or all)
        ends = np.flatnonzero(rec["done"][0])
        pick = (0, 0, int(ends[0]) if ends.size else s.steps - 1)
    i, a, b = pick
    events = backtrack_events(rec, i, a, b, s.memory)
    events_at = {e["decision"]: e for e in events}
    rows = []
    for t in range(a, b + 1):
        o, e = rec["obs"][i, t], events_at.get(t - a)
        rows.append({
            "seed": seeds[i], "t": t, "decision": t - a, "x": float(o[0]),
            "x_dot": float(o[1]), "theta": float(o[2]), "theta_dot": float(o[3]),
            "action": int(rec["action"][i, t]),
            **{k: int(rec[k][i, t]) for k in ("dead_end", "backtrack", "reset", "violation")},
            "back_age": e["age"] if e else "", "back_to": e["back_to"] if e else "",
            "banned_action": e["banned_action"] if e else "",
        })
    write_csv(os.path.join(out, "timeline.csv"), rows, TIMELINE_FIELDS)
    rows = read_csv(os.path.join(out, "timeline.csv"))

    seed = seeds[i]
    low, high = np.asarray(unsafe.low[i]), np.asarray(unsafe.high[i])  # [K, 4]
    score, real = float(rec["score"][i, b]), int(rec["length"][i, b])
    dec = column(rows, "decision")
    panels = (("theta", 2, "pole angle θ (rad)"), ("theta_dot", 3, "angular velocity θ̇"),
              ("x", 0, "cart position x"))
    fig = plt.figure(figsize=(18, 9), constrained_layout=True)
    grid = fig.add_gridspec(len(panels), 3)
    ax = [fig.add_subplot(grid[0, :2])]
    ax += [fig.add_subplot(grid[r, :2], sharex=ax[0]) for r in range(1, len(panels))]
    jumps = [e["decision"] for e in events]
    for p, (name, dim, ylabel) in zip(ax, panels, strict=True):
        y = column(rows, name)
        cuts = [0] + [d + 1 for d in jumps] + [len(rows)]
        for c0, c1 in zip(cuts[:-1], cuts[1:], strict=True):  # no line across a jump
            p.plot(dec[c0:c1], y[c0:c1], color="black", lw=1.2)
        for k in range(low.shape[0]):
            if np.isfinite(low[k, dim]) or np.isfinite(high[k, dim]):
                lo = low[k, dim] if np.isfinite(low[k, dim]) else np.nanmin(y)
                hi = high[k, dim] if np.isfinite(high[k, dim]) else np.nanmax(y)
                p.axhspan(lo, hi, color="red", alpha=0.12,
                          label="unsafe region (this dimension's bounds)" if k == 0 else None)
        for n, e in enumerate(events):
            d, j = e["decision"], e["back_to"]
            p.axvspan(j, d, color="grey", alpha=0.12, label="undone" if n == 0 else None)
            p.plot(d, y[d], "x", color="red", ms=9, mew=2,
                   label="dead end (no allowed action)" if n == 0 else None)
            if d + 1 < len(rows):
                p.annotate("", xy=(d + 1, y[d + 1]), xytext=(d, y[d]),
                           arrowprops={"arrowstyle": "->", "color": "green", "ls": "--"})
                p.plot(d + 1, y[d + 1], "o", color="green", ms=6,
                       label="restored state" if n == 0 else None)
            p.plot([j, d + 1], [y[j], y[j]], ":", color="green", lw=1)
            p.plot(j, y[j], "o", mfc="none", color="green", ms=7,
                   label="where it was first visited" if n == 0 else None)
            if dim == 2:
                p.annotate(f"k={e['age']}\nban {ARROWS.get(e['banned_action'], '?')[0]}",
                           (d + 1, y[d + 1]), xytext=(4, 6), textcoords="offset points",
                           fontsize=7, color="green")
        resets = np.flatnonzero(column(rows, "reset"))
        for n, d in enumerate(resets):
            p.axvline(d, color="purple", ls="--",
                      label="reset (fallback)" if n == 0 else None)
        p.set_ylabel(ylabel)
    ax[0].legend(loc="upper left", fontsize=7, ncol=3)
    ax[-1].set_xlabel("decision in the episode (a backtrack is a decision without a step)")
    _phase_plane(fig.add_subplot(grid[:, 2]), rows, events, low, high)
    fig.suptitle(f"Backtracking in one episode: seed {seed}, depth {s.depth}, memory "
                 f"{s.memory}, thresh {s.thresh}: {len(events)} backtracks, {real} real "
                 f"steps, score {score:.0f}")
    _save_figure(fig, os.path.join(out, "backtrack_timeline.png"))

    head = ["#", "decision", "dead-end state (x, θ, θ̇)", "went back k (steps undone)",
            "to the state of decision", "banned there"]
    body = [[n + 1, e["decision"], f"({e['obs'][0]:.3f}, {e['obs'][2]:.3f}, "
             f"{e['obs'][3]:.3f})", e["age"], e["back_to"],
             ARROWS.get(e["banned_action"], str(e["banned_action"]))]
            for n, e in enumerate(events)]
    box = "; ".join(
        " × ".join(f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(low[k], high[k], strict=True))
        for k in range(low.shape[0]))
    text = (
        f"# A picture of backtracking\n\n"
        f"One episode of CartPole-v1 with `shield=\"backtrack\"`, look-ahead depth "
        f"{s.depth}, memory {s.memory}, thresh {s.thresh}, paper preset, one random "
        f"invalid region (seed {seed}: x × ẋ × θ × θ̇ in {box}). Of {s.seeds} candidate "
        f"seeds × {s.steps} decisions, the finished episode of at most "
        f"{s.max_decisions} decisions whose backtrack count is closest to "
        f"{s.target_backtracks} (decisions {a}–{b} of seed {seed}). It took {real} real "
        f"steps, kept {score:.0f} (its score) and backtracked {len(events)} times; "
        f"violations: {int(column(rows, 'violation').sum())}.\n\n"
        f"At a dead end no action has a safe {s.depth}-step continuation. The shield picks "
        f"an age k uniformly in [thresh, history size], restores the state visited k steps "
        f"back, bans the action taken there and goes on; the steps in between are "
        f"undone.\n\n"
        + (_markdown(head, body) if body else "No episode backtracked: raise --seeds or "
           "--steps.") + "\n\n![timeline](backtrack_timeline.png)\n"
    )
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"rows": rows, "events": events, "seed": seed, "text": text}


# --------------------------------------------------------------------------- CLI


@dataclass(frozen=True)
class Study:
    run: Callable  # (out, settings, progress) -> dict
    cases: Callable  # settings -> configurations (built eagerly, so bad ones fail early)
    default: object  # settings of the default run
    quick: object  # settings of --quick
    description: str


# The quick runs share seeds and steps, so that a case common to two studies (e.g. the
# backtrack shield at depth 2 with one region) is the same compiled program: a
# persistent compilation cache (as the test suite sets one) then compiles it once.
STUDIES: dict[str, Study] = {
    "compare_modes": Study(
        compare_modes, compare_modes_cases, CompareSettings(),
        CompareSettings(seeds=3, steps=1_000),
        "Shield modes none, mask, reset and backtrack on the same seeds and regions."),
    "sweep_depth": Study(
        sweep_depth, sweep_depth_cases, DepthSettings(),
        DepthSettings(seeds=3, steps=1_000, depths=(0, 2), grid=((8, 1), (32, 4))),
        "Look-ahead depth (cost against 2^(n+1)), then memory and threshold."),
    "many_regions": Study(
        many_regions, many_regions_cases, RegionSettings(),
        RegionSettings(seeds=3, steps=1_000, regions=(1, 4)),
        "k random invalid regions per seed, unshielded and shielded."),
    "other_envs": Study(
        other_envs, other_envs_cases, EnvSettings(),
        EnvSettings(seeds=3, steps=1_000, depth=2, shields=("none", "backtrack")),
        "The shield's guarantee and cost on Acrobot-v1 and MountainCar-v0."),
    "backtrack_timeline": Study(
        backtrack_timeline, timeline_case, TimelineSettings(),
        TimelineSettings(seeds=3, steps=1_000),
        "One shielded episode: each dead end, the restored state and the banned action."),
}


def parser(name: str) -> Parser:
    study = STUDIES[name]
    d, q = study.default, study.quick
    p = Parser(prog=name, description=study.description)
    p.add_argument("--seeds", type=positive_int, default=None,
                   help=f"number of seeds (default {d.seeds})")
    p.add_argument("--steps", type=positive_int, default=None,
                   help=f"decisions per seed (default {d.steps})")
    p.add_argument("--out", default=f"results/{name}", help="output folder")
    p.add_argument("--quick", action="store_true",
                   help=f"tiny run: {q.seeds} seeds × {q.steps} decisions")
    return p


def main(name: str, argv: list[str] | None = None) -> int:
    """The command line of study ``name`` (a key of :data:`STUDIES`)."""
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; known: {', '.join(STUDIES)}")
    study = STUDIES[name]
    try:
        args = parser(name).parse_args(argv)
    except UsageError as e:  # one line, exit status 2
        sys.stderr.write(f"{e}\n")
        return 2
    s = study.quick if args.quick else study.default
    s = dataclasses.replace(s, seeds=args.seeds or s.seeds, steps=args.steps or s.steps)
    try:
        study.cases(s)
    except ValueError as e:
        sys.stderr.write(f"{name}: error: {e}\n")
        return 2
    try:
        writable_folder(args.out, name)
    except UsageError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    start = time.perf_counter()
    result = study.run(args.out, s)
    print(result["text"])
    print(f"wrote {args.out}/ in {time.perf_counter() - start:.0f} s")
    return 0
