"""Procedural world generation (pure JAX, one world per call; ``vmap`` for many).

Layers, in the order Minecraft's generator applies them: height-map terrain per
biome, soil and stone, caves, ore veins at the 1.16 depth bands (scaled to the
world's height by ``StaticEnvParams.y_scale``), lava in the deepest caves, water
below sea level, trees, short grass and flowers, snow, bedrock floor.

Ore veins keep Minecraft's vein sizes and per-volume densities (attempts per
chunk x chunks x height scale), with a floor of veins per world so that every
task's resources exist in a finite world (Minecraft's is unbounded); the floors
are in ``ORES`` below.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import content
from envs.types import NUM_BIOMES, BIOME, StaticEnvParams

B = content.BLOCK

# Per-biome terrain parameters, rows in types.BIOMES order:
# plains, forest, flower_forest, desert, taiga, mountains.
_HEIGHT_OFFSET = np.array([1, 2, 2, 2, 3, 7], np.float32)  # above sea level
_HEIGHT_AMP = np.array([3.0, 5.0, 4.0, 5.0, 7.0, 18.0], np.float32)
_TREE_DENSITY = np.array([0.10, 0.65, 0.45, 0.0, 0.55, 0.12], np.float32)  # per 4x4 cell
_TREE_SPECIES = np.array([  # oak, birch, spruce
    [1.0, 0.0, 0.0], [0.6, 0.4, 0.0], [0.7, 0.3, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.0, 0.5],
], np.float32)
_GRASS_DENSITY = np.array([0.35, 0.12, 0.10, 0.0, 0.12, 0.05], np.float32)
_FLOWER_DENSITY = np.array([0.03, 0.02, 0.25, 0.0, 0.006, 0.01], np.float32)
# Flower distribution per biome over content.FLOWER_BLOCKS: dandelion, poppy, orange_tulip,
# pink_tulip, red_tulip, white_tulip, lily_of_the_valley, cornflower, oxeye_daisy,
# azure_bluet, peony, sunflower (data: minecraft_1_16_5.md sec. 3.1 and 4).
_FLOWERS = np.array([
    [.30, .30, .03, .03, .03, .03, .00, .08, .08, .08, .00, .04],  # plains (rare tulip patches, sunflowers)
    [.35, .35, .00, .00, .00, .00, .15, .00, .00, .00, .15, .00],  # forest (lily of the valley, peony)
    [.12, .12, .10, .10, .10, .10, .10, .08, .08, .05, .05, .00],  # flower forest: every small flower
    [.50, .50, .00, .00, .00, .00, .00, .00, .00, .00, .00, .00],  # desert (no flowers placed)
    [.50, .50, .00, .00, .00, .00, .00, .00, .00, .00, .00, .00],  # taiga
    [.50, .50, .00, .00, .00, .00, .00, .00, .00, .00, .00, .00],  # mountains
], np.float32)
_FLOWERS = _FLOWERS / _FLOWERS.sum(1, keepdims=True)
# Passive mobs spawned with the world: cow, pig, sheep, chicken.
_BIOME_MOBS = np.array([
    [2, 2, 2, 2], [1, 1, 1, 1], [1, 1, 2, 0], [0, 0, 0, 0], [1, 0, 2, 1], [0, 0, 2, 0],
], np.int32)

# Ore veins: (block, vein size, attempts per 16x16 chunk, Minecraft y range, floor, cap)
# (data: ore_generation_1_16).  Floor and cap are veins per world.
ORES = (
    ("coal_ore", 17, 20, (0, 128), 10, 32),
    ("iron_ore", 9, 20, (0, 64), 8, 32),
    ("gold_ore", 9, 2, (0, 32), 3, 6),
    ("redstone_ore", 8, 8, (0, 16), 3, 12),
    ("diamond_ore", 8, 1, (0, 16), 3, 4),
    ("gravel", 33, 8, (0, 256), 2, 16),
)
_LAVA_MC_Y = 10  # Minecraft 1.16: cave air at y <= 10 is lava


def _value_noise(key, grid_shape, out_shape):
    """Smooth noise in [0, 1): a random grid upsampled linearly. ``out_shape`` f32."""
    g = jax.random.uniform(key, grid_shape)
    return jax.image.resize(g, out_shape, method="linear")


def _terrain_height(key, biome, sp: StaticEnvParams):
    """``[size, size]`` i32 world height of the first air cell above the ground."""
    k1, k2 = jax.random.split(key)
    n = sp.size
    coarse = _value_noise(k1, (n // 8 + 2, n // 8 + 2), (n, n))
    fine = _value_noise(k2, (n // 4 + 2, n // 4 + 2), (n, n))
    noise = 0.75 * coarse + 0.25 * fine - 0.5
    h = sp.sea_level + jnp.asarray(_HEIGHT_OFFSET)[biome] + 2.0 * jnp.asarray(_HEIGHT_AMP)[biome] * noise
    return jnp.clip(jnp.round(h), 4, sp.height - 8).astype(jnp.int32)


def _scatter_patches(layer, centres, offsets, values, valid):
    """Scatter-max ``values`` at ``centres[:, None] + offsets[None]`` into ``layer``.

    centres ``[T, 3]`` i32, offsets ``[P, 3]`` i32, values ``[T, P]`` i32 (0 = nothing),
    valid ``[T, P]`` bool.  Out-of-range cells are dropped.
    """
    idx = centres[:, None, :] + offsets[None, :, :]
    big = jnp.int32(1 << 20)  # an index past the end: 'drop' mode discards it
    idx = jnp.where(valid[..., None], idx, big).reshape(-1, 3)
    return layer.at[idx[:, 0], idx[:, 1], idx[:, 2]].max(values.reshape(-1), mode="drop")


def _trees(key, biome, h, sp: StaticEnvParams):
    """Tree layer ``[size, height, size]`` i32: 0 none, else 1 + 3 * is_trunk + species."""
    n = sp.size
    cells = n // 4
    kp, kx, ks, kh = jax.random.split(key, 4)
    gx, gz = jnp.meshgrid(jnp.arange(cells), jnp.arange(cells), indexing="ij")
    off = jax.random.randint(kx, (2, cells, cells), 0, 4)
    tx = jnp.clip((gx * 4 + off[0]).reshape(-1), 2, n - 3)
    tz = jnp.clip((gz * 4 + off[1]).reshape(-1), 2, n - 3)
    ground = h[tx, tz]
    place = jax.random.uniform(kp, tx.shape) < jnp.asarray(_TREE_DENSITY)[biome]
    place &= ground > sp.sea_level  # no trees in water
    species = jax.random.categorical(ks, jnp.log(jnp.asarray(_TREE_SPECIES)[biome] + 1e-9), shape=tx.shape)
    lo = jnp.array([4, 5, 6])[species]
    trunk_h = lo + jax.random.randint(kh, tx.shape, 0, 2 + (species == 2))
    # A patch of 5 x 11 x 5 around the trunk base.
    ox, oy, oz = np.meshgrid(np.arange(-2, 3), np.arange(0, 11), np.arange(-2, 3), indexing="ij")
    offsets = jnp.asarray(np.stack([ox, oy, oz], -1).reshape(-1, 3), jnp.int32)
    ax, ay, az = jnp.abs(offsets[:, 0]), offsets[:, 1], jnp.abs(offsets[:, 2])
    top = trunk_h[:, None]  # first y above the trunk (relative)
    is_trunk = (ax[None] == 0) & (az[None] == 0) & (ay[None] < top)
    rel = ay[None] - top  # canopy layer relative to the trunk top
    r = jnp.maximum(ax, az)[None]
    corner = (ax == 2)[None] & (az == 2)[None]
    broad = ((rel >= -2) & (rel <= -1) & (r <= 2) & ~corner) | ((rel >= 0) & (rel <= 1) & (r <= 1))
    cone = ((rel == -3) & (r <= 2) & ~corner) | ((rel >= -2) & (rel <= -1) & (r <= 1)) | ((rel == 0) & (r == 0))
    is_leaf = jnp.where((species == 2)[:, None], cone, broad) & ~is_trunk
    code = jnp.where(is_trunk, 4 + species[:, None], jnp.where(is_leaf, 1 + species[:, None], 0))
    centres = jnp.stack([tx, ground, tz], -1)
    layer = jnp.zeros((n, sp.height, n), jnp.int32)
    return _scatter_patches(layer, centres, offsets, code, place[:, None] & (code > 0))


def _ores(key, stone_mask, abundance, sp: StaticEnvParams):
    """Ore layer ``[size, height, size]`` i32 block ids (0 = none) inside stone."""
    n = sp.size
    ox, oy, oz = np.meshgrid(np.arange(-1, 2), np.arange(-1, 2), np.arange(-1, 2), indexing="ij")
    offsets = jnp.asarray(np.stack([ox, oy, oz], -1).reshape(-1, 3), jnp.int32)
    layer = jnp.zeros((n, sp.height, n), jnp.int32)
    for i, (name, size, attempts, (y0, y1), floor, cap) in enumerate(ORES):
        k = jax.random.fold_in(key, i)
        kc, kk, kn = jax.random.split(k, 3)
        expected = attempts * (n * n / 256.0) * sp.y_scale * abundance
        count = jnp.clip(jnp.round(expected + jax.random.uniform(kn) - 0.5), floor, cap)
        lo = max(1, int(round(y0 * sp.y_scale)))
        hi = max(lo + 1, min(sp.height - 1, int(round(y1 * sp.y_scale))))
        cx = jax.random.randint(jax.random.fold_in(kc, 0), (cap,), 1, n - 1)
        cy = jax.random.randint(jax.random.fold_in(kc, 1), (cap,), lo, hi)
        cz = jax.random.randint(jax.random.fold_in(kc, 2), (cap,), 1, n - 1)
        keep = jax.random.uniform(kk, (cap, offsets.shape[0])) < min(1.0, size / 27.0)
        keep = keep.at[:, 13].set(True)  # the centre cell always
        active = (jnp.arange(cap) < count)[:, None] & keep
        vals = jnp.full((cap, offsets.shape[0]), B[name], jnp.int32)
        layer = _scatter_patches(layer, jnp.stack([cx, cy, cz], -1), offsets, vals, active)
    return jnp.where(stone_mask, layer, 0)


def generate(key: jax.Array, biome: jax.Array, abundance: jax.Array, sp: StaticEnvParams):
    """Generate one world.

    Args:
      key: PRNG key.
      biome: i32 biome id (types.BIOMES).
      abundance: f32 multiplier on ore vein counts.
      sp: static parameters.
    Returns:
      blocks ``[X, Y, Z]`` uint8 padded grid (``sp.shape``) and surface ``[size, size]``
      i32 world height of the first air cell above the ground.
    """
    n, H = sp.size, sp.height
    kh, kc, ko, kt, kp, kf, kfl = jax.random.split(key, 7)
    h = _terrain_height(kh, biome, sp)
    y = jnp.arange(H)[None, :, None]
    hh = h[:, None, :]
    desert = biome == BIOME["desert"]
    mountains = biome == BIOME["mountains"]
    taiga = biome == BIOME["taiga"]
    underwater = hh <= sp.sea_level
    high = mountains & (hh > sp.sea_level + 10)
    top_block = jnp.where(desert | underwater, B["sand"], jnp.where(high, B["stone"], B["grass_block"]))
    soil = jnp.where(desert | underwater, B["sand"], B["dirt"])
    soil_depth = jnp.where(mountains, 1, 3)
    # Desert: sand over a few layers of sandstone; elsewhere soil directly over stone.
    under = jnp.where(desert & (y >= hh - soil_depth - 4), B["sandstone"], B["stone"])
    blocks = jnp.where(y >= hh, B["air"],
                       jnp.where(y == hh - 1, top_block,
                                 jnp.where(y >= hh - 1 - soil_depth, soil, under)))
    # Caves: smooth 3D noise, carved below the soil.
    cave = _value_noise(kc, (n // 6 + 2, H // 5 + 2, n // 6 + 2), (n, H, n))
    # Mountains get cave mouths (exposed stone); elsewhere caves stay below the soil.
    roof = jnp.where(mountains, 1, 4)
    carve = (cave > 0.72) & (y >= 1) & (y < hh - roof)
    lava_y = max(1, int(round(_LAVA_MC_Y * sp.y_scale)))
    blocks = jnp.where(carve, jnp.where(y <= lava_y, B["lava"], B["air"]), blocks)
    # Ores replace stone only.
    ores = _ores(ko, blocks == B["stone"], abundance, sp)
    blocks = jnp.where(ores > 0, ores, blocks)
    # Water fills open air below sea level.
    blocks = jnp.where((blocks == B["air"]) & (y >= hh) & (y < sp.sea_level), B["water"], blocks)
    # Trees.
    trees = _trees(kt, biome, h, sp)
    logs = jnp.array([B["oak_log"], B["birch_log"], B["spruce_log"]])
    leaves = jnp.array([B["oak_leaves"], B["birch_leaves"], B["spruce_leaves"]])
    tree_block = jnp.where(trees >= 4, logs[jnp.clip(trees - 4, 0, 2)], leaves[jnp.clip(trees - 1, 0, 2)])
    blocks = jnp.where((trees > 0) & (blocks == B["air"]), tree_block, blocks)
    # Short grass, flowers and snow on top of grass blocks (world-height h).
    surface_y = jnp.clip(h, 0, H - 1)
    xs, zs = jnp.meshgrid(jnp.arange(n), jnp.arange(n), indexing="ij")
    on_grass = (blocks[xs, surface_y - 1, zs] == B["grass_block"]) & (blocks[xs, surface_y, zs] == B["air"])
    u = jax.random.uniform(kp, (n, n))
    flower_kind = jax.random.categorical(kfl, jnp.log(jnp.asarray(_FLOWERS)[biome] + 1e-9), shape=(n, n))
    flower_ids = jnp.array([B[f] for f in content.FLOWER_BLOCKS])[flower_kind]
    fd = jnp.asarray(_FLOWER_DENSITY)[biome]
    gd = jnp.asarray(_GRASS_DENSITY)[biome]
    grass_id = jnp.where(taiga & (jax.random.uniform(kf, (n, n)) < 0.5), B["fern"], B["grass"])
    plant = jnp.where(u < fd, flower_ids, jnp.where(u < fd + gd, grass_id, B["air"]))
    plant = jnp.where(taiga & (plant == B["air"]), B["snow"], plant)
    plant = jnp.where(mountains & (h > sp.sea_level + 12) & (plant == B["air"]), B["snow"], plant)
    surface = jnp.where(on_grass, plant, blocks[xs, surface_y, zs])
    blocks = blocks.at[xs, surface_y, zs].set(surface)
    blocks = blocks.at[:, 0, :].set(B["bedrock"])
    return pad_world(blocks.astype(jnp.uint8), sp), h


def pad_world(blocks: jax.Array, sp: StaticEnvParams) -> jax.Array:
    """Embed a ``[size, height, size]`` world in the padded ``sp.shape`` grid."""
    X, Y, Z = sp.shape
    y = jnp.arange(Y)[None, :, None]
    full = jnp.where(y < sp.pad_y, B["bedrock"], B["air"]) * jnp.ones((X, 1, Z), jnp.int32)
    x = jnp.arange(X)[:, None, None]
    z = jnp.arange(Z)[None, None, :]
    inside = (x >= sp.pad) & (x < sp.pad + sp.size) & (z >= sp.pad) & (z < sp.pad + sp.size)
    full = jnp.where(inside, full, B["border"]).astype(jnp.uint8)
    return jax.lax.dynamic_update_slice(full, blocks, (sp.pad, sp.pad_y, sp.pad))


def column_heights(blocks: jax.Array) -> jax.Array:
    """``[X, Z]`` i32: 1 + the highest solid y of each column (0 if none). Sky light is 0 below it."""
    solid = jnp.asarray(content.TABLES["blk_solid"])[blocks]
    Y = blocks.shape[1]
    ys = jnp.arange(1, Y + 1)[None, :, None]
    return jnp.max(jnp.where(solid, ys, 0), axis=1).astype(jnp.int32)


def biome_mob_counts(biome: jax.Array) -> jax.Array:
    """``[NUM_MOB_TYPES]`` i32 passive mobs spawned with a world of this biome."""
    counts = jnp.zeros((content.NUM_MOB_TYPES,), jnp.int32)
    ids = jnp.array([content.MOB[m] for m in ("cow", "pig", "sheep", "chicken")])
    return counts.at[ids].set(jnp.asarray(_BIOME_MOBS)[biome])


assert _TREE_SPECIES.shape[0] == NUM_BIOMES
