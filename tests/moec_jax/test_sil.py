"""Self-imitation (moec_jax.rl.sil, Oh et al. 2018; not in the paper): returns, the ring buffer, the loss."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from moec_jax.rl import sil
from moec_jax.rl.ppo import compute_gae


def mc_returns(r, term, trunc, g):
    """The returns the PPO update stores (``PPO.update``): GAE with lambda = 1 and every value 0."""
    z = jnp.zeros_like(r)
    return compute_gae(r, z, term, trunc, z, z[0], g, 1.0)[0]


def test_mc_returns_match_a_numpy_loop_and_stop_at_episode_ends():
    rng = np.random.default_rng(0)
    T, N, g = 12, 5, 0.9
    r = (rng.random((T, N)) < 0.2).astype(np.float32)
    term, trunc = rng.random((T, N)) < 0.15, rng.random((T, N)) < 0.1
    ref = np.zeros((T, N))
    for n in range(N):
        nxt = 0.0
        for t in reversed(range(T)):
            nxt = r[t, n] + g * (0.0 if (term[t, n] or trunc[t, n]) else nxt)
            ref[t, n] = nxt
    got = np.asarray(mc_returns(jnp.asarray(r), jnp.asarray(term), jnp.asarray(trunc), g))
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    # hand: a success 2 steps ahead in the same episode is worth g^2; one behind an episode end is not
    one = np.asarray(mc_returns(jnp.array([[0.0], [0.0], [1.0]]), jnp.array([[False], [False], [True]]),
                                    jnp.zeros((3, 1), bool), 0.5))
    np.testing.assert_allclose(one[:, 0], [0.25, 0.5, 1.0])
    cut = np.asarray(mc_returns(jnp.array([[0.0], [1.0]]), jnp.array([[True], [True]]), jnp.zeros((2, 1), bool), 0.5))
    np.testing.assert_allclose(cut[:, 0], [0.0, 1.0])


def test_insert_keeps_the_kept_rows_as_a_ring_and_sample_reads_only_valid_rows():
    C = 5
    like_f = (jnp.zeros((1, 2)),)
    like_o = {"m": jnp.zeros((1, 3), bool)}
    buf = sil.empty(C, like_f, like_o)
    ring = []  # NumPy reference: the kept actions, last C of them, at slot (#inserted before) % C
    slots = [None] * C
    count = 0
    rng = np.random.default_rng(1)
    for B in (4, 3, 9, 2):  # the third call keeps more rows than the capacity
        action = rng.integers(0, 100, B)
        keep = rng.random(B) < 0.7
        keep[0] = True
        feats = (jnp.asarray(np.stack([action, -action], 1), jnp.float32),)
        obs = {"m": jnp.asarray(np.tile(keep[:, None], (1, 3)))}
        buf = sil.insert(buf, feats, obs, jnp.asarray(action, jnp.int32), jnp.asarray(action, jnp.float32) / 100,
                         jnp.asarray(keep))
        for a in action[keep]:
            slots[count % C] = a
            count += 1
        ring.append(count)
        n = min(count, C)
        assert int(buf.count) == count and int(buf.size()) == n and int(buf.ptr) == count % C
        np.testing.assert_array_equal(np.asarray(buf.action)[:n], np.asarray(slots[:n]))
        np.testing.assert_array_equal(np.asarray(buf.feats[0])[:n, 1], -np.asarray(slots[:n], np.float32))
        np.testing.assert_allclose(np.asarray(buf.ret)[:n], np.asarray(slots[:n]) / 100, rtol=1e-6)
        assert np.asarray(buf.obs["m"])[:n].all()  # only kept rows were written
    f, o, a, r, valid = sil.sample(buf, jax.random.PRNGKey(0), 64)
    assert valid.all() and set(np.asarray(a).tolist()) <= set(np.asarray(buf.action).tolist())
    assert len(set(np.asarray(a).tolist())) > 1
    _, _, _, _, valid0 = sil.sample(sil.empty(C, like_f, like_o), jax.random.PRNGKey(0), 8)
    assert not np.asarray(valid0).any()


def test_sil_loss_matches_hand_computation_and_stops_the_policy_terms_gradient_into_the_value():
    logits = jnp.log(jnp.array([[0.5, 0.25, 0.25], [0.1, 0.8, 0.1], [0.3, 0.3, 0.4]]))
    value = jnp.array([0.2, 0.9, 0.1])
    action = jnp.array([0, 1, 2])
    ret = jnp.array([0.8, 0.5, 0.6])  # gaps (R - V)_+: 0.6, 0 (V above R), 0.5 (but row 3 invalid)
    valid = jnp.array([True, True, False])
    total, (pol, v) = sil.sil_loss(logits, value, action, ret, valid, 0.01)
    n = 2
    pol_ref = -(np.log(0.5) * 0.6 + np.log(0.8) * 0.0) / n
    v_ref = 0.5 * (0.6 ** 2) / n
    np.testing.assert_allclose([float(pol), float(v), float(total)], [pol_ref, v_ref, pol_ref + 0.01 * v_ref], rtol=1e-5)
    g_value = jax.grad(lambda val: sil.sil_loss(logits, val, action, ret, valid, 0.0)[0])(value)
    assert not np.asarray(g_value).any()  # the policy term's weight is a constant
    g_value = jax.grad(lambda val: sil.sil_loss(logits, val, action, ret, valid, 1.0)[0])(value)
    np.testing.assert_allclose(np.asarray(g_value), [-0.6 / n, 0.0, 0.0], rtol=1e-5)
