"""MoEC in JAX: a Memory-Routed Mixture-of-Experts Controller (the paper's Sec. 3, App. A-B).

Sub-packages, each layer importing only the ones listed before it (and ``envs``):

* :mod:`moec_jax.infra`    checkpoints, sharding, metrics, atomic I/O, the LLM client;
* :mod:`moec_jax.core`     the method: config, expert memory, routing (Eq. 3-7), uncertainty (Eq. 16-18),
  growth (Eq. 9-10), consolidation (Eq. 14-15), BC refinement (App. A.4);
* :mod:`moec_jax.nets`     the backbone and heads, the context encoder, clips, the shipped checkpoints;
* :mod:`moec_jax.rl`       PPO (Table 5), the subgoal environment and the one evaluation loop;
* :mod:`moec_jax.scripted` the graph planner, plan rows, macro executor, scripted teacher, plan errors;
* :mod:`moec_jax.control`  the controller scan, failure detection (App. A.3), the judge, attribution;
* :mod:`moec_jax.adapt`    MoEC end to end: adaptation rounds and the frozen evaluation.

The shipped controller in a few lines (the README's third example)::

    import moec_jax as mj
    policy, params = mj.load_pretrained()                 # base controller (backbone phi + base head)
    enc_params, enc_cfg, _ = mj.load_encoder()            # context encoder f_enc
    worlds = mj.make_worlds(["dirt"], trials=2, step_limit_short=300, step_limit_long=300)
    cfg = mj.PipelineConfig(moec=mj.MoECConfig(), encoder="symbolic")
    pipe = mj.Pipeline(policy, params, enc_params["symbolic"], enc_cfg, cfg, worlds.n)
    res = mj.evaluate_frozen(pipe, worlds, 2, pipe.empty_memory(), seed=0)

Every function is pure and jittable (the caller jits); capacities, embedding size and history
length are static shapes.  Importing this package does no device work and loads no sub-module:
the names below are resolved on first use.
"""
from __future__ import annotations

from moec_jax.infra.lazy import attach

