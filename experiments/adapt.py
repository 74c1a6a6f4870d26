"""MoEC end to end: adaptation rounds (Sec. 3.3-3.4, App. A.3-A.4) and frozen evaluation (Sec. 4.1).

Host orchestration over jitted pure pieces; every compiled function is built once per
:class:`Pipeline` and reused with identical shapes (no retracing between rounds):

* ``episode``: the controller scan (:func:`moec_jax.controller.run`, ``chunk`` steps per
  call) over ``N`` worlds until every world is done or the horizon is reached.  The judge
  runs as a host callback on failure steps only; psi = 0 replans, psi = 1 keeps C_fail.
* **Adaptation round** (rollouts on their own seed stream, never evaluated):
  1. one controller episode of every adaptation world with the current memory;
  2. every expert's stats get the outcomes of the subgoal episodes it was routed to
     (return = Eq. 13's sparse reward, success = the subgoal completed), and its mean
     context key z_bar folds in the mean of the contexts it was routed in (Eq. 23);
  3. every world whose last failure was judged *control* (psi = 1) on a motor subgoal
     (the heads' job; craft / smelt / place / equip belong to the macro executor) passes through the
     growth gates (Eq. 9-10) at its failure pair (g_i, z_i); up to ``max_new_experts``
     new heads are trained with head-only PPO (Table 5, H = 128) on ``ppo_envs`` vmapped
     copies of the saved failure state C_fail, every episode starting there and capped at
     ``ppo_episode_steps`` (default H: "resumes from the failure point, and runs for a
     capped horizon H", Sec. 3.3), and inserted as
     (g_i, z_i, pi_k, stats_k) (stats_k: the finished episodes of the last PPO update);
  4. consolidation (Eq. 14-15) at the first idle point after every T_c = 5000
     environment steps (all adaptation steps: controller and PPO), followed by the
     behaviour-cloning refinement of each merged head on both parents' trajectories
     (App. A.4: E = 3 epochs, lr 1e-4).
* **Monolithic baseline** (``full_ft``): one shared policy, full-parameter PPO on exactly
  the failure contexts MoEC trained experts on, with the same updates each (the same
  adaptation budget), continuing its weights from context to context.
* **Evaluation**: frozen memory, no learning, fresh fixed seeds (its own stream), T trials
  per task as parallel worlds; success = the task's target obtained (and equipped for
  Armor) within the step limit.

z_i of a failure is the context embedding of the routing decision for that subgoal (its
start, Sec. 3.2), so the new expert is found by the same query next time; PPO starts from
the failure state itself (Sec. 3.3: "resumes from the failure point").
"""
from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, tasks as task_lib
from envs.types import EnvParams, StaticEnvParams
from moec_jax import bc as bc_lib
from moec_jax import checkpoint as ckpt
from moec_jax import consolidation, controller as C, growth
from moec_jax import failure as failure_lib, sharding
from moec_jax import judge as judge_lib, memory as mem_lib, planner, routing
from moec_jax.attribution import AttributionLog
from moec_jax.config import MoECConfig
from moec_jax.networks import Policy
from moec_jax.ppo import PPOConfig, make_train

PyTree = Any
ADAPT_STREAM, EVAL_STREAM, PPO_STREAM, BC_STREAM = 1, 2, 3, 4

# Expert groups of Table 2, by the subgoal tag an expert serves (cumulative, in this order).
EXPERT_GROUPS = {
    "log": ("logs", "oak_log"),
    "stone": ("cobblestone",),
    "iron": ("iron_ore",),
    "redstone": ("redstone",),
    "gold": ("gold_ore",),
    "diamond": ("diamond",),
}


# --------------------------------------------------------------------------- worlds
@dataclass
class Worlds:
    """``N`` evaluation or adaptation worlds: task name per world, EnvParams ``[N]``,
    plans ``[N, P, 3]`` i32 and their lengths ``[N]``."""

    names: list
    params: EnvParams
    plans: jax.Array
    plan_lens: jax.Array

    @property
    def n(self) -> int:
        return len(self.names)


