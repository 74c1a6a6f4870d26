"""``report.md`` and PNG figures of a run, from its ``results.json`` content (nothing recomputed).

Tables: Table 1 (success % per group, mean +- std across tasks, one column per variant),
per-task success (Tables 7-15 layout), Table 2 (expert groups), Fig. 3 (memory size),
Fig. 4 / Table 6 (judge attribution by memory-size stage), Fig. 6 (expert count vs
adaptation steps, with and without merging), and the adaptation log.
"""
from __future__ import annotations

import json
import math
import os
import platform
import sys
from pathlib import Path

import numpy as np

from envs import tasks as task_lib
from envs.env import DAMAGE_SOURCES
from experiments.stats import bootstrap_diff_ci, fmt_p as _p, paired_counts, sign_test  # noqa: F401 (re-exported)
from moec_jax.adapt.deaths import death_counts
from moec_jax.adapt.evaluation import EXPERT_GROUPS
from moec_jax.adapt.starts import start_overlaps
from moec_jax.control.attribution import PAPER_STAGE_EDGES, PAPER_STAGE_LABELS, AttributionLog

LABELS = {"base": "Base (frozen, STEVE-1 role)", "full_ft": "Full fine-tune (monolithic)", "moec": "MoEC",
          "moec_no_merge": "MoEC without merging"}
# summary()'s variants and paired comparisons (name, reference): the headline pairs, then merging's effect (Fig. 6)
SUMMARY_VARIANTS = ("base", "full_ft", "moec", "moec_no_merge")
SUMMARY_PAIRS = (("moec", "base"), ("moec", "full_ft"), ("moec", "moec_no_merge"))


def protocol_evals(evals: dict, protocol: str, headline: str) -> dict:
    """The evaluations of one protocol under the plain variant names (``moec@rerun`` -> ``moec``)."""
    if protocol == headline:
        return {n: e for n, e in evals.items() if "@" not in n}
    tail = f"@{protocol}"
    return {n[: -len(tail)]: e for n, e in evals.items() if n.endswith(tail)}


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _groups_in(evals: dict) -> list[str]:
    seen = set()
    for e in evals.values():
        seen |= set(e.get("groups", {}))
    return [g for g in task_lib.GROUPS if g in seen]


def table1(evals: dict, names: list[str]) -> str:
    names = [n for n in names if n in evals and "groups" in evals[n]]
    head = "| group | tasks | " + " | ".join(LABELS.get(n, n) for n in names) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(names)]
    for g in _groups_in(evals):
        cells = []
        for n in names:
            r = evals[n]["groups"].get(g)
            spread = f" ± {100 * r['std']:.1f}" if r is not None and r["tasks"] >= 2 else ""  # no spread of one task
            cells.append("-" if r is None else f"{100 * r['mean']:.1f}{spread}")
        k = evals[names[0]]["groups"][g]["tasks"]
        lines.append(f"| {g} | {k} | " + " | ".join(cells) + " |")
    avg = [np.mean([t["success_rate"] for t in evals[n]["tasks"].values()]) for n in names]
    lines.append("| **all tasks** | " + str(len(evals[names[0]]["tasks"])) + " | "
                 + " | ".join(f"**{100 * a:.1f}**" for a in avg) + " |")
    return "\n".join(lines)


def per_task(evals: dict, names: list[str], order: list[str] | None = None) -> str:
    """Per-task success % of each of ``names``, rows in ``order`` (the run's task order; results.json sorts
    its keys) or the evaluation's own."""
    names = [n for n in names if n in evals and "tasks" in evals[n]]
    lines = ["| task | group | trials | " + " | ".join(LABELS.get(n, n) for n in names) + " | MoEC steps on experts |",
             "|---|---|---:|" + "---:|" * len(names) + "---:|"]
    tasks = evals[names[0]]["tasks"]
    for t in [t for t in order if t in tasks] + [t for t in tasks if t not in order] if order else tasks:
        r = tasks[t]
        cells = [_pct(evals[n]["tasks"][t]["success_rate"]) for n in names]
        m = evals.get("moec", {}).get("tasks", {}).get(t, {})
        exp = m.get("expert_steps", 0)
        tot = exp + m.get("base_steps", 0) + m.get("macro_steps", 0)
        lines.append(f"| {t} | {r['group']} | {r['trials']} | " + " | ".join(cells)
                     + f" | {exp}/{tot} |")
    return "\n".join(lines)


def paired(evals: dict, name: str, ref: str = "base") -> dict | None:
    """Paired comparison of ``name`` against ``ref`` on the same evaluation worlds (same seeds): worlds
    only ``name`` solved (wins), only ``ref`` solved (losses), the exact McNemar p-value and a bootstrap
    95 % interval of the difference in success rate."""
    a, b = evals.get(name, {}).get("world_success"), evals.get(ref, {}).get("world_success")
    if a is None or b is None or len(a) != len(b):
        return None
    wins = sum(x and not y for x, y in zip(a, b))
    losses = sum(y and not x for x, y in zip(a, b))
    p = sign_test(wins, losses)
    return {"wins": wins, "losses": losses, "both": sum(x and y for x, y in zip(a, b)), "worlds": len(a),
            "p": p, "p_value": p, "diff": float(np.mean(a) - np.mean(b)) if a else 0.0,
            "diff_ci95": bootstrap_diff_ci(a, b)}


def _world_records(evals: dict, name: str, ref: str):
    """(``name``'s world_experts, its world_success, ``ref``'s world_success), or None where any is missing or
    their lengths differ."""
    a, b = evals.get(name, {}), evals.get(ref, {})
    used, ok_a, ok_b = a.get("world_experts"), a.get("world_success"), b.get("world_success")
    if used is None or ok_a is None or ok_b is None or not len(used) == len(ok_a) == len(ok_b):
        return None
    return used, ok_a, ok_b


def expert_attribution(evals: dict, name: str = "moec", ref: str = "base") -> dict | None:
    """Each memory slot against the base controller on the worlds it was routed in: ``name``'s evaluation
    records which slots every world ran (``world_experts``) and ``ref``'s plays the same worlds with the
    same resets and action noise, so the two episodes of a world are the same until its first expert runs.
    Per slot (str): its ``worlds``, ``name``'s ``successes`` and ``ref``'s (``ref_successes``) on them, wins
    / losses and the exact McNemar p; ``alone``: the same on the worlds that ran this slot and no other.
    Descriptive, not one head's counterfactual: which worlds run a slot after the first expert depends on
    what the earlier experts did, and a world's outcome includes every routing decision after the episodes
    part (``python -m experiments.analysis.expert_attribution`` pairs each world's *first* expert, fixed before
    they part).  ``none``: the worlds that ran no slot, where both evaluations should play the same
    episode (wins = losses = 0 is consistent with that).  None when either evaluation lacks the per-world
    records."""
    rec = _world_records(evals, name, ref)
    if rec is None:
        return None
    used, ok_a, ok_b = rec
    slots = sorted({r[0] for rows in used for r in rows})
    out = {}
    for k in slots:
        mine = [w for w, rows in enumerate(used) if any(r[0] == k for r in rows)]
        alone = [w for w in mine if len(used[w]) == 1]
        out[str(k)] = paired_counts([ok_a[w] for w in mine], [ok_b[w] for w in mine]) | {
            "alone": paired_counts([ok_a[w] for w in alone], [ok_b[w] for w in alone])}
    none = [w for w, rows in enumerate(used) if not rows]
    return {"slots": out, "none": paired_counts([ok_a[w] for w in none], [ok_b[w] for w in none])}


