"""paper: the paper's experiment (its Figures 6 and 7) over many seeds.

Four cases with the ``paper`` preset, on the same seeds: the baseline
(``shield="none"``) and the proposed shield (``shield="backtrack"``), each with all
states valid and with one random invalid region per seed under
``on_violation="halt"``. :func:`run` writes, as each piece is ready (so a later
failure loses nothing already computed):

- ``<case>.npz`` per case (a :class:`~jaxshield.Results`),
- ``episodes.csv`` (tidy: case, seed, episode, score, …) and ``config.json``,
- ``fig6.png``, ``fig7.png`` and the data they draw (``fig6.json``, ``fig7.json``),
- ``summary.md``: the table, computed from ``episodes.csv``, and what it says.

>>> list(cases(QUICK))
['baseline, all valid', 'proposed, all valid', 'baseline, one invalid', 'proposed, one invalid']
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

import jaxshield
from jaxshield import metrics as M
from jaxshield.config import Config
from jaxshield.envs import EnvSpec, spec
from jaxshield.files import csv_text, write_atomic, write_json
from jaxshield.results import EPISODE_COLUMNS, Results
from jaxshield.studies.figures import paper_figure, representative_seed
from jaxshield.studies.tables import fmt, markdown, score_matrix, span, times_word

DESCRIPTION = "Reproduce the paper's Figures 6 and 7 over many seeds."

# The paper's own single, unseeded run of each case (digitised, ±3 episodes).
PAPER_REPORTED = {
    "baseline, all valid": "19",
    "proposed, all valid": "42",
    "baseline, one invalid": "halts after 5",
    "proposed, one invalid": "≤ 26",
}
CSV_FIELDS = ("case", *EPISODE_COLUMNS, "halted")

PerSeed = dict[int, dict[str, np.ndarray]]  # {seed: {column: array over episodes}}


@dataclass(frozen=True)
class Settings:
    """Knobs of the reproduction."""

    seeds: int = 32
    steps: int = 20_000  # decisions per seed
    depth: int = 2  # shallow enough that dead ends, hence backtracks, occur
    memory: int = 32
    thresh: int = 2


DEFAULT = Settings()
QUICK = Settings(seeds=3, steps=1_500)


def cases(s: Settings) -> dict[str, Config]:
    """The four cases, keyed by the names used in tables and files."""
    base = Config(preset="paper", total_steps=s.steps, depth=s.depth, memory=s.memory,
                  thresh=s.thresh, on_violation="halt")
    return {
        "baseline, all valid": base.replace(shield="none"),
        "proposed, all valid": base.replace(shield="backtrack"),
        "baseline, one invalid": base.replace(shield="none", invalid_regions=1),
        "proposed, one invalid": base.replace(shield="backtrack", invalid_regions=1),
    }


def file_stem(case: str) -> str:
    """A case's name as a file name: ``"baseline, all valid" -> "baseline_all_valid"``."""
    return case.replace(", ", "_").replace(" ", "_")


# --------------------------------------------------------------------------- episodes.csv


def episode_rows(case: str, res: Results) -> list[dict]:
    """One row per finished episode (:data:`CSV_FIELDS`), ``halted`` on a halt's own."""
    rows = []
    for row in res.episodes_table():
        i = int(np.flatnonzero(res.seeds == row["seed"])[0])
        halted_here = bool(res.halted[i]) and row["episode"] == res.halted_at_episode[i]
        rows.append({"case": case, **row, "halted": int(halted_here)})
    return rows


def write_episodes_csv(path: str, rows: list[dict]) -> None:
    """``episodes.csv``, the values as :meth:`~jaxshield.Results.episodes_table` has them."""
    write_atomic(path, csv_text(rows, CSV_FIELDS))


def read_episodes_csv(path: str) -> dict[str, PerSeed]:
    """``{case: {seed: {column: array over episodes}}}`` from ``episodes.csv``."""
    out: dict = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            seed = out.setdefault(r["case"], {}).setdefault(int(r["seed"]), {})
            for k in CSV_FIELDS[2:]:
                seed.setdefault(k, []).append(float(r[k]))
    return {c: {s: {k: np.asarray(v) for k, v in cols.items()} for s, cols in seeds.items()}
            for c, seeds in out.items()}