def make_worlds(task_names, trials: int, step_limit_short: int, step_limit_long: int) -> Worlds:
    """``trials`` worlds per task (task-major), each with the graph planner's plan and the
    task's step limit capped at ``step_limit_short`` / ``step_limit_long`` (Table 5)."""
    names, params, plans, lens = [], [], [], []
    for name in task_names:
        t = task_lib.get_task(name)
        limit = step_limit_short if t.horizon == "short" else step_limit_long
        rows, n = planner.plan_array(planner.plan_task(t))
        p = task_lib.task_params(t).replace(max_steps=jnp.int32(min(t.max_steps, limit)))
        for _ in range(trials):
            names.append(t.name)
            params.append(p)
            plans.append(rows)
            lens.append(n)
    return Worlds(names, task_lib.stack_params(params), jnp.asarray(np.stack(plans)),
                  jnp.asarray(lens, jnp.int32))


def stream_key(seed: int, stream: int, *index: int) -> jax.Array:
    """A key for ``(seed, stream, *index)``: adaptation and evaluation never share seeds,
    and a resumed run derives exactly the keys of an uninterrupted one."""
    k = jax.random.fold_in(jax.random.PRNGKey(seed), stream)
    for i in index:
        k = jax.random.fold_in(k, i)
    return k


# --------------------------------------------------------------------------- expert episodes
class SegmentTracker:
    """Host-side: cuts each world's trace into *expert episodes*, the stretches in which one
    memory expert ran one subgoal (from its routing to the subgoal's end).  An episode
    succeeds when the plan pointer moves past the subgoal (or the task succeeds on it) and
    fails when failure detection fires, the world ends, or the horizon is reached."""

    def __init__(self, n: int):
        self.open = [None] * n  # (slot, ptr) of the running expert episode
        self.closed_key = [None] * n  # (slot, ptr) closed by a failure: not re-opened
        self.episodes: list[tuple[int, bool]] = []

    def feed(self, trace: dict, success: np.ndarray, done: np.ndarray) -> None:
        """One chunk's trace ``[T, N]``; ``success`` / ``done`` ``[N]``: the carry after the chunk."""
        e, p = np.asarray(trace["expert"]), np.asarray(trace["ptr"])
        f, live = np.asarray(trace["failed"]), np.asarray(trace["live"])
        for w in range(e.shape[1]):
            for t in np.nonzero(live[:, w])[0]:
                self._step(w, int(e[t, w]), int(p[t, w]), bool(f[t, w]))
            if done[w] and self.open[w] is not None:  # the world ended in this chunk (maybe on its last step)
                self._close(w, bool(success[w]))

    def _step(self, w, code, ptr, failed):
        cur = self.open[w]
        if cur is not None and ptr != cur[1]:
            self._close(w, ptr > cur[1])  # moved on (success) or replanned (ptr = -1: failure)
            cur = None
        if cur is not None and code != cur[0] and code != C.MACRO:
            # Same subgoal, new decision: the world had been waiting for routing (more than max_routes
            # started on one step) and ran on its previous decision until now.
            self.open[w] = cur = (code, ptr) if code >= 0 else None
        if cur is None and code >= 0 and ptr >= 0 and (code, ptr) != self.closed_key[w]:
            self.open[w] = cur = (code, ptr)
        if cur is not None and failed:
            self.closed_key[w] = cur
            self._close(w, False)

    def _close(self, w, ok):
        self.episodes.append((self.open[w][0], bool(ok)))
        self.open[w] = None

    def finish(self) -> list[tuple[int, bool]]:
        for w in range(len(self.open)):
            if self.open[w] is not None:
                self._close(w, False)
        return self.episodes


@dataclass
class EpisodeResult:
    """One controller episode of ``N`` worlds (host arrays).  usage ``[N, K + 2]`` steps per
    memory slot, then base head, then macro executor; expert_episodes [(slot, success)]."""

    success: np.ndarray
    steps: np.ndarray
    ret: np.ndarray
    failures: np.ndarray
    planning: np.ndarray
    control: np.ndarray
    usage: np.ndarray
    expert_episodes: list
    env_steps: int
    carry: C.ControllerCarry


# --------------------------------------------------------------------------- the pipeline
@dataclass(frozen=True)
class PipelineConfig:
    """What the adaptation and evaluation loops need (``experiments.config.RunConfig``
    builds it).  ppo_envs / ppo_updates: worlds and updates of each expert's head-only PPO
    run; max_new_experts: heads trained per round; chunk: controller steps per jitted call."""

    moec: MoECConfig
    encoder: str = "symbolic"
    chunk: int = 250
    ppo_envs: int = 16
    ppo_updates: int = 8
    ppo_episode_steps: int = 128
    max_new_experts: int = 8
    bc_samples: int = 256
    consolidate: bool = True
    judge: str = "rule"
    max_routes: int = 8
    failure: failure_lib.FailureConfig = dataclasses.field(default_factory=failure_lib.FailureConfig)


