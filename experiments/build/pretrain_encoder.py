"""Pretrain the context encoder (our MineCLIP, App. A.2) with CLIP's contrastive loss.

``python -m experiments.build.pretrain_encoder [--out moec_jax/checkpoints/encoder] [--steps N] [--clips N]
[--worlds N] [--batch N] [--lr LR] [--seed S] [--log-dir DIR]``

Data: ``--clips`` 16-frame clips from fresh worlds put into random contexts
(``moec_jax.nets.context_data``: 6 biomes, surface / underground / deep, day / night,
9 subgoals played by a scripted heuristic), ``--worlds`` at a time, captioned from
the true state.  Training: optax Adam on the symmetric InfoNCE loss
(``encoder.clip_loss``, soft targets: half identical captions, half same
context), random horizontal flips.  ``--log-dir``: ``encoder/loss``, ``encoder/acc``,
``encoder/temperature`` every 25 steps and ``encoder/generate_s`` / ``encoder/train_s`` as JSONL +
TensorBoard events (``moec_jax.infra.metrics``).  Output: ``<out>/params``
(orbax) with both the video encoder ("clip") and the symbolic encoder (its
centring mean fitted on the same data), and ``<out>/card.json`` (config, steps,
wall time, loss curve summary, data mix).  The encoder is then frozen.
"""
from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import render, tasks
from envs.types import BIOMES, StaticEnvParams
from moec_jax.nets.pretrained import DEFAULT_ENCODER
from moec_jax.infra import checks
from moec_jax.infra.io import Progress
from moec_jax.nets import context_data as cd, encoder as enc
from moec_jax.nets import pretrained
from moec_jax.infra.metrics import open_logger


def generate(n: int, seed: int, sp: StaticEnvParams, rp: render.RenderParams, worlds: int,
             desc: str = "clips", eps: float = 0.25, pad_prob: float = 0.15) -> dict[str, np.ndarray]:
    """``n`` context clips as host arrays (``frames [n,16,H,W,3]`` uint8, ``feats [n,16,F]``,
    ``tokens [n,L]``, ``context [n,4]``), generated ``worlds`` at a time in one jitted call."""
    params = tasks.task_params("wooden_pickaxe").replace(hostile_spawn_rate=jnp.float32(0.05))
    fn = jax.jit(lambda k, s: cd.context_batch(k, s, params, sp, rp, eps, pad_prob))
    key = jax.random.PRNGKey(seed)
    chunks = []
    n_batches = -(-n // worlds)
    with Progress(n_batches, desc) as bar:
        for i in range(n_batches):
            ks, kc = jax.random.split(jax.random.fold_in(key, i))
            spec = cd.sample_contexts(ks, worlds, sp)
            chunks.append(jax.tree.map(np.asarray, fn(kc, spec)))
            bar.update()
    return {k: np.concatenate([c[k] for c in chunks])[:n] for k in chunks[0]}


def data_mix(data: dict) -> dict:
    ctx = data["context"]
    return {
        "clips": int(ctx.shape[0]),
        "biome": {b: int((ctx[:, 0] == i).sum()) for i, b in enumerate(BIOMES)},
        "depth": {b: int((ctx[:, 1] == i).sum()) for i, b in enumerate(cd.DEPTH_BANDS)},
        "light": {b: int((ctx[:, 2] == i).sum()) for i, b in enumerate(cd.LIGHTS)},
        "subgoal": {b: int((ctx[:, 3] == i).sum()) for i, b in enumerate(cd.SUBGOALS)},
        "distinct_captions": int(len({tuple(t) for t in data["tokens"].tolist()})),
    }


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=DEFAULT_ENCODER)
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--clips", type=int, default=4096, help="training clips generated up front")
    ap.add_argument("--worlds", type=int, default=64, help="worlds generated per jitted call")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--context-weight", type=float, default=0.5,
                    help="share of the soft InfoNCE target on same-context captions (0 = plain CLIP)")
    ap.add_argument("--log-dir", default=None, help="write scalars as JSONL + TensorBoard events here")
    ap.add_argument("--size", type=int, default=32, choices=(16, 24, 32, 40, 48, 64), help="frame height = width")
    a = ap.parse_args(argv)
    # steps >= 2: the warmup-cosine schedule needs a decay after at least one warmup step.
    for name, lo in (("steps", 2), ("clips", 2), ("worlds", 1), ("batch", 2)):
        if getattr(a, name) < lo:
            ap.error(f"--{name}={getattr(a, name)} must be >= {lo}")
    try:
        checks.seed(a.seed)
        checks.writable_dir(a.out, "--out")
        if a.log_dir:
            checks.writable_dir(a.log_dir, "--log-dir")
    except ValueError as e:
        ap.error(str(e))
    if a.batch > a.clips:
        ap.error(f"--batch={a.batch} must be <= --clips={a.clips}")
    if not 0 <= a.context_weight <= 1:
        ap.error(f"--context-weight={a.context_weight} must be in [0, 1]")
    if not 0 < a.lr < 1:
        ap.error(f"--lr={a.lr} must be in (0, 1)")
    return a


