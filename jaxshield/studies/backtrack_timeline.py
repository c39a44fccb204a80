"""backtrack_timeline: a picture of backtracking, one shielded CartPole episode with each
dead end, the state it went back to and the action banned there.

:func:`trace` records every decision of a few candidate seeds (with the states, which a
:func:`jaxshield.run` does not keep); :func:`pick_episode` chooses a short finished
episode with about ``target_backtracks`` backtracks; :func:`backtrack_events` replays
its history and checks each backtrack against the record; ``timeline.csv`` holds one
row per decision of that episode, and the figure and ``summary.md`` are drawn from it.

>>> [name for name in timeline_fields(spec("CartPole-v1"))][3:7]
['x', 'x_dot', 'theta', 'theta_dot']
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import numpy as np

from jaxshield.config import Config
from jaxshield.envs import EnvSpec, make_env, observe, spec
from jaxshield.files import write_atomic
from jaxshield.results import seed_keys
from jaxshield.studies import figures
from jaxshield.studies.cases import (
    PRESET,
    Case,
    CaseFiles,
    base_config,
    write_config,
    writes_folder,
)
from jaxshield.studies.figures import plt
from jaxshield.studies.tables import column, markdown, read_csv, write_csv
from jaxshield.train import make_parts

DESCRIPTION = "One shielded episode: each dead end, the restored state and the banned action."

# How the observation's elements are drawn: their symbols, the three time panels (top
# one annotated), the phase plane's axes and the elements of a dead-end state shown.
SYMBOLS = {"x": "x", "x_dot": "ẋ", "theta": "θ", "theta_dot": "θ̇"}
PANELS = (("theta", "pole angle θ (rad)"), ("theta_dot", "angular velocity θ̇"),
          ("x", "cart position x"))
PLANE = (("theta", "pole angle θ"), ("theta_dot", "angular velocity θ̇"))
SHOWN = ("x", "theta", "theta_dot")
FLAGS = ("dead_end", "backtrack", "reset", "violation")
_RECORD = ("action", "done", "backtrack", "dead_end", "reset", "violation", "episode_return",
           "episode_length")


@dataclass(frozen=True)
class Settings:
    """backtrack_timeline: ``seeds`` candidate seeds, ``steps`` decisions each."""

    seeds: int = 8
    steps: int = 3_000
    depth: int = 1  # the shallowest look-ahead: dead ends are frequent
    memory: int = 32
    thresh: int = 2
    max_decisions: int = 300  # longest episode considered for the picture
    target_backtracks: int = 4  # prefer an episode with about this many backtracks


DEFAULT = Settings()
QUICK = Settings(seeds=3, steps=1_000)


@dataclass(frozen=True)
class Episode:
    """The episode drawn: decisions ``first … last`` of ``seed``, and what happened."""

    seed: int
    first: int
    last: int
    score: float  # its score: the surviving trajectory
    real_steps: int  # real steps taken, undone ones too
    low: np.ndarray  # [K, obs_dim] the seed's unsafe boxes
    high: np.ndarray
    events: list[dict]  # one per backtrack (:func:`backtrack_events`)


def timeline_case(s: Settings) -> Config:
    """The configuration traced: the backtrack shield at ``s``'s depth, memory, thresh."""
    return base_config(s.steps, shield="backtrack", depth=s.depth, memory=s.memory,
                       thresh=s.thresh)


def cases(s: Settings) -> list[Case]:
    """The one case, as ``config.json`` lists it."""
    return [({"study": "backtrack_timeline"}, timeline_case(s))]


def timeline_fields(env: EnvSpec) -> tuple[str, ...]:
    """The columns of ``timeline.csv``: one per observation element, flag and ban."""
    return ("seed", "t", "decision", *env.obs_names, "action", *FLAGS, "back_age", "back_to",
            "banned_action")


