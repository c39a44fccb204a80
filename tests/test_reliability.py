"""The README's reliability checks, small by default and at full size under ``-m slow``:
zero violations over many seeds, kill-and-resume at random points, checkpoint
corruption. The functions are those of ``experiments/reliability.py``, which measured
the README's figures (``results/reliability/``)."""

import importlib.util
import json
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _script():
    path = os.path.join(ROOT, "experiments", "reliability.py")
    spec = importlib.util.spec_from_file_location("reliability", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


rel = _script()


def test_shielded_modes_never_violate_where_the_unshielded_one_does():
    rows = {r["mode"]: r for r in rel.zero_violations(16, 300)}
    assert rows["none"]["violations"] > 0  # the regions are in the agent's way
    for mode in ("reset", "backtrack"):
        assert rows[mode]["violations"] == 0, rows[mode]
    assert rows["reset"]["resets"] > 0 and rows["backtrack"]["backtracks"] > 0


@pytest.mark.slow
def test_no_violation_over_1000_seeds():
    rows = rel.zero_violations(1000, 2000, modes=("reset", "backtrack"))
    assert all(r["violations"] == 0 for r in rows), rows


def test_corrupt_checkpoints_are_refused_never_resumed_wrongly():
    c = rel.corruption(positions=150)
    assert c["wrong"] == 0, c["wrong_copies"]
    assert c["multi_line"] == 0
    assert c["refused"] > 0.8 * c["copies"]  # most bytes matter; the rest read back the same
    assert c["refused"] + c["same"] == c["copies"]


@pytest.mark.slow
def test_every_byte_of_a_checkpoint():
    c = rel.corruption(positions=None)
    assert c["wrong"] == 0 and c["multi_line"] == 0, c["wrong_copies"]


def test_train_killed_at_random_points_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGKILL a CLI ``train --resume`` twice, each time after a random chunk plus a random
    delay, resume it, and compare with the same command run once (the seed of the
    random points is in the failure message)."""
    r = rel.kill_and_resume(tmp_path, kills=2, steps=1000, chunk=50, seeds=2)
    assert r["differs"] == [], r
    assert not r["checkpoint_left"], r  # removed once the run completed
    assert any(not k["finished_first"] for k in r["kills"]), r  # a kill landed mid-run


@pytest.mark.slow
def test_many_random_kills(tmp_path):
    for i in range(5):
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        r = rel.kill_and_resume(folder, kills=3)
        assert r["differs"] == [] and not r["checkpoint_left"], r


def test_readme_quotes_the_measured_figures():
    """The README's Reliability section states what ``results/reliability/`` holds."""
    with open(os.path.join(ROOT, "results", "reliability", "reliability.json")) as f:
        report = json.load(f)
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    section = readme[readme.index("## Reliability"):]
    section = " ".join(section[: section.index("\n## ", 3)].split())  # as wrapped
    rows = {r["mode"]: r for r in report["violations"]}
    seeds, steps = rows["backtrack"]["seeds"], rows["backtrack"]["decisions"]
    assert f"{seeds:,} seeds × {steps:,} decisions" in section
    for mode in ("reset", "backtrack"):
        assert rows[mode]["violations"] == 0
        assert f"{rows[mode]['seconds']:.0f} s" in section
    assert f"{rows['none']['violations']:,} violations" in section
    c = report["corruption"]
    assert c["wrong"] == 0 and f"{c['copies']:,} corrupt copies" in section
    kills = sum(len(k["kills"]) for k in report["kills"])
    assert f"{kills} SIGKILLs" in section
    assert all(not k["differs"] for k in report["kills"])
    # The bad inputs as measured: their count, and how many ended as they must.
    total, cli, python, ended = map(int, re.fullmatch(
        r"(\d+) bad inputs \((\d+) on the command line, (\d+) from Python\): (\d+) end "
        r"in a one-line error", report["bad_inputs"]).groups())
    assert ended == total and f"holds {total} bad inputs: {cli} command lines" in section
    assert f"{python} Python calls" in section and f"All {total} end in" in section
    minutes = sum(v for k, v in report.items() if k.endswith("_seconds")) / 60
    assert f"These checks took about {minutes:.0f} minutes in all here" in section


def test_a_run_writes_where_its_settings_belong_and_keeps_each_check_it_made(
        tmp_path, monkeypatch, capsys):
    """Other settings than the defaults asked to write the committed record write
    ``results/quick/reliability``; the checks done are written as each ends, beside the
    report before, which stays whole until all are done (a failing check loses none
    before it, and none of the earlier run's); ``--only`` adds to a report of its own
    settings only; a mistake is one line, exit status 2, before anything runs (the
    checks are stand-ins)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rel, "bad_inputs", lambda: "all refused")
    monkeypatch.setattr(rel.jax.config, "update", lambda *args: None)  # this process's cache

    def no_space(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(rel, "zero_violations", no_space)
    quick = tmp_path / "results" / "quick" / "reliability"
    quick.mkdir(parents=True)
    earlier = {"settings": {**rel.DEFAULT, "quick": True}, "bad_inputs": "an earlier run's"}
    (quick / "reliability.json").write_text(json.dumps(earlier))
    assert rel.main(["--quick"]) == 1
    saved = json.loads((quick / "reliability.unfinished.json").read_text())
    assert saved["bad_inputs"] == "all refused" and "violations" not in saved
    assert saved["settings"]["quick"] is True
    assert json.loads((quick / "reliability.json").read_text()) == earlier  # whole
    err = capsys.readouterr().err
    assert "No space left" in err and "reliability.unfinished.json" in err
    assert not (tmp_path / "results" / "reliability").exists()
    # Other settings into that folder: refused before anything runs, both files kept.
    assert rel.main(["--quick", "--seeds", "5", "--out", str(quick)]) == 2
    err = capsys.readouterr().err
    assert "holds checks made with" in err and "--force" in err
    assert json.loads((quick / "reliability.json").read_text()) == earlier
    assert json.loads((quick / "reliability.unfinished.json").read_text()) == saved
    monkeypatch.setattr(rel, "zero_violations", lambda *a, **k: [])
    monkeypatch.setattr(rel, "kill_and_resume", lambda d: {"same": True})
    monkeypatch.setattr(rel, "corruption", lambda n: {"wrong": 0})
    monkeypatch.setattr(rel, "_markdown", lambda report: "summary")
    assert rel.main(["--quick"]) == 0  # all done: the report replaced, nothing beside it
    assert json.loads((quick / "reliability.json").read_text())["corruption"] == {"wrong": 0}
    assert not (quick / "reliability.unfinished.json").exists()
    assert rel.main(["--quick", "--seeds", "5", "--out", str(quick)]) == 2  # other settings
    assert rel.main(["--quick", "--seeds", "5", "--out", str(quick), "--force"]) == 0
    assert json.loads((quick / "reliability.json").read_text())["settings"]["seeds"] == 5
    capsys.readouterr()
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rel, "bad_inputs", lambda: "all refused")
    monkeypatch.setattr(rel.jax.config, "update", lambda *args: None)

    assert rel.main(["--only", "bad-inputs"]) == 0  # the defaults: the record itself
    assert (tmp_path / "results" / "reliability" / "reliability.json").exists()
    assert rel.main(["--only", "bad-inputs", "--seeds", "5", "--out", str(quick)]) == 2
    assert rel.main(["--seeds", "0"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "holds checks made with" in err[0] and "--seeds" in err[1]

    # Never into a study's committed record, nor over a summary.md it did not write.
    paper = rel.ROOT / "results" / "paper" / "summary.md"
    before = paper.read_bytes()
    assert rel.main(["--only", "bad-inputs", "--out", os.fspath(paper.parent)]) == 2
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "summary.md").write_text("my notes")
    assert rel.main(["--only", "bad-inputs", "--out", os.fspath(mine)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert "committed record of the paper study" in err[0] and "did not write" in err[1]
    assert paper.read_bytes() == before and (mine / "summary.md").read_text() == "my notes"


def _stand_ins(monkeypatch, tmp_path):
    """Every check a stand-in, in a fresh folder: ``--quick`` runs write
    ``results/quick/reliability`` there."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rel.jax.config, "update", lambda *args: None)  # this process's cache
    monkeypatch.setattr(rel, "bad_inputs", lambda: "all refused")
    monkeypatch.setattr(rel, "zero_violations", lambda *a, **k: [{"violations": 0}])
    monkeypatch.setattr(rel, "kill_and_resume", lambda d: {"same": True})
    monkeypatch.setattr(rel, "corruption", lambda n: {"wrong": 0})
    monkeypatch.setattr(rel, "_markdown", lambda report: "summary")
    return tmp_path / "results" / "quick" / "reliability"


def test_one_check_added_keeps_the_checks_an_unfinished_run_kept(tmp_path, monkeypatch,
                                                                 capsys):
    """``--only`` after an interrupted run of the same settings: its report was written
    from the report before alone, and the file holding the interrupted run's checks
    removed, those checks lost (the violations check is minutes long). They join the
    report; a run of other settings is still refused."""
    quick = _stand_ins(monkeypatch, tmp_path)

    def interrupted(d):
        raise KeyboardInterrupt

    monkeypatch.setattr(rel, "kill_and_resume", interrupted)
    assert rel.main(["--quick"]) == 130
    kept = json.loads((quick / "reliability.unfinished.json").read_text())
    assert kept["violations"] == [{"violations": 0}] and "kills" not in kept
    assert not (quick / "reliability.json").exists()
    assert rel.main(["--quick", "--only", "corruption"]) == 0
    report = json.loads((quick / "reliability.json").read_text())
    assert report["violations"] == [{"violations": 0}] and report["bad_inputs"] == "all refused"
    assert report["corruption"] == {"wrong": 0} and "kills" not in report
    assert not (quick / "reliability.unfinished.json").exists()
    assert "with the checks an unfinished run kept" in capsys.readouterr().out


def test_a_second_run_into_the_same_folder_is_refused_before_it_runs(tmp_path, monkeypatch,
                                                                    capsys):
    """Two ``--only`` runs into one folder at once: each read the report, added its
    check and wrote it back, and one check was lost (both said they were done). The
    second one is refused while the first runs, in one line."""
    from jaxshield.files import sole_writer

    quick = _stand_ins(monkeypatch, tmp_path)
    quick.mkdir(parents=True)
    with sole_writer(quick / "reliability.lock", "the first run"):
        assert rel.main(["--quick", "--only", "corruption"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "being written by another run" in err[0], err
    assert os.listdir(quick) == []
    assert rel.main(["--quick", "--only", "corruption"]) == 0
    assert sorted(os.listdir(quick)) == ["reliability.json", "summary.md"]


def test_a_report_that_cannot_be_written_is_saved_elsewhere(tmp_path, monkeypatch, capsys):
    """A full disk when the report is written lost the checks just made: the report goes
    to the temporary folder instead, said, and the exit status is 1."""
    import tempfile

    import jaxshield.outputs

    quick = _stand_ins(monkeypatch, tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    os.mkdir(tmp_path / "tmp")
    real = jaxshield.outputs.write_atomic

    def full_in_out(path, content):
        if os.fspath(path).startswith(os.path.join("results", "quick")):
            raise OSError(28, "No space left on device")
        return real(path, content)

    monkeypatch.setattr(jaxshield.outputs, "write_atomic", full_in_out)
    assert rel.main(["--quick", "--only", "corruption"]) == 1
    err = capsys.readouterr().err
    rescued = sorted(os.listdir(tmp_path / "tmp"))
    assert len(rescued) == 2 and err.count("it is saved in") == 2, (rescued, err)
    report = [n for n in rescued if n.endswith(".json")][0]
    report = json.loads((tmp_path / "tmp" / report).read_text())
    assert report["corruption"] == {"wrong": 0}
    assert os.listdir(quick) == []


@pytest.mark.parametrize("full", ["unfinished", "everything"])
def test_checks_done_on_a_full_disk_go_to_one_rescue_file(tmp_path, monkeypatch, capsys, full):
    """Every check of a run whose folder cannot take its unfinished report: the first
    check's report goes to the temporary folder and the later checks' follow it there,
    one file (each used to make a fresh one). Once the whole report is written to the
    folder, that file, which it holds, is removed."""
    import tempfile

    import jaxshield.outputs

    quick = _stand_ins(monkeypatch, tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    os.mkdir(tmp_path / "tmp")
    real = jaxshield.outputs.write_atomic
    blocked = "reliability.unfinished" if full == "unfinished" else os.path.join("results",
                                                                                 "quick")

    def no_space(path, content):
        if blocked in os.fspath(path):
            raise OSError(28, "No space left on device")
        return real(path, content)

    monkeypatch.setattr(jaxshield.outputs, "write_atomic", no_space)
    assert rel.main(["--quick"]) == (0 if full == "unfinished" else 1)
    err = capsys.readouterr().err
    rescued = sorted(os.listdir(tmp_path / "tmp"))
    if full == "unfinished":
        assert err.count("it is saved in") == 1 and rescued == [], (rescued, err)
        report = json.loads((quick / "reliability.json").read_text())
    else:  # the checks' file, then the report and its summary
        assert err.count("it is saved in") == 3 and len(rescued) == 3, (rescued, err)
        last = err.strip().splitlines()[-2].rsplit("saved in ", 1)[1].strip("'\n")
        report = json.loads(open(last).read())
        checks = [n for n in rescued if os.path.join(tmp_path, "tmp", n) != last
                  and n.endswith(".json")]
        assert len(checks) == 1
        kept = json.loads((tmp_path / "tmp" / checks[0]).read_text())
        assert kept["kills"] == [{"same": True}]  # the third check's, in the first's file
    assert report["corruption"] == {"wrong": 0} and report["kills"] == [{"same": True}]
