"""PPO's own limit: the same update with the environment replaced by a replay of recorded timesteps.

``record(ppo, runner, key)`` plays ``ppo.rollout``'s steps on the real environment (the same keys, so the same
actions) and keeps what each step returned: the next observation and the ``StepOut`` (reward, terminated,
truncated, success, final observation).  ``ReplayEnv`` then serves those timesteps back, one per step, in order
(cycling after ``T``), doing no world work: an update on it costs the policy, GAE and the minibatch gradients
alone, the limit an environment-bound update can approach.  ``benchmarks.ppo_throughput --limit`` times it
beside the real update (``ratio_vs_limit``) and times the replay's own steps (``replay_share``), so a slow
replay cannot flatter the ratio.

On the recorded keys the replayed update equals the real one (tested): the policy sees the same observations,
samples the same actions, and GAE reads the same rewards and terminations.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from moec_jax.rl import sampling


@struct.dataclass
class ReplayCarry:
    """t i32: timesteps served so far; cond i32 [N, 3]: the condition rows; next_obs Observation [T, N];
    out StepOut [T, N] (the recorded timesteps, carried as inputs, not compiled in as constants)."""

    t: jax.Array
    cond: jax.Array
    next_obs: Any
    out: Any


@dataclass(frozen=True)
class ReplayEnv:
    """An env adapter (``init`` / ``condition`` / ``step``, as ``SubgoalEnv``) that replays recorded timesteps."""

    num_envs: int

    def init(self, key, record: dict):
        """-> (ReplayCarry, the first observation [N]).  ``record``: ``record()``'s dict."""
        del key
        return ReplayCarry(jnp.int32(0), record["cond"], record["next_obs"], record["out"]), record["first_obs"]

    def condition(self, carry: ReplayCarry):
        return carry.cond

    def step(self, key, carry: ReplayCarry, action):
        """-> (carry, next_obs [N], StepOut [N]): timestep ``t % T`` (``action`` is not read)."""
        del key, action
        T = jax.tree.leaves(carry.out)[0].shape[0]
        i = carry.t % T
        take = lambda x: jax.lax.dynamic_index_in_dim(x, i, keepdims=False)  # noqa: E731
        return carry.replace(t=carry.t + 1), jax.tree.map(take, carry.next_obs), jax.tree.map(take, carry.out)


def record(ppo, runner, key) -> dict:
    """The timesteps ``ppo.rollout(runner, key)`` would see: the same policy, keys and actions on the real env.
    -> {"first_obs": [N], "cond": [N, 3], "next_obs": [T, N], "out": StepOut [T, N]} (T = ``rollout_len``)."""
    params, pol, env = runner.params, ppo.policy, ppo.env

    def step(r, k):
        k_act, k_env = jax.random.split(k)  # as PPO.rollout
        cond = env.condition(r.env)
        logits, _ = pol.head_from_features(params["head"], pol.features(params["backbone"], r.obs, cond), r.obs)
        action = sampling.categorical(k_act, logits).astype(jnp.int32)
        carry, next_obs, out = env.step(k_env, r.env, action)
        return r.replace(env=carry, obs=next_obs), (next_obs, out)

    _, (next_obs, out) = jax.lax.scan(step, runner, jax.random.split(key, ppo.cfg.rollout_len))
    return {"first_obs": runner.obs, "cond": env.condition(runner.env), "next_obs": next_obs, "out": out}


def rollout_key(runner) -> jax.Array:
    """The key ``PPO.update`` passes its rollout (``key, k_roll, k_perm = split(runner.key, 3)``)."""
    return jax.random.split(runner.key, 3)[1]
