"""The shipped networks on disk: the base controller (backbone phi + base head) and the context
encoder, both in the one checkpoint format of :mod:`moec_jax.infra.checkpoint` (``manifest.json``
with every leaf's path / shape / dtype and the network's config, one orbax item per tree), with a
human-readable ``card.json`` (how it was made and what it measured) beside the manifest.

Loading checks structure, shapes and dtypes against a fresh abstract init *before* reading any
array and raises :class:`~moec_jax.infra.checkpoint.CheckpointError` naming the path.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.types import StaticEnvParams
from moec_jax.infra import checkpoint as ckpt
from moec_jax.nets.encoder import EncoderConfig, init_clip_model, init_symbolic
from moec_jax.nets.networks import NetworkConfig, Policy

# The shipped checkpoints are package data: found from the installed package, whatever the working
# directory, in an editable install and after ``pip install .`` alike.
SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints"
DEFAULT_BACKBONE = str(SHIPPED / "backbone")
DEFAULT_ENCODER = str(SHIPPED / "encoder")
CARD = "card.json"


def _write_card(path: Path, card: dict) -> None:
    tmp = path / (CARD + ".tmp")
    tmp.write_text(json.dumps(card, indent=1, sort_keys=True, default=float))
    os.replace(tmp, path / CARD)


def read_card(path: str | Path) -> dict:
    """The ``card.json`` beside a checkpoint ({} when there is none)."""
    p = Path(path) / CARD
    return json.loads(p.read_text()) if p.exists() else {}


# --------------------------------------------------------------------------- base controller
def save_pretrained(out: str | Path, params: dict, policy: Policy, run_state: dict, card: dict) -> Path:
    """Write the base controller's ``params {"backbone", "head"}`` with its network and world config."""
    config = {"kind": "backbone", "network": asdict(policy.cfg), "static_env_params": asdict(policy.sp)}
    path = ckpt.save_checkpoint(out, {"params": params}, run_state=run_state, config=config)
    _write_card(path, card)
    return path


def load_pretrained(path: str | Path = DEFAULT_BACKBONE) -> tuple[Policy, dict]:
    """(Policy, params {"backbone", "head"}) from a checkpoint written by :func:`save_pretrained`."""
    cfg = ckpt.load_manifest(path)["config"]
    if cfg.get("kind", "backbone") != "backbone":
        raise ckpt.CheckpointError(f"checkpoint {str(path)!r} holds a {cfg.get('kind')!r}, not a base controller")
    try:
        policy = Policy(NetworkConfig(**cfg["network"]), StaticEnvParams(**cfg["static_env_params"]))
    except (KeyError, TypeError) as e:
        raise ckpt.CheckpointError(f"checkpoint {str(path)!r}: config lacks a valid network / static_env_params "
                                   f"({e})") from e
    template = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    return policy, ckpt.restore_checkpoint(path, {"params": template})[0]["params"]


# --------------------------------------------------------------------------- context encoder
def encoder_template(cfg: EncoderConfig) -> dict:
    """Abstract ``{"clip", "symbolic"}`` encoder params of ``cfg`` (shapes and dtypes only)."""
    return jax.eval_shape(lambda k: {"clip": init_clip_model(k, cfg), "symbolic": init_symbolic(k, cfg.embed_dim)},
                          jax.random.PRNGKey(0))


def save_encoder(path: str | Path, params: dict, cfg: EncoderConfig, card: dict | None = None) -> Path:
    """Write the encoder's ``params {"clip", "symbolic"}`` with its config (and ``card.json``)."""
    path = ckpt.save_checkpoint(path, {"params": jax.tree.map(np.asarray, params)},
                                config={"kind": "encoder", "encoder": asdict(cfg)})
    _write_card(path, {"config": asdict(cfg), **(card or {})})
    return path


def load_encoder(path: str | Path = DEFAULT_ENCODER) -> tuple[dict, EncoderConfig, dict]:
    """-> (params, config, card) saved by :func:`save_encoder`."""
    path = Path(path)
    if not (path / ckpt.MANIFEST).exists():
        raise ckpt.CheckpointError(f"no encoder checkpoint at {str(path)!r} (missing {ckpt.MANIFEST}); "
                                   "train one with python -m experiments.build.pretrain_encoder")
    cfg_json = ckpt.load_manifest(path)["config"]
    if cfg_json.get("kind") != "encoder":
        raise ckpt.CheckpointError(f"checkpoint {str(path)!r} holds a {cfg_json.get('kind', 'backbone')!r}, "
                                   "not a context encoder")
    try:
        cfg = EncoderConfig(**cfg_json["encoder"])
    except (KeyError, TypeError) as e:
        raise ckpt.CheckpointError(f"checkpoint {str(path)!r}: no valid encoder config ({e})") from e
    params = ckpt.restore_checkpoint(path, {"params": encoder_template(cfg)})[0]["params"]
    return jax.tree.map(jnp.asarray, params), cfg, read_card(path)
