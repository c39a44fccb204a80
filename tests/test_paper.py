"""The reproduction end to end in quick mode, its numbers recomputed from the CSV, its
verdicts' branches on made-up numbers, where quick runs write, and its figure code on
fixed data."""

import csv
import dataclasses
import functools
import importlib.util
import json
import os
import shutil

import numpy as np
import pytest

from jaxshield import metrics as M
from jaxshield.bench import processor_name
from jaxshield.envs import spec
from jaxshield.results import load
from jaxshield.studies import main as study_main
from jaxshield.studies import paper as P
from jaxshield.studies import paper_claims as C
from jaxshield.studies.figures import SEED_RULE, paper_figure, representative_seed, shown_seed
from jaxshield.studies.tables import score_matrix

main = functools.partial(study_main, "paper")
RULE = spec("CartPole-v1").solve
ENV = spec("CartPole-v1")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEEDS = 2
SETTINGS = P.Settings(seeds=SEEDS, steps=800)  # --quick --seeds 2 --steps 800
NAMES = P.names(SETTINGS)


def _script(name):
    path = os.path.join(ROOT, "experiments", f"{name}.py")
    spec_ = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["--quick", "--seeds", str(SEEDS), "--steps", "800", "--out", str(out)]) == 0
    return out


def tables(md: str) -> list[list[dict]]:
    """Every Markdown table of ``md`` as a list of ``{header: cell}`` rows."""
    out, lines, i = [], md.splitlines(), 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            head = [c.strip() for c in lines[i].strip("|").split("|")]
            rows, i = [], i + 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(dict(zip(head, [c.strip() for c in lines[i].strip("|").split("|")],
                                     strict=True)))
                i += 1
            out.append(rows)
        else:
            i += 1
    return out


def csv_rows(folder) -> list[dict]:
    with open(folder / "episodes.csv", newline="") as f:
        return list(csv.DictReader(f))


def by_hand(rows: list[dict], case: str) -> dict[str, np.ndarray]:
    """Per seed, from the raw CSV rows: the paper's solve episode (score ≥ 190 twice,
    NaN if never) and the halt episode (NaN if none), computed without the library."""
    solve, halt = [], []
    for seed in range(SEEDS):
        mine = [r for r in rows if r["case"] == case and int(r["seed"]) == seed]
        hits = np.cumsum([float(r["score"]) >= 190 for r in mine])
        solve.append(float(np.argmax(hits >= 2) + 1) if (hits >= 2).any() else np.nan)
        halted = [int(r["episode"]) for r in mine if r["halted"] == "1"]
        halt.append(float(halted[0]) if halted else np.nan)
    return {"solve": np.array(solve), "halt": np.array(halt)}


def cell_number(text: str) -> float:
    return np.nan if text == "–" else float(text)


# --------------------------------------------------------------------------- the quick run


def test_quick_mode_writes_every_file(quick_run):
    for name in ("fig6.png", "fig7.png", "fig6.json", "fig7.json", "summary.md",
                 "claims.json", "episodes.csv", "config.json"):
        assert (quick_run / name).stat().st_size > 0, name
    assert len(list(quick_run.glob("*.npz"))) == len(P.ROLES) == 7
    cfg = json.loads((quick_run / "config.json").read_text())
    assert cfg["settings"] == {"seeds": 2, "steps": 800, "shallow_depth": 2, "deep_depth": 10,
                               "memory": 32, "thresh": 2}
    assert list(cfg["cases"]) == list(NAMES.values())
    c = {role: cfg["cases"][name] for role, name in NAMES.items()}
    assert c["proposed_invalid"]["shield"] == "backtrack" and c["proposed_invalid"]["depth"] == 2
    assert c["deep_invalid"]["shield"] == "backtrack" and c["deep_invalid"]["depth"] == 10
    assert c["deep_valid"]["depth"] == 10 and c["deep_valid"]["invalid_regions"] == 0
    assert c["published_valid"]["shield"] == "none"
    assert c["published_valid"]["reward"] == "cumulative"
    assert all(c[r]["reward"] == "step" for r in P.ROLES if r != "published_valid")
    assert all(c[r]["on_violation"] == "halt" and c[r]["preset"] == "paper" for r in P.ROLES)
    assert {int(r["seed"]) for r in csv_rows(quick_run)} == {0, 1}


