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


def tag_counts(inventory: jax.Array) -> jax.Array:
    """``[NUM_TAGS]`` i32: how many items of each tag the ``[NUM_ITEMS]`` inventory holds."""
    members = T["tag_members"]  # [T, M]
    return jnp.where(members > 0, inventory[members], 0).sum(-1)


def _take_amounts(inventory: jax.Array, tags: jax.Array, need: jax.Array):
    """Greedy consumption of ``need[j]`` items of tag ``tags[j]``, members in tag order.

    Returns member item ids ``[J, M]`` and amounts ``[J, M]`` to remove.
    """
    members = T["tag_members"][tags]  # [J, M]
    avail = jnp.where(members > 0, inventory[members], 0)
    before = jnp.cumsum(avail, -1) - avail
    take = jnp.clip(need[:, None] - before, 0, avail)
    return members, take


def fuel_choice(inventory: jax.Array):
    """First fuel in ``content.FUEL_ORDER`` that the inventory holds.

    Returns (item id i32, value f32 items smelted per unit, available bool).
    """
    have = inventory[T["fuel_item"]] > 0
    idx = jnp.argmax(have)
    return T["fuel_item"][idx], T["fuel_value"][idx], have.any()


def can_craft(inventory: jax.Array, fuel_credit: jax.Array, table_near: jax.Array,
              furnace_near: jax.Array) -> jax.Array:
    """``[NUM_RECIPES]`` bool: which recipes can be executed now.

    A recipe needs every input (tags count any member), a crafting table within reach
    for 3x3 recipes, and for smelting a furnace within reach and fuel: either credit
    left from fuel already burnt, or a fuel item that is not needed as an input.
    """
    counts = tag_counts(inventory)
    have = (counts[T["rec_in_tag"]] >= T["rec_in_cnt"]).all(-1)
    station = (~T["rec_table"] | table_near) & (~T["rec_furnace"] | furnace_near)
    # Fuel left after the inputs are taken out (smelting recipes only).
    after = jax.vmap(lambda tg, c: consume(inventory, tg, c))(
        T["rec_in_tag"][SMELT_IDS], T["rec_in_cnt"][SMELT_IDS])
    fuel_ok = (fuel_credit >= 1.0) | (after[:, T["fuel_item"]] > 0).any(-1)
    fuel_ok = jnp.ones((content.NUM_RECIPES,), bool).at[SMELT_IDS].set(fuel_ok)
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
