"""Cases: a study's configurations, run on the same seeds, as tidy rows and totals.

A study is a list of *cases*, ``(labels, Config)`` pairs whose labels (e.g.
``{"mode": "reset"}``) become the first columns of its CSV files. :func:`run_cases`
writes ``config.json``, runs every case through :func:`jaxshield.run` on the same seeds
(so a seed's random regions are the same in every case) and rewrites ``seeds.csv``
(:func:`seed_rows`) and ``episodes.csv`` (:func:`episode_rows`) as each case ends, so a
later failure loses nothing already computed, and stores each case's results beside
them, so that the next run of the same settings goes on from the cases finished
(:func:`keep_each`). :func:`aggregate` adds up the rows of
one case, read back from ``seeds.csv``, to the numbers its table row shows.

With several devices (the study command splits the CPU into one device per core),
:func:`run_each` runs as many cases at once as there are devices, each on one device
with all its seeds: the program a case runs is the one it runs alone on one device, so
its outputs are the same bit for bit, every case is compiled once, and the cases
compile side by side (laying one case's seeds over the devices instead, the cases and
their compilations would run one after the other).

A study's default run writes its committed record, ``results/<study>/``; any other run
asked to write there writes ``results/quick/<study>/`` instead (:func:`output_folder`),
and a folder that holds files no study wrote, or another study's record, is refused
before anything runs (:func:`check_output_folder`).

>>> cfg = base_config(1_000, shield="backtrack", depth=2)
>>> (cfg.invalid_regions, cfg.on_violation, label({"mode": "backtrack", "depth": 2}))
(1, 'end_episode', 'mode=backtrack, depth=2')
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import queue
import re
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed

import jax
import numpy as np

from jaxshield.config import Config
from jaxshield.files import sole_writer, write_json
from jaxshield.interrupts import deferred
from jaxshield.outputs import in_checkout, is_record
from jaxshield.results import EPISODE_COLUMNS, Results, estimate, run
from jaxshield.studies.tables import column, fmt, median, median_iqr, read_csv, write_csv

Case = tuple[dict, Config]

# The columns of seeds.csv after the case's labels (steps lost: the package doc).
SEED_FIELDS = ("seed", "violations", "halted", "resets", "backtracks", "dead_ends",
               "interventions", "episodes", "env_steps", "steps_undone", "steps_lost_resets",
               "solved_at", "us_per_decision", "wall_time_s", "compile_time_s")
# The shield's events, totalled per case with the number of seeds that had any.
EVENTS = ("dead_ends", "backtracks", "resets")
EVENTS_NOTE = ("Dead ends, backtracks and resets: the total over all seeds, with the number "
               "of seeds that had any.")

# How a study's errors say that ``force`` would take the folder anyway (a study's
# command line says its option instead, :data:`FORCE_OPTION`).
FORCE, FORCE_OPTION = "force=True (--force)", "--force"


# The studies' learner: the published layer sizes and schedule with one batch step per
# decision (the ``batched`` preset), several times cheaper than the published sequence
# of 20 single-sample steps; the studies are about the shield, not the learner.
PRESET = "batched"


def base_config(steps: int, **kw) -> Config:
    """The studies' common configuration: the :data:`PRESET`, one region, violations
    end the episode (``kw`` overrides any of it)."""
    kw = {"invalid_regions": 1, **kw}
    return Config(preset=PRESET, total_steps=steps, on_violation="end_episode", **kw)


def label(labels: dict) -> str:
    """A case's name in progress lines: ``key=value, …``."""
    return ", ".join(f"{k}={v}" for k, v in labels.items())


def seed_rows(labels: dict, res: Results, steps_lost: bool = True) -> list[dict]:
    """One tidy row per seed: the ``labels``, then :data:`SEED_FIELDS`.

    ``steps_lost=False`` leaves the steps undone and lost to resets empty (NaN), for
    environments whose score is not a count of steps.
    """
    rows = []
    us = 1e6 / res.steps_per_second
    for i, seed in enumerate(res.seeds):
        n = int(res.episodes[i])
        score, length = res.episode_returns[i, :n], res.episode_lengths[i, :n]
        reset_ep = res.episode_resets[i, :n] > 0
        undone = float(np.sum(length - score)) if steps_lost else math.nan
        lost = float(np.sum(score[reset_ep])) if steps_lost else math.nan
        rows.append({
            **labels, "seed": int(seed), "violations": int(res.violations[i]),
            "halted": int(res.halted[i]), "resets": int(res.resets[i]),
            "backtracks": int(res.backtracks[i]), "dead_ends": int(res.dead_ends[i]),
            "interventions": int(res.interventions[i]), "episodes": n,
            "env_steps": int(res.env_steps[i]), "steps_undone": undone,
            "steps_lost_resets": lost, "solved_at": float(res.solved_at[i]),
            "us_per_decision": us, "wall_time_s": res.wall_time,
            "compile_time_s": res.compile_time,
        })
    return rows


