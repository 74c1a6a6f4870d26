"""Expert memory (Eq. 2): insert / free / stats, static shapes, eviction, retrace guard."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from moec_jax import (
    NO_SUBGOAL, create_memory, eviction_slot, free, get_head, insert, num_valid,
    observe_context, observe_contexts, push_episode, push_episodes, record_usage, set_head,
)

K, D, N = 6, 8, 4


class TinyHead(nn.Module):
    @nn.compact
    def __call__(self, x):
        h = nn.relu(nn.Dense(5, name="hidden")(x))
        return nn.Dense(3, name="logits")(h), nn.Dense(1, name="value")(h)[..., 0]


@pytest.fixture(scope="module")
def template():
    return TinyHead().init(jax.random.PRNGKey(0), jnp.zeros((1, 4)))


@pytest.fixture(scope="module")
def fns():
    return dict(insert=jax.jit(insert), free=jax.jit(free), push=jax.jit(push_episode),
                observe=jax.jit(observe_context, static_argnums=3))


def shapes(tree):
    return jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), tree)


def head_like(template, value):
    return jax.tree_util.tree_map(lambda x: jnp.full_like(x, value), template)


def test_create_empty(template):
    mem = create_memory(K, template, D, N)
    assert mem.capacity == K and mem.embed_dim == D and mem.history_len == N
    assert not mem.valid.any() and (mem.g == NO_SUBGOAL).all()
    leaf = jax.tree_util.tree_leaves(mem.heads)[0]
    assert leaf.shape[0] == K
    assert mem.g.dtype == jnp.int32 and mem.z.dtype == jnp.float32 and mem.valid.dtype == bool


def test_insert_free_keep_shapes_and_fill_lowest_free(template, fns):
    mem = create_memory(K, template, D, N)
    ref = shapes(mem)
    rng = np.random.default_rng(1)
    for k in range(3):
        mem, info = fns["insert"](mem, k, rng.normal(size=D), head_like(template, k + 1.0), 10 + k)
        assert int(info.slot) == k and not bool(info.evicted)
        assert shapes(mem) == ref
    np.testing.assert_allclose(np.linalg.norm(np.asarray(mem.z[:3]), axis=-1), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(mem.stats.created_at[:3], [10, 11, 12])
    mem = fns["free"](mem, 1)
    assert shapes(mem) == ref
    assert list(np.asarray(mem.valid[:3])) == [True, False, True] and int(mem.g[1]) == NO_SUBGOAL
    mem, info = fns["insert"](mem, 7, rng.normal(size=D), head_like(template, 9.0), 20)
    assert int(info.slot) == 1 and int(mem.g[1]) == 7
    for leaf in jax.tree_util.tree_leaves(get_head(mem, 1)):
        assert (leaf == 9.0).all()
    assert int(num_valid(mem)) == 3


def test_enabled_false_is_noop(template, fns):
    mem = create_memory(K, template, D, N)
    mem2, info = fns["insert"](mem, 0, jnp.ones(D), head_like(template, 1.0), 0, False)
    assert not mem2.valid.any() and not bool(info.evicted)
    mem3, _ = fns["insert"](mem, 0, jnp.ones(D), head_like(template, 1.0), 0)
    np.testing.assert_array_equal(fns["free"](mem3, 0, False).valid, mem3.valid)
    np.testing.assert_array_equal(fns["push"](mem3, 0, 1.0, 1.0, False).stats.count, mem3.stats.count)
    # pushing into an invalid slot is ignored
    assert int(fns["push"](mem3, 3, 1.0, 1.0).stats.count[3]) == 0


def np_eviction(valid, rate, usage, created):
    """Lowest success, then least usage, then oldest, then lowest index."""
    live = [k for k in range(len(valid)) if valid[k]]
    return min(live, key=lambda k: (rate[k], usage[k], created[k], k))


def test_eviction_rule_matches_reference(template):
    rng = np.random.default_rng(2)
    mem = create_memory(K, template, D, N)
    evict = jax.jit(eviction_slot)
    for _ in range(20):
        rate = rng.choice([0.0, 0.5, 1.0], K).astype(np.float32)
        usage = rng.integers(0, 3, K).astype(np.int32)
        created = rng.integers(0, 3, K).astype(np.int32)
        valid = rng.random(K) < 0.8
        valid[0] = True
        m = mem.replace(valid=jnp.asarray(valid), stats=mem.stats.replace(
            success_rate=jnp.asarray(rate), usage=jnp.asarray(usage), created_at=jnp.asarray(created)))
        assert int(evict(m)) == np_eviction(valid, rate, usage, created)


def test_full_memory_insert_evicts_never_crashes(template, fns):
    mem = create_memory(K, template, D, N)
    rng = np.random.default_rng(3)
    for k in range(K):
        mem, _ = fns["insert"](mem, k % 2, rng.normal(size=D), head_like(template, 0.0), k)
        mem = fns["push"](mem, k, 1.0, 1.0)  # every expert succeeded once ...
    mem = fns["push"](mem, 4, 0.0, 0.0)      # ... except slot 4's second episode: rate 0.5
    ref = shapes(mem)
    mem, info = fns["insert"](mem, 1, rng.normal(size=D), head_like(template, 5.0), 99)
    assert bool(info.evicted) and int(info.slot) == 4 and shapes(mem) == ref
    assert int(mem.stats.count[4]) == 0 and int(mem.stats.created_at[4]) == 99 and bool(mem.valid.all())


def test_push_episode_ring_buffer(template, fns):
    mem = create_memory(K, template, D, N)
    mem, _ = fns["insert"](mem, 0, jnp.ones(D), head_like(template, 0.0), 0)
    vals = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    for v in vals:
        mem = fns["push"](mem, 0, v, float(v > 3))
    # positions: 5 -> 0, 6 -> 1, 3 -> 2, 4 -> 3
    np.testing.assert_array_equal(mem.stats.returns[0], [5.0, 6.0, 3.0, 4.0])
    assert int(mem.stats.count[0]) == 6
    np.testing.assert_allclose(float(mem.stats.success_rate[0]), 3 / 4)
    # batched push with a repeated slot records both, in order
    m2 = jax.jit(push_episodes)(mem, jnp.array([0, 0, 2]), jnp.array([7.0, 8.0, 1.0]),
                                jnp.array([1.0, 1.0, 1.0]), jnp.array([True, True, True]))
    np.testing.assert_array_equal(m2.stats.returns[0], [5.0, 6.0, 7.0, 8.0])
    assert int(m2.stats.count[0]) == 8 and int(m2.stats.count[2]) == 0  # slot 2 is not live


def test_record_usage_counts_duplicates(template):
    mem = create_memory(K, template, D, N)
    mem = jax.jit(record_usage)(mem, jnp.array([1, 1, 3, -1]), jnp.array([True, True, True, False]))
    np.testing.assert_array_equal(mem.stats.usage, [0, 2, 0, 1, 0, 0])


def test_observe_context_running_mean(template, fns):
    window = 3
    mem = create_memory(K, template, D, N)
    rng = np.random.default_rng(4)
    z0 = rng.normal(size=D)
    mem, _ = fns["insert"](mem, 0, z0, head_like(template, 0.0), 0)
    ref = z0 / np.linalg.norm(z0)
    n = 1
    zs = rng.normal(size=(5, D))
    for z in zs:
        mem = fns["observe"](mem, 0, z, window)
        zh = z / np.linalg.norm(z)
        ref = ref + (zh - ref) / min(n + 1, window)
        n += 1
    np.testing.assert_allclose(mem.z_mean[0], ref, rtol=1e-5, atol=1e-6)
    assert int(mem.z_count[0]) == 6
    # the routing key is untouched
    np.testing.assert_allclose(mem.z[0], z0 / np.linalg.norm(z0), rtol=1e-6)
    # exact cumulative mean while n <= window
    mem2 = create_memory(K, template, D, N)
    mem2, _ = fns["insert"](mem2, 0, zs[0], head_like(template, 0.0), 0)
    mem2 = jax.jit(observe_contexts, static_argnums=3)(mem2, jnp.array([0, 0]), jnp.asarray(zs[1:3]), 10)
    unit = zs[:3] / np.linalg.norm(zs[:3], axis=-1, keepdims=True)
    np.testing.assert_allclose(mem2.z_mean[0], unit.mean(0), rtol=1e-5, atol=1e-6)


def test_observe_context_counts_each_routed_context(template):
    """count=k folds k contexts with mean z as k observations (Eq. 23's z_bar over the last K_o):
    the cumulative part is exact for any contexts, the moving-average part equals k single folds of
    equal contexts, and k = 0 is a no-op."""
    window = 4
    fold = jax.jit(observe_contexts, static_argnums=3)
    rng = np.random.default_rng(7)
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    z0 = unit(rng.normal(size=D))
    base, _ = jax.jit(insert)(create_memory(K, template, D, N), 0, jnp.asarray(z0), head_like(template, 0.0), 0)
    # 3 distinct contexts while n + 3 <= K_o: the exact mean of the key and the 3 contexts
    ctx = unit(rng.normal(size=(3, D)))
    mem = fold(base, jnp.array([0]), jnp.asarray(ctx.mean(0))[None], window, None, jnp.array([3]))
    np.testing.assert_allclose(mem.z_mean[0], (z0 + ctx.sum(0)) / 4, rtol=1e-5, atol=1e-6)
    assert int(mem.z_count[0]) == 4
    # 9 equal contexts across the switch to the moving average: the same as 9 single folds
    c = unit(rng.normal(size=D))
    many = fold(base, jnp.array([0]), jnp.asarray(c)[None], window, None, jnp.array([9]))
    ref = z0.copy()
    for n in range(1, 10):
        ref = ref + (c - ref) / min(n + 1, window)
    np.testing.assert_allclose(many.z_mean[0], ref, rtol=1e-5, atol=1e-6)
    assert int(many.z_count[0]) == 10
    # the key's weight after 9 contexts is (1 - 1/K_o)^6 / K_o, not one half
    w_key = float(np.dot(ref - c, z0 - c) / np.dot(z0 - c, z0 - c))
    assert abs(w_key - (0.75 ** 6) / 4) < 1e-5
    # count 0 changes nothing; the routing key is never touched
    same = fold(base, jnp.array([0]), jnp.asarray(c)[None], window, None, jnp.array([0]))
    np.testing.assert_array_equal(np.asarray(same.z_mean), np.asarray(base.z_mean))
    assert int(same.z_count[0]) == 1
    np.testing.assert_array_equal(np.asarray(many.z), np.asarray(base.z))


def test_set_head_roundtrip(template):
    mem = create_memory(K, template, D, N)
    mem = jax.jit(set_head)(mem, 2, head_like(template, 3.0))
    for leaf in jax.tree_util.tree_leaves(get_head(mem, 2)):
        assert (leaf == 3.0).all()
    for leaf in jax.tree_util.tree_leaves(get_head(mem, 1)):
        assert (leaf == 0.0).all()


def test_retrace_guard_insert_free_push(template):
    traces = {"insert": 0, "free": 0, "push": 0}

    def counted(name, fn):
        @functools.wraps(fn)
        def wrapped(*args):
            traces[name] += 1  # Python side effect: runs once per trace
            return fn(*args)
        return jax.jit(wrapped)

    ins, fr, push = counted("insert", insert), counted("free", free), counted("push", push_episode)
    mem = create_memory(K, template, D, N)
    rng = np.random.default_rng(5)
    for k in range(K + 2):  # includes inserts into a full memory (eviction path)
        mem, _ = ins(mem, jnp.int32(k % 3), jnp.asarray(rng.normal(size=D), jnp.float32),
                     head_like(template, float(k)), jnp.int32(k))
        mem = push(mem, jnp.int32(k % K), jnp.float32(k), jnp.float32(1.0))
    mem = fr(mem, jnp.int32(0))
    mem = fr(mem, jnp.int32(3))
    assert traces == {"insert": 1, "free": 1, "push": 1}
