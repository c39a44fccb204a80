"""The ``jaxshield`` command: ``train``, ``reproduce``, ``sweep`` and ``bench``.

Every subcommand shares its implementation with the library (``run``, ``paper``,
``bench``); user mistakes end with one line on stderr and exit status 2, never a
traceback.

    jaxshield train --shield backtrack --depth 4 --regions 1 --seeds 8 --out run.npz
    jaxshield sweep --shield none,backtrack --depth 2,4 --regions 1 --out results/sweep --resume
    jaxshield reproduce --quick
    jaxshield bench
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterator

import numpy as np

from jaxshield.args import (
    OneList,
    Parser,
    UsageError,
    cpu_device_count,
    gather_processes,
    host_port,
    in_command_words,
    int_list,
    nonnegative_int,
    path,
    positive_int,
    positive_seconds,
    seed_count,
    split_cpu,
    str_list,
    wait_for_port,
    writable_folder,
)
from jaxshield.catalog import (
    BENCH_OUT,
    MAX_SEEDS,
    QUICK_BENCH_OUT,
    SHIELD_MODES,
    SUPPORTED_ENVS,
    unfinished_report,
)
from jaxshield.config import PRESETS, VIOLATION_MODES, Config
from jaxshield.files import (
    Busy,
    UnreadableFile,
    csv_text,
    drop_leftovers,
    name_too_long,
    read_npz,
    sole_writer,
    write_atomic,
)
from jaxshield.interrupts import INTERRUPTED, run_program
from jaxshield.outputs import (
    check_checkpoint,
    check_checkpoint_name,
    check_output_file,
    is_record,
    record_holding,
    save_then_drop,
)
from jaxshield.progress import counted

# One set of defaults for a first run, Config's own: the command line shows them. (Read
# from its fields, not built: building one checks it against its environment, with JAX.)
DEFAULT = argparse.Namespace(**{f.name: f.default for f in dataclasses.fields(Config)})


def _add_config_args(p: argparse.ArgumentParser, many: bool = False) -> None:
    p.add_argument("--preset", choices=PRESETS, default=DEFAULT.preset,
                   help="the DQN learner: paper (the published one), batched (one batch "
                        "step per decision, cheaper), tuned (a modern DQN)")
    p.add_argument("--env", choices=SUPPORTED_ENVS, default=DEFAULT.env_id, dest="env_id",
                   help="the environment")
    if many:
        p.add_argument("--shield", type=str_list(SHIELD_MODES), default=["none", "backtrack"],
                       action=OneList,
                       help=f"comma-separated shield modes ({', '.join(SHIELD_MODES)})")
        p.add_argument("--depth", type=int_list, default=[DEFAULT.depth], action=OneList,
                       help="comma-separated look-ahead depths")
        p.add_argument("--regions", type=int_list, default=[DEFAULT.invalid_regions],
                       action=OneList,
                       help="comma-separated numbers of random invalid regions per seed")
    else:
        p.add_argument("--shield", choices=SHIELD_MODES, default=DEFAULT.shield,
                       help="none: no look-ahead (the baseline); mask: mask unsafe actions, "
                            "no fallback; reset: reset at a dead end; backtrack: return to "
                            "an earlier state")
        p.add_argument("--depth", type=int, default=DEFAULT.depth,
                       help="look-ahead depth n (2^n paths per decision)")
        p.add_argument("--regions", type=int, default=DEFAULT.invalid_regions,
                       help="random invalid regions per seed (0: nothing is unsafe)")
    p.add_argument("--memory", type=int, default=DEFAULT.memory,
                   help="states kept for backtracking (m)")
    p.add_argument("--thresh", type=int, default=DEFAULT.thresh,
                   help="backtrack at least this many states (<= --memory)")
    p.add_argument("--on-violation", choices=VIOLATION_MODES, default=DEFAULT.on_violation,
                   help="what entering an invalid region does")
    p.add_argument("--steps", type=positive_int, default=DEFAULT.total_steps,
                   help="decisions per seed")
    p.add_argument("--seeds", type=seed_count, default=8,
                   help=f"number of seeds (0 … N-1; N <= {MAX_SEEDS:,})")
    p.add_argument("--chunk", type=positive_int, default=None,
                   help="decisions per compiled chunk (default: at most 10 chunks, shorter "
                        "ones when a chunk would take more than a few seconds)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from its checkpoint")
    p.add_argument("--quiet", action="store_true", help="no cost estimate, no progress bar")
    p.add_argument("--cpu-devices", type=cpu_device_count, metavar="N",
                   help="split the CPU into N devices (about a core each; N <= 1024) and lay "
                        "the seeds over them: faster long runs, compiled once, the same "
                        "results (default: one device)")
    g = p.add_argument_group(
        "several hosts", "start the same command on every host; each writes its own seeds' "
        "results (train: a .processN suffix on --out; sweep: a processN/ subfolder)")
    g.add_argument("--coordinator", metavar="HOST:PORT", type=host_port,
                   help="address of process 0 (jax.distributed.initialize; default: none, "
                        "one process)")
    g.add_argument("--num-processes", type=positive_int, metavar="N",
                   help="number of processes in all (default: 1)")
    g.add_argument("--process-id", type=nonnegative_int, metavar="I",
                   help="this process, 0 … N-1 (default: 0)")
    g.add_argument("--join-timeout", type=positive_seconds, default=300.0, metavar="S",
                   help="seconds to wait for the coordinator and the other processes")


def start_jax(args: argparse.Namespace) -> tuple[list | None, int | None]:
    """Set JAX up as the flags ask, before anything starts its backend.

    Returns:
      ``(devices, process)``: the devices to lay the seeds over (None: JAX's default)
      and this process's index among several (None: alone).
    """
    import jax

    if args.cpu_devices is not None:
        split_cpu(args.cpu_devices, "jaxshield")
    process = join_processes(args)
    return (jax.devices("cpu") if args.cpu_devices is not None else None), process


def join_processes(args: argparse.Namespace) -> int | None:
    """Join the other hosts when asked: ``-> this process's index``, or None if alone."""
    if args.coordinator is None:
        if args.num_processes is not None or args.process_id is not None:
            raise UsageError("jaxshield: error: --num-processes and --process-id need "
                             "--coordinator HOST:PORT")
        return None
    if (args.num_processes is None) != (args.process_id is None):
        raise UsageError("jaxshield: error: give both --num-processes and --process-id "
                         "(or neither, to detect them from the cluster)")
    if args.process_id is not None and args.process_id >= args.num_processes:
        raise UsageError(f"jaxshield: error: --process-id {args.process_id} must be below "
                         f"--num-processes {args.num_processes}")
    # JAX aborts the process when a peer never comes: meet them first, in Python.
    if args.process_id == 0:
        gather_processes(args.coordinator, args.num_processes - 1, args.join_timeout)
    elif args.process_id is not None:
        wait_for_port(args.coordinator, args.join_timeout)
    import jax

    try:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes,
                                   process_id=args.process_id,
                                   initialization_timeout=max(1, round(args.join_timeout)))
    except (RuntimeError, ValueError) as e:  # an unreachable or malformed address
        raise UsageError(f"jaxshield: error: cannot join {args.coordinator!r}: "
                         f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    return jax.process_index()


def _per_process(path: str, index: int | None, folder: bool = False) -> str:
    """``path`` for this process: unchanged alone, else tagged ``processN``."""
    if index is None:
        return path
    if folder:
        return os.path.join(path, f"process{index}")
    stem, ext = os.path.splitext(path)
    return f"{stem}.process{index}{ext}"


# The configuration fields the command line sets, each by its option.
OPTIONS = {"preset": "--preset", "env_id": "--env", "shield": "--shield", "depth": "--depth",
           "memory": "--memory", "thresh": "--thresh", "invalid_regions": "--regions",
           "on_violation": "--on-violation", "total_steps": "--steps"}


def in_cli_words(message: str) -> str:
    """A configuration's error in the command line's words
    (:func:`jaxshield.args.in_command_words` with :data:`OPTIONS`)."""
    return in_command_words(message, OPTIONS)


def _config(args, shield: str, depth: int, regions: int) -> Config:
    try:
        return Config(preset=args.preset, env_id=args.env_id, shield=shield, depth=depth,
                      memory=args.memory, thresh=args.thresh, invalid_regions=regions,
                      on_violation=args.on_violation, total_steps=args.steps)
    except ValueError as e:
        raise UsageError(f"jaxshield: error: {in_cli_words(str(e))}") from None


def _summary_line(name: str, res) -> str:
    """One line on a finished run (``res`` None or without seeds: a process with none)."""
    if res is None or not res.num_seeds:
        return (f"{name}: no seeds on this process's devices (the seeds fill fewer devices "
                "than the run has); nothing written")
    solved, rate = res.solved_at, res.steps_per_second
    speed = (f"{rate:,.0f} decisions/s" if np.isfinite(rate) else
             "decisions/s not known (its checkpoint recorded no time)")
    episodes = int(np.median(res.episodes))
    return (f"{name}: {counted(res.num_seeds, 'seed')}, episodes {episodes} (median), "
            f"solved {np.mean(~np.isnan(solved)):.0%}, violations {int(res.violations.sum())}, "
            f"backtracks {int(res.backtracks.sum())}, resets {int(res.resets.sum())}, "
            f"halted {int(res.halted.sum())}, {speed}")


def _say(args, line: str | None) -> None:
    """A line on stderr before a run (unless ``--quiet``)."""
    if line and not args.quiet:
        sys.stderr.write(f"jaxshield: {line}\n")
        sys.stderr.flush()


def _cost_line(cfg: Config, seeds, devices, label: str | None = None) -> str:
    from jaxshield.results import estimate

    try:
        cost = estimate(cfg, seeds, devices, check=True)  # a tree too large: refused here
    except ValueError as e:
        raise UsageError(f"jaxshield: error: {in_cli_words(str(e))}") from None
    return f"{label + ': ' if label else ''}{cost.describe()}"


def _local_seeds(args, devices) -> list[int]:
    """The seeds this process runs (with several processes, its own share)."""
    from jaxshield import placement
    from jaxshield.results import resolve_seeds

    return placement.layout(resolve_seeds(args.seeds), devices).local_seeds.tolist()


def _resumable(cfg: Config, args, devices):
    """``path -> decisions done`` of the checkpoint there (:func:`jaxshield.results.resumable`),
    a mismatch named in the command line's options."""
    from jaxshield.results import resumable

    def done(path: str) -> int:
        try:
            return resumable(cfg, args.seeds, path, devices)
        except UnreadableFile:
            raise
        except ValueError as e:
            raise UsageError(f"jaxshield: error: {in_cli_words(str(e))}") from None

    return done


def another_run(path: str, cfg: Config, seeds) -> str | None:
    """What makes the file at ``path`` another run than ``cfg`` over ``seeds`` (None: no
    file there, or the results of this very run, which a rerun computes again bit for
    bit). A file of this package that holds no results (a checkpoint) is another run."""
    from jaxshield.results import load

    if not os.path.exists(path):
        return None
    try:
        res = load(path)
    except UnreadableFile as e:
        meta, _ = read_npz(path, "file", arrays=False)  # ours: its metadata reads
        return "a checkpoint, not results" if "identity" in meta else str(e)
    return stored_difference(res, cfg, seeds)


@contextlib.contextmanager
def sole(what: str, lock: str) -> Iterator[None]:
    """:func:`jaxshield.files.sole_writer` for a command: another run writing ``what``
    is a :class:`UsageError` (one line, exit status 2) before any work."""
    stack = contextlib.ExitStack()
    try:
        stack.enter_context(sole_writer(lock, repr(what)))
    except Busy as e:
        raise UsageError(f"jaxshield: error: {e}") from None
    with stack:
        yield


def _refuse_a_record(out: str) -> None:
    """A :class:`UsageError` for an ``--out`` in a committed record folder."""
    record = record_holding(out)
    if record is not None:
        raise UsageError(f"jaxshield: error: --out {out!r} is in {record}/, a committed "
                         "record, which only its own command writes; choose another path")


def cmd_train(args) -> int:
    from jaxshield.results import run

    cfg = _config(args, args.shield, args.depth, args.regions)  # checked before joining
    devices, process = start_jax(args)  # (a configuration does not start JAX's backend)
    cost = _cost_line(cfg, args.seeds, devices)  # a tree too large: refused, no folder made
    out = _per_process(args.out, process)
    _refuse_a_record(out)
    if name_too_long(out) is None:  # (--out's own: below) refused before its folder is made
        check_checkpoint_name(out + ".ckpt")
    out = check_output_file(out, args.force)
    # No other run writes --out meanwhile, under any name (a link's lock is its target's),
    # nor its checkpoint (another run's --out may be named so).
    ckpt = args.checkpoints = out + ".ckpt"  # (args.checkpoints: what Ctrl-C kept)
    with sole(out, os.path.realpath(out) + ".lock"), sole(ckpt, os.path.realpath(ckpt) +
                                                          ".lock"):
        drop_leftovers(out)
        drop_leftovers(ckpt)
        note = check_checkpoint(ckpt, args.resume, args.force, "--force",
                                _resumable(cfg, args, devices))
        # Resuming this very run (its checkpoint checked above) finishes what was started;
        # a process with no seeds (they fill other processes' devices) writes nothing.
        seeds = _local_seeds(args, devices)
        finishing = args.resume and os.path.exists(ckpt)
        why = None if args.force or finishing or not seeds else another_run(out, cfg, seeds)
        if why is not None:
            raise UsageError(f"jaxshield: error: --out {out!r} holds another run ({why}); "
                             "choose another path or pass --force to replace it")
        _say(args, note)
        _say(args, cost)
        res = run(cfg, args.seeds, chunk_steps=args.chunk, progress=not args.quiet,
                  checkpoint=ckpt, resume=args.resume, devices=devices, keep_checkpoint=True,
                  restart=args.force and not args.resume)
        if res.num_seeds and save_then_drop(res, out, ckpt) != out:
            return 1
        print(_summary_line(os.path.basename(out), res))
        return 0


def sweep_name(shield: str, depth: int, regions: int) -> str:
    """A sweep point's name; the unshielded point never looks ahead, so its depth is 0."""
    return f"{shield}-depth{0 if shield == 'none' else depth}-regions{regions}"


def _sweep_grid(args) -> dict[str, Config]:
    """Every point of the sweep, validated before any runs (names match the configs)."""
    grid = {}
    for s in args.shield:
        for d in args.depth:
            for k in args.regions:
                depth = 0 if s == "none" else d
                grid[sweep_name(s, depth, k)] = _config(args, s, depth, k)
    return grid


def stored_difference(res, cfg: Config, seeds) -> str | None:
    """What differs between stored results (a sweep point, ``train``'s ``--out``) and the
    run requested (None: nothing)."""
    from jaxshield.checkpoint import config_difference

    why = config_difference(res.config, cfg.to_dict())
    if why is not None:
        return in_cli_words(why)
    if seeds is not None and sorted(res.seeds.tolist()) != sorted(seeds):
        return f"seeds {res.seeds.tolist()} there, {list(seeds)} asked"
    return None


# The columns of sweep.csv, one row per point (:func:`_sweep_row`).
SWEEP_FIELDS = ("name", "shield", "depth", "regions", "seeds", "solved_fraction",
                "solved_median", "violations", "backtracks", "resets", "halted",
                "decisions_per_second")


def _is_sweep_table(path: str) -> bool:
    """Whether ``path`` is a ``sweep.csv`` a sweep wrote (its header is ours)."""
    try:
        with open(path, encoding="utf-8") as f:
            return f.readline().rstrip("\r\n") == ",".join(SWEEP_FIELDS)
    except (OSError, UnicodeDecodeError):
        return False


def _sweep_row(name: str, cfg: Config, res) -> dict:
    solved = ~np.isnan(res.solved_at)
    return {"name": name, "shield": cfg.shield, "depth": cfg.depth,
            "regions": cfg.invalid_regions, "seeds": res.num_seeds,
            "solved_fraction": float(np.mean(solved)),
            "solved_median": float(np.nanmedian(res.solved_at)) if solved.any()
            else float("nan"),
            "violations": int(res.violations.sum()),
            "backtracks": int(res.backtracks.sum()), "resets": int(res.resets.sum()),
            "halted": int(res.halted.sum()), "decisions_per_second": res.steps_per_second}


def _earlier_points(out: str, configs: dict, args, seeds) -> tuple[list[dict], list[str]]:
    """The table rows of points in ``out`` outside this sweep's grid that an earlier
    sweep with the same settings and seeds stored (another depth, shield or region
    count), in name order: a sweep that adds depths to a folder extends its table. And
    the names of the points there that it leaves out (other settings or seeds: a table
    of one sweep's settings), for the sweep to say."""
    from jaxshield.results import load

    rows, other = [], []
    for file in sorted(os.listdir(out)):
        name = file[:-len(".npz")]
        if not file.endswith(".npz") or file.endswith(".ckpt.npz") or name in configs:
            continue
        try:
            res = load(os.path.join(out, file))
            there = res.config
            cfg = _config(args, there["shield"], there["depth"], there["invalid_regions"])
        except (UnreadableFile, UsageError, KeyError, TypeError, OSError):
            continue
        if sweep_name(cfg.shield, cfg.depth, cfg.invalid_regions) != name:
            continue  # not a sweep point's results
        if stored_difference(res, cfg, seeds) is None:
            rows.append(_sweep_row(name, cfg, res))
        else:
            other.append(name)
    return rows, other


def cmd_sweep(args) -> int:
    if not args.out.strip():  # (a blank one would be a folder named so)
        raise UsageError("jaxshield: error: --out is empty; give a folder path such as "
                         "results/sweep")
    _refuse_a_record(args.out)
    configs = _sweep_grid(args)  # checked before joining other processes
    devices, process = start_jax(args)  # (a configuration does not start JAX's backend)
    # Every point's tree and replay checked against memory before the folder is made.
    costs = {name: _cost_line(cfg, args.seeds, devices, name) for name, cfg in configs.items()}
    seeds = _local_seeds(args, devices)  # the seeds a stored point must hold
    if not seeds:  # they fill other processes' devices: no folder, no file
        print(_summary_line(_per_process(args.out, process, folder=True), None))
        return 0
    out = args.checkpoints = writable_folder(_per_process(args.out, process, folder=True))
    with sole(out, os.path.join(out, ".sweep.lock")):  # no other sweep writes it meanwhile
        return _sweep_into(out, args, configs, costs, devices, seeds)


def _sweep_into(out: str, args, configs: dict, costs: dict, devices, seeds) -> int:
    """:func:`cmd_sweep` once it holds the folder ``out``."""
    from jaxshield.results import load, run

    for name in [*configs, "sweep"]:
        drop_leftovers(os.path.join(out, f"{name}.{'csv' if name == 'sweep' else 'npz'}"))
        drop_leftovers(os.path.join(out, f"{name}.ckpt.npz"))
    table = check_output_file(os.path.join(out, "sweep.csv"), args.recompute,
                              flag="the sweep table", ours=_is_sweep_table,
                              what="a sweep table of jaxshield", force_flag="--recompute",
                              example="sweep.csv")
    stored, notes = {}, {}
    for name, cfg in configs.items():  # every point is checked before any runs
        path = os.path.join(out, f"{name}.npz")
        if os.path.isdir(path):
            raise UsageError(f"jaxshield: error: {path!r} is a folder; move it away or use "
                             "another --out")
        if os.path.exists(path):
            try:
                res = load(path)
            except UnreadableFile as e:
                if not args.recompute:
                    raise UsageError(f"jaxshield: error: {e}; remove it, or pass "
                                     "--recompute to replace it") from None
                res = None
            why = "unreadable" if res is None else stored_difference(res, cfg, seeds)
            if why is None:
                stored[name] = res
                continue
            if not args.recompute:
                raise UsageError(f"jaxshield: error: {path!r} holds another run ({why}); "
                                 "use another --out, or --recompute to replace it")
        notes[name] = check_checkpoint(
            os.path.join(out, f"{name}.ckpt.npz"), args.resume, args.recompute,
            "--recompute", _resumable(cfg, args, devices))
    rows, elsewhere = [], []  # elsewhere: points whose results went to a temporary file
    for name, cfg in configs.items():
        if name in stored:
            print(f"{name}: done, skipped (same configuration and seeds)")
            res = stored[name]
        else:
            _say(args, notes[name] and f"{name}: {notes[name]}")
            _say(args, costs[name])
            point = os.path.join(out, f"{name}.ckpt.npz")
            res = run(cfg, args.seeds, chunk_steps=args.chunk, progress=not args.quiet,
                      label=name, checkpoint=point, resume=args.resume, devices=devices,
                      keep_checkpoint=True, restart=args.recompute and not args.resume)
            path = os.path.join(out, f"{name}.npz")
            saved = save_then_drop(res, path, point)  # saved before anything is printed
            print(_summary_line(name, res))
            if saved != path:
                elsewhere.append(name)  # not in the folder: not in its table
                continue
        rows.append(_sweep_row(name, cfg, res))
    earlier, other = _earlier_points(out, configs, args, seeds)
    write_atomic(table, csv_text(rows + earlier, SWEEP_FIELDS))
    print(f"wrote {table}")
    if other:
        print(f"(it leaves out {len(other)} point{'s' * (len(other) > 1)} in {out} stored "
              f"with other settings or seeds: {', '.join(other)})")
    if elsewhere:
        sys.stderr.write(f"jaxshield: the results of {', '.join(elsewhere)} could not be "
                         f"written in {out!r} (saved where said above); they are not in its "
                         "table, and a sweep into it runs them again\n")
        return 1
    return 0


def cmd_reproduce(rest: list[str]) -> int:
    from jaxshield.studies import main as study_main

    return study_main("paper", rest, prog="jaxshield reproduce")


def cmd_bench(args) -> int:
    report = "a benchmark report of jaxshield"
    if args.out is None:
        args.out = QUICK_BENCH_OUT if args.quick else BENCH_OUT
    stem, ext = os.path.splitext(args.out)
    # Its Markdown twin is the stem's .md: results/bench would be the record's. (An empty
    # path or a folder: check_output_file's own words.)
    if ext != ".json" and args.out.strip() and not os.path.isdir(args.out):
        raise UsageError(f"jaxshield: error: --out {args.out!r}: the report is JSON and a "
                         "Markdown copy goes beside it; give a .json path")
    from jaxshield.bench import is_full_report, is_report

    record_md = os.path.splitext(BENCH_OUT)[0] + ".md"
    if args.quick and (is_record(args.out, BENCH_OUT) or is_record(stem + ".md", record_md)):
        sys.stderr.write(f"jaxshield: a quick bench: writing {QUICK_BENCH_OUT}, not the "
                         f"committed record {args.out}\n")  # never the record, nor its twin
        args.out = QUICK_BENCH_OUT
        stem = os.path.splitext(args.out)[0]
    check_output_file(args.out, args.force, ours=is_report, what=report, example="bench.json")
    unfinished = unfinished_report(args.out)
    for kept, holds in ((args.out, "a full bench report"),
                        (unfinished, "the sections a full bench did before it stopped")):
        if args.quick and not args.force and is_full_report(kept):
            where = f"--out {kept!r}" if kept == args.out else f"{kept!r} (beside --out)"
            raise UsageError(f"jaxshield: error: {where} holds {holds}, which a "
                             "quick bench would replace; give another path, or pass "
                             "--force to replace it")
    md = stem + ".md"
    check_output_file(md, args.force, flag="the Markdown report beside --out",
                      ours=is_report, what=report)
    check_output_file(unfinished, args.force,
                      flag="the unfinished report beside --out", ours=is_report, what=report)
    if not args.quick and not args.resume and not args.force and is_full_report(unfinished):
        raise UsageError(f"jaxshield: error: {unfinished!r} (beside --out) holds the sections a "
                         "full bench did before it stopped; pass --resume to go on from "
                         "them, or --force to measure them again")
    from jaxshield.bench import main as bench_main

    return bench_main(args)


def parser() -> argparse.ArgumentParser:
    p = Parser(prog="jaxshield", description="Shielded DQN with look-ahead and backtracking.")
    p.add_argument("--version", action="version", version=f"jaxshield {_version()}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    t = sub.add_parser("train", help="train one configuration over seeds",
                       description="Train one configuration over seeds; the defaults are a "
                                   "first run worth looking at (the same as Config()'s).")
    _add_config_args(t)
    t.add_argument("--out", type=path, default="results/train.npz", help="results file (.npz); its "
                   "checkpoint is OUT.ckpt")
    t.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a jaxshield results file or holds "
                        "another run's results, and start over instead of resuming an "
                        "interrupted run (its checkpoint OUT.ckpt is replaced too, whatever "
                        "file is there)")
    s = sub.add_parser("sweep", help="train a grid of configurations, skipping finished ones",
                       description="Train every combination of --shield, --depth and "
                                   "--regions; a point already stored with the same "
                                   "configuration and seeds is skipped.")
    _add_config_args(s, many=True)
    s.add_argument("--out", type=path, default="results/sweep", help="output folder")
    s.add_argument("--recompute", action="store_true",
                   help="recompute a stored point whose configuration or seeds differ, "
                        "start over an interrupted one, and replace what is at the points' "
                        "files, their checkpoints and sweep.csv even if a sweep did not "
                        "write it (default: stop with an error naming the difference)")
    sub.add_parser("reproduce", help="reproduce the paper's figures (see --help)",
                   add_help=False)
    b = sub.add_parser("bench", help="benchmarks: look-ahead cost, training speed, scaling",
                       description="Measure the look-ahead against its raw model steps, "
                                   "shielded against unshielded training, the learners, "
                                   "the loop against a plain DQN and the scaling over "
                                   "devices, as ratios in one process (the README's Speed).")
    b.add_argument("--out", type=path, help="results JSON, Markdown beside it (default: "
                   f"{BENCH_OUT}; with --quick {QUICK_BENCH_OUT}, never the committed record)")
    b.add_argument("--quick", action="store_true", help="fewer depths, seeds and repeats")
    b.add_argument("--force", action="store_true",
                   help="replace --out even if it is not a benchmark report, and measure "
                        "again the sections an interrupted full bench kept beside it")
    b.add_argument("--resume", action="store_true",
                   help="go on from the sections an interrupted bench of the same kind "
                        "kept beside --out on this machine (<stem>.unfinished.json), "
                        "measuring only the others")
    return p


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxshield")
    except PackageNotFoundError:
        return "(not installed)"


