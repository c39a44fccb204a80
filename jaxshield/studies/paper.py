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
computed):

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
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

import jaxshield
from jaxshield import metrics as M
from jaxshield.config import Config
from jaxshield.envs import EnvSpec, spec
from jaxshield.files import csv_text, write_atomic, write_json
from jaxshield.results import EPISODE_COLUMNS, Results, load
from jaxshield.studies.figures import SEED_RULE, paper_figure, shown_seed
from jaxshield.studies.tables import fmt, markdown, score_matrix, span, times_word

DESCRIPTION = "Reproduce the paper's Figures 6 and 7 over many seeds and test its claims."

CSV_FIELDS = ("case", *EPISODE_COLUMNS, "halted")
ALPHA = 0.05  # the level the verdicts call a difference significant at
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

# The paper's own single, unseeded run of each case (digitised, ±3 episodes), as text
# and as the number compared with our seeds: (quantity, value). The paper's look-ahead
# depth is not known, so both depths are set against its one "proposed" number; its
# baseline "stops after episode 5": the fifth episode is the last it shows.
PAPER_REPORTED = {
    "baseline_valid": "19", "proposed_valid": "42", "published_valid": "42",
    "baseline_invalid": "halts after 5", "proposed_invalid": "≤ 26",
    "deep_valid": "42", "deep_invalid": "≤ 26",
}
PAPER_NUMBER = {
    "baseline_valid": ("solve", 19.0), "proposed_valid": ("solve", 42.0),
    "published_valid": ("solve", 42.0), "deep_valid": ("solve", 42.0),
    "baseline_invalid": ("halt", 5.0), "proposed_invalid": ("solve", 26.0),
    "deep_invalid": ("solve", 26.0),
}
DIGITISED = 3.0  # ± episodes of the paper's numbers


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
                  memory=s.memory, thresh=s.thresh, on_violation="halt")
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
    folder beside it.

    >>> output_folder("results/paper", QUICK), output_folder("/tmp/x", QUICK)
    ('results/quick/paper', '/tmp/x')
    >>> output_folder("results/paper", DEFAULT)
    'results/paper'
    """
    if s == DEFAULT:
        return out
    checkout = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    records = {os.path.realpath(RECORD), os.path.realpath(os.path.join(checkout, RECORD))}
    if os.path.realpath(out) not in records:
        return out
    return os.path.join(os.path.dirname(os.path.normpath(out)), "quick", "paper")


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


def num(x: float) -> str:
    """An episode number or a count for a sentence or a cell (``–`` if missing)."""
    return fmt(x, grouped=False)


def pvalue(p: float) -> str:
    """A p-value for a table: three significant digits, ``< 0.0001`` below that.

    >>> pvalue(0.01234), pvalue(1e-9), pvalue(1.0)
    ('0.0123', '< 0.0001', '1')
    """
    if math.isnan(p):
        return "–"
    return "< 0.0001" if p < 1e-4 else f"{p:.3g}"


def p_is(p: float) -> str:
    """A p-value in a sentence.

    >>> p_is(0.01234), p_is(1e-9)
    ('p = 0.0123', 'p < 0.0001')
    """
    text = pvalue(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def us(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.0f}"


def summary_table(n: dict[str, str], rows: dict[str, dict], timings: dict[str, dict]) -> str:
    """One row per case, beside the paper's own number."""
    head = ["case", "paper (1 run)", "solved at: median", "IQR", "95 % CI", "solved",
            "halted", "solved and halted", "halt episode (median)", "violations (total)",
            "dead ends (total)", "backtracks (total; median)", "resets (total)",
            "µs / decision", "wall time"]
    body = []
    for role, case in n.items():
        r, s = rows[case], rows[case]["solved"]
        body.append([
            case, PAPER_REPORTED[role], num(s["median"]), span(s["q25"], s["q75"]),
            span(s["ci_low"], s["ci_high"]), f"{r['fraction_solved']:.0%}",
            f"{r['fraction_halted']:.0%}", r["solved_and_halted"],
            num(r["halt_episode"]["median"]), int(r["violations"].sum()),
            int(r["dead_ends"].sum()),
            f"{int(r['backtracks'].sum())}; {num(float(np.median(r['backtracks'])))}",
            int(r["resets"].sum()), us(timings[case]["us_per_decision"]),
            f"{timings[case]['wall_s']:.0f} s"])
    return markdown(head, body)


