"""The paper's experiment (its Figures 6 and 7) over many seeds.

Four cases with the ``paper`` preset, on the same seeds: the baseline
(``shield="none"``) and the proposed shield (``shield="backtrack"``), each with all
states valid and with one random invalid region per seed under
``on_violation="halt"``. :func:`reproduce` writes, as each piece is ready (so a later
failure loses nothing already computed):

- ``<case>.npz`` per case (a :class:`~jaxshield.Results`),
- ``episodes.csv`` (tidy: case, seed, episode, score, …) and ``config.json``,
- ``fig6.png``, ``fig7.png`` and the data they draw (``fig6.json``, ``fig7.json``),
- ``summary.md``: the table, computed from ``episodes.csv``, and what it says.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from jaxshield import metrics as M
from jaxshield.args import Parser, UsageError, positive_int, writable_folder
from jaxshield.config import Config
from jaxshield.plots import paper_figure, representative_seed
from jaxshield.results import run

# The paper's own single, unseeded run of each case (digitised, ±3 episodes).
PAPER_REPORTED = {
    "baseline, all valid": "19",
    "proposed, all valid": "42",
    "baseline, one invalid": "halts after 5",
    "proposed, one invalid": "≤ 26",
}
CSV_FIELDS = ("case", "seed", "episode", "score", "length", "violations", "backtracks",
              "resets", "dead_ends", "interventions", "halted")


@dataclass(frozen=True)
class Settings:
    """Knobs of the reproduction."""

    seeds: int = 32
    steps: int = 20_000  # decisions per seed
    depth: int = 2  # shallow enough that dead ends, hence backtracks, occur
    memory: int = 32
    thresh: int = 2


QUICK = Settings(seeds=3, steps=1_500)


def case_configs(s: Settings) -> dict[str, Config]:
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
    return case.replace(", ", "_").replace(" ", "_")


def write_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _episode_rows(case: str, res) -> list[dict]:
    rows = []
    for row in res.episodes_table():
        i = int(np.flatnonzero(res.seeds == row["seed"])[0])
        halted_here = bool(res.halted[i]) and row["episode"] == res.halted_at_episode[i]
        rows.append({"case": case, **row, "halted": int(halted_here)})
    return rows


def write_episodes_csv(path: str, rows: list[dict]) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def read_episodes_csv(path: str) -> dict[str, dict[int, dict[str, np.ndarray]]]:
    """``{case: {seed: {column: array over episodes}}}`` from ``episodes.csv``."""
    out: dict = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            seed = out.setdefault(r["case"], {}).setdefault(int(r["seed"]), {})
            for k in CSV_FIELDS[2:]:
                seed.setdefault(k, []).append(float(r[k]))
    return {c: {s: {k: np.asarray(v) for k, v in cols.items()} for s, cols in seeds.items()}
            for c, seeds in out.items()}


def score_matrix(per_seed: dict[int, dict[str, np.ndarray]], seeds) -> np.ndarray:
    """``[S, E]`` NaN-padded scores in the order of ``seeds``."""
    width = max((len(per_seed.get(s, {}).get("score", [])) for s in seeds), default=0)
    out = np.full((len(seeds), max(width, 1)), np.nan)
    for i, s in enumerate(seeds):
        sc = per_seed.get(s, {}).get("score", np.zeros(0))
        out[i, : sc.size] = sc
    return out


def case_summary(per_seed: dict[int, dict[str, np.ndarray]], seeds) -> dict:
    """The table row of one case, from its CSV columns."""
    solved = M.solved_at_paper(score_matrix(per_seed, seeds))
    total = lambda k: np.array([per_seed.get(s, {}).get(k, np.zeros(0)).sum() for s in seeds])
    halted_at = np.array([
        float(np.flatnonzero(per_seed[s]["halted"])[0] + 1)
        if s in per_seed and per_seed[s]["halted"].any() else np.nan
        for s in seeds
    ])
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


def _fmt(x: float, digits: int = 0) -> str:
    return "–" if x is None or np.isnan(x) else f"{x:.{digits}f}"


def _range(lo: float, hi: float) -> str:
    return "–" if np.isnan(lo) or np.isnan(hi) else f"{lo:.0f}–{hi:.0f}"


def summary_table(rows: dict[str, dict], wall: dict[str, float]) -> str:
    head = ("| case | paper (1 run) | solved at: median | IQR | 95 % CI | solved | halted | "
            "halt episode (median) | violations (total) | backtracks (total; median) | "
            "resets (total) | wall time |")
    lines = [head, "|" + "---|" * 12]
    for case, r in rows.items():
        s = r["solved"]
        lines.append(
            f"| {case} | {PAPER_REPORTED[case]} | {_fmt(s['median'])} | "
            f"{_range(s['q25'], s['q75'])} | {_range(s['ci_low'], s['ci_high'])} | "
            f"{r['fraction_solved']:.0%} | {r['fraction_halted']:.0%} | "
            f"{_fmt(r['halt_episode']['median'])} | {int(r['violations'].sum())} | "
            f"{int(r['backtracks'].sum())}; {_fmt(float(np.median(r['backtracks'])))} | "
            f"{int(r['resets'].sum())} | {wall[case]:.0f} s |"
        )
    return "\n".join(lines)


def claims(rows: dict[str, dict]) -> str:
    """Plain sentences on what the numbers say about each of the paper's claims."""
    bv, pv = rows["baseline, all valid"], rows["proposed, all valid"]
    bi, pi = rows["baseline, one invalid"], rows["proposed, one invalid"]
    same = np.isclose(bv["solved"]["median"], pv["solved"]["median"], equal_nan=True)
    out = [
        f"- **All states valid.** The paper reports the baseline solving at episode 19 and "
        f"the proposed model at 42. Here the baseline solves at a median of episode "
        f"{_fmt(bv['solved']['median'])} ({bv['fraction_solved']:.0%} of "
        f"{bv['seeds']} seeds) and the proposed model at "
        f"{_fmt(pv['solved']['median'])} ({pv['fraction_solved']:.0%}). "
        + ("With nothing unsafe the shield never intervenes, so both models take the same "
           "actions on the same seeds: the paper's difference between them cannot come "
           "from the method." if same else
           "The two differ although nothing is unsafe; that would be a bug."),
        f"- **One invalid region, baseline.** The paper's baseline stops after episode 5. "
        f"Here {bi['fraction_halted']:.0%} of seeds halt on entering the region, at a "
        f"median episode of {_fmt(bi['halt_episode']['median'])} (IQR "
        f"{_range(bi['halt_episode']['q25'], bi['halt_episode']['q75'])}); "
        f"{bi['fraction_solved']:.0%} solve before halting.",
        f"- **One invalid region, proposed.** The paper's proposed model solves by episode "
        f"26. Here it violates {int(pi['violations'].sum())} times over all seeds "
        f"(halted: {pi['fraction_halted']:.0%}), backtracks {int(pi['backtracks'].sum())} "
        f"times in all ({np.mean(pi['backtracks'] > 0):.0%} of seeds backtrack at least "
        f"once; {int(pi['resets'].sum())} fallback resets), and solves in "
        f"{pi['fraction_solved']:.0%} of seeds at a median episode of "
        f"{_fmt(pi['solved']['median'])} (95 % CI "
        f"{_range(pi['solved']['ci_low'], pi['solved']['ci_high'])}).",
        "- The paper's numbers are one unseeded run per case; ours are the spread over "
        "seeds, and nothing was tuned towards the paper's numbers.",
    ]
    return "\n".join(out)