def episode_rows(labels: dict, res: Results) -> list[dict]:
    """One tidy row per finished episode: the ``labels``, then ``EPISODE_COLUMNS``."""
    return [{**labels, **{k: row[k] for k in EPISODE_COLUMNS}} for row in res.episodes_table()]


# ----------------------------------------------------------------- where a study writes


def output_folder(name: str, out: str, settings: object, default: object,
                  progress: bool = True) -> str:
    """``out``, unless it is study ``name``'s committed record (``results/<name>``, from
    the working folder or this checkout) and ``settings`` are not its ``default``: then
    the ``quick/<name>`` folder beside it (said in one line when ``progress``).

    >>> from jaxshield.studies import compare_modes as cm
    >>> output_folder("compare_modes", "results/compare_modes", cm.QUICK, cm.DEFAULT, False)
    'results/quick/compare_modes'
    >>> output_folder("compare_modes", "/tmp/x", cm.QUICK, cm.DEFAULT, False)
    '/tmp/x'
    """
    if settings == default or not is_record(out, os.path.join("results", name)):
        return out
    target = os.path.join(os.path.dirname(os.path.normpath(out)), "quick", name)
    if progress:
        print(f"[{name}] not the default settings: writing {target}/, not the committed "
              f"record {out}/", flush=True)
    return target


def is_study_folder(out: str) -> bool:
    """Whether ``out`` is missing, empty, or a study's folder (its ``config.json`` one a
    study wrote: its settings and its cases)."""
    if not os.path.isdir(out) or not os.listdir(out):
        return not os.path.exists(out) or os.path.isdir(out)
    return folder_record(out) is not None


def folder_record(out: str) -> dict | None:
    """The ``config.json`` a study wrote in ``out`` (None: none there, or not a study's)."""
    try:
        with open(os.path.join(out, "config.json")) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return None
    ok = (isinstance(record, dict) and {"settings", "cases"} <= set(record)
          and isinstance(record["settings"], dict))
    return record if ok else None


def study_named(settings: dict) -> str | None:
    """The study whose settings have exactly the fields of ``settings`` (a
    ``config.json``'s; each study's fields are its own). None: no study's."""
    from jaxshield.studies import STUDIES

    for name, study in sorted(STUDIES.items()):
        if set(settings) == {f.name for f in dataclasses.fields(study.settings)}:
            return name
    return None


def settings_difference(have: dict, want: object) -> str | None:
    """The settings in which a folder's ``config.json`` (``have``) differs from the
    settings asked for, ``"name X there, Y asked"`` (None: none)."""
    want = json.loads(json.dumps(dataclasses.asdict(want)))
    diff = [k for k in want if have.get(k) != want[k]]
    return "; ".join(f"{k} {have.get(k)!r} there, {want[k]!r} asked" for k in diff) or None


def another_record(out: str, name: str | None) -> str | None:
    """The study (other than ``name``) whose committed record ``out`` is: this
    checkout's ``results/<study>``, or a folder of that name that holds files, from the
    working folder (None: none). With ``name`` None, every study is another."""
    from jaxshield.studies import STUDIES

    for other in sorted(STUDIES):
        record = os.path.join("results", other)
        if other == name or not is_record(out, record):
            continue
        ours = os.path.realpath(out) == in_checkout(record)
        if ours or (os.path.isdir(out) and os.listdir(out)):
            return other
    return None


