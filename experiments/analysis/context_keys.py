"""Can the context key tell a target context from the source?  ``python -m experiments.analysis.context_keys``

    python -m experiments.analysis.context_keys [--contexts taiga mountains night ...] [--source source]
        [--tasks wooden_pickaxe ...] [--worlds 64] [--encoder symbolic] [--seed 0] [--out FILE.json]

MoEC routes by the cosine between a world's context key z = f_enc(clip) (Eq. 4) and the experts' keys, so an
expert grown in a target context can only be told apart from the base's source worlds if z differs there.
For each context, ``--worlds`` fresh worlds of the tasks (task-major, as a run lays them out) are reset and
the key of their first routing decision is taken as the controller takes it: the clip at reset holds the
first observation 16 times (``moec_jax.nets.clips.clip_init``), encoded by the shipped encoder.  Per target
context against the source:

* ``accuracy``: leave-one-out nearest-centroid accuracy over the pooled worlds of the two (each world's key
  against the centroid of its own context without it and the other context's centroid; 0.5 is chance);
* ``cos_within`` / ``cos_across``: the mean cosine of a target key to the target centroid and to the
  source centroid (routing sees the gap between them);
* ``separates``: accuracy of at least 0.9, the rule the context-shift split uses.

Only the symbolic encoder (the default preset's) is measured here: it reads the block fractions of the
local window, the mobs present, height, depth, light and day/night, so a change the first window cannot
see (ores underground, ``scarce_ores``) cannot separate.  Writes ``--out`` (JSON) and prints a table.
"""
from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

from envs import env as env_lib
from envs import tasks as task_lib
from envs.contexts import get_context
from moec_jax.infra import checks
from moec_jax.infra.io import cpu_model, git_commit, write_json

DEFAULT_TARGETS = ("taiga", "mountains", "night", "hostile_night", "night_taiga", "night_mountains", "scarce_ores")
DEFAULT_TASKS = ("wooden_pickaxe", "stone_pickaxe", "furnace", "cooked_beef", "cooked_mutton", "wheat_seeds",
                 "oak_log", "dirt")
KEY_STREAM = 31
SEPARATES = 0.9


def reset_keys(contexts, tasks, worlds: int, seed: int, sp, enc_params) -> dict[str, np.ndarray]:
    """context -> ``[worlds, D]`` f32 keys of the first routing decision in fresh worlds of that context."""
    from moec_jax.adapt import make_worlds
    from moec_jax.nets import encoder as enc_lib, features
    from moec_jax.nets.clips import clip_init

    per_task = -(-worlds // len(tasks))

    @jax.jit
    def keys_of(keys, params):
        def one(k, p):
            _, ts = env_lib.reset(k, p, sp)
            return enc_lib.encode_symbolic(enc_params, clip_init(features.symbolic_features(ts.observation), 1))
        return jax.vmap(one)(keys, params)

    out = {}
    for i, c in enumerate(contexts):
        w = make_worlds(tasks, per_task, task_lib.SHORT_STEPS, task_lib.LONG_STEPS, contexts=[c])
        keys = jax.random.split(jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), KEY_STREAM), i), w.n)
        out[c] = np.asarray(keys_of(keys, w.params))[:worlds]
    return out


def separation(target: np.ndarray, source: np.ndarray) -> dict:
    """Leave-one-out nearest-centroid accuracy of target vs source keys and the cosine gap (module docstring)."""
    def unit(x):
        return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)

    z = np.concatenate([target, source])
    label = np.r_[np.ones(len(target), bool), np.zeros(len(source), bool)]
    sums = {True: target.sum(0), False: source.sum(0)}
    counts = {True: len(target), False: len(source)}
    correct = []
    for x, y in zip(z, label):
        own = unit((sums[y] - x) / (counts[y] - 1))
        other = unit(sums[not y] / counts[not y])
        correct.append(float(x @ own) > float(x @ other))
    ct, cs = unit(target.mean(0)), unit(source.mean(0))
    acc = float(np.mean(correct))
    return {"accuracy": acc, "cos_within": float((target @ ct).mean()), "cos_across": float((target @ cs).mean()),
            "cos_source_within": float((source @ cs).mean()), "centroid_cos": float(ct @ cs),
            "separates": acc >= SEPARATES}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--contexts", nargs="+", default=list(DEFAULT_TARGETS), metavar="CONTEXT")
    ap.add_argument("--source", default="source", metavar="CONTEXT")
    ap.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    ap.add_argument("--worlds", type=int, default=64, help="worlds per context")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--encoder-ckpt", default=None, help="context encoder (default: the shipped one)")
    ap.add_argument("--out", default="benchmarks/results/shift/context_keys.json")
    a = ap.parse_args(argv)
    try:
        for c in [*a.contexts, a.source]:
            get_context(c)
        for t in a.tasks:
            task_lib.get_task(t)
        if not 4 <= a.worlds <= 4096:
            raise ValueError(f"--worlds={a.worlds} must be in [4, 4096]")
        checks.seed(a.seed)
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    checks.outputs(ap, files={"--out": (a.out, ".json")})
    from moec_jax.nets.pretrained import DEFAULT_BACKBONE, DEFAULT_ENCODER, load_encoder, load_pretrained
    t0 = time.perf_counter()
    policy, _ = load_pretrained(DEFAULT_BACKBONE)
    enc_params, _, _ = load_encoder(a.encoder_ckpt or DEFAULT_ENCODER)
    z = reset_keys([a.source, *[c for c in a.contexts if c != a.source]], a.tasks, a.worlds, a.seed, policy.sp,
                   enc_params["symbolic"])
    rows = {c: separation(z[c], z[a.source]) for c in a.contexts if c != a.source}
    res = {"source": a.source, "contexts": rows, "encoder": "symbolic", "tasks": list(a.tasks), "worlds": a.worlds,
           "rule": f"a target separates when the leave-one-out nearest-centroid accuracy is >= {SEPARATES}",
           "meta": {"command": "python -m experiments.analysis.context_keys " + " ".join(
               sys.argv[1:] if argv is None else argv), "commit": git_commit(), "machine": cpu_model(),
               "date": time.strftime("%Y-%m-%d %H:%M"), "seed": a.seed, "wall_s": time.perf_counter() - t0}}
    write_json(a.out, res)
    print(f"| context vs `{a.source}` | accuracy | cos to own centroid | cos to source centroid | separates |")
    print("|---|---:|---:|---:|---|")
    for c, r in rows.items():
        print(f"| `{c}` | {r['accuracy']:.3f} | {r['cos_within']:.3f} | {r['cos_across']:.3f} | "
              f"{'yes' if r['separates'] else 'no'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
