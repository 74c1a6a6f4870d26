"""The method itself (Sec. 3, App. A): MoECConfig, the expert memory, two-stage routing
(Eq. 3-7), uncertainty (Eq. 16-18), growth (Eq. 9-10), consolidation (Eq. 14-15) and the BC
refinement of merged heads (App. A.4).  Pure functions over named pytrees; nothing here touches
the world, the networks' architecture or the disk.

    from moec_jax.core import MoECConfig, create_memory, insert, route
Importing it loads nothing: a name is imported on first use.

The modules (``memory``, ``routing``, ``uncertainty``, ``growth``, ``consolidation``, ``bc``, ``config``)
hold the rest; ``uncertainty.uncertainty`` (Eq. 16) is reached through its module, whose name it shares.
"""
from __future__ import annotations

from moec_jax.infra.lazy import attach

_LAZY = {
    "BCBatch": "moec_jax.core.bc",
    "BCInfo": "moec_jax.core.bc",
    "bc_loss": "moec_jax.core.bc",
    "bc_refine": "moec_jax.core.bc",
    "refine_merged": "moec_jax.core.bc",
    "CALIBRATED_THRESHOLDS": "moec_jax.core.config",
    "FAILURE_THRESHOLDS": "moec_jax.core.config",
    "INIT_FROM": "moec_jax.core.config",
    "PAPER_DELTA_MERGE": "moec_jax.core.config",
    "PAPER_DELTA_NOVEL": "moec_jax.core.config",
    "ROUTING_VARIANTS": "moec_jax.core.config",
    "SIGMA_ZERO_MEAN": "moec_jax.core.config",
    "MoECConfig": "moec_jax.core.config",
    "MergeReport": "moec_jax.core.consolidation",
    "consolidate": "moec_jax.core.consolidation",
    "merge_eligibility": "moec_jax.core.consolidation",
    "merge_gates": "moec_jax.core.consolidation",
    "merge_lambda": "moec_jax.core.consolidation",
    "merge_pairs": "moec_jax.core.consolidation",
    "select_pairs": "moec_jax.core.consolidation",
    "GrowthDecision": "moec_jax.core.growth",
    "grow_experts": "moec_jax.core.growth",
    "growth_gate": "moec_jax.core.growth",
    "initial_head_params": "moec_jax.core.growth",
    "novelty": "moec_jax.core.growth",
    "NO_SUBGOAL": "moec_jax.core.memory",
    "ExpertMemory": "moec_jax.core.memory",
    "ExpertStats": "moec_jax.core.memory",
    "InsertInfo": "moec_jax.core.memory",
    "create_memory": "moec_jax.core.memory",
    "eviction_slot": "moec_jax.core.memory",
    "first_free_slot": "moec_jax.core.memory",
    "free": "moec_jax.core.memory",
    "get_head": "moec_jax.core.memory",
    "insert": "moec_jax.core.memory",
    "l2_normalize": "moec_jax.core.memory",
    "num_valid": "moec_jax.core.memory",
    "observe_context": "moec_jax.core.memory",
    "observe_contexts": "moec_jax.core.memory",
    "push_episode": "moec_jax.core.memory",
    "push_episodes": "moec_jax.core.memory",
    "record_usage": "moec_jax.core.memory",
    "set_head": "moec_jax.core.memory",
    "write_slot": "moec_jax.core.memory",
    "RouteCache": "moec_jax.core.routing",
    "RouteResult": "moec_jax.core.routing",
    "apply_grouped": "moec_jax.core.routing",
    "candidate_mask": "moec_jax.core.routing",
    "cosine_to_keys": "moec_jax.core.routing",
    "decision_rows": "moec_jax.core.routing",
    "empty_route_cache": "moec_jax.core.routing",
    "expert_uncertainty": "moec_jax.core.routing",
    "gather_heads": "moec_jax.core.routing",
    "route": "moec_jax.core.routing",
    "route_decisions": "moec_jax.core.routing",
    "routed_head_params": "moec_jax.core.routing",
    "select_head_params": "moec_jax.core.routing",
    "history_mask": "moec_jax.core.uncertainty",
    "return_moments": "moec_jax.core.uncertainty",
    "rolling_success": "moec_jax.core.uncertainty",
}
_MODULES = ('bc', 'config', 'consolidation', 'growth', 'memory', 'routing', 'uncertainty')


__getattr__, __dir__, __all__ = attach(__name__, _LAZY, _MODULES)
