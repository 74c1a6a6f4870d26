"""VoxelCraft as a subgoal-conditioned PPO environment (Sec. 3.3, Eq. 13).

``N`` worlds in lockstep, world ``i`` conditioned on the subgoal row ``subgoal[i]`` (verb, tag, count).

* Reward (Eq. 13): ``r_t = 1`` on the step where ``tasks.subgoal_done`` holds in the new state
  (sparse completion).  Optional shaping, off by default: ``shaping="progress"`` adds
  ``shaping_coef * subgoal_progress(before, after) / count`` (a heuristic, named as such);
  ``shaping="target"`` adds ``shaping_coef * (shaping_gamma * Phi(s') - Phi(s))`` (``Phi(s') = 0`` on a
  terminating step), potential-based shaping
  with :func:`moec_jax.rl.shaping.potential` (the distance to the subgoal's target and its ore band; ours).
  Optional, off by default and not in the paper: ``death_penalty`` subtracts that much on the step the
  agent dies (under Eq. 13 alone a death costs nothing more than running out of budget, ``adapt.deaths``).
  Optional, off by default and not in the paper: ``novelty_coef`` adds a count-based exploration bonus
  ``novelty_coef / sqrt(n)`` on every step, ``n`` the visits of the agent's cell in this episode so far
  (this one included; cells of the padded grid, counts reset with the episode), so a sparse Eq. 13 reward is
  not the only signal while the target is still out of sight.
* Termination: the subgoal is complete (the executor moves on to the next subgoal), or the
  world's own termination (death, or the EnvParams task succeeding; pick params whose task
  does not end the episode early if that matters).
* Truncation: ``ep_len >= episode_steps`` (or the world's own ``limits`` cap given to ``init``),
  counted here from the episode's start.  The world's
  own step limit (``state.step >= params.max_steps``) is *not* used: states restored from a
  failure point carry the step count of the episode they failed in.
* After an episode ends: ``reset_to="fresh"`` generates a new world with ``VecEnv``'s reset policy
  (``"optimistic"``: at most N/64 new worlds per step, the rest copy those; or ``"full"``), or
  ``reset_to="initial"`` restores world ``i``'s saved state ``initial_states[i]`` (the failure
  point of Sec. 3.3: training resumes from the failure context).  Given a *bank* ``initial_states``
  ``[N, S]`` instead, world ``i`` starts its ``e``-th episode from ``initial_states[i, e % S]``, so its
  first S episodes are S different worlds (each with its own cap, ``limits [N, S]``; ours, issue #43: a
  head then learns its subgoal's context rather than one world).

``step`` returns the episode's *final* observation next to the observation the policy acts on
next (the new episode's first one for finished worlds), so PPO can bootstrap truncated episodes
with V(final observation) (see ``ppo.compute_gae``).  Nothing here is jitted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from envs import env as env_lib, observation, tasks
from envs.types import EnvParams, EnvState, Observation, StaticEnvParams
from envs.wrappers import VecEnv
from moec_jax.rl import shaping as shaping_lib

RESET_TO = ("fresh", "initial")
SHAPING = ("none", "progress", "target")


@struct.dataclass
class SubgoalCarry:
    """state EnvState [N]; params EnvParams [N]; subgoal i32 [N, 3]; ep_len i32 [N];
    initial / initial_obs: saved states [N] and their observations (None unless reset_to='initial');
    limit i32 [N]: each world's episode length cap (None: ``SubgoalEnv.episode_steps`` for all);
    visits i32 [N, X, Y, Z]: this episode's visits per cell (None unless ``novelty_coef > 0``);
    with a bank of S start states per world (``init``'s ``initial_states [N, S]``): initial / initial_obs
    ``[N, S]``, bank_limit i32 ``[N, S]`` each start's cap and draws i32 ``[N]`` the episodes begun so far
    (the next one starts from slot ``draws % S``); None otherwise."""

    state: EnvState
    params: EnvParams
    subgoal: jax.Array
    ep_len: jax.Array
    initial: Optional[EnvState] = None
    initial_obs: Optional[Observation] = None
    limit: Optional[jax.Array] = None
    visits: Optional[jax.Array] = None
    bank_limit: Optional[jax.Array] = None
    draws: Optional[jax.Array] = None


@struct.dataclass
class StepOut:
    """Per world, [N]: reward f32, terminated / truncated / success bool; final_obs Observation [N]
    (the observation after this step, before any reset)."""

    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    success: jax.Array
    final_obs: Observation


def observe_states(state: EnvState, params: EnvParams, sp: StaticEnvParams) -> Observation:
    """Observations [N] of a batch of saved states (what ``reset`` would return for them)."""
    def one(s, p):
        return observation.observe(s, p, sp, env_lib.place_cell(s)[1])
    return jax.vmap(one)(state, params)


def _where(mask, new, old):
    return jax.tree.map(lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (o.ndim - 1)), n, o), new, old)


@dataclass(frozen=True)
class SubgoalEnv:
    num_envs: int
    sp: StaticEnvParams = StaticEnvParams()
    reset_to: str = "fresh"
    reset_mode: str = "optimistic"
    episode_steps: int = 1500
    shaping: str = "none"
    shaping_coef: float = 0.0
    shaping_gamma: float = 0.99  # the discount of the return the potential shapes (PPO's)
    death_penalty: float = 0.0
    novelty_coef: float = 0.0

    def __post_init__(self):
        if not (self.novelty_coef >= 0 and math.isfinite(self.novelty_coef)):
            raise ValueError(f"SubgoalEnv.novelty_coef={self.novelty_coef!r} must be finite and >= 0")
        if not (self.death_penalty >= 0 and math.isfinite(self.death_penalty)):
            raise ValueError(f"SubgoalEnv.death_penalty={self.death_penalty!r} must be finite and >= 0")
        if self.reset_to not in RESET_TO:
            raise ValueError(f"SubgoalEnv.reset_to={self.reset_to!r} must be one of {RESET_TO}")
        if self.shaping not in SHAPING:
            raise ValueError(f"SubgoalEnv.shaping={self.shaping!r} must be one of {SHAPING}")
        if not 0.0 <= self.shaping_gamma <= 1.0:
            raise ValueError(f"SubgoalEnv.shaping_gamma={self.shaping_gamma!r} must be in [0, 1]")
        if self.episode_steps < 1:
            raise ValueError(f"SubgoalEnv.episode_steps={self.episode_steps} must be >= 1")

    @property
    def vec(self) -> VecEnv:
        return VecEnv(self.num_envs, self.sp, reset_mode=self.reset_mode)

    def init(self, key: jax.Array, params: EnvParams, subgoal, initial_states: Optional[EnvState] = None,
             limits=None):
        """-> (SubgoalCarry, obs [N]).  ``params`` leaves [N, ...]; ``subgoal`` i32 [N, 3] (or [3], broadcast);
        ``initial_states`` EnvState [N] to start from (default: fresh worlds), or with ``reset_to="initial"`` a
        bank EnvState [N, S] (world i's episode e starts from ``[i, e % S]``); ``limits`` i32 [N] (or a
        scalar; ``[N, S]`` with a bank): per-world episode caps instead of ``episode_steps`` (e.g. each
        subgoal's failure budget)."""
        n = self.num_envs
        subgoal = jnp.broadcast_to(jnp.asarray(subgoal, jnp.int32), (n, 3))
        bank = initial_states is not None and initial_states.pos.ndim == 3  # [N, S] start states per world
        limit = None if limits is None or bank else jnp.broadcast_to(jnp.asarray(limits, jnp.int32), (n,))
        lead = jax.tree.leaves(params)[0].shape[:1]
        if lead != (n,):
            raise ValueError(f"params must be batched with leading axis num_envs={n} (use envs.batch_params); got {lead}")
        visits = jnp.zeros((n, *self.sp.shape), jnp.int32) if self.novelty_coef else None
        if initial_states is None:
            if self.reset_to == "initial":
                raise ValueError("reset_to='initial' needs initial_states (an EnvState batch of num_envs saved worlds)")
            state, ts = self.vec.reset(key, params)
            obs = ts.observation
            return SubgoalCarry(state, params, subgoal, jnp.zeros((n,), jnp.int32), limit=limit, visits=visits), obs
        lead = initial_states.pos.shape[:1]
        if lead != (n,):
            raise ValueError(f"initial_states must hold num_envs={n} worlds; got leading axis {lead}")
        if bank:
            if self.reset_to != "initial":
                raise ValueError("a bank of initial_states [N, S] needs reset_to='initial'")
            S = initial_states.pos.shape[1]
            flat = lambda t: jax.tree.map(lambda x: x.reshape((n * S,) + x.shape[2:]), t)  # noqa: E731
            p_flat = jax.tree.map(lambda x: jnp.repeat(x, S, axis=0), params)
            bank_obs = jax.tree.map(lambda x: x.reshape((n, S) + x.shape[1:]),
                                    observe_states(flat(initial_states), p_flat, self.sp))
            bank_limit = (jnp.full((n, S), self.episode_steps, jnp.int32) if limits is None
                          else jnp.broadcast_to(jnp.asarray(limits, jnp.int32), (n, S)))
            first = lambda t: jax.tree.map(lambda x: x[:, 0], t)  # noqa: E731
            return SubgoalCarry(first(initial_states), params, subgoal, jnp.zeros((n,), jnp.int32), initial_states,
                                bank_obs, bank_limit[:, 0], visits, bank_limit,
                                jnp.ones((n,), jnp.int32)), first(bank_obs)
        obs = observe_states(initial_states, params, self.sp)
        keep = self.reset_to == "initial"
        return SubgoalCarry(initial_states, params, subgoal, jnp.zeros((n,), jnp.int32),
                            initial_states if keep else None, obs if keep else None, limit, visits), obs

    @property
    def restore_rows(self) -> int:
        """How many finished worlds a step restores by scatter (more fall back to a select over all worlds)."""
        return max(1, self.num_envs // 16)

    def _restore(self, done, state, obs, initial, initial_obs, slot=None):
        """(state, obs) with every ``done`` world put back to its start: ``initial[i]``, or with a bank
        ``initial[i, slot[i]]``.  The same worlds as ``_where(done, start, state)``, but when at most
        ``restore_rows`` finished (almost every step) only those worlds are gathered and scattered: the select
        read the bank's start of every world and wrote the whole state (the blocks included) on every step.

        Under ``jax.vmap`` (the B experts' PPO in one program, ``Pipeline.train_heads``) a batched predicate
        would turn the ``lax.cond`` into a select that runs both paths; the custom batching rule keeps one
        cond, taking the scatter path only when every batch member has at most ``restore_rows`` finished."""
        n, k = done.shape[0], self.restore_rows
        banked = slot is not None
        slot = jnp.zeros((n,), jnp.int32) if slot is None else slot

        def start(t, i, sl):
            return jax.tree.map((lambda x: x[i, sl[i]]) if banked else (lambda x: x[i]), t)

        def few(d, s, o, ini, ini_o, sl):
            idx = jnp.nonzero(d, size=k, fill_value=n)[0]  # n: not written
            src = jnp.minimum(idx, n - 1)
            put = lambda a, b: a.at[idx].set(b, mode="drop")  # noqa: E731
            return jax.tree.map(put, s, start(ini, src, sl)), jax.tree.map(put, o, start(ini_o, src, sl))

        def every(d, s, o, ini, ini_o, sl):
            rows = jnp.arange(n)
            return _where(d, start(ini, rows, sl), s), _where(d, start(ini_o, rows, sl), o)

        @jax.custom_batching.custom_vmap
        def restore(d, s, o, ini, ini_o, sl):
            return jax.lax.cond(d.sum() <= k, few, every, d, s, o, ini, ini_o, sl)

        @restore.def_vmap
        def _rule(axis_size, in_batched, d, s, o, ini, ini_o, sl):
            axes = tuple(jax.tree.map(lambda b: 0 if b else None, ib) for ib in in_batched)
            fits = (d.sum(-1) <= k).all() if in_batched[0] else d.sum() <= k
            out = jax.lax.cond(fits, jax.vmap(few, in_axes=axes), jax.vmap(every, in_axes=axes), d, s, o, ini, ini_o, sl)
            return out, jax.tree.map(lambda _: True, out)

        return restore(done, state, obs, initial, initial_obs, slot)

    def condition(self, carry: SubgoalCarry) -> jax.Array:
        """The subgoal rows [N, 3] the policy is conditioned on."""
        return carry.subgoal

    def step(self, key: jax.Array, carry: SubgoalCarry, action: jax.Array):
        """-> (carry, next_obs [N], StepOut).  ``action`` i32 [N]."""
        k_step, k_reset = jax.random.split(key)
        before = carry.state
        state, ts = self.vec.step_no_reset(k_step, before, action, carry.params)
        done_sub = jax.vmap(tasks.subgoal_done)(state, carry.subgoal)
        reward = done_sub.astype(jnp.float32)  # Eq. 13
        if self.shaping == "progress":
            prog = jax.vmap(tasks.subgoal_progress)(before, state, carry.subgoal)
            reward = reward + self.shaping_coef * prog / jnp.maximum(carry.subgoal[:, 2], 1)
        elif self.shaping == "target":  # potential-based (Ng et al. 1999): before is this episode's, restored starts too
            phi = jax.vmap(lambda s, r: shaping_lib.potential(s, r, self.sp))
            # Phi of a terminal state is 0 (PPO bootstraps nothing there), so the shaping leaves the optimum alone
            after = jnp.where(done_sub | ts.terminated, 0.0, phi(state, carry.subgoal))
            reward = reward + self.shaping_coef * (self.shaping_gamma * after - phi(before, carry.subgoal))
        visits = carry.visits
        if self.novelty_coef:  # only then: the default program is Eq. 13's alone
            x, y, z = state.pos[:, 0], state.pos[:, 1], state.pos[:, 2]
            rows = jnp.arange(x.shape[0])
            visits = visits.at[rows, x, y, z].add(1)
            reward = reward + self.novelty_coef * jax.lax.rsqrt(visits[rows, x, y, z].astype(jnp.float32))
        if self.death_penalty:  # only then: the default program is Eq. 13's alone
            reward = reward - self.death_penalty * (ts.terminated & (state.health <= 0) & ~done_sub)
        ep_len = carry.ep_len + 1
        terminated = done_sub | ts.terminated
        cap = self.episode_steps if carry.limit is None else carry.limit
        truncated = ~terminated & (ep_len >= cap)
        done = terminated | truncated
        out = StepOut(reward, terminated, truncated, done_sub, ts.observation)
        limit = carry.limit
        draws = carry.draws
        if self.reset_to == "initial" and draws is not None:  # the next start of each world's bank
            rows = jnp.arange(done.shape[0])
            slot = draws % carry.bank_limit.shape[1]
            state, obs = self._restore(done, state, ts.observation, carry.initial, carry.initial_obs, slot)
            limit = jnp.where(done, carry.bank_limit[rows, slot], limit)
            draws = draws + done.astype(jnp.int32)
        elif self.reset_to == "initial":
            state, obs = self._restore(done, state, ts.observation, carry.initial, carry.initial_obs)
        else:
            vec = self.vec

            def reset(args):
                s, t = args
                if vec.reset_mode == "full":
                    return vec._full_reset(k_reset, s, t, done, carry.params)
                return vec._optimistic_reset(k_reset, s, t, done, carry.params)

            state, ts = jax.lax.cond(done.any(), reset, lambda a: a, (state, ts))
            obs = ts.observation
        if visits is not None:  # a new episode counts its cells afresh
            visits = jnp.where(done[:, None, None, None], 0, visits)
        carry = carry.replace(state=state, ep_len=jnp.where(done, 0, ep_len), visits=visits, limit=limit, draws=draws)
        return carry, obs, out
