"""The studies' command line, ``python -m experiments.studies {sequential,head_vs_full,spread}``."""
from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax

from envs import content
from envs.types import BIOMES
from moec_jax.nets.pretrained import DEFAULT_BACKBONE as DEFAULT_OUT, load_pretrained
from experiments.studies.common import (
    DEFAULT_ORDER,
    DEFAULT_OUT_DIR,
    STUDIES,
    StudyConfig,
    check_subgoal,
    check_subgoals,
)
from experiments.studies.head_vs_full import head_vs_full
from experiments.studies.sequential import sequential_finetune
from experiments.studies.spread import outcome_spread
from moec_jax.infra import config as config_lib
from moec_jax.infra import checks
from moec_jax.infra import prng


def _names(text: str, what: str) -> tuple[str, ...]:
    return check_subgoals([s.strip() for s in text.split(",") if s.strip()], what)


def main(argv=None) -> int:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(prog="python -m experiments.studies", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="study", required=True, metavar="{" + ",".join(STUDIES) + "}")
    parsers = {}
    for name, help_ in (("sequential", "Table 3: sequential full fine-tuning"),
                        ("head_vs_full", "Fig. 5: head-only vs full PPO"),
                        ("spread", "Fig. 1: outcome spread of the base controller")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("--out", default=DEFAULT_OUT_DIR, help=f"output folder (default {DEFAULT_OUT_DIR})")
        p.add_argument("--checkpoint", default=DEFAULT_OUT, help=f"base controller (default {DEFAULT_OUT})")
        p.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                       help="StudyConfig field: " + ", ".join(f.name for f in dataclasses.fields(StudyConfig)))
        p.add_argument("--no-progress", action="store_true")
        parsers[name] = p
    parsers["sequential"].add_argument("--order", default=",".join(DEFAULT_ORDER))
    parsers["sequential"].add_argument("--no-reverse", action="store_true", help="skip the reversed order")
    parsers["head_vs_full"].add_argument("--subgoals", default="seeds,dirt")
    sp_ = parsers["spread"]
    sp_.add_argument("--subgoal", default="log")
    sp_.add_argument("--trials", type=int, default=48)
    sp_.add_argument("--steps", type=int, default=1500)
    sp_.add_argument("--count", type=int, default=64)
    sp_.add_argument("--biome", default="forest")
    a = ap.parse_args(argv)
    checks.outputs(ap, dirs={"--out": a.out})
    p = parsers[a.study]
    try:
        cfg = config_lib.apply_overrides(StudyConfig(), a.set, where="study config")
        kw = {}
        if a.study == "sequential":
            kw = {"order": _names(a.order, "--order"), "reverse": not a.no_reverse}
        elif a.study == "head_vs_full":
            kw = {"subgoals": _names(a.subgoals, "--subgoals")}
        else:
            check_subgoal(a.subgoal, "--subgoal")
            if a.biome not in BIOMES:
                raise ValueError(f"--biome {a.biome!r}: closest {', '.join(content.closest(a.biome, BIOMES)) or '-'}; "
                                 f"valid: {', '.join(BIOMES)}")
            for n in ("trials", "steps", "count"):
                if getattr(a, n) < 1:
                    raise ValueError(f"--{n} {getattr(a, n)} must be >= 1")
            kw = {"subgoal": a.subgoal, "trials": a.trials, "steps": a.steps, "count": a.count, "biome": a.biome}
        if not Path(a.checkpoint).exists():
            raise ValueError(f"--checkpoint {a.checkpoint!r} does not exist")
    except (ValueError, KeyError) as e:
        p.error(str(e).strip('"'))
    policy, params = load_pretrained(a.checkpoint)
    meta = {"checkpoint": a.checkpoint, "command": "python -m experiments.studies " + " ".join(sys.argv[1:] if argv is None else argv)}
    fn = {"sequential": sequential_finetune, "head_vs_full": head_vs_full, "spread": outcome_spread}[a.study]
    res = fn(policy, params, policy.sp, cfg, jax.random.PRNGKey(cfg.seed), progress=not a.no_progress,
             out_dir=a.out, meta=meta, **kw)
    print(res["markdown"])
    print(f"wall {res['wall_s']:.0f} s; wrote {', '.join(res['files'].values())}")
    return 0