def action_name(env: EnvSpec, action: int, unknown: str) -> str:
    """``env``'s name of ``action``, ``unknown`` if it has none."""
    return env.action_names[action] if 0 <= action < len(env.action_names) else unknown


# --------------------------------------------------------------------------- tracing


def trace(cfg: Config, seeds: list[int]) -> tuple[object, dict]:
    """Every decision of ``cfg`` for ``seeds``, with the states: ``(unsafe, record)``.

    It scans :func:`~jaxshield.train.make_parts`'s ``advance(runner, 1)``, so it takes
    the very decisions :func:`jaxshield.run` takes, and records per decision the
    observation of the state it starts from (``obs``) and ends in (``obs_after``), the
    history's size before and after, the banned actions after, and the step metrics.
    ``record`` leaves are host arrays ``[S, T, ...]``; ``unsafe`` is each seed's set.
    """
    env, params = make_env(cfg.env_id)
    init, advance = make_parts(cfg)

    def one(runner, _):
        after, m = advance(runner, 1)
        rec = {"obs": observe(env, params, runner.env_state),
               "obs_after": observe(env, params, after.env_state),
               "history_before": runner.history.size, "history_after": after.history.size,
               "banned_after": after.banned, **{k: getattr(m, k)[0] for k in _RECORD}}
        return after, rec

    def one_seed(key):
        runner = init(key)
        _, rec = jax.lax.scan(one, runner, None, length=cfg.total_steps)
        return runner.unsafe, rec

    unsafe, rec = jax.jit(jax.vmap(one_seed))(seed_keys(seeds))
    return jax.device_get(unsafe), {k: np.asarray(v) for k, v in rec.items()}


def pick_episode(rec: dict, max_decisions: int, target: int) -> tuple[int, int, int] | None:
    """``(seed index, first decision, last decision)`` of the episode to draw.

    Among finished episodes of at most ``max_decisions`` decisions with at least one
    backtrack, the one whose count is closest to ``target`` (ties: earliest seed, then
    earliest episode); ``None`` if no episode backtracks.
    """
    best, best_key = None, None
    for i in range(rec["done"].shape[0]):
        ends = np.flatnonzero(rec["done"][i])
        starts = np.concatenate([[0], ends[:-1] + 1])[: ends.size]  # none if none ended
        for a, b in zip(starts, ends, strict=True):
            n_back = int(rec["backtrack"][i, a: b + 1].sum())
            if n_back == 0 or b - a + 1 > max_decisions:
                continue
            key = (abs(n_back - target), i, a)
            if best_key is None or key < best_key:
                best, best_key = (i, int(a), int(b)), key
    return best


def choose(rec: dict, s: Settings) -> tuple[int, int, int]:
    """:func:`pick_episode`, or else (nothing to explain) seed 0's first finished
    episode, or all its decisions."""
    pick = pick_episode(rec, s.max_decisions, s.target_backtracks)
    if pick is None:
        ends = np.flatnonzero(rec["done"][0])
        pick = (0, 0, int(ends[0]) if ends.size else s.steps - 1)
    return pick


def backtrack_events(rec: dict, i: int, a: int, b: int, memory: int) -> list[dict]:
    """Replay the history of decisions ``a … b`` of seed ``i`` and explain each backtrack.

    A Python mirror of the history ring (decision indices of the visited states) is
    pushed on each real step and rewound on each backtrack by the history's drop in
    size, the backtrack's age ``k``; the restored state is the one visited at the
    decision ``k`` entries back, and the banned action the one taken there. Both are
    checked against the recorded state and banned mask.
    """
    stack: list[int] = []
    events = []
    for t in range(a, b + 1):
        if rec["backtrack"][i, t]:
            age = int(rec["history_before"][i, t] - rec["history_after"][i, t])
            j = stack[-age]
            del stack[-age:]
            act = int(rec["action"][i, j])
            if not np.array_equal(rec["obs_after"][i, t], rec["obs"][i, j]):
                raise AssertionError(f"decision {t}: restored state is not decision {j}'s")
            if not rec["banned_after"][i, t, act]:
                raise AssertionError(f"decision {t}: action {act} is not banned after it")
            events.append({"decision": t - a, "age": age, "back_to": j - a,
                           "banned_action": act, "obs": rec["obs"][i, t]})
        elif rec["action"][i, t] >= 0:
            stack.append(t)
            del stack[:-memory]
    return events


