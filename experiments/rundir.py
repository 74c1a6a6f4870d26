"""A finished (or interrupted) MoEC run directory as a controller: its saved configuration, the
checkpoints it names and the expert memory of its latest adaptation round."""
from __future__ import annotations

from pathlib import Path

from experiments import config as cfg_lib
from moec_jax import adapt
from moec_jax.control import controller as C
from moec_jax.core import memory as mem_lib
from moec_jax.infra import checkpoint as ckpt
from moec_jax.nets.pretrained import load_encoder, load_pretrained


def load_run_controller(run_dir: str | Path):
    """(ControllerSpec, ControllerParams, ExpertMemory) of a MoEC run directory: its saved config,
    the checkpoints it names and the memory of its latest adaptation round (e.g. for
    ``python -m experiments.watch runs/<name>``)."""
    cfg = cfg_lib.load_run_config(run_dir)
    last = adapt.latest_round(Path(run_dir) / "adapt")
    if last is None:
        raise ckpt.CheckpointError(f"{str(run_dir)!r}: no finished adaptation round under adapt/")
    policy, params = load_pretrained(cfg.backbone)
    enc_params, enc_cfg, _ = load_encoder(cfg.encoder_ckpt)
    pc = cfg.pipeline_config()
    m = pc.moec
    template = mem_lib.create_memory(m.capacity, params["head"], m.embed_dim, m.history_len)
    memory = adapt.load_round_memory(last, template)
    cp = C.ControllerParams(backbone=params["backbone"], base_head=params["head"], encoder=enc_params[cfg.encoder])
    return adapt.controller_spec(policy, enc_cfg, pc), cp, memory
