"""Per-step symbolic features of an observation: the input of the ``symbolic`` context encoder
(a cheap stand-in for rendered clips, App. A.2) and of the controller's context clip."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import content
from envs.types import AGENT_FEATURES

_AGENT_IDX = np.array([AGENT_FEATURES.index(n) for n in
                       ("height", "depth_below_surface", "light", "is_day", "in_water", "in_lava")], np.int32)
NUM_SYMBOLIC_FEATURES = content.NUM_BLOCKS + content.NUM_MOB_TYPES + len(_AGENT_IDX)


def symbolic_features(obs) -> jax.Array:
    """``[NUM_SYMBOLIC_FEATURES]`` f32 per-step features for the symbolic encoder:
    sqrt block-type fractions of the window, mob kinds present, and the agent's
    height, depth below the surface, light, is_day, in_water, in_lava."""
    blocks = obs.blocks.reshape(-1).astype(jnp.int32)
    hist = jnp.zeros((content.NUM_BLOCKS,), jnp.float32).at[blocks].add(1.0) / blocks.shape[0]
    mobs = jnp.zeros((content.NUM_MOB_TYPES,), jnp.float32).at[obs.mob_kind].max(1.0).at[0].set(0.0)
    agent = obs.agent[jnp.asarray(_AGENT_IDX)]
    return jnp.concatenate([jnp.sqrt(hist), mobs, agent])
