"""Game rules on hand-built flat worlds: tools, stations, fuel, conservation, no-ops."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import B, count_blocks, flat_state, give, set_block
from envs import actions as A, content, crafting

KEY = jax.random.PRNGKey(0)


@pytest.fixture(scope="module")
def base(jit_reset, params, sp):
    st, _ = jit_reset(KEY, params)
    return flat_state(st, sp)


def act(jit_step, params, state, *names, key=KEY):
    for i, n in enumerate(names):
        state, ts = jit_step(jax.random.fold_in(key, i), state, jnp.int32(A.action_id(n)), params)
    return state


def front(state, dy=0):
    d = {0: (1, 0, 0), 1: (0, 0, 1), 2: (-1, 0, 0), 3: (0, 0, -1)}[int(state.yaw)]
    return np.asarray(state.pos) + np.array(d) + np.array([0, dy, 0])


def test_every_primary_recipe_matches_the_data_file():
    data = content.DATA["items"]
    rows = [r for r in content.RECIPES if r.source == "data"]
    assert len(rows) == 82
    for r in rows:
        it = data[r.output]
        assert r.kind == it["kind"] and r.count == it["output"] and r.station == it["station"], r.name
        assert [c for _, c in r.inputs] == list(it["inputs"].values()), r.name
        for (tag, _), item in zip(r.inputs, it["inputs"]):
            members = content.TABLES["tag_members"][content.tag_id(tag)]
            assert content.ITEM[item] in members, (r.name, tag, item)
    t = content.TABLES
    for i, r in enumerate(content.RECIPES):
        assert t["rec_out"][i] == content.ITEM[r.output] and t["rec_out_cnt"][i] == r.count


@pytest.mark.parametrize("tool,block,drop", [
    (None, "stone", None), ("wooden_pickaxe", "stone", "cobblestone"),
    ("wooden_pickaxe", "iron_ore", None), ("stone_pickaxe", "iron_ore", "iron_ore"),
    ("stone_pickaxe", "diamond_ore", None), ("iron_pickaxe", "diamond_ore", "diamond"),
    ("golden_pickaxe", "iron_ore", None), (None, "dirt", "dirt"), (None, "oak_log", "oak_log"),
])
def test_tool_tiers_gate_drops(jit_step, params, base, tool, block, drop):
    st = give(base, **({tool: 1} if tool else {}))
    cell = front(st, dy=1)
    st = set_block(st, cell, block)
    for i in range(12):
        st = act(jit_step, params, st, "attack", key=jax.random.PRNGKey(i))
    assert int(st.blocks[tuple(cell)]) == B["air"], "the block always breaks"
    inv = np.asarray(st.inventory)
    held = {content.ITEM_NAMES[i] for i in np.flatnonzero(inv)} - ({tool} if tool else set())
    assert held == ({drop} if drop else set())


def test_hits_depend_on_tool_speed(jit_step, params, base):
    cell = front(base, dy=1)
    st = set_block(base, cell, "oak_log")
    st1 = act(jit_step, params, st, "attack", "attack")
    assert int(st1.blocks[tuple(cell)]) == B["oak_log"]  # 3 hits by hand
    st2 = act(jit_step, params, give(st, iron_axe=1), "attack")
    assert int(st2.blocks[tuple(cell)]) == B["air"]  # ceil(3 / 6) = 1 hit with an iron axe


def test_mining_and_placing_conserve_blocks(jit_step, params, base):
    st = act(jit_step, params, base, "look_down")  # target the block in front-below
    n_dirt = count_blocks(st, "grass_block") + count_blocks(st, "dirt")
    st = act(jit_step, params, st, "attack", "attack")
    assert count_blocks(st, "grass_block") + count_blocks(st, "dirt") == n_dirt - 1
    assert int(st.inventory[content.ITEM["dirt"]]) == 1
    st = act(jit_step, params, st, "place_dirt")
    assert count_blocks(st, "grass_block") + count_blocks(st, "dirt") == n_dirt
    assert int(st.inventory[content.ITEM["dirt"]]) == 0


def test_station_proximity(jit_step, params, base):
    st = give(base, oak_planks=5, stick=2)
    no_table = act(jit_step, params, st, "craft_wooden_pickaxe")
    assert int(no_table.inventory[content.ITEM["wooden_pickaxe"]]) == 0
    np.testing.assert_array_equal(no_table.inventory, st.inventory)  # a no-op
    # A table far away does not count; one within reach does.
    far = set_block(st, np.asarray(st.pos) + np.array([3, 0, 0]), "crafting_table")
    assert int(act(jit_step, params, far, "craft_wooden_pickaxe").inventory[content.ITEM["wooden_pickaxe"]]) == 0
    st = give(st, crafting_table=1)
    st = act(jit_step, params, st, "place_crafting_table", "craft_wooden_pickaxe")
    inv = np.asarray(st.inventory)
    assert inv[content.ITEM["wooden_pickaxe"]] == 1
    assert inv[content.ITEM["oak_planks"]] == 2 and inv[content.ITEM["stick"]] == 0
    # 2x2 recipes need no table.
    st2 = act(jit_step, params, give(base, oak_log=1), "craft_oak_planks")
    assert int(st2.inventory[content.ITEM["oak_planks"]]) == 4


def test_tag_inputs_accept_any_member(jit_step, params, base):
    st = act(jit_step, params, give(base, birch_planks=2), "craft_stick")
    assert int(st.inventory[content.ITEM["stick"]]) == 4
    # oak_fence needs oak planks specifically.
    st = give(base, birch_planks=8, stick=2, crafting_table=1)
    st = act(jit_step, params, st, "place_crafting_table", "craft_oak_fence")
    assert int(st.inventory[content.ITEM["oak_fence"]]) == 0


def test_fuel_consumption(jit_step, params, base):
    st = give(base, furnace=1, iron_ore=5, oak_planks=2)
    st = act(jit_step, params, st, "place_furnace")
    for i in range(5):
        st = act(jit_step, params, st, "smelt_iron_ingot", key=jax.random.PRNGKey(i))
    inv = np.asarray(st.inventory)
    # 2 planks x 1.5 items each = 3 smelts; the rest are no-ops.
    assert inv[content.ITEM["iron_ingot"]] == 3 and inv[content.ITEM["iron_ore"]] == 2
    assert inv[content.ITEM["oak_planks"]] == 0 and float(st.fuel_credit) == pytest.approx(0.0)
    st = act(jit_step, params, give(st, coal=1), "smelt_iron_ingot")
    assert float(st.fuel_credit) == pytest.approx(7.0)  # coal smelts 8
    # Fuel is not taken from the recipe's own input: one log cannot be both.
    st = give(base, furnace=1, oak_log=1)
    st = act(jit_step, params, st, "place_furnace", "smelt_charcoal")
    assert int(st.inventory[content.ITEM["charcoal"]]) == 0


def test_invalid_actions_are_noops(jit_step, params, base):
    names = ["craft_diamond_pickaxe", "smelt_iron_ingot", "place_furnace", "equip_shield", "use"]
    for n in names:
        st = act(jit_step, params, base, n)
        np.testing.assert_array_equal(st.inventory, base.inventory, err_msg=n)
        np.testing.assert_array_equal(st.blocks, base.blocks, err_msg=n)
        np.testing.assert_array_equal(st.pos, base.pos, err_msg=n)


def test_action_mask_marks_feasible_recipes(jit_step, params, base):
    st, ts = jit_step(KEY, give(base, oak_log=1), jnp.int32(A.NOOP), params)
    mask = np.asarray(ts.observation.action_mask)
    assert mask[A.action_id("craft_oak_planks")] and not mask[A.action_id("craft_stick")]
    assert not mask[A.action_id("craft_wooden_pickaxe")]


def test_equip_and_armour_success(jit_step, params, base):
    from envs import tasks
    p = tasks.task_params("iron_helmet")
    st = give(base, iron_helmet=1)
    st2, ts = jit_step(KEY, st, jnp.int32(A.action_id("noop")), p)
    assert not bool(ts.success)  # held but not equipped
    st3, ts = jit_step(KEY, st, jnp.int32(A.action_id("equip_iron_helmet")), p)
    assert bool(ts.success) and float(ts.reward) == 1.0 and bool(ts.terminated)
    assert int(st3.equipped[0]) == content.ITEM["iron_helmet"] and int(st3.inventory[content.ITEM["iron_helmet"]]) == 0


def test_movement_jump_and_gravity(jit_step, params, base):
    st = act(jit_step, params, base, "forward")
    assert int(st.pos[0]) == int(base.pos[0]) + 1
    # A one-block ledge: jump steps up onto it.
    ledge = front(st)
    st = set_block(st, ledge, "dirt")
    blocked = act(jit_step, params, st, "forward")
    np.testing.assert_array_equal(blocked.pos, st.pos)
    up = act(jit_step, params, st, "jump")
    np.testing.assert_array_equal(up.pos, ledge + np.array([0, 1, 0]))
    # Pillar: look down, jump, place under the feet.
    st = act(jit_step, params, give(base, dirt=1), "look_down", "jump", "place_dirt")
    assert int(st.pos[1]) == int(base.pos[1]) + 1
    # Digging the block below makes the agent fall one cell.
    st = act(jit_step, params, base, "look_down")
    below = np.asarray(st.pos) - np.array([0, 1, 0])
    st = set_block(st, front(st, dy=-1), "air")  # make the front-down cell empty so the target is below
    st = act(jit_step, params, st, "attack", "attack", "noop")
    assert int(st.blocks[tuple(below)]) == B["air"] and int(st.pos[1]) == int(base.pos[1]) - 1


def test_lava_hurts_and_kills(jit_step, params, base):
    st = set_block(base, np.asarray(base.pos), "lava")
    st, ts = jit_step(KEY, st, jnp.int32(A.NOOP), params)
    assert float(st.health) == pytest.approx(16.0)
    for i in range(5):
        st, ts = jit_step(jax.random.PRNGKey(i), st, jnp.int32(A.NOOP), params)
    assert bool(ts.terminated) and float(st.health) == 0.0


def test_step_with_damage_names_each_source(sp, params, base):
    """``step_with_damage``: lava 4, a landing from 6 cells 6 - 3, a zombie's hit 3 (no armour), each in its own
    column of DAMAGE_SOURCES; the state is ``step``'s."""
    from envs import env as env_lib
    run = jax.jit(lambda k, s, p: env_lib.step_with_damage(k, s, jnp.int32(A.NOOP), p, sp))
    noop = jax.jit(lambda k, s, p: env_lib.step(k, s, jnp.int32(A.NOOP), p, sp))
    src = env_lib.DAMAGE_SOURCES
    assert src == ("fall", "lava", "mob")
    # Lava at the feet.
    st, ts, hurt = run(KEY, set_block(base, np.asarray(base.pos), "lava"), params)
    np.testing.assert_array_equal(np.asarray(hurt), [0.0, 4.0, 0.0])
    plain, _ = noop(KEY, set_block(base, np.asarray(base.pos), "lava"), params)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), st, plain))
    # A fall of 6 cells: damage on the landing step only.
    st = base.replace(pos=base.pos + jnp.array([0, 6, 0], jnp.int32))
    got = []
    for i in range(7):
        st, ts, hurt = run(jax.random.PRNGKey(i), st, params)
        got.append(np.asarray(hurt))
    got = np.stack(got)
    assert int(st.pos[1]) == int(base.pos[1])
    np.testing.assert_array_equal(got[:, 1:], 0.0)
    assert got[:, 0].sum() == 3.0 and (got[:, 0] > 0).sum() == 1
    # A zombie next to the agent at night hits for 3.
    m = base.mobs
    cell = np.asarray(base.pos) + np.array([1, 0, 0])
    night = base.replace(time=jnp.int32(int(params.day_length) - 1),
                         mobs=m.replace(kind=m.kind.at[0].set(content.MOB["zombie"]), pos=m.pos.at[0].set(jnp.asarray(cell)),
                                        health=m.health.at[0].set(20.0), cooldown=m.cooldown.at[0].set(0)))
    st, ts, hurt = run(KEY, night, params)
    np.testing.assert_array_equal(np.asarray(hurt), [0.0, 0.0, 3.0])
    assert float(st.health) == float(night.health) - 3.0


