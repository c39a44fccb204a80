"""paper: the paper's experiment (its Figures 6 and 7) over many seeds, and its claims
tested.

Seven cases with the ``paper`` preset and ``on_violation="halt"``, on the same seeds:

- all states valid: the baseline (``shield="none"``), the proposed shield
  (``shield="backtrack"``) at a shallow and at a deep look-ahead, and the *published
  proposed code* (``shield="none", reward="cumulative"``): the paper's published
  "proposed" file has no look-ahead, shield or backtracking, only another reward, so
  this is what the right panel of its Figure 6 ran;
- one random invalid region per seed (halt on entry): the baseline and the proposed
  shield at both depths.

The depths (``Settings.shallow_depth``, ``Settings.deep_depth``) are part of the
shielded cases' names, so CSV, JSON, tables and figures name them alike.
:func:`run` writes, as each piece is ready (so a later failure loses nothing already
computed), into a folder beside ``out`` whose files are moved into ``out`` once all are
written (:func:`jaxshield.studies.cases.writes_folder`: an interrupted run leaves the
record before it whole):

- ``<case>.npz`` per case (a :class:`~jaxshield.Results`),
- ``episodes.csv`` (tidy: case, seed, episode, score, …) and ``config.json``,
- ``fig6.png``, ``fig7.png`` and the data they draw (``fig6.json``, ``fig7.json``),
- ``summary.md`` and ``claims.json``: the tables, each claim of the paper as a test
  (Mann–Whitney U over seeds, the paper's number as a percentile of ours) and a verdict
  computed from the numbers; all of it from ``episodes.csv`` read back and the
  timings of the ``.npz`` files.

A run whose settings are not :data:`DEFAULT` never writes the committed record
``results/paper/``: asked to, it writes ``results/quick/paper/`` instead
(:func:`output_folder`).

>>> list(cases(QUICK))  # doctest: +NORMALIZE_WHITESPACE
['baseline, all valid', 'proposed (depth 2), all valid', 'published proposed code, all valid',
 'baseline, one invalid', 'proposed (depth 2), one invalid',
 'proposed (depth 10), all valid', 'proposed (depth 10), one invalid']
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from jaxshield import metrics as M
from jaxshield.bench import machine_words, processor_name
from jaxshield.config import Config
from jaxshield.envs import EnvSpec, spec
from jaxshield.files import csv_text, write_atomic, write_json
from jaxshield.results import EPISODE_COLUMNS, Results, load
from jaxshield.studies.cases import (
    CaseFiles,
    cases_at_once,
    in_order,
    keep_each,
    writes_folder,
)
from jaxshield.studies.cases import output_folder as study_folder
from jaxshield.studies.figures import SEED_RULE, paper_figure, shown_seed
from jaxshield.studies.paper_claims import (
    ALPHA,
    CLAIMS,
    DIGITISED,
    MISSING,
    QUANTITY,
    claim_tables,
    depth_section,
    evaluate,
    overlap_note,
    summary_table,
    verdict_all_valid,
    verdict_baseline_stops,
    verdict_proposed_solves,
)
from jaxshield.studies.tables import score_matrix, times_word

DESCRIPTION = "Reproduce the paper's Figures 6 and 7 over many seeds and test its claims."

CSV_FIELDS = ("case", *EPISODE_COLUMNS, "halted")
RECORD = os.path.join("results", "paper")  # the committed record of the default run
QUICK_RECORD = os.path.join("results", "quick", "paper")  # any other run, unless --out

PerSeed = dict[int, dict[str, np.ndarray]]  # {seed: {column: array over episodes}}


@dataclass(frozen=True)
class Settings:
    """Knobs of the reproduction."""

    seeds: int = 32
    steps: int = 20_000  # decisions per seed
    shallow_depth: int = 2  # shallow enough that dead ends, hence backtracks, occur
    deep_depth: int = 10  # the paper's look-ahead was "quite large"
    memory: int = 32
    thresh: int = 2


DEFAULT = Settings()
QUICK = Settings(seeds=3, steps=1_500)

# The cases by role; their names (:func:`names`) carry the settings' depths.
ROLES = ("baseline_valid", "proposed_valid", "published_valid", "baseline_invalid",
         "proposed_invalid", "deep_valid", "deep_invalid")
FIG6 = ("baseline_valid", "proposed_valid", "published_valid")
FIG7 = ("baseline_invalid", "proposed_invalid")


def names(s: Settings) -> dict[str, str]:
    """``{role: case name}``, the depths of ``s`` in the shielded cases' names."""
    d, deep = s.shallow_depth, s.deep_depth
    return {
        "baseline_valid": "baseline, all valid",
        "proposed_valid": f"proposed (depth {d}), all valid",
        "published_valid": "published proposed code, all valid",
        "baseline_invalid": "baseline, one invalid",
        "proposed_invalid": f"proposed (depth {d}), one invalid",
        "deep_valid": f"proposed (depth {deep}), all valid",
        "deep_invalid": f"proposed (depth {deep}), one invalid",
    }