def controller_spec(policy: Policy, enc_cfg, cfg: PipelineConfig) -> C.ControllerSpec:
    """The controller a run uses: the backbone's world and network, the run's MoEC config,
    encoder, routing budget and failure thresholds."""
    return C.ControllerSpec(sp=policy.sp, net=policy, moec=cfg.moec, encoder=cfg.encoder, enc_cfg=enc_cfg,
                            max_routes=cfg.max_routes, failure=cfg.failure)


class Pipeline:
    """Compiled pieces of MoEC for one world count ``n`` (built once, reused for every
    round, baseline and evaluation of a run)."""

    def __init__(self, policy: Policy, params: dict, encoder_params: PyTree, enc_cfg, cfg: PipelineConfig,
                 n: int, log: Callable[[str], None] = print, mesh=None):
        """``mesh``: a ``moec_jax.sharding`` mesh; the world batch of every episode and PPO run is split
        over its devices, parameters and the memory replicated (issue #9).  ``None``: one device."""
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
                                             replan=judge_lib.default_replanner)
        spec, D = self.spec, m.embed_dim
        self._init = jax.jit(lambda keys, p, plans, lens: C.init_carry(keys, p, plans, lens, spec, D))
        self._run = jax.jit(lambda k, c, p, cp, mem: C.run(k, c, p, cp, mem, spec, cfg.chunk, judge=self.judge))
        self._gate = jax.jit(lambda mem, g, z: growth.growth_gate(mem, g, z, routing.route(mem, g, z, m), m))
        self._init_heads = jax.jit(
            lambda mem, g, z, base: growth.initial_head_params(mem, routing.route(mem, g, z, m), base, m))
        self._grow = jax.jit(lambda mem, g, z, h, step, want: growth.grow_experts(mem, g, z, h, step, want, m))
        self._push = jax.jit(mem_lib.push_episodes)
        self._observe = jax.jit(functools.partial(mem_lib.observe_contexts, window=m.context_window))
        self._consolidate = jax.jit(lambda mem: consolidation.consolidate(mem, m))
        bb = params["backbone"]

        def head_apply(hp, x):
            obs, cond = x
            return policy.apply({"backbone": bb, "head": hp}, obs, cond)[0]

        self._bc = jax.jit(functools.partial(bc_lib.bc_refine, head_apply, epochs=m.bc_epochs, lr=m.bc_lr,
                                             minibatch_size=m.bc_minibatch_size))
        self._trainers: dict[str, tuple] = {}

    # ---- memory
    def empty_memory(self) -> mem_lib.ExpertMemory:
        m = self.cfg.moec
        return mem_lib.create_memory(m.capacity, self.base_params["head"], m.embed_dim, m.history_len)

    # ---- one controller episode
    def episode(self, key, worlds: Worlds, memory, cp: C.ControllerParams | None = None, progress=None,
                stage: str | None = None) -> EpisodeResult:
        """Run ``worlds`` from fresh resets (keys from ``key``) until all are done or the longest
        step limit passes.  Nothing is learnt here; ``memory`` is only read."""
        if worlds.n != self.n:
            raise ValueError(f"this pipeline was built for {self.n} worlds, got {worlds.n}")
        cp = cp or self.cp
        k_reset, k_run = jax.random.split(key)
        carry = self._init(jax.random.split(k_reset, self.n), worlds.params, worlds.plans, worlds.plan_lens)
        env_params = worlds.params
        if self.mesh is not None:
            env_params = sharding.shard_worlds(env_params, self.mesh)
            memory, cp = sharding.replicate((memory, cp), self.mesh)
        horizon = int(np.max(np.asarray(worlds.params.max_steps)))
        seg = SegmentTracker(self.n)
        usage = np.zeros((self.n, memory.capacity + 2), np.int64)
        self.judge.stage = stage
        for i in range(-(-horizon // self.cfg.chunk)):
            carry = self._place(carry)  # the same input shardings every call: one compile
            carry, trace = self._run(jax.random.fold_in(k_run, i), carry, env_params, cp, memory)
            trace = jax.device_get(trace)
            seg.feed(trace, np.asarray(carry.success), np.asarray(carry.done))
            usage += C.expert_usage(trace, memory.capacity)
            if progress is not None:
                progress(self.cfg.chunk)
            if bool(np.asarray(carry.done).all()):
                break
        steps = np.asarray(carry.steps)
        return EpisodeResult(success=np.asarray(carry.success), steps=steps, ret=np.asarray(carry.ret), failures=np.asarray(carry.failures),
                             planning=np.asarray(carry.planning), control=np.asarray(carry.control), usage=usage,
                             expert_episodes=seg.finish(), env_steps=int(steps.sum()), carry=carry)

    def _place(self, carry: C.ControllerCarry) -> C.ControllerCarry:
        """Worlds split over the mesh; the per-slot context sums (leading axis K) replicated."""
        if self.mesh is None:
            return carry
        slot = sharding.replicate((carry.slot_z_sum, carry.slot_z_n), self.mesh)
        carry = sharding.shard_worlds(carry.replace(slot_z_sum=None, slot_z_n=None), self.mesh)
        return carry.replace(slot_z_sum=slot[0], slot_z_n=slot[1])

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
        """Every expert's stats from its episodes, and its z_bar from the contexts it was routed in.

        Approximation: the contexts an expert was routed in during one episode are averaged and
        folded into z_bar as one observation (``observe_context``), not one fold per routing."""
        memory = self.push_outcomes(memory, result.expert_episodes)
        n = np.asarray(result.carry.slot_z_n)
        z = np.asarray(result.carry.slot_z_sum) / np.maximum(n, 1)[:, None]
        memory = self._observe(memory, jnp.arange(memory.capacity, dtype=jnp.int32), jnp.asarray(z),
                               mask=jnp.asarray(n > 0))
        return memory

    # ---- PPO trainers (head-only for experts, full for the monolithic baseline)
    def trainer(self, mode: str):
        if mode not in self._trainers:
            c = self.cfg
            pc = PPOConfig.from_moec(c.moec, num_envs=c.ppo_envs, mode=mode, reset_to="initial",
                                     updates_per_chunk=c.ppo_updates, total_updates=c.ppo_updates,
                                     episode_steps=c.ppo_episode_steps)
            ppo = dataclasses.replace(make_train(pc, self.sp, policy=self.policy), mesh=self.mesh)
            self._trainers[mode] = [ppo, jax.jit(ppo.init), None, jax.jit(ppo.rollout)]
        return self._trainers[mode]

    def train_head(self, key, mode: str, params: dict, state, env_params, row):
        """PPO (``mode``) from ``ppo_envs`` copies of one saved failure state ``state`` (EnvState, no
        batch axis) on subgoal ``row [3]``.  -> (params, metrics dict of the last update, BC sample)."""
        trainer = self.trainer(mode)
        ppo, init, chunk, rollout = trainer
        E = self.cfg.ppo_envs
        rep = lambda t: jax.tree.map(lambda x: jnp.broadcast_to(x, (E,) + jnp.shape(x)), t)  # noqa: E731
        k_init, k_roll = jax.random.split(key)
        runner = init(k_init, params, rep(env_params), jnp.broadcast_to(jnp.asarray(row, jnp.int32), (E, 3)),
                      initial_states=rep(state))
        if self.mesh is not None:
            runner = sharding.shard_runner(runner, self.mesh)
        if chunk is None:  # compiled once per mode, with the runner's shardings when sharded
            chunk = trainer[2] = (sharding.jit_update_chunk(ppo, runner, self.mesh) if self.mesh is not None
                                  else jax.jit(ppo.update_chunk))
        runner, m = chunk(runner)
        m = jax.device_get(m)
        last = {f: float(np.asarray(getattr(m, f))[-1]) for f in m.__dataclass_fields__}
        last["episodes_total"] = float(np.asarray(m.episodes).sum())
        last["success_total"] = float((np.asarray(m.success_rate) * np.asarray(m.episodes)).sum())
        if int(runner.nonfinite_at) >= 0:
            self.log(f"[adapt] PPO produced a non-finite loss at update {int(runner.nonfinite_at)}; "
                     "the parameters from before it are kept")
        sample = None
        if mode == "head_only":  # the expert's own trajectories, for BC refinement after a merge
            _, traj, _ = rollout(runner, k_roll)
            sample = _bc_sample(traj, self.cfg.bc_samples, k_roll)
        return runner.params, last, sample


def _bc_sample(traj, size: int, key) -> dict:
    """``size`` transitions (obs, cond, action, action mask) drawn from a rollout ``[T, E]``."""
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), (traj.obs, traj.cond, traj.action))
    total = flat[2].shape[0]
    idx = jax.random.choice(key, total, (size,), replace=total < size)
    obs, cond, act = jax.device_get(jax.tree.map(lambda x: x[idx], flat))
    return {"obs": obs, "cond": np.asarray(cond), "action": np.asarray(act)}


