"""Configuration: one frozen, validated dataclass for a whole training run.

A :class:`Config` names the environment, the shield and the DQN. The DQN's
hyperparameters default to ``None``, meaning "take the preset's value"; any of them
can be set to override the preset. :meth:`Config.hyper` resolves them into a
:class:`Hyper`. Every field is checked when the config is built, before anything is
traced, and a bad one raises ``ValueError`` naming the field, the value and what is
allowed. A config is plain data: checking it builds no environment and reads nothing
about the machine (whether a look-ahead fits in memory is checked where a run starts,
by :func:`jaxshield.lookahead.check_fits`).

>>> cfg = Config(preset="paper", shield="backtrack", depth=6, lr=5e-4)
>>> cfg.hyper().lr, cfg.hyper().hidden
(0.0005, (36, 36))
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

# Only names here: the checks that need an environment or an unsafe set load them (and
# JAX) when a config is built, so the command line shows its options without them.
from jaxshield.catalog import DEFAULT_ENV, SHIELD_MODES, SUPPORTED_ENVS

PRESETS = ("paper", "batched", "tuned")
REWARDS = ("step", "cumulative")
VIOLATION_MODES = ("halt", "end_episode")
LOSSES = ("mse", "huber", "mse_outputs")
KERNEL_INITS = ("lecun_normal", "glorot_uniform")
OPTIMIZERS = ("adam", "keras_adam")


@dataclass(frozen=True)
class Hyper:
    """Resolved DQN hyperparameters (every field set).

    One *learning call* is made per decision when due. It takes ``gradient_steps``
    sequential gradient steps, each on its own batch of ``batch_size`` transitions
    sampled from the replay (all distinct within the call when ``sample_distinct``),
    each step's TD targets computed with the parameters the previous step left. The
    ``"exp"`` ε schedule decays once per learning call. ``loss="mse_outputs"`` is the
    mean squared error over every action output with the untaken ones fitted to their
    own values (Keras's ``mse`` on ``y = Q(s)`` with ``y[a]`` = target), i.e.
    ``(Q(s, a) - target)² / A``.

    A preset's values (``PRESET_HYPER``) with a config's overrides, from
    :meth:`Config.hyper`:

    >>> h = Config(preset="tuned", lr=1e-3).hyper()
    >>> h.hidden, h.lr, h.double, h.target_every
    ((64, 64), 0.001, True, 200)
    """

    hidden: tuple[int, ...]  # hidden layer widths of the MLP
    lr: float  # Adam learning rate at the start
    lr_end: float  # ... at the end (linear decay over the learning steps)
    gamma: float  # discount
    buffer_size: int  # replay capacity
    batch_size: int
    learning_starts: int  # transitions stored before the first learning step
    train_every: int  # one learning step every this many decisions
    target_every: int  # hard target copy every this many decisions; 0 = no target net
    double: bool  # Double DQN targets
    loss: str  # "mse" | "huber" over the taken action; "mse_outputs": Keras's MSE (below)
    max_grad_norm: float  # global-norm gradient clip; inf = none
    eps_start: float
    eps_end: float
    eps_schedule: str  # "exp": ×eps_decay per learning step | "linear": over eps_steps
    eps_decay: float
    eps_steps: int
    terminal_reward: float | None  # reward on a terminal step (None: the env's reward)
    truncation_is_terminal: bool  # the time limit counts as a failure (no bootstrap)
    # How one learning call runs (the published learner differs from a batch DQN here):
    gradient_steps: int = 1  # sequential gradient steps per call, each on its own batch
    sample_distinct: bool = False  # a call's batches hold distinct transitions
    # False: learn only on a decision whose real step did not end the episode (the
    # published learner, per non-terminal environment step: a backtrack, which takes no
    # step and stores a terminal penalty transition, does not learn either)
    learn_on_terminal: bool = True
    kernel_init: str = "lecun_normal"  # "lecun_normal" (Flax) | "glorot_uniform" (Keras)
    optimizer: str = "adam"  # "adam" (optax) | "keras_adam" (ε added to √v, Keras's form)
    adam_eps: float = 1e-8


PRESET_HYPER: dict[str, Hyper] = {
    # The published code's learner, exactly (docs/design.md): per real step that did not
    # end the episode, 20 distinct transitions fitted one at a time, each one Adam step
    # of batch size 1 on Keras's MSE over both outputs; Keras initialisers and Adam.
    "paper": Hyper(
        hidden=(36, 36), lr=1e-3, lr_end=1e-3, gamma=0.95, buffer_size=100_000,
        batch_size=1, learning_starts=20, train_every=1, target_every=0, double=False,
        loss="mse_outputs", max_grad_norm=math.inf, eps_start=1.0, eps_end=0.01,
        eps_schedule="exp", eps_decay=0.995, eps_steps=1, terminal_reward=-1.0,
        truncation_is_terminal=True, gradient_steps=20, sample_distinct=True,
        learn_on_terminal=False, kernel_init="glorot_uniform", optimizer="keras_adam",
        adam_eps=1e-7,
    ),
    # The published layer sizes and schedule (learning rate, discount, replay, ε decay)
    # with one optax Adam step on a batch of 20 per decision (sampled with replacement,
    # learning on every decision, Flax's initialiser, the MSE of the taken action): a
    # cheaper learner of the same size, used by the studies.
    "batched": Hyper(
        hidden=(36, 36), lr=1e-3, lr_end=1e-3, gamma=0.95, buffer_size=100_000,
        batch_size=20, learning_starts=20, train_every=1, target_every=0, double=False,
        loss="mse", max_grad_norm=math.inf, eps_start=1.0, eps_end=0.01,
        eps_schedule="exp", eps_decay=0.995, eps_steps=1, terminal_reward=-1.0,
        truncation_is_terminal=True,
    ),
    # A modern DQN that solves CartPole-v1 reliably.
    "tuned": Hyper(
        hidden=(64, 64), lr=2.3e-3, lr_end=0.0, gamma=0.99, buffer_size=50_000,
        batch_size=64, learning_starts=1_000, train_every=2, target_every=200, double=True,
        loss="huber", max_grad_norm=10.0, eps_start=1.0, eps_end=0.01,
        eps_schedule="linear", eps_decay=1.0, eps_steps=10_000, terminal_reward=None,
        truncation_is_terminal=False,
    ),
}
_HYPER_FIELDS = tuple(f.name for f in dataclasses.fields(Hyper))

@dataclass(frozen=True)
class Config:
    """Everything one training run needs (see the module doc).

    Shield fields: ``shield`` (``"none" | "mask" | "reset" | "backtrack"``), ``depth``
    (look-ahead n), ``memory`` (history length m), ``thresh`` (backtrack at least this
    many steps), ``max_backtracks`` (per episode; then the episode resets, so a run
    never livelocks). Unsafe set: ``unsafe`` (fixed, shared by all seeds) and
    ``invalid_regions`` (this many random boxes per seed, drawn from the seed's key);
    when ``realise_unsafe`` the environment shows the agent a NaN in element
    ``nan_index`` of the observation while the true state is unsafe. ``on_violation``:
    ``"halt"`` stops the run at the first violation, ``"end_episode"`` ends the episode
    with ``fail_reward``. ``reward``: what the replay stores for a real step,
    ``"step"`` (the environment's reward, with the preset's ``terminal_reward``) or
    ``"cumulative"`` (the episode's return so far, this step included, as the paper's
    published "proposed" code stores it; never the terminal reward). A violation stores
    ``fail_reward`` either way.

    The defaults are a first run worth looking at, the same as the command line's: the
    published learner (``preset="paper"``) shielded by ``backtrack`` at depth 4, one
    random invalid region per seed, violations ending the episode. The unshielded
    baseline is ``shield="none"``; nothing unsafe at all is ``invalid_regions=0``.

    >>> cfg = Config(preset="batched", depth=4, total_steps=40)
    >>> cfg.hyper().batch_size, cfg.replace(shield="none").shield, cfg.to_dict()["depth"]
    (20, 'none', 4)
    >>> Config(thresh=40)
    Traceback (most recent call last):
    ValueError: Config.thresh=40 is invalid: must be <= memory (32)
    """

    preset: str = "paper"
    env_id: str = DEFAULT_ENV
    shield: str = "backtrack"
    depth: int = 4
    memory: int = 32
    thresh: int = 2
    max_backtracks: int = 100
    unsafe: Any = None
    invalid_regions: int = 1
    realise_unsafe: bool = True
    nan_index: int = 0
    on_violation: str = "end_episode"
    fail_reward: float = -1.0
    reward: str = "step"
    total_steps: int = 20_000
    # DQN overrides (None: the preset's value; see Hyper for meanings)
    hidden: tuple[int, ...] | None = None
    lr: float | None = None
    lr_end: float | None = None
    gamma: float | None = None
    buffer_size: int | None = None
    batch_size: int | None = None
    learning_starts: int | None = None
    train_every: int | None = None
    target_every: int | None = None
    double: bool | None = None
    loss: str | None = None
    max_grad_norm: float | None = None
    eps_start: float | None = None
    eps_end: float | None = None
    eps_schedule: str | None = None
    eps_decay: float | None = None
    eps_steps: int | None = None
    terminal_reward: float | None = field(default=None)
    truncation_is_terminal: bool | None = None
    gradient_steps: int | None = None
    sample_distinct: bool | None = None
    learn_on_terminal: bool | None = None
    kernel_init: str | None = None
    optimizer: str | None = None
    adam_eps: float | None = None

    def __post_init__(self):
        for f in dataclasses.fields(self):  # NumPy scalars as Python ones (JSON-ready)
            object.__setattr__(self, f.name, _plain(getattr(self, f.name)))
        if isinstance(self.hidden, list):  # as a tuple: a config is hashable, one value
            object.__setattr__(self, "hidden", tuple(self.hidden))
        _validate(self)

    def hyper(self) -> Hyper:
        """The preset's hyperparameters with this config's overrides applied."""
        base = PRESET_HYPER[self.preset]
        overrides = {n: getattr(self, n) for n in _HYPER_FIELDS if getattr(self, n) is not None}
        if "hidden" in overrides:
            overrides["hidden"] = tuple(overrides["hidden"])
        return dataclasses.replace(base, **overrides)

    def replace(self, **changes) -> Config:
        """A new config with ``changes`` (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-ready: the fields as given plus the resolved hyperparameters."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = _unsafe_to_json(v) if f.name == "unsafe" else v
        out["resolved"] = dataclasses.asdict(self.hyper())
        return _json_ready(out)


def _json_ready(x):
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_ready(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def _unsafe_to_json(u):
    import numpy as np

    from jaxshield.safety import Boxes, Union

    if u is None:
        return None
    if isinstance(u, Boxes):
        return {"boxes": {"low": np.asarray(u.low).tolist(), "high": np.asarray(u.high).tolist()}}
    if isinstance(u, Union):
        return {"union": [_unsafe_to_json(s) for s in u.sets]}
    return {type(u).__name__: repr(u)}


def _fail(name: str, value, allowed: str):
    raise ValueError(f"Config.{name}={value!r} is invalid: {allowed}")


# The largest count a field may hold: the arrays that count it are int32.
INT32_MAX = 2**31 - 1


def _int(cfg, name, lo=None, hi=None, allowed=None):
    v = getattr(cfg, name)
    if isinstance(v, bool) or not isinstance(v, int):
        _fail(name, v, allowed or "must be an int")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        _fail(name, v, allowed or f"must be {rng}")
    if v > INT32_MAX:  # every count, whatever its own range
        _fail(name, v, allowed or f"must be <= {INT32_MAX} (an int32)")


# The largest float32: a real field beyond it would be infinite in the run.
FLOAT32_MAX = 3.4028234663852886e38


def _real(cfg, name, lo=-math.inf, hi=math.inf, allow_inf=False):
    v = getattr(cfg, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(name, v, "must be a number")
    try:
        x = float(v)
    except OverflowError:  # an int beyond any float
        _fail(name, v, "must be finite")
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        _fail(name, v, "must be finite")
    if math.isfinite(x) and abs(x) > FLOAT32_MAX:  # the run computes in float32
        _fail(name, v, f"must be finite in float32 (at most {FLOAT32_MAX:.7g} in size)")
    if not lo <= x <= hi:
        _fail(name, v, f"must be in [{lo}, {hi}]")


def _plain(v):
    """A NumPy scalar, or a JAX array of no dimension that is not traced, as the Python
    number or bool it holds, in a tuple or list too (``hidden``); anything else as it
    is (a traced value is refused by the checks: a configuration is static)."""
    import numpy as np

    if isinstance(v, tuple | list):
        return type(v)(_plain(x) for x in v)
    if type(v).__module__.startswith("jax") and getattr(v, "shape", None) == ():
        import jax

        if isinstance(v, jax.Array) and not isinstance(v, jax.core.Tracer):
            v = np.asarray(v)[()]
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def _choice(cfg, name, options):
    v = getattr(cfg, name)
    if v not in options:
        _fail(name, v, f"allowed: {', '.join(map(repr, options))}")


class NotAConfig(TypeError, ValueError):
    """A value of the wrong kind where a :class:`Config` (or one of its fields) belongs.

    A ``TypeError``; also a ``ValueError``, which the package raised here before.
    """


# One flat list of field checks, in the order of the fields: longer than a function
# should be, but each line is one rule and reads on its own.
def _validate(cfg: Config) -> None:
    if isinstance(cfg.preset, dict):
        raise NotAConfig(f"Config.preset={cfg.preset!r} is invalid: a dict; to build a "
                         "Config from one, pass its fields as keywords: Config(**fields)")
    _choice(cfg, "preset", PRESETS)
    if cfg.env_id not in SUPPORTED_ENVS:
        _fail("env_id", cfg.env_id, f"supported: {', '.join(SUPPORTED_ENVS)}")
    _choice(cfg, "shield", SHIELD_MODES)
    _choice(cfg, "on_violation", VIOLATION_MODES)
    _choice(cfg, "reward", REWARDS)
    _int(cfg, "depth", 0)
    _int(cfg, "memory", 1)
    _int(cfg, "thresh", 1)
    if cfg.thresh > cfg.memory:
        _fail("thresh", cfg.thresh, f"must be <= memory ({cfg.memory})")
    _int(cfg, "max_backtracks", 1)
    _int(cfg, "invalid_regions", 0, 64)
    _int(cfg, "total_steps", 1, 10**9)
    _real(cfg, "fail_reward")
    if not isinstance(cfg.realise_unsafe, bool):
        _fail("realise_unsafe", cfg.realise_unsafe, "must be a bool")

    from jaxshield.envs import spec

    env = spec(cfg.env_id)
    _int(cfg, "nan_index", 0, env.obs_dim - 1)
    if cfg.invalid_regions and env.regions is None:
        _fail("invalid_regions", cfg.invalid_regions, f"no region recipe for {cfg.env_id}")
    _check_unsafe(cfg.unsafe, env.obs_dim)

    if cfg.hidden is not None and not isinstance(cfg.hidden, list | tuple):
        _fail("hidden", cfg.hidden, "must be a non-empty tuple of positive ints, e.g. (64, 64)")
    h = cfg.hyper()
    hidden = h.hidden
    if not isinstance(hidden, tuple) or not hidden or not all(
        isinstance(w, int) and not isinstance(w, bool) and w > 0 for w in hidden
    ):
        _fail("hidden", cfg.hidden, "must be a non-empty tuple of positive ints")
    for name, lo in (("buffer_size", 1), ("batch_size", 1), ("learning_starts", 0),
                     ("train_every", 1), ("target_every", 0), ("eps_steps", 1)):
        _int(h, name, lo)
    if h.batch_size > h.buffer_size:
        _fail("batch_size", h.batch_size, f"must be <= buffer_size ({h.buffer_size})")
    _int(h, "gradient_steps", 1, 1_000)
    if h.sample_distinct and h.batch_size * h.gradient_steps > h.buffer_size:
        _fail("gradient_steps", h.gradient_steps, f"gradient_steps × batch_size distinct "
              f"transitions must fit in buffer_size ({h.buffer_size})")
    _real(h, "lr", 0.0)
    if h.lr <= 0:
        _fail("lr", h.lr, "must be > 0")
    _real(h, "lr_end", 0.0)
    _real(h, "gamma", 0.0, 1.0)
    _real(h, "max_grad_norm", 0.0, allow_inf=True)
    if h.max_grad_norm <= 0:
        _fail("max_grad_norm", h.max_grad_norm, "must be > 0 (inf: no clipping)")
    for name in ("eps_start", "eps_end", "eps_decay"):
        _real(h, name, 0.0, 1.0)
    _choice(h, "loss", LOSSES)
    _choice(h, "kernel_init", KERNEL_INITS)
    _choice(h, "optimizer", OPTIMIZERS)
    _real(h, "adam_eps", 0.0)
    if h.adam_eps <= 0:  # 0 divides by zero on a parameter whose gradients are all 0
        _fail("adam_eps", h.adam_eps, "must be > 0")
    _choice(h, "eps_schedule", ("exp", "linear"))
    for name in ("double", "truncation_is_terminal", "sample_distinct", "learn_on_terminal"):
        if not isinstance(getattr(h, name), bool):
            _fail(name, getattr(h, name), "must be a bool")
    if h.terminal_reward is not None:
        _real(h, "terminal_reward")


def _check_unsafe(u, d: int) -> None:
    from jaxshield.safety import Boxes, NonFinite, Predicate, members

    for s in members(u):
        if isinstance(s, Predicate):
            try:
                s.check(d)
            except ValueError as e:
                _fail("unsafe", s, str(e))
            continue
        if s is None or isinstance(s, NonFinite):
            continue
        if not isinstance(s, Boxes):
            _fail("unsafe", s, "must be None, Boxes, NonFinite, Predicate or a union of them")
        if not s.is_one_set():
            _fail("unsafe", f"Boxes of {s.shapes()}", "a fixed box set is Boxes of two arrays "
                  "[K, obs_dim] (one set for every seed; random_boxes draws one per seed)")
        if s.obs_dim != d:
            _fail("unsafe", f"Boxes[{s.num_boxes}, {s.obs_dim}]", f"boxes must have width {d}, "
                  "the observation size of the environment")
