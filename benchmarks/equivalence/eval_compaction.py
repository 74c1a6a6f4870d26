"""Compacted evaluation episodes against full-batch ones on a finished run (issue #18).

    python -m benchmarks.equivalence.eval_compaction RUN_DIR [--compact-min M ...] [--protocol P] [--out FILE]

Loads the adapted memory of ``RUN_DIR`` (a run of ``python -m experiments.run`` whose adaptation rounds
are all checkpointed) and plays the frozen evaluation of the base controller (empty memory), then of
MoEC (the adapted memory), once per ``compact_min`` (0 = the full batch first, then each ``M``:
``--set adapt.compact_min=M``), all in one process on the same keys.  The base episode of each setting
compiles its scans (the full batch's and one per smaller batch size) and is timed with them
(``first_s``); MoEC's episode is the steady-state time (``steady_s``).  Records the batch sizes, the
world-step rows each MoEC episode stepped against the rows that were live, and whether every result equals
the full batch's (``summarise``'s dict, judge verdicts included).  Prints one JSON line (machine and
versions included); ``--out`` appends it.
"""
from __future__ import annotations

import argparse
import time

from moec_jax.infra.io import git_commit
from benchmarks.common import emit, machine_info
from moec_jax.infra import checks


def main(argv=None) -> dict:
    from experiments import run
    from experiments.rundir import load_adapted_run  # imports the pipeline: only once a run is asked for
    from moec_jax import adapt
    from moec_jax.adapt import compaction
    from moec_jax.adapt.evaluation import summarise
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", help="a run directory with its adaptation checkpoints (adapt/round_*)")
    ap.add_argument("--compact-min", type=int, nargs="+", default=[16, 64],
                    help="smallest batch sizes to try (each >= the run's adapt.max_routes; default 16 64)")
    ap.add_argument("--protocol", default="held_out", choices=adapt.PROTOCOLS)
    ap.add_argument("--out", default=None, help="append the JSON line to this file")
    a = ap.parse_args(argv)
    checks.outputs(ap, files={"--out": a.out})

    def check(cfg):
        bad = [m for m in a.compact_min if m < cfg.adapt.max_routes]
        return bad and f"--compact-min {bad} must each be >= the run's adapt.max_routes={cfg.adapt.max_routes}"

    cfg, worlds, pipe, st = load_adapted_run(ap, a.run_dir, check)
    key = adapt.protocol_key(a.protocol, cfg.seed)
    worlds = run.protocol_worlds(cfg, worlds)[a.protocol]

    def evaluate(memory, name, cm):  # evaluate_frozen, keeping the episode's batch sizes
        n_before = len(pipe.attribution)
        t0 = time.perf_counter()
        res = pipe.episode(key, worlds, memory, stage=name, compact_min=cm)
        wall = time.perf_counter() - t0
        out = summarise(res, worlds, cfg.trials, pipe.attribution.sources(n_before), "rule")
        return out, res.rows, wall

    rows, ref = [], {}
    for cm in [0, *a.compact_min]:
        base, _, first_s = evaluate(pipe.empty_memory(), "base", cm)
        moec, batches, steady_s = evaluate(st.memory, "moec", cm)
        if cm == 0:
            ref = {"base": base, "moec": moec}
        rows.append({"compact_min": cm, "batch_sizes": list(compaction.batch_sizes(worlds.n, cm)),
                     "chunk_batches": batches, "first_s": round(first_s, 2), "steady_s": round(steady_s, 2),
                     "rows_stepped": int(sum(batches)) * cfg.adapt.chunk, "rows_live": int(sum(moec["world_steps"])),
                     "equal": base == ref["base"] and moec == ref["moec"],
                     "base_successes": sum(base["world_success"]), "moec_successes": sum(moec["world_success"])})
    full = rows[0]["steady_s"]
    for r in rows:
        r["speedup_vs_full"] = round(full / r["steady_s"], 3)
    out = {"bench": "eval_compaction", "run_dir": str(a.run_dir), "worlds": int(worlds.n), "protocol": a.protocol,
           "chunk": cfg.adapt.chunk, "settings": rows, "equal": all(r["equal"] for r in rows),
           "commit": git_commit(), **machine_info()}
    emit(out, a.out)
    return out


if __name__ == "__main__":
    main()
