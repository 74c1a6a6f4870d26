"""Two-stage routing (Eq. 3-7, 18) against a NumPy reference; edge cases; jit/vmap."""

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from moec_jax import (
    MoECConfig, create_memory, gather_heads, route, routed_head_params, select_head_params,
)

K, D, N, B, G = 16, 8, 5, 12, 3
CFG = MoECConfig(capacity=K, embed_dim=D, history_len=N, tau=0.2, beta=0.3, gamma_route=0.2)
CFG_U = CFG.replace(routing_variant="uncertainty")
TEMPLATE = {"dense": {"kernel": jnp.zeros((4, 3)), "bias": jnp.zeros(3)}}


def random_memory(seed, valid_p=0.8):
    rng = np.random.default_rng(seed)
    mem = create_memory(K, TEMPLATE, D, N)
    z = rng.normal(size=(K, D))
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    count = rng.integers(0, 2 * N, K).astype(np.int32)
    returns = rng.uniform(0.0, 1.0, (K, N)).astype(np.float32)
    heads = {"dense": {"kernel": jnp.asarray(rng.normal(size=(K, 4, 3)), jnp.float32),
                       "bias": jnp.asarray(rng.normal(size=(K, 3)), jnp.float32)}}
    return mem.replace(
        g=jnp.asarray(rng.integers(0, G, K), jnp.int32), z=jnp.asarray(z, jnp.float32),
        valid=jnp.asarray(rng.random(K) < valid_p), heads=heads,
        stats=mem.stats.replace(returns=jnp.asarray(returns), count=jnp.asarray(count)))


def np_route(mem, g, z, cfg):
    """Straightforward per-world loops over Eq. 3-7 / 18 and the fallback rule."""
    Gm, Z, valid = np.asarray(mem.g), np.asarray(mem.z, np.float64), np.asarray(mem.valid)
    ret, cnt = np.asarray(mem.stats.returns, np.float64), np.asarray(mem.stats.count)
    sigma = np.empty(K)
    for k in range(K):
        n = min(cnt[k], N)
        if n == 0:
            sigma[k] = cfg.default_sigma
        else:
            r = ret[k, :n]
            sigma[k] = (np.sqrt(np.mean((r - r.mean()) ** 2)) + cfg.uncertainty_eps) / (r.mean() + cfg.uncertainty_eps)
    out = dict(index=[], alpha=np.zeros((len(g), K)), confidence=[], best=[], used_base=[])
    for b in range(len(g)):
        cands = [k for k in range(K) if valid[k] and Gm[k] == g[b]]         # Eq. 3
        if not cands:
            out["index"].append(-1), out["confidence"].append(0.0)
            out["best"].append(-np.inf), out["used_base"].append(True)
            continue
        zb = np.asarray(z[b], np.float64) / np.linalg.norm(z[b])
        sim = np.array([zb @ Z[k] for k in cands])
        s = sim - cfg.beta * sigma[cands]                                  # Eq. 5
        logits = s / cfg.tau if cfg.routing_variant == "softmax" else sim / sigma[cands]  # Eq. 6 / 18
        e = np.exp(logits - logits.max())
        alpha = e / e.sum()
        out["alpha"][b, cands] = alpha
        out["index"].append(cands[int(np.argmax(logits))])                 # Eq. 7
        out["confidence"].append(alpha.max())
        out["best"].append(s.max())
        out["used_base"].append(s.max() < cfg.gamma_route)
    return out


@pytest.fixture(scope="module")
def route_jit():
    return jax.jit(route, static_argnums=3)


def queries(seed, b=B):
    rng = np.random.default_rng(seed)
    return (jnp.asarray(rng.integers(0, G + 1, b), jnp.int32),  # G has no experts at all
            jnp.asarray(rng.normal(size=(b, D)) * 3.0, jnp.float32))  # un-normalised queries