_LAZY = {
    "BCBatch": "moec_jax.core.bc",
    "BCInfo": "moec_jax.core.bc",
    "bc_loss": "moec_jax.core.bc",
    "bc_refine": "moec_jax.core.bc",
    "refine_merged": "moec_jax.core.bc",
    "CLIP_LEN": "moec_jax.nets.clips",
    "clip_init": "moec_jax.nets.clips",
    "clip_push": "moec_jax.nets.clips",
    "clip_push_reset": "moec_jax.nets.clips",
    "INIT_FROM": "moec_jax.core.config",
    "ROUTING_VARIANTS": "moec_jax.core.config",
    "MoECConfig": "moec_jax.core.config",
    "MergeReport": "moec_jax.core.consolidation",
    "consolidate": "moec_jax.core.consolidation",
    "merge_eligibility": "moec_jax.core.consolidation",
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
    "candidate_mask": "moec_jax.core.routing",
    "cosine_to_keys": "moec_jax.core.routing",
    "empty_route_cache": "moec_jax.core.routing",
    "expert_uncertainty": "moec_jax.core.routing",
    "gather_heads": "moec_jax.core.routing",
    "route": "moec_jax.core.routing",
    "route_decisions": "moec_jax.core.routing",
    "routed_head_params": "moec_jax.core.routing",
    "select_head_params": "moec_jax.core.routing",
    "NetworkConfig": "moec_jax.nets.networks",
    "Policy": "moec_jax.nets.networks",
    "param_report": "moec_jax.nets.networks",
    "stack_heads": "moec_jax.nets.networks",
    "NonFiniteLossError": "moec_jax.rl.ppo",
    "PPO": "moec_jax.rl.ppo",
    "PPOConfig": "moec_jax.rl.ppo",
    "compute_gae": "moec_jax.rl.ppo",
    "make_train": "moec_jax.rl.ppo",
    "ppo_loss": "moec_jax.rl.ppo",
    "CheckpointError": "moec_jax.infra.checkpoint",
    "load_manifest": "moec_jax.infra.checkpoint",
    "restore_checkpoint": "moec_jax.infra.checkpoint",
    "save_checkpoint": "moec_jax.infra.checkpoint",
    "history_mask": "moec_jax.core.uncertainty",
    "return_moments": "moec_jax.core.uncertainty",
    "rolling_success": "moec_jax.core.uncertainty",
    "uncertainty": "moec_jax.core.uncertainty",
    "FailureConfig": "moec_jax.control.failure",
    "FailureContext": "moec_jax.control.failure",
    "FailureParams": "moec_jax.control.failure",
    "FailureTracker": "moec_jax.control.failure",
    "init_tracker": "moec_jax.control.failure",
    "make_context": "moec_jax.control.failure",
    "PSI_CONTROL": "moec_jax.control.judge",
    "PSI_NONE": "moec_jax.control.judge",
    "PSI_PLANNING": "moec_jax.control.judge",
    "SUMMARY_CODES": "moec_jax.control.judge",
    "JudgeCallback": "moec_jax.control.judge",
    "JudgeOutput": "moec_jax.control.judge",
    "LLMJudge": "moec_jax.control.judge",
    "RuleJudge": "moec_jax.control.judge",
    "make_judge": "moec_jax.control.judge",
    "ChatClient": "moec_jax.infra.llm_client",
    "LLMConfig": "moec_jax.infra.llm_client",
    "LLMError": "moec_jax.infra.llm_client",
    "LLMPlanner": "moec_jax.scripted.plan_errors",
    "PlanErrorConfig": "moec_jax.scripted.plan_errors",
    "PlanErrorInjector": "moec_jax.scripted.plan_errors",
    "replan": "moec_jax.scripted.plan_errors",
    "AttributionLog": "moec_jax.control.attribution",
    "PlanningError": "moec_jax.scripted.planner",
    "Subgoal": "moec_jax.scripted.planner",
    "plan_array": "moec_jax.scripted.planner",
    "plan_target": "moec_jax.scripted.planner",
    "plan_task": "moec_jax.scripted.planner",
    "MacroState": "moec_jax.scripted.macro",
    "macro_step": "moec_jax.scripted.macro",
    "TeacherState": "moec_jax.scripted.teacher",
    "init_teacher": "moec_jax.scripted.teacher",
    "teacher_step": "moec_jax.scripted.teacher",
    "teacher_step_batch": "moec_jax.scripted.teacher",
    "ControllerCarry": "moec_jax.control.controller",
    "ControllerParams": "moec_jax.control.controller",
    "ControllerSpec": "moec_jax.control.controller",
    "init_carry": "moec_jax.control.controller",
    "run_controller": "moec_jax.control.controller:run",
    # What a user needs to load and run the shipped controller.
    "DEFAULT_BACKBONE": "moec_jax.nets.pretrained",
    "DEFAULT_ENCODER": "moec_jax.nets.pretrained",
    "load_pretrained": "moec_jax.nets.pretrained",
    "load_encoder": "moec_jax.nets.pretrained",
    "EncoderConfig": "moec_jax.nets.encoder",
    "encode": "moec_jax.nets.encoder",
    "AdaptState": "moec_jax.adapt.rounds",
    "adapt_round": "moec_jax.adapt.rounds",
    "Pipeline": "moec_jax.adapt.pipeline",
    "PipelineConfig": "moec_jax.adapt.pipeline",
    "make_worlds": "moec_jax.adapt.worlds",
    "evaluate_frozen": "moec_jax.adapt.evaluation",
    "variants": "moec_jax.adapt.variants",
}
_SUBPACKAGES = ("adapt", "control", "core", "infra", "nets", "rl", "scripted")


__getattr__, __dir__, __all__ = attach(__name__, _LAZY, _SUBPACKAGES)
