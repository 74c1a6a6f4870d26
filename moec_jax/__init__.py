"""MoEC in JAX: expert memory, two-stage routing, growth and consolidation.

Every function here is pure and jittable (the caller jits); memory capacity,
embedding size and history length are static shapes.
"""

from moec_jax.bc import BCBatch, BCInfo, bc_loss, bc_refine, refine_merged
from moec_jax.clips import CLIP_LEN, clip_init, clip_push, clip_push_reset
from moec_jax.config import INIT_FROM, ROUTING_VARIANTS, MoECConfig
from moec_jax.consolidation import (
    MergeReport,
    consolidate,
    insert_or_consolidate,
    merge_eligibility,
    merge_lambda,
    merge_pairs,
    select_pairs,
)
from moec_jax.growth import GrowthDecision, grow_experts, growth_gate, initial_head_params, novelty
from moec_jax.memory import (
    NO_SUBGOAL,
    ExpertMemory,
    ExpertStats,
    InsertInfo,
    create_memory,
    eviction_slot,
    first_free_slot,
    free,
    get_head,
    insert,
    l2_normalize,
    num_valid,
    observe_context,
    observe_contexts,
    push_episode,
    push_episodes,
    record_usage,
    set_head,
    write_slot,
)
from moec_jax.routing import (
    RouteCache,
    RouteResult,
    candidate_mask,
    cosine_to_keys,
    empty_route_cache,
    expert_uncertainty,
    gather_heads,
    route,
    route_decisions,
    routed_head_params,
    select_head_params,
)
from moec_jax.networks import NetworkConfig, Policy, param_report, stack_heads
from moec_jax.ppo import NonFiniteLossError, PPO, PPOConfig, compute_gae, make_train, ppo_loss
from moec_jax.checkpoint import CheckpointError, load_manifest, restore_checkpoint, save_checkpoint
from moec_jax.uncertainty import history_mask, return_moments, rolling_success, uncertainty
from moec_jax.failure import FailureConfig, FailureContext, FailureParams, FailureTracker, init_tracker, make_context
from moec_jax.judge import (
    PSI_CONTROL,
    PSI_NONE,
    PSI_PLANNING,
    SUMMARY_CODES,
    JudgeCallback,
    JudgeOutput,
    LLMJudge,
    RuleJudge,
    make_judge,
)
from moec_jax.llm_client import ChatClient, LLMConfig, LLMError
from moec_jax.plan_errors import LLMPlanner, PlanErrorConfig, PlanErrorInjector, replan
from moec_jax.attribution import AttributionLog
from moec_jax.planner import PlanningError, Subgoal, plan_array, plan_target, plan_task
from moec_jax.macro import MacroState, macro_step
from moec_jax.teacher import TeacherState, init_teacher, teacher_step, teacher_step_batch
from moec_jax.controller import ControllerCarry, ControllerParams, ControllerSpec

__all__ = [name for name in dir() if not name.startswith("_")]
