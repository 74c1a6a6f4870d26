"""Mobs: spawning, movement, melee, drops; a fixed-capacity table per world.

Passive mobs (cow, pig, sheep, chicken) wander; hostile mobs (zombie, spider)
spawn in the dark (at night on the surface, any time below the sky line), chase
the agent within 8 blocks and hit it when adjacent.  Zombies burn (despawn) in
daylight.  Drops follow the data's loot ranges (uniform).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import content
from envs.types import EnvState, Mobs, StaticEnvParams

T = content.DEVICE_TABLES  # the one copy, device arrays on first use
MOVES = np.array([[1, 0, 0], [0, 0, 1], [-1, 0, 0], [0, 0, -1]], np.int32)  # host constant
CHASE_RANGE = 8
ATTACK_COOLDOWN = 10
WANDER_PROB = 0.2


def empty(sp: StaticEnvParams) -> Mobs:
    M = sp.mob_capacity
    return Mobs(kind=jnp.zeros((M,), jnp.int32), pos=jnp.zeros((M, 3), jnp.int32),
                health=jnp.zeros((M,), jnp.float32), sheared=jnp.zeros((M,), bool),
                cooldown=jnp.zeros((M,), jnp.int32))


def solid_at(blocks: jax.Array, p: jax.Array) -> jax.Array:
    return T["blk_solid"][blocks[p[..., 0], p[..., 1], p[..., 2]]]


def spawn_initial(key, blocks, surface, counts, sp: StaticEnvParams) -> Mobs:
    """Place ``counts[kind]`` mobs (clipped to capacity, in kind order) on dry ground.

    surface ``[size, size]`` i32 world height of the first air cell.
    """
    M = sp.mob_capacity
    cum = jnp.cumsum(counts)
    slot = jnp.arange(M)
    kind = jnp.searchsorted(cum, slot, side="right").astype(jnp.int32)
    kind = jnp.where(slot < cum[-1], kind, 0)
    kx, kz = jax.random.split(key)
    cand = 6
    xs = jax.random.randint(kx, (M, cand), 0, sp.size)
    zs = jax.random.randint(kz, (M, cand), 0, sp.size)
    ys = surface[xs, zs]
    ax, az, ay = xs + sp.pad, zs + sp.pad, ys + sp.pad_y
    dry = blocks[ax, ay, az] != content.BLOCK["water"]
    dry &= ~T["blk_solid"][blocks[ax, ay, az]]
    pick = jnp.argmax(dry, axis=1)
    take = lambda a: jnp.take_along_axis(a, pick[:, None], 1)[:, 0]
    pos = jnp.stack([take(ax), take(ay), take(az)], -1)
    return Mobs(kind=kind, pos=pos, health=T["mob_health"][kind].astype(jnp.float32),
                sheared=jnp.zeros((M,), bool), cooldown=jnp.zeros((M,), jnp.int32))


def damage_mob(key, mobs: Mobs, inventory, idx, dmg, hit):
    """Hit mob ``idx`` for ``dmg`` if ``hit``; a killed mob's drops go to the inventory.

    Returns (mobs, inventory, killed kind i32 or 0).
    """
    health = mobs.health.at[idx].add(-jnp.where(hit, dmg, 0.0))
    dead = hit & (health[idx] <= 0)
    kind = mobs.kind[idx]
    lo, hi = T["mob_drop_min"][kind], T["mob_drop_max"][kind]
    n = jax.random.randint(key, lo.shape, 0, 1 << 16) % (hi - lo + 1) + lo
    # A sheared sheep drops no wool (slot 1 of the sheep's drops).
    n = jnp.where((kind == content.MOB["sheep"]) & mobs.sheared[idx], n.at[1].set(0), n)
    items = T["mob_drop_item"][kind]
    inventory = inventory.at[items].add(jnp.where(dead & (items > 0), n, 0))
    new_kind = mobs.kind.at[idx].set(jnp.where(dead, 0, kind))
    return mobs.replace(health=health, kind=new_kind), inventory, jnp.where(dead, kind, 0)


def update(key, state: EnvState, is_day, params, sp: StaticEnvParams):
    """Move every mob, let hostiles attack, despawn and spawn.  Returns (mobs, damage f32)."""
    mobs, blocks = state.mobs, state.blocks
    km, kw, kd, ks, kk, kp = jax.random.split(key, 6)
    alive = mobs.kind > 0
    hostile = T["mob_hostile"][mobs.kind] & alive
    rel = state.pos[None, :] - mobs.pos  # mob -> agent
    dist = jnp.abs(rel).max(-1)
    col_h = state.heightmap[mobs.pos[:, 0], mobs.pos[:, 2]]
    sky = mobs.pos[:, 1] >= col_h
    dark = ~sky | ~is_day
    chase = hostile & dark & (dist <= CHASE_RANGE)
    # Chase along the larger horizontal axis; wander otherwise.
    along_x = jnp.abs(rel[:, 0]) >= jnp.abs(rel[:, 2])
    chase_dir = jnp.where(along_x, jnp.where(rel[:, 0] > 0, 0, 2), jnp.where(rel[:, 2] > 0, 1, 3))
    wander_dir = jax.random.randint(kw, (mobs.kind.shape[0],), 0, 4)
    move = jnp.where(chase, jax.random.uniform(km, chase.shape) < 0.5,
                     jax.random.uniform(km, chase.shape) < WANDER_PROB) & alive
    adjacent = (jnp.abs(rel[:, 0]) + jnp.abs(rel[:, 2]) <= 1) & (jnp.abs(rel[:, 1]) <= 1)
    move &= ~(chase & adjacent)
    # Every block a move can read in one gather: the feet cell and the cells above and below it at the target
    # and at the mob's own cell ([M, 2, 3]).  Each is the cell the per-cell lookups read (the same index,
    # clamped the same way), so every move is the same; one gather instead of nine costs less per step on a
    # CPU, where each gather from the block grid is a thunk of its own and misses the cache.
    up = jnp.array([0, 1, 0], jnp.int32)
    sel = jnp.where(chase, chase_dir, wander_dir)
    tgt = mobs.pos + jnp.asarray(MOVES)[sel]
    dy = jnp.array([0, 1, -1], jnp.int32)[:, None] * up  # feet, above, below
    cells = jnp.stack([tgt, mobs.pos], 1)[:, :, None] + dy[None, None]  # [M, 2, 3, 3]
    near = blocks[cells[..., 0], cells[..., 1], cells[..., 2]]  # [M, 2, 3] u8
    tgt_b, own_b = near[:, 0], near[:, 1]
    is_solid = lambda b: T["blk_solid"][b]
    blocked = is_solid(tgt_b[:, 0])
    step_up = blocked & ~is_solid(tgt_b[:, 1]) & ~is_solid(own_b[:, 1])
    tgt = jnp.where(step_up[:, None], tgt + up, tgt)
    at_tgt = jnp.where(step_up, tgt_b[:, 1], tgt_b[:, 0])  # the block in the (stepped-up) target cell
    free = ~is_solid(at_tgt)
    not_lava = at_tgt != content.BLOCK["lava"]
    agent_cell = (tgt == state.pos[None]).all(-1) | (tgt == (state.pos + up)[None]).all(-1)
    ok = move & free & not_lava & ~agent_cell
    pos = jnp.where(ok[:, None], tgt, mobs.pos)
    # Gravity (one cell per step; water holds mobs up): the block in the cell and below it, wherever the mob is.
    at_pos = jnp.where(ok, at_tgt, own_b[:, 0])
    under = jnp.where(ok, jnp.where(step_up, tgt_b[:, 0], tgt_b[:, 2]), own_b[:, 2])
    water = at_pos == content.BLOCK["water"]
    fall = alive & ~is_solid(under) & ~water
    pos = jnp.where(fall[:, None], pos - up, pos)
    # Melee.
    cooldown = jnp.maximum(mobs.cooldown - 1, 0)
    rel = state.pos[None, :] - pos
    adjacent = (jnp.abs(rel[:, 0]) + jnp.abs(rel[:, 2]) <= 1) & (jnp.abs(rel[:, 1]) <= 1)
    attack = chase & adjacent & (cooldown == 0)
    damage = jnp.sum(jnp.where(attack, T["mob_damage"][mobs.kind], 0)).astype(jnp.float32)
    cooldown = jnp.where(attack, ATTACK_COOLDOWN, cooldown)
    # Zombies burn in daylight under the open sky.
    burn = (mobs.kind == content.MOB["zombie"]) & sky & is_day & (jax.random.uniform(kd, sky.shape) < 0.05)
    kind = jnp.where(burn, 0, mobs.kind)
    mobs = mobs.replace(pos=pos, cooldown=cooldown, kind=kind)
    mobs = spawn_hostile(ks, mobs, state, is_day, params, sp)
    return mobs, damage


def spawn_hostile(key, mobs: Mobs, state: EnvState, is_day, params, sp: StaticEnvParams) -> Mobs:
    """With probability ``params.hostile_spawn_rate``, spawn a zombie or spider in a dark
    free cell 3-8 blocks from the agent (same height), into the first empty slot."""
    kr, ko, kt = jax.random.split(key, 3)
    off = jax.random.randint(ko, (2,), -CHASE_RANGE, CHASE_RANGE + 1)
    p = state.pos + jnp.array([off[0], 0, off[1]])
    lo, hi = sp.pad, sp.pad + sp.size - 1
    p = p.at[0].set(jnp.clip(p[0], lo, hi)).at[2].set(jnp.clip(p[2], lo, hi))
    up = jnp.array([0, 1, 0], jnp.int32)
    far = jnp.abs(p - state.pos).max() >= 3
    free = ~solid_at(state.blocks, p) & ~solid_at(state.blocks, p + up) & solid_at(state.blocks, p - up)
    cell = state.blocks[p[0], p[1], p[2]]
    liquid = (cell == content.BLOCK["water"]) | (cell == content.BLOCK["lava"])
    dark = (p[1] < state.heightmap[p[0], p[2]]) | ~is_day
    slot = jnp.argmin(mobs.kind > 0)
    has_slot = (mobs.kind == 0).any()
    do = (jax.random.uniform(kr) < params.hostile_spawn_rate) & far & free & ~liquid & dark & has_slot
    kind = jnp.where(jax.random.uniform(kt) < 0.5, content.MOB["zombie"], content.MOB["spider"])
    return mobs.replace(
        kind=mobs.kind.at[slot].set(jnp.where(do, kind, mobs.kind[slot])),
        pos=mobs.pos.at[slot].set(jnp.where(do, p, mobs.pos[slot])),
        health=mobs.health.at[slot].set(jnp.where(do, T["mob_health"][kind].astype(jnp.float32), mobs.health[slot])),
        sheared=mobs.sheared.at[slot].set(jnp.where(do, False, mobs.sheared[slot])),
        cooldown=mobs.cooldown.at[slot].set(jnp.where(do, ATTACK_COOLDOWN, mobs.cooldown[slot])),
    )
