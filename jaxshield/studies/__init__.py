"""The paper's reproduction and the studies beyond it, each a function of its settings
that writes a folder of results.

A study runs its configurations (*cases*) through :func:`jaxshield.run` on the same
seeds, so a seed's random regions are the same in every case, and writes to its own
folder, as each piece is ready (a later failure loses nothing already computed). The
pieces go to a hidden folder beside the output folder and are moved into it once all
are written, so a run that fails or is interrupted leaves the folder's earlier results
whole (:func:`~jaxshield.studies.cases.writes_folder`). A folder that holds another
study's results, or this study's of other settings, is refused before anything runs
(``--force`` replaces the latter). A study writes:

- tidy CSV: ``seeds.csv``, one row per (case, seed) with the per-seed totals (and, for
  CartPole, the environment steps lost to backtracks and resets, defined below), and
  ``episodes.csv``, one row per (case, seed, episode); the timeline writes
  ``timeline.csv`` instead, one row per decision of the episode it draws, and the
  paper ``episodes.csv`` (with a ``halted`` column) beside one ``.npz`` per case;
- one or two figures (PNG);
- ``summary.md``: the table(s), computed from the CSV read back, and what they say;
- ``config.json``: the settings and every configuration.

Steps lost (CartPole, where an episode's score is the number of steps of its surviving
trajectory). *Undone by backtracks*: per finished episode, ``length - score``, the real
steps taken that are not part of the surviving trajectory (a backtrack of age ``k``
undoes ``k`` steps). *Lost to resets*: per finished episode ended by a dead-end reset,
its score, the surviving trajectory thrown away (in ``reset`` mode that is every real
step of the episode; in ``backtrack`` mode a reset is the fallback when the history is
too short or the episode's backtrack budget is spent, and its undone steps are already
counted above). Decisions after a seed's last episode end are in no finished episode
and are not counted.

The modules, in the order the data flows: :mod:`~jaxshield.studies.cases` (the common
configuration; run cases, tidy rows, totals), :mod:`~jaxshield.studies.tables` (CSV
out and back, cells, Markdown), :mod:`~jaxshield.studies.figures` (box plots, bars, the
paper-form score figure), one module per study (``paper``, ``compare_modes``,
``sweep_depth``, ``many_regions``, ``other_envs``, ``backtrack_timeline``: each with
its ``Settings``, ``DEFAULT``, ``QUICK``, ``cases(settings)``, ``run(out, settings)``
and ``DESCRIPTION``), and :mod:`~jaxshield.studies.command`, the command line all of
them share (``--seeds``, ``--steps``, ``--out``, ``--quick``; the scripts in
``experiments/`` only call :func:`main`). :data:`STUDIES` names them:

>>> sorted(STUDIES)
['backtrack_timeline', 'compare_modes', 'many_regions', 'other_envs', 'paper', 'sweep_depth']
>>> STUDIES["compare_modes"].quick
Settings(seeds=3, steps=1000, depth=2, modes=('none', 'mask', 'reset', 'backtrack'))
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from jaxshield.studies import (
    backtrack_timeline,
    command,
    compare_modes,
    many_regions,
    other_envs,
    paper,
    sweep_depth,
)


@dataclass(frozen=True)
class Study:
    """What the registry knows of one study."""

    name: str
    settings: type  # a frozen dataclass with (at least) ``seeds`` and ``steps``
    default: Any  # settings of the default run
    quick: Any  # settings of ``--quick``
    run: Callable[..., dict]  # (out, settings, progress=True) -> {"text": summary, ...}
    cases: Callable[[Any], Any]  # settings -> configurations (built eagerly: bad ones fail)
    description: str  # one line, for ``--help``

    @classmethod
    def of(cls, module: ModuleType) -> Study:
        """The record of a study module (its name is the module's)."""
        return cls(module.__name__.rsplit(".", 1)[-1], module.Settings, module.DEFAULT,
                   module.QUICK, module.run, module.cases, module.DESCRIPTION)


# The quick runs of the studies beyond the paper share seeds and steps, so that a case
# common to two of them (e.g. the backtrack shield at depth 2 with one region) is the
# same compiled program: a persistent compilation cache (as the test suite sets one)
# then compiles it once.
STUDIES: dict[str, Study] = {
    s.name: s for s in map(Study.of, (paper, compare_modes, sweep_depth, many_regions,
                                      other_envs, backtrack_timeline))
}


def main(name: str, argv: list[str] | None = None, prog: str | None = None) -> int:
    """The command line of study ``name`` (a key of :data:`STUDIES`), as ``prog``."""
    if name not in STUDIES:
        raise ValueError(f"unknown study {name!r}; known: {', '.join(STUDIES)}")
    return command.main(STUDIES[name], argv, prog)
