"""MoEC end to end as a library: adaptation rounds (Sec. 3.3-3.4, App. A.3-A.4) and the frozen
evaluation (Sec. 4.1), callable from research code without the CLI::

    from moec_jax import adapt
    worlds = adapt.make_worlds(["wooden_pickaxe"], trials=4, step_limit_short=1500, step_limit_long=3000)
    pipe = adapt.Pipeline(policy, params, enc_params, enc_cfg, adapt.PipelineConfig(moec=MoECConfig()), worlds.n)
    st = adapt.AdaptState(memory=pipe.empty_memory(), mono=None)
    st = adapt.adapt_round(pipe, st, worlds, seed=0, monolithic=False)
    res = adapt.evaluate_frozen(pipe, worlds, 4, st.memory, seed=0)

Modules: :mod:`~moec_jax.adapt.worlds` (task worlds, seed streams), :mod:`~moec_jax.adapt.episodes`
(expert-episode bookkeeping), :mod:`~moec_jax.adapt.pipeline` (the compiled pieces),
:mod:`~moec_jax.adapt.rounds` (one adaptation round), :mod:`~moec_jax.adapt.starts` (a new expert's start states
at its subgoal's start, the held-out and PPO sets), :mod:`~moec_jax.adapt.evaluation` (the
frozen protocol and the ablations' memory masks), :mod:`~moec_jax.adapt.variants` (the evaluation's variants
as data, which of them share an episode, the no-merge arm's prefix), :mod:`~moec_jax.adapt.deaths` (what hurt a world's agent and
who was acting when it died), :mod:`~moec_jax.adapt.state` (round checkpoints).
"""
from moec_jax.adapt.deaths import LastSteps, death_counts, world_deaths
from moec_jax.adapt.episodes import EpisodeResult, SegmentTracker, SubgoalFrom
from moec_jax.adapt.evaluation import (EXPERT_GROUPS, PROTOCOLS, evaluate_frozen, evaluate_variants, group_mask,
                                       memory_summary, protocol_key, restrict_memory, size_mask, world_ends)
from moec_jax.adapt.pipeline import Pipeline, PipelineConfig, controller_spec
from moec_jax.adapt.rounds import (AdaptState, adapt_round, admits, decision_sets, growth_candidates, insertion_decision,
                                   subgoal_start_sets)
from moec_jax.adapt.starts import bank_layout, distinct_seen, split_starts, trail_layout, trail_starts
from moec_jax.adapt.state import (clean_partial_rounds, latest_round, load_round_memory, load_state, round_path, sample_template,
                                  save_round, save_state)
from moec_jax.adapt.variants import (MEMORY_FRACTIONS, ROUTING_KEYS, growth_curve, is_main, is_maskable, is_plain, is_shipped,
                                    max_batch, merge_free_rounds, protocol_of, route_variant, routing_of,
                                    same_episodes, variant_mask, variants)
from moec_jax.adapt.worlds import (ADAPT_STREAM, BC_STREAM, EVAL_STREAM, OWN_STREAM, PPO_STREAM, SOURCE_STREAM, START_STREAM,
                                  Worlds, injected_plans,
                                  llm_plans, make_worlds, stream_key)

__all__ = [n for n in dir() if not n.startswith("_")]