def check_output_folder(out: str, name: str | None = None, settings: object = None,
                        force: bool = False) -> None:
    """Refuse, before anything runs, a folder a study would write its files into that
    holds files no study wrote (a study replaces its own files, never a user's), or,
    for study ``name``, another study's committed record (:func:`another_record`: its
    ``config.json`` is a study's too), another study's results, or (with ``settings``,
    unless ``force``) this study's results of other settings: the run would replace
    them.

    Raises:
      ValueError: naming the folder.

    >>> try:
    ...     check_output_folder("results/compare_modes", "paper")
    ... except ValueError as e:
    ...     print(str(e).split(": ")[1])
    it is the committed record of the compare_modes study; give another folder
    """
    if not out.strip():
        raise ValueError(f"out={out!r} is invalid: it names no folder; give a folder path "
                         f"such as results/{name or 'paper'}")
    beside = os.path.basename(unfinished_folder(out)) + ".lock"  # the longest name
    most = _name_max(unfinished_folder(out))
    if len(os.fsencode(beside)) > most:
        raise ValueError(f"out={out!r} is invalid: its name is too long for the files a "
                         f"study writes beside it ({beside!r}, {len(os.fsencode(beside))} "
                         f"bytes; at most {most} here); choose a shorter name")
    other = another_record(out, name)
    if other is not None:
        raise ValueError(f"out={out!r} is invalid: it is the committed record of the "
                         f"{other} study; give another folder")
    if not is_study_folder(out):
        what = "a file" if os.path.exists(out) and not os.path.isdir(out) else (
            "a folder whose config.json no study wrote")
        raise ValueError(f"out={out!r} is invalid: it is {what}; give a new or empty "
                         "folder, or one a study wrote")
    check_unfinished_folder(out, name, settings, force)
    record = folder_record(out) if os.path.isdir(out) else None
    if record is None or name is None:
        return
    there = study_named(record["settings"])
    if there != name:
        raise ValueError(f"out={out!r} is invalid: it holds the results of "
                         f"{'the ' + there if there else 'another'} study, which this run "
                         "would replace; give another folder")
    why = None if settings is None or force else settings_difference(record["settings"],
                                                                      settings)
    if why is not None:
        raise ValueError(f"out={out!r} is invalid: it holds a run of this study with other "
                         f"settings ({why}), which this run would replace; give another "
                         f"folder, or {FORCE} to replace it")


def _name_max(out: str) -> int:
    """The longest file name the file system of ``out``'s nearest existing folder takes
    (255 where it does not say)."""
    folder = os.path.dirname(os.path.normpath(out)) or os.curdir
    while folder and not os.path.isdir(folder):
        folder = os.path.dirname(folder) or os.curdir
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def study_output(name: str, out: str, settings: object, default: object,
                 progress: bool = True, force: bool = False) -> str:
    """The folder a study's ``run`` writes: :func:`output_folder`, checked
    (:func:`check_output_folder`) before anything runs."""
    out = output_folder(name, out, settings, default, progress)
    check_output_folder(out, name, settings, force)
    return out


# The file a study writes first into its unfinished folder: what holds it is a study's
# own, which the next run into the same ``--out`` may delete (never moved into ``out``).
UNFINISHED_MARK = ".written-by-a-study"
# The folder in the unfinished folder where each finished case's results are stored as
# it ends (:func:`keep_each`): a run of the same settings goes on from them. Never moved
# into ``out``.
FINISHED = ".finished-cases"


def check_unfinished_folder(out: str, name: str | None = None, settings: object = None,
                            force: bool = False) -> None:
    """Refuse what is at ``out``'s :func:`unfinished_folder` if a run there would lose
    files: a run deletes that folder first, with what it holds. Refused: a file, a link,
    a folder that holds files and not :data:`UNFINISHED_MARK` (a user's), and, for study
    ``name`` unless ``force``, what an interrupted or failed run of another study, or of
    this one with other ``settings``, left there (the cases it finished): the same
    study's with the same settings goes on from its finished cases (:func:`keep_each`).
    A ``ValueError``
    naming it; nothing there, an empty folder or a study's of the same run, None."""
    unfinished = unfinished_folder(out)
    if not os.path.lexists(unfinished):
        return
    where = (f"out={out!r} is invalid: {unfinished!r}, where a study writes its files "
             "until they are all written,")
    if os.path.islink(unfinished) or not os.path.isdir(unfinished):
        what = "a link" if os.path.islink(unfinished) else "a file"
        raise ValueError(f"{where} is {what}; move it away")
    held = os.listdir(unfinished)
    if held and UNFINISHED_MARK not in held:
        raise ValueError(f"{where} holds files no study wrote, which the run would "
                         "delete; move it away")
    finished = os.path.join(unfinished, FINISHED)
    if os.path.lexists(finished) and (os.path.islink(finished) or not os.path.isdir(finished)
                                      or not all(_ours_finished(e)
                                                 for e in os.listdir(finished))):
        raise ValueError(f"{where} holds files no study wrote in {FINISHED}/, which the "
                         "run would delete; move them away")
    record = folder_record(unfinished)
    if name is None or force or record is None:
        return
    there = study_named(record["settings"])
    if there != name:
        whose = f"the {there} study's" if there else "another study's"
    else:
        diff = None if settings is None else settings_difference(record["settings"],
                                                                 settings)
        whose = diff and f"this study's with other settings ({diff})"
    if whose:
        raise ValueError(f"{where} holds what an unfinished run ({whose}) left, which "
                         "this run would delete; move it away or give another folder, or "
                         f"{FORCE} to delete it")


