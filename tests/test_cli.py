"""The jaxshield command: help for every subcommand, one-line errors with exit 2."""

import io
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

import jaxshield as js
from jaxshield.cli import main


@pytest.mark.parametrize("command", ["train", "sweep", "reproduce", "bench"])
def test_help_of_every_subcommand(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage:" in out and "--out" in out


def test_defaults_are_configs_and_shown_in_help(capsys):
    """One set of defaults: ``train`` with no flags asks for ``Config()``, and every
    option's help line ends with its default."""
    from jaxshield.cli import _config, parser

    args = parser().parse_args(["train"])
    assert _config(args, args.shield, args.depth, args.regions) == js.Config()
    assert js.Config().shield == "backtrack" and js.Config().invalid_regions == 1
    sweep = parser().parse_args(["sweep"])
    assert sweep.depth == [js.Config().depth] and sweep.regions == [1]
    for command in ("train", "sweep", "bench"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
        assert "(default: results/" in out
        if command != "bench":
            assert "(default: 4)" in out and "(default: end_episode)" in out
            assert "(default: 300.0)" in out  # --join-timeout
    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    assert "(default: results/paper)" in " ".join(capsys.readouterr().out.split())


def test_list_defaults_shown_as_the_option_takes_them():
    """A list default reads as the option parses it: space-separated for an option of
    several values (``--seeds 1 8 32``), comma-separated for one comma list
    (``--shield none,backtrack``); either form typed back gives the default."""
    from jaxshield.args import Parser, str_list

    p = Parser(prog="x")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8, 32], help="seed counts")
    p.add_argument("--shield", type=str_list(js.SHIELD_MODES), default=["none", "backtrack"],
                   help="modes")
    text = " ".join(p.format_help().split())
    assert "seed counts (default: 1 8 32)" in text
    assert "modes (default: none,backtrack)" in text
    back = p.parse_args(["--seeds", *"1 8 32".split(), "--shield", "none,backtrack"])
    assert back.seeds == [1, 8, 32] and back.shield == ["none", "backtrack"]


