"""Benchmarks, measured as ratios inside one process, never as timed tests.

``jaxshield bench`` writes ``results/bench.json`` and ``results/bench.md`` (the committed
record; ``--quick`` writes ``results/quick/bench.json`` and its Markdown instead, unless
``--out`` names a file) with:

- the look-ahead decision against the raw cost of its ``2**(n+1) - 2`` model steps, and
  its compile time per depth,
- what those compiled decisions run: their kernels and their sines and cosines, the
  tree's against its raw steps' (:mod:`jaxshield.bench.compiled`),
- the carried tree's decision (one new level) against the raw cost of its steps,
- one root's decisions of both inside a ``lax.scan``, as training makes them (no call's
  dispatch),
- shielded against unshielded training per decision, the compile time of its chunks,
  the carried tree against the whole tree inside training, and the shield's and the
  look-ahead's shares of a decision against the whole tree's raw steps, the look-ahead
  also timed alone with the moves of those runs,
- the learning call against its fitted steps alone and as many bare Adam steps,
- the published learner (``paper``) against one batch step (``batched``),
- the shield-free loop against a plain DQN scan with the same hyperparameters,
- seeds per minute of a sweep for 1, 8, 32 and 128 seeds,
- scaling of one sweep over 1, 2 and 4 (forced host) devices,
- the deep look-ahead in processes on all the cores and on one.

The look-ahead rows come from :mod:`jaxshield.bench.lookahead` and the training rows
from :mod:`jaxshield.bench.training`; the scripts in ``experiments/`` call the same
functions.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time

import jax

from jaxshield import rounding
from jaxshield.args import UsageError
from jaxshield.catalog import unfinished_report
from jaxshield.config import Config
from jaxshield.outputs import check_output_file, write_or_rescue
from jaxshield.results import run


def is_report(path: str, key: str = "lookahead") -> bool:
    """Whether ``path`` is a JSON report of these benchmarks (an object with ``key``:
    ``lookahead`` for ``jaxshield bench``'s, not ``machine``, which a study's
    ``config.json`` holds too), or the Markdown twin beside one."""
    stem, ext = os.path.splitext(path)
    report = _read_report(stem + ".json" if ext == ".md" else path)
    return report is not None and key in report


def _read_report(path: str) -> dict | None:
    """The JSON object at ``path`` (None: no file, not JSON, or not an object)."""
    try:
        with open(path, encoding="utf-8") as f:
            report = json.load(f)
    except (OSError, ValueError, TypeError, AttributeError):
        return None
    return report if isinstance(report, dict) else None


def is_full_report(path: str) -> bool:
    """Whether ``path`` holds a full report of ``jaxshield bench`` (not ``--quick``)."""
    report = _read_report(path)
    return report is not None and "lookahead" in report and not report.get("quick")


def kept_sections(path: str, quick: bool) -> dict:
    """The report at ``path`` of the sections an interrupted ``jaxshield bench`` kept
    (its unfinished report, :func:`jaxshield.catalog.unfinished_report`), for a run that
    goes on from it: a ``ValueError`` in one line unless it is a report of the same kind
    (``quick`` or full) measured on this machine, with this jax (:func:`machine`)."""
    if not os.path.exists(path):
        raise ValueError(f"--resume: there is no {path!r}, where an interrupted bench keeps "
                         "the sections it did; run without --resume")
    report = _read_report(path)
    if report is None or "lookahead" not in report:
        raise ValueError(f"--resume: {path!r} holds no sections of an interrupted bench; "
                         "run without --resume")
    if bool(report.get("quick")) != quick:
        kind, other = ("--quick", "full") if report.get("quick") else ("full", "--quick")
        raise ValueError(f"--resume: {path!r} holds the sections of a {kind} bench, not "
                         f"of a {other} one; resume it as it ran, or run without --resume")
    here, there = machine(), report.get("machine") or {}
    if there != here:
        differ = sorted(k for k in set(here) | set(there) if here.get(k) != there.get(k))
        raise ValueError(f"--resume: the sections in {path!r} were measured elsewhere "
                         f"({', '.join(differ)} not this machine's); run without --resume "
                         "to measure every section here")
    return report


def _listed(names: list[str]) -> str:
    """``["a", "b", "c"] -> "a, b and c"``."""
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def compile_afresh() -> None:
    """Turn JAX's on-disk compilation cache off in this process (the bench's compile
    seconds time compilations, not loads of a cache the user's environment names); the
    bench's fresh processes get it off too (:func:`_in_fresh_process`)."""
    jax.config.update("jax_enable_compilation_cache", False)


