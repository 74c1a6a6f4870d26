"""Clip buffer: the last 16 frames of a world, for the context encoder (App. A.2).

A clip is ``[CLIP_LEN, *frame_shape]`` with the newest frame last; for the RGB
encoder a frame is ``[H, W, 3]`` uint8 (``envs.render.render``), for the
symbolic encoder a ``[F]`` f32 feature row (``moec_jax.nets.features.symbolic_features``).
At episode start the clip is padded by repeating the earliest frame (App. A.2:
"shorter clips at episode start are padded by repeating the earliest frame").

All functions are pure and shape-generic over leading batch axes: a batch of
worlds keeps ``[B, CLIP_LEN, *frame_shape]`` in the controller's scan carry, and
:func:`clip_push_reset` re-pads the worlds whose episode just started.  The
buffer shifts so that the stored order is always oldest-to-newest (what the encoder reads).
The controller keeps its worlds' clips in a ring instead (:func:`ring_push`, :func:`ring_clip`): one frame
written per world and step, the order restored only for the worlds it routes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

CLIP_LEN = 16  # frames per context clip (App. A.2, MineCLIP's 16-frame video input)


def _time_axis(clip: jax.Array, frame_ndim: int) -> int:
    axis = clip.ndim - 1 - frame_ndim
    if axis < 0 or clip.shape[axis] != CLIP_LEN:
        raise ValueError(f"clip of shape {clip.shape} is not [..., {CLIP_LEN}, *frame] with a "
                         f"{frame_ndim}-d frame")
    return axis


def clip_init(frame: jax.Array, frame_ndim: int = 3) -> jax.Array:
    """A clip holding ``frame`` 16 times: ``[..., *F] -> [..., CLIP_LEN, *F]``.

    ``frame_ndim`` is the rank of one frame (3 for an ``[H, W, 3]`` image, 1 for a
    symbolic ``[F]`` row); leading axes beyond it are batch axes.
    """
    axis = frame.ndim - frame_ndim
    if axis < 0:
        raise ValueError(f"frame of shape {frame.shape} has rank < frame_ndim={frame_ndim}")
    return jnp.repeat(jnp.expand_dims(frame, axis), CLIP_LEN, axis=axis)


def clip_push(clip: jax.Array, frame: jax.Array, frame_ndim: int = 3) -> jax.Array:
    """Drop the oldest frame and append ``frame`` as the newest (same shape and dtype).

    ``clip [..., CLIP_LEN, *F]``, ``frame [..., *F]``.
    """
    axis = _time_axis(clip, frame_ndim)
    tail = jax.lax.slice_in_dim(clip, 1, CLIP_LEN, axis=axis)
    return jnp.concatenate([tail, jnp.expand_dims(frame.astype(clip.dtype), axis)], axis=axis)


def clip_push_reset(clip: jax.Array, frame: jax.Array, reset: jax.Array, frame_ndim: int = 3) -> jax.Array:
    """Push ``frame``, or re-pad with it where ``reset`` (an episode starts).

    ``clip [..., CLIP_LEN, *F]``, ``frame [..., *F]``, ``reset`` bool of the batch
    shape ``[...]`` (a scalar when unbatched).  Where ``reset`` the result is
    ``clip_init(frame)``: the new episode's first frame repeated, so no frame of the
    previous episode leaks into the new context.
    """
    axis = _time_axis(clip, frame_ndim)
    pushed = clip_push(clip, frame, frame_ndim)
    fresh = clip_init(frame.astype(clip.dtype), frame_ndim)
    reset = jnp.asarray(reset, bool)
    if reset.shape != clip.shape[:axis]:
        raise ValueError(f"reset of shape {reset.shape} must match the batch shape {clip.shape[:axis]}")
    r = reset.reshape(reset.shape + (1,) * (clip.ndim - axis))
    return jnp.where(r, fresh, pushed)


# ---- The controller's ring of frames.  A shift copies the whole clip every step (``N x 16`` frames), which at
# 1024 worlds costs more than the frames are worth; the ring writes one frame per world and puts the clip in
# order only for the few worlds it routes.  Frames may be pytrees (leaves ``[N, *F]``).

def ring_init(frames):
    """``(ring, at)``: every world's ring holds its frame 16 times (App. A.2's padding at episode start);
    ``frames`` leaves ``[N, *F]`` -> ring leaves ``[N, CLIP_LEN, *F]``, ``at [N]`` i32 the slot the next frame
    goes to (the oldest frame's slot)."""
    ring = jax.tree.map(lambda f: clip_init(f, f.ndim - 1), frames)
    n = jax.tree.leaves(frames)[0].shape[0]
    return ring, jnp.zeros((n,), jnp.int32)


def ring_push(ring, at: jax.Array, frames):
    """Write each world's newest frame (leaves ``[N, *F]``) over its oldest: ``(ring, (at + 1) % CLIP_LEN)``."""
    rows = jnp.arange(at.shape[0])
    ring = jax.tree.map(lambda r, f: r.at[rows, at].set(f.astype(r.dtype)), ring, frames)
    return ring, (at + 1) % CLIP_LEN


def ring_clip(ring, at: jax.Array):
    """The clips of ring rows (leaves ``[..., CLIP_LEN, *F]``, ``at [...]`` i32, any leading batch shape) in the
    order the encoder reads, oldest frame first: frame t is ring slot ``(at + t) % CLIP_LEN``."""
    at = jnp.asarray(at, jnp.int32)
    idx = (at[..., None] + jnp.arange(CLIP_LEN, dtype=jnp.int32)) % CLIP_LEN  # [..., 16]

    def order(r):
        ix = idx.reshape(idx.shape + (1,) * (r.ndim - idx.ndim))
        return jnp.take_along_axis(r, ix, axis=idx.ndim - 1)

    return jax.tree.map(order, ring)
