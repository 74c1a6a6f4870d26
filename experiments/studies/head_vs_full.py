"""Study 2, Fig. 5: head-only vs full-parameter PPO with the same budget (see
:mod:`experiments.studies.common`)."""
from __future__ import annotations

import time
from typing import Optional

import jax
import numpy as np

from envs.types import StaticEnvParams
from experiments.studies.common import (
    LABEL,
    StudyConfig,
    check_subgoals,
    check_world,
    eval_worlds,
    figure,
    fmt,
    study_meta,
    pct,
    PPORun,
    sha1,
    Tracker,
    write_study,
    evaluate_subgoals,
    planned_units,
)
from moec_jax.nets.networks import Policy, param_report


# --------------------------------------------------------------------------- study 2: Fig. 5
def head_vs_full(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, key,
                 subgoals=("seeds", "dirt"), progress=None, out_dir=None, meta: Optional[dict] = None) -> dict:
    """Fig. 5: per subgoal, base (no adaptation) vs head-only PPO vs full PPO, same budget, same
    training key for both modes; each adaptation starts from ``params``.

    Returns ``{"study", "subgoals", "base", "results": {subgoal: {"base"|"head_only"|"full": {"success",
    "mean_steps", ...}}}, "trainable_params": {mode: n}, "compile_s": {mode: s}, "markdown", "files",
    "wall_s", ...}``.  Adaptation entries carry ``train`` (``adapt_s``: the PPO updates only, compile
    excluded; ``compile_s``: the ahead-of-time compile of the update chunk, timed separately;
    ``init_s``: runner init) and ``backbone_unchanged`` (SHA-1 of the backbone equal to the base's).
    """
    t_start = time.perf_counter()
    check_world(policy, sp)
    subgoals = check_subgoals(subgoals, "subgoals")
    modes = ("head_only", "full")
    runs = {m: PPORun(policy, sp, cfg, m) for m in modes}
    worlds = eval_worlds(cfg)
    rep = param_report(params)
    trainable = {"base": 0, "head_only": rep["head"]["params"], "full": rep["total"]["params"]}
    res = {"study": "head_vs_full", "subgoals": list(subgoals), "trainable_params": trainable,
           "param_report": rep, **study_meta(cfg, meta)}
    with Tracker(progress, planned_units("head_vs_full", cfg, subgoals=subgoals), "head_vs_full") as tr:
        res["base"], res["results"] = head_core(
            params, subgoals, {m: (lambda p, s, k, r=r: r.adapt(p, s, k, tr)) for m, r in runs.items()},
            lambda p: evaluate_subgoals(policy, p, sp, cfg, tr, worlds), key)
    for r in res["results"].values():
        for m in modes:
            r[m]["trainable_params"] = trainable[m]
    res["compile_s"] = {m: runs[m].compiled_s() for m in modes}
    res["markdown"] = head_markdown(res)
    res["wall_s"] = time.perf_counter() - t_start
    write_study(res, out_dir, "head_vs_full", plot_head_vs_full)
    return res


def head_core(params: dict, subgoals, adapts: dict, evaluate_fn, key) -> tuple[dict, dict]:
    """Bookkeeping of :func:`head_vs_full` with training and evaluation injected (pure host code).
    ``adapts``: {mode: adapt(params, subgoal, key) -> (params, info)}, each called from ``params`` with
    the same key ``fold_in(key, subgoal index)``.  -> (base eval, {subgoal: {"base", mode...}})."""
    base = evaluate_fn(params)
    bb_sha = sha1(params["backbone"])
    results = {}
    for si, s in enumerate(subgoals):
        k = jax.random.fold_in(key, si)
        results[s] = {"base": dict(base["subgoals"][s])}
        for m, adapt in adapts.items():
            new, info = adapt(params, s, k)
            ev = evaluate_fn(new)
            results[s][m] = {**ev["subgoals"][s], "train": info, "eval_wall_s": ev.get("wall_s"),
                             "other_subgoals": {o: v["success"] for o, v in ev["subgoals"].items() if o != s},
                             "backbone_unchanged": sha1(new["backbone"]) == bb_sha,
                             "params_changed": sha1(new) != sha1(params)}
    return base, results


def head_markdown(res) -> str:
    c, tp = res["config"], res["trainable_params"]
    lines = [f"Head-only vs full-parameter PPO (Fig. 5): {c['ppo_updates']} updates x {c['num_envs']} worlds x "
             f"{c['rollout_len']} steps each; success % over {c['eval_trials']} worlds ({', '.join(c['biomes'])}), "
             f"{c['eval_steps']} steps. Adapt s = the PPO updates, compile excluded (compile: head-only "
             f"{res['compile_s'].get('head_only', 0):.1f} s, full {res['compile_s'].get('full', 0):.1f} s).", "",
             "| Subgoal | Base % | Head-only % | Full % | Head-only adapt s | Full adapt s | Head-only params | Full params |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for s, r in res["results"].items():
        lines.append(f"| {LABEL[s]} | {fmt(pct(r['base']['success']))} | {fmt(pct(r['head_only']['success']))} | "
                     f"{fmt(pct(r['full']['success']))} | {r['head_only']['train']['adapt_s']:.1f} | "
                     f"{r['full']['train']['adapt_s']:.1f} | {tp['head_only']:,} | {tp['full']:,} |")
    return "\n".join(lines) + "\n"




def plot_head_vs_full(res):
    subs = res["subgoals"]
    fig = figure(1.8 + 2.2 * len(subs), 3.6)
    ax = fig.add_subplot(1, 1, 1)
    w, x = 0.26, np.arange(len(subs))
    for j, (m, lab, col) in enumerate((("base", "Base (no adaptation)", "#9e9e9e"), ("head_only", "Head-only", "#2e7d32"),
                                       ("full", "Full para.", "#1565c0"))):
        vals = [100 * res["results"][s][m]["success"] for s in subs]
        bars = ax.bar(x + (j - 1) * w, vals, w, label=lab, color=col)
        if m != "base":
            for b, s in zip(bars, subs):
                ax.annotate(f"{res['results'][s][m]['train']['adapt_s']:.0f}s", (b.get_x() + w / 2, b.get_height()),
                            ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [LABEL[s] for s in subs])
    ax.set_ylabel("success % after adaptation")
    ax.set_ylim(0, 118)
    ax.set_xlabel("bar labels: adaptation wall s (compile excluded)", fontsize=7)
    tp = res["trainable_params"]
    ax.set_title(f"Head-only ({tp['head_only']:,} params) vs full ({tp['full']:,}) PPO; "
                 f"{res['config']['ppo_updates']} updates (cf. Fig. 5)", fontsize=8)
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    fig.tight_layout()
    return fig
