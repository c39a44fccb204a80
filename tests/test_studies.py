"""The studies beyond the paper, end to end: each ``--quick`` run through its ``main()``.

Each test checks that the files appear, that the summary's table has the expected rows
and columns, and recomputes a number of the table from the CSV the table was drawn
from. One run per study (module-scoped), since compiling dominates a quick run.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np
import pytest

from jaxshield import Config, run
from jaxshield.bench import processor_name
from jaxshield.studies import STUDIES, backtrack_timeline, cases, compare_modes, main
from jaxshield.studies.backtrack_timeline import backtrack_events, pick_episode, timeline_case
from jaxshield.studies.tables import column, read_csv, select


def tables(md: str) -> list[list[dict]]:
    """Every Markdown table of ``md`` as a list of ``{header: cell}`` rows."""
    out, lines = [], md.splitlines()
    i = 0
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


def number(cell: str) -> float:
    """The leading number of a table cell: ``'1,234 (0.5%)' -> 1234.0``."""
    return float(cell.split(" ")[0].replace(",", ""))


def quick(name: str, tmp_path_factory) -> tuple[str, str]:
    out = str(tmp_path_factory.mktemp(name))
    assert main(name, ["--quick", "--out", out]) == 0
    with open(os.path.join(out, "summary.md")) as f:
        return out, f.read()


def names_machine(md: str) -> bool:
    """The summary says which CPU its µs / decision were measured on."""
    return f"on a {os.cpu_count()}-core {processor_name()}" in md


def has(out: str, *names: str) -> None:
    for n in names:
        path = os.path.join(out, n)
        assert os.path.exists(path) and os.path.getsize(path) > 0, n


@pytest.fixture(scope="module")
def modes(tmp_path_factory):
    return quick("compare_modes", tmp_path_factory)


def test_compare_modes(modes):
    out, md = modes
    has(out, "compare_modes.png", "summary.md", "seeds.csv", "episodes.csv", "config.json")
    assert names_machine(md)
    (table,) = tables(md)
    q = STUDIES["compare_modes"].quick
    assert [r["shield"] for r in table] == list(q.modes)
    assert {"violations (total)", "backtracks", "resets", "steps undone by backtracks "
            "(total, share)", "steps lost to resets (total, share)",
            "solved at: median (IQR)", "µs / decision"} <= set(table[0])
    rows = read_csv(os.path.join(out, "seeds.csv"))
    episodes = read_csv(os.path.join(out, "episodes.csv"))
    for r in table:
        mine = select(rows, mode=r["shield"])
        assert len(mine) == q.seeds
        assert number(r["violations (total)"]) == column(mine, "violations").sum()
        # Steps undone, recomputed from the per-episode CSV: Σ (length − score).
        eps = select(episodes, mode=r["shield"])
        undone = sum(e["length"] - e["score"] for e in eps)
        assert number(r["steps undone by backtracks (total, share)"]) == undone
    # The guarantee with an exact model: the fallback modes never violate.
    for r in table:
        if r["shield"] in ("reset", "backtrack"):
            assert number(r["violations (total)"]) == 0


def test_bad_arguments_exit_2(capsys, tmp_path, monkeypatch):
    assert main("compare_modes", ["--seeds", "0"]) == 2
    assert main("compare_modes", ["--steps", "many"]) == 2
    assert main("compare_modes", ["--steps", str(2 * 10**9)]) == 2  # Config says no
    blocked = tmp_path / "file"
    blocked.write_text("")
    assert main("compare_modes", ["--out", str(blocked / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("compare_modes: error:") for line in err)
    monkeypatch.chdir(tmp_path)
    for empty in ("", " "):  # said as train says it (was: "No such file or directory")
        assert main("compare_modes", ["--quick", "--out", empty]) == 2
        assert capsys.readouterr().err == (f"compare_modes: error: --out {empty!r} is "
                                           "invalid: it names no folder; give a folder path "
                                           "such as results/compare_modes\n")
    assert sorted(os.listdir(tmp_path)) == ["file"]  # (no folder named " ")


@pytest.mark.parametrize("name", sorted(STUDIES))
def test_a_run_other_than_the_default_never_writes_the_record(name, tmp_path, monkeypatch):
    """Asked to write ``results/<study>`` (the default ``--out``) with other settings, a
    study writes ``results/quick/<study>``; its default run, and any other folder, are
    written as asked. Decided before the study runs (its ``run`` is a stand-in here)."""
    monkeypatch.chdir(tmp_path)
    written = []
    study = STUDIES[name]
    monkeypatch.setitem(STUDIES, name, dataclasses.replace(
        study, run=lambda out, s, force: written.append(out) or {"text": ""}))
    record = os.path.join("results", name)
    assert main(name, ["--quick"]) == 0
    assert main(name, ["--steps", "7"]) == 0
    assert main(name, []) == 0
    assert main(name, ["--quick", "--out", "mine"]) == 0
    assert written == [os.path.join("results", "quick", name)] * 2 + [record, "mine"]
    assert os.path.realpath(cases.output_folder(name, os.path.join(os.getcwd(), record),
                                                study.quick, study.default, False)) == \
        os.path.realpath(os.path.join("results", "quick", name))


def test_a_folder_of_a_users_files_is_refused_and_a_studys_own_is_not(tmp_path):
    """``config.json`` a study did not write, or files without one: refused before
    anything runs (the files untouched); missing, empty, or a study's own folder: used."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text("my notes\n")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "summary.md").write_text("my summary\n")
    for folder in (mine, notes, notes / "summary.md"):
        with pytest.raises(ValueError, match="is invalid: it is a"):
            cases.check_output_folder(os.fspath(folder))
    assert main("compare_modes", ["--quick", "--out", os.fspath(mine)]) == 2
    assert (mine / "config.json").read_text() == "my notes\n"
    ours = tmp_path / "ours"
    cases.write_config(os.fspath(ours), STUDIES["compare_modes"].quick,
                       compare_modes.cases(STUDIES["compare_modes"].quick))
    (tmp_path / "empty").mkdir()
    for folder in (ours, tmp_path / "empty", tmp_path / "missing"):
        cases.check_output_folder(os.fspath(folder))


