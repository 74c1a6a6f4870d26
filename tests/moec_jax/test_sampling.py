"""moec_jax.rl.sampling: first_argmax is jnp.argmax and categorical is jax.random.categorical, bitwise."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from moec_jax.rl import sampling


def test_first_argmax_is_argmax_with_ties_masks_and_nans():
    x = jnp.array([[1.0, 3.0, 3.0, 0.0], [-jnp.inf] * 4, [0.0, jnp.nan, 2.0, jnp.nan], [2.0, 1.0, 0.0, 2.0]])
    assert np.array_equal(sampling.first_argmax(x), jnp.argmax(x, -1))
    assert np.array_equal(sampling.first_argmax(x, 0), jnp.argmax(x, 0))
    r = jnp.round(jax.random.normal(jax.random.PRNGKey(0), (5, 37, 6)) * 2)  # many ties
    for axis in (0, 1, -1):
        assert np.array_equal(sampling.first_argmax(r, axis), jnp.argmax(r, axis))


def test_categorical_draws_what_jax_draws():
    fn = jax.jit(lambda k, l: (sampling.categorical(k, l), jax.random.categorical(k, l)))
    vm = jax.jit(lambda ks, l: (jax.vmap(sampling.categorical)(ks, l), jax.vmap(jax.random.categorical)(ks, l)))
    for s in range(4):
        k = jax.random.PRNGKey(s)
        logits = jax.random.normal(k, (64, 113))
        logits = jnp.where(jax.random.uniform(jax.random.fold_in(k, 1), logits.shape) < 0.4, -jnp.inf, logits)
        a, b = fn(k, logits)
        assert np.array_equal(a, b)
        a, b = vm(jax.random.split(k, 64), logits)
        assert np.array_equal(a, b)