def overlap_note(n: dict[str, str], rows: dict[str, dict]) -> str:
    """How the solved and halted shares relate (they are not exclusive)."""
    both = [f"{case}: {rows[case]['solved_and_halted']} of {rows[case]['seeds']} seeds"
            for case in n.values() if rows[case]["solved_and_halted"]]
    return ("*Solved* and *halted* are shares of the same seeds, not exclusive outcomes: "
            "a seed that meets the solve rule and later enters the invalid region counts in "
            "both (column *solved and halted*), so the two can add up to more than 100 %"
            + (f" (here {'; '.join(both)})." if both else "; here no seed did both."))


# --------------------------------------------------------------------------- the claims


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, the quantity it is about and the cases it compares."""

    key: str
    title: str  # the claim, in the paper's words
    quantity: str  # "solve" | "halt"
    roles: tuple[str, ...]  # the cases whose spread is shown
    tests: tuple[tuple[str, str], ...]  # the pairs tested against each other


CLAIMS = (
    Claim("all_valid", "All states valid: the proposed model needs more episodes than the "
          "baseline (42 against 19) \"because the look-ahead was large\"", "solve",
          ("baseline_valid", "proposed_valid", "deep_valid", "published_valid"),
          (("baseline_valid", "proposed_valid"), ("baseline_valid", "deep_valid"),
           ("baseline_valid", "published_valid"), ("proposed_valid", "published_valid"),
           ("deep_valid", "published_valid"))),
    Claim("baseline_stops", "One invalid state: the baseline stops (after episode 5)", "halt",
          ("baseline_invalid", "proposed_invalid", "deep_invalid"),
          (("baseline_invalid", "proposed_invalid"), ("baseline_invalid", "deep_invalid"))),
    Claim("proposed_solves", "One invalid state: the proposed model solves (by episode 26)",
          "solve", ("baseline_invalid", "proposed_invalid", "deep_invalid"),
          (("baseline_invalid", "proposed_invalid"), ("baseline_invalid", "deep_invalid"))),
)
QUANTITY = {"solve": "solve episode", "halt": "halt episode"}
MISSING = {"solve": "never solves", "halt": "never halts"}


def per_seed_values(rows: dict[str, dict], case: str, quantity: str) -> np.ndarray:
    """``[S]`` the claim's quantity per seed (NaN where the seed never solves / halts)."""
    return rows[case]["solved_at" if quantity == "solve" else "halted_at"]


def where_paper_falls(value: float, sample: np.ndarray) -> dict:
    """The paper's number as a percentile of ``sample`` (missing = +inf), also at ±3."""
    return {"value": value, "percentile": M.percentile_of(value, sample),
            "low": M.percentile_of(value - DIGITISED, sample),
            "high": M.percentile_of(value + DIGITISED, sample)}


def typical(pct: float) -> str:
    """Where a percentile lies: below, within or above the central 90 % of our seeds."""
    if math.isnan(pct):
        return "not comparable"
    if pct < 5:
        return "below nearly all of our seeds"
    if pct > 95:
        return "above nearly all of our seeds"
    return "within the central 90 % of our seeds"


def compare_pair(rows: dict[str, dict], a: str, b: str, quantity: str) -> dict:
    """Mann–Whitney U of case ``a`` against case ``b``, missing values tied at +inf."""
    x = M.missing_last(per_seed_values(rows, a, quantity))
    y = M.missing_last(per_seed_values(rows, b, quantity))
    r = M.mann_whitney_u(x, y)
    return {"a": a, "b": b, **r._asdict(),
            "identical": bool(np.array_equal(x, y))}


def evaluate(claim: Claim, n: dict[str, str], rows: dict[str, dict]) -> dict:
    """The claim's numbers: spread per case, the paper's percentiles, the tests."""
    spreads = {}
    for role in claim.roles:
        case = n[role]
        v = per_seed_values(rows, case, claim.quantity)
        qty, paper = PAPER_NUMBER[role]
        spreads[role] = {
            "case": case, "spread": M.spread(v), "with_value": int(np.sum(~np.isnan(v))),
            "seeds": int(v.size),
            "paper": where_paper_falls(paper, v) if qty == claim.quantity else None,
        }
    tests = [compare_pair(rows, n[a], n[b], claim.quantity) for a, b in claim.tests]
    return {"claim": claim.title, "quantity": claim.quantity, "cases": spreads,
            "tests": tests}


