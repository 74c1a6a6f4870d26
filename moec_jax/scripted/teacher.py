"""Scripted teacher: a privileged, jittable policy that executes a subgoal plan.

It plays the role STEVE-1's training data plays for the paper's backbone (a
competent player to clone, Sec. 3.1), and gives the success tables an upper
reference.  It may read the whole world (:class:`envs.types.EnvState`).

* Motor subgoals (mine / collect / kill): pick the nearest matching block (drop in
  the target tag, harvestable with the held pickaxe tier, not next to lava) or the
  nearest matching mob; walk to it along the dominant axis, stepping up ledges,
  tunnelling through what is in the way, stair-casing down to ore depth, pillaring
  up (jump + place dirt) to tall trunks, chasing and hitting mobs.  Lava ahead is
  filled with a block (or avoided); an adjacent hostile mob is fought first; food is
  eaten when health is low.  With no target anywhere it explores.
* Non-motor subgoals (craft / smelt / place / equip) go to :mod:`moec_jax.scripted.macro`.

Two entry points, the same decisions:

* :func:`teacher_step` for one world (``vmap`` it): searches the whole grid for a
  new target whenever it needs one.
* :func:`teacher_step_batch` for ``N`` worlds: the grid search (the expensive part)
  runs for at most ``max_searches`` worlds per step (the others keep their target or
  wait one step), which keeps many-world rollouts cheap.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import actions as A
from envs import content, crafting, env as env_lib, tasks as task_lib
from envs.types import EnvState, StaticEnvParams
from moec_jax.rl import rollout as rollout_lib
from moec_jax.scripted import macro as macro_lib
from moec_jax.scripted.plans import ADVANCE_PER_STEP, advance_pointer, plan_row  # noqa: F401 (re-exported)

B = content.BLOCK
UP = env_lib.UP
NONE, BLOCK, MOB, EXPLORE = 0, 1, 2, 3
EXPLORE_STEPS = 60  # steps spent walking to a random place before searching again
STUCK_STEPS = 80  # steps without moving or progress before exploring
NO_PROGRESS_STEPS = 400  # steps without subgoal progress (even while moving) before exploring
EAT_BELOW = 8.0  # health at which food is eaten
FIGHT_RANGE = 2  # horizontal L1 distance at which a hostile mob is fought
DIRT_BLOCKS = np.isin(np.arange(content.NUM_BLOCKS), [B["dirt"], B["grass_block"], B["sand"]])
PILLAR_ITEMS = np.array([content.ITEM["dirt"], content.ITEM["sand"]], np.int32)
PILLAR_PLACE = np.array([A.PLACE_START + content.PLACEABLE.index(n) for n in ("dirt", "sand")], np.int32)
# Blocks the teacher never mines as a target (our own stations, placed planks/cobblestone).
_PLACED = {"crafting_table", "furnace", "oak_planks", "cobblestone"}


def _block_match() -> np.ndarray:
    """``[NUM_TAGS, NUM_BLOCKS]`` bool: breaking the block yields a member of the tag."""
    out = np.zeros((content.NUM_TAGS, content.NUM_BLOCKS), bool)
    for tag in range(content.NUM_TAGS):
        members = {int(m) for m in content.TABLES["tag_members"][tag] if m > 0}
        for b, blk in enumerate(content.BLOCKS):
            if blk.breakable and blk.name not in _PLACED and content.ITEM[blk.drop] in members:
                out[tag, b] = True
    return out


def _mob_match() -> np.ndarray:
    """``[NUM_TAGS, NUM_MOB_TYPES]`` bool: killing the mob can drop a member of the tag."""
    out = np.zeros((content.NUM_TAGS, content.NUM_MOB_TYPES), bool)
    for tag in range(content.NUM_TAGS):
        members = {int(m) for m in content.TABLES["tag_members"][tag] if m > 0}
        for k, mob in enumerate(content.MOBS):
            out[tag, k] = any(content.ITEM[d[0]] in members and d[2] > 0 for d in mob.drops)
    return out


BLOCK_MATCH = _block_match()
MOB_MATCH = _mob_match()


@struct.dataclass
class TeacherState:
    """Per-world teacher memory (all fixed shapes).

    plan ``[P, 3]`` i32 subgoal rows, plan_len i32, ptr i32 current subgoal;
    target ``[3]`` i32 cell, target_kind i32 (NONE/BLOCK/MOB/EXPLORE), target_tag i32
    the subgoal tag it was chosen for, explore i32 steps left exploring; last_pos
    ``[3]`` i32 and last_measure i32 for stuck detection, idle i32 steps without
    either changing, since_progress i32 steps without subgoal progress; pillar_jump bool the last
    action was a pillar jump (place below now); macro :class:`moec_jax.scripted.macro.MacroState`; failed bool (the macro
    executor found a subgoal infeasible).
    """

    plan: jax.Array
    plan_len: jax.Array
    ptr: jax.Array
    target: jax.Array
    target_kind: jax.Array
    target_tag: jax.Array
    explore: jax.Array
    last_pos: jax.Array
    last_measure: jax.Array
    idle: jax.Array
    since_progress: jax.Array
    pillar_jump: jax.Array
    macro: macro_lib.MacroState
    failed: jax.Array


def init_teacher(plan_rows: jax.Array, plan_len: jax.Array, state: EnvState) -> TeacherState:
    """Teacher memory for one world from a ``[P, 3]`` plan (see ``planner.plan_array``)."""
    return TeacherState(
        plan=jnp.asarray(plan_rows, jnp.int32), plan_len=jnp.asarray(plan_len, jnp.int32), ptr=jnp.int32(0),
        target=jnp.zeros((3,), jnp.int32), target_kind=jnp.int32(NONE), target_tag=jnp.int32(-1),
        explore=jnp.int32(0), last_pos=state.pos, last_measure=jnp.int32(0), idle=jnp.int32(0),
        since_progress=jnp.int32(0), pillar_jump=jnp.bool_(False), macro=macro_lib.MacroState.init(), failed=jnp.bool_(False))


def current_row(ts: TeacherState) -> jax.Array:
    """``[3]`` i32 the subgoal being executed (:data:`NOOP_ROW` once the plan is done)."""
    return plan_row(ts.plan, ts.ptr, ts.plan_len)


# --------------------------------------------------------------------------- target search
def _held_tiers(inventory: jax.Array) -> jax.Array:
    """``[NUM_BLOCKS]`` i32 tier of the best held tool of each block's tool class."""
    tiers = jnp.stack([env_lib.best_tool(inventory, c)[0] for c in range(4)])
    return tiers[crafting.T["blk_tool"]]


