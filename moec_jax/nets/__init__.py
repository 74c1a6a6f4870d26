"""Networks: the policy (frozen backbone phi + action heads, Eq. 11), the context encoder f_enc
(App. A.2) with its clip buffer and symbolic features, the encoder's training data, and the
shipped checkpoints of both (:mod:`moec_jax.nets.pretrained`).

    from moec_jax.nets import load_pretrained, load_encoder
    policy, params = load_pretrained()          # the shipped base controller
    enc_params, enc_cfg, card = load_encoder()  # the shipped context encoder

Importing it loads nothing: a name is imported on first use.
"""
from __future__ import annotations

from moec_jax.infra.lazy import attach

_LAZY = {
    "CLIP_LEN": "moec_jax.nets.clips",
    "clip_init": "moec_jax.nets.clips",
    "clip_push": "moec_jax.nets.clips",
    "clip_push_reset": "moec_jax.nets.clips",
    "EMBED_DIM": "moec_jax.nets.encoder",
    "ENCODERS": "moec_jax.nets.encoder",
    "EncoderConfig": "moec_jax.nets.encoder",
    "encode": "moec_jax.nets.encoder",
    "encode_symbolic": "moec_jax.nets.encoder",
    "encode_text": "moec_jax.nets.encoder",
    "encode_video": "moec_jax.nets.encoder",
    "init_clip_model": "moec_jax.nets.encoder",
    "init_symbolic": "moec_jax.nets.encoder",
    "NUM_SYMBOLIC_FEATURES": "moec_jax.nets.features",
    "symbolic_features": "moec_jax.nets.features",
    "SymbolicFrame": "moec_jax.nets.features",
    "symbolic_frame": "moec_jax.nets.features",
    "frame_features": "moec_jax.nets.features",
    "Backbone": "moec_jax.nets.networks",
    "Head": "moec_jax.nets.networks",
    "NetworkConfig": "moec_jax.nets.networks",
    "Policy": "moec_jax.nets.networks",
    "param_report": "moec_jax.nets.networks",
    "stack_heads": "moec_jax.nets.networks",
    "DEFAULT_BACKBONE": "moec_jax.nets.pretrained",
    "DEFAULT_ENCODER": "moec_jax.nets.pretrained",
    "load_encoder": "moec_jax.nets.pretrained",
    "load_pretrained": "moec_jax.nets.pretrained",
    "read_card": "moec_jax.nets.pretrained",
    "save_encoder": "moec_jax.nets.pretrained",
    "save_pretrained": "moec_jax.nets.pretrained",
}
_MODULES = ('clips', 'context_data', 'encoder', 'features', 'networks', 'pretrained')


__getattr__, __dir__, __all__ = attach(__name__, _LAZY, _MODULES)
