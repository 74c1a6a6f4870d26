"""Study 3, Fig. 1: the outcome spread of the base controller on one fixed subgoal (see
:mod:`experiments.studies.common`)."""
from __future__ import annotations

import time
from typing import Optional

import jax.numpy as jnp
import numpy as np

from envs import content, tasks
from envs.types import BIOMES, StaticEnvParams
from experiments.build.recipe import SUBGOAL_TASK
from experiments.studies.common import (
    StudyConfig,
    check_subgoal,
    check_world,
    figure,
    study_meta,
    rollout,
    Tracker,
    write_study,
    planned_units,
)
from moec_jax.nets.networks import Policy
from moec_jax.scripted.plans import row_text


# --------------------------------------------------------------------------- study 3: Fig. 1
def spread_summary(measure0, measure, collected, died_at) -> dict:
    """Per-trial ``counts`` (measure at the end - at reset), ``collected``, ``died`` and their statistics."""
    counts = (np.asarray(measure) - np.asarray(measure0)).astype(int)
    collected = np.asarray(collected).astype(int)
    return {"counts": counts.tolist(), "collected": collected.tolist(),
            "died": [bool(d >= 0) for d in np.asarray(died_at)],
            "mean": float(counts.mean()), "std": float(counts.std()), "min": int(counts.min()),
            "max": int(counts.max()), "median": float(np.median(counts)), "zero_trials": int((counts == 0).sum()),
            "collected_mean": float(collected.mean())}


def outcome_spread(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, key, subgoal: str = "log",
                   trials: int = 48, steps: int = 1500, count: int = 64, biome: str = "forest", progress=None,
                   out_dir=None, meta: Optional[dict] = None) -> dict:
    """Fig. 1: ``trials`` independent worlds (biome ``biome``, worlds from ``key``) of the fixed row
    (verb and tag of ``tasks.SUBGOALS[subgoal]``, count ``count``), ``steps`` steps each, actions
    sampled from the base policy.  The world's own task is given the same large count so nothing
    ends early.  Per trial: ``counts`` = subgoal measure at the end minus at reset (frozen at death),
    ``collected`` = sum of its positive increments (differs only if items were used up, e.g. logs
    crafted), ``died``.  48 trials by default: with the default StudyConfig (4 x 12 evaluation worlds)
    the compiled evaluation is shared with the other two studies in one process.  Returns ``{"study", "row", "counts", "collected", "mean", "std", "min",
    "max", ... "markdown", "files"}``.
    """
    t_start = time.perf_counter()
    check_world(policy, sp)
    check_subgoal(subgoal)
    if biome not in BIOMES:
        raise ValueError(f"unknown biome {biome!r}; closest: {', '.join(content.closest(biome, BIOMES)) or '-'}; "
                         f"valid: {', '.join(BIOMES)}")
    for name, v in (("trials", trials), ("steps", steps), ("count", count)):
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"outcome_spread: {name}={v!r} must be an int >= 1")
    base_row = tasks.SUBGOALS[subgoal]
    row = tasks.subgoal_row(tasks.VERBS[int(base_row[0])], content.TAG_NAMES[int(base_row[1])], count)
    p = tasks.task_params(SUBGOAL_TASK[subgoal], biome=biome)
    p = p.replace(target_count=jnp.int32(max(count, int(p.target_count))))
    env_params = tasks.stack_params([p] * trials)
    rows = jnp.asarray(np.stack([row] * trials))
    with Tracker(progress, planned_units("spread", cfg, steps=steps), "spread") as tr:
        t0 = time.perf_counter()
        c = rollout(policy, params, sp, key, env_params, rows, steps, cfg.eval_chunk, tr)
        roll_s = time.perf_counter() - t0
    res = {"study": "outcome_spread", "subgoal": subgoal, "row": [int(x) for x in row],
           "row_text": row_text(row), "biome": biome,
           "trials": trials, "steps": steps, **spread_summary(c.measure0, c.measure, c.collected, c.died_at),
           "rollout_s": roll_s, **study_meta(cfg, meta)}
    res["markdown"] = spread_markdown(res)
    res["wall_s"] = time.perf_counter() - t_start
    write_study(res, out_dir, "spread", plot_spread)
    return res


def spread_markdown(res) -> str:
    return (f"Outcome spread of the base controller (Fig. 1): `{res['row_text']}` in {res['biome']}, "
            f"{res['trials']} worlds x {res['steps']} steps, items per trial (held at the end minus at reset).\n\n"
            "| trials | mean | std | min | median | max | trials with 0 | deaths |\n"
            "|---:|---:|---:|---:|---:|---:|---:|---:|\n"
            f"| {res['trials']} | {res['mean']:.2f} | {res['std']:.2f} | {res['min']} | {res['median']:.1f} | "
            f"{res['max']} | {res['zero_trials']} | {sum(res['died'])} |\n")




def plot_spread(res):
    fig = figure(5.0, 3.2)
    ax = fig.add_subplot(1, 1, 1)
    c, died = np.asarray(res["counts"]), np.asarray(res.get("died", [False] * len(res["counts"])), bool)
    x = np.arange(1, len(c) + 1)
    ax.scatter(x[~died], c[~died], s=18, color="#1565c0", zorder=3, label="alive at the end")
    if died.any():
        ax.scatter(x[died], c[died], s=22, marker="x", color="#6d4c41", zorder=3, label="died (count frozen)")
    ax.axhline(res["mean"], color="#c62828", lw=1, label=f"mean {res['mean']:.2f} ± {res['std']:.2f}")
    ax.set_xlabel("trial")
    ax.set_ylabel("target items collected")
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.set_title(f"Base controller, `{res['row_text']}`, {res['biome']}, {res['steps']} steps (cf. Fig. 1)", fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
