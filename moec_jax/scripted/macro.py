"""Deterministic macro executor for non-motor subgoals (craft / smelt / place / equip).

JARVIS-1 and the paper hand crafting and smelting to scripted executors rather than
to the learned controller (Sec. 3.1: the controller's experts are motor skills).
This module is that executor, shared by the scripted teacher and the MoEC
controller.  It is one pure, vmappable step function:

``macro_step(state, row, mstate, sp) -> (action i32, MacroState, status i32)``

It never moves the agent.  Per step it:

1. picks the first feasible recipe producing a member of the row's target tag
   (``envs.crafting.can_craft``, primary recipe first) and emits its action;
2. if the recipe needs a station that is not in reach, places one (crafting
   table / furnace) when held, or crafts a crafting table from planks first, turning
   or looking up/down to find a free cell;
3. remembers every station it placed, and picks them up again (attacks them) before
   the caller moves on to a motor subgoal (``mstate.pending``), so the inventory the
   planner counted on stays true;
4. fuel is chosen the way a player does, by the world's rule
   (``content.FUEL_ORDER``: coal or charcoal, else planks, else logs).

Status: ``RUNNING`` (keep calling), ``DONE`` (the subgoal holds; for a motor or
padding row: nothing is left to pick up),
``INFEASIBLE`` (no recipe can run even with stations: a missing ingredient or fuel,
a planning error for the judge).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import actions as A
from envs import content, crafting, env as env_lib, observation, tasks as task_lib
from envs.types import EnvState, StaticEnvParams

RUNNING, DONE, INFEASIBLE = 0, 1, 2
STATIONS = ("crafting_table", "furnace")
STATION_ITEM = np.array([content.ITEM[s] for s in STATIONS], np.int32)
STATION_BLOCK = np.array([content.BLOCK[s] for s in STATIONS], np.int32)
STATION_PLACE = np.array([A.PLACE_START + content.PLACEABLE.index(s) for s in STATIONS], np.int32)
CRAFT_TABLE = A.craft_action("craft_crafting_table")
PICKUP_PATIENCE = 40  # attacks tried on a placed station before giving up on it
SEARCH_TURNS = 12  # turns / looks tried to find a free cell before clearing one


RECIPES_BY_TAG = crafting.RECIPES_BY_TAG
_EQUIP_INDEX = np.full((content.NUM_TAGS,), -1, np.int32)
_PLACE_INDEX = np.full((content.NUM_TAGS,), -1, np.int32)
for _i, _n in enumerate(content.EQUIPPABLE):
    _EQUIP_INDEX[content.TAG[_n]] = _i
for _i, _n in enumerate(content.PLACEABLE):
    _PLACE_INDEX[content.TAG[_n]] = _i


@struct.dataclass
class MacroState:
    """Per-world executor memory.

    pending ``[2]`` bool: a station (table, furnace) we placed and must pick up;
    cell ``[2, 3]`` i32 where it stands; patience ``[2]`` i32 attacks left for it;
    search i32 turns spent looking for a free cell to place into.
    """

    pending: jax.Array
    cell: jax.Array
    patience: jax.Array
    search: jax.Array

    @classmethod
    def init(cls) -> "MacroState":
        return cls(pending=jnp.zeros((2,), bool), cell=jnp.zeros((2, 3), jnp.int32),
                   patience=jnp.zeros((2,), jnp.int32), search=jnp.int32(0))


def is_motor(row: jax.Array) -> jax.Array:
    """bool: the row is a motor subgoal (mine / collect / kill) for the controller."""
    return (row[0] >= 0) & (row[0] <= task_lib.VERB["kill"])


def busy(mstate: MacroState) -> jax.Array:
    """bool: stations are still to be picked up (call ``macro_step`` before any motor step)."""
    return mstate.pending.any()


def aim(state: EnvState, cell: jax.Array, gaze=None):
    """(action i32, aimed bool): turn / look so that ``attack`` hits the adjacent ``cell``.

    ``cell`` must be the front column (feet level -1..+2) or directly above/below the
    agent; ``aimed`` is true when the gaze already targets it.  ``gaze`` optionally
    passes ``env.attack_target(state)`` when the caller already has it.
    """
    d = cell - state.pos
    dirs = jnp.asarray(env_lib.DIRS)
    want_yaw = jnp.argmax((dirs[:, 0] == d[0]) & (dirs[:, 2] == d[2]))
    horizontal = (jnp.abs(d[0]) + jnp.abs(d[2])) > 0
    want_pitch = jnp.where(d[1] >= 2, 0, jnp.where(d[1] <= -1, 2, 1))
    turn = jnp.where((want_yaw - state.yaw) % 4 == 3, A.TURN_LEFT, A.TURN_RIGHT)
    look = jnp.where(want_pitch < state.pitch, A.LOOK_UP, A.LOOK_DOWN)
    yaw_ok = ~horizontal | (state.yaw == want_yaw)
    action = jnp.where(~yaw_ok, turn, jnp.where(state.pitch != want_pitch, look, A.ATTACK))
    target, valid = env_lib.attack_target(state) if gaze is None else gaze
    return action.astype(jnp.int32), valid & (target == cell).all()


def _pickup(state: EnvState, mstate: MacroState):
    """Action that picks up the first pending station, and the updated memory."""
    blocks_at = jax.vmap(lambda c: env_lib.block_at(state.blocks, c))(mstate.cell)
    still = mstate.pending & (blocks_at == jnp.asarray(STATION_BLOCK)) & (mstate.patience > 0)
    k = jnp.argmax(still)
    action, _ = aim(state, mstate.cell[k])
    patience = mstate.patience.at[k].add(-jnp.where(still[k] & (action == A.ATTACK), 1, 0))
    return action, mstate.replace(pending=still, patience=patience)


def _place_free(state: EnvState, mstate: MacroState, place_action, ok):
    """Place action when a free cell is in front (``ok``, from ``env.place_cell``); else turn / look / clear one."""
    s = mstate.search
    seek = jnp.where(s % 3 == 2, jnp.where(state.pitch == 1, A.LOOK_DOWN, A.LOOK_UP), A.TURN_RIGHT)
    seek = jnp.where(s >= SEARCH_TURNS, A.ATTACK, seek)
    action = jnp.where(ok, place_action, seek)
    return action.astype(jnp.int32), mstate.replace(search=jnp.where(ok, 0, s + 1))


def macro_step(state: EnvState, row: jax.Array, mstate: MacroState, sp: StaticEnvParams):
    """One step of the executor for subgoal ``row`` ``[3]`` i32 (verb, tag, count).

    Returns (action i32, MacroState, status i32 in {RUNNING, DONE, INFEASIBLE}).
    Motor or padding rows only pick up pending stations (DONE when none are left).
    """
    verb, tag = row[0], jnp.clip(row[1], 0, content.NUM_TAGS - 1)
    done = task_lib.subgoal_done(state, row) | ~(verb >= task_lib.VERB["craft"])
    inv = state.inventory
    window = observation.local_window(state.blocks, state.pos, sp)
    table_near, furnace_near = observation.stations_in_reach(window, sp)
    feasible = crafting.can_craft(inv, state.fuel_credit, table_near, furnace_near)
    with_stations = crafting.can_craft(inv, state.fuel_credit, jnp.bool_(True), jnp.bool_(True))
    ids = jnp.asarray(RECIPES_BY_TAG)[tag]
    valid = ids >= 0
    safe = jnp.clip(ids, 0, content.NUM_RECIPES - 1)
    now = valid & feasible[safe]
    later = valid & with_stations[safe]
    r_now, r_later = safe[jnp.argmax(now)], safe[jnp.argmax(later)]
    # The station the first recipe that could run with stations is missing.
    needs_table = crafting.T["rec_table"][r_later] & ~table_near
    needs_furnace = crafting.T["rec_furnace"][r_later] & ~furnace_near
    st = jnp.where(needs_table, 0, 1)
    st_item = jnp.asarray(STATION_ITEM)[st]
    holds_station = inv[st_item] > 0
    can_make_table = feasible[A.action_id("craft_crafting_table") - A.CRAFT_START]

    place_cell, place_ok = env_lib.place_cell(state)
    place_action, ms_place = _place_free(state, mstate, jnp.asarray(STATION_PLACE)[st], place_ok)

    # Place / equip subgoals.
    p_idx = jnp.asarray(_PLACE_INDEX)[tag]
    e_idx = jnp.asarray(_EQUIP_INDEX)[tag]
    place_item = crafting.T["place_item"][jnp.clip(p_idx, 0)]
    place_goal_action, ms_goal = _place_free(state, mstate, A.PLACE_START + jnp.clip(p_idx, 0), place_ok)
    is_place, is_equip = verb == task_lib.VERB["place"], verb == task_lib.VERB["equip"]
    is_recipe = (verb == task_lib.VERB["craft"]) | (verb == task_lib.VERB["smelt"])
    equip_ok = (e_idx >= 0) & (inv[crafting.T["equip_item"][jnp.clip(e_idx, 0)]] > 0)
    place_goal_ok = (p_idx >= 0) & (inv[place_item] > 0)

    # Decide (recipe branch).
    craft_now = now.any()
    station_step = ~craft_now & later.any() & (needs_table | needs_furnace)
    place_station = station_step & holds_station
    make_table = station_step & ~holds_station & needs_table & can_make_table
    recipe_action = jnp.where(craft_now, A.CRAFT_START + r_now,
                              jnp.where(place_station, place_action, CRAFT_TABLE))
    recipe_ok = craft_now | place_station | make_table

    action = jnp.where(is_place, place_goal_action,
                       jnp.where(is_equip, A.EQUIP_START + jnp.clip(e_idx, 0), recipe_action))
    ok = jnp.where(is_place, place_goal_ok, jnp.where(is_equip, equip_ok, recipe_ok & is_recipe))
    search = jnp.where(is_place, ms_goal.search, jnp.where(place_station, ms_place.search, 0))
    ms = mstate.replace(search=search)
    # Remember a station we are placing this step (the cell the world will use).
    placing = ~done & ok & ~is_place & ~is_equip & place_station & place_ok & (action == jnp.asarray(STATION_PLACE)[st])
    ms = ms.replace(pending=ms.pending.at[st].set(ms.pending[st] | placing),
                    cell=jnp.where(placing, ms.cell.at[st].set(place_cell), ms.cell),
                    patience=jnp.where(placing, ms.patience.at[st].set(PICKUP_PATIENCE), ms.patience))

    # A motor (or padding) row means the agent is about to walk away: pick up what we
    # placed first.  Between consecutive crafts the stations stay where they are.
    leaving = ~(verb >= task_lib.VERB["craft"])
    pick_action, ms_pick = _pickup(state, mstate)
    has_pending = ms_pick.pending.any()
    action = jnp.where(leaving, jnp.where(has_pending, pick_action, A.NOOP),
                       jnp.where(done, A.NOOP, jnp.where(ok, action, A.NOOP)))
    ms = _select(leaving, ms_pick, _select(done, mstate, ms))
    status = jnp.where(leaving, jnp.where(has_pending, RUNNING, DONE),
                       jnp.where(done, DONE, jnp.where(ok, RUNNING, INFEASIBLE)))
    return action.astype(jnp.int32), ms, status.astype(jnp.int32)


def _select(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)
