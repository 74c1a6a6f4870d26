"""Backbone phi, subgoal embedding and the expert head (Sec. 3.1, 3.3, Eq. 11).

The paper's controller is a frozen STEVE-1 backbone with lightweight heads pi_k.
Here the backbone embeds VoxelCraft's *symbolic* observation (:class:`envs.types.Observation`):

* the egocentric window of block ids ``[wx, wy, wz]`` uint8 through ``nn.Embed(NUM_BLOCKS, block_embed)``,
  flattened (``wx * wy * wz * block_embed`` features; a 3D conv is not worth its cost on 2 CPU cores);
* the inventory as ``log1p`` counts ``[NUM_ITEMS]``; the equipped items ``[3]`` through an item embedding;
* the agent features ``[NUM_AGENT_FEATURES]``; a mob summary: per visible mob (kind embedding, egocentric
  offset / window radius, health) -> Dense -> relu, summed over the ``M`` slots (so the mob capacity is free);

concatenated -> Dense(torso) -> relu -> Dense(torso) -> relu = ``z_o`` ``[torso]``.  The subgoal row
``(verb, tag, count)`` embeds as ``z_g = [verb_embed ; tag_embed ; log(count)]`` ``[goal_dim]``; both
embeddings belong to the backbone (frozen with it; the paper conditions STEVE-1 on the subgoal text).

The head (the expert theta_k) owns Eq. 11's ``W_theta, b_theta``:
``s_t = z_o + W_theta z_g + b_theta``, then a policy MLP (masked logits ``[A]``) and a value MLP.

Parameters are plain pytrees ``{"backbone": ..., "head": ...}``; ``params["head"]`` can be stacked
along a leading expert axis (``stack_heads``) and gathered per world (``moec_jax.core.routing.gather_heads``),
then applied with :func:`apply_heads_per_world`.  Every function takes leading batch dims ``[...]``.
Nothing here is jitted.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from envs import actions, content, tasks
from envs.types import NUM_AGENT_FEATURES, Observation, StaticEnvParams
from moec_jax.core.routing import apply_grouped

PyTree = Any
MASKED_LOGIT = -1e9  # logit of an invalid action (softmax probability exactly 0 in float32)
PAPER_HEAD_MB = 71.8  # the paper's head size (Sec. 4 / App.), for the README comparison


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes (CPU-sized defaults; the paper's STEVE-1 backbone is far larger).

    block_embed: dims per block id; item_embed: dims per equipped item; mob_hidden: mob summary width;
    torso: ``z_o`` width e (Eq. 11); verb_embed / tag_embed: subgoal embedding parts
    (``goal_dim = verb_embed + tag_embed + 1``); head_hidden: policy and value MLP widths.
    """

    block_embed: int = 2  # 2 rather than 4: the first dense layer dominates full fine-tuning on CPU (see README)
    item_embed: int = 8
    mob_hidden: int = 32
    torso: int = 256
    verb_embed: int = 16
    tag_embed: int = 32
    head_hidden: int = 256
    num_actions: int = actions.NUM_ACTIONS

    def __post_init__(self):
        for name, v in asdict(self).items():
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"NetworkConfig.{name}={v!r} must be an int >= 1")

    @property
    def goal_dim(self) -> int:
        return self.verb_embed + self.tag_embed + 1


def subgoal_embedding(verb_table, tag_table, subgoal) -> jax.Array:
    """z_g ``[..., goal_dim]`` from subgoal rows ``[..., 3]`` i32 (verb, tag, count)."""
    subgoal = jnp.asarray(subgoal, jnp.int32)
    v = jnp.take(verb_table, subgoal[..., 0], axis=0)
    t = jnp.take(tag_table, subgoal[..., 1], axis=0)
    c = jnp.log(jnp.maximum(subgoal[..., 2], 1).astype(jnp.float32))[..., None]
    return jnp.concatenate([v, t, c], -1)


