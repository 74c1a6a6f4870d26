"""Runs of one configuration over several adaptation seeds, pooled (issue #17: claims are the mean and
spread over seeds, never one run).

``python -m experiments.seeds RUN_DIR [RUN_DIR ...] --out DIR``

Each ``RUN_DIR`` is a finished ``experiments.run`` directory (``results.json``); they must share
everything but ``seed`` and ``name``.  For every protocol the runs evaluated: per seed, the mean
success of each variant; over seeds, mean and standard deviation; and MoEC paired with the base
(and with the full fine-tune, where it ran) on all worlds of all seeds pooled (each world is one
pair; the seeds' worlds are disjoint): wins, losses, the exact McNemar p-value and a bootstrap 95 %
interval of the difference over worlds, and a Student-t 95 % interval of the mean per-seed difference
(the worlds of one seed share its adapted memory, so the seed is the independent unit); and per
task, the pooled trials, both rates and the paired counts, with issue #17's trial bar (every task
whose base success is strictly between 0 and 100 % has at least ``MIN_TRIALS``).
Writes ``DIR/results.json`` and ``DIR/report.md``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from envs import tasks as task_lib
from experiments.analysis import first_expert
from experiments import report
from experiments.pooling import (SAME_EXCEPT, load, normalised_config, per_task, pooled_counts, save, seed_interval,  # noqa: F401
                                 sum_counts, world_tasks)
from experiments.report import protocol_evals
from experiments.stats import fmt_p
from moec_jax.adapt.evaluation import EXPERT_GROUPS
from moec_jax.infra import checks

MAIN = report.SUMMARY_VARIANTS  # base, full_ft, moec and, where every run evaluated it, moec_no_merge
# The pairs pooled over seeds: the summary's (MoEC against the base, full fine-tuning and its no-merge arm) and
# full fine-tuning against the base (what a monolithic learner does to the controller it starts from).
PAIRS = (*report.SUMMARY_PAIRS, ("full_ft", "base"))
MIN_TRIALS = 50  # issue #17: every task whose base success is strictly between 0 and 100 % needs at least this many


def table2_variants(per: list[dict]) -> list[str]:
    """The Table 2 variants (experts of the groups up to each one enabled, ``moec_w_<group>``, cumulative
    in ``EXPERT_GROUPS`` order) that every run evaluated under this protocol."""
    return [v for v in (f"moec_w_{g}" for g in EXPERT_GROUPS) if all(v in e and "tasks" in e[v] for e in per)]


def per_group(per: list[dict], variants: list[str], layouts: list[list[str]] | None) -> dict:
    """Per task group (Table 1's rows) and variant: the per-seed group means (mean over the group's tasks of
    each task's success rate, as the run reports do), their mean and std over seeds; with the world layouts,
    MoEC's paired +/- over the base on the group's pooled worlds and the exact McNemar p (one test per
    group, not corrected)."""
    tasks0 = per[0]["base"]["tasks"] if "base" in per[0] else per[0][variants[0]]["tasks"]
    group_of = {}
    for n, t in tasks0.items():  # the row's group, else the registry's; a task of neither: no table
        g = t.get("group") or (task_lib.TASK[n].group if n in task_lib.TASK else None)
        if g is None:
            return {}
        group_of[n] = g
    present = set(group_of.values())
    groups = [g for g in task_lib.GROUPS if g in present] + sorted(present - set(task_lib.GROUPS))
    paired = {}
    if layouts is not None and "moec" in variants and "base" in variants:  # per_task with each world's group
        paired = per_task([group_of[n] for lay in layouts for n in lay],
                          [ok for e in per for ok in e["moec"]["world_success"]],
                          [ok for e in per for ok in e["base"]["world_success"]])
    out = {}
    for g in groups:
        names = [n for n in tasks0 if group_of[n] == g]
        seeds = {v: [float(np.mean([e[v]["tasks"][n]["success_rate"] for n in names])) for e in per] for v in variants}
        row = {"tasks": len(names), "per_seed": seeds, "mean": {v: float(np.mean(x)) for v, x in seeds.items()},
               "std": {v: float(np.std(x, ddof=1)) if len(x) > 1 else 0.0 for v, x in seeds.items()}}
        if g in paired:
            t = paired[g]
            row["moec_vs_base"] = {"worlds": t["trials"], "wins": t["wins"], "losses": t["losses"],
                                   "p_value": t["p_value"]}
        out[g] = row
    return out


def trials_bar(tasks: dict, min_trials: int = MIN_TRIALS) -> dict:
    """Issue #17's trial count: the tasks whose base success (``b``) is strictly between 0 and 1, and
    whether each has at least ``min_trials`` trials."""
    mixed = {n: t["trials"] for n, t in tasks.items() if 0.0 < t["b"] < 1.0}
    return {"min_trials": min_trials, "tasks_mixed": len(mixed), "fewest_trials": min(mixed.values(), default=None),
            "met": bool(mixed) and all(v >= min_trials for v in mixed.values())}


def context_means(per: list[dict], variants: list[str]) -> dict | None:
    """Per context (``envs.contexts``) of one protocol's evaluations over seeds: each variant's success per
    seed and its mean, and each pair's per-seed difference in points with its t interval; None unless every
    seed's evaluations name their worlds' contexts."""
    if not variants or not all("contexts" in e[v] for e in per for v in variants):
        return None
    out = {}
    for c in per[0][variants[0]]["contexts"]:
        seeds = {v: [float(e[v]["contexts"][c]["success_rate"]) for e in per] for v in variants}
        row = {"worlds": [e[variants[0]]["contexts"][c]["worlds"] for e in per], "per_seed": seeds,
               "mean": {v: float(np.mean(x)) for v, x in seeds.items()}}
        for a, b in PAIRS:
            if a in seeds and b in seeds:
                d = [100 * (x - y) for x, y in zip(seeds[a], seeds[b])]
                row[f"{a}_vs_{b}"] = {"diff": float(np.mean(d)), "diff_per_seed": d, "diff_ci95_seeds": seed_interval(d)}
        out[c] = row
    return out


def pool(runs: list[tuple[dict, dict]]) -> dict:
    """The pooled comparison of ``runs`` (see the module docstring)."""
    runs = [(normalised_config(cfg), res) for cfg, res in runs]
    cfg0 = runs[0][0]
    for cfg, _ in runs[1:]:
        diff = sorted(k for k in set(cfg) | set(cfg0) if k not in SAME_EXCEPT and cfg.get(k) != cfg0.get(k))
        if diff:
            raise ValueError(f"the runs differ in {diff}, not only in their seed; pool runs of one configuration")
    seeds = [c["seed"] for c, _ in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds} repeat: each run must have its own adaptation seed")
    protocols = cfg0.get("protocols") or [runs[0][1]["summary"].get("protocol", "held_out")]
    out = {"seeds": seeds, "runs": [c["name"] for c, _ in runs], "protocols": {}}
    for p in protocols:
        per = [protocol_evals(r["evaluations"], p, protocols[0]) for _, r in runs]
        variants = [v for v in MAIN if all(v in e and "tasks" in e[v] for e in per)]
        means = {v: [float(np.mean([t["success_rate"] for t in e[v]["tasks"].values()])) for e in per] for v in variants}
        entry = {"per_seed": means,
                 "mean": {v: float(np.mean(x)) for v, x in means.items()},
                 "std": {v: float(np.std(x, ddof=1)) if len(x) > 1 else 0.0 for v, x in means.items()},
                 "paired": {}}
        pooled = {v: [ok for e in per for ok in e[v]["world_success"]] for v in variants}
        layouts = [world_tasks(cfg, e["base"]) if "base" in e else None for (cfg, _), e in zip(runs, per)]
        names = [n for lay in layouts for n in (lay or [])]
        if ("moec" in pooled and "base" in pooled and all(lay is not None for lay in layouts)
                and len(names) == len(pooled["base"]) == len(pooled["moec"])):
            entry["tasks_moec_vs_base"] = per_task(names, pooled["moec"], pooled["base"])
            ctx = [c for e in per for c in (e["moec"].get("world_context") or [])]
            if len(ctx) == len(names):  # the task x context layout of a context-shift run
                entry["task_contexts_moec_vs_base"] = per_task([f"{n} @ {c}" for n, c in zip(names, ctx)],
                                                               pooled["moec"], pooled["base"])
            entry["trials_bar"] = trials_bar(entry["tasks_moec_vs_base"])
            for name, t in entry["tasks_moec_vs_base"].items():  # where MoEC's steps went, pooled over seeds
                rows = [e["moec"]["tasks"][name] for e in per]
                steps = [sum(r.get(k, 0) for k in ("expert_steps", "base_steps", "macro_steps")) for r in rows]
                t["expert_step_share"] = float(sum(r.get("expert_steps", 0) for r in rows) / max(1, sum(steps)))
        by_ctx = context_means(per, variants)
        if by_ctx is not None:
            entry["contexts"] = by_ctx
        ok = all(lay is not None for lay in layouts)
        entry["groups"] = per_group(per, [*variants[:1], *table2_variants(per), *variants[1:]], layouts if ok else None)
        for a, b in PAIRS:
            if a in pooled and b in pooled:
                pr = report.paired({a: {"world_success": pooled[a]}, b: {"world_success": pooled[b]}}, a, b)
                per_seed = [float(np.mean(e[a]["world_success"]) - np.mean(e[b]["world_success"])) for e in per]
                entry["paired"][f"{a}_vs_{b}"] = {**{k: pr[k] for k in ("wins", "losses", "both", "worlds", "p_value",
                                                                        "diff", "diff_ci95")},
                                                  "diff_per_seed": per_seed,
                                                  "diff_ci95_seeds": seed_interval(per_seed)}
        tw = [report.tag_worlds(e, report.slot_tags(r.get("adaptation", {}).get("memory"))) for e, (_, r) in zip(per, runs)]
        entry["runs_without_world_experts"] = sum(t is None for t in tw)
        if all(t is not None for t in tw):  # runs that record each world's experts (world_experts)
            tags = sorted({t for x in tw for t in x["by_tag"]})
            entry["experts_by_tag"] = {t: pooled_counts([x["by_tag"][t] for x in tw if t in x["by_tag"]]) for t in tags}
            entry["experts_by_tag"]["(no expert)"] = pooled_counts([x["none"] for x in tw])
        firsts = [first_expert.from_evals(e, report.slot_tags(r.get("adaptation", {}).get("memory")))
                  for e, (_, r) in zip(per, runs)]
        entry["runs_without_first_expert"] = sum(x is None for x in firsts)
        if all(x is not None for x in firsts):  # runs that record each world's first expert (first_expert)
            entry["first_expert"] = first_expert.pool(
                [row for rows, _ in firsts for row in rows],
                {k: sum(a[k] for _, a in firsts) for k in ("started", "agree")})
        dead = [report.death_table_counts(e) for e in per]
        entry["runs_without_world_death"] = sum(not d for d in dead)
        if dead and all(dead):  # runs that record what each death was (world_death): the counts summed over runs
            entry["deaths"] = {v: sum_counts([d[v] for d in dead]) for v in dead[0] if all(v in d for d in dead)}
        own = [r["summary"].get("own_context", {}).get("inserted", {}) for _, r in runs]
        entry["own_context_gain_points"] = [o.get("gain_points") for o in own]
        if own and all("subgoal_start" in o for o in own):  # issue #43's check: the gain at the subgoal's start
            entry["own_context_subgoal_start"] = [o["subgoal_start"] for o in own]
        fk = "start" if own and all("start_deaths_before" in o for o in own) else "fresh"
        if own and all("own_deaths_before" in o and fk + "_deaths_before" in o for o in own):
            entry["own_context_deaths"] = {k.replace(fk + "_", "fresh_"): [o[k] for o in own] for k in (
                "own_deaths_before", "own_deaths_after", fk + "_deaths_before", fk + "_deaths_after")}
        entry["merges"] = [r["summary"].get("merges") for _, r in runs]
        out["protocols"][p] = entry
    by_tag = own_context_by_tag([r.get("adaptation", {}) for _, r in runs])
    if by_tag is not None:
        out["own_context_by_tag"] = by_tag
    out["wall_s"] = [r["meta"]["wall_s"] for _, r in runs]
    return out


def own_context_by_tag(adaptations: list[dict]) -> dict | None:
    """Per subgoal tag, over all runs: how many heads were trained and how many inserted, and over the inserted
    ones the mean success and death rates of the base head and the new head on the report copies of C_fail and on
    the fresh worlds of the context (each head's own-context check, ``trained[].own``; None for a tag with no
    inserted head).  None unless every trained head records its copies' deaths (runs before the check counted
    them).  Set beside each other, the two columns tell a head that learned its context from one that learned
    C_fail's world by heart."""
    heads = [t for a in adaptations for h in a.get("rounds", []) for t in h.get("trained", [])]
    if not heads or not all("deaths" in (t.get("own") or {}) for t in heads):
        return None
    trained, out = {}, {}
    for t in heads:
        tag = t["subgoal"].split()[1]  # "mine iron_ore x3" -> iron_ore
        trained[tag] = trained.get(tag, 0) + 1
        out.setdefault(tag, [])
        if t.get("inserted"):
            out[tag].append(t["own"])
    keys = (("report", "report"), ("report_deaths", "report"), ("fresh", "fresh"), ("fresh_deaths", "fresh"),
            ("start", "start"), ("start_deaths", "start"))
    mean = lambda owns, k, s, h: (float(np.mean([(o["deaths"] if k.endswith("deaths") else o)[s][h] for o in owns]))  # noqa: E731
                                  if owns else None)
    has = lambda owns, s: all(s in o for o in owns)  # noqa: E731

    def at_start(owns):  # issue #43: each inserted head's gain at the subgoal's start (held-out worlds), points
        gains = [100 * (o["start"]["expert"] - o["start"]["base"]) for o in owns]
        return {"gain_points": float(np.mean(gains)) if gains else None,
                "heads_gaining_15": int(sum(g >= 15 for g in gains))}

    return {tag: {"trained": trained[tag], "heads": len(owns),
                  **{k: {h: mean(owns, k, s, h) for h in ("base", "expert")} for k, s in keys if has(owns, s)},
                  **({"subgoal_start": at_start(owns)} if owns and has(owns, "start") else {})}
            for tag, owns in sorted(out.items())}