# --------------------------------------------------------------------------- adaptation state
@dataclass
class AdaptState:
    """Everything adaptation carries between rounds (checkpointed after each round).

    memory: ExpertMemory; mono: the monolithic baseline's params (None if not run);
    round: rounds done; env_steps: adaptation environment steps so far; last_consolidation:
    env_steps at the last consolidation; history: per-round summaries; count_curve:
    [(env_steps, live experts)] (Fig. 6); bc_store: slot -> BC sample of its trajectories;
    attribution: judge verdicts [(psi, code, memory size, stage)] (Fig. 4).
    """

    memory: mem_lib.ExpertMemory
    mono: dict | None
    round: int = 0
    env_steps: int = 0
    last_consolidation: int = 0
    history: list = dataclasses.field(default_factory=list)
    count_curve: list = dataclasses.field(default_factory=list)
    bc_store: dict = dataclasses.field(default_factory=dict)
    attribution: list = dataclasses.field(default_factory=list)


def adapt_round(pipe: Pipeline, st: AdaptState, worlds: Worlds, seed: int, *, monolithic: bool,
                progress=None) -> AdaptState:
    """One adaptation round (module docstring, steps 1-4).  Pure in its inputs: the keys come
    from ``(seed, round)``, so a resumed run repeats exactly what an uninterrupted one does."""
    r, m, cfg = st.round, pipe.cfg.moec, pipe.cfg
    n_before = len(pipe.attribution)
    res = pipe.episode(stream_key(seed, ADAPT_STREAM, r), worlds, st.memory, progress=progress,
                       stage=f"round {r}")
    for e in pipe.attribution.entries[n_before:]:
        st.attribution.append([e.psi, e.code, e.memory_size, r])
    memory = pipe.update_stats(st.memory, res)
    env_steps = st.env_steps + res.env_steps
    # Growth gates (Eq. 9-10) at each control failure (psi = 1) pair (g_i, z_i).
    carry = res.carry
    has = np.asarray(carry.has_fail)
    g = carry.fail_row[:, 1]
    gate = jax.device_get(pipe._gate(memory, g, carry.fail_z))
    rows = np.asarray(carry.fail_row)
    motor = np.isin(rows[:, 0], [task_lib.VERB[v] for v in task_lib.MOTOR_VERBS])  # heads act on motor subgoals only
    cand = [w for w in range(worlds.n) if has[w] and motor[w] and gate.grow[w]]
    chosen = _distinct_contexts(cand, rows, np.asarray(carry.fail_z), m.delta_novel,
                                cfg.max_new_experts)
    B = cfg.max_new_experts
    idx = np.asarray(chosen + [0] * (B - len(chosen)))  # fixed B rows: one compiled shape
    init_heads = pipe._init_heads(memory, g[idx], carry.fail_z[idx], pipe.base_params["head"]) if chosen else None
    heads, trained = [], []
    for j, w in enumerate(chosen):
        state_w = jax.tree.map(lambda x: x[w], carry.fail_state)
        params_w = jax.tree.map(lambda x: x[w], worlds.params)
        row = np.asarray(carry.fail_row[w])
        start = {"backbone": pipe.base_params["backbone"], "head": jax.tree.map(lambda x: x[j], init_heads)}
        k = stream_key(seed, PPO_STREAM, r, j)
        p, metrics, sample = pipe.train_head(k, "head_only", start, state_w, params_w, row)
        env_steps += cfg.ppo_envs * m.rollout_len * (cfg.ppo_updates + 1)
        heads.append(p["head"])
        trained.append({"world": int(w), "task": worlds.names[w], "subgoal": _row_text(row), "ppo": metrics,
                        "sample": sample})
        if monolithic and st.mono is not None:  # the same context and budget for the shared policy
            st.mono, _, _ = pipe.train_head(k, "full", st.mono, state_w, params_w, row)
        if progress is not None:
            progress(0)
    inserted_slots = []
    if chosen:
        pad = B - len(chosen)
        stack = jax.tree.map(lambda *xs: jnp.stack(xs), *(heads + [pipe.base_params["head"]] * pad))
        want = np.arange(B) < len(chosen)
        memory, info, ok = pipe._grow(memory, g[idx], carry.fail_z[idx], stack, jnp.int32(env_steps),
                                      jnp.asarray(want))
        slots, ok = np.asarray(info.slot), np.asarray(ok)
        for j, t in enumerate(trained):
            t["inserted"] = bool(ok[j])
            if ok[j]:
                s = int(slots[j])
                inserted_slots.append(s)
                st.bc_store[s] = t.pop("sample")
                # stats_k (Sec. 3.3): the finished episodes of the expert's last PPO update.
                n_ep = int(min(t["ppo"]["episodes"], m.history_len))
                wins = int(round(t["ppo"]["success_rate"] * n_ep))
                if n_ep:
                    outcomes = [(s, i < wins) for i in range(n_ep)]
                    memory = pipe.push_outcomes(memory, outcomes)
            else:
                t.pop("sample")
    st.count_curve.append([env_steps, int(np.asarray(memory.valid).sum())])
    merges = []
    if cfg.consolidate and env_steps - st.last_consolidation >= m.consolidate_every:
        memory, merges = _consolidate(pipe, memory, st, stream_key(seed, BC_STREAM, r))
        st.last_consolidation = env_steps
        st.count_curve.append([env_steps, int(np.asarray(memory.valid).sum())])
    st.history.append({
        "round": r, "env_steps": env_steps, "success_rate": float(res.success.mean()),
        "mean_return": float(res.ret.mean()),
        "failures": int(res.failures.sum()), "planning": int(res.planning.sum()), "control": int(res.control.sum()),
        "control_failure_worlds": int(has.sum()), "growth_candidates": len(cand), "trained": trained,
        "inserted": inserted_slots, "merges": merges, "experts": int(np.asarray(memory.valid).sum()),
        "expert_episodes": len(res.expert_episodes),
        "expert_episode_success": float(np.mean([ok for _, ok in res.expert_episodes])) if res.expert_episodes else None,
    })
    st.memory, st.env_steps, st.round = memory, env_steps, r + 1
    return st


