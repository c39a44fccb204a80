"""Benchmarks, measured as ratios inside one process (ratios in one process), never as timed tests.

``jaxshield bench`` writes ``results/bench.json`` and ``results/bench.md`` with:

- the look-ahead decision against the raw cost of its ``2**(n+1) - 2`` model steps,
- shielded against unshielded training per decision,
- seeds per minute of a sweep for 1, 8, 32 and 128 seeds,
- scaling of one sweep over 1, 2 and 4 (forced host) devices.

The look-ahead rows come from :mod:`jaxshield.bench.lookahead` and the training rows
from :mod:`jaxshield.bench.training`; the scripts in ``experiments/`` call the same
functions.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time

import jax

from jaxshield.config import Config
from jaxshield.results import run

DEFAULT_OUT = "results/bench.json"


def machine() -> dict:
    return {
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "platform": jax.devices()[0].platform,
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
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
print(json.dumps({{"devices": jax.device_count(), "decisions_per_second": res.steps_per_second,
                  "compile_s": res.compile_time}}))
"""


def device_scaling(device_counts=(1, 2, 4), seeds: int = 32, steps: int = 2_000) -> list[dict]:
    """One sweep on 1, 2, 4 forced host devices (each in a fresh process).

    Every device compiles its own copy of the program (:mod:`jaxshield.placement`), so
    the compile time is reported beside the throughput.
    """
    rows = []
    for d in device_counts:
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={d}",
                   JAX_PLATFORMS="cpu")
        out = subprocess.run([sys.executable, "-c", _SCALING.format(steps=steps, seeds=seeds)],
                             capture_output=True, text=True, env=env, timeout=1200)
        if out.returncode != 0:
            raise RuntimeError(f"device scaling with {d} devices failed: {out.stderr[-500:]}")
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    base = rows[0]["decisions_per_second"]
    for r in rows:
        r["speedup"] = r["decisions_per_second"] / base
    return rows


def _table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    head = "| " + " | ".join(c[1] for c in columns) + " |"
    rule = "|" + "---:|" * len(columns)
    body = ["| " + " | ".join(format(r[c[0]], c[2]) for c in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


def main(args) -> int:
    """Run every benchmark and write ``args.out`` (JSON) and the Markdown beside it."""
    from jaxshield.bench import lookahead, training

    quick = bool(getattr(args, "quick", False))
    start = time.perf_counter()
    report = {"machine": machine()}
    print("look-ahead cost …", flush=True)
    report["lookahead"] = lookahead.lookahead_rows(
        depths=(4, 8) if quick else (4, 6, 8, 10, 12, 14), repeats=5 if quick else 30)
    print("training speed …", flush=True)
    depths = (4, 8) if quick else (4, 8, 10)
    report["training"], report["learn"] = training.training_report(
        presets=("paper",) if quick else ("paper", "tuned"),
        seeds=(1, 8) if quick else (1, 8, 32), steps=300 if quick else 1000,
        depths=depths, repeats=1 if quick else 3)
    print("seeds per minute …", flush=True)
    sweep_steps = 500 if quick else 2_000
    report["seeds_per_minute"] = seeds_per_minute((1, 8) if quick else (1, 8, 32, 128),
                                                  steps=sweep_steps)
    print("device scaling …", flush=True)
    report["device_scaling"] = device_scaling((1, 2) if quick else (1, 2, 4),
                                              seeds=8 if quick else 32,
                                              steps=sweep_steps)
    report["wall_s"] = time.perf_counter() - start

    m = report["machine"]
    md = [f"Benchmarks on {m['cpu_count']} CPUs, jax {m['jax']} ({m['device']}); ratios are "
          "paired, measured in one process, compile excluded.", "",
          "Look-ahead decision (µs) against the raw cost of its 2^(n+1) − 2 model steps:", "",
          lookahead.markdown(report["lookahead"]),
          "", "Training, decisions per second (shield `backtrack`, one region per seed; in "
          "brackets the cost against the unshielded run):", "",
          training.markdown(report["training"], report["learn"], depths),
          "", f"Seeds per minute of a sweep (backtrack, depth 4, one region, {sweep_steps} "
          "decisions per seed):", "",
          _table(report["seeds_per_minute"], [
              ("seeds", "seeds", "d"), ("decisions_per_second", "decisions / s", ",.0f"),
              ("seeds_per_minute", "seeds / minute", ",.1f")]),
          "", f"Scaling over forced host devices (XLA_FLAGS device count; they share this "
          f"machine's {m['cpu_count']} cores):", "",
          _table(report["device_scaling"], [
              ("devices", "devices", "d"), ("decisions_per_second", "decisions / s", ",.0f"),
              ("speedup", "speed-up", ".2f"), ("compile_s", "compile s", ".1f")])]
    out = args.out
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out + ".tmp", "w") as f:
        json.dump(report, f, indent=2, default=float)
    os.replace(out + ".tmp", out)
    md_path = os.path.splitext(out)[0] + ".md"
    with open(md_path + ".tmp", "w") as f:
        f.write("\n".join(md) + "\n")
    os.replace(md_path + ".tmp", md_path)
    print("\n".join(md))
    print(f"\nwrote {out} and {md_path} in {report['wall_s']:.0f} s")
    return 0
