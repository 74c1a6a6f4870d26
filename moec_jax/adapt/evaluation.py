"""The frozen evaluation protocol (Sec. 4.1) and the memory restrictions of the ablations
(Table 2's expert groups, Fig. 3's memory sizes)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from envs import content
from moec_jax.adapt import deaths
from moec_jax.adapt.pipeline import Pipeline
from moec_jax.adapt.worlds import ADAPT_STREAM, EVAL_STREAM, SOURCE_STREAM, Worlds, stream_key
from moec_jax.core import memory as mem_lib
from moec_jax.rl.rollout import group_table, task_table

# Expert groups of Table 2, by the subgoal tag an expert serves (cumulative, in this order).
EXPERT_GROUPS = {
    "log": ("logs", "oak_log"),
    "stone": ("cobblestone",),
    "iron": ("iron_ore",),
    "redstone": ("redstone",),
    "gold": ("gold_ore",),
    "diamond": ("diamond",),
}


def evaluate_frozen(pipe: Pipeline, worlds: Worlds, trials: int, memory, seed: int, cp=None, judge=None,
                    progress=None, desc: str = "", key=None, compact_min: int | None = None, on_trace=None) -> dict:
    """The frozen protocol (Sec. 4.1): one episode of every evaluation world with ``memory`` read
    only; per task success rate over its trials, per group mean +- std across tasks; per memory slot
    (``experts``) the subgoal episodes routed to it, its successes and its steps.

    cp: controller params (None: the pipeline's base controller; the full fine-tuning baseline
    passes its own); judge: a judge for this evaluation only (None: the pipeline's); key: the episode's
    key (None: the evaluation stream of ``seed``, held-out worlds; ``rerun_key(seed)`` resets the
    first adaptation round's worlds, the paper's protocol); compact_min: the episode's batch compaction
    (``Pipeline.episode``; None: the pipeline's ``cfg.compact_min``; the results are the same); on_trace: sees
    every chunk's controller trace (``Pipeline.episode``), e.g. an ``episodes.SubgoalFrom``."""
    n_before = len(pipe.attribution)
    with pipe.judge.using(judge):
        res = pipe.episode(stream_key(seed, EVAL_STREAM) if key is None else key, worlds, memory, cp=cp,
                           progress=progress, stage=desc, compact_min=compact_min, on_trace=on_trace)
    verdicts = pipe.attribution.sources(n_before)
    return summarise(res, worlds, trials, verdicts, getattr(judge or pipe.judge.judge, "name", "rule"))


def evaluate_variants(pipe: Pipeline, worlds: Worlds, trials: int, memory, masks, seed: int, names, progress=None,
                      key=None, on_trace=None) -> list[dict]:
    """The frozen protocol for V variants of ``memory`` that differ only in their live slots
    (``masks`` bool ``[V, K]``, e.g. ``restrict_memory``'s masks and the base controller's empty one),
    in one episode of V copies of ``worlds`` (``Pipeline.episode(masks=...)``): every copy sees the
    resets, action noise and env keys a separate ``evaluate_frozen`` of its masked memory would, so
    each result is that evaluation's, up to the float rounding of a larger batch (``ControllerSpec.copies``;
    bitwise on XLA's CPU backend in the tests, at the default and at -O0 optimisation, and on the default preset).  ``names [V]`` label each copy's judge verdicts (their
    ``stage``; ``world`` within the copy).  ``on_trace``: sees every chunk's trace of all ``V x N`` rows, copy
    ``v``'s worlds in rows ``v N .. (v + 1) N - 1``.  Returns one ``evaluate_frozen`` dict per variant."""
    masks = np.asarray(masks, bool)
    if len(names) != masks.shape[0]:
        raise ValueError(f"{len(names)} names for {masks.shape[0]} masks")
    n_before, r_before = len(pipe.attribution), len(pipe.judge.records)
    V, n = masks.shape[0], worlds.n
    res = pipe.episode(stream_key(seed, EVAL_STREAM) if key is None else key, worlds, memory, progress=progress,
                       stage="+".join(names), masks=masks, on_trace=on_trace)
    log = pipe.attribution
    # Verdicts as a separate evaluation of each variant would have logged them: its stage, its world index.
    log.entries[n_before:] = [dataclasses.replace(e, stage=names[e.world // n], world=e.world % n)
                              for e in log.entries[n_before:]]
    for rec in pipe.judge.records[r_before:]:
        rec.stage, rec.world = names[rec.world // n], rec.world % n
    out = []
    for v in range(V):
        verdicts = log.sources(n_before, stage=names[v])
        r = summarise(res.copy(v, V), worlds, trials, verdicts, getattr(pipe.judge.judge, "name", "rule"))
        out.append(r | {"experts_live": int(np.sum(np.asarray(memory.valid) & masks[v]))})
    return out


def summarise(res, worlds: Worlds, trials: int, verdicts: dict, judge_name: str) -> dict:
    """An evaluation's dict from its ``EpisodeResult`` (``evaluate_frozen``'s fields)."""
    names = worlds.names[::trials]  # task-major: one name per task
    per_task = task_table(names, trials, res.success, res.steps, np.asarray(worlds.params.max_steps))
    usage = res.usage.reshape(-1, trials, res.usage.shape[-1]).sum(1)
    for i, name in enumerate(names):  # where each task's steps went: memory experts, base head, macro executor
        per_task[name].update(expert_steps=int(usage[i, :-2].sum()), base_steps=int(usage[i, -2]),
                              macro_steps=int(usage[i, -1]))
    # Per memory slot: the subgoal episodes it was routed to, how many it completed, its steps.
    experts = {}
    for slot, ok in res.expert_episodes:
        e = experts.setdefault(str(int(slot)), {"episodes": 0, "successes": 0, "steps": 0})
        e["episodes"] += 1
        e["successes"] += int(bool(ok))
    for k in np.nonzero(res.usage[:, :-2].sum(0))[0]:
        experts.setdefault(str(int(k)), {"episodes": 0, "successes": 0, "steps": 0})["steps"] = int(res.usage[:, k].sum())
    ends = world_ends(res.success, res.steps, worlds.params.max_steps)
    by_context = {}
    if worlds.contexts is not None:  # per context over its worlds (envs.contexts), beside the per-task table
        ok = np.asarray(res.success, bool)
        for c in dict.fromkeys(worlds.contexts):
            m = np.asarray([x == c for x in worlds.contexts])
            by_context[c] = {"worlds": int(m.sum()), "success_rate": float(ok[m].mean())}
        by_context = {"contexts": by_context, "world_context": list(worlds.contexts)}
    return {**by_context, "tasks": per_task, "groups": group_table(per_task), "episodes": int(worlds.n), "experts": experts,
            "world_success": [bool(x) for x in res.success],  # task-major, the same worlds for every variant
            "world_steps": [int(x) for x in res.steps],  # controller steps each world played (its row's live share)
            "world_end": ends,
            "world_death": deaths.world_deaths(res.last, ends) if res.last is not None else [None] * len(ends),
            "world_experts": world_experts(res),
            **({"world_hash": list(res.world_hash)} if res.world_hash is not None else {}),  # starts.world_hashes
            "failures": int(res.failures.sum()), "planning": int(res.planning.sum()),
            "control": int(res.control.sum()), "expert_episodes": len(res.expert_episodes),
            "judge": {"backend": judge_name, **verdicts}}


def world_ends(success, steps, limits) -> list[str]:
    """How each world's episode ended: ``solved``; ``died`` (ended before its step limit without the task: in
    VoxelCraft an episode ends only by success, death or the limit, ``rollout.track_outcome``); or ``limit``
    (a death on the very last allowed step is counted here too: the steps alone cannot tell it apart)."""
    return ["solved" if ok else "died" if s < lim else "limit"
            for ok, s, lim in zip(np.asarray(success, bool), np.asarray(steps), np.asarray(limits))]


def world_experts(res) -> list[list[list[int]]]:
    """Per world (task-major, ``world_success``'s order) the memory slots it ran, as ``[slot, steps,
    episodes, successes]`` rows in slot order: its steps on the slot's head and the subgoal episodes routed
    to it there, with how many it completed; ``[]`` for a world that only ran the base head and the macro
    executor.  What pairs an expert with the base controller on the very worlds it was routed in
    (``experiments.report.expert_attribution``)."""
    usage = np.asarray(res.usage)[:, :-2]
    if res.expert_episodes and len(res.expert_worlds or ()) != len(res.expert_episodes):
        raise ValueError(f"{len(res.expert_episodes)} expert episodes but {len(res.expert_worlds or ())} worlds for them")
    eps = np.zeros(usage.shape + (2,), np.int64)
    for (slot, ok), w in zip(res.expert_episodes, res.expert_worlds or ()):
        eps[int(w), int(slot)] += (1, int(bool(ok)))
    used = (usage > 0) | (eps[..., 0] > 0)
    return [[[int(k), int(usage[w, k]), int(eps[w, k, 0]), int(eps[w, k, 1])] for k in np.nonzero(used[w])[0]]
            for w in range(usage.shape[0])]


PROTOCOLS = ("held_out", "rerun", "source")


def protocol_key(protocol: str, seed: int):
    """The evaluation episode's key under ``protocol``: ``held_out`` (the evaluation stream: worlds
    adaptation never saw), ``rerun`` (Sec. 4.1: "after adaptation, we reset the environment and re-run
    the episode with the updated expert library": the worlds of the first adaptation round, reset) or
    ``source`` (a stream of its own, for held-out worlds of the source contexts: the context-shift track
    asks whether adapting to the target contexts cost anything where the base was trained)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol={protocol!r} is not one of {PROTOCOLS}")
    if protocol == "source":
        return stream_key(seed, SOURCE_STREAM)
    return stream_key(seed, EVAL_STREAM) if protocol == "held_out" else stream_key(seed, ADAPT_STREAM, 0)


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
