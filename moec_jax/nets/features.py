"""Per-step symbolic features of an observation: the input of the ``symbolic`` context encoder
(a cheap stand-in for rendered clips, App. A.2) and of the controller's context clip.

The controller keeps each step's :class:`SymbolicFrame` (what the features are computed from: the window's
block ids, the mob kinds and six agent features) in its clip and computes :func:`frame_features` only for the
worlds it routes: the block histogram is a scatter of every window cell, which at 1024 worlds cost about a
tenth of a controller step when it was made for every world on every step."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import content
from envs.types import AGENT_FEATURES

_AGENT_IDX = np.array([AGENT_FEATURES.index(n) for n in
                       ("height", "depth_below_surface", "light", "is_day", "in_water", "in_lava")], np.int32)
NUM_SYMBOLIC_FEATURES = content.NUM_BLOCKS + content.NUM_MOB_TYPES + len(_AGENT_IDX)


@struct.dataclass
class SymbolicFrame:
    """What :func:`frame_features` reads of one observation: blocks ``[W]`` uint8 the window's block ids
    (flattened, ``W = wx * wy * wz``), mob_kind ``[M]`` uint8, agent ``[6]`` f32 (height, depth below the
    surface, light, is_day, in_water, in_lava).  Leading batch axes allowed."""

    blocks: jax.Array
    mob_kind: jax.Array
    agent: jax.Array


def symbolic_frame(obs) -> SymbolicFrame:
    """The :class:`SymbolicFrame` of one (unbatched) observation."""
    return SymbolicFrame(blocks=obs.blocks.reshape(-1).astype(jnp.uint8), mob_kind=obs.mob_kind.astype(jnp.uint8),
                         agent=obs.agent[jnp.asarray(_AGENT_IDX)].astype(jnp.float32))


def frame_features(frame: SymbolicFrame) -> jax.Array:
    """``[NUM_SYMBOLIC_FEATURES]`` f32 of one (unbatched) frame: sqrt block-type fractions of the window,
    mob kinds present, and the six agent features."""
    blocks = frame.blocks.astype(jnp.int32)
    hist = jnp.zeros((content.NUM_BLOCKS,), jnp.float32).at[blocks].add(1.0) / blocks.shape[0]
    mobs = jnp.zeros((content.NUM_MOB_TYPES,), jnp.float32).at[frame.mob_kind.astype(jnp.int32)].max(1.0).at[0].set(0.0)
    return jnp.concatenate([jnp.sqrt(hist), mobs, frame.agent])


def symbolic_features(obs) -> jax.Array:
    """``[NUM_SYMBOLIC_FEATURES]`` f32 per-step features for the symbolic encoder:
    sqrt block-type fractions of the window, mob kinds present, and the agent's
    height, depth below the surface, light, is_day, in_water, in_lava."""
    return frame_features(symbolic_frame(obs))