@pytest.mark.parametrize("cfg", [CFG, CFG_U], ids=["softmax", "uncertainty"])
@pytest.mark.parametrize("seed", range(4))
def test_matches_numpy_reference(route_jit, cfg, seed):
    mem = random_memory(seed)
    g, z = queries(100 + seed)
    r = route_jit(mem, g, z, cfg)
    ref = np_route(mem, np.asarray(g), np.asarray(z), cfg)
    np.testing.assert_array_equal(r.index, ref["index"])
    np.testing.assert_allclose(r.alpha, ref["alpha"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(r.confidence, ref["confidence"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(r.best_score, ref["best"], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(r.used_base, ref["used_base"])
    assert bool(r.used_base.any()) and bool((~r.used_base).any())  # both paths exercised
    np.testing.assert_array_equal(r.has_candidate, np.asarray(ref["index"]) >= 0)


def test_no_candidate_one_candidate_all_invalid(route_jit):
    mem = random_memory(7)
    g = np.asarray(mem.g).copy()
    valid = np.zeros(K, bool)
    valid[3] = True
    g[3] = 1
    mem1 = mem.replace(valid=jnp.asarray(valid), g=jnp.asarray(g))
    z = jnp.asarray(np.stack([np.asarray(mem.z[3]), -np.asarray(mem.z[3])]), jnp.float32)
    r = route_jit(mem1, jnp.array([1, 1]), z, CFG)
    np.testing.assert_array_equal(r.index, [3, 3])
    np.testing.assert_allclose(r.confidence, [1.0, 1.0])          # a single candidate gets alpha = 1
    np.testing.assert_array_equal(r.used_base, [False, True])     # ... but falls back on score
    r = route_jit(mem1, jnp.array([0, 2]), z, CFG)                # subgoals without experts
    np.testing.assert_array_equal(r.index, [-1, -1])
    assert bool(r.used_base.all()) and float(jnp.abs(r.alpha).sum()) == 0.0
    assert np.all(np.isneginf(np.asarray(r.best_score))) and float(r.confidence.max()) == 0.0
    empty = create_memory(K, TEMPLATE, D, N)
    r = route_jit(empty, jnp.array([0, 1]), z, CFG)
    assert bool(r.used_base.all()) and not bool(jnp.isnan(r.alpha).any())


def test_ties_pick_lowest_index(route_jit):
    mem = random_memory(8, valid_p=1.0)
    key = np.asarray(mem.z[0])
    g = np.full(K, 1, np.int32)
    z = np.asarray(mem.z).copy()
    z[[2, 5, 9]] = key
    st = mem.stats.replace(count=jnp.zeros(K, jnp.int32))      # all sigma = default
    mem = mem.replace(g=jnp.asarray(g), z=jnp.asarray(z), stats=st)
    for cfg in (CFG, CFG_U):
        r = route_jit(mem, jnp.array([1]), jnp.asarray(key[None]), cfg)
        assert int(r.index[0]) == 0
        a = np.asarray(r.alpha[0])
        assert a[0] == a[2] == a[5] == a[9]


def test_jit_eager_and_vmap_agree(route_jit):
    mem = random_memory(9)
    g, z = queries(9)
    batched = route_jit(mem, g, z, CFG)
    eager = route(mem, g, z, CFG)
    single = jax.jit(jax.vmap(lambda gi, zi: jax.tree_util.tree_map(
        lambda x: x[0], route(mem, gi[None], zi[None], CFG))))(g, z)
    for a, b in ((batched, eager), (batched, single)):
        np.testing.assert_array_equal(a.index, b.index)
        np.testing.assert_array_equal(a.used_base, b.used_base)
        np.testing.assert_allclose(a.alpha, b.alpha, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(a.best_score, b.best_score, rtol=1e-5, atol=1e-7)


def test_gather_and_select_heads(route_jit):
    mem = random_memory(10)
    g, z = queries(10)
    r = route_jit(mem, g, z, CFG)
    base = jax.tree_util.tree_map(lambda x: jnp.full(x.shape[1:], -7.0), mem.heads)
    got = jax.jit(routed_head_params)(mem, r, base)
    idx, used = np.asarray(r.index), np.asarray(r.used_base)
    for leaf_mem, leaf_got in zip(jax.tree_util.tree_leaves(mem.heads), jax.tree_util.tree_leaves(got)):
        assert leaf_got.shape == (B,) + leaf_mem.shape[1:]
        for b in range(B):
            want = -7.0 if used[b] else np.asarray(leaf_mem[idx[b]])
            np.testing.assert_array_equal(np.asarray(leaf_got[b]), np.broadcast_to(want, leaf_got.shape[1:]))
    gathered = gather_heads(mem.heads, jnp.array([2, -1]))  # -1 -> slot 0 (no crash)
    np.testing.assert_array_equal(gathered["dense"]["bias"][1], mem.heads["dense"]["bias"][0])
    sel = select_head_params(gathered, jax.tree_util.tree_map(lambda x: x[0], base), jnp.array([False, True]))
    assert float(sel["dense"]["bias"][1, 0]) == -7.0


def test_route_retrace_guard():
    n = {"traces": 0}

    def counted(mem, g, z):
        n["traces"] += 1
        return route(mem, g, z, CFG)

    f = jax.jit(counted)
    for seed in range(3):  # different memory contents, validity and queries
        g, z = queries(seed)
        f(random_memory(seed, valid_p=0.3 * (seed + 1)), g, z)
    assert n["traces"] == 1


def test_route_decisions_matches_route_and_defers_overflow(route_jit):
    from moec_jax import empty_route_cache, route_decisions
    mem = random_memory(12)
    g, z = queries(12)
    full = route_jit(mem, g, z, CFG)
    need = np.zeros(B, bool)
    need[[1, 4, 5, 9, 11]] = True
    f = jax.jit(route_decisions, static_argnums=(5, 6))
    cache, pending, _ = f(mem, empty_route_cache(B), jnp.asarray(need), g, z, CFG, 3)
    routed = np.array([1, 4, 5])  # first M = 3 needing worlds, in world order
    np.testing.assert_array_equal(pending, np.isin(np.arange(B), [9, 11]))
    np.testing.assert_array_equal(cache.index[routed], full.index[routed])
    np.testing.assert_array_equal(cache.used_base[routed], full.used_base[routed])
    others = np.setdiff1d(np.arange(B), routed)
    assert (np.asarray(cache.index)[others] == -1).all() and bool(cache.used_base[others].all())
    cache, pending, _ = f(mem, cache, pending, g, z, CFG, 3)  # the deferred ones next step
    assert not bool(pending.any())
    done = np.array([1, 4, 5, 9, 11])
    np.testing.assert_array_equal(cache.index[done], full.index[done])


def test_per_world_slot_mask_matches_a_restricted_memory(route_jit):
    """A world's ``live`` row routes exactly as the memory with only those slots valid (issue #18's
    batched ablation variants: one memory, a mask per world)."""
    mem = random_memory(21)
    g, z = queries(21)
    rng = np.random.default_rng(21)
    live = rng.random((B, K)) < 0.5
    got = jax.jit(route, static_argnums=3)(mem, g, z, CFG, jnp.asarray(live))
    for b in range(B):
        want = route_jit(mem.replace(valid=mem.valid & jnp.asarray(live[b])), g[b:b + 1], z[b:b + 1], CFG)
        for f in ("index", "used_base"):  # the decision: exactly the restricted memory's
            np.testing.assert_array_equal(np.asarray(getattr(got, f))[b], np.asarray(getattr(want, f))[0])
        for f in ("best_score", "confidence"):  # floats of a batch-B and a batch-1 program: bitwise at XLA's
            # default optimisation level; at the tests' -O0 (tests/conftest.py) within a few ulps of the O(1)
            # scores they come from (a fresh clone saw 2.98e-8 = one ulp at 0.25-0.5 on a confidence of 0.0245)
            o0 = "optimization_level=0" in os.environ.get("XLA_FLAGS", "")
            np.testing.assert_allclose(np.asarray(getattr(got, f))[b], np.asarray(getattr(want, f))[0],
                                       rtol=1e-6 if o0 else 0, atol=1e-7 if o0 else 0)
    assert (np.asarray(got.index) != np.asarray(route_jit(mem, g, z, CFG).index)).any()  # the mask mattered


def test_decision_rows_give_each_copy_its_own_budget():
    """Copies of a world batch route their first M needing worlds each, as separate batches would."""
    from moec_jax.core.routing import decision_rows
    need = np.zeros(12, bool)  # 3 copies of 4 worlds
    need[[0, 1, 2, 3, 5, 10]] = True
    sel = np.asarray(decision_rows(jnp.asarray(need), 2, copies=3))
    np.testing.assert_array_equal(sel, [0, 1, 5, 10, 12, 12])  # copy 0: its first 2; copy 1: 5; copy 2: 10
    np.testing.assert_array_equal(np.asarray(decision_rows(jnp.asarray(need), 2)), [0, 1])
    for v in range(3):  # each copy's rows are those of its own batch, shifted
        own = np.asarray(decision_rows(jnp.asarray(need[4 * v:4 * v + 4]), 2))
        np.testing.assert_array_equal(sel[(sel >= 4 * v) & (sel < 4 * v + 4)] - 4 * v, own[own < 4])
