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
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import jax
import numpy as np

from jaxshield import checkpoint as ckpt
from jaxshield import metrics as M
from jaxshield import placement
from jaxshield.config import Config
from jaxshield.envs import SolveRules, spec
from jaxshield.files import UnreadableFile, read_npz, write_atomic
from jaxshield.lookahead import check_fits
from jaxshield.runner import STEP_FIELDS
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
    """What a run returns (host NumPy arrays; ``S`` seeds, ``E`` episodes)."""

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
    steps_per_second: float  # decisions per second over all seeds, compile excluded

    @property
    def num_seeds(self) -> int:
        return int(self.seeds.shape[0])

    def save(self, path: str | os.PathLike) -> None:
        """Write an ``.npz`` atomically (a temporary file, then a rename)."""
        arrays = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        scalars = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                   if isinstance(getattr(self, f.name), float)}
        meta = json.dumps({"config": self.config, "scalars": scalars})
        write_atomic(path, lambda f: np.savez(f, __meta__=np.array(meta), **arrays))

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

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: the file is not a results file of this package (one line).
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


def seed_keys(seeds: Sequence[int] | np.ndarray) -> jax.Array:
    """``[S]`` seeds -> ``[S]`` keys: seed ``s`` trains from ``jax.random.key(s)``."""
    return jax.vmap(jax.random.key)(np.asarray(seeds, np.uint32))


def resolve_seeds(seeds: int | Sequence[int]) -> np.ndarray:
    """``n -> [0 … n-1]``; a sequence is taken as given (distinct, non-negative ints)."""
    if isinstance(seeds, (int, np.integer)) and not isinstance(seeds, bool):
        if seeds < 1:
            raise ValueError(f"seeds={seeds!r} is invalid: need at least one seed")
        return np.arange(int(seeds))
    try:
        arr = np.asarray(list(seeds))
    except TypeError:  # not iterable: a float, a bool, None
        arr = np.asarray([], float)
    if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"seeds={seeds!r} is invalid: give a count or a list of ints")
    if (arr < 0).any() or (arr >= 2**32).any() or len(set(arr.tolist())) != arr.size:
        raise ValueError(
            f"seeds={seeds!r} is invalid: seeds must be distinct and in [0, 2**32)"
        )
    return arr


def progress_bar(total: int, label: str, enabled: bool = True):
    """A ``tqdm.auto`` bar over ``total`` decisions (a widget in notebooks).

    When stderr is not a terminal (a log file), the bar is redrawn at most every 30 s,
    each state on its own line, so the file stays readable.
    """
    from tqdm.auto import tqdm

    to_file = not sys.stderr.isatty()
    return tqdm(total=total, desc=label, unit="decision", unit_scale=True,
                disable=not enabled, mininterval=30.0 if to_file else 0.1,
                ascii=to_file or None, dynamic_ncols=not to_file)