def cases(s: Settings) -> dict[str, Config]:
    """The seven cases, keyed by the names used in tables and files."""
    if s.shallow_depth == s.deep_depth:
        raise ValueError(f"shallow_depth and deep_depth must differ, got {s.deep_depth} twice")
    base = Config(preset="paper", total_steps=s.steps, depth=s.shallow_depth,
                  memory=s.memory, thresh=s.thresh, on_violation="halt", invalid_regions=0)
    n = names(s)
    return {
        n["baseline_valid"]: base.replace(shield="none"),
        n["proposed_valid"]: base.replace(shield="backtrack"),
        n["published_valid"]: base.replace(shield="none", reward="cumulative"),
        n["baseline_invalid"]: base.replace(shield="none", invalid_regions=1),
        n["proposed_invalid"]: base.replace(shield="backtrack", invalid_regions=1),
        n["deep_valid"]: base.replace(shield="backtrack", depth=s.deep_depth),
        n["deep_invalid"]: base.replace(shield="backtrack", depth=s.deep_depth,
                                        invalid_regions=1),
    }


def file_stem(case: str) -> str:
    """A case's name as a file name.

    >>> file_stem("baseline, all valid"), file_stem("proposed (depth 2), one invalid")
    ('baseline_all_valid', 'proposed_depth_2_one_invalid')
    """
    return case.replace("(", "").replace(")", "").replace(", ", "_").replace(" ", "_")


def output_folder(out: str, s: Settings) -> str:
    """``out``, unless it is the committed record (:data:`RECORD`, from the working
    folder or this checkout) and ``s`` is not :data:`DEFAULT`: then the ``quick/paper``
    folder beside it (:func:`jaxshield.studies.cases.output_folder`).

    >>> output_folder("results/paper", QUICK), output_folder("/tmp/x", QUICK)
    ('results/quick/paper', '/tmp/x')
    >>> output_folder("results/paper", DEFAULT)
    'results/paper'
    """
    return study_folder("paper", out, s, DEFAULT, progress=False)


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


def solve_episodes(per_seed: PerSeed, seeds: Sequence[int], env: EnvSpec) -> np.ndarray:
    """``[S]`` the paper's solve episode of each seed, NaN where it never solved."""
    return M.solved_at_paper(score_matrix(per_seed, seeds), env.solve.score, env.solve.times)


def read_timings(out: str, case_names: Sequence[str]) -> dict[str, dict]:
    """Per case, from its ``.npz``: wall and compile seconds, µs per decision (one seed's
    decision, the seeds run side by side: ``1e6 / steps_per_second``)."""
    timings = {}
    for case in case_names:
        res = load(os.path.join(out, f"{file_stem(case)}.npz"))
        timings[case] = {"wall_s": res.wall_time, "compile_s": res.compile_time,
                         "us_per_decision": 1e6 / res.steps_per_second
                         if res.steps_per_second > 0 else math.nan}
    return timings


def read_run(out: str) -> dict:
    """How the run in ``out`` ran, from its ``config.json``: ``cases_at_once`` (1 if
    unrecorded) and, where recorded, ``machine`` (``processor``, ``cores``) and
    ``wall_s`` (all the cases, compiling included)."""
    try:
        with open(os.path.join(out, "config.json")) as f:
            recorded = json.load(f)
    except (OSError, ValueError):
        recorded = {}
    return {"cases_at_once": int(recorded.get("cases_at_once", 1)),
            "machine": recorded.get("machine"), "wall_s": recorded.get("wall_s")}


def timing_note(at_once: int, machine: dict | None = None,
                wall_s: float | None = None) -> str:
    """What the timing columns measure, given the cases run at once, and (where known)
    the machine and the time all the cases took.

    >>> timing_note(2, {"processor": "AMD EPYC", "cores": 2}, 175.2).split("seeds, ")[-1]
    'on a 2-core AMD EPYC; all the cases took 175 s, compiling included.'
    """
    how = ("one case at a time, on one device" if at_once == 1 else
           f"{at_once} cases at a time, each on a CPU device of its own (about a core) "
           "with all its seeds")
    if machine:
        how += f", on {machine_words(machine['cores'], machine['processor'])}"
    took = "" if wall_s is None else (f"; all the cases took {wall_s:.0f} s, compiling "
                                      "included")
    return (f"*µs / decision* is one seed's share of a decision (the seeds run side by "
            f"side), compile excluded; *wall time* includes compiling. The cases ran "
            f"{how}{took}.")


