"""Planning errors on purpose, replanning, and an optional LLM planner.

In the paper the planner is an LLM whose mistakes the judge attributes to planning
(psi = 0, Sec. 3.3, Eq. 8 / Eq. 20) and repairs by replanning.  Our default planner
(:mod:`moec_jax.scripted.planner`) is exact, so the judge's planning branch would never be
exercised; :class:`PlanErrorInjector` corrupts graph-planner plans the way an LLM
planner errs:

* ``drop``: a prerequisite subgoal is removed;
* ``count``: a subgoal's (absolute) count is lowered, so too little is gathered or
  crafted for the steps after it;
* ``swap``: two adjacent subgoals trade places, so a consumer runs before its producer.

Each kind is applied to a plan with its own probability (at most once per kind and
plan, seeded ``numpy`` RNG).  With ``detectable=True`` (default) only corruptions
that :func:`moec_jax.scripted.planner.replay` reports as a shortfall are chosen (a corruption
that still works is not a planning error).

:func:`replan` rebuilds a plan from the *current* inventory with the graph planner
(psi = 0 triggers replanning).  :class:`LLMPlanner` asks an OpenAI-compatible
endpoint (:mod:`moec_jax.infra.llm_client`) for a JSON list of subgoals, validates every
row with :func:`envs.tasks.subgoal_row`, and falls back to the graph planner (logged)
on any failure.
"""
from __future__ import annotations

import dataclasses
import logging
from typing import NamedTuple, Sequence

import numpy as np

from envs import content, tasks as task_lib
from moec_jax.scripted import planner
from moec_jax.infra.llm_client import ChatClient, ResponseCache, extract_json, prompt_hash
from moec_jax.scripted.planner import Subgoal

log = logging.getLogger(__name__)

ERROR_KINDS = ("drop", "count", "swap")


@dataclasses.dataclass(frozen=True)
class PlanErrorConfig:
    """Per-plan probabilities of each corruption, in [0, 1]; ``seed`` for the RNG."""

    drop_rate: float = 0.0
    count_rate: float = 0.0
    swap_rate: float = 0.0
    seed: int = 0
    detectable: bool = True

    def __post_init__(self):
        for k in ERROR_KINDS:
            v = getattr(self, f"{k}_rate")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"PlanErrorConfig.{k}_rate={v!r} must be a number in [0, 1]")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"PlanErrorConfig.seed={self.seed!r} must be an int")

    def rate(self, kind: str) -> float:
        if kind not in ERROR_KINDS:
            raise content.unknown_name_error("plan error kind", kind, ERROR_KINDS)
        return float(getattr(self, f"{kind}_rate"))


class InjectedError(NamedTuple):
    kind: str  # one of ERROR_KINDS
    index: int  # position in the plan before the change
    detail: str


def _as_inventory(inventory) -> np.ndarray:
    if inventory is None:
        return np.zeros((content.NUM_ITEMS,), np.int32)
    if isinstance(inventory, dict):
        return task_lib.inventory_vector(inventory)
    inv = np.asarray(inventory, np.int32)
    if inv.shape != (content.NUM_ITEMS,):
        raise ValueError(f"inventory must have shape ({content.NUM_ITEMS},), got {inv.shape}")
    return inv


_CRAFT_TABLE = next(j for j, r in enumerate(content.RECIPES) if r.name == "craft_crafting_table")


def executor_replay(plan: Sequence[Subgoal], inventory, max_repairs: int = 4):
    """:func:`moec_jax.scripted.planner.replay` with the macro executor's own repair.

    The macro executor (:mod:`moec_jax.scripted.macro`, step 2) crafts a crafting table from
    planks when a 3x3 recipe needs one and none is held, so a plan that lacks only the
    table is not a planning error in the world.  Returns (inventory, fuel_credit,
    shortfall) like ``replay``, with the shortfall index in ``plan``'s numbering.
    """
    inv0 = _as_inventory(inventory)
    plan, inserted = list(plan), 0
    for _ in range(max_repairs + 1):
        inv, credit, short = planner.replay(plan, inv0)
        if short is None:
            return inv, credit, None
        i, missing = short
        can_table = planner.np_can_craft(inv.astype(np.int32), credit, False, False)[_CRAFT_TABLE]
        if set(missing) != {"crafting_table"} or not can_table:
            return inv, credit, (i - inserted, missing)
        plan.insert(i, Subgoal("craft", "crafting_table", 1))
        inserted += 1
    return inv, credit, (i - inserted, missing)