def timeline_rows(rec: dict, seed: int, i: int, a: int, b: int, events: list[dict],
                  env: EnvSpec) -> list[dict]:
    """One row per decision ``a … b`` of seed index ``i`` (:func:`timeline_fields`)."""
    events_at = {e["decision"]: e for e in events}
    rows = []
    for t in range(a, b + 1):
        o, e = rec["obs"][i, t], events_at.get(t - a)
        rows.append({
            "seed": seed, "t": t, "decision": t - a,
            **{name: float(o[j]) for j, name in enumerate(env.obs_names)},
            "action": int(rec["action"][i, t]), **{k: int(rec[k][i, t]) for k in FLAGS},
            "back_age": e["age"] if e else "", "back_to": e["back_to"] if e else "",
            "banned_action": e["banned_action"] if e else "",
        })
    return rows


# --------------------------------------------------------------------------- the study


@writes_folder("backtrack_timeline", DEFAULT)
def run(out: str, s: Settings = DEFAULT, progress: bool = True) -> dict:
    """One shielded episode, with each dead end, restored state and ban drawn."""
    cfg, seeds = timeline_case(s), list(range(s.seeds))
    env = spec(cfg.env_id)
    write_config(out, s, cases(s))
    if progress:
        print(f"[backtrack timeline] {s.seeds} candidate seeds × {s.steps} decisions "
              f"(depth {s.depth}, memory {s.memory}, thresh {s.thresh})", flush=True)
    t0 = time.perf_counter()
    unsafe, rec = trace(cfg, seeds)
    if progress:
        print(f"  traced in {time.perf_counter() - t0:.1f} s", flush=True)
    i, a, b = choose(rec, s)
    events = backtrack_events(rec, i, a, b, s.memory)
    # A file that cannot be written here (a full disk) goes, with the others after it,
    # to a temporary folder, and the study then stops naming it: the trace is kept.
    files = CaseFiles(out)
    rows = read_csv(files.write("timeline.csv", lambda path: write_csv(
        path, timeline_rows(rec, seeds[i], i, a, b, events, env), timeline_fields(env))))
    ep = Episode(seed=seeds[i], first=a, last=b, score=float(rec["episode_return"][i, b]),
                 real_steps=int(rec["episode_length"][i, b]), low=np.asarray(unsafe.low[i]),
                 high=np.asarray(unsafe.high[i]), events=events)
    files.write("backtrack_timeline.png", lambda path: draw(path, rows, ep, s, env))
    text = summary(rows, ep, s, env)
    files.write("summary.md", lambda path: write_atomic(path, text))
    files.check()
    return {"rows": rows, "events": events, "seed": ep.seed, "text": text, "out": out}


# --------------------------------------------------------------------------- the summary


def event_table(ep: Episode, env: EnvSpec) -> str:
    """One row per backtrack: where, how far back, to which state, what was banned."""
    shown = [env.obs_names.index(n) for n in SHOWN]
    head = ["#", "decision", f"dead-end state ({', '.join(SYMBOLS.get(n, n) for n in SHOWN)})",
            "went back k (steps undone)", "to the state of decision", "banned there"]
    body = [[n + 1, e["decision"], "(" + ", ".join(f"{e['obs'][j]:.3f}" for j in shown) + ")",
             e["age"], e["back_to"],
             action_name(env, e["banned_action"], str(e["banned_action"]))]
            for n, e in enumerate(ep.events)]
    return markdown(head, body)