def _near_lava(blocks: jax.Array) -> jax.Array:
    lava = (blocks == B["lava"]).astype(jnp.int8)
    return jax.lax.reduce_window(lava, jnp.int8(0), jax.lax.max, (3, 3, 3), (1, 1, 1), "SAME") > 0


def search_block(state: EnvState, tag: jax.Array, sp: StaticEnvParams, radius: int | None = None):
    """(found bool, cell ``[3]`` i32): the cheapest block to break for ``tag``.

    Cost: ``|dx| + |dz| + 1.5 |dy|`` plus 10 when it is 3+ blocks above the feet (needs
    pillaring); blocks next to lava and blocks the held tools cannot harvest are
    excluded.  One pass over the ``[X, Y, Z]`` grid.  ``radius`` (static): only blocks within
    that horizontal Chebyshev distance count (the *local* teacher, whose choices are closer to
    what a learner with a local view could make; ``None``: the whole grid).
    """
    ok = jnp.asarray(BLOCK_MATCH)[tag] & (_held_tiers(state.inventory) >= crafting.T["blk_min_tier"])
    mask = ok[state.blocks] & ~_near_lava(state.blocks)
    X, Y, Z = sp.shape
    dx = jnp.abs(jnp.arange(X) - state.pos[0])[:, None, None]
    dyr = (jnp.arange(Y) - state.pos[1])[None, :, None]
    dz = jnp.abs(jnp.arange(Z) - state.pos[2])[None, None, :]
    cost = (dx + dz).astype(jnp.float32) + 1.5 * jnp.abs(dyr) + 10.0 * (dyr >= 3)
    if radius is not None:
        mask = mask & (jnp.maximum(dx, dz) <= radius)
    cost = jnp.where(mask, cost, jnp.inf)
    i = jnp.argmin(cost.reshape(-1))
    cell = jnp.stack(jnp.unravel_index(i, (X, Y, Z))).astype(jnp.int32)
    return jnp.isfinite(cost.reshape(-1)[i]), cell


def _explore_goal(key, state: EnvState, sp: StaticEnvParams) -> jax.Array:
    kx, kz = jax.random.split(key)
    x = jax.random.randint(kx, (), sp.pad + 1, sp.pad + sp.size - 1)
    z = jax.random.randint(kz, (), sp.pad + 1, sp.pad + sp.size - 1)
    return jnp.stack([x, state.heightmap[x, z], z]).astype(jnp.int32)


