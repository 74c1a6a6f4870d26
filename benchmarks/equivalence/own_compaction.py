"""The own-context check with its decided copies compacted away, against the full batch (issue #17's time).

    python -m benchmarks.equivalence.own_compaction [--preset default] [--seed 0] [--compact-min 128 256] [--repeats 2] [--out FILE]

Builds the preset's pipeline, plays adaptation round 0's episode (the run's keys, an empty memory) and takes
its growth candidates as ``adapt.adapt_round`` does: up to ``max_new_experts`` real failure contexts C_fail
with their subgoals and budgets.  Then times ``Pipeline.own_contexts`` on them, the base head against a
perturbed copy of it (a stand-in for a trained head: the run's heads come out of PPO), with
``own_compact_min`` 0 (the full batch) and each ``--compact-min``, side by side in one process
(``benchmarks.common.timed_side_by_side``, after one untimed full-batch call that compiles the check's
programs, ``full_batch_first_call_s``: each setting's first call then compiles only its smaller batch sizes,
``first_s``, and the rounds alternate their order).  Records each setting's batch sizes, the world-step rows it stepped, and whether every outcome
equals the full batch's.  Prints one JSON line (machine and versions included); ``--out`` appends it.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import time

import numpy as np

from moec_jax.infra.io import git_commit
from benchmarks.common import emit, machine_info, timed_side_by_side


def main(argv=None) -> dict:
    from experiments import config as cfg_lib, run
    from moec_jax.infra import checks
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default", help=f"one of {list(cfg_lib.PRESETS)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compact-min", type=int, nargs="+", default=[128, 256],
                    help="smallest batch sizes to try (each >= 1; default 128 256)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=None, help="append the JSON line to this file")
    a = ap.parse_args(argv)
    checks.outputs(ap, files={"--out": a.out})
    try:
        cfg = cfg_lib.preset(a.preset)
        checks.seed(a.seed, "--seed")
    except ValueError as e:
        ap.error(str(e).strip('"'))
    if cfg.agent != "moec":
        ap.error(f"--preset {a.preset!r} runs the {cfg.agent!r} agent, which checks no experts")
    if a.repeats < 1 or any(m < 1 for m in a.compact_min):
        ap.error(f"--repeats {a.repeats} and --compact-min {a.compact_min} must be >= 1")

    import jax
    import jax.numpy as jnp
    from moec_jax import adapt
    from moec_jax.adapt import compaction
    from moec_jax.scripted.plans import row_text
    cfg = dataclasses.replace(cfg, seed=a.seed)
    worlds = run.run_worlds(cfg)
    pipe = run.build_pipeline(cfg, worlds.n)
    memory = pipe.empty_memory()
    res = pipe.episode(adapt.stream_key(cfg.seed, adapt.ADAPT_STREAM, 0), worlds, memory, stage="round 0")
    carry = res.carry
    _, _, chosen = adapt.growth_candidates(pipe, memory, carry)
    if not chosen:
        raise SystemExit(f"own_compaction: round 0 of preset {a.preset!r}, seed {a.seed} has no growth candidate")
    B = pipe.cfg.max_new_experts
    idx = np.asarray(chosen + [0] * (B - len(chosen)))  # the run's fixed B rows
    states = jax.tree.map(lambda x: x[idx], carry.fail_state)
    params = jax.tree.map(lambda x: x[np.asarray(carry.fail_world)[idx]], worlds.params)
    rows = np.asarray(carry.fail_row)[idx]
    base = pipe.base_params["head"]
    leaves, tree = jax.tree.flatten(base)
    other = tree.unflatten([x + 0.05 * jax.random.normal(jax.random.PRNGKey(11 + i), x.shape, x.dtype)
                            for i, x in enumerate(leaves)])
    heads = {h: jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), p) for h, p in (("base", base), ("expert", other))}
    keys = jnp.stack([adapt.stream_key(cfg.seed, adapt.OWN_STREAM, 0, j) for j in range(B)])
    budgets = pipe.own_budgets(states, rows, len(chosen))
    N = B * len(adapt.pipeline.OWN_SETS) * len(heads) * pipe.cfg.own_copies

    # Build (and compile) the full batch's pieces once, outside the timing: each setting's first call then
    # compiles only its smaller batch sizes.
    t0 = time.perf_counter()
    p0 = copy.copy(pipe)
    p0.cfg = dataclasses.replace(pipe.cfg, own_compact_min=0)
    p0.own_contexts(keys, heads, states, params, rows, len(chosen))
    build_s = time.perf_counter() - t0
    settings, batches = {}, {}
    for cm in [0, *a.compact_min]:
        p = copy.copy(p0)  # the same compiled pieces, another own_compact_min
        p.cfg = dataclasses.replace(pipe.cfg, own_compact_min=cm)
        seen = batches[cm] = []

        def call(p=p, seen=seen):
            step = p._own_step_b
            seen.clear()
            p._own_step_b = lambda hw, wk, *r: (seen.append(int(wk.shape[0])), step(hw, wk, *r))[1]
            try:
                return p.own_contexts(keys, heads, states, params, rows, len(chosen))
            finally:
                p._own_step_b = step
        settings[cm] = (call, ())
    timed = timed_side_by_side(settings, repeats=a.repeats)
    ref = timed[0][2]
    full = float(np.median(timed[0][1]))
    out_rows = []
    for cm, (first, steady, out) in timed.items():
        med = float(np.median(steady))
        out_rows.append({"own_compact_min": cm, "batch_sizes": list(compaction.batch_sizes(N, cm, multiple=16)),
                         "chunk_batches": batches[cm], "rows_stepped": int(sum(batches[cm])) * adapt.pipeline.OWN_CHUNK,
                         "first_s": round(first, 2), "steady_s": [round(x, 2) for x in steady], "median_s": round(med, 2),
                         "speedup_vs_full": round(full / med, 3), "equal": out == ref})
    successes = {s: {h: float(np.mean([o[s][h] for o in ref])) for h in heads} for s in adapt.pipeline.OWN_SETS}
    row = {"bench": "own_compaction", "preset": a.preset, "seed": a.seed, "contexts": len(chosen),
           "subgoals": [row_text(r) for r in rows[:len(chosen)]],
           "budgets": [int(b) for b in budgets[:len(chosen)]], "copies": N, "mean_success": successes,
           "full_batch_first_call_s": round(build_s, 2),
           "settings": out_rows, "equal": all(r["equal"] for r in out_rows), "commit": git_commit(),
           "machine": machine_info()}
    emit(row, a.out)
    return row


if __name__ == "__main__":
    main()