def test_record_says_where_and_how_long(quick_run):
    """config.json names the CPU and the time all the cases took, at least the sum of
    their own wall times over the cases run at once; summary.md repeats both."""
    cfg = json.loads((quick_run / "config.json").read_text())
    assert cfg["machine"] == {"processor": processor_name(), "cores": os.cpu_count()}
    walls = [load(p).wall_time for p in quick_run.glob("*.npz")]
    assert sum(walls) / cfg["cases_at_once"] <= cfg["wall_s"] <= sum(walls) + 60
    text = (quick_run / "summary.md").read_text()
    assert (f"on a {os.cpu_count()}-core {processor_name()}; all the cases took "
            f"{cfg['wall_s']:.0f} s, compiling included.") in text


def test_summary_table_rows_and_columns(quick_run):
    main_table = tables((quick_run / "summary.md").read_text())[0]
    assert [r["case"] for r in main_table] == list(NAMES.values())
    for column in ("paper (1 run)", "solved at: median", "IQR", "95 % CI", "solved", "halted",
                   "solved and halted", "violations (total)", "dead ends (total)",
                   "backtracks (total; median)", "resets (total)", "µs / decision",
                   "wall time"):
        assert column in main_table[0], column
    assert [r["paper (1 run)"] for r in main_table] == [C.PAPER_REPORTED[r] for r in NAMES]


def test_summary_numbers_come_from_the_csv(quick_run):
    rows = csv_rows(quick_run)
    assert tuple(rows[0]) == P.CSV_FIELDS
    table = {r["case"]: r for r in tables((quick_run / "summary.md").read_text())[0]}
    for case in NAMES.values():
        mine = [r for r in rows if r["case"] == case]
        got = table[case]
        assert got["violations (total)"] == str(sum(int(r["violations"]) for r in mine))
        assert got["dead ends (total)"] == str(sum(int(r["dead_ends"]) for r in mine))
        assert got["resets (total)"] == str(sum(int(r["resets"]) for r in mine))
        hand = by_hand(rows, case)
        assert got["halted"] == f"{np.mean(~np.isnan(hand['halt'])):.0%}"
        assert got["solved"] == f"{np.mean(~np.isnan(hand['solve'])):.0%}"
        both = int(np.sum(~np.isnan(hand["solve"]) & ~np.isnan(hand["halt"])))
        assert got["solved and halted"] == str(both)
        expect = "–" if np.isnan(hand["solve"]).all() else f"{np.nanmedian(hand['solve']):.0f}"
        assert got["solved at: median"] == expect


