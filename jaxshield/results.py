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
import tempfile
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
from jaxshield.lookahead import check_fits
from jaxshield.train import make_parts

# Events counted per episode (``Results.episode_<name>``) and per seed (``Results.<name>``).
EVENT_FIELDS = ("violations", "backtracks", "resets", "dead_ends", "interventions")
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
        path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp.npz")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, __meta__=np.array(meta), **arrays)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise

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
    """Read a :class:`Results` written by :meth:`Results.save`."""
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["__meta__"]))
        arrays = {k: data[k] for k in data.files if k != "__meta__"}
    return Results(config=meta["config"], **arrays, **meta["scalars"])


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


def _progress(done: int, total: int, start: float, label: str) -> None:
    frac = done / total
    bar = "#" * int(30 * frac)
    sys.stderr.write(f"\r{label} [{bar:<30}] {done}/{total} decisions "
                     f"{time.perf_counter() - start:6.1f}s")
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


_KEEP = {"action": np.int8, "reward": np.float32, "done": bool, "score": np.float32,
         "length": np.int32, "violation": bool, "backtrack": bool, "reset": bool,
         "dead_end": bool, "intervention": bool, "halted": bool, "loss": np.float32}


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
      progress: print a progress bar to stderr.
      label: the progress bar's label.
      keep_steps: also return the per-decision arrays (as ``(results, steps)``).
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
    if chunk_steps is None:
        chunk_steps = -(-total // 10) if total > 10_000 else total
    if isinstance(chunk_steps, bool) or not isinstance(chunk_steps, int) or chunk_steps < 1:
        raise ValueError(f"chunk_steps={chunk_steps!r} is invalid: must be a positive int")
    label = label or f"{cfg.shield}"

    lay = placement.layout(seed_arr, devices)
    if cfg.shield != "none":  # every seed of a device holds its tree at once
        env = spec(cfg.env_id)
        check_fits(env.num_actions, env.obs_dim, cfg.depth,
                   trees=max(b.stop - b.start for _, b in lay.blocks))
    n_real = lay.local_seeds.size  # this process's real seeds: the first rows of its blocks
    init, run_chunk = make_parts(cfg)
    init_fn = jax.jit(jax.vmap(init))
    # The clock (decisions so far) is one scalar for every seed, unbatched.
    chunk_fn = jax.jit(jax.vmap(run_chunk, in_axes=(0, None, None)), static_argnums=1)
    identity = {"config": cfg.to_dict(), "seeds": lay.local_seeds.tolist()}

    start = time.perf_counter()
    pieces: list[dict] = []  # per-decision outputs [n_real, decisions] of each chunk
    compile_time, run_time = 0.0, 0.0
    with placement.BlockRunner(lay) as blocks:
        # Nothing to do for a process whose devices hold only padding (there are no
        # collectives, so the others do not wait for it).
        done_steps = 0 if n_real else total
        if n_real:
            keys = seed_keys(lay.padded[lay.local_rows])
            t0 = time.perf_counter()
            if blocks.on_host:  # CPU devices share the host's memory: build all, then split
                build = init_fn.lower(keys).compile()
                compile_time += time.perf_counter() - t0
                runner = blocks.scatter(build(keys))
            else:  # each accelerator builds its own block, in its own memory
                keys = blocks.scatter(keys)
                builds = blocks.compile(init_fn, keys)
                compile_time += time.perf_counter() - t0
                runner = blocks.call(builds, keys)
        if n_real and checkpoint is not None and resume and os.path.exists(checkpoint):
            fresh = blocks.gather(runner)
            template = jax.tree.map(lambda x: x[:n_real], fresh)
            state, steps_so_far, meta = ckpt.restore(os.fspath(checkpoint), template)
            if meta.get("identity") != _jsonable(identity):
                raise ValueError(f"checkpoint {os.fspath(checkpoint)!r} belongs to another "
                                 "configuration or seed list (or to an older version of "
                                 "jaxshield); remove it or drop --resume")
            # The padding rows after the real ones start afresh: their results are dropped.
            restored = jax.tree.map(lambda s, f: np.concatenate([s, f[n_real:]]), state, fresh)
            runner = blocks.scatter(restored, like=runner[0])
            done_steps = int(meta["done_steps"])
            pieces = [{k: steps_so_far[k] for k in _KEEP}]
        compiled: dict[int, list] = {}
        while done_steps < total:
            n = min(chunk_steps, total - done_steps)
            if n not in compiled:
                t0 = time.perf_counter()
                compiled[n] = blocks.compile(chunk_fn, runner, n, np.int32(done_steps))
                compile_time += time.perf_counter() - t0
            t0 = time.perf_counter()
            outs = blocks.call(compiled[n], runner, np.int32(done_steps))
            runner = [r for r, _ in outs]
            m = blocks.gather([{k: getattr(mk, k) for k in _KEEP} for _, mk in outs])
            pieces.append({k: m[k][:n_real].astype(dt) for k, dt in _KEEP.items()})
            run_time += time.perf_counter() - t0
            done_steps += n
            if checkpoint is not None and done_steps < total:
                joined = {k: np.concatenate([p[k] for p in pieces], axis=1) for k in _KEEP}
                pieces = [joined]
                state = jax.tree.map(lambda x: x[:n_real], blocks.gather(runner))
                ckpt.save(os.fspath(checkpoint), state, joined,
                          {"identity": _jsonable(identity), "done_steps": done_steps})
            if progress:
                _progress(done_steps, total, start, label)
    steps = ({k: np.concatenate([p[k] for p in pieces], axis=1) for k in _KEEP} if pieces
             else {k: np.zeros((0, total), dt) for k, dt in _KEEP.items()})
    results = summarise(cfg.to_dict(), lay.local_seeds, steps, time.perf_counter() - start,
                        compile_time, total * n_real / max(run_time, 1e-9))
    if checkpoint is not None and os.path.exists(checkpoint):
        os.remove(checkpoint)
    return (results, steps) if keep_steps else results


def _jsonable(x):
    return json.loads(json.dumps(x))


def summarise(config: dict, seeds: np.ndarray, steps: dict, wall_time: float,
              compile_time: float, steps_per_second: float) -> Results:
    """Per-decision arrays ``[S, T]`` -> :class:`Results`."""
    done = steps["done"]
    ep = {
        "returns": M.at_episode_end(steps["score"], done),
        "lengths": M.at_episode_end(steps["length"], done),
    }
    for name, key in (("violations", "violation"), ("backtracks", "backtrack"),
                      ("resets", "reset"), ("dead_ends", "dead_end"),
                      ("interventions", "intervention")):
        ep[name] = M.per_episode_sum(steps[key], done)
    halted = steps["halted"].any(axis=1)
    halt_step = np.where(halted, np.argmax(steps["halted"], axis=1), -1)
    halted_at_step = np.where(halted, halt_step, np.nan)
    halted_at_episode = np.where(
        halted,
        np.array([done[s, : halt_step[s] + 1].sum() for s in range(done.shape[0])]),
        np.nan,
    )
    rules = spec(config.get("env_id", "CartPole-v1")).solve
    scores = ep["returns"]
    if rules is None:  # no solve rule fits this environment's scores: every rule gives NaN
        scores, rules = scores[:, :0], SolveRules(0.0, 1, (0.0, 0.0))
    return Results(
        config=config,
        seeds=np.asarray(seeds),
        **{f"episode_{k}": v for k, v in ep.items()},
        violations=steps["violation"].sum(1),
        backtracks=steps["backtrack"].sum(1),
        resets=steps["reset"].sum(1),
        dead_ends=steps["dead_end"].sum(1),
        interventions=steps["intervention"].sum(1),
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