def needs_search(ts: TeacherState, state: EnvState) -> jax.Array:
    """bool: the current block subgoal has no valid target (the grid search must run)."""
    row = current_row(ts)
    block_goal = (row[0] == task_lib.VERB["mine"]) | (row[0] == task_lib.VERB["collect"])
    tag = jnp.clip(row[1], 0, content.NUM_TAGS - 1)
    here = env_lib.block_at(state.blocks, ts.target)
    valid = (ts.target_kind == BLOCK) & (ts.target_tag == row[1]) & jnp.asarray(BLOCK_MATCH)[tag, here]
    exploring = (ts.target_kind == EXPLORE) & (ts.explore > 0) & (ts.target_tag == row[1])
    return block_goal & ~valid & ~exploring


def apply_search(key, ts: TeacherState, state: EnvState, sp: StaticEnvParams, radius: int | None = None) -> TeacherState:
    """Run the grid search for the current subgoal and store the target (or an explore goal)."""
    row = current_row(ts)
    found, cell = search_block(state, jnp.clip(row[1], 0, content.NUM_TAGS - 1), sp, radius)
    goal = jnp.where(found, cell, _explore_goal(key, state, sp))
    return ts.replace(target=goal, target_kind=jnp.where(found, BLOCK, EXPLORE), target_tag=row[1],
                      explore=jnp.where(found, 0, EXPLORE_STEPS))


# --------------------------------------------------------------------------- navigation
def _solid(state, c):
    return crafting.T["blk_solid"][env_lib.block_at(state.blocks, c)]


def _is(state, c, name):
    return env_lib.block_at(state.blocks, c) == B[name]


def _pillar_item(state: EnvState):
    have = state.inventory[jnp.asarray(PILLAR_ITEMS)] > 0
    return jnp.asarray(PILLAR_PLACE)[jnp.argmax(have)], have.any()


