"""VoxelCraft: a pure-JAX 3D voxel crafting world with Minecraft 1.16.5's tech tree.

Quick start::

    import jax
    from envs import VoxelCraft, task_params
    env = VoxelCraft()                      # default StaticEnvParams (32 x 40 x 32)
    params = task_params("wooden_pickaxe")  # or task_params("wooden_pickaxe", context="night_taiga")
    state, ts = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    state, ts = jax.jit(env.step)(jax.random.PRNGKey(1), state, 1, params)
"""
from __future__ import annotations

from dataclasses import dataclass

from envs import actions, content, env as _env
from envs import render
from envs.render import RenderParams
from envs.actions import ACTION_NAMES, NUM_ACTIONS, action_id
from envs.contexts import CONTEXTS, Context, get_context
from envs.tasks import (GROUPS, SUBGOALS, TASKS, BENCHMARK_TASKS, get_task, subgoal_done,
                        subgoal_progress, subgoal_row, task_params, tasks_in, stack_params)
from envs.types import (BIOMES, EnvParams, EnvState, Observation, StaticEnvParams, TimeStep,
                        AGENT_FEATURES)
from envs.wrappers import VecEnv, batch_params


@dataclass(frozen=True)
class VoxelCraft:
    """One world as pure functions bound to static parameters (hashable, jit-friendly)."""

    static_params: StaticEnvParams = StaticEnvParams()

    @property
    def default_params(self) -> EnvParams:
        return EnvParams.default()

    @property
    def num_actions(self) -> int:
        return NUM_ACTIONS

    def reset(self, key, params: EnvParams):
        """-> (EnvState, TimeStep) for a freshly generated world."""
        return _env.reset(key, params, self.static_params)

    def step(self, key, state: EnvState, action, params: EnvParams):
        """-> (EnvState, TimeStep) after one action (an int32 in [0, NUM_ACTIONS))."""
        return _env.step(key, state, action, params, self.static_params)


__all__ = [
    "VoxelCraft", "VecEnv", "batch_params", "EnvParams", "EnvState", "Observation", "StaticEnvParams",
    "TimeStep", "BIOMES", "GROUPS", "TASKS", "BENCHMARK_TASKS", "SUBGOALS", "get_task", "task_params",
    "tasks_in", "stack_params", "subgoal_row", "subgoal_done", "subgoal_progress", "ACTION_NAMES",
    "NUM_ACTIONS", "action_id", "AGENT_FEATURES", "actions", "content", "RenderParams", "render",
    "CONTEXTS", "Context", "get_context",
]
