"""Judge-driven expert growth gates and new-head initialisation (Sec. 3.3, App. A.3).

After a control failure (judge psi = 1, Eq. 8 / 20; the judge is outside this
module and enters as ``control_failure``), a new expert for (g_i, z_i) is
created only if

* (i) routing confidence is low:  max_{k in K(g_i)} alpha_k < gamma_grow   (Eq. 9)
* (ii) the context is novel:      1 - cos(z_i, z_k) > delta  for all live
  k with g_k = g_i                                                     (Eq. 10, 21-22)

(ii) is vacuously true when K(g_i) is empty, and so is (i) (confidence 0).

Deviation, switchable: with a single candidate alpha = 1, so Eq. 9 alone
could never admit a second expert for a subgoal. With
``cfg.grow_on_fallback`` (default True) a base-head fallback (best score
below gamma_route, Sec. 3.2) also counts as low confidence. Set it False for
Eq. 9 exactly.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from moec_jax.core.config import MoECConfig
from moec_jax.core.memory import ExpertMemory, InsertInfo, insert
from moec_jax.core.routing import RouteResult, candidate_mask, cosine_to_keys, gather_heads

PyTree = Any


@struct.dataclass
class GrowthDecision:
    """Per-world growth gates, all [B].

    low_confidence: bool, Eq. 9 (or fallback, see module docstring).
    novel:          bool, Eq. 10 / 22.
    min_distance:   float32, min_k 1 - cos(z_i, z_k) over K(g_i) (Eq. 21); +inf if empty.
    grow:           bool, control_failure & low_confidence & novel.
    """

    low_confidence: jnp.ndarray
    novel: jnp.ndarray
    min_distance: jnp.ndarray
    grow: jnp.ndarray


def novelty(memory: ExpertMemory, g: jnp.ndarray, z: jnp.ndarray, delta: float):
    """Novelty gate (Eq. 21-22): cosine distance to every same-subgoal expert > delta.

    Args: g int32[B], z float32[B, D], delta (cfg.delta_novel = 0.25).
    Returns: (novel bool[B], min_distance float32[B], +inf where no candidate).
    """
    cand = candidate_mask(memory, g)
    dist = 1.0 - cosine_to_keys(memory.z, z)  # Eq. 21
    min_dist = jnp.min(jnp.where(cand, dist, jnp.inf), axis=-1)
    return min_dist > delta, min_dist


def growth_gate(memory: ExpertMemory, g: jnp.ndarray, z: jnp.ndarray, result: RouteResult,
                cfg: MoECConfig, control_failure=None) -> GrowthDecision:
    """Eq. 9 and Eq. 10 for a batch of worlds.

    Args:
      g: int32[B]; z: float32[B, D]; result: ``route(memory, g, z, cfg)``.
      control_failure: bool[B] judge verdict psi == 1 (default all True).
    """
    low = result.confidence < cfg.gamma_grow  # Eq. 9
    if cfg.grow_on_fallback:
        low = low | result.used_base
    novel, min_dist = novelty(memory, g, z, cfg.delta_novel)
    if control_failure is None:
        control_failure = jnp.ones_like(novel)
    return GrowthDecision(low_confidence=low, novel=novel, min_distance=min_dist,
                          grow=jnp.asarray(control_failure, bool) & low & novel)


def initial_head_params(memory: ExpertMemory, result: RouteResult, base_params: PyTree,
                        cfg: MoECConfig) -> PyTree:
    """Initial parameters for new heads, leaves [B, ...] (Sec. 3.3, "Expert Training").

    ``cfg.init_from == 'base'``: copy of the base head. ``'best'``: the router's
    best candidate k* for g_i (Eq. 7; taken even if the world fell back on
    score), or the base head when K(g_i) is empty.
    """
    B = result.index.shape[0]
    base = jax.tree_util.tree_map(
        lambda b: jnp.broadcast_to(jnp.asarray(b)[None], (B,) + jnp.shape(b)), base_params)
    if cfg.init_from == "base":
        return base
    best = gather_heads(memory.heads, result.index)

    def pick(e, b):
        mask = result.has_candidate.reshape((B,) + (1,) * (e.ndim - 1))
        return jnp.where(mask, e, b.astype(e.dtype))

    return jax.tree_util.tree_map(pick, best, base)


def grow_experts(memory: ExpertMemory, g: jnp.ndarray, z: jnp.ndarray, head_params: PyTree,
                 step, want: jnp.ndarray, cfg: MoECConfig):
    """Insert the trained heads of the worlds with ``want`` (usually GrowthDecision.grow).

    Inserts in world order (lax.scan) and re-checks novelty (Eq. 22) against
    the memory as updated by earlier worlds of the batch, so two worlds that
    failed in the same context add one expert, not two.

    Args:
      g int32[B], z float32[B, D], head_params leaves [B, ...], step int32[],
      want bool[B].
    Returns:
      (memory, InsertInfo with [B] fields, inserted bool[B]).
    """

    def body(mem, x):
        gb, zb, hb, wb = x
        novel, _ = novelty(mem, gb[None], zb[None], cfg.delta_novel)
        ok = wb & novel[0]
        mem, info = insert(mem, gb, zb, hb, step, enabled=ok)
        return mem, (info, ok)

    memory, (info, inserted) = jax.lax.scan(body, memory, (g, z, head_params, want))
    return memory, InsertInfo(slot=info.slot, evicted=info.evicted), inserted
