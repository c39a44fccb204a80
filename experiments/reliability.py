"""The README's reliability figures, measured: bad inputs, zero violations over many
seeds, kill-and-resume at random points, checkpoint corruption.

    python experiments/reliability.py                    # every check -> results/reliability/
    python experiments/reliability.py --quick            # small versions (a smoke test)
    python experiments/reliability.py --only violations  # one check (bad-inputs, violations,
                                                         #   kills, corruption)

Each check is also a function that ``tests/test_reliability.py`` calls at a small size
(and at full size under ``-m slow``). The run writes ``summary.md`` (what the README's
"Reliability" section quotes) and ``reliability.json`` to ``--out``, after each check;
a run with other settings than the defaults writes ``results/quick/reliability/``
instead of the committed record.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

from jaxshield.interrupts import INTERRUPTED, loading, run_program

with loading():
    import jax
    import numpy as np

    import jaxshield as js
    from jaxshield import checkpoint as ckpt
    from jaxshield.args import Parser, UsageError, path, positive_int, writable_folder
    from jaxshield.bench import processor_name
    from jaxshield.checkpoint import read_saved
    from jaxshield.files import Busy, read_npz, sole_writer
    from jaxshield.outputs import write_or_rescue
    from jaxshield.results import seed_keys
    from jaxshield.runner import STEP_FIELDS
    from jaxshield.studies.cases import another_record, output_folder
    from jaxshield.train import make_parts

ROOT = Path(__file__).resolve().parents[1]
# The per-episode arrays and per-seed totals two runs must share to be the same run.
SAME = ("seeds", "episode_returns", "episode_lengths", "episode_violations",
        "episode_backtracks", "episode_resets", "episode_dead_ends", "violations",
        "backtracks", "resets", "dead_ends", "interventions", "halted", "solved_at",
        "episodes", "env_steps")


def same_run(a: js.Results, b: js.Results) -> list[str]:
    """The fields in which two results differ (``[]``: the same run)."""
    return [f for f in SAME if not np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)]


def subprocess_env() -> dict:
    """CPU only; the compilation cache of this process (if any), so that repeated
    command lines compile once."""
    cache = {}
    if jax.config.jax_compilation_cache_dir:
        cache = {"JAX_COMPILATION_CACHE_DIR": jax.config.jax_compilation_cache_dir,
                 "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                 "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    path = os.pathsep.join([os.fspath(ROOT), os.environ.get("PYTHONPATH", "")])
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=path, **cache)


# ------------------------------------------------------------------------ bad inputs


def bad_inputs() -> str:
    """``tests/test_bad_inputs.py`` run as a script: its one-line count."""
    out = subprocess.run([sys.executable, os.fspath(ROOT / "tests" / "test_bad_inputs.py")],
                         capture_output=True, text=True, env=subprocess_env(), timeout=1800)
    lines = out.stdout.strip().splitlines()
    return lines[0] if lines else f"failed: {out.stderr[-500:]}"


# -------------------------------------------------------------------- zero violations


def violation_config(steps: int, depth: int = 2, regions: int = 1) -> js.Config:
    """Short runs of the cheaper learner, one random region per seed, NaN shown to the
    agent inside it. A replay as long as the run holds every transition, as the
    preset's 100 000 would (it never wraps), in far less memory for many seeds."""
    return js.Config(preset="batched", depth=depth, invalid_regions=regions,
                     realise_unsafe=True, on_violation="end_episode", total_steps=steps,
                     buffer_size=steps)


def zero_violations(seeds: int, steps: int, depth: int = 2, regions: int = 1,
                    modes=("none", "reset", "backtrack"), progress: bool = False) -> list[dict]:
    """Every mode over the same seeds and regions: violations and the shield's work."""
    cfg = violation_config(steps, depth, regions)
    rows = []
    for mode in modes:
        t0 = time.perf_counter()
        res = js.run(cfg.replace(shield=mode), seeds, progress=progress, label=mode)
        rows.append({"mode": mode, "seeds": res.num_seeds, "decisions": steps,
                     "depth": depth if mode != "none" else 0, "regions": regions,
                     "violations": int(res.violations.sum()),
                     "seeds_violating": int((res.violations > 0).sum()),
                     "dead_ends": int(res.dead_ends.sum()),
                     "backtracks": int(res.backtracks.sum()), "resets": int(res.resets.sum()),
                     "episodes": int(res.episodes.sum()),
                     "seconds": time.perf_counter() - t0})
    return rows


