"""Inventory arithmetic: tag counts, recipe feasibility, crafting, smelting fuel.

All functions are branch-free over fixed-size tables (``content.TABLES``) so they
vectorise across recipes and ``vmap`` across worlds.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import content

T = content.DEVICE_TABLES  # device arrays on first use
SMELT_IDS = np.flatnonzero(content.TABLES["rec_furnace"])


def _recipes_by_tag() -> np.ndarray:
    """``[NUM_TAGS, R_MAX]`` i32 ids of the recipes producing a member of each tag, primary
    (data) rows first, padded with -1 (host-side table, shared by the planner and the macro executor)."""
    rows = []
    for tag in range(content.NUM_TAGS):
        members = {int(m) for m in content.TABLES["tag_members"][tag] if m > 0}
        ids = [j for j, r in enumerate(content.RECIPES) if content.ITEM[r.output] in members]
        ids.sort(key=lambda j: content.RECIPES[j].source != "data")
        rows.append(ids)
    out = np.full((content.NUM_TAGS, max(1, max(map(len, rows)))), -1, np.int32)
    for t, ids in enumerate(rows):
        out[t, : len(ids)] = ids
    out.setflags(write=False)
    return out


RECIPES_BY_TAG = _recipes_by_tag()


def _tag_index() -> tuple[np.ndarray, np.ndarray]:
    """(``[NUM_TAGS]`` i32 index of each tag's count in ``_counts_ext``, ``[K]`` i32 ids of the tags with more
    than one member).  Most tags are one item (124 of 129), so their count is that item's slot; only the K
    multi-member tags need a sum, and an empty tag reads a trailing zero."""
    members = content.TABLES["tag_members"]
    size = (members > 0).sum(-1)
    multi = np.flatnonzero(size > 1).astype(np.int32)
    index = np.full((content.NUM_TAGS,), content.NUM_ITEMS + len(multi), np.int32)  # empty -> the zero slot
    single = size == 1
    index[single] = members[single].max(-1)
    index[multi] = content.NUM_ITEMS + np.arange(len(multi))
    index.setflags(write=False)
    multi.setflags(write=False)
    return index, multi


TAG_INDEX, MULTI_TAGS = _tag_index()


def _counts_ext(inventory: jax.Array) -> jax.Array:
    """``[NUM_ITEMS + K + 1]`` i32: the inventory, then the K multi-member tags' counts, then 0 (``_tag_index``)."""
    members = content.TABLES["tag_members"][MULTI_TAGS]  # [K, M] host constant
    multi = jnp.where(members > 0, inventory[members], 0).sum(-1)
    return jnp.concatenate([inventory, multi.astype(inventory.dtype), jnp.zeros((1,), inventory.dtype)])


def tag_counts(inventory: jax.Array) -> jax.Array:
    """``[NUM_TAGS]`` i32: how many items of each tag the ``[NUM_ITEMS]`` inventory holds (the sum over the
    tag's members; computed through ``_counts_ext`` so that only the multi-member tags are summed)."""
    return _counts_ext(inventory)[TAG_INDEX]


def _take_amounts(inventory: jax.Array, tags: jax.Array, need: jax.Array):
    """Greedy consumption of ``need[j]`` items of tag ``tags[j]``, members in tag order.

    Returns member item ids ``[J, M]`` and amounts ``[J, M]`` to remove.
    """
    members = T["tag_members"][tags]  # [J, M]
    avail = jnp.where(members > 0, inventory[members], 0)
    # What the members before each one hold: a masked sum, not a cumsum (which a CPU runs as a reduce-window
    # thunk of its own, two per step); integers, so the same numbers.
    m = members.shape[-1]
    earlier = np.arange(m)[None, :] < np.arange(m)[:, None]  # [M, M]: column k before row m
    before = jnp.sum(jnp.where(earlier, avail[..., None, :], 0), -1, dtype=avail.dtype)
    take = jnp.clip(need[:, None] - before, 0, avail)
    return members, take


def fuel_choice(inventory: jax.Array):
    """First fuel in ``content.FUEL_ORDER`` that the inventory holds.

    Returns (item id i32, value f32 items smelted per unit, available bool).
    """
    have = inventory[T["fuel_item"]] > 0
    idx = jnp.argmax(have)
    return T["fuel_item"][idx], T["fuel_value"][idx], have.any()


def _fuel_sharing_recipes() -> tuple[int, ...]:
    """Smelting recipes whose inputs can be fuel items (charcoal from logs): only for these can taking the
    inputs out leave no fuel; for every other smelting recipe the fuel left is the fuel held."""
    fuel = {int(f) for f in content.TABLES["fuel_item"]}
    out = []
    for j in SMELT_IDS:
        tags = content.TABLES["rec_in_tag"][j][content.TABLES["rec_in_cnt"][j] > 0]
        items = {int(m) for t in tags for m in content.TABLES["tag_members"][t] if m > 0}
        if items & fuel:
            out.append(int(j))
    return tuple(out)


FUEL_SHARING = _fuel_sharing_recipes()
COUNT_BOUND = 1 << 20  # counts below this add up exactly in float32 across a tag's members


