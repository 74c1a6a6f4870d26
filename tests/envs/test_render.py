"""First-person renderer and top-down map: shapes, determinism, vmap == loop, light, mobs."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import content, render
from tests.conftest import flat_state, set_block

KEY = jax.random.PRNGKey(7)
RP = render.RenderParams()


@pytest.fixture(scope="session")
def jit_render(sp):
    return jax.jit(lambda s, p: render.render(s, p, sp, RP))


@pytest.fixture(scope="session")
def flat(jit_reset, params, sp):
    state, _ = jit_reset(KEY, params)
    return flat_state(state, sp).replace(time=jnp.int32(0))


def brightness(img) -> float:
    return float(np.asarray(img, np.float32).mean())


def test_shape_dtype_range(jit_render, jit_reset, params, sp):
    state, _ = jit_reset(KEY, params)
    img = jit_render(state, params)
    assert img.shape == (RP.height, RP.width, 3) and img.dtype == jnp.uint8
    assert 0 < int(img.max()) <= 255
    rp = render.RenderParams(width=24, height=16, fov=60.0)
    img2 = jax.jit(lambda s, p: render.render(s, p, sp, rp))(state, params)
    assert img2.shape == (16, 24, 3) and img2.dtype == jnp.uint8


def test_deterministic_and_no_retrace(jit_render, jit_reset, params):
    s1, _ = jit_reset(KEY, params)
    a = np.asarray(jit_render(s1, params))
    n = jit_render._cache_size()
    assert np.array_equal(a, np.asarray(jit_render(s1, params)))
    s2, _ = jit_reset(jax.random.PRNGKey(8), params)
    for yaw in range(4):
        jit_render(s2.replace(yaw=jnp.int32(yaw), pitch=jnp.int32(yaw % 3)), params)
    assert jit_render._cache_size() == n


def test_vmap_equals_loop(jit_render, jit_reset, params, sp):
    states = [jit_reset(jax.random.PRNGKey(i), params)[0].replace(yaw=jnp.int32(i), pitch=jnp.int32(i % 3))
              for i in range(3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    vb = jax.jit(jax.vmap(lambda s: render.render(s, params, sp, RP)))(batch)
    for i, s in enumerate(states):
        assert np.array_equal(np.asarray(vb[i]), np.asarray(jit_render(s, params)))


def test_views_differ_by_yaw_and_pitch(jit_render, flat, params):
    up = jit_render(flat.replace(pitch=jnp.int32(0)), params)
    down = jit_render(flat.replace(pitch=jnp.int32(2)), params)
    assert brightness(up[:8]) > brightness(down[:8])  # sky fills the top rows when looking up
    assert not np.array_equal(np.asarray(up), np.asarray(down))


def test_night_and_underground_are_darker(jit_render, flat, params, sp):
    day = brightness(jit_render(flat, params))
    night_t = int(params.day_length) - 10
    night = brightness(jit_render(flat.replace(time=jnp.int32(night_t)), params))
    # Underground: a 3x3x3 air pocket two blocks under the grass (heightmap above it).
    x, y, z = (int(v) for v in flat.pos)
    cave = flat
    for dx in (-1, 0, 1):
        for dy in (-5, -4, -3):
            for dz in (-1, 0, 1):
                cave = set_block(cave, (x + dx, y + dy, z + dz), "air")
    cave = cave.replace(pos=jnp.array([x, y - 5, z], jnp.int32))
    under = brightness(jit_render(cave, params))
    # The agent's short-range light keeps a small cave visible (it can be brighter than
    # an open night sky), but it stays far darker than daylight.
    assert day > 2 * night and day > 2 * under, (day, night, under)


def test_mob_in_front_is_visible(jit_render, flat, params):
    before = np.asarray(jit_render(flat, params))
    cow = content.MOB["cow"]
    m = flat.mobs
    mobs = m.replace(kind=m.kind.at[0].set(cow), pos=m.pos.at[0].set(flat.pos + jnp.array([2, 0, 0])),
                     health=m.health.at[0].set(10.0))
    after = np.asarray(jit_render(flat.replace(mobs=mobs), params))
    changed = (before != after).any(-1)
    assert changed.sum() > 20
    centre = after[RP.height // 2, RP.width // 2].astype(int)
    colour = content.TABLES["mob_colour"][cow].astype(int)
    assert np.abs(centre - colour).max() < 60, (centre, colour)


def test_lava_is_emissive_underground(jit_render, flat, params):
    x, y, z = (int(v) for v in flat.pos)
    cave = flat
    for dx in (-1, 0, 1):
        for dy in (-5, -4, -3):
            for dz in (-1, 0, 1):
                cave = set_block(cave, (x + dx, y + dy, z + dz), "air")
    cave = cave.replace(pos=jnp.array([x, y - 5, z], jnp.int32))
    lava = cave
    for dy in (-6, -5, -4, -3, -2):
        for dz in (-1, 0, 1):
            lava = set_block(lava, (x + 2, y + dy, z + dz), "lava")
    assert brightness(jit_render(lava, params)) > brightness(jit_render(cave, params))


def test_top_down(flat, sp):
    img = jax.jit(lambda s: render.top_down(s, sp, 3))(flat)
    assert img.shape == (sp.size * 3, sp.size * 3, 3) and img.dtype == jnp.uint8
    px, pz = int(flat.pos[0]) - sp.pad, int(flat.pos[2]) - sp.pad
    assert tuple(np.asarray(img[pz * 3, px * 3])) == (255, 0, 0)
    with pytest.raises(ValueError, match="scale"):
        render.top_down(flat, sp, 0)


@pytest.mark.parametrize("kw", [{"width": 2}, {"height": 1000}, {"fov": 200.0}, {"max_dist": 0.5}])
def test_render_params_validated(kw):
    with pytest.raises(ValueError, match="RenderParams"):
        render.RenderParams(**kw)


def _ray_hits_reference(state, sp, rp):
    """What ``render`` did before ``ray_hits``: an i32 grid with the mobs drawn in, a 3-index gather of the ray
    cells and ``argmax`` for the first hit."""
    tabs = render._ray_tables(rp)
    k = state.yaw * 3 + state.pitch
    off = jnp.asarray(tabs["off"])[k].astype(jnp.int32)
    t, low = jnp.asarray(tabs["t"])[k], jnp.asarray(tabs["low"])[k]
    shape = jnp.array(sp.shape, jnp.int32)
    cells = state.pos + jnp.array([0, 1, 0], jnp.int32) + off
    inside = ((cells >= 0) & (cells < shape)).all(-1)
    c = jnp.clip(cells, 0, shape - 1)
    grid = state.blocks.astype(jnp.int32)
    m = state.mobs
    for dy in (0, 1):
        x = jnp.where(m.kind > 0, m.pos[:, 0], grid.shape[0] + 8)
        grid = grid.at[x, m.pos[:, 1] + dy, m.pos[:, 2]].set(content.NUM_BLOCKS + m.kind, mode="drop")
    ids = jnp.where(inside, grid[c[..., 0], c[..., 1], c[..., 2]], content.BLOCK["air"])
    idx = jnp.arange(ids.shape[1])[None]
    hit = (idx > 0) & (t <= rp.max_dist) & (ids != content.BLOCK["air"]) & (low < jnp.asarray(render._BLOCK_HEIGHT)[ids])
    return cells, ids, jnp.argmax(hit, axis=1), hit.any(1)


def test_ray_hits_equal_the_gather_and_argmax_they_replaced(jit_reset, flat, params, sp):
    """The flat gather, the uint8 grid and the min-reduce first hit give the same cells, ids and first hits
    (hence the same frames) as the 3-index gather into an i32 grid and argmax, on every view of worlds with
    mobs in sight, at the edge of the grid, underground and with nothing hit (looking up into open sky)."""
    cow, zombie = content.MOB["cow"], content.MOB["zombie"]
    m = flat.mobs
    mobs = m.replace(kind=m.kind.at[0].set(cow).at[1].set(zombie),
                     pos=m.pos.at[0].set(flat.pos + jnp.array([2, 0, 0])).at[1].set(flat.pos + jnp.array([0, 0, 3])),
                     health=m.health.at[0].set(10.0).at[1].set(10.0))
    states = [flat.replace(mobs=mobs), jit_reset(jax.random.PRNGKey(3), params)[0],
              flat.replace(pos=jnp.array([0, flat.pos[1], sp.shape[2] - 1], jnp.int32)),
              flat.replace(pos=flat.pos.at[1].set(sp.pad_y + 2))]
    new = jax.jit(lambda s: render.ray_hits(s, sp, RP))
    ref = jax.jit(lambda s: _ray_hits_reference(s, sp, RP))
    nothing_hit = 0
    for s in states:
        for yaw in range(4):
            for pitch in range(3):
                v = s.replace(yaw=jnp.int32(yaw), pitch=jnp.int32(pitch))
                a, b = new(v), ref(v)
                for x, y in zip(a, b):
                    assert np.array_equal(np.asarray(x).astype(np.int64), np.asarray(y).astype(np.int64))
                nothing_hit += int((~np.asarray(a[3])).sum())
    assert nothing_hit > 0  # some rays hit nothing (first = 0 on both paths)