def navigate(state: EnvState, goal: jax.Array, attack_ok: jax.Array, walk_only: jax.Array,
             pillar_jump: jax.Array = False):
    """(action i32, pillar_jump bool): the action that brings the agent closer to breaking /
    hitting ``goal`` ``[3]``, and whether it is a jump that must be followed by placing a
    block below (pass it back as ``pillar_jump`` on the next step).

    ``attack_ok`` bool: attacking now hits the goal (block or mob), so attack.
    ``walk_only`` bool: the goal is a place to walk to (exploring), not to break.
    """
    p = state.pos
    d = goal - p
    hx, dy, hz = d[0], d[1], d[2]
    horiz = jnp.abs(hx) + jnp.abs(hz)
    along_x = jnp.abs(hx) >= jnp.abs(hz)
    dirv = jnp.where(along_x, jnp.stack([jnp.sign(hx), 0, 0]), jnp.stack([0, 0, jnp.sign(hz)])).astype(jnp.int32)
    dirs = jnp.asarray(env_lib.DIRS)
    # Keep the current heading while it still closes the distance (no zig-zag turning).
    facing = dirs[state.yaw]
    keep = (facing[0] * hx + facing[2] * hz) > 0
    dirv = jnp.where(keep, facing, dirv)
    want_yaw = jnp.where(keep, state.yaw, jnp.argmax((dirs == dirv[None]).all(-1)))
    turn = jnp.where((want_yaw - state.yaw) % 4 == 3, A.TURN_LEFT, A.TURN_RIGHT)
    front = p + dirv
    f1, f2, fm, h2 = front + UP, front + 2 * UP, front - UP, p + 2 * UP
    pillar_action, has_pillar = _pillar_item(state)
    grounded = _solid(state, p - UP)

    gaze = env_lib.attack_target(state)

    def aim(c):
        return macro_lib.aim(state, c, gaze)[0]

    # Climb in place: clear above the head, look down, jump, place a block below.  From
    # the ground, first dig enough dirt for the whole pillar out of the cells around.
    n_pillar = state.inventory[jnp.asarray(PILLAR_ITEMS)].sum()
    def diggable_ground(v):
        c = p + v
        return jnp.asarray(DIRT_BLOCKS)[env_lib.block_at(state.blocks, c - UP)] & ~_solid(state, c) & ~_solid(state, c + UP)

    ground = jax.vmap(diggable_ground)(dirs)  # [4] per heading
    ground_ahead = ground[state.yaw]
    # Gather what the climb needs, topping up (for the trunk above) while dirt is at hand.
    gather = grounded & ((n_pillar < dy - 2) | (ground.any() & (n_pillar < dy)))
    dig_dirt = jnp.where(ground_ahead, jnp.where(state.pitch != 2, A.LOOK_DOWN, A.ATTACK), A.TURN_RIGHT)
    climb = jnp.where(_solid(state, h2), aim(h2),
                      jnp.where(gather, dig_dirt,
                                jnp.where(state.pitch != 2, A.LOOK_DOWN,
                                          jnp.where(grounded, A.JUMP, jnp.where(has_pillar, pillar_action, A.NOOP)))))
    # Dig down in place unless lava is under the cell below.
    below = p - UP
    safe_down = ~_is(state, below - UP, "lava") & ~_is(state, below, "lava")
    dig_down = jnp.where(safe_down, aim(below), A.FORWARD)
    # Walk one cell along dirv.
    lava_ahead = _is(state, front, "lava") | _is(state, fm, "lava")
    fill_lava = jnp.where(has_pillar, jnp.where(_is(state, front, "lava"),
                                                jnp.where(state.pitch != 1, aim(f1), pillar_action),
                                                jnp.where(state.pitch != 2, A.LOOK_DOWN, pillar_action)), turn)
    step_up = jnp.where(~_solid(state, f2) & ~_solid(state, h2), A.JUMP,
                        jnp.where(_solid(state, f2), aim(f2), aim(h2)))
    blocked = jnp.where(_solid(state, f1), aim(f1), jnp.where(dy >= 0, step_up, aim(front)))
    down_stair = (dy <= -1) & _solid(state, fm) & ~_is(state, fm - UP, "lava") & (horiz > 1)
    walk = jnp.where(_solid(state, f1) | _solid(state, front), blocked,
                     jnp.where(lava_ahead, fill_lava, jnp.where(down_stair, aim(fm), A.FORWARD)))
    # Goal in the front column.
    in_front = jnp.where((dy >= -1) & (dy <= 2), aim(goal), jnp.where(dy >= 3, climb, walk))
    in_front = jnp.where(walk_only, walk, in_front)
    aligned = state.yaw == want_yaw
    horizontal_move = jnp.where(~aligned, turn, jnp.where(horiz == 1, in_front, walk))
    vertical = jnp.where((dy == -1) | (dy == 2), aim(goal),
                         jnp.where(dy >= 3, climb, jnp.where(dy <= -2, dig_down, A.BACK)))
    action = jnp.where(horiz == 0, jnp.where(walk_only, A.NOOP, vertical), horizontal_move)
    # Gathering dirt for a pillar looks around in any direction (before re-aligning).
    climbing = ~walk_only & (dy >= 3) & (horiz <= 1)
    action = jnp.where(climbing & gather & ~_solid(state, h2), dig_dirt, action)
    action = jnp.where(attack_ok, A.ATTACK, action)
    # The step after a pillar jump is the only one in which the block can go below.
    place_now = pillar_jump & has_pillar & ~grounded & (state.pitch == 2)
    action = jnp.where(place_now, pillar_action, action).astype(jnp.int32)
    return action, climbing & ~place_now & (action == A.JUMP)


def _mob_goal(state: EnvState, tag: jax.Array):
    """(found, slot, cell): nearest live mob whose drops include ``tag``."""
    m = state.mobs
    match = jnp.asarray(MOB_MATCH)[tag][m.kind] & (m.kind > 0)
    dist = jnp.abs(m.pos - state.pos[None]).sum(-1)
    cost = jnp.where(match, dist, 1 << 20)
    i = jnp.argmin(cost)
    return match.any(), i, m.pos[i]


def _hostile_near(state: EnvState):
    m = state.mobs
    hostile = crafting.T["mob_hostile"][m.kind] & (m.kind > 0)
    rel = m.pos - state.pos[None]
    near = hostile & (jnp.abs(rel[:, 0]) + jnp.abs(rel[:, 2]) <= FIGHT_RANGE) & (jnp.abs(rel[:, 1]) <= 1)
    dist = jnp.where(near, jnp.abs(rel).sum(-1), 1 << 20)
    i = jnp.argmin(dist)
    return near.any(), i, m.pos[i]


