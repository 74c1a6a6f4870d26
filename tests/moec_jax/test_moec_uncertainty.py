"""Uncertainty sigma_k (Eq. 16-17) and rolling success against NumPy references."""

import functools
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from moec_jax import create_memory, insert, push_episode, rolling_success, uncertainty

N = 5
EPS = 1e-6


def np_sigma(history, eps=EPS, default=1.0, zero_mean="half_count"):
    """Eq. 16-17 on a list of returns (biased variance); default with no history; an all-zero
    history as half a success in n (our documented deviation) unless ``zero_mean="paper"``."""
    if len(history) == 0:
        return default
    r = np.asarray(history, np.float64)
    if zero_mean == "half_count" and r.mean() <= eps:
        p = 1 / (2 * len(r))
        return (np.sqrt(p * (1 - p)) + eps) / (p + eps)
    return (np.sqrt(np.mean((r - r.mean()) ** 2)) + eps) / (r.mean() + eps)


def ring(values, n=N):
    """(buffer[N], count) after pushing ``values`` into a ring buffer of length n."""
    buf = np.zeros(n, np.float32)
    for t, v in enumerate(values):
        buf[t % n] = v
    return buf, len(values)


@pytest.fixture(scope="module")
def sigma_fn():
    return jax.jit(uncertainty)


def test_random_histories_match_reference(sigma_fn):
    rng = np.random.default_rng(0)
    histories = [list(rng.uniform(0, 1, size=rng.integers(0, 13))) for _ in range(32)]
    bufs, counts = zip(*(ring(h) for h in histories))
    got = np.asarray(sigma_fn(jnp.asarray(np.stack(bufs)), jnp.asarray(counts, jnp.int32)))
    want = [np_sigma(h[-N:]) for h in histories]  # FIFO keeps the last N
    np.testing.assert_allclose(got, want, rtol=2e-5)


def test_empty_partial_and_constant_history(sigma_fn):
    buf = np.zeros((4, N), np.float32)
    buf[1, :2] = [1.0, 0.0]        # partial: only 2 samples, no zero padding
    buf[2, :] = 1.0                # constant returns of 1 -> (0 + eps)/(1 + eps)
    buf[3, :] = 0.0                # constant zero returns: Eq. 17 gives eps/eps = 1
    counts = jnp.asarray([0, 2, 7, N], jnp.int32)
    got = np.asarray(sigma_fn(jnp.asarray(buf), counts))
    # history [1, 0]: mean 0.5, biased var 0.25 -> (0.5 + eps) / (0.5 + eps) = 1
    # all zero over N = 5: half a success in 5 -> p = 0.1, sigma = sqrt(0.9 / 0.1) = 3
    np.testing.assert_allclose(got, [1.0, 1.0, EPS / (1 + EPS), 3.0], rtol=1e-5)
    literal = np.asarray(uncertainty(jnp.asarray(buf), counts, zero_mean="paper"))
    np.testing.assert_allclose(literal, [1.0, 1.0, EPS / (1 + EPS), 1.0], rtol=1e-5)
    assert float(uncertainty(jnp.zeros((1, N)), jnp.zeros((1,), jnp.int32), default=3.0)[0]) == 3.0


def test_half_count_never_favours_an_expert_that_never_succeeded():
    """The Eq. 17 fix by hand, N = 20: 0/20 successes -> sqrt(39) = 6.245, 1/20 -> sqrt(19) = 4.359,
    10/20 -> 1, 20/20 -> ~0: sigma falls as the success rate rises (Eq. 17 literally: 1, 4.359, ...)."""
    n = 20
    buf = np.zeros((4, n), np.float32)
    buf[1, 0] = 1.0
    buf[2, :10] = 1.0
    buf[3, :] = 1.0
    counts = jnp.full((4,), n, jnp.int32)
    got = np.asarray(uncertainty(jnp.asarray(buf), counts))
    np.testing.assert_allclose(got[:3], [np.sqrt(39.0), np.sqrt(19.0), 1.0], rtol=1e-4)
    assert got[3] < 1e-5 and (np.diff(got) < 0).all()
    paper = np.asarray(uncertainty(jnp.asarray(buf), counts, zero_mean="paper"))
    assert paper[0] < paper[1]  # the degenerate case the fix removes


@settings(max_examples=30, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.25, 1.0, 2.0]), max_size=12))
def test_property_push_episode_matches_deque(sigma_fn, values):
    # fixed shapes, so the jitted push is compiled once across examples
    mem = _fresh()
    dq = deque(maxlen=N)
    for v in values:
        mem = _push(mem, v)
        dq.append(v)
    st_ = mem.stats
    got = float(sigma_fn(st_.returns, st_.count)[0])
    np.testing.assert_allclose(got, np_sigma(list(dq)), rtol=2e-5)
    succ = float(rolling_success(st_.successes, st_.count)[0])
    want = np.mean([v > 0.5 for v in dq]) if dq else 0.0
    np.testing.assert_allclose(succ, want, rtol=1e-6)
    np.testing.assert_allclose(float(st_.success_rate[0]), want, rtol=1e-6)


_push_jit = jax.jit(lambda m, v: push_episode(m, 0, v, v > 0.5))


def _push(mem, v):
    return _push_jit(mem, jnp.float32(v))


@functools.lru_cache(maxsize=1)
def _fresh():
    """One live expert without history (immutable, so built once)."""
    mem = create_memory(2, {"w": jnp.zeros(3)}, 4, N)
    mem, _ = jax.jit(insert)(mem, 0, jnp.ones(4), {"w": jnp.zeros(3)}, 0)
    return mem
