"""Renderer and context-encoder throughput (issue #6).

Run: ``python -m benchmarks.render_throughput [--worlds 64] [--size 32] [--repeats 5] [--ckpt moec_jax/checkpoints/encoder]``

* ``render``: ``envs.render.render`` vmapped over ``--worlds`` worlds, jitted
  (compile excluded, median of repeats): frames per second.
* ``clip_push``: pushing those frames into the worlds' 16-frame clip buffers.
* ``encode_clip`` / ``encode_symbolic``: the two context encoders on a batch of
  ``--worlds`` clips: clips per second (the shipped checkpoint if present, else a
  fresh init of the same shapes -- the cost does not depend on the weights).

One JSON line per measurement (``benchmarks.common.emit``), all rows also written to
``benchmarks/results/render_throughput.json``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.common import emit, machine_info, timed
from envs import env as env_lib, render, tasks
from envs.types import StaticEnvParams
from moec_jax.nets.pretrained import DEFAULT_ENCODER
from moec_jax.infra.io import write_json
from moec_jax.nets import clips as clip_lib, context_data as cd, encoder as enc
from moec_jax.nets import pretrained
from moec_jax.infra import prng

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--size", type=int, default=32, choices=(16, 24, 32, 40, 48, 64, 96, 128))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--ckpt", default=DEFAULT_ENCODER)
    ap.add_argument("--out", default=None,
                    help=f"write the JSON here (e.g. {os.path.join(RESULTS, 'render_throughput.json')}); default: print only")
    a = ap.parse_args(argv)
    if not 1 <= a.worlds <= 4096:
        ap.error(f"--worlds={a.worlds} must be in [1, 4096]")
    if not 1 <= a.repeats <= 100:
        ap.error(f"--repeats={a.repeats} must be in [1, 100]")
    from moec_jax.infra import checks, checkpoint as ckpt
    try:
        if a.out:
            checks.writable_file(a.out, "--out")
        kind = ckpt.load_manifest(a.ckpt).get("config", {}).get("kind", "backbone")
    except ValueError as e:
        ap.error(str(e))
    if kind != "encoder":
        ap.error(f"--ckpt {a.ckpt!r} holds a {kind} checkpoint, not a context encoder")
    return a


def main(argv=None) -> int:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    a = parse(argv)
    n = a.worlds
    sp = StaticEnvParams()
    rp = render.RenderParams(width=a.size, height=a.size)
    params = tasks.task_params("wooden_pickaxe")
    states, _ = jax.jit(jax.vmap(lambda k: env_lib.reset(k, params, sp)))(jax.random.split(jax.random.PRNGKey(0), n))
    rows = []
    base = {"bench": "render_throughput", "worlds": n, "size": a.size, "date": time.strftime("%Y-%m-%d %H:%M:%S")}

    f_render = jax.jit(jax.vmap(lambda s: render.render(s, params, sp, rp)))
    first, med, frames = timed(f_render, states, repeats=a.repeats)
    rows.append({**base, "what": "render", "compile_s": round(first - med, 3), "batch_ms": round(1e3 * med, 3),
                 "frames_per_s": round(n / med, 1)})

    clip = clip_lib.clip_init(frames)
    f_push = jax.jit(lambda c, f, r: clip_lib.clip_push_reset(c, f, r))
    reset = jnp.zeros((n,), bool)
    first, med, _ = timed(f_push, clip, frames, reset, repeats=a.repeats)
    rows.append({**base, "what": "clip_push", "compile_s": round(first - med, 3), "batch_ms": round(1e3 * med, 3),
                 "frames_per_s": round(n / med, 1)})

    if (Path(a.ckpt) / "card.json").exists():
        eparams, ecfg, _ = pretrained.load_encoder(a.ckpt)
        source = a.ckpt
    else:
        ecfg = enc.EncoderConfig(frame_height=a.size, frame_width=a.size)
        eparams = {"clip": enc.init_clip_model(jax.random.PRNGKey(0), ecfg),
                   "symbolic": enc.init_symbolic(jax.random.PRNGKey(0))}
        source = "fresh init"
    if (ecfg.frame_height, ecfg.frame_width) == (a.size, a.size):
        f_enc = jax.jit(lambda p, x: enc.encode("clip", p, x, ecfg))
        first, med, z = timed(f_enc, eparams["clip"], clip, repeats=a.repeats)
        rows.append({**base, "what": "encode_clip", "params": source, "compile_s": round(first - med, 3),
                     "batch_ms": round(1e3 * med, 3), "clips_per_s": round(n / med, 1)})
    feats = jnp.zeros((n, clip_lib.CLIP_LEN, cd.NUM_SYMBOLIC_FEATURES), jnp.float32)
    f_sym = jax.jit(lambda p, x: enc.encode("symbolic", p, x))
    first, med, _ = timed(f_sym, eparams["symbolic"], feats, repeats=a.repeats)
    rows.append({**base, "what": "encode_symbolic", "params": source, "compile_s": round(first - med, 3),
                 "batch_ms": round(1e3 * med, 3), "clips_per_s": round(n / med, 1)})
    for r in rows:
        emit(r)
    if a.out:
        write_json(a.out, {"machine": machine_info(), "command": "python -m benchmarks.render_throughput " + " ".join(
            argv if argv is not None else sys.argv[1:]), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