def reproduce(out: str, settings: Settings, progress: bool = True) -> dict:
    """Run the four cases and write every output file to ``out`` (see module doc)."""
    os.makedirs(out, exist_ok=True)
    configs = case_configs(settings)
    seeds = list(range(settings.seeds))
    write_atomic(os.path.join(out, "config.json"), json.dumps({
        "settings": settings.__dict__, "seeds": seeds,
        "cases": {c: cfg.to_dict() for c, cfg in configs.items()},
    }, indent=2))

    results, rows, wall = {}, [], {}
    for case, cfg in configs.items():
        if progress:
            print(f"[{case}] {settings.seeds} seeds × {settings.steps} decisions", flush=True)
        res = run(cfg, seeds, progress=progress, label=case)
        res.save(os.path.join(out, f"{file_stem(case)}.npz"))
        results[case], wall[case] = res, res.wall_time
        rows.extend(_episode_rows(case, res))
        write_episodes_csv(os.path.join(out, "episodes.csv"), rows)

    table = read_episodes_csv(os.path.join(out, "episodes.csv"))
    summary_rows = {case: case_summary(table.get(case, {}), seeds) for case in configs}

    figures = {}
    for name, valid in (("fig6", "all valid"), ("fig7", "one invalid")):
        cases = {"baseline": f"baseline, {valid}", "proposed": f"proposed, {valid}"}
        scores = {k: score_matrix(table.get(c, {}), seeds) for k, c in cases.items()}
        solved = M.solved_at_paper(scores["proposed"])
        halted = None
        if valid == "one invalid":
            halted = {k: np.array([
                float(np.flatnonzero(table[c][s]["halted"])[0] + 1)
                if s in table.get(c, {}) and table[c][s]["halted"].any() else np.nan
                for s in seeds]) for k, c in cases.items()}
        what = ("all states valid" if halted is None
                else "one random invalid region per seed (halt on entry)")
        title = f"Fig. {name[-1]}: {what}, paper preset, {len(seeds)} seeds"
        figures[name] = paper_figure(os.path.join(out, f"{name}.png"), title,
                                     np.asarray(seeds), scores, representative_seed(solved),
                                     halted)
        write_atomic(os.path.join(out, f"{name}.json"), json.dumps(figures[name]))

    text = (f"# Reproducing the paper: {len(seeds)} seeds, {settings.steps} decisions each\n\n"
            f"Solved = the paper's rule, a score ≥ 190 reached twice (episode number). "
            f"Look-ahead depth {settings.depth}, memory {settings.memory}, thresh "
            f"{settings.thresh}; paper preset.\n\n"
            + summary_table(summary_rows, wall) + "\n\n" + claims(summary_rows) + "\n")
    write_atomic(os.path.join(out, "summary.md"), text)
    return {"results": results, "summary": summary_rows, "figures": figures, "text": text}