def test_the_claims_numbers_come_from_the_csv(quick_run):
    rows = csv_rows(quick_run)
    md = (quick_run / "summary.md").read_text()
    all_tables = tables(md)
    claim_tables = all_tables[1:1 + 2 * len(C.CLAIMS)]
    for k, claim in enumerate(C.CLAIMS):
        spreads, tests = claim_tables[2 * k], claim_tables[2 * k + 1]
        assert [r["case"] for r in spreads] == [NAMES[r] for r in claim.roles]
        for r, role in zip(spreads, claim.roles, strict=True):
            v = by_hand(rows, NAMES[role])[claim.quantity]
            assert r["seeds with a " + C.QUANTITY[claim.quantity]] == (
                f"{int(np.sum(~np.isnan(v)))} of {SEEDS}")
            median = cell_number(r["median"])
            assert (np.isnan(median) and np.isnan(v).all()) or median == round(np.nanmedian(v))
            qty, paper = C.PAPER_NUMBER[role]
            if qty == claim.quantity:
                # The percentile rule by hand: below, plus half the ties; unsolved above all.
                key = np.where(np.isnan(v), np.inf, v)
                pct = 100 * (np.sum(key < paper) + 0.5 * np.sum(key == paper)) / key.size
                assert r["paper's percentile (±3 episodes)"].split(" ")[0] == f"{pct:.0f}"
            else:
                assert r["paper (1 run)"] == "–"
        assert [(r["case A"], r["case B"]) for r in tests] == [
            (NAMES[a], NAMES[b]) for a, b in claim.tests]
        for r, (a, b) in zip(tests, claim.tests, strict=True):
            x = np.where(np.isnan(v := by_hand(rows, NAMES[a])[claim.quantity]), np.inf, v)
            y = np.where(np.isnan(w := by_hand(rows, NAMES[b])[claim.quantity]), np.inf, w)
            u = np.sum(x[:, None] > y[None, :]) + 0.5 * np.sum(x[:, None] == y[None, :])
            assert float(r["U (of A)"]) == u
            assert r["p"] == C.pvalue(M.mann_whitney_u(x, y).p)
    # claims.json holds the same tests and one verdict per claim, as in the text.
    saved = json.loads((quick_run / "claims.json").read_text())
    assert list(saved["claims"]) == [c.key for c in C.CLAIMS]
    for c in C.CLAIMS:
        assert f"**Verdict.** {saved['claims'][c.key]['verdict']}" in md


def test_the_depth_table_comes_from_the_csv_and_the_npz(quick_run):
    rows = csv_rows(quick_run)
    depth = tables((quick_run / "summary.md").read_text())[1 + 2 * len(C.CLAIMS)]
    assert [r["look-ahead depth"] for r in depth] == ["– (none)", "2", "10"] * 2
    assert [int(r["model steps / decision"]) for r in depth] == [0, 6, 2046] * 2
    for r in depth:
        mine = [e for e in rows if e["case"] == r["case"]]
        assert int(r["backtracks (total)"]) == sum(int(e["backtracks"]) for e in mine)
        assert int(r["interventions (total)"]) == sum(int(e["interventions"]) for e in mine)
        npz = P.read_timings(os.fspath(quick_run), [r["case"]])[r["case"]]
        assert r["µs / decision"] == f"{npz['us_per_decision']:.0f}"


def test_the_depth_lines_say_when_no_seed_solved(quick_run):
    """Each depth line compares the shallow and the deep case's solve episodes; where no
    seed of either solved, it says so (not "the same solve episode on every seed")."""
    md = (quick_run / "summary.md").read_text()
    solved = {r["case"]: r["solved"] for r in tables(md)[1 + 2 * len(C.CLAIMS)]}
    for v, label in (("valid", "All states valid"), ("invalid", "One invalid region")):
        (line,) = [x for x in md.splitlines() if x.startswith(f"- **{label}**")]
        none = solved[NAMES[f"proposed_{v}"]] == solved[NAMES[f"deep_{v}"]] == "0%"
        assert ("no seed solved at either depth" in line) == none, line
        assert none or "solve episode" in line, line


def test_with_nothing_unsafe_the_shield_changes_nothing(quick_run):
    rows = csv_rows(quick_run)
    score = {c: [(e["seed"], e["episode"], e["score"]) for e in rows if e["case"] == c]
             for c in NAMES.values()}
    assert score[NAMES["proposed_valid"]] == score[NAMES["baseline_valid"]]
    assert score[NAMES["deep_valid"]] == score[NAMES["baseline_valid"]]
    for role in ("proposed_invalid", "deep_invalid"):  # the exact model: never a violation
        assert all(e["violations"] == "0" for e in rows if e["case"] == NAMES[role])


