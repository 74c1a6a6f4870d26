"""VoxelCraft: ``reset(key, params)`` and ``step(key, state, action, params)``.

Pure functions over named pytrees, written for one world and ``vmap``-ped by the
caller; nothing here is jitted.  The step reads in the game's turn order:
movement, attack (mob first, else mine), place, use, equip, craft/smelt, gravity
and damage, mobs, time, then termination.  Every branch is a ``jnp.where`` so a
batch of worlds runs in lockstep; an action that cannot apply is a no-op.

Observation: :class:`envs.types.Observation` (egocentric window of block ids,
nearby mobs, inventory, equipment, agent features, action mask).
Action: an ``int32`` in ``[0, NUM_ACTIONS)`` (see :mod:`envs.actions`).
Reward: 1.0 on the step the task's success condition first holds (Eq. 13's sparse
completion reward at the task level), else 0.  Termination: death or success;
truncation: ``params.max_steps``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import actions as A
from envs import content, crafting, mobs as mob_lib, observation, worldgen
from envs.types import EnvParams, EnvState, StaticEnvParams, TimeStep

T = crafting.T
B = content.BLOCK
# Host (NumPy) constants: importing envs does no device work; indexed with jnp.asarray at use.
UP = np.array([0, 1, 0], np.int32)
DIRS = np.array([[1, 0, 0], [0, 0, 1], [-1, 0, 0], [0, 0, -1]], np.int32)
# Cells an attack can hit / a block can be placed in, per pitch (up, level, down), as
# (forward multiplier, dy) pairs relative to the feet cell, in priority order.
ATTACK_CELLS = np.array([[[1, 2], [0, 2]], [[1, 1], [1, 0]], [[1, -1], [0, -1]]], np.int32)
PLACE_CELLS = np.array([[[0, 2], [1, 2]], [[1, 0], [1, 1]], [[0, -1], [1, -1]]], np.int32)
REPLACEABLE = np.isin(np.arange(content.NUM_BLOCKS),
                      [B["air"], B["water"], B["lava"], B["grass"], B["fern"], B["snow"]])
LAVA_DAMAGE = 4.0
REGEN_EVERY = 40
SAFE_FALL = 3
DAMAGE_SOURCES = ("fall", "lava", "mob")  # step_with_damage's order


@struct.dataclass
class BlockWrite:
    """One pending block change: ``cell`` [3] i32, ``block`` u8 id, ``do`` bool (no change when False)."""

    cell: jax.Array
    block: jax.Array
    do: jax.Array


def block_at(blocks, p):
    return blocks[p[0], p[1], p[2]]


def solid(blocks, p):
    return T["blk_solid"][block_at(blocks, p)]


def blocks_at(blocks, cells):
    """``[K]`` u8 ids of the cells ``[K, 3]`` i32, each indexed as :func:`block_at` indexes one, in one gather.

    Why one: on a CPU every gather from the block grid is a thunk of its own; the move and the physics read
    eight and four cells, which were as many gathers per step."""
    return blocks[cells[:, 0], cells[:, 1], cells[:, 2]]


def _cells(table, state):
    d = jnp.asarray(DIRS)[state.yaw]
    rows = jnp.asarray(table)[state.pitch]  # [2, 2]
    return state.pos[None] + rows[:, :1] * d[None] + rows[:, 1:] * UP[None]


def _gaze(cells, b):
    """(cell, valid, its block) of :func:`attack_target` from the two gaze cells ``[2, 3]`` and their blocks."""
    hit = (b != B["air"]) & (b != B["water"]) & (b != B["lava"])
    i = jnp.argmax(hit)
    return cells[i], hit.any(), b[i]


def attack_target(state: EnvState):
    """(cell [3] i32, valid bool): the first non-fluid, non-air cell along the gaze."""
    cells = _cells(ATTACK_CELLS, state)
    return _gaze(cells, blocks_at(state.blocks, cells))[:2]


def mob_in_front(state: EnvState):
    """(slot i32, found bool): a mob in the cell in front of the feet (or below it when looking down)."""
    d = jnp.asarray(DIRS)[state.yaw]
    front = state.pos + d
    cells = jnp.stack([front, jnp.where(state.pitch == 2, front - UP, front + UP)])
    m = state.mobs
    match = (m.kind[:, None] > 0) & (m.pos[:, None, :] == cells[None]).all(-1)  # [M, 2]
    any_m = match.any(-1)
    return jnp.argmax(any_m), any_m.any()


def _free_cell(state: EnvState, cells, b):
    """(cell, ok) of :func:`place_cell` from the two place cells ``[2, 3]`` and their blocks ``[2]``."""
    m = state.mobs
    mob_cells = jnp.concatenate([m.pos, m.pos + UP])
    mob_alive = jnp.concatenate([m.kind > 0, m.kind > 0])

    def free(c, blk):
        occupied = ((mob_cells == c[None]).all(-1) & mob_alive).any()
        agent = (c == state.pos).all() | (c == state.pos + UP).all()
        return jnp.asarray(REPLACEABLE)[blk] & ~occupied & ~agent

    ok = jax.vmap(free)(cells, b)
    i = jnp.argmax(ok)
    return cells[i], ok.any()


def place_cell(state: EnvState):
    """(cell [3] i32, ok bool): where a placed block would go (replaceable, no mob in it)."""
    cells = _cells(PLACE_CELLS, state)
    return _free_cell(state, cells, blocks_at(state.blocks, cells))


def best_tool(inventory, tool_class):
    """(tier, speed) of the best held tool of class ``tool_class`` (1 pickaxe, 2 axe, 3 shovel)."""
    ci = jnp.clip(tool_class - 1, 0, 2)
    held = inventory > 0
    tier = jnp.max(jnp.where(held, T["tool_tier"][ci], 0))
    speed = jnp.max(jnp.where(held, T["tool_speed"][ci], 1))
    has_class = (tool_class >= 1) & (tool_class <= 3)
    return jnp.where(has_class, tier, 0), jnp.where(has_class, speed, 1)


def _column_top(blocks, x, z):
    """1 + the highest opaque y of column (x, z) (the heightmap's definition), i32."""
    col = T["blk_solid"][blocks[x, :, z]]
    return jnp.max(jnp.where(col, jnp.arange(1, col.shape[0] + 1), 0))


def _move(state: EnvState, action) -> EnvState:
    pos = state.pos
    d = jnp.asarray(DIRS)[state.yaw]
    fwd, back = pos + d, pos - d
    b = blocks_at(state.blocks, jnp.stack([pos - UP, pos, pos + 2 * UP, fwd, fwd + UP, fwd + 2 * UP, back, back + UP]))
    s = T["blk_solid"][b]
    on_ground, in_water, head_clear = s[0], b[1] == B["water"], ~s[2]
    walkable_fwd, walkable_up_fwd, walkable_back = ~s[3] & ~s[4], ~s[4] & ~s[5], ~s[6] & ~s[7]
    new = jnp.where((action == A.FORWARD) & walkable_fwd, fwd, pos)
    new = jnp.where((action == A.BACK) & walkable_back, back, new)
    # Jump: step up onto a one-block ledge in front, else jump in place (pillaring, swimming).
    ledge = s[3] & walkable_up_fwd & head_clear
    can_jump = (on_ground | in_water) & head_clear
    jump = action == A.JUMP
    new = jnp.where(jump & can_jump & ledge, fwd + UP, jnp.where(jump & can_jump, pos + UP, new))
    airborne = jnp.where(jump & can_jump & ~ledge, 1, state.airborne)
    yaw = (state.yaw + (action == A.TURN_RIGHT) - (action == A.TURN_LEFT)) % 4
    pitch = jnp.clip(state.pitch - (action == A.LOOK_UP) + (action == A.LOOK_DOWN), 0, 2)
    moved = (new != pos).any()
    return state.replace(pos=new, yaw=yaw, pitch=pitch, airborne=airborne,
                         mine_hits=jnp.where(moved, 0, state.mine_hits))


def _attack(key, state: EnvState, action, gaze=None) -> tuple[EnvState, BlockWrite]:
    """Hit the mob in front, else mine the block in the gaze: (state without the block change, the break).

    ``gaze``: the gaze cells ``[2, 3]`` and their blocks ``[2]`` when the caller gathered them (``step`` reads
    them with the place cells in one gather); by default read here."""
    k_drop, k_mob = jax.random.split(key)
    attack = action == A.ATTACK
    slot, mob_hit = mob_in_front(state)
    dmg = jnp.max(jnp.where(state.inventory > 0, T["weapon_damage"], 1)).astype(jnp.float32)
    mobs, inv, killed = mob_lib.damage_mob(k_mob, state.mobs, state.inventory, slot, dmg, attack & mob_hit)
    kills = state.kills.at[killed].add(jnp.where(killed > 0, 1, 0))
    # Mining (only when no mob was hit).
    cells, blks = gaze if gaze is not None else (c := _cells(ATTACK_CELLS, state), blocks_at(state.blocks, c))
    cell, has_target, b = _gaze(cells, blks)
    mine = attack & ~mob_hit & has_target & T["blk_breakable"][b]
    tier, speed = best_tool(state.inventory, T["blk_tool"][b])
    needed = jnp.maximum(1, -(-T["blk_hits"][b] // speed))  # ceil division
    same = (state.mine_target == cell).all()
    hits = jnp.where(same, state.mine_hits + 1, 1)
    broken = mine & (hits >= needed)
    drops = (tier >= T["blk_min_tier"][b]) & (jax.random.uniform(k_drop) < T["blk_drop_prob"][b])
    # Loot table extras (own keys, so the drop / no-drop draw is the same as without them): a count
    # range (redstone ore 4-5) and an alternative drop (gravel: flint with 10 %).
    alt = jax.random.uniform(jax.random.fold_in(k_drop, 2)) < T["blk_alt_prob"][b]
    drop_item = jnp.where(alt, T["blk_alt_drop"][b], T["blk_drop"][b])
    lo, hi = T["blk_drop_cnt"][b], T["blk_drop_max"][b]
    count = jnp.where(alt, 1, lo + jax.random.randint(jax.random.fold_in(k_drop, 1), (), 0, hi - lo + 1))
    give = broken & drops & (drop_item > 0)
    inv = inv.at[drop_item].add(jnp.where(give, count, 0))
    state = state.replace(
        inventory=inv, mobs=mobs, kills=kills,
        mine_target=jnp.where(mine, cell, state.mine_target),
        mine_hits=jnp.where(mine & ~broken, hits, jnp.where(attack, 0, state.mine_hits)),
    )
    return state, BlockWrite(cell, jnp.uint8(B["air"]), broken)


def _place(state: EnvState, action, near=None) -> tuple[EnvState, BlockWrite]:
    """Place a held block: (state with the item spent, the placement).  ``near``: the place cells ``[2, 3]``
    and their blocks ``[2]`` when the caller gathered them (as ``_attack``'s ``gaze``)."""
    idx = action - A.PLACE_START
    is_place = (idx >= 0) & (idx < len(content.PLACEABLE))
    idx = jnp.clip(idx, 0, len(content.PLACEABLE) - 1)
    item, blk = T["place_item"][idx], T["place_block"][idx]
    cells, blks = near if near is not None else (c := _cells(PLACE_CELLS, state), blocks_at(state.blocks, c))
    cell, ok = _free_cell(state, cells, blks)
    do = is_place & ok & (state.inventory[item] > 0)
    state = state.replace(inventory=state.inventory.at[item].add(-do.astype(jnp.int32)),
                          placed=state.placed.at[idx].add(do.astype(jnp.int32)))
    return state, BlockWrite(cell, blk.astype(jnp.uint8), do)


def _write_block(state: EnvState, mined: BlockWrite, placed: BlockWrite) -> EnvState:
    """Apply the step's one block change (a break or a placement; attack and place are different
    actions, so at most one happens) and the heightmap cell of its column.

    Why one write after both: ``blocks`` is the step's biggest array (``[X, Y, Z]`` u8 per world) and a
    scatter updates it in place only when every read of the old array is an input of that scatter.  Two
    writes, or reads that feed something else (the heightmap's column scan), made XLA copy the whole
    array before each write: about two thirds of a step at 1024 worlds on a 2-core CPU.  ``_place``
    therefore reads the blocks from before the attack; with a place action the attack changed nothing.
    A step without a change writes to an x out of range, which the scatter drops (as it drops a real cell
    out of range), rather than writing back the cell's own block, which took a gather of its own.
    """
    do = mined.do | placed.do
    cell = jnp.where(mined.do, mined.cell, placed.cell)
    value = jnp.where(mined.do, mined.block, placed.block)
    wx = jnp.where(do, cell[0], state.blocks.shape[0])
    blocks = state.blocks.at[wx, cell[1], cell[2]].set(value, mode="drop")
    # Only the changed column's height can change: one cell of the [X, Z] map.
    x, z = cell[0], cell[2]
    h = state.heightmap[x, z]
    h = jnp.where(mined.do, _column_top(blocks, x, z), jnp.where(placed.do, jnp.maximum(h, cell[1] + 1), h))
    return state.replace(blocks=blocks, heightmap=state.heightmap.at[x, z].set(h))


def _use(key, state: EnvState, action) -> EnvState:
    use = action == A.USE
    slot, found = mob_in_front(state)
    m = state.mobs
    shear = use & found & (m.kind[slot] == content.MOB["sheep"]) & ~m.sheared[slot] & (
        state.inventory[content.ITEM["shears"]] > 0)
    wool = jax.random.randint(key, (), 1, 4)
    inv = state.inventory.at[content.ITEM["white_wool"]].add(jnp.where(shear, wool, 0))
    mobs = m.replace(sheared=m.sheared.at[slot].set(m.sheared[slot] | shear))
    # Otherwise eat the first food held (cooked first) when hurt.
    has = inv[T["food_item"]] > 0
    f = jnp.argmax(has)
    eat = use & ~shear & has.any() & (state.health < 20)
    inv = inv.at[T["food_item"][f]].add(-eat.astype(jnp.int32))
    health = jnp.where(eat, jnp.minimum(20.0, state.health + T["food_heal"][f]), state.health)
    return state.replace(inventory=inv, mobs=mobs, health=health)


def _equip(state: EnvState, action) -> EnvState:
    idx = action - A.EQUIP_START
    is_eq = (idx >= 0) & (idx < len(content.EQUIPPABLE))
    idx = jnp.clip(idx, 0, len(content.EQUIPPABLE) - 1)
    item, slot = T["equip_item"][idx], T["equip_slot"][idx]
    do = is_eq & (state.inventory[item] > 0)
    prev = state.equipped[slot]
    inv = state.inventory.at[item].add(-do.astype(jnp.int32))
    inv = inv.at[prev].add(jnp.where(do & (prev > 0), 1, 0))
    equipped = state.equipped.at[slot].set(jnp.where(do, item, prev))
    return state.replace(inventory=inv, equipped=equipped)


def _craft(state: EnvState, action, sp: StaticEnvParams) -> EnvState:
    r = action - A.CRAFT_START
    is_craft = (r >= 0) & (r < content.NUM_RECIPES)
    r = jnp.clip(r, 0, content.NUM_RECIPES - 1)
    window = observation.local_window(state.blocks, state.pos, sp)
    table, furnace = observation.stations_in_reach(window, sp)
    ok = is_craft & crafting.can_craft_one(state.inventory, state.fuel_credit, table, furnace, r)
    inv, credit = crafting.apply_recipe(state.inventory, state.fuel_credit, r, ok)
    return state.replace(inventory=inv, fuel_credit=credit)


def _physics(state: EnvState) -> tuple[EnvState, jax.Array, jax.Array]:
    """Gravity (one cell per step), fall damage on landing, lava. Returns (state, fall damage, lava damage)."""
    pos = state.pos
    b = blocks_at(state.blocks, jnp.stack([pos - 2 * UP, pos - UP, pos, pos + UP]))  # a fall moves one cell down
    s, is_lava = T["blk_solid"][b], b == B["lava"]
    in_water = b[2] == B["water"]
    grounded = s[1]
    falls = (state.airborne == 0) & ~grounded
    pos = jnp.where(falls, pos - UP, pos)
    fall_dist = jnp.where(falls & ~in_water, state.fall_dist + 1, jnp.where(in_water, 0, state.fall_dist))
    landed = jnp.where(falls, s[0], s[1])  # solid under the feet after the fall
    fall = jnp.where(landed, jnp.maximum(fall_dist - SAFE_FALL, 0), 0).astype(jnp.float32)
    fall_dist = jnp.where(landed, 0, fall_dist)
    lava = jnp.where(falls, is_lava[1] | is_lava[2], is_lava[2] | is_lava[3])  # the feet and head cells
    burn = jnp.where(lava, LAVA_DAMAGE, 0.0)
    return state.replace(pos=pos, fall_dist=fall_dist, airborne=jnp.maximum(state.airborne - 1, 0)), fall, burn


def task_success(state: EnvState, params: EnvParams) -> jax.Array:
    """bool: the task's target count is held (equipped items count), and equipped if required."""
    held = state.inventory.at[state.equipped].add(jnp.where(state.equipped > 0, 1, 0))
    count = crafting.tag_counts(held)[params.target_tag]
    target_item = T["tag_members"][params.target_tag, 0]
    equipped = (state.equipped == target_item).any()
    return (count >= params.target_count) & (~params.require_equip | equipped)


def armour_factor(equipped) -> jax.Array:
    """Damage multiplier from armour points (4% per point, Minecraft) and a shield (halves)."""
    points = T["armour_points"][equipped].sum()
    shield = (equipped == content.ITEM["shield"]).any()
    return (1.0 - 0.04 * points) * jnp.where(shield, 0.5, 1.0)


def reset(key: jax.Array, params: EnvParams, sp: StaticEnvParams) -> tuple[EnvState, TimeStep]:
    """A fresh world: biome drawn from ``params.biome_probs``, task inventory, mobs, spawn."""
    kb, kw, km, ks = jax.random.split(key, 4)
    biome = jax.random.categorical(kb, jnp.log(params.biome_probs + 1e-12)).astype(jnp.int32)
    blocks, surface = worldgen.generate(kw, biome, params.ore_abundance, sp)
    heightmap = worldgen.column_heights(blocks)
    counts = worldgen.biome_mob_counts(biome) + params.task_mobs
    mobs = mob_lib.spawn_initial(km, blocks, surface, counts, sp)
    # Spawn on dry land, away from the world's edge.
    cand = 32
    kx, kz = jax.random.split(ks)
    xs = jax.random.randint(kx, (cand,), 2, sp.size - 2)
    zs = jax.random.randint(kz, (cand,), 2, sp.size - 2)
    ys = surface[xs, zs] + sp.pad_y
    ax, az = xs + sp.pad, zs + sp.pad
    feet, head = blocks[ax, ys, az], blocks[ax, ys + 1, az]
    good = ~T["blk_solid"][feet] & ~T["blk_solid"][head] & (feet != B["water"]) & (feet != B["lava"])
    i = jnp.argmax(good)
    pos = jnp.array([ax[i], ys[i], az[i]], jnp.int32)
    state = EnvState(
        blocks=blocks, heightmap=heightmap, pos=pos, yaw=jnp.int32(0), pitch=jnp.int32(1),
        health=jnp.float32(20.0), inventory=params.init_inventory.astype(jnp.int32),
        equipped=jnp.zeros((3,), jnp.int32), fuel_credit=jnp.float32(0.0),
        mine_target=jnp.full((3,), -1, jnp.int32), mine_hits=jnp.int32(0),
        airborne=jnp.int32(0), fall_dist=jnp.int32(0), mobs=mobs,
        time=params.start_time.astype(jnp.int32) % params.day_length, step=jnp.int32(0), biome=biome,
        kills=jnp.zeros((content.NUM_MOB_TYPES,), jnp.int32),
        placed=jnp.zeros((len(content.PLACEABLE),), jnp.int32), success=jnp.bool_(False),
    )
    obs = observation.observe(state, params, sp, place_cell(state)[1])
    zero = jnp.float32(0.0)
    return state, TimeStep(obs, zero, jnp.bool_(False), jnp.bool_(False), jnp.bool_(False))


def step(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams,
         sp: StaticEnvParams) -> tuple[EnvState, TimeStep]:
    """Advance one world by one step. ``action`` i32 scalar; invalid actions are no-ops."""
    new_state, ts, _ = step_with_damage(key, state, action, params, sp)
    return new_state, ts


def step_with_damage(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams,
                     sp: StaticEnvParams) -> tuple[EnvState, TimeStep, jax.Array]:
    """``step``, and the damage dealt to the agent on it by source: f32 ``[3]`` in ``DAMAGE_SOURCES``'
    order (fall, lava, mob after armour), before regeneration and before health is clipped at 0 (so it may
    exceed the health left).  What tells one death from another (``moec_jax.adapt.deaths``); the state and
    time step are ``step``'s."""
    k_att, k_use, k_mob = jax.random.split(key, 3)
    action = jnp.asarray(action, jnp.int32)
    state = _move(state, action)
    # The gaze and place cells in one gather (the attack changes no block, so the place reads the same).
    gaze, spot = _cells(ATTACK_CELLS, state), _cells(PLACE_CELLS, state)
    near = blocks_at(state.blocks, jnp.concatenate([gaze, spot]))
    state, mined = _attack(k_att, state, action, (gaze, near[:2]))
    state, placed = _place(state, action, (spot, near[2:]))
    state = _write_block(state, mined, placed)
    state = _use(k_use, state, action)
    state = _equip(state, action)
    state = _craft(state, action, sp)
    state, fall, burn = _physics(state)
    day = observation.is_day(state, params)
    mobs, mob_damage = mob_lib.update(k_mob, state, day, params, sp)
    melee = mob_damage * armour_factor(state.equipped)
    damage = fall + burn + melee
    regen = (state.step % REGEN_EVERY == REGEN_EVERY - 1) & (state.health < 20)
    health = jnp.clip(state.health - damage + regen.astype(jnp.float32), 0.0, 20.0)
    state = state.replace(mobs=mobs, health=health, time=(state.time + 1) % params.day_length,
                          step=state.step + 1)
    solved = task_success(state, params)
    reward = (solved & ~state.success).astype(jnp.float32)
    state = state.replace(success=state.success | solved)
    terminated = (health <= 0) | state.success
    truncated = (state.step >= params.max_steps) & ~terminated
    obs = observation.observe(state, params, sp, place_cell(state)[1])
    return state, TimeStep(obs, reward, terminated, truncated, state.success), jnp.stack([fall, burn, melee])
