"""Ctrl-C in the package's programs (jaxshield.interrupts): heeded where Python would drop
it, one line, exit status 130, no teardown after an interrupt. Each case runs in a
process of its own, as a program does."""

import os
import subprocess
import sys
import textwrap

import pytest

from jaxshield.interrupts import INTERRUPTED

# A program's Ctrl-C as a terminal gives it: a test suite started in the background
# (``cmd &`` in a script) passes its children SIGINT ignored, and Python then neither
# raises KeyboardInterrupt nor delivers one again (``_thread.interrupt_main``).
_AS_IN_A_TERMINAL = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler)"


def _python(*parts: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the program made of ``parts`` (each dedented) in a fresh Python, SIGINT
    handled as in a terminal whatever this process inherited."""
    code = "\n".join(textwrap.dedent(part) for part in (_AS_IN_A_TERMINAL, *parts))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=timeout)


# A gc callback that raises KeyboardInterrupt once, at its ``n``-th call, as a Ctrl-C
# landing in JAX's own gc callback does; Python prints it as "Exception ignored" and
# drops it.
_INTERRUPT_IN_GC = """
import gc
calls = []
def interrupt_in_gc(phase, info):
    calls.append(phase)
    if len(calls) == {n}:
        raise KeyboardInterrupt
gc.callbacks.append(interrupt_in_gc)
"""


@pytest.mark.parametrize("again_s", [None, 0.0])
def test_interrupt_dropped_in_a_gc_callback_is_delivered_again(again_s):
    """Delivered again a moment later, or at once (``again_s = 0``: as on a machine so
    busy that the hook is still running when the moment has passed, where it used to be
    dropped a second time, and the program went on)."""
    delay = "" if again_s is None else f"jaxshield.interrupts._AGAIN_S = {again_s}"
    out = _python(f"""
        import gc, time
        import jaxshield  # installs the hook
        import jaxshield.interrupts
        {delay}
    """, _INTERRUPT_IN_GC.format(n=1), """
        try:
            gc.collect()
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                pass
            print("went on")
        except KeyboardInterrupt:
            print("stopped")
    """, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["stopped"]
    assert "Exception ignored" not in out.stderr  # dropped once, silently, then heeded


def test_other_unraisable_exceptions_are_still_reported():
    out = _python("""
        import gc
        import jaxshield
        def broken(phase, info):
            raise RuntimeError("a broken callback")
        gc.callbacks.append(broken)
        gc.collect()
        gc.callbacks.remove(broken)
        print("done")
    """, timeout=120)
    assert out.returncode == 0 and out.stdout.split() == ["done"]
    assert "RuntimeError: a broken callback" in out.stderr


@pytest.mark.parametrize("n", [1, 700])
def test_train_interrupted_in_a_gc_callback_ends_in_one_line(tmp_path, n):
    """The n-th garbage collection of a real ``jaxshield train`` is interrupted (n = 1:
    while it parses its arguments; n = 700: while it traces its programs, of about 1,100
    collections in all): the run stops with the command's one line and 130 (it used to
    go on to its end and exit 0), and writes no results."""
    out_file = tmp_path / "run.npz"
    out = _python("""
        import sys
        import jaxshield.cli as cli
    """, _INTERRUPT_IN_GC.format(n=n), f"""
        sys.argv = ["jaxshield", "train", "--depth", "2", "--steps", "400", "--seeds", "2",
                    "--chunk", "100", "--quiet", "--out", {str(out_file)!r}]
        cli.entry()
    """)
    assert out.returncode == INTERRUPTED, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxshield: interrupted"), out.stderr
    assert not out_file.exists()


# A Ctrl-C while JAX loads: the import of ``jax`` raises KeyboardInterrupt.
_INTERRUPT_WHILE_JAX_LOADS = """
import sys
class CtrlC:
    def find_spec(self, name, path=None, target=None):
        if name == "jax":
            raise KeyboardInterrupt