def _distinct_contexts(cand, rows, z, delta, limit):
    """Growth candidates with distinct (g, z) pairs (two worlds failing in the same context
    would train the same expert twice; ``grow_experts`` would drop the second anyway)."""
    out = []
    for w in cand:
        zw = z[w] / max(np.linalg.norm(z[w]), 1e-12)
        dup = any(rows[o][1] == rows[w][1] and 1 - float(zw @ (z[o] / max(np.linalg.norm(z[o]), 1e-12))) <= delta
                  for o in out)
        if not dup:
            out.append(w)
        if len(out) == limit:
            break
    return out


def _consolidate(pipe: Pipeline, memory, st: AdaptState, key):
    """Sec. 3.4: merge eligible same-subgoal pairs, then BC-refine each merged head on both
    parents' stored trajectories (App. A.4)."""
    memory, report = pipe._consolidate(memory)
    report = jax.device_get(report)
    merges = []
    for r in range(int(report.count)):
        i, j = (int(x) for x in report.pairs[r])
        a, b = st.bc_store.get(i), st.bc_store.get(j)
        info = None
        if a is not None and b is not None:
            data = jax.tree.map(lambda x, y: np.concatenate([x, y]), a, b)
            batch = bc_lib.BCBatch(obs=(data["obs"], data["cond"]), actions=jnp.asarray(data["action"]),
                                   action_mask=jnp.asarray(data["obs"].action_mask))
            params, info = pipe._bc(mem_lib.get_head(memory, i), batch, jax.random.fold_in(key, r))
            memory = mem_lib.set_head(memory, i, params)
            n = pipe.cfg.bc_samples  # keep the store size fixed: half of each parent
            sel = np.concatenate([np.arange(0, n, 2), n + np.arange(0, n, 2)])
            st.bc_store[i] = jax.tree.map(lambda x: x[sel], data)
            info = {"initial_loss": float(info.initial_loss), "final_loss": float(info.final_loss)}
        st.bc_store.pop(j, None)
        merges.append({"kept": i, "freed": j, "lam": float(report.lam[r]), "cos": float(report.cos[r]), "bc": info})
    return memory, merges