def test_killing_a_sheep_drops_wool_and_mutton(jit_step, params, base):
    st = give(base, iron_sword=1)
    m = st.mobs
    cell = front(st)
    st = st.replace(mobs=m.replace(kind=m.kind.at[0].set(content.MOB["sheep"]), pos=m.pos.at[0].set(jnp.asarray(cell)),
                                   health=m.health.at[0].set(8.0)))
    hit = act(jit_step, params, st, "attack")  # iron sword: 6 damage, sheep 8 hp
    assert float(hit.mobs.health[0]) == 2.0 and int(hit.mobs.kind[0]) == content.MOB["sheep"]
    st = act(jit_step, params, st.replace(mobs=st.mobs.replace(health=st.mobs.health.at[0].set(2.0))), "attack")
    inv = np.asarray(st.inventory)
    assert inv[content.ITEM["white_wool"]] == 1 and 1 <= inv[content.ITEM["mutton"]] <= 2
    assert int(st.kills[content.MOB["sheep"]]) == 1 and int(st.mobs.kind[0]) == 0


def test_fuel_helper_and_tag_counts():
    inv = jnp.zeros((content.NUM_ITEMS,), jnp.int32).at[content.ITEM["oak_log"]].set(2).at[content.ITEM["spruce_log"]].set(1)
    assert int(crafting.tag_counts(inv)[content.tag_id("logs")]) == 3
    item, val, ok = crafting.fuel_choice(inv)
    assert int(item) == content.ITEM["oak_log"] and float(val) == 1.5 and bool(ok)