def _breaks(plan: list[Subgoal], inv: np.ndarray) -> bool:
    return executor_replay(plan, inv)[2] is not None


def _candidates(kind: str, plan: list[Subgoal], inv: np.ndarray, detectable: bool):
    """(index, new plan, detail) for every way to apply ``kind`` once."""
    out = []
    last = len(plan) - 1  # the final subgoal is the task itself, never a prerequisite
    for i in range(len(plan)):
        if kind == "drop" and i < last:
            new = plan[:i] + plan[i + 1:]
            out.append((i, new, f"dropped {plan[i]}"))
        elif kind == "count" and i < last and plan[i].count > 1:
            for c in range(1, plan[i].count):
                g = dataclasses.replace(plan[i], count=c)
                out.append((i, plan[:i] + [g] + plan[i + 1:], f"{plan[i]} -> x{c}"))
        elif kind == "swap" and i < last:
            new = plan[:i] + [plan[i + 1], plan[i]] + plan[i + 2:]
            out.append((i, new, f"swapped {plan[i]} <-> {plan[i + 1]}"))
    if detectable:
        out = [c for c in out if _breaks(c[1], inv)]
    return out


def inject_errors(plan: Sequence[Subgoal], config: PlanErrorConfig, rng: np.random.Generator,
                  inventory=None) -> tuple[list[Subgoal], list[InjectedError]]:
    """Corrupt ``plan`` (not modified) per ``config``; returns (new plan, errors applied).

    Kinds are tried in :data:`ERROR_KINDS` order, each with probability
    ``config.<kind>_rate``; the RNG is drawn the same number of times whatever the
    plan, so the same seed gives the same decisions across plans.  ``inventory`` is
    the plan's starting inventory (``[NUM_ITEMS]`` or ``{item: count}``, default
    empty), used by the ``detectable`` check.
    """
    inv = _as_inventory(inventory)
    new, errors = list(plan), []
    for kind in ERROR_KINDS:
        hit, pick = rng.random() < config.rate(kind), rng.random()
        if not hit:
            continue
        cands = _candidates(kind, new, inv, config.detectable)
        if not cands:
            continue
        i, new, detail = cands[int(pick * len(cands))]
        errors.append(InjectedError(kind, i, detail))
    return new, errors


class PlanErrorInjector:
    """Stateful wrapper: one seeded RNG, a history of what was injected.

    ``injector(plan, inventory) -> plan``; ``injector.history`` lists
    ``(plan before, errors)`` per call.
    """

    def __init__(self, config: PlanErrorConfig):
        self.config = config
        self.rng = np.random.default_rng(config.seed)
        self.history: list[tuple[list[Subgoal], list[InjectedError]]] = []

    def __call__(self, plan: Sequence[Subgoal], inventory=None) -> list[Subgoal]:
        new, errors = inject_errors(plan, self.config, self.rng, inventory)
        self.history.append((list(plan), errors))
        if errors:
            log.debug("injected planning errors: %s", "; ".join(e.detail for e in errors))
        return new


class Goal(NamedTuple):
    """What a plan must reach: ``count`` of ``target`` (item or tag), equipped if ``equip``."""

    target: str
    count: int = 1
    equip: bool = False


def as_goal(task) -> Goal:
    """A :class:`Goal` from a task name (else an item / tag name: one of it), an ``envs.tasks.Task``,
    a Goal or a (target, count, equip) tuple."""
    if isinstance(task, Goal):
        return task
    if isinstance(task, str):
        if task not in task_lib.TASK:
            content.tag_id(task)  # validates the item / tag name
            return Goal(task)
        task = task_lib.get_task(task)
    if isinstance(task, task_lib.Task):
        return Goal(task.target, task.count, task.require_equip)
    return Goal(*task)


def held_inventory(inventory, equipped=None) -> np.ndarray:
    """``[NUM_ITEMS]`` i32: inventory plus the equipped items (what ``subgoal_measure`` counts)."""
    inv = _as_inventory(inventory).astype(np.int32).copy()
    if equipped is not None:
        for item in np.asarray(equipped).reshape(-1):
            if int(item) > 0:
                inv[int(item)] += 1
    return inv


