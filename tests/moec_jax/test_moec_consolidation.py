"""Consolidation (Eq. 14-15, 23-24): eligibility, greedy disjoint pairs, merged experts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from moec_jax import (
    NO_SUBGOAL, MoECConfig, consolidate, create_memory, insert,
    merge_eligibility, merge_lambda, rolling_success,
)

K, D, N, G = 16, 8, 6, 2
CFG = MoECConfig(capacity=K, embed_dim=D, history_len=N, delta_merge=0.85)  # the paper's delta_merge, gamma_merge 0.05
TEMPLATE = {"w": jnp.zeros((3, 2)), "b": jnp.zeros(2), "step": jnp.zeros((), jnp.int32)}
INSERT = jax.jit(insert)
CONSOLIDATE = jax.jit(consolidate, static_argnums=1)
RATE_ROWS = np.array([[1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 0], [1, 1, 1, 1, 1, 1], [0, 0, 0, 0, 0, 0]],
                     np.float32)


def random_memory(seed):
    """Clustered mean keys so that some same-subgoal pairs pass cos > 0.85."""
    rng = np.random.default_rng(seed)
    mem = create_memory(K, TEMPLATE, D, N)
    centers = rng.normal(size=(3, D))
    zbar = centers[rng.integers(0, 3, K)] + 0.35 * rng.normal(size=(K, D))
    z = zbar + 0.2 * rng.normal(size=(K, D))
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    count = rng.choice([0, 3, 6, 9, 14], K).astype(np.int32)
    succ = RATE_ROWS[rng.choice([0, 0, 1, 2, 3], K)]
    rets = rng.uniform(0, 1, (K, N)).astype(np.float32)
    stats = mem.stats.replace(
        returns=jnp.asarray(rets), successes=jnp.asarray(succ), count=jnp.asarray(count),
        usage=jnp.asarray(rng.integers(0, 9, K), jnp.int32),
        created_at=jnp.asarray(rng.integers(0, 100, K), jnp.int32))
    stats = stats.replace(success_rate=rolling_success(stats.successes, stats.count))
    heads = {"w": jnp.asarray(rng.normal(size=(K, 3, 2)), jnp.float32),
             "b": jnp.asarray(rng.normal(size=(K, 2)), jnp.float32),
             "step": jnp.asarray(rng.integers(0, 5, K), jnp.int32)}
    return mem.replace(g=jnp.asarray(rng.integers(0, G, K), jnp.int32), z=jnp.asarray(z, jnp.float32),
                       z_mean=jnp.asarray(zbar, jnp.float32),
                       z_count=jnp.asarray(rng.integers(1, 20, K), jnp.int32),
                       valid=jnp.asarray(rng.random(K) < 0.85), heads=heads, stats=stats)


def np_history(buf, c):
    n = min(c, N)
    return [buf[(c - n + t) % N] for t in range(n)]


def np_consolidate(mem, cfg):
    """Reference: loops over Eq. 23, greedy by descending cosine, Eq. 24 and the documented merge rule."""
    m = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), mem)
    valid, g = m.valid, m.g
    zb = m.z_mean / np.linalg.norm(m.z_mean, axis=-1, keepdims=True)
    s = np.array([np.mean(np_history(m.stats.successes[k], m.stats.count[k])) if m.stats.count[k] else 0.0
                  for k in range(K)])
    cands = []
    for i in range(K):
        for j in range(i + 1, K):
            c = float(zb[i] @ zb[j])
            if valid[i] and valid[j] and g[i] == g[j] and c > cfg.delta_merge and abs(s[i] - s[j]) < cfg.gamma_merge:
                cands.append((-c, i, j))
    used, pairs = set(), []
    for _, i, j in sorted(cands):
        if i not in used and j not in used:
            pairs.append((i, j))
            used |= {i, j}
    out = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), mem)
    lams = []
    for i, j in pairs:
        lam = s[i] / (s[i] + s[j]) if s[i] + s[j] > 0 else 0.5
        lams.append(lam)
        out.heads["w"][i] = lam * m.heads["w"][i] + (1 - lam) * m.heads["w"][j]
        out.heads["b"][i] = lam * m.heads["b"][i] + (1 - lam) * m.heads["b"][j]
        zm = (m.z[i] + m.z[j]) / 2
        out.z[i] = zm / np.linalg.norm(zm)
        ni, nj = m.z_count[i], m.z_count[j]
        out.z_mean[i] = (ni * m.z_mean[i] + nj * m.z_mean[j]) / (ni + nj)
        out.z_count[i] = ni + nj
        for name in ("returns", "successes"):
            hi = np_history(getattr(m.stats, name)[i], m.stats.count[i])
            hj = np_history(getattr(m.stats, name)[j], m.stats.count[j])
            a = min(len(hi), N - min(len(hj), N // 2))
            b = min(len(hj), N - a)
            row = np.zeros(N, np.float32)
            row[:a + b] = hi[len(hi) - a:] + hj[len(hj) - b:]
            getattr(out.stats, name)[i] = row
            getattr(out.stats, name)[j] = 0
        out.stats.count[i] = a + b
        out.stats.usage[i] = m.stats.usage[i] + m.stats.usage[j]
        out.stats.created_at[i] = min(m.stats.created_at[i], m.stats.created_at[j])
        for arr in (out.stats.count, out.stats.usage, out.stats.created_at, out.z_count):
            arr[j] = 0
        out.z[j] = 0
        out.z_mean[j] = 0
        out.valid[j] = False
        out.g[j] = NO_SUBGOAL
    for k in range(K):
        h = np_history(out.stats.successes[k], out.stats.count[k])
        out.stats.success_rate[k] = np.mean(h) if h else 0.0
    return out, pairs, lams


@pytest.fixture(scope="module")
def consolidate_jit():
    return CONSOLIDATE


@pytest.mark.parametrize("seed", range(5))
def test_matches_numpy_reference(consolidate_jit, seed):
    mem = random_memory(seed)
    ref, pairs, lams = np_consolidate(mem, CFG)
    out, rep = consolidate_jit(mem, CFG)
    n = int(rep.count)
    assert n == len(pairs) and n >= 1, (seed, n)
    np.testing.assert_array_equal(np.asarray(rep.pairs[:n]), np.asarray(pairs).reshape(-1, 2))
    np.testing.assert_allclose(rep.lam[:n], lams, rtol=1e-6)
    assert not bool(rep.mask[n:].any()) and bool(rep.mask[:n].all())
    for got, want in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.stats.success_rate, rolling_success(out.stats.successes, out.stats.count),
                               rtol=1e-6)
    assert jax.tree_util.tree_map(jnp.shape, out) == jax.tree_util.tree_map(jnp.shape, mem)
    assert int(out.valid.sum()) == int(mem.valid.sum()) - n


def test_eligibility_matrix(consolidate_jit):
    mem = random_memory(11)
    elig, cos = jax.jit(merge_eligibility, static_argnums=1)(mem, CFG)
    e = np.asarray(elig)
    assert (e == e.T).all() and not e.diagonal().any()
    assert not e[~np.asarray(mem.valid)].any()
    gi = np.asarray(mem.g)
    assert not e[gi[:, None] != gi[None, :]].any()
    assert (np.asarray(cos)[e] > CFG.delta_merge).all()


def test_lambda_and_hand_computed_merge():
    np.testing.assert_allclose(merge_lambda(jnp.array([0.6, 0.0, 0.0]), jnp.array([0.2, 0.0, 0.5])),
                               [0.75, 0.5, 0.0])
    mem = create_memory(4, TEMPLATE, 2, 4)
    hi = dict(TEMPLATE, w=jnp.full((3, 2), 1.0))
    hj = dict(TEMPLATE, w=jnp.full((3, 2), 3.0))
    mem, _ = INSERT(mem, 0, jnp.array([1.0, 0.0]), hi, 5)
    mem, _ = INSERT(mem, 0, jnp.array([0.96, 0.28]), hj, 2)
    mem, _ = INSERT(mem, 1, jnp.array([1.0, 0.0]), hj, 1)  # other subgoal: never merged with 0/1
    from moec_jax import push_episodes
    # slot 0: 1..6 -> ring [5, 6, 3, 4]; slot 1: 10, 20; all failures
    mem = jax.jit(push_episodes)(mem, jnp.array([0, 0, 0, 0, 0, 0, 1, 1]),
                                 jnp.array([1.0, 2, 3, 4, 5, 6, 10, 20]), jnp.zeros(8))
    out, rep = CONSOLIDATE(mem, CFG.replace(capacity=4, embed_dim=2, history_len=4))
    assert int(rep.count) == 1 and rep.pairs[0].tolist() == [0, 1] and float(rep.lam[0]) == 0.5
    np.testing.assert_allclose(out.heads["w"][0], 2.0)      # 0.5 * 1 + 0.5 * 3 (s_i + s_j = 0)
    # newest a = min(4, 4 - min(2, 2)) = 2 of slot 0 (5, 6), then b = 2 of slot 1 (10, 20)
    np.testing.assert_array_equal(out.stats.returns[0], [5.0, 6.0, 10.0, 20.0])
    assert int(out.stats.count[0]) == 4 and int(out.stats.created_at[0]) == 2
    zm = np.array([1.96, 0.28]) / np.linalg.norm([1.96, 0.28])
    np.testing.assert_allclose(out.z[0], zm, rtol=1e-6)
    assert out.valid.tolist() == [True, False, True, False] and int(out.g[1]) == NO_SUBGOAL


def test_no_merge_when_reliability_differs(consolidate_jit):
    mem = random_memory(3)
    # make every success rate distinct by > gamma_merge: no pair is eligible
    rates = np.linspace(0, 1, K).astype(np.float32)
    mem = mem.replace(stats=mem.stats.replace(success_rate=jnp.asarray(rates)))
    out, rep = consolidate_jit(mem, CFG)
    assert int(rep.count) == 0
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(mem)):
        np.testing.assert_array_equal(a, b)


def test_consolidate_retrace_guard():
    n = {"traces": 0}

    def counted(mem):
        n["traces"] += 1
        return consolidate(mem, CFG)

    f = jax.jit(counted)
    counts = [int(f(random_memory(seed))[1].count) for seed in range(3)]
    assert n["traces"] == 1 and len(set(counts)) >= 1


def test_select_pairs_greedy_by_cosine_hand_built():
    from moec_jax import select_pairs
    cos = np.zeros((5, 5), np.float32)
    for (i, j), c in {(0, 1): 0.90, (1, 2): 0.95, (2, 3): 0.91, (0, 3): 0.88, (3, 4): 0.88}.items():
        cos[i, j] = cos[j, i] = c
    elig = cos > 0.85
    pairs, pcos, mask, n = jax.jit(select_pairs)(jnp.asarray(elig), jnp.asarray(cos))
    # (1, 2) first; then (0, 3) and (3, 4) tie at 0.88 -> lowest (i, j) = (0, 3); 4 is left alone
    assert int(n) == 2 and pairs[:2].tolist() == [[1, 2], [0, 3]] and mask.tolist() == [True, True]
    np.testing.assert_allclose(pcos, [0.95, 0.88])
    pairs, _, mask, n = select_pairs(jnp.zeros((1, 1), bool), jnp.zeros((1, 1)))  # K = 1: no pair slots
    assert pairs.shape == (0, 2) and int(n) == 0


def test_capacity_one_consolidates_to_nothing():
    mem = create_memory(1, TEMPLATE, D, N)
    mem, _ = INSERT(mem, 0, jnp.ones(D), TEMPLATE, 0)
    out, rep = CONSOLIDATE(mem, CFG.replace(capacity=1))
    assert rep.pairs.shape == (0, 2) and int(rep.count) == 0 and bool(out.valid[0])


def test_vmap_over_memories_matches_single(consolidate_jit):
    mems = [random_memory(0), random_memory(3)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *mems)
    out_v, rep_v = jax.jit(jax.vmap(lambda m: consolidate(m, CFG)))(stacked)
    for b, mem in enumerate(mems):
        out, rep = consolidate_jit(mem, CFG)
        assert int(rep_v.count[b]) == int(rep.count)
        np.testing.assert_array_equal(rep_v.pairs[b], rep.pairs)
        for a, c in zip(jax.tree_util.tree_leaves(out_v), jax.tree_util.tree_leaves(out)):
            np.testing.assert_allclose(a[b], c, rtol=1e-6, atol=1e-7)


def test_merge_gates_by_hand():
    """The report's per-pair gates (Eq. 23): same-subgoal pairs only, closest first, each gate by hand."""
    from moec_jax.core.consolidation import merge_gates
    mem = create_memory(4, TEMPLATE, 2, 4)
    for g, z in ((0, [1.0, 0.0]), (0, [0.8, 0.6]), (0, [0.0, 1.0]), (1, [1.0, 0.0])):
        mem, _ = INSERT(mem, g, jnp.array(z), TEMPLATE, 0)
    zbar = jnp.array([[1.0, 0.0], [0.96, 0.28], [0.0, 1.0], [1.0, 0.0]])  # cos 0.96, 0, 0.28 among slots 0-2
    mem = mem.replace(z_mean=zbar, stats=mem.stats.replace(success_rate=jnp.array([0.5, 0.53, 0.5, 0.5])))
    got = merge_gates(mem, CFG.replace(capacity=4, embed_dim=2, history_len=4))
    assert [x["slots"] for x in got] == [[0, 1], [1, 2], [0, 2]]  # slot 3 has another subgoal
    np.testing.assert_allclose([x["cos"] for x in got], [0.96, 0.28, 0.0], atol=1e-4)
    assert [x["close"] for x in got] == [True, False, False]  # > 0.85
    assert [x["reliable"] for x in got] == [True, True, True]  # |0.5 - 0.53| < 0.05
    mem = mem.replace(stats=mem.stats.replace(success_rate=jnp.array([0.5, 0.6, 0.5, 0.5])))
    got = merge_gates(mem, CFG.replace(capacity=4, embed_dim=2, history_len=4), limit=1)
    assert len(got) == 1 and got[0]["close"] and not got[0]["reliable"] and got[0]["success"] == [0.5, 0.6]