def test_console_entry_point_reports_without_traceback():
    out = subprocess.run([sys.executable, "-m", "jaxshield.cli", "train", "--depth", "-3"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == ["jaxshield: error: --depth -3 is invalid: "
                                               "must be >= 0"]


def test_train_writes_results(tmp_path, capsys):
    out = tmp_path / "r.npz"
    assert main(["train", "--shield", "backtrack", "--depth", "1", "--regions", "1",
                 "--seeds", "2", "--steps", "300", "--quiet", "--out", str(out)]) == 0
    res = js.load(out)
    assert res.num_seeds == 2 and res.config["shield"] == "backtrack"
    assert int(res.violations.sum()) == 0
    assert "backtracks" in capsys.readouterr().out
    direct = js.run(js.Config(shield="backtrack", depth=1, invalid_regions=1, total_steps=300,
                              on_violation="end_episode"), 2, progress=False)
    assert np.array_equal(direct.episode_returns, res.episode_returns, equal_nan=True)


def test_each_process_gets_its_own_output():
    from jaxshield.cli import _per_process

    assert _per_process("results/run.npz", None) == "results/run.npz"
    assert _per_process("results/run.npz", 3) == "results/run.process3.npz"
    assert _per_process("results/sweep", 1, folder=True) == "results/sweep/process1"


def test_a_long_decision_makes_short_chunks():
    """The bar moves (and a checkpoint is written) every few seconds by the estimate: a
    deep tree gets chunks of a few decisions, a cheap run keeps its 10 chunks."""
    from jaxshield.progress import chunk_length
    from jaxshield.results import estimate

    deep = estimate(js.Config(depth=25, total_steps=500), 2)
    # A carried tree: a decision steps the new leaves, a replant the whole tree.
    assert deep.nodes == deep.leaves == 2**25 and deep.tree_nodes == 2**26 - 2
    assert deep.seeds_per_device == 2
    assert deep.seconds > 60  # minutes, not a surprise
    line = deep.describe()
    assert "33,554,432 paths" in line and "GiB per seed" in line and "500 decisions" in line
    assert "the 2 seeds of a device" in line and "decisions × 2 seeds:" in line
    one = estimate(js.Config(depth=4, total_steps=10), 1).describe()
    assert "the one seed of a device" in one and "10 decisions × 1 seed:" in one
    n = chunk_length(None, 500, deep)
    assert 1 <= n <= 5 and n * deep.seconds_per_decision <= 3.0 + deep.seconds_per_decision
    cheap = estimate(js.Config(depth=4, total_steps=20_000), 8)
    assert chunk_length(None, 20_000, cheap) == 2_000
    assert chunk_length(None, 300, cheap) == 300
    assert chunk_length(7, 500, deep) == 7  # asked for: kept
    # A chunk cut by the estimate divides the run where it can: one program compiles.
    import dataclasses
    slow = dataclasses.replace(cheap, seconds_per_decision=3.0 / 1819.5)
    assert chunk_length(None, 20_000, slow) == 1_250  # 16 of them, not 11 of 1 819 and less
    assert chunk_length(None, 20_011, slow) == 1_668  # no divisor near: 11 full, one shorter
    assert "no look-ahead" in estimate(js.Config(shield="none"), 1).describe()


def test_progress_in_a_log_file_is_one_line_per_state(tmp_path, subprocess_env):
    """``2> file``: the cost, 'compiling …', and the bar with its rate and ETA, each state
    on its own line (no carriage returns), in a fresh process as a user runs it."""
    log = tmp_path / "train.log"
    with open(log, "w") as err:
        out = subprocess.run([sys.executable, "-m", "jaxshield.cli", "train", "--preset",
                              "batched", "--depth", "1", "--steps", "300", "--seeds", "2",
                              "--chunk", "100", "--out", str(tmp_path / "r.npz")],
                             stdout=subprocess.PIPE, stderr=err, text=True, timeout=300,
                             env=subprocess_env())
    assert out.returncode == 0
    text = log.read_text()
    assert "\r" not in text
    lines = text.splitlines()
    assert lines[0].startswith("jaxshield: look-ahead depth 1: 2 paths")
    assert any("compiling …" in line for line in lines)
    bar = [line for line in lines[1:] if "decision" in line]
    assert bar and all("|" in line for line in bar)
    assert any("33%" in line and "<" in line for line in bar)  # the first chunk, its ETA
    assert "100%" in bar[-1] and "compiled in" in bar[-1]
    assert len(lines) < 20


def test_the_papers_all_valid_cases_have_nothing_unsafe():
    """``Config()`` now has one random region by default: a case meant to have nothing
    unsafe must say ``invalid_regions=0`` (the paper's 'all valid' cases rely on it)."""
    from jaxshield.studies import paper

    for name, cfg in paper.cases(paper.QUICK).items():
        if "all valid" in name:
            assert cfg.invalid_regions == 0 and cfg.unsafe is None, (
                f"{name!r} has {cfg.invalid_regions} random region(s): "
                "jaxshield/studies/paper.py cases() must pass invalid_regions=0")


def test_a_quick_bench_never_writes_the_committed_record(tmp_path, monkeypatch):
    """``bench --quick`` writes ``results/quick/bench.json`` (a record of its own), the
    full bench ``results/bench.json``, and ``--out`` wins over both; the path is decided
    before any benchmark runs."""
    import jaxshield.bench

    monkeypatch.chdir(tmp_path)
    written = []
    monkeypatch.setattr(jaxshield.bench, "main", lambda args: written.append(args.out) or 0)
    assert main(["bench", "--quick"]) == 0
    assert main(["bench"]) == 0
    assert main(["bench", "--quick", "--out", "mine.json"]) == 0
    assert main(["bench", "--quick", "--out", "results/bench.json"]) == 0  # the record
    assert written == ["results/quick/bench.json", "results/bench.json", "mine.json",
                       "results/quick/bench.json"]
    # Another name of the record is the record; a .JSON path would put its Markdown twin
    # on the record's results/bench.md, and is refused.
    os.makedirs("results", exist_ok=True)
    with open("results/bench.json", "w") as f:
        f.write("{}")
    os.link("results/bench.json", "link.json")  # a hard link: realpath cannot tell
    written.clear()
    assert main(["bench", "--quick", "--out", "link.json"]) == 0
    assert main(["bench", "--quick", "--out", "results/bench.JSON"]) == 2
    assert main(["bench", "--out", "results/bench.JSON"]) == 2
    assert written == ["results/quick/bench.json"]


def test_a_quick_bench_never_replaces_a_full_report(tmp_path, monkeypatch, capsys):
    """A full report at any path is refused to a quick bench before it runs (unless
    ``--force``), and so are the sections a full bench kept beside it when it stopped; a
    quick one is replaced. A full bench replaces a report, but the sections a full bench
    kept only with ``--force`` (``--resume`` goes on from them)."""
    import jaxshield.bench

    written = []
    monkeypatch.setattr(jaxshield.bench, "main", lambda args: written.append(args.out) or 0)
    full, quick = tmp_path / "full.json", tmp_path / "quick.json"
    full.write_text('{"lookahead": [], "quick": false}')
    quick.write_text('{"lookahead": [], "quick": true}')
    assert main(["bench", "--quick", "--out", str(full)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a full bench report" in err[0] and "--force" in err[0]
    assert full.read_text() == '{"lookahead": [], "quick": false}' and not written
    assert main(["bench", "--quick", "--out", str(quick)]) == 0
    assert main(["bench", "--quick", "--out", str(full), "--force"]) == 0
    assert main(["bench", "--out", str(quick)]) == 0
    assert written == [str(quick), str(full), str(quick)]
    # The sections a full bench kept when it stopped, beside a quick bench's --out.
    kept = tmp_path / "new.unfinished.json"
    kept.write_text('{"lookahead": [], "quick": false}')
    capsys.readouterr()
    assert main(["bench", "--quick", "--out", str(tmp_path / "new.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{str(kept)!r} (beside --out) holds the sections a full" in err[0]
    assert kept.read_text() == '{"lookahead": [], "quick": false}' and len(written) == 3
    assert main(["bench", "--out", str(tmp_path / "new.json")]) == 2  # nor to a full one
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume" in err[0] and "--force" in err[0], err
    assert main(["bench", "--out", str(tmp_path / "new.json"), "--force"]) == 0


@pytest.mark.parametrize("stop", [KeyboardInterrupt, OSError(28, "No space left on device")],
                         ids=["ctrl-c", "full disk"])
def test_a_bench_keeps_the_sections_done_when_a_later_one_stops(tmp_path, monkeypatch,
                                                                 capsys, stop):
    """Each section of ``jaxshield bench`` is kept beside ``--out`` as it ends: a Ctrl-C
    or a failure in a later one leaves the sections done in ``<stem>.unfinished.json``
    (said in the one line), and ``--out`` as it was; the next run replaces that file."""
    import jaxshield.bench
    from jaxshield.bench import lookahead, training

    monkeypatch.setattr(jaxshield.bench, "machine", lambda: {"cpu_count": 2})
    monkeypatch.setattr(lookahead, "lookahead_rows", lambda **kw: [{"depth": 4}])

    def stopped(**kw):
        raise stop

    monkeypatch.setattr(training, "training_report", stopped)
    out = tmp_path / "bench.json"
    out.write_text('{"lookahead": "the report before", "quick": true}')
    status = main(["bench", "--quick", "--out", str(out)])
    assert status == (130 if stop is KeyboardInterrupt else 1)
    kept = tmp_path / "bench.unfinished.json"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"the sections done are in {kept}" in err[0], err
    assert json.loads(kept.read_text())["lookahead"] == [{"depth": 4}]
    assert json.loads(out.read_text())["lookahead"] == "the report before"
    assert main(["bench", "--quick", "--out", str(out)]) == status  # replaced, not refused
    assert json.loads(kept.read_text())["lookahead"] == [{"depth": 4}]


def _stub_sections(monkeypatch, calls: list) -> None:
    """Every section of ``jaxshield bench`` and its Markdown a stand-in; each section's
    call is appended to ``calls``."""
    import jaxshield.bench as bench
    from jaxshield.bench import lookahead, training

    def section(name, value):
        return lambda *a, **k: calls.append(name) or value

    monkeypatch.setattr(bench, "machine", lambda: {"cpu_count": 2, "processor": "a CPU",
                                                   "jax": "0", "device": "cpu:0"})
    monkeypatch.setattr(lookahead, "lookahead_rows", section("lookahead", [{"depth": 4}]))
    monkeypatch.setattr(training, "training_report", section("training", ("rows", "learn")))
    monkeypatch.setattr(training, "bench_learners", section("learners", []))
    monkeypatch.setattr(training, "bench_plain", section("plain", []))
    monkeypatch.setattr(bench, "seeds_per_minute", section("seeds", []))
    monkeypatch.setattr(bench, "device_scaling", section("devices", []))
    monkeypatch.setattr(bench, "core_comparison", section("cores", []))
    for module, names in ((lookahead, ("markdown", "counts_markdown", "regrow_markdown",
                                       "scan_markdown")),
                          (training, ("markdown", "compile_markdown", "reuse_markdown",
                                      "alone_markdown"))):
        for name in names:
            monkeypatch.setattr(module, name, lambda *a, **k: "a table")


def test_an_interrupted_bench_goes_on_with_resume(tmp_path, monkeypatch, capsys):
    """A full bench stopped after its first two sections (half an hour on this machine)
    kept them, but the next run measured them again and replaced them. Now a bare rerun
    is refused in one line, and ``--resume`` measures only the other sections, keeps the
    earlier wall time and says in the report which sections the interrupted run
    measured. A kept report of another machine or kind, or none, is refused."""
    from jaxshield.bench import training

    calls = []
    _stub_sections(monkeypatch, calls)
    out = tmp_path / "bench.json"
    kept = tmp_path / "bench.unfinished.json"
    real_learners = training.bench_learners

    def stopped(**kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(training, "bench_learners", stopped)
    assert main(["bench", "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the same command with --resume goes on from them" in err[0]
    before = json.loads(kept.read_text())
    assert calls == ["lookahead", "training"] and before["training"] == "rows"
    monkeypatch.setattr(training, "bench_learners", real_learners)

    assert main(["bench", "--out", str(out)]) == 2  # would measure them again
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--resume" in err[0] and "--force" in err[0], err
    assert json.loads(kept.read_text()) == before and calls == ["lookahead", "training"]

    for wrong, words in (({**before, "machine": {"cpu_count": 3}}, "cpu_count"),
                         ({**before, "quick": True}, "of a --quick bench")):
        kept.write_text(json.dumps(wrong))
        assert main(["bench", "--out", str(out), "--resume"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], err
    assert calls == ["lookahead", "training"] and not out.exists()

    kept.write_text(json.dumps({**before, "wall_s": 1800.0}))
    assert main(["bench", "--out", str(out), "--resume"]) == 0
    assert calls == ["lookahead", "training", "learners", "plain", "seeds", "devices",
                     "cores"]
    report = json.loads(out.read_text())
    assert report["lookahead"] == [{"depth": 4}] and report["learn"] == "learn"
    assert report["resumed"] == ["look-ahead cost", "training speed"]
    assert report["wall_s"] >= 1800 and not kept.exists()
    md = (tmp_path / "bench.md").read_text()
    assert "Resumed (`--resume`): look-ahead cost and training speed measured by" in md
    assert "training speed: kept from the interrupted run" in capsys.readouterr().out

    assert main(["bench", "--out", str(out), "--resume"]) == 2  # nothing kept now
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "there is no" in err[0], err


def test_a_bench_keeps_its_sections_in_a_temporary_file_when_beside_out_is_full(
        tmp_path, monkeypatch, capsys):
    """A section that cannot be kept beside ``--out`` (a full disk) was lost with every
    later one: it is kept in a temporary file instead, said in one line, the later
    sections go on there, and the line of a later stop names that file."""
    import jaxshield.bench
    import jaxshield.outputs
    from jaxshield.bench import lookahead, training

    monkeypatch.setattr(jaxshield.bench, "machine", lambda: {"cpu_count": 2})
    monkeypatch.setattr(lookahead, "lookahead_rows", lambda **kw: [{"depth": 4}])
    monkeypatch.setattr(training, "training_report", lambda **kw: ("rows", "learn"))

    def stopped(**kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(training, "bench_learners", stopped)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    os.mkdir(tmp_path / "tmp")
    out, beside = tmp_path / "bench.json", str(tmp_path / "bench.unfinished.json")
    real = jaxshield.outputs.write_atomic

    def full_beside(path, content):
        if os.fspath(path) == beside:
            raise OSError(28, "No space left on device")
        return real(path, content)

    monkeypatch.setattr(jaxshield.outputs, "write_atomic", full_beside)
    assert main(["bench", "--quick", "--out", str(out)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    (rescue,) = os.listdir(tmp_path / "tmp")
    rescue = os.path.join(tmp_path / "tmp", rescue)
    assert len(err) == 2 and f"it is saved in {rescue!r}" in err[0], err
    assert f"the sections done are in {rescue}" in err[1], err
    kept = json.loads(open(rescue).read())
    assert kept["lookahead"] == [{"depth": 4}] and kept["training"] == "rows"
    assert not os.path.exists(beside) and not out.exists()


@pytest.mark.parametrize("chunk", [["--chunk", "20"], []], ids=["two chunks", "one chunk"])
def test_results_that_cannot_be_written_anywhere_keep_the_checkpoint(tmp_path, capsys,
                                                                     monkeypatch, chunk):
    """A full disk at the end: the results go to a temporary file instead; when that
    fails too, the run's last checkpoint (written after its last chunk as well, so a run
    of one chunk has one) stays and ``--resume`` finishes the run, with the results of an
    uninterrupted one; no empty temporary file is left. Written, the checkpoint is
    removed. With no checkpoint written either, the error says the results are lost."""
    argv = ["train", "--preset", "batched", "--depth", "1", "--seeds", "1", "--steps", "40",
            *chunk, "--quiet", "--out", str(tmp_path / "run.npz")]
    save = js.Results.save
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    os.mkdir(tmp_path / "tmp")

    def full_disk(self, path, overwrite=False):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(js.Results, "save", full_disk)
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left" in err[0] and "--resume" in err[0], err
    assert (tmp_path / "run.npz.ckpt").exists() and not (tmp_path / "run.npz").exists()
    assert os.listdir(tmp_path / "tmp") == []

    monkeypatch.setattr(js.Results, "save", save)
    assert main([*argv, "--resume"]) == 0
    assert not (tmp_path / "run.npz.ckpt").exists()
    resumed = js.load(tmp_path / "run.npz")
    assert main([*argv[:-1], str(tmp_path / "plain.npz")]) == 0
    plain = js.load(tmp_path / "plain.npz")
    np.testing.assert_array_equal(resumed.episode_returns, plain.episode_returns)
    assert resumed.env_steps.tolist() == plain.env_steps.tolist()

    monkeypatch.setattr(js.Results, "save", full_disk)
    monkeypatch.setattr(js.checkpoint, "save", lambda *a, **k: full_disk(None, None))
    assert main([*argv[:-1], str(tmp_path / "lost.npz")]) == 1
    err = capsys.readouterr().err
    assert "results are lost" in err and "--resume" not in err, err


def test_results_whose_path_became_a_folder_are_rescued(tmp_path, capsys, monkeypatch):
    """A folder made at ``--out`` while the run ran: ``Results.save`` refuses it (a
    ``ValueError``), and the results go to the temporary folder, said in one line, as for
    a full disk (they went nowhere but the checkpoint, exit 2)."""
    from jaxshield.outputs import save_or_rescue

    res = js.run(js.Config(preset="batched", depth=1, total_steps=40), seeds=1)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    (tmp_path / "r.npz").mkdir()
    capsys.readouterr()  # (the run's progress)
    where = save_or_rescue(res, str(tmp_path / "r.npz"))
    err = capsys.readouterr().err
    assert os.path.dirname(where) == str(tmp_path) and "rescued" in where
    assert err.count("\n") == 1 and "it is a folder" in err and where in err, err
    np.testing.assert_array_equal(js.load(where).episode_returns, res.episode_returns)


def test_a_checkpoint_path_linked_to_nothing_is_refused_in_cli_words(tmp_path, capsys):
    """``OUT.ckpt`` a link whose target is missing: refused before any work, naming
    ``--force`` (``run`` refused it later in its own words, ``restart=True``)."""
    out = tmp_path / "r.npz"
    os.symlink(tmp_path / "gone.npz", f"{out}.ckpt")
    argv = ["train", "--preset", "batched", "--depth", "1", "--steps", "40", "--seeds", "1",
            "--quiet", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not exist" in err and "--force" in err, err
    assert not out.exists() and os.path.islink(f"{out}.ckpt")


def test_a_sweep_point_saved_elsewhere_fails_the_sweep(tmp_path, capsys, monkeypatch):
    """A point whose results cannot be written in the sweep's folder goes to a temporary
    file (as ``train``'s do): the other points run and are written, the table lists only
    the points in the folder, and the sweep exits 1 naming the one saved elsewhere."""
    out = tmp_path / "sweep"
    save = js.Results.save

    def not_there(self, path, overwrite=False):
        if os.path.basename(path) == "backtrack-depth1-regions0.npz":
            raise OSError(28, "No space left on device")
        save(self, path, overwrite)

    monkeypatch.setattr(js.Results, "save", not_there)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    argv = ["sweep", "--preset", "batched", "--shield", "none,backtrack", "--depth", "1",
            "--regions", "0", "--steps", "40", "--seeds", "1", "--quiet", "--out", str(out)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "backtrack-depth1-regions0" in err.splitlines()[-1] and "not in its table" in err
    assert sorted(os.listdir(out)) == ["none-depth0-regions0.npz", "sweep.csv"]
    assert [r.split(",")[0] for r in (out / "sweep.csv").read_text().splitlines()[1:]] == [
        "none-depth0-regions0"]
    rescued = [f for f in os.listdir(tmp_path) if f.startswith("jaxshield-rescued-")]
    assert len(rescued) == 1 and js.load(tmp_path / rescued[0]).config["shield"] == "backtrack"


def test_a_sweep_point_is_saved_before_its_line_is_printed(tmp_path, monkeypatch):
    """A stdout that breaks (a closed pipe) when a point's summary is printed stops the
    sweep, but the point's results are in the folder already: nothing computed is lost."""
    out = tmp_path / "sweep"

    class Closed(io.StringIO):
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(sys, "stdout", Closed())
    argv = ["sweep", "--preset", "batched", "--shield", "none", "--regions", "0",
            "--steps", "40", "--seeds", "1", "--quiet", "--out", str(out)]
    assert main(argv) == 1
    assert os.listdir(out) == ["none-depth0-regions0.npz"]  # no checkpoint left either
    assert js.load(out / "none-depth0-regions0.npz").num_seeds == 1


@pytest.mark.parametrize("command", ["train", "sweep"])
def test_ctrl_c_says_whether_a_checkpoint_was_kept(tmp_path, capsys, monkeypatch, command):
    """Ctrl-C before a run's first chunk is done says that nothing was kept (no
    checkpoint to resume from); once a checkpoint is written, that ``--resume`` goes on."""
    import jaxshield.results
    from jaxshield.interrupts import INTERRUPTED

    def stopped(*args, checkpoint, write, **kw):
        if write:
            open(checkpoint, "wb").close()
        raise KeyboardInterrupt

    for write in (False, True):
        monkeypatch.setattr(jaxshield.results, "run",
                            lambda *a, write=write, **k: stopped(*a, write=write, **k))
        out = tmp_path / f"{command}-{write}" / ("run.npz" if command == "train" else "")
        argv = [command, "--preset", "batched", "--depth", "1", "--seeds", "1", "--steps",
                "40", "--quiet", "--out", str(out)]
        assert main(argv) == INTERRUPTED
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("jaxshield: interrupted"), err
        assert ("--resume" in err[0]) == write and ("nothing was kept" in err[0]) != write


def test_train_does_not_replace_another_runs_results(tmp_path, capsys):
    """``--out`` holding the results of another run (another configuration, other seeds)
    or a checkpoint is refused before anything runs, unless ``--force``; the same run's
    results are computed again (the same bits) and replaced."""
    out = tmp_path / "r.npz"
    argv = ["train", "--preset", "batched", "--depth", "1", "--seeds", "1", "--steps", "40",
            "--quiet", "--out", str(out)]
    assert main(argv) == 0
    first, returns = out.read_bytes(), js.load(out).episode_returns
    capsys.readouterr()

    def refused(args, named):
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert "holds another run" in err[0] and named in err[0] and "--force" in err[0], err

    refused([*argv, "--depth", "2"], "(--depth 1 there, 2 asked)")
    refused([*argv, "--seeds", "2"], "seeds [0] there, [0, 1] asked")
    assert out.read_bytes() == first and not (tmp_path / "r.npz.ckpt").exists()
    assert main(argv) == 0  # the same run again: the same results
    np.testing.assert_array_equal(js.load(out).episode_returns, returns)
    assert main([*argv, "--depth", "2", "--force"]) == 0
    assert js.load(out).config["depth"] == 2

    depth3 = js.Config(preset="batched", depth=3, total_steps=40)  # started with --force,
    js.run(depth3, 1, chunk_steps=20, progress=False,  # interrupted: --resume finishes it
           checkpoint=f"{out}.ckpt", keep_checkpoint=True)
    assert main([*argv, "--depth", "3", "--resume"]) == 0
    assert js.load(out).config["depth"] == 3 and not (tmp_path / "r.npz.ckpt").exists()

    ckpt = tmp_path / "c.ckpt"  # an interrupted run's checkpoint given as --out
    js.run(js.Config(preset="batched", depth=1, total_steps=40), 1, chunk_steps=20,
           progress=False, checkpoint=str(ckpt), keep_checkpoint=True)
    kept = ckpt.read_bytes()
    refused([*argv[:-1], str(ckpt)], "a checkpoint")
    assert ckpt.read_bytes() == kept


def test_a_sweep_adding_depths_extends_the_folders_table(tmp_path, capsys):
    """A second sweep into a folder with other depths lists the earlier points too (same
    settings and seeds, their results kept); a sweep with other settings lists only its
    own points, says which it leaves out, and the earlier ones stay on disk."""
    import csv

    out = tmp_path / "sw"
    base = ["sweep", "--preset", "batched", "--shield", "backtrack", "--regions", "1",
            "--seeds", "1", "--chunk", "20", "--quiet", "--out", str(out)]

    def names():
        with open(out / "sweep.csv", encoding="utf-8") as f:
            return [row["name"] for row in csv.DictReader(f)]

    assert main([*base, "--depth", "1", "--steps", "40"]) == 0
    assert main([*base, "--depth", "2,3", "--steps", "40"]) == 0
    assert names() == ["backtrack-depth2-regions1", "backtrack-depth3-regions1",
                       "backtrack-depth1-regions1"]
    assert "leaves out" not in capsys.readouterr().out
    assert main([*base, "--depth", "4", "--steps", "60"]) == 0  # other --steps
    assert names() == ["backtrack-depth4-regions1"]
    said = capsys.readouterr().out  # the points it leaves out of the table, said
    assert (f"(it leaves out 3 points in {out} stored with other settings or seeds: "
            "backtrack-depth1-regions1, backtrack-depth2-regions1, "
            "backtrack-depth3-regions1)") in said, said
    assert {p.name for p in out.glob("*.npz")} == {
        f"backtrack-depth{d}-regions1.npz" for d in (1, 2, 3, 4)}


@pytest.mark.parametrize("command", ["train", "sweep"])
def test_a_tree_that_cannot_fit_leaves_no_folder_behind(tmp_path, capsys, command):
    """The memory check comes before ``--out``'s folder is made."""
    out = tmp_path / "new" / ("run.npz" if command == "train" else "points")
    assert main([command, "--depth", "40", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "GiB" in err[0], err
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("length, named", [(240, "--out"), (233, "the checkpoint path")])
def test_a_name_too_long_leaves_no_folder_behind(tmp_path, capsys, length, named):
    """``--out`` whose name, or its checkpoint's (``.ckpt`` longer), is too long for the
    file system is refused before its folders are made (the limit read from the nearest
    folder that exists)."""
    out = tmp_path / "new" / "deeper" / ("m" * length + ".npz")
    assert main(["train", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"jaxshield: error: {named} ") and \
        "bytes long" in err[0], err
    assert not (tmp_path / "new").exists()


def test_an_out_path_under_a_quoted_tilde_goes_home(tmp_path, monkeypatch):
    """``--out '~/x.npz'`` (the shell left ``~`` as it is) writes in the home folder, as
    an unquoted one would; no folder named ``~`` appears where the command ran."""
    home, work = tmp_path / "home", tmp_path / "work"
    home.mkdir()
    work.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(work)
    assert main(["train", "--preset", "batched", "--depth", "1", "--seeds", "1", "--steps",
                 "40", "--chunk", "20", "--quiet", "--out", "~/runs/x.npz"]) == 0
    assert js.results.load(home / "runs" / "x.npz").config["depth"] == 1
    assert list(work.iterdir()) == []


def test_a_lock_taken_as_the_run_before_removes_it_is_the_one_at_the_path(tmp_path,
                                                                          monkeypatch):
    """The run before removes its lock file when it ends. A run that opened that file
    just before (and locks it once it is free) would hold a lock on a file no one else
    can find, and a third run would lock a new file of the same name: two writers.
    Here the file is removed between the open and the lock: the run locks the file at
    the path, and another run is refused."""
    import fcntl

    from jaxshield.files import Busy, sole_writer

    lock = tmp_path / "r.npz.lock"
    real_flock, removed = fcntl.flock, []

    def flock_after_removal(fd, how):
        if not removed:  # the run before ends now: its file goes
            removed.append(True)
            os.remove(lock)
        return real_flock(fd, how)

    monkeypatch.setattr(fcntl, "flock", flock_after_removal)
    with sole_writer(lock, "r.npz"):
        assert lock.exists()
        with pytest.raises(Busy, match="r.npz is being written by another run"):
            with sole_writer(lock, "r.npz"):
                pass
    assert removed and not lock.exists()


def test_an_out_whose_files_cannot_be_named_is_refused_before_any_work(tmp_path, capsys):
    """A file is written as a temporary file beside it first, 18 bytes longer in name:
    an --out (or its checkpoint) within the file system's limit but not that much below
    it ran to its end, without checkpoints, and its results went to the temporary
    folder. Now it is refused in one line before any work, as is such a checkpoint of
    ``run``."""
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    for name, what in (("L" * (limit - 14) + ".npz", "--out"),
                       ("C" * (limit - 24) + ".npz", "the checkpoint path")):  # OUT.ckpt
        out = tmp_path / name
        assert main(["train", "--preset", "batched", "--depth", "1", "--steps", "40",
                     "--seeds", "1", "--quiet", "--out", os.fspath(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"jaxshield: error: {what} "), err
        assert "at most" in err and "choose a shorter" in err, err
        assert list(tmp_path.iterdir()) == []
    cfg = js.Config(preset="batched", depth=1, total_steps=40)
    with pytest.raises(ValueError, match="checkpoint=.* is invalid: its name is"):
        js.run(cfg, 1, progress=False, checkpoint=tmp_path / ("K" * (limit - 10)))


def test_an_empty_sweep_folder_is_refused_as_an_empty_out(tmp_path, monkeypatch, capsys):
    """``sweep --out ''`` said "cannot write to '': No such file or directory", and a
    blank one swept into a folder named " "; both are refused as train's empty --out."""
    monkeypatch.chdir(tmp_path)
    for empty in ("", " "):
        assert main(["sweep", "--preset", "batched", "--shield", "none", "--steps", "40",
                     "--seeds", "1", "--quiet", "--out", empty]) == 2
        assert capsys.readouterr().err == ("jaxshield: error: --out is empty; give a folder "
                                           "path such as results/sweep\n")
    assert list(tmp_path.iterdir()) == []


def test_a_users_file_where_the_lock_goes_is_refused_and_kept(tmp_path, capsys):
    """A run removes its lock file when it ends: a user's file of that name (``r.npz.lock``
    with content, a link, a folder) was removed silently. It is refused in one line
    before any work and kept; an empty file (a killed run's lock) is taken."""
    out = tmp_path / "r.npz"
    train = ["train", "--preset", "batched", "--depth", "1", "--steps", "40", "--seeds",
             "1", "--quiet", "--out", os.fspath(out)]
    lock = tmp_path / "r.npz.lock"
    lock.write_text("my notes\n")
    assert main(train) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds a file jaxshield did not write" in err, err
    assert lock.read_text() == "my notes\n" and not out.exists()
    lock.unlink()
    lock.symlink_to(tmp_path / "elsewhere")
    assert main(train) == 2 and lock.is_symlink()
    lock.unlink()
    lock.mkdir()
    assert main(train) == 2 and lock.is_dir()
    capsys.readouterr()
    lock.rmdir()
    lock.write_bytes(b"")  # a killed run's lock
    assert main(train) == 0
    assert out.exists() and not lock.exists()


def test_a_second_run_into_the_same_output_is_refused_while_the_first_runs(tmp_path, capsys):
    """Two runs started into one ``--out`` wrote over each other's results and removed
    each other's checkpoint; while one holds its output's lock (here this test holds
    it, as a running ``train``, ``sweep`` or study would), another is refused in one
    line before any work. Once it is free, a run removes the temporary files a writer
    killed mid-write left beside its files."""
    from jaxshield.files import sole_writer
    from jaxshield.studies import main as study_main

    out = tmp_path / "r.npz"
    train = ["train", "--preset", "batched", "--depth", "1", "--steps", "40", "--seeds",
             "1", "--quiet", "--out", os.fspath(out)]
    sweep_dir = tmp_path / "sweep"
    sweep_dir.mkdir()
    sweep = ["sweep", "--preset", "batched", "--shield", "backtrack", "--depth", "1",
             "--steps", "40", "--seeds", "1", "--quiet", "--out", os.fspath(sweep_dir)]
    study = os.fspath(tmp_path / "modes")
    held = (f"{out}.lock", sweep_dir / ".sweep.lock", tmp_path / ".modes.unfinished.lock")
    for lock, run in zip(held, (lambda: main(train), lambda: main(sweep),
                                lambda: study_main("compare_modes",
                                                   ["--quick", "--out", study])), strict=True):
        with sole_writer(lock, "it"):
            assert run() == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "is being written by another run" in err, err
    assert sorted(os.listdir(tmp_path)) == ["sweep"]  # (the study made no --out)
    assert os.listdir(sweep_dir) == [] and not os.path.exists(study)  # nothing written
    left = tmp_path / ".r.npz.ckpt.k1ll3d.partial"
    left.write_bytes(b"half a checkpoint")
    assert main(train) == 0
    assert sorted(os.listdir(tmp_path)) == ["r.npz", "sweep"]
    link = tmp_path / "link.npz"  # another name of r.npz: the same lock
    link.symlink_to(out)
    with sole_writer(f"{out}.lock", "it"):
        assert main([*train[:-1], os.fspath(link)]) == 2
    assert "is being written by another run" in capsys.readouterr().err
    # A run whose --out is r.npz.ckpt, the checkpoint of a run of r.npz: the first one's
    # checkpoint was written over the second one's results, and then removed.
    with sole_writer(f"{out}.ckpt.lock", "the run of r.npz.ckpt"):
        assert main(train) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "r.npz.ckpt' is being written by another run" in err, err


@pytest.mark.parametrize("prog", ["train", "sweep", "study"])
def test_more_cpu_devices_than_allowed_are_refused_before_jax_starts(tmp_path, capsys, prog):
    """``--cpu-devices 100000`` made XLA create the devices for minutes (ten thousand took
    half a minute); above 1024 it is one line, exit 2, before JAX starts."""
    from jaxshield.studies import main as study_main

    many = ["--cpu-devices", "100000", "--out", str(tmp_path / "x")]
    run = {"train": lambda: main(["train", *many]), "sweep": lambda: main(["sweep", *many]),
           "study": lambda: study_main("compare_modes", ["--quick", *many])}[prog]
    assert run() == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--cpu-devices" in err and "1 to 1024" in err, err
    assert os.listdir(tmp_path) == []


def test_seeds_beyond_memory_are_said_in_the_command_lines_words(tmp_path, capsys):
    """The largest part of a seed's runner is its replay, whose size only the preset
    sets: the error named ``buffer_size``, which no option sets; it names ``--seeds``,
    the buffer's size, and what the command line can change."""
    assert main(["train", "--shield", "none", "--seeds", "16777216", "--out",
                 str(tmp_path / "r.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith("jaxshield: error: --seeds 16777216 is invalid: "), err
    assert "(the preset's buffer_size is" in err and "--cpu-devices" in err, err
    assert "lower buffer_size" not in err and os.listdir(tmp_path) == []


def test_trees_of_many_seeds_beyond_memory_say_fewer_seeds_too(tmp_path, capsys):
    """A depth whose trees fit one seed but not all the seeds of a device: the error
    names --depth and says that fewer seeds on a device, or more devices, would do."""
    from jaxshield.lookahead import memory_limit, seed_tree_bytes

    depth = next(d for d in range(1, 33)
                 if 64 * seed_tree_bytes(2, 4, d, carried=True) > memory_limit())
    assert seed_tree_bytes(2, 4, depth, carried=True) <= memory_limit()
    assert main(["train", "--depth", str(depth), "--seeds", "64", "--out",
                 str(tmp_path / "r.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxshield: error: --depth {depth} is "
                                                   "invalid"), err
    assert err.rstrip().endswith("lower --depth or run fewer seeds on a device (--seeds, "
                                 "--cpu-devices)"), err
    assert os.listdir(tmp_path) == []