def markdown(pooled: dict) -> str:
    f = lambda x: f"{100 * x:.1f}"  # noqa: E731
    lines = [f"# Pooled over adaptation seeds {pooled['seeds']} (runs {', '.join(pooled['runs'])})", ""]
    for p, e in pooled["protocols"].items():
        vs = list(e["mean"])
        lines += [f"## Protocol `{p}`", "", "| seed | " + " | ".join(vs) + " |", "|---:|" + "---:|" * len(vs)]
        for i, s in enumerate(pooled["seeds"]):
            lines.append(f"| {s} | " + " | ".join(f(e["per_seed"][v][i]) for v in vs) + " |")
        lines.append("| **mean ± std** | " + " | ".join(f"**{f(e['mean'][v])} ± {f(e['std'][v])}**" for v in vs) + " |")
        lines.append("")
        for k, pr in e["paired"].items():
            a, b = k.split("_vs_")
            learned = "adapts its own memory" if "moec" in k else "fine-tunes its own policy"
            lines.append(f"- {a} vs {b}, all {pr['worlds']} worlds of the {len(pooled['seeds'])} seeds paired: "
                         f"+{pr['wins']} / -{pr['losses']} (both solved {pr['both']}), exact McNemar p = "
                         f"{fmt_p(pr['p_value'])}, difference {100 * pr['diff']:+.1f} points, bootstrap 95 % interval "
                         f"over worlds [{100 * pr['diff_ci95'][0]:+.1f}, {100 * pr['diff_ci95'][1]:+.1f}]; per seed "
                         + ", ".join(f"{100 * d:+.1f}" for d in pr["diff_per_seed"])
                         + (f"; t interval over seeds [{100 * pr['diff_ci95_seeds'][0]:+.1f}, "
                            f"{100 * pr['diff_ci95_seeds'][1]:+.1f}] (each seed {learned}, so its worlds "
                            f"are not independent: this is the interval that counts the seeds)"
                            if pr.get("diff_ci95_seeds") else "") + ".")
        if "contexts" in e:
            cv = [v for v in vs if v in next(iter(e["contexts"].values()))["mean"]]
            pairs = [k for k in ("moec_vs_base", "moec_vs_full_ft", "full_ft_vs_base") if k in next(iter(e["contexts"].values()))]
            lines += ["", "| context | " + " | ".join(cv) + " | " + " | ".join(f"{k} (points, t interval over seeds)" for k in pairs)
                      + " |", "|---|" + "---:|" * len(cv) + "---|" * len(pairs)]
            for c, r in e["contexts"].items():
                ci = lambda x: "" if x is None else f" [{x[0]:+.1f}, {x[1]:+.1f}]"  # noqa: E731
                lines.append(f"| `{c}` | " + " | ".join(f(r["mean"][v]) for v in cv) + " | "
                             + " | ".join(f"{r[k]['diff']:+.1f}{ci(r[k]['diff_ci95_seeds'])}" for k in pairs) + " |")
        if "task_contexts_moec_vs_base" in e:
            lines += ["", "| task @ context | trials | base | moec | moec +/- | McNemar p |", "|---|---:|---:|---:|---|---:|"]
            lines += [f"| {n} | {t['trials']} | {f(t['b'])} | {f(t['a'])} | +{t['wins']} / -{t['losses']} | "
                      f"{fmt_p(t['p_value'])} |" for n, t in e["task_contexts_moec_vs_base"].items()]
        if "tasks_moec_vs_base" in e:
            tb = e["trials_bar"]
            lines += ["", "| task | trials | base | moec | moec +/- | McNemar p | MoEC steps on experts |",
                      "|---|---:|---:|---:|---|---:|---:|"]
            lines += [f"| {n} | {t['trials']} | {f(t['b'])} | {f(t['a'])} | +{t['wins']} / -{t['losses']} | "
                      f"{fmt_p(t['p_value'])} | {100 * t['expert_step_share']:.0f} % |"
                      for n, t in e["tasks_moec_vs_base"].items()]
            lines += ["", f"- Per task p-values are one test per task, not corrected for the number of tasks. "
                          f"Tasks with base success strictly between 0 and 100 %: {tb['tasks_mixed']}, the fewest "
                          f"trials among them {tb['fewest_trials']} (issue #17 asks for at least {tb['min_trials']}: "
                          f"{'met' if tb['met'] else 'not met'})."]
        if e.get("groups"):
            gv = list(next(iter(e["groups"].values()))["mean"])
            label = {v: "+" + v[len("moec_w_"):] if v.startswith("moec_w_") else v for v in gv}
            lines += ["", "Per task group: mean ± std over the seeds of each seed's group mean"
                          + (" (Table 2's columns: the experts of each group enabled cumulatively, `moec_w_<group>`)"
                             if any(v.startswith("moec_w_") for v in gv) else "") + ".", "",
                      "| group | tasks | " + " | ".join(label[v] for v in gv) + " | moec +/- vs base | McNemar p |",
                      "|---|---:|" + "---:|" * len(gv) + "---|---:|"]
            for g, r in e["groups"].items():
                pb = r.get("moec_vs_base")
                lines.append(f"| {g} | {r['tasks']} | " + " | ".join(f"{f(r['mean'][v])} ± {f(r['std'][v])}" for v in gv)
                             + (f" | +{pb['wins']} / -{pb['losses']} | {fmt_p(pb['p_value'])} |" if pb else " | - | - |"))
            lines += ["", "- Per group p-values are one test per group, not corrected for the number of groups."]
        if e.get("experts_by_tag"):
            lines += ["", "Experts and the base controller on the experts' worlds, pooled over seeds: per subgoal tag, "
                          "the evaluation worlds that ran any expert of the tag, solved by MoEC and by the base "
                          "controller (same worlds and action noise). Descriptive: a world counts under every tag it "
                          "ran, and which later experts run depends on the earlier ones; `python -m "
                          "experiments.analysis.expert_attribution` pairs each world's first expert.", "",
                      "| tag | worlds | moec | base | moec +/- | McNemar p |", "|---|---:|---:|---:|---|---:|"]
            lines += [f"| {t} | {c['worlds']} | {c['successes']} | {c['ref_successes']} | +{c['wins']} / -{c['losses']} | "
                      f"{fmt_p(c['p_value'])} |" for t, c in e["experts_by_tag"].items()]
            lines.append("")
        elif e.get("runs_without_world_experts"):
            lines += ["", f"- {e['runs_without_world_experts']} of the runs do not record which experts each world ran "
                          "(`world_experts`, added after them), so the experts are not paired with the base on their "
                          "own worlds here; `python -m experiments.analysis.expert_attribution RUN_DIR ...` re-plays them."]
        if e.get("first_expert"):
            lines += ["", *first_expert.markdown(e["first_expert"], "### Each world's first expert against the base "
                                                                    "from the same step, pooled over seeds"), ""]
        elif e.get("runs_without_first_expert"):
            lines += [f"- {e['runs_without_first_expert']} of the runs do not record each world's first expert "
                          "(`first_expert`, added after them); `python -m experiments.analysis.expert_attribution RUN_DIR ...` "
                          "pairs them by re-playing."]
        if e.get("deaths"):
            lines += ["", "How the evaluation episodes died, summed over seeds (cause: what hurt the agent most over its "
                          "last 30 live steps; the head that chose the action on the dying step):", "",
                      report.death_table(e["deaths"]), ""]
        elif e.get("runs_without_world_death"):
            lines += [f"- {e['runs_without_world_death']} of the runs do not record what each death was "
                      "(`world_death`, added after them), so no death table here."]
        gains = [g for g in e["own_context_gain_points"] if g is not None]
        if gains:
            lines.append(f"- Inserted experts' own-context gain per seed: {', '.join(f'{g:+.1f}' for g in gains)} points "
                         f"(mean {np.mean(gains):+.1f}); merges per seed: {e['merges']}.")
        if e.get("own_context_subgoal_start"):
            g = e["own_context_subgoal_start"]
            lines.append(f"- Inserted experts' gain at the subgoal's start (held-out worlds of the context) per seed: "
                         f"{', '.join(f'{x:+.1f}' for x in g)} points (mean {np.mean(g):+.1f}).")
        if "own_context_deaths" in e:
            d = {k: np.mean(v) for k, v in e["own_context_deaths"].items()}
            lines.append(f"- Inserted experts' copies that died within the budget (mean over seeds), base head -> "
                         f"new head: own context {f(d['own_deaths_before'])} -> {f(d['own_deaths_after'])} %, fresh "
                         f"worlds of the context {f(d['fresh_deaths_before'])} -> {f(d['fresh_deaths_after'])} %.")
        lines.append("")
    if "own_context_by_tag" in pooled:
        lines += ["Heads by subgoal tag, pooled over seeds: how many were trained and inserted, and over the inserted "
                  "ones the mean success and deaths (the agent's health reached 0 within the budget) of the base head -> "
                  "the new head on the held-out copies of each head's failure state (report set) and on fresh worlds of "
                  "its context (`trained[].own` of each run). A gain on the copies that the fresh worlds do not match is "
                  "specific to C_fail's world, not its context (a reading: the held-out evaluation's worlds are fresh).", "",
                  "Where the runs used `adapt.ppo_starts=subgoal_start`, the fresh columns are held-out new worlds of the "
                  "context played to the subgoal's start, and the last column counts the inserted heads that gain at "
                  "least 15 points there.", "",
                  "| tag | trained | inserted | own copies: success | own copies: died | fresh worlds: success | "
                  "fresh worlds: died | heads >= +15 at the start |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for tag, t in pooled["own_context_by_tag"].items():
            fk = "start" if "start" in t else "fresh"  # issue #43's check: held-out worlds at the subgoal's start
            lines.append(f"| {tag} | {t.get('trained', '-')} | {t['heads']} | " + " | ".join(
                f"{f(t[k]['base'])} -> {f(t[k]['expert'])}" if t["heads"] and k in t else "-"
                for k in ("report", "report_deaths", fk, fk + "_deaths"))
                + f" | {t['subgoal_start']['heads_gaining_15'] if 'subgoal_start' in t else '-'} |")
        lines.append("")
    lines.append(f"Wall time per run: {', '.join(f'{w:.0f} s' for w in pooled['wall_s'])}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="finished run directories of one configuration")
    ap.add_argument("--out", type=Path, required=True, help="directory for results.json and report.md")
    a = ap.parse_args(argv)
    if len(a.runs) < 2:
        ap.error("give at least two runs (one per seed)")
    try:
        checks.writable_dir(a.out)
        pooled = pool([load(r) for r in a.runs])
    except ValueError as e:
        ap.error(str(e))
    save(a.out, pooled, markdown(pooled), "experiments.seeds", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
