"""What every pooling command shares (``experiments.seeds``, ``experiments.analysis.arms``,
``experiments.analysis.route_radius``, the studies of finished runs): reading finished run directories,
normalising their configs so that runs of one configuration compare equal, pooled paired comparisons
with per-seed intervals (the seed is the independent unit: each adapts its own memory), per-task paired
counts, and writing a pooled result atomically.
"""
from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from scipy import stats

from experiments.config import RunConfig, normalised, shipped_checkpoint
from experiments.stats import bootstrap_diff_ci, paired_counts, sign_test
from moec_jax.infra import config as config_lib
from moec_jax.infra.io import write_atomic, write_json

SAME_EXCEPT = ("seed", "name", "out_root", "eval_copies")  # eval_copies: how variants are batched, not what they give
# Run configs store checkpoints as absolute paths; the shipped ones (package data) then differ by the checkout
# a run was made from (``/work/a/moec_jax/checkpoints/backbone`` and ``/work/b/...``) though they are one file.
SHIPPED_CHECKPOINTS = ("backbone", "encoder_ckpt")


def load(run_dir: Path) -> tuple[dict, dict]:
    """(config.json, results.json) of a finished run; a clear error otherwise."""
    try:
        cfg = json.loads((run_dir / "config.json").read_text())
        res = json.loads((run_dir / "results.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{str(run_dir)!r} is not a finished run directory ({e})") from e
    return cfg, res


def normalised_config(cfg: dict) -> dict:
    """Keys a run's config.json lacks (fields added after it was written) at their defaults, and shipped
    checkpoint paths as ``moec_jax/checkpoints/NAME`` whatever checkout they were read from."""
    try:
        cfg = normalised(cfg)
    except (ValueError, TypeError):
        pass  # compared as written; pool names any difference
    if not isinstance(cfg, dict):
        return cfg
    return {k: (shipped_checkpoint(v) or v) if k in SHIPPED_CHECKPOINTS else v for k, v in cfg.items()}


def world_tasks(cfg: dict, evaluation: dict) -> list[str] | None:
    """The task of every evaluation world of a run, in ``world_success`` order (task-major: each of
    ``cfg.task_names()`` repeated ``trials`` times, as ``adapt.make_worlds`` lays them out); None when
    that layout cannot be rebuilt from ``cfg`` or does not match ``evaluation`` (its per-task trials and
    ``world_success``), e.g. a config this version cannot read or a task registry that has changed since."""
    try:
        rc = config_lib.from_dict(RunConfig, cfg)
        names = [name for name in rc.task_names() for _ in range(rc.trials)]
    except (ValueError, TypeError, KeyError):
        return None
    if (Counter(names) != {n: t.get("trials") for n, t in evaluation.get("tasks", {}).items()}
            or len(names) != len(evaluation.get("world_success", ()))):
        return None
    return names


def seed_interval(diffs: list[float], level: float = 0.95) -> list[float] | None:
    """Student-t interval of the mean of per-seed differences (each seed adapts its own memory, so the
    worlds of one seed are not independent of each other; the seed is the unit here); None below 2 seeds."""
    if len(diffs) < 2:
        return None
    d = np.asarray(diffs, float)
    half = stats.t.ppf(0.5 + level / 2, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    return [float(d.mean() - half), float(d.mean() + half)]


def paired(a: list, b: list, per_seed: list[float]) -> dict:
    """``a`` against ``b`` over the pooled worlds, with the per-seed differences and their t interval."""
    c = paired_counts(a, b)
    return {**c, "diff": float(np.mean(a) - np.mean(b)), "diff_ci95": bootstrap_diff_ci(a, b),
            "diff_per_seed": per_seed, "diff_ci95_seeds": seed_interval(per_seed)}


def per_task(names: list[str], a: list[bool], b: list[bool]) -> dict:
    """Per task over pooled worlds ``names`` (one name per world): trials, the success rates of ``a``
    and ``b``, the paired wins / losses of ``a`` over ``b`` and their exact McNemar p (one test per
    task, not corrected for the number of tasks: descriptive)."""
    out = {}
    for name in dict.fromkeys(names):
        idx = [i for i, n in enumerate(names) if n == name]
        x, y = [a[i] for i in idx], [b[i] for i in idx]
        wins = sum(p and not q for p, q in zip(x, y))
        losses = sum(q and not p for p, q in zip(x, y))
        out[name] = {"trials": len(idx), "a": float(np.mean(x)), "b": float(np.mean(y)), "wins": wins,
                     "losses": losses, "p_value": sign_test(wins, losses)}
    return out


def pooled_counts(parts: list[dict]) -> dict:
    """``paired_counts`` over the concatenated ``{"success", "ref"}`` outcome lists of ``parts``
    (``report.tag_worlds``' entries of several runs)."""
    return paired_counts([x for p in parts for x in p["success"]], [y for p in parts for y in p["ref"]])


def sum_counts(parts: list[dict]):
    """Nested dicts of counts (``adapt.deaths.death_counts``) summed key by key; a key some parts lack (e.g. an
    expert subgoal one seed never grew) sums over the parts that have it."""
    if isinstance(parts[0], dict):
        keys = list(dict.fromkeys(k for p in parts for k in p))
        return {k: sum_counts([p[k] for p in parts if k in p]) for k in keys}
    return sum(parts)


def save(out: Path, res: dict, md: str, module: str, argv) -> None:
    """Write a pooled comparison: ``res`` (with the command that made it) as ``out/results.json`` and ``md`` as
    ``out/report.md``, both atomically, and print ``md``."""
    res["command"] = f"python -m {module} " + " ".join(argv if argv is not None else sys.argv[1:])
    write_json(out / "results.json", res)
    write_atomic(out / "report.md", md)
    print(md)