def script_main(parse, work, key: str, what: str, argv=None, check=None) -> int:
    """A standalone benchmark script's ``main``: ``parse(argv)`` its arguments (a
    :class:`jaxshield.args.Parser`, with ``--out`` and ``--force``), ``check(args)``
    what the work will ask for (a configuration, a tree's memory: a ``UsageError``),
    refuse an ``--out`` that is not ``what`` (a report with ``key``; unless ``--force``),
    all before any work, then ``work(args)``, which returns where it wrote its report
    (:func:`jaxshield.outputs.write_or_rescue`). A usage error is one line on stderr and
    exit status 2; a report written to the temporary folder instead, or nowhere, exit
    status 1 (one line)."""
    try:
        args = parse(argv)
        if check is not None:
            check(args)
        check_output_file(str(args.out), args.force, ours=lambda p: is_report(p, key),
                          what=what, example="bench.json")
    except UsageError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    compile_afresh()
    try:
        where = work(args)
    except OSError as e:  # the report and its rescue both unwritable: one line
        sys.stderr.write(f"jaxshield: error: {e}\n")
        return 1
    return 0 if where == str(args.out) else 1  # rescued elsewhere: said, and not 0


def bracketed(variants: list[list[float]], baseline: list[list[float]]) -> list[list[float]]:
    """Each variant run's time over the mean of the two baseline runs around it.

    ``variants[i][r]``: variant ``i`` in repeat ``r``; ``baseline[r]``: the ``k + 1``
    baseline runs of repeat ``r`` for ``k`` variants, run ``baseline[r][i]``, variant
    ``i``, ``baseline[r][i + 1]``, … A drift of the machine's speed over the few seconds
    of a bracket then cancels to first order.

    >>> bracketed([[2.0, 3.0], [4.0, 9.0]], [[1.0, 1.0, 3.0], [3.0, 1.0, 3.0]])
    [[2.0, 1.5], [2.0, 4.5]]
    """
    return [[t / m for t, m in zip(times, means, strict=True)]
            for times, means in zip(variants, _bracket_means(variants, baseline), strict=True)]


def bracketed_excess(variants: list[list[float]],
                     baseline: list[list[float]]) -> list[list[float]]:
    """Each variant run's time less the mean of the two baseline runs around it: the
    time the variant adds, paired as in :func:`bracketed`.

    >>> bracketed_excess([[2.0, 3.0], [4.0, 9.0]], [[1.0, 1.0, 3.0], [3.0, 1.0, 3.0]])
    [[1.0, 1.0], [2.0, 7.0]]
    """
    return [[t - m for t, m in zip(times, means, strict=True)]
            for times, means in zip(variants, _bracket_means(variants, baseline), strict=True)]


def _bracket_means(variants: list[list[float]],
                   baseline: list[list[float]]) -> list[list[float]]:
    """``[i][r]``: the mean of the two baseline runs around variant ``i`` in repeat ``r``
    (:func:`bracketed`'s order)."""
    return [[(runs[i] + runs[i + 1]) / 2 for _, runs in zip(times, baseline, strict=True)]
            for i, times in enumerate(variants)]


def with_quartiles(row: dict, name: str) -> str:
    """``row[name]``, a ratio, with its quartiles over the repeats
    (``row[name + "_quartiles"]``), e.g. ``1.13 (1.08–1.19)``.

    >>> with_quartiles({"ratio": 1.13, "ratio_quartiles": [1.08, 1.19]}, "ratio")
    '1.13 (1.08–1.19)'
    """
    low, high = row[f"{name}_quartiles"]
    return f"{row[name]:.2f} ({low:.2f}–{high:.2f})"


def quartiles(xs: list[float]) -> tuple[float, float, float]:
    """``(lower quartile, median, upper quartile)`` of ``xs`` (all three ``xs[0]`` for one
    value).

    >>> quartiles([1.0, 2.0, 3.0, 4.0, 5.0])
    (2.0, 3.0, 4.0)
    """
    if len(xs) == 1:
        return xs[0], xs[0], xs[0]
    low, mid, high = statistics.quantiles(xs, n=4, method="inclusive")
    return low, mid, high


