"""jaxshield: run-time shielding with look-ahead and backtracking for DQN, in pure JAX.

The public API:

- environments: :func:`make_env`, :data:`SUPPORTED_ENVS`;
- unsafe sets: :class:`Boxes`, :class:`NonFinite`, :class:`Predicate`, :func:`union`,
  :func:`random_boxes`;
- look-ahead: :func:`admissible`, :func:`expand` (the whole tree), and
  :mod:`jaxshield.canopy` (the tree carried from one decision to the next);
- the functional ring buffer: :mod:`jaxshield.ring`;
- the shield decision: :func:`decide`, :func:`backtrack`;
- training: :class:`Config`, :func:`make_train` (``train(key)``, pure), :func:`run`
  (all seeds, host results), :class:`Results` and :func:`load`.
"""

from jaxshield import canopy, metrics, ring
from jaxshield.config import Config, Hyper
from jaxshield.envs import SUPPORTED_ENVS, invalid_observation, make_env
from jaxshield.lookahead import Tree, admissible, expand, leaf_actions, tree_steps
from jaxshield.memory import Transition, Visit, backtrack
from jaxshield.results import Results, load, run
from jaxshield.safety import Boxes, NonFinite, Predicate, Union, is_unsafe, random_boxes, union
from jaxshield.shield import SHIELD_MODES, Decision, decide
from jaxshield.train import make_train

__all__ = [
    "Config",
    "Hyper",
    "Results",
    "load",
    "make_train",
    "metrics",
    "run",
    "SHIELD_MODES",
    "SUPPORTED_ENVS",
    "Boxes",
    "Decision",
    "NonFinite",
    "Predicate",
    "Transition",
    "Tree",
    "Union",
    "Visit",
    "admissible",
    "backtrack",
    "canopy",
    "decide",
    "expand",
    "invalid_observation",
    "is_unsafe",
    "leaf_actions",
    "make_env",
    "random_boxes",
    "ring",
    "tree_steps",
    "union",
]
