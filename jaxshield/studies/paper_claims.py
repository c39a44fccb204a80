"""The paper's claims, tested: the tables, verdicts and depth section of the
reproduction's ``summary.md`` (:mod:`jaxshield.studies.paper` runs the cases).

Every function here reads the per-case summaries computed from ``episodes.csv`` and
the timings of the cases' ``.npz`` files, and returns Markdown; every verdict is chosen
from the numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from jaxshield import metrics as M
from jaxshield.envs import EnvSpec
from jaxshield.studies.tables import fmt, markdown, span

if TYPE_CHECKING:
    from jaxshield.studies.paper import Settings

ALPHA = 0.05  # the level the verdicts call a difference significant at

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
        unsolved = sh["fraction_solved"] == 0 and dp["fraction_solved"] == 0
        same = ("no seed solved at either depth" if unsolved else
                "the same solve episode on every seed" if t["identical"] else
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