def _row_text(row) -> str:
    verb = task_lib.VERBS[int(row[0])]
    return f"{verb} {content.TAG_NAMES[int(row[1])]} x{int(row[2])}"


# --------------------------------------------------------------------------- evaluation
def evaluate(pipe: Pipeline, worlds: Worlds, trials: int, memory, seed: int, cp=None, progress=None,
             desc: str = "") -> dict:
    """The frozen protocol (Sec. 4.1): one episode of every evaluation world with ``memory`` read
    only; per task success rate over its trials, per group mean +- std across tasks."""
    res = pipe.episode(stream_key(seed, EVAL_STREAM), worlds, memory, cp=cp, progress=progress, stage=desc)
    per_task = {}
    succ = res.success.reshape(-1, trials)
    steps = res.steps.reshape(-1, trials)
    usage = res.usage.reshape(-1, trials, res.usage.shape[-1]).sum(1)
    for i in range(succ.shape[0]):
        name = worlds.names[i * trials]
        t = task_lib.get_task(name)
        s = succ[i]
        per_task[name] = {
            "group": t.group, "trials": trials, "successes": int(s.sum()), "success_rate": float(s.mean()),
            "mean_steps_when_solved": float(steps[i][s].mean()) if s.any() else None,
            "max_steps": int(np.asarray(worlds.params.max_steps)[i * trials]),
            "expert_steps": int(usage[i, :-2].sum()), "base_steps": int(usage[i, -2]),
            "macro_steps": int(usage[i, -1]),
        }
    from experiments.evaluate import group_table
    return {"tasks": per_task, "groups": group_table(per_task), "episodes": int(worlds.n),
            "world_success": [bool(x) for x in res.success],  # task-major, the same worlds for every variant
            "failures": int(res.failures.sum()), "planning": int(res.planning.sum()),
            "control": int(res.control.sum()), "expert_episodes": len(res.expert_episodes)}