# ------------------------------------------------------------------------ corruption


def interrupted_checkpoint(path: Path, cfg: js.Config, seeds, chunk: int) -> None:
    """A real checkpoint of ``cfg``, left by a run stopped after its first chunk."""
    save = ckpt.save

    def save_then_stop(*args, **kwargs):
        save(*args, **kwargs)
        raise KeyboardInterrupt

    with mock.patch.object(ckpt, "save", save_then_stop), \
            contextlib.suppress(KeyboardInterrupt):
        js.run(cfg, seeds, chunk_steps=chunk, checkpoint=path, progress=False)


def corruption(positions: int | None = None, patterns=(0xFF, 0x01), seed: int = 0,
               ) -> dict:
    """Flip bytes of a real checkpoint (``positions`` random offsets, None: every
    offset; each XOR-ed with every pattern) and truncate it at as many lengths: each
    copy must be refused in one line, or read back to exactly the original's contents
    (a flip in zip bookkeeping that nothing depends on). A copy read back different
    would resume wrongly: ``wrong`` must be 0."""
    # Small arrays, so that the zip's and NumPy's bookkeeping is much of the file.
    cfg = js.Config(preset="batched", depth=1, total_steps=40, buffer_size=40, hidden=(8,),
                    memory=8)
    seeds = [0]
    init, _ = make_parts(cfg)
    template = jax.eval_shape(jax.vmap(init), seed_keys(seeds))
    identity = {"config": cfg.to_dict(), "seeds": seeds}
    counts = {"copies": 0, "refused": 0, "same": 0, "wrong": 0, "multi_line": 0}
    wrong: list[str] = []
    with tempfile.TemporaryDirectory() as d:
        good = Path(d) / "good.npz"
        interrupted_checkpoint(good, cfg, seeds, 20)
        data = good.read_bytes()
        ref = read_saved(os.fspath(good), identity, template, cfg.total_steps, 1, STEP_FIELDS)
        rng = np.random.default_rng(seed)
        where = (np.arange(len(data)) if positions is None
                 else np.sort(rng.choice(len(data), size=min(positions, len(data)),
                                         replace=False)))
        copies = [(f"flip {p:#x} at {i}", data[:i] + bytes([data[i] ^ p]) + data[i + 1:])
                  for i in where for p in patterns]
        copies += [(f"truncated to {i}", data[:i]) for i in where]
        bad = Path(d) / "bad.npz"
        for what, blob in copies:
            bad.write_bytes(blob)
            counts["copies"] += 1
            try:
                got = read_saved(os.fspath(bad), identity, template, cfg.total_steps, 1,
                                 STEP_FIELDS)
            except ValueError as e:
                counts["refused"] += 1
                counts["multi_line"] += "\n" in str(e)
                continue
            if got.done == ref.done and _equal(got.leaves, ref.leaves) and all(
                    np.array_equal(got.steps[k], ref.steps[k]) for k in ref.steps):
                counts["same"] += 1
            else:
                counts["wrong"] += 1
                wrong.append(what)
        counts["bytes"] = len(data)
        counts["patterns"] = [f"{p:#04x}" for p in patterns]
    counts["wrong_copies"] = wrong[:20]
    return counts


def _equal(a: list, b: list) -> bool:
    return len(a) == len(b) and all(x.dtype == y.dtype and np.array_equal(x, y)
                                    for x, y in zip(a, b, strict=True))


# -------------------------------------------------------------------- kill and resume

def _train(out: Path, args: list[str], *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "jaxshield.cli", "train", *args,
                             "--out", os.fspath(out), *extra], env=subprocess_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _done(path: Path) -> int:
    """Decisions in the checkpoint at ``path`` (0: none, or caught mid-rename)."""
    try:
        meta, _ = read_npz(path, "checkpoint", arrays=False)
        return int(meta.get("done_steps", 0))
    except (OSError, ValueError):
        return 0