def tag_worlds(evals: dict, slot_tag: dict, name: str = "moec", ref: str = "base") -> dict | None:
    """Per subgoal tag (``slot_tag``: memory slot -> tag, e.g. ``results["adaptation"]["memory"]``'s), the
    worlds that ran any expert of that tag (a world counts once per tag), as ``{"success": [...], "ref":
    [...]}`` outcome lists of ``name`` and ``ref`` (to pool over seeds with :func:`paired_counts`); ``none``
    the worlds that ran no expert.  None without ``world_experts``."""
    rec = _world_records(evals, name, ref)
    if rec is None:
        return None
    used, ok_a, ok_b = rec
    by_tag: dict = {}
    for w, rows in enumerate(used):
        for tag in sorted({slot_tag.get(int(r[0]), f"slot {r[0]}") for r in rows}):
            t = by_tag.setdefault(tag, {"success": [], "ref": []})
            t["success"].append(ok_a[w])
            t["ref"].append(ok_b[w])
    none = [w for w, rows in enumerate(used) if not rows]
    return {"by_tag": by_tag, "none": {"success": [ok_a[w] for w in none], "ref": [ok_b[w] for w in none]}}


def slot_tags(memory_summary: dict) -> dict:
    """slot -> subgoal tag from ``results["adaptation"]["memory"]`` (``moec_jax.adapt.memory_summary``)."""
    return {int(e["slot"]): tag for tag, rows in (memory_summary or {}).items() for e in rows}


def summary(evals: dict, adaptation: dict, protocol: str = "held_out") -> dict:
    """The headline numbers of a run (``results.json["summary"]``): mean success over tasks per
    variant, the paired comparisons (``SUMMARY_PAIRS``: MoEC vs base, vs full fine-tuning and vs its arm without
    merging, where each was evaluated), merges, the protocol."""
    # fsum: the same mean whatever the tasks' order (a run's order, or results.json's sorted keys).
    out = {n: math.fsum(t["success_rate"] for t in evals[n]["tasks"].values()) / len(evals[n]["tasks"])
           for n in SUMMARY_VARIANTS if n in evals and "tasks" in evals[n]}
    pairs = {}
    for name, ref in SUMMARY_PAIRS:
        pr = paired(evals, name, ref)
        if pr is not None:
            pairs[f"{name}_vs_{ref}"] = {k: pr[k] for k in ("wins", "losses", "p_value", "diff", "diff_ci95")}
    out["paired"] = pairs
    out["merges"] = int(sum(len(h.get("merges", [])) for h in adaptation.get("rounds", [])))
    out["own_context"] = own_context_summary(adaptation)
    heads = [t["start_worlds"]["hashes"] for h in adaptation.get("rounds", []) for t in h.get("trained", [])
             if "hashes" in t.get("start_worlds", {})]
    if heads:  # issue #43: the PPO banks, decision and report sets and the evaluations share no world
        ev = [x for e in evals.values() if isinstance(e, dict) for x in e.get("world_hash", [])]
        out["own_context"]["overlaps"] = start_overlaps(heads, ev)
    first = first_expert_pooled(evals, adaptation)
    out["experts"] = [{**{k: r.get(k) for k in ("round", "subgoal", "own_before", "own_after", "fresh_before",
                                                 "fresh_after", "inserted", "eval_episodes", "eval_successes",
                                                 "eval_vs_base", "first_vs_base")},
                       # the subgoal-start check (issue #43), where the run made it
                       **{k: r[k] for k in ("start_before", "start_after", "ppo_distinct_starts") if r.get(k) is not None}}
                      for r in expert_rows(adaptation, evals.get("moec"), expert_attribution(evals), first)]
    if first is not None:
        out["first_expert"] = {k: first[k] for k in ("first_all", "first_agree")} | {
            "deaths_by_depth": first["deaths_by_depth"]["all"], "deaths_by_cause": first["deaths_by_cause"]["all"]}
    dead = death_table_counts(evals)
    if dead:
        out["deaths"] = dead
    out["protocol"] = protocol
    return out


def death_table_counts(evals: dict, names=("base", "full_ft", "moec")) -> dict:
    """Per evaluation in ``names`` that records ``world_death``: ``adapt.deaths.death_counts`` of its worlds."""
    return {n: death_counts(evals[n]["world_death"]) for n in names if n in evals and "world_death" in evals[n]}


def death_table(counts: dict) -> str:
    """Markdown of :func:`death_table_counts`: per evaluation the deaths, by cause and by the head acting."""
    def on_expert(c):
        sub = c.get("expert_subgoal") or {}
        return ", ".join(f"{t} {sum(k.values())} ({', '.join(f'{s} {n}' for s, n in k.items() if n)})"
                         for t, k in sorted(sub.items(), key=lambda tk: -sum(tk[1].values()))) or "-"  # most first
    lines = ["| evaluation | died | " + " | ".join(DAMAGE_SOURCES) + " | dying step: expert | base head | macro "
             "| expert in last 30 steps | experts' subgoals on the dying step (causes) |",
             "|---|---:|" + "---:|" * (len(DAMAGE_SOURCES) + 4) + "---|"]
    for n, c in counts.items():
        lines.append(f"| {n} | {c['died']} | " + " | ".join(str(c["cause"][s]) for s in DAMAGE_SOURCES)
                     + f" | {c['by']['expert']} | {c['by']['base']} | {c['by']['macro']} | {c['expert_in_window']} | "
                     f"{on_expert(c)} |")
    return "\n".join(lines)


def first_expert_pooled(evals: dict, adaptation: dict) -> dict | None:
    """Each world's first expert against the base from the same step (``experiments.analysis.first_expert.pool`` of the
    ``moec`` and ``base`` evaluations' ``first_expert`` records), with ``by_slot`` (the same counts per
    memory slot); None for runs without the records."""
    from experiments.analysis import first_expert
    got = first_expert.from_evals(evals, slot_tags(adaptation.get("memory")))
    if got is None:
        return None
    rows, agree = got
    return first_expert.pool(rows, agree) | {"by_slot": {
        str(k): first_expert.first_expert_counts([r for r in rows if r["slot"] == k]) for k in sorted({r["slot"] for r in rows})}}


def _refusal(t: dict) -> str | None:
    """Why the insertion policy refused a trained head (``trained[]`` record): "not better" or "dies more" on
    its decision copies (``moec_jax.adapt.rounds.insertion_decision``); None if it was admitted, or for records
    made before the decision was recorded."""
    if t.get("admitted", True):
        return None
    return "not better" if not t.get("better_on_decide") else "dies more"