def _crafting_inventories(rng, n: int, max_items: int, only_logs_every: int = 0):
    """(inv i32 [n, NUM_ITEMS], credit f32 [n], table, furnace bool [n]): inventories of recipe inputs and fuels
    that make many recipes feasible (every other one with larger counts) and sparse ones; with
    ``only_logs_every`` k, every k-th holds one or two logs as its only fuel (charcoal's shared-fuel case)."""
    inv = np.zeros((n, content.NUM_ITEMS), np.int32)
    used = np.unique(np.concatenate([content.TABLES["tag_members"][content.TABLES["rec_in_tag"]].reshape(-1),
                                     content.TABLES["fuel_item"]]))
    used = used[used > 0]
    logs = [content.ITEM[k] for k in ("oak_log", "birch_log", "spruce_log")]
    for i in range(n):
        pick = rng.choice(used, size=rng.integers(1, max_items), replace=False)
        inv[i, pick] = rng.integers(0, 10 if i % 2 else 3, size=pick.size)
        if only_logs_every and i % only_logs_every == 0:
            inv[i, content.TABLES["fuel_item"]] = 0
            inv[i, rng.choice(logs)] = rng.integers(1, 3)
    credit = rng.choice([0.0, 0.5, 1.0, 2.5], size=n).astype(np.float32)
    table, furnace = rng.random(n) < 0.7, rng.random(n) < 0.7
    return inv, credit, table, furnace


