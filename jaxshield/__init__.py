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
"""

from jaxshield import interrupts

interrupts.heed_swallowed()

from jaxshield import rounding  # noqa: E402

rounding.cap_cpu_isa()

from jaxshield import canopy, metrics, ring  # noqa: E402
from jaxshield.config import Config, Hyper  # noqa: E402
from jaxshield.envs import SUPPORTED_ENVS, invalid_observation, make_env  # noqa: E402
from jaxshield.lookahead import Tree, admissible, expand, leaf_actions, tree_steps  # noqa: E402
from jaxshield.memory import Transition, Visit, backtrack  # noqa: E402
from jaxshield.results import Results, load, run  # noqa: E402
from jaxshield.safety import Boxes, NonFinite, Predicate, Union, is_unsafe, random_boxes, union  # noqa: E402
from jaxshield.shield import SHIELD_MODES, Decision, decide  # noqa: E402
from jaxshield.train import make_train  # noqa: E402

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
    "interrupts",
    "rounding",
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
