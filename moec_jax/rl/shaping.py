"""A potential on a motor subgoal's target, for potential-based reward shaping of a new expert's PPO (ours).

Not in the paper: Eq. 13's reward is 1 on the step the subgoal completes and 0 otherwise, and a new head for
``mine diamond`` from its subgoal's start rarely completes it in 32 updates (issue #43: deep-ore heads gained
+1.6 to +10.3 points).  Shaping with a potential, ``F = gamma * Phi(s') - Phi(s)`` with ``Phi(s') = 0`` when the
episode terminates (Ng, Harada & Russell, ICML 1999), gives a signal before the first success and leaves the
optimal policies those of the unshaped return: a terminated episode's shaped return is its Eq. 13 return minus
``Phi(s_0)``, and at a truncation PPO bootstraps ``V(s_T)``, which learns the shaped value there.

``Phi(s) = progress(s) - (d_window(s) + d_band(s)) / scale`` for the verbs ``mine`` and ``collect`` (0 for the
others):

* ``progress``: ``min(measure, count) / count`` of the subgoal (``tasks.subgoal_measure``), so breaking a target
  that was in view, and is now counted, does not read as moving away from the targets;

* ``d_window``: the L1 distance from the agent's feet to the nearest cell of a *target* block (one whose drop,
  or alternative drop, is a member of the subgoal's tag: stone and cobblestone for ``cobblestone``) in the
  ``(2r+1) x (2h+1) x (2r+1)`` window around the agent (the observation's window: ``r = sp.obs_radius``,
  ``h = sp.obs_half_height``), or ``2r + h + 1`` when none is in it;
* ``d_band``: how many cells the agent's eye is above the highest layer where a target ore generates
  (``envs.worldgen.ORES``'s Minecraft y range at the world's ``y_scale``): 0 for a target that is not an ore,
  or at depth;
* ``scale = 2r + h + 1 + sp.shape[1]``, so the distance part lies in ``[-1, 0]`` and ``Phi`` in ``[-1, 1]``.

Pure functions over one world (``vmap`` for many); the tables are NumPy constants built once per world shape.
"""
from __future__ import annotations

import functools

import numpy as np

import jax
import jax.numpy as jnp

from envs import content, tasks, worldgen
from envs.types import EnvState, StaticEnvParams

SHAPED_VERBS = ("mine", "collect")


@functools.lru_cache(maxsize=None)
def target_table() -> np.ndarray:
    """bool ``[NUM_TAGS, NUM_BLOCKS]``: block b is a target of tag t (its drop or alternative drop is a member)."""
    members = content.TABLES["tag_members"]  # [T, M] item ids, 0-padded
    out = np.zeros((content.NUM_TAGS, content.NUM_BLOCKS), bool)
    for b, blk in enumerate(content.BLOCKS):
        for drop in (blk.drop, blk.alt_drop):
            if drop == "none" or not blk.breakable:
                continue
            out[:, b] |= (members == content.ITEM[drop]).any(1)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=None)
def band_tops(sp: StaticEnvParams) -> np.ndarray:
    """i32 ``[NUM_TAGS]``: the highest grid layer where a target of tag t can generate, as ``worldgen._ores``
    places it (vein centres below ``hi``, cells one above them), or ``sp.shape[1]`` when some target is not an
    ore (no band)."""
    def top(y0, y1):
        lo = max(1, int(round(y0 * sp.y_scale)))
        return sp.pad_y + max(lo + 1, min(sp.height - 1, int(round(y1 * sp.y_scale))))

    tops = {name: top(y0, y1) for name, _, _, (y0, y1), _, _ in worldgen.ORES}
    table = target_table()
    out = np.full((content.NUM_TAGS,), sp.shape[1], np.int32)
    for t in range(content.NUM_TAGS):
        blocks = [content.BLOCK_NAMES[b] for b in np.nonzero(table[t])[0]]
        if blocks and all(b in tops for b in blocks):
            out[t] = max(tops[b] for b in blocks)
    out.setflags(write=False)
    return out


def target_distance(state: EnvState, row: jax.Array, sp: StaticEnvParams, r: int, h: int) -> jax.Array:
    """f32: L1 distance from ``state.pos`` to the nearest target cell of subgoal ``row``'s tag in the
    ``(2r+1, 2h+1, 2r+1)`` window around it (clamped inside the grid), ``2r + h + 1`` when none is there."""
    size = np.array([2 * r + 1, 2 * h + 1, 2 * r + 1])
    start = jnp.clip(state.pos - jnp.array([r, h, r]), 0, jnp.array(sp.shape) - size)
    window = jax.lax.dynamic_slice(state.blocks, start, tuple(int(s) for s in size))
    target = jnp.asarray(target_table())[row[1]][window.astype(jnp.int32)]  # [2r+1, 2h+1, 2r+1]
    dist = sum(jnp.abs(start[a] + jnp.arange(size[a]) - state.pos[a]).reshape([-1 if b == a else 1 for b in range(3)])
               for a in range(3))
    none = jnp.float32(2 * r + h + 1)
    return jnp.minimum(jnp.min(jnp.where(target, dist, none)), none).astype(jnp.float32)


def potential(state: EnvState, row: jax.Array, sp: StaticEnvParams) -> jax.Array:
    """f32 ``Phi(s)`` in ``[-1, 1]`` of subgoal ``row`` (verb, tag, count) in one world (module docstring);
    0 for verbs other than ``mine`` / ``collect``."""
    r, h = sp.obs_radius, sp.obs_half_height
    motor = jnp.isin(row[0], jnp.array([tasks.VERB[v] for v in SHAPED_VERBS]))
    count = jnp.maximum(row[2], 1)
    progress = jnp.minimum(tasks.subgoal_measure(state, row), count).astype(jnp.float32) / count
    # the eye (pos + 1) level with the band's top layer: a target there can be mined straight ahead
    band = jnp.maximum(state.pos[1] + 1 - jnp.asarray(band_tops(sp))[row[1]], 0).astype(jnp.float32)
    scale = jnp.float32(2 * r + h + 1 + sp.shape[1])
    return jnp.where(motor, progress - (target_distance(state, row, sp, r, h) + band) / scale, 0.0)