def test_can_craft_one_equals_can_craft_of_that_recipe():
    """The step's one-recipe check is ``can_craft``'s row for that recipe, on inventories that make many
    recipes feasible (recipe inputs, fuels, a little fuel credit) and on sparse ones."""
    inv, credit, table, furnace = _crafting_inventories(np.random.default_rng(0), 64, 12)
    every = jax.vmap(crafting.can_craft)(jnp.asarray(inv), jnp.asarray(credit), jnp.asarray(table), jnp.asarray(furnace))
    rec = jnp.arange(content.NUM_RECIPES)
    one = jax.vmap(lambda i, c, t, f: jax.vmap(lambda r: crafting.can_craft_one(i, c, t, f, r))(rec))(
        jnp.asarray(inv), jnp.asarray(credit), jnp.asarray(table), jnp.asarray(furnace))
    np.testing.assert_array_equal(np.asarray(one), np.asarray(every))
    assert 50 <= int(np.asarray(every).sum()) < np.asarray(every).size // 2  # both outcomes are exercised
    smelt = np.asarray(content.TABLES["rec_furnace"])
    assert np.asarray(every)[:, smelt].any() and not np.asarray(every)[:, smelt].all()


def _np_can_craft(inv, credit, table, furnace):
    """The all-recipe rule in NumPy, as ``can_craft`` was written before its fused form: every tag counted as
    the sum over its members, and for every smelting recipe the fuel left after taking its inputs greedily."""
    tb = content.TABLES
    members = tb["tag_members"]
    counts = np.where(members > 0, inv[members], 0).sum(-1)
    have = (counts[tb["rec_in_tag"]] >= tb["rec_in_cnt"]).all(-1)
    station = (~tb["rec_table"] | table) & (~tb["rec_furnace"] | furnace)
    fuel_ok = np.ones_like(have)
    for j in np.flatnonzero(tb["rec_furnace"]):
        after = inv.copy()
        for tag, need in zip(tb["rec_in_tag"][j], tb["rec_in_cnt"][j]):
            for m in members[tag]:
                if m > 0 and need > 0:
                    take = min(need, after[m])
                    after[m] -= take
                    need -= take
        fuel_ok[j] = credit >= 1.0 or bool((after[tb["fuel_item"]] > 0).any())
    return have & station & fuel_ok, counts