def unfinished_folder(out: str) -> str:
    """Where a study writes its files until every one is written (:func:`writes_folder`):
    a hidden folder beside ``out``, on the same file system. Beside the folder ``out``
    names, not a link to it: where ``out`` or a folder above it is a symbolic link, the
    path is the target's (absolute), so a run through the link and one through the
    folder's own name share the folder and its lock, and the files move within one
    file system.

    ``out`` named ``.`` or ``..`` is named by its absolute path: its folder goes beside
    it, not in it.

    >>> unfinished_folder("results/paper"), unfinished_folder("runs/a/")
    ('results/.paper.unfinished', 'runs/.a.unfinished')
    """
    out = os.path.normpath(out)
    target = os.path.realpath(out)
    if target != os.path.abspath(out) or os.path.basename(out) in (os.curdir, os.pardir):
        out = target  # a link on the way: the folder's own name; "." or "..": its name
    head, tail = os.path.split(out)
    return os.path.join(head, f".{tail}.unfinished")


def writes_folder(name: str, default: object):
    """A study's ``run(out, settings, progress=True, force=False)`` from its body
    ``body(folder, settings, progress) -> dict``.

    The folder is checked first (:func:`study_output`; a ``ValueError`` before anything
    runs); the body writes every file into :func:`unfinished_folder`, and only once it
    returns are they moved into ``out``, one rename each (a Ctrl-C meanwhile raised
    after the last, :func:`jaxshield.interrupts.deferred`; a folder in ``out`` where a
    file goes refused before the first, :func:`check_moves`). A run that fails or is
    interrupted leaves ``out`` as it was (the record of the run before stays whole) and
    what it had done in the unfinished folder. The next run of the same settings goes
    on from the cases it finished, stored there in :data:`FINISHED` by a body that runs
    its cases through :func:`keep_each` with that folder, and replaces its other files;
    either is said on stderr (:func:`_take_unfinished`). A folder there that holds
    files and not the study's mark, :data:`UNFINISHED_MARK`, is a user's, and one of
    another study or of other settings holds cases this run would delete: refused
    unless ``force`` (:func:`check_unfinished_folder`). While it
    runs it holds a lock beside them (:func:`jaxshield.files.sole_writer`): a second run
    into ``out`` meanwhile is refused (:class:`~jaxshield.files.Busy`, a ``ValueError``)
    before it runs anything. The result's ``"out"`` is ``out``.
    """
    def wrap(body):
        @functools.wraps(body)
        def run(out: str, s: object = default, progress: bool = True,
                force: bool = False) -> dict:
            out = study_output(name, out, s, default, progress, force)
            work = unfinished_folder(out)
            with sole_writer(work + ".lock", repr(out)):  # the one run writing out
                check_unfinished_folder(out, name, s, force)  # (again: it may have
                # changed meanwhile)
                if os.path.isdir(work):
                    _take_unfinished(work, name, s)
                os.makedirs(work, exist_ok=True)
                mark = os.path.join(work, UNFINISHED_MARK)
                write_json(mark, {"out": out})
                result = body(work, s, progress)
                os.makedirs(os.path.realpath(out), exist_ok=True)  # (a link: its target)
                entries = sorted(set(os.listdir(work)) - {UNFINISHED_MARK, FINISHED})
                check_moves(work, out, entries)
                move_into(work, out, entries)
            return {**result, "out": out}
        return run
    return wrap


