"""The benchmark as data: 73 tasks in 9 groups (paper Tables 7-15) plus 4 short subgoals.

Each task compiles to an :class:`envs.types.EnvParams` (initial inventory, success
item and count, equip requirement, step limit, biome distribution, summoned mobs),
so a batch of tasks is one stacked pytree.

Step limits (paper Table 5, in this world's steps): tasks whose from-scratch plan
stays at the surface tier (Wooden, Stone, Decoration, Food and the four subgoals)
are *short* (1500 steps); tasks that need iron tools or ores (Iron, Redstone,
Golden, Diamond, Armor) are *long* (12000 steps).

Subgoals are integer rows ``(verb, target_tag, count)`` over
mine / collect / kill / craft / smelt / place / equip with a pure check of
progress and completion between two states (:func:`subgoal_progress`,
:func:`subgoal_done`).  Completion follows JARVIS-1's plans: the inventory holds
at least ``count`` of the target (tags such as ``logs`` count any member).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, contexts as contexts_lib, crafting
from envs.types import BIOMES, EnvParams, EnvState, NUM_BIOMES

GROUPS = ("Wooden", "Stone", "Iron", "Redstone", "Golden", "Diamond", "Armor", "Decoration", "Food", "Subgoal")
SHORT_GROUPS = ("Wooden", "Stone", "Decoration", "Food", "Subgoal")
SHORT_STEPS, LONG_STEPS = 1500, 12000  # Table 5
_BIOME_PREF = {  # data "biome" column -> our biome distribution
    "Plains/Forest": {"plains": 0.5, "forest": 0.5},
    "Forest": {"forest": 1.0},
    "Flower Forest": {"flower_forest": 1.0},
    "Plains": {"plains": 1.0},
}
_SUBGOAL_BIOMES = {"plains": 0.5, "forest": 0.5}

VERBS = ("mine", "collect", "kill", "craft", "smelt", "place", "equip")
VERB = {v: i for i, v in enumerate(VERBS)}
MOTOR_VERBS = ("mine", "collect", "kill")


@dataclass(frozen=True)
class Task:
    name: str
    group: str
    instruction: str
    target: str  # item or tag name
    count: int
    require_equip: bool
    init_inventory: dict = field(default_factory=dict)
    biomes: dict = field(default_factory=dict)
    mobs: dict = field(default_factory=dict)

    @property
    def horizon(self) -> str:
        return "short" if self.group in SHORT_GROUPS else "long"

    @property
    def max_steps(self) -> int:
        return SHORT_STEPS if self.horizon == "short" else LONG_STEPS


def _load_tasks() -> tuple[Task, ...]:
    out = []
    for t in content.DATA["tasks"]:
        ((target, count),) = t["success"].items()
        env = t.get("jarvis_repo_env") or {}
        mobs = {m["mob"]: int(m["number"]) for m in env.get("mobs", [])}
        biomes = _SUBGOAL_BIOMES if t["group"] == "Subgoal" else _BIOME_PREF[t["biome"]]
        out.append(Task(
            name=t["name"], group=t["group"], instruction=t["instruction"],
            target=target, count=int(count), require_equip=t["group"] == "Armor",
            init_inventory=dict(t["initial_inventory"]), biomes=dict(biomes), mobs=mobs,
        ))
    return tuple(out)


TASKS: tuple[Task, ...] = _load_tasks()
TASK = {t.name: t for t in TASKS}
BENCHMARK_TASKS = tuple(t for t in TASKS if t.group != "Subgoal")
assert len(TASKS) == 77 and len(BENCHMARK_TASKS) == 73


def get_task(name: str) -> Task:
    if not isinstance(name, str):
        raise TypeError(f"task name must be a str (one of {len(TASK)} tasks, e.g. 'wooden_pickaxe'), "
                        f"got {name!r}")
    if name not in TASK:
        raise content.unknown_name_error("task", name, TASK)
    return TASK[name]


def tasks_in(selector: str) -> tuple[Task, ...]:
    """Tasks for ``all``, a group name (case-insensitive) or a task name."""
    if selector == "all":
        return TASKS
    groups = {g.lower(): g for g in GROUPS}
    if selector.lower() in groups:
        return tuple(t for t in TASKS if t.group == groups[selector.lower()])
    if selector in TASK:
        return (TASK[selector],)
    raise content.unknown_name_error("task or group", selector, list(TASK) + list(GROUPS) + ["all"])


def inventory_vector(items: dict) -> np.ndarray:
    """``[NUM_ITEMS]`` i32 counts from ``{item name: count}`` (names validated)."""
    v = np.zeros((content.NUM_ITEMS,), np.int32)
    for n, c in items.items():
        if int(c) < 0:
            raise ValueError(f"inventory count for {n!r} must be >= 0, got {c}")
        v[content.item_id(n)] += int(c)
    return v


def biome_vector(biomes: dict) -> np.ndarray:
    v = np.zeros((NUM_BIOMES,), np.float32)
    for b, p in biomes.items():
        if b not in BIOMES:
            raise content.unknown_name_error("biome", b, BIOMES)
        v[BIOMES.index(b)] = p
    if v.sum() <= 0:
        raise ValueError(f"biome distribution {biomes} has no mass")
    return v / v.sum()


def task_params(task: str | Task, base: EnvParams | None = None, *, biome: str | None = None,
                context=None) -> EnvParams:
    """EnvParams for ``task`` (a name or Task); ``biome`` overrides the task's preference; ``context`` (a name
    of ``envs.contexts.CONTEXTS`` or a ``Context``) moves its biomes, start time, hostile spawn rate, ore
    abundance and mobs (``None`` fields keep the task's)."""
    if not isinstance(task, (str, Task)):
        raise TypeError(f"task_params: task must be a task name or a Task, got {task!r}")
    t = get_task(task) if isinstance(task, str) else task
    ctx = None if context is None else contexts_lib.get_context(context)
    if biome is not None and ctx is not None and ctx.biomes is not None:
        raise ValueError(f"task_params: biome={biome!r} and context={ctx.name!r} both set the biome; give one")
    base = EnvParams.default() if base is None else base
    mobs = np.zeros((content.NUM_MOB_TYPES,), np.int32)
    for m, n in (*t.mobs.items(), *(ctx.mobs.items() if ctx else ())):
        mobs[content.mob_id(m)] += n
    biomes = {biome: 1.0} if biome else (ctx.biomes if ctx is not None and ctx.biomes is not None else t.biomes)
    out = base.replace(
        biome_probs=jnp.asarray(biome_vector(biomes)),
        init_inventory=jnp.asarray(inventory_vector(t.init_inventory)),
        target_tag=jnp.int32(content.tag_id(t.target)),
        target_count=jnp.int32(t.count),
        require_equip=jnp.bool_(t.require_equip),
        max_steps=jnp.int32(t.max_steps),
        task_mobs=jnp.asarray(mobs),
    )
    if ctx is not None:
        moved = {"start_time": (ctx.start_time, jnp.int32), "hostile_spawn_rate": (ctx.hostile_spawn_rate, jnp.float32),
                 "ore_abundance": (ctx.ore_abundance, jnp.float32)}
        out = out.replace(**{k: dtype(v) for k, (v, dtype) in moved.items() if v is not None})
    return out


def stack_params(params: list[EnvParams]) -> EnvParams:
    """Stack per-world params along a leading batch axis (for ``vmap`` over tasks)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)


# --------------------------------------------------------------------------- subgoals
def subgoal_row(verb: str, target: str, count: int = 1) -> np.ndarray:
    """``[3]`` i32 row (verb id, target tag id, count); names are validated."""
    if verb not in VERB:
        raise content.unknown_name_error("verb", verb, VERBS)
    if count < 1:
        raise ValueError(f"subgoal count must be >= 1, got {count}")
    tag = content.tag_id(target)
    if verb == "place" and content.TAG_NAMES[tag] not in content.PLACEABLE:
        raise content.unknown_name_error("placeable item", target, content.PLACEABLE)
    if verb == "equip" and content.TAG_NAMES[tag] not in content.EQUIPPABLE:
        raise content.unknown_name_error("equippable item", target, content.EQUIPPABLE)
    return np.array([VERB[verb], tag, count], np.int32)


SUBGOALS = {  # the paper's four short subgoals (Table 3, Fig. 5)
    "seeds": subgoal_row("collect", "wheat_seeds", 1),
    "dirt": subgoal_row("mine", "dirt", 1),
    "flower": subgoal_row("collect", "flower", 1),
    "log": subgoal_row("mine", "logs", 1),
}

_PLACE_TAGS = np.array([content.TAG[p] for p in content.PLACEABLE], np.int32)


def subgoal_measure(state: EnvState, row: jax.Array) -> jax.Array:
    """i32 the quantity a subgoal row counts in ``state`` (held items, placed blocks, equipped)."""
    verb, tag = row[0], row[1]
    held = state.inventory.at[state.equipped].add(jnp.where(state.equipped > 0, 1, 0))
    have = crafting.tag_counts(held)[tag]
    placed = jnp.sum(jnp.where(jnp.asarray(_PLACE_TAGS) == tag, state.placed, 0))
    item = crafting.T["tag_members"][tag, 0]
    equipped = (state.equipped == item).any().astype(jnp.int32)
    return jnp.where(verb == VERB["place"], placed, jnp.where(verb == VERB["equip"], equipped, have))


def subgoal_done(state: EnvState, row: jax.Array) -> jax.Array:
    """bool: subgoal ``row`` is complete in ``state`` (measure >= count)."""
    return subgoal_measure(state, row) >= row[2]


def subgoal_progress(before: EnvState, after: EnvState, row: jax.Array) -> jax.Array:
    """i32 how much the counted quantity rose from ``before`` to ``after`` (>= 0)."""
    return jnp.maximum(subgoal_measure(after, row) - subgoal_measure(before, row), 0)