def expert_rows(adaptation: dict, evaluation: dict | None = None, attribution: dict | None = None,
                first: dict | None = None) -> list[dict]:
    """One row per trained head (every round): subgoal, context in words, PPO's learning curve, the
    own-context check (base vs new head on held-out copies of C_fail and on fresh worlds of the
    context), whether it was inserted, and, with ``evaluation`` (MoEC's frozen evaluation), the
    subgoal episodes routed to it there, its successes and steps (for the head that holds its slot
    at the end: the last one inserted there, if still live); with ``attribution``
    (:func:`expert_attribution`), that head against the base controller on the worlds it was routed in
    (``eval_vs_base``); with ``first`` (:func:`first_expert_pooled`), on the worlds where it was the first
    expert, from that step on (``first_vs_base``: subgoal and task counts)."""
    rows = []
    holder = {}
    for h in adaptation.get("rounds", []):
        for t in h.get("trained", []):
            own = t.get("own") or {}
            ppo = t.get("ppo", {})
            curve = (ppo.get("curve") or {}).get("success_rate")
            rows.append({"round": h.get("round"), "task": t.get("task"), "subgoal": t.get("subgoal"),
                         "context": t.get("context"), "inserted": t.get("inserted"), "slot": t.get("slot"),
                         "refused": _refusal(t),
                         "ppo_success_last": ppo.get("success_rate"), "ppo_episodes_total": ppo.get("episodes_total"),
                         "ppo_episode_cap": ppo.get("episode_cap"), "ppo_curve": curve,
                         "own_before": t.get("own_before"), "own_after": t.get("own_after"),
                         "fresh_before": own.get("fresh", {}).get("base"), "fresh_after": own.get("fresh", {}).get("expert"),
                         "start_before": own.get("start", {}).get("base"), "start_after": own.get("start", {}).get("expert"),
                         "start_worlds": t.get("start_worlds"), "ppo_distinct_starts": ppo.get("distinct_starts"),
                         "budget": own.get("budget"), **_own_deaths(own)})
            if t.get("slot") is not None:
                holder[t["slot"]] = len(rows) - 1
    freed = {m.get("freed") for h in adaptation.get("rounds", []) for m in h.get("merges", [])}
    used = (evaluation or {}).get("experts", {})
    for slot, i in holder.items():
        e = used.get(str(slot)) if evaluation is not None else None
        if evaluation is not None:
            e = e or {"episodes": 0, "successes": 0, "steps": 0}
            rows[i].update(eval_episodes=e["episodes"], eval_successes=e["successes"], eval_steps=e["steps"],
                           merged_away=slot in freed)
        if attribution is not None:
            rows[i]["eval_vs_base"] = attribution["slots"].get(str(slot))
        if first is not None:
            rows[i]["first_vs_base"] = first["by_slot"].get(str(slot))
    return rows


def _own_deaths(own: dict) -> dict:
    """Death rates of the base head and the new head on the report copies of C_fail and the fresh worlds
    (``own["deaths"]``, recorded since the own-context check counts them; None for older runs)."""
    d = own.get("deaths") or {}
    return {"own_deaths_before": d.get("report", {}).get("base"), "own_deaths_after": d.get("report", {}).get("expert"),
            "fresh_deaths_before": d.get("fresh", {}).get("base"), "fresh_deaths_after": d.get("fresh", {}).get("expert"),
            "start_deaths_before": d.get("start", {}).get("base"), "start_deaths_after": d.get("start", {}).get("expert")}