# --------------------------------------------------------------------------- per case


def case_summary(per_seed: PerSeed, seeds: Sequence[int], env: EnvSpec) -> dict:
    """The per-seed quantities of one case and their spreads, from its CSV columns."""
    solved = solve_episodes(per_seed, seeds, env)
    halted_at = halt_episodes(per_seed, seeds)

    def total(k):
        return np.array([per_seed.get(s, {}).get(k, np.zeros(0)).sum() for s in seeds])

    return {
        "solved_at": solved,
        "halted_at": halted_at,
        "solved": M.spread(solved),
        "fraction_solved": float(np.mean(~np.isnan(solved))),
        "fraction_halted": float(np.mean(~np.isnan(halted_at))),
        "solved_and_halted": int(np.sum(~np.isnan(solved) & ~np.isnan(halted_at))),
        "halt_episode": M.spread(halted_at),
        **{k: total(k) for k in ("violations", "backtracks", "resets", "dead_ends",
                                 "interventions")},
        "seeds": len(seeds),
    }


# --------------------------------------------------------------------------- summary.md


# Long because it assembles summary.md from its sections in reading order; each
# section is computed by a function of paper_claims.
def analyse(out: str, s: Settings, seeds: list[int], env: EnvSpec) -> tuple[str, dict]:
    """``summary.md``'s text and ``claims.json``'s content, from ``episodes.csv`` read
    back, the timings of the ``.npz`` files in ``out`` and the run's ``config.json``."""
    n = names(s)
    table = read_episodes_csv(os.path.join(out, "episodes.csv"))
    rows = {case: case_summary(table.get(case, {}), seeds, env) for case in n.values()}
    timings = read_timings(out, list(n.values()))
    run_record = read_run(out)
    evals = {c.key: evaluate(c, n, rows) for c in CLAIMS}
    verdicts = {
        "all_valid": verdict_all_valid(evals["all_valid"], n, rows, timings, s),
        "baseline_stops": verdict_baseline_stops(evals["baseline_stops"], n, rows, s),
        "proposed_solves": verdict_proposed_solves(evals["proposed_solves"], n, rows, s),
    }
    depth_text, depth = depth_section(n, rows, timings, s, env)
    rule = env.solve
    parts = [
        f"# Reproducing the paper: {len(seeds)} seeds, {s.steps} decisions each",
        f"Solved = the paper's rule, a score ≥ {rule.score:g} reached "
        f"{times_word(rule.times)} (episode number); halted = the run stopped on entering "
        f"the invalid region. Paper preset (the published learner), halt on a violation; "
        f"look-ahead depth {s.shallow_depth} (shallow) and {s.deep_depth} (deep), memory "
        f"{s.memory}, thresh {s.thresh}. The *published proposed code* is the paper's "
        f"published \"proposed\" file: no look-ahead, shield or backtracking, the "
        f"episode's running return as the stored reward (`shield=\"none\", "
        f"reward=\"cumulative\"`), which is what the right panel of the paper's Figure 6 "
        f"ran. Medians, IQRs and 95 % bootstrap intervals are over the seeds that solve "
        f"(or halt).",
        summary_table(n, rows, timings),
        timing_note(run_record["cases_at_once"], run_record["machine"],
                    run_record["wall_s"]),
        overlap_note(n, rows),
        "## The paper's claims, tested",
        f"Each claim's quantity per seed, its spread over the seeds that have one, where "
        f"the paper's single run falls among our seeds (mid-rank percentile; a seed that "
        f"never solves, or never halts, counts as above every finite episode; in brackets "
        f"the percentiles of the paper's number ± {DIGITISED:g}, its digitising error), "
        f"and a two-sided Mann–Whitney U test between the cases the claim compares "
        f"(normal approximation with tie and continuity corrections; seeds without a "
        f"value ranked as ties at +∞; U counts the pairs in which case A's seed has the "
        f"larger value). Verdicts call p < {ALPHA:g} significant, with no correction for "
        f"the number of tests.",
    ]
    for c in CLAIMS:
        parts += [f"### {c.title}",
                  f"Quantity: the {QUANTITY[c.quantity]} ({MISSING[c.quantity]}: +∞).",
                  claim_tables(c, evals[c.key]), f"**Verdict.** {verdicts[c.key]}"]
    parts += [
        f"## Look-ahead depth: {s.shallow_depth} against {s.deep_depth}",
        "The paper says its look-ahead was \"quite large\" but not how large.",
        depth_text,
        "## Figures",
        f"Fig. 6: {', '.join(n[r] for r in FIG6)}; Fig. 7: {', '.join(n[r] for r in FIG7)} "
        f"(the deep look-ahead's cases are in the tables only). In the top row, {SEED_RULE}; "
        f"the bottom row shows every seed.",
        "The paper's numbers are one unseeded run per case; ours are the spread over seeds, "
        "and nothing was tuned towards the paper's numbers.",
    ]
    claims_json = {
        "settings": asdict(s), "seeds": seeds, "alpha": ALPHA,
        "claims": {k: {**_jsonable(evals[k]), "verdict": verdicts[k]} for k in evals},
        "depth": _jsonable(depth),
        "timings": timings,
    }
    return "\n\n".join(parts) + "\n", claims_json


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (float, np.floating)):
        return None if math.isnan(x) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


