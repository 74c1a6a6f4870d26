"""The graph planner: the recipe graph of :mod:`envs.content` turned into an ordered subgoal list.

This is the default planner of the controller (the paper's LLM planner role, Sec. 3.1:
a task becomes subgoals ``g_1..g_n``); it is host-side Python, run once per task
before the jitted scan, and its output is a fixed-shape ``[P, 3]`` i32 array of
subgoal rows (verb, target tag, count) as in :func:`envs.tasks.subgoal_row`.

Method (JARVIS-1-style plans, made exact for our recipe table):

1. *Graph*: each resource (an item or a tag such as ``planks``) is produced by a
   primary recipe (craft / smelt), or gathered (mine / collect / kill).  Edges go to
   recipe inputs (consumed), to the station a recipe needs (crafting table,
   furnace: kept, placed and picked up again by the macro executor), to the fuel of
   smelting (planks, burnt), and to the pickaxe tier a block needs (kept).
2. *Demand*: in a topological order (consumers before producers) each resource's
   total demand is accumulated, the initial inventory subtracted, and the number of
   crafts ``ceil(net / output)`` pushed to its inputs.
3. *Emission*: producers before consumers, each subgoal with an *absolute* count
   (the inventory holds at least ``count`` after it), which is what
   :func:`envs.tasks.subgoal_done` checks.
4. *Verification*: the plan is replayed on the inventory with the world's own
   crafting rules (:mod:`envs.crafting`, fuel order included); a shortfall is added
   to the demand and the plan rebuilt (at most a few rounds), so every plan this
   module returns satisfies every recipe's inputs in order.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs import content, crafting, tasks as task_lib

# Tags that a plan names as one resource, and the member that gathering produces.
TAG_GATHER = {"logs": "oak_log", "small_flowers": "dandelion", "coals": "coal",
              "stone_crafting_materials": "cobblestone", "stone_tool_materials": "cobblestone"}
# Tags produced by crafting any of their members; the macro executor picks the feasible recipe.
TAG_CRAFT = {"planks": ("logs", 1, 4)}
# Pickaxe that first reaches each tier (a block's ``min_tier``), cheapest first.
PICKAXE_FOR_TIER = {1: "wooden_pickaxe", 2: "stone_pickaxe", 3: "iron_pickaxe", 4: "diamond_pickaxe"}
FUEL = "planks"  # what the planner gathers to burn (a player's choice without coal)
NOOP_ROW = np.array([-1, 0, 0], np.int32)  # padding row of a plan array
MAX_PLAN = 32  # static plan capacity P


@dataclass(frozen=True)
class Subgoal:
    """One plan step: the inventory holds at least ``count`` of ``target`` afterwards."""

    verb: str  # one of envs.tasks.VERBS
    target: str  # item or tag name
    count: int

    def row(self) -> np.ndarray:
        return task_lib.subgoal_row(self.verb, self.target, self.count)

    def __str__(self) -> str:
        return f"{self.verb} {self.target} x{self.count}"


class PlanningError(ValueError):
    """The recipe graph cannot reach a target from the given inventory."""


# --------------------------------------------------------------------------- the graph
def canonical(name: str) -> str:
    """Resolve aliases (``flower`` -> ``small_flowers``) and one-member tags
    (``stone_tool_materials`` -> ``cobblestone``), validating the name, so that one
    resource has one node and its demand is counted once."""
    tag = content.tag_id(name)
    members = [int(m) for m in content.TABLES["tag_members"][tag] if m > 0]
    if len(members) == 1:
        return content.ITEM_NAMES[members[0]]
    return content.TAG_NAMES[tag]


def _primary_recipe(item: str):
    for r in content.RECIPES:
        if r.output == item and r.source == "data":
            return r
    return None


def _gather_info(item: str):
    """(verb, pickaxe tier) for a gathered item; the tier from the blocks that drop it."""
    if item in content.DATA["items"]:
        kind = content.DATA["items"][item]["kind"]
        verb = {"mine": "mine", "collect": "collect", "kill": "kill"}.get(kind)
    else:  # world items (birch/spruce logs, gravel, sandstone, snowball)
        verb = "mine"
    if verb is None:
        return None
    if verb == "kill":
        if not any(item == d[0] for m in content.MOBS for d in m.drops):
            return None
        return verb, 0
    tiers = [b.min_tier for b in content.BLOCKS if b.drop == item and b.breakable
             and b.name not in ("cobblestone", "oak_planks", "crafting_table", "furnace")]
    if not tiers:
        return None
    return verb, min(tiers)


def method(res: str):
    """How resource ``res`` is obtained.

    Returns one of ``("gather", verb, tier)``, ``("craft", verb, inputs, out_count,
    station)`` (``inputs`` a tuple of (resource, count)), or raises PlanningError when
    our world has no way to get it (e.g. ``bone``: no skeletons).
    """
    if res in TAG_GATHER:
        verb, tier = _gather_info(TAG_GATHER[res])
        return ("gather", verb, tier)
    if res in TAG_CRAFT:
        src, n_in, n_out = TAG_CRAFT[res]
        return ("craft", "craft", ((src, n_in),), n_out, "none")
    kind = content.DATA["items"].get(res, {}).get("kind")
    if kind in ("craft", "smelt"):
        r = _primary_recipe(res)
        return ("craft", r.kind, tuple((canonical(t), c) for t, c in r.inputs), r.count, r.station)
    g = _gather_info(res)
    if g is None:
        raise PlanningError(f"no way to obtain {res!r} in this world (no recipe, block or mob drops it)")
    return ("gather",) + g


def _deps(res: str):
    """(resource, kind) edges: kind 'use' (consumed), 'keep' (station / tool)."""
    m = method(res)
    out = []
    if m[0] == "craft":
        out += [(r, "use") for r, _ in m[2]]
        if m[4] != "none":
            out.append((m[4], "keep"))
        if m[1] == "smelt":
            out.append((FUEL, "use"))
    elif m[2] > 0:
        out.append((PICKAXE_FOR_TIER[m[2]], "keep"))
    return out


def held_tier(inv: np.ndarray) -> int:
    tiers = np.asarray(content.TABLES["tool_tier"][0])
    return int(np.max(np.where(inv > 0, tiers, 0)))


def _tag_count(inv: np.ndarray, res: str) -> int:
    return int(np_tag_counts(inv)[content.TAG[res]])


# --------------------------------------------------------------------------- planning
def _topo(target: str, inv: np.ndarray) -> list[str]:
    """Post-order (producers first) of the resources the target depends on."""
    order, seen, stack = [], set(), set()

    def visit(r):
        if r in seen:
            return
        if r in stack:
            raise PlanningError(f"recipe cycle through {r!r}")
        stack.add(r)
        for d, kind in _deps(r):
            if kind == "keep" and d.endswith("_pickaxe") and held_tier(inv) >= _tier_of(d):
                continue  # a good enough pickaxe is already held
            visit(d)
        stack.discard(r)
        seen.add(r)
        order.append(r)

    visit(target)
    return order


def _tier_of(pickaxe: str) -> int:
    return int(content.TABLES["tool_tier"][0][content.ITEM[pickaxe]])


# When a plan needs a specific wood (oak_planks, oak_log), all its wood is planned as
# oak: generic planks are consumed oak-first, so mixing woods would starve the
# oak-only recipe (barrel, composter, oak_fence, oak_boat).
WOOD_SPECIFIC = {"planks": "oak_planks", "logs": "oak_log"}


def _build(target: str, count: int, inv: np.ndarray, extra: dict) -> list[Subgoal]:
    order = _topo(target, inv)
    if any(r in WOOD_SPECIFIC.values() for r in order) and any(r in WOOD_SPECIFIC for r in order):
        return _build_subst(target, count, inv, extra, order)
    return _build_order(target, count, inv, extra, order, {})


def _build_subst(target, count, inv, extra, order):
    sub = WOOD_SPECIFIC
    merged = []
    for r in order:
        r2 = sub.get(r, r)
        if r2 not in merged:
            merged.append(r2)
    # Producers must still come first: oak_log before oak_planks before their consumers.
    merged.sort(key=lambda r: min(i for i, o in enumerate(order) if sub.get(o, o) == r))
    return _build_order(target, count, inv, {sub.get(k, k): v for k, v in extra.items()}, merged, sub)


def _build_order(target, count, inv, extra, order, sub) -> list[Subgoal]:
    need = {r: 0 for r in order}
    need[target] = count
    crafts = {}
    for r in reversed(order):  # consumers before producers
        have = _tag_count(inv, r)
        net = max(0, need[r] + extra.get(r, 0) - have)
        m = method(r)
        if m[0] == "craft":
            n = math.ceil(net / m[3])
            crafts[r] = n
            for d, c in m[2]:
                need[sub.get(d, d)] += n * c
            if m[4] != "none" and n > 0:
                need[m[4]] = max(need[m[4]], 1)
            if m[1] == "smelt" and n > 0:
                need[sub.get(FUEL, FUEL)] += math.ceil(n / 1.5)
        else:
            crafts[r] = net
            if m[2] > 0 and net > 0 and held_tier(inv) < m[2]:
                p = PICKAXE_FOR_TIER[m[2]]
                need[p] = max(need[p], 1)
    plan, virt = [], {r: _tag_count(inv, r) for r in order}
    for r in order:  # producers first
        m = method(r)
        if crafts[r] <= 0:
            continue
        gained = crafts[r] * (m[3] if m[0] == "craft" else 1)
        virt[r] += gained
        if m[0] == "craft":
            for d, c in m[2]:
                virt[sub.get(d, d)] -= crafts[r] * c
        plan.append(Subgoal(m[1], r, virt[r]))
    return plan


# Host-side NumPy mirror of envs.crafting (same tables, same rules; tested equal), so
# that planning does not dispatch JAX ops one by one.
_TB = content.TABLES


def np_tag_counts(inv: np.ndarray) -> np.ndarray:
    m = _TB["tag_members"]
    return np.where(m > 0, inv[m], 0).sum(-1)


def np_consume(inv: np.ndarray, tags: np.ndarray, need: np.ndarray) -> np.ndarray:
    members = _TB["tag_members"][tags]
    avail = np.where(members > 0, inv[members], 0)
    before = np.cumsum(avail, -1) - avail
    take = np.clip(need[:, None] - before, 0, avail)
    out = inv.copy()
    np.add.at(out, members.reshape(-1), -take.reshape(-1))
    return out


def np_can_craft(inv: np.ndarray, credit: float, table: bool, furnace: bool) -> np.ndarray:
    counts = np_tag_counts(inv)
    have = (counts[_TB["rec_in_tag"]] >= _TB["rec_in_cnt"]).all(-1)
    station = (~_TB["rec_table"] | table) & (~_TB["rec_furnace"] | furnace)
    fuel_ok = np.ones_like(have)
    for j in crafting.SMELT_IDS:
        after = np_consume(inv, _TB["rec_in_tag"][j], _TB["rec_in_cnt"][j])
        fuel_ok[j] = credit >= 1.0 or bool((after[_TB["fuel_item"]] > 0).any())
    return have & station & fuel_ok


def np_apply_recipe(inv: np.ndarray, credit: float, r: int):
    out = np_consume(inv, _TB["rec_in_tag"][r], _TB["rec_in_cnt"][r])
    if _TB["rec_furnace"][r] and credit < 1.0:
        have = out[_TB["fuel_item"]] > 0
        k = int(np.argmax(have))
        out[_TB["fuel_item"][k]] -= 1
        credit += float(_TB["fuel_value"][k])
    if _TB["rec_furnace"][r]:
        credit -= 1.0
    out[_TB["rec_out"][r]] += _TB["rec_out_cnt"][r]
    return out, credit


def replay(plan: list[Subgoal], inventory: np.ndarray):
    """Replay ``plan`` with the world's crafting rules; gathering adds the missing amount.

    Stations are assumed placeable when their item is held (the macro executor places
    and picks them up again).  Returns (inventory, fuel_credit, shortfall) where
    shortfall is ``None`` or ``(index, {resource: missing count})``.
    """
    inv = np.asarray(inventory, np.int64).copy()
    credit = 0.0
    for i, g in enumerate(plan):
        res = canonical(g.target)
        tag = content.TAG[res]
        if g.verb in task_lib.MOTOR_VERBS:
            m = method(res)
            if m[2] > 0 and held_tier(inv) < m[2]:
                return inv, credit, (i, {PICKAXE_FOR_TIER[m[2]]: 1})
            have = int(np_tag_counts(inv)[tag])
            item = TAG_GATHER.get(res, res)
            inv[content.ITEM[item]] += max(0, g.count - have)
            continue
        if g.verb == "equip":
            if int(inv[content.ITEM[res]]) < 1:
                return inv, credit, (i, {res: 1})
            continue
        for _ in range(256):
            if int(np_tag_counts(inv)[tag]) >= g.count:
                break
            table = bool(inv[content.ITEM["crafting_table"]] > 0)
            furnace = bool(inv[content.ITEM["furnace"]] > 0)
            ok = np_can_craft(inv, credit, table, furnace)
            cands = [int(j) for j in crafting.RECIPES_BY_TAG[tag] if j >= 0 and ok[j]]
            if not cands:
                return inv, credit, (i, _missing(inv, credit, res))
            inv, credit = np_apply_recipe(inv, credit, cands[0])
    return inv, credit, None


def _missing(inv: np.ndarray, credit: float, res: str) -> dict:
    m = method(res)
    if m[0] != "craft":
        return {res: 1}
    miss = {}
    for d, c in m[2]:
        short = c - _tag_count(inv, d)
        if short > 0:
            miss[d] = short
    if m[4] != "none" and inv[content.ITEM[m[4]]] < 1:
        miss[m[4]] = 1
    if m[1] == "smelt" and credit < 1.0:
        miss.setdefault(FUEL, 1)
    return miss or {res: 1}




def plan_target(target: str, count: int = 1, inventory=None, equip: bool = False) -> list[Subgoal]:
    """Ordered subgoals that obtain ``count`` of ``target`` from ``inventory``.

    ``inventory`` is a ``[NUM_ITEMS]`` int array or ``{item: count}`` (default empty).
    ``equip`` appends an equip subgoal (Armor tasks).  Raises PlanningError (a
    ValueError) when the target cannot be reached, KeyError for unknown names.
    """
    res = canonical(target)
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if inventory is None:
        inv = np.zeros((content.NUM_ITEMS,), np.int32)
    elif isinstance(inventory, dict):
        inv = task_lib.inventory_vector(inventory)
    else:
        inv = np.asarray(inventory, np.int32)
        if inv.shape != (content.NUM_ITEMS,):
            raise ValueError(f"inventory must have shape ({content.NUM_ITEMS},), got {inv.shape}")
    extra: dict[str, int] = {}
    for _ in range(8):
        plan = _build(res, count, inv, extra)
        if equip:
            plan.append(Subgoal("equip", res, 1))
        _, _, short = replay(plan, inv)
        if short is None:
            return plan
        for r, c in short[1].items():
            extra[r] = extra.get(r, 0) + c
    raise PlanningError(f"could not build a consistent plan for {count} x {target!r}: "
                        f"last shortfall at step {short[0]} ({plan[short[0]]}): {short[1]}")


def plan_task(task: str | task_lib.Task) -> list[Subgoal]:
    """The plan for a benchmark task from its initial inventory (Tables 7-15)."""
    t = task_lib.get_task(task) if isinstance(task, str) else task
    return plan_target(t.target, t.count, t.init_inventory, equip=t.require_equip)


def plan_array(plan: list[Subgoal], capacity: int = MAX_PLAN) -> tuple[np.ndarray, int]:
    """(``[capacity, 3]`` i32 rows padded with :data:`NOOP_ROW`, length) for the jitted scan."""
    if len(plan) > capacity:
        raise ValueError(f"plan has {len(plan)} subgoals, more than the capacity {capacity}: "
                         + "; ".join(map(str, plan)))
    rows = np.tile(NOOP_ROW, (capacity, 1))
    for i, g in enumerate(plan):
        rows[i] = g.row()
    return rows, len(plan)


def format_plan(plan: list[Subgoal]) -> str:
    return " > ".join(str(g) for g in plan)
