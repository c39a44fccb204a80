"""Tables: the CSV files a study writes and reads back, and the Markdown drawn from them.

A study writes its numbers once, as tidy CSV (:func:`write_csv`: a NaN is an empty
cell), and computes every table from the file read back (:func:`read_csv`: numbers as
floats, empty cells as NaN), so a table never shows a number the CSV does not hold.
:func:`select` and :func:`column` pick rows and columns; :func:`fmt`, :func:`span`,
:func:`median_iqr` and :func:`share` format cells, and :func:`markdown` lays them out.

>>> rows = [{"mode": "none", "violations": 1234.0}, {"mode": "backtrack", "violations": 0.0}]
>>> print(markdown(["shield", "violations"], [[r["mode"], fmt(r["violations"])] for r in rows]))
| shield | violations |
|---|---|
| none | 1,234 |
| backtrack | 0 |
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence

import numpy as np

from jaxshield import metrics as M
from jaxshield.files import csv_text, write_atomic

# --------------------------------------------------------------------------- CSV


def cell(value: object) -> object:
    """A value as :func:`write_csv` writes it: a NaN is empty, a whole float has no point.

    >>> cell(3.0), cell(0.125), cell(float("nan")), cell("none"), cell(7)
    ('3', '0.125', '', 'none', 7)
    """
    if isinstance(value, float):
        if math.isnan(value):
            return ""
        return f"{value:.0f}" if value.is_integer() else f"{value:.6g}"
    return value


def write_csv(path: str, rows: Iterable[dict], fields: Sequence[str]) -> None:
    """Write the ``fields`` of ``rows`` atomically, each value through :func:`cell`."""
    write_atomic(path, csv_text(({k: cell(r[k]) for k in fields} for r in rows), fields))


def parse(text: str) -> float | str:
    """A CSV cell read back: a number as a float, empty as NaN, anything else as text.

    >>> parse("3"), parse(""), parse("backtrack")
    (3.0, nan, 'backtrack')
    """
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        return text


def read_csv(path: str) -> list[dict]:
    """The rows of a CSV written by :func:`write_csv`, every cell through :func:`parse`."""
    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def select(rows: list[dict], **labels: object) -> list[dict]:
    """The rows whose label columns equal ``labels`` (numbers compared as floats).

    >>> select([{"k": 1.0, "sh": "none"}, {"k": 2.0, "sh": "none"}], k=2)
    [{'k': 2.0, 'sh': 'none'}]
    """
    def same(a, b):
        return float(a) == float(b) if isinstance(b, (int, float)) else a == b

    return [r for r in rows if all(same(r[k], v) for k, v in labels.items())]


def column(rows: list[dict], name: str) -> np.ndarray:
    """Column ``name`` of ``rows`` as a float array."""
    return np.array([r[name] for r in rows], float)


def score_matrix(per_seed: dict[int, dict[str, np.ndarray]], seeds: Sequence[int]) -> np.ndarray:
    """``[S, E]`` NaN-padded scores in the order of ``seeds``, from ``{seed: {"score": …}}``.

    >>> score_matrix({0: {"score": np.array([5.0, 9.0])}, 1: {"score": np.array([7.0])}}, [1, 0])
    array([[ 7., nan],
           [ 5.,  9.]])
    """
    width = max((len(per_seed.get(s, {}).get("score", [])) for s in seeds), default=0)
    out = np.full((len(seeds), max(width, 1)), np.nan)
    for i, s in enumerate(seeds):
        sc = per_seed.get(s, {}).get("score", np.zeros(0))
        out[i, : sc.size] = sc
    return out


def score_rows(rows: list[dict]) -> np.ndarray:
    """:func:`score_matrix` of tidy per-episode rows, one row per seed in seed order (one
    row of NaN if there is none).

    >>> score_rows([{"seed": 0.0, "score": 5.0}, {"seed": 1.0, "score": 7.0},
    ...             {"seed": 0.0, "score": 9.0}])
    array([[ 5.,  9.],
           [ 7., nan]])
    """
    seeds = sorted({int(r["seed"]) for r in rows})
    if not seeds:
        return np.full((1, 1), np.nan)
    per_seed = {s: {"score": np.array([r["score"] for r in rows if int(r["seed"]) == s])}
                for s in seeds}
    return score_matrix(per_seed, seeds)


# --------------------------------------------------------------------------- cells


def median(values: np.ndarray) -> float:
    """The median of the values that are not NaN (NaN if none)."""
    v = np.asarray(values, float)
    v = v[~np.isnan(v)]
    return float(np.median(v)) if v.size else math.nan


def fmt(x: float | None, digits: int = 0, grouped: bool = True) -> str:
    """A number for a table, ``–`` for a missing one (``None`` or NaN).

    >>> fmt(1234.5), fmt(24.37, 1), fmt(1234.0, grouped=False), fmt(float("nan"))
    ('1,234', '24.4', '1234', '–')
    """
    if x is None or np.isnan(x):
        return "–"
    return f"{x:{',' if grouped else ''}.{digits}f}"


def span(lo: float, hi: float) -> str:
    """``lo–hi`` without decimals, ``–`` if either end is missing.

    >>> span(3.0, 8.0), span(float("nan"), 8.0)
    ('3–8', '–')
    """
    return "–" if np.isnan(lo) or np.isnan(hi) else f"{lo:.0f}–{hi:.0f}"


def median_iqr(values: np.ndarray) -> str:
    """``median (q25–q75)`` of the values that are not NaN, ``–`` if none.

    >>> median_iqr(np.array([10.0, 20.0, 30.0, np.nan]))
    '20 (15–25)'
    """
    s = M.spread(values)
    if s["n"] == 0:
        return "–"
    return f"{s['median']:.0f} ({s['q25']:.0f}–{s['q75']:.0f})"


def share(part: float, whole: float) -> str:
    """``part (part / whole)``; ``–`` if the part is missing.

    >>> share(25.0, 1000.0)
    '25 (2.5%)'
    """
    return "–" if np.isnan(part) else f"{part:,.0f} ({part / max(whole, 1):.1%})"


def times_word(n: int) -> str:
    """How many times, in words: ``once``, ``twice``, ``3 times``.

    >>> times_word(2)
    'twice'
    """
    return {1: "once", 2: "twice"}.get(n, f"{n} times")


def markdown(head: Sequence[str], body: Iterable[Sequence[object]]) -> str:
    """A Markdown table: the ``head`` row, a rule, one line per row of ``body``."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in body]
    return "\n".join(lines)
