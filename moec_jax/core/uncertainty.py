"""Per-expert uncertainty sigma_k and rolling success from FIFO episode history.

Each expert keeps a ring buffer of its last N episodic returns and successes
(App. A.1, N = 20). ``count[k]`` is the number of episodes ever pushed, so
the history length is n_k = min(count_k, N) and, because a ring buffer is
filled from slot 0 and overwrites the oldest entry, the valid samples are
always buffer positions ``[0, n_k)``. Statistics use only those samples (no
padding, App. A.1).
"""

from __future__ import annotations

import jax.numpy as jnp


def history_mask(count: jnp.ndarray, history_len: int) -> jnp.ndarray:
    """Which ring-buffer entries hold a recorded episode.

    Args:
      count: int32[K] episodes ever pushed per expert.
      history_len: N, the buffer length (static).
    Returns:
      bool[K, N]; entry [k, i] is True iff i < min(count_k, N).
    """
    n = jnp.minimum(count, history_len)
    return jnp.arange(history_len)[None, :] < n[:, None]


def return_moments(returns: jnp.ndarray, count: jnp.ndarray):
    """Sample mean and biased variance of recent returns (Eq. 16).

    R_bar_k = 1/n_k sum_i R_k^(i),  v_k = 1/n_k sum_i (R_k^(i) - R_bar_k)^2.

    Args:
      returns: float32[K, N] ring buffer of returns.
      count: int32[K] episodes ever pushed.
    Returns:
      (mean float32[K], var float32[K], n int32[K]); mean = var = 0 where n_k = 0.
    """
    mask = history_mask(count, returns.shape[-1])
    n = mask.sum(-1)
    denom = jnp.maximum(n, 1).astype(returns.dtype)
    mean = jnp.where(mask, returns, 0.0).sum(-1) / denom
    var = jnp.where(mask, (returns - mean[:, None]) ** 2, 0.0).sum(-1) / denom
    return mean, var, n


def uncertainty(
    returns: jnp.ndarray,
    count: jnp.ndarray,
    eps: float = 1e-6,
    default: float = 1.0,
    zero_mean: str = "half_count",
) -> jnp.ndarray:
    """Normalised return uncertainty sigma_k (Eq. 17), also u_k of Eq. 5.

    sigma_k = (sqrt(v_k) + eps) / (R_bar_k + eps), and ``default`` (1.0,
    "default high uncertainty", App. A.1) for experts with no recorded episode.

    **Deviation (``zero_mean="half_count"``, the default).**  With the 0/1 indicator returns of
    Eq. 13, Eq. 17 gives an expert whose n_k recorded episodes all failed sigma = eps / eps = 1,
    lower than an expert at 1 success in 20 (sqrt(19) = 4.36): the router would prefer an expert
    that never succeeded.  For Bernoulli returns sigma = sqrt((1 - p) / p) decreases in p; only
    p = 0 breaks it.  So an all-zero history (R_bar_k <= eps) is scored as half a success in n_k
    episodes (the usual continuity correction): p = 1 / (2 n_k), v = p (1 - p), which gives
    sigma = sqrt(2 n_k - 1) (6.24 at n_k = 20, 1.0 at n_k = 1), above any history with a success.
    ``zero_mean="paper"`` keeps Eq. 17 literally.

    Eq. 17 assumes non-negative returns, which holds for the sparse indicator
    rewards of Eq. 13; with a negative mean return sigma_k is negative (or
    unbounded near R_bar = -eps). That is left as the equation says; the
    router clamps sigma only where it divides by it (Eq. 18).

    Args:
      returns: float32[K, N] ring buffer of returns.
      count: int32[K] episodes ever pushed.
      zero_mean: "half_count" | "paper" (static).
    Returns:
      float32[K].
    """
    if zero_mean not in ("half_count", "paper"):
        raise ValueError(f"zero_mean={zero_mean!r} must be 'half_count' or 'paper'")
    mean, var, n = return_moments(returns, count)
    if zero_mean == "half_count":
        zero = (mean <= eps) & (n > 0)
        p = 1.0 / (2.0 * jnp.maximum(n, 1).astype(returns.dtype))
        mean = jnp.where(zero, p, mean)
        var = jnp.where(zero, p * (1.0 - p), var)
    sigma = (jnp.sqrt(var) + eps) / (mean + eps)
    return jnp.where(n > 0, sigma, jnp.asarray(default, returns.dtype))


def rolling_success(successes: jnp.ndarray, count: jnp.ndarray) -> jnp.ndarray:
    """Rolling success rate s_hat_k over the last n_k = min(count_k, N) episodes.

    Used by the merge gate (Eq. 14 / Eq. 23: window W_s, taken equal to the
    FIFO length N since the paper gives no separate value) and by eviction.

    Args:
      successes: float32[K, N] ring buffer of 0/1 outcomes.
      count: int32[K] episodes ever pushed.
    Returns:
      float32[K]; 0.0 for experts without history.
    """
    mask = history_mask(count, successes.shape[-1])
    n = jnp.maximum(mask.sum(-1), 1).astype(successes.dtype)
    return jnp.where(mask, successes, 0.0).sum(-1) / n