def _take_unfinished(work: str, name: str, settings: object) -> None:
    """Make the unfinished folder ``work`` (checked: the study's own) ready for a run of
    study ``name`` with ``settings``: the finished cases that a run of the same settings
    stored in :data:`FINISHED` stay, for the run to go on from (:func:`keep_each`);
    every other file goes, so that only this run's files move into ``--out``. Either
    way said on stderr when something was there."""
    record = folder_record(work)
    same = (record is not None and study_named(record["settings"]) == name
            and settings_difference(record["settings"], settings) is None)
    keep = same and os.path.isdir(os.path.join(work, FINISHED))  # (keep_each says so)
    left = sorted(set(os.listdir(work)) - {UNFINISHED_MARK, "config.json"})
    for entry in os.listdir(work):
        if not (keep and entry == FINISHED):
            path = os.path.join(work, entry)
            (shutil.rmtree if os.path.isdir(path) and not os.path.islink(path)
             else os.remove)(path)
    if left and not keep:
        sys.stderr.write(f"{name}: deleting {work}/, what an unfinished run left "
                         f"({', '.join(left)}): its cases are computed again\n")


def _ours_finished(entry: str) -> bool:
    """Whether ``entry`` of :data:`FINISHED` is a file :func:`keep_each` writes there: a
    case's ``<i>.npz``, or the temporary file of one being written."""
    return re.fullmatch(r"\d+\.npz|\.\d+\.npz\..+\.partial", entry) is not None


def one_file_system(a: str, b: str) -> bool:
    """Whether folders ``a`` and ``b`` are on one file system (a rename between them
    works)."""
    return os.stat(a).st_dev == os.stat(b).st_dev


def move_into(work: str, out: str, entries: Sequence[str]) -> None:
    """Move ``entries`` of the unfinished folder ``work`` into ``out``, then remove
    ``work``: one rename each, a Ctrl-C held until all are done
    (:func:`jaxshield.interrupts.deferred`).

    Where ``out`` is on another file system (a mount point: a rename onto it fails),
    every entry is first copied into ``out`` under a hidden name; if a copy fails (a
    full disk) or is interrupted, the copies are removed and ``out`` is as it was, the
    files kept in ``work``. Then the copies are renamed, within ``out``.
    """
    staged: dict[str, str] = {}
    if not one_file_system(work, out):
        try:
            for entry in entries:
                staged[entry] = _copy_into(os.path.join(work, entry), out)
        except BaseException:
            for copy in staged.values():
                (shutil.rmtree if os.path.isdir(copy) else os.remove)(copy)
            raise
    with deferred():  # every file moved, or (before the first) none
        for entry in entries:
            os.replace(staged.get(entry, os.path.join(work, entry)), os.path.join(out, entry))
        shutil.rmtree(work)


def _copy_into(src: str, out: str) -> str:
    """A copy of the file or folder ``src`` in folder ``out``, under a fresh hidden name
    (``.<name>.<random>.partial``, as :func:`jaxshield.files.write_atomic` names its
    temporary files); returns its path."""
    prefix = f".{os.path.basename(src)}."
    if os.path.isdir(src):
        copy = tempfile.mkdtemp(dir=out, prefix=prefix, suffix=".partial")
        shutil.copytree(src, copy, dirs_exist_ok=True)
        return copy
    fd, copy = tempfile.mkstemp(dir=out, prefix=prefix, suffix=".partial")
    os.close(fd)
    try:
        shutil.copyfile(src, copy)
    except BaseException:
        os.remove(copy)
        raise
    return copy


def check_moves(work: str, out: str, entries: Sequence[str]) -> None:
    """Refuse, before any file moves, a folder in ``out`` where the study would move a
    file of ``work`` of the same name (a rename onto it fails, and ``out`` would be
    left part old, part new): a ``ValueError`` naming it."""
    for entry in entries:
        src, dest = os.path.join(work, entry), os.path.join(out, entry)
        if (os.path.isdir(dest) and not os.path.islink(dest)
                and not (os.path.isdir(src) and not os.listdir(dest))):
            raise ValueError(f"{dest!r} is a folder where the study writes its {entry}; "
                             "move it away and run the study again")