def main(argv=None) -> int:
    a = parse(argv)
    with open_logger(a.log_dir) as metrics:
        return _main(a, argv, metrics)


def _main(a, argv, metrics) -> int:
    sp, rp = StaticEnvParams(), render.RenderParams(width=a.size, height=a.size)
    cfg = enc.EncoderConfig(frame_height=a.size, frame_width=a.size)
    t0 = time.time()
    data = generate(a.clips, a.seed, sp, rp, a.worlds, "generate clips")
    gen_s = time.time() - t0
    key = jax.random.PRNGKey(a.seed + 1)
    params = enc.init_clip_model(key, cfg)
    sched = optax.warmup_cosine_decay_schedule(0.0, a.lr, min(100, a.steps // 10 + 1), a.steps, a.lr * 0.05)
    opt = optax.adamw(sched, weight_decay=1e-4)
    opt_state = opt.init(params)

    @jax.jit
    def train_step(params, opt_state, clips, tokens, k):
        flip = jax.random.bernoulli(k, 0.5, (clips.shape[0],))
        clips = jnp.where(flip[:, None, None, None, None], clips[:, :, :, ::-1], clips)
        (_, m), g = jax.value_and_grad(enc.clip_loss, has_aux=True)(params, clips, tokens, cfg, a.context_weight)
        upd, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, m

    rng = np.random.default_rng(a.seed)
    curve = []
    t1 = time.time()
    with Progress(a.steps, "train encoder") as bar:
        for step in range(a.steps):
            idx = rng.choice(a.clips, a.batch, replace=False)
            params, opt_state, m = train_step(params, opt_state, jnp.asarray(data["frames"][idx]),
                                              jnp.asarray(data["tokens"][idx]), jax.random.PRNGKey(step))
            if step % 25 == 0 or step == a.steps - 1:
                m = {k: float(v) for k, v in m.items()}
                if not np.isfinite(m["loss"]):
                    print(f"\n[pretrain_encoder] non-finite loss at step {step}; stopping", file=sys.stderr)
                    return 1
                curve.append({"step": step, **m})
                metrics.scalars(step, m, prefix="encoder")
            bar.update()
    train_s = time.time() - t1
    metrics.scalars(a.steps, {"generate_s": gen_s, "train_s": train_s}, prefix="encoder")
    sym = enc.fit_symbolic(enc.init_symbolic(jax.random.PRNGKey(0), cfg.embed_dim), data["feats"])
    first, last = curve[0], curve[-1]
    tail = [c["loss"] for c in curve[-5:]]
    card = {
        "what": "context encoder f_enc (App. A.2): video branch of a CLIP-style video-text pair trained on "
                "VoxelCraft clips (MineCLIP substitute); 'symbolic' is the random-projection alternative",
        "command": "python -m experiments.build.pretrain_encoder " + " ".join(argv if argv is not None else sys.argv[1:]),
        "steps": a.steps, "batch": a.batch, "lr": a.lr, "seed": a.seed, "context_weight": a.context_weight,
        "render": {"width": rp.width, "height": rp.height, "fov": rp.fov, "pitch_deg": rp.pitch_deg,
                   "max_dist": rp.max_dist, "lamp_range": rp.lamp_range},
        "world": {"size": sp.size, "height": sp.height, "sea_level": sp.sea_level},
        "num_params": {"video": enc.num_params(params["video"]), "text": enc.num_params(params["text"])},
        "wall_s": {"generate": round(gen_s, 1), "train": round(train_s, 1)},
        "loss": {"first": first["loss"], "last": last["loss"], "last5_mean": float(np.mean(tail)),
                 "acc_first": first["acc"], "acc_last": last["acc"], "temperature_last": last["temperature"],
                 "curve": curve[:: max(1, len(curve) // 20)] + [last]},
        "data_mix": data_mix(data),
        "machine": {"backend": jax.default_backend(), "date": time.strftime("%Y-%m-%d %H:%M:%S")},
    }
    pretrained.save_encoder(a.out, {"clip": params, "symbolic": sym}, cfg, card)
    print(f"[pretrain_encoder] loss {first['loss']:.3f} -> {last['loss']:.3f} (acc {last['acc']:.2f}), "
          f"generate {gen_s:.0f}s, train {train_s:.0f}s -> {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