def restrict_memory(memory: mem_lib.ExpertMemory, keep) -> mem_lib.ExpertMemory:
    """The memory with only the slots in ``keep`` (bool ``[K]``) live (Table 2, Fig. 3)."""
    return memory.replace(valid=memory.valid & jnp.asarray(keep, bool))


def group_mask(memory, groups: tuple[str, ...]) -> np.ndarray:
    """bool ``[K]``: live experts whose subgoal tag belongs to one of ``groups`` (EXPERT_GROUPS)."""
    tags = {content.tag_id(t) for gname in groups for t in EXPERT_GROUPS[gname]}
    g = np.asarray(memory.g)
    return np.asarray(memory.valid) & np.isin(g, list(tags))


def size_mask(memory, fraction: float, seed: int) -> np.ndarray:
    """bool ``[K]`` for Fig. 3: all lowest-level (log) experts plus a fixed random ``fraction``
    of the others ("keeping lower-level experts fixed and subsampling higher-level ones");
    ``fraction = 0`` is the empty memory (the base controller), the figure's 0 % point."""
    valid = np.asarray(memory.valid)
    low = group_mask(memory, ("log",))
    rest = np.nonzero(valid & ~low)[0]
    rng = np.random.default_rng(seed)
    keep = rng.permutation(rest)[: int(round(fraction * len(rest)))]
    out = low.copy()
    out[keep] = True
    return out if fraction > 0 else np.zeros_like(valid)


# --------------------------------------------------------------------------- checkpoints
def _bc_path(path: Path) -> Path:
    return path.parent / f"{path.name}.bc_store.npz"


