"""experiments/update_readme.py on a temporary copy of the README (never the real one)."""

import importlib.util
import os
import shutil

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _script():
    path = os.path.join(ROOT, "experiments", "update_readme.py")
    spec = importlib.util.spec_from_file_location("update_readme", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


update_readme = _script()
HEADING = "# Reproducing the paper: 32 seeds, 20000 decisions each"


@pytest.fixture
def copy(tmp_path):
    """A copy of the README beside a copy of the committed results it is written from."""
    shutil.copy(os.path.join(ROOT, "README.md"), tmp_path / "README.md")
    (tmp_path / "results" / "paper").mkdir(parents=True)
    shutil.copy(os.path.join(ROOT, "results", "paper", "summary.md"),
                tmp_path / "results" / "paper" / "summary.md")
    shutil.copy(os.path.join(ROOT, "results", "bench.md"), tmp_path / "results" / "bench.md")
    return tmp_path


def _run(folder) -> int:
    return update_readme.main(["--readme", str(folder / "README.md"),
                               "--paper", str(folder / "results" / "paper"),
                               "--bench", str(folder / "results" / "bench.md")])


def test_the_committed_results_give_the_committed_readme(copy):
    assert _run(copy) == 0
    with open(os.path.join(ROOT, "README.md")) as f:
        assert (copy / "README.md").read_text() == f.read()


def test_only_the_blocks_change(copy):
    summary = copy / "results" / "paper" / "summary.md"
    summary.write_text(f"{HEADING}\n\nNew paper text.\n")
    (copy / "results" / "bench.md").write_text("Benchmarks on a machine.\n\nNew bench table.\n")
    before = (copy / "README.md").read_text()
    assert _run(copy) == 0
    after = (copy / "README.md").read_text()
    paper = after.split("<!-- paper-summary:begin -->\n")[1].split("<!-- paper-summary:end -->")[0]
    assert paper == ("![Figure 6](results/paper/fig6.png)\n\n![Figure 7](results/paper/fig7.png)"
                     "\n\nNew paper text.\n")
    bench = after.split("<!-- bench:begin -->\n")[1].split("<!-- bench:end -->")[0]
    assert bench == "Benchmarks on a machine.\n\nNew bench table.\n"
    outside = [before.split("<!-- paper-summary:begin -->")[0],
               before.split("<!-- paper-summary:end -->")[1].split("<!-- bench:begin -->")[0],
               before.split("<!-- bench:end -->")[1]]
    assert all(part in after for part in outside)


def test_a_missing_source_leaves_its_block(copy):
    os.remove(copy / "results" / "bench.md")
    (copy / "results" / "paper" / "summary.md").write_text(f"{HEADING}\n\nOther.\n")
    before = (copy / "README.md").read_text()
    assert _run(copy) == 0
    after = (copy / "README.md").read_text()
    assert before.split("<!-- bench:begin -->")[1] == after.split("<!-- bench:begin -->")[1]
    assert "Other." in after


def test_no_readme_exits_2(tmp_path, capsys):
    assert update_readme.main(["--readme", str(tmp_path / "nope.md")]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_a_quick_bench_never_goes_into_the_readme(copy, capsys):
    """The report's JSON twin says whether it is a ``--quick`` bench's: such a report is
    refused with one line and the README left as it is; the full bench's is taken."""
    before = (copy / "README.md").read_text()
    (copy / "results" / "bench.md").write_text("Quick numbers.\n")
    twin = copy / "results" / "bench.json"
    twin.write_text('{"quick": true}')
    assert _run(copy) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "quick bench" in err
    assert (copy / "README.md").read_text() == before
    twin.write_text('{"quick": false}')
    assert _run(copy) == 0
    assert "Quick numbers." in (copy / "README.md").read_text()


@pytest.mark.parametrize("summary, bench, says", [
    ("No heading here.\n", None, "does not open with a heading"),
    ("# Reproducing the paper: 2 seeds, 200 decisions each\n\nQuick.\n", None,
     "not the default reproduction's summary"),
    (None, "hello\n", "is not a full report of jaxshield bench"),
    (None, "Benchmarks on 2 CPUs. A quick bench (`--quick`): fewer depths.\n", "quick"),
], ids=["no heading", "a quick summary", "not a report", "a quick report"])
def test_a_source_that_cannot_be_checked_must_say_what_it_is(copy, capsys, summary, bench,
                                                             says):
    """Without ``config.json`` or the report's JSON twin, a source is checked by its own
    words: a summary whose heading names other seeds or decisions (or that has none: it
    raised IndexError), and a text that is not a full bench report, are refused with one
    line, the README as it was."""
    before = (copy / "README.md").read_text()
    if summary is not None:
        (copy / "results" / "paper" / "summary.md").write_text(summary)
    if bench is not None:
        (copy / "results" / "bench.md").write_text(bench)
    assert _run(copy) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err, err
    assert (copy / "README.md").read_text() == before
