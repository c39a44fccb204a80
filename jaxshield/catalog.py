"""The names a run is set up by, known without loading JAX: the environments, the shield
modes, the most seeds a run takes, where the bench writes. The command line builds its
options from them (:mod:`jaxshield.cli`), so that ``jaxshield --help`` and a mistake in
an option answer at once instead of after the seconds JAX takes to load; the modules
that use them re-export them (:data:`jaxshield.envs.SUPPORTED_ENVS`,
:data:`jaxshield.shield.SHIELD_MODES`, …).

>>> SUPPORTED_ENVS[0] == DEFAULT_ENV, SHIELD_MODES[-1]
(True, 'backtrack')
"""

import os

# Discrete-action gymnax environments with a deterministic ``step_env`` and a vector
# observation: the ones the look-ahead model is exact for (each an EnvSpec in
# jaxshield.envs.SPECS, in this order).
SUPPORTED_ENVS = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0")
DEFAULT_ENV = SUPPORTED_ENVS[0]  # CartPole-v1, the paper's environment

SHIELD_MODES = ("none", "mask", "reset", "backtrack")

# The most seeds a run takes (each holds a replay and a network: far more than any
# machine's memory long before this).
MAX_SEEDS = 2**24

# Where ``jaxshield bench`` writes its record, and where ``--quick`` writes unless
# ``--out`` says: never over the committed record.
BENCH_OUT = "results/bench.json"
QUICK_BENCH_OUT = "results/quick/bench.json"


def unfinished_report(out: str) -> str:
    """Where ``jaxshield bench`` keeps the sections done until the report is written
    whole to ``out``: beside it, ``<stem>.unfinished.json`` (a report of the sections
    done; left there by a run that fails or is interrupted, for ``--resume`` to go on
    from; a full bench's is replaced only with ``--force``).

    >>> unfinished_report("results/bench.json")
    'results/bench.unfinished.json'
    """
    return os.path.splitext(out)[0] + ".unfinished.json"
