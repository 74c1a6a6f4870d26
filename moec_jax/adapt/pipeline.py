"""The compiled pieces of MoEC for one world count (Sec. 3.1-3.4): the controller episode, the
expert stats and context-key updates, the growth gates, PPO trainers and BC refinement.

Every compiled function is built once per :class:`Pipeline` and reused with identical shapes
(no retracing between rounds).  The judge runs as a host callback on failure steps only."""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs import env as env_lib, tasks as task_lib
from envs.types import StaticEnvParams
from moec_jax.adapt import compaction, deaths, starts as starts_lib
from moec_jax.adapt.episodes import EpisodeResult, SegmentTracker
from moec_jax.adapt.worlds import Worlds
from moec_jax.control import controller as C, failure as failure_lib, judge as judge_lib
from moec_jax.control.attribution import AttributionLog
from moec_jax.core import bc as bc_lib, growth, memory as mem_lib, routing
from moec_jax.core import consolidation
from moec_jax.core.config import MoECConfig
from moec_jax.infra import sharding
from moec_jax.nets.networks import Policy
from moec_jax.rl.ppo import PPOConfig, make_train
from moec_jax.rl import rollout as rollout_lib, subgoal_env
from moec_jax.rl.rollout import run_episodes

PyTree = Any
INSERT_POLICIES = ("always", "if_better", "if_better_safe")  # moec_jax.adapt.rounds.insertion_decision
OWN_CHUNK = 100  # steps per jitted call of the own-context check
OWN_SETS = ("decide", "report", "fresh", "decide_fresh")
# The own-context sets with ``ppo_starts="subgoal_start"``: the fresh sets are held-out subgoal-start worlds.
OWN_SETS_STARTS = ("decide", "report", "start", "decide_start")
PPO_STARTS = ("spawn", "subgoal_start")
RESET_CHUNK = 64  # worlds per call of the one compiled world generation (reset) a pipeline holds
# Episode cap of a padding row of the experts' vmapped PPO (``expert_runners``): never reached (int32, with
# room for ep_len to count up to it), so padding rows never truncate.
PAD_EPISODE_CAP = 2**30
PPO_CHUNK_MAX = 8  # at most this many PPO updates per jitted call (a progress tick between calls)


def ppo_chunk(updates: int) -> int:
    """Updates per jitted PPO call: the largest divisor of ``updates`` up to ``PPO_CHUNK_MAX``, so
    ``updates`` is whole calls of one compiled scan (the runner carries its key: splitting the
    scan changes no result)."""
    return max(d for d in range(1, min(PPO_CHUNK_MAX, updates) + 1) if updates % d == 0)


