"""A brax ``Env`` view of VoxelCraft, for users of brax's wrappers and tooling.

brax environments take continuous action vectors; this adapter takes a vector of
``NUM_ACTIONS`` scores and plays the highest-scoring *valid* action (masked by the
observation's action mask), so brax's ``VmapWrapper`` / ``EpisodeWrapper`` and
agents work unchanged.  ``State.obs`` is the flat f32 vector of
:func:`flatten_observation`; the structured observation, the world state and the
PRNG key live in ``State.pipeline_state`` / ``State.info``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs import env as env_lib
from envs.actions import NUM_ACTIONS
from envs.types import EnvParams, Observation, StaticEnvParams


def flatten_observation(obs: Observation) -> jax.Array:
    """``[D]`` f32: block ids, mobs, inventory (log1p), equipment, agent features, mask."""
    parts = [obs.blocks.reshape(-1).astype(jnp.float32), obs.mob_kind.astype(jnp.float32),
             obs.mob_rel.reshape(-1), obs.mob_health, jnp.log1p(obs.inventory.astype(jnp.float32)),
             obs.equipped.astype(jnp.float32), obs.agent, obs.action_mask.astype(jnp.float32)]
    return jnp.concatenate(parts)


class BraxVoxelCraft(Env):
    """VoxelCraft as a brax ``Env`` with fixed ``params`` (one task)."""

    def __init__(self, params: EnvParams | None = None, static_params: StaticEnvParams = StaticEnvParams()):
        self._params = EnvParams.default() if params is None else params
        self._sp = static_params

    def reset(self, rng: jax.Array) -> State:
        k_reset, k_next = jax.random.split(rng)
        st, ts = env_lib.reset(k_reset, self._params, self._sp)
        return State(pipeline_state=st, obs=flatten_observation(ts.observation), reward=ts.reward,
                     done=jnp.float32(0.0), metrics={"success": jnp.float32(0.0)},
                     info={"rng": k_next, "action_mask": ts.observation.action_mask})

    def step(self, state: State, action: jax.Array) -> State:
        k_step, k_next = jax.random.split(state.info["rng"])
        scores = jnp.where(state.info["action_mask"], action, -jnp.inf)
        a = jnp.argmax(scores).astype(jnp.int32)
        st, ts = env_lib.step(k_step, state.pipeline_state, a, self._params, self._sp)
        info = dict(state.info, rng=k_next, action_mask=ts.observation.action_mask)
        return state.replace(pipeline_state=st, obs=flatten_observation(ts.observation), reward=ts.reward,
                             done=ts.done.astype(jnp.float32), metrics={"success": ts.success.astype(jnp.float32)},
                             info=info)

    @property
    def observation_size(self) -> int:
        st, ts = jax.eval_shape(lambda k: env_lib.reset(k, self._params, self._sp), jax.random.PRNGKey(0))
        return jax.eval_shape(flatten_observation, ts.observation).shape[0]

    @property
    def action_size(self) -> int:
        return NUM_ACTIONS

    @property
    def backend(self) -> str:
        return "voxelcraft"
