"""Growth gates (Eq. 9-10, 21-22), new-head initialisation, batched growth."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from moec_jax import (
    MoECConfig, create_memory, grow_experts, growth_gate, initial_head_params, insert, novelty, route,
)

K, D, N, G = 12, 6, 4, 3
CFG = MoECConfig(capacity=K, embed_dim=D, history_len=N, delta_novel=0.25, tau=0.1, beta=0.1, gamma_route=0.3,
                 gamma_grow=0.9)
TEMPLATE = {"w": jnp.zeros((2, 2)), "b": jnp.zeros(2)}


def random_memory(seed):
    rng = np.random.default_rng(seed)
    mem = create_memory(K, TEMPLATE, D, N)
    z = rng.normal(size=(K, D))
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    heads = {"w": jnp.asarray(rng.normal(size=(K, 2, 2)), jnp.float32),
             "b": jnp.asarray(rng.normal(size=(K, 2)), jnp.float32)}
    return mem.replace(g=jnp.asarray(rng.integers(0, G, K), jnp.int32), z=jnp.asarray(z, jnp.float32),
                       valid=jnp.asarray(rng.random(K) < 0.75), heads=heads)


def np_novelty(mem, g, z, delta):
    """Eq. 21-22: novel iff 1 - cos > delta for every live same-subgoal key (vacuous if none)."""
    out, dmin = [], []
    for gb, zb in zip(g, z):
        zb = zb / np.linalg.norm(zb)
        d = [1 - zb @ np.asarray(mem.z[k]) for k in range(K) if mem.valid[k] and mem.g[k] == gb]
        out.append(all(x > delta for x in d))
        dmin.append(min(d) if d else np.inf)
    return np.array(out), np.array(dmin)


@pytest.fixture(scope="module")
def gate_fn():
    def f(mem, g, z, cfg, fail):
        r = route(mem, g, z, cfg)
        return r, growth_gate(mem, g, z, r, cfg, fail)
    return jax.jit(f, static_argnums=3)


@pytest.mark.parametrize("seed", range(3))
def test_gates_match_reference(gate_fn, seed):
    mem = random_memory(seed)
    rng = np.random.default_rng(50 + seed)
    g = rng.integers(0, G + 1, 16).astype(np.int32)
    z = rng.normal(size=(16, D)).astype(np.float32)
    # a few queries sit right next to a stored key (not novel)
    live = np.flatnonzero(np.asarray(mem.valid))[:4]
    for b, k in enumerate(live):
        z[b] = np.asarray(mem.z[k]) + 0.01 * rng.normal(size=D)
        g[b] = int(mem.g[k])
    fail = rng.random(16) < 0.8
    for cfg in (CFG, CFG.replace(grow_on_fallback=False)):
        r, d = gate_fn(mem, jnp.asarray(g), jnp.asarray(z), cfg, jnp.asarray(fail))
        nov, dmin = np_novelty(mem, g, z, cfg.delta_novel)
        np.testing.assert_array_equal(d.novel, nov)
        np.testing.assert_allclose(d.min_distance, dmin, rtol=1e-5, atol=1e-6)
        low = np.asarray(r.confidence) < cfg.gamma_grow                     # Eq. 9
        if cfg.grow_on_fallback:
            low |= np.asarray(r.used_base)
        np.testing.assert_array_equal(d.low_confidence, low)
        np.testing.assert_array_equal(d.grow, fail & low & nov)
        assert not bool(d.novel[:len(live)].any()) and bool(d.novel.any())


def test_vacuous_and_single_candidate(gate_fn):
    mem = create_memory(K, TEMPLATE, D, N)
    z = jnp.eye(D)[:2]
    r, d = gate_fn(mem, jnp.array([0, 1]), z, CFG, jnp.array([True, True]))
    assert bool(d.novel.all()) and bool(d.low_confidence.all()) and bool(d.grow.all())
    assert np.all(np.isinf(np.asarray(d.min_distance)))
    mem, _ = jax.jit(insert)(mem, 0, jnp.eye(D)[0], TEMPLATE, 0)
    far = jnp.eye(D)[1:2]  # cosine 0 -> distance 1 > 0.25, and best score 0 - 0.1 < gamma_route
    for fallback, expect in ((True, True), (False, False)):
        cfg = CFG.replace(grow_on_fallback=fallback)
        r, d = gate_fn(mem, jnp.array([0]), far, cfg, jnp.array([True]))
        assert float(r.confidence[0]) == 1.0 and bool(r.used_base[0])
        assert bool(d.novel[0]) and bool(d.grow[0]) == expect
    r, d = gate_fn(mem, jnp.array([0]), far, CFG, jnp.array([False]))  # planning failure: no growth
    assert not bool(d.grow[0])


def test_initial_head_params_base_and_best():
    mem = random_memory(4)
    rng = np.random.default_rng(4)
    g = jnp.asarray([int(mem.g[np.argmax(np.asarray(mem.valid))]), G], jnp.int32)  # 2nd: no candidate
    z = jnp.asarray(rng.normal(size=(2, D)), jnp.float32)
    base = {"w": jnp.full((2, 2), 5.0), "b": jnp.full(2, 5.0)}
    r = jax.jit(route, static_argnums=3)(mem, g, z, CFG)
    fn = jax.jit(initial_head_params, static_argnums=3)
    h_base = fn(mem, r, base, CFG)
    assert h_base["w"].shape == (2, 2, 2) and bool((h_base["w"] == 5.0).all())
    h_best = fn(mem, r, base, CFG.replace(init_from="best"))
    k = int(r.index[0])
    np.testing.assert_array_equal(h_best["w"][0], mem.heads["w"][k])
    assert bool((h_best["b"][1] == 5.0).all()) and int(r.index[1]) == -1


def test_grow_experts_dedupes_within_batch():
    mem = create_memory(K, TEMPLATE, D, N)
    z = np.stack([np.eye(D)[0], np.eye(D)[0] + 0.01, np.eye(D)[1], np.eye(D)[2]]).astype(np.float32)
    g = jnp.array([0, 0, 0, 1], jnp.int32)
    heads = {"w": jnp.arange(4.0)[:, None, None] * jnp.ones((4, 2, 2)), "b": jnp.zeros((4, 2))}
    want = jnp.array([True, True, True, False])
    f = jax.jit(grow_experts, static_argnums=6)
    mem2, info, inserted = f(mem, g, jnp.asarray(z), heads, 3, want, CFG)
    np.testing.assert_array_equal(inserted, [True, False, True, False])
    assert int(mem2.valid.sum()) == 2
    np.testing.assert_array_equal(mem2.g[:2], [0, 0])
    assert float(mem2.heads["w"][1, 0, 0]) == 2.0 and int(mem2.stats.created_at[1]) == 3
    assert jax.tree_util.tree_map(jnp.shape, mem2) == jax.tree_util.tree_map(jnp.shape, mem)