def test_a_failure_or_an_interrupt_during_a_study_ends_in_one_line(capsys, monkeypatch,
                                                                   tmp_path):
    for error, status in ((OSError(28, "No space left on device"), 1),
                          (KeyboardInterrupt(), 130)):
        def failing(out, s, force, error=error):
            raise error
        monkeypatch.setitem(STUDIES, "compare_modes", dataclasses.replace(
            STUDIES["compare_modes"], run=failing))
        out = tmp_path / f"there{status}"
        out.mkdir()
        assert main("compare_modes", ["--quick", "--out", os.fspath(out)]) == status
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{out}/ is as it was" in err, err
        assert "what was done" not in err, err  # nothing was: not said (it was)
        assert status == 130 or "No space left" in err
        work = cases.unfinished_folder(os.fspath(out))
        os.makedirs(work)
        for name in (cases.UNFINISHED_MARK, "config.json", "seeds.csv"):
            open(os.path.join(work, name), "w").close()
        assert main("compare_modes", ["--quick", "--out", os.fspath(out)]) == status
        assert f"what was done is in {work}/, {out}/ is as it was" in capsys.readouterr().err
        os.remove(os.path.join(work, "seeds.csv"))  # the settings alone: no case done
        assert main("compare_modes", ["--quick", "--out", os.fspath(out)]) == status
        assert "what was done" not in capsys.readouterr().err
        new = tmp_path / f"new{status}" / "modes"  # as it was: not there (it was made)
        assert main("compare_modes", ["--quick", "--out", os.fspath(new)]) == status
        assert f"{new}/ is as it was" in capsys.readouterr().err
        assert os.listdir(new.parent) == []


