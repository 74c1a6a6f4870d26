"""The front door: ``python -m experiments.run [--preset NAME] [--tasks ...] [--trials N] [--seed S] [--set k=v]``.

Status: the MoEC pipeline (backbone, memory, adaptation) is not wired in yet, so
this runs the *random agent* (uniform over valid actions) through the task suite
under the evaluation protocol and writes ``runs/<name>/results.json`` and
``report.md``.  The numbers are measured, never invented.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import jax

from experiments import config as cfg_lib
from experiments.evaluate import evaluate, markdown_table
from experiments.io import write_atomic, write_json


def parse(argv=None) -> cfg_lib.RunConfig:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default", help=f"one of {list(cfg_lib.PRESETS)}")
    ap.add_argument("--tasks", nargs="+", help="'all', group names or task names")
    ap.add_argument("--trials", type=int)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--name", help="run directory name under runs/")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override any RunConfig field")
    a = ap.parse_args(argv)
    try:
        cfg = cfg_lib.preset(a.preset)
        over = {k: v for k, v in (("tasks", tuple(a.tasks) if a.tasks else None), ("trials", a.trials),
                                  ("seed", a.seed), ("name", a.name)) if v is not None}
        cfg = dataclasses.replace(cfg, **over)
        cfg = cfg_lib.apply_overrides(cfg, a.set)
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    return cfg


def main(argv=None) -> int:
    cfg = parse(argv)
    out = Path(cfg.out_root) / cfg.name
    names = cfg.task_names()
    print(f"[run] {cfg.name}: agent={cfg.agent}, {len(names)} tasks x {cfg.trials} trials, seed {cfg.seed} -> {out}",
          file=sys.stderr)
    t0 = time.time()
    res = evaluate(names, cfg.trials, cfg.seed, cfg.static_params(), chunk=cfg.chunk, desc=f"{cfg.agent} agent")
    wall = time.time() - t0
    res["meta"] = {"config": dataclasses.asdict(cfg), "wall_s": wall, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                   "machine": platform.platform(), "backend": jax.default_backend(),
                   "note": "random agent (uniform over valid actions); MoEC not wired in yet"}
    write_json(out / "results.json", res)
    md = markdown_table(res, f"{cfg.agent} agent, {cfg.trials} trials per task (seed {cfg.seed})")
    md += f"\nWall time {wall:.0f} s on {platform.platform()} ({jax.default_backend()}), {res['meta']['date']}.\n"
    write_atomic(out / "report.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
