"""Graph planner: plans for every task, replay consistency, hand-checked plans, bad names."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from envs import content, crafting, tasks
from moec_jax.scripted import planner


@pytest.fixture(scope="module")
def all_plans():
    return {t.name: planner.plan_task(t) for t in tasks.TASKS}


def test_plans_for_all_tasks_fit_capacity(all_plans):
    assert len(all_plans) == 77
    for name, plan in all_plans.items():
        assert 1 <= len(plan) <= planner.MAX_PLAN, name
        rows, n = planner.plan_array(plan)
        assert rows.shape == (planner.MAX_PLAN, 3) and n == len(plan)
        assert (rows[n:] == planner.NOOP_ROW).all()


def test_every_plan_replays_and_yields_the_target(all_plans):
    """Replaying each plan with the world's crafting rules never lacks an input and ends with the target."""
    for name, plan in all_plans.items():
        t = tasks.get_task(name)
        inv, _, short = planner.replay(plan, tasks.inventory_vector(t.init_inventory))
        assert short is None, (name, short)
        assert planner.np_tag_counts(inv)[content.tag_id(t.target)] >= t.count, name
        if t.require_equip:
            assert plan[-1].verb == "equip"


def test_replay_catches_a_wrong_order_and_a_dropped_step():
    """The replay check can fail: a swapped order or a missing prerequisite is reported."""
    plan = planner.plan_target("wooden_pickaxe")
    swapped = [plan[0], plan[2], plan[1]] + plan[3:]  # sticks before planks
    _, _, short = planner.replay(swapped, np.zeros(content.NUM_ITEMS, np.int32))
    assert short is not None and short[0] == 1 and "planks" in short[1]
    dropped = [g for g in plan if g.target != "crafting_table"]
    _, _, short = planner.replay(dropped, np.zeros(content.NUM_ITEMS, np.int32))
    assert short is not None and "crafting_table" in short[1]


def test_hand_checked_plans():
    stick = planner.plan_target("stick")
    assert [str(g) for g in stick] == ["mine logs x1", "craft planks x4", "craft stick x4"]
    # Wooden pickaxe: 3 planks + 2 sticks (1 craft of 2 planks) + a table (4 planks) = 9 planks -> 3 logs.
    wp = planner.plan_target("wooden_pickaxe")
    assert [str(g) for g in wp] == ["mine logs x3", "craft planks x12", "craft stick x4",
                                    "craft crafting_table x1", "craft wooden_pickaxe x1"]
    # Iron tools need the stone pickaxe first, which needs the wooden one.
    names = [g.target for g in planner.plan_target("iron_ingot")]
    assert names.index("wooden_pickaxe") < names.index("stone_pickaxe") < names.index("iron_ore") < names.index("iron_ingot")
    # A held pickaxe of a high enough tier removes the tool chain.
    names = [g.target for g in planner.plan_target("iron_ingot", inventory={"iron_pickaxe": 1})]
    assert "wooden_pickaxe" not in names and "stone_pickaxe" not in names
    # Already holding the target: nothing to do.
    assert planner.plan_target("stick", inventory={"stick": 4}) == []


def test_bad_names_and_unreachable_targets_fail_clearly():
    with pytest.raises(KeyError, match="diamond_pickaxe"):
        planner.plan_task("diamond_pickax")
    with pytest.raises(KeyError, match="Unknown item or tag"):
        planner.plan_target("mithril")
    with pytest.raises(planner.PlanningError, match="bone"):
        planner.plan_target("bone")  # no skeletons in our world
    with pytest.raises(ValueError, match="count"):
        planner.plan_target("stick", 0)
    with pytest.raises(ValueError, match="capacity"):
        planner.plan_array(planner.plan_target("iron_pickaxe"), capacity=3)


def test_numpy_mirror_matches_the_world_rules():
    rng = np.random.default_rng(0)
    for _ in range(20):
        inv = rng.integers(0, 4, content.NUM_ITEMS).astype(np.int32)
        inv[rng.random(content.NUM_ITEMS) < 0.6] = 0
        credit = float(rng.choice([0.0, 0.5, 1.5]))
        table, furnace = bool(rng.random() < 0.5), bool(rng.random() < 0.5)
        np.testing.assert_array_equal(planner.np_tag_counts(inv), np.asarray(crafting.tag_counts(jnp.asarray(inv))))
        ok_np = planner.np_can_craft(inv, credit, table, furnace)
        ok_jx = np.asarray(crafting.can_craft(jnp.asarray(inv), jnp.float32(credit), table, furnace))
        np.testing.assert_array_equal(ok_np, ok_jx)
        for r in np.flatnonzero(ok_np)[:5]:
            a_inv, a_cr = planner.np_apply_recipe(inv, credit, int(r))
            b_inv, b_cr = crafting.apply_recipe(jnp.asarray(inv), jnp.float32(credit), jnp.int32(r), jnp.bool_(True))
            np.testing.assert_array_equal(a_inv, np.asarray(b_inv))
            assert a_cr == pytest.approx(float(b_cr))


def test_smelting_never_burns_its_own_product():
    """Fuel goes in before the product comes out: smelting charcoal with planks keeps the charcoal."""
    inv = jnp.zeros((content.NUM_ITEMS,), jnp.int32).at[content.ITEM["oak_log"]].set(1).at[content.ITEM["oak_planks"]].set(1)
    r = content.RECIPE["smelt_charcoal"]
    out, credit = crafting.apply_recipe(inv, jnp.float32(0.0), jnp.int32(r), jnp.bool_(True))
    assert int(out[content.ITEM["charcoal"]]) == 1 and int(out[content.ITEM["oak_planks"]]) == 0
    assert float(credit) == pytest.approx(0.5)