def write_config(out: str, settings: object, cases: list[Case]) -> None:
    """``config.json``: the settings and every case's labels and configuration."""
    write_json(os.path.join(out, "config.json"), {
        "settings": dataclasses.asdict(settings),
        "cases": [{"labels": labels, "config": cfg.to_dict()} for labels, cfg in cases],
    }, indent=2)


def cases_at_once(num_cases: int) -> int:
    """How many of ``num_cases`` cases :func:`run_each` runs at once: one per device."""
    return max(1, min(num_cases, len(jax.devices())))


def longest_first(named: Sequence[tuple[str, Config]], seeds: Sequence[int]) -> list[int]:
    """The indices of ``named`` by the time :func:`jaxshield.results.estimate` gives each
    case with all of ``seeds``, longest first (ties in their given order).

    Started in this order, the cases that run at once end close together: a long case
    started last would run alone at the end while the other devices idle.
    """
    cost = [estimate(cfg, seeds, devices=jax.devices()[:1]).seconds_per_decision
            * cfg.total_steps for _, cfg in named]
    return sorted(range(len(named)), key=lambda i: -cost[i])


def run_each(named: Sequence[tuple[str, Config]], seeds: Sequence[int],
             progress: bool = True) -> Iterator[tuple[int, Results]]:
    """Run every ``(name, config)`` through :func:`jaxshield.run` on ``seeds``:
    ``-> (index, results)`` of each case as it ends.

    With one device, or one case, the cases run one after the other on all the devices,
    in order, each with its progress bar. With ``D > 1`` devices, ``D`` cases run at
    once, each on a device of its own with every seed (module doc), the longest first
    (:func:`longest_first`); a line marks each start (the caller marks each end). A
    case that fails does not stop the others: the first failure is raised once every
    other case has ended and been yielded. A Ctrl-C while it waits drops the cases not
    started; the running ones, which cannot be stopped midway (nor can the process end
    before them), are waited for and yielded as they end, and then the interrupt is
    raised. A second Ctrl-C stops the wait.
    """
    devices = jax.devices()
    at_once = cases_at_once(len(named))
    if at_once == 1:
        for i, (name, cfg) in enumerate(named):
            if progress:
                print(f"[{name}] {len(seeds)} seeds × {cfg.total_steps} decisions", flush=True)
            yield i, run(cfg, seeds, progress=progress, label=name)
        return

    free: queue.SimpleQueue = queue.SimpleQueue()
    for device in devices[:at_once]:
        free.put(device)

    def one(name: str, cfg: Config) -> Results:
        device = free.get()
        try:
            if progress:
                print(f"[{name}] {len(seeds)} seeds × {cfg.total_steps} decisions on "
                      f"{device}", flush=True)
            return run(cfg, seeds, progress=False, label=name, devices=[device])
        finally:
            free.put(device)

    pool = ThreadPoolExecutor(max_workers=at_once)
    failure, given = None, set()

    def ended(waiting):
        """``(index, results)`` of every case of ``waiting`` that succeeds, as it ends."""
        nonlocal failure
        for job in as_completed(waiting):
            given.add(job)
            try:
                res = job.result()
            except Exception as e:  # noqa: BLE001  (raised below, after the others)
                failure = failure or e
                continue
            yield jobs[job], res

    try:
        jobs = {pool.submit(one, *named[i]): i for i in longest_first(named, seeds)}
        try:
            yield from ended(jobs)
        except KeyboardInterrupt:
            running = [job for job in jobs if job not in given and not job.cancel()]
            count = "1 case" if len(running) == 1 else f"{len(running)} cases"
            sys.stderr.write(f"interrupted: waiting for the {count} running to end, to keep "
                             "them; Ctrl-C again to stop now\n")
            yield from ended(running)
            raise
    finally:  # (every case has ended, but after a second Ctrl-C)
        pool.shutdown(wait=False, cancel_futures=True)
    if failure is not None:
        raise failure


