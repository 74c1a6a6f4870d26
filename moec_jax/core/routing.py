"""Two-stage routing over the expert memory (Sec. 3.2, Eq. 3-7; App. A.1, Eq. 18).

For a batch of B worlds routing is a masked cosine gather:

    sim   = z_batch @ memory.z.T                         [B, K]   (Eq. 4-5, cosine)
    cand  = memory.valid & (memory.g == g_batch[:, None]) [B, K]   (Eq. 3)
    s     = sim - beta * u                               [B, K]   (Eq. 5, u = sigma, Eq. 17)
    alpha = masked softmax(s / tau)  or  (sim / sigma)    [B, K]   (Eq. 6 / Eq. 18)
    k*    = argmax alpha                                  [B]      (Eq. 7)

then one ``jnp.take`` per head leaf gathers the chosen heads.

Thresholds (the paper calls all of them gamma):

* fallback: world b uses the base head iff it has no candidate or
  max_{k in K(g)} s_k < ``cfg.gamma_route`` (Sec. 3.2, text below Eq. 7). The
  test is on the *score* s_k of Eq. 5, not on alpha, and on the best score
  over all candidates (which, in the 'uncertainty' variant, need not be k*).
* growth gate: max alpha_k < ``cfg.gamma_grow`` (Eq. 9) is evaluated in
  ``growth.py`` from ``RouteResult.confidence``.

Variants (``cfg.routing_variant``):

* 'softmax':     alpha_k = exp(s_k / tau) / sum_j exp(s_j / tau)        (Eq. 6)
* 'uncertainty': alpha_k = exp(c_k / sigma_k) / sum_j exp(c_j / sigma_j) (Eq. 18)
  where c_k is the plain cosine similarity, as App. A.1 defines s_k there;
  sigma_k is clamped below at eps so alpha stays finite when a negative mean
  return makes Eq. 17 non-positive.

Ties (equal logits) resolve to the lowest slot index (``jnp.argmax``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from moec_jax.core.config import MoECConfig
from moec_jax.core.memory import ExpertMemory, l2_normalize
from moec_jax.core.uncertainty import uncertainty

PyTree = Any


@struct.dataclass
class RouteResult:
    """Routing decision for B worlds over K slots.

    index:         int32[B] k* (Eq. 7); -1 where the world has no candidate.
    alpha:         float32[B, K] routing weights (Eq. 6 / 18); 0 outside K(g_i),
                   all 0 for a world without candidates.
    confidence:    float32[B] max_k alpha_k (0 without candidates), used by Eq. 9.
    best_score:    float32[B] max_{k in K(g_i)} s_k (Eq. 5); -inf without candidates.
    used_base:     bool[B] fallback to the base head (no candidate or best_score < gamma_route).
    has_candidate: bool[B] K(g_i) is non-empty.
    """

    index: jnp.ndarray
    alpha: jnp.ndarray
    confidence: jnp.ndarray
    best_score: jnp.ndarray
    used_base: jnp.ndarray
    has_candidate: jnp.ndarray


def candidate_mask(memory: ExpertMemory, g: jnp.ndarray, live: jnp.ndarray | None = None) -> jnp.ndarray:
    """Stage 1 subgoal filter K(g_i) = {k : g_k = g_i} over live slots (Eq. 3).

    Args: g int32[B]; live: optional bool[B, K], the slots each world may use (an ablation's memory
    mask, on top of ``memory.valid``). Returns bool[B, K].
    """
    cand = memory.valid[None, :] & (memory.g[None, :] == g[:, None])
    return cand if live is None else cand & live


def cosine_to_keys(keys: jnp.ndarray, z: jnp.ndarray) -> jnp.ndarray:
    """Cosine similarity of each query to each stored key (Eq. 5 sim; Eq. 21).

    ``keys`` are stored normalised; queries are normalised here (Eq. 19), so
    this is the single matmul ``z_hat @ keys.T``.

    Args: keys float32[K, D] (unit rows or zero), z float32[B, D]. Returns float32[B, K].
    """
    return l2_normalize(z) @ keys.T


def expert_uncertainty(memory: ExpertMemory, cfg: MoECConfig) -> jnp.ndarray:
    """sigma_k = u_k for every slot (Eq. 17), float32[K]."""
    st = memory.stats
    return uncertainty(st.returns, st.count, cfg.uncertainty_eps, cfg.default_sigma, zero_mean=cfg.sigma_zero_mean)


def _masked_softmax(logits: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Softmax over the last axis restricted to ``mask``; all-zero rows where mask is empty."""
    has = mask.any(-1, keepdims=True)
    top = jnp.max(jnp.where(mask, logits, -jnp.inf), axis=-1, keepdims=True)
    top = jnp.where(has, top, 0.0)
    e = jnp.where(mask, jnp.exp(logits - top), 0.0)
    return e / jnp.maximum(e.sum(-1, keepdims=True), jnp.finfo(logits.dtype).tiny)


