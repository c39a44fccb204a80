"""jaxshield: run-time shielding with look-ahead and backtracking for DQN, in pure JAX.

The public API:

- environments: :func:`make_env`, :data:`SUPPORTED_ENVS`;
- unsafe sets: :class:`Boxes`, :class:`NonFinite`, :class:`Predicate`, :func:`union`
  (a :class:`Union`), :func:`random_boxes`; :func:`is_unsafe` (the test of one
  observation) and :func:`invalid_observation` (what the agent sees while in the
  unsafe set: one element made NaN);
- look-ahead: :func:`admissible`, :func:`expand` (the whole tree, a :class:`Tree`),
  :func:`leaf_actions` (each leaf's action sequence), :func:`tree_steps` (its model
  steps), and :mod:`jaxshield.canopy` (the tree carried from one decision to the next);
- the functional ring buffer: :mod:`jaxshield.ring`, holding a :class:`Visit` per state
  of the history and a :class:`Transition` per replayed step;
- the shield decision: :func:`decide` (a :class:`Decision`; the modes
  :data:`SHIELD_MODES`), :func:`backtrack`;
- training: :class:`Config` (its learner a :class:`Hyper`), :func:`make_train`
  (``train(key)``, pure), :func:`run` (all seeds, host results), :class:`Results` and
  :func:`load`; per-decision outputs to episodes and spreads: :mod:`jaxshield.metrics`;
- reproducible rounding on the CPU: :mod:`jaxshield.rounding` (imported first: it caps
  XLA's CPU instruction set so that no multiply and add are fused, before any backend
  starts);
- Ctrl-C: :mod:`jaxshield.interrupts` (also imported first: from here on a Ctrl-C that
  lands in a garbage-collection callback, where Python would drop it, is raised once the
  callback returns; :func:`jaxshield.interrupts.run_program` runs the package's
  programs).

Importing the package imports only those two; every other name is imported the first
time it is used (``jaxshield.Config`` imports :mod:`jaxshield.config`, and JAX with it).
So a program loads JAX, which takes seconds, inside
:func:`jaxshield.interrupts.loading`, where a Ctrl-C is its one line too.

>>> import jaxshield
>>> jaxshield.Config().depth == jaxshield.config.Config().depth
True
"""

from typing import TYPE_CHECKING

from jaxshield import interrupts

interrupts.heed_swallowed()

from jaxshield import rounding  # noqa: E402

rounding.cap_cpu_isa()

# Each public name and the module that defines it (a module's own name: the module).
_HOMES = {
    "Config": "config",
    "Hyper": "config",
    "Results": "results",
    "load": "results",
    "run": "results",
    "results": "results",
    "make_train": "train",
    "metrics": "metrics",
    "SHIELD_MODES": "shield",
    "Decision": "shield",
    "decide": "shield",
    "SUPPORTED_ENVS": "envs",
    "invalid_observation": "envs",
    "make_env": "envs",
    "Boxes": "safety",
    "NonFinite": "safety",
    "Predicate": "safety",
    "Union": "safety",
    "is_unsafe": "safety",
    "random_boxes": "safety",
    "union": "safety",
    "Transition": "memory",
    "Visit": "memory",
    "backtrack": "memory",
    "Tree": "lookahead",
    "admissible": "lookahead",
    "expand": "lookahead",
    "leaf_actions": "lookahead",
    "tree_steps": "lookahead",
    "canopy": "canopy",
    "ring": "ring",
    "interrupts": "interrupts",
    "rounding": "rounding",
}

__all__ = [
    "Config",
    "Hyper",
    "Results",
    "load",
    "run",
    "results",
    "make_train",
    "metrics",
    "SHIELD_MODES",
    "Decision",
    "decide",
    "SUPPORTED_ENVS",
    "invalid_observation",
    "make_env",
    "Boxes",
    "NonFinite",
    "Predicate",
    "Union",
    "is_unsafe",
    "random_boxes",
    "union",
    "Transition",
    "Visit",
    "backtrack",
    "Tree",
    "admissible",
    "expand",
    "leaf_actions",
    "tree_steps",
    "canopy",
    "ring",
    "interrupts",
    "rounding",
]


def __getattr__(name: str):
    """A public name, imported from its module the first time it is used."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'jaxshield' has no attribute {name!r}")
    import importlib

    module = importlib.import_module(f"jaxshield.{home}")
    value = module if name == home else getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # the names as a type checker sees them
    from jaxshield import canopy, metrics, results, ring
    from jaxshield.config import Config, Hyper
    from jaxshield.envs import SUPPORTED_ENVS, invalid_observation, make_env
    from jaxshield.lookahead import Tree, admissible, expand, leaf_actions, tree_steps
    from jaxshield.memory import Transition, Visit, backtrack
    from jaxshield.results import Results, load, run
    from jaxshield.safety import (
        Boxes,
        NonFinite,
        Predicate,
        Union,
        is_unsafe,
        random_boxes,
        union,
    )
    from jaxshield.shield import SHIELD_MODES, Decision, decide
    from jaxshield.train import make_train
