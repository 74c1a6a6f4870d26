"""First-person RGB renderer and a top-down map (pure JAX, jittable, vmappable).

The first-person view is what MoEC's context encoder sees (App. A.2: a 16-frame RGB
clip).  Rays leave the agent's eye, the centre of the head cell
(``pos + (0.5, 1.5, 0.5)``), and walk the voxel grid with an exact DDA.  Because
the eye always sits at a cell centre and the camera has only 4 yaws x 3 pitches,
the whole DDA cell sequence of every pixel is static: it is computed once on the
host per :class:`RenderParams` (``_ray_tables``) and a frame is then a single
gather of ``[H*W, N]`` cells plus a first-hit ``argmax`` -- no loops, static shapes.

Shading: per-face brightness, sky light (day 1.0, night 0.3) for cells open to the
sky (``y >= heightmap``), half of it in shade just under cover, near-darkness deep
underground with a short-range light the agent carries, emissive lava, distance
fog.  Mobs are opaque boxes two cells high in their ``content.MOBS`` colour.
Plants and snow are drawn as low boxes (``_BLOCK_HEIGHT``) so that short grass
does not hide the world.

Nothing here is jitted; the caller jits (``jax.jit(lambda s: render(s, p, sp, rp))``).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, observation
from envs.types import EnvParams, EnvState, StaticEnvParams

B = content.BLOCK
FORWARD3 = np.array([[1, 0, 0], [0, 0, 1], [-1, 0, 0], [0, 0, -1]], np.float64)  # yaw 0..3
RIGHT3 = np.array([[0, 0, 1], [-1, 0, 0], [0, 0, -1], [1, 0, 0]], np.float64)  # as observation.RIGHT
UP3 = np.array([0.0, 1.0, 0.0])
NUM_IDS = content.NUM_BLOCKS + content.NUM_MOB_TYPES  # grid ids after mobs are drawn in
if NUM_IDS > 256:  # draw_mobs keeps the blocks' uint8
    raise ValueError(f"{NUM_IDS} block and mob ids do not fit the uint8 grid draw_mobs draws into")

SKY_DAY = np.array([140, 190, 250], np.float32)
SKY_HORIZON = np.array([205, 225, 250], np.float32)
SKY_NIGHT = np.array([12, 14, 40], np.float32)
CAVE_VOID = np.array([6, 6, 10], np.float32)


@dataclass(frozen=True)
class RenderParams:
    """Static camera settings (hashable; changing one recompiles).

    width, height: output pixels (default 32 x 32, the encoder's input size).
    fov: horizontal field of view in degrees; pitch_deg: camera pitch for pitch
    0 (up) / 2 (down) in degrees (level is 0); max_dist: ray length in blocks
    (about ``2 * obs_radius`` of the default world); lamp_range: blocks lit by
    the light the agent carries underground.
    """

    width: int = 32
    height: int = 32
    fov: float = 80.0
    pitch_deg: float = 35.0
    max_dist: float = 10.0
    lamp_range: float = 6.0

    def __post_init__(self):
        checks = {"width": (self.width, 4, 512), "height": (self.height, 4, 512)}
        for name, (v, lo, hi) in checks.items():
            if not (isinstance(v, int) and lo <= v <= hi):
                raise ValueError(f"RenderParams.{name}={v!r} must be an int in [{lo}, {hi}]")
        for name, v, lo, hi in (("fov", self.fov, 10.0, 150.0), ("pitch_deg", self.pitch_deg, 0.0, 80.0),
                                ("max_dist", self.max_dist, 2.0, 64.0), ("lamp_range", self.lamp_range, 0.0, 64.0)):
            if not lo <= float(v) <= hi:
                raise ValueError(f"RenderParams.{name}={v!r} must be in [{lo}, {hi}]")

    @property
    def num_steps(self) -> int:
        """DDA cells per ray: a ray of length L crosses at most ``L * sqrt(3) + 3`` cells."""
        return int(math.ceil(self.max_dist * math.sqrt(3.0))) + 3


def _block_table(name_to_value: dict, default) -> np.ndarray:
    t = np.full((NUM_IDS,), default, np.float32)
    for n, v in name_to_value.items():
        t[B[n]] = v
    return t


_PLANTS = [b.name for b in content.BLOCKS if not b.solid and b.breakable and b.name != "snow"]
_BLOCK_HEIGHT = _block_table({**{p: 0.6 for p in _PLANTS}, "snow": 0.15}, 1.0)  # box height in the cell
_EMISSIVE = _block_table({"lava": 1.0}, 0.0)
COLOURS = np.concatenate([content.TABLES["blk_colour"], content.TABLES["mob_colour"]]).astype(np.float32)


@functools.lru_cache(maxsize=16)
def _ray_tables(rp: RenderParams) -> dict[str, np.ndarray]:
    """Host-side DDA for every (yaw, pitch, pixel), from a cell-centred eye.

    Returns arrays with a leading ``12 = 4 yaws * 3 pitches`` axis (index yaw*3+pitch):
    ``off [12, P, N+1, 3]`` i8 cell offsets from the eye cell (index 0 is the eye cell),
    ``t [12, P, N+1]`` f32 distance at which the ray enters each cell,
    ``low [12, P, N+1]`` f32 lowest local y (0..1) of the ray inside the cell,
    ``shade [12, P, N+1]`` f32 face brightness of the face entered,
    ``last [12, P]`` i32 index of the last cell within ``max_dist``,
    ``updir [12, P]`` f32 the ray's y direction (sky gradient). ``P = H * W``.
    """
    n = rp.num_steps
    h, w = rp.height, rp.width
    tan_x = math.tan(math.radians(rp.fov) / 2)
    tan_y = tan_x * h / w
    u = (2 * (np.arange(w) + 0.5) / w - 1) * tan_x
    v = (1 - 2 * (np.arange(h) + 0.5) / h) * tan_y
    uu, vv = np.meshgrid(u, v)  # [H, W]; row 0 is the top of the image
    pitches = [math.radians(rp.pitch_deg), 0.0, -math.radians(rp.pitch_deg)]
    out = {k: [] for k in ("off", "t", "low", "shade", "last", "updir")}
    # Face brightness by (axis crossed, ray going +): x sides 0.8, z sides 0.65, top 1.0, bottom 0.5.
    face = np.array([[0.8, 0.8], [1.0, 0.5], [0.65, 0.65]])
    for yaw in range(4):
        for pa in pitches:
            fwd = math.cos(pa) * FORWARD3[yaw] + math.sin(pa) * UP3
            up = -math.sin(pa) * FORWARD3[yaw] + math.cos(pa) * UP3
            d = fwd[None, None] + uu[..., None] * RIGHT3[yaw][None, None] + vv[..., None] * up[None, None]
            d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)  # [P, 3]
            p = d.shape[0]
            step = np.where(d > 0, 1, -1).astype(np.int64)
            with np.errstate(divide="ignore"):
                tdelta = np.where(d != 0, np.abs(1.0 / d), np.inf)
            tmax = 0.5 * tdelta  # the eye is at the cell centre
            cell = np.zeros((p, 3), np.int64)
            offs, ts, shades, axes = [cell.copy()], [np.zeros(p)], [np.zeros(p)], []
            for _ in range(n):
                ax = np.argmin(tmax, axis=1)
                r = np.arange(p)
                ts.append(tmax[r, ax].copy())
                cell[r, ax] += step[r, ax]
                tmax[r, ax] += tdelta[r, ax]
                offs.append(cell.copy())
                shades.append(face[ax, (step[r, ax] > 0).astype(int)])
            off = np.stack(offs, 1)  # [P, N+1, 3]
            t = np.stack(ts, 1)  # [P, N+1]
            t_exit = np.concatenate([t[:, 1:], t[:, -1:] + 1.0], 1)
            eye_y = 0.5
            y_in = eye_y + t * d[:, 1:2] - off[..., 1]
            y_out = eye_y + t_exit * d[:, 1:2] - off[..., 1]
            out["off"].append(off.astype(np.int8))
            out["t"].append(t.astype(np.float32))
            out["low"].append(np.clip(np.minimum(y_in, y_out), 0, 1).astype(np.float32))
            out["shade"].append(np.stack(shades, 1).astype(np.float32))
            out["last"].append(((t <= rp.max_dist).sum(1) - 1).astype(np.int32))
            out["updir"].append(d[:, 1].astype(np.float32))
    tabs = {k: np.stack(v) for k, v in out.items()}
    for v in tabs.values():
        v.setflags(write=False)
    return tabs


def draw_mobs(state: EnvState) -> jax.Array:
    """``[X, Y, Z]`` grid ids in the blocks' dtype (uint8; ``NUM_IDS`` < 256): block ids, with living mobs drawn in
    as ``NUM_BLOCKS + kind`` in their cell and the cell above."""
    grid = state.blocks
    m = state.mobs
    alive = m.kind > 0
    far = jnp.int32(grid.shape[0] + 8)  # out of bounds: dropped
    ids = (content.NUM_BLOCKS + m.kind).astype(grid.dtype)
    for dy in (0, 1):
        x = jnp.where(alive, m.pos[:, 0], far)
        grid = grid.at[x, m.pos[:, 1] + dy, m.pos[:, 2]].set(ids, mode="drop")
    return grid


def daylight(state: EnvState, params: EnvParams) -> jax.Array:
    """f32 sky light: 1.0 by day, 0.3 at night (``observation.is_day``)."""
    return jnp.where(observation.is_day(state, params), 1.0, 0.3)


def sky_colour(state: EnvState, params: EnvParams, updir: jax.Array) -> jax.Array:
    """``[..., 3]`` f32 sky colour (0..255) for rays with y-direction ``updir``."""
    day = observation.is_day(state, params)
    g = jnp.clip(updir, 0.0, 1.0)[..., None]
    day_c = SKY_HORIZON * (1 - g) + SKY_DAY * g
    return jnp.where(day, day_c, jnp.broadcast_to(SKY_NIGHT, day_c.shape))


def ray_hits(state: EnvState, sp: StaticEnvParams, rp: RenderParams = RenderParams()):
    """The cells every pixel's ray crosses and the first one it hits, for one world.

    -> ``cells [P, N+1, 3]`` i32 (grid coordinates, may lie outside it), ``ids [P, N+1]`` grid ids (mobs drawn
    in; air outside the grid), ``first [P]`` i32 the index of the first hit (0 where none) and ``any_hit [P]``
    bool; ``P = H * W``, ``N = rp.num_steps``.  ``first`` is ``argmax(hit, 1)`` of the hit mask
    (``tests/envs/test_render.py`` checks all four against the 3-index gather and argmax they replaced)."""
    tabs = _ray_tables(rp)
    k = state.yaw * 3 + state.pitch
    off = jnp.asarray(tabs["off"])[k].astype(jnp.int32)  # [P, N+1, 3]
    t = jnp.asarray(tabs["t"])[k]
    low = jnp.asarray(tabs["low"])[k]
    shape = jnp.array(sp.shape, jnp.int32)
    eye = state.pos + jnp.array([0, 1, 0], jnp.int32)
    cells = eye[None, None] + off
    inside = ((cells >= 0) & (cells < shape)).all(-1)
    # One flat gather: the cells' row-major indices into the [X, Y, Z] grid (a 3-index gather clamps and
    # combines each index per element and cost about four times as much on the CPU).
    strides = jnp.array([sp.shape[1] * sp.shape[2], sp.shape[2], 1], jnp.int32)
    lin = jnp.where(inside, (cells * strides).sum(-1), 0)
    grid = draw_mobs(state)
    ids = jnp.where(inside, grid.reshape(-1)[lin], B["air"])  # [P, N+1]
    idx = jnp.arange(ids.shape[1])[None]
    valid = (idx > 0) & (t <= rp.max_dist)
    hit = valid & (ids != B["air"]) & (low < jnp.asarray(_BLOCK_HEIGHT)[ids])
    # The first hit along each ray, as ``argmax(hit, 1)`` (0 where nothing is hit): a min-reduce, which the CPU
    # runs several times faster than argmax's index-carrying reduce.
    steps = hit.shape[1]
    first = jnp.min(jnp.where(hit, idx, steps), axis=1)  # [P]
    any_hit = first < steps
    return cells, ids, jnp.where(any_hit, first, 0), any_hit


def render(state: EnvState, params: EnvParams, sp: StaticEnvParams, rp: RenderParams = RenderParams()) -> jax.Array:
    """First-person RGB frame of one world: ``[rp.height, rp.width, 3]`` uint8.

    ``state`` is one (unbatched) :class:`EnvState`; ``vmap`` for many worlds.
    """
    tabs = _ray_tables(rp)
    k = state.yaw * 3 + state.pitch
    t = jnp.asarray(tabs["t"])[k]
    shade = jnp.asarray(tabs["shade"])[k]
    last = jnp.asarray(tabs["last"])[k]
    updir = jnp.asarray(tabs["updir"])[k]
    eye = state.pos + jnp.array([0, 1, 0], jnp.int32)
    cells, ids, first, any_hit = ray_hits(state, sp, rp)
    take = lambda a: jnp.take_along_axis(a, first[:, None], 1)[:, 0]
    hid, ht, hshade = take(ids), take(t), take(shade)
    # Light of the air cell the ray came from (the cell in front of the face it hit).
    prev = jnp.take_along_axis(cells, jnp.maximum(first - 1, 0)[:, None, None], 1)[:, 0]
    end = jnp.take_along_axis(cells, last[:, None, None], 1)[:, 0]

    def sky_depth(cell):
        cx = jnp.clip(cell[:, 0], 0, sp.shape[0] - 1)
        cz = jnp.clip(cell[:, 2], 0, sp.shape[2] - 1)
        return state.heightmap[cx, cz] - cell[:, 1]  # <= 0: open to the sky

    sky = daylight(state, params)
    depth = sky_depth(prev)
    env_light = jnp.where(depth <= 0, sky, jnp.where(depth <= 3, 0.5 * sky, 0.04))
    lamp = 0.6 * jnp.clip(1.0 - ht / jnp.maximum(rp.lamp_range, 1e-3), 0.0, 1.0)
    light = jnp.clip(jnp.maximum(jnp.maximum(env_light, lamp), jnp.asarray(_EMISSIVE)[hid]), 0.0, 1.0)
    base = jnp.asarray(COLOURS)[hid] * (hshade * light)[:, None]
    agent_open = sky_depth(eye[None])[0] <= 0
    fog_c = jnp.where(agent_open, sky_colour(state, params, jnp.zeros(())), CAVE_VOID)
    fog = (0.6 * jnp.clip(ht / rp.max_dist, 0.0, 1.0) ** 2)[:, None]
    hit_c = base * (1 - fog) + fog_c[None] * fog
    miss_c = jnp.where((sky_depth(end) <= 0)[:, None], sky_colour(state, params, updir), CAVE_VOID[None])
    rgb = jnp.where(any_hit[:, None], hit_c, miss_c)
    return jnp.clip(jnp.round(rgb), 0, 255).astype(jnp.uint8).reshape(rp.height, rp.width, 3)


def top_down(state: EnvState, sp: StaticEnvParams, scale: int = 4) -> jax.Array:
    """Top-down map for people: ``[size*scale, size*scale, 3]`` uint8.

    Rows are z, columns x (image up = -z). Each column shows its highest non-air
    block, brighter when higher; mobs are drawn in their colour, the agent red with
    the cell it faces in yellow.
    """
    if not (isinstance(scale, int) and 1 <= scale <= 32):
        raise ValueError(f"top_down scale={scale!r} must be an int in [1, 32]")
    p, n = sp.pad, sp.size
    blocks = state.blocks[p:p + n, :, p:p + n]  # [x, y, z]
    ys = jnp.arange(blocks.shape[1])
    top_y = jnp.max(jnp.where(blocks != B["air"], ys[None, :, None], 0), axis=1)  # [x, z]
    top = jnp.take_along_axis(blocks, top_y[:, None, :], 1)[:, 0].astype(jnp.int32)
    bright = 0.55 + 0.45 * jnp.clip((top_y - sp.pad_y) / sp.height, 0.0, 1.0)
    img = jnp.asarray(COLOURS)[top] * bright[..., None]  # [x, z, 3]
    m = state.mobs
    mx = jnp.where(m.kind > 0, m.pos[:, 0] - p, n + 8)
    img = img.at[mx, m.pos[:, 2] - p].set(jnp.asarray(COLOURS)[content.NUM_BLOCKS + m.kind], mode="drop")
    d = jnp.asarray(FORWARD3.astype(np.int32))[state.yaw]
    fx, fz = state.pos[0] - p + d[0], state.pos[2] - p + d[2]
    img = img.at[fx, fz].set(jnp.array([255.0, 230.0, 0.0]), mode="drop")
    img = img.at[state.pos[0] - p, state.pos[2] - p].set(jnp.array([255.0, 0.0, 0.0]), mode="drop")
    img = jnp.transpose(img, (1, 0, 2))  # rows z, columns x
    img = jnp.repeat(jnp.repeat(img, scale, 0), scale, 1)
    return jnp.clip(jnp.round(img), 0, 255).astype(jnp.uint8)