class CaseFiles:
    """Where a study keeps its cases' files as they end: the folder it works in, or,
    once a file cannot be written there (a full disk), a fresh folder in the temporary
    folder, said in one line on stderr; every later file goes there too, so that the
    cases that end after it are kept as well. :meth:`check` then raises: the study
    stops before its tables and figures, the files kept.

    >>> import tempfile
    >>> files = CaseFiles(tempfile.mkdtemp())
    >>> os.path.basename(files.write("a.txt", lambda path: open(path, "w").write("a")))
    'a.txt'
    >>> files.rescue is None
    True
    """

    def __init__(self, folder: str):
        self.folder = folder
        self.rescue: str | None = None  # the temporary folder, once a write failed
        self.error: OSError | None = None  # why

    def write(self, name: str, write: Callable[[str], object]) -> str:
        """``write(path)`` of the file ``name``, in the folder or the rescue; returns the
        path it wrote."""
        if self.rescue is None:
            path = os.path.join(self.folder, name)
            try:
                write(path)
                return path
            except OSError as e:
                self.rescue = tempfile.mkdtemp(prefix="jaxshield-rescued-")
                self.error = e
                sys.stderr.write(f"could not write {name} in {self.folder}/ "
                                 f"({e.strerror or e}); the cases' files go to "
                                 f"{self.rescue}/ instead\n")
        path = os.path.join(self.rescue, name)
        write(path)
        return path

    def check(self) -> None:
        """An ``OSError`` if some file went to the rescue folder (naming it)."""
        if self.rescue is not None:
            raise OSError(self.error.errno, f"{self.error.strerror or self.error} in "
                          f"{self.folder}/: the cases done are saved in {self.rescue}/")


def finished_cases(folder: str, named: Sequence[tuple[str, Config]],
                   seeds: Sequence[int]) -> dict[int, Results]:
    """The cases of ``named`` whose results an earlier run stored in ``folder``'s
    :data:`FINISHED` (:func:`keep_each`), by index: each with exactly its configuration
    and ``seeds`` (a file that cannot be read, or of another case, is not one)."""
    from jaxshield.checkpoint import config_difference
    from jaxshield.results import load

    found = {}
    for i, (_, cfg) in enumerate(named):
        try:
            res = load(os.path.join(folder, FINISHED, f"{i}.npz"))
        except (OSError, ValueError):  # none, or unreadable: run it
            continue
        if (config_difference(res.config, cfg.to_dict()) is None
                and res.seeds.tolist() == list(seeds)):
            found[i] = res
    return found


def _store_finished(folder: str, i: int, res: Results) -> None:
    """Case ``i``'s results in ``folder``'s :data:`FINISHED`, for a run that goes on
    after this one stops; a file that cannot be written only means the case would be
    run again (a full disk is said by the study's own files)."""
    try:
        os.makedirs(os.path.join(folder, FINISHED), exist_ok=True)
        res.save(os.path.join(folder, FINISHED, f"{i}.npz"), overwrite=True)
    except (OSError, ValueError):  # (a folder where the file goes is a ValueError)
        pass


def keep_each(named: Sequence[tuple[str, Config]], seeds: Sequence[int],
              keep: Callable[[int, Results], None], progress: bool = True,
              folder: str | None = None) -> None:
    """:func:`run_each`, handing each case to ``keep(index, results)`` (its files
    written) as it ends, a Ctrl-C meanwhile held until ``keep`` returns and then
    handled as one while :func:`run_each` waits: the cases running then are waited for
    and kept too, before it is raised.

    With ``folder`` (the study's unfinished folder), each case's results are stored in
    its :data:`FINISHED` as the case ends, and the cases an earlier run of the same
    settings stored there (:func:`finished_cases`) are handed to ``keep`` first, in
    order, and not run again: a study stopped by Ctrl-C or a failure goes on from them.

    A loop over :func:`run_each` that writes each case lost them: an interrupt raised in
    the loop's body never reaches the generator, which closes, and the cases running
    then are dropped.
    """
    before = {} if folder is None else finished_cases(folder, named, seeds)
    stored = (sorted(os.listdir(os.path.join(folder, FINISHED)))
              if folder is not None and os.path.isdir(os.path.join(folder, FINISHED)) else [])
    if stored:  # an earlier run's: said, with what of it could not be used
        unused = sorted(set(stored) - {f"{i}.npz" for i in before})
        count = "1 case" if len(before) == 1 else f"{len(before)} cases"
        sys.stderr.write(f"going on from the {count} of {len(named)} that the run before "
                         f"finished (stored in {folder}/{FINISHED}/)" + (
                             f"; not used: {', '.join(unused)}" if unused else "") + "\n")
    for i in sorted(before):
        if progress:
            print(f"[{named[i][0]}] finished by the run before: kept", flush=True)
        with deferred():
            keep(i, before[i])
    todo = [i for i in range(len(named)) if i not in before]
    ended = run_each([named[i] for i in todo], seeds, progress)
    interrupt: KeyboardInterrupt | None = None
    while True:
        try:  # an interrupt goes to where run_each waits for the others
            j, res = next(ended) if interrupt is None else ended.throw(interrupt)
        except StopIteration:
            return
        interrupt = None
        try:
            with deferred():  # the case's files all written, or (before it) none
                if folder is not None:
                    _store_finished(folder, todo[j], res)
                keep(todo[j], res)
        except KeyboardInterrupt as e:
            interrupt = e