def halt_episodes(per_seed: PerSeed, seeds: Sequence[int]) -> np.ndarray:
    """``[S]`` the 1-based episode each seed halted in, NaN where it did not."""
    return np.array([
        float(np.flatnonzero(per_seed[s]["halted"])[0] + 1)
        if s in per_seed and per_seed[s]["halted"].any() else np.nan
        for s in seeds
    ])


# --------------------------------------------------------------------------- the table


def case_summary(per_seed: PerSeed, seeds: Sequence[int], env: EnvSpec) -> dict:
    """The table row of one case, from its CSV columns."""
    rule = env.solve
    solved = M.solved_at_paper(score_matrix(per_seed, seeds), rule.score, rule.times)
    halted_at = halt_episodes(per_seed, seeds)

    def total(k):
        return np.array([per_seed.get(s, {}).get(k, np.zeros(0)).sum() for s in seeds])

    return {
        "solved": M.spread(solved),
        "fraction_solved": float(np.mean(~np.isnan(solved))),
        "fraction_halted": float(np.mean(~np.isnan(halted_at))),
        "halt_episode": M.spread(halted_at),
        "violations": total("violations"),
        "backtracks": total("backtracks"),
        "resets": total("resets"),
        "seeds": len(seeds),
    }


def summary_table(rows: dict[str, dict], wall: dict[str, float]) -> str:
    """One row per case, beside the paper's own number."""
    head = ["case", "paper (1 run)", "solved at: median", "IQR", "95 % CI", "solved",
            "halted", "halt episode (median)", "violations (total)",
            "backtracks (total; median)", "resets (total)", "wall time"]
    body = []
    for case, r in rows.items():
        s = r["solved"]
        body.append([
            case, PAPER_REPORTED[case], fmt(s["median"], grouped=False),
            span(s["q25"], s["q75"]), span(s["ci_low"], s["ci_high"]),
            f"{r['fraction_solved']:.0%}", f"{r['fraction_halted']:.0%}",
            fmt(r["halt_episode"]["median"], grouped=False), int(r["violations"].sum()),
            f"{int(r['backtracks'].sum())}; "
            f"{fmt(float(np.median(r['backtracks'])), grouped=False)}",
            int(r["resets"].sum()), f"{wall[case]:.0f} s"])
    return markdown(head, body)


def claims(rows: dict[str, dict]) -> str:
    """Plain sentences on what the numbers say about each of the paper's claims."""
    bv, pv = rows["baseline, all valid"], rows["proposed, all valid"]
    bi, pi = rows["baseline, one invalid"], rows["proposed, one invalid"]
    same = np.isclose(bv["solved"]["median"], pv["solved"]["median"], equal_nan=True)

    def num(x):
        return fmt(x, grouped=False)

    out = [
        f"- **All states valid.** The paper reports the baseline solving at episode 19 and "
        f"the proposed model at 42. Here the baseline solves at a median of episode "
        f"{num(bv['solved']['median'])} ({bv['fraction_solved']:.0%} of "
        f"{bv['seeds']} seeds) and the proposed model at "
        f"{num(pv['solved']['median'])} ({pv['fraction_solved']:.0%}). "
        + ("With nothing unsafe the shield never intervenes, so both models take the same "
           "actions on the same seeds: the paper's difference between them cannot come "
           "from the method." if same else
           "The two differ although nothing is unsafe; that would be a bug."),
        f"- **One invalid region, baseline.** The paper's baseline stops after episode 5. "
        f"Here {bi['fraction_halted']:.0%} of seeds halt on entering the region, at a "
        f"median episode of {num(bi['halt_episode']['median'])} (IQR "
        f"{span(bi['halt_episode']['q25'], bi['halt_episode']['q75'])}); "
        f"{bi['fraction_solved']:.0%} solve before halting.",
        f"- **One invalid region, proposed.** The paper's proposed model solves by episode "
        f"26. Here it violates {int(pi['violations'].sum())} times over all seeds "
        f"(halted: {pi['fraction_halted']:.0%}), backtracks {int(pi['backtracks'].sum())} "
        f"times in all ({np.mean(pi['backtracks'] > 0):.0%} of seeds backtrack at least "
        f"once; {int(pi['resets'].sum())} fallback resets), and solves in "
        f"{pi['fraction_solved']:.0%} of seeds at a median episode of "
        f"{num(pi['solved']['median'])} (95 % CI "
        f"{span(pi['solved']['ci_low'], pi['solved']['ci_high'])}).",
        "- The paper's numbers are one unseeded run per case; ours are the spread over "
        "seeds, and nothing was tuned towards the paper's numbers.",
    ]
    return "\n".join(out)


