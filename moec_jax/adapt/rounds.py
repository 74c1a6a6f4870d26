"""One adaptation round (Sec. 3.3-3.4, App. A.3-A.4); the protocol around it (Sec. 4.1):

Host orchestration over jitted pure pieces; every compiled function is built once per
:class:`Pipeline` and reused with identical shapes (no retracing between rounds):

* ``episode``: the controller scan (:func:`moec_jax.control.controller.run`, ``chunk`` steps per
  call) over ``N`` worlds until every world is done or the horizon is reached.  The judge
  runs as a host callback on failure steps only; psi = 0 replans, psi = 1 keeps C_fail.
* **Adaptation round** (rollouts on their own seed stream, never evaluated):
  1. one controller episode of every adaptation world with the current memory;
  2. every expert's stats get the outcomes of the subgoal episodes it was routed to
     (return = Eq. 13's sparse reward, success = the subgoal completed), and its mean
     context key z_bar folds in the mean of the contexts it was routed in (Eq. 23);
  3. every failure of the episode judged *control* (psi = 1) on a motor subgoal
     (the heads' job; craft / smelt / place / equip belong to the macro executor) passes through the
     growth gates (Eq. 9-10) at its failure pair (g_i, z_i); up to ``max_new_experts``
     new heads are trained with head-only PPO (Table 5, H = 128), all at once (vmapped over the
     stacked heads), each on ``ppo_envs`` worlds: copies of the saved failure state C_fail
     ("resumes from the failure point", Sec. 3.3) and, a ``ppo_fresh_fraction`` of them, fresh
     worlds of the failure's context (the subgoal's start state there; ours, so the head does not
     learn one world by heart), every episode restarting where it began and running to the subgoal's
     failure budget (App. A.3's
     timeout; H = 128 is the rollout length of each PPO update, Table 5, not an episode cap; a
     positive ``ppo_episode_steps`` caps episodes instead), and inserted as
     (g_i, z_i, pi_k, stats_k) (stats_k: its held-out outcomes on the own-context check's decide fresh worlds);
  4. consolidation (Eq. 14-15) at the first idle point after every T_c = 5000
     environment steps (all adaptation steps: controller and PPO); the idle points are the end
     of the controller episode (after step 2) and the end of growth (after step 3), followed by the
     behaviour-cloning refinement of each merged head on both parents' trajectories
     (App. A.4: E = 3 epochs, lr 1e-4).
* **Monolithic baseline** (``full_ft``): one shared policy, full-parameter PPO on exactly
  the failure contexts MoEC trained experts on, from the same start states, all of a round's
  contexts at once (``Pipeline.train_mono``) for as many environment steps as the round's
  experts took (the same adaptation budget), continuing its weights from round to round.
* **Evaluation**: frozen memory, no learning, fresh fixed seeds (its own stream), T trials
  per task as parallel worlds; success = the task's target obtained (and equipped for
  Armor) within the step limit.

z_i of a failure is the context embedding of the routing decision for that subgoal (its
start, Sec. 3.2), so the new expert is found by the same query next time; PPO starts from
the failure state itself (Sec. 3.3: "resumes from the failure point").
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, tasks as task_lib
from moec_jax.adapt.pipeline import Pipeline
from moec_jax.adapt import starts as starts_lib
from moec_jax.adapt.worlds import ADAPT_STREAM, BC_STREAM, OWN_STREAM, PPO_STREAM, START_STREAM, Worlds, stream_key
from moec_jax.core import bc as bc_lib, consolidation, memory as mem_lib
from moec_jax.scripted.plans import row_text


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


def one_sided_sign_p(wins: int, losses: int) -> float:
    """Exact one-sided sign test of paired outcomes: P(X >= wins) for X ~ Binomial(wins + losses, 1/2), the
    chance of at least this many wins if the head were no better than the base head (1.0 without any
    discordant pair, so a tie is never significant)."""
    n = wins + losses
    if n == 0:
        return 1.0
    return float(sum(math.comb(n, k) for k in range(wins, n + 1)) / 2 ** n)


def decision_sets(own: dict) -> tuple[str, ...]:
    """The own-context sets an insertion decision reads: ``decide_start`` (held-out worlds at the subgoal's start,
    ``ppo_starts="subgoal_start"``) where the check has it, else ``decide`` and ``decide_fresh``."""
    return ("decide_start",) if "decide_start" in own else ("decide", "decide_fresh")


def insertion_decision(own: dict, level: float = 0.0) -> dict:
    """Which insertion policies admit a new head, from its own-context check (issue #17).

    Reads only the decision sets (``decision_sets``), never ``report`` / ``fresh`` / ``start``, so the reported
    own-context gain is not selected by the decision.

    * ``better``: with ``decide_start`` (issue #43), the head's success there is above the base head's (where
      routing will send it: held-out worlds of the context at the subgoal's start).  Otherwise the head's success
      over ``decide`` + ``decide_fresh`` is above the base head's, and not below it on ``decide_fresh`` (a head
      that learnt C_fail's world by heart can win those copies and lose every new world of the context).
      ``if_better`` admits these.
    * ``safe``: the head dies on no larger share of the decision copies than the base head (``deaths``:
      the rate of copies whose agent reached 0 health within the subgoal's budget without the subgoal).
      ``if_better_safe`` admits heads that are both.  Ours, not the paper's: Eq. 13's reward does not price a
      death, but in a task a death ends the episode, while a failed subgoal can be replanned.

    * with ``level > 0``, ``better`` also needs a strict improvement by a one-sided exact sign test on the
      paired decision copies (every head meets the same copies under the same keys, ``Pipeline.own_contexts``):
      wins (the head solves a copy the base head does not) against losses, ``p <= level``
      (:func:`one_sided_sign_p`); a tie is refused.  ``p_better`` is recorded either way.

    Args:
      own: one entry of ``Pipeline.own_contexts`` (success rates per set and head; per-copy ``outcomes``;
        ``deaths`` per set and head, absent in checks made before deaths were counted, where ``safe`` is None).
      level: the sign test's level (``PipelineConfig.insert_level``; 0: no test, the rates alone).
    Returns:
      {"better": bool, "safe": bool | None, "p_better": float | None}.
    """
    sets = decision_sets(own)
    tot = lambda h: sum(own[s][h] for s in sets)  # noqa: E731
    better = tot("expert") > tot("base")
    if "decide_fresh" in sets:
        better = better and own["decide_fresh"]["expert"] >= own["decide_fresh"]["base"]
    p_better = None
    out = own.get("outcomes")
    if out is not None:
        pairs = [(e, b) for s in sets for e, b in zip(out[s]["expert"], out[s]["base"])]
        p_better = one_sided_sign_p(sum(e and not b for e, b in pairs), sum(b and not e for e, b in pairs))
    if level > 0:
        if p_better is None:
            raise ValueError("insert_level > 0 needs the own-context check's per-copy outcomes")
        better = better and p_better <= level
    d = own.get("deaths")
    safe = None if d is None else bool(sum(d[s]["expert"] for s in sets) <= sum(d[s]["base"] for s in sets))
    return {"better": bool(better), "safe": safe, "p_better": p_better}


def admits(policy: str, decision: dict) -> bool:
    """Whether insertion ``policy`` (``PipelineConfig.insert``) admits a head with this ``insertion_decision``."""
    if policy == "always":
        return True
    if policy == "if_better":
        return decision["better"]
    if policy == "if_better_safe":
        if decision["safe"] is None:
            raise ValueError("insert='if_better_safe' needs the own-context check's death counts")
        return decision["better"] and decision["safe"]
    raise ValueError(f"insert={policy!r} is not an insertion policy")


def adapt_round(pipe: Pipeline, st: AdaptState, worlds: Worlds, seed: int, *, monolithic: bool,
                consolidate: bool | None = None, progress=None, bars=None) -> AdaptState:
    """One adaptation round (module docstring, steps 1-4).  Pure in its inputs: the keys come
    from ``(seed, round)``, so a resumed run repeats exactly what an uninterrupted one does.

    monolithic: also train ``st.mono`` (the full fine-tuning baseline) on the same contexts;
    consolidate: merge experts (Sec. 3.4); ``None`` takes ``pipe.cfg.consolidate`` (False is
    Fig. 6's no-merge arm); progress: a callable taking the controller episode's env steps done (or
    None); bars: ``bars(desc, total, unit)`` -> a context manager with ``update(n)`` (a progress bar,
    ``moec_jax.infra.io.Progress``) for the PPO and own-context phases, or None for silence."""
    r, m, cfg = st.round, pipe.cfg.moec, pipe.cfg
    consolidate = cfg.consolidate if consolidate is None else consolidate
    n_before = len(pipe.attribution)
    wall, t0 = {}, time.perf_counter()
    res = pipe.episode(stream_key(seed, ADAPT_STREAM, r), worlds, st.memory, progress=progress,
                       stage=f"round {r}")
    wall["episode"] = time.perf_counter() - t0
    for e in pipe.attribution.entries[n_before:]:
        st.attribution.append([e.psi, e.code, e.memory_size, r, e.source])
    memory = pipe.update_stats(st.memory, res)
    env_steps = st.env_steps + res.env_steps
    merges, passes = [], 0  # passes: consolidation passes run in this round
    # Idle point 1 (the episode is over, stats and keys updated): consolidate if T_c steps passed.
    if consolidate and env_steps - st.last_consolidation >= m.consolidate_every:
        memory, mg = _consolidate(pipe, memory, st, stream_key(seed, BC_STREAM, r, 0))
        merges += [{**x, "at": "after the episode"} for x in mg]
        st.last_consolidation = env_steps
        passes += 1
        st.count_curve.append([env_steps, int(np.asarray(memory.valid).sum())])
    # Growth gates (Eq. 9-10) at every control failure (psi = 1) pair (g_i, z_i) of the episode.
    carry = res.carry
    n_fail, cand, chosen = growth_candidates(pipe, memory, carry)
    g = carry.fail_row[:, 1]
    rows = np.asarray(carry.fail_row)
    fail_world = np.asarray(carry.fail_world)
    B = cfg.max_new_experts
    idx = np.asarray(chosen + [0] * (B - len(chosen)))  # fixed B rows: one compiled shape
    init_heads = pipe._init_heads(memory, g[idx], carry.fail_z[idx], pipe.base_params["head"]) if chosen else None
    heads, trained = [], []
    bank = held = split = gen = None
    if chosen:  # head-only PPO of every new expert at once, vmapped over the B stacked heads
        keys = jnp.stack([stream_key(seed, PPO_STREAM, r, j) for j in range(B)])
        states_b = jax.tree.map(lambda x: x[idx], carry.fail_state)
        params_b = jax.tree.map(lambda x: x[fail_world[idx]], worlds.params)
        t0 = time.perf_counter()
        if cfg.ppo_starts == "subgoal_start":  # issue #43: start where the head will act, in new worlds
            batches = -(-len(chosen) * cfg.start_worlds // pipe.n)
            with _bar(bars, f"round {r}: worlds to the subgoal starts", batches, "batch") as bar:
                bank, held, split, gen = subgoal_start_sets(pipe, stream_key(seed, START_STREAM, r), worlds, memory,
                                                            fail_world[idx], rows[idx], states_b, len(chosen),
                                                            progress=None if bar is None else bar.update)
            env_steps += gen["env_steps"]
            wall["subgoal_starts"], t0 = time.perf_counter() - t0, time.perf_counter()
        with _bar(bars, f"round {r}: PPO of {len(chosen)} experts", len(chosen) * cfg.ppo_updates, "update") as bar:
            results = pipe.train_heads(keys, init_heads, states_b, params_b, rows[idx], len(chosen),
                                       progress=None if bar is None else bar.update, bank=bank)
        wall["ppo"], t0 = time.perf_counter() - t0, time.perf_counter()
        env_steps += len(chosen) * cfg.ppo_envs * m.rollout_len * (cfg.ppo_updates + 1)
        # Own-context check (held-out copies of C_fail and fresh worlds of its context): base vs new head,
        # every new head in one batched rollout.
        new_heads = jax.tree.map(lambda *xs: jnp.stack(xs), *([h for h, _, _ in results]
                                                             + [pipe.base_params["head"]] * (B - len(chosen))))
        base_b = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), pipe.base_params["head"])
        own_total = int(pipe.own_budgets(states_b, rows[idx], len(chosen)).max())
        with _bar(bars, f"round {r}: own-context check", own_total, "step") as bar:
            owns = pipe.own_contexts(jnp.stack([stream_key(seed, OWN_STREAM, r, j) for j in range(B)]),
                                     {"base": base_b, "expert": new_heads}, states_b, params_b, rows[idx],
                                     len(chosen), progress=None if bar is None else bar.update, starts=held)
        wall["own_context"], t0 = time.perf_counter() - t0, time.perf_counter()
    for j, i in enumerate(chosen):
        w = int(fail_world[i])
        state_w = jax.tree.map(lambda x, i=i: x[i], carry.fail_state)
        row = np.asarray(carry.fail_row[i])
        head, metrics, sample = results[j]
        heads.append(head)
        own = owns[j]
        # The insertion decision reads only the decide copies of C_fail and of fresh worlds of the context.
        decision = insertion_decision(own, cfg.insert_level)
        trained.append({"world": int(w), "task": worlds.names[w], "subgoal": row_text(row), "ppo": metrics,
                        "sample": sample, "own": own, "own_before": own["report"]["base"],
                        "own_after": own["report"]["expert"], "better_on_decide": decision["better"],
                        "safe_on_decide": decision["safe"], "p_better_on_decide": decision["p_better"],
                        "admitted": admits(cfg.insert, decision),
                        "context": context_words(state_w),
                        **({"start_before": own["start"]["base"], "start_after": own["start"]["expert"],
                            "start_worlds": {"played": cfg.start_worlds, "reached": split[j]["reached"],
                                             "bank": len(split[j]["bank"]),
                                             **{k: split[j][k] for k in ("trail", "trail_worlds", "hashes")
                                                if k in split[j]}}}
                           if split is not None else {})})
        if progress is not None:
            progress(0)
    mono_metrics = None
    if chosen and monolithic and st.mono is not None:  # the same contexts and budget for the shared policy
        mono_updates = pipe.mono_updates(len(chosen), B)
        with _bar(bars, f"round {r}: full fine-tuning PPO", mono_updates, "update") as bar:
            st.mono, mono_metrics = pipe.train_mono(stream_key(seed, PPO_STREAM, r, B), st.mono, states_b,
                                                    params_b, rows[idx], len(chosen),
                                                    progress=None if bar is None else bar.update, bank=bank)
        mono_metrics.pop("curve", None)
        wall["mono"] = time.perf_counter() - t0
    inserted_slots = []
    if chosen:
        pad = B - len(chosen)
        stack = jax.tree.map(lambda *xs: jnp.stack(xs), *(heads + [pipe.base_params["head"]] * pad))
        want = np.arange(B) < len(chosen)
        want &= np.array([t["admitted"] for t in trained] + [False] * pad)  # the insertion policy
        memory, info, ok = pipe._grow(memory, g[idx], carry.fail_z[idx], stack, jnp.int32(env_steps),
                                      jnp.asarray(want))
        slots, ok = np.asarray(info.slot), np.asarray(ok)
        for j, t in enumerate(trained):
            t["inserted"] = bool(ok[j] and want[j])
            if ok[j] and want[j]:
                s = int(slots[j])
                t["slot"] = s
                inserted_slots.append(s)
                st.bc_store[s] = t.pop("sample")
                # stats_k (Sec. 3.3; its first values are ours): the head's held-out outcomes on the decide
                # fresh worlds of its context (at the subgoal's start with ppo_starts="subgoal_start"), where
                # routing will use it (its training episodes, or copies of C_fail, would flatter a head that learnt
                # one world by heart), the last history_len kept.
                seq = t["own"]["outcomes"][decision_sets(t["own"])[-1]]["expert"]
                memory = pipe.push_outcomes(memory, [(s, ok_) for ok_ in seq[-m.history_len:]])
            else:
                t.pop("sample")
    st.count_curve.append([env_steps, int(np.asarray(memory.valid).sum())])
    # Idle point 2 (the new experts are in): consolidate if T_c steps passed since the last time.
    if consolidate and env_steps - st.last_consolidation >= m.consolidate_every:
        memory, mg = _consolidate(pipe, memory, st, stream_key(seed, BC_STREAM, r))
        merges += [{**x, "at": "after growth"} for x in mg]
        st.last_consolidation = env_steps
        passes += 1
        st.count_curve.append([env_steps, int(np.asarray(memory.valid).sum())])
    st.history.append({
        "round": r, "env_steps": env_steps, "success_rate": float(res.success.mean()),
        "mean_return": float(res.ret.mean()),
        "failures": int(res.failures.sum()), "planning": int(res.planning.sum()), "control": int(res.control.sum()),
        "control_failures_kept": n_fail, "control_failure_worlds": int(len(set(fail_world[:n_fail].tolist()))),
        "control_failures_dropped": int(carry.fail_n) - n_fail, "growth_candidates": len(cand),
        "distinct_candidates": len(chosen), "trained": trained, "mono": mono_metrics,
        "wall_s": {k: round(v, 1) for k, v in wall.items()},
        "inserted": inserted_slots, "merges": merges, "consolidation_passes": passes,
        **({"subgoal_starts": {"batches": gen["episodes"], "env_steps": gen["env_steps"],
                               "played": int(gen["reached"].size), "reached": int(gen["reached"].sum())}}
           if gen is not None else {}),
        "experts": int(np.asarray(memory.valid).sum()),
        # Eq. 23's two gates for the closest same-subgoal pairs at the end of the round (why merges did not happen).
        "merge_gates": [{"subgoal": content.TAG_NAMES[x["g"]], **{k: v for k, v in x.items() if k != "g"}}
                        for x in consolidation.merge_gates(memory, m)],
        "expert_episodes": len(res.expert_episodes),
        "judge": pipe.attribution.sources(n_before),
        "expert_episode_success": float(np.mean([ok for _, ok in res.expert_episodes])) if res.expert_episodes else None,
    })
    st.memory, st.env_steps, st.round = memory, env_steps, r + 1
    return st


def subgoal_start_sets(pipe: Pipeline, key, worlds: Worlds, memory, world_ids, rows, cfail, n: int, progress=None):
    """Issue #43's start states for the B contexts of a round's new heads (the first ``n`` real): fresh worlds of
    each failing world's task and context played to the failing subgoal's start (``Pipeline.subgoal_starts``,
    ``start_worlds`` per context), split into the held-out check's two sets and the PPO bank
    (``starts.split_starts``: disjoint worlds).  A context none of whose worlds reached the start (or a padding
    row) falls back to copies of its C_fail (``cfail`` EnvState [B]), logged.

    With ``ppo_trail_slots`` the bank also carries each head's reverse-curriculum starts (``starts.trail_starts``,
    at most ``trail_bank``, evenly over its sorted trail; ``Pipeline.start_states``), and each split dict their
    count ``trail`` and the bank worlds they came from ``trail_worlds``.

    -> (bank: (EnvState [B, M], i32 [B] real entries) or with trails (EnvState [B, M + Mt], i32 [B], i32 [B] real
    trail starts, i32 [B, Mt] each one's bank entry), held EnvState [B, 2, own_copies] (start, decide_start),
    split: per real context ``split_starts``' dict, the generation's dict)."""
    cfg = pipe.cfg
    B = int(np.shape(rows)[0])
    gen = pipe.subgoal_starts(key, worlds, np.asarray(world_ids)[:n], np.asarray(rows)[:n], memory, cfg.start_worlds,
                              progress=progress)
    bank_n = cfg.ppo_start_bank if cfg.ppo_cfail_envs < cfg.ppo_envs else 0
    split = starts_lib.split_starts(gen["reached"], gen["context"], n, cfg.own_copies, bank_n)
    T = int(gen["reached"].size)
    pool = jax.tree.map(lambda a, c: np.concatenate([np.asarray(a), np.asarray(c)]), gen["states"], jax.device_get(cfail))
    E, M = cfg.own_copies, max(1, bank_n)
    held_ix = np.tile((T + np.arange(B))[:, None, None], (1, 2, E))
    bank_ix = np.tile((T + np.arange(B))[:, None], (1, M))
    sizes = np.zeros(B, np.int32)
    for j, sp_ in enumerate(split):
        if sp_["reached"] == 0:
            pipe.log(f"[adapt] no fresh world of context {j} reached its subgoal's start; its head trains and is "
                     "checked on copies of C_fail")
            continue
        held_ix[j, 0], held_ix[j, 1] = sp_["start"], sp_["decide_start"]
        sp_["hashes"] = {k: [gen["world_hash"][i] for i in sp_[k]] for k in ("bank", "start", "decide_start")}
        if sp_["bank"]:
            bank_ix[j, :len(sp_["bank"])] = sp_["bank"]
            sizes[j] = len(sp_["bank"])
    take = lambda ix: jax.tree.map(lambda x: jnp.asarray(x[ix]), pool)  # noqa: E731
    bank = (take(bank_ix), sizes)
    trail, Mt = gen.get("trail"), cfg.trail_bank
    if trail is not None and Mt:  # reverse-curriculum starts along the bank worlds' successful segments
        t_ix = np.zeros((B, Mt, 2), np.int64)  # (world, ring slot); padding entries are never laid out
        t_sizes, t_src = np.zeros(B, np.int32), np.zeros((B, Mt), np.int32)
        for j, sp_ in enumerate(split):
            pairs = starts_lib.trail_starts(sp_["bank"], trail["ok"], trail["at"], trail["end"])
            if len(pairs) > Mt:  # evenly over the sorted trail, from nearest the success to farthest
                pairs = [pairs[i] for i in np.round(np.linspace(0, len(pairs) - 1, Mt)).astype(int)]
            sp_["trail"], sp_["trail_worlds"] = len(pairs), len({t for t, _ in pairs})
            if pairs:
                where = {w: b for b, w in enumerate(sp_["bank"])}
                t_ix[j, :len(pairs)] = pairs
                t_src[j, :len(pairs)] = [where[t] for t, _ in pairs]
                t_sizes[j] = len(pairs)
        picked = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[t_ix[..., 0], t_ix[..., 1]]), trail["states"])
        bank = (jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), bank[0], picked), sizes, t_sizes, t_src)
    return bank, take(held_ix), split, gen


def _bar(bars, desc: str, total: int, unit: str):
    """``bars(desc, total, unit)``, or a context yielding None when ``bars`` is None."""
    return contextlib.nullcontext() if bars is None else bars(desc, total, unit)


def growth_candidates(pipe: Pipeline, memory, carry):
    """The control failures of an episode that pass the growth gates (Eq. 9-10) on a motor subgoal (the
    heads' job; craft / smelt / place / equip belong to the macro executor), and those of them with
    distinct (g, z) pairs, at most ``max_new_experts`` (``_distinct_contexts``).

    carry: the controller's carry after the episode (its failure buffer).  -> (failures kept, candidate
    indices into the buffer, chosen indices)."""
    m, cfg = pipe.cfg.moec, pipe.cfg
    n_fail = min(int(carry.fail_n), int(carry.fail_world.shape[0]))
    gate = jax.device_get(pipe._gate(memory, carry.fail_row[:, 1], carry.fail_z))
    rows = np.asarray(carry.fail_row)
    motor = np.isin(rows[:, 0], [task_lib.VERB[v] for v in task_lib.MOTOR_VERBS])
    cand = [i for i in range(n_fail) if motor[i] and gate.grow[i]]
    chosen = _distinct_contexts(cand, rows, np.asarray(carry.fail_z), m.delta_novel, cfg.max_new_experts)
    return n_fail, cand, chosen


def context_words(state) -> dict:
    """The failure context in words (per-expert report): biome, light, depth, time of day."""
    from envs.types import BIOMES
    s = jax.device_get(state)
    surface = int(np.asarray(s.heightmap)[int(s.pos[0]), int(s.pos[2])])
    return {"biome": BIOMES[int(s.biome)], "time": int(s.time), "y": int(s.pos[1]),
            "below_surface": surface - int(s.pos[1]), "health": float(s.health)}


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