def motor_action(ts: TeacherState, state: EnvState, row: jax.Array):
    """(action i32, pillar_jump bool) for a motor row, given the searched target in ``ts``."""
    tag = jnp.clip(row[1], 0, content.NUM_TAGS - 1)
    is_kill = row[0] == task_lib.VERB["kill"]
    mob_found, mob_slot, mob_cell = _mob_goal(state, tag)
    fight, h_slot, h_cell = _hostile_near(state)
    slot_in_front, any_front = env_lib.mob_in_front(state)
    # Goal: a hostile next to us, else the kill target, else the block / explore target.
    use_mob = fight | (is_kill & mob_found)
    goal_slot = jnp.where(fight, h_slot, mob_slot)
    goal = jnp.where(fight, h_cell, jnp.where(is_kill & mob_found, mob_cell, ts.target))
    hit_mob = any_front & (slot_in_front == goal_slot)
    cell, valid = env_lib.attack_target(state)
    hit_block = (ts.target_kind == BLOCK) & valid & (cell == ts.target).all() & ~any_front
    attack_ok = jnp.where(use_mob, hit_mob, hit_block)
    walk_only = ~use_mob & (ts.target_kind == EXPLORE)
    action, pillar_jump = navigate(state, goal, attack_ok, walk_only, ts.pillar_jump)
    food = state.inventory[crafting.T["food_item"]] > 0
    eat = (state.health < EAT_BELOW) & food.any() & ~fight
    action = jnp.where(eat & ~ts.pillar_jump, A.USE, action)
    return action.astype(jnp.int32), pillar_jump & ~eat


def _progress_bookkeeping(key, ts: TeacherState, state: EnvState, row, sp):
    """Stuck detection: no movement and no subgoal progress for a while -> explore."""
    measure = task_lib.subgoal_measure(state, row)
    moved = (state.pos != ts.last_pos).any() | (measure != ts.last_measure)
    idle = jnp.where(moved, 0, ts.idle + 1)
    since = jnp.where(measure > ts.last_measure, 0, ts.since_progress + 1)
    stuck = (idle >= STUCK_STEPS) | (since >= NO_PROGRESS_STEPS)
    since = jnp.where(stuck, 0, since)
    # An explore goal counts as reached one column away.
    arrived = (ts.target_kind == EXPLORE) & (jnp.abs(ts.target - state.pos)[jnp.array([0, 2])].sum() <= 1)
    ts = ts.replace(explore=jnp.where(arrived, 0, ts.explore))
    goal = _explore_goal(key, state, sp)
    ts = ts.replace(last_pos=state.pos, last_measure=measure, idle=jnp.where(stuck, 0, idle), since_progress=since,
                    target=jnp.where(stuck, goal, ts.target),
                    target_kind=jnp.where(stuck, EXPLORE, ts.target_kind),
                    explore=jnp.where(stuck, EXPLORE_STEPS, jnp.maximum(ts.explore - 1, 0)))
    return ts


def _advance(ts: TeacherState, state: EnvState) -> TeacherState:
    return ts.replace(ptr=advance_pointer(ts.plan, ts.ptr, ts.plan_len, state))


def _kill_explore(key, ts: TeacherState, state: EnvState, row, sp) -> TeacherState:
    """A kill subgoal with no matching mob alive: wander to random places."""
    tag = jnp.clip(row[1], 0, content.NUM_TAGS - 1)
    found, _, _ = _mob_goal(state, tag)
    need = (row[0] == task_lib.VERB["kill"]) & ~found & ((ts.target_kind != EXPLORE) | (ts.explore <= 0))
    goal = _explore_goal(key, state, sp)
    return ts.replace(target=jnp.where(need, goal, ts.target),
                      target_kind=jnp.where(need, EXPLORE, ts.target_kind),
                      explore=jnp.where(need, EXPLORE_STEPS, ts.explore), target_tag=jnp.where(need, row[1], ts.target_tag))


def act(key, ts: TeacherState, state: EnvState, sp: StaticEnvParams):
    """(action i32, TeacherState) once the target search (if any) has run."""
    k1, k2 = jax.random.split(key)
    row = current_row(ts)
    ts = _kill_explore(k1, ts, state, row, sp)
    use_macro = ~macro_lib.is_motor(row) | macro_lib.busy(ts.macro)
    m_action, m_state, status = macro_lib.macro_step(state, row, ts.macro, sp)
    motor, pillar_jump = motor_action(ts, state, row)
    action = jnp.where(use_macro, m_action, motor)
    ts = ts.replace(pillar_jump=~use_macro & pillar_jump)
    ts = ts.replace(macro=jax.tree.map(lambda a, b: jnp.where(use_macro, a, b), m_state, ts.macro),
                    failed=ts.failed | (use_macro & (status == macro_lib.INFEASIBLE) & (ts.ptr < ts.plan_len)))
    ts = _progress_bookkeeping(k2, ts, state, row, sp)
    return action.astype(jnp.int32), ts