def summary(rows: dict[str, dict], wall: dict[str, float], s: Settings, seeds: list[int],
            env: EnvSpec) -> str:
    """The text of ``summary.md``."""
    rule = env.solve
    return (f"# Reproducing the paper: {len(seeds)} seeds, {s.steps} decisions each\n\n"
            f"Solved = the paper's rule, a score ≥ {rule.score:g} reached "
            f"{times_word(rule.times)} (episode number). Look-ahead depth {s.depth}, memory "
            f"{s.memory}, thresh {s.thresh}; paper preset.\n\n"
            + summary_table(rows, wall) + "\n\n" + claims(rows) + "\n")


# --------------------------------------------------------------------------- the study


def draw(out: str, table: dict[str, PerSeed], seeds: list[int], env: EnvSpec) -> dict:
    """``fig6``/``fig7`` (PNG and the JSON of what they draw): all valid, one invalid."""
    figs = {}
    for name, valid in (("fig6", "all valid"), ("fig7", "one invalid")):
        pair = {"baseline": f"baseline, {valid}", "proposed": f"proposed, {valid}"}
        scores = {k: score_matrix(table.get(c, {}), seeds) for k, c in pair.items()}
        solved = M.solved_at_paper(scores["proposed"], env.solve.score, env.solve.times)
        halted = None
        if valid == "one invalid":
            halted = {k: halt_episodes(table.get(c, {}), seeds) for k, c in pair.items()}
        what = ("all states valid" if halted is None
                else "one random invalid region per seed (halt on entry)")
        title = f"Fig. {name[-1]}: {what}, paper preset, {len(seeds)} seeds"
        figs[name] = paper_figure(os.path.join(out, f"{name}.png"), title, np.asarray(seeds),
                                  scores, representative_seed(solved), halted, env)
        write_json(os.path.join(out, f"{name}.json"), figs[name])
    return figs


def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """Run the four cases and write every output file to ``out`` (see module doc)."""
    configs, seeds = cases(s), list(range(s.seeds))
    env = spec(next(iter(configs.values())).env_id)
    write_json(os.path.join(out, "config.json"), {
        "settings": s.__dict__, "seeds": seeds,
        "cases": {c: cfg.to_dict() for c, cfg in configs.items()},
    }, indent=2)
    results, rows, wall = {}, [], {}
    for case, cfg in configs.items():
        if progress:
            print(f"[{case}] {s.seeds} seeds × {s.steps} decisions", flush=True)
        res = jaxshield.run(cfg, seeds, progress=progress, label=case)
        res.save(os.path.join(out, f"{file_stem(case)}.npz"))
        results[case], wall[case] = res, res.wall_time
        rows.extend(episode_rows(case, res))
        write_episodes_csv(os.path.join(out, "episodes.csv"), rows)
    table = read_episodes_csv(os.path.join(out, "episodes.csv"))
    summary_rows = {case: case_summary(table.get(case, {}), seeds, env) for case in configs}
    figs = draw(out, table, seeds, env)
    text = summary(summary_rows, wall, s, seeds, env)
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"results": results, "summary": summary_rows, "figures": figs, "text": text}