def processor_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else what :mod:`platform` knows), e.g.
    ``"AMD EPYC"``: timings are only comparable on the same one."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_words(cores: int | None = None, processor: str | None = None) -> str:
    """A machine in words, for a record's text, e.g. ``"a 2-core AMD EPYC"``; this one
    (:func:`processor_name`, ``os.cpu_count()``) for what is not given.

    >>> machine_words(2, "AMD EPYC")
    'a 2-core AMD EPYC'
    """
    cores = os.cpu_count() if cores is None else cores
    return f"a {cores}-core {processor_name() if processor is None else processor}"


def machine() -> dict:
    """What the timings were measured on: jax, its device, the cores and the CPU."""
    return {
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "platform": jax.devices()[0].platform,
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "processor": processor_name(),
        "python": platform.python_version(),
        "fused_multiply_add": rounding.contracts_multiply_add(),  # see jaxshield.rounding
    }


def seeds_per_minute(seed_counts=(1, 8, 32, 128), steps: int = 2_000,
                     cfg: Config | None = None) -> list[dict]:
    """Throughput of a sweep: whole seeds (``steps`` decisions each) per minute."""
    cfg = cfg or Config(shield="backtrack", depth=4, invalid_regions=1, total_steps=steps)
    rows = []
    for n in seed_counts:
        res = run(cfg, n, progress=False)
        per_seed_s = cfg.total_steps / res.steps_per_second
        rows.append({"seeds": n, "decisions_per_second": res.steps_per_second,
                     "seeds_per_minute": 60.0 / per_seed_s,
                     "compile_s": res.compile_time})
    return rows


_SCALING = """
import json, sys, jax, jaxshield as js
cfg = js.Config(shield="backtrack", depth=4, invalid_regions=1, total_steps={steps})
res = js.run(cfg, {seeds}, progress=False)
print(json.dumps({{"devices": len(js.placement.layout(js.placement.resolve_seeds({seeds})).blocks),
                  "decisions_per_second": res.steps_per_second,
                  "compile_s": res.compile_time}}))
"""


