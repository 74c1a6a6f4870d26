"""Shared helpers for benchmarks: machine/version record, timing, JSON lines."""
from __future__ import annotations

import json
import os
import platform
import sys
import time

import jax
import numpy as np

from moec_jax.infra import prng


def machine_info() -> dict:
    """The machine and package versions a benchmark ran on (recorded beside every timing)."""
    import importlib.metadata as md

    def ver(p):
        try:
            return md.version(p)
        except md.PackageNotFoundError:
            return None

    from moec_jax.infra.io import cpu_kind, cpu_model
    cpu = cpu_model()
    try:
        load = os.getloadavg()  # 1, 5, 15 minutes: was anything else running?
    except OSError:
        load = None
    return {
        "platform": platform.platform(), "cpu": cpu, "cpu_kind": cpu_kind(), "cpu_count": os.cpu_count(),
        "load_average": load,
        "jax_backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
        "python": sys.version.split()[0],
        "versions": {p: ver(p) for p in ("jax", "jaxlib", "flax", "optax", "brax", "numpy", "craftax")},
        "threefry": "unrolled" if prng.is_unrolled() else "rolled",  # moec_jax.infra.prng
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


def timed_side_by_side(calls: dict, repeats: int = 3) -> dict:
    """Several calls timed in turn, for ratios that a drifting machine moves less.

    calls: ``{name: (fn, args)}``.  Each is called once (compile), then ``repeats`` rounds call every one
    once, the order reversed every other round (A B, B A, ...), so a machine that slows down or speeds up
    during the run touches all of them within a round.  -> ``{name: (first-call seconds incl. compile,
    [steady seconds of each round], last output)}``."""
    out, times, first = {}, {k: [] for k in calls}, {}
    for k, (fn, args) in calls.items():
        t0 = time.perf_counter()
        out[k] = jax.block_until_ready(fn(*args))
        first[k] = time.perf_counter() - t0
    names = list(calls)
    for r in range(repeats):
        for k in (names if r % 2 == 0 else names[::-1]):
            fn, args = calls[k]
            t0 = time.perf_counter()
            out[k] = jax.block_until_ready(fn(*args))
            times[k].append(time.perf_counter() - t0)
    return {k: (first[k], times[k], out[k]) for k in names}


def emit(row: dict, path: str | None = None) -> None:
    line = json.dumps(row, sort_keys=True)
    print(line, flush=True)
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")