def route(memory: ExpertMemory, g: jnp.ndarray, z: jnp.ndarray, cfg: MoECConfig,
          live: jnp.ndarray | None = None) -> RouteResult:
    """Two-stage routing for a batch of worlds (Eq. 3-7, Eq. 18, fallback of Sec. 3.2).

    Args:
      memory: ExpertMemory with K slots.
      g: int32[B] current subgoal ids g_i.
      z: float32[B, D] context embeddings z_i = f_enc(c_i) (Eq. 4); normalised here.
      cfg: MoECConfig (static): tau, beta, routing_variant, gamma_route, eps, default sigma.
      live: optional bool[B, K] per-world slot mask (``candidate_mask``); None: every live slot.
    Returns:
      RouteResult (see class docstring).
    """
    cand = candidate_mask(memory, g, live)
    has = cand.any(-1)
    sim = cosine_to_keys(memory.z, z)
    sigma = expert_uncertainty(memory, cfg)
    score = sim - cfg.beta * sigma[None, :]  # Eq. 5
    if cfg.routing_variant == "softmax":
        logits = score / cfg.tau  # Eq. 6
    else:
        logits = sim / jnp.maximum(sigma, cfg.uncertainty_eps)[None, :]  # Eq. 18
    alpha = _masked_softmax(logits, cand)
    # Eq. 7: argmax alpha == argmax of the masked logits (softmax is monotone);
    # taking it on logits avoids ties created by exp underflow/rounding.
    index = jnp.argmax(jnp.where(cand, logits, -jnp.inf), axis=-1).astype(jnp.int32)
    best = jnp.max(jnp.where(cand, score, -jnp.inf), axis=-1)
    used_base = ~has | (best < cfg.gamma_route)
    return RouteResult(
        index=jnp.where(has, index, -1),
        alpha=alpha,
        confidence=alpha.max(-1),
        best_score=best,
        used_base=used_base,
        has_candidate=has,
    )


def gather_heads(heads: PyTree, index: jnp.ndarray) -> PyTree:
    """Per-world head parameters: one ``jnp.take`` per leaf.

    Args: heads leaves [K, ...]; index int32[B] (negative -> slot 0, to be
      overridden by ``select_head_params``). Returns leaves [B, ...].
    """
    idx = jnp.maximum(index, 0)
    return jax.tree_util.tree_map(lambda x: jnp.take(x, idx, axis=0, mode="clip"), heads)


def select_head_params(expert_params: PyTree, base_params: PyTree, used_base: jnp.ndarray) -> PyTree:
    """Per world, the gathered expert head or the base head pi_base (Sec. 3.2 fallback).

    Args:
      expert_params: leaves [B, ...] (from ``gather_heads``).
      base_params: the base head, leaves without a batch axis.
      used_base: bool[B].
    Returns leaves [B, ...].
    """

    def pick(e, b):
        mask = used_base.reshape(used_base.shape + (1,) * (e.ndim - 1))
        return jnp.where(mask, jnp.asarray(b, e.dtype)[None], e)

    return jax.tree_util.tree_map(pick, expert_params, base_params)


def apply_grouped(fn, heads: PyTree, index: jnp.ndarray, inputs: PyTree, tile: int = 8) -> PyTree:
    """``out[b] = fn(heads[index[b]], inputs[b])`` for the worlds with ``index[b] >= 0``, reading each
    head's parameters once per tile of ``tile`` worlds instead of once per world.

    The per-world gather of ``gather_heads`` moves ``B`` copies of a head through memory (at 1024
    worlds and a 256-wide head, about 0.7 GB per step), which made it the controller's bottleneck on
    CPU.  Here the worlds are sorted by head, each head's worlds are cut into tiles of ``tile`` rows,
    and a ``while`` loop over the tiles actually in use gathers one head per tile and applies ``fn``
    to its ``[tile, ...]`` rows (a grouped matmul, as in MegaBlocks, with static shapes).  The trip
    count is ``sum_k ceil(n_k / tile)`` over the heads in use, so worlds on the base head (``index <
    0``) cost nothing here: the caller applies the shared base head densely.

    Args:
      fn: ``(head_params, inputs[T, ...]) -> outputs[T, ...]`` (a pytree), batched over its rows.
      heads: leaves ``[K, ...]``.  index: int32 ``[B]``, ``-1`` for worlds not to compute.
      inputs: leaves ``[B, ...]``.  tile: rows per tile (static).
    Returns leaves ``[B, ...]``; rows with ``index < 0`` are zeros.  Not differentiable (the loop's
    trip count depends on ``index``): it serves acting, not training.
    """
    b = index.shape[0]
    k = jax.tree_util.tree_leaves(heads)[0].shape[0]
    tile = max(1, min(int(tile), b))
    grp = jnp.where(index >= 0, jnp.minimum(index, k - 1), k)  # k: not computed, sorts last
    order = jnp.argsort(grp, stable=True)
    cnt = jnp.bincount(grp, length=k + 1)[:k]
    row_start = jnp.cumsum(cnt) - cnt  # first sorted row of head g
    tiles_of = (cnt + tile - 1) // tile
    tile_end = jnp.cumsum(tiles_of)  # tiles of heads <= g
    tile_first = tile_end - tiles_of
    sorted_in = jax.tree_util.tree_map(lambda x: x[order], inputs)
    row_in = jax.tree_util.tree_map(lambda x: x[:tile], sorted_in)
    shapes = jax.eval_shape(fn, jax.tree_util.tree_map(lambda h: h[0], heads), row_in)
    out0 = jax.tree_util.tree_map(lambda s: jnp.zeros((b,) + s.shape[1:], s.dtype), shapes)

    def body(t, out):
        g = jnp.minimum(jnp.searchsorted(tile_end, t, side="right"), k - 1)
        rows = row_start[g] + (t - tile_first[g]) * tile + jnp.arange(tile)
        valid = rows < row_start[g] + cnt[g]
        x = jax.tree_util.tree_map(lambda a: a[jnp.minimum(rows, b - 1)], sorted_in)
        y = fn(jax.tree_util.tree_map(lambda h: h[g], heads), x)
        dest = jnp.where(valid, rows, b)
        return jax.tree_util.tree_map(lambda o, v: o.at[dest].set(v, mode="drop"), out, y)

    out_sorted = jax.lax.fori_loop(0, tile_end[-1], body, out0)
    return jax.tree_util.tree_map(lambda o: jnp.zeros_like(o).at[order].set(o), out_sorted)


