"""The run's one typed, nested configuration, its presets, and ``--set a.b=value`` overrides.

``RunConfig`` holds what a run is (agent, tasks, trials, seed, checkpoints, step limits, what else
runs) and, nested, ``adapt`` (:class:`moec_jax.adapt.PipelineConfig`: the controller, judge and
expert-PPO budget, with ``adapt.moec`` = :class:`~moec_jax.core.config.MoECConfig` and
``adapt.failure`` = :class:`~moec_jax.control.failure.FailureConfig`) and ``study``
(:class:`experiments.studies.StudyConfig`).  Every key is reached the same way
(:func:`moec_jax.infra.config.apply_overrides`): ``--set trials=3 --set adapt.moec.tau=0.2
--set adapt.failure.budget=mine:800``.

Presets (``python -m experiments.run --preset NAME``):

* ``default`` -- one task of every group, 6 trials, 3 adaptation rounds (2 until ``78e8d3f``), the
  symbolic context encoder and long tasks capped at 3000 steps, evaluated on held-out worlds and
  by the paper's re-run, without the monolithic baseline (``--set baselines=full_ft`` adds its
  equal-budget PPO to every round; its budget follows ``adapt.ppo_updates``, about 4.5 minutes a round at 48, not
  measured at 32): 399-472 s (seeds 0-17 at ``d88559a``, 32 PPO updates per expert) on a 2-core AMD EPYC of family 23
  model 49 with a warm compile cache; seed 0 with an empty one 559-708 s, as fast or slow as the host ran (the
  cache saves 82-91 s of compilation); 557-787 s with the 48 updates before (the
  caps are this preset's deviations from Table 5, for CPU time).
* ``paper`` -- the full protocol: all 77 tasks, 10 trials, the clip encoder, Table 5's
  step limits, every baseline, ablation and study; episodes drop their ended worlds into smaller
  batches (``adapt.compact_min=64``: the same results, 1.7x faster evaluations at 462 worlds,
  ``benchmarks.equivalence.eval_compaction``).
* ``smoke`` -- two subgoal tasks, tiny budgets: a plumbing check in about a minute.
* ``shift`` -- the context-shift track: six short tasks adapted and evaluated in two target contexts the
  base was never trained in (``mountains``, ``hostile_night``), and evaluated again in the source.
* ``random`` -- the random agent (uniform over valid actions) on all tasks.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from envs import content, contexts as contexts_lib, tasks as task_lib
from envs.types import StaticEnvParams
from experiments.studies import StudyConfig
from moec_jax.adapt.evaluation import PROTOCOLS
from moec_jax.adapt.pipeline import PipelineConfig
from moec_jax.core.config import (CALIBRATED_THRESHOLDS, FAILURE_THRESHOLDS, PAPER_DELTA_MERGE, PAPER_DELTA_NOVEL,
                                  MoECConfig)
from moec_jax.infra import checks, config as config_lib
from moec_jax.nets.encoder import ENCODERS
from moec_jax.nets.pretrained import DEFAULT_BACKBONE, DEFAULT_ENCODER, SHIPPED
from moec_jax.scripted.plan_errors import PlanErrorConfig

AGENTS = ("moec", "random")
BASELINES = ("full_ft",)  # the frozen base controller always runs
ABLATIONS = ("groups", "memory_size", "no_merge", "llm_judge", "plan_errors", "route_radius", "eq18_routing")
STUDIES = ("sequential", "head_vs_full", "spread")
JUDGES = ("rule", "llm")
PLANNERS = ("graph", "llm")
ABLATION_EPISODES = ("all", "shared")  # RunConfig.ablation_episodes

DEFAULT_TASKS = ("wooden_pickaxe", "stone_pickaxe", "iron_pickaxe", "redstone_torch", "gold_ingot", "diamond_pickaxe",
                 "iron_helmet", "yellow_dye", "cooked_beef", "wheat_seeds")


THRESHOLDS = ("failures", "calibrated", "paper", "manual")

# The context-shift track (``--preset shift``; benchmarks/results/shift/SPLIT.md has the measurements and the rule).
# Source: ``source``, every task in its own world, which is exactly where the shipped base controller's
# demonstrations and DAgger rounds were played (``moec_jax.scripted.dagger.task_worlds``), so the shipped base is
# the track's base.  Tasks: short tasks the base solves in the source (97.9 % on the card) and the teacher in
# every target.  Targets: of each kind of shift (biome; time of day and hazards) the context with the largest
# teacher lead over the base among those where the teacher solves every task, leads by at least 25 points and
# the symbolic key tells the context from the source (leave-one-out nearest-centroid accuracy >= 0.9):
# mountains (+66.7 points, accuracy 0.995) and hostile_night (+54.2, 1.000).
SHIFT_TASKS = ("wooden_pickaxe", "stone_pickaxe", "furnace", "cooked_beef", "cooked_mutton", "wheat_seeds")
SHIFT_TARGETS = ("mountains", "hostile_night")
SHIFT_SOURCE = ("source",)


@dataclass(frozen=True)
class RunConfig:
    """What ``python -m experiments.run`` does.

    agent: ``moec`` (base controller + adaptation + evaluation) or ``random``.
    tasks: task selectors (``all``, a group name, or task names); trials: evaluation worlds
    per task (adaptation rounds use the same tasks and count on their own seeds); seed.
    backbone / encoder_ckpt: checkpoints (default: the shipped ones, package data of ``moec_jax``; a run
    stores them as absolute paths, so its directory works from any folder).
    thresholds: where delta_novel / delta_merge come from: ``failures`` (the default: calibrated on the
    failure contexts of ``adapt.encoder``, ``FAILURE_THRESHOLDS``, so experts admitted as novel can later
    merge), ``calibrated`` (the encoder's calibration on generated clips, ``CALIBRATED_THRESHOLDS``),
    ``paper`` (0.25 / 0.85, App. B.1) or ``manual``
    (``adapt.moec.delta_novel`` / ``delta_merge`` as given; setting them under another mode is an error,
    since they would be ignored).
    adapt_rounds: adaptation episodes over all tasks (3, as the paper preset: with 2, none of seeds 0-2
    of the default preset merged; with 3, nine of seeds 0-11 merge at 48 PPO updates per expert and five at
    today's 32, ``docs/experts.md``).
    step_limit_short / step_limit_long: task step limits (Table 5: 1500 / 12000).
    baselines / ablations / studies: what else runs (see BASELINES, ABLATIONS, STUDIES).
    log_dir: where scalars go as JSONL + TensorBoard events (``moec_jax.infra.metrics``; empty:
    ``runs/<name>/logs``); devices: split the world batch of episodes and PPO runs over this many
    devices (``moec_jax.infra.sharding``; 1 = a one-device mesh, the same code); world_size /
    world_height: the random agent's worlds only (MoEC runs in the backbone's world).
    adapt: the pipeline (controller chunk, encoder, judge, routing budget, each new expert's
    head-only PPO: ``ppo_envs`` worlds x H = 128 steps x ``ppo_updates``, each episode in a new world of the
    failure's task and context started at the failing subgoal's start (``ppo_starts=subgoal_start``, the default
    since issue #43; ``ppo_cfail_share`` of the worlds restart at the saved failure state C_fail instead, 0 by
    default; ``ppo_starts=spawn`` is the learner before it: C_fail copies and fresh worlds at the spawn),
    each capped at the subgoal's failure budget from its start (``ppo_episode_steps=0``,
    the default; a positive value caps every episode at that many steps instead); ``own_compact_min``: the
    own-context check's decided copies leave its batch, down to this many rows, the same outcomes), with
    ``adapt.moec`` (MoECConfig) and ``adapt.failure`` (failure thresholds, App. A.3).
    planner: ``graph`` (the exact recipe-graph planner) or ``llm`` (:class:`moec_jax.scripted.plan_errors.LLMPlanner`
    through the endpoint of ``MOEC_LLM_*``, for the first plans and the judge's replanning; a failed reply
    falls back to the graph planner, logged and counted).
    route_gammas: the ``route_radius`` ablation's fallback thresholds: the adapted memory, frozen, evaluated
    again under the headline protocol with ``adapt.moec.gamma_route`` (Sec. 3.2's gamma, which the paper leaves
    open; 0.5 here) set to each, one variant ``moec_route_<gamma>`` per value (two decimals).  A subgoal goes to
    the base head unless some expert's score s_k = cos - beta * sigma_k (Eq. 5) reaches gamma, so a larger gamma
    runs the experts only in contexts closer to their keys (or with a more certain record).  Only the
    evaluation changes; adaptation routed with ``adapt.moec.gamma_route``.
    The ``eq18_routing`` ablation evaluates the adapted memory, frozen, again under the headline protocol with App.
    A.1's uncertainty-aware routing (Eq. 18, ``adapt.moec.routing_variant=uncertainty``) instead of Eq. 6's softmax,
    as ``moec_eq18``; adaptation routed with ``adapt.moec.routing_variant``.
    plan_errors: the ``plan_errors`` ablation's injected planning errors (drop / count / swap rates of
    :class:`~moec_jax.scripted.plan_errors.PlanErrorConfig`): MoEC and the base controller are evaluated
    on the same worlds with corrupted plans, which the judge must attribute to planning (psi = 0) and
    repair by replanning.
    study: the monolithic-control studies' budgets (``studies`` says which run; their seed is the run's).
    protocols: which worlds the frozen evaluation runs, the first the run's headline: ``held_out`` (its own
    seed stream, worlds adaptation never saw) and / or ``rerun`` (Sec. 4.1's protocol: the first adaptation
    round's worlds reset and re-run with the updated memory); a second protocol evaluates the base, the
    full fine-tune and MoEC again as ``<variant>@<protocol>``.
    contexts: the contexts (``envs.contexts``) of the adaptation rounds and of the ``held_out`` and ``rerun``
    evaluations: trial ``j`` of every task is played in ``contexts[j % len(contexts)]`` (so ``trials`` is a
    multiple of their count); empty: every task in its own world (``source``), as the benchmark defines it.
    source_contexts: the contexts of the ``source`` protocol's evaluation worlds (a seed stream of their own),
    laid out the same way: where the base controller was trained, to see what adaptation cost there.
    eval_copies: evaluation variants that differ only in their memory mask (the base controller, MoEC, the
    ``groups`` and ``memory_size`` ablations) and share a protocol are played as copies of the worlds in one
    episode, this many at a time (:func:`moec_jax.adapt.evaluate_variants`; every copy plays its separate
    evaluation's episode, up to the float rounding of a larger batch); 1 plays each variant alone.
    ablation_episodes: ``all`` plays every ablation variant; ``shared`` plays only those that cost no episode of
    their own (a variant whose live slots and protocol repeat the base's or MoEC's, e.g. an expert group with no
    experts, Fig. 3's 0 % and 100 %, the no-merge arm when nothing merged) and defers the rest: they are listed
    in ``results.json["deferred"]`` and run as an addition to the finished run with
    ``--resume RUN --set ablation_episodes=all`` (the paper preset's headline protocol, issue #46).
    """

    name: str = "default"
    agent: str = "moec"
    tasks: tuple[str, ...] = DEFAULT_TASKS
    trials: int = 6
    seed: int = 0
    backbone: str = DEFAULT_BACKBONE
    encoder_ckpt: str = DEFAULT_ENCODER
    thresholds: str = "failures"
    adapt_rounds: int = 3
    step_limit_short: int = 1500
    step_limit_long: int = 3000
    baselines: tuple[str, ...] = ("full_ft",)
    ablations: tuple[str, ...] = ()
    studies: tuple[str, ...] = ()
    log_dir: str = ""
    devices: int = 1
    world_size: int = StaticEnvParams.size
    world_height: int = StaticEnvParams.height
    out_root: str = "runs"
    planner: str = "graph"
    protocols: tuple[str, ...] = ("held_out",)
    contexts: tuple[str, ...] = ()
    source_contexts: tuple[str, ...] = ("source",)
    eval_copies: int = 1
    ablation_episodes: str = "all"
    route_gammas: tuple[float, ...] = (0.6, 0.7, 0.8)
    plan_errors: PlanErrorConfig = PlanErrorConfig(drop_rate=0.3, count_rate=0.3, swap_rate=0.3)
    # ppo_updates = 32: the learning curves of `python -m experiments.analysis.expert_curves`
    # (benchmarks/results/expert_curves.json) level off at 48-56 updates (own-context success 19.5 % -> 43-45 %) and
    # reach 39 % at 32.  48 was the default until ``d88559a``; with it the preset took 557-787 s over twelve seeds,
    # over issue #17's 10 minutes in seven, and the experts' PPO was 55 % of a run.  No update schedule anneals, so
    # an expert's head after 32 updates is the one the 48-update run had at its 32nd.
    # own_compact_min = 128: the own-context check's decided copies leave its batch: the same outcomes on round 0's
    # 1024 copies, 2.3x faster, 1.2x on a first call that compiles the smaller batches
    # (benchmarks/results/own_compaction.jsonl).
    # ppo_starts = subgoal_start, ppo_cfail_share = 0 (issue #43): a new head trains and is checked on fresh worlds of
    # its failure's task and context played to the failing subgoal's start, where routing sends it, not on copies of
    # C_fail.  The share was chosen on selection seed 100 by the mean gain of all trained heads at the subgoal's start
    # (held-out worlds): share 0 +10.9 points, 1/16 +9.4, 1/2 +9.0; at share 0, 48 updates +8.6 and 4 critic-only
    # warm-up updates +6.8, so neither (benchmarks/results/runs/headline/selection/, prereg.json beside it).
    adapt: PipelineConfig = PipelineConfig(moec=MoECConfig(), ppo_envs=16, ppo_updates=32, max_new_experts=8,
                                           own_compact_min=128, ppo_starts="subgoal_start", ppo_cfail_share=0.0)
    study: StudyConfig = field(default_factory=StudyConfig)

    def __post_init__(self):
        for f, allowed in (("agent", AGENTS), ("thresholds", THRESHOLDS), ("planner", PLANNERS),
                           ("ablation_episodes", ABLATION_EPISODES)):
            if getattr(self, f) not in allowed:
                raise ValueError(f"{f}={getattr(self, f)!r} is not one of {allowed}")
        if self.adapt.encoder not in ENCODERS:
            raise ValueError(f"adapt.encoder={self.adapt.encoder!r} is not one of {ENCODERS}")
        if self.adapt.judge not in JUDGES:
            raise ValueError(f"adapt.judge={self.adapt.judge!r} is not one of {JUDGES}")
        if not self.protocols or len(set(self.protocols)) != len(self.protocols):
            raise ValueError(f"protocols={self.protocols!r} must name each of {PROTOCOLS} at most once, at least one")
        for f, allowed in (("baselines", BASELINES), ("ablations", ABLATIONS), ("studies", STUDIES),
                           ("protocols", PROTOCOLS)):
            for v in getattr(self, f):
                if v not in allowed:
                    raise ValueError(f"{f}: {v!r} is not one of {allowed}")
        for f, lo in (("trials", 1), ("world_size", 8), ("world_height", 16), ("adapt_rounds", 0),
                      ("step_limit_short", 1), ("step_limit_long", 1), ("devices", 1), ("eval_copies", 1)):
            if getattr(self, f) < lo:
                raise ValueError(f"{f}={getattr(self, f)} must be >= {lo}")
        for f, lo in (("chunk", 1), ("ppo_envs", 1), ("ppo_updates", 1), ("ppo_episode_steps", 0),
                      ("max_new_experts", 1), ("max_routes", 1), ("bc_samples", 2)):
            if getattr(self.adapt, f) < lo:
                raise ValueError(f"adapt.{f}={getattr(self.adapt, f)} must be >= {lo}")
        if self.adapt.moec.capacity < 2:
            raise ValueError(f"adapt.moec.capacity={self.adapt.moec.capacity} must be >= 2")
        if len(set(self.route_gammas)) != len(self.route_gammas) or not self.route_gammas:
            raise ValueError(f"route_gammas={self.route_gammas!r} must hold at least one value, each once")
        for g in self.route_gammas:
            if isinstance(g, float) and round(g, 2) != g:
                raise ValueError(f"route_gammas: {g!r} has more than two decimals (its variant is named "
                                 f"moec_route_<gamma to two decimals>); give e.g. {round(g, 2)}")
        for g in self.route_gammas:
            try:
                self.adapt.moec.replace(gamma_route=g)  # MoECConfig's own range check names the allowed values
            except (ValueError, TypeError) as e:
                raise ValueError(f"route_gammas: {g!r} is not a valid adapt.moec.gamma_route ({e})") from None
        if "eq18_routing" in self.ablations and self.adapt.moec.routing_variant == "uncertainty":
            raise ValueError("ablation eq18_routing compares Eq. 18 with the run's routing, but "
                             "adapt.moec.routing_variant='uncertainty' already is Eq. 18; drop one of them")
        if "plan_errors" in self.ablations and not any(self.plan_errors.rate(k) for k in ("drop", "count", "swap")):
            raise ValueError("ablation plan_errors needs a non-zero plan_errors.drop_rate, count_rate or swap_rate")
        if self.study.seed != StudyConfig().seed:
            raise ValueError(f"study.seed={self.study.seed}: the studies use the run's seed; set seed instead")
        for f in ("contexts", "source_contexts"):
            names = getattr(self, f)
            for c in names:
                contexts_lib.get_context(c)  # raises with the closest valid names
            if names and self.trials % len(names):
                raise ValueError(f"trials={self.trials} must be a multiple of the {len(names)} {f} {names!r} "
                                 "(every task plays each of them equally often)")
        if not self.source_contexts and "source" in self.protocols:
            raise ValueError("protocol 'source' needs source_contexts (e.g. source_contexts=source)")
        checks.name(self.name, "name")
        checks.seed(self.seed, "seed")
        if not self.tasks:
            raise ValueError("tasks is empty: give 'all', group names or task names")
        for sel in self.tasks:
            task_lib.tasks_in(sel)  # raises with the closest valid names
        if self.thresholds == "failures" and self.adapt.encoder not in FAILURE_THRESHOLDS:
            raise ValueError(f"thresholds='failures' has no failure-context calibration for adapt.encoder="
                             f"{self.adapt.encoder!r} (calibrated: {sorted(FAILURE_THRESHOLDS)}); use thresholds="
                             "calibrated|paper|manual or run python -m experiments.analysis.expert_curves --calibrate-only")
        if self.thresholds != "manual":
            paper = MoECConfig()
            if (self.adapt.moec.delta_novel, self.adapt.moec.delta_merge) != (paper.delta_novel, paper.delta_merge):
                raise ValueError(f"adapt.moec.delta_novel / delta_merge are set but thresholds={self.thresholds!r} "
                                 "replaces them; add --set thresholds=manual to use them")

    @property
    def protocol(self) -> str:
        """The headline protocol (the first of ``protocols``)."""
        return self.protocols[0]

    @property
    def encoder(self) -> str:
        return self.adapt.encoder

    def task_names(self) -> list[str]:
        seen = []
        for sel in self.tasks:
            for t in task_lib.tasks_in(sel):
                if t.name not in seen:
                    seen.append(t.name)
        return seen

    def moec_config(self) -> MoECConfig:
        """``adapt.moec`` with the novelty / merge thresholds of ``thresholds``."""
        m = self.adapt.moec
        if self.thresholds in ("calibrated", "failures"):
            table = CALIBRATED_THRESHOLDS if self.thresholds == "calibrated" else FAILURE_THRESHOLDS
            novel, merge = table[self.adapt.encoder]
            return m.replace(delta_novel=novel, delta_merge=merge)
        if self.thresholds == "paper":
            return m.replace(delta_novel=PAPER_DELTA_NOVEL, delta_merge=PAPER_DELTA_MERGE)
        return m  # "manual": as set

    def pipeline_config(self) -> PipelineConfig:
        """The :class:`moec_jax.adapt.PipelineConfig` of this run (thresholds resolved)."""
        return dataclasses.replace(self.adapt, moec=self.moec_config())

    def with_routing(self, **routing) -> "RunConfig":
        """This config with routing fields of ``adapt.moec`` replaced (``gamma_route``, Sec. 3.2's fallback threshold;
        ``routing_variant``, Eq. 6 or Eq. 18), validated."""
        # The routing ablations are left out: this config builds a variant's pipeline, and eq18_routing is refused
        # on a config that already routes with Eq. 18.
        ablations = tuple(a for a in self.ablations if a not in ("route_radius", "eq18_routing"))
        return dataclasses.replace(self, ablations=ablations,
                                   adapt=dataclasses.replace(self.adapt, moec=self.adapt.moec.replace(**routing)))

    def static_params(self) -> StaticEnvParams:
        sea = max(4, round(self.world_height * StaticEnvParams.sea_level / StaticEnvParams.height))
        return StaticEnvParams(size=self.world_size, height=self.world_height, sea_level=sea)

    def to_dict(self) -> dict:
        return config_lib.to_dict(self)


def _adapt(**kw) -> PipelineConfig:
    return dataclasses.replace(RunConfig.adapt, **kw)


PRESETS = {
    # The monolithic baseline's equal-budget full-parameter PPO costs about 4.5 of this CPU's minutes per
    # round; it runs with --set baselines=full_ft (and in the paper preset).
    "default": RunConfig(baselines=(), protocols=("held_out", "rerun")),
    "smoke": RunConfig(name="smoke", tasks=("dirt", "wheat_seeds"), trials=2, adapt_rounds=1,
                       step_limit_short=300, step_limit_long=300, baselines=(),
                       adapt=_adapt(chunk=100, ppo_envs=8, ppo_updates=2, max_new_experts=2)),
    # The headline protocol (Table 1 under both protocols) and the Table 2 / Fig. 3 / Fig. 6 variants that share
    # its episodes; the rest run as additions to the finished run (docs/cli.md, "The paper preset"):
    #   --resume runs/paper --set ablation_episodes=all             the groups and memory sizes with own episodes
    #   --resume runs/paper --set ablations=groups,memory_size,no_merge,llm_judge   Table 4's LLM judge
    #   --resume runs/paper --set studies=sequential,head_vs_full,spread            Table 3, Fig. 5, Fig. 1
    "paper": RunConfig(name="paper", tasks=("all",), trials=10, adapt_rounds=3, step_limit_long=12000,
                       protocols=("held_out", "rerun"), ablations=("groups", "memory_size", "no_merge"),
                       ablation_episodes="shared", adapt=_adapt(encoder="clip", compact_min=64)),
    "random": RunConfig(name="random", agent="random", tasks=("all",), trials=2, adapt=_adapt(chunk=500)),
    # Adaptation and the held-out / rerun evaluations in the target contexts, a third protocol on held-out
    # source worlds; the base, full fine-tuning and MoEC.  16 trials: 8 per task and target context per seed (the
    # timing run, seed 1999 at 8 trials, took 310 s of the 20-minute budget, so the trials were doubled before any
    # confirmation seed ran: benchmarks/results/runs/shift_8c4ec57/prereg.json, "amendments").
    "shift": RunConfig(name="shift", tasks=SHIFT_TASKS, trials=16, contexts=SHIFT_TARGETS, source_contexts=SHIFT_SOURCE,
                       protocols=("held_out", "rerun", "source"), baselines=("full_ft",)),
}


def preset(name: str) -> RunConfig:
    if name not in PRESETS:
        raise content.unknown_name_error("preset", name, PRESETS)
    return PRESETS[name]


def normalised(saved: dict) -> dict:
    """A saved ``config.json`` dict as this version writes it: keys it lacks (fields added since, e.g.
    ``eval_copies``) take their defaults, so configurations compare by what they mean.  ValueError if it is
    not a valid RunConfig."""
    return json.loads(json.dumps(config_lib.from_dict(RunConfig, saved).to_dict()))


def shipped_checkpoint(path) -> str | None:
    """``moec_jax/checkpoints/NAME`` if ``path`` is a shipped checkpoint of some checkout or install (its last
    three parts), else None.  Two runs that name the shipped checkpoint of different checkouts load the same
    file only if those checkouts ship the same one: arms checks that through the base evaluations, which are
    equal world for world only for equal backbones (pool does not check it); a run's commit is in ``meta.commit``."""
    parts, home = Path(str(path)).parts, SHIPPED.parts[-2:]  # ("moec_jax", "checkpoints")
    if len(parts) >= 3 and parts[-3:-1] == home:
        return "/".join(parts[-3:])
    return None


def relocate_shipped(cfg: RunConfig) -> tuple[RunConfig, list[str]]:
    """A saved run's checkpoint paths that no longer exist but name a shipped checkpoint (the checkout the run
    was made in is gone) pointed at this install's shipped one, with a note per path; other paths as saved
    (a missing one is then refused by the caller's checks).  Nothing here can tell whether this install ships
    the file the run used (a resumed run's finished evaluations are reused, not re-played): ``experiments.run``
    records each move in ``meta.relocated`` (with the commit), and a study that adds evaluations should re-play
    one it can compare, e.g. ``route_radius`` at the run's own gamma against ``moec``."""
    notes, kw = [], {}
    for f in ("backbone", "encoder_ckpt"):
        v = getattr(cfg, f)
        name = shipped_checkpoint(v)
        if name is not None and not Path(v).exists():
            kw[f] = str(SHIPPED / Path(name).name)
            notes.append(f"{f}={v!r} is gone; it names a shipped checkpoint, so this install's {kw[f]!r} is loaded")
    return (dataclasses.replace(cfg, **kw) if kw else cfg), notes


def load_run_config(run_dir) -> RunConfig:
    """The RunConfig saved in ``run_dir/config.json`` (name and out_root from the path)."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"{str(run_dir)!r} is not a run directory (no config.json)")
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{str(path)!r} is not valid JSON ({e})") from e
    if isinstance(saved, dict):
        saved.update(out_root=str(Path(run_dir).parent), name=Path(run_dir).name)
    try:
        return config_lib.from_dict(RunConfig, saved)
    except ValueError as e:
        raise ValueError(f"{str(path)!r} is not a valid RunConfig ({e})") from e


def apply_overrides(cfg: RunConfig, pairs: list[str]) -> RunConfig:
    """Dotted ``key=value`` strings onto ``cfg`` (:func:`moec_jax.infra.config.apply_overrides`)."""
    return config_lib.apply_overrides(cfg, pairs, where="run config")
