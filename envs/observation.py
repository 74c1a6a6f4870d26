"""Egocentric symbolic observation and the action mask.

The local window is one ``dynamic_slice`` of the padded grid and one gather that
rotates it to the agent's yaw; block ids stay ``uint8`` (networks embed them).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import actions, content, crafting
from envs.types import EnvParams, EnvState, Observation, StaticEnvParams

T = crafting.T
FORWARD = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # (dx, dz) per yaw
RIGHT = np.array([[0, 1], [-1, 0], [0, -1], [1, 0]])  # right-hand side (Minecraft: east -> south)


def _rotation_index(sp: StaticEnvParams) -> np.ndarray:
    """``[4, Wx*Wy*Wz]`` flat indices that turn the world-aligned window egocentric."""
    r = sp.obs_radius
    wx, wy, wz = sp.window
    f, y, s = np.meshgrid(np.arange(-r, r + 1), np.arange(wy), np.arange(-r, r + 1), indexing="ij")
    out = []
    for yaw in range(4):
        x = r + f * FORWARD[yaw, 0] + s * RIGHT[yaw, 0]
        z = r + f * FORWARD[yaw, 1] + s * RIGHT[yaw, 1]
        out.append((x * wy * wz + y * wz + z).reshape(-1))
    return np.stack(out).astype(np.int32)


def local_window(blocks: jax.Array, pos: jax.Array, sp: StaticEnvParams) -> jax.Array:
    """World-aligned ``sp.window`` block ids centred on the feet cell ``pos``."""
    r, h = sp.obs_radius, sp.obs_half_height
    return jax.lax.dynamic_slice(blocks, (pos[0] - r, pos[1] - h, pos[2] - r), sp.window)


def stations_in_reach(window: jax.Array, sp: StaticEnvParams):
    """(table_near, furnace_near) bools: a crafting table / furnace within ``sp.reach``
    (Chebyshev) of the feet or head cell."""
    r, h, k = sp.obs_radius, sp.obs_half_height, sp.reach
    sub = jax.lax.slice(window, (r - k, h - k, r - k), (r + k + 1, h + k + 2, r + k + 1))
    return (sub == content.BLOCK["crafting_table"]).any(), (sub == content.BLOCK["furnace"]).any()


def is_day(state: EnvState, params: EnvParams) -> jax.Array:
    return state.time < (params.day_fraction * params.day_length).astype(jnp.int32)


def sky_light(state: EnvState, params: EnvParams) -> jax.Array:
    """f32 light at the agent's head: daylight 1, moonlight 0.25, under the sky line 0."""
    head_y = state.pos[1] + 1
    exposed = head_y >= state.heightmap[state.pos[0], state.pos[2]]
    return jnp.where(exposed, jnp.where(is_day(state, params), 1.0, 0.25), 0.0)


def action_mask(state: EnvState, table_near, furnace_near, place_ok) -> jax.Array:
    """``[NUM_ACTIONS]`` bool: motor actions always; place/equip when held; recipes when feasible."""
    inv = state.inventory
    place = (inv[T["place_item"]] > 0) & place_ok
    equip = inv[T["equip_item"]] > 0
    craft = crafting.can_craft(inv, state.fuel_credit, table_near, furnace_near)
    return jnp.concatenate([jnp.ones((len(actions.MOTOR_ACTIONS),), bool), place, equip, craft])


def observe(state: EnvState, params: EnvParams, sp: StaticEnvParams, place_ok) -> Observation:
    """Observation of ``state``; ``place_ok`` bool says whether a place cell exists."""
    window = local_window(state.blocks, state.pos, sp)
    table_near, furnace_near = stations_in_reach(window, sp)
    rot = jnp.asarray(_rotation_index(sp))[state.yaw]
    blocks = window.reshape(-1)[rot].reshape(sp.window)
    fwd = jnp.asarray(FORWARD)[state.yaw]
    right = jnp.asarray(RIGHT)[state.yaw]
    rel = state.mobs.pos - state.pos[None]
    ego = jnp.stack([rel[:, 0] * fwd[0] + rel[:, 2] * fwd[1], rel[:, 1],
                     rel[:, 0] * right[0] + rel[:, 2] * right[1]], -1)
    inside = (jnp.abs(ego[:, 0]) <= sp.obs_radius) & (jnp.abs(ego[:, 2]) <= sp.obs_radius) & (
        jnp.abs(ego[:, 1]) <= sp.obs_half_height)
    visible = inside & (state.mobs.kind > 0)
    mob_kind = jnp.where(visible, state.mobs.kind, 0)
    max_h = jnp.maximum(T["mob_health"][state.mobs.kind], 1).astype(jnp.float32)
    feet = state.blocks[state.pos[0], state.pos[1], state.pos[2]]
    head = state.blocks[state.pos[0], state.pos[1] + 1, state.pos[2]]
    surface = state.heightmap[state.pos[0], state.pos[2]]
    phase = 2 * jnp.pi * state.time / params.day_length
    agent = jnp.concatenate([
        jnp.array([state.health / 20.0]),
        jax.nn.one_hot(state.yaw, 4), jax.nn.one_hot(state.pitch, 3),
        jnp.array([
            (state.pos[1] - sp.pad_y) / sp.height,
            (surface - state.pos[1]) / sp.height,
            sky_light(state, params),
            jnp.sin(phase), jnp.cos(phase),
            is_day(state, params),
            (feet == content.BLOCK["water"]) | (head == content.BLOCK["water"]),
            (feet == content.BLOCK["lava"]) | (head == content.BLOCK["lava"]),
            state.airborne > 0,
            state.fuel_credit / 8.0,
            table_near, furnace_near,
        ]),
    ]).astype(jnp.float32)
    return Observation(
        blocks=blocks,
        mob_kind=mob_kind,
        mob_rel=jnp.where(visible[:, None], ego, 0).astype(jnp.float32),
        mob_health=jnp.where(visible, state.mobs.health / max_h, 0.0),
        inventory=state.inventory,
        equipped=state.equipped,
        agent=agent,
        action_mask=action_mask(state, table_near, furnace_near, place_ok),
    )