def test_can_craft_and_tag_counts_equal_the_all_recipe_numpy_rule():
    """The fused ``can_craft`` (one static gather of counts; consumed inputs only where they can be fuel) and
    ``tag_counts`` equal the direct rule, including charcoal, whose logs are both input and fuel."""
    assert crafting.FUEL_SHARING == (content.RECIPES.index(next(r for r in content.RECIPES if r.output == "charcoal")),)
    n = 256
    # every fourth: logs the only fuel (one log smelts nothing, two do)
    inv, credit, table, furnace = _crafting_inventories(np.random.default_rng(1), n, 14, only_logs_every=4)
    got = np.asarray(jax.vmap(crafting.can_craft)(jnp.asarray(inv), jnp.asarray(credit), jnp.asarray(table),
                                                   jnp.asarray(furnace)))
    counts = np.asarray(jax.vmap(crafting.tag_counts)(jnp.asarray(inv)))
    ref = [_np_can_craft(inv[i], credit[i], table[i], furnace[i]) for i in range(n)]
    np.testing.assert_array_equal(got, np.stack([r[0] for r in ref]))
    np.testing.assert_array_equal(counts, np.stack([r[1] for r in ref]))
    charcoal = crafting.FUEL_SHARING[0]
    assert got[:, charcoal].any() and not got[:, charcoal].all()  # both outcomes of the shared-fuel case


def test_can_craft_inputs_are_exact_up_to_the_count_bound():
    """``can_craft`` counts each input's tag with a float32 matmul (``crafting.INPUT_MEMBERS``): exact for every
    count below ``crafting.COUNT_BOUND`` (a tag's members then sum below 2**24).  Counts at the thresholds, one
    below them, and huge ones, against the NumPy rule; what a count at or above the bound reads is its clip."""
    rng = np.random.default_rng(2)
    inv, credit, table, furnace = _crafting_inventories(rng, 128, 14, only_logs_every=4)
    big = rng.random(inv.shape) < 0.1
    inv = np.where(big, rng.integers(crafting.COUNT_BOUND // 2, crafting.COUNT_BOUND, inv.shape), inv).astype(np.int32)
    got = np.asarray(jax.vmap(crafting.can_craft)(jnp.asarray(inv), jnp.asarray(credit), jnp.asarray(table),
                                                   jnp.asarray(furnace)))
    ref = np.stack([_np_can_craft(inv[i], credit[i], table[i], furnace[i])[0] for i in range(len(inv))])
    np.testing.assert_array_equal(got, ref)
    assert got.any() and not got.all()
    assert crafting.INPUT_MEMBERS.sum(0).max() * (crafting.COUNT_BOUND - 1) < 2 ** 24  # the bound holds for every tag


# --------------------------------------------------------------------------- held-out check against the data
def test_ore_generation_matches_the_data_file():
    """Vein size, attempts per chunk and y range of every generated ore are the 1.16 data's."""
    from envs import worldgen
    data = content.DATA["ore_generation_1_16"]
    for name, size, attempts, (y0, y1), floor, cap in worldgen.ORES:
        d_size, d_attempts, d_lo, d_hi = data[name]
        assert (size, attempts, y0, y1) == (d_size, d_attempts, d_lo, d_hi), name
        assert 1 <= floor <= cap, name


def _break_many(jit_step, params, base, block, tool, n):
    """Break ``block`` in front of the agent in ``n`` copies of the world (one key each)."""
    st = give(base, **({tool: 1} if tool else {}))
    st = set_block(st, front(st, dy=1), block)
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), st)
    step = jax.jit(jax.vmap(lambda k, s: jit_step(k, s, jnp.int32(A.action_id("attack")), params)[0]))
    for i in range(3):
        batch = step(jax.random.split(jax.random.PRNGKey(100 + i), n), batch)
    return np.asarray(batch.inventory)


def test_redstone_ore_drops_four_or_five(jit_step, params, base):
    lo, hi = content.DATA["items"]["redstone"]["output_range"]
    got = _break_many(jit_step, params, base, "redstone_ore", "iron_pickaxe", 64)[:, content.ITEM["redstone"]]
    assert set(got.tolist()) == set(range(lo, hi + 1)), np.bincount(got)


def test_gravel_drops_flint_one_time_in_ten(jit_step, params, base):
    inv = _break_many(jit_step, params, base, "gravel", None, 400)
    flint, gravel = inv[:, content.ITEM["flint"]], inv[:, content.ITEM["gravel"]]
    assert ((flint + gravel) == 1).all()  # one drop per block, never both
    assert 0.05 <= flint.mean() <= 0.16, flint.mean()  # 10 % (binomial, n = 400: +-3.6 % at 2.4 sigma)
