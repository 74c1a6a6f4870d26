"""Context clips for training and calibrating the context encoder (App. A.2), with
captions generated from the true state.

A *context* is ``(biome, depth band, light, subgoal)``; the issue's calibration
calls two clips "same context" when all four agree.  A scenario puts a fresh world
into a context (biome through ``EnvParams.biome_probs``; time of day through
``state.time``; underground by carving a small room at a sampled depth into the
rock under the spawn and teleporting the agent into it, with a few blocks of the
subgoal's ore set into its walls), then a scripted heuristic policy (walk to the
nearest block of the subgoal's target, face it, mine it; a random motor action
with probability ``eps``) runs 16 steps while the clip is recorded.

Captions are fixed-length token rows over :data:`VOCAB` (``0`` = pad):
``[biome, depth, light, subgoal, 5 most common blocks in view window, mobs in the
window (6 slots)]``.  Everything is pure JAX (``vmap`` for worlds; the caller jits).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import actions as A, content, env as env_lib, observation, render
from envs.types import BIOMES, EnvParams, EnvState, StaticEnvParams
from moec_jax.nets import clips as clip_lib
from moec_jax.nets.features import NUM_SYMBOLIC_FEATURES, symbolic_features  # noqa: F401 (re-exported)

DEPTH_BANDS = ("surface", "underground", "deep")
LIGHTS = ("day", "night", "dark")
# Subgoal -> (depth band it is played in, target blocks).
SUBGOAL_TARGETS = {
    "log": ("surface", ("oak_log", "birch_log", "spruce_log")),
    "dirt": ("surface", ("grass_block", "dirt")),
    "seeds": ("surface", ("grass", "fern")),
    "flower": ("surface", content.FLOWER_BLOCKS),
    "stone": ("underground", ("stone",)),
    "coal": ("underground", ("coal_ore",)),
    "iron": ("underground", ("iron_ore",)),
    "diamond": ("deep", ("diamond_ore",)),
    "redstone": ("deep", ("redstone_ore",)),
}
SUBGOALS = tuple(SUBGOAL_TARGETS)
NUM_VIEW_BLOCKS = 5
NUM_MOB_SLOTS = content.NUM_MOB_TYPES - 1
CONTEXT_TOKENS = 4  # the caption head: biome, depth band, light, subgoal
CAPTION_LEN = CONTEXT_TOKENS + NUM_VIEW_BLOCKS + NUM_MOB_SLOTS

VOCAB: tuple[str, ...] = (("<pad>",) + tuple(f"biome:{b}" for b in BIOMES) + tuple(f"depth:{d}" for d in DEPTH_BANDS)
                          + tuple(f"light:{x}" for x in LIGHTS) + tuple(f"subgoal:{s}" for s in SUBGOALS)
                          + tuple(f"block:{b}" for b in content.BLOCK_NAMES) + tuple(f"mob:{m}" for m in content.MOB_NAMES[1:]))
VOCAB_SIZE = len(VOCAB)
_OFF = {"biome": 1}
_OFF["depth"] = _OFF["biome"] + len(BIOMES)
_OFF["light"] = _OFF["depth"] + len(DEPTH_BANDS)
_OFF["subgoal"] = _OFF["light"] + len(LIGHTS)
_OFF["block"] = _OFF["subgoal"] + len(SUBGOALS)
_OFF["mob"] = _OFF["block"] + content.NUM_BLOCKS  # mob kind k -> _OFF["mob"] + k - 1

_TARGET_MASK = np.zeros((len(SUBGOALS), content.NUM_BLOCKS), bool)
for _i, (_band, _blocks) in enumerate(SUBGOAL_TARGETS.values()):
    _TARGET_MASK[_i, [content.BLOCK[b] for b in _blocks]] = True
_SUBGOAL_BAND = np.array([DEPTH_BANDS.index(b) for b, _ in SUBGOAL_TARGETS.values()], np.int32)
_WALL_ORE = np.array([content.BLOCK[bl[0]] if band != "surface" else 0 for band, bl in SUBGOAL_TARGETS.values()], np.int32)
_IGNORED_IN_VIEW = np.zeros((content.NUM_BLOCKS,), bool)
_IGNORED_IN_VIEW[[content.BLOCK["air"], content.BLOCK["border"]]] = True


def decode(tokens) -> list[str]:
    """Host-side: token ids -> words (pads dropped)."""
    return [VOCAB[int(t)] for t in np.asarray(tokens) if int(t) != 0]


def deep_y(sp: StaticEnvParams) -> int:
    """Highest in-world y of the *deep* band: Minecraft y 16 (diamond/redstone) scaled."""
    return int(16 * sp.y_scale)


def context_of(state: EnvState, params: EnvParams, sp: StaticEnvParams) -> jax.Array:
    """``[3]`` i32 (biome, depth band, light) of the true state.

    Depth band: *deep* at or below :func:`deep_y`, *underground* when the head is
    under cover and below sea level - 2, else *surface*.  Light: *day*/*night* by
    ``observation.is_day`` on the surface, *dark* underground.
    """
    y = state.pos[1] - sp.pad_y
    covered = state.pos[1] + 1 < state.heightmap[state.pos[0], state.pos[2]]
    band = jnp.where(covered & (y <= deep_y(sp)), 2, jnp.where(covered & (y < sp.sea_level - 2), 1, 0))
    light = jnp.where(band > 0, 2, jnp.where(observation.is_day(state, params), 0, 1))
    return jnp.stack([state.biome, band, light]).astype(jnp.int32)


def caption(state: EnvState, params: EnvParams, sp: StaticEnvParams, subgoal: jax.Array) -> jax.Array:
    """``[CAPTION_LEN]`` i32 token ids describing ``state`` and ``subgoal`` (index into SUBGOALS)."""
    ctx = context_of(state, params, sp)
    head = jnp.stack([_OFF["biome"] + ctx[0], _OFF["depth"] + ctx[1], _OFF["light"] + ctx[2],
                      _OFF["subgoal"] + subgoal])
    window = observation.local_window(state.blocks, state.pos, sp).reshape(-1).astype(jnp.int32)
    counts = jnp.zeros((content.NUM_BLOCKS,), jnp.int32).at[window].add(1)
    counts = jnp.where(jnp.asarray(_IGNORED_IN_VIEW), 0, counts)
    top_n, top_id = jax.lax.top_k(counts, NUM_VIEW_BLOCKS)
    blocks = jnp.where(top_n > 0, _OFF["block"] + top_id, 0)
    rel = jnp.abs(state.mobs.pos - state.pos[None])
    near = (state.mobs.kind > 0) & (rel[:, 0] <= sp.obs_radius) & (rel[:, 2] <= sp.obs_radius) & (
        rel[:, 1] <= sp.obs_half_height)
    kinds = jnp.arange(1, content.NUM_MOB_TYPES)
    present = ((state.mobs.kind[None] == kinds[:, None]) & near[None]).any(1)
    mobs = jnp.where(present, _OFF["mob"] + kinds - 1, 0)
    return jnp.concatenate([head, blocks, mobs]).astype(jnp.int32)


def _carve_room(key, state: EnvState, band, sp: StaticEnvParams, ore) -> EnvState:
    """Teleport the agent into a 5x3x5 room carved at a sampled depth under its column."""
    x, z = state.pos[0], state.pos[2]
    top = state.heightmap[x, z] - sp.pad_y  # in-world height of the column's surface
    lo_u, hi_u = deep_y(sp) + 2, sp.sea_level - 4
    ku, kd, ko, kw = jax.random.split(key, 4)
    y_u = jax.random.randint(ku, (), lo_u, hi_u + 1)
    y_d = jax.random.randint(kd, (), 1, deep_y(sp) + 1)
    y = jnp.where(band == 2, y_d, y_u)
    y = jnp.clip(jnp.minimum(y, top - 6), 1, None) + sp.pad_y  # keep >= 3 blocks of rock overhead
    X, Y, Z = sp.shape
    gx, gy, gz = jnp.meshgrid(jnp.arange(X), jnp.arange(Y), jnp.arange(Z), indexing="ij")
    dx, dy, dz = gx - x, gy - y, gz - z
    interior = (gx >= sp.pad) & (gx < sp.pad + sp.size) & (gz >= sp.pad) & (gz < sp.pad + sp.size)
    room = interior & (jnp.abs(dx) <= 2) & (jnp.abs(dz) <= 2) & (dy >= 0) & (dy <= 2)
    shell = interior & (jnp.abs(dx) <= 3) & (jnp.abs(dz) <= 3) & (dy >= -1) & (dy <= 3) & ~room
    blocks = state.blocks
    stone = jnp.uint8(content.BLOCK["stone"])
    solid_tab = jnp.asarray(content.TABLES["blk_solid"])
    blocks = jnp.where(shell & ~solid_tab[blocks], stone, blocks)  # seal the room (no falls, no water)
    # A few ore blocks of the subgoal in one wall (the one the agent faces at yaw `wall`).
    wall = jax.random.randint(kw, (), 0, 4)
    fwd = jnp.asarray(render.FORWARD3.astype(np.int32))[wall]
    along = dx * fwd[0] + dz * fwd[2]
    side = jnp.abs(dx * fwd[2] + dz * fwd[0])
    ore_cells = shell & (along == 3) & (side <= 1) & (dy >= 0) & (dy <= 1) & (jax.random.uniform(ko, dx.shape) < 0.7)
    blocks = jnp.where(ore_cells & (ore > 0), ore.astype(jnp.uint8), blocks)
    blocks = jnp.where(room, jnp.uint8(content.BLOCK["air"]), blocks)
    return state.replace(blocks=blocks, pos=jnp.stack([x, y, z]).astype(jnp.int32), yaw=wall.astype(jnp.int32),
                         airborne=jnp.int32(0), fall_dist=jnp.int32(0))


def setup(key, biome, band, light, subgoal, params: EnvParams, sp: StaticEnvParams) -> EnvState:
    """A fresh world in context ``(biome, band, light, subgoal)`` (i32 scalars; light
    0 day / 1 night, ignored underground)."""
    kr, kt, kc, ky = jax.random.split(key, 4)
    p = params.replace(biome_probs=jax.nn.one_hot(biome, len(BIOMES)))
    state, _ = env_lib.reset(kr, p, sp)
    day_end = (params.day_fraction * params.day_length).astype(jnp.int32)
    u = jax.random.uniform(kt)
    t_day = (u * (day_end - 32)).astype(jnp.int32)
    t_night = day_end + (u * (params.day_length - day_end - 32)).astype(jnp.int32)
    state = state.replace(time=jnp.where(light == 1, t_night, t_day))
    carved = _carve_room(kc, state, band, sp, jnp.asarray(_WALL_ORE)[subgoal])
    state = jax.tree.map(lambda a, b: jnp.where(band > 0, a, b), carved, state)
    return state.replace(yaw=jax.random.randint(ky, (), 0, 4).astype(jnp.int32))


def scripted_action(key, state: EnvState, subgoal, eps: float = 0.25) -> jax.Array:
    """i32 motor action: go to the nearest block of the subgoal's target, face it, mine it
    (a heuristic, not a trained policy); a random motor action with probability ``eps``."""
    kr, ke = jax.random.split(key)
    target = jnp.asarray(_TARGET_MASK)[subgoal][state.blocks]
    X, Y, Z = state.blocks.shape
    g = jnp.stack(jnp.meshgrid(jnp.arange(X), jnp.arange(Y), jnp.arange(Z), indexing="ij"), -1)
    d = g - state.pos
    dist = jnp.abs(d[..., 0]) + jnp.abs(d[..., 2]) + 2 * jnp.abs(d[..., 1])
    flat = jnp.argmin(jnp.where(target, dist, 1 << 20))
    found = target.reshape(-1)[flat]
    delta = d.reshape(-1, 3)[flat]
    hd = jnp.abs(delta[0]) + jnp.abs(delta[2])
    want_yaw = jnp.where(jnp.abs(delta[0]) >= jnp.abs(delta[2]), jnp.where(delta[0] > 0, 0, 2),
                         jnp.where(delta[2] > 0, 1, 3))
    turn = (want_yaw - state.yaw) % 4
    want_pitch = jnp.where(hd <= 1, jnp.where(delta[1] < 0, 2, jnp.where(delta[1] >= 2, 0, 1)), 1)
    fwd = state.pos + jnp.asarray(env_lib.DIRS)[state.yaw]
    blocked = env_lib.solid(state.blocks, fwd) | env_lib.solid(state.blocks, fwd + env_lib.UP)
    act = jnp.where(
        (hd > 0) & (turn != 0), jnp.where(turn == 3, A.TURN_LEFT, A.TURN_RIGHT),
        jnp.where(state.pitch < want_pitch, A.LOOK_DOWN, jnp.where(state.pitch > want_pitch, A.LOOK_UP,
                  jnp.where(hd > 1, jnp.where(blocked, A.JUMP, A.FORWARD), A.ATTACK))))
    rand = jax.random.randint(kr, (), 1, len(A.MOTOR_ACTIONS) - 1)
    explore = (jax.random.uniform(ke) < eps) | ~found
    return jnp.where(explore, rand, act).astype(jnp.int32)


def context_clip(key, biome, band, light, subgoal, params: EnvParams, sp: StaticEnvParams,
                 rp: render.RenderParams, eps: float = 0.25, pad_prob: float = 0.15):
    """One scenario rolled out for 16 steps.

    Returns a dict: ``frames [16, H, W, 3]`` uint8 (oldest first), ``feats [16, F]``
    f32 symbolic features, ``tokens [CAPTION_LEN]`` i32 caption of the last state,
    ``context [4]`` i32 (biome, depth band, light, subgoal) of the last state.  With
    probability ``pad_prob`` the clip imitates an episode start: the frames before a
    random index are replaced by that frame (the App. A.2 padding rule).
    """
    ks, kr, kp, kk = jax.random.split(key, 4)
    state = setup(ks, biome, band, light, subgoal, params, sp)

    def body(s, k):
        ka, kst = jax.random.split(k)
        place_ok = env_lib.place_cell(s)[1]
        obs = observation.observe(s, params, sp, place_ok)
        out = (render.render(s, params, sp, rp), symbolic_features(obs))
        s2, _ = env_lib.step(kst, s, scripted_action(ka, s, subgoal, eps), params, sp)
        return s2, out

    last, (frames, feats) = jax.lax.scan(body, state, jax.random.split(kr, clip_lib.CLIP_LEN))
    start = jnp.where(jax.random.uniform(kp) < pad_prob, jax.random.randint(kk, (), 1, clip_lib.CLIP_LEN), 0)
    src = jnp.maximum(jnp.arange(clip_lib.CLIP_LEN), start)
    final = last  # the state one step after the clip's last frame
    return {
        "frames": frames[src], "feats": feats[src],
        "tokens": caption(final, params, sp, subgoal),
        "context": jnp.concatenate([context_of(final, params, sp), subgoal[None].astype(jnp.int32)]),
    }


def sample_contexts(key, n: int, sp: StaticEnvParams) -> dict[str, jax.Array]:
    """``n`` random scenario specs: a uniform subgoal (which fixes the depth band),
    biome and day/night; ``{biome, band, light, subgoal}`` each ``[n]`` i32."""
    kb, kl, ks = jax.random.split(key, 3)
    subgoal = jax.random.randint(ks, (n,), 0, len(SUBGOALS))
    return {"biome": jax.random.randint(kb, (n,), 0, len(BIOMES)),
            "band": jnp.asarray(_SUBGOAL_BAND)[subgoal],
            "light": jax.random.randint(kl, (n,), 0, 2),
            "subgoal": subgoal}


def context_batch(key, spec: dict, params: EnvParams, sp: StaticEnvParams, rp: render.RenderParams,
                  eps: float = 0.25, pad_prob: float = 0.15) -> dict[str, jax.Array]:
    """:func:`context_clip` vmapped over a spec from :func:`sample_contexts` (leaves ``[n, ...]``)."""
    n = spec["biome"].shape[0]
    fn = lambda k, b, d, l, s: context_clip(k, b, d, l, s, params, sp, rp, eps, pad_prob)
    return jax.vmap(fn)(jax.random.split(key, n), spec["biome"], spec["band"], spec["light"], spec["subgoal"])
