"""Host-side text description of a world state, for the judge, the planner and people."""
from __future__ import annotations

from collections import Counter

import numpy as np

from envs import content
from envs.types import BIOMES, EnvParams, EnvState, StaticEnvParams

YAW_NAMES = ("east (+x)", "south (+z)", "west (-x)", "north (-z)")
PITCH_NAMES = ("up", "level", "down")
_SKIP = {"air", "border", "water", "lava"}


def describe(state: EnvState, params: EnvParams | None = None, sp: StaticEnvParams = StaticEnvParams(),
             radius: int = 4) -> str:
    """Multi-line description of one (unbatched) world state.

    Lists biome, position and depth, time of day and light, health, inventory,
    equipment, nearby block types within ``radius`` (counts), nearby mobs, and
    whether a crafting table / furnace is within reach.
    """
    s = jax_to_np(state)
    x, y, z = (int(v) for v in s.pos)
    wy = y - sp.pad_y
    surface = int(s.heightmap[x, z]) - sp.pad_y
    day_len = int(params.day_length) if params is not None else 2400
    frac = float(params.day_fraction) if params is not None else 0.625
    t = int(s.time)
    is_day = t < int(frac * day_len)
    lo = [max(0, x - radius), max(0, y - radius), max(0, z - radius)]
    win = s.blocks[lo[0]: x + radius + 1, lo[1]: y + radius + 2, lo[2]: z + radius + 1]
    counts = Counter(content.BLOCK_NAMES[b] for b in win.reshape(-1))
    near = ", ".join(f"{n} x{c}" for n, c in counts.most_common() if n not in _SKIP) or "nothing solid"
    fluids = [n for n in ("water", "lava") if counts.get(n)]
    inv = ", ".join(f"{content.ITEM_NAMES[i]} x{int(c)}" for i, c in enumerate(s.inventory) if c > 0) or "empty"
    eq = ", ".join(f"{slot}: {content.ITEM_NAMES[int(i)]}" for slot, i in zip(content.EQUIP_SLOTS, s.equipped) if i > 0) or "nothing"
    mobs = []
    for k, p, hp in zip(s.mobs.kind, s.mobs.pos, s.mobs.health):
        if k > 0:
            d = np.abs(p - s.pos).max()
            if d <= 8:
                mobs.append(f"{content.MOB_NAMES[int(k)]} ({int(d)} blocks, {hp:.0f} hp)")
    stations = [n for n in ("crafting_table", "furnace") if n in _stations(s, sp)]
    lines = [
        f"biome: {BIOMES[int(s.biome)]}",
        f"position: x={x - sp.pad} z={z - sp.pad} height={wy} (surface {surface}, {max(0, surface - wy)} blocks below it)",
        f"facing: {YAW_NAMES[int(s.yaw)]}, looking {PITCH_NAMES[int(s.pitch)]}",
        f"time: step {int(s.step)}, {'day' if is_day else 'night'} ({t}/{day_len}); "
        f"{'under the open sky' if y + 1 >= s.heightmap[x, z] else 'underground (dark)'}",
        f"health: {float(s.health):.0f}/20",
        f"inventory: {inv}",
        f"equipped: {eq}",
        f"fuel credit: {float(s.fuel_credit):.2f} smelts",
        f"nearby blocks: {near}" + (f"; fluids nearby: {', '.join(fluids)}" if fluids else ""),
        f"nearby mobs: {', '.join(mobs) or 'none'}",
        f"stations in reach: {', '.join(stations) or 'none'}",
    ]
    return "\n".join(lines)


def _stations(s, sp: StaticEnvParams):
    x, y, z = (int(v) for v in s.pos)
    k = sp.reach
    sub = s.blocks[x - k: x + k + 1, y - k: y + k + 2, z - k: z + k + 1]
    return {content.BLOCK_NAMES[b] for b in np.unique(sub)}


def jax_to_np(tree):
    import jax
    return jax.tree.map(np.asarray, tree)