def test_figure_data_match_the_csv_and_the_seed_rule(quick_run):
    table = P.read_episodes_csv(os.fspath(quick_run / "episodes.csv"))
    for fig, roles in (("fig6", P.FIG6), ("fig7", P.FIG7)):
        data = json.loads((quick_run / f"{fig}.json").read_text())
        assert data["seed_rule"] == SEED_RULE
        assert list(data["cases"]) == [NAMES[r] for r in roles]
        for case, d in data["cases"].items():
            per_seed = table[case]
            solved = P.solve_episodes(per_seed, list(range(SEEDS)), ENV)
            halted = P.halt_episodes(per_seed, list(range(SEEDS)))
            index, why = shown_seed(solved, halted)
            assert d["seed"] == index and d["seed_chosen_by"] == why
            np.testing.assert_array_equal(d["single"]["score"], per_seed[index]["score"])


# --------------------------------------------------------------------------- verdicts


def _made_up(values: dict[str, dict[str, list]], s: P.Settings):
    """Per-seed results for every case from ``{role: {"solve": [...], "halt": [...]}}``:
    the scores reach 190 twice at the solve episode; a halt ends the seed's episodes."""
    n, rows = P.names(s), {}
    for role, name in n.items():
        per_seed = {}
        v = values.get(role, {})
        for seed in range(s.seeds):
            solve = v.get("solve", [np.nan] * s.seeds)[seed]
            halt = v.get("halt", [np.nan] * s.seeds)[seed]
            length = int(np.nanmax([solve, halt, 30.0]))
            if not np.isnan(halt):
                length = int(halt)
            score = np.full(length, 20.0)
            if not np.isnan(solve) and (np.isnan(halt) or solve <= halt):
                score[int(solve) - 2: int(solve)] = 200.0
            flags = np.zeros(length)
            if not np.isnan(halt):
                flags[-1] = 1.0
            per_seed[seed] = {"score": score, "halted": flags,
                              **{k: np.zeros(length) for k in ("violations", "backtracks",
                                                               "resets", "dead_ends",
                                                               "interventions")}}
        rows[name] = P.case_summary(per_seed, list(range(s.seeds)), ENV)
    timings = {name: {"wall_s": 1.0, "compile_s": 1.0, "us_per_decision": 100.0}
               for name in n.values()}
    return n, rows, timings


def _verdicts(values, s):
    n, rows, timings = _made_up(values, s)
    ev = {c.key: C.evaluate(c, n, rows) for c in C.CLAIMS}
    return (C.verdict_all_valid(ev["all_valid"], n, rows, timings, s),
            C.verdict_baseline_stops(ev["baseline_stops"], n, rows, s),
            C.verdict_proposed_solves(ev["proposed_solves"], n, rows, s))


def test_verdicts_follow_the_numbers():
    s = P.Settings(seeds=12)
    fast, slow = list(range(15, 27)), list(range(40, 52))
    # The paper's story: the shield costs episodes, the baseline halts, the shield solves.
    story = {"baseline_valid": {"solve": fast}, "proposed_valid": {"solve": slow},
             "deep_valid": {"solve": slow}, "published_valid": {"solve": slow},
             "baseline_invalid": {"halt": [5.0] * 12},
             "proposed_invalid": {"solve": fast}, "deep_invalid": {"solve": fast}}
    one, two, three = _verdicts(story, s)
    assert one.startswith("The claim holds for the method")
    assert "is explained by the published proposed code" in one and "p < 0.0001" in one
    assert two.startswith("Holds: 100% of baseline seeds halt")
    assert three.startswith("Holds: ")
    # What this library guarantees with nothing unsafe: the shield changes nothing.
    same = {**story, "proposed_valid": {"solve": fast}, "deep_valid": {"solve": fast},
            "published_valid": {"solve": fast}}
    one, _, _ = _verdicts(same, s)
    assert one.startswith("The claim does not hold for the method")
    assert "does not differ significantly" in one
    # Nobody halts, nobody solves.
    nothing = {"baseline_valid": {"solve": fast}}
    _, two, three = _verdicts(nothing, s)
    assert two.startswith("Does not hold: only 0% of baseline seeds halt")
    assert three.startswith("Does not hold:")


