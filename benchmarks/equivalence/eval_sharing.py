"""How many of a run's evaluations are another variant's episode (issue #18), from its committed results.

    python -m benchmarks.equivalence.eval_sharing RUN_DIR... [--preset paper] [--out FILE]

Frozen routing reads only the live memory slots, so two maskable variants (``moec_jax.adapt.is_maskable``:
the base controller, MoEC, Table 2's expert groups, Fig. 3's memory sizes) with the same live slots under one
protocol play one episode, and ``moec_jax.adapt.same_episodes`` lets the later one copy the earlier one's
result.  For every finished run given (its ``results.json`` and ``config.json``; no checkpoints needed) this
rebuilds the adapted memory's live slots and subgoal tags from ``adaptation.memory`` and reports: the variants
the run evaluated that ``same_episodes`` pairs with an earlier one, whether the run's own results of each pair
are equal world for world (they were played separately when the run was made), and the evaluation wall time
those copies would have saved.  ``--preset NAME`` also lists which of that preset's variants the same memory
would share.  Prints one JSON line per run (and the machine); ``--out`` writes all of them as one JSON file.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from benchmarks.common import emit, machine_info


def live_slots(memory_summary: dict) -> SimpleNamespace:
    """``adaptation.memory`` of a ``results.json`` ({tag: [{"slot": k, ...}]}) -> an object with ``valid``
    bool ``[K]`` and ``g`` int ``[K]`` (subgoal tag ids), all that ``moec_jax.adapt.variant_mask`` reads."""
    from envs import content
    slots = [(e["slot"], tag) for tag, rows in memory_summary.items() for e in rows]
    k = 1 + max((s for s, _ in slots), default=-1)
    valid, g = np.zeros(k, bool), np.zeros(k, np.int32)
    for s, tag in slots:
        valid[s], g[s] = True, content.tag_id(tag)
    return SimpleNamespace(valid=valid, g=g)


def shared(cfg, memory) -> dict[str, str]:
    from experiments import run
    from moec_jax import adapt
    todo = sorted(run.variants(cfg, None), key=lambda nh: not adapt.is_plain(nh[1], "all"))  # run_evaluations' order
    return adapt.same_episodes(todo, memory, cfg.seed, lambda how: adapt.protocol_of(how, cfg.protocol))


def one_run(run_dir: Path, res: dict, preset: str | None) -> dict:
    """The row of one finished run (``res``: its ``results.json``)."""
    from experiments import config as cfg_lib
    cfg = cfg_lib.load_run_config(run_dir)
    memory = live_slots(res["adaptation"]["memory"])
    ev = res["evaluations"]
    same = {n: src for n, src in shared(cfg, memory).items() if n in ev and src in ev}
    wall = {n: float(ev[n].get("wall_s", 0.0)) for n in ev}
    row = {"run": str(run_dir), "experts": int(memory.valid.sum()), "evaluations": len(ev), "shared": same,
           "equal_world_for_world": {n: ev[n]["world_success"] == ev[src]["world_success"]
                                     and ev[n]["world_steps"] == ev[src]["world_steps"] for n, src in same.items()},
           "eval_wall_s": round(sum(wall.values()), 1), "saved_wall_s": round(sum(wall[n] for n in same), 1)}
    if preset:
        from experiments import run
        p = dataclasses.replace(cfg_lib.preset(preset), seed=cfg.seed)  # Fig. 3's subsample follows the seed
        row["preset"] = {"name": preset, "variants": len(run.variants(p, None)), "shared": shared(p, memory)}
    return row


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="finished run directories (results.json, config.json)")
    ap.add_argument("--preset", default=None, help="also list which of this preset's variants the memory shares")
    ap.add_argument("--out", default=None, help="write every row as one JSON file here")
    a = ap.parse_args(argv)
    from experiments import config as cfg_lib
    from moec_jax.infra import checks
    from experiments.seeds import load
    try:
        results = []
        for r in a.runs:
            _, res = load(Path(r))
            if not isinstance(res, dict) or "evaluations" not in res or "memory" not in res.get("adaptation", {}):
                raise ValueError(f"{r!r} has no evaluations or adaptation.memory in its results.json (not a MoEC run)")
            cfg_lib.load_run_config(r)
            results.append(res)
        if a.preset:
            cfg_lib.preset(a.preset)
        if a.out:
            checks.writable_file(a.out, "--out")
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    rows = [one_run(Path(r), res, a.preset) for r, res in zip(a.runs, results)]
    for row in rows:
        emit(row)
    if a.out:
        out = {"command": "python -m benchmarks.equivalence.eval_sharing " + " ".join(argv or __import__("sys").argv[1:]),
               "rows": rows, "machine": machine_info()}
        Path(a.out).write_text(json.dumps(out, indent=1, sort_keys=True))
    return rows


if __name__ == "__main__":
    main()