def routed_head_params(memory: ExpertMemory, result: RouteResult, base_params: PyTree) -> PyTree:
    """``gather_heads`` then ``select_head_params``: leaves [B, ...]."""
    return select_head_params(gather_heads(memory.heads, result.index), base_params, result.used_base)


@struct.dataclass
class RouteCache:
    """Per-world routing decision kept between decisions.

    index: int32[B] k* of the current subgoal (-1: none). used_base: bool[B].
    """

    index: jnp.ndarray
    used_base: jnp.ndarray


def empty_route_cache(batch: int) -> RouteCache:
    """All worlds on the base head."""
    return RouteCache(index=jnp.full((batch,), -1, jnp.int32), used_base=jnp.ones((batch,), bool))


def decision_rows(need: jnp.ndarray, max_decisions: int, copies: int = 1) -> jnp.ndarray:
    """int32[copies * M]: the rows ``route_decisions`` routes, the first ``M = max_decisions`` needing
    worlds of each of ``copies`` equal blocks of ``need`` (bool[B]) in world order, ascending, padded
    with ``B`` at the end (so the real rows come first).  ``copies = 1``: the first M of all."""
    B = need.shape[0]
    if copies == 1:
        return jnp.nonzero(need, size=max_decisions, fill_value=B)[0]
    n = B // copies
    sel = jax.vmap(lambda x: jnp.nonzero(x, size=max_decisions, fill_value=n)[0])(need.reshape(copies, n))
    sel = jnp.where(sel < n, sel + n * jnp.arange(copies)[:, None], B).reshape(-1)
    return jnp.sort(sel)


def route_decisions(memory: ExpertMemory, cache: RouteCache, need: jnp.ndarray, g: jnp.ndarray,
                    z: jnp.ndarray, cfg: MoECConfig, max_decisions: int, copies: int = 1,
                    live: jnp.ndarray | None = None):
    """Route only the worlds that start a subgoal (Sec. 3.2: c_i is the context
    "when subgoal g_i begins"), at most ``max_decisions`` per call.

    The paper routes once per subgoal, not per environment step; this keeps
    the per-step cost at [M, D] x [D, K] with M = max_decisions (static)
    instead of [B, D] x [D, K]. Worlds that need a decision beyond the first
    M (in world order) keep their cached decision and are returned in
    ``pending``; pass them again (``need = pending | new``) next step.

    Args:
      cache: RouteCache for B worlds. need: bool[B]. g: int32[B]. z: float32[B, D].
      max_decisions: M (static). copies (static): B is that many blocks of worlds with M decisions
      each (``decision_rows``; ``controller.ControllerSpec.copies``). live: optional bool[B, K]
      per-world slot mask (``candidate_mask``).
    Returns:
      (RouteCache, pending bool[B], RouteResult of the ``copies * M`` routed rows; rows
      beyond the number of needing worlds are padding).
    """
    B = need.shape[0]
    sel = decision_rows(need, max_decisions, copies)
    real = sel < B
    rows = jnp.minimum(sel, B - 1)
    result = route(memory, g[rows], z[rows], cfg, None if live is None else live[rows])
    dest = jnp.where(real, sel, B)  # padding rows are dropped by the scatter
    cache = RouteCache(index=cache.index.at[dest].set(result.index, mode="drop"),
                       used_base=cache.used_base.at[dest].set(result.used_base, mode="drop"))
    routed = jnp.zeros((B,), bool).at[dest].set(True, mode="drop")
    return cache, need & ~routed, result
