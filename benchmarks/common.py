"""Shared helpers for benchmarks: machine/version record, timing, JSON lines."""
from __future__ import annotations

import json
import os
import platform
import sys
import time

import jax
import numpy as np


def machine_info() -> dict:
    import importlib.metadata as md

    def ver(p):
        try:
            return md.version(p)
        except md.PackageNotFoundError:
            return None

    from moec_jax.infra.io import cpu_model
    cpu = cpu_model()
    return {
        "platform": platform.platform(), "cpu": cpu, "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
        "python": sys.version.split()[0],
        "versions": {p: ver(p) for p in ("jax", "jaxlib", "flax", "optax", "brax", "numpy", "craftax")},
    }


def timed(fn, *args, repeats: int = 3):
    """(first-call seconds incl. compile, median steady-state seconds, last output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times)), out


def emit(row: dict, path: str | None = None) -> None:
    line = json.dumps(row, sort_keys=True)
    print(line, flush=True)
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")


def load_adapted_run(ap, run_dir: str, check=None):
    """A finished MoEC run's (config, worlds, pipeline, adapted AdaptState), loaded from its checkpoints;
    ``ap.error`` (an ``argparse`` parser's) names what is wrong with ``run_dir`` before any compile, and what
    ``check(cfg)`` returns (an error message, or None) about the run's config."""
    from pathlib import Path

    from experiments import config as cfg_lib, run
    from moec_jax import adapt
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
    worlds = adapt.make_worlds(cfg.task_names(), cfg.trials, cfg.step_limit_short, cfg.step_limit_long)
    pipe = run.build_pipeline(cfg, worlds.n, log=lambda *_: None)
    st = run.run_adaptation(pipe, cfg, worlds, Path(run_dir) / "adapt", consolidate=cfg.adapt.consolidate,
                            monolithic="full_ft" in cfg.baselines, label="adapt", log=lambda *_: None)
    return cfg, worlds, pipe, st