class Backbone(nn.Module):
    """phi: (Observation [...], subgoal [..., 3]) -> (z_o [..., torso] f32, z_g [..., goal_dim] f32)."""

    cfg: NetworkConfig
    window: tuple[int, int, int]  # (wx, wy, wz) of StaticEnvParams.window, for the mob offset scale

    @nn.compact
    def __call__(self, obs: Observation, subgoal: jax.Array):
        c = self.cfg
        blocks = obs.blocks.astype(jnp.int32)
        batch = blocks.shape[:-3]
        eb = nn.Embed(content.NUM_BLOCKS, c.block_embed, name="block_embed")(blocks).reshape(batch + (-1,))
        inv = jnp.log1p(jnp.maximum(obs.inventory, 0).astype(jnp.float32))
        items = nn.Embed(content.NUM_ITEMS, c.item_embed, name="item_embed")
        eq = items(obs.equipped.astype(jnp.int32)).reshape(batch + (-1,))
        kind = obs.mob_kind.astype(jnp.int32)
        scale = jnp.asarray([self.window[0] // 2, self.window[1] // 2, self.window[2] // 2], jnp.float32)
        mob_in = jnp.concatenate([
            nn.Embed(content.NUM_MOB_TYPES, 8, name="mob_embed")(kind),
            obs.mob_rel.astype(jnp.float32) / jnp.maximum(scale, 1.0),
            obs.mob_health.astype(jnp.float32)[..., None]], -1)
        mob = nn.relu(nn.Dense(c.mob_hidden, name="mob_dense")(mob_in))
        mob = jnp.sum(jnp.where((kind > 0)[..., None], mob, 0.0), axis=-2)
        x = jnp.concatenate([eb, inv, eq, obs.agent.astype(jnp.float32), mob], -1)
        x = nn.relu(nn.Dense(c.torso, name="torso_0")(x))
        z_o = nn.relu(nn.Dense(c.torso, name="torso_1")(x))
        verb = self.param("verb_embed", nn.initializers.normal(1.0), (len(tasks.VERBS), c.verb_embed))
        tag = self.param("tag_embed", nn.initializers.normal(1.0), (content.NUM_TAGS, c.tag_embed))
        return z_o, subgoal_embedding(verb, tag, subgoal)


class Head(nn.Module):
    """pi_k: (z_o [..., e], z_g [..., goal_dim], action_mask [..., A] bool) -> (logits [..., A], value [...]).

    Eq. 11: s_t = z_o + W_theta z_g + b_theta (``goal_proj``), then separate policy / value MLPs.
    Invalid actions get ``MASKED_LOGIT``.  Both output layers start near 0 (weights of std 0.01 / sqrt(fan_in)): a
    uniform policy over valid actions and V ~ 0, matching the sparse 0/1 completion reward (Eq. 13).
    """

    cfg: NetworkConfig

    @nn.compact
    def __call__(self, z_o, z_g, action_mask):
        c = self.cfg
        s = z_o + nn.Dense(c.torso, name="goal_proj")(z_g)  # Eq. 11
        small = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")  # std 0.01 / sqrt(fan_in)
        h = nn.relu(nn.Dense(c.head_hidden, name="pi_hidden")(s))
        logits = nn.Dense(c.num_actions, name="pi_out", kernel_init=small)(h)
        v = nn.relu(nn.Dense(c.head_hidden, name="v_hidden")(s))
        value = nn.Dense(1, name="v_out", kernel_init=small)(v)[..., 0]
        return jnp.where(action_mask, logits, MASKED_LOGIT), value


@dataclass(frozen=True)
class Policy:
    """Backbone + head bound to sizes and the observation window (hashable; a static jit arg).

    ``sp`` fixes the block window ``sp.window``; the backbone's first layer depends on it.
    """

    cfg: NetworkConfig = NetworkConfig()
    sp: StaticEnvParams = StaticEnvParams()

    @property
    def backbone(self) -> Backbone:
        return Backbone(self.cfg, self.sp.window)

    @property
    def head(self) -> Head:
        return Head(self.cfg)

    def dummy_obs(self, batch: tuple[int, ...] = ()) -> Observation:
        """Zero observation with the env's shapes and dtypes (leading dims ``batch``)."""
        m, b = self.sp.mob_capacity, batch
        return Observation(
            blocks=jnp.zeros(b + self.sp.window, jnp.uint8), mob_kind=jnp.zeros(b + (m,), jnp.int32),
            mob_rel=jnp.zeros(b + (m, 3), jnp.float32), mob_health=jnp.zeros(b + (m,), jnp.float32),
            inventory=jnp.zeros(b + (content.NUM_ITEMS,), jnp.int32), equipped=jnp.zeros(b + (3,), jnp.int32),
            agent=jnp.zeros(b + (NUM_AGENT_FEATURES,), jnp.float32),
            action_mask=jnp.ones(b + (self.cfg.num_actions,), bool))

    def init(self, key: jax.Array) -> dict:
        """``{"backbone": ..., "head": ...}`` fresh parameters (float32)."""
        kb, kh = jax.random.split(key)
        obs, g = self.dummy_obs(), jnp.asarray(tasks.SUBGOALS["log"])
        bb = self.backbone.init(kb, obs, g)["params"]
        z_o, z_g = self.backbone.apply({"params": bb}, obs, g)
        head = self.head.init(kh, z_o, z_g, obs.action_mask)["params"]
        return {"backbone": bb, "head": head}

    def init_head(self, key: jax.Array) -> PyTree:
        """A fresh head pytree (same structure as ``init(key)["head"]``)."""
        c = self.cfg
        return self.head.init(key, jnp.zeros((c.torso,)), jnp.zeros((c.goal_dim,)),
                              jnp.ones((c.num_actions,), bool))["params"]

    def features(self, backbone_params, obs: Observation, subgoal) -> tuple[jax.Array, jax.Array]:
        """(z_o [..., torso], z_g [..., goal_dim]) = phi(obs, g)."""
        return self.backbone.apply({"params": backbone_params}, obs, subgoal)

    def apply_head(self, head_params, z_o, z_g, action_mask) -> tuple[jax.Array, jax.Array]:
        """(masked logits [..., A], value [...]) of one head (shared over the batch)."""
        return self.head.apply({"params": head_params}, z_o, z_g, action_mask)

    def head_from_features(self, head_params, feats, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """``apply_head`` on ``feats = (z_o, z_g)`` with ``obs.action_mask`` (the PPO policy interface)."""
        return self.apply_head(head_params, feats[0], feats[1], obs.action_mask)

    def apply(self, params: dict, obs: Observation, subgoal) -> tuple[jax.Array, jax.Array]:
        """(masked logits [..., A] f32, value [...] f32) with one head for the whole batch."""
        z_o, z_g = self.features(params["backbone"], obs, subgoal)
        return self.apply_head(params["head"], z_o, z_g, obs.action_mask)

    def apply_heads_per_world(self, backbone_params, heads_b: PyTree, obs: Observation, subgoal):
        """World b uses its own head ``heads_b`` leaves ``[B, ...]`` (e.g. ``routing.gather_heads``).

        obs leaves ``[B, ...]``, subgoal ``[B, 3]`` -> (logits [B, A], value [B]).
        """
        z_o, z_g = self.features(backbone_params, obs, subgoal)
        return jax.vmap(self.apply_head)(heads_b, z_o, z_g, obs.action_mask)

    def apply_routed(self, backbone_params, heads_k: PyTree, base_head: PyTree, index, obs: Observation,
                     subgoal, tile: int = 8):
        """World b acts with memory head ``heads_k[index[b]]``, or the shared base head where ``index[b] < 0``.

        heads_k leaves ``[K, ...]``, index i32 ``[B]``, obs leaves ``[B, ...]``, subgoal ``[B, 3]`` ->
        (logits [B, A], value [B]).  Equal to ``apply_heads_per_world`` on the gathered heads, but
        the base head runs as one dense matmul and the memory heads through
        ``routing.apply_grouped`` (each head read once per tile of worlds, not once per world).
        """
        z_o, z_g = self.features(backbone_params, obs, subgoal)
        mask = obs.action_mask
        base = self.apply_head(base_head, z_o, z_g, mask)
        expert = apply_grouped(lambda h, x: self.apply_head(h, *x), heads_k, index, (z_o, z_g, mask), tile)
        use = index >= 0
        return (jnp.where(use[:, None], expert[0], base[0]), jnp.where(use, expert[1], base[1]))


def stack_heads(heads: list) -> PyTree:
    """K head pytrees -> one pytree whose leaves lead with the expert axis ``[K, ...]``."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *heads)


def param_report(params: dict) -> dict:
    """Parameter counts and bytes: ``{"backbone": {...}, "head": {...}, "total": {...}, "paper_head_mb"}``.

    ``head`` is per head (one expert); bytes use each leaf's dtype (float32 by default).
    """
    def count(tree):
        leaves = jax.tree.leaves(tree)
        n = int(sum(np.prod(np.shape(x)) for x in leaves))
        b = int(sum(np.prod(np.shape(x)) * np.dtype(x.dtype).itemsize for x in leaves))
        return {"params": n, "bytes": b, "mb": b / 1e6}

    return {"backbone": count(params["backbone"]), "head": count(params["head"]), "total": count(params),
            "paper_head_mb": PAPER_HEAD_MB}
