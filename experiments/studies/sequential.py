"""Study 1, Table 3: sequential full-parameter fine-tuning of one shared policy (see
:mod:`experiments.studies.common` for the protocol)."""
from __future__ import annotations

import time
from typing import Optional

import jax
import numpy as np

from envs.types import StaticEnvParams
from experiments.studies.common import (
    DEFAULT_ORDER,
    LABEL,
    StudyConfig,
    check_subgoals,
    check_world,
    eval_worlds,
    figure,
    fmt,
    param_distance,
    study_meta,
    pct,
    PPORun,
    sha1,
    Tracker,
    write_study,
    evaluate_subgoals,
    planned_units,
)
from moec_jax.nets.networks import Policy


# --------------------------------------------------------------------------- study 1: Table 3
def _stage_label(i: int, s: str) -> str:
    return f"P_{i + 1} ({LABEL[s]})" if i == 0 else f"P_{i + 1} (+{LABEL[s]})"


def sequential_finetune(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, key,
                        order=DEFAULT_ORDER, progress=None, out_dir=None, reverse: bool = True,
                        meta: Optional[dict] = None) -> dict:
    """Table 3: sequential monolithic fine-tuning of one shared policy (module docstring).

    Stage i (i = 1..len(order)) continues full-parameter PPO from P_{i-1}'s weights (P_0 = ``params``)
    on ``order[i-1]`` alone for ``cfg.ppo_updates`` updates of ``cfg.num_envs`` worlds, then P_i is
    evaluated.  ``reverse``: also the reversed order, from the same base.  ``key``: training.
    Returns ``{"study", "base", "orders": {"forward"|"reverse": {"order", "stages", "table",
    "steps_table"}}, "markdown", "files", "wall_s", ...}``; ``table`` is the paper's layout:
    ``{"columns": order, "rows": [{"model": "P_base"|"P_1 (Seed)"|..., "cells": {subgoal: success % or
    None}}]}``.  Every stage records the SHA-1 of the params it started from and ended with.
    """
    t_start = time.perf_counter()
    check_world(policy, sp)
    order = check_subgoals(order, "order")
    orders = {"forward": order}
    if reverse:
        orders["reverse"] = tuple(reversed(order))
    run = PPORun(policy, sp, cfg, "full")
    worlds = eval_worlds(cfg)
    res = {"study": "sequential_finetune", "reading": "cumulative = continued full-parameter PPO of the same weights, "
           "one subgoal per stage, fresh Adam state per stage", **study_meta(cfg, meta)}
    with Tracker(progress, planned_units("sequential", cfg, order=order, reverse=reverse), "sequential") as tr:
        res["base"], res["orders"] = sequential_core(
            params, orders, lambda p, s, k: run.adapt(p, s, k, tr),
            lambda p: evaluate_subgoals(policy, p, sp, cfg, tr, worlds), key)
    res["markdown"] = sequential_markdown(res)
    res["wall_s"] = time.perf_counter() - t_start
    write_study(res, out_dir, "sequential", plot_sequential)
    return res


def sequential_core(params: dict, orders: dict, adapt, evaluate_fn, key) -> tuple[dict, dict]:
    """The study's bookkeeping with training and evaluation injected (pure host code).

    ``orders``: {name: subgoal tuple}; ``adapt(params, subgoal, key) -> (params, info)``;
    ``evaluate_fn(params) -> {"subgoals": {s: {"success", "mean_steps", ...}}, ...}``.  Stage i of an
    order calls ``adapt`` on stage i-1's output (the base params for stage 1), with key
    ``fold_in(fold_in(key, order index), i)``.  -> (base entry, {name: {"order", "stages", "table",
    "steps_table"}}).
    """
    base = evaluate_fn(params)
    base_sha = sha1(params)
    out = {}
    for oi, (oname, seq) in enumerate(orders.items()):
        prev, prev_sha, stages = params, base_sha, []
        k_order = jax.random.fold_in(key, oi)
        for i, s in enumerate(seq):
            new, info = adapt(prev, s, jax.random.fold_in(k_order, i))
            ev = evaluate_fn(new)
            new_sha = sha1(new)
            stages.append({"stage": i + 1, "model": _stage_label(i, s), "trained_on": s, "seen": list(seq[:i + 1]),
                           "start_params_sha1": prev_sha, "end_params_sha1": new_sha,
                           "param_l2_change": param_distance(new, prev), "train": info, "eval": ev})
            prev, prev_sha = new, new_sha
        out[oname] = {"order": list(seq), "stages": stages, **_tables(seq, base, stages)}
    return {"eval": base, "params_sha1": base_sha}, out


def _tables(seq, base, stages) -> dict:
    def rows(field, conv):
        out = [{"model": "P_base", "cells": {s: conv(base["subgoals"][s][field]) for s in seq}}]
        for st in stages:
            out.append({"model": st["model"], "cells": {s: conv(st["eval"]["subgoals"][s][field]) if s in st["seen"]
                                                        else None for s in seq}})
        return {"columns": list(seq), "rows": out}

    r1 = lambda x: None if x is None else round(x, 1)
    return {"table": rows("success", pct), "steps_table": rows("mean_steps", r1)}


def sequential_markdown(res) -> str:
    c = res["config"]
    lines = [f"Sequential full-parameter fine-tuning (Table 3): success % over {c['eval_trials']} worlds per subgoal "
             f"({', '.join(c['biomes'])}), {c['eval_steps']} steps; {c['ppo_updates']} PPO updates x "
             f"{c['num_envs']} worlds x {c['rollout_len']} steps per stage. '–' = not trained on it yet."]
    for oname, o in res["orders"].items():
        t = o["table"]
        lines += ["", f"**{oname} order**", "", "| Model | " + " | ".join(LABEL[s] for s in t["columns"]) + " |",
                  "|---|" + "---:|" * len(t["columns"])]
        for row in t["rows"]:
            lines.append(f"| {row['model']} | " + " | ".join(fmt(row["cells"][s]) for s in t["columns"]) + " |")
    return "\n".join(lines) + "\n"




def plot_sequential(res):
    orders = list(res["orders"].values())
    fig = figure(5.2 * len(orders), 3.4)
    for k, o in enumerate(orders):
        ax = fig.add_subplot(1, len(orders), k + 1)
        t = o["table"]
        cols, rows = t["columns"], t["rows"]
        grid = np.array([[np.nan if r["cells"][s] is None else r["cells"][s] for s in cols] for r in rows], float)
        ax.imshow(np.ma.masked_invalid(grid), cmap="YlGn", vmin=0, vmax=100, aspect="auto")
        for i in range(len(rows)):
            for j in range(len(cols)):
                ax.text(j, i, "–" if np.isnan(grid[i, j]) else f"{grid[i, j]:.1f}", ha="center", va="center", fontsize=9)
        ax.set_xticks(range(len(cols)), [LABEL[s] for s in cols])
        ax.set_yticks(range(len(rows)), [r["model"] for r in rows])
        ax.set_title(f"{' > '.join(LABEL[s] for s in cols)} (success %)", fontsize=9)
    fig.suptitle("Sequential full-parameter fine-tuning (cf. Table 3)", fontsize=10)
    fig.tight_layout()
    return fig