@dataclass(frozen=True)
class PipelineConfig:
    """What the adaptation and evaluation loops need (a run configuration builds it).  ppo_envs / ppo_updates: worlds and updates of each expert's head-only PPO
    run; ppo_episode_steps: cap of each PPO episode from the failure state (0: the subgoal's failure
    budget from there, ``failure.subgoal_budget``, so an expert can finish what the controller gave it;
    Table 5's H = 128 is the rollout length per update, not an episode cap); max_new_experts: heads
    trained per round; chunk: controller steps per jitted call; own_copies: worlds per held-out set
    of each new head's own-context check (``Pipeline.own_context``); insert: ``"always"`` (the
    paper: every trained head is inserted), ``"if_better"`` (only a head whose success on its
    own context's decision copies beats the base head's) or ``"if_better_safe"`` (those of them that also die on
    no more of the decision copies than the base head; ``rounds.insertion_decision``); fail_capacity: control-failure snapshots kept
    per episode (every one is a growth candidate; past this many the oldest are dropped); clip_render:
    how the clip encoder's frames are made (``ControllerSpec.clip_render``); compact_min: between chunks an
    episode drops its ended worlds into a smaller batch, down to this many rows
    (``moec_jax.adapt.compaction``; 0: never; at least ``max_routes``; plain episodes only, not copies);
    ppo_death_penalty: not in the paper, 0 (Eq. 13's reward alone) by default: subtracted from the experts' and
    the monolithic baseline's PPO reward on a step the agent dies (``subgoal_env.SubgoalEnv.death_penalty``);
    insert_level: with ``if_better`` (and ``if_better_safe``), a new head must also beat the base head by a one-sided
    exact sign test on the paired decision copies at this level (``rounds.insertion_decision``; 0: off, the rates
    alone; a tie is never admitted under a test);
    ppo_shaping / ppo_shaping_coef: the experts' PPO reward shaping (``SubgoalEnv.shaping``; not in the paper, off):
    ``"target"`` is potential-based shaping toward the subgoal's target block and ore band
    (:mod:`moec_jax.rl.shaping`), a signal before a deep-ore head's first success (issue #43);
    ppo_critic_warmup: the experts' first PPO updates that train only the head's value branch (``PPOConfig.critic_warmup``;
    not in the paper, 0: off); ppo_normalize_advantages: PPO's per-minibatch advantage normalisation (not in the paper;
    PureJaxRL's default, on);
    ppo_sil_coef / ppo_sil_steps: self-imitation of the experts' own successes (``PPOConfig.sil_coef``, Oh et al. 2018,
    :mod:`moec_jax.rl.sil`; not in the paper, 0: off): after each PPO update, ``ppo_sil_steps`` gradient steps on
    the transitions of its rollouts that a success followed (issue #43);
    ppo_starts (issue #43; ours): where a new head's PPO episodes and its own-context check's fresh sets start.
    ``"spawn"``: ``ppo_envs - ppo_fresh_starts`` copies of C_fail and fresh worlds of its context at the spawn,
    each world restarting where it began (until issue #43); ``"subgoal_start"``: fresh worlds of the failing
    world's task and context played by the current controller to the failing subgoal's start and snapshot at its
    routing step (``Pipeline.subgoal_starts``, ``start_worlds`` per head): ``ppo_cfail_share`` of the PPO worlds
    restart at C_fail, the others begin each episode in the next of ``ppo_start_bank`` such worlds (a bank of
    ``bank_slots`` per PPO world), and the check's ``start`` / ``decide_start`` sets are ``own_copies`` other ones
    each (disjoint from the bank); the decision reads ``decide_start``; start_quorum: a batch of those worlds stops
    once this share of them has reached the subgoal's start or ended (1.0, the default: all of them; below it the
    rest count as not reached, a speed knob: the slowest worlds, which can wander to the step limit, set a batch's
    length; in the default preset's cold run the generation took 218 of 549 s);
    ppo_trail_slots / ppo_trail_len / ppo_trail_stride (issue #43; ours, not the paper's; 0: off): a reverse
    curriculum after Salimans & Chen (2018) and Florensa et al. (2017).  The subgoal-start episodes play on through
    the failing subgoal, each world keeping its last ``ppo_trail_len`` states at multiples of ``ppo_trail_stride``
    steps (``ControllerSpec.trail_len``; its own compiled controller scan, per batch size when the episode is compacted); the states before the success of the
    bank worlds whose segment succeeded (``starts.trail_starts``, at most ``trail_bank`` per head, evenly from the
    nearest to the success to the farthest) take the first ``ppo_trail_slots`` slots of every bank world's row, so
    its episodes cycle from near the success, farther back, to the subgoal's start (``starts.trail_layout``: a fixed
    cycle, not annealed).  The held-out check's worlds are untouched;
    own_compact_min: between calls the own-context check drops its decided copies (success, death or budget
    spent) into a smaller batch, down to this many rows (``compaction.batch_sizes``; 0: never); every copy draws
    its noise from its own key, so its outcome is the full batch's, bitwise on XLA's CPU backend (tested; on other
    backends a batch's size may pick other kernels, and the last bits of the backbone's features with them)."""

    def __post_init__(self):
        if self.insert not in INSERT_POLICIES:
            raise ValueError(f"PipelineConfig.insert={self.insert!r} must be one of {INSERT_POLICIES}")
        if self.fail_capacity < 1:
            raise ValueError(f"PipelineConfig.fail_capacity={self.fail_capacity} must be >= 1")
        if self.clip_render not in C.CLIP_RENDERS:
            raise ValueError(f"PipelineConfig.clip_render={self.clip_render!r} must be one of {C.CLIP_RENDERS}")
        if self.own_copies < 1:
            raise ValueError(f"PipelineConfig.own_copies={self.own_copies} must be >= 1")
        if self.compact_min and self.compact_min < self.max_routes:
            # Below max_routes the routing step's static decision count would shrink with the batch.
            raise ValueError(f"PipelineConfig.compact_min={self.compact_min} must be 0 (off) or >= "
                             f"max_routes={self.max_routes}")
        if not (self.ppo_death_penalty >= 0 and np.isfinite(self.ppo_death_penalty)):
            raise ValueError(f"PipelineConfig.ppo_death_penalty={self.ppo_death_penalty!r} must be finite and >= 0")
        if self.ppo_critic_warmup < 0 or self.ppo_critic_warmup >= self.ppo_updates:
            raise ValueError(f"PipelineConfig.ppo_critic_warmup={self.ppo_critic_warmup} must be in [0, ppo_updates="
                             f"{self.ppo_updates}) (critic-only updates come first; the rest train the policy)")
        if not (self.ppo_sil_coef >= 0 and np.isfinite(self.ppo_sil_coef)):
            raise ValueError(f"PipelineConfig.ppo_sil_coef={self.ppo_sil_coef!r} must be finite and >= 0 (0: off)")
        if self.ppo_sil_steps < 1:
            raise ValueError(f"PipelineConfig.ppo_sil_steps={self.ppo_sil_steps} must be >= 1")
        if not 0.0 <= self.insert_level < 1.0:
            raise ValueError(f"PipelineConfig.insert_level={self.insert_level} must be in [0, 1) (0: no sign test)")
        if self.own_compact_min < 0:
            raise ValueError(f"PipelineConfig.own_compact_min={self.own_compact_min} must be >= 0 (0: off)")
        if self.ppo_shaping not in subgoal_env.SHAPING:
            raise ValueError(f"PipelineConfig.ppo_shaping={self.ppo_shaping!r} must be one of {subgoal_env.SHAPING}")
        if not (self.ppo_shaping_coef >= 0 and np.isfinite(self.ppo_shaping_coef)):
            raise ValueError(f"PipelineConfig.ppo_shaping_coef={self.ppo_shaping_coef!r} must be finite and >= 0")
        if (self.ppo_shaping == "none") != (self.ppo_shaping_coef == 0):
            raise ValueError(f"PipelineConfig.ppo_shaping={self.ppo_shaping!r} with ppo_shaping_coef="
                             f"{self.ppo_shaping_coef!r}: set both (a shaping and a coefficient > 0) or neither")
        if self.ppo_starts not in PPO_STARTS:
            raise ValueError(f"PipelineConfig.ppo_starts={self.ppo_starts!r} must be one of {PPO_STARTS}")
        if not 0.0 <= self.ppo_cfail_share <= 1.0:
            raise ValueError(f"PipelineConfig.ppo_cfail_share={self.ppo_cfail_share} must be in [0, 1]")
        if not 0.0 < self.start_quorum <= 1.0:
            raise ValueError(f"PipelineConfig.start_quorum={self.start_quorum} must be in (0, 1] (1: wait for every world)")
        if self.ppo_start_bank < 1:
            raise ValueError(f"PipelineConfig.ppo_start_bank={self.ppo_start_bank} must be >= 1")
        if self.ppo_trail_slots < 0 or self.ppo_trail_len < 1 or self.ppo_trail_stride < 1:
            raise ValueError(f"PipelineConfig.ppo_trail_slots={self.ppo_trail_slots} must be >= 0 (0: off), "
                             f"ppo_trail_len={self.ppo_trail_len} and ppo_trail_stride={self.ppo_trail_stride} >= 1")
        if self.ppo_trail_slots and self.ppo_starts != "subgoal_start":
            raise ValueError(f"PipelineConfig.ppo_trail_slots={self.ppo_trail_slots} needs ppo_starts='subgoal_start' "
                             f"(the trails follow the subgoal-start worlds), got {self.ppo_starts!r}")
        if not 0.0 <= self.ppo_fresh_fraction < 1.0:
            raise ValueError(f"PipelineConfig.ppo_fresh_fraction={self.ppo_fresh_fraction} must be in [0, 1)")

    moec: MoECConfig = MoECConfig()
    encoder: str = "symbolic"
    chunk: int = 250
    ppo_envs: int = 16
    ppo_updates: int = 8
    ppo_episode_steps: int = 0
    ppo_fresh_fraction: float = 0.5
    ppo_death_penalty: float = 0.0
    ppo_critic_warmup: int = 0
    ppo_novelty_coef: float = 0.0
    ppo_shaping: str = "none"
    ppo_shaping_coef: float = 0.0
    ppo_normalize_advantages: bool = True
    ppo_sil_coef: float = 0.0
    ppo_sil_steps: int = 4
    ppo_starts: str = "spawn"
    ppo_cfail_share: float = 0.0625
    ppo_start_bank: int = 48
    start_quorum: float = 1.0
    ppo_trail_slots: int = 0
    ppo_trail_len: int = 8
    ppo_trail_stride: int = 32

    @property
    def ppo_fresh_starts(self) -> int:
        """How many of the ``ppo_envs`` PPO worlds start from a fresh world of the context (``ppo_starts="spawn"``)."""
        return min(int(round(self.ppo_fresh_fraction * self.ppo_envs)), self.ppo_envs - 1)

    @property
    def ppo_cfail_envs(self) -> int:
        """With ``ppo_starts="subgoal_start"``: the PPO worlds that restart from C_fail every episode."""
        return int(round(self.ppo_cfail_share * self.ppo_envs))

    @property
    def bank_slots(self) -> int:
        """With ``ppo_starts="subgoal_start"``: start states per PPO world (``SubgoalEnv``'s bank ``[N, S]``), so
        the ``ppo_start_bank`` subgoal-start worlds of a head are spread over its bank worlds' first episodes; with
        ``ppo_trail_slots`` that many more come first in each world's row (``starts.trail_layout``)."""
        e_b = self.ppo_envs - self.ppo_cfail_envs
        return (-(-self.ppo_start_bank // e_b) if e_b else 1) + self.ppo_trail_slots

    @property
    def trail_bank(self) -> int:
        """Trail starts kept per head (``ppo_trail_slots`` per bank world; 0: off)."""
        return self.ppo_trail_slots * (self.ppo_envs - self.ppo_cfail_envs)

    @property
    def own_sets(self) -> tuple[str, ...]:
        return OWN_SETS_STARTS if self.ppo_starts == "subgoal_start" else OWN_SETS

    @property
    def start_worlds(self) -> int:
        """Fresh worlds played to the failing subgoal's start per new head (``Pipeline.subgoal_starts``): the
        own-context check's two held-out sets and, unless every PPO world restarts at C_fail, the PPO bank."""
        return 2 * self.own_copies + (self.ppo_start_bank if self.ppo_cfail_envs < self.ppo_envs else 0)
    max_new_experts: int = 8
    bc_samples: int = 256
    consolidate: bool = True
    judge: str = "rule"
    max_routes: int = 8
    clip_render: str = "routed"
    own_copies: int = 16
    # if_better (ours; the paper's policy is insert=always): chosen on one seed of an early preset.  On the default
    # preset at 32 PPO updates neither measures better over twelve seeds (always - if_better: -0.8 points held out,
    # p = 0.60, t over seeds [-3.6, +1.9]; +1.1 re-run), so it stays; docs/experts.md, the insertion policies.
    insert: str = "if_better"
    insert_level: float = 0.0
    fail_capacity: int = 128
    compact_min: int = 0
    own_compact_min: int = 0
    failure: failure_lib.FailureConfig = dataclasses.field(default_factory=failure_lib.FailureConfig)


def _rep(tree, n: int):
    """Every leaf broadcast to a leading axis of ``n``."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), tree)


def context_params(env_params, state):
    """World parameters ``[N]`` whose fresh resets share ``state``'s context: its biome, time of day and
    inventory (a new world, so new terrain, ores and mobs).  ``env_params`` leaves ``[N, ...]``;
    ``state`` one EnvState (no batch axis)."""
    return env_params.replace(
        biome_probs=jnp.broadcast_to(jax.nn.one_hot(state.biome, env_params.biome_probs.shape[-1]),
                                     env_params.biome_probs.shape),
        start_time=jnp.broadcast_to(state.time, env_params.start_time.shape),
        init_inventory=jnp.broadcast_to(state.inventory, env_params.init_inventory.shape))


def fresh_start_args(key, state, env_params, n_fresh: int):
    """The reset arguments of one new expert's ``n_fresh`` fresh PPO worlds: keys ``[n_fresh, 2]`` (from
    ``key``) and ``context_params`` ``[n_fresh]`` of the failing world's ``env_params`` and ``state``."""
    return jax.random.split(key, n_fresh), context_params(_rep(env_params, n_fresh), state)


def assemble_starts(state, env_params, fresh, n: int):
    """(EnvState [n], EnvParams [n]): ``n - n_fresh`` copies of C_fail ``state``, then the ``fresh``
    states ``[n_fresh]`` (None when there are none); the failing world's params repeated."""
    fail = _rep(state, n - (0 if fresh is None else jax.tree.leaves(fresh)[0].shape[0]))
    if fresh is None:
        return fail, _rep(env_params, n)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), fail, fresh), _rep(env_params, n)


def controller_spec(policy: Policy, enc_cfg, cfg: PipelineConfig) -> C.ControllerSpec:
    """The controller a run uses: the backbone's world and network, the run's MoEC config,
    encoder, routing budget and failure thresholds."""
    return C.ControllerSpec(sp=policy.sp, net=policy, moec=cfg.moec, encoder=cfg.encoder, enc_cfg=enc_cfg,
                            max_routes=cfg.max_routes, failure=cfg.failure, fail_capacity=cfg.fail_capacity,
                            clip_render=cfg.clip_render, record_starts=cfg.ppo_starts == "subgoal_start")