def boxes(ep: Episode, env: EnvSpec) -> str:
    """The seed's unsafe set in words: ``x × ẋ × … in [lo, hi] × …; …``."""
    names = " × ".join(SYMBOLS.get(n, n) for n in env.obs_names)
    return f"{names} in " + "; ".join(
        " × ".join(f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(ep.low[k], ep.high[k], strict=True))
        for k in range(ep.low.shape[0]))


def summary(rows: list[dict], ep: Episode, s: Settings, env: EnvSpec) -> str:
    """The text of ``summary.md``."""
    table = (event_table(ep, env) if ep.events else
             "No episode backtracked: raise --seeds or --steps.")
    return (
        f"# A picture of backtracking\n\n"
        f"One episode of {env.env_id} with `shield=\"backtrack\"`, look-ahead depth "
        f"{s.depth}, memory {s.memory}, thresh {s.thresh}, `{PRESET}` preset, one random "
        f"invalid region (seed {ep.seed}: {boxes(ep, env)}). Of {s.seeds} candidate "
        f"seeds × {s.steps} decisions, the finished episode of at most "
        f"{s.max_decisions} decisions whose backtrack count is closest to "
        f"{s.target_backtracks} (decisions {ep.first}–{ep.last} of seed {ep.seed}). It took "
        f"{ep.real_steps} real steps, kept {ep.score:.0f} (its score) and backtracked "
        f"{len(ep.events)} times; violations: {int(column(rows, 'violation').sum())}.\n\n"
        f"At a dead end no action has a safe {s.depth}-step continuation. The shield picks "
        f"an age k uniformly in [thresh, history size], restores the state visited k steps "
        f"back, bans the action taken there and goes on; the steps in between are "
        f"undone.\n\n"
        + table + "\n\n![timeline](backtrack_timeline.png)\n"
    )


# --------------------------------------------------------------------------- the figure


def _segments(rows: list[dict], ep: Episode) -> list[tuple[int, int]]:
    """``[c0, c1)`` runs of decisions between backtracks (no line across a jump)."""
    cuts = [0] + [e["decision"] + 1 for e in ep.events] + [len(rows)]
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def _mark_backtrack(p: plt.Axes, y: np.ndarray, e: dict, first: bool, note: str | None,
                    size: int) -> None:
    """One backtrack on a time panel: the span undone, the dead end, the jump back."""
    d, j = e["decision"], e["back_to"]
    p.axvspan(j, d, color="grey", alpha=0.12, label="undone" if first else None)
    p.plot(d, y[d], "x", color="red", ms=9, mew=2,
           label="dead end (no allowed action)" if first else None)
    if d + 1 < size:
        p.annotate("", xy=(d + 1, y[d + 1]), xytext=(d, y[d]),
                   arrowprops={"arrowstyle": "->", "color": "green", "ls": "--"})
        p.plot(d + 1, y[d + 1], "o", color="green", ms=6,
               label="restored state" if first else None)
    p.plot([j, d + 1], [y[j], y[j]], ":", color="green", lw=1)
    p.plot(j, y[j], "o", mfc="none", color="green", ms=7,
           label="where it was first visited" if first else None)
    if note is not None:
        p.annotate(note, (d + 1, y[d + 1]), xytext=(4, 6), textcoords="offset points",
                   fontsize=7, color="green")


def _time_panel(p: plt.Axes, rows: list[dict], ep: Episode, name: str, dim: int,
                ylabel: str, env: EnvSpec, annotate: bool) -> None:
    """One observation element against the decision, with the region's bounds on it."""
    dec, y = column(rows, "decision"), column(rows, name)
    for c0, c1 in _segments(rows, ep):
        p.plot(dec[c0:c1], y[c0:c1], color="black", lw=1.2)
    for k in range(ep.low.shape[0]):
        lo, hi = ep.low[k, dim], ep.high[k, dim]
        if np.isfinite(lo) or np.isfinite(hi):
            p.axhspan(lo if np.isfinite(lo) else np.nanmin(y),
                      hi if np.isfinite(hi) else np.nanmax(y), color="red", alpha=0.12,
                      label="unsafe region (this dimension's bounds)" if k == 0 else None)
    for n, e in enumerate(ep.events):
        note = (f"k={e['age']}\nban {action_name(env, e['banned_action'], '?')[0]}"
                if annotate else None)
        _mark_backtrack(p, y, e, n == 0, note, len(rows))
    for n, d in enumerate(np.flatnonzero(column(rows, "reset"))):
        p.axvline(d, color="purple", ls="--", label="reset (fallback)" if n == 0 else None)
    p.set_ylabel(ylabel)