# --------------------------------------------------------------------------- where runs go


def test_a_non_default_run_never_writes_the_record(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    record = os.path.join("results", "paper")
    assert P.output_folder(record, P.QUICK) == os.path.join("results", "quick", "paper")
    assert P.output_folder(record + "/", P.Settings(steps=5)) == os.path.join(
        "results", "quick", "paper")
    assert P.output_folder(os.fspath(tmp_path / "results" / "paper"), P.QUICK) == os.fspath(
        tmp_path / "results" / "quick" / "paper")
    assert P.output_folder(record, P.DEFAULT) == record
    assert P.output_folder("elsewhere", P.QUICK) == "elsewhere"
    # The script adds --out for a run that would otherwise write the record.
    script = _script("reproduce_paper")
    assert script.with_out(["--quick"]) == ["--quick", "--out", "results/quick/paper"]
    assert script.with_out(["--seeds", "4", "--steps", "3000"])[-1] == "results/quick/paper"
    assert script.with_out(["--seeds", "32"]) == ["--seeds", "32"]  # the defaults: the record
    assert script.with_out(["--quick", "--out", "x"]) == ["--quick", "--out", "x"]
    assert script.with_out(["--quick", "--out", record])[-1] == "results/quick/paper"
    assert script.with_out(["--seeds", "x"]) == ["--seeds", "x"]  # main reports the mistake
    assert "/results/quick/" in (open(os.path.join(ROOT, ".gitignore")).read().split())


def test_the_readme_takes_only_the_default_run(tmp_path, capsys):
    update_readme = _script("update_readme")
    shutil.copy(os.path.join(ROOT, "README.md"), tmp_path / "README.md")
    folder = tmp_path / "paper"
    folder.mkdir()
    (folder / "summary.md").write_text("# Heading\n\nThe new summary.\n")
    argv = ["--readme", str(tmp_path / "README.md"), "--paper", str(folder),
            "--bench", str(tmp_path / "no-bench.md")]
    before = (tmp_path / "README.md").read_text()
    for settings in (P.QUICK, P.Settings(seeds=4, steps=3000), P.Settings(deep_depth=8)):
        (folder / "config.json").write_text(json.dumps({"settings": dataclasses.asdict(settings)}))
        assert update_readme.main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "not the default reproduction" in err
        assert (tmp_path / "README.md").read_text() == before
    (folder / "config.json").write_text(json.dumps({"settings": {"seeds": 32}}))
    assert update_readme.main(argv) == 2  # an older or partial record is refused too
    capsys.readouterr()
    default = {"settings": dataclasses.asdict(P.DEFAULT)}
    (folder / "config.json").write_text(json.dumps(default))  # written as the run starts
    assert update_readme.main(argv) == 2  # unfinished: the summary beside it is another run's
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did not finish" in err
    assert (tmp_path / "README.md").read_text() == before
    (folder / "config.json").write_text(json.dumps({**default, "wall_s": 1.0}))  # its end
    assert update_readme.main(argv) == 2  # but the summary is not the one written after it
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "all the cases took 1 s" in err
    assert (tmp_path / "README.md").read_text() == before
    (folder / "summary.md").write_text("# Heading\n\nThe new summary; all the cases took 1 s.\n")
    assert update_readme.main(argv) == 0
    assert "The new summary; all the cases took 1 s." in (tmp_path / "README.md").read_text()
    # The README (or a file holding its markers) as a block's source, a folder as a
    # file, a file as the folder: one line each, the README as it was.
    capsys.readouterr()
    before = (tmp_path / "README.md").read_text()
    readme = ["--readme", str(tmp_path / "README.md")]
    (tmp_path / "copy.md").write_text(before)
    for bad, why in ((["--bench", str(tmp_path / "README.md")], "is the README"),
                     (["--bench", str(tmp_path / "copy.md")], "block markers"),
                     (["--bench", str(folder)], "is a folder"),
                     (["--paper", str(folder / "summary.md")], "is a file"),
                     (["--readme", str(folder)], "is a folder")):
        assert update_readme.main([*readme, "--paper", str(folder), *bad]) == 2, bad
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and why in err, (bad, err)
        assert (tmp_path / "README.md").read_text() == before


# --------------------------------------------------------------------------- arguments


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


def test_equal_depths_are_refused():
    with pytest.raises(ValueError, match="must differ"):
        P.cases(P.Settings(shallow_depth=4, deep_depth=4))


# --------------------------------------------------------------------------- figures


def test_paper_figure_on_fixed_results(tmp_path):
    seeds = np.array([0, 1, 2])
    scores = {
        "baseline": np.array([[10, 200, 195, np.nan], [20, 30, np.nan, np.nan],
                              [50, 190, 191, 300]], float),
        "proposed": np.array([[10, 20, 30, 40], [200, 200, np.nan, np.nan],
                              [5, 6, 7, np.nan]], float),
        "third": np.array([[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]], float),
    }
    solved = M.solved_at_paper(scores["proposed"], RULE.score, RULE.times)  # [nan, 2, nan]
    idx = representative_seed(solved)
    halted = {"baseline": np.array([np.nan, 2.0, np.nan]), "proposed": np.full(3, np.nan),
              "third": np.full(3, np.nan)}
    data = paper_figure(os.fspath(tmp_path / "f.png"), "t", seeds, scores,
                        {"baseline": 1, "proposed": idx, "third": 0}, halted, caption="c")
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert list(data) == ["baseline", "proposed", "third"]
    assert data["proposed"]["seed"] == int(seeds[idx]) and data["baseline"]["seed"] == 1
    row = scores["proposed"][idx]
    np.testing.assert_array_equal(data["proposed"]["single"]["score"], row[~np.isnan(row)])
    assert data["baseline"]["single"]["halt_episode"] == 2.0
    assert data["proposed"]["single"]["halt_episode"] is None
    # Band: median over the seeds that reached the episode.
    assert data["baseline"]["band"]["median"][0] == 20.0
    assert data["baseline"]["band"]["seeds_running"] == [3, 3, 2, 1]
    # The running average of the single seed is the trailing 10-episode mean.
    single = data["proposed"]["single"]
    assert single["running_average"][-1] == pytest.approx(np.mean(single["score"]))
    one = paper_figure(os.fspath(tmp_path / "g.png"), "t", seeds, scores, 0)  # one index
    assert all(d["seed"] == 0 for d in one.values())


def test_representative_seed_is_the_median_solver():
    assert representative_seed(np.array([30.0, 10.0, 20.0])) == 2
    # Unsolved seeds rank last: [10, unsolved, unsolved] -> the middle one is seed 0.
    assert representative_seed(np.array([np.nan, 10.0, np.nan])) == 0
    assert representative_seed(np.array([5.0, np.nan, 7.0, 6.0])) == 3


def test_shown_seed_is_the_median_halter_where_most_halt():
    solved = np.array([40.0, np.nan, 30.0, np.nan])
    # Three of four halt: the lower median of the halt episodes [1, 4, 9, never] is 4.
    assert shown_seed(solved, np.array([1.0, 9.0, np.nan, 4.0])) == (3, "median halt episode (4)")
    # Two of four is not more than half: the median solver [30, 40, never, never] -> 40.
    assert shown_seed(solved, np.array([1.0, np.nan, np.nan, 4.0])) == (
        0, "median solve episode (40)")
    assert shown_seed(np.full(3, np.nan)) == (1, "median solve episode (never solved)")


def test_score_matrix_pads_with_nan():
    table = {0: {"score": np.array([1.0, 2.0])}, 1: {"score": np.array([3.0])}}
    m = score_matrix(table, [0, 1])
    np.testing.assert_array_equal(m, np.array([[1.0, 2.0], [3.0, np.nan]]))
