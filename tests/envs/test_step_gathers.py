"""The step's block reads gathered together (issue #46's world levers) against the per-cell reads they replaced.

The references below are the replaced code, kept verbatim: the move, the physics, the mobs' movement, the gaze
and place lookups and the block write, each reading one cell per gather.  They run on states made to reach every
branch and the grid's edges: the agent and the mobs anywhere in the padded grid (the top rows and the border
included, where indices are clamped), any yaw, pitch and airborne, random blocks of every kind around them, day
and night, every motor and place action.  The new code must give the same states leaf for leaf.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import actions as A, content, crafting, env as env_lib, mobs as mob_lib
from envs.env import ATTACK_CELLS, PLACE_CELLS, UP, B, T

UPJ = jnp.asarray(UP)


# --------------------------------------------------------------------------- the replaced code (per-cell reads)
def ref_move(state, action):
    blocks, pos = state.blocks, state.pos
    d = jnp.asarray(env_lib.DIRS)[state.yaw]
    on_ground = env_lib.solid(blocks, pos - UP)
    in_water = env_lib.block_at(blocks, pos) == B["water"]

    def walkable(p):
        return ~env_lib.solid(blocks, p) & ~env_lib.solid(blocks, p + UP)

    fwd, back = pos + d, pos - d
    new = jnp.where((action == A.FORWARD) & walkable(fwd), fwd, pos)
    new = jnp.where((action == A.BACK) & walkable(back), back, new)
    ledge = env_lib.solid(blocks, fwd) & walkable(fwd + UP) & ~env_lib.solid(blocks, pos + 2 * UP)
    can_jump = (on_ground | in_water) & ~env_lib.solid(blocks, pos + 2 * UP)
    jump = action == A.JUMP
    new = jnp.where(jump & can_jump & ledge, fwd + UP, jnp.where(jump & can_jump, pos + UP, new))
    airborne = jnp.where(jump & can_jump & ~ledge, 1, state.airborne)
    yaw = (state.yaw + (action == A.TURN_RIGHT) - (action == A.TURN_LEFT)) % 4
    pitch = jnp.clip(state.pitch - (action == A.LOOK_UP) + (action == A.LOOK_DOWN), 0, 2)
    moved = (new != pos).any()
    return state.replace(pos=new, yaw=yaw, pitch=pitch, airborne=airborne,
                         mine_hits=jnp.where(moved, 0, state.mine_hits))


def ref_physics(state):
    blocks, pos = state.blocks, state.pos
    in_water = env_lib.block_at(blocks, pos) == B["water"]
    grounded = env_lib.solid(blocks, pos - UP)
    falls = (state.airborne == 0) & ~grounded
    pos = jnp.where(falls, pos - UP, pos)
    fall_dist = jnp.where(falls & ~in_water, state.fall_dist + 1, jnp.where(in_water, 0, state.fall_dist))
    landed = env_lib.solid(blocks, pos - UP)
    fall = jnp.where(landed, jnp.maximum(fall_dist - env_lib.SAFE_FALL, 0), 0).astype(jnp.float32)
    fall_dist = jnp.where(landed, 0, fall_dist)
    lava = (env_lib.block_at(blocks, pos) == B["lava"]) | (env_lib.block_at(blocks, pos + UP) == B["lava"])
    burn = jnp.where(lava, env_lib.LAVA_DAMAGE, 0.0)
    return state.replace(pos=pos, fall_dist=fall_dist, airborne=jnp.maximum(state.airborne - 1, 0)), fall, burn


def ref_mob_moves(key, state, is_day):
    """``mobs.update``'s movement and gravity as they were (nine gathers), -> positions [M, 3]."""
    mobs, blocks = state.mobs, state.blocks
    km, kw, kd, ks, kk, kp = jax.random.split(key, 6)
    alive = mobs.kind > 0
    hostile = T["mob_hostile"][mobs.kind] & alive
    rel = state.pos[None, :] - mobs.pos
    dist = jnp.abs(rel).max(-1)
    col_h = state.heightmap[mobs.pos[:, 0], mobs.pos[:, 2]]
    sky = mobs.pos[:, 1] >= col_h
    dark = ~sky | ~is_day
    chase = hostile & dark & (dist <= mob_lib.CHASE_RANGE)
    along_x = jnp.abs(rel[:, 0]) >= jnp.abs(rel[:, 2])
    chase_dir = jnp.where(along_x, jnp.where(rel[:, 0] > 0, 0, 2), jnp.where(rel[:, 2] > 0, 1, 3))
    wander_dir = jax.random.randint(kw, (mobs.kind.shape[0],), 0, 4)
    move = jnp.where(chase, jax.random.uniform(km, chase.shape) < 0.5,
                     jax.random.uniform(km, chase.shape) < mob_lib.WANDER_PROB) & alive
    adjacent = (jnp.abs(rel[:, 0]) + jnp.abs(rel[:, 2]) <= 1) & (jnp.abs(rel[:, 1]) <= 1)
    move &= ~(chase & adjacent)
    d = jnp.asarray(mob_lib.MOVES)[jnp.where(chase, chase_dir, wander_dir)]
    tgt = mobs.pos + d
    up = jnp.array([0, 1, 0], jnp.int32)
    solid_at = mob_lib.solid_at
    blocked = solid_at(blocks, tgt)
    step_up = blocked & ~solid_at(blocks, tgt + up) & ~solid_at(blocks, mobs.pos + up)
    tgt = jnp.where(step_up[:, None], tgt + up, tgt)
    free = ~solid_at(blocks, tgt)
    not_lava = blocks[tgt[:, 0], tgt[:, 1], tgt[:, 2]] != content.BLOCK["lava"]
    agent_cell = (tgt == state.pos[None]).all(-1) | (tgt == (state.pos + up)[None]).all(-1)
    ok = move & free & not_lava & ~agent_cell
    pos = jnp.where(ok[:, None], tgt, mobs.pos)
    below = pos - up
    water = blocks[pos[:, 0], pos[:, 1], pos[:, 2]] == content.BLOCK["water"]
    fall = alive & ~solid_at(blocks, below) & ~water
    return jnp.where(fall[:, None], below, pos)


