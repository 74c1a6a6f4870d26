"""A finished (or interrupted) MoEC run directory as a controller: its saved configuration, the
checkpoints it names and the expert memory of its latest adaptation round."""
from __future__ import annotations

from pathlib import Path

from experiments import config as cfg_lib, run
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


def load_adapted_run(ap, run_dir: str, check=None):
    """A finished MoEC run's (config, worlds, pipeline, adapted AdaptState), loaded from its checkpoints (the
    worlds of its adaptation; ``run.protocol_worlds(cfg, worlds)[p]`` are protocol ``p``'s);
    ``ap.error`` (an ``argparse`` parser's) names what is wrong with ``run_dir`` before any compile, and what
    ``check(cfg)`` returns (an error message, or None) about the run's config."""
    try:
        cfg = cfg_lib.load_run_config(run_dir)
    except ValueError as e:
        ap.error(str(e))
    if cfg.agent != "moec":
        ap.error(f"{run_dir!r} is a run of the {cfg.agent!r} agent: it has no memory to evaluate")
    problem = check(cfg) if check is not None else None
    if problem:
        ap.error(problem)
    last = adapt.latest_round(Path(run_dir) / "adapt")
    done = 0 if last is None else int(last.name.split("_")[-1])
    if done < cfg.adapt_rounds:
        ap.error(f"{run_dir!r} has {done} of {cfg.adapt_rounds} adaptation rounds checkpointed; finish it first "
                 f"(python -m experiments.run --resume {run_dir})")
    worlds = run.run_worlds(cfg)
    pipe = run.build_pipeline(cfg, worlds.n, log=lambda *_: None)
    st = run.run_adaptation(pipe, cfg, worlds, Path(run_dir) / "adapt", consolidate=cfg.adapt.consolidate,
                            monolithic="full_ft" in cfg.baselines, label="adapt", log=lambda *_: None)
    return cfg, worlds, pipe, st
