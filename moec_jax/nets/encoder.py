"""Context encoder f_enc: a 16-frame clip -> a 512-d unit vector (App. A.2, Eq. 19).

MoEC keys its expert memory by ``z = f_v(X_t) / ||f_v(X_t)||`` of MineCLIP's video
branch over the last 16 RGB frames (App. A.2).  MineCLIP's weights cannot be
fetched here, so this module has our own MineCLIP-like pair, trained the same way
(contrastive video-text pretraining, ``experiments.build.pretrain_encoder``) and then
frozen:

* ``"clip"`` -- :class:`VideoEncoder`: frames normalised with CLIP statistics
  (App. A.2), a small per-frame patch net (4x4 patches, 2x2 merging), learned temporal position embeddings,
  one transformer block over ``[CLS] + 16`` frame tokens; the [CLS] output is
  projected to ``D = 512`` and L2-normalised (Eq. 19).  :class:`TextEncoder` is the
  text branch (embedding bag of caption tokens + MLP -> 512, normalised), used only
  for training.  :func:`clip_loss` is CLIP's symmetric InfoNCE with a learnable
  temperature; soft targets mix identical captions and same-context captions.
* ``"symbolic"`` -- a cheap, training-free alternative for fast tests and ablations:
  the clip's mean symbolic features (``context_data.symbolic_features``), centred by
  a fitted mean, through a fixed Gaussian random projection to 512, normalised.

Both return ``[..., EMBED_DIM]`` f32 unit vectors.  Pure functions; the caller jits.
"""
from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from moec_jax.core.memory import l2_normalize
from moec_jax.nets import context_data
from moec_jax.nets.clips import CLIP_LEN

ENCODERS = ("clip", "symbolic")
EMBED_DIM = 512  # D of MineCLIP (App. A.2 / A.3)
CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], np.float32)  # CLIP image statistics
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], np.float32)


@dataclass(frozen=True)
class EncoderConfig:
    """Static shape settings of the encoders (stored in the checkpoint card)."""

    name: str = "clip"
    embed_dim: int = EMBED_DIM
    frame_height: int = 32
    frame_width: int = 32
    width: int = 128  # token width of the temporal transformer
    heads: int = 4
    text_width: int = 128

    def __post_init__(self):
        if self.name not in ENCODERS:
            raise ValueError(f"EncoderConfig.name={self.name!r}; allowed one of {ENCODERS}")
        for f in ("embed_dim", "frame_height", "frame_width", "width", "heads", "text_width"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"EncoderConfig.{f}={v!r} must be a positive int")
        if self.frame_height % 8 or self.frame_width % 8:
            raise ValueError(f"EncoderConfig frame size {self.frame_height}x{self.frame_width} must be a multiple of 8")
        if self.width % self.heads:
            raise ValueError(f"EncoderConfig.width={self.width} must be divisible by heads={self.heads}")


# The encoder normalises with eps 1e-8 (what the shipped encoder was trained and every committed run was made
# with); the memory's keys with 1e-12.  One function (core.memory.l2_normalize), two documented epsilons:
# they differ only for embeddings of norm below 1e-8, which a trained encoder does not produce.
ENCODER_EPS = 1e-8