def ref_attack_target(state):
    cells = env_lib._cells(ATTACK_CELLS, state)
    b = jax.vmap(lambda c: env_lib.block_at(state.blocks, c))(cells)
    hit = (b != B["air"]) & (b != B["water"]) & (b != B["lava"])
    i = jnp.argmax(hit)
    return cells[i], hit.any(), env_lib.block_at(state.blocks, cells[i])


def ref_place_cell(state):
    cells = env_lib._cells(PLACE_CELLS, state)
    m = state.mobs
    mob_cells = jnp.concatenate([m.pos, m.pos + UP])
    mob_alive = jnp.concatenate([m.kind > 0, m.kind > 0])

    def free(c):
        occupied = ((mob_cells == c[None]).all(-1) & mob_alive).any()
        agent = (c == state.pos).all() | (c == state.pos + UP).all()
        return jnp.asarray(env_lib.REPLACEABLE)[env_lib.block_at(state.blocks, c)] & ~occupied & ~agent

    ok = jax.vmap(free)(cells)
    i = jnp.argmax(ok)
    return cells[i], ok.any()


def ref_write_block(state, mined, placed):
    do = mined.do | placed.do
    cell = jnp.where(mined.do, mined.cell, placed.cell)
    value = jnp.where(mined.do, mined.block, placed.block)
    blocks = state.blocks.at[cell[0], cell[1], cell[2]].set(jnp.where(do, value, env_lib.block_at(state.blocks, cell)))
    x, z = cell[0], cell[2]
    h = state.heightmap[x, z]
    h = jnp.where(mined.do, env_lib._column_top(blocks, x, z), jnp.where(placed.do, jnp.maximum(h, cell[1] + 1), h))
    return state.replace(blocks=blocks, heightmap=state.heightmap.at[x, z].set(h))


# --------------------------------------------------------------------------- states that reach every branch
KINDS = np.array([B[n] for n in ("air", "air", "air", "stone", "dirt", "grass_block", "water", "lava", "oak_log",
                                 "oak_leaves", "bedrock", "sand", "gravel", "iron_ore")], np.uint8)


