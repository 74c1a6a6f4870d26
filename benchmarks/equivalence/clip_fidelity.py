"""How far routed clips (``clip_render="routed"``) are from clips rendered every step, in the encoder's space.

    python -m benchmarks.equivalence.clip_fidelity [--num-envs 64] [--steps 400] [--every 25] [--out FILE]

The controller (clip encoder, exact ``"every_step"`` clips, the shipped base controller, the default
preset's ten tasks cycled over ``--num-envs`` worlds) runs for ``--steps`` steps.  Every ``--every``
steps (``--every`` >= 16, so every clip holds 16 frames of the chunk), for every world live through it:

* ``exact``: f_enc of the clip the controller holds (16 frames rendered at their own steps);
* ``routed``: f_enc of the 16 frames rendered, as ``clip_render="routed"`` does at a routing decision,
  from the same 16 poses (agent cell, yaw, pitch, time, mobs) and the blocks of the last one.

It reports the cosine between the two (mean, 5th percentile, minimum), the same statistics for the
worlds whose blocks changed during the chunk (a superset of those where the two can differ), the cosine
between the exact embeddings of *different* worlds at the same check (the scale routing decisions
live on), and retrieval agreement: the fraction of routed embeddings whose nearest exact embedding
among the check's worlds is their own world's.  One JSON line (with machine and versions).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import emit, machine_info
from benchmarks.controller_throughput import make_memory, make_worlds
from moec_jax import adapt
from moec_jax.control import controller as C
from moec_jax.control import judge as judge_lib
from moec_jax.core.config import CALIBRATED_THRESHOLDS
from moec_jax.infra import checks
from moec_jax.infra.io import write_json
from moec_jax.nets import clips as clip_lib, encoder as enc_lib
from moec_jax.nets.pretrained import DEFAULT_BACKBONE, DEFAULT_ENCODER, load_encoder, load_pretrained


def measure(n: int, steps: int, every: int, experts: int, backbone: str, encoder_ckpt: str, seed: int = 0) -> dict:
    policy, params = load_pretrained(backbone)
    enc_params, enc_cfg, _ = load_encoder(encoder_ckpt)
    novel, merge = CALIBRATED_THRESHOLDS["clip"]
    pc = adapt.PipelineConfig(encoder="clip")
    pc = dataclasses.replace(pc, moec=pc.moec.replace(delta_novel=novel, delta_merge=merge))
    spec = adapt.controller_spec(policy, enc_cfg, pc)
    routed_spec = dataclasses.replace(spec, clip_render="routed")
    cp = C.ControllerParams(backbone=params["backbone"], base_head=params["head"], encoder=enc_params["clip"])
    worlds = make_worlds(n)
    memory = make_memory(spec, params["head"], experts, jax.random.PRNGKey(7))
    cb = judge_lib.JudgeCallback(judge_lib.make_judge("rule"), policy.sp)
    carry = jax.jit(lambda keys, p, plans, lens: C.init_carry(keys, p, plans, lens, spec, pc.moec.embed_dim))(
        jax.random.split(jax.random.PRNGKey(seed), n), worlds.params, worlds.plans, worlds.plan_lens)

    def chunk(key, c):  # ``every`` steps; poses of the states acted in, and the last one acted in
        def body(cs, k):
            c, _ = cs
            pose = jax.vmap(C.pose_row)(c.state)
            c2, tr = C.step(k, c, worlds.params, cp, memory, spec, cb)
            return (c2, c.state), (pose, tr["live"])
        (c, last), (poses, live) = jax.lax.scan(body, (c, c.state), jax.random.split(key, every))
        return c, last, poses, live

    def embed(c, last, poses):  # exact and routed embeddings of every world's current clip
        exact = enc_lib.encode("clip", cp.encoder, C.context_clip(c, spec), spec.enc_cfg)
        frames = jax.vmap(lambda s, ps, p: C.render_clip(s, ps, p, routed_spec))(last, poses, worlds.params)
        return exact, enc_lib.encode("clip", cp.encoder, frames, spec.enc_cfg)

    chunk, embed = jax.jit(chunk), jax.jit(embed)
    cos, cos_changed, cross, agree = [], [], [], []
    t0 = time.perf_counter()
    for i in range(-(-steps // every)):
        first_blocks = carry.state.blocks
        carry, last, poses, live = chunk(jax.random.fold_in(jax.random.PRNGKey(seed + 1), i), carry)
        p16 = jnp.swapaxes(poses[-clip_lib.CLIP_LEN:], 0, 1)  # [N, 16, F]: the poses of the clip's frames
        exact, routed = (np.asarray(x) for x in embed(carry, last, p16))
        alive = np.asarray(live).all(0)  # live through the whole chunk
        c = (exact * routed).sum(-1)
        # Worlds whose blocks changed during the chunk (a superset of those whose clip can differ).
        changed = np.asarray((first_blocks != last.blocks).reshape(n, -1).any(-1))
        cos += list(c[alive])
        cos_changed += list(c[alive & changed])
        sims = exact[alive] @ exact[alive].T
        cross += list(sims[~np.eye(int(alive.sum()), dtype=bool)])
        agree += list(np.argmax(routed[alive] @ exact[alive].T, -1) == np.arange(int(alive.sum())))

    def stats(x):
        x = np.asarray(x, np.float64)
        if x.size == 0:
            return {"n": 0}
        return {"n": int(x.size), "mean": float(x.mean()), "p05": float(np.percentile(x, 5)), "min": float(x.min())}

    return {"bench": "clip_fidelity", "num_envs": n, "steps": steps, "every": every,
            "cos_routed_vs_exact": stats(cos), "cos_routed_vs_exact_blocks_changed": stats(cos_changed),
            "cos_between_worlds": stats(cross), "retrieval_agreement": float(np.mean(agree)) if agree else None,
            "wall_s": time.perf_counter() - t0, "machine": machine_info(), "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--every", type=int, default=25, help="steps between checks (>= 16)")
    ap.add_argument("--experts", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backbone", default=DEFAULT_BACKBONE)
    ap.add_argument("--encoder-ckpt", default=DEFAULT_ENCODER)
    ap.add_argument("--out", default=None, help="write the JSON line to this file (default: print only)")
    a = ap.parse_args(argv)
    if a.num_envs < 2 or a.steps < a.every or a.every < clip_lib.CLIP_LEN or not 0 <= a.experts <= 256:
        ap.error(f"--num-envs must be >= 2, --every >= {clip_lib.CLIP_LEN}, --steps >= --every, --experts in [0, 256]")
    try:
        if a.out:
            checks.writable_file(a.out, "--out")
    except ValueError as e:
        ap.error(str(e))
    row = measure(a.num_envs, a.steps, a.every, a.experts, a.backbone, a.encoder_ckpt, a.seed)
    row["command"] = "python -m benchmarks.equivalence.clip_fidelity " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    emit(row)
    if a.out:
        write_json(a.out, row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