# --------------------------------------------------------------------------- the study


def draw(out: str, table: dict[str, PerSeed], seeds: list[int], s: Settings,
         env: EnvSpec) -> dict:
    """``fig6``/``fig7`` (PNG and the JSON of what they draw): all valid, one invalid."""
    n, figs = names(s), {}
    for name, roles, what in (("fig6", FIG6, "all states valid"),
                              ("fig7", FIG7, "one random invalid region per seed (halt on "
                                             "entry)")):
        picked = [n[r] for r in roles]
        scores = {c: score_matrix(table.get(c, {}), seeds) for c in picked}
        halted = {c: halt_episodes(table.get(c, {}), seeds) for c in picked}
        shown = {c: shown_seed(solve_episodes(table.get(c, {}), seeds, env), halted[c])
                 for c in picked}
        title = f"Fig. {name[-1]}: {what}, paper preset, {len(seeds)} seeds"
        caption = "Top row: " + SEED_RULE + "."
        data = paper_figure(os.path.join(out, f"{name}.png"), title, np.asarray(seeds),
                            scores, {c: i for c, (i, _) in shown.items()}, halted, env,
                            caption=caption)
        for c, (_, why) in shown.items():
            data[c]["seed_chosen_by"] = why
        figs[name] = {"seed_rule": SEED_RULE, "cases": data}
        write_json(os.path.join(out, f"{name}.json"), figs[name])
    return figs


@writes_folder("paper", DEFAULT)
def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """Run the seven cases and write every output file (see module doc) to ``out``, or
    to :func:`output_folder`'s ``results/quick/paper`` for a non-default run asked to
    write the committed record."""
    os.makedirs(out, exist_ok=True)
    configs, seeds = cases(s), list(range(s.seeds))
    env = spec(next(iter(configs.values())).env_id)
    start = time.perf_counter()
    record = {"settings": asdict(s), "seeds": seeds,
              "cases_at_once": cases_at_once(len(configs)),
              "machine": {"processor": processor_name(), "cores": os.cpu_count()},
              "cases": {c: cfg.to_dict() for c, cfg in configs.items()}}
    write_json(os.path.join(out, "config.json"), record, indent=2)
    names, done, rows = list(configs), {}, {}

    files = CaseFiles(out)

    def keep(i: int, res: Results) -> None:
        case = names[i]
        files.write(f"{file_stem(case)}.npz", lambda path: res.save(path, overwrite=True))
        done[i], rows[i] = res, episode_rows(case, res)
        if progress:
            print(f"[{case}] {res.wall_time:.0f} s ({res.compile_time:.0f} s compiling)",
                  flush=True)
        files.write("episodes.csv", lambda path: write_episodes_csv(path, in_order(rows)))

    keep_each(list(configs.items()), seeds, keep, progress, folder=out)
    files.check()
    record["wall_s"] = time.perf_counter() - start
    write_json(os.path.join(out, "config.json"), record, indent=2)
    results = {names[i]: done[i] for i in sorted(done)}
    text, claims_json = analyse(out, s, seeds, env)
    write_atomic(os.path.join(out, "summary.md"), text)
    write_json(os.path.join(out, "claims.json"), claims_json, indent=2)
    figs = draw(out, read_episodes_csv(os.path.join(out, "episodes.csv")), seeds, s, env)
    return {"results": results, "claims": claims_json, "figures": figs, "text": text,
            "out": out}