@dataclass
class _Clock:
    """Seconds spent compiling and running, for the results' timings."""

    start: float = dataclasses.field(default_factory=time.perf_counter)
    compile: float = 0.0
    run: float = 0.0

    def timed(self, what: str, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        setattr(self, what, getattr(self, what) + time.perf_counter() - t0)
        return out


def _chunk_length(chunk_steps: int | None, total: int) -> int:
    if chunk_steps is None:
        return -(-total // 10) if total > 10_000 else total
    if isinstance(chunk_steps, bool) or not isinstance(chunk_steps, int) or chunk_steps < 1:
        raise ValueError(f"chunk_steps={chunk_steps!r} is invalid: must be a positive int")
    return chunk_steps


def _start(blocks: placement.BlockPool, init_fn, clock: _Clock) -> list:
    """Every block's fresh runners, each on its block's device."""
    lay = blocks.layout
    keys = seed_keys(lay.padded[lay.local_rows])
    if blocks.on_host:  # CPU devices share the host's memory: build all, then split
        build = clock.timed("compile", lambda: init_fn.lower(keys).compile())
        return blocks.scatter(build(keys))
    keys = blocks.scatter(keys)  # each accelerator builds its own block, in its own memory
    builds = clock.timed("compile", blocks.compile, init_fn, keys)
    return blocks.call(builds, keys)


def _resume(blocks: placement.BlockPool, runner: list, path: str, identity: dict,
            ) -> tuple[list, int, dict]:
    """Runners, decisions made and outputs so far, from the checkpoint at ``path``."""
    n_real = blocks.layout.local_seeds.size
    fresh = blocks.gather(runner)
    template = jax.tree.map(lambda x: x[:n_real], fresh)
    state, so_far, meta = ckpt.restore(path, template)
    if meta.get("identity") != _jsonable(identity):
        raise ValueError(f"checkpoint {path!r} belongs to another configuration or seed "
                         "list (or to an older version of jaxshield); remove it or drop "
                         "--resume")
    # The padding rows after the real ones start afresh: their results are dropped.
    restored = jax.tree.map(lambda s, f: np.concatenate([s, f[n_real:]]), state, fresh)
    return (blocks.scatter(restored, like=runner[0]), int(meta["done_steps"]),
            {k: so_far[k] for k in STEP_FIELDS})


def _join(pieces: list[dict], n_real: int, total: int) -> dict[str, np.ndarray]:
    """The per-decision outputs of every chunk, ``[n_real, decisions]`` per field."""
    if not pieces:
        return {k: np.zeros((n_real, total), dt) for k, dt in STEP_FIELDS.items()}
    return {k: np.concatenate([p[k] for p in pieces], axis=1) for k in STEP_FIELDS}


def _train(blocks: placement.BlockPool, fns: tuple, total: int, chunk: int, clock: _Clock,
           bar, resume_from: str | None, checkpoint: str | None, identity: dict,
           ) -> list[dict]:
    """Every chunk of the run on every block: ``-> per-decision outputs of each chunk``.

    A process whose devices hold only padding has nothing to do (there are no
    collectives, so the others do not wait for it).
    """
    init_fn, chunk_fn = fns
    n_real = blocks.layout.local_seeds.size
    if not n_real:
        return []
    runner, decided, pieces = _start(blocks, init_fn, clock), 0, []
    if resume_from is not None and os.path.exists(resume_from):
        runner, decided, so_far = _resume(blocks, runner, resume_from, identity)
        pieces = [so_far]
        bar.update(decided)
    compiled: dict[int, list] = {}
    while decided < total:
        n = min(chunk, total - decided)
        if n not in compiled:
            compiled[n] = clock.timed("compile", blocks.compile, chunk_fn, runner, n,
                                      np.int32(decided))
        outs = clock.timed("run", blocks.call, compiled[n], runner, np.int32(decided))
        runner = [r for r, _ in outs]
        m = blocks.gather([{k: getattr(mk, k) for k in STEP_FIELDS} for _, mk in outs])
        pieces.append({k: m[k][:n_real].astype(dt) for k, dt in STEP_FIELDS.items()})
        decided += n
        if checkpoint is not None and decided < total:
            pieces = [_join(pieces, n_real, total)]
            state = jax.tree.map(lambda x: x[:n_real], blocks.gather(runner))
            ckpt.save(checkpoint, state, pieces[0],
                      {"identity": _jsonable(identity), "done_steps": decided})
        bar.update(n)
    return pieces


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
) -> Results:
    """Train ``cfg`` for every seed at once and gather the results on the host.

    The seed axis is laid out on a 1-D mesh of ``devices`` by a ``NamedSharding``;
    seeds are padded to a multiple of the device count and the padding is dropped from
    the results. Every device runs the same single-device program on its block of seeds
    (:mod:`jaxshield.placement`), so the same seeds give bit-identical results on any
    number of devices (tested on the CPU).

    Args:
      cfg: the configuration.
      seeds: a count ``n`` (seeds ``0 … n-1``) or a list of distinct ints; seed ``s``
        trains from ``jax.random.key(s)``.
      chunk_steps: decisions per compiled chunk (default: ``total_steps`` in at most 10
        chunks). Results do not depend on it.
      progress: show a progress bar (stderr; a widget in notebooks).
      label: the progress bar's label.
      keep_steps: also return the per-decision arrays ``{field: [S, total_steps]}``
        (fields: ``jaxshield.runner.STEP_FIELDS``), as ``(results, per_decision)``.
      checkpoint: write the runner state and the outputs so far to this ``.npz`` after
        every chunk (atomically); removed when the run completes.
      resume: continue from ``checkpoint`` if it exists (it must belong to the same
        config and seeds, on any number of devices); the result equals an
        uninterrupted run exactly.
      devices: devices to lay the seeds over (default: all). With several processes
        (``jax.distributed``), each returns the results of the seeds on its devices.
    """
    if not isinstance(cfg, Config):
        raise ValueError(f"cfg must be a jaxshield.Config, got {type(cfg).__name__}")
    seed_arr = resolve_seeds(seeds)
    total = cfg.total_steps
    chunk = _chunk_length(chunk_steps, total)
    lay = placement.layout(seed_arr, devices)
    if cfg.shield != "none":  # every seed of a device holds its tree at once
        env = spec(cfg.env_id)
        check_fits(env.num_actions, env.obs_dim, cfg.depth,
                   trees=max(b.stop - b.start for _, b in lay.blocks))
    n_real = lay.local_seeds.size  # this process's real seeds: the first rows of its blocks
    init, advance = make_parts(cfg)
    init_fn = jax.jit(jax.vmap(init))
    # The clock (decisions so far) is one scalar for every seed, unbatched.
    chunk_fn = jax.jit(jax.vmap(advance, in_axes=(0, None, None)), static_argnums=1)
    identity = {"config": cfg.to_dict(), "seeds": lay.local_seeds.tolist()}
    path = None if checkpoint is None else os.fspath(checkpoint)

    clock = _Clock()
    with placement.BlockPool(lay) as blocks, \
            progress_bar(total, label or cfg.shield, progress and n_real > 0) as bar:
        pieces = _train(blocks, (init_fn, chunk_fn), cfg.total_steps, chunk, clock, bar,
                        path if resume else None, path, identity)
    per_decision = _join(pieces, n_real, total)
    results = summarise(cfg.to_dict(), lay.local_seeds, per_decision,
                        time.perf_counter() - clock.start, clock.compile,
                        total * n_real / max(clock.run, 1e-9))
    if path is not None and os.path.exists(path):
        os.remove(path)
    return (results, per_decision) if keep_steps else results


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