def _recipe_inputs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The recipes' inputs as two 0/1 matrices: (``[NUM_ITEMS, K]`` f32 members of each distinct (tag, count)
    input, ``[K]`` f32 its count, ``[K, NUM_RECIPES]`` f32 which recipes name it)."""
    tags, cnts = content.TABLES["rec_in_tag"], content.TABLES["rec_in_cnt"]
    keys = sorted({(int(t), int(c)) for t, c in zip(tags[cnts > 0], cnts[cnts > 0])})
    members = content.TABLES["tag_members"]
    sel = np.zeros((content.NUM_ITEMS, len(keys)), np.float32)
    for k, (t, _) in enumerate(keys):
        sel[members[t][members[t] > 0], k] = 1.0
    inc = np.zeros((len(keys), content.NUM_RECIPES), np.float32)
    for r in range(content.NUM_RECIPES):
        for t, c in zip(tags[r], cnts[r]):
            if c > 0:
                inc[keys.index((int(t), int(c))), r] = 1.0
    for a in (sel, inc):
        a.setflags(write=False)
    return sel, np.array([c for _, c in keys], np.float32), inc


INPUT_MEMBERS, INPUT_COUNT, INPUT_RECIPES = _recipe_inputs()
_IS_SMELT = np.asarray(content.TABLES["rec_furnace"], bool)
_RECIPE_ID = np.arange(content.NUM_RECIPES)


def can_craft(inventory: jax.Array, fuel_credit: jax.Array, table_near: jax.Array,
              furnace_near: jax.Array) -> jax.Array:
    """``[NUM_RECIPES]`` bool: which recipes can be executed now.

    A recipe needs every input (tags count any member), a crafting table within reach
    for 3x3 recipes, and for smelting a furnace within reach and fuel: either credit
    left from fuel already burnt, or a fuel item that is not needed as an input.

    Written for the CPU (the action mask runs every step): each distinct input's tag count is one float32
    matmul of the inventory with a 0/1 member matrix and the short inputs per recipe a second one
    (``_recipe_inputs``); the gather of 91 x 4 counts it replaced was a fifth of a step at 64 worlds.  Exact
    for counts below ``COUNT_BOUND`` (a tag's members then add up below 2**24; a count at or above it reads
    as ``COUNT_BOUND - 1``, and a negative one, which no step makes, as 0).  The fuel left after the inputs
    is the fuel held except for ``FUEL_SHARING``'s recipes, the only ones whose inputs are fuel, each consumed
    alone.  Equal to the all-recipe NumPy rule (``tests/envs/test_env_rules.py``).
    """
    held = jnp.clip(inventory, 0, COUNT_BOUND - 1).astype(jnp.float32) @ INPUT_MEMBERS  # [K] each input's tag count
    have = ((held < INPUT_COUNT).astype(jnp.float32) @ INPUT_RECIPES) == 0  # [R] no input short
    station = (~T["rec_table"] | table_near) & (~T["rec_furnace"] | furnace_near)
    credit = fuel_credit >= 1.0
    fuel_ok = jnp.where(_IS_SMELT, credit | (inventory[T["fuel_item"]] > 0).any(), True)
    for j in FUEL_SHARING:  # static, one recipe (charcoal) in 1.16.5's data
        after = consume(inventory, T["rec_in_tag"][j], T["rec_in_cnt"][j])
        fuel_ok = jnp.where(_RECIPE_ID == j, credit | (after[T["fuel_item"]] > 0).any(), fuel_ok)
    return have & station & fuel_ok


def can_craft_one(inventory: jax.Array, fuel_credit: jax.Array, table_near: jax.Array,
                  furnace_near: jax.Array, recipe: jax.Array) -> jax.Array:
    """bool: ``can_craft(...)[recipe]`` for one recipe id (i32), without the other recipes' work.

    The step needs only the chosen recipe's feasibility; ``can_craft`` checks all of them and takes the
    fuel left after every smelting recipe's inputs (a fifth of a step at 64 worlds).
    """
    tags, need = T["rec_in_tag"][recipe], T["rec_in_cnt"][recipe]
    have = (tag_counts(inventory)[tags] >= need).all()
    table, furnace = T["rec_table"][recipe], T["rec_furnace"][recipe]
    station = (~table | table_near) & (~furnace | furnace_near)
    after = consume(inventory, tags, need)
    fuel_ok = ~furnace | (fuel_credit >= 1.0) | (after[T["fuel_item"]] > 0).any()
    return have & station & fuel_ok


def consume(inventory: jax.Array, tags: jax.Array, need: jax.Array) -> jax.Array:
    """Inventory after removing ``need[j]`` of each tag ``tags[j]`` (``[J]`` i32 each)."""
    members, take = _take_amounts(inventory, tags, need)
    return inventory.at[members.reshape(-1)].add(-take.reshape(-1))


def apply_recipe(inventory: jax.Array, fuel_credit: jax.Array, recipe: jax.Array, ok: jax.Array):
    """Execute recipe ``recipe`` (i32) if ``ok``; returns (inventory, fuel_credit).

    Smelting consumes one unit of fuel credit, burning the first fuel item of
    ``content.FUEL_ORDER`` when the credit is below one (a plank adds 1.5, coal 8).
    """
    inv = consume(inventory, T["rec_in_tag"][recipe], T["rec_in_cnt"][recipe])
    smelt = T["rec_furnace"][recipe]
    burn = smelt & (fuel_credit < 1.0)
    # Fuel goes in before the product comes out (a player never burns the fresh
    # charcoal), so it is chosen from the inventory without the output.
    fuel_item, fuel_val, _ = fuel_choice(inv)
    inv = inv.at[fuel_item].add(-burn.astype(jnp.int32))
    inv = inv.at[T["rec_out"][recipe]].add(T["rec_out_cnt"][recipe])
    credit = fuel_credit + jnp.where(burn, fuel_val, 0.0) - jnp.where(smelt, 1.0, 0.0)
    inv = jnp.where(ok, inv, inventory)
    credit = jnp.where(ok, credit, fuel_credit)
    return inv, credit