def teacher_step(key, ts: TeacherState, state: EnvState, sp: StaticEnvParams):
    """One world: (action i32, TeacherState). ``vmap`` over worlds; jit at the call site."""
    ks, ka = jax.random.split(key)
    ts = _advance(ts, state)
    ts = jax.lax.cond(needs_search(ts, state), lambda t: apply_search(ks, t, state, sp), lambda t: t, ts)
    return act(ka, ts, state, sp)


def teacher_step_batch(key, ts: TeacherState, state: EnvState, sp: StaticEnvParams, max_searches: int = 8,
                       radius: int | None = None):
    """``N`` worlds (leading axis on ``ts`` and ``state``): (actions ``[N]`` i32, TeacherState).

    The grid search runs for at most ``max_searches`` (static) of the worlds that need
    it this step, chosen in index order; the others search on a later step (they act
    on their previous target meanwhile).  With ``max_searches >= N`` every world
    searches whenever it needs to, as in ``vmap(teacher_step)`` (random explore goals
    come from differently split keys, so trajectories are not bit-identical).
    """
    n = ts.ptr.shape[0]
    keys = jax.random.split(key, 2 * n).reshape(2, n, -1)
    ts = jax.vmap(_advance)(ts, state)
    need = jax.vmap(needs_search)(ts, state)
    k = min(max_searches, n)

    def run_searches(t):
        idx = jnp.argsort(~need, stable=True)[:k]
        sub_ts = jax.tree.map(lambda x: x[idx], t)
        sub_state = jax.tree.map(lambda x: x[idx], state)
        new = jax.vmap(lambda kk, a, s: apply_search(kk, a, s, sp, radius))(keys[0][idx], sub_ts, sub_state)
        chosen = need[idx]
        merged = jax.tree.map(lambda nw, old: jnp.where(chosen.reshape((-1,) + (1,) * (nw.ndim - 1)), nw, old),
                              new, sub_ts)
        return jax.tree.map(lambda x, m: x.at[idx].set(m), t, merged)

    ts = jax.lax.cond(need.any(), run_searches, lambda t: t, ts)
    return jax.vmap(lambda kk, t, s: act(kk, t, s, sp))(keys[1], ts, state)


# --------------------------------------------------------------------------- rollouts
def teacher_policy(max_searches: int = 8):
    """The teacher as a policy function of :func:`moec_jax.rl.rollout.rollout` (its state is the
    :class:`TeacherState` batch; it reads the privileged world state)."""
    def act(params, key, ts, state, obs, cond):
        return teacher_step_batch(key, ts, state, params, max_searches)
    return act


def init_rollout(keys: jax.Array, params, plans: jax.Array, plan_lens: jax.Array,
                 sp: StaticEnvParams) -> rollout_lib.RolloutCarry:
    """Reset ``N`` worlds (per-world ``params``) and teachers for plans ``[N, P, 3]``; the
    teachers' state is ``carry.policy``."""
    state, first = jax.vmap(lambda k, p: env_lib.reset(k, p, sp))(keys, params)
    ts = jax.vmap(init_teacher)(plans, plan_lens, state)
    return rollout_lib.rollout_init(state, first.observation, policy_state=ts)


def _record(c, a, ts, live):
    # ts.ptr is the pointer the action was chosen with (acting never moves it).
    return c.obs, a, jax.vmap(current_row)(ts), live


def rollout(key, carry: rollout_lib.RolloutCarry, params, sp: StaticEnvParams, steps: int, max_searches: int = 8,
            record: bool = False):
    """Run ``steps`` (static) teacher steps of all worlds (task episodes of the one evaluation loop).

    Returns (carry, trace); with ``record`` the trace holds per step the observation the action
    was chosen from, the action ``[N]``, the subgoal row ``[N, 3]`` and a ``live`` ``[N]`` mask
    (the episode was still running), else ``None``."""
    return rollout_lib.rollout(teacher_policy(max_searches), sp, key, carry, params, sp, steps,
                               record=_record if record else None)
