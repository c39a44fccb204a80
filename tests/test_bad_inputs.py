"""Bad inputs, in one table: each ends in a one-line error that names the mistake.

A command-line entry runs ``jaxshield.cli.main(argv)``: exit status 2, exactly one line
on stderr, no traceback. A Python entry calls the API and must raise the exception the
entry names, with a one-line message. Every entry's message contains the fragment the
entry gives, never suggests ``allow_pickle``, and comes before anything compiles (the
first compilation of a run, ``results._start``, and ``jax.distributed.initialize`` are
tripwires while an entry runs).

``python tests/test_bad_inputs.py`` prints how many entries there are and how many end
as they must; the README's "Reliability" section states those numbers
(``test_readme_states_the_count`` keeps it honest).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import shutil
import socket
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshield as js
from jaxshield import checkpoint as ckpt
from jaxshield.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"

# The run whose checkpoint the resume entries corrupt, and the command line that asks
# for exactly that run (the CLI's other defaults are Config's).
CKPT_CFG = js.Config(preset="batched", depth=1, total_steps=40)
TRAIN = ["train", "--preset", "batched", "--depth", "1", "--steps", "40", "--seeds", "1",
         "--chunk", "20", "--quiet", "--out", "{tmp}/run.npz"]
SWEEP = ["sweep", "--preset", "batched", "--shield", "backtrack", "--depth", "1", "--steps",
         "40", "--seeds", "1", "--chunk", "20", "--quiet", "--out", "{tmp}/sw"]
POINT = "sw/backtrack-depth1-regions1"  # that sweep's one point


@dataclass(frozen=True)
class Bad:
    """One bad input: a command line (``argv``, ``{tmp}`` = a fresh folder) or a Python
    call (``call(tmp)``), the fragment its message must contain, the exception a Python
    call must raise, and the files to put in the folder first (name -> kind, see
    :func:`make_sources`)."""

    name: str
    needle: str
    argv: list[str] | None = None
    call: Callable[[Path], object] | None = None
    error: type[BaseException] = ValueError
    files: dict[str, str] = field(default_factory=dict)


def cli(name: str, argv: list[str], needle: str, files: dict | None = None) -> Bad:
    return Bad(name, needle, argv=argv, files=files or {})


def api(name: str, call: Callable[[Path], object], error: type[BaseException], needle: str,
        files: dict | None = None) -> Bad:
    return Bad(name, needle, call=call, error=error, files=files or {})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


CFG = js.Config(preset="batched", total_steps=10)
KEY = jax.random.key(0)
ONES2, TRUE2 = jnp.ones(2), jnp.array([True, True])


def _root():
    """A CartPole state (the root of a look-ahead)."""
    env, params = js.make_env("CartPole-v1")
    return env.reset_env(KEY, params)[1]


def _roots(n: int):
    """``n`` CartPole states stacked, a batch of roots."""
    env, params = js.make_env("CartPole-v1")
    return jax.vmap(lambda k: env.reset_env(k, params)[1])(jax.random.split(KEY, n))


def boxes(**kw):
    """``random_boxes`` over two dimensions, with ``kw`` replacing a good argument."""
    args = {"key": KEY, "k": 2, "obs_low": -ONES2, "obs_high": ONES2,
            "keepout_low": -0.1 * ONES2, "keepout_high": 0.1 * ONES2, "bounded": TRUE2,
            "min_width": 0.2 * ONES2, "max_width": 0.4 * ONES2, **kw}
    return lambda tmp: js.random_boxes(*args.values())


TABLE: list[Bad] = [
    # ------------------------------------------------------------- command line: values
    cli("negative depth", ["train", "--depth", "-1"], "--depth -1 is invalid"),
    cli("fractional depth", ["train", "--depth", "2.5"], "--depth"),
    cli("unknown shield", ["train", "--shield", "magic"], "--shield"),
    cli("thresh above memory", ["train", "--thresh", "40", "--memory", "8"],
        "--thresh 40 is invalid: must be <= --memory (8)"),
    cli("zero memory", ["train", "--memory", "0"], "memory"),
    cli("negative memory", ["train", "--memory", "-3"], "memory"),
    cli("zero thresh", ["train", "--thresh", "0"], "thresh"),
    cli("seeds not a number", ["train", "--seeds", "many"], "--seeds"),
    cli("zero seeds", ["train", "--seeds", "0"], "--seeds"),
    cli("seeds in float notation", ["train", "--seeds", "1e3"], "--seeds"),
    cli("negative steps", ["train", "--steps", "-5"], "--steps"),
    cli("fractional steps", ["train", "--steps", "2.5"], "--steps"),
    cli("too many steps", ["train", "--steps", "2000000000"], "--steps 2000000000"),
    cli("a tree that cannot fit", ["train", "--depth", "40"], "--depth 40 is invalid"),
    cli("a tree that cannot fit (Acrobot)", ["train", "--env", "Acrobot-v1", "--depth", "30"],
        "GiB"),
    cli("unknown environment", ["train", "--env", "Pendulum-v1"], "--env"),
    cli("unknown preset", ["train", "--preset", "fancy"], "--preset"),
    cli("negative regions", ["train", "--regions", "-2"], "--regions -2"),
    cli("too many regions", ["train", "--regions", "65"], "--regions 65"),
    cli("regions not a number", ["train", "--regions", "x"], "--regions"),
    cli("unknown violation mode", ["train", "--on-violation", "explode"], "--on-violation"),
    cli("zero chunk", ["train", "--chunk", "0"], "--chunk"),
    cli("chunk not a number", ["train", "--chunk", "abc"], "--chunk"),
    cli("unknown flag", ["train", "--bogus"], "unrecognized"),
    cli("flag without its value", ["train", "--depth"], "expected one argument"),
    cli("unknown command", ["fly"], "invalid choice"),
    cli("no command", [], "required"),
    cli("sweep: empty item in a list", ["sweep", "--depth", "2,,4"], "--depth"),
    cli("sweep: a word in a list", ["sweep", "--depth", "2,x"], "--depth"),
    cli("sweep: empty list", ["sweep", "--depth", ""], "--depth"),
    cli("sweep: a list given twice", ["sweep", "--depth", "1", "--depth", "2,3"],
        "argument --depth: given twice; give all its values in one, comma-separated "
        "(--depth 1,2,3)"),
    cli("sweep: shields given twice", ["sweep", "--shield", "none", "--shield", "mask"],
        "(--shield none,mask)"),
    cli("sweep: unknown shield in a list", ["sweep", "--shield", "none,nope"], "nope"),
    cli("sweep: empty shield list", ["sweep", "--shield", ""], "--shield"),
    cli("sweep: empty shield in a list", ["sweep", "--shield", "none,,backtrack"], "--shield"),
    cli("sweep: a negative region count", ["sweep", "--regions", "1,-1", "--out", "{tmp}/s"],
        "--regions -1 is invalid"),
    cli("sweep: thresh above memory", ["sweep", "--memory", "4", "--thresh", "8",
                                       "--out", "{tmp}/s"], "thresh"),
    cli("sweep: one point too deep, found before any runs",
        ["sweep", "--depth", "2,40", "--out", "{tmp}/s"], "GiB"),
    cli("sweep: zero seeds", ["sweep", "--seeds", "0"], "--seeds"),
    cli("sweep: zero CPU devices", ["sweep", "--cpu-devices", "0"], "--cpu-devices"),
    cli("CPU devices not a number", ["train", "--cpu-devices", "x"], "--cpu-devices"),
    # ------------------------------------------------------------- command line: files
    cli("output in a folder that cannot exist", ["train", "--out", "/proc/forbidden/run.npz"],
        "cannot write"),
    cli("output is an existing folder", ["train", "--out", "{tmp}/folder"], "is a folder",
        files={"folder": "folder"}),
    cli("output is a user's text file", ["train", "--out", "{tmp}/notes.txt"],
        "not a results file", files={"notes.txt": "notes"}),
    cli("output is a named pipe", ["train", "--out", "{tmp}/p.npz"], "not a results file",
        files={"p.npz": "fifo"}),
    cli("output is empty", ["train", "--out", ""], "empty"),
    cli("output in a study's record", ["train", "--out", "results/paper/run.npz"],
        "is in results/paper/, a committed record"),
    cli("sweep into a study's record", ["sweep", "--out", "results/sweep_depth"],
        "is in results/sweep_depth/, a committed record"),
    cli("output ends in a slash", ["train", "--out", "{tmp}/new/"], "--out '"),
    cli("output ends in ..", ["train", "--out", "{tmp}/new/.."], "is a folder"),
    cli("output under a file", ["train", "--out", "{tmp}/notes.txt/run.npz"],
        "notes.txt' is a file, not a folder", files={"notes.txt": "notes"}),
    cli("sweep folder is a file", ["sweep", "--out", "{tmp}/notes.txt"],
        "notes.txt' is a file, not a folder", files={"notes.txt": "notes"}),
    cli("sweep folder two levels under a file", ["sweep", "--out", "{tmp}/notes.txt/a/sw"],
        "notes.txt' is a file, not a folder", files={"notes.txt": "notes"}),
    cli("output in a folder that is a link to nothing", ["train", "--out", "{tmp}/gone/run.npz"],
        "gone' is a link to nothing", files={"gone": "dangling-link"}),
    cli("output through a file and back out", [*TRAIN[:-1], "{tmp}/notes.txt/../run.npz"],
        "notes.txt' is a file, not a folder", files={"notes.txt": "notes"}),
    cli("bench output that cannot be written", ["bench", "--out", "/proc/forbidden/b.json"],
        "cannot write"),
    cli("bench output is a folder", ["bench", "--out", "{tmp}/folder.json"], "is a folder",
        files={"folder.json": "folder"}),
    cli("bench output is a user's file", ["bench", "--out", "{tmp}/mine.json"],
        "not a benchmark report", files={"mine.json": "notes"}),
    cli("bench output is a study's configuration",
        ["bench", "--quick", "--out", "{tmp}/paper/config.json"], "not a benchmark report",
        files={"paper/config.json": "study-config"}),
    cli("bench output is Markdown", ["bench", "--out", "{tmp}/report.md"], ".json path"),
    cli("bench output without .json (its Markdown twin would be bench.md)",
        ["bench", "--quick", "--out", "{tmp}/results/bench"], ".json path"),
    cli("bench output of another kind", ["bench", "--out", "{tmp}/bench.txt"], ".json path"),
    cli("bench: its Markdown twin is a user's file", ["bench", "--out", "{tmp}/notes.json"],
        "Markdown report", files={"notes.md": "notes"}),
    cli("bench: unknown flag", ["bench", "--bogus"], "unrecognized"),
    cli("reproduce: seeds not a number", ["reproduce", "--seeds", "x"], "--seeds"),
    cli("reproduce: zero steps", ["reproduce", "--steps", "0"], "--steps"),
    cli("reproduce: more steps than a run holds",
        ["reproduce", "--steps", "2000000000", "--out", "{tmp}/p"],
        "--steps 2000000000 is invalid"),
    cli("reproduce: unknown flag", ["reproduce", "--bogus"], "unrecognized"),
    cli("reproduce: folder is a file", ["reproduce", "--out", "{tmp}/notes.txt"],
        "it is a file", files={"notes.txt": "notes"}),
    cli("reproduce: into another study's committed record",
        ["reproduce", "--quick", "--out", os.fspath(README.parent / "results" / "compare_modes")],
        "the committed record of the compare_modes study"),
    cli("reproduce: folder holds a user's config.json",
        ["reproduce", "--quick", "--out", "{tmp}/st"], "no study wrote",
        files={"st/config.json": "notes"}),
    cli("reproduce: folder holds a user's file but no config.json",
        ["reproduce", "--quick", "--out", "{tmp}/st"], "no study wrote",
        files={"st/notes.txt": "notes"}),
    cli("reproduce: seeds whose trees cannot fit", ["reproduce", "--seeds", "10000000",
                                                     "--out", "{tmp}/st"], "GiB"),
    cli("sweep: its table is a folder", SWEEP, "is a folder", files={"sw/sweep.csv": "folder"}),
    cli("sweep: its table is a user's file", SWEEP, "not a sweep table",
        files={"sw/sweep.csv": "notes"}),
    cli("a depth beyond any memory", ["train", "--depth", "2000"], "2**1000 bytes"),
    cli("more seeds than a run takes", ["train", "--seeds", "1000000000000"], "16,777,216"),
    # ---------------------------------------------------------- command line: several hosts
    cli("a bad value beside a coordinator that is not there",
        ["train", "--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "1",
         "--join-timeout", "1", "--depth", "-1"], "--depth -1 is invalid"),
    cli("sweep: a bad value beside a coordinator that is not there",
        ["sweep", "--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "1",
         "--join-timeout", "1", "--memory", "0"], "--memory 0 is invalid"),
    cli("coordinator without a port", ["train", "--coordinator", "nohost"], "HOST:PORT"),
    cli("coordinator on port 0", ["train", "--coordinator", "host:0"], "HOST:PORT"),
    cli("coordinator without a host", ["train", "--coordinator", ":80"], "HOST:PORT"),
    cli("processes without a coordinator", ["train", "--num-processes", "2", "--process-id",
                                            "0"], "--coordinator"),
    cli("coordinator without a process id", ["sweep", "--coordinator", "localhost:1",
                                             "--num-processes", "2"], "--process-id"),
    cli("process id out of range", ["train", "--coordinator", "localhost:1",
                                    "--num-processes", "2", "--process-id", "2"],
        "--process-id 2"),
    cli("negative process id", ["train", "--process-id", "-1"], "--process-id"),
    cli("zero processes", ["train", "--num-processes", "0"], "--num-processes"),
    cli("zero join timeout", ["train", "--join-timeout", "0"], "--join-timeout"),
    cli("join timeout not a number", ["train", "--join-timeout", "soon"], "--join-timeout"),
    cli("join timeout beyond an int32 of seconds", ["train", "--join-timeout", "3e9"],
        "at most 2147483647"),
    cli("nobody at the coordinator", ["train", "--coordinator", f"localhost:{_free_port()}",
                                      "--num-processes", "2", "--process-id", "1",
                                      "--join-timeout", "1"], "nothing answers"),
    cli("the other process never comes", ["train", "--coordinator",
                                          f"localhost:{_free_port()}", "--num-processes",
                                          "2", "--process-id", "0", "--join-timeout", "1"],
        "0 of the 1 other processes"),
    cli("coordinator host unknown", ["train", "--coordinator", "no-such-host.invalid:1234",
                                     "--num-processes", "2", "--process-id", "1",
                                     "--join-timeout", "1"], "unknown host"),
    # ------------------------------------------------------- command line: checkpoints
    cli("resume from an empty checkpoint", [*TRAIN, "--resume"], "empty",
        files={"run.npz.ckpt": "empty"}),
    cli("resume from random bytes", [*TRAIN, "--resume"], "not an .npz",
        files={"run.npz.ckpt": "random"}),
    cli("resume from a truncated checkpoint", [*TRAIN, "--resume"], "truncated or corrupt",
        files={"run.npz.ckpt": "truncated"}),
    cli("resume from a checkpoint with a flipped byte", [*TRAIN, "--resume"], "corrupt",
        files={"run.npz.ckpt": "flipped"}),
    cli("resume from a pickled npz", [*TRAIN, "--resume"], "Python objects",
        files={"run.npz.ckpt": "pickled"}),
    cli("resume from a results file", [*TRAIN, "--resume"],
        "holds the results of a finished run, not a checkpoint",
        files={"run.npz.ckpt": "results"}),
    cli("resume from a folder", [*TRAIN, "--resume"], "is a folder",
        files={"run.npz.ckpt": "folder"}),
    cli("resume another configuration", [*TRAIN[:6], "60", *TRAIN[7:], "--resume"],
        "--steps 40 there, 60 asked", files={"run.npz.ckpt": "checkpoint"}),
    cli("resume other seeds", [*TRAIN[:8], "2", *TRAIN[9:], "--resume"], "seeds [0] there",
        files={"run.npz.ckpt": "checkpoint"}),
    cli("a checkpoint left, no --resume", TRAIN, "pass --resume",
        files={"run.npz.ckpt": "checkpoint"}),
    cli("a foreign file where the checkpoint goes, no --resume", TRAIN,
        "not a checkpoint jaxshield can read", files={"run.npz.ckpt": "random"}),
    cli("train: --out holds another configuration's results", [*TRAIN[:6], "60", *TRAIN[7:]],
        "holds another run (--steps 40 there, 60 asked)", files={"run.npz": "results"}),
    cli("train: --out holds other seeds' results", [*TRAIN[:8], "2", *TRAIN[9:]],
        "seeds [0] there, [0, 1] asked", files={"run.npz": "results"}),
    cli("train: --out is a checkpoint", TRAIN, "a checkpoint", files={"run.npz": "checkpoint"}),
    cli("train: --out's checkpoint path holds a finished run's results", [*TRAIN, "--force"],
        "holds the results of a finished run", files={"run.npz.ckpt": "results"}),
    cli("sweep: resume a point from a corrupt checkpoint", [*SWEEP, "--resume"], "corrupt",
        files={f"{POINT}.ckpt.npz": "flipped"}),
    cli("sweep: a point's checkpoint left, no --resume", SWEEP, "pass --resume",
        files={f"{POINT}.ckpt.npz": "checkpoint"}),
    cli("sweep: a stored point of another configuration", [*SWEEP[:8], "60", *SWEEP[9:]],
        "holds another run (--steps 40 there, 60 asked)", files={f"{POINT}.npz": "results"}),
    cli("sweep: a corrupt stored point", SWEEP, "truncated or corrupt",
        files={f"{POINT}.npz": "truncated-results"}),
    cli("sweep: a stored point that is a folder", SWEEP, "is a folder",
        files={f"{POINT}.npz": "folder"}),
    # ----------------------------------------------------------------------- Config
    api("a dict instead of fields", lambda tmp: js.Config({"shield": "none"}), TypeError,
        "Config(**fields)"),
    api("negative depth", lambda tmp: js.Config(depth=-1), ValueError, "Config.depth=-1"),
    api("depth as text", lambda tmp: js.Config(depth="4"), ValueError, "must be an int"),
    api("fractional depth", lambda tmp: js.Config(depth=2.5), ValueError, "must be an int"),
    api("unknown shield", lambda tmp: js.Config(shield="magic"), ValueError, "'backtrack'"),
    api("thresh above memory", lambda tmp: js.Config(memory=4, thresh=5), ValueError,
        "<= memory (4)"),
    api("hidden as one int", lambda tmp: js.Config(hidden=36), ValueError, "Config.hidden"),
    api("hidden as text", lambda tmp: js.Config(hidden="36"), ValueError, "Config.hidden"),
    api("negative learning rate", lambda tmp: js.Config(lr=-1.0), ValueError, "Config.lr"),
    api("NaN learning rate", lambda tmp: js.Config(lr=math.nan), ValueError, "finite"),
    api("discount above 1", lambda tmp: js.Config(gamma=1.5), ValueError, "Config.gamma"),
    api("unsafe set as text", lambda tmp: js.Config(unsafe="a box"), ValueError,
        "Config.unsafe"),
    api("unsafe boxes of the wrong width",
        lambda tmp: js.Config(unsafe=js.Boxes(low=jnp.zeros((1, 3)), high=jnp.ones((1, 3)))),
        ValueError, "width 4"),
    api("NaN index out of range", lambda tmp: js.Config(nan_index=4), ValueError, "nan_index"),
    api("too many regions", lambda tmp: js.Config(invalid_regions=65), ValueError, "[0, 64]"),
    api("zero steps", lambda tmp: js.Config(total_steps=0), ValueError, "total_steps"),
    api("unknown environment", lambda tmp: js.Config(env_id="Pong-v0"), ValueError, "env_id"),
    api("unknown field", lambda tmp: js.Config(bogus=1), TypeError, "bogus"),
    api("batch above buffer", lambda tmp: js.Config(batch_size=20, buffer_size=10), ValueError,
        "<= buffer_size"),
    api("zero Adam epsilon", lambda tmp: js.Config(adam_eps=0.0), ValueError,
        "Config.adam_eps=0.0"),
    api("zero clipping norm", lambda tmp: js.Config(max_grad_norm=0.0), ValueError,
        "Config.max_grad_norm=0.0"),
    api("a learning rate beyond any float", lambda tmp: js.Config(lr=10**400), ValueError,
        "finite"),
    api("a failure reward beyond float32", lambda tmp: js.Config(fail_reward=1e39),
        ValueError, "Config.fail_reward=1e+39 is invalid: must be finite in float32"),
    api("gradient steps as text", lambda tmp: js.Config(preset="paper", gradient_steps="3"),
        ValueError, "Config.gradient_steps='3'"),
    api("a history beyond int32", lambda tmp: js.Config(memory=3_000_000_000), ValueError,
        "Config.memory"),
    api("fixed boxes batched like random ones",
        lambda tmp: js.Config(unsafe=js.Boxes(low=np.zeros((2, 1, 4)), high=np.ones((2, 1, 4)))),
        ValueError, "[K, obs_dim]"),
    api("fixed boxes of no arrays",
        lambda tmp: js.Config(unsafe=js.Boxes(low=None, high=None)), ValueError,
        "[K, obs_dim]"),
    # --------------------------------------------------------------------------- run
    api("run: a dict as the configuration", lambda tmp: js.run({"shield": "none"}, 1),
        TypeError, "cfg="),
    api("run: no configuration", lambda tmp: js.run(None, 1), TypeError, "cfg="),
    api("run: zero seeds", lambda tmp: js.run(CFG, 0), ValueError, "seeds=0"),
    api("run: a repeated seed", lambda tmp: js.run(CFG, [2, 2]), ValueError, "distinct"),
    api("run: a repeated seed among many", lambda tmp: js.run(CFG, [*range(100_000), 7]),
        ValueError, "(seed 7 is given 2 times)"),
    api("run: seeds as a 2-D array", lambda tmp: js.run(CFG, np.array([[0, 1], [2, 3]])),
        ValueError, "seeds=array([[0, 1], [2, 3]]) is invalid"),
    api("run: a label that is not text", lambda tmp: js.run(CFG, 1, label=3), ValueError,
        "label=3 is invalid"),
    api("run: fractional seeds", lambda tmp: js.run(CFG, 2.5), ValueError, "seeds=2.5"),
    api("run: seeds as text", lambda tmp: js.run(CFG, "ab"), ValueError, "seeds='ab'"),
    api("run: a negative seed", lambda tmp: js.run(CFG, [-1]), ValueError, "seeds=[-1]"),
    api("run: zero chunk", lambda tmp: js.run(CFG, 1, chunk_steps=0), ValueError,
        "chunk_steps"),
    api("run: devices as text", lambda tmp: js.run(CFG, 1, devices="cpu"), ValueError,
        "devices="),
    api("run: resume without a checkpoint", lambda tmp: js.run(CFG, 1, resume=True),
        ValueError, "nothing to resume"),
    api("run: progress as text", lambda tmp: js.run(CFG, 1, progress="yes"), ValueError,
        "progress="),
    api("run: checkpoint is a folder", lambda tmp: js.run(CFG, 1, checkpoint=tmp / "folder"),
        ValueError, "is a folder", files={"folder": "folder"}),
    api("run: checkpoint is a finished run's results",
        lambda tmp: js.run(CFG, 1, checkpoint=tmp / "r.npz"), ValueError,
        "holds the results of a finished run", files={"r.npz": "results"}),
    api("run: checkpoint through a file and back out",
        lambda tmp: js.run(CFG, 1, checkpoint=tmp / "notes.txt" / ".." / "c.npz"),
        ValueError, "Not a directory", files={"notes.txt": "notes"}),
    api("run: resume from random bytes",
        lambda tmp: js.run(CFG, 1, checkpoint=tmp / "c.npz", resume=True), ValueError,
        "jaxshield did not write", files={"c.npz": "random"}),
    api("run: checkpoint is an empty path", lambda tmp: js.run(CFG, 1, checkpoint=""),
        ValueError, "names no file"),
    api("run: checkpoint names a folder to be", lambda tmp: js.run(
        CFG, 1, checkpoint=os.fspath(tmp / "ck") + os.sep), ValueError, "names no file"),
    api("run: checkpoint is a user's file",
        lambda tmp: js.run(CFG, 1, checkpoint=tmp / "notes.txt"), ValueError,
        "a file jaxshield did not write", files={"notes.txt": "notes"}),
    api("run: an interrupted run's checkpoint, neither resumed nor restarted",
        lambda tmp: js.run(CFG, 1, checkpoint=tmp / "c.npz"), ValueError,
        "pass resume=True to continue it or restart=True", files={"c.npz": "checkpoint"}),
    api("run: resume and restart together", lambda tmp: js.run(
        CFG, 1, checkpoint=tmp / "c.npz", resume=True, restart=True), ValueError, "together"),
    api("run: restart as text", lambda tmp: js.run(CFG, 1, restart="yes"), ValueError,
        "restart="),
    api("Results.save: an empty path", lambda tmp: js.load(tmp / "r.npz").save(""),
        ValueError, "names no file", files={"r.npz": "results"}),
    api("Results.save: a folder", lambda tmp: js.load(tmp / "r.npz").save(tmp / "folder"),
        ValueError, "is a folder", files={"r.npz": "results", "folder": "folder"}),
    api("Results.save: a number", lambda tmp: js.load(tmp / "r.npz").save(3), ValueError,
        "path=3", files={"r.npz": "results"}),
    api("Results.save: overwrite as text",
        lambda tmp: js.load(tmp / "r.npz").save(tmp / "r.npz", overwrite="yes"), ValueError,
        "overwrite='yes' is invalid", files={"r.npz": "results"}),
    api("run: a tree that cannot fit", lambda tmp: js.run(js.Config(depth=40), 1),
        ValueError, "GiB"),
    api("run: a replay that cannot fit",
        lambda tmp: js.run(js.Config(buffer_size=2_000_000_000), 1), ValueError,
        "buffer_size=2000000000"),
    api("run: networks that cannot fit for their seeds",
        lambda tmp: js.run(js.Config(hidden=(100_000, 100_000)), 8), ValueError,
        "fewer seeds"),
    api("run: more seeds than a run takes", lambda tmp: js.run(CFG, 10**12), ValueError,
        "at most"),
    api("run: a checkpoint that is no path", lambda tmp: js.run(CFG, 1, checkpoint=3),
        TypeError, "checkpoint=3"),
    api("make_train: a dict", lambda tmp: js.make_train({"shield": "none"}), TypeError,
        "cfg="),
    api("make_train: nothing", lambda tmp: js.make_train(None), TypeError, "cfg="),
    # -------------------------------------------------------------------------- load
    api("load: random bytes", lambda tmp: js.load(tmp / "r.npz"), ValueError, "not an .npz",
        files={"r.npz": "random"}),
    api("load: an empty file", lambda tmp: js.load(tmp / "r.npz"), ValueError, "empty",
        files={"r.npz": "empty"}),
    api("load: a truncated results file", lambda tmp: js.load(tmp / "r.npz"), ValueError,
        "truncated or corrupt", files={"r.npz": "truncated-results"}),
    api("load: a pickled npz", lambda tmp: js.load(tmp / "r.npz"), ValueError,
        "Python objects", files={"r.npz": "pickled"}),
    api("load: someone else's npz", lambda tmp: js.load(tmp / "r.npz"), ValueError,
        "no metadata", files={"r.npz": "foreign"}),
    api("load: a checkpoint", lambda tmp: js.load(tmp / "r.npz"), ValueError, "missing",
        files={"r.npz": "checkpoint"}),
    api("load: a text file", lambda tmp: js.load(tmp / "notes.txt"), ValueError,
        "not an .npz", files={"notes.txt": "notes"}),
    api("load: a folder", lambda tmp: js.load(tmp / "folder"), ValueError, "is a folder",
        files={"folder": "folder"}),
    api("load: a named pipe", lambda tmp: js.load(tmp / "p.npz"), ValueError,
        "not a regular file", files={"p.npz": "fifo"}),
    api("load: no file", lambda tmp: js.load(tmp / "missing.npz"), FileNotFoundError,
        "does not exist"),
    api("load: not a path", lambda tmp: js.load(None), TypeError, "give a file path"),
    api("restore: a truncated checkpoint",
        lambda tmp: ckpt.restore(os.fspath(tmp / "c.npz"), {}), ValueError,
        "truncated or corrupt", files={"c.npz": "truncated"}),
    api("restore: a flipped byte", lambda tmp: ckpt.restore(os.fspath(tmp / "c.npz"), {}),
        ValueError, "corrupt", files={"c.npz": "flipped"}),
    # ------------------------------------------------------------------- unsafe sets
    api("Boxes: 1-D lists", lambda tmp: js.Boxes(low=[0, 0, 0, 0], high=[1, 1, 1, 1]),
        ValueError, "2-D"),
    api("Boxes: ragged lists", lambda tmp: js.Boxes(low=[[0, 0], [0]], high=[[1, 1], [1]]),
        TypeError, "rectangular"),
    api("Boxes: strings", lambda tmp: js.Boxes(low="abc", high="def"), TypeError, "string"),
    api("Boxes: strings in lists", lambda tmp: js.Boxes(low=[["a", "b"]], high=[[1, 2]]),
        TypeError, "rectangular"),
    api("Boxes: an array of strings",
        lambda tmp: js.Boxes(low=np.array([["a"]]), high=np.array([["b"]])), TypeError,
        "real numbers"),
    api("Boxes: complex bounds",
        lambda tmp: js.Boxes(low=np.zeros((1, 2), complex), high=np.ones((1, 2), complex)),
        TypeError, "real numbers"),
    api("Boxes: shapes differ", lambda tmp: js.Boxes(low=[[0, 0]], high=jnp.ones((1, 3))),
        ValueError, "same shape"),
    api("Boxes: low above high", lambda tmp: js.Boxes(low=[[2.0, 0]], high=[[1.0, 1]]),
        ValueError, "low > high"),
    api("Boxes: NaN bound", lambda tmp: js.Boxes(low=[[math.nan]], high=[[1.0]]), ValueError,
        "NaN"),
    api("union: text", lambda tmp: js.union("x"), TypeError, "not an unsafe set"),
    api("Predicate: not a function", lambda tmp: js.Predicate(fn=3), TypeError, "fn"),
    api("admissible: a union in a union of narrow boxes", lambda tmp: js.admissible(
        *js.make_env("CartPole-v1"), _root(),
        js.Union(sets=(js.Union(sets=(js.Boxes(low=[[0.0] * 3], high=[[1.0] * 3]),)),)), 2),
        ValueError, "width 4"),
    api("admissible: a depth beyond any memory",
        lambda tmp: js.admissible(*js.make_env("CartPole-v1"), _root(), None, 10**6),
        ValueError, "2**1000 bytes"),
    api("union: a number", lambda tmp: js.union(1), TypeError, "not an unsafe set"),
    api("union: box sets of two widths",
        lambda tmp: js.union(js.Boxes.empty(4), js.Boxes.empty(2)), ValueError, "obs_dim"),
    api("random_boxes: negative k", boxes(k=-1), ValueError, "k must be >= 0"),
    api("random_boxes: more boxes than memory holds", boxes(k=10**12), ValueError,
        "k=1000000000000 is invalid"),
    api("an empty box set of negative dimension", lambda tmp: js.Boxes.empty(-1),
        ValueError, "Boxes.empty: obs_dim=-1"),
    api("an empty box set of fractional dimension", lambda tmp: js.Boxes.empty(2.5),
        ValueError, "Boxes.empty: obs_dim=2.5"),
    api("random_boxes: fractional k", boxes(k=2.5), TypeError, "k must be an int"),
    api("random_boxes: an int for a key", boxes(key=0), TypeError, "PRNG key"),
    api("random_boxes: lengths differ", boxes(obs_high=jnp.ones(3)), ValueError,
        "same length"),
    api("random_boxes: nothing bounded", boxes(bounded=jnp.array([False, False])), ValueError,
        "bounded"),
    api("random_boxes: min width above max", boxes(min_width=0.5 * ONES2), ValueError,
        "min_width must be <= max_width"),
    api("random_boxes: text for an array", boxes(obs_low="a"), TypeError, "obs_low"),
    api("random_boxes: a 2-D range", boxes(obs_low=-jnp.ones((2, 2))), ValueError, "1-D"),
    api("random_boxes: an infinite bounded range", boxes(obs_high=jnp.array([1.0, jnp.inf])),
        ValueError, "finite"),
    api("make_env: unknown environment", lambda tmp: js.make_env("Pong-v0"), ValueError,
        "Pong-v0"),
    # ------------------------------------------------- the look-ahead and its pieces
    api("admissible: a batch of roots without vmap", lambda tmp: js.admissible(
        *js.make_env("CartPole-v1"), _roots(3), None, 2), ValueError, "a batch of roots"),
    api("admissible: another environment's parameters", lambda tmp: js.admissible(
        js.make_env("CartPole-v1")[0], js.make_env("MountainCar-v0")[1], _root(), None, 2),
        TypeError, "params of type"),
    api("admissible: no parameters", lambda tmp: js.admissible(
        js.make_env("CartPole-v1")[0], None, _root(), None, 2), TypeError, "params of type"),
    api("admissible: a traced depth", lambda tmp: jax.jit(lambda d: js.admissible(
        *js.make_env("CartPole-v1"), _root(), None, d))(2), ValueError, "static Python int"),
    api("admissible: a predicate of a vector", lambda tmp: js.admissible(
        *js.make_env("CartPole-v1"), _root(), js.Predicate(lambda o: jnp.abs(o) > 1), 2),
        ValueError, "must return one bool"),
    api("admissible: a predicate of a number", lambda tmp: js.admissible(
        *js.make_env("CartPole-v1"), _root(), js.Predicate(lambda o: o[2] - 1.0), 2),
        ValueError, "got float32[]"),
    api("Config: a predicate of a vector", lambda tmp: js.Config(
        unsafe=js.Predicate(lambda o: jnp.abs(o) > 1), invalid_regions=0), ValueError,
        "Config.unsafe"),
    api("Union: None among the sets", lambda tmp: js.Union(sets=(None, js.NonFinite())),
        TypeError, "not an unsafe set"),
    api("is_unsafe: observations of another width", lambda tmp: js.is_unsafe(
        js.Boxes(low=[[0.0] * 4], high=[[1.0] * 4]), jnp.zeros(5)), ValueError,
        "cannot test observations of shape (5,)"),
    api("invalid_observation: an index past the observation", lambda tmp:
        js.invalid_observation(jnp.zeros(4), js.NonFinite(), 4), ValueError, "index=4"),
    api("tree_steps: a negative depth", lambda tmp: js.tree_steps(2, -3), ValueError,
        "depth=-3"),
    api("ring: more capacity than memory holds",
        lambda tmp: js.ring.init(jnp.zeros(2), 10**12), ValueError,
        "capacity=1000000000000 is invalid"),
    api("leaf actions of a tree beyond memory", lambda tmp: js.leaf_actions(2, 40),
        ValueError, "depth=40 is invalid"),
    api("ring: a bool capacity", lambda tmp: js.ring.init(jnp.zeros(2), True), ValueError,
        "capacity=True"),
    api("backtrack: a threshold of 0", lambda tmp: js.backtrack(
        KEY, js.ring.init(jnp.zeros(2), 4), js.ring.init(jnp.zeros(2), 4), 0, -1.0),
        ValueError, "thresh=0"),
    api("decide: a list for the mask", lambda tmp: js.decide(
        "backtrack", KEY, jnp.zeros(2), [True, False], jnp.zeros(2, bool), 0.1,
        jnp.ones((), bool)), ValueError, "admissible of shape"),
    api("decide: a list for the mode", lambda tmp: js.decide(
        ["mask"], KEY, jnp.zeros(2), jnp.ones(2, bool), jnp.zeros(2, bool), 0.1,
        jnp.ones((), bool)), ValueError, "shield mode ['mask'] unknown"),
    api("union: box sets batched and not", lambda tmp: js.union(
        js.Boxes.empty(4), js.Boxes(low=jnp.zeros((3, 1, 4)), high=jnp.ones((3, 1, 4)))),
        ValueError, "leading (batch) axes"),
    api("make_train: a seed for a key", lambda tmp: js.make_train(CFG)(0), ValueError,
        "one PRNG key"),
    api("estimate: decisions done below 0", lambda tmp: js.results.estimate(CFG, 1, done=-100),
        ValueError, "done=-100"),
]


# ------------------------------------------------------------------- the files entries use


def _interrupted_checkpoint(path: Path) -> None:
    """A real checkpoint of ``CKPT_CFG`` (1 seed), left by a run stopped after its first
    chunk."""
    save = ckpt.save

    def save_then_stop(*args, **kwargs):
        save(*args, **kwargs)
        raise KeyboardInterrupt

    with mock.patch.object(ckpt, "save", save_then_stop), \
            contextlib.suppress(KeyboardInterrupt):
        js.run(CKPT_CFG, 1, chunk_steps=20, checkpoint=path, progress=False)
    assert path.exists()


def flip_byte(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]


def make_sources(folder: Path) -> dict[str, Path]:
    """Every kind of file an entry may ask for, made once: ``kind -> path``."""
    from jaxshield.results import summarise
    from jaxshield.runner import STEP_FIELDS

    folder.mkdir(parents=True, exist_ok=True)
    src = {k: folder / k for k in ("notes", "empty", "random", "pickled", "foreign",
                                   "checkpoint", "truncated", "flipped", "results",
                                   "truncated-results", "study-config")}
    src["notes"].write_text("my notes\n")
    src["study-config"].write_text('{"cases": {}, "machine": {"cpus": 2}, "settings": {}}')
    src["empty"].write_bytes(b"")
    src["random"].write_bytes(np.random.default_rng(0).bytes(512))
    with open(src["pickled"], "wb") as f:  # our layout, but with a Python object inside
        np.savez(f, __meta__=np.array('{"config": {}}'), a=np.array([{"x": 1}], dtype=object))
    with open(src["foreign"], "wb") as f:
        np.savez(f, a=np.ones(3))
    _interrupted_checkpoint(src["checkpoint"])
    data = src["checkpoint"].read_bytes()
    src["truncated"].write_bytes(data[: len(data) // 2])
    src["flipped"].write_bytes(flip_byte(data, len(data) // 2))
    steps = {k: np.zeros((1, CKPT_CFG.total_steps), dt) for k, dt in STEP_FIELDS.items()}
    summarise(CKPT_CFG.to_dict(), np.array([0]), steps, 1.0, 0.0, 1.0).save(src["results"])
    src["truncated-results"].write_bytes(src["results"].read_bytes()[:300])
    return src


def place(entry: Bad, tmp: Path, sources: dict[str, Path]) -> None:
    """Put the files ``entry`` asks for in ``tmp``."""
    for name, kind in entry.files.items():
        dest = tmp / name
        dest.parent.mkdir(parents=True, exist_ok=True)
        if kind == "folder":
            dest.mkdir()
        elif kind == "fifo":  # a named pipe: opened, it would wait for a writer
            os.mkfifo(dest)
        elif kind == "dangling-link":
            dest.symlink_to(tmp / "nowhere")
        else:
            shutil.copyfile(sources[kind], dest)


# ------------------------------------------------------------------------ the check


def _tripwire(*args, **kwargs):
    raise AssertionError("reached a compilation or jax.distributed: not checked up front")


def outcome(entry: Bad, tmp: Path, sources: dict[str, Path]) -> str | None:
    """None when ``entry`` ends as it must (module doc), else what went wrong."""
    place(entry, tmp, sources)
    err, out = io.StringIO(), io.StringIO()
    with mock.patch("jaxshield.results._start", _tripwire), \
            mock.patch("jax.distributed.initialize", _tripwire):
        if entry.argv is not None:
            argv = [a.replace("{tmp}", os.fspath(tmp)) for a in entry.argv]
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                    code = main(argv)
            except BaseException as e:  # noqa: BLE001 - any escape is the failure reported
                return f"raised {type(e).__name__}: {e}"
            text = err.getvalue()
            if code != 2:
                return f"exit status {code}, stderr {text!r}"
            if not text.endswith("\n") or text.count("\n") != 1:
                return f"not one line on stderr: {text!r}"
        else:
            try:
                with contextlib.redirect_stderr(err):
                    entry.call(tmp)
            except entry.error as e:
                text = str(e)
            except BaseException as e:  # noqa: BLE001
                return f"raised {type(e).__name__} (not {entry.error.__name__}): {e}"
            else:
                return f"no error (expected {entry.error.__name__})"
            if "\n" in text.strip():
                return f"not one line: {text!r}"
    if "Traceback" in text or "allow_pickle" in text:
        return f"a traceback or a suggestion to unpickle: {text!r}"
    if entry.needle not in text:
        return f"{entry.needle!r} not in {text!r}"
    return None


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    return make_sources(tmp_path_factory.mktemp("sources"))


def entry_id(e: Bad) -> str:
    return f"{'cli' if e.argv is not None else 'python'}: {e.name}"


@pytest.mark.parametrize("entry", TABLE, ids=[entry_id(e) for e in TABLE])
def test_bad_input_ends_in_one_line(entry, sources, tmp_path):
    problem = outcome(entry, tmp_path, sources)
    assert problem is None, problem


def test_the_table_is_large_and_names_are_unique():
    assert len(TABLE) >= 60
    assert sum(e.argv is not None for e in TABLE) >= 30
    assert sum(e.call is not None for e in TABLE) >= 30
    assert len({entry_id(e) for e in TABLE}) == len(TABLE)


def test_readme_states_the_count():
    text = " ".join(README.read_text().split()).lower()  # as wrapped, any case
    n = len(TABLE)
    assert f"{n} bad inputs" in text and f"all {n} end in a one-line error" in text


def test_good_inputs_beside_the_bad_ones(sources, tmp_path):
    """What the table refuses has a working form: boxes from nested lists, the
    checkpoint the corrupt ones came from resumes."""
    b = js.Boxes(low=[[-jnp.inf, -jnp.inf, 0.1, -jnp.inf]], high=[[jnp.inf] * 4])
    assert b.low.dtype == jnp.float32 and b.num_boxes == 1
    assert bool(jax.jit(b.contains)(jnp.array([0.0, 0.0, 0.2, 0.0])))
    js.Config(unsafe=b)
    assert js.random_boxes(KEY, 2, [-1, -1], [1, 1], [-0.1, -0.1], [0.1, 0.1], [True, True],
                           [0.2, 0.2], [0.4, 0.4]).low.shape == (2, 2)
    (tmp_path / "run.npz.ckpt").write_bytes(sources["checkpoint"].read_bytes())
    argv = [a.replace("{tmp}", os.fspath(tmp_path)) for a in TRAIN]
    assert main([*argv, "--resume"]) == 0
    resumed = js.load(tmp_path / "run.npz")
    whole = js.run(CKPT_CFG, 1, progress=False)
    np.testing.assert_array_equal(resumed.episode_returns, whole.episode_returns)


if __name__ == "__main__":  # the README's numbers
    with tempfile.TemporaryDirectory() as d:
        made = make_sources(Path(d) / "sources")
        failed = []
        for i, e in enumerate(TABLE):
            where = Path(d) / f"entry{i}"
            where.mkdir()
            if (why := outcome(e, where, made)) is not None:
                failed.append(f"  {entry_id(e)}: {why}")
        cli_n = sum(e.argv is not None for e in TABLE)
        print(f"{len(TABLE)} bad inputs ({cli_n} on the command line, {len(TABLE) - cli_n} "
              f"from Python): {len(TABLE) - len(failed)} end in a one-line error")
        print("\n".join(failed))
        sys.exit(1 if failed else 0)


def test_numpy_scalars_are_the_numbers_they_hold():
    """A field, a depth or a seed count from a NumPy array is taken as the Python number
    (a sweep over ``np.arange`` depths works), and the config is the same one."""
    cfg = js.Config(depth=np.int64(3), lr=np.float32(0.5), double=np.bool_(True))
    assert cfg == js.Config(depth=3, lr=float(np.float32(0.5)), double=True)
    assert type(cfg.depth) is int and type(cfg.lr) is float and type(cfg.double) is bool
    env, params = js.make_env("CartPole-v1")
    root = _root()
    assert js.admissible(env, params, root, None, np.int64(2)).tolist() == \
        js.admissible(env, params, root, None, 2).tolist()
    # Every other size too: a network's widths, a capacity, a count, a chunk, a depth.
    hidden = js.Config(hidden=(np.int64(64), 32))
    assert hidden == js.Config(hidden=(64, 32)) and all(type(w) is int for w in hidden.hidden)
    # A list of widths is the tuple (a config is hashable), a JAX scalar the number.
    listed = js.Config(hidden=[64, 32])
    assert listed == hidden and listed.hidden == (64, 32) and hash(listed) == hash(hidden)
    from_jax = js.Config(depth=jnp.int32(3), lr=jnp.float32(0.5), double=jnp.bool_(True))
    assert from_jax == cfg and type(from_jax.depth) is int and type(from_jax.lr) is float
    assert js.ring.init(jnp.zeros(2), np.int64(8)).capacity == 8
    assert js.ring.distinct_indices(KEY, 5, np.int64(3)).shape == (3,)
    assert js.tree_steps(2, np.int64(3)) == 14
    from jaxshield.progress import chunk_length

    assert chunk_length(np.int64(2), 10) == 2
    planted = js.canopy.plant(env, params, root, None, np.int64(2))
    for a, b in zip(jax.tree.leaves(planted),
                    jax.tree.leaves(js.canopy.plant(env, params, root, None, 2)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_root_alone_is_the_only_path_at_depth_0():
    """``leaf_actions`` at depth 0: one path, of no actions (it raised)."""
    assert js.leaf_actions(2, 0).shape == (1, 0)
    assert js.leaf_actions(2, 2).tolist() == [[0, 0], [1, 0], [0, 1], [1, 1]]