def _shake(key, state, sp):
    """One state made odd: agent and mobs anywhere (edges included), random blocks in a 7-cube around the
    agent and each mob, random yaw, pitch, airborne, fall distance, time, mob kinds and a held stack of dirt."""
    X, Y, Z = sp.shape
    ks = jax.random.split(key, 12)
    edge = jax.random.bernoulli(ks[0], 0.3)
    anywhere = jnp.stack([jax.random.randint(ks[1], (), 0, X), jax.random.randint(ks[2], (), 0, Y),
                          jax.random.randint(ks[3], (), 0, Z)])
    top = jnp.stack([anywhere[0], Y - 1 - jax.random.randint(ks[4], (), 0, 3), anywhere[2]])
    pos = jnp.where(edge, top, anywhere).astype(jnp.int32)
    M = state.mobs.kind.shape[0]
    near = pos[None] + jax.random.randint(ks[5], (M, 3), -2, 3)
    far = jnp.stack([jax.random.randint(k, (M,), 0, n) for k, n in zip(jax.random.split(ks[6], 3), (X, Y, Z))], -1)
    mob_pos = jnp.where(jax.random.bernoulli(ks[7], 0.6, (M, 1)), near, far).astype(jnp.int32)
    blocks = state.blocks

    def splash(blocks, kc):
        k, c = kc
        cube = jnp.asarray(KINDS)[jax.random.randint(k, (7, 7, 7), 0, len(KINDS))]
        start = jnp.clip(c - 3, 0, jnp.array([X - 7, Y - 7, Z - 7]))
        return jax.lax.dynamic_update_slice(blocks, cube, tuple(start)), None

    centres = jnp.concatenate([pos[None], mob_pos])
    blocks, _ = jax.lax.scan(splash, blocks, (jax.random.split(ks[8], M + 1), centres))
    # Half the mobs stand on stone in an air cell (so that they walk, step up and step down, not only fall).
    stand = jax.random.bernoulli(jax.random.fold_in(key, 1), 0.5, (M,))
    x, y, z = mob_pos[:, 0], mob_pos[:, 1], mob_pos[:, 2]
    for dy, blk in ((-1, B["stone"]), (0, B["air"]), (1, B["air"])):
        blocks = blocks.at[x, y + dy, z].set(jnp.where(stand, jnp.uint8(blk), blocks[x, y + dy, z]))
    kind = jnp.where(jax.random.bernoulli(ks[9], 0.8, (M,)),
                     jax.random.randint(ks[10], (M,), 1, content.NUM_MOB_TYPES), 0).astype(jnp.int32)
    mobs = state.mobs.replace(kind=kind, pos=mob_pos)
    r = jax.random.randint(ks[11], (4,), 0, 1 << 16)
    inv = state.inventory.at[content.ITEM["dirt"]].set(5)
    return state.replace(blocks=blocks, heightmap=jax.vmap(jax.vmap(lambda c: env_lib._column_top(blocks, c[0], c[1])))(
        jnp.stack(jnp.meshgrid(jnp.arange(X), jnp.arange(Z), indexing="ij"), -1)),
        pos=pos, yaw=(r[0] % 4).astype(jnp.int32), pitch=(r[1] % 3).astype(jnp.int32),
        airborne=(r[2] % 2).astype(jnp.int32), fall_dist=(r[3] % 7).astype(jnp.int32), mobs=mobs,
        inventory=inv, time=(r[0] * 7 % 1200).astype(jnp.int32))


@pytest.fixture(scope="module")
def odd_states(jit_reset, params, sp):
    n = 384
    base, _ = jit_reset(jax.random.PRNGKey(0), params)
    return jax.jit(jax.vmap(lambda k: _shake(k, base, sp)))(jax.random.split(jax.random.PRNGKey(7), n))


def _assert_equal(got, want):
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))


ACTIONS = jnp.asarray(list(range(len(A.MOTOR_ACTIONS))) + list(range(A.PLACE_START, A.EQUIP_START)))


def test_the_states_reach_the_edges_and_every_branch(odd_states, sp):
    s = odd_states
    assert (np.asarray(s.pos[:, 1]) == sp.shape[1] - 1).any()  # the top row: clamped reads above
    assert (np.asarray(s.airborne) == 1).any() and (np.asarray(s.airborne) == 0).any()
    assert (np.asarray(s.mobs.kind) > 0).any() and (np.asarray(s.mobs.kind) == 0).any()