def _patchify(x: jax.Array, p: int) -> jax.Array:
    """``[N, H, W, C] -> [N, H/p, W/p, p*p*C]`` non-overlapping patches."""
    n, h, w, c = x.shape
    if h % p or w % p:
        raise ValueError(f"frame size {h}x{w} must be divisible by {p}")
    x = x.reshape(n, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(n, h // p, w // p, p * p * c)


class VideoEncoder(nn.Module):
    """``[..., 16, H, W, 3]`` uint8 clip -> ``[..., embed_dim]`` f32 unit vector (Eq. 19)."""

    cfg: EncoderConfig

    @nn.compact
    def __call__(self, clip: jax.Array) -> jax.Array:
        c = self.cfg
        lead = clip.shape[:-4]
        x = (clip.astype(jnp.float32) / 255.0 - CLIP_MEAN) / CLIP_STD
        x = x.reshape((-1,) + clip.shape[-3:])
        # Per-frame net as matmuls (faster than convs on CPU): 4x4 patches -> 32,
        # then 2x2 patch merging -> 64, then the whole map -> width.
        x = nn.gelu(nn.Dense(32)(_patchify(x, 4)))
        x = nn.gelu(nn.Dense(64)(_patchify(x, 2)))
        x = nn.Dense(c.width)(x.reshape(x.shape[0], -1))
        x = x.reshape((-1, CLIP_LEN, c.width))
        pos = self.param("pos_embed", nn.initializers.normal(0.02), (CLIP_LEN, c.width))
        cls = self.param("cls", nn.initializers.normal(0.02), (c.width,))
        tok = jnp.concatenate([jnp.broadcast_to(cls, (x.shape[0], 1, c.width)), x + pos], axis=1)
        h = nn.LayerNorm()(tok)
        tok = tok + nn.MultiHeadDotProductAttention(num_heads=c.heads)(h, h)
        h = nn.LayerNorm()(tok)
        tok = tok + nn.Dense(c.width)(nn.gelu(nn.Dense(2 * c.width)(h)))
        z = nn.Dense(c.embed_dim)(nn.LayerNorm()(tok[:, 0]))
        return l2_normalize(z, ENCODER_EPS).reshape(lead + (c.embed_dim,))


class TextEncoder(nn.Module):
    """``[..., L]`` i32 caption tokens (0 = pad) -> ``[..., embed_dim]`` f32 unit vector."""

    cfg: EncoderConfig

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        c = self.cfg
        e = nn.Embed(context_data.VOCAB_SIZE, c.text_width)(tokens)
        mask = (tokens > 0)[..., None].astype(jnp.float32)
        bag = (e * mask).sum(-2) / jnp.maximum(mask.sum(-2), 1.0)
        h = nn.gelu(nn.Dense(2 * c.text_width)(nn.LayerNorm()(bag)))
        return l2_normalize(nn.Dense(c.embed_dim)(h), ENCODER_EPS)


def init_clip_model(key: jax.Array, cfg: EncoderConfig) -> dict:
    """Parameters ``{"video", "text", "logit_scale"}`` of the video-text pair."""
    kv, kt = jax.random.split(key)
    clip = jnp.zeros((1, CLIP_LEN, cfg.frame_height, cfg.frame_width, 3), jnp.uint8)
    tokens = jnp.zeros((1, context_data.CAPTION_LEN), jnp.int32)
    return {"video": VideoEncoder(cfg).init(kv, clip)["params"],
            "text": TextEncoder(cfg).init(kt, tokens)["params"],
            "logit_scale": jnp.asarray(np.log(1 / 0.07), jnp.float32)}  # CLIP's initial temperature


def encode_video(params: dict, clip: jax.Array, cfg: EncoderConfig) -> jax.Array:
    """f_enc of the ``"clip"`` encoder: ``[..., 16, H, W, 3]`` uint8 -> ``[..., D]`` unit f32."""
    return VideoEncoder(cfg).apply({"params": params["video"]}, clip)


def encode_text(params: dict, tokens: jax.Array, cfg: EncoderConfig) -> jax.Array:
    """``[..., CAPTION_LEN]`` i32 -> ``[..., D]`` unit f32."""
    return TextEncoder(cfg).apply({"params": params["text"]}, tokens)


def clip_loss(params: dict, clips: jax.Array, tokens: jax.Array, cfg: EncoderConfig, context_weight: float = 0.5):
    """Symmetric InfoNCE (CLIP) over a batch: ``clips [B, 16, H, W, 3]`` uint8,
    ``tokens [B, L]`` i32 -> (scalar loss, metrics).

    Soft targets: weight ``1 - context_weight`` on the captions identical to the
    row's, ``context_weight`` on the captions whose context head (the first four
    tokens: biome, depth band, light, subgoal) matches.  With ``context_weight = 0``
    this is CLIP's loss (plus identical captions counted as positives); the context
    term keeps clips of one context together instead of pushing every clip apart,
    which is what the memory keys need (Eq. 21-23)."""
    v = encode_video(params, clips, cfg)
    t = encode_text(params, tokens, cfg)
    scale = jnp.exp(jnp.clip(params["logit_scale"], 0.0, np.log(100.0)))  # CLIP clips at 100
    logits = scale * v @ t.T
    same = (tokens[:, None, :] == tokens[None, :, :]).all(-1).astype(jnp.float32)
    head = context_data.CONTEXT_TOKENS
    ctx = (tokens[:, None, :head] == tokens[None, :, :head]).all(-1).astype(jnp.float32)
    norm = lambda m: m / m.sum(1, keepdims=True)
    targets = (1.0 - context_weight) * norm(same) + context_weight * norm(ctx)
    targets_t = (1.0 - context_weight) * norm(same.T) + context_weight * norm(ctx.T)
    loss = 0.5 * (optax.softmax_cross_entropy(logits, targets).mean()
                  + optax.softmax_cross_entropy(logits.T, targets_t).mean())
    acc = (same[jnp.arange(logits.shape[0]), jnp.argmax(logits, 1)] > 0).mean()
    return loss, {"loss": loss, "acc": acc, "temperature": 1.0 / scale}


# --------------------------------------------------------------------------- symbolic encoder
def init_symbolic(key: jax.Array, embed_dim: int = EMBED_DIM) -> dict:
    """``{"mean": [F] f32 zeros, "proj": [F, D] f32}`` Gaussian random projection."""
    f = context_data.NUM_SYMBOLIC_FEATURES
    proj = jax.random.normal(key, (f, embed_dim), jnp.float32) / np.sqrt(f)
    return {"mean": jnp.zeros((f,), jnp.float32), "proj": proj}


def fit_symbolic(params: dict, feats: jax.Array) -> dict:
    """Set the centring mean from a sample of clips ``feats [N, 16, F]``."""
    return {**params, "mean": jnp.asarray(feats, jnp.float32).mean((0, 1))}


def encode_symbolic(params: dict, feats: jax.Array) -> jax.Array:
    """f_enc of the ``"symbolic"`` encoder: ``[..., 16, F]`` f32 -> ``[..., D]`` unit f32."""
    return l2_normalize((feats.mean(-2) - params["mean"]) @ params["proj"], ENCODER_EPS)


def encode(name: str, params: dict, x: jax.Array, cfg: EncoderConfig | None = None) -> jax.Array:
    """Dispatch by encoder name: ``"clip"`` takes ``[..., 16, H, W, 3]`` uint8 frames,
    ``"symbolic"`` takes ``[..., 16, F]`` f32 features; both give ``[..., D]`` unit f32."""
    if name == "clip":
        return encode_video(params, x, cfg or EncoderConfig())
    if name == "symbolic":
        return encode_symbolic(params, x)
    raise ValueError(f"unknown encoder {name!r}; choose one of {ENCODERS}")


def num_params(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))
