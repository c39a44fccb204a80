"""The environment adapter: gymnax dynamics as a deterministic model, and the
invalid-state observation.

The shield needs three things from an environment, all pure ``jnp`` functions of a
gymnax ``EnvState``: ``model_step(env, params, state, a) -> (state', terminated)``
(gymnax ``step_env``, never the auto-resetting ``step``), ``observe(env, params,
state) -> obs`` and the time limit. Nothing here is CartPole-specific: every supported
environment goes through the same functions. Per-environment data lives in
:data:`REGION_RECIPES` (where random invalid regions are drawn, and where the start
states are so that no region covers them).

>>> env, params = make_env("CartPole-v1")
>>> env.num_actions
2
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxshield.safety import UnsafeSet, is_unsafe

# Discrete-action gymnax environments with a deterministic ``step_env`` and a vector
# observation: the ones the look-ahead model is exact for.
SUPPORTED_ENVS = ("CartPole-v1", "Acrobot-v1", "MountainCar-v0")

# ``step_env`` of the supported environments ignores its key (no noise by default);
# a fixed one keeps the model a pure function of (state, action).
_MODEL_SEED = 0


def make_env(env_id: str):
    """Build a supported gymnax environment.

    Args:
      env_id: one of :data:`SUPPORTED_ENVS`.

    Returns:
      ``(env, env_params)`` as gymnax makes them.

    Raises:
      ValueError: unknown id, or an environment without a discrete action space.
    """
    # Imported here: gymnax builds arrays at import, which starts the XLA backend, and
    # a process that joins others (``jax.distributed``) must do so before that.
    import gymnax
    from gymnax.environments import spaces

    if not isinstance(env_id, str) or env_id not in SUPPORTED_ENVS:
        known = getattr(gymnax, "registered_envs", [])
        why = (
            "has a continuous action space or a stochastic/non-vector model"
            if env_id in known
            else "is not a gymnax environment"
        )
        raise ValueError(
            f"env_id {env_id!r} {why}; supported: {', '.join(SUPPORTED_ENVS)}"
        )
    env, params = gymnax.make(env_id)
    if not isinstance(env.action_space(params), spaces.Discrete):
        raise ValueError(f"env_id {env_id!r} has no discrete action space")
    return env, params


def num_actions(env) -> int:
    return int(env.num_actions)


def obs_dim(env, params) -> int:
    return int(env.observation_space(params).shape[0])


def observe(env, params, state) -> jax.Array:
    """``EnvState -> obs [obs_dim]`` (float32)."""
    return jnp.asarray(env.get_obs(state, params), jnp.float32)


def model_step(env, params, state, action: jax.Array):
    """One deterministic transition: ``(state, action) -> (state', reward, terminated)``.

    ``terminated`` is the natural end (pole down, goal reached), not the time limit.
    """
    _, next_state, reward, _, _ = env.step_env(jax.random.key(_MODEL_SEED), state, action, params)
    return next_state, jnp.asarray(reward, jnp.float32), env.is_terminated(next_state, params)


def is_truncated(env, params, state) -> jax.Array:
    """The time limit (``time >= max_steps_in_episode``)."""
    return state.time >= params.max_steps_in_episode


def invalid_observation(obs: jax.Array, unsafe: UnsafeSet | None, index: int = 0) -> jax.Array:
    """The observation the agent sees in the invalid-state experiment.

    While the true observation lies in ``unsafe``, element ``index`` becomes NaN (the
    paper's "non-numerical state"); elsewhere it is returned unchanged.
    """
    bad = is_unsafe(unsafe, obs)
    return jnp.where(bad & (jnp.arange(obs.shape[-1]) == index), jnp.nan, obs)


@dataclass(frozen=True)
class RegionRecipe:
    """Where random invalid regions are drawn for an environment (see ``random_boxes``)."""

    obs_low: tuple[float, ...]
    obs_high: tuple[float, ...]
    keepout_low: tuple[float, ...]  # the start-state region, never covered
    keepout_high: tuple[float, ...]
    bounded: tuple[bool, ...]
    min_width: tuple[float, ...]
    max_width: tuple[float, ...]


# CartPole: boxes over the pole angle (and its rate) close enough to upright that an
# unshielded learner falls through them in its first episodes; start states are
# uniform in [-0.05, 0.05]^4. Acrobot: a band of the first link's angular velocity.
# MountainCar: a slab of positions on the left slope that the car swings through.
REGION_RECIPES: dict[str, RegionRecipe] = {
    "CartPole-v1": RegionRecipe(
        obs_low=(-2.4, -2.0, -0.15, -1.5),
        obs_high=(2.4, 2.0, 0.15, 1.5),
        keepout_low=(-0.05, -0.05, -0.06, -0.6),
        keepout_high=(0.05, 0.05, 0.06, 0.6),
        bounded=(False, False, True, True),
        min_width=(0.0, 0.0, 0.04, 1.0),
        max_width=(0.0, 0.0, 0.08, 2.0),
    ),
    "Acrobot-v1": RegionRecipe(
        obs_low=(-1.0, -1.0, -1.0, -1.0, -6.0, -12.0),
        obs_high=(1.0, 1.0, 1.0, 1.0, 6.0, 12.0),
        keepout_low=(-1.0, -1.0, -1.0, -1.0, -0.1, -0.1),
        keepout_high=(1.0, 1.0, 1.0, 1.0, 0.1, 0.1),
        bounded=(False, False, False, False, True, False),
        min_width=(0.0, 0.0, 0.0, 0.0, 0.5, 0.0),
        max_width=(0.0, 0.0, 0.0, 0.0, 1.0, 0.0),
    ),
    "MountainCar-v0": RegionRecipe(
        obs_low=(-1.2, -0.07),
        obs_high=(-0.6, 0.07),
        keepout_low=(-0.6, -0.001),
        keepout_high=(-0.4, 0.001),
        bounded=(True, False),
        min_width=(0.05, 0.0),
        max_width=(0.1, 0.0),
    ),
}