def expert_table(adaptation: dict, evaluation: dict | None = None, attribution: dict | None = None,
                 first: dict | None = None) -> str:
    """Markdown of :func:`expert_rows`, with the mean gain over the inserted heads."""
    rows = expert_rows(adaptation, evaluation, attribution, first)
    if not rows:
        return "No head was trained."
    f = lambda x: "-" if x is None else f"{100 * x:.0f}"  # noqa: E731

    def curve(c):
        if not c:
            return "-"
        q = max(1, len(c) // 4)  # mean PPO success over each quarter of the updates
        return " / ".join(f"{100 * np.mean(c[i:i + q]):.0f}" for i in range(0, len(c), q))

    def routed(r):
        if "eval_episodes" not in r:
            return "-"
        n = r["eval_episodes"]
        return f"{n} ({100 * r['eval_successes'] / n:.0f} %), {r['eval_steps']} steps" if n else "0"

    def vs_base(r):
        a = r.get("eval_vs_base")
        if not a:
            return "-"
        return (f"{a['worlds']}: {a['successes']} vs {a['ref_successes']} (+{a['wins']}/-{a['losses']}, "
                f"p = {_p(a['p_value'])}); alone {a['alone']['worlds']}: {a['alone']['successes']} vs "
                f"{a['alone']['ref_successes']}")

    def as_first(r):
        a = r.get("first_vs_base")
        if not a or not a["task"]["worlds"]:
            return "-"
        sub, t = a["subgoal"], a["task"]
        return (f"{t['worlds']}: subgoal {sub['successes']} vs {sub['ref_successes']}, task {t['successes']} vs "
                f"{t['ref_successes']} (+{t['wins']}/-{t['losses']}, p = {_p(t['p_value'])})")

    cols = first is not None
    deaths = any(r["own_deaths_before"] is not None for r in rows)
    at_start = any(r.get("start_before") is not None for r in rows)
    if at_start:  # issue #43's check: the fresh column holds the held-out worlds at the subgoal's start
        rows = [{**r, "fresh_before": r["start_before"], "fresh_after": r["start_after"],
                 "fresh_deaths_before": r["start_deaths_before"], "fresh_deaths_after": r["start_deaths_after"]}
                for r in rows]

    def died(r):
        return (f"{f(r['own_deaths_before'])} -> {f(r['own_deaths_after'])} / "
                f"{f(r['fresh_deaths_before'])} -> {f(r['fresh_deaths_after'])}")
    lines = ["Success % of the base head -> the new head on held-out copies of the failure state (report set) and "
             + ("on held-out new worlds of the same task and context played to the failing subgoal's start (the "
                "'fresh' column; disjoint from the head's PPO worlds)" if at_start else
                "on fresh worlds of the same context") + "; each within the subgoal's failure budget. PPO curve: mean success "
             "of the finished PPO episodes per quarter of the updates. Routed: subgoal episodes MoEC's evaluation "
             "routed to the head (its success, its steps). Its worlds: the evaluation worlds that ran the head, "
             "solved by MoEC vs by the base controller on the same worlds and noise (+wins/-losses, exact McNemar p; "
             "alone: the worlds that ran no other head; descriptive: see the note below)."
             + (" Died: % of the same copies (report / fresh) where the agent died within the budget, base head -> "
                "new head." if deaths else "")
             + (" As first expert: the worlds where it was the first expert to run, its subgoal completed and the "
                "task solved by MoEC vs by the base from that step on (the counterfactual below)." if cols else ""), "",
             "| round | task | subgoal | context | PPO curve | own: base -> expert | fresh: base -> expert "
             + ("| died, own / fresh " if deaths else "")
             + "| inserted | routed in evaluation | its worlds: MoEC vs base |" + (" as first expert: MoEC vs base |" if cols else ""),
             "|---:|---|---|---|---|---:|---:|" + ("---:|" if deaths else "") + "---|---|---|" + ("---|" if cols else "")]
    for r in rows:
        c = r["context"] or {}
        ctx = f"{c.get('biome', '?')}, t={c.get('time', '?')}, {c.get('below_surface', '?')} below surface"
        lines.append(f"| {r['round']} | {r['task']} | {r['subgoal']} | {ctx} | {curve(r['ppo_curve'])} | "
                     f"{f(r['own_before'])} -> {f(r['own_after'])} | {f(r['fresh_before'])} -> {f(r['fresh_after'])} | "
                     + (f"{died(r)} | " if deaths else "") + f"{'yes' if r['inserted'] else 'no' + (' (' + r['refused'] + ')' if r.get('refused') else '')} | {routed(r)} | {vs_base(r)} |" + (f" {as_first(r)} |" if cols else ""))
    s = own_context_summary(adaptation)
    if "inserted" in s:
        i = s["inserted"]
        fk, fw = ("start", "at the subgoal's start") if "start_before" in i else ("fresh", "fresh worlds")
        lines += ["", f"Inserted heads ({i['n']}): own context {100 * i['own_before']:.1f}% -> {100 * i['own_after']:.1f}% "
                  f"({i['gain_points']:+.1f} points), {fw} {100 * i[fk + '_before']:.1f}% -> "
                  f"{100 * i[fk + '_after']:.1f}%" + (f" ({i['subgoal_start']:+.1f} points)." if fk == "start" else ".")
                  + (f" Died within the budget: own context {100 * i['own_deaths_before']:.1f}% -> "
                     f"{100 * i['own_deaths_after']:.1f}%, {fw} {100 * i[fk + '_deaths_before']:.1f}% -> "
                     f"{100 * i[fk + '_deaths_after']:.1f}%." if "own_deaths_before" in i and fk + "_deaths_before" in i
                     else "")]
    return "\n".join(lines)


def attribution_note(evals: dict) -> list[str]:
    """The unrouted worlds' check of :func:`expert_attribution`, as report lines ([] without the records)."""
    at = expert_attribution(evals)
    if at is None:
        return []
    n = at["none"]
    same = n["wins"] == 0 and n["losses"] == 0
    return [f"On the {n['worlds']} evaluation worlds that ran no expert, MoEC solved {n['successes']} and the base "
            f"controller {n['ref_successes']} (+{n['wins']}/-{n['losses']})"
            + (": consistent with both playing the same episode there. On a head's worlds the difference is the "
               "memory's (every routing decision after the first expert's), not that head's alone; the "
               "first-expert pairing (below where the run recorded it, else `python -m experiments.analysis.expert_attribution`) "
               "is the counterfactual." if same
               else ": **they differ although no expert ran**, so something other than routing differs between "
                    "the two evaluations and the per-head differences above cannot be read as the experts' doing."),
            ""]


OWN_KEYS = ("own_before", "own_after", "fresh_before", "fresh_after", "start_before", "start_after")
DEATH_KEYS = ("own_deaths_before", "own_deaths_after", "fresh_deaths_before", "fresh_deaths_after",
              "start_deaths_before", "start_deaths_after")


def own_context_summary(adaptation: dict) -> dict:
    """Mean own-context success of the base head and of the new heads on the report copies of C_fail and on the
    fresh worlds of the context (``fresh``: new worlds at the spawn; ``start``: held-out worlds at the subgoal's
    start, ``adapt.ppo_starts=subgoal_start``, issue #43), over every trained head and over the inserted ones;
    ``gain_points`` on the C_fail copies and ``subgoal_start`` (expert minus base at the subgoal's start, points)
    where recorded; with the mean death rates on the same copies where the run records them."""
    rows = [r for r in expert_rows(adaptation) if r["own_before"] is not None]
    out = {"heads": len(rows)}
    for name, sel in (("all", rows), ("inserted", [r for r in rows if r["inserted"]])):
        if sel:
            out[name] = {"n": len(sel), **{k: float(np.mean([r[k] for r in sel])) for k in OWN_KEYS
                                           if all(r.get(k) is not None for r in sel)}}
            out[name]["gain_points"] = 100 * (out[name]["own_after"] - out[name]["own_before"])
            if "start_after" in out[name]:
                out[name]["subgoal_start"] = 100 * (out[name]["start_after"] - out[name]["start_before"])
            if all(r["own_deaths_before"] is not None for r in sel):  # runs that record the copies' deaths
                out[name].update({k: float(np.mean([r[k] for r in sel])) for k in DEATH_KEYS
                                  if all(r.get(k) is not None for r in sel)})
    return out


def verdict(evals: dict) -> str:
    """Does MoEC reach at least the base controller in every group, and exceed it on average?"""
    if "moec" not in evals or "base" not in evals:
        return ""
    groups = _groups_in(evals)
    m, b = ({g: evals[n]["groups"][g]["mean"] for g in groups} for n in ("moec", "base"))
    worse = [g for g in groups if m[g] < b[g] - 1e-9]
    better = [g for g in groups if m[g] > b[g] + 1e-9]
    zero = [g for g in groups if abs(m[g]) < 1e-9 and abs(b[g]) < 1e-9]
    tied = [g for g in groups if abs(m[g] - b[g]) <= 1e-9 and g not in zero]
    avg = {n: np.mean([t["success_rate"] for t in evals[n]["tasks"].values()]) for n in ("base", "moec")}
    lines = [f"- Mean success over tasks: base {100 * avg['base']:.1f}%, MoEC {100 * avg['moec']:.1f}%."]
    if worse:
        lines.append(f"- **MoEC is below the base controller in {', '.join(worse)}**: the paper's claim "
                     "(MoEC >= base in every group) does not hold in this run.")
    lines.append(f"- By group: MoEC above the base in {len(better)} ({', '.join(better) or '-'}), tied in {len(tied)}"
                 f"{' (' + ', '.join(tied) + ')' if tied else ''}, below in {len(worse)}; in {len(zero)} groups "
                 f"both solve nothing ({', '.join(zero) or '-'}), which is no evidence either way.")
    if avg["moec"] <= avg["base"]:
        lines.append("- **MoEC is not higher on average** in this run.")
    for n, ref in (("moec", "base"), ("full_ft", "base"), ("moec", "full_ft")):
        pr = paired(evals, n, ref)
        if pr is not None:
            other = "the base controller" if ref == "base" else LABELS[ref]
            lines.append(f"- Paired with {other} on the same {pr['worlds']} worlds, {LABELS[n]} solved "
                         f"{pr['wins']} that it did not and missed {pr['losses']} that it solved "
                         f"(both solved {pr['both']}); exact McNemar p = {_p(pr['p'])}, difference "
                         f"{100 * pr['diff']:+.1f} points, bootstrap 95 % interval [{100 * pr['diff_ci95'][0]:+.1f}, "
                         f"{100 * pr['diff_ci95'][1]:+.1f}]"
                         + (" -- **not significant**: the difference is within trial noise." if pr["p"] >= 0.05
                            else "."))
    return "\n".join(lines)


def _axes(w: float, h: float):
    """A figure on an Agg canvas (no pyplot state) and its axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _save(fig, path: Path) -> None:
    """PNG written to a temporary name, then renamed (a figure is never half-written)."""
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=120, format="png")
    os.replace(tmp, path)


def fig_groups(evals: dict, names: list[str], path: Path) -> None:
    names = [n for n in names if n in evals and "groups" in evals[n]]
    groups = _groups_in(evals)
    x = np.arange(len(groups))
    w = 0.8 / max(1, len(names))
    fig, ax = _axes(max(6, 1.1 * len(groups)), 3.6)
    for i, n in enumerate(names):
        m = [100 * evals[n]["groups"][g]["mean"] for g in groups]
        s = [100 * evals[n]["groups"][g]["std"] for g in groups]
        ax.bar(x + (i - (len(names) - 1) / 2) * w, m, w, yerr=s, capsize=2, label=LABELS.get(n, n))
    ax.set_xticks(x, groups, rotation=30, ha="right")
    ax.set_ylabel("success % (mean ± std over tasks)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title("Table 1 in VoxelCraft: success by task group")
    _save(fig, path)


def fig_counts(adaptation: dict, path: Path) -> None:
    fig, ax = _axes(5, 3.2)
    # The arm without merging first, dashed and below: the two curves are one until the first merge, and a
    # merge at the last pass only shows as a point, so each label carries its arm's final count.
    for key, label, style in (("count_curve_no_merge", "without merging", dict(ls="--", lw=2.5, zorder=1)),
                              ("count_curve", "with merging (MoEC)", dict(lw=1.2, zorder=2, marker=".", ms=5))):
        c = adaptation.get(key)
        if c:
            c = np.asarray([[0, 0]] + list(c))
            ax.step(c[:, 0], c[:, 1], where="post", label=f"{label}: {int(c[-1, 1])} at the end", **style)
    ax.set_xlabel("adaptation environment steps")
    ax.set_ylabel("live experts")
    ax.set_title("Fig. 6: expert count during adaptation")
    ax.legend(fontsize=8)
    _save(fig, path)


def judge_note(name: str, e: dict) -> str:
    """Where an evaluation's verdicts came from; says so loudly when an LLM judge fell back."""
    j = e.get("judge") or {}
    counts = j.get("counts", {})
    total = sum(counts.values())
    if not total:
        return f"`{name}`: no verdicts (no failure was judged)."
    parts = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    fb = counts.get("fallback", 0)
    if j.get("backend") == "llm" and fb:
        why = ", ".join(f"{k} x{v}" for k, v in sorted(j.get("fallback_reasons", {}).items()))
        head = ("**All verdicts fell back to the rule judge**" if fb == total
                else f"**{fb} of {total} verdicts fell back to the rule judge**")
        return f"`{name}` (LLM judge): {head} ({why}); so this column is not an LLM-judge result. Sources: {parts}."
    return f"`{name}` ({j.get('backend', 'rule')} judge): {total} verdicts ({parts})."


def adaptation_judge_note(ad: dict) -> str:
    counts, reasons = {}, {}
    for h in ad.get("rounds", []):
        for k, v in (h.get("judge") or {}).get("counts", {}).items():
            counts[k] = counts.get(k, 0) + v
        for k, v in (h.get("judge") or {}).get("fallback_reasons", {}).items():
            reasons[k] = reasons.get(k, 0) + v
    if not counts:
        return "Judge verdicts in adaptation: none recorded."
    line = "Judge verdicts in adaptation: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + "."
    if counts.get("fallback"):
        line += (f" **{counts['fallback']} fell back to the rule judge** ("
                 + ", ".join(f"{k} x{v}" for k, v in sorted(reasons.items())) + ").")
    return line


def attribution_log(adaptation: dict) -> AttributionLog:
    log = AttributionLog()
    for e in adaptation.get("attribution", []):  # [psi, code, memory size, round(, source)]
        log.add(e[0], e[1], memory_size=e[2], stage=e[3], source=e[4] if len(e) > 4 else "rule")
    return log


def fig_attribution(log: AttributionLog, path: Path) -> None:
    sh = log.shares()
    stages = list(sh)
    fig, ax = _axes(4.5, 3.2)
    plan = [100 * sh[s]["planning"] for s in stages]
    ctrl = [100 * sh[s]["control"] for s in stages]
    ax.bar(stages, ctrl, label="control")
    ax.bar(stages, plan, bottom=ctrl, label="planning")
    ax.set_ylabel("% of judged failures")
    ax.set_title("Fig. 4: judge attribution by stage")
    ax.legend(fontsize=8)
    _save(fig, path)


def fig_memory_size(evals: dict, path: Path) -> list[tuple[int, float]]:
    pts = sorted((int(n.rsplit("_", 1)[1]), e) for n, e in evals.items() if n.startswith("moec_mem_") and "tasks" in e)
    if not pts:
        return []
    fig, ax = _axes(5, 3.2)
    tasks = list(pts[0][1]["tasks"])
    for t in tasks:
        ax.plot([p for p, _ in pts], [100 * e["tasks"][t]["success_rate"] for _, e in pts], marker="o", label=t)
    ax.set_xlabel("experts kept (%)")
    ax.set_ylabel("success %")
    ax.set_title("Fig. 3: expert-memory size")
    ax.legend(fontsize=6, ncol=2)
    _save(fig, path)
    return [(p, float(np.mean([t["success_rate"] for t in e["tasks"].values()]))) for p, e in pts]


def adaptation_table(adaptation: dict) -> str:
    lines = ["| round | adaptation success % | control failures | planning failures | growth candidates | "
             "trained | inserted | merges | experts | env steps |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for h in adaptation["rounds"]:
        lines.append(f"| {h['round']} | {100 * h['success_rate']:.1f} | {h['control']} | {h['planning']} | "
                     f"{h['growth_candidates']} | {len(h['trained'])} | {len(h['inserted'])} | {len(h['merges'])} | "
                     f"{h['experts']} | {h['env_steps']} |")
    return "\n".join(lines)


def merge_gate_table(adaptation: dict, delta_merge: float, gamma_merge: float) -> str:
    """Eq. 23's two gates for the closest same-subgoal pairs at the end of every round (``merge_gates``
    of the round history): why experts did or did not merge.  Empty when no round recorded any pair."""
    rows = [(h, x) for h in adaptation.get("rounds", []) for x in h.get("merge_gates") or []]
    if not rows:
        return ""
    yes = lambda b: "yes" if b else "no"  # noqa: E731
    lines = [f"Same-subgoal pairs left at the end of each round, closest first. A pair is eligible when cos(z_bar) > "
             f"delta_merge = {delta_merge:g} **and** |s_i - s_j| < gamma = {gamma_merge:g} (Eq. 23; s = rolling success "
             "rate over the last N episodes). A consolidation pass runs at an idle point of a round once T_c "
             "environment steps have passed (\"passes\": how many ran in that round) and merges disjoint eligible "
             "pairs, closest first; a pair eligible at the end of a round is merged at the next pass.", "",
             "| round | passes | subgoal | slots | cos(z_bar) | success s_i / s_j | close | reliable |",
             "|---:|---:|---|---|---:|---|---|---|"]
    for h, x in rows:
        lines.append(f"| {h['round']} | {h.get('consolidation_passes', '-')} | {x['subgoal']} | {x['slots'][0]}, "
                     f"{x['slots'][1]} | {x['cos']:.3f} | {x['success'][0]:.2f} / {x['success'][1]:.2f} | "
                     f"{yes(x['close'])} | {yes(x['reliable'])} |")
    return "\n".join(lines)


def context_table(evals: dict) -> str | None:
    """Success % per protocol and context (``envs.contexts``) of the base, full fine-tuning and MoEC, from
    their evaluations' ``contexts``; None where no evaluation played named contexts."""
    rows = []
    for name, e in evals.items():
        variant, _, protocol = name.partition("@")
        if variant in ("base", "full_ft", "moec") and "contexts" in e:
            for c, v in e["contexts"].items():
                rows.append((protocol or "headline", c, variant, v))
    if not rows:
        return None
    cells = {}
    for protocol, c, variant, v in rows:
        cells.setdefault((protocol, c), {})[variant] = v
    cols = [v for v in ("base", "full_ft", "moec") if any(v in d for d in cells.values())]
    out = ["| protocol | context | worlds | " + " | ".join(cols) + " |", "|---|---|---:|" + "---:|" * len(cols)]
    for (protocol, c), d in cells.items():
        n = next(iter(d.values()))["worlds"]
        out.append(f"| {protocol} | `{c}` | {n} | " + " | ".join(_pct(d[v]["success_rate"]) if v in d else "-"
                                                                for v in cols) + " |")
    return "\n".join(out)


def context_section(evals: dict) -> list[str]:
    table = context_table(evals)
    return [] if table is None else ["## Per context (success %)", "",
                                     "Each world's context is in `world_context` of `evals/*.json`; "
                                     "`envs.contexts` says what each one moves.", "", table, ""]


def protocol_notes(results: dict) -> list[str]:
    """One line per further evaluation protocol (``results["summaries"]``): means and the paired tests."""
    lines = []
    for p, sm in (results.get("summaries") or {}).items():
        if p == results.get("summary", {}).get("protocol"):
            continue
        means = ", ".join(f"{n} {100 * sm[n]:.1f}%" for n in SUMMARY_VARIANTS if n in sm)
        pairs = "; ".join(f"{k.replace('_vs_', ' vs ')}: +{v['wins']} / -{v['losses']}, p = {_p(v['p_value'])}, "
                          f"interval [{100 * v['diff_ci95'][0]:+.1f}, {100 * v['diff_ci95'][1]:+.1f}]"
                          for k, v in sm.get("paired", {}).items())
        lines += [f"- Protocol `{p}`: {means}; {pairs}.", ""]
    return lines


def merge_effect(results: dict, cfg) -> list[str]:
    """Report lines for merging's effect on the tasks (App. B.4 / Fig. 6: merging constrains memory growth "with
    no noticeable impact on task performance"): MoEC against its arm without merging (``moec_no_merge``, the
    ``no_merge`` ablation) on the same worlds, per protocol; [] when the run did not evaluate that arm."""
    ev = results["evaluations"]
    lines = []
    for p in cfg.protocols:
        sub = protocol_evals(ev, p, cfg.protocol)
        if "moec_no_merge" not in sub or "moec" not in sub:
            continue
        a, b = sub["moec"], sub["moec_no_merge"]
        if "same_episode_as" in b:
            lines.append(f"- Protocol `{p}`: nothing merged, so the arm without merging is MoEC's adaptation and "
                         f"its evaluation is MoEC's ({a.get('experts_live', '?')} live experts).")
            continue
        pr = paired(sub, "moec", "moec_no_merge")
        if pr is None:  # an evaluation without world_success (made before it was recorded)
            continue
        lines.append(f"- Protocol `{p}`: MoEC {100 * np.mean(a['world_success']):.1f} % with "
                     f"{a.get('experts_live', '?')} live experts, without merging "
                     f"{100 * np.mean(b['world_success']):.1f} % with {b.get('experts_live', '?')}; paired on the "
                     f"same {pr['worlds']} worlds +{pr['wins']} / -{pr['losses']} for MoEC, exact McNemar p = "
                     f"{_p(pr['p'])}, difference {100 * pr['diff']:+.1f} points, bootstrap 95 % interval "
                     f"[{100 * pr['diff_ci95'][0]:+.1f}, {100 * pr['diff_ci95'][1]:+.1f}].")
    if not lines:
        return []
    return ["### Merging and task performance", "",
            "The paper (App. B.4) says merging shrinks the memory \"with no noticeable impact on task performance\". "
            "Here MoEC's memory and the memory adapted without merging (Fig. 6's other arm) play the same worlds, "
            "frozen.", "", *lines, ""]


def _section(title: str, body: str) -> list[str]:
    return [title, "", body, ""] if body else []


def _merge_thresholds(cfg) -> tuple[float, float]:
    m = cfg.moec_config()  # the thresholds the run used (``thresholds`` resolved)
    return m.delta_merge, m.gamma_merge


def additions_note(meta: dict) -> list[str]:
    """The report's lines on the processes that added to the finished run (``meta["additions"]``, ``run.RunClock``):
    each one's wall time apart from the run's own."""
    adds = meta.get("additions") or {}
    if not adds:
        return []
    rows = [f"| `--set {k}` | {v['wall_s']:.0f} | {len(v['wall_s_processes'])} | {', '.join(c[:7] for c in v['commits'] if c)} |"
            for k, v in adds.items()]
    return ["Additions to the finished run (`--resume`), each timed apart from the wall time above:", "",
            "| addition | wall s | processes | commit |", "|---|---:|---:|---|", *rows, ""]


def deferred_note(results: dict, out: Path) -> list[str]:
    """The report's line on the variants an ``ablation_episodes=shared`` run left for an addition."""
    d = results.get("deferred") or []
    if not d:
        return []
    return [f"Not played yet ({len(d)} variants with episodes of their own: {', '.join(f'`{n}`' for n in d)}); "
            f"to add them: `python -m experiments.run --resume {out} --set ablation_episodes=all`.", ""]


def compile_note(meta: dict) -> str:
    """`` (XLA compile 136 s over 585 programs, 0 of them loaded from the compile cache)`` from ``meta["compile"]``
    (``run.RunClock``);
    empty for runs made before it was recorded."""
    c = meta.get("compile")
    if not c:
        return ""
    return (f" (XLA compile {c['compile_s']:.0f} s over {c['compiles']} programs, {c['cache_hits']} of them "
            f"loaded from the compile cache)")


def route_variants(evals: dict) -> list[tuple[float, str]]:
    """(gamma, name) of the ``route_radius`` ablation's evaluations (``moec_route_<gamma>``), by gamma."""
    out = []
    for n, e in evals.items():
        if n.startswith("moec_route_") and "@" not in n and "tasks" in e:
            out.append((float(n[len("moec_route_"):]), n))
    return sorted(out)


def expert_share(e: dict) -> tuple[int, int]:
    """(steps on memory experts, all steps) over an evaluation's tasks."""
    exp = sum(t.get("expert_steps", 0) for t in e["tasks"].values())
    return exp, exp + sum(t.get("base_steps", 0) + t.get("macro_steps", 0) for t in e["tasks"].values())


def route_radius_rows(evals: dict, gamma: float, variants: list[tuple[float, str]] | None = None) -> list[dict]:
    """The ``route_radius`` ablation as rows: MoEC (the run's fallback threshold ``gamma``) and every
    ``moec_route_<gamma>`` evaluation (or the (gamma, name) pairs of ``variants``, e.g. ``moec_eq18``), each with its
    mean success over tasks, its share of steps on experts, its deaths and its paired comparison with the base
    controller and with MoEC on the same worlds."""
    rows = []
    for g, n in [(gamma, "moec")] + (route_variants(evals) if variants is None else variants):
        e = evals[n]
        exp, tot = expert_share(e)
        dead = e.get("world_death")
        rows.append({"variant": n, "gamma_route": g, "success": float(np.mean([t["success_rate"] for t in e["tasks"].values()])),
                     "expert_steps": exp, "steps": tot, "died": None if dead is None else sum(d is not None for d in dead),
                     "vs_base": paired(evals, n, "base"), "vs_moec": None if n == "moec" else paired(evals, n, "moec")})
    return rows


def route_radius_table(rows: list[dict]) -> str:
    """Markdown of :func:`route_radius_rows`."""
    def vs(c):
        if c is None:
            return "-"
        lo, hi = c["diff_ci95"]
        return f"+{c['wins']} / -{c['losses']}, p = {_p(c['p'])}, {100 * c['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    lines = ["| fallback gamma | variant | success % | steps on experts | died | vs base: +/-, p, difference [95 %] | vs MoEC |",
             "|---:|---|---:|---:|---:|---|---|"]
    for r in rows:
        share = f"{100 * r['expert_steps'] / r['steps']:.0f} %" if r["steps"] else "-"
        lines.append(f"| {r['gamma_route']:.2f} | {r['variant']} | {100 * r['success']:.1f} | {share} | "
                     f"{'-' if r['died'] is None else r['died']} | {vs(r['vs_base'])} | {vs(r['vs_moec'])} |")
    return "\n".join(lines)


def moec_report(results: dict, cfg, out: Path) -> str:
    ev, ad, meta = results["evaluations"], results["adaptation"], results["meta"]
    main = [n for n in ("base", "full_ft", "moec") if n in ev]
    first = first_expert_pooled(ev, ad)
    figs = []
    fig_groups(ev, main, out / "fig_groups.png")
    figs.append("fig_groups.png")
    fig_counts(ad, out / "fig6_experts.png")
    figs.append("fig6_experts.png")
    md = [f"# MoEC in VoxelCraft: run `{cfg.name}`", "",
          f"{len(cfg.task_names())} tasks x {cfg.trials} trials, seed {cfg.seed}, encoder `{cfg.encoder}`, "
          f"{cfg.adapt_rounds} adaptation rounds, step limits {cfg.step_limit_short} (short) / "
          f"{cfg.step_limit_long} (long). Wall time {meta['wall_s']:.0f} s{compile_note(meta)} on {meta['machine']} "
          f"({meta.get('processor', '?')}, {meta['cpus']} CPUs, {meta['backend']}, jax {meta['jax']}), {meta['date']}.", "",
          ("Evaluation is the frozen protocol (Sec. 4.1): memory read-only, no learning, its own seeds "
           "(held-out worlds); adaptation rollouts are never evaluated." if getattr(cfg, "protocol", "held_out") == "held_out"
           else "Evaluation re-runs the worlds of the first adaptation round, reset (Sec. 4.1's protocol), with the "
                "memory read-only and no learning."), "", *additions_note(meta), *deferred_note(results, out),
          "## Table 1: success % by group (mean ± std across tasks)", "", table1(ev, main), "", verdict(ev), "",
          *protocol_notes(results), *context_section(ev),
          "![groups](fig_groups.png)", "", "Judge verdicts in the evaluations: "
          + " ".join(judge_note(n, ev[n]) for n in main if "judge" in ev[n]), "",
          "## Per task (success %)", "", per_task(ev, main, cfg.task_names()), "",
          "## Adaptation", "", adaptation_table(ad), "", adaptation_judge_note(ad), "",
          *_section("### Merge gates", merge_gate_table(ad, *_merge_thresholds(cfg))),
          f"Live experts at the end: {sum(len(v) for v in ad['memory'].values())} "
          f"({', '.join(f'{k}: {len(v)}' for k, v in ad['memory'].items()) or 'none'}).", "",
          "![experts](fig6_experts.png)", "", *merge_effect(results, cfg), "## Experts: own-context check", "",
          expert_table(ad, ev.get("moec"), expert_attribution(ev), first), "", *attribution_note(ev)]
    if first is not None:
        from experiments.analysis import first_expert
        md += [*first_expert.markdown(
            first, "## Each world's first expert against the base from the same step",
            "MoEC's and the base's evaluations play the same resets and per-world action noise, so a world's two "
            "episodes are the same until its first expert runs (t0); from there the base's episode is that world "
            "without any expert. Per world: `first_expert` in `evals/moec.json` and `evals/base.json`."), ""]
    dead = death_table_counts(ev)
    if dead:
        md += ["## How episodes died", "",
               "Every evaluation world whose episode ended before its step limit without the task, by what hurt the "
               "agent most over its last 30 live steps (falls, lava, hostile mobs; `envs.env.step_with_damage`) and "
               "by who chose the action on the dying step (a death on the very last allowed step counts as the step "
               "limit and is not here). Per world: `world_death` in `evals/*.json`.", "",
               death_table(dead), ""]
    log = attribution_log(ad)
    if len(log):
        staged = log.stage_by_memory(PAPER_STAGE_EDGES, PAPER_STAGE_LABELS)
        use = staged if len(staged.stages()) > 1 else log
        fig_attribution(use, out / "fig4_attribution.png")
        figs.append("fig4_attribution.png")
        title = "memory-size stage" if use is staged else "adaptation round"
        md += [f"## Fig. 4 / Table 6: judge attribution by {title}", "", use.to_markdown(), "",
               "![attribution](fig4_attribution.png)", ""]
    # Table 2's columns in their cumulative order (results.json sorts its keys), rows in the run's task order.
    grp = [f"moec_w_{g}" for g in EXPERT_GROUPS if f"moec_w_{g}" in ev]
    if grp and len(grp) == len(EXPERT_GROUPS):  # cumulative: a table with a deferred column would mislead
        cols = ["base"] + grp + ["moec"]
        md += ["## Table 2: expert groups enabled cumulatively (success %)", "",
               "`base` is *w/o memory*: the same planner and judge with no experts.", "",
               "| task | " + " | ".join(c.replace("moec_", "") for c in cols) + " |", "|---|" + "---:|" * len(cols)]
        for t in [n for n in cfg.task_names() if n in ev["moec"]["tasks"]]:
            md.append(f"| {t} | " + " | ".join(_pct(ev[c]["tasks"][t]["success_rate"]) for c in cols) + " |")
        md.append("")
    pts = [] if any(n.startswith("moec_mem_") for n in results.get("deferred") or []) else fig_memory_size(ev, out / "fig3_memory_size.png")
    if pts:
        figs.append("fig3_memory_size.png")
        md += ["## Fig. 3: expert-memory size", "", "| experts kept % | mean success % |", "|---:|---:|"]
        md += [f"| {p} | {100 * s:.1f} |" for p, s in pts] + ["", "![memory size](fig3_memory_size.png)", ""]
    if "moec_llm_judge" in ev:
        e = ev["moec_llm_judge"]
        md += ["## Table 4: judge backend", ""]
        if "skipped" in e:
            md += [f"Not run: {e['skipped']}.", ""]
        else:
            md += [table1({"moec": ev["moec"], "moec_llm_judge": e}, ["moec", "moec_llm_judge"]), ""]
            md += [judge_note("moec_llm_judge", e), ""]
    if "moec_plan_errors" in ev:
        pe = {n: ev[n] for n in ("base", "base_plan_errors", "moec", "moec_plan_errors") if n in ev}
        kinds = {}
        for errs in ev["moec_plan_errors"].get("injected", []):
            for k in errs:
                kinds[k] = kinds.get(k, 0) + 1
        md += ["## Planning errors on purpose", "",
               "The same worlds with their graph plans corrupted by the injector (`plan_errors` config; "
               f"errors injected: {', '.join(f'{k} {v}' for k, v in sorted(kinds.items())) or 'none'}); the judge "
               "must call these failures planning (psi = 0) and replan from the current inventory.", "",
               table1(pe, list(pe)), "",
               "| variant | failures | planning (psi = 0) | control (psi = 1) |", "|---|---:|---:|---:|"]
        md += [f"| {n} | {e.get('failures', '-')} | {e.get('planning', '-')} | {e.get('control', '-')} |" for n, e in pe.items()]
        md.append("")
    if route_variants(ev) and "base" in ev:
        gamma = cfg.moec_config().gamma_route if hasattr(cfg, "moec_config") else float("nan")
        md += ["## Routing radius: Sec. 3.2's fallback threshold", "",
               "The adapted memory, frozen, evaluated again on the same worlds with a larger fallback threshold gamma "
               "(a subgoal goes to the base head unless an expert's score s_k of Eq. 5 reaches gamma; the paper "
               f"leaves gamma open, this run routed with {gamma:.2f}). Only the evaluation changes. Paired on the same "
               "worlds and action noise, exact McNemar p and a bootstrap interval over worlds (one seed: its memory).", "",
               route_radius_table(route_radius_rows(ev, gamma)), ""]
    if "moec_eq18" in ev and "base" in ev:
        gamma = cfg.moec_config().gamma_route if hasattr(cfg, "moec_config") else float("nan")
        md += ["## Uncertainty-aware routing (App. A.1, Eq. 18)", "",
               "The adapted memory, frozen, evaluated again on the same worlds with Eq. 18's weights "
               "alpha_k = softmax_k(cos_k / sigma_k) in place of Eq. 6's softmax((cos_k - beta sigma_k) / tau); the "
               "fallback test (max s_k < gamma) is the same. Only the evaluation changes.", "",
               route_radius_table(route_radius_rows(ev, gamma, [(gamma, "moec_eq18")])), ""]
    for name, s in (results.get("studies") or {}).items():
        md += [f"## Study: {name}", "", s.get("markdown", ""), "", f"![{name}](studies/{name}.png)", ""]
    md += [f"Figures: {', '.join(figs)}. Raw numbers: `results.json`, `evals/*.json`.", ""]
    return "\n".join(md)


def random_report(res: dict, cfg) -> str:
    md = markdown_table(res, f"random agent, {cfg.trials} trials per task (seed {cfg.seed})")
    return md + f"\nWall time {res['meta']['wall_s']:.0f} s on {platform.platform()}, {res['meta']['date']}.\n"


def main(argv=None) -> int:
    """``python -m experiments.report runs/NAME [--summaries]``: rewrite ``report.md`` and the figures of a
    finished run from its ``results.json`` (nothing is re-run).  ``--summaries`` first recomputes
    ``results.json``'s ``summary`` and ``summaries`` from its saved evaluations and adaptation rounds (numbers
    derived from them only, e.g. after this module gained a field), written atomically."""
    import argparse
    from experiments.config import load_run_config
    from moec_jax.infra.io import write_atomic, write_json
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("run_dir")
    ap.add_argument("--summaries", action="store_true", help="recompute results.json's summary and summaries first")
    a = ap.parse_args(argv)
    out = Path(a.run_dir)
    try:
        cfg = load_run_config(out)
        results = json.loads((out / "results.json").read_text())
    except (ValueError, OSError) as e:
        ap.error(f"{a.run_dir!r}: {e}")
    if a.summaries and cfg.agent == "moec":
        ev, rounds = results["evaluations"], {"rounds": results["adaptation"]["rounds"]}
        results["summary"] = summary(ev, rounds, protocol=cfg.protocol)
        results["summaries"] = {p: summary(protocol_evals(ev, p, cfg.protocol), rounds, protocol=p) for p in cfg.protocols}
        write_json(out / "results.json", results)
    write_atomic(out / "report.md", moec_report(results, cfg, out) if cfg.agent == "moec" else random_report(results, cfg))
    print(out / "report.md")
    return 0



def markdown_table(results: dict, title: str) -> str:
    lines = [f"## {title}", "", "| group | tasks | success % (mean ± std across tasks) |", "|---|---:|---:|"]
    for g, r in results["groups"].items():
        lines.append(f"| {g} | {r['tasks']} | {100 * r['mean']:.2f} ± {100 * r['std']:.2f} |")
    lines += ["", "| task | group | trials | success % | mean steps when solved |", "|---|---|---:|---:|---:|"]
    for name, r in results["tasks"].items():
        ms = f"{r['mean_steps_when_solved']:.0f}" if r["mean_steps_when_solved"] is not None else "-"
        lines.append(f"| {name} | {r['group']} | {r['trials']} | {100 * r['success_rate']:.1f} | {ms} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