def replan(inventory, task, equipped=None) -> list[Subgoal]:
    """A fresh graph plan for ``task`` from the *current* inventory (psi = 0, Sec. 3.3).

    ``inventory`` ``[NUM_ITEMS]`` (or a dict), ``equipped`` optional ``[3]`` item ids
    (counted as held).  For an equip goal whose item is already equipped the plan is
    empty.  Raises ``planner.PlanningError`` when the target is unreachable.
    """
    g = as_goal(task)
    inv = held_inventory(inventory, equipped)
    plan = planner.plan_target(g.target, g.count, inv, equip=g.equip)
    worn = set() if equipped is None else {int(x) for x in np.asarray(equipped).reshape(-1)}
    if g.equip and content.ITEM.get(g.target, -1) in worn and plan and plan[-1].verb == "equip":
        plan = plan[:-1]
    return plan


# --------------------------------------------------------------------------- LLM planner
PLANNER_PROMPT = (
    "You are the planner of an agent in a Minecraft-like voxel world (Minecraft 1.16 recipes and tool tiers). "
    "Decompose the task into an ordered list of subgoals. Each subgoal is an object "
    '{"verb": V, "target": T, "count": N} where V is one of: ' + ", ".join(task_lib.VERBS) + ". "
    "mine/collect/kill gather items from blocks, plants or mobs; craft/smelt make items (3x3 recipes need a "
    "crafting_table, smelting needs a furnace and fuel); place puts a block; equip wears an item. "
    "N is the absolute number the inventory must hold after the subgoal. Blocks need a pickaxe of their "
    "tier (stone: wooden_pickaxe, iron_ore: stone_pickaxe, diamond/gold/redstone: iron_pickaxe). "
    'Reply with JSON only: {"plan": [subgoal, ...]}.'
)


def parse_plan_reply(text: str) -> list[Subgoal]:
    """Subgoals from an LLM reply (``{"plan": [...]}`` or a bare list); ValueError/KeyError if invalid."""
    obj = extract_json(text)
    items = obj.get("plan") if isinstance(obj, dict) else obj
    if not isinstance(items, list) or not items:
        raise ValueError(f"reply has no non-empty subgoal list: {text[:200]!r}")
    plan = []
    for it in items:
        if not isinstance(it, dict) or not {"verb", "target", "count"} <= set(it):
            raise ValueError(f"subgoal {it!r} is not an object with verb, target, count")
        count = it["count"]
        if isinstance(count, bool) or not isinstance(count, int):
            raise ValueError(f"subgoal {it!r}: count must be an int")
        task_lib.subgoal_row(str(it["verb"]), str(it["target"]), count)  # validates names and count
        plan.append(Subgoal(str(it["verb"]), str(it["target"]), count))
    if len(plan) > planner.MAX_PLAN:
        raise ValueError(f"plan has {len(plan)} subgoals, more than {planner.MAX_PLAN}")
    return plan


class LLMPlanner:
    """Plans through an OpenAI-compatible endpoint; the graph planner is the logged fallback.

    ``plan(task, inventory, equipped=None, summary="") -> (plan, source)`` with source
    ``"llm"``, ``"llm-cache"`` or ``"graph"`` (fallback).  ``summary`` is the judge's
    diagnostic (Sigma of Eq. 8) when replanning.  The LLM plan is only checked for
    well-formed rows, not for consistency: its mistakes are for the judge to find.
    """

    def __init__(self, client: ChatClient, cache: ResponseCache | None = None):
        self.client = client
        self.cache = cache if cache is not None else ResponseCache(client.config.cache_path)
        self.fallbacks = 0

    def messages(self, goal: Goal, inv: np.ndarray, summary: str = "") -> list[dict]:
        have = ", ".join(f"{content.ITEM_NAMES[i]} x{int(c)}" for i, c in enumerate(inv) if c > 0) or "empty"
        user = f"Task: obtain {goal.count} x {goal.target}{' and equip it' if goal.equip else ''}.\nInventory: {have}."
        if summary:
            user += f"\nThe previous plan failed: {summary}"
        return [{"role": "system", "content": PLANNER_PROMPT}, {"role": "user", "content": user}]

    def plan(self, task, inventory=None, equipped=None, summary: str = "") -> tuple[list[Subgoal], str]:
        g = as_goal(task)
        inv = held_inventory(inventory, equipped)
        msgs = self.messages(g, inv, summary)
        key = prompt_hash(self.client.config.model, msgs)
        text, source = self.cache.get(key), "llm-cache"
        try:
            if text is None:
                text, source = self.client.complete(msgs), "llm"
            plan = parse_plan_reply(text)
        except Exception as e:  # LLMError, malformed JSON, invalid rows: never fatal
            self.fallbacks += 1
            log.warning("LLM planner failed (%s); falling back to the graph planner", e)
            return replan(inv, g), "graph"
        if source == "llm":
            self.cache.put(key, text)
        return plan, source