def save_state(path: Path, st: AdaptState) -> None:
    """Orbax checkpoint of the memory (and monolithic params) with the JSON run state; the BC
    store goes to ``<path>.bc_store.npz`` first, so a checkpoint whose manifest exists is whole."""
    flat = {f"{s}_{i}": np.asarray(x) for s, d in st.bc_store.items() for i, x in enumerate(jax.tree.leaves(d))}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f"{path.name}.bc_store.tmp.npz"
    np.savez(tmp, **flat)
    tmp.replace(_bc_path(path))
    trees = {"memory": st.memory}
    if st.mono is not None:
        trees["mono"] = st.mono
    run_state = {"round": st.round, "env_steps": st.env_steps, "last_consolidation": st.last_consolidation,
                 "history": st.history, "count_curve": st.count_curve, "attribution": st.attribution,
                 "bc_slots": sorted(st.bc_store)}
    ckpt.save_checkpoint(path, trees, run_state=run_state)


def load_state(path: Path, template: AdaptState, sample_template: dict) -> AdaptState:
    """Restore what :func:`save_state` wrote (shapes checked against ``template``)."""
    trees = {"memory": template.memory}
    if template.mono is not None:
        trees["mono"] = template.mono
    restored, manifest = ckpt.restore_checkpoint(path, trees)
    rs = manifest["run_state"]
    st = AdaptState(memory=restored["memory"], mono=restored.get("mono"), round=rs["round"],
                    env_steps=rs["env_steps"], last_consolidation=rs["last_consolidation"], history=rs["history"],
                    count_curve=rs["count_curve"], attribution=rs["attribution"])
    if rs["bc_slots"]:
        data = np.load(_bc_path(path))
        treedef = jax.tree.structure(sample_template)
        n = len(jax.tree.leaves(sample_template))
        for s in rs["bc_slots"]:
            st.bc_store[int(s)] = jax.tree.unflatten(treedef, [data[f"{s}_{i}"] for i in range(n)])
    return st


def sample_template(pipe: Pipeline) -> dict:
    """The structure of one BC sample (for restoring the store)."""
    obs = jax.device_get(pipe.policy.dummy_obs((pipe.cfg.bc_samples,)))
    return {"obs": obs, "cond": np.zeros((pipe.cfg.bc_samples, 3), np.int32),
            "action": np.zeros((pipe.cfg.bc_samples,), np.int32)}


def latest_round(adapt_dir: Path) -> Path | None:
    """The newest complete round checkpoint in ``adapt_dir`` (one whose manifest exists)."""
    import re
    done = sorted(p for p in Path(adapt_dir).glob("round_*")
                  if re.fullmatch(r"round_\d+", p.name) and (p / ckpt.MANIFEST).exists())
    return done[-1] if done else None


def load_run_controller(run_dir: str | Path):
    """(ControllerSpec, ControllerParams, ExpertMemory) of a MoEC run directory: its saved config,
    the checkpoints it names and the memory of its latest adaptation round (e.g. for
    ``python -m experiments.watch runs/<name>``)."""
    from experiments import config as cfg_lib
    from experiments.pretrain import load_pretrained
    from moec_jax.encoder import load_encoder
    cfg = cfg_lib.load_run_config(run_dir)
    last = latest_round(Path(run_dir) / "adapt")
    if last is None:
        raise ckpt.CheckpointError(f"{str(run_dir)!r}: no finished adaptation round under adapt/")
    policy, params = load_pretrained(cfg.backbone)
    enc_params, enc_cfg, _ = load_encoder(cfg.encoder_ckpt)
    pc = cfg.pipeline_config()
    m = pc.moec
    template = mem_lib.create_memory(m.capacity, params["head"], m.embed_dim, m.history_len)
    memory = ckpt.restore_checkpoint(last, {"memory": template})[0]["memory"]
    cp = C.ControllerParams(backbone=params["backbone"], base_head=params["head"], encoder=enc_params[cfg.encoder])
    return controller_spec(policy, enc_cfg, pc), cp, memory


def memory_summary(memory) -> dict:
    """Live experts per subgoal with their rolling success rates and usage."""
    valid = np.asarray(memory.valid)
    g = np.asarray(memory.g)
    sr = np.asarray(memory.stats.success_rate)
    cnt = np.asarray(memory.stats.count)
    out = {}
    for k in np.nonzero(valid)[0]:
        name = content.TAG_NAMES[int(g[k])]
        out.setdefault(name, []).append({"slot": int(k), "success_rate": float(sr[k]), "episodes": int(cnt[k])})
    return out


def json_safe(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
