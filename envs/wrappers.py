"""Batched VoxelCraft with auto-reset to *fresh* worlds.

brax's ``AutoResetWrapper`` restores the first state of each world forever, which
for generated worlds means replaying one world; here every finished world gets a
newly generated one.  Two policies:

* ``"full"``: every finished world is regenerated from its own new key.  Exact,
  but world generation runs for the whole batch in any step where some world
  finished (guarded by ``lax.cond``, so steps where none finished cost nothing).
* ``"optimistic"`` (default): only ``num_resets`` new worlds are generated per step
  (Craftax-style optimistic resets).  The first ``num_resets`` finished worlds
  receive them by a scatter; if more finish in the same step, the extra ones
  receive copies of those (a duplicate world, rare with ``num_resets`` ~ N/64).

Both keep each world's own ``EnvParams`` (tasks may differ per world).
Nothing is jitted here: ``jax.jit(vec.step)`` at the call site.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from envs import env as env_lib
from envs.types import EnvParams, EnvState, StaticEnvParams, TimeStep


def batch_params(params: EnvParams, num_envs: int) -> EnvParams:
    """Broadcast one world's params to a leading batch axis of ``num_envs``."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (num_envs,) + jnp.shape(x)), params)


@dataclass(frozen=True)
class VecEnv:
    """``num_envs`` worlds in lockstep. Params are batched (leading axis ``num_envs``)."""

    num_envs: int
    static_params: StaticEnvParams = StaticEnvParams()
    reset_mode: str = "optimistic"
    num_resets: int = 0  # 0 = max(1, num_envs // 64)

    def __post_init__(self):
        if isinstance(self.num_envs, bool) or not isinstance(self.num_envs, numbers.Integral) or self.num_envs < 1:
            raise ValueError(f"VecEnv.num_envs={self.num_envs!r} must be an int >= 1")
        if not isinstance(self.static_params, StaticEnvParams):
            raise ValueError(f"VecEnv.static_params={self.static_params!r} must be a StaticEnvParams")
        if self.reset_mode not in ("optimistic", "full"):
            raise ValueError(f"VecEnv.reset_mode={self.reset_mode!r} must be 'optimistic' or 'full'")
        if self.num_resets < 0 or self.num_resets > self.num_envs:
            raise ValueError(f"VecEnv.num_resets={self.num_resets} must be in [0, num_envs={self.num_envs}]")

    @property
    def resets_per_step(self) -> int:
        return self.num_resets or max(1, self.num_envs // 64)

    def _reset_batch(self, keys, params):
        return jax.vmap(lambda k, p: env_lib.reset(k, p, self.static_params))(keys, params)

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[EnvState, TimeStep]:
        return self._reset_batch(jax.random.split(key, self.num_envs), params)

    def step_no_reset(self, key, state, action, params):
        keys = jax.random.split(key, self.num_envs)
        return jax.vmap(lambda k, s, a, p: env_lib.step(k, s, a, p, self.static_params))(keys, state, action, params)

    def step(self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
        """Step all worlds; finished ones continue in fresh worlds.

        The returned timestep keeps the finishing step's reward / terminated /
        truncated / success and carries the *new* world's observation for worlds
        that were reset.
        """
        k_step, k_reset = jax.random.split(key)
        state, ts = self.step_no_reset(k_step, state, action, params)
        done = ts.done
        if self.reset_mode == "full":
            fn = lambda: self._full_reset(k_reset, state, ts, done, params)
        else:
            fn = lambda: self._optimistic_reset(k_reset, state, ts, done, params)
        return jax.lax.cond(done.any(), fn, lambda: (state, ts))

    def _merge_obs(self, ts, new_ts, done):
        obs = jax.tree.map(lambda n, o: jnp.where(done.reshape((-1,) + (1,) * (o.ndim - 1)), n, o),
                           new_ts.observation, ts.observation)
        return ts.replace(observation=obs)

    def _full_reset(self, key, state, ts, done, params):
        new_state, new_ts = self._reset_batch(jax.random.split(key, self.num_envs), params)
        sel = lambda n, o: jnp.where(done.reshape((-1,) + (1,) * (o.ndim - 1)), n, o)
        return jax.tree.map(sel, new_state, state), self._merge_obs(ts, new_ts, done)

    def _optimistic_reset(self, key, state, ts, done, params):
        R, N = self.resets_per_step, self.num_envs
        idx = jnp.nonzero(done, size=R, fill_value=N)[0]  # first R finished worlds
        src = jnp.minimum(idx, N - 1)
        p_r = jax.tree.map(lambda p: p[src], params)
        fresh, fresh_ts = self._reset_batch(jax.random.split(key, R), p_r)
        scatter = lambda s, f: s.at[idx].set(f, mode="drop")
        state = jax.tree.map(scatter, state, fresh)
        obs = jax.tree.map(scatter, ts.observation, fresh_ts.observation)
        ts = ts.replace(observation=obs)

        def overflow(args):  # more than R finished: the rest get copies of the fresh worlds
            state, ts = args
            rank = jnp.cumsum(done) - 1
            extra = done & (rank >= R)
            pick = rank % R
            sel = lambda f, o: jnp.where(extra.reshape((-1,) + (1,) * (o.ndim - 1)), f[pick], o)
            new = jax.tree.map(sel, fresh, state)
            # The copied world keeps this world's own task inventory.
            new = new.replace(inventory=jnp.where(extra[:, None], params.init_inventory, new.inventory))
            return (new, ts.replace(observation=jax.tree.map(sel, fresh_ts.observation, ts.observation)))

        return jax.lax.cond(done.sum() > R, overflow, lambda a: a, (state, ts))