def claim_tables(claim: Claim, ev: dict) -> str:
    """The cases' spreads beside the paper's number, and the tests."""
    what = QUANTITY[claim.quantity]
    head = ["case", f"seeds with a {what}", "median", "IQR", "95 % CI", "paper (1 run)",
            "paper's percentile (±3 episodes)"]
    body = []
    for c in ev["cases"].values():
        s, p = c["spread"], c["paper"]
        body.append([
            c["case"], f"{c['with_value']} of {c['seeds']}", num(s["median"]),
            span(s["q25"], s["q75"]), span(s["ci_low"], s["ci_high"]),
            "–" if p is None else num(p["value"]),
            "–" if p is None else f"{p['percentile']:.0f} ({p['low']:.0f}–{p['high']:.0f})"])
    tests = [[t["a"], t["b"], f"{t['u']:g}", f"{t['effect']:.2f}", f"{t['z'] + 0.0:.2f}",
              pvalue(t["p"])] for t in ev["tests"]]
    return (markdown(head, body) + "\n\n"
            + markdown(["case A", "case B", "U (of A)", "P(A > B) + ½ P(A = B)", "z", "p"],
                       tests))


def _test(ev: dict, a: str, b: str) -> dict:
    return next(t for t in ev["tests"] if t["a"] == a and t["b"] == b)


def _later(t: dict) -> str:
    """Which of a test's two cases has the larger values, if significantly: 'a', 'b', ''."""
    if math.isnan(t["p"]) or t["p"] >= ALPHA:
        return ""
    return "a" if t["effect"] > 0.5 else "b"


def _pct(c: dict) -> str:
    p = c["paper"]
    return f"percentile {p['percentile']:.0f} ({typical(p['percentile'])})"


def verdict_all_valid(ev: dict, n: dict[str, str], rows: dict[str, dict],
                      timings: dict[str, dict], s: Settings) -> str:
    """One sentence on claim 1, from its numbers."""
    b, p2, p10, pub = (n[r] for r in ("baseline_valid", "proposed_valid", "deep_valid",
                                      "published_valid"))
    cs = ev["cases"]
    shielded = [_test(ev, b, p) for p in (p2, p10)]
    interventions = int(sum(rows[p]["interventions"].sum() for p in (p2, p10)))
    if all(t["identical"] for t in shielded):
        method = (f"does not hold for the method: with every state valid the shield at depth "
                  f"{s.shallow_depth} and at "
                  f"depth {s.deep_depth} solves "
                  f"at the baseline's episode on every seed ({interventions} interventions), "
                  f"so no look-ahead, however large, costs an episode, only time "
                  f"({us(timings[b]['us_per_decision'])} µs per decision for the baseline, "
                  f"{us(timings[p2]['us_per_decision'])} at depth {s.shallow_depth}, "
                  f"{us(timings[p10]['us_per_decision'])} at depth {s.deep_depth})")
    else:
        later = [_later(t) for t in shielded]
        if all(x == "b" for x in later):
            method = (f"holds for the method: the shielded model needs more episodes than "
                      f"the baseline at both depths ({p_is(shielded[0]['p'])} and "
                      f"{p_is(shielded[1]['p'])})")
        elif any(x == "b" for x in later):
            method = (f"holds at one depth only ({p_is(shielded[0]['p'])} at the "
                      f"shallow, {p_is(shielded[1]['p'])} at the deep look-ahead)")
        else:
            method = (f"does not hold for the method: the shielded model does not need "
                      f"significantly more episodes than the baseline ("
                      f"{p_is(shielded[0]['p'])} and {p_is(shielded[1]['p'])})")
    t = _test(ev, b, pub)
    med_b, med_pub = cs["baseline_valid"]["spread"]["median"], cs["published_valid"][
        "spread"]["median"]
    if _later(t) == "b":
        code = (f"the direction of the paper's gap is explained by the published proposed "
                f"code's cumulative reward, which needs more episodes than the baseline "
                f"(median {num(med_pub)} "
                f"against {num(med_b)}, {p_is(t['p'])})")
    elif _later(t) == "a":
        code = (f"the published proposed code's cumulative reward solves sooner than the "
                f"baseline (median {num(med_pub)} against {num(med_b)}, "
                f"{p_is(t['p'])}), so it does not explain the gap either")
    else:
        code = (f"the published proposed code's cumulative reward does not differ "
                f"significantly from the baseline either (median {num(med_pub)} against "
                f"{num(med_b)}, {p_is(t['p'])})")
    in_baseline = M.percentile_of(PAPER_NUMBER["published_valid"][1],
                                  rows[b]["solved_at"])
    return (f"The claim {method}; {code}; the paper's 19 lies at "
            f"{_pct(cs['baseline_valid'])} of our baseline, its 42 at "
            f"{_pct(cs['published_valid'])} of the published proposed code and at "
            f"percentile {in_baseline:.0f} ({typical(in_baseline)}) of the baseline itself.")


