"""Batched evaluation variants against separate ones on a finished run (issue #18).

    python -m benchmarks.equivalence.eval_batching RUN_DIR [--copies V] [--out FILE]

Loads the adapted memory of ``RUN_DIR`` (a run of ``python -m experiments.run`` whose adaptation
rounds are all checkpointed) and plays every evaluation variant that differs from MoEC only in its
memory mask (the base controller, MoEC, the ``groups`` / ``memory_size`` ablations, per protocol) twice
in one process: one ``evaluate_frozen`` per variant, then ``evaluate_variants`` with up to ``V`` variants
as copies of one episode (what ``--set eval_copies=V`` runs).  Records whether every batched result
equals its separate one (all fields), and the wall times: each path's first call compiles its
controller scan (the batched one has ``V x`` the worlds, a program of its own), the later calls are
steady state.  Prints one JSON line (machine and versions included); ``--out`` appends it.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from moec_jax.infra.io import git_commit
from benchmarks.common import emit, machine_info
from moec_jax.infra import checks


def main(argv=None) -> dict:
    from experiments import run
    from experiments.rundir import load_adapted_run  # imports the pipeline: only once a run is asked for
    from moec_jax import adapt
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", help="a run directory with its adaptation checkpoints (adapt/round_*)")
    ap.add_argument("--copies", type=int, default=8, help="most variants per batched episode (default 8)")
    ap.add_argument("--out", default=None, help="append the JSON line to this file")
    a = ap.parse_args(argv)
    checks.outputs(ap, files={"--out": a.out})
    if a.copies < 2:
        ap.error(f"--copies {a.copies} must be >= 2 (1 is the separate path)")
    cfg, worlds, pipe, st = load_adapted_run(ap, a.run_dir)
    todo = [(n, h) for n, h in run.variants(cfg, st) if adapt.is_maskable(h)]
    protocols = list(dict.fromkeys(adapt.protocol_of(h, cfg.protocol) for _, h in todo))
    worlds_of = run.protocol_worlds(cfg, worlds)
    separate, batched, sep_s, bat_s = {}, {}, [], []
    for p in protocols:
        group = [(n, h) for n, h in todo if adapt.protocol_of(h, cfg.protocol) == p]
        key = adapt.protocol_key(p, cfg.seed)
        for name, how in group:
            memory = pipe.empty_memory() if how["memory"] == "empty" else adapt.restrict_memory(
                st.memory, adapt.variant_mask(how, st.memory, cfg.seed))
            t0 = time.perf_counter()
            separate[name] = adapt.evaluate_frozen(pipe, worlds_of[p], cfg.trials, memory, cfg.seed, desc=name, key=key)
            sep_s.append((1, time.perf_counter() - t0))
    for p in protocols:
        group = [(n, h) for n, h in todo if adapt.protocol_of(h, cfg.protocol) == p]
        key = adapt.protocol_key(p, cfg.seed)
        for i in range(0, len(group), a.copies):
            part = group[i:i + a.copies]
            names = [n for n, _ in part]
            masks = np.stack([adapt.variant_mask(h, st.memory, cfg.seed) for _, h in part])
            t0 = time.perf_counter()
            res = adapt.evaluate_variants(pipe, worlds_of[p], cfg.trials, st.memory, masks, cfg.seed, names, key=key)
            bat_s.append((len(part), time.perf_counter() - t0))
            for n, r in zip(names, res):
                r.pop("experts_live")
                batched[n] = r
    unequal = [n for n in separate if separate[n] != batched[n]]
    worlds_differ = {n: int(sum(x != y for x, y in zip(separate[n]["world_success"], batched[n]["world_success"])))
                     for n in unequal}

    def steady(calls):  # seconds per variant after each path's first (compiling) call
        rest = calls[1:]
        return sum(s for _, s in rest) / sum(v for v, _ in rest) if rest else None

    row = {"bench": "eval_batching", "run_dir": str(a.run_dir), "worlds": int(worlds.n), "copies": a.copies,
           "variants": [n for n, _ in todo], "equal": not unequal, "unequal": unequal, "worlds_differ": worlds_differ,
           "separate_s": [round(s, 2) for _, s in sep_s], "batched_s": [round(s, 2) for _, s in bat_s],
           "batched_variants": [v for v, _ in bat_s],
           "separate_total_s": round(sum(s for _, s in sep_s), 2), "batched_total_s": round(sum(s for _, s in bat_s), 2),
           "separate_steady_s_per_variant": steady(sep_s), "batched_steady_s_per_variant": steady(bat_s),
           "commit": git_commit(), **machine_info()}
    emit(row, a.out)
    return row


if __name__ == "__main__":
    main()