sys.meta_path.insert(0, CtrlC())
"""

_EXPERIMENTS = os.path.join(os.path.dirname(__file__), os.pardir, "experiments")


@pytest.mark.parametrize("program, line", [
    ("from jaxshield.__main__ import entry\nsys.argv = ['jaxshield', 'bench', '--quick']\n"
     "entry()", "jaxshield: interrupted"),
    (f"import runpy\nsys.argv = ['compare_modes.py', '--quick']\n"
     f"runpy.run_path({os.path.join(_EXPERIMENTS, 'compare_modes.py')!r}, "
     "run_name='__main__')", "compare_modes: interrupted"),
    (f"import runpy\nsys.argv = ['reproduce_paper.py', '--quick']\n"
     f"runpy.run_path({os.path.join(_EXPERIMENTS, 'reproduce_paper.py')!r}, "
     "run_name='__main__')", "reproduce_paper: interrupted"),
])
def test_a_ctrl_c_while_a_program_loads_is_one_line(program, line):
    """The scripts load JAX (seconds) inside ``interrupts.loading``, and the
    ``jaxshield`` command where its command runs: a Ctrl-C then is the program's one
    line and 130, where it was a traceback (the package's own import loads no JAX)."""
    out = _python(_INTERRUPT_WHILE_JAX_LOADS, program, timeout=120)
    assert out.returncode == INTERRUPTED, out.stderr
    assert out.stderr.splitlines() == [line], out.stderr


def test_the_package_loads_its_names_when_first_used():
    """``import jaxshield`` loads neither JAX nor the package's modules beyond
    ``interrupts`` and ``rounding`` (whose ISA cap is set); every public name is there
    when used, the same object as in its module, and listed by ``dir``."""
    out = _python("""
        import os, sys
        import jaxshield
        print("jax" in sys.modules, "jaxshield.config" in sys.modules,
              "--xla_cpu_max_isa" in os.environ.get("XLA_FLAGS", ""))
        from jaxshield import *  # noqa: F403
        import jaxshield.config, jaxshield.results, jaxshield.canopy
        print(jaxshield.Config is jaxshield.config.Config, jaxshield.run is
              jaxshield.results.run, jaxshield.canopy is sys.modules["jaxshield.canopy"])
        print(set(jaxshield.__all__) <= set(dir(jaxshield)),
              all(n in globals() for n in jaxshield.__all__))
        try:
            jaxshield.no_such_name
        except AttributeError as e:
            print("no_such_name" in str(e))
    """, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "True", "True", "True", "True",
                                  "True", "True", "True"], out.stdout


def test_the_command_line_shows_its_options_and_refuses_a_mistake_without_jax():
    """``jaxshield --help`` and a mistake in an option took about 2.5 s, JAX loaded by
    the command line's own import (its defaults were a built ``Config``); they need only
    the package's names now (:mod:`jaxshield.catalog`). The options and their defaults
    are ``Config``'s, and a command that runs loads JAX."""
    out = _python("""
        import contextlib, io, sys
        from jaxshield import cli
        with contextlib.redirect_stdout(io.StringIO()) as text:
            try:
                cli.main(["train", "--help"])
            except SystemExit as e:
                print(e.code, file=sys.stderr)
        print("--env {CartPole-v1,Acrobot-v1,MountainCar-v0}" in text.getvalue())
        print(cli.main(["train", "--seeds", "0"]), cli.main(["bench", "--out", "x.txt"]))
        args = cli.parser().parse_args(["train"])
        print(args.preset, args.env_id, args.shield, args.depth, args.steps, args.regions)
        print("jax" in sys.modules, "jaxshield.envs" in sys.modules)
        from jaxshield.config import Config
        c = Config()
        print(c.preset, c.env_id, c.shield, c.depth, c.total_steps, c.invalid_regions)
        print("jax" in sys.modules)
    """, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "2", "2", "paper", "CartPole-v1", "backtrack", "4",
                                  "20000", "1", "False", "False", "paper", "CartPole-v1",
                                  "backtrack", "4", "20000", "1", "True"], out.stdout
    assert out.stderr.splitlines()[0] == "0", out.stderr


def test_an_interrupted_program_exits_without_teardown():
    out = _python("""
        import atexit
        from jaxshield.interrupts import run_program
        atexit.register(print, "teardown")
        run_program(lambda: 130)
    """, timeout=120)
    assert out.returncode == INTERRUPTED and "teardown" not in out.stdout


def test_a_program_that_ends_otherwise_tears_down_and_keeps_its_status():
    out = _python("""
        import atexit
        from jaxshield.interrupts import run_program
        atexit.register(print, "teardown")
        run_program(lambda code: code, 3)
    """, timeout=120)
    assert out.returncode == 3 and out.stdout.split() == ["teardown"]


def test_an_interrupt_main_does_not_catch_is_one_line():
    out = _python("""
        from jaxshield.interrupts import run_program
        def main():
            raise KeyboardInterrupt
        run_program(main, prog="study")
    """, timeout=120)
    assert out.returncode == INTERRUPTED
    assert out.stderr.splitlines() == ["study: interrupted"]


@pytest.mark.parametrize("script, module", [("bench_lookahead", "lookahead"),
                                            ("bench_train", "training")])
def test_a_benchmark_script_interrupted_at_work_is_one_line(tmp_path, script, module):
    """A Ctrl-C while a benchmark script works (its ``--out`` checked, its measurements
    started) ends it with one line and 130, not a traceback, and writes no report."""
    out_file = tmp_path / "bench.json"
    path = os.path.join(os.path.dirname(__file__), os.pardir, "experiments", f"{script}.py")
    out = _python(f"""
        import runpy, sys
        import jaxshield.bench.{module} as bench
        def measuring(args):
            raise KeyboardInterrupt
        bench._run = measuring
        sys.argv = [{path!r}, "--out", {str(out_file)!r}]
        runpy.run_path(sys.argv[0], run_name="__main__")
    """)
    assert out.returncode == INTERRUPTED, out.stderr
    assert out.stderr.splitlines() == [f"{script}: interrupted"]
    assert not out_file.exists()


@pytest.mark.parametrize("handler", ["default_int_handler", "SIG_DFL", "SIG_IGN"])
def test_a_ctrl_c_held_back_is_delivered_as_it_would_have_been(handler):
    """``deferred``: a Ctrl-C in its body comes after the body, as the handler before it
    would have taken it: a ``KeyboardInterrupt``, the process ended by the signal, or
    nothing (ignored)."""
    out = _python(f"""
        import os, signal
        from jaxshield.interrupts import deferred
        signal.signal(signal.SIGINT, signal.{handler})
        try:
            with deferred():
                os.kill(os.getpid(), signal.SIGINT)
                print("body ends", flush=True)
            print("went on", flush=True)
        except KeyboardInterrupt:
            print("stopped", flush=True)
    """, timeout=120)
    expected = {"default_int_handler": (0, ["body", "ends", "stopped"]),
                "SIG_DFL": (-2, ["body", "ends"]),
                "SIG_IGN": (0, ["body", "ends", "went", "on"])}[handler]
    assert (out.returncode, out.stdout.split()) == expected, out.stderr


def test_a_program_outlives_the_reader_of_its_output(tmp_path):
    """A program piped into ``head -1``: its output closes after the first line, and
    the next line raised ``BrokenPipeError``, which stopped the work before its files
    were written. Its work goes on to its file and its status, with nothing on stderr;
    what it prints after the reader has gone goes nowhere."""
    done = tmp_path / "results.txt"
    code = textwrap.dedent(f"""
        import sys, time
        from jaxshield.interrupts import run_program

        def main():
            for i in range(200):  # progress lines, long after the reader has gone
                print(f"line {{i}}", flush=True)
                time.sleep(0.005)
            sys.stderr.write("")  # stderr still there
            with open({str(done)!r}, "w") as f:
                f.write("all of it")
            return 0

        run_program(main)
    """)
    program = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    assert program.stdout.readline() == "line 0\n"
    program.stdout.close()  # the reader goes away, as head -1 does
    err = program.stderr.read()
    assert program.wait(timeout=300) == 0, err
    assert err == "" and done.read_text() == "all of it"