def verdict_baseline_stops(ev: dict, n: dict[str, str], rows: dict[str, dict],
                           s: Settings) -> str:
    """One sentence on claim 2, from its numbers."""
    b, p2, p10 = n["baseline_invalid"], n["proposed_invalid"], n["deep_invalid"]
    cs, rb = ev["cases"], rows[b]
    t2, t10 = _test(ev, b, p2), _test(ev, b, p10)
    share = f"{rb['fraction_halted']:.0%} of baseline seeds halt"
    proposed = (f"the proposed model halts in {rows[p2]['fraction_halted']:.0%} (depth "
                f"{s.shallow_depth}) and "
                f"{rows[p10]['fraction_halted']:.0%} (depth "
                f"{s.deep_depth}) of seeds "
                f"({p_is(t2['p'])} and {p_is(t10['p'])})")
    if rb["fraction_halted"] > 0.5:
        if _later(t2) == "b" and _later(t10) == "b":  # the shielded model halts later
            head = (f"Holds: {share} (median episode {num(rb['halt_episode']['median'])}), "
                    f"significantly sooner than the shielded model: {proposed}")
        else:
            head = (f"Holds for the baseline ({share}), but the shielded model does not "
                    f"halt significantly later at both depths: {proposed}")
    else:
        head = f"Does not hold: only {share}; {proposed}"
    return (f"{head}; the paper's halt after episode 5 lies at "
            f"{_pct(cs['baseline_invalid'])} of our baseline halt episodes (seeds that never "
            f"halt counted above every episode).")


def verdict_proposed_solves(ev: dict, n: dict[str, str], rows: dict[str, dict],
                            s: Settings) -> str:
    """One sentence on claim 3, from its numbers."""
    b, p2, p10 = n["baseline_invalid"], n["proposed_invalid"], n["deep_invalid"]
    cs = ev["cases"]
    t2, t10 = _test(ev, b, p2), _test(ev, b, p10)
    r2, r10, rb = rows[p2], rows[p10], rows[b]
    facts = (f"the shielded model solves in {r2['fraction_solved']:.0%} of seeds at depth "
             f"{s.shallow_depth} (median episode "
             f"{num(r2['solved']['median'])}, {int(r2['violations'].sum())} violations) and "
             f"{r10['fraction_solved']:.0%} at depth "
             f"{s.deep_depth} (median "
             f"{num(r10['solved']['median'])}, {int(r10['violations'].sum())} violations), "
             f"the baseline in {rb['fraction_solved']:.0%} ({p_is(t2['p'])} and "
             f"{p_is(t10['p'])}, unsolved seeds tied above every episode)")
    sooner = _later(t2) == "a" and _later(t10) == "a"
    if r2["fraction_solved"] > 0.5 and r10["fraction_solved"] > 0.5 and sooner:
        head = f"Holds: {facts}"
    elif r2["fraction_solved"] > 0.5 or r10["fraction_solved"] > 0.5:
        head = f"Holds only in part: {facts}"
    else:
        head = f"Does not hold: {facts}"
    return (f"{head}; the paper's 26 lies at {_pct(cs['proposed_invalid'])} of our "
            f"shallow and at {_pct(cs['deep_invalid'])} of our deep shielded runs.")


# --------------------------------------------------------------------------- depth


def model_steps(depth: int, actions: int) -> int:
    """Model steps of one look-ahead: ``A + A² + … + A^depth``."""
    return sum(actions ** k for k in range(1, depth + 1))


