"""The reproduction end to end in quick mode, and its figure code on fixed data."""

import csv
import functools
import json
import os

import numpy as np
import pytest

from jaxshield import metrics as M
from jaxshield.envs import spec
from jaxshield.studies import main as study_main
from jaxshield.studies.figures import paper_figure, representative_seed
from jaxshield.studies.paper import CSV_FIELDS, PAPER_REPORTED, read_episodes_csv
from jaxshield.studies.tables import score_matrix

main = functools.partial(study_main, "paper")
RULE = spec("CartPole-v1").solve


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["--quick", "--seeds", "2", "--steps", "800", "--out", str(out)]) == 0
    return out


def test_quick_mode_writes_every_file(quick_run):
    for name in ("fig6.png", "fig7.png", "fig6.json", "fig7.json", "summary.md",
                 "episodes.csv", "config.json"):
        assert (quick_run / name).stat().st_size > 0, name
    assert len(list(quick_run.glob("*.npz"))) == 4
    cfg = json.loads((quick_run / "config.json").read_text())
    assert set(cfg["cases"]) == set(PAPER_REPORTED)
    assert cfg["cases"]["proposed, one invalid"]["shield"] == "backtrack"
    assert cfg["cases"]["baseline, one invalid"]["on_violation"] == "halt"


def _table_rows(summary: str) -> dict[str, list[str]]:
    rows = {}
    for line in summary.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] in PAPER_REPORTED:
            rows[cells[0]] = cells
    return rows


def test_summary_table_has_four_rows_and_columns(quick_run):
    text = (quick_run / "summary.md").read_text()
    header = next(line for line in text.splitlines() if line.startswith("| case"))
    for column in ("paper", "median", "IQR", "95 % CI", "solved", "halted", "violations",
                   "backtracks", "resets", "wall time"):
        assert column in header
    rows = _table_rows(text)
    assert list(rows) == list(PAPER_REPORTED)
    assert all(len(r) == 12 for r in rows.values())


def test_summary_numbers_come_from_the_csv(quick_run):
    with open(quick_run / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_FIELDS
    rows_text = _table_rows((quick_run / "summary.md").read_text())
    for case in PAPER_REPORTED:
        mine = [r for r in rows if r["case"] == case]
        violations = sum(int(r["violations"]) for r in mine)
        assert rows_text[case][8] == str(violations)
        halted_seeds = {r["seed"] for r in mine if r["halted"] == "1"}
        assert rows_text[case][6] == f"{len(halted_seeds) / 2:.0%}"
        # The solve episode, recomputed with the paper's rule by hand.
        solved = []
        for seed in ("0", "1"):
            scores = [float(r["score"]) for r in mine if r["seed"] == seed]
            hits = np.cumsum(np.array(scores) >= 190)
            solved.append(float(np.argmax(hits >= 2) + 1) if (hits >= 2).any() else np.nan)
        expect = "–" if np.isnan(solved).all() else f"{np.nanmedian(solved):.0f}"
        assert rows_text[case][2] == expect


def test_figure_data_match_the_csv(quick_run):
    table = read_episodes_csv(os.fspath(quick_run / "episodes.csv"))
    for fig, valid in (("fig6", "all valid"), ("fig7", "one invalid")):
        data = json.loads((quick_run / f"{fig}.json").read_text())
        for model in ("baseline", "proposed"):
            seed = data[model]["seed"]
            csv_scores = table[f"{model}, {valid}"][seed]["score"]
            np.testing.assert_array_equal(data[model]["single"]["score"], csv_scores)


def test_bad_arguments_exit_2_with_one_line(capsys, tmp_path):
    for argv in (["--seeds", "0"], ["--steps", "x"], ["--bogus"]):
        assert main(argv + ["--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "error" in err


def test_unwritable_output_exits_2(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["--quick", "--out", str(blocker / "sub")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_paper_figure_on_fixed_results(tmp_path):
    seeds = np.array([0, 1, 2])
    scores = {
        "baseline": np.array([[10, 200, 195, np.nan], [20, 30, np.nan, np.nan],
                              [50, 190, 191, 300]], float),
        "proposed": np.array([[10, 20, 30, 40], [200, 200, np.nan, np.nan],
                              [5, 6, 7, np.nan]], float),
    }
    solved = M.solved_at_paper(scores["proposed"], RULE.score, RULE.times)  # [nan, 2, nan]
    idx = representative_seed(solved)
    halted = {"baseline": np.array([np.nan, 2.0, np.nan]), "proposed": np.full(3, np.nan)}
    data = paper_figure(os.fspath(tmp_path / "f.png"), "t", seeds, scores, idx, halted)
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert data["baseline"]["seed"] == int(seeds[idx])
    row = scores["proposed"][idx]
    np.testing.assert_array_equal(data["proposed"]["single"]["score"], row[~np.isnan(row)])
    # Band: median over the seeds that reached the episode.
    assert data["baseline"]["band"]["median"][0] == 20.0
    assert data["baseline"]["band"]["seeds_running"] == [3, 3, 2, 1]
    # The running average of the single seed is the trailing 10-episode mean.
    single = data["proposed"]["single"]
    assert single["running_average"][-1] == pytest.approx(np.mean(single["score"]))


def test_representative_seed_is_the_median_solver():
    assert representative_seed(np.array([30.0, 10.0, 20.0])) == 2
    # Unsolved seeds rank last: [10, unsolved, unsolved] -> the middle one is seed 0.
    assert representative_seed(np.array([np.nan, 10.0, np.nan])) == 0
    assert representative_seed(np.array([5.0, np.nan, 7.0, 6.0])) == 3


def test_score_matrix_pads_with_nan():
    table = {0: {"score": np.array([1.0, 2.0])}, 1: {"score": np.array([3.0])}}
    m = score_matrix(table, [0, 1])
    np.testing.assert_array_equal(m, np.array([[1.0, 2.0], [3.0, np.nan]]))
