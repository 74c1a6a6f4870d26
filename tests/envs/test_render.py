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