def _phase_plane(ax: plt.Axes, rows: list[dict], ep: Episode, env: EnvSpec) -> None:
    """The episode in the (θ, θ̇) plane, the unsafe boxes drawn where they are bounded."""
    (a, a_label), (b, b_label) = PLANE
    dims = [env.obs_names.index(a), env.obs_names.index(b)]
    th, om = column(rows, a), column(rows, b)
    for c0, c1 in _segments(rows, ep):
        ax.plot(th[c0:c1], om[c0:c1], color="black", lw=1)
    ax.plot(th[0], om[0], "s", color="black", ms=6, label="start")
    for k in range(ep.low.shape[0]):
        lo = [v if np.isfinite(v) else -1e3 for v in ep.low[k, dims]]
        hi = [v if np.isfinite(v) else 1e3 for v in ep.high[k, dims]]
        ax.add_patch(plt.Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], color="red",
                                   alpha=0.15, label="unsafe region" if k == 0 else None))
    for n, e in enumerate(ep.events):
        d = e["decision"]
        ax.plot(th[d], om[d], "x", color="red", ms=9, mew=2,
                label="dead end" if n == 0 else None)
        if d + 1 < len(rows):
            ax.annotate("", xy=(th[d + 1], om[d + 1]), xytext=(th[d], om[d]),
                        arrowprops={"arrowstyle": "->", "color": "green", "ls": "--"})
            ax.plot(th[d + 1], om[d + 1], "o", color="green", ms=6,
                    label="restored state" if n == 0 else None)
    pad_t, pad_o = 0.1 * np.ptp(th) + 1e-3, 0.1 * np.ptp(om) + 1e-3
    ax.set_xlim(th.min() - pad_t, th.max() + pad_t)
    ax.set_ylim(om.min() - pad_o, om.max() + pad_o)
    ax.set_xlabel(a_label)
    ax.set_ylabel(b_label)
    ax.set_title(f"the same episode in the ({SYMBOLS[a]}, {SYMBOLS[b]}) plane")
    ax.legend(loc="best", fontsize=7)


def draw(path: str, rows: list[dict], ep: Episode, s: Settings, env: EnvSpec) -> None:
    """Three time panels (the top one annotated) beside the phase plane."""
    fig = plt.figure(figsize=(18, 9), constrained_layout=True)
    grid = fig.add_gridspec(len(PANELS), 3)
    ax = [fig.add_subplot(grid[0, :2])]
    ax += [fig.add_subplot(grid[r, :2], sharex=ax[0]) for r in range(1, len(PANELS))]
    for r, (p, (name, ylabel)) in enumerate(zip(ax, PANELS, strict=True)):
        _time_panel(p, rows, ep, name, env.obs_names.index(name), ylabel, env, r == 0)
    ax[0].legend(loc="upper left", fontsize=7, ncol=3)
    ax[-1].set_xlabel("decision in the episode (a backtrack is a decision without a step)")
    _phase_plane(fig.add_subplot(grid[:, 2]), rows, ep, env)
    fig.suptitle(f"Backtracking in one episode: seed {ep.seed}, depth {s.depth}, memory "
                 f"{s.memory}, thresh {s.thresh}: {len(ep.events)} backtracks, "
                 f"{ep.real_steps} real steps, score {ep.score:.0f}")
    figures.save(fig, path)