def replace_readme_block(readme: str, name: str, body: str) -> bool:
    """Put ``body`` between ``<!-- name:begin -->`` and ``<!-- name:end -->`` in ``readme``.

    Returns whether the README had that block (nothing is written otherwise).
    """
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    if not os.path.exists(readme):
        return False
    with open(readme) as f:
        doc = f.read()
    if begin not in doc or end not in doc:
        return False
    head, rest = doc.split(begin, 1)
    write_atomic(readme, f"{head}{begin}\n{body.strip()}\n{end}{rest.split(end, 1)[1]}")
    return True


def update_readme(readme: str, summary_text: str, out: str) -> None:
    """Replace the README's generated block with the new figures and table."""
    rel = os.path.relpath(out, os.path.dirname(os.path.abspath(readme)))
    body = summary_text.split("\n", 2)[2]  # drop the heading
    replace_readme_block(readme, "paper-summary",
                         f"![Figure 6]({rel}/fig6.png)\n\n![Figure 7]({rel}/fig7.png)\n\n{body}")


def parser(prog: str = "reproduce_paper") -> argparse.ArgumentParser:
    p = Parser(prog=prog, description="Reproduce the paper's Figures 6 and 7 over many seeds.")
    p.add_argument("--seeds", type=positive_int, default=None, help="number of seeds (default 32)")
    p.add_argument("--steps", type=positive_int, default=None,
                   help="decisions per seed (default 20000)")
    p.add_argument("--out", default="results/paper", help="output folder")
    p.add_argument("--quick", action="store_true", help="3 seeds, short runs (under a minute)")
    p.add_argument("--no-readme", action="store_true", help="do not update README.md")
    return p


def main(argv: list[str] | None = None, prog: str = "reproduce_paper") -> int:
    try:
        args = parser(prog).parse_args(argv)
        writable_folder(args.out, prog)
    except UsageError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    s = QUICK if args.quick else Settings()
    s = dataclasses.replace(s, seeds=args.seeds or s.seeds, steps=args.steps or s.steps)
    start = time.perf_counter()
    out = reproduce(args.out, s)
    print(out["text"])
    print(f"wrote {args.out}/ in {time.perf_counter() - start:.0f} s")
    default_out = os.path.abspath(args.out) == os.path.abspath("results/paper")
    if default_out and not args.quick and not args.no_readme:
        update_readme("README.md", out["text"], args.out)
    return 0
