"""``run(cfg, seeds) -> Results``: build once, jit once, run every seed, return host arrays.

The seeds are ``vmap``-ped through one compiled training loop per device (blocks of
seeds laid out by :mod:`jaxshield.placement`), cut into chunks of decisions so that
progress can be shown and checkpoints written without a host sync inside a chunk; since
iteration ``t`` draws from ``fold_in(key, t)``, a chunked run equals a single scan
exactly. The result holds per-episode arrays ``[seeds, episodes]`` (NaN-padded) and
per-seed totals, and round-trips through :meth:`Results.save` / :func:`load`.

>>> from jaxshield import Config, run
>>> res = run(Config(total_steps=300), seeds=2, progress=False)
>>> res.episode_returns.shape[0], res.violations.shape
(2, (2,))
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import jax
import numpy as np

from jaxshield import checkpoint as ckpt
from jaxshield import metrics as M
from jaxshield import placement, rounding
from jaxshield.checks import short, static_int
from jaxshield.config import Config, NotAConfig
from jaxshield.envs import SolveRules, spec
from jaxshield.files import UnreadableFile, read_npz, write_atomic
from jaxshield.lookahead import memory_limit, tree_bytes, tree_steps
from jaxshield.placement import resolve_seeds, seed_keys
from jaxshield.progress import (
    Clock,
    Cost,
    chunk_length,
    compile_done,
    progress_bar,
    status,
)
from jaxshield.runner import STEP_FIELDS, check_memory
from jaxshield.train import make_parts

# Events counted per episode (``Results.episode_<name>``) and per seed (``Results.<name>``).
EVENT_FIELDS = ("violations", "backtracks", "resets", "dead_ends", "interventions")
# ... and the per-decision flag (``STEP_FIELDS``) each one counts.
EVENT_FLAGS = {"violations": "violation", "backtracks": "backtrack", "resets": "reset",
               "dead_ends": "dead_end", "interventions": "intervention"}
# The columns of :meth:`Results.episodes_table`, one row per finished episode.
EPISODE_COLUMNS = ("seed", "episode", "score", "length", *EVENT_FIELDS)
TOTAL_FIELDS = ("violations", "backtracks", "resets", "dead_ends", "interventions", "halted",
                "halted_at_episode", "halted_at_step", "solved_at", "solved_at_mean195",
                "solved_at_mean475", "episodes", "env_steps")


@dataclass(frozen=True)
class Results:
    """What a run returns (host NumPy arrays; ``S`` seeds, ``E`` episodes).

    ``E`` is the most episodes any seed finished; a seed's rows are NaN after its last
    finished episode (an episode still running at the end is not counted).

    Fields:
      config: ``Config.to_dict()`` of the run.
      seeds: int ``[S]``.
      episode_returns: float ``[S, E]``, each episode's score (the return of the
        surviving trajectory).
      episode_lengths: float ``[S, E]``, its real steps (undone ones too).
      episode_violations, episode_backtracks, episode_resets, episode_dead_ends,
        episode_interventions: float ``[S, E]``, its events.
      violations, backtracks, resets, dead_ends, interventions: int ``[S]``, totals
        over all decisions.
      halted: bool ``[S]``.
      halted_at_episode: float ``[S]``, the 1-based episode of the halt, NaN if none.
      halted_at_step: float ``[S]``, the 0-based decision of the halt, NaN if none.
      solved_at, solved_at_mean195, solved_at_mean475: float ``[S]``, the 1-based
        episode by which CartPole's rule held (the paper's: a score ``>= 190`` twice;
        a 100-episode mean ``>= 195``; ``>= 475``), NaN if never (always, for other
        environments).
      episodes, env_steps: int ``[S]``, finished episodes and real environment steps.
      wall_time, compile_time: float seconds, the whole run (compile included) and
        its compiling; a resumed run's summed over its calls (those of the call that
        finished it alone, from a checkpoint of an earlier version, which records none).
      steps_per_second: float, decisions per second over all seeds, compile excluded;
        a resumed run's over all its parts (:func:`decision_rate`).

    :func:`run` returns one; :func:`summarise` builds one from per-decision arrays:

    >>> from jaxshield.runner import STEP_FIELDS
    >>> steps = {k: np.zeros((2, 6), dt) for k, dt in STEP_FIELDS.items()}  # 2 seeds, 6 steps
    >>> steps["done"][0, [2, 5]] = steps["done"][1, 3] = True  # 2 and 1 episodes end
    >>> res = summarise(Config().to_dict(), np.arange(2), steps, 1.0, 0.5, 12.0)
    >>> res.episode_lengths.tolist(), res.episodes.tolist(), res.violations.shape
    ([[0.0, 0.0], [0.0, nan]], [2, 1], (2,))
    """

    config: dict  # Config.to_dict() of the run
    seeds: np.ndarray  # int [S]
    episode_returns: np.ndarray  # [S, E] score = return of the surviving trajectory
    episode_lengths: np.ndarray  # [S, E] real steps taken (undone ones too)
    episode_violations: np.ndarray  # [S, E]
    episode_backtracks: np.ndarray  # [S, E]
    episode_resets: np.ndarray  # [S, E]
    episode_dead_ends: np.ndarray  # [S, E]
    episode_interventions: np.ndarray  # [S, E]
    violations: np.ndarray  # [S] totals over all decisions
    backtracks: np.ndarray  # [S]
    resets: np.ndarray  # [S]
    dead_ends: np.ndarray  # [S]
    interventions: np.ndarray  # [S]
    halted: np.ndarray  # bool [S]
    halted_at_episode: np.ndarray  # [S] 1-based episode of the halt, NaN if none
    halted_at_step: np.ndarray  # [S] 0-based decision of the halt, NaN if none
    # CartPole's solve rules (all NaN for other environments, whose scores they don't fit):
    solved_at: np.ndarray  # [S] paper rule (score >= 190 twice), 1-based episode or NaN
    solved_at_mean195: np.ndarray  # [S] 100-episode mean >= 195
    solved_at_mean475: np.ndarray  # [S] 100-episode mean >= 475
    episodes: np.ndarray  # int [S] finished episodes
    env_steps: np.ndarray  # int [S] real environment steps
    wall_time: float  # seconds, compile included
    compile_time: float  # seconds spent compiling (initialisation and chunks, every device)
    steps_per_second: float  # decisions per second over all seeds (every part), compile excluded

    @property
    def num_seeds(self) -> int:
        return int(self.seeds.shape[0])

    def save(self, path: str | os.PathLike, overwrite: bool = False) -> None:
        """Write an ``.npz`` atomically (a temporary file, then a rename).

        Unless ``overwrite``, a file at ``path`` is never replaced, not even one that
        appears while the results are written (:func:`jaxshield.files.write_atomic`).

        Raises:
          ValueError: ``path`` is not a path, names no file (empty, a folder's name
            ending in a separator) or is an existing folder, or ``overwrite`` is not a
            bool, in one line.
          FileExistsError: a file is at ``path`` and ``overwrite`` is ``False``.
        """
        if not isinstance(overwrite, bool | np.bool_):
            raise ValueError(f"overwrite={overwrite!r} is invalid: must be True or False")
        try:
            path = os.fspath(path)
        except TypeError:
            raise ValueError(f"path={path!r} is invalid: give a file path (str or "
                             "os.PathLike)") from None
        if not path.strip() or os.path.basename(path) in ("", os.curdir, os.pardir):
            raise ValueError(f"path={path!r} is invalid: it names no file; give a file path "
                             "such as run.npz")
        if os.path.isdir(path):
            raise ValueError(f"path={path!r} is invalid: it is a folder; give a file path "
                             "such as run.npz")
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        scalars = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                   if isinstance(getattr(self, f.name), float)}
        meta = json.dumps({"config": self.config, "scalars": scalars})
        write_atomic(path, lambda f: np.savez(f, __meta__=np.array(meta), **arrays),
                     overwrite=overwrite)

    def episodes_table(self) -> list[dict]:
        """Tidy rows ``{seed, episode, score, length, violations, …}`` for a CSV."""
        rows = []
        for i, seed in enumerate(self.seeds):
            for e in range(int(self.episodes[i])):
                rows.append({
                    "seed": int(seed), "episode": e + 1,
                    "score": float(self.episode_returns[i, e]),
                    "length": int(self.episode_lengths[i, e]),
                    **{k: int(getattr(self, f"episode_{k}")[i, e])
                       for k in EVENT_FIELDS},
                })
        return rows


def load(path: str | os.PathLike) -> Results:
    """Read a :class:`Results` written by :meth:`Results.save`.

    Returns:
      The :class:`Results` as saved: the same fields, per-episode arrays ``[S, E]`` and
      per-seed arrays ``[S]`` with their dtypes, ``config`` as a dict.

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: the file is not a results file of this package (one line).

    >>> import os, tempfile
    >>> from jaxshield.runner import STEP_FIELDS
    >>> steps = {k: np.zeros((1, 5), dt) for k, dt in STEP_FIELDS.items()}  # 1 seed, 5 steps
    >>> res = summarise(Config().to_dict(), np.arange(1), steps, 1.0, 0.5, 10.0)
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     res.save(os.path.join(folder, "results.npz"))
    ...     back = load(os.path.join(folder, "results.npz"))
    >>> back.seeds.tolist(), back.episode_returns.shape, back.wall_time, back.config == res.config
    ([0], (1, 0), 1.0, True)
    """
    meta, arrays = read_npz(path, "results file")
    names = {f.name for f in dataclasses.fields(Results)}
    try:
        return Results(config=meta["config"], **arrays, **meta["scalars"])
    except (KeyError, TypeError):
        missing = sorted(names - set(arrays) - set(meta.get("scalars", {})) - {"config"})
        raise UnreadableFile(f"results file {os.fspath(path)!r} is not a results file of "
                             f"this version of jaxshield (missing: {', '.join(missing) or '?'})"
                             ) from None


# Rough costs on one CPU core: seconds per model step of a look-ahead tree, and per
# decision of each preset's learner, as ``(once per decision, per seed)``. They lie
# between the benchmarks of an idle machine (README, Speed) and runs on a busy shared
# one, which take several times longer; they only size the chunks and the estimate
# shown before a run, and the progress bar measures the real rate.
_SECONDS_PER_NODE = 20e-9
_LEARNER_SECONDS = {"paper": (400e-6, 35e-6), "batched": (150e-6, 10e-6),
                    "tuned": (100e-6, 40e-6)}


def estimate(cfg: Config, seeds: int | Sequence[int] = 8,
             devices: Sequence[jax.Device] | None = None, done: int = 0,
             check: bool = False) -> Cost:
    """What ``run(cfg, seeds, devices=devices)`` will cost: the look-ahead tree, its
    memory, and a rough time from the model steps of a decision and the preset's learner.

    A run carries its tree (:mod:`jaxshield.canopy`): a decision that follows it steps
    the ``A**depth`` new leaves, and only a reset, a backtrack or a new episode steps the
    whole tree again, so the time is priced at the leaves.

    Nothing is compiled or run; ``done`` decisions already made (a resume) are left out.
    ``check``: first refuse, as ``run`` does, trees or runners that do not fit in memory
    (:func:`jaxshield.runner.check_memory`, a ``ValueError``).
    """
    if not isinstance(cfg, Config):
        raise NotAConfig(f"cfg={cfg!r} is invalid: give a jaxshield.Config "
                         f"(got {type(cfg).__name__})")
    seed_arr = resolve_seeds(seeds)
    lay = placement.layout(seed_arr, devices)
    per_device = lay.per_device
    env = spec(cfg.env_id)
    looks = cfg.shield != "none"
    static_int("done", done, 0, cfg.total_steps)
    depth = cfg.depth if looks else 0
    nodes = tree_steps(env.num_actions, depth)
    leaves = env.num_actions**depth if depth else 0
    if check:
        check_memory(cfg, per_device)
    once, per_seed = _LEARNER_SECONDS.get(cfg.preset, _LEARNER_SECONDS["paper"])
    return Cost(
        shield=cfg.shield, depth=depth, leaves=leaves, nodes=leaves, tree_nodes=nodes,
        tree_bytes=tree_bytes(env.num_actions, env.obs_dim, depth) if depth else 0,
        seeds=int(seed_arr.size), seeds_per_device=per_device, memory_limit=memory_limit(),
        decisions=cfg.total_steps - done,
        seconds_per_decision=once + per_device * (per_seed + leaves * _SECONDS_PER_NODE))


# ------------------------------------------------------------------------ checkpoints


def resumable(cfg: Config, seeds: int | Sequence[int], checkpoint: str | os.PathLike,
              devices: Sequence[jax.Device] | None = None) -> int:
    """The decisions ``run(cfg, seeds, checkpoint=checkpoint, resume=True)`` would skip
    (0: no checkpoint there), after the checks that run makes before it compiles.

    Raises:
      ValueError: the checkpoint is unreadable, belongs to another configuration or
        seed list (named), or is inconsistent; one line.
    """
    path = os.fspath(checkpoint)
    lay = placement.layout(resolve_seeds(seeds), devices)
    n_real = lay.local_seeds.size
    if not n_real or not os.path.exists(path):
        return 0
    init, _ = make_parts(cfg)
    template = jax.eval_shape(jax.vmap(init), seed_keys(lay.local_seeds))
    identity = {"config": cfg.to_dict(), "seeds": lay.local_seeds.tolist()}
    return ckpt.read_saved(path, identity, template, cfg.total_steps, n_real, STEP_FIELDS).done


def _start(blocks: placement.BlockPool, init_fn, clock: Clock) -> list:
    """Every block's fresh runners, each on its block's device."""
    lay = blocks.layout
    keys = seed_keys(lay.padded[lay.local_rows])
    if blocks.on_host:  # CPU devices share the host's memory: build all, then split
        build = clock.timed("compile", lambda: init_fn.lower(keys).compile())
        return blocks.scatter(build(keys))
    keys = blocks.scatter(keys)  # each accelerator builds its own block, in its own memory
    builds = clock.timed("compile", blocks.compile, init_fn, keys)
    return blocks.call(builds, keys)


def _resume(blocks: placement.BlockPool, runner: list, saved: ckpt.Saved) -> list:
    """Runners continued from a checkpoint already read and checked."""
    n_real = blocks.layout.local_seeds.size
    fresh = blocks.gather(runner)
    template = jax.tree.map(lambda x: x[:n_real], fresh)
    state = ckpt.unpack(saved.path, saved.leaves, template)
    # The padding rows after the real ones start afresh: their results are dropped.
    restored = jax.tree.map(lambda s, f: np.concatenate([s, f[n_real:]]), state, fresh)
    return blocks.scatter(restored, like=runner[0])


def _join(pieces: list[dict], n_real: int, total: int) -> dict[str, np.ndarray]:
    """The per-decision outputs of every chunk, ``[n_real, decisions]`` per field."""
    if not pieces:
        return {k: np.zeros((n_real, total), dt) for k, dt in STEP_FIELDS.items()}
    return {k: np.concatenate([p[k] for p in pieces], axis=1) for k in STEP_FIELDS}


def _train(blocks: placement.BlockPool, fns: tuple, total: int, chunk: int, clock: Clock,
           bar, saved: ckpt.Saved | None, checkpoint: str | None, identity: dict,
           keep_last: bool = False) -> list[dict]:
    """Every chunk of the run on every block: ``-> per-decision outputs of each chunk``.

    A process whose devices the seeds do not need has nothing to do (there are no
    collectives, so the others do not wait for it). The ``checkpoint`` is written after
    every chunk but the last, and after the last too when ``keep_last`` (the caller
    keeps it until the results are saved). One that cannot be written (a full disk) is
    reported once and the run goes on without checkpoints.
    """
    init_fn, chunk_fn = fns
    n_real = blocks.layout.local_seeds.size
    if not n_real:
        return []
    status(bar, "compiling …")
    before = clock.compile
    runner, decided, pieces = _start(blocks, init_fn, clock), 0, []
    compile_done(bar, clock.compile - before, clock.compile)
    # Seconds the calls before this one ran: their decisions, their whole time, their
    # compiling (None: not recorded).
    earlier = {"run_seconds": 0.0, "wall_seconds": 0.0, "compile_seconds": 0.0}
    if saved is not None:
        runner, decided, pieces = _resume(blocks, runner, saved), saved.done, [saved.steps]
        earlier = {k: getattr(saved, k) for k in earlier}
    compiled: dict[int, list] = {}
    first = True
    while decided < total:
        n = min(chunk, total - decided)
        if n not in compiled:
            status(bar, "compiling …")
            before = clock.compile
            compiled[n] = clock.timed("compile", blocks.compile, chunk_fn, runner, n,
                                      np.int32(decided))
            compile_done(bar, clock.compile - before, clock.compile)
        outs = clock.timed("run", blocks.call, compiled[n], runner, np.int32(decided))
        runner = [r for r, _ in outs]
        m = blocks.gather([{k: getattr(mk, k) for k in STEP_FIELDS} for _, mk in outs])
        pieces.append({k: m[k][:n_real].astype(dt) for k, dt in STEP_FIELDS.items()})
        decided += n
        if checkpoint is not None and (decided < total or keep_last):
            pieces = [_join(pieces, n_real, total)]
            state = jax.tree.map(lambda x: x[:n_real], blocks.gather(runner))
            meta = {"identity": _jsonable(identity), "done_steps": decided}
            now = {"run_seconds": clock.run, "compile_seconds": clock.compile,
                   "wall_seconds": time.perf_counter() - clock.start}
            meta.update({k: past + now[k] for k, past in earlier.items()
                         if past is not None})
            try:
                ckpt.save(checkpoint, state, pieces[0], meta)
            except OSError as e:
                sys.stderr.write(f"jaxshield: could not write the checkpoint {checkpoint!r} "
                                 f"({e.strerror or e}); the run goes on without one\n")
                checkpoint = None
        bar.update(n)
        if first:  # the rate, hence the ETA, from the first chunk on, even in a log file
            bar.refresh()
            first = False
    return pieces


# Long for its docstring (every argument of the public entry point) and its up-front
# checks, which must all run before anything compiles; the work is in _train.
def run(
    cfg: Config,
    seeds: int | Sequence[int] = 8,
    chunk_steps: int | None = None,
    progress: bool = True,
    label: str | None = None,
    keep_steps: bool = False,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    devices: Sequence[jax.Device] | None = None,
    keep_checkpoint: bool = False,
    restart: bool = False,
) -> Results:
    """Train ``cfg`` for every seed at once and gather the results on the host.

    The seed axis is laid out on a 1-D mesh of ``devices`` by a ``NamedSharding``;
    every block holds ``ceil(S / N)`` of the ``S`` seeds, only as many of the ``N``
    devices are used as those blocks need, and the last block's padding is dropped from
    the results. Every device runs the same single-device program on its block of seeds
    (:mod:`jaxshield.placement`), so the same seeds give bit-identical results on any
    number of devices (tested on the CPU, where :mod:`jaxshield.rounding` keeps every
    multiply and add rounded on its own).

    Every argument, the tree's memory and a checkpoint to resume from are checked
    before anything compiles; a mistake is a ``ValueError`` (``TypeError`` for a ``cfg``
    that is not a :class:`Config`) in one line.

    Args:
      cfg: the configuration.
      seeds: a count ``n`` (seeds ``0 … n-1``) or a list of distinct ints; seed ``s``
        trains from ``jax.random.key(s)``.
      chunk_steps: decisions per compiled chunk (default: ``total_steps`` in at most 10
        chunks, shorter ones when a chunk would take more than a few seconds by
        :func:`estimate`, so that the bar and the checkpoint move). Results do not
        depend on it.
      progress: show a progress bar (stderr; a widget in notebooks).
      label: the progress bar's label.
      keep_steps: also return the per-decision arrays ``{field: [S, total_steps]}``
        (fields: ``jaxshield.runner.STEP_FIELDS``), as ``(results, per_decision)``.
      checkpoint: write the runner state and the outputs so far to this ``.npz`` after
        every chunk (atomically); removed when the run completes.
      resume: continue from ``checkpoint`` if it exists (it must belong to the same
        config and seeds, on any number of devices); the result equals an
        uninterrupted run exactly.
      restart: start over, writing over a file already at ``checkpoint``. Without
        ``resume`` or ``restart`` a file there is refused (an interrupted run's
        checkpoint, or a user's file, would be overwritten and then removed).
      devices: devices to lay the seeds over (default: all). With several processes
        (``jax.distributed``), each returns the results of the seeds on its devices.
      keep_checkpoint: write a checkpoint after the last chunk too, and leave it when
        the run completes, for a caller that removes it once the results are saved (the
        command line does): if they cannot be, resuming from it gives them again.

    >>> cfg = Config(preset="batched", shield="none", invalid_regions=0, total_steps=40)
    >>> res, steps = run(cfg, seeds=[7], progress=False, keep_steps=True)
    >>> res.seeds.tolist(), steps["action"].shape, res.env_steps.tolist()
    ([7], (1, 40), [40])
    """
    if not isinstance(cfg, Config):
        raise NotAConfig(f"cfg={cfg!r} is invalid: run takes a jaxshield.Config "
                         f"(got {type(cfg).__name__})")
    for name, flag in (("progress", progress), ("keep_steps", keep_steps),
                       ("resume", resume), ("keep_checkpoint", keep_checkpoint),
                       ("restart", restart)):
        if not isinstance(flag, bool | np.bool_):
            raise ValueError(f"{name}={flag!r} is invalid: must be True or False")
    if label is not None and not isinstance(label, str):
        raise ValueError(f"label={short(label)} is invalid: the progress bar's label is a "
                         "string or None")
    seed_arr = resolve_seeds(seeds)
    total = cfg.total_steps
    if checkpoint is not None and not isinstance(checkpoint, str | os.PathLike):
        raise TypeError(f"checkpoint={checkpoint!r} is invalid: give a file path (str or "
                        "os.PathLike) or None")
    path = None if checkpoint is None else os.fspath(checkpoint)
    if resume and path is None:
        raise ValueError("resume=True is invalid without checkpoint=PATH: there is nothing "
                         "to resume from")
    if resume and restart:
        raise ValueError("resume=True and restart=True are invalid together: continue the "
                         "checkpoint or start over, not both")
    if path is not None:
        ckpt.check_path(path, resume, restart)
    lay = placement.layout(seed_arr, devices)
    if any(d.platform == "cpu" for d, _ in lay.blocks) and rounding.contracts_multiply_add():
        warnings.warn("this process's CPU backend fuses multiplies and adds (it started "
                      "before jaxshield was imported, or XLA_FLAGS caps the ISA above AVX): "
                      "a seed's results may depend on the seeds beside it on a device "
                      "(see jaxshield.rounding)", stacklevel=2)
    check_memory(cfg, lay.per_device)
    n_real = lay.local_seeds.size  # this process's real seeds: the first rows of its blocks
    init, advance = make_parts(cfg)
    init_fn = jax.jit(jax.vmap(init))
    # The clock (decisions so far) is one scalar for every seed, unbatched.
    chunk_fn = jax.jit(jax.vmap(advance, in_axes=(0, None, None)), static_argnums=1)
    identity = {"config": cfg.to_dict(), "seeds": lay.local_seeds.tolist()}
    saved = None
    if resume and n_real and os.path.exists(path):
        template = jax.eval_shape(init_fn, seed_keys(lay.local_seeds))
        saved = ckpt.read_saved(path, identity, template, total, n_real, STEP_FIELDS)
    chunk = chunk_length(chunk_steps, total,
                          estimate(cfg, seed_arr, devices, saved.done if saved else 0))

    clock = Clock()
    with placement.BlockPool(lay) as blocks, \
            progress_bar(total, label or cfg.shield, progress and n_real > 0,
                         initial=saved.done if saved else 0) as bar:
        pieces = _train(blocks, (init_fn, chunk_fn), cfg.total_steps, chunk, clock, bar,
                        saved, path, identity, keep_last=keep_checkpoint)
    per_decision = _join(pieces, n_real, total)
    past_wall, past_compile = ((saved.wall_seconds or 0.0, saved.compile_seconds or 0.0)
                               if saved else (0.0, 0.0))
    results = summarise(cfg.to_dict(), lay.local_seeds, per_decision,
                        past_wall + time.perf_counter() - clock.start,
                        past_compile + clock.compile,
                        decision_rate(total, n_real, clock.run, saved))
    if path is not None and os.path.exists(path) and not keep_checkpoint:
        os.remove(path)
    return (results, per_decision) if keep_steps else results


def decision_rate(total: int, n_seeds: int, seconds: float,
                  saved: ckpt.Saved | None = None) -> float:
    """Decisions per second over all ``n_seeds`` seeds of a run of ``total`` decisions
    each, whose call ran ``seconds`` (compile excluded). A resumed run counts the
    seconds its checkpoint recorded for the decisions before (``saved``): the rate of
    the whole run, however it was split. Where the checkpoint recorded none (an earlier
    version's), the rate of the decisions this call made; NaN when it made none.

    >>> decision_rate(1000, 2, 0.5)
    4000.0
    >>> decision_rate(1000, 2, 0.0, ckpt.Saved("c.npz", 1000, [], {}, run_seconds=1.0))
    2000.0
    >>> decision_rate(1000, 2, 0.0, ckpt.Saved("c.npz", 1000, [], {}))
    nan
    """
    if saved is not None and saved.run_seconds is not None:
        seconds += saved.run_seconds
    elif saved is not None:
        total -= saved.done  # only this call's decisions have a time
    if total == 0:
        return math.nan
    return total * n_seeds / max(seconds, 1e-9)


def _jsonable(x):
    return json.loads(json.dumps(x))


def summarise(config: dict, seeds: np.ndarray, steps: dict, wall_time: float,
              compile_time: float, steps_per_second: float) -> Results:
    """Per-decision arrays ``steps`` (``STEP_FIELDS``, each ``[S, T]``) -> :class:`Results`."""
    done = steps["done"]
    ep = {
        "returns": M.at_episode_end(steps["episode_return"], done),
        "lengths": M.at_episode_end(steps["episode_length"], done),
    }
    for name in EVENT_FIELDS:
        ep[name] = M.per_episode_sum(steps[EVENT_FLAGS[name]], done)
    halted = steps["halted"].any(axis=1)
    halt_step = np.where(halted, np.argmax(steps["halted"], axis=1), -1)
    halted_at_step = np.where(halted, halt_step, np.nan)
    halted_at_episode = np.where(
        halted,
        np.array([done[s, : halt_step[s] + 1].sum() for s in range(done.shape[0])]),
        np.nan,
    )
    rules = spec(config["env_id"]).solve
    scores = ep["returns"]
    if rules is None:  # no solve rule fits this environment's scores: every rule gives NaN
        scores, rules = scores[:, :0], SolveRules(0.0, 1, (0.0, 0.0))
    return Results(
        config=config,
        seeds=np.asarray(seeds),
        **{f"episode_{k}": v for k, v in ep.items()},
        **{name: steps[EVENT_FLAGS[name]].sum(1) for name in EVENT_FIELDS},
        halted=halted,
        halted_at_episode=halted_at_episode.astype(float),
        halted_at_step=halted_at_step.astype(float),
        solved_at=M.solved_at_paper(scores, rules.score, rules.times),
        solved_at_mean195=M.solved_at_mean(scores, rules.means[0], rules.window),
        solved_at_mean475=M.solved_at_mean(scores, rules.means[1], rules.window),
        episodes=done.sum(1),
        env_steps=(steps["action"] >= 0).sum(1),
        wall_time=float(wall_time),
        compile_time=float(compile_time),
        steps_per_second=float(steps_per_second),
    )
