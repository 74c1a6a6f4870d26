"""Redundancy-aware expert consolidation (Sec. 3.4, App. A.4, Eq. 14-15, 23-24).

One pass over the memory, static shapes throughout:

1. ``merge_eligibility``: all pairs [K, K] of live experts with the same
   subgoal, cos(z_bar_i, z_bar_j) > delta_merge and |s_i - s_j| < gamma_merge
   (Eq. 14 / 23), where z_bar is the running mean key ``memory.z_mean`` and
   s the rolling success rate.
2. ``select_pairs``: a greedy maximal set of disjoint pairs, highest cosine
   first (lax.while_loop, at most K // 2 iterations, ties -> lowest (i, j)).
3. ``merge_pairs``: for every selected pair (i < j) write the merged expert
   into slot i and free slot j:

   * theta_m = lam theta_i + (1 - lam) theta_j, lam = s_i / (s_i + s_j)
     (Eq. 15 / 24); lam = 0.5 when s_i + s_j = 0 (both never succeeded:
     no reliability evidence either way). Non-float leaves keep parent i's.
   * routing key z_m = normalise((z_i + z_j) / 2); mean key z_bar_m = the
     count-weighted mean of z_bar_i and z_bar_j, z_count summed.
   * stats: the FIFO keeps the newest a episodes of i then the newest b of j,
     a = min(n_i, N - min(n_j, N // 2)), b = min(n_j, N - a) (each parent
     keeps at least half the window when it has that much history); count =
     a + b, success rate recomputed from it; usage summed; created_at = the
     older parent's. Cross-parent chronology is not tracked, so later pushes
     overwrite i's part first.

The behaviour-cloning refinement of the merged heads (App. A.4) runs after
this pass, outside it: see ``moec_jax.core.bc``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from moec_jax.core.config import MoECConfig
from moec_jax.core.memory import NO_SUBGOAL, ExpertMemory, l2_normalize
from moec_jax.core.uncertainty import rolling_success

PyTree = Any


@struct.dataclass
class MergeReport:
    """Merged pairs of one consolidation pass, P = K // 2 rows.

    pairs: int32[P, 2] (i, j), i < j; merged expert lives in slot i, slot j freed.
    lam:   float32[P] interpolation weight of parent i (Eq. 15).
    cos:   float32[P] cosine of the parents' mean keys (Eq. 23).
    mask:  bool[P] row is a real merge (rows fill from 0).
    count: int32[] number of merges.
    """

    pairs: jnp.ndarray
    lam: jnp.ndarray
    cos: jnp.ndarray
    mask: jnp.ndarray
    count: jnp.ndarray


def merge_eligibility(memory: ExpertMemory, cfg: MoECConfig):
    """Pairwise merge eligibility (Eq. 14 / 23).

    Returns (eligible bool[K, K], symmetric with False diagonal; cos float32[K, K]
    of the L2-normalised mean keys z_bar).
    """
    zbar = l2_normalize(memory.z_mean)
    cos = zbar @ zbar.T
    s = memory.stats.success_rate
    K = memory.capacity
    same = (memory.valid[:, None] & memory.valid[None, :]
            & (memory.g[:, None] == memory.g[None, :]) & ~jnp.eye(K, dtype=bool))
    close = cos > cfg.delta_merge
    reliable = jnp.abs(s[:, None] - s[None, :]) < cfg.gamma_merge
    return same & close & reliable, cos


def merge_gates(memory: ExpertMemory, cfg: MoECConfig, limit: int = 10) -> list[dict]:
    """Host-side: why same-subgoal pairs do or do not merge.  Every pair (i < j) of live experts with the
    same subgoal, highest cos(z_bar) first (at most ``limit``), with both gates of Eq. 23: ``close`` =
    cos(z_bar_i, z_bar_j) > delta_merge and ``reliable`` = |s_i - s_j| < gamma_merge.

    Returns ``[{"slots": [i, j], "g": int, "cos": float, "success": [s_i, s_j], "close": bool,
    "reliable": bool}]`` (python scalars, for ``results.json``)."""
    import numpy as np
    _, cos = merge_eligibility(memory, cfg)
    cos, g = np.asarray(cos), np.asarray(memory.g)
    v, s = np.asarray(memory.valid), np.asarray(memory.stats.success_rate)
    pairs = [(i, j) for i in np.nonzero(v)[0] for j in np.nonzero(v)[0] if i < j and g[i] == g[j]]
    pairs.sort(key=lambda p: (-cos[p], p))
    return [{"slots": [int(i), int(j)], "g": int(g[i]), "cos": round(float(cos[i, j]), 4),
             "success": [round(float(s[i]), 4), round(float(s[j]), 4)],
             "close": bool(cos[i, j] > cfg.delta_merge), "reliable": bool(abs(s[i] - s[j]) < cfg.gamma_merge)}
            for i, j in pairs[:limit]]


def select_pairs(eligible: jnp.ndarray, cos: jnp.ndarray):
    """Greedy disjoint pairs by descending cosine.

    Repeatedly takes the eligible pair (i < j) of highest cosine among unused
    slots, then removes rows/columns i and j. Stops when no eligible pair is
    left (lax.while_loop; bounded by K // 2 iterations).

    Args: eligible bool[K, K] (symmetric), cos float32[K, K].
    Returns: (pairs int32[P, 2], cos float32[P], mask bool[P], count int32[]), P = K // 2.
    """
    K = eligible.shape[0]
    P = K // 2
    if P == 0:  # capacity 1: nothing to pair (static)
        return jnp.zeros((0, 2), jnp.int32), jnp.zeros((0,), cos.dtype), jnp.zeros((0,), bool), jnp.int32(0)
    avail0 = eligible & jnp.triu(jnp.ones((K, K), bool), k=1)
    ar = jnp.arange(K)

    def cond(state):
        avail, _, _, n = state
        return avail.any() & (n < P)

    def body(state):
        avail, pairs, pcos, n = state
        flat = jnp.argmax(jnp.where(avail, cos, -jnp.inf).reshape(-1))
        i, j = flat // K, flat % K
        pairs = pairs.at[n].set(jnp.stack([i, j]).astype(jnp.int32))
        pcos = pcos.at[n].set(cos[i, j])
        used = (ar == i) | (ar == j)
        avail = avail & ~used[:, None] & ~used[None, :]
        return avail, pairs, pcos, n + 1

    state = (avail0, jnp.zeros((P, 2), jnp.int32), jnp.zeros((P,), cos.dtype), jnp.int32(0))
    _, pairs, pcos, n = jax.lax.while_loop(cond, body, state)
    return pairs, pcos, jnp.arange(P) < n, n


def merge_lambda(s_i: jnp.ndarray, s_j: jnp.ndarray) -> jnp.ndarray:
    """lam = s_i / (s_i + s_j) (Eq. 15 / 24); 0.5 where s_i + s_j == 0."""
    tot = s_i + s_j
    return jnp.where(tot > 0, s_i / jnp.where(tot > 0, tot, 1.0), 0.5)


def _merged_history(buf: jnp.ndarray, count: jnp.ndarray, i, j):
    """Newest-a-of-i then newest-b-of-j FIFO rows for P pairs. Returns ([P, N] rows, a + b)."""
    N = buf.shape[-1]
    n_i, n_j = jnp.minimum(count[i], N), jnp.minimum(count[j], N)
    a = jnp.minimum(n_i, N - jnp.minimum(n_j, N // 2))
    b = jnp.minimum(n_j, N - a)
    p = jnp.arange(N)[None, :]
    a_, b_ = a[:, None], b[:, None]
    pos_i = (count[i][:, None] - a_ + p) % N
    pos_j = (count[j][:, None] - b_ + (p - a_)) % N
    from_i = jnp.take_along_axis(buf[i], pos_i, axis=1)
    from_j = jnp.take_along_axis(buf[j], pos_j, axis=1)
    rows = jnp.where(p < a_, from_i, jnp.where(p < a_ + b_, from_j, 0.0))
    return rows, a + b


def merge_pairs(memory: ExpertMemory, pairs: jnp.ndarray, mask: jnp.ndarray):
    """Merge every masked pair (i, j): merged expert into slot i, slot j freed.

    See the module docstring for the exact rule per field.

    Args: pairs int32[P, 2] disjoint, mask bool[P].
    Returns: (memory, lam float32[P]).
    """
    K = memory.capacity
    i, j = pairs[:, 0], pairs[:, 1]
    st = memory.stats
    lam = merge_lambda(st.success_rate[i], st.success_rate[j])
    keep = jnp.where(mask, i, K)  # out-of-range rows are dropped by the scatters
    gone = jnp.where(mask, j, K)

    partner = jnp.arange(K).at[keep].set(j, mode="drop")
    lam_k = jnp.ones((K,), jnp.float32).at[keep].set(lam, mode="drop")
    merged = jnp.zeros((K,), bool).at[keep].set(True, mode="drop")
    freed = jnp.zeros((K,), bool).at[gone].set(True, mode="drop")

    def rows(x, m):
        return m.reshape((K,) + (1,) * (x.ndim - 1))

    def interp(x):
        if not jnp.issubdtype(x.dtype, jnp.floating):
            return x
        lk = rows(x, lam_k).astype(x.dtype)
        return jnp.where(rows(x, merged), lk * x + (1 - lk) * x[partner], x)

    heads = jax.tree_util.tree_map(interp, memory.heads)

    z = jnp.where(rows(memory.z, merged), l2_normalize(0.5 * (memory.z + memory.z[partner])), memory.z)
    n = memory.z_count.astype(jnp.float32)
    n_tot = n + n[partner]
    w = jnp.where(n_tot > 0, n / jnp.maximum(n_tot, 1.0), 0.5)[:, None]
    z_mean = jnp.where(rows(memory.z, merged), w * memory.z_mean + (1 - w) * memory.z_mean[partner],
                       memory.z_mean)
    z_count = jnp.where(merged, memory.z_count + memory.z_count[partner], memory.z_count)

    ret_rows, new_n = _merged_history(st.returns, st.count, i, j)
    suc_rows, _ = _merged_history(st.successes, st.count, i, j)
    returns = st.returns.at[keep].set(ret_rows, mode="drop")
    successes = st.successes.at[keep].set(suc_rows, mode="drop")
    count = st.count.at[keep].set(new_n, mode="drop")
    usage = jnp.where(merged, st.usage + st.usage[partner], st.usage)
    created = jnp.where(merged, jnp.minimum(st.created_at, st.created_at[partner]), st.created_at)

    # free the absorbed slots
    zero_row = lambda x: jnp.where(rows(x, freed), jnp.zeros_like(x), x)  # noqa: E731
    returns, successes = zero_row(returns), zero_row(successes)
    count, usage, created = zero_row(count), zero_row(usage), zero_row(created)
    rate = jnp.where(merged, rolling_success(successes, count), zero_row(st.success_rate))
    stats = st.replace(returns=returns, successes=successes, count=count, usage=usage,
                       created_at=created, success_rate=rate)
    memory = memory.replace(
        g=jnp.where(freed, NO_SUBGOAL, memory.g),
        z=zero_row(z), z_mean=zero_row(z_mean), z_count=zero_row(z_count),
        heads=heads, stats=stats, valid=memory.valid & ~freed)
    return memory, lam


def consolidate(memory: ExpertMemory, cfg: MoECConfig):
    """One consolidation pass (Sec. 3.4, App. A.4): eligibility, greedy pairs, merge.

    Run every ``cfg.consolidate_every`` (T_c) environment steps by the caller.
    Returns (memory, MergeReport).
    """
    eligible, cos = merge_eligibility(memory, cfg)
    pairs, pcos, mask, n = select_pairs(eligible, cos)
    memory, lam = merge_pairs(memory, pairs, mask)
    return memory, MergeReport(pairs=pairs, lam=jnp.where(mask, lam, 0.0),
                               cos=pcos, mask=mask, count=n)