def _kept(command: str | None, args) -> str:
    """What an interrupted or failed ``command`` kept, in words: a bench's sections done,
    if any (empty for the other commands)."""
    if command != "bench" or args is None or not args.out:
        return ""
    kept = getattr(args, "kept", None) or unfinished_report(args.out)  # (or their rescue)
    if not os.path.exists(kept):
        return ""
    again = ("; the same command with --resume goes on from them"
             if kept == unfinished_report(args.out) else "")  # (not from a rescue's)
    return f" (the sections done are in {kept}{again})"


def _checkpointed(where: str | None) -> str:
    """What an interrupted ``train`` or ``sweep`` kept, in words: ``where`` is the
    run's checkpoint, or the sweep's folder (its points' checkpoints and results), None
    before the run knew it."""
    if where is not None and os.path.isdir(where):
        kept = any(f.endswith(".npz") for f in os.listdir(where))
    else:
        kept = where is not None and os.path.exists(where)
    if not kept:
        return " (before any chunk was done: nothing was kept)"
    return " (completed chunks are checkpointed: run it again with --resume)"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command, args = (argv[0] if argv else None), None
    try:
        if command == "reproduce":
            return cmd_reproduce(argv[1:])
        args = parser().parse_args(argv)
        return {"train": cmd_train, "sweep": cmd_sweep, "bench": cmd_bench}[args.command](args)
    except UsageError as e:
        sys.stderr.write(f"{e}\n")
        return 2
    except ValueError as e:  # a bad configuration value, named by Config
        sys.stderr.write(f"jaxshield: error: {e}\n")
        return 2
    except OSError as e:  # the machine, not the arguments: a full disk, a lost folder
        where = f" ({e.filename!r})" if getattr(e, "filename", None) else ""
        sys.stderr.write(f"jaxshield: error: {e.strerror or e}{where}{_kept(command, args)}\n")
        return 1
    except KeyboardInterrupt:
        again = (_checkpointed(getattr(args, "checkpoints", None))
                 if command in ("train", "sweep") else _kept(command, args))
        sys.stderr.write(f"jaxshield: interrupted{again}\n")
        return INTERRUPTED


def entry() -> None:
    """``python -m jaxshield.cli``: :func:`main` run as a program
    (:func:`jaxshield.interrupts.run_program`). The ``jaxshield`` console script and
    ``python -m jaxshield`` are :func:`jaxshield.__main__.entry`, which loads this module
    inside :func:`jaxshield.interrupts.loading` first."""
    run_program(main, prog="jaxshield")


if __name__ == "__main__":
    entry()