def test_a_fault_after_the_cases_ran_says_where_they_are(capsys, monkeypatch, tmp_path):
    """A bug in a study (an exception neither a usage error nor the machine's) after its
    cases were written: its traceback, then the one line that says where they are."""
    def faulty(out, s, force):
        work = cases.unfinished_folder(out)
        os.makedirs(work)
        for name in (cases.UNFINISHED_MARK, "config.json", "seeds.csv"):
            open(os.path.join(work, name), "w").close()
        raise RuntimeError("the figure failed")

    monkeypatch.setitem(STUDIES, "compare_modes", dataclasses.replace(
        STUDIES["compare_modes"], run=faulty))
    out = tmp_path / "modes"
    assert main("compare_modes", ["--quick", "--out", os.fspath(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" in err[0], err
    work = cases.unfinished_folder(os.fspath(out))
    assert err[-1] == (f"compare_modes: error: RuntimeError: the figure failed; what was "
                       f"done is in {work}/, {out}/ is as it was"), err


TWO_MODES = compare_modes.Settings(seeds=1, steps=200, modes=("none", "mask"))


def _interrupted_at_the_second_case(monkeypatch, out: str) -> list[str]:
    """Run ``TWO_MODES`` into ``out``, interrupted as its second case starts; then
    ``cases.run`` goes on running every case, and the list returned names the shield of
    each case it runs from then on."""
    real, calls = cases.run, []

    def interrupted_second(*args, **kw):
        calls.append(args[0].shield)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(cases, "run", interrupted_second)
    with pytest.raises(KeyboardInterrupt):
        compare_modes.run(out, TWO_MODES, progress=False)
    calls.clear()
    monkeypatch.setattr(cases, "run", lambda *a, **k: calls.append(a[0].shield) or real(*a, **k))
    return calls


def test_an_interrupted_study_leaves_the_results_before_it_whole(monkeypatch, tmp_path):
    """A study writes into a folder beside ``--out`` and moves its files in only when all
    are written: interrupted after its first case, ``--out`` keeps the earlier run's
    files byte for byte, and the first case's rows wait beside it; the next run goes on
    from that case (it runs only the second) and, once it finishes, replaces both, with
    the rows of a run never interrupted."""
    out = os.fspath(tmp_path / "modes")
    compare_modes.run(out, TWO_MODES, progress=False)
    before = {n: (tmp_path / "modes" / n).read_bytes() for n in os.listdir(out)}
    assert sorted(before) == ["compare_modes.png", "config.json", "episodes.csv",
                              "seeds.csv", "summary.md"]
    assert not os.path.exists(cases.unfinished_folder(out))
    (tmp_path / "first.csv").write_bytes(before["seeds.csv"])
    calls = _interrupted_at_the_second_case(monkeypatch, out)
    assert {n: (tmp_path / "modes" / n).read_bytes() for n in os.listdir(out)} == before
    waiting = cases.unfinished_folder(out)
    kept = read_csv(os.path.join(waiting, "seeds.csv"))
    assert [r["mode"] for r in kept] == ["none"]
    again = compare_modes.run(out, TWO_MODES, progress=False)
    assert again["out"] == out and not os.path.exists(waiting)
    assert calls == ["mask"]  # the first case: kept, not run
    assert read_csv(os.path.join(out, "seeds.csv"))[0] == kept[0]  # its own times too
    assert not os.path.exists(os.path.join(out, cases.FINISHED))
    timings = ("us_per_decision", "wall_time_s", "compile_time_s")
    untimed = lambda rows: [{k: v for k, v in r.items() if k not in timings}  # noqa: E731
                            for r in rows]
    assert untimed(read_csv(os.path.join(out, "seeds.csv"))) == untimed(
        read_csv(os.fspath(tmp_path / "first.csv")))


def test_a_stored_case_is_kept_only_for_its_own_configuration_and_seeds(tmp_path):
    """What :func:`cases.keep_each` stored of a finished case goes on only into the same
    case: another configuration or other seeds at that place, or an unreadable file,
    is run again."""
    cfg = cases.base_config(40, shield="none", invalid_regions=0)
    res = run(cfg, [0], progress=False)
    cases._store_finished(os.fspath(tmp_path), 0, res)
    cases._store_finished(os.fspath(tmp_path), 1, res)
    (tmp_path / cases.FINISHED / "2.npz").write_bytes(b"not results")
    named = [("a", cfg), ("b", cfg.replace(total_steps=60)), ("c", cfg)]
    assert list(cases.finished_cases(os.fspath(tmp_path), named, [0])) == [0]
    assert cases.finished_cases(os.fspath(tmp_path), named, [1]) == {}
    kept = cases.finished_cases(os.fspath(tmp_path), named, [0])[0]
    np.testing.assert_array_equal(kept.episode_returns, res.episode_returns)


def test_the_stored_cases_are_the_studys_own_and_said(monkeypatch, tmp_path, capsys):
    """What a run stores of its finished cases: a user's file put among them is refused
    (not deleted with them); a rerun says how many it goes on from and which stored
    files it could not use; a case whose file cannot be stored (a folder in its place)
    is kept in the study's files all the same, and the run finishes."""
    out = os.fspath(tmp_path / "modes")
    work = cases.unfinished_folder(out)
    finished = os.path.join(work, cases.FINISHED)
    calls = _interrupted_at_the_second_case(monkeypatch, out)
    assert os.listdir(finished) == ["0.npz"]
    with open(os.path.join(finished, "notes.txt"), "w") as f:
        f.write("mine")
    with pytest.raises(ValueError, match=r"holds files no study wrote in "
                                         r"\.finished-cases/"):
        compare_modes.run(out, TWO_MODES, progress=False)
    assert open(os.path.join(finished, "notes.txt")).read() == "mine"
    os.remove(os.path.join(finished, "notes.txt"))

    with open(os.path.join(finished, "1.npz"), "wb") as f:  # cut short: not used
        f.write(b"PK")
    monkeypatch.setattr(cases, "_store_finished", _storing_into_a_folder(cases._store_finished))
    capsys.readouterr()
    compare_modes.run(out, TWO_MODES, progress=False)
    assert calls == ["mask"]
    assert capsys.readouterr().err == (
        f"going on from the 1 case of 2 that the run before finished (stored in "
        f"{work}/{cases.FINISHED}/); not used: 1.npz\n")
    assert [r["mode"] for r in read_csv(os.path.join(out, "seeds.csv"))] == ["none", "mask"]


def _storing_into_a_folder(store):
    """``cases._store_finished`` with a folder where case 1's file goes (its save then
    raises ``ValueError``)."""
    def stored(folder, i, res):
        if i == 1:
            path = os.path.join(folder, cases.FINISHED, "1.npz")
            os.remove(path)
            os.mkdir(path)
        return store(folder, i, res)
    return stored


def _full_where_it_works(monkeypatch, tmp_path, module, name: str) -> tuple[str, str]:
    """``module.write_csv`` fails (a full disk) in the folder a study of ``--out``
    ``tmp_path/name`` works in, and the temporary folder is ``tmp_path/tmp``: ``(out,
    the temporary folder)``."""
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    os.mkdir(tmp_path / "tmp")
    out = os.fspath(tmp_path / name)
    work = cases.unfinished_folder(out)
    real = module.write_csv

    def full_where_it_works(path, rows, fields):
        if path.startswith(work):
            raise OSError(28, "No space left on device")
        return real(path, rows, fields)

    monkeypatch.setattr(module, "write_csv", full_where_it_works)
    return out, os.fspath(tmp_path / "tmp")


def test_a_full_disk_keeps_every_case_in_a_temporary_folder(monkeypatch, tmp_path, capsys):
    """A case whose rows cannot be written where the study works (a full disk) was lost,
    and so were the cases running then, while the error said the work was kept there.
    Its rows, and every later case's, go to a temporary folder, said at once; the study
    then stops (before its tables) naming that folder, ``--out`` as it was."""
    out, tmp = _full_where_it_works(monkeypatch, tmp_path, cases, "modes")
    with pytest.raises(OSError, match="the cases done are saved in") as stop:
        compare_modes.run(out, TWO_MODES, progress=False)
    (rescue,) = os.listdir(tmp)
    rescue = os.path.join(tmp, rescue)
    assert f"{rescue}/" in str(stop.value)
    assert [r["mode"] for r in read_csv(os.path.join(rescue, "seeds.csv"))] == ["none", "mask"]
    assert sorted(os.listdir(rescue)) == ["episodes.csv", "seeds.csv"]
    err = capsys.readouterr().err
    assert err.count(f"the cases' files go to {rescue}/ instead") == 1, err
    assert not os.path.exists(out)


def test_a_full_disk_keeps_the_backtrack_timeline_in_a_temporary_folder(monkeypatch, tmp_path,
                                                                          capsys):
    """The trace, once made, is kept: its CSV, figure and summary go to a temporary
    folder when the study's cannot take them, and the study stops naming it."""
    out, tmp = _full_where_it_works(monkeypatch, tmp_path, backtrack_timeline, "timeline")
    timeline = STUDIES["backtrack_timeline"]
    with pytest.raises(OSError, match="the cases done are saved in") as stop:
        timeline.run(out, timeline.quick, progress=False)
    (rescue,) = os.listdir(tmp)
    rescue = os.path.join(tmp, rescue)
    assert f"{rescue}/" in str(stop.value)
    assert sorted(os.listdir(rescue)) == ["backtrack_timeline.png", "summary.md",
                                          "timeline.csv"]
    rows = read_csv(os.path.join(rescue, "timeline.csv"))
    assert any(r["backtrack"] for r in rows)
    assert "No space left" in capsys.readouterr().err
    assert not os.path.exists(out)


def test_a_folder_of_another_study_or_other_settings_is_refused(capsys, tmp_path):
    """A study's folder is replaced only by the same study with the same settings (or
    ``--force``): another study's results, or this one's with other seeds, are refused
    before anything runs, in one line naming what differs."""
    timeline = STUDIES["backtrack_timeline"]
    theirs, ours = os.fspath(tmp_path / "theirs"), os.fspath(tmp_path / "ours")
    cases.write_config(theirs, timeline.quick, timeline.cases(timeline.quick))
    q = STUDIES["compare_modes"].quick
    cases.write_config(ours, q, compare_modes.cases(q))
    with pytest.raises(ValueError, match="results of the backtrack_timeline study"):
        compare_modes.run(theirs, q)
    with pytest.raises(ValueError, match="seeds 3 there, 2 asked"):
        compare_modes.run(ours, dataclasses.replace(q, seeds=2))
    capsys.readouterr()
    for out, why in ((theirs, "backtrack_timeline study"), (ours, "seeds 3 there, 2 asked")):
        assert main("compare_modes", ["--quick", "--seeds", "2", "--out", out]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and why in err, err
        assert out != ours or err.rstrip().endswith("or --force to replace it"), err
    assert sorted(os.listdir(ours)) == ["config.json"]  # nothing ran
    cases.check_output_folder(ours, "compare_modes", q)  # the same settings: replaced
    cases.check_output_folder(ours, "compare_modes", dataclasses.replace(q, seeds=2),
                              force=True)


def test_a_case_that_cannot_fit_its_seeds_is_refused_before_anything_runs(capsys):
    """Each case runs on one device with all its seeds: the deepest case of the depth
    sweep cannot hold a million trees, which ends the command before any case runs."""
    assert main("sweep_depth", ["--seeds", "1000000", "--out", "/nonexistent/x"]) == 2
    assert "GiB" in capsys.readouterr().err


def test_sweep_depth(tmp_path_factory):
    out, md = quick("sweep_depth", tmp_path_factory)
    has(out, "sweep_depth.png", "sweep_memory.png", "summary.md", "seeds.csv", "episodes.csv")
    assert names_machine(md)
    depth, grid = tables(md)
    q = STUDIES["sweep_depth"].quick
    assert [int(r["depth n"]) for r in depth] == list(q.depths)
    assert [int(r["model steps / decision"]) for r in depth] == [
        2 ** (n + 1) - 2 for n in q.depths]
    assert [(int(r["memory m"]), int(r["thresh"])) for r in grid] == list(q.grid)
    rows = read_csv(os.path.join(out, "seeds.csv"))
    for r in depth:
        mine = select(rows, part="depth", depth=int(r["depth n"]))
        assert number(r["violations (total)"]) == column(mine, "violations").sum()
        us = column(mine, "us_per_decision")[0]
        # Printed to one decimal: within half a unit of it (and the float error of that
        # difference: 194.75 prints as 194.8, 0.05000000000001 away).
        assert float(r["µs / decision"]) == pytest.approx(us, abs=0.05 + 1e-9)
    for r in grid:
        mine = select(rows, part="memory", memory=int(r["memory m"]),
                              thresh=int(r["thresh"]))
        assert number(r["backtracks"]) == column(mine, "backtracks").sum()
    # Depth 0 looks nowhere, so it never meets a dead end.
    assert number(depth[0]["dead ends"]) == 0


def test_many_regions(tmp_path_factory):
    out, md = quick("many_regions", tmp_path_factory)
    has(out, "many_regions.png", "summary.md", "seeds.csv", "episodes.csv")
    (table,) = tables(md)
    q = STUDIES["many_regions"].quick
    assert [(int(r["regions k"]), r["shield"]) for r in table] == [
        (k, sh) for k in q.regions for sh in q.shields]
    rows = read_csv(os.path.join(out, "seeds.csv"))
    for r in table:
        mine = select(rows, regions=int(r["regions k"]), shield=r["shield"])
        assert number(r["dead ends"]) == column(mine, "dead_ends").sum()
        if r["shield"] == "backtrack":
            assert number(r["violations (total)"]) == 0


def test_other_envs(tmp_path_factory):
    out, md = quick("other_envs", tmp_path_factory)
    has(out, "other_envs.png", "summary.md", "seeds.csv", "episodes.csv")
    assert names_machine(md)
    (table,) = tables(md)
    q = STUDIES["other_envs"].quick
    assert [(r["environment"], r["shield"]) for r in table] == [
        (e, sh) for e in q.envs for sh in q.shields]
    rows = read_csv(os.path.join(out, "seeds.csv"))
    for r in table:
        mine = select(rows, env=r["environment"], shield=r["shield"])
        assert number(r["violations (total)"]) == column(mine, "violations").sum()
        if r["shield"] != "none":
            assert number(r["violations (total)"]) == 0  # the exact model's guarantee
            base = select(rows, env=r["environment"], shield="none")
            ratio = (column(mine, "us_per_decision")[0]
                     / column(base, "us_per_decision")[0])
            assert float(r["× unshielded"]) == pytest.approx(ratio, abs=0.006)


def test_backtrack_timeline(tmp_path_factory):
    out, md = quick("backtrack_timeline", tmp_path_factory)
    has(out, "backtrack_timeline.png", "summary.md", "timeline.csv", "config.json")
    rows = read_csv(os.path.join(out, "timeline.csv"))
    (events,) = tables(md)
    backs = [r for r in rows if r["backtrack"]]
    assert len(events) == len(backs) >= 1
    by_decision = {int(r["decision"]): r for r in rows}
    for e, r in zip(events, backs, strict=True):
        assert int(e["decision"]) == int(r["decision"])
        j = int(e["to the state of decision"])
        assert int(r["back_to"]) == j < int(r["decision"])
        # The banned action is the one taken at the restored state when first visited,
        # and the state after the backtrack is that state.
        assert int(r["banned_action"]) == int(by_decision[j]["action"])
        after = by_decision[int(r["decision"]) + 1]
        for k in ("x", "x_dot", "theta", "theta_dot"):
            assert after[k] == pytest.approx(by_decision[j][k], rel=1e-5, abs=1e-7)
    assert sum(r["violation"] for r in rows) == 0

    # The traced decisions are exactly those of jaxshield.run for the same seeds.
    q = STUDIES["backtrack_timeline"].quick
    _, steps = run(timeline_case(q), list(range(q.seeds)), progress=False,
                   keep_steps=True)
    seed, t = int(rows[0]["seed"]), column(rows, "t").astype(int)
    np.testing.assert_array_equal(steps["action"][seed, t], column(rows, "action"))
    np.testing.assert_array_equal(steps["backtrack"][seed, t],
                                  column(rows, "backtrack").astype(bool))


def test_pick_episode_and_events_hand_made():
    # Seed 0: an episode of 6 decisions; a backtrack of age 2 at decision 3.
    rec = {
        "done": np.array([[0, 0, 0, 0, 0, 1]], bool),
        "backtrack": np.array([[0, 0, 0, 1, 0, 0]], bool),
        "action": np.array([[1, 0, 1, -1, 1, 0]]),
        "history_before": np.array([[0, 1, 2, 3, 1, 2]]),
        "history_after": np.array([[1, 2, 3, 1, 2, 0]]),
        "obs": np.arange(6 * 4, dtype=float).reshape(1, 6, 4),
    }
    rec["obs_after"] = np.concatenate([rec["obs"][:, 1:], rec["obs"][:, :1]], axis=1)
    rec["obs_after"][0, 3] = rec["obs"][0, 1]  # restored to the state of decision 1
    rec["obs"][0, 4] = rec["obs"][0, 1]
    rec["banned_after"] = np.zeros((1, 6, 2), bool)
    rec["banned_after"][0, 3, 0] = True  # the action taken at decision 1
    assert pick_episode(rec, max_decisions=10, target=4) == (0, 0, 5)
    assert pick_episode(rec, max_decisions=5, target=4) is None
    (event,) = backtrack_events(rec, 0, 0, 5, memory=8)
    assert (event["decision"], event["age"], event["back_to"], event["banned_action"]) == (
        3, 2, 1, 0)
    # A seed that finished no episode (a few --steps) has none to pick, not an error.
    two = {k: np.concatenate([v, np.zeros_like(v)]) for k, v in rec.items()}
    assert pick_episode(two, max_decisions=10, target=4) == (0, 0, 5)
    assert pick_episode({k: v[1:] for k, v in two.items()}, 10, 4) is None


# ------------------------------------------------------------------- cases at once


def test_cases_at_once_one_per_device_and_a_failure_loses_no_other(monkeypatch):
    """With two devices two cases run at a time, each on its own device; a case that
    fails is raised only after every other case has ended and been yielded."""
    import threading
    import time

    from jaxshield.studies import cases

    running, most, seen, lock = [0], [0], [], threading.Lock()

    def fake_run(cfg, seeds, progress, label, devices):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
            seen.append((label, devices))
        time.sleep(0.05)
        with lock:
            running[0] -= 1
        if label == "bad":
            raise RuntimeError("this case failed")
        return f"results of {label}"

    monkeypatch.setattr(cases, "run", fake_run)
    monkeypatch.setattr(cases.jax, "devices", lambda: ["dev0", "dev1"])
    # Costs by name, so that the start order (longest first) differs from the given one.
    cost = {"a": 3.0, "bad": 5.0, "c": 1.0, "d": 3.0, "e": 4.0}
    monkeypatch.setattr(cases, "longest_first", lambda named, seeds: sorted(
        range(len(named)), key=lambda i: -cost[named[i][0]]))
    named = [(n, None) for n in ("a", "bad", "c", "d", "e")]
    assert cases.cases_at_once(len(named)) == 2 and cases.cases_at_once(1) == 1
    got = {}
    with pytest.raises(RuntimeError, match="this case failed"):
        for i, res in cases.run_each(named, [0, 1], progress=False):
            got[i] = res
    assert got == {0: "results of a", 2: "results of c", 3: "results of d",
                   4: "results of e"}
    assert most[0] == 2  # two at a time, never more
    assert all(len(d) == 1 and d[0] in ("dev0", "dev1") for _, d in seen)
    assert [label for label, _ in seen][:2] == ["bad", "e"]  # the longest first


def _slow_cases_on_two_devices(monkeypatch) -> tuple[list, list]:
    """Five cases on two devices, started in their order, each a fake run that says when
    it starts; ``a`` ends at once, the others after half a second: ``(named,
    started)``."""
    import threading
    import time

    from jaxshield.studies import cases

    started, lock = [], threading.Lock()

    def fake_run(cfg, seeds, progress=True, label=None, devices=None):
        with lock:
            started.append(label)
        time.sleep({"a": 0.05}.get(label, 0.5))
        return f"results of {label}"

    monkeypatch.setattr(cases, "run", fake_run)
    monkeypatch.setattr(cases.jax, "devices", lambda: ["dev0", "dev1"])
    monkeypatch.setattr(cases, "longest_first", lambda named, seeds: list(range(len(named))))
    return [(n, None) for n in ("a", "b", "c", "d", "e")], started


def test_a_ctrl_c_keeps_the_cases_running_at_once(monkeypatch, capsys):
    """Ctrl-C while cases run at once: the cases not started are dropped, and every case
    that had started (it cannot be stopped, and the process waits for it anyway) is
    yielded when it ends, before the interrupt is raised: none is computed and lost."""
    from jaxshield.studies import cases

    named, started = _slow_cases_on_two_devices(monkeypatch)
    real_as_completed, calls = cases.as_completed, []

    def interrupted_after_the_first(jobs):  # the user's Ctrl-C once the first case ended
        calls.append(1)
        for n, job in enumerate(real_as_completed(jobs)):
            if n == 1 and len(calls) == 1:
                raise KeyboardInterrupt
            yield job

    monkeypatch.setattr(cases, "as_completed", interrupted_after_the_first)
    got = {}
    with pytest.raises(KeyboardInterrupt):
        for i, res in cases.run_each(named, [0, 1], progress=False):
            got[i] = res
    assert 2 <= len(started) < len(named)  # some never started
    assert sorted(got) == sorted(i for i, (n, _) in enumerate(named) if n in started)
    assert "interrupted: waiting for the" in capsys.readouterr().err


def test_a_ctrl_c_while_a_case_is_written_keeps_the_cases_running_at_once(monkeypatch):
    """Ctrl-C while a finished case's files are written (not while the cases are waited
    for): the write ends, the cases not started are dropped, and the ones running then
    are waited for and written too before the interrupt is raised. A loop over
    ``run_each`` raised it in its body, where the generator never saw it: the running
    cases were dropped."""
    import signal
    import time

    from jaxshield.studies import cases

    named, started = _slow_cases_on_two_devices(monkeypatch)
    written = {}

    def keep(i, res):
        if not written:
            os.kill(os.getpid(), signal.SIGINT)  # the user's Ctrl-C, mid-write
            time.sleep(0.01)
        written[i] = res

    # Ctrl-C as a terminal gives it (a suite started in the background ignores SIGINT).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            cases.keep_each(named, [0, 1], keep, progress=False)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert started[:2] == ["a", "b"] and len(started) < len(named)  # some never started
    assert written == {i: f"results of {n}" for i, (n, _) in enumerate(named)
                       if n in started}  # the first written whole, the running ones too


def test_cases_start_longest_first_by_the_estimate():
    # The reproduction's kinds of case: the deep look-ahead costs the most per decision,
    # then the shallow one, then none (ties keep their order); more decisions cost more.
    from jaxshield.studies.cases import longest_first

    base = Config(preset="paper", shield="none", total_steps=1000, invalid_regions=1)
    named = [("none", base), ("shallow", base.replace(shield="backtrack", depth=2)),
             ("none again", base), ("deep", base.replace(shield="backtrack", depth=10)),
             ("none, longer", base.replace(total_steps=3000))]
    order = [named[i][0] for i in longest_first(named, list(range(32)))]
    assert order == ["none, longer", "deep", "shallow", "none", "none again"]


_AT_ONCE = """
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
import jaxshield as js
from jaxshield.studies.cases import cases_at_once, run_each
named = [(f"case {i}", js.Config(preset="batched", shield=shield, depth=2, total_steps=400,
                                 invalid_regions=1))
         for i, shield in enumerate(("none", "backtrack", "mask"))]
assert cases_at_once(len(named)) == 2
together = dict(run_each(named, [0, 3], progress=False))
assert sorted(together) == [0, 1, 2]
for i, (_, cfg) in enumerate(named):
    alone = js.run(cfg, [0, 3], progress=False, devices=jax.devices()[:1])
    for field in ("episode_returns", "episode_lengths", "violations", "backtracks",
                  "dead_ends", "interventions", "env_steps"):
        a, b = getattr(together[i], field), getattr(alone, field)
        assert np.array_equal(a, b, equal_nan=True), (i, field)
print("same")
"""


def test_cases_run_at_once_give_the_results_of_one_case_at_a_time(subprocess_env):
    """Three cases on two CPU devices, two at a time, each with all its seeds, equal the
    same cases run one at a time on one device, bit for bit (a fresh process, where
    the CPU can still be split)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _AT_ONCE], capture_output=True, text=True,
                         timeout=600, env=subprocess_env())
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "same"


def test_a_studys_seeds_beyond_memory_are_said_in_its_words(tmp_path, capsys):
    """A study runs each case's seeds on one device: too many seeds for memory name
    ``--seeds`` and the preset's buffer, not ``buffer_size`` (no option sets it) nor
    ``--cpu-devices`` (which spreads cases, not seeds); above the most a run takes, the
    option refuses them."""
    from jaxshield.studies import main as study_main

    out = str(tmp_path / "modes")
    assert study_main("compare_modes", ["--seeds", "16777216", "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--seeds 16777216 is invalid" in err, err
    assert "buffer_size is" in err and "--cpu-devices" not in err, err
    assert study_main("compare_modes", ["--seeds", "16777217", "--out", out]) == 2
    assert "from 1 to 16,777,216" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def _moving_study(files: dict[str, str]):
    """A study of ``compare_modes``'s settings whose body writes ``files`` (and its
    ``config.json``), run through :func:`cases.writes_folder`."""
    from jaxshield.studies import cases
    from jaxshield.studies import compare_modes as cm

    def body(work, s, progress):
        cases.write_config(work, s, [])
        for name, text in files.items():
            with open(os.path.join(work, name), "w") as f:
                f.write(text)
        return {"text": ""}

    return functools.partial(cases.writes_folder("compare_modes", cm.DEFAULT)(body),
                             s=cm.QUICK, progress=False)


def test_a_folder_where_a_study_moves_a_file_is_refused_before_any_move(tmp_path):
    """A folder in ``--out`` named as one of the study's files: the rename onto it
    failed after the files before it had moved, ``--out`` part old, part new. It is
    refused before the first move: ``--out`` as it was, the new files kept beside it."""
    out = tmp_path / "modes"
    _moving_study({"a.md": "old a", "b.md": "old b"})(str(out))
    (out / "b.md").unlink()
    (out / "b.md").mkdir()
    (out / "b.md" / "mine.txt").write_text("a user's file")
    with pytest.raises(ValueError, match="b.md' is a folder where the study writes"):
        _moving_study({"a.md": "new a", "b.md": "new b"})(str(out))
    assert (out / "a.md").read_text() == "old a"  # nothing moved
    assert (out / "b.md" / "mine.txt").read_text() == "a user's file"
    assert (tmp_path / ".modes.unfinished" / "a.md").read_text() == "new a"


def test_a_ctrl_c_while_a_study_moves_its_files_waits_for_the_last(tmp_path, monkeypatch):
    """Ctrl-C between two of the renames that move a study's files into ``--out`` left
    it part old, part new; it is raised once every file has moved."""
    import signal

    from jaxshield.studies import cases

    out = tmp_path / "modes"
    real_replace, moved = os.replace, []

    def replace_then_interrupt(src, dst):
        real_replace(src, dst)
        if os.path.dirname(dst) != str(out):  # a file written whole, not a move
            return
        moved.append(os.path.basename(dst))
        if len(moved) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # the user's Ctrl-C, after the first

    monkeypatch.setattr(cases.os, "replace", replace_then_interrupt)
    # Ctrl-C as a terminal gives it (a suite started in the background ignores SIGINT,
    # and a held-back Ctrl-C is then ignored too, as it would have been).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            _moving_study({"a.md": "new a", "b.md": "new b"})(str(out))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert moved == ["a.md", "b.md", "config.json"]
    assert (out / "b.md").read_text() == "new b" and not (tmp_path / ".modes.unfinished").exists()


def test_a_study_through_a_link_works_beside_the_folder_it_names(tmp_path):
    """``--out`` a symbolic link (or under one): the unfinished folder and its lock were
    beside the link, so a run through the link and one through the folder's own name
    could both write it, and a link to another file system made every move fail at the
    end. They are beside the folder itself: one lock for both names."""
    from jaxshield.files import Busy, sole_writer
    from jaxshield.studies import cases

    (tmp_path / "real").mkdir()
    (tmp_path / "links").mkdir()
    (tmp_path / "links" / "modes").symlink_to(tmp_path / "real" / "modes",
                                              target_is_directory=True)
    (tmp_path / "up").symlink_to(tmp_path / "real", target_is_directory=True)
    work = str(tmp_path / "real" / ".modes.unfinished")
    for out in (tmp_path / "links" / "modes", tmp_path / "up" / "modes"):
        assert cases.unfinished_folder(str(out)) == work
    with sole_writer(work + ".lock", "modes"):  # a run through the folder's own name
        for out in (tmp_path / "links" / "modes", tmp_path / "up" / "modes"):
            with pytest.raises(Busy):
                _moving_study({"a.md": "new a"})(str(out))
    _moving_study({"a.md": "new a"})(str(tmp_path / "links" / "modes"))
    assert (tmp_path / "real" / "modes" / "a.md").read_text() == "new a"
    assert sorted(os.listdir(tmp_path / "links")) == ["modes"]  # nothing beside the link
    assert sorted(os.listdir(tmp_path / "real")) == ["modes"]


def test_a_study_into_the_current_folder_works_beside_it(monkeypatch, tmp_path):
    """``--out .``: the unfinished folder was ``...unfinished`` inside ``.``, so an
    interrupted run left it in ``--out`` (which was then not "as it was"), and every run
    after it was refused, ``--force`` or not. It is beside the folder, as for any name."""
    from jaxshield.studies import cases
    from jaxshield.studies import compare_modes as cm

    here = tmp_path / "dot"
    (here / "sub").mkdir(parents=True)
    monkeypatch.chdir(here / "sub")
    assert cases.unfinished_folder(".") == str(here / ".sub.unfinished")
    assert cases.unfinished_folder("..") == str(tmp_path / ".dot.unfinished")

    def interrupted(work, s, progress):
        cases.write_config(work, s, [])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cases.writes_folder("compare_modes", cm.DEFAULT)(interrupted)(".", cm.QUICK,
                                                                      progress=False)
    assert os.listdir(".") == [] and (here / ".sub.unfinished" / "config.json").exists()
    _moving_study({"a.md": "new a"})(".")  # the same settings: it runs, and moves in
    assert sorted(os.listdir(".")) == ["a.md", "config.json"]
    assert sorted(os.listdir(here)) == ["sub"]


def test_a_study_into_a_mount_point_copies_then_renames(monkeypatch, tmp_path):
    """``--out`` on another file system than the folder beside it (a mount point): the
    rename of the first file failed (``EXDEV``) after every case had run, on every
    rerun. The files are copied into ``--out`` under hidden names, then renamed there;
    a copy that fails (a full disk) leaves ``--out`` as it was and the files kept."""
    import errno
    import shutil

    from jaxshield.studies import cases

    out, work = tmp_path / "modes", tmp_path / ".modes.unfinished"
    _moving_study({"a.md": "old a", "b.md": "old b"})(str(out))
    renames = []
    real_replace = os.replace

    def replace(src, dest):  # a rename out of the unfinished folder crosses devices
        if os.fspath(src).startswith(str(work)) and os.fspath(dest).startswith(str(out)):
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        if os.fspath(dest).startswith(str(out)):
            renames.append(os.path.basename(dest))
        real_replace(src, dest)

    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(cases, "one_file_system", lambda a, b: False)
    real_copy, copies = shutil.copyfile, []

    def full_at_second(src, dest):
        copies.append(src)
        if len(copies) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_copy(src, dest)

    monkeypatch.setattr(shutil, "copyfile", full_at_second)
    with pytest.raises(OSError, match="No space left"):
        _moving_study({"a.md": "new a", "b.md": "new b"})(str(out))
    assert sorted(os.listdir(out)) == ["a.md", "b.md", "config.json"]  # no copy left
    assert (out / "a.md").read_text() == "old a" and (work / "a.md").read_text() == "new a"
    monkeypatch.setattr(shutil, "copyfile", real_copy)
    _moving_study({"a.md": "new a", "b.md": "new b"})(str(out))
    assert sorted(os.listdir(out)) == ["a.md", "b.md", "config.json"]
    assert (out / "b.md").read_text() == "new b" and not work.exists()
    assert renames == ["a.md", "b.md", "config.json"]


def test_a_users_folder_where_a_study_works_is_refused_and_kept(tmp_path):
    """A study writes into ``.<name>.unfinished`` beside ``--out`` and deletes what is
    there first: a folder of that name holding files no study wrote (no mark) is a
    user's, refused before anything runs and kept; a link there is refused too. An
    empty one, or one an interrupted study left, is taken, and the mark never reaches
    ``--out``."""
    cm = compare_modes

    out, work = tmp_path / "modes", tmp_path / ".modes.unfinished"
    work.mkdir()
    (work / "notes.txt").write_text("a user's file")
    with pytest.raises(ValueError, match="holds files no study wrote"):
        _moving_study({"a.md": "new a"})(str(out))
    assert (work / "notes.txt").read_text() == "a user's file" and not out.exists()
    (work / "notes.txt").unlink()
    (tmp_path / "elsewhere").mkdir()
    work.rmdir()
    work.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ValueError, match="is a link"):
        _moving_study({"a.md": "new a"})(str(out))
    work.unlink()
    work.mkdir()  # empty: taken
    _moving_study({"a.md": "new a"})(str(out))
    assert sorted(os.listdir(out)) == ["a.md", "config.json"] and not work.exists()

    def interrupted(work_folder, s, progress):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cases.writes_folder("compare_modes", cm.DEFAULT)(interrupted)(str(out), cm.QUICK,
                                                                      progress=False)
    assert os.listdir(work) == [cases.UNFINISHED_MARK]  # a study's: the next run takes it
    _moving_study({"a.md": "newer a"})(str(out))
    assert (out / "a.md").read_text() == "newer a" and not work.exists()


def test_an_unfinished_run_of_other_settings_is_kept_unless_forced(tmp_path, capsys):
    """What an interrupted run left in ``.<name>.unfinished`` (its config and the cases
    it finished) is deleted by the next run into the same ``--out`` only if that run has
    the same settings (it computes them again, the same bits) or ``force``, which say
    so: a run of other settings, or of another study, is refused before anything runs,
    and the folder kept."""
    import dataclasses

    from jaxshield.studies import cases, sweep_depth

    cm = compare_modes
    out, work = tmp_path / "modes", tmp_path / ".modes.unfinished"

    def interrupted_after_a_case(work_folder, s, progress):
        cases.write_config(work_folder, s, [])
        with open(os.path.join(work_folder, "seeds.csv"), "w") as f:
            f.write("a finished case")
        raise KeyboardInterrupt

    def leave(settings, study=cm):
        with pytest.raises(KeyboardInterrupt):
            cases.writes_folder(study.__name__.rsplit(".", 1)[1], study.DEFAULT)(
                interrupted_after_a_case)(str(out), settings, progress=False, force=True)

    other = dataclasses.replace(cm.QUICK, seeds=cm.QUICK.seeds + 1)
    leave(other)
    with pytest.raises(ValueError, match=r"unfinished run \(this study's with other "
                       r"settings \(seeds 4 there, 3 asked\)\).*--force"):
        _moving_study({"a.md": "new a"})(str(out))
    with pytest.raises(ValueError, match="other settings"):  # the command line's check
        cases.check_output_folder(str(out), "compare_modes", cm.QUICK)
    assert (work / "seeds.csv").read_text() == "a finished case" and not out.exists()
    cases.check_output_folder(str(out), "compare_modes", other)  # its own settings: taken
    cases.check_output_folder(str(out), "compare_modes", cm.QUICK, force=True)

    leave(sweep_depth.QUICK, sweep_depth)
    with pytest.raises(ValueError, match=r"unfinished run \(the sweep_depth study's\)"):
        _moving_study({"a.md": "new a"})(str(out))
    assert (work / "seeds.csv").read_text() == "a finished case"

    leave(cm.QUICK)  # the same settings: the next run takes the folder, and says so
    capsys.readouterr()
    _moving_study({"a.md": "new a"})(str(out))
    assert (out / "a.md").read_text() == "new a" and not work.exists()
    assert capsys.readouterr().err == (f"compare_modes: deleting {work}/, what an "
                                       "unfinished run left (seeds.csv): its cases are "
                                       "computed again\n")
    leave(other)
    cases.writes_folder("compare_modes", cm.DEFAULT)(  # forced: taken
        lambda w, s, p: {"text": ""})(str(out), cm.QUICK, progress=False, force=True)
    assert not work.exists()


def test_an_out_too_long_for_the_files_beside_it_is_refused_before_any_run(tmp_path):
    """A study works in ``.<name>.unfinished`` beside ``--out`` and locks it with
    ``.<name>.unfinished.lock``: an ``--out`` whose name fits but theirs does not was
    taken, and the run failed at its start saying its work was kept there."""
    from jaxshield.studies import cases

    out = tmp_path / ("m" * 240)
    with pytest.raises(ValueError, match="name is too long for the files a study writes"):
        cases.check_output_folder(str(out), "compare_modes")
    cases.check_output_folder(str(tmp_path / ("m" * 200)), "compare_modes")
    assert not out.exists()


def test_the_record_folders_are_the_studies_and_the_reliability_checks():
    """``train`` and ``sweep`` refuse an ``--out`` in any of them: the list names every
    study's record (and the reliability checks'), and nothing else."""
    from jaxshield.outputs import RECORD_FOLDERS, in_checkout

    assert sorted(RECORD_FOLDERS) == sorted([*STUDIES, "reliability"])
    assert all(os.path.isdir(in_checkout(f"results/{name}")) for name in RECORD_FOLDERS)