def test_move_and_physics_equal_the_per_cell_reads(odd_states):
    def both(s):
        each = lambda a: (env_lib._move(s, a), ref_move(s, a))
        return jax.vmap(each)(ACTIONS), (env_lib._physics(s), ref_physics(s))

    (got, want), (phys, ref_phys) = jax.jit(jax.vmap(both))(odd_states)
    _assert_equal(got, want)
    _assert_equal(phys, ref_phys)
    moved = np.asarray((got.pos != odd_states.pos[:, None]).any(-1))
    assert moved.any() and not moved.all()
    assert np.asarray(phys[0].pos != odd_states.pos).any()  # somebody fell


def test_mob_moves_equal_the_per_cell_reads(odd_states, params, sp):
    keys = jax.random.split(jax.random.PRNGKey(3), odd_states.pos.shape[0])

    def both(k, s):
        out = []
        for day in (True, False):
            got, _ = mob_lib.update(k, s, jnp.bool_(day), params.replace(hostile_spawn_rate=jnp.float32(0.0)), sp)
            out.append((got.pos, ref_mob_moves(k, s, jnp.bool_(day))))
        return out

    pairs = jax.jit(jax.vmap(both))(keys, odd_states)
    for got, want in pairs:
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    moved = np.asarray((pairs[1][0] != odd_states.mobs.pos).any(-1))
    assert moved.any() and not moved.all()


def test_gaze_place_and_write_equal_the_per_cell_reads(odd_states):
    """The gaze and place cells read in one gather, the attack's block taken from it, and the write that drops a
    step without a change: the same breaks, placements, blocks and heightmap as reading each cell alone."""
    keys = jax.random.split(jax.random.PRNGKey(5), odd_states.pos.shape[0])

    def both(k, s):
        def each(a):
            gaze, spot = env_lib._cells(ATTACK_CELLS, s), env_lib._cells(PLACE_CELLS, s)
            near = env_lib.blocks_at(s.blocks, jnp.concatenate([gaze, spot]))
            s1, mined = env_lib._attack(k, s, a, (gaze, near[:2]))
            s2, placed = env_lib._place(s1, a, (spot, near[2:]))
            new = env_lib._write_block(s2, mined, placed)
            r1, r_mined = env_lib._attack(k, s, a)
            r2, r_placed = env_lib._place(r1, a)
            ref = ref_write_block(r2, r_mined, r_placed)
            return new, ref, (mined, placed), (r_mined, r_placed)

        out = jax.vmap(each)(ACTIONS)
        targets = (env_lib.attack_target(s), ref_attack_target(s)[:2], env_lib.place_cell(s), ref_place_cell(s))
        return out, targets

    (new, ref, writes, ref_writes), targets = jax.jit(jax.vmap(both))(keys, odd_states)
    _assert_equal(new, ref)
    _assert_equal(writes, ref_writes)
    _assert_equal(targets[0], targets[1])
    _assert_equal(targets[2], targets[3])
    changed = np.asarray((new.blocks != odd_states.blocks[:, None]).any(axis=(2, 3, 4)))
    assert changed[:, list(ACTIONS).index(A.ATTACK)].any() and changed[:, len(A.MOTOR_ACTIONS):].any()


def test_take_amounts_equal_a_cumsum():
    """``crafting._take_amounts``'s masked sum of the members before each one equals NumPy's cumsum rule."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        inv = jnp.asarray(rng.integers(0, 6, content.NUM_ITEMS), jnp.int32)
        tags = jnp.asarray(rng.integers(0, content.NUM_TAGS, 4), jnp.int32)
        need = jnp.asarray(rng.integers(0, 9, 4), jnp.int32)
        members, take = crafting._take_amounts(inv, tags, need)
        m = np.asarray(crafting.T["tag_members"])[np.asarray(tags)]
        avail = np.where(m > 0, np.asarray(inv)[m], 0)
        before = np.cumsum(avail, -1) - avail
        np.testing.assert_array_equal(np.asarray(take), np.clip(np.asarray(need)[:, None] - before, 0, avail))
        np.testing.assert_array_equal(np.asarray(members), m)