def _in_fresh_process(code: str, xla_flags: str, what: str, timeout: float):
    """Run ``code`` in a fresh Python on the CPU with ``XLA_FLAGS=xla_flags`` (read only
    when a backend starts, hence the new process) and return the JSON of its last line
    of output; ``what`` names it in the error when it fails."""
    env = dict(os.environ, XLA_FLAGS=xla_flags, JAX_PLATFORMS="cpu",
               JAX_ENABLE_COMPILATION_CACHE="false")  # compile seconds, not cache loads
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, timeout=timeout)
    if out.returncode != 0:
        raise RuntimeError(f"{what} failed: {out.stderr[-500:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def device_scaling(device_counts=(1, 2, 4), seeds: int = 32, steps: int = 2_000) -> list[dict]:
    """One sweep on 1, 2, 4 forced host devices (each in a fresh process).

    The first device compiles the program and every other device loads a copy of it
    (:mod:`jaxshield.placement`); the compile time is reported beside the throughput.
    """
    rows = [_in_fresh_process(_SCALING.format(steps=steps, seeds=seeds),
                              f"--xla_force_host_platform_device_count={d}",
                              f"device scaling with {d} devices", timeout=1200)
            for d in device_counts]
    base = rows[0]["decisions_per_second"]
    for r in rows:
        r["speedup"] = r["decisions_per_second"] / base
    return rows


# Run first in a fresh process: the process on one of its CPUs, before JAX starts. XLA's
# CPU runtime sizes its thread pool and its kernels' split by the CPUs a process may
# use; ``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false`` does neither (it changes only
# Eigen's matrix products and convolutions: a large elementwise kernel still compiles
# split over the cores).
ONE_CORE = "import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})\n"

_CORES = """
import json
from jaxshield.bench.lookahead import lookahead_rows
rows = lookahead_rows(depths={depths}, repeats={repeats}, carried=False, scanned=False)
print(json.dumps([{{k: r[k] for k in ("depth", "us_per_decision", "raw_us", "ratio",
                                      "batch_us", "batch_raw_us", "batch_ratio")}}
                  for r in rows]))
"""


def core_comparison(depths=(10, 12, 14), repeats: int = 8, rounds: int = 2) -> list[dict]:
    """The look-ahead rows (:func:`jaxshield.bench.lookahead.lookahead_rows`) in fresh
    processes on all the machine's cores (the default) and on one (:data:`ONE_CORE`),
    alternating, ``rounds`` of each: per depth the median over each setting's processes,
    and the median of the rounds' ratios one core / all cores for one root. Only the
    whole tree's columns, which the table shows, are timed (``carried=False``,
    ``scanned=False``). Empty where a process cannot be held to one CPU (no
    ``os.sched_setaffinity``: not Linux)."""
    if rounds < 1:
        raise ValueError(f"rounds={rounds!r} is invalid: at least one round of each setting")
    if not hasattr(os, "sched_setaffinity"):
        return []
    code = _CORES.format(depths=tuple(depths), repeats=repeats)
    runs = {"all_cores": [], "one_core": []}
    for r in range(rounds):
        for name, prefix in (("all_cores", ""), ("one_core", ONE_CORE)):
            runs[name].append(_in_fresh_process(prefix + code, "",
                                                f"look-ahead on {name.replace('_', ' ')} "
                                                f"(round {r + 1})", timeout=1800))
    rows = []
    for i, depth in enumerate(depths):
        row = {"depth": depth, "rounds": rounds}
        for name, per_round in runs.items():
            for key in per_round[0][i]:
                if key != "depth":
                    row[f"{key}_{name}"] = statistics.median(p[i][key] for p in per_round)
        row["one_core_over_all"] = statistics.median(
            one[i]["us_per_decision"] / every[i]["us_per_decision"]
            for every, one in zip(runs["all_cores"], runs["one_core"], strict=True))
        rows.append(row)
    return rows


def _cores_markdown(rows: list[dict]) -> list[str]:
    """The one-core table's lines (none where it was not measured)."""
    if not rows:
        return []
    return ["", "The look-ahead in fresh processes on all this machine's cores (XLA's "
            "default) and held to one (`os.sched_setaffinity` before JAX starts: XLA then "
            f"splits no kernel over cores), alternating, {rows[0]['rounds']} of each; µs per "
            "decision, each the median of its setting's processes, and one root's time on "
            "one core over all, the median of the rounds' ratios:", "",
            _table(rows, [
                ("depth", "depth", "d"), ("us_per_decision_all_cores", "1 root, all", ".1f"),
                ("us_per_decision_one_core", "1 root, one core", ".1f"),
                ("one_core_over_all", "one core / all", ".2f"),
                ("raw_us_all_cores", "raw, all", ".1f"),
                ("raw_us_one_core", "raw, one core", ".1f"),
                ("batch_us_all_cores", "32 roots, all", ".1f"),
                ("batch_us_one_core", "32 roots, one core", ".1f"),
                ("batch_raw_us_all_cores", "32 raw, all", ".1f"),
                ("batch_raw_us_one_core", "32 raw, one core", ".1f")])]


def _table(rows: list[dict], columns: list[tuple]) -> str:
    """A Markdown table of ``rows``: a column is ``(key, header, format)``, the format a
    format spec of ``row[key]`` or a function of the row."""
    head = "| " + " | ".join(c[1] for c in columns) + " |"
    rule = "|" + "---:|" * len(columns)
    body = ["| " + " | ".join(c[2](r) if callable(c[2]) else format(r[c[0]], c[2])
                              for c in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


# Long because it is the report's table of contents: each section is one call and one
# Markdown paragraph, in the order the report reads.
def main(args) -> int:
    """Run every benchmark and write ``args.out`` (JSON) and the Markdown beside it."""
    from jaxshield.bench import lookahead, training

    quick = bool(getattr(args, "quick", False))
    compile_afresh()
    start = time.perf_counter()
    if getattr(args, "resume", False):
        report = kept_sections(unfinished_report(args.out), quick)
    else:
        report = {"machine": machine(), "quick": quick}
    spent = float(report.get("wall_s", 0.0))  # by the interrupted run resumed
    depths = (4, 8) if quick else (4, 8, 12)
    sweep_steps = 500 if quick else 2_000
    sections = [
        ("look-ahead cost", ("lookahead",), lambda: {"lookahead": lookahead.lookahead_rows(
            depths=(4, 8) if quick else (4, 6, 8, 10, 12, 14), repeats=5 if quick else 30)}),
        ("training speed", ("training", "learn"), lambda: dict(zip(
            ("training", "learn"), training.training_report(
                presets=("paper",) if quick else ("paper", "tuned"),
                seeds=(1, 8) if quick else (1, 8, 32), steps=300 if quick else 1000,
                depths=depths, repeats=1 if quick else 5), strict=True))),
        ("learners", ("learners",), lambda: {"learners": training.bench_learners(
            seeds=(1, 8) if quick else (1, 8, 32), steps=200 if quick else 1000,
            repeats=1 if quick else 7)}),
        ("the loop against a plain DQN", ("plain",), lambda: {"plain": training.bench_plain(
            seeds=(1, 8) if quick else (1, 8, 32), steps=500 if quick else 2000,
            repeats=1 if quick else 11, warm=1000 if quick else 10_000)}),
        ("seeds per minute", ("seeds_per_minute",), lambda: {"seeds_per_minute": seeds_per_minute(
            (1, 8) if quick else (1, 8, 32, 128), steps=sweep_steps)}),
        ("device scaling", ("device_scaling",), lambda: {"device_scaling": device_scaling(
            (1, 2) if quick else (1, 2, 4), seeds=8 if quick else 32, steps=sweep_steps)}),
        ("one core against all", ("cores",), lambda: {"cores": core_comparison(
            (4, 8) if quick else (10, 12, 14), repeats=2 if quick else 8,
            rounds=1 if quick else 2)}),
    ]
    kept = unfinished_report(args.out)
    earlier = [what for what, keys, _ in sections if all(k in report for k in keys)]
    if earlier:
        report["resumed"] = earlier  # measured by the interrupted run, in its process
    for what, _, section in sections:  # each section kept as it ends: none lost to a
        if what in earlier:  # later one
            print(f"{what}: kept from the interrupted run", flush=True)
            continue
        print(f"{what} …", flush=True)
        report.update(section())
        report["wall_s"] = spent + time.perf_counter() - start
        # Beside --out, or where it could be written (said; the later sections follow it).
        kept = args.kept = write_or_rescue(kept, json.dumps(report, indent=2, default=float),
                                           ".unfinished.json")
    report["wall_s"] = spent + time.perf_counter() - start

    m = report["machine"]
    fma = ("" if "fused_multiply_add" not in m else
           "; multiplies and adds fused (FMA)" if m["fused_multiply_add"] else
           "; no multiply and add fused (XLA's CPU ISA capped at AVX, jaxshield.rounding)")
    md = [f"Benchmarks on {m['cpu_count']} CPUs ({m['processor']}), jax {m['jax']} "
          f"({m['device']}{fma}); ratios are measured in one process, compile excluded. "
          "A look-ahead, shielded-training, learner or plain-DQN ratio is each timed run over "
          "the mean of the two reference runs just before and after it, the median over the "
          "repeats with its quartiles; the other ratios pair runs that alternate."
          + (" A quick bench (`--quick`): fewer depths, seeds and repeats than the full one, "
             "which alone writes the record." if quick else "")
          + (f" Resumed (`--resume`): {_listed(report['resumed'])} measured by an "
             "interrupted run on this machine, the rest by the run that went on from it."
             if report.get("resumed") else ""), "",
          "Look-ahead decision (µs) against the raw cost of its 2^(n+1) − 2 model steps:", "",
          lookahead.markdown(report["lookahead"]),
          "", "What those compiled decisions run, whatever the machine's speed: the "
          "kernels one call launches (each fusion or unfused operation, a loop's body "
          "once per trip) and the sines and cosines it evaluates, the whole tree's against "
          "its raw steps':", "",
          lookahead.counts_markdown(report["lookahead"]),
          "", "The carried tree's decision as the training loop makes it (its renewal: "
          "follow the action taken, grow the new deepest level of A^n states; then the "
          "mask) against the raw cost of its A^n model steps, and the whole tree's "
          "decision over it:", "",
          lookahead.regrow_markdown(report["lookahead"]),
          "", f"One root's decisions as training makes them: {lookahead.BATCH} in one "
          "`lax.scan`, the carried tree passed from each decision to the next, against a "
          "scan over as many sets of distinct states; µs per decision, no call's dispatch "
          "(a call above pays about 15–40 µs of it):", "",
          lookahead.scan_markdown(report["lookahead"]),
          "", "Training, decisions per second (shield `backtrack`, one region per seed, the "
          "tree carried from one decision to the next; in brackets the cost against the "
          "unshielded run and its quartiles; every shielded run sits between two unshielded "
          "runs of the same chunk of training):", "",
          training.markdown(report["training"], report["learn"], depths),
          "", "Compiling one chunk of those training runs (seconds; the carried tree, in "
          "brackets the whole tree grown at every decision):", "",
          training.compile_markdown(report["training"], depths),
          "", "Inside training, the carried tree against the whole tree grown at every "
          "decision (the same runs, bit for bit); the shield's share of a carried decision "
          "(the time it adds to the unshielded runs around it, all seeds) and the "
          "look-ahead's share within it (that less the same shield's at depth 0, its "
          "bookkeeping with no tree), both against the raw cost of the whole tree's model "
          "steps for those seeds (as many distinct states stepped as one fused step, one "
          "set per decision in a `lax.scan`), each paired repeat by repeat: medians over "
          "the repeats, the ratios with their quartiles:", "",
          training.reuse_markdown(report["training"]),
          "", "The look-ahead of those carried runs timed alone: every seed's tree renewed "
          "with the moves of the first chunk its run timed (a seed that stepped and goes on "
          "follows its action; one that reset, backtracked or ended its episode replants) "
          "and its mask taken, in one `lax.scan` of the chunk's decisions, each run between "
          "two runs of the whole tree's raw steps for those seeds; how often a decision "
          "replants some seed's tree, and µs per decision of all the seeds (medians over "
          "the repeats, the ratio with its quartiles):", "",
          training.alone_markdown(report["training"]),
          "", "The published learner (`paper`: 20 sequential single-sample steps per "
          "decision) against one batch step (`batched`), unshielded, decisions per second "
          "over all seeds; each `paper` run between two `batched` runs, the ratio's median "
          "over the repeats with its quartiles:", "",
          _table(report["learners"], [
              ("seeds", "seeds", "d"), ("paper_per_second", "paper / s", ",.0f"),
              ("batched_per_second", "batched / s", ",.0f"),
              ("ratio", "paper time / batched time", lambda r: with_quartiles(r, "ratio"))]),
          "", "The shield-free loop (`shield=\"none\"`) against a plain DQN scan written "
          "in the bench, both with PureJaxRL's CartPole hyperparameters (120-84 MLP, batch "
          "128, lr 2.5e-4, buffer 10 000, learning from 10 000, an update every 10 steps, a "
          "target copy every 500), past the first 10 000 decisions, each run of the loop "
          "between two runs of the plain scan; the ratio's median over the repeats with its "
          "quartiles, above 1 when the loop is faster:", "",
          _table(report["plain"], [
              ("seeds", "seeds", "d"), ("plain_per_second", "plain DQN / s", ",.0f"),
              ("ours_per_second", "jaxshield, shield none / s", ",.0f"),
              ("ratio", "plain time / jaxshield time",
               lambda r: with_quartiles(r, "ratio"))]),
          "", f"Seeds per minute of a sweep (backtrack, depth 4, one region, {sweep_steps} "
          "decisions per seed):", "",
          _table(report["seeds_per_minute"], [
              ("seeds", "seeds", "d"), ("decisions_per_second", "decisions / s", ",.0f"),
              ("seeds_per_minute", "seeds / minute", ",.1f")]),
          "", f"Scaling over forced host devices (XLA_FLAGS device count; they share this "
          f"machine's {m['cpu_count']} cores):", "",
          _table(report["device_scaling"], [
              ("devices", "devices", "d"), ("decisions_per_second", "decisions / s", ",.0f"),
              ("speedup", "speed-up", ".2f"), ("compile_s", "compile s", ".1f")]),
          *_cores_markdown(report["cores"])]
    out = write_or_rescue(args.out, json.dumps(report, indent=2, default=float), ".json")
    md_path = write_or_rescue(os.path.splitext(args.out)[0] + ".md", "\n".join(md) + "\n",
                              ".md")
    if out == args.out:
        os.remove(kept)
    print("\n".join(md))
    print(f"\nwrote {out} and {md_path} in {report['wall_s']:.0f} s")
    return 0 if out == args.out else 1  # rescued elsewhere: said, and not 0
