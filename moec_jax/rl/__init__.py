"""Reinforcement learning and evaluation: PPO (Table 5) as one jitted scan, the subgoal
environment it trains on, and the one evaluation loop (:mod:`moec_jax.rl.rollout`, whose function
``rollout`` is reached through the module).

    from moec_jax.rl import PPOConfig, make_train, train

Importing it loads nothing: a name is imported on first use.
"""
from __future__ import annotations

from moec_jax.infra.lazy import attach

_LAZY = {
    "PPO": "moec_jax.rl.ppo",
    "LossInfo": "moec_jax.rl.ppo",
    "NonFiniteLossError": "moec_jax.rl.ppo",
    "PPOConfig": "moec_jax.rl.ppo",
    "RunnerState": "moec_jax.rl.ppo",
    "Transition": "moec_jax.rl.ppo",
    "UpdateMetrics": "moec_jax.rl.ppo",
    "compute_gae": "moec_jax.rl.ppo",
    "make_train": "moec_jax.rl.ppo",
    "ppo_loss": "moec_jax.rl.ppo",
    "train": "moec_jax.rl.ppo",
    "RolloutCarry": "moec_jax.rl.rollout",
    "evaluate_tasks": "moec_jax.rl.rollout",
    "network_policy": "moec_jax.rl.rollout",
    "random_policy": "moec_jax.rl.rollout",
    "rollout_init": "moec_jax.rl.rollout",
    "run_episodes": "moec_jax.rl.rollout",
    "categorical": "moec_jax.rl.sampling",
    "first_argmax": "moec_jax.rl.sampling",
    "potential": "moec_jax.rl.shaping",
    "target_table": "moec_jax.rl.shaping",
    "SILBuffer": "moec_jax.rl.sil",
    "sil_loss": "moec_jax.rl.sil",
    "SubgoalCarry": "moec_jax.rl.subgoal_env",
    "SubgoalEnv": "moec_jax.rl.subgoal_env",
}
_MODULES = ('ppo', 'rollout', 'sampling', 'shaping', 'sil', 'subgoal_env')


__getattr__, __dir__, __all__ = attach(__name__, _LAZY, _MODULES)
