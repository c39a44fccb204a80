"""The jaxshield command: help for every subcommand, one-line errors with exit 2."""

import subprocess
import sys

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


BAD = [
    (["train", "--depth", "-1"], "depth"),
    (["train", "--shield", "magic"], "--shield"),
    (["train", "--thresh", "40", "--memory", "8"], "thresh"),
    (["train", "--memory", "0"], "memory"),
    (["train", "--seeds", "many"], "--seeds"),
    (["train", "--seeds", "0"], "--seeds"),
    (["train", "--steps", "-5"], "--steps"),
    (["train", "--depth", "40"], "GiB"),
    (["train", "--env", "Pendulum-v1"], "--env"),
    (["train", "--preset", "fancy"], "--preset"),
    (["train", "--regions", "-2"], "invalid_regions"),
    (["train", "--on-violation", "explode"], "--on-violation"),
    (["sweep", "--depth", "2,x"], "--depth"),
    (["sweep", "--shield", "none,nope"], "nope"),
    (["train", "--out", "/proc/forbidden/run.npz"], "cannot write"),
    (["bench", "--out", "/proc/forbidden/bench.json"], "cannot write"),
    (["reproduce", "--seeds", "x"], "--seeds"),
    (["fly"], "invalid choice"),
    (["train", "--num-processes", "2", "--process-id", "0"], "--coordinator"),
    (["sweep", "--coordinator", "localhost:1", "--num-processes", "2"], "--process-id"),
    (["train", "--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "2"],
     "--process-id 2"),
    (["train", "--process-id", "-1"], "--process-id"),
    (["sweep", "--cpu-devices", "0"], "--cpu-devices"),
]


@pytest.mark.parametrize("argv,needle", BAD)
def test_bad_input_exits_2_with_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert needle in err and "Traceback" not in err


def test_console_entry_point_reports_without_traceback():
    out = subprocess.run([sys.executable, "-m", "jaxshield.cli", "train", "--depth", "-3"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == ["jaxshield: error: Config.depth=-3 is invalid: "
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
