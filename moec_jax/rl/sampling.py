"""Action choice from logits: ``argmax`` and ``jax.random.categorical`` with the same results, faster on the CPU.

``jnp.argmax`` lowers to a reduce that carries (value, index) pairs; XLA's CPU backend runs that variadic reduce
element by element, several times slower than two plain reduces.  :func:`first_argmax` takes the maximum, then
the smallest index holding it: the index ``argmax`` returns (its first maximum; its first NaN where a row has one).
:func:`categorical` is ``jax.random.categorical``'s Gumbel-max (``argmax(gumbel(key, shape) + logits)``, the same
noise, the same sum) through :func:`first_argmax`, so it draws the same actions bitwise (tested against JAX).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def first_argmax(x: jax.Array, axis: int = -1) -> jax.Array:
    """i32 index of the first maximum of ``x`` along ``axis``, as ``jnp.argmax``: a row of ``-inf`` gives 0, a row
    with a NaN its first NaN.  ``x [..., A, ...]`` -> ``[...]`` with ``axis`` removed."""
    axis = axis % x.ndim
    n = x.shape[axis]
    top = jnp.max(x, axis=axis, keepdims=True)  # NaN where the row has one
    hit = (x == top) | (jnp.isnan(x) & jnp.isnan(top))
    iota = jax.lax.broadcasted_iota(jnp.int32, x.shape, axis)
    return jnp.min(jnp.where(hit, iota, n), axis=axis)


def categorical(key: jax.Array, logits: jax.Array, axis: int = -1) -> jax.Array:
    """One i32 sample per row of ``logits`` (``[..., A]`` along ``axis``): ``jax.random.categorical(key, logits,
    axis)`` exactly (Gumbel-max with the same noise), its argmax taken by :func:`first_argmax`."""
    noise = jax.random.gumbel(key, logits.shape, logits.dtype)
    return first_argmax(noise + logits, axis)