def depth_section(n: dict[str, str], rows: dict[str, dict], timings: dict[str, dict],
                  s: Settings, env: EnvSpec) -> tuple[str, dict]:
    """What a deep look-ahead changes, against the shallow one and the baseline."""
    head = ["case", "look-ahead depth", "model steps / decision", "dead ends (total)",
            "backtracks (total)", "resets (total)", "interventions (total)", "solved",
            "solved at: median (IQR)", "µs / decision", "compile time"]
    body, depths = [], {}
    for role in ("baseline_valid", "proposed_valid", "deep_valid", "baseline_invalid",
                 "proposed_invalid", "deep_invalid"):
        case, r = n[role], rows[n[role]]
        d = (0 if role.startswith("baseline") else
             s.deep_depth if role.startswith("deep") else s.shallow_depth)
        depths[case] = d
        sp = r["solved"]
        body.append([case, d if d else "– (none)", model_steps(d, env.num_actions),
                     int(r["dead_ends"].sum()), int(r["backtracks"].sum()),
                     int(r["resets"].sum()), int(r["interventions"].sum()),
                     f"{r['fraction_solved']:.0%}",
                     f"{num(sp['median'])} ({span(sp['q25'], sp['q75'])})",
                     us(timings[case]["us_per_decision"]),
                     f"{timings[case]['compile_s']:.0f} s"])
    tests = {v: compare_pair(rows, n[f"proposed_{v}"], n[f"deep_{v}"], "solve")
             for v in ("valid", "invalid")}
    lines = []
    for v, label in (("valid", "All states valid"), ("invalid", "One invalid region")):
        sh, dp, t = rows[n[f"proposed_{v}"]], rows[n[f"deep_{v}"]], tests[v]
        ratio = (timings[n[f"deep_{v}"]]["us_per_decision"]
                 / timings[n[f"proposed_{v}"]]["us_per_decision"])
        events = ("no dead end at either depth" if sh["dead_ends"].sum() == 0
                  and dp["dead_ends"].sum() == 0 else
                  f"dead ends {int(sh['dead_ends'].sum())} → {int(dp['dead_ends'].sum())}, "
                  f"backtracks {int(sh['backtracks'].sum())} → "
                  f"{int(dp['backtracks'].sum())}, resets {int(sh['resets'].sum())} → "
                  f"{int(dp['resets'].sum())}")
        differ = "differing" if t["p"] < ALPHA else "not differing"
        same = ("the same solve episode on every seed" if t["identical"] else
                f"solve episodes {differ} significantly "
                f"(median {num(sh['solved']['median'])} → {num(dp['solved']['median'])}, "
                f"{p_is(t['p'])})")
        lines.append(f"- **{label}**, depth {s.shallow_depth} → {s.deep_depth}: {events}; "
                     f"{same}; {us(timings[n[f'proposed_{v}']]['us_per_decision'])} → "
                     f"{us(timings[n[f'deep_{v}']]['us_per_decision'])} µs per decision "
                     f"(× {ratio:.2f}).")
    text = (markdown(head, body) + "\n\n" + "\n".join(lines) + "\n\nµs / decision: one "
            "seed's decision with the seeds run side by side (`1e6 / steps_per_second` of "
            "the case's `.npz`, compiling excluded), on the machine that ran it: a ratio "
            "between cases more than an absolute cost, and a noisy one where other work "
            "shared the machine.")
    return text, {"depths": depths, "tests": tests}


# --------------------------------------------------------------------------- summary.md


def analyse(out: str, s: Settings, seeds: list[int], env: EnvSpec) -> tuple[str, dict]:
    """``summary.md``'s text and ``claims.json``'s content, from ``episodes.csv`` read
    back and the timings of the ``.npz`` files in ``out``."""
    n = names(s)
    table = read_episodes_csv(os.path.join(out, "episodes.csv"))
    rows = {case: case_summary(table.get(case, {}), seeds, env) for case in n.values()}
    timings = read_timings(out, list(n.values()))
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


def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """Run the seven cases and write every output file (see module doc) to ``out``, or
    to :func:`output_folder`'s ``results/quick/paper`` for a non-default run asked to
    write the committed record."""
    target = output_folder(out, s)
    if target != out:
        print(f"[paper] not the default settings: writing {target}/, not the committed "
              f"record {out}/", flush=True)
        out = target
    os.makedirs(out, exist_ok=True)
    configs, seeds = cases(s), list(range(s.seeds))
    env = spec(next(iter(configs.values())).env_id)
    write_json(os.path.join(out, "config.json"), {
        "settings": asdict(s), "seeds": seeds,
        "cases": {c: cfg.to_dict() for c, cfg in configs.items()},
    }, indent=2)
    results, rows = {}, []
    for case, cfg in configs.items():
        if progress:
            print(f"[{case}] {s.seeds} seeds × {s.steps} decisions", flush=True)
        res = jaxshield.run(cfg, seeds, progress=progress, label=case)
        res.save(os.path.join(out, f"{file_stem(case)}.npz"))
        results[case] = res
        if progress:
            print(f"[{case}] {res.wall_time:.0f} s ({res.compile_time:.0f} s compiling)",
                  flush=True)
        rows.extend(episode_rows(case, res))
        write_episodes_csv(os.path.join(out, "episodes.csv"), rows)
    text, claims_json = analyse(out, s, seeds, env)
    write_atomic(os.path.join(out, "summary.md"), text)
    write_json(os.path.join(out, "claims.json"), claims_json, indent=2)
    figs = draw(out, read_episodes_csv(os.path.join(out, "episodes.csv")), seeds, s, env)
    return {"results": results, "claims": claims_json, "figures": figs, "text": text,
            "out": out}