def run_cases(out: str, settings: object, cases: list[Case], progress: bool = True,
              steps_lost: bool = True) -> list[dict]:
    """Write ``config.json``, run every case on seeds ``0 … settings.seeds - 1``
    (:func:`keep_each`) and rewrite ``seeds.csv`` and ``episodes.csv`` as each ends,
    their rows in the order of ``cases`` (elsewhere if they cannot be written in
    ``out``, and then an ``OSError`` once every case has ended: :class:`CaseFiles`).

    Returns the rows of ``seeds.csv`` read back.
    """
    write_config(out, settings, cases)
    seeds = list(range(settings.seeds))
    label_fields = tuple(cases[0][0])
    per_seed: dict[int, list] = {}
    per_episode: dict[int, list] = {}

    files = CaseFiles(out)

    def keep(i: int, res: Results) -> None:
        labels = cases[i][0]
        per_seed[i] = seed_rows(labels, res, steps_lost)
        per_episode[i] = episode_rows(labels, res)
        if progress:
            print(f"[{label(labels)}] {res.wall_time:.0f} s ({res.compile_time:.0f} s "
                  "compiling)", flush=True)
        files.write("seeds.csv", lambda path: write_csv(path, in_order(per_seed),
                                                        label_fields + SEED_FIELDS))
        files.write("episodes.csv", lambda path: write_csv(
            path, in_order(per_episode), label_fields + EPISODE_COLUMNS))

    keep_each([(label(labels), cfg) for labels, cfg in cases], seeds, keep, progress,
              folder=out)
    files.check()
    return read_csv(os.path.join(out, "seeds.csv"))


def in_order(rows_by_case: dict[int, list]) -> list:
    """The rows of the cases done so far, case by case in the cases' order."""
    return [row for i in sorted(rows_by_case) for row in rows_by_case[i]]


def aggregate(rows: list[dict]) -> dict:
    """What one case's per-seed rows add up to: the numbers every table draws from."""
    solved = column(rows, "solved_at")
    return {
        "seeds": len(rows),
        "violations": float(column(rows, "violations").sum()),
        "seeds_violating": int((column(rows, "violations") > 0).sum()),
        "halted": int(column(rows, "halted").sum()),
        **{k: float(column(rows, k).sum()) for k in EVENTS},
        **{f"{k}_seeds": int((column(rows, k) > 0).sum()) for k in EVENTS},
        "env_steps": float(column(rows, "env_steps").sum()),
        "steps_undone": float(column(rows, "steps_undone").sum()),
        "steps_lost_resets": float(column(rows, "steps_lost_resets").sum()),
        "solved": median_iqr(solved),
        "solved_median": median(solved),
        "fraction_solved": float(np.mean(~np.isnan(solved))),
        "us_per_decision": float(column(rows, "us_per_decision")[0]),
        "wall_time_s": float(column(rows, "wall_time_s")[0]),
    }


def events(agg: dict, key: str) -> str:
    """A shield event's cell, ``total (seeds with any/seeds)``, from :func:`aggregate`.

    >>> events({"resets": 12.0, "resets_seeds": 3, "seeds": 8}, "resets")
    '12 (3/8)'
    """
    return f"{fmt(agg[key])} ({agg[key + '_seeds']}/{agg['seeds']})"


def lost_share(agg: dict, key: str) -> float:
    """``agg[key]`` as a share of the case's real environment steps."""
    return agg[key] / max(agg["env_steps"], 1)