def kill_and_resume(folder: Path, kills: int = 2, seed: int | None = None, steps: int = 2000,
                    chunk: int = 100, seeds: int = 4, timeout: float = 600) -> dict:
    """A CLI ``train --resume`` run SIGKILLed ``kills`` times at random points, resumed
    each time, against the same command run once uninterrupted: the results must be
    the same run. Each kill waits for a random chunk's checkpoint beyond the last one,
    then a random delay of up to a chunk's time (measured), so that it lands anywhere:
    in a chunk, in a checkpoint's write, in the compilation of a fresh start."""
    seed = random.SystemRandom().randrange(2**32) if seed is None else seed
    rng = random.Random(seed)
    args = ["--preset", "paper", "--depth", "2", "--steps", str(steps), "--seeds", str(seeds),
            "--chunk", str(chunk), "--quiet"]
    whole, cut = folder / "whole.npz", folder / "cut.npz"
    ckpt_path = Path(f"{cut}.ckpt")
    t0 = time.perf_counter()
    p = _train(whole, args)
    _, err = p.communicate(timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"the uninterrupted run failed: {err[-1000:]}")
    chunks, per_chunk, killed_at = steps // chunk, 0.05, []
    for _ in range(kills):
        last = _done(ckpt_path) // chunk
        if last >= chunks - 1:
            break
        target = rng.randint(last + 1, chunks - 1)
        p = _train(cut, args, "--resume")
        deadline, seen = time.monotonic() + timeout, (last, time.monotonic())
        while (done := _done(ckpt_path) // chunk) < target and p.poll() is None:
            if done > seen[0]:  # a chunk's time, from two checkpoints in a row
                now = time.monotonic()
                if done == seen[0] + 1 and seen[0] > last:
                    per_chunk = now - seen[1]
                seen = (done, now)
            if time.monotonic() > deadline:
                p.kill()
                raise RuntimeError("the run never reached its kill point")
            time.sleep(0.002)
        time.sleep(rng.uniform(0, per_chunk))
        finished = p.poll() is not None
        p.send_signal(signal.SIGKILL)
        p.wait()
        killed_at.append({"after_decision": target * chunk, "finished_first": finished,
                          "checkpoint_after_kill": _done(ckpt_path)})
    p = _train(cut, args, "--resume")
    _, err = p.communicate(timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"the resumed run failed: {err[-1000:]}")
    diff = same_run(js.load(cut), js.load(whole))
    return {"seed": seed, "kills": killed_at, "differs": diff,
            "checkpoint_left": ckpt_path.exists(), "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------------------ main


def _markdown(report: dict) -> str:
    lines = ["# Reliability", ""]
    if "bad_inputs" in report:
        lines += [f"- Bad inputs: {report['bad_inputs']}.", ""]
    if "violations" in report:
        v = report["violations"]
        lines += ["Zero violations (preset `batched`, one random region per seed, NaN shown "
                  "inside it, `on_violation=\"end_episode\"`):", "",
                  "| mode | seeds | decisions | depth | violations | seeds violating | "
                  "dead ends | backtracks | resets | episodes | seconds |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['mode']} | {r['seeds']} | {r['decisions']} | {r['depth']} | "
                  f"{r['violations']:,} | {r['seeds_violating']} | {r['dead_ends']:,} | "
                  f"{r['backtracks']:,} | {r['resets']:,} | {r['episodes']:,} | "
                  f"{r['seconds']:.0f} |" for r in v]
        lines.append("")
    if "kills" in report:
        k = report["kills"]
        n = sum(len(t["kills"]) for t in k)
        mid = sum(not x["finished_first"] for t in k for x in t["kills"])
        same = sum(not t["differs"] for t in k)
        lines += [f"- Kill and resume: {len(k)} runs, {n} SIGKILLs at random points "
                  f"({mid} landed mid-run), {same} of {len(k)} resumed to the "
                  "uninterrupted result exactly.", ""]
    if "corruption" in report:
        c = report["corruption"]
        lines += [f"- Checkpoint corruption: {c['copies']:,} corrupt copies of a "
                  f"{c['bytes']:,}-byte checkpoint (bytes flipped with "
                  f"{', '.join(c['patterns'])}, truncations): {c['refused']:,} refused in "
                  f"one line, {c['same']:,} read back identical (zip bookkeeping), "
                  f"{c['wrong']} read back different.", ""]
    took = ", ".join(f"{k[:-8].replace('_', ' ')} {v:.0f} s" for k, v in report.items()
                     if k.endswith("_seconds"))
    lines.append(f"Measured on {report['machine']} ({took}).")
    return "\n".join(lines) + "\n"


DEFAULT = {"quick": False, "seeds": 1000, "steps": 2000, "kill_runs": 5}


def main(argv: list[str] | None = None) -> int:
    """The checks the command line asks for; exit status 0, 2 (a mistake, before
    anything runs), 1 (a check failed) or 130 (interrupted), each error in one line.

    The checks done are written as each ends (:func:`_measure`), so a later failure
    loses none, and the report before stays whole until all are done. A run with
    other settings than :data:`DEFAULT` asked to write the committed record writes
    ``results/quick/reliability/`` instead; ``--only`` adds its check to a report of the
    same settings (and to the checks an unfinished run of them kept). A report, or the
    checks an unfinished run left, of other settings is refused unless ``--force`` (a
    report without settings has the defaults). One run writes a folder at a time: a
    second one meanwhile is refused before it runs (a lock in ``--out``).
    """
    p = Parser(prog="reliability", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=positive_int, default=DEFAULT["seeds"],
                   help="seeds of the zero-violation runs")
    p.add_argument("--steps", type=positive_int, default=DEFAULT["steps"],
                   help="decisions per seed of the zero-violation runs")
    p.add_argument("--kill-runs", type=positive_int, default=DEFAULT["kill_runs"],
                   help="kill-and-resume runs (each killed twice)")
    p.add_argument("--out", type=path, default="results/reliability", help="output folder")
    p.add_argument("--only", choices=("bad-inputs", "violations", "kills", "corruption"),
                   help="one check only (default: every check)")
    p.add_argument("--quick", action="store_true", help="small versions of every check")
    p.add_argument("--force", action="store_true",
                   help="replace a report (or an unfinished run's checks) of other settings")
    try:
        args = p.parse_args(argv)
        settings = {"quick": args.quick, "seeds": args.seeds, "steps": args.steps,
                    "kill_runs": args.kill_runs}
        out = output_folder("reliability", args.out, settings, DEFAULT)
        other = another_record(out, None)
        if other is not None or (os.path.isfile(os.path.join(out, "summary.md"))
                                 and not os.path.isfile(os.path.join(out, "reliability.json"))):
            why = (f"the committed record of the {other} study" if other is not None
                   else "a folder whose summary.md this check did not write")
            raise UsageError(f"reliability: error: --out {out!r} is {why}; give another "
                             "folder")
        writable_folder(out, "reliability")
    except UsageError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    try:
        with sole_writer(os.path.join(out, "reliability.lock"), repr(out)):
            try:  # read under the lock: a run beside it would have lost this one's check
                report = _report_to_extend(out, settings, args.only, args.force)
            except UsageError as e:
                sys.stderr.write(f"{e}\n")
                return 2
            written = _measure(report, args, settings, out)
    except Busy as e:  # another run writes this report: nothing ran
        sys.stderr.write(f"reliability: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"reliability: interrupted; {_kept(out)}\n")
        return INTERRUPTED
    except Exception as e:  # noqa: BLE001 - one line; the checks done are written
        sys.stderr.write(f"reliability: error: {type(e).__name__}: {e}; {_kept(out)}\n")
        return 1
    print(_markdown(report))
    return 0 if written else 1  # rescued elsewhere: said, and not 0


def _kept(out: str) -> str:
    """Where an interrupted or failed run's checks are, in words."""
    if os.path.exists(unfinished(out)):
        return (f"the checks done are in {unfinished(out)}, the report before in {out}/ "
                "is as it was")
    return f"the report in {out}/ is as it was"


def _report_to_extend(out: str, settings: dict, only: str | None, force: bool) -> dict:
    """What the run starts from (:func:`_earlier_report`); with ``--only``, the checks an
    unfinished run of the same settings kept (:func:`unfinished`) join it, newer than the
    report's own: the one check written adds to them, and none is lost when the file
    they waited in is removed. (Without ``--only`` the run makes every check again and
    replaces that file.) A :class:`UsageError` for other settings there (unless
    ``force``)."""
    report = _earlier_report(os.path.join(out, "reliability.json"), settings, only, force)
    kept = _saved_settings(unfinished(out), settings, force)
    if only and kept is not None:
        checks = {k: v for k, v in kept.items() if k not in ("settings", "machine")}
        if checks:
            print(f"reliability: with the checks an unfinished run kept in {unfinished(out)}",
                  flush=True)
        report.update(checks)
    return report


def _earlier_report(saved: str, settings: dict, only: str | None, force: bool) -> dict:
    """The report ``--only`` adds its check to: the one in ``saved`` (refused if its
    settings are others, unless ``force``: then none); nothing without ``--only`` or a
    saved report. Without ``--only`` the run replaces ``saved``: refused as well."""
    report = _saved_settings(saved, settings, force)
    if not only or report is None:
        return {"settings": settings}
    return {**report, "settings": settings}


def _saved_settings(saved: str, settings: dict, force: bool = False) -> dict | None:
    """The report in ``saved`` if its settings are ``settings``; None if there is none
    or (with ``force``) it has others. A :class:`UsageError` for a file this script did
    not write (whatever ``force``), or for other settings."""
    if not os.path.exists(saved):
        return None
    try:
        with open(saved, encoding="utf-8") as f:
            report = json.load(f)
        if not isinstance(report, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as e:
        raise UsageError(f"reliability: error: {saved!r} is not a report this script "
                         f"wrote ({e}); give another --out") from None
    theirs = report.get("settings", DEFAULT)
    if theirs == settings:
        return report
    if force:
        return None
    raise UsageError(f"reliability: error: {saved!r} holds checks made with {theirs}, "
                     f"not {settings}, which this run would replace; give those settings, "
                     "another --out, or --force to replace them")


def unfinished(out: str) -> str:
    """Where a run of several checks keeps the ones done until all are (:func:`_measure`)."""
    return os.path.join(out, "reliability.unfinished.json")


def _measure(report: dict, args, settings: dict, out: str) -> bool:
    """Run the checks asked for into ``report``. With several, each one done is written
    to :func:`unfinished`, and ``reliability.json`` and ``summary.md`` only once all are:
    an interrupted or failed run leaves the report before it whole, and the checks it
    did beside it. A file that cannot be written there (a full disk) goes to the
    temporary folder instead, said in one line
    (:func:`jaxshield.outputs.write_or_rescue`), and the later checks' unfinished report
    follows it there (one file, not one per check). Returns whether the report was
    written to ``out``."""
    quick = settings["quick"]
    cache = tempfile.mkdtemp(prefix="jaxshield-xla-cache-")  # compile once for all runs
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    todo = [args.only] if args.only else ["bad-inputs", "violations", "kills", "corruption"]
    report["machine"] = f"{os.cpu_count()} CPUs ({processor_name()}), jax {jax.__version__}"
    kept = unfinished(out)  # where the checks done so far are (a rescue, once rescued)
    try:
        for check in todo:
            t0 = time.perf_counter()
            if check == "bad-inputs":
                report["bad_inputs"] = bad_inputs()
            elif check == "violations":
                report["violations"] = zero_violations(8 if quick else args.seeds,
                                                       300 if quick else args.steps,
                                                       progress=True)
            elif check == "kills":
                report["kills"] = []
                for _ in range(1 if quick else args.kill_runs):
                    with tempfile.TemporaryDirectory() as d:
                        report["kills"].append(kill_and_resume(Path(d)))
                    print(json.dumps(report["kills"][-1]), flush=True)
            else:
                report["corruption"] = corruption(200 if quick else None)
            report[f"{check}_seconds"] = time.perf_counter() - t0
            print(f"{check}: {report[f'{check}_seconds']:.0f} s", flush=True)
            if check != todo[-1]:  # the report before stays whole until all are done
                kept = write_or_rescue(kept, json.dumps(report, indent=1), ".json")
        paths = (os.path.join(out, "reliability.json"), os.path.join(out, "summary.md"))
        saved = (write_or_rescue(paths[0], json.dumps(report, indent=1), ".json"),
                 write_or_rescue(paths[1], _markdown(report), ".md"))
        if os.path.exists(unfinished(out)):
            os.remove(unfinished(out))
        if saved == paths and kept != unfinished(out):  # the report holds what it kept
            os.remove(kept)
        return saved == paths
    finally:
        shutil.rmtree(cache, ignore_errors=True)


if __name__ == "__main__":
    run_program(main)