class Pipeline:
    """Compiled pieces of MoEC for one world count ``n`` (built once, reused for every
    round, baseline and evaluation of a run)."""

    def __init__(self, policy: Policy, params: dict, encoder_params: PyTree, enc_cfg, cfg: PipelineConfig,
                 n: int, log: Callable[[str], None] = print, mesh=None, replan=None, send_states: bool = False):
        """``mesh``: a ``moec_jax.infra.sharding`` mesh; the world batch of every episode and PPO run is split
        over its devices, parameters and the memory replicated (issue #9).  ``None``: one device.
        ``replan``: the judge's replanner for psi = 0 (``(inventory, equipped, goal, judgement) ->
        plan``; default: the graph planner from the current inventory, ``judge.default_replanner``).
        ``send_states``: pass failure states to the host judge even while the rule judge runs (needed when
        an LLM judge is swapped in for an evaluation, which reads their text description)."""
        self.policy, self.cfg, self.n, self.log, self.mesh = policy, cfg, n, log, mesh
        if mesh is not None:
            sharding.check_divisible(n, mesh)
            sharding.check_divisible(cfg.ppo_envs, mesh, what="ppo_envs")
        self.sp: StaticEnvParams = policy.sp
        m = cfg.moec
        self.spec = controller_spec(policy, enc_cfg, cfg)
        self.cp = C.ControllerParams(backbone=params["backbone"], base_head=params["head"],
                                     encoder=encoder_params)
        self.base_params = params
        self.attribution = AttributionLog()
        self.judge = judge_lib.JudgeCallback(judge_lib.make_judge(cfg.judge), self.sp, log=self.attribution,
                                             replan=replan or judge_lib.default_replanner, send_states=send_states)
        spec, D = self.spec, m.embed_dim
        sp = self.sp
        # World generation is the largest program to compile (about as long as the controller step), and
        # every phase needs fresh worlds: one compiled reset of RESET_CHUNK worlds serves them all.
        self._reset_chunk = jax.jit(jax.vmap(lambda k, p: env_lib.reset(k, p, sp)))
        self._init = jax.jit(lambda st, obs, p, plans, lens: C.carry_from_states(st, obs, p, plans, lens, spec, D))
        self._runs_copies: dict[tuple, Callable] = {}  # (copies V, worlds, trail) -> the controller scan (_run_copies)
        # The subgoal-start episodes' controller with the reverse-curriculum trail (its own compile; None: off).
        self._trail_spec = (dataclasses.replace(spec, trail_len=cfg.ppo_trail_len, trail_stride=cfg.ppo_trail_stride)
                            if cfg.ppo_trail_slots else None)
        self._init_trail = None if self._trail_spec is None else jax.jit(
            lambda st, obs, p, plans, lens: C.carry_from_states(st, obs, p, plans, lens, self._trail_spec, D))
        self._run = self._run_copies(1)  # every plain episode's scan
        self._gate = jax.jit(lambda mem, g, z: growth.growth_gate(mem, g, z, routing.route(mem, g, z, m), m))
        self._init_heads = jax.jit(
            lambda mem, g, z, base: growth.initial_head_params(mem, routing.route(mem, g, z, m), base, m))
        self._grow = jax.jit(lambda mem, g, z, h, step, want: growth.grow_experts(mem, g, z, h, step, want, m))
        self._push = jax.jit(mem_lib.push_episodes)
        self._usage = jax.jit(mem_lib.record_usage)
        self._observe = jax.jit(functools.partial(mem_lib.observe_contexts, window=m.context_window))
        self._consolidate = jax.jit(lambda mem: consolidation.consolidate(mem, m))
        bb = params["backbone"]

        def head_apply(hp, x):
            obs, cond = x
            return policy.apply({"backbone": bb, "head": hp}, obs, cond)[0]

        self._bc = jax.jit(functools.partial(bc_lib.bc_refine, head_apply, epochs=m.bc_epochs, lr=m.bc_lr,
                                             minibatch_size=m.bc_minibatch_size))
        self._trainers: dict[str, tuple] = {}
        self._vinit = self._vchunk = None
        E, F = cfg.ppo_envs, cfg.ppo_fresh_starts
        self._fresh_args = jax.jit(jax.vmap(lambda k, s, p: fresh_start_args(k, s, p, F)))
        self._assemble = jax.jit(jax.vmap(lambda s, p, f: assemble_starts(s, p, f, E)))
        self._own_args_b = self._own_init_b = self._own_step_b = None
        self._measure = None
        self._layout = None  # the last bank layout [B, E, S] (start_states)

    def reset_worlds(self, keys, params):
        """Fresh resets of M worlds: (EnvState [M], TimeStep [M]) for keys ``[M, 2]`` and EnvParams
        ``[M]``, in calls of the pipeline's one compiled reset of ``RESET_CHUNK`` worlds (the last call
        padded with repeats of world 0, dropped).  A world's reset depends on its key and params alone."""
        M = int(np.shape(keys)[0])
        # Host copies: every call then has the same (default) input placement, whatever the caller's
        # arrays were (mesh-sharded failure states, fresh keys), so the reset compiles once.
        keys, params = np.asarray(keys), jax.tree.map(np.asarray, params)
        outs = []
        for i in range(0, M, RESET_CHUNK):
            idx = np.arange(i, i + RESET_CHUNK)
            idx[idx >= M] = 0
            out = self._reset_chunk(keys[idx], jax.tree.map(lambda x: x[idx], params))
            outs.append(jax.tree.map(lambda x: x[:min(RESET_CHUNK, M - i)], out))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *outs) if len(outs) > 1 else outs[0]

    def start_states(self, keys, states, env_params, bank=None):
        """The ``ppo_envs`` start states of B new experts' PPO worlds (issue #17), per context: ``ppo_envs -
        ppo_fresh_starts`` copies of the failure state C_fail (Sec. 3.3, "resumes from the failure point"),
        then ``ppo_fresh_starts`` fresh worlds of its context (``context_params``: the subgoal's start state
        in that context; reset keys split from ``keys[j]``, ``fresh_start_args``).

        With ``bank`` (``ppo_starts="subgoal_start"``; issue #43): ``(EnvState [B, M], i32 [B])`` the subgoal-start
        worlds of each context (``subgoal_starts``) and how many of the M are real; the result is then a bank of
        ``bank_slots`` starts per PPO world, ``ppo_cfail_envs`` worlds on C_fail and the rest on the bank
        (``starts.bank_layout``; a context with an empty bank trains on C_fail alone).  With ``ppo_trail_slots``,
        ``(EnvState [B, M + Mt], i32 [B], i32 [B] real trail starts, i32 [B, Mt] each one's bank entry)``: the Mt
        trail starts follow the M entries and take each bank world's first ``ppo_trail_slots`` slots
        (``starts.trail_layout``).

        Args: keys ``[B, 2]``; C_fail ``states`` EnvState [B]; the failing worlds' EnvParams [B].
        Returns (EnvState [B, ppo_envs] or with a bank [B, ppo_envs, bank_slots], EnvParams [B, ppo_envs])."""
        B, F = int(np.shape(keys)[0]), self.cfg.ppo_fresh_starts
        if bank is not None:
            bank_states, sizes = bank[:2]
            E, S, Fc = self.cfg.ppo_envs, self.cfg.bank_slots, self.cfg.ppo_cfail_envs
            lay = np.stack([starts_lib.bank_layout(E, Fc, S, int(sz)) for sz in np.asarray(sizes)])  # [B, E, S]
            seen = lay
            if len(bank) == 4:  # trail starts after the M subgoal-start entries (starts.trail_layout)
                t_sizes, t_src = np.asarray(bank[2]), np.asarray(bank[3])
                M = int(np.shape(bank_states.pos)[1]) - t_src.shape[1]
                lay = np.stack([starts_lib.trail_layout(lay[j], Fc, self.cfg.ppo_trail_slots, int(t_sizes[j]), M)
                                for j in range(lay.shape[0])])
                # distinct worlds: a trail start is a later state of one of the bank's worlds
                seen = np.stack([np.where(lay[j] >= M, t_src[j][np.clip(lay[j] - M, 0, t_src.shape[1] - 1)], lay[j])
                                 for j in range(lay.shape[0])])
            self._layout = seen
            ix = jnp.asarray(np.maximum(lay, 0))
            cf = jnp.asarray(lay < 0)

            def one(st, bk, ix, cf):
                picked = jax.tree.map(lambda x: x[ix], bk)  # [E, S, ...]
                return jax.tree.map(lambda c, b: jnp.where(cf.reshape(cf.shape + (1,) * (b.ndim - 2)), c, b),
                                    _rep(_rep(st, S), E), picked)

            return jax.vmap(one)(states, bank_states, ix, cf), jax.vmap(lambda p: _rep(p, E))(env_params)
        fresh = None
        if F > 0:
            kf, pf = self._fresh_args(keys, states, env_params)  # [B, F, ...]
            flat = jax.tree.map(lambda x: x.reshape((B * F,) + x.shape[2:]), (kf, pf))
            fresh = jax.tree.map(lambda x: x.reshape((B, F) + x.shape[1:]), self.reset_worlds(*flat)[0])
        if fresh is None:
            return jax.vmap(lambda s, p: assemble_starts(s, p, None, self.cfg.ppo_envs))(states, env_params)
        return self._assemble(states, env_params, fresh)

    def budgets_of(self, states, rows, ppo: bool = True) -> np.ndarray:
        """i64 ``[...]``: the failure budget (App. A.3) of subgoal ``rows [..., 3]`` from each of ``states`` (EnvState
        with the same leading axes): ``failure.subgoal_budget`` at its measure (with ``ppo``, ``ppo_episode_steps``
        instead where set: a PPO episode's cap)."""
        rows = np.asarray(rows)
        lead = rows.shape[:-1]
        if ppo and self.cfg.ppo_episode_steps:
            return np.full(lead, self.cfg.ppo_episode_steps, np.int64)
        if self._measure is None:
            self._measure = jax.jit(jax.vmap(task_lib.subgoal_measure))
        flat = jax.tree.map(lambda x: jnp.asarray(x).reshape((-1,) + x.shape[len(lead):]), states)
        meas = np.asarray(self._measure(flat, jnp.asarray(rows.reshape(-1, 3), jnp.int32)))
        return np.array([failure_lib.subgoal_budget(self.cfg.failure, r, int(m))
                         for r, m in zip(rows.reshape(-1, 3), meas)], np.int64).reshape(lead)

    def subgoal_starts(self, key, worlds: Worlds, world_ids, rows, memory, per_context: int, progress=None) -> dict:
        """Fresh worlds of each failing world's task and context, played to the failing subgoal's start (issue #43).

        For context j (``world_ids[j]``: its world in ``worlds``, ``rows[j]`` its subgoal row), ``per_context``
        new worlds with that world's EnvParams and plan (new reset keys, so new terrain, ores and mobs; the same
        biome distribution, start time, inventory and rates) play episodes of the current controller
        (``memory``; nothing is learnt) in batches of the pipeline's n worlds, each until ``start_quorum`` of the batch
        has routed its first subgoal equal to its row or is done; each world is snapshot at that routing step
        (``ControllerCarry.start_state``, where its key was taken).  The judge's verdicts of these episodes are
        not logged (they are not the run's).  progress: called with 1 after each batch, or None.

        With ``ppo_trail_slots`` (the trail controller, ``ControllerSpec.trail_len`` K) each world plays on until
        its subgoal's segment after the start has ended (done, a failure on it, or the episode's end; the quorum
        then counts ended segments), keeping its trail.

        -> {"states": EnvState [T], "reached": bool [T], "z": f32 [T, D], "context": i32 [T], "step": i32 [T],
        "episodes": batches played, "env_steps": their steps, "world_hash": [T] each world's
        ``starts.world_hashes`` at its reset, "trail": None, or with the trail {"states": EnvState
        [T, K] the ring, "at": i32 [T, K] each entry's step (-1: empty), "ok": bool [T] the subgoal was done after
        the start, "end": i32 [T] the step the segment ended at (done, failed or the episode over; -1: still open)}}, T = len(world_ids) * per_context (a world that
        died or ran out of steps before the subgoal has ``reached`` False and a zero state)."""
        if not self.spec.record_starts:
            raise ValueError("subgoal_starts needs ppo_starts='subgoal_start' (the controller records subgoal starts)")
        world_ids, rows = np.asarray(world_ids, np.int64), np.asarray(rows, np.int32)
        ctx = np.repeat(np.arange(world_ids.size), per_context)
        T = ctx.size
        marks = (len(self.attribution.entries), len(self.judge.records), self.judge.stage)
        parts, env_steps, hashes = [], 0, []
        plans, lens = np.asarray(worlds.plans), np.asarray(worlds.plan_lens)
        for b, i0 in enumerate(range(0, T, self.n)):
            sel = np.minimum(np.arange(i0, i0 + self.n), T - 1)  # the last batch padded with its last world
            w = world_ids[ctx[sel]]
            wb = Worlds([worlds.names[i] for i in w], jax.tree.map(lambda x: np.asarray(x)[w], worlds.params),
                        jnp.asarray(plans[w]), jnp.asarray(lens[w]),
                        None if worlds.contexts is None else [worlds.contexts[i] for i in w])
            res = self.episode(jax.random.fold_in(key, b), wb, memory, start_want=rows[ctx[sel]],
                               stage="subgoal starts")
            if progress is not None:
                progress(1)
            k = min(self.n, T - i0)
            c = res.carry
            part = (c.start_state, c.start_at, c.start_z)
            if c.trail_state is not None:
                part += (c.trail_state, c.trail_at, c.seg_ok, c.seg_end)
            parts.append(jax.device_get(jax.tree.map(lambda x: x[:k], part)))
            hashes += res.world_hash[:k]
            env_steps += int(np.asarray(c.steps)[:k].sum())
        del self.attribution.entries[marks[0]:]
        del self.judge.records[marks[1]:]
        self.judge.stage = marks[2]
        cat = jax.tree.map(lambda *xs: np.concatenate(xs), *parts) if len(parts) > 1 else parts[0]
        states, at, z = cat[:3]
        out = {"states": states, "reached": np.asarray(at) >= 0, "z": np.asarray(z), "context": ctx,
               "step": np.asarray(at), "episodes": len(parts), "env_steps": env_steps, "trail": None,
               "world_hash": hashes}
        if len(cat) > 3:
            t_states, t_at, ok, end = cat[3:]
            out["trail"] = {"states": t_states, "at": np.asarray(t_at), "ok": np.asarray(ok) & out["reached"],
                            "end": np.asarray(end)}
        return out

    def reset_attribution(self) -> None:
        """Forget the judge verdicts logged so far (a cached pipeline reused for a new run)."""
        self.attribution.entries.clear()

    # ---- memory
    def empty_memory(self) -> mem_lib.ExpertMemory:
        m = self.cfg.moec
        return mem_lib.create_memory(m.capacity, self.base_params["head"], m.embed_dim, m.history_len)

    # ---- one controller episode
    def _run_copies(self, copies: int, worlds: int = 0, trail: bool = False) -> Callable:
        """The jitted controller scan of ``copies`` x n worlds (``ControllerSpec.copies``), or with ``worlds > 0``
        of a compacted batch of an episode's ``worlds`` worlds (``ControllerSpec.worlds``; one compile per batch
        size); with ``trail`` the subgoal-start episodes' scan that also keeps each world's trail
        (``ControllerSpec.trail_len``, ``ppo_trail_slots``); built once per (copies, worlds, trail)."""
        if (copies, worlds, trail) not in self._runs_copies:
            spec = dataclasses.replace(self._trail_spec if trail else self.spec, copies=copies, worlds=worlds)
            chunk, judge = self.cfg.chunk, self.judge
            self._runs_copies[copies, worlds, trail] = jax.jit(
                lambda k, c, p, cp, mem: C.run(k, c, p, cp, mem, spec, chunk, judge=judge))
        return self._runs_copies[copies, worlds, trail]

    def episode(self, key, worlds: Worlds, memory, cp: C.ControllerParams | None = None, progress=None,
                stage: str | None = None, on_trace=None, masks=None, compact_min: int | None = None,
                start_want=None) -> EpisodeResult:
        """Run ``worlds`` from fresh resets (keys from ``key``) until all are done or the longest
        step limit passes.  Nothing is learnt here; ``memory`` is only read.  ``on_trace(trace)``
        sees every chunk's controller trace (host arrays ``[chunk, N]``, ``controller.step``).

        masks: optional bool ``[V, K]``: V variants of ``memory`` that differ only in which slots are
        live (Table 2's expert groups, Fig. 3's sizes, the base controller as the empty mask), played in
        one scan of V copies of the worlds (``ControllerSpec.copies``: the same resets, action noise and
        env keys for every copy).  The result then has ``V x n`` rows, copy v's in ``result.copy(v, V)``;
        ``progress`` counts scan steps, up to the horizon, as without copies.

        With ``compact_min > 0`` (None: ``cfg.compact_min``; plain episodes, not copies), each chunk runs
        only as many rows as ``compaction.batch_sizes`` needs for the worlds still playing; the result equals
        the full batch's (every world draws its own noise and keys; tested bitwise on XLA's CPU backend), but
        for the final ``carry.state`` of a world that left the batch: it is its state when it left, where the
        full batch steps ended worlds on to the horizon.  ``result.rows`` lists each chunk's batch size.

        start_want: i32 ``[n, 3]``, each world's subgoal row whose start to snapshot (``ControllerCarry.start_state``;
        needs ``ppo_starts="subgoal_start"``); the episode then ends once a ``cfg.start_quorum`` share of its worlds
        has reached it or is done (1.0: every world)."""
        if worlds.n != self.n:
            raise ValueError(f"this pipeline was built for {self.n} worlds, got {worlds.n}")
        cp = cp or self.cp
        V = 1
        if masks is not None:
            masks = np.asarray(masks, bool)
            if masks.ndim != 2 or masks.shape[1] != memory.capacity or masks.shape[0] < 1:
                raise ValueError(f"masks must be bool [V >= 1, K = {memory.capacity}], got shape {masks.shape}")
            V = masks.shape[0]
        k_reset, k_run = jax.random.split(key)
        state, ts = self.reset_worlds(jax.random.split(k_reset, self.n), worlds.params)
        hashes = starts_lib.world_hashes(jax.device_get(state.blocks)) * V  # every copy plays the same worlds
        env_params, plans, plan_lens = worlds.params, worlds.plans, worlds.plan_lens
        if masks is not None:  # V copies of every world, in copy-major order
            state, ts, env_params, plans, plan_lens = jax.tree.map(
                lambda x: jnp.concatenate([jnp.asarray(x)] * V), (state, ts, env_params, plans, plan_lens))
        trail = start_want is not None and self._trail_spec is not None
        carry = (self._init_trail if trail else self._init)(state, ts.observation, env_params, plans, plan_lens)
        if masks is not None:
            carry = carry.replace(slot_mask=jnp.asarray(np.repeat(masks, self.n, axis=0)))
        stop = None
        if start_want is not None:
            if carry.start_want is None or masks is not None:
                raise ValueError("start_want needs ppo_starts='subgoal_start' and a plain episode (no masks)")
            carry = carry.replace(start_want=jnp.asarray(start_want, jnp.int32).reshape(self.n, 3))
            # over the whole batch (compaction may have dropped ended worlds from c): reached or ended
            # with a trail: until the subgoal's segment after the start has ended (or the episode)
            reached_all = np.zeros(self.n, bool)
            stop = lambda c: bool((reached_all | done_all).mean() >= self.cfg.start_quorum)  # noqa: E731
        run = self._run_copies(V, 0, trail)
        n_all = V * self.n
        if self.mesh is not None:
            env_params = sharding.shard_worlds(env_params, self.mesh)
            memory, cp = sharding.replicate((memory, cp), self.mesh)
        horizon = int(np.max(np.asarray(worlds.params.max_steps)))
        seg = SegmentTracker(n_all)
        tail = deaths.LastSteps(n_all)
        usage = np.zeros((n_all, memory.capacity + 2), np.int64)
        self.judge.stage = stage
        sizes = (n_all,)
        compact_min = self.cfg.compact_min if compact_min is None else compact_min
        if compact_min and masks is None and self.spec.policy == "heads":
            if compact_min < self.cfg.max_routes:
                raise ValueError(f"compact_min={compact_min} must be 0 (off) or >= max_routes={self.cfg.max_routes}")
            sizes = compaction.batch_sizes(n_all, compact_min, 1 if self.mesh is None else self.mesh.size)
        rows = []  # each chunk's batch size
        part = {"ids": None, "full": None, "params": None, "marks": (0, 0)}  # the compacted batch, when there is one
        succ_all, done_all = np.zeros(n_all, bool), np.zeros(n_all, bool)

        def compact(c):
            """The carry of the still-playing worlds in the smallest batch that holds them (or ``c``)."""
            done = np.asarray(c.done)
            size = compaction.target_size(sizes, int((~done).sum()))
            if size >= done.shape[0]:
                return c
            host = jax.device_get(c)
            if part["full"] is None:  # writable host copies of every world's rows
                part["full"] = jax.tree.map(np.array, compaction.per_world(host))
            else:
                compaction.scatter(part["full"], part["ids"], compaction.per_world(host))
            keep = compaction.keep_rows(done, size)
            ids = keep if part["ids"] is None else part["ids"][keep]
            part["ids"] = ids.astype(np.int32)
            part["params"] = jax.tree.map(lambda x: np.asarray(x)[ids], worlds.params)
            if self.mesh is not None:
                part["params"] = sharding.shard_worlds(part["params"], self.mesh)
            return host.replace(**compaction.gather(part["full"], ids), world=part["ids"])

        def step_chunk(k, c):  # the same input shardings every call: one compile per batch size
            if len(sizes) > 1:
                c = compact(c)
                part["marks"] = (len(self.attribution.entries), len(self.judge.records))
            rows.append(n_all if part["ids"] is None else len(part["ids"]))
            if part["ids"] is None:
                return run(k, self._place(c), env_params, cp, memory)
            return self._run_copies(1, n_all, trail)(k, self._place(c), part["params"], cp, memory)

        def on_chunk(c, trace):
            nonlocal usage
            trace = jax.device_get(trace)
            ids = part["ids"]
            if ids is None:
                succ_all[:], done_all[:] = np.asarray(c.success), np.asarray(c.done)
                if stop is not None:
                    reached_all[:] = np.asarray(c.seg_over if trail else c.start_at >= 0)
            else:  # back to the full batch's rows: the trace, the outcomes, the judge's world indices
                trace = compaction.widen(trace, ids, n_all)
                succ_all[ids], done_all[ids] = np.asarray(c.success), np.asarray(c.done)
                if stop is not None:
                    reached_all[ids] = np.asarray(c.seg_over if trail else c.start_at >= 0)
                a0, r0 = part["marks"]
                log = self.attribution.entries
                log[a0:] = [dataclasses.replace(e, world=int(ids[e.world])) for e in log[a0:]]
                for rec in self.judge.records[r0:]:
                    rec.world = int(ids[rec.world])
            seg.feed(trace, succ_all, done_all)
            tail.feed(trace)
            usage += C.expert_usage(trace, memory.capacity)
            if on_trace is not None:
                on_trace(trace)

        # The one evaluation loop's host driver (moec_jax.rl.rollout), with the controller scan as the chunk.
        carry = run_episodes(step_chunk, carry, k_run, horizon, self.cfg.chunk, progress=progress, on_chunk=on_chunk,
                             stop=stop)
        if part["ids"] is not None:  # every world's final rows, the episode's fields from the last batch
            full = part["full"]
            compaction.scatter(full, part["ids"], compaction.per_world(jax.device_get(carry)))
            carry = carry.replace(**full, world=None)
        steps = np.asarray(carry.steps)
        return EpisodeResult(success=np.asarray(carry.success), steps=steps, ret=np.asarray(carry.ret), failures=np.asarray(carry.failures),
                             planning=np.asarray(carry.planning), control=np.asarray(carry.control), usage=usage,
                             expert_episodes=seg.finish(), env_steps=int(steps.sum()), carry=carry,
                             expert_worlds=seg.worlds, rows=rows, last=tail.rows(), world_hash=hashes)

    def _place(self, carry: C.ControllerCarry) -> C.ControllerCarry:
        """Worlds split over the mesh; the per-slot context sums (leading axis K) and the failure
        buffer (leading axis C) replicated."""
        if self.mesh is None:
            return carry
        rep = C.EPISODE_FIELDS
        kept = sharding.replicate({f: getattr(carry, f) for f in rep}, self.mesh)
        carry = sharding.shard_worlds(carry.replace(**{f: None for f in rep}), self.mesh)
        return carry.replace(**kept)

    # ---- stats (App. A.1) and context keys (Eq. 23) from an episode
    def push_outcomes(self, memory, outcomes: list[tuple[int, bool]]):
        """Push expert-episode outcomes ``[(slot, success)]`` into the FIFOs (App. A.1), return =
        Eq. 13's sparse reward (1 on success); in fixed batches of 64 (one compiled shape)."""
        B = 64
        for i in range(0, len(outcomes), B):
            part = outcomes[i:i + B]
            slots, succ, mask = np.zeros(B, np.int32), np.zeros(B, np.float32), np.arange(B) < len(part)
            slots[:len(part)] = [s for s, _ in part]
            succ[:len(part)] = [float(ok) for _, ok in part]
            memory = self._push(memory, jnp.asarray(slots), jnp.asarray(succ), jnp.asarray(succ), jnp.asarray(mask))
        return memory

    def update_stats(self, memory, result: EpisodeResult):
        """Every expert's stats from its episodes, its z_bar from the contexts it was routed in, and
        its usage (eviction's tie-break) from the routing decisions counted inside the scan.

        The n contexts an expert was routed in during one episode are folded into z_bar as n
        observations of their mean (``observe_context`` with ``count=n``): exact while z_bar is still
        the cumulative mean of its first K_o contexts, and their order within the episode lost after
        that.  (Until this was fixed they were folded as one observation, so after one round z_bar was
        half the creation key, whatever the expert had been routed in: no two experts' z_bar could
        come close enough to merge, issue #17.)"""
        memory = self.push_outcomes(memory, result.expert_episodes)
        n = np.asarray(result.carry.slot_z_n)
        z = np.asarray(result.carry.slot_z_sum) / np.maximum(n, 1)[:, None]
        memory = self._observe(memory, jnp.arange(memory.capacity, dtype=jnp.int32), jnp.asarray(z),
                               mask=jnp.asarray(n > 0), counts=jnp.asarray(n, jnp.int32))
        return self._usage(memory, jnp.arange(memory.capacity, dtype=jnp.int32), result.carry.slot_z_n)

    # ---- PPO trainers (head-only for experts, full for the monolithic baseline)
    def trainer(self, mode: str):
        """``[ppo, init, update_chunk]`` of PPO in ``mode`` (built and jitted once per mode; head-only PPO
        keeps ``bc_samples`` transitions of its latest rollout, ``RunnerState.sample``)."""
        if mode not in self._trainers:
            c = self.cfg
            pc = PPOConfig.from_moec(c.moec, num_envs=c.ppo_envs, mode=mode, reset_to="initial",
                                     updates_per_chunk=ppo_chunk(c.ppo_updates), total_updates=c.ppo_updates,
                                     sample_size=c.bc_samples if mode == "head_only" else 0,
                                     episode_steps=c.ppo_episode_steps or 1500, death_penalty=c.ppo_death_penalty,
                                     critic_warmup=c.ppo_critic_warmup if mode == "head_only" else 0,
                                     novelty_coef=c.ppo_novelty_coef if mode == "head_only" else 0.0,
                                     shaping=c.ppo_shaping if mode == "head_only" else "none",
                                     shaping_coef=c.ppo_shaping_coef if mode == "head_only" else 0.0,
                                     normalize_advantages=c.ppo_normalize_advantages,
                                     sil_coef=c.ppo_sil_coef if mode == "head_only" else 0.0,
                                     sil_steps=c.ppo_sil_steps)
            ppo = dataclasses.replace(make_train(pc, self.sp, policy=self.policy), mesh=self.mesh)
            self._trainers[mode] = [ppo, jax.jit(ppo.init), None]
        return self._trainers[mode]

    def _metrics(self, m, limit: int) -> dict:
        """An expert's PPO metrics (``UpdateMetrics`` leaves ``[U]``, host): the last update's scalars,
        totals, and the per-update learning curve (success rate and finished episodes)."""
        last = {f: float(np.asarray(getattr(m, f))[-1]) for f in m.__dataclass_fields__}
        eps, sr = np.asarray(m.episodes), np.asarray(m.success_rate)
        last["episodes_total"] = float(eps.sum())
        last["episode_cap"] = int(limit)
        last["success_total"] = float((sr * eps).sum())
        last["curve"] = {"success_rate": [round(float(x), 4) for x in sr], "episodes": [int(x) for x in eps],
                         "entropy": [round(float(x), 4) for x in np.asarray(m.entropy)]}
        return last

    def train_head(self, key, mode: str, params: dict, state, env_params, row, progress=None, bank=None):
        """PPO (``mode``) for one saved failure ``state`` (EnvState, no batch axis) on subgoal ``row [3]``:
        ``ppo_envs`` worlds from ``start_states`` (C_fail copies and fresh worlds of its context).
        progress: called with the updates done after each jitted chunk (or None); bank: (EnvState [M], real count)
        of subgoal-start worlds (``start_states``) or None.
        -> (params, metrics dict (``_metrics``), BC sample of the trained head's trajectories or None)."""
        trainer = self.trainer(mode)
        ppo, init, chunk = trainer
        E = self.cfg.ppo_envs
        k_init, _, k_start = jax.random.split(key, 3)
        one = lambda t: jax.tree.map(lambda x: jnp.asarray(x)[None], t)  # noqa: E731
        st1, p1 = self.start_states(one(k_start), one(state), one(env_params), bank=None if bank is None else one(bank))
        limits = self._start_limits(st1, np.asarray(row)[None], 1)[0]
        limit = int(np.max(limits))
        states, p_rep = jax.tree.map(lambda x: x[0], (st1, p1))
        runner = init(k_init, params, p_rep, jnp.broadcast_to(jnp.asarray(row, jnp.int32), (E, 3)),
                      initial_states=states, limits=jnp.asarray(limits, jnp.int32))
        if self.mesh is not None:
            runner = sharding.shard_runner(runner, self.mesh)
        if chunk is None:  # compiled once per mode, with the runner's shardings when sharded
            chunk = trainer[2] = (sharding.jit_update_chunk(ppo, runner, self.mesh) if self.mesh is not None
                                  else jax.jit(ppo.update_chunk))
        runner, m = _chunked(chunk, runner, self.cfg.ppo_updates, progress)
        metrics = self._metrics(m, limit)
        if int(runner.nonfinite_at) >= 0:
            self.log(f"[adapt] PPO produced a non-finite loss at update {int(runner.nonfinite_at)}; "
                     "the parameters from before it are kept")
        # the expert's own trajectories (its last PPO rollout), for BC refinement after a merge
        sample = _bc_sample(runner.sample) if runner.sample is not None else None
        return runner.params, metrics, sample

    def train_mono(self, key, params: dict, states, env_params, rows, n: int, progress=None, bank=None):
        """The monolithic baseline's full-parameter PPO on one round's failure contexts, all at once: one
        shared policy on ``B x ppo_envs`` worlds (B = ``max_new_experts``; context j's worlds are
        ``start_states`` of it, as its expert's; with n < B real contexts they repeat in turn), for
        ``round(ppo_updates * n / B)`` updates, so it takes as many environment steps as the n experts
        (the same adaptation budget).  Its weights carry over from round to round (continual).

        Args as ``train_heads`` (states / env_params / rows ``[B]``; only the first n are read) and
        ``params`` the shared policy's {"backbone", "head"}; progress: called with 1 after each update,
        or None.  -> (params, metrics)."""
        B, E = int(np.shape(rows)[0]), self.cfg.ppo_envs
        if "mono" not in self._trainers:
            pc = PPOConfig.from_moec(self.cfg.moec, num_envs=B * E, mode="full", reset_to="initial",
                                     updates_per_chunk=1, total_updates=1,
                                     episode_steps=self.cfg.ppo_episode_steps or 1500,
                                     death_penalty=self.cfg.ppo_death_penalty)
            ppo = dataclasses.replace(make_train(pc, self.sp, policy=self.policy), mesh=self.mesh)
            self._trainers["mono"] = [ppo, jax.jit(ppo.init), None]
        trainer = self._trainers["mono"]
        ppo, init = trainer[0], trainer[1]
        take = lambda t, j: jax.tree.map(lambda x: x[j], t)  # noqa: E731
        ctx = np.arange(B) % n
        k_init, k_start = jax.random.split(key)
        st_b, p_b = self.start_states(jax.random.split(k_start, B), take(states, ctx), take(env_params, ctx),
                                      bank=None if bank is None else take(bank, ctx))
        flat = lambda t: jax.tree.map(lambda x: x.reshape((B * E,) + x.shape[2:]), t)  # noqa: E731
        limits = self._start_limits(st_b, np.asarray(rows)[ctx], B).reshape((B * E,) + tuple(st_b.pos.shape[2:-1]))
        row_flat = np.repeat(np.asarray(rows)[ctx], E, axis=0)
        runner = init(k_init, params, flat(p_b), jnp.asarray(row_flat, jnp.int32), initial_states=flat(st_b),
                      limits=jnp.asarray(limits, jnp.int32))
        if self.mesh is not None:
            runner = sharding.shard_runner(runner, self.mesh)
        if trainer[2] is None:
            trainer[2] = (sharding.jit_update_chunk(ppo, runner, self.mesh) if self.mesh is not None
                          else jax.jit(ppo.update_chunk))
        updates = self.mono_updates(n, B)
        runner, m = _chunked(trainer[2], runner, updates, progress)
        if int(runner.nonfinite_at) >= 0:
            self.log(f"[adapt] the monolithic PPO produced a non-finite loss at update {int(runner.nonfinite_at)}; "
                     "the parameters from before it are kept")
        out = self._metrics(m, int(limits.max()))
        out.update(updates=updates, env_steps=updates * B * E * self.cfg.moec.rollout_len, contexts=n)
        return runner.params, out

    def mono_updates(self, n: int, B: int) -> int:
        """The monolithic baseline's PPO updates for n of B contexts (``train_mono``: n experts' budget)."""
        return max(1, int(round(self.cfg.ppo_updates * n / B)))

    def train_heads(self, keys, heads, states, env_params, rows, n: int, progress=None, bank=None):
        """Head-only PPO of up to B new experts at once, vmapped over their stacked heads (issue #18):
        the same program per head as ``train_head`` (same keys -> the same result up to float reduction
        order; tested), one compile for B.

        Args: keys [B, 2]; heads: stacked head params, leaves [B, ...]; states EnvState [B] (C_fail of
        each); env_params EnvParams [B]; rows i32 [B, 3]; n: how many of the B rows are real (the rest
        only pad to a fixed B, one compiled shape; their results are dropped); progress: called with
        the head-updates done (of ``n * ppo_updates``) after each jitted chunk, or None; bank: the subgoal-start
        worlds of each context (``start_states``), or None.
        Returns a list of n (head params, metrics, BC sample).  With a mesh of several devices, one
        ``train_head`` after another (the sharded trainer)."""
        bb = self.base_params["backbone"]
        take = lambda t, j: jax.tree.map(lambda x: x[j], t)  # noqa: E731
        if self.mesh is not None and sharding.num_world_shards(self.mesh) > 1:
            out = []
            for j in range(n):
                p, mt, smp = self.train_head(keys[j], "head_only", {"backbone": bb, "head": take(heads, j)},
                                             take(states, j), take(env_params, j), np.asarray(rows[j]),
                                             progress=progress, bank=None if bank is None else take(bank, j))
                out.append((p["head"], mt, smp))
            return out
        runners, limits = self.expert_runners(keys, heads, states, env_params, rows, n, bank=bank)
        runners, m = self.advance_experts(runners, None if progress is None else (lambda k: progress(k * n)))
        return self.finish_experts(runners, m, keys, limits, n)

    def expert_runners(self, keys, heads, states, env_params, rows, n: int, bank=None):
        """The stacked PPO runners of B new experts (``train_heads``' arguments) and their episode caps
        (``[B, ppo_envs]``, or ``[B, ppo_envs, bank_slots]`` with a ``bank``, ``start_states``).  Padding rows get
        ``PAD_EPISODE_CAP``: a row that never truncates.  Truncation of any
        world of any row runs the truncation bootstrap (the backbone on the final observations) for
        all rows (``ppo.PPO._final_values``); with a cap of 1 the padding rows truncated on every step,
        and an update with 2 padding rows of 8 took 1.2x as long (``benchmarks.expert_ppo --real``).
        Real rows' results do not depend on it (``test_padding_rows_do_not_change_the_real_experts``)."""
        E = self.cfg.ppo_envs
        if self._vinit is None:
            # one device: no sharding constraints inside the vmapped program
            ppo = dataclasses.replace(self.trainer("head_only")[0], mesh=None)
            bb = self.base_params["backbone"]

            def init_one(k, head, st, p_rep, row, limit):
                k_init = jax.random.split(k, 3)[0]
                return ppo.init(k_init, {"backbone": bb, "head": head}, p_rep, jnp.broadcast_to(row, (E, 3)),
                                initial_states=st, limits=limit)

            self._vinit = jax.jit(jax.vmap(init_one))
            self._vchunk = jax.jit(jax.vmap(ppo.update_chunk))
        B = int(np.shape(rows)[0])
        k_start = jax.vmap(lambda k: jax.random.split(k, 3)[2])(keys)
        st, p_rep = self.start_states(k_start, states, env_params, bank=bank)
        limits = self._start_limits(st, rows, n)
        runners = self._vinit(keys, heads, st, p_rep, jnp.asarray(rows, jnp.int32), jnp.asarray(limits, jnp.int32))
        return runners, limits

    def _start_limits(self, st, rows, n: int) -> np.ndarray:
        """i64 episode caps of start states ``st`` ([B, E] or [B, E, S]) on subgoals ``rows [B, 3]``; padding
        rows (``j >= n``) ``PAD_EPISODE_CAP``."""
        lead = tuple(st.pos.shape[:-1])  # pos is [..., 3]
        rows = np.asarray(rows)
        r = np.broadcast_to(rows.reshape((rows.shape[0],) + (1,) * (len(lead) - 1) + (3,)), lead + (3,))
        out = np.full(lead, PAD_EPISODE_CAP, np.int64)
        if n:
            out[:n] = self.budgets_of(jax.tree.map(lambda x: x[:n], st), r[:n])
        return out

    def advance_experts(self, runners, progress=None):
        """``ppo_updates`` more PPO updates of every stacked runner (vmapped scans of ``ppo_chunk``
        updates; progress: called with the updates done after each, or None).
        -> (runners, UpdateMetrics leaves [B, ppo_updates], host)."""
        return _chunked(self._vchunk, runners, self.cfg.ppo_updates, progress, axis=1)

    def finish_experts(self, runners, m, keys, limits, n: int):
        """-> n (head params, metrics, BC sample) from trained runners (``train_heads``' result)."""
        take = lambda t, j: jax.tree.map(lambda x: x[j], t)  # noqa: E731
        bad = np.asarray(runners.nonfinite_at)
        out = []
        for j in range(n):
            if bad[j] >= 0:
                self.log(f"[adapt] PPO of new expert {j} produced a non-finite loss at update {int(bad[j])}; "
                         "the parameters from before it are kept")
            sample = _bc_sample(take(runners.sample, j))
            metrics = self._metrics(take(m, j), int(np.max(limits[j])))
            if runners.env.draws is not None and self._layout is not None:  # the distinct worlds its episodes began in
                metrics["distinct_starts"] = starts_lib.distinct_seen(self._layout[j], np.asarray(runners.env.draws[j]))
            out.append((take(runners.params["head"], j), metrics, sample))
        return out

    # ---- the own-context check of a new head (issue #17)
    def own_context(self, key, heads: dict, state, env_params, row, sets=None, starts=None) -> dict:
        """``own_contexts`` for one failure context: ``heads`` name -> head params (no stacking axis),
        ``state`` / ``env_params`` without a batch axis, ``row [3]``, ``starts`` EnvState [2, own_copies] or None.
        -> {set: {head name: success rate}} plus ``budget``, ``outcomes``, ``deaths`` and ``died`` (``own_contexts``)."""
        one = lambda t: jax.tree.map(lambda x: jnp.asarray(x)[None], t)  # noqa: E731
        return self.own_contexts(jnp.asarray(key)[None], {h: one(p) for h, p in heads.items()}, one(state),
                                 one(env_params), np.asarray(row)[None], 1, sets=sets,
                                 starts=None if starts is None else one(starts))[0]

    def own_budgets(self, states, rows, n: int) -> np.ndarray:
        """i64 [B]: each own-context copy's step budget, the subgoal ``rows[j]``'s failure budget from
        ``states[j]`` (0 for the B - n padding rows).  The check runs ``ceil(max / OWN_CHUNK)`` calls at most."""
        take = lambda t, j: jax.tree.map(lambda x: x[j], t)  # noqa: E731
        return np.array([failure_lib.subgoal_budget(self.cfg.failure, np.asarray(rows[j]), int(
            task_lib.subgoal_measure(take(states, j), jnp.asarray(rows[j], jnp.int32)))) if j < n else 0
                         for j in range(int(np.shape(rows)[0]))], np.int64)

    def own_contexts(self, keys, heads: dict, states, env_params, rows, n: int, sets=None,
                     progress=None, starts=None) -> list[dict]:
        """Success of each head on held-out copies of its own failure context, for B contexts in one
        batched rollout.  Per context j (``states[j]``: C_fail; ``keys[j]``): ``own_copies`` copies of
        C_fail under fresh keys, twice (``decide`` and ``report``: disjoint key sets, so a decision taken
        on one does not select the other), and ``own_copies`` fresh worlds of the same context, twice
        (``fresh``, reported, and ``decide_fresh``, for the decision: the world's biome, time of day and
        inventory, a new world).  Each copy runs subgoal
        ``rows[j]`` until it holds or the subgoal's failure budget from there runs out (a death is a
        failure).  Every head of context j meets the same copies under the same per-world keys (common
        random numbers: the paired difference is not diluted by independent noise).

        Args: keys [B, 2]; heads: name -> stacked head params, leaves [B, ...] (head h of context j
        is ``heads[h][j]``); states EnvState [B]; env_params EnvParams [B]; rows i32 [B, 3]; n: the
        real contexts (the rest pad to a fixed B; not run past step 0); progress: called with the steps
        run (``OWN_CHUNK`` per call, up to ``own_budgets(...).max()``), or None.  With ``cfg.own_compact_min``
        the decided copies leave the batch between calls (a copy's outcome is fixed once it is decided, and its
        actions and world noise come from its own key and step index, so the outcomes do not change: bitwise on
        the CPU backend, tested).  Returns n dicts
        {set: {head name: success rate}, "budget": int, "outcomes": {set: {head name: [bool] per copy]}},
        "deaths": {set: {head name: death rate}}, "died": {set: {head name: [bool] per copy]}}}: a copy died if
        the agent's health reached 0 within the budget without the subgoal (what the success rate alone cannot
        tell from running out of budget; a head that trades safety for speed shows here).

        With ``ppo_starts="subgoal_start"`` (issue #43) the two fresh sets are ``start`` (reported) and
        ``decide_start`` (the decision): ``starts`` EnvState ``[B, 2, own_copies]`` (start, decide_start), held-out
        worlds of the context played to the subgoal's start (``subgoal_starts``; disjoint from the PPO bank), each
        run on the failing world's own params for the subgoal's failure budget from its own start."""
        names = list(heads)
        own_sets = self.cfg.own_sets
        sets = own_sets if sets is None else sets
        use_starts = self.cfg.ppo_starts == "subgoal_start"
        if use_starts and starts is None:
            raise ValueError("ppo_starts='subgoal_start': own_contexts needs the held-out subgoal-start worlds (starts)")
        B, E, S, H = int(np.shape(rows)[0]), self.cfg.own_copies, len(own_sets), len(names)
        budgets = self.own_budgets(states, rows, n)
        per_copy = np.broadcast_to(budgets[:, None, None], (B, S, E)).copy()
        if use_starts:
            rows_b = np.broadcast_to(np.asarray(rows)[:, None, None], (B, 2, E, 3))
            per_copy[:n, 2:] = self.budgets_of(jax.tree.map(lambda x: x[:n], starts), rows_b[:n], ppo=False)
        key_sh = (B, S, H, E)
        if self._own_init_b is None:
            sp_ = self.sp

            def args_one(k, state, p):  # -> reset keys [2, E] and params [E] of the two fresh sets
                k_sets = jax.random.split(k, S)  # decide, report, fresh, decide_fresh
                fresh_k = jnp.stack([jax.random.split(jax.random.fold_in(k_sets[i], 1), E) for i in (2, 3)])
                return fresh_k, context_params(_rep(p, E), state)

            def init_one(k, state, p, fresh):  # -> per (set, copy): start state, params, key
                k_sets = jax.random.split(k, S)
                p_rep = _rep(p, E)
                fresh_p = p_rep if use_starts else context_params(p_rep, state)
                st = jax.tree.map(lambda c, f: jnp.stack([c, c, f[0], f[1]]), _rep(state, E), fresh)
                pp = jax.tree.map(lambda a, f: jnp.stack([a, a, f, f]), p_rep, fresh_p)
                wk = jax.vmap(lambda kk: jax.random.split(kk, E))(k_sets)
                return st, pp, wk

            def init(ks, sts, ps, rws, hs, fresh):  # shapes from the arguments: one trace per (B, heads)
                B, H = rws.shape[0], len(hs)
                st, pp, wk = jax.vmap(init_one)(ks, sts, ps, fresh)  # leaves [B, S, E, ...]
                over_h = lambda t: jax.tree.map(  # noqa: E731
                    lambda x: jnp.broadcast_to(x[:, :, None], x.shape[:2] + (H,) + x.shape[2:]).reshape((-1,) + x.shape[3:]), t)
                st, pp, wk = over_h(st), over_h(pp), over_h(wk)
                r = jnp.broadcast_to(rws[:, None, None, None], (B, S, H, E, 3)).reshape(-1, 3)
                # Heads stacked [B * H] (head h of context j at j * H + h); world (j, s, h, e) acts with
                # head j * H + h, so no head is copied per world.
                heads_k = jax.tree.map(lambda *xs: jnp.stack(xs, 1).reshape((B * H,) + xs[0].shape[1:]), *hs)
                index = jnp.broadcast_to((jnp.arange(B)[:, None] * H + jnp.arange(H)[None])[:, None, :, None],
                                         (B, S, H, E)).reshape(-1).astype(jnp.int32)
                c0 = rollout_lib.rollout_init(st, subgoal_env.observe_states(st, pp, sp_), r)
                return c0, pp, wk, r, {"heads": heads_k, "index": index}

            act = rollout_lib.per_world_policy(self.policy)
            bb = self.base_params["backbone"]
            self._own_args_b = jax.jit(jax.vmap(args_one))
            self._own_init_b = jax.jit(init)
            self._own_step_b = jax.jit(lambda hw, wk, c, pp, r, t0: rollout_lib.rollout(
                act, {"backbone": bb, **hw}, wk, c, pp, sp_, OWN_CHUNK, rows=r, step0=t0)[0])
        if use_starts:
            fresh = jax.tree.map(jnp.asarray, starts)
        else:
            fk, fp = self._own_args_b(keys, states, env_params)  # [B, 2, E, 2], [B, E]
            fp2 = jax.tree.map(lambda x: jnp.broadcast_to(x[:, None], (B, 2) + x.shape[1:]).reshape((B * 2 * E,) + x.shape[2:]), fp)
            fresh = self.reset_worlds(fk.reshape(B * 2 * E, -1), fp2)[0]
            fresh = jax.tree.map(lambda x: x.reshape((B, 2, E) + x.shape[1:]), fresh)
        c, pp, wk, r, heads_w = self._own_init_b(keys, states, env_params, jnp.asarray(rows, jnp.int32),
                                                 [heads[h] for h in names], fresh)
        step0 = np.asarray(c.state.step)
        budget_w = np.broadcast_to(per_copy[:, :, None, :], key_sh).reshape(-1)
        sizes = compaction.batch_sizes(budget_w.size, self.cfg.own_compact_min, multiple=16)  # whole head tiles
        rows_w = np.arange(budget_w.size)  # the copy (row of the full batch) of each row of the batch now
        won = np.zeros(budget_w.size, bool)
        died = np.zeros(budget_w.size, bool)

        def settle(c, rows_w, step0, budget_w):  # the outcomes of the rows now in the batch
            w = np.asarray(c.success) & (np.asarray(c.first) - step0 <= budget_w)
            d = np.asarray(c.died_at)
            won[rows_w], died[rows_w] = w, ~w & (d >= 0) & (d - step0 <= budget_w)

        for i in range(-(-int(per_copy.max()) // OWN_CHUNK)):
            c = self._own_step_b(heads_w, wk, c, pp, r, jnp.int32(i * OWN_CHUNK))
            if progress is not None:
                progress(OWN_CHUNK)
            success = np.asarray(c.success)
            # Decided: a success, an ended episode (outcome frozen) or the budget spent (a later success would
            # come after it); so a decided copy's `won` is final.
            decided = success | np.asarray(c.done) | (np.asarray(c.state.step) - step0 >= budget_w)
            if bool(decided.all()):
                if progress is not None:  # every copy is decided: the rest of the budget is not needed
                    progress(max(0, int(per_copy.max()) - (i + 1) * OWN_CHUNK))
                break
            size = compaction.target_size(sizes, int((~decided).sum()))
            if size < rows_w.size:  # a smaller batch holds the undecided copies: drop decided ones
                settle(c, rows_w, step0, budget_w)
                keep = compaction.keep_rows(decided, size)
                take = lambda t, ix=jnp.asarray(keep): jax.tree.map(lambda x: x[ix], t)  # noqa: E731
                c, wk, pp, r = take(c), take(wk), take(pp), take(r)
                heads_w = {"heads": heads_w["heads"], "index": take(heads_w["index"])}
                rows_w, step0, budget_w = rows_w[keep], step0[keep], budget_w[keep]
        settle(c, rows_w, step0, budget_w)
        won, died = won.reshape(key_sh), died.reshape(key_sh)
        ok, dead = won.mean(-1), died.mean(-1)
        per_set = lambda j, f: {s: {h: f(j, si, hi) for hi, h in enumerate(names)}  # noqa: E731
                                for si, s in enumerate(own_sets) if s in sets}
        return [{"budget": int(budgets[j]), **({"budget_start": int(per_copy[j, 2:].max())} if use_starts else {}),
                 **per_set(j, lambda j, si, hi: float(ok[j, si, hi])),
                 "outcomes": per_set(j, lambda j, si, hi: [bool(x) for x in won[j, si, hi]]),
                 "deaths": per_set(j, lambda j, si, hi: float(dead[j, si, hi])),
                 "died": per_set(j, lambda j, si, hi: [bool(x) for x in died[j, si, hi]])}
                for j in range(n)]


def _chunked(chunk, runner, updates: int, progress=None, axis: int = 0):
    """``updates`` PPO updates as calls of the compiled ``chunk`` (K updates each, ``ppo_chunk``),
    ``progress(K)`` after each.  -> (runner, UpdateMetrics on the host, leaves concatenated along
    the update ``axis`` (1 for vmapped runners))."""
    ms = []
    while sum(np.shape(m.policy_loss)[axis] for m in ms) < updates:
        runner, m = chunk(runner)
        ms.append(jax.device_get(m))
        if progress is not None:
            progress(int(np.shape(m.policy_loss)[axis]))
    return runner, jax.tree.map(lambda *xs: np.concatenate(xs, axis), *ms)


def _bc_sample(sample) -> dict:
    """A BC sample on the host: ``RunnerState.sample`` (``bc_samples`` transitions {obs, cond, action}
    drawn from the head's latest PPO rollout, ``PPOConfig.sample_size``)."""
    obs, cond, act = jax.device_get((sample["obs"], sample["cond"], sample["action"]))
    return {"obs": obs, "cond": np.asarray(cond), "action": np.asarray(act)}
