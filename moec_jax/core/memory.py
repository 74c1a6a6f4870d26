"""Fixed-capacity expert memory M = {(g_k, z_k, pi_k, stats_k)} (Eq. 2).

One pytree holds all K slots; every leaf leads with the slot axis, so the
capacity is a static shape and nothing recompiles as experts come and go.
A slot is live iff ``valid[k]``. Head parameters are ANY pytree (e.g. a flax
``params`` dict) stacked along a leading K axis.

All functions are pure and jittable (the caller jits). Functions that write
one slot take an ``enabled`` flag (bool scalar, may be traced) so a jitted
loop can skip the write without ``lax.cond``.

Full memory: ``insert`` evicts the least useful live expert (``eviction_slot``:
lowest rolling success, then least usage, then oldest creation step, then
lowest slot index).  Consolidation (``consolidation.consolidate``) is not tried first: it runs
every T_c adaptation steps at the first idle point (``moec_jax.adapt.rounds``), where the merged
heads also get their BC refinement.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from moec_jax.core.uncertainty import rolling_success

PyTree = Any

NO_SUBGOAL = -1  # g of a free slot; never equal to a real subgoal id (>= 0)


def l2_normalize(x: jnp.ndarray, eps: float = 1e-12) -> jnp.ndarray:
    """x / ||x||_2 along the last axis (Eq. 19); zero vectors stay zero."""
    norm = jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True))
    return x / jnp.maximum(norm, eps)


@struct.dataclass
class ExpertStats:
    """Routing metadata stats_k (Eq. 2, App. A.1). K slots, N = history length.

    returns:      float32[K, N] FIFO ring buffer of episodic returns R_k^(i).
    successes:    float32[K, N] FIFO ring buffer of 0/1 subgoal successes.
    count:        int32[K] episodes ever pushed (history n_k = min(count, N);
                  next write position = count % N).
    usage:        int32[K] times the router selected the expert.
    created_at:   int32[K] environment step of insertion.
    success_rate: float32[K] rolling success s_hat_k over the FIFO (Eq. 23),
                  kept in sync with ``successes``/``count``.
    """

    returns: jnp.ndarray
    successes: jnp.ndarray
    count: jnp.ndarray
    usage: jnp.ndarray
    created_at: jnp.ndarray
    success_rate: jnp.ndarray


@struct.dataclass
class ExpertMemory:
    """The expert library (Eq. 2) as one stacked pytree.

    g:       int32[K] subgoal key g_k (NO_SUBGOAL for free slots).
    z:       float32[K, D] L2-normalised context key z_k used for routing (Eq. 4-5).
    z_mean:  float32[K, D] running mean of observed context embeddings, the
             z_bar of Eq. 23 used for merging (not normalised; cosine is).
    z_count: int32[K] contexts folded into z_mean (see ``observe_context``).
    heads:   head parameters theta_k, any pytree with leaves [K, ...].
    stats:   ExpertStats.
    valid:   bool[K] slot holds a live expert.
    """

    g: jnp.ndarray
    z: jnp.ndarray
    z_mean: jnp.ndarray
    z_count: jnp.ndarray
    heads: PyTree
    stats: ExpertStats
    valid: jnp.ndarray

    @property
    def capacity(self) -> int:
        return self.valid.shape[0]

    @property
    def embed_dim(self) -> int:
        return self.z.shape[-1]

    @property
    def history_len(self) -> int:
        return self.stats.returns.shape[-1]


@struct.dataclass
class InsertInfo:
    """Where ``insert`` wrote. slot: int32[]; evicted: bool[] a live expert was replaced."""

    slot: jnp.ndarray
    evicted: jnp.ndarray


def create_memory(capacity: int, head_template: PyTree, embed_dim: int,
                  history_len: int = 20) -> ExpertMemory:
    """An empty memory of ``capacity`` slots.

    Args:
      capacity: K (static).
      head_template: one head's parameters; only shapes/dtypes are used.
      embed_dim: D.
      history_len: N of the FIFO (App. A.1, default 20).
    """
    K, D, N = capacity, embed_dim, history_len
    heads = jax.tree_util.tree_map(
        lambda x: jnp.zeros((K,) + jnp.shape(x), jnp.result_type(x)), head_template)
    stats = ExpertStats(
        returns=jnp.zeros((K, N), jnp.float32),
        successes=jnp.zeros((K, N), jnp.float32),
        count=jnp.zeros((K,), jnp.int32),
        usage=jnp.zeros((K,), jnp.int32),
        created_at=jnp.zeros((K,), jnp.int32),
        success_rate=jnp.zeros((K,), jnp.float32),
    )
    return ExpertMemory(
        g=jnp.full((K,), NO_SUBGOAL, jnp.int32),
        z=jnp.zeros((K, D), jnp.float32),
        z_mean=jnp.zeros((K, D), jnp.float32),
        z_count=jnp.zeros((K,), jnp.int32),
        heads=heads,
        stats=stats,
        valid=jnp.zeros((K,), bool),
    )


def _set_row(x: jnp.ndarray, slot, value, enabled) -> jnp.ndarray:
    value = jnp.asarray(value, x.dtype)
    return x.at[slot].set(jnp.where(enabled, value, x[slot]))


def num_valid(memory: ExpertMemory) -> jnp.ndarray:
    """int32[] number of live experts."""
    return memory.valid.sum().astype(jnp.int32)


def first_free_slot(memory: ExpertMemory):
    """(slot int32[], has_free bool[]): lowest free slot index (0 if none free)."""
    free = ~memory.valid
    return jnp.argmax(free).astype(jnp.int32), free.any()


def eviction_slot(memory: ExpertMemory) -> jnp.ndarray:
    """Least useful live expert, int32[].

    Rule (documented heuristic, not from the paper): lowest rolling success
    rate, ties broken by least usage, then oldest ``created_at``, then lowest
    slot index. Note a fresh expert without history has success 0 and usage
    0, so it goes first among equally unproven experts only if it is also the
    oldest of them.
    """
    st = memory.stats
    cand = memory.valid
    big = jnp.iinfo(jnp.int32).max
    m = jnp.min(jnp.where(cand, st.success_rate, jnp.inf))
    cand = cand & (st.success_rate == m)
    m = jnp.min(jnp.where(cand, st.usage, big))
    cand = cand & (st.usage == m)
    m = jnp.min(jnp.where(cand, st.created_at, big))
    cand = cand & (st.created_at == m)
    return jnp.argmax(cand).astype(jnp.int32)


def write_slot(memory: ExpertMemory, slot, g, z, head_params: PyTree, step,
               enabled=True) -> ExpertMemory:
    """Overwrite ``slot`` with a fresh expert (empty history, usage 0).

    Args:
      slot: int32[] slot index.
      g: int32[] subgoal id (>= 0).
      z: float32[D] context embedding; stored L2-normalised (Eq. 19).
      head_params: one head's parameters (template structure, no K axis).
      step: int32[] creation step.
      enabled: bool[]; if False memory is returned unchanged.
    """
    zn = l2_normalize(jnp.asarray(z, jnp.float32))
    st = memory.stats
    N = memory.history_len
    stats = ExpertStats(
        returns=_set_row(st.returns, slot, jnp.zeros((N,)), enabled),
        successes=_set_row(st.successes, slot, jnp.zeros((N,)), enabled),
        count=_set_row(st.count, slot, 0, enabled),
        usage=_set_row(st.usage, slot, 0, enabled),
        created_at=_set_row(st.created_at, slot, step, enabled),
        success_rate=_set_row(st.success_rate, slot, 0.0, enabled),
    )
    heads = jax.tree_util.tree_map(
        lambda x, p: _set_row(x, slot, p, enabled), memory.heads, head_params)
    return memory.replace(
        g=_set_row(memory.g, slot, g, enabled),
        z=_set_row(memory.z, slot, zn, enabled),
        z_mean=_set_row(memory.z_mean, slot, zn, enabled),
        z_count=_set_row(memory.z_count, slot, 1, enabled),
        heads=heads,
        stats=stats,
        valid=_set_row(memory.valid, slot, True, enabled),
    )


def insert(memory: ExpertMemory, g, z, head_params: PyTree, step, enabled=True):
    """Insert a new expert (g_i, z_i, theta, empty stats) into memory (Sec. 3.3).

    Uses the lowest free slot; if the memory is full, replaces
    ``eviction_slot(memory)``. Never fails.

    Args: see ``write_slot``.
    Returns:
      (memory, InsertInfo(slot, evicted)). With ``enabled`` False the memory
      is unchanged and ``evicted`` is False.
    """
    free_slot, has_free = first_free_slot(memory)
    slot = jnp.where(has_free, free_slot, eviction_slot(memory))
    memory = write_slot(memory, slot, g, z, head_params, step, enabled)
    return memory, InsertInfo(slot=slot, evicted=jnp.asarray(enabled) & ~has_free)


def free(memory: ExpertMemory, slot, enabled=True) -> ExpertMemory:
    """Mark ``slot`` free: valid False, g = NO_SUBGOAL, keys and stats zeroed.

    Head parameters are left in place (masked by ``valid``); they are
    overwritten on the next insert.
    """
    N, D = memory.history_len, memory.embed_dim
    st = memory.stats
    stats = ExpertStats(
        returns=_set_row(st.returns, slot, jnp.zeros((N,)), enabled),
        successes=_set_row(st.successes, slot, jnp.zeros((N,)), enabled),
        count=_set_row(st.count, slot, 0, enabled),
        usage=_set_row(st.usage, slot, 0, enabled),
        created_at=_set_row(st.created_at, slot, 0, enabled),
        success_rate=_set_row(st.success_rate, slot, 0.0, enabled),
    )
    return memory.replace(
        g=_set_row(memory.g, slot, NO_SUBGOAL, enabled),
        z=_set_row(memory.z, slot, jnp.zeros((D,)), enabled),
        z_mean=_set_row(memory.z_mean, slot, jnp.zeros((D,)), enabled),
        z_count=_set_row(memory.z_count, slot, 0, enabled),
        stats=stats,
        valid=_set_row(memory.valid, slot, False, enabled),
    )


def push_episode(memory: ExpertMemory, slot, episode_return, success,
                 enabled=True) -> ExpertMemory:
    """Push one episode outcome into expert ``slot``'s FIFO (App. A.1).

    Writes at position count % N (overwriting the oldest once full),
    increments count and refreshes the rolling success rate.

    Args:
      slot: int32[]; episode_return: float32[]; success: bool[] or float32[] 0/1.
      enabled: bool[]; also ignored (no-op) when the slot is not valid.
    """
    st = memory.stats
    N = memory.history_len
    enabled = jnp.asarray(enabled) & memory.valid[slot]
    pos = st.count[slot] % N
    returns = st.returns.at[slot, pos].set(
        jnp.where(enabled, jnp.asarray(episode_return, jnp.float32), st.returns[slot, pos]))
    successes = st.successes.at[slot, pos].set(
        jnp.where(enabled, jnp.asarray(success, jnp.float32), st.successes[slot, pos]))
    count = st.count.at[slot].add(enabled.astype(jnp.int32))
    rate = rolling_success(successes[slot][None], count[slot][None])[0]
    return memory.replace(stats=st.replace(
        returns=returns, successes=successes, count=count,
        success_rate=st.success_rate.at[slot].set(rate)))


def push_episodes(memory: ExpertMemory, slots, returns, successes, mask=None) -> ExpertMemory:
    """Batched ``push_episode`` over B outcomes, applied in order (a lax.scan,
    so repeated slots in one batch are all recorded).

    Args: slots int32[B], returns float32[B], successes float32[B] or bool[B],
      mask bool[B] (default all True).
    """
    if mask is None:
        mask = jnp.ones(jnp.shape(slots), bool)

    def body(mem, x):
        s, r, c, m = x
        return push_episode(mem, s, r, c, m), None

    memory, _ = jax.lax.scan(body, memory, (slots, returns, jnp.asarray(successes, jnp.float32), mask))
    return memory


def record_usage(memory: ExpertMemory, index, mask) -> ExpertMemory:
    """usage[index[b]] += mask[b] (e.g. ``mask = ~RouteResult.used_base`` for one routing step, or
    ``index = arange(K)`` with the per-slot routing counts the controller scan keeps,
    ``ControllerCarry.slot_z_n``, folded in after an adaptation episode).

    Args: index int32[B], mask bool[B] or int32[B] counts. Duplicate indices all count.
    """
    idx = jnp.clip(index, 0, memory.capacity - 1)
    usage = memory.stats.usage.at[idx].add(jnp.asarray(mask, jnp.int32))
    return memory.replace(stats=memory.stats.replace(usage=usage))


def observe_context(memory: ExpertMemory, slot, z, window: int, enabled=True, count=1) -> ExpertMemory:
    """Fold ``count`` context embeddings seen while expert ``slot`` ran into z_mean (Eq. 23).

    One context (``count`` = 1): z_bar <- z_bar + (z_hat - z_bar) / min(n + 1, K_o), with
    z_hat = z / ||z|| and n = z_count: an exact cumulative mean over the first K_o contexts, then an
    exponential moving average with rate 1/K_o. This approximates "the averaged embedding over the
    most recent K_o frames" (Eq. 23) without storing K_o embeddings per expert. ``insert`` seeds
    z_bar = z_k, n = 1.

    ``count`` = k > 1 folds k contexts whose mean is ``z`` (the mean of k unit embeddings, used as it
    is) as k observations, in closed form: the first k1 = clip(K_o - n, 0, k) are the cumulative mean,
    z_bar <- (n z_bar + k1 z) / (n + k1), exact whatever their order; the other k2 = k - k1 are the
    moving average, z_bar <- z_bar + (z - z_bar) (1 - (1 - 1/K_o)^k2), which equals folding them one
    at a time if they are equal (otherwise their order within the batch is lost).  Folding an
    episode's routed contexts this way gives each of them its weight; folding their mean as one
    observation gave the creation key z_k half of z_bar after any number of routings.

    Args:
      slot: int32[]; z: float32[D]; window: K_o (MoECConfig.context_window).
      enabled: bool[]; also a no-op for an invalid slot.  count: int32[] >= 0 (0: a no-op).
    """
    count = jnp.asarray(count, jnp.int32)
    enabled = jnp.asarray(enabled) & memory.valid[slot] & (count > 0)
    n = memory.z_count[slot]
    z = jnp.asarray(z, jnp.float32)
    obs = jnp.where(count > 1, z, l2_normalize(z))
    k1 = jnp.clip(window - n, 0, count)
    k2 = (count - k1).astype(jnp.float32)
    old = memory.z_mean[slot]
    # cumulative part: rate k1 / (n + k1), i.e. 1 / min(n + 1, K_o) for one context
    rate = jnp.where(k1 > 0, k1.astype(jnp.float32) / jnp.maximum(n + k1, 1).astype(jnp.float32), 0.0)
    mid = old + (obs - old) * rate
    ema = 1.0 - (1.0 - 1.0 / window) ** k2
    new = mid + (obs - mid) * ema
    return memory.replace(
        z_mean=_set_row(memory.z_mean, slot, new, enabled),
        z_count=memory.z_count.at[slot].add(jnp.where(enabled, count, 0)),
    )


def observe_contexts(memory: ExpertMemory, slots, z, window: int, mask=None, counts=None) -> ExpertMemory:
    """Batched ``observe_context`` (lax.scan, in order). slots int32[B], z float32[B, D]; ``counts``
    int32[B] (None: one context each): row b folds ``counts[b]`` contexts whose mean is ``z[b]``."""
    if mask is None:
        mask = jnp.ones(jnp.shape(slots), bool)
    if counts is None:
        counts = jnp.ones(jnp.shape(slots), jnp.int32)

    def body(mem, x):
        s, zz, m, c = x
        return observe_context(mem, s, zz, window, m, c), None

    memory, _ = jax.lax.scan(body, memory, (slots, z, mask, jnp.asarray(counts, jnp.int32)))
    return memory


def get_head(memory: ExpertMemory, slot) -> PyTree:
    """Head parameters of one slot (leaves without the K axis)."""
    return jax.tree_util.tree_map(lambda x: x[slot], memory.heads)


def set_head(memory: ExpertMemory, slot, head_params: PyTree, enabled=True) -> ExpertMemory:
    """Replace one slot's head parameters (e.g. after PPO or BC refinement)."""
    heads = jax.tree_util.tree_map(
        lambda x, p: _set_row(x, slot, p, enabled), memory.heads, head_params)
    return memory.replace(heads=heads)
