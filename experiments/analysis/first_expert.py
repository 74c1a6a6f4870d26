"""Each world's first expert against the base controller from the same step (issue #17's counterfactual).

MoEC's and the base's frozen evaluations play the same resets and per-world action noise, so a world's two
episodes are the same until the first step an expert runs there (t0).  From t0 on, the base's episode is that
world without any expert.  ``adapt.SubgoalFrom`` reads both traces: in MoEC's it finds t0, the slot and the
subgoal; in the base's it follows the same subgoal from the same step.  This module turns the two into
per-world rows, pooled counts and report tables.

Used by ``experiments.run`` (each run's MoEC and base evaluations carry a ``first_expert`` record,
:func:`record`, and ``report.md`` has the tables) and by ``python -m experiments.analysis.expert_attribution`` (the
same for finished runs, re-played from their checkpoints).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from envs.env import DAMAGE_SOURCES
from experiments.stats import fmt_p, paired_counts, sign_test
from moec_jax.adapt.deaths import ACTORS

FIELDS = ("t0", "p0", "slot", "agree", "ok", "steps", "health", "height")


def record(sub) -> dict:
    """An evaluation's ``first_expert`` record from its finished ``adapt.SubgoalFrom`` (per world, lists,
    ``world_success``'s order): ``t0`` / ``p0`` (the starts: MoEC's own, or the ones a base evaluation
    followed), ``slot`` (MoEC's first expert; -1 in a base evaluation's record), ``agree``, ``ok``, ``steps``,
    ``health``, ``height``."""
    agree = sub.agree
    return {"t0": [int(x) for x in sub.t0], "p0": [int(x) for x in sub.p0], "slot": [int(x) for x in sub.slot],
            "agree": [bool(x) for x in agree], "ok": [bool(x) for x in sub.ok], "steps": [int(x) for x in sub.steps],
            "health": [float(x) for x in sub.health], "height": [int(x) for x in sub.height]}


def from_record(rec: dict) -> SimpleNamespace:
    """:func:`record`'s lists as the arrays :func:`first_expert_rows` reads (a ``SubgoalFrom``'s attributes)."""
    missing = [k for k in FIELDS if k not in rec]
    if missing:
        raise ValueError(f"first_expert record lacks {missing}; it has {sorted(rec)}")
    return SimpleNamespace(**{k: np.asarray(rec[k]) for k in FIELDS})


def first_expert_rows(moec, base, evals: dict, slot_tag: dict) -> tuple[list[dict], dict]:
    """Per world with a first expert step whose base episode agrees there (``moec``: the
    ``adapt.SubgoalFrom`` that found the starts, or :func:`from_record`; ``base``: the one that followed them;
    ``evals``: the ``moec`` and ``base`` evaluations' dicts), a row: world, slot, tag, the subgoal's outcome
    and steps with / without the memory (``sub_ok``, ``sub_ref_ok``, ``steps``, ``ref_steps``), the task's
    (``ok``, ``ref_ok``), health and height at the step the subgoal resolved, and how each episode ended
    (``end``, ``ref_end``: the evaluations' ``world_end``, ``adapt.world_ends``) with, for a death, its
    ``world_death`` entry (``death``, ``ref_death``: cause and the head acting, ``adapt.deaths``).
    Returns (rows, ``{"started": n, "agree": n}``)."""
    started = np.nonzero(np.asarray(moec.t0) >= 0)[0]
    agree = np.asarray(base.agree)
    m, b = evals["moec"], evals["base"]
    end_m, end_b = m["world_end"], b["world_end"]
    # What hurt the agent and who acted on the dying step (``adapt.deaths``; None: not a death, or an
    # evaluation made before these were recorded).
    die_m, die_b = (e.get("world_death") or [None] * len(e["world_end"]) for e in (m, b))
    rows = [{"world": int(w), "slot": int(moec.slot[w]), "tag": slot_tag.get(int(moec.slot[w]), f"slot {moec.slot[w]}"),
             "sub_ok": bool(moec.ok[w]), "sub_ref_ok": bool(base.ok[w]), "steps": int(moec.steps[w]),
             "ref_steps": int(base.steps[w]), "ok": bool(m["world_success"][w]), "ref_ok": bool(b["world_success"][w]),
             "health": float(moec.health[w]), "ref_health": float(base.health[w]),
             "height": int(moec.height[w]), "ref_height": int(base.height[w]),
             "end": end_m[w], "ref_end": end_b[w], "death": die_m[w], "ref_death": die_b[w]}
            for w in started if agree[w]]
    return rows, {"started": int(started.size), "agree": int(agree[started].sum())}


def from_evals(evals: dict, slot_tag: dict) -> tuple[list[dict], dict] | None:
    """:func:`first_expert_rows` from a run's saved ``moec`` and ``base`` evaluations (their ``first_expert``
    records and ``world_end``); None where either lacks them (runs made before the records).  Records of
    another length than the evaluations' worlds raise ``ValueError`` (both evaluations play the same worlds)."""
    m, b = evals.get("moec", {}), evals.get("base", {})
    if not all("first_expert" in e and "world_end" in e for e in (m, b)):
        return None
    fm, fb = from_record(m["first_expert"]), from_record(b["first_expert"])
    n = {len(m["world_success"]), len(b["world_success"]), len(m["world_end"]), len(b["world_end"])}
    if len(n) != 1 or any(len(getattr(f, k)) not in n for f in (fm, fb) for k in FIELDS):
        raise ValueError(f"first_expert records and world lists of the moec and base evaluations differ in length "
                         f"(worlds: {sorted(n)}, records: {len(fm.t0)} / {len(fb.t0)}): not one run's evaluations")
    # A base evaluation that followed other starts (e.g. MoEC's re-made on resume on another machine) does not
    # pair there: those worlds are left out and counted as not agreeing.
    fb.agree = fb.agree & (fb.t0 == fm.t0) & (fb.p0 == fm.p0)
    return first_expert_rows(fm, fb, evals, slot_tag)


def first_expert_counts(rows: list[dict]) -> dict:
    """Paired counts over :func:`first_expert_rows` rows: ``subgoal`` (completed with / without the memory,
    ``stats.paired_counts``, with the median steps of each where both completed it) and ``task``."""
    sub = paired_counts([r["sub_ok"] for r in rows], [r["sub_ref_ok"] for r in rows])
    both = [r for r in rows if r["sub_ok"] and r["sub_ref_ok"]]
    sub["median_steps_both"] = ([float(np.median([r["steps"] for r in both])),
                                 float(np.median([r["ref_steps"] for r in both]))] if both else None)
    # The state each left behind where both completed it: health (of 20) and the feet's height, MoEC vs base.
    for f in ("health", "height"):  # None also for rows of attributions made before these were recorded
        sub[f"mean_{f}_both"] = ([float(np.mean([r[f] for r in both])), float(np.mean([r[f"ref_{f}"] for r in both]))]
                                 if both and f in both[0] else None)
    task = paired_counts([r["ok"] for r in rows], [r["ref_ok"] for r in rows])
    # The discordant tasks, by how the losing episode ended (died / step limit).
    task["losses_by_end"] = {e: sum(1 for r in rows if r["ref_ok"] and not r["ok"] and r["end"] == e) for e in ("died", "limit")}
    task["wins_by_ref_end"] = {e: sum(1 for r in rows if r["ok"] and not r["ref_ok"] and r["ref_end"] == e)
                               for e in ("died", "limit")}
    return {"subgoal": sub, "task": task}


def deaths_by_depth(rows: list[dict]) -> dict | None:
    """A test of "the expert left the agent deeper, so the episode died" over :func:`first_expert_rows` rows.

    Over the worlds where both episodes completed the first subgoal and exactly one of them then died before
    its step limit (the discordant deaths), split by where the expert left the agent: ``deeper`` (the feet
    lower than the base's at the step the subgoal was done) or ``not_deeper`` (as high or higher).  Each part
    counts ``moec_died`` / ``base_died`` with its exact sign test (McNemar on those deaths).  If depth explains
    MoEC's extra deaths, MoEC's share of them is larger where it left the agent deeper: ``p_value`` is Fisher's
    exact test of that 2 x 2 table (two-sided).  Pairs within a world, so the task and the world are the same
    on both sides; the depth is the expert's doing but so is everything else that differs from t0 on, so a
    small p is consistent with the hypothesis, not proof of it.  None for rows without heights (attributions
    made before they were recorded)."""
    from scipy.stats import fisher_exact
    if rows and "height" not in rows[0]:
        return None
    out = {}
    for part, deeper in (("deeper", True), ("not_deeper", False)):
        sel = [r for r in rows if r["sub_ok"] and r["sub_ref_ok"] and (r["height"] < r["ref_height"]) == deeper
               and (r["end"] == "died") != (r["ref_end"] == "died")]
        m = sum(r["end"] == "died" for r in sel)
        out[part] = {"moec_died": m, "base_died": len(sel) - m, "p_value": sign_test(m, len(sel) - m)}
    table = [[out[p]["moec_died"], out[p]["base_died"]] for p in ("deeper", "not_deeper")]
    out["p_value"] = float(fisher_exact(table)[1]) if sum(map(sum, table)) else 1.0
    return out


def deaths_by_cause(rows: list[dict]) -> dict | None:
    """What killed the agent after the first subgoal, MoEC against the base, over :func:`first_expert_rows` rows.

    Population: the worlds where both episodes completed the first subgoal (``worlds``), as for
    :func:`deaths_by_depth`; completing it is itself partly the expert's doing, so every test here is
    conditional on it.  ``moec_died`` / ``base_died``: the worlds where exactly one episode died before its step
    limit, by whose (exact McNemar on "died").  Per damage source c (``adapt.deaths``' cause, the source that
    dealt the most over the last 30 live steps), exact McNemar on "died of c": ``moec_died`` the worlds where MoEC's
    episode died of c and the base's did not (it lived, or died of something else), ``base_died`` the reverse.
    ``moec_by`` counts who chose the action on MoEC's dying step (expert / base / macro) in the worlds only MoEC
    died in, with ``moec_expert_in_window`` those of them with an expert acting in the last 30 steps;
    ``base_by`` the same for the worlds only the base died in.  Exploratory: one test per source and tag, not
    corrected for their number.  None where a death lacks its record (runs and attributions made before them)."""
    pop = [r for r in rows if r["sub_ok"] and r["sub_ref_ok"]]
    if any((r["end"] == "died" and r.get("death") is None) or (r["ref_end"] == "died" and r.get("ref_death") is None)
           for r in pop):
        return None

    def of(end, d):
        return d["cause"] if end == "died" and d is not None else None
    mine = [r["death"] for r in pop if r["end"] == "died" and r["ref_end"] != "died"]
    theirs = [r["ref_death"] for r in pop if r["ref_end"] == "died" and r["end"] != "died"]
    out = {"worlds": len(pop), "moec_died": len(mine), "base_died": len(theirs),
           "p_value": sign_test(len(mine), len(theirs)), "cause": {}}
    for c in DAMAGE_SOURCES:
        a = sum(of(r["end"], r.get("death")) == c and of(r["ref_end"], r.get("ref_death")) != c for r in pop)
        b = sum(of(r["ref_end"], r.get("ref_death")) == c and of(r["end"], r.get("death")) != c for r in pop)
        out["cause"][c] = {"moec_died": a, "base_died": b, "p_value": sign_test(a, b)}
    out["moec_by"] = {a: sum(d["by"] == a for d in mine) for a in ACTORS}
    out["base_by"] = {a: sum(d["by"] == a for d in theirs) for a in ACTORS}
    out["moec_expert_in_window"] = sum(d["expert_in_window"] >= 0 for d in mine)
    return out


def pool(rows: list[dict], agree: dict) -> dict:
    """The pooled first-expert counts of ``rows`` (one run's or several runs'): ``first_by_tag``,
    ``first_all``, ``first_agree`` (``agree``: the summed ``{"started", "agree"}``), ``deaths_by_depth`` and
    ``deaths_by_cause`` (overall and per tag, :func:`deaths_by_depth`, :func:`deaths_by_cause`)."""
    tags = sorted({x["tag"] for x in rows})
    return {"first_by_tag": {t: first_expert_counts([x for x in rows if x["tag"] == t]) for t in tags},
            "first_all": first_expert_counts(rows), "first_agree": dict(agree),
            "deaths_by_depth": {"all": deaths_by_depth(rows),
                                "by_tag": {t: deaths_by_depth([x for x in rows if x["tag"] == t]) for t in tags}},
            "deaths_by_cause": {"all": deaths_by_cause(rows),
                                "by_tag": {t: deaths_by_cause([x for x in rows if x["tag"] == t]) for t in tags}}}


def pool_first(runs: dict) -> dict:
    """:func:`pool` over every run's ``first_rows`` (``runs``: name -> an ``expert_attribution`` run dict)."""
    rows = [x for r in runs.values() for x in r["first_rows"]]
    return pool(rows, {k: sum(r["first_agree"][k] for r in runs.values()) for k in ("started", "agree")})


def markdown(pooled: dict, heading: str, intro: str = "") -> list[str]:
    """Report lines of :func:`pool`'s output: the per-tag table under ``heading`` (and ``intro``, a paragraph),
    then the deaths-by-depth table (where the rows have heights)."""
    _p = fmt_p

    def cell(a):
        return f"{a['worlds']} | {a['successes']} | {a['ref_successes']} | +{a['wins']} / -{a['losses']} | {_p(a['p_value'])}"

    ag = pooled["first_agree"]
    lines = [heading, "", *([intro, ""] if intro else []),
             f"Worlds that ran an expert: {ag['started']}; the base episode reached t0 on the same subgoal in "
             f"{ag['agree']} of them" + (" (all, as it should)" if ag["agree"] == ag["started"] else
                                          " (**not all**: the rest are left out)") + ". First subgoal: the subgoal "
             "the expert took over, completed (the plan moved past it, or the episode ended with the task solved) "
             "with the memory (MoEC) and without it (base), and the median steps where both completed it. Task: the "
             "world's task solved, with every later routing decision included (the memory's doing, not one head's). "
             "Losses: the worlds one solved and the other did not, by how the losing episode ended (died: before its "
             "step limit; limit: at it). Health and height left: the mean over the worlds where both completed the "
             "subgoal of the agent's health (of 20) and the feet's height above the world's floor at the step it "
             "was done. Exact McNemar p, one test per row, not corrected for the number of rows.", "",
             "| first expert's tag | worlds | subgoal: MoEC | base | +/- | p | median steps MoEC / base "
             "| health left, MoEC / base | height left, MoEC / base "
             "| task: MoEC | base | +/- | p | MoEC's losses: died / limit | base's losses: died / limit |",
             "|---|---:|---:|---:|---|---:|---|---|---|---:|---:|---|---:|---|---|"]
    for tag, c in [*pooled["first_by_tag"].items(), ("all", pooled["first_all"])]:
        ms = c["subgoal"]["median_steps_both"]
        t = c["task"]
        lb, wb = t["losses_by_end"], t["wins_by_ref_end"]
        hh, hg = c["subgoal"].get("mean_health_both"), c["subgoal"].get("mean_height_both")
        lines.append(f"| {tag} | {cell(c['subgoal'])} | {'-' if ms is None else f'{ms[0]:.0f} / {ms[1]:.0f}'} | "
                     f"{'-' if hh is None else f'{hh[0]:.1f} / {hh[1]:.1f}'} | "
                     f"{'-' if hg is None else f'{hg[0]:.1f} / {hg[1]:.1f}'} | "
                     f"{t['successes']} | {t['ref_successes']} | +{t['wins']} / -{t['losses']} | {_p(t['p_value'])} | "
                     f"{lb['died']} / {lb['limit']} | {wb['died']} / {wb['limit']} |")
    dd = pooled.get("deaths_by_depth", {})
    if dd.get("all") is not None:
        lines += ["", "Did the deaths follow the depth an expert left the agent at? Worlds where both completed the "
                  "first subgoal and exactly one episode then died before its step limit, split by whether the expert "
                  "left the agent deeper than the base did at the step the subgoal was done. If the depth explains "
                  "MoEC's extra deaths, its share of them is larger in the deeper row (Fisher's exact test of the two "
                  "rows, two-sided). Within a world the task and the world are the same on both sides, but everything "
                  "after t0 differs, not only the depth.", "",
                  "| first expert's tag | left deeper: MoEC died / base died | p | as high or higher: MoEC died / "
                  "base died | p | Fisher p |", "|---|---|---:|---|---:|---:|"]
        for tag, d in [*dd["by_tag"].items(), ("all", dd["all"])]:
            a, b = d["deeper"], d["not_deeper"]
            if a["moec_died"] + a["base_died"] + b["moec_died"] + b["base_died"] == 0:
                continue
            lines.append(f"| {tag} | {a['moec_died']} / {a['base_died']} | {_p(a['p_value'])} | {b['moec_died']} / "
                         f"{b['base_died']} | {_p(b['p_value'])} | {_p(d['p_value'])} |")
    dc = pooled.get("deaths_by_cause", {})
    if dc.get("all") is not None:
        lines += ["", "What killed the agent after the first subgoal: over the worlds where both completed it, the "
                  "worlds only MoEC's / only the base's episode died in, then per damage source (the one that dealt "
                  "the most over the last 30 live steps, `adapt.deaths`) the worlds only MoEC's / only the base's "
                  "episode died of it (exact McNemar each, uncorrected, exploratory), and who chose the action on "
                  "MoEC's dying step where only MoEC died (a memory expert, the base head or the macro executor; in "
                  "brackets: those with an expert acting in the last 30 steps).", "",
                  "| first expert's tag | worlds | MoEC died / base died | p | "
                  + " | ".join(f"{c}: MoEC / base | p" for c in DAMAGE_SOURCES)
                  + " | MoEC's dying step: expert / base / macro (expert in last 30) |",
                  "|---|---:|---|---:|" + "---|---:|" * len(DAMAGE_SOURCES) + "---|"]
        for tag, d in [*dc["by_tag"].items(), ("all", dc["all"])]:
            if d is None or d["moec_died"] + d["base_died"] + sum(c["moec_died"] + c["base_died"] for c in d["cause"].values()) == 0:
                continue
            by = d["moec_by"]
            lines.append(f"| {tag} | {d['worlds']} | {d['moec_died']} / {d['base_died']} | {_p(d['p_value'])} | "
                         + " | ".join(f"{d['cause'][c]['moec_died']} / {d['cause'][c]['base_died']} | "
                                      f"{_p(d['cause'][c]['p_value'])}" for c in DAMAGE_SOURCES)
                         + f" | {by['expert']} / {by['base']} / {by['macro']} ({d['moec_expert_in_window']}) |")
    return lines
