"""Each expert against the base controller on the worlds it was routed in, for finished runs (issue #17).

    python -m experiments.expert_attribution RUN_DIR [RUN_DIR ...] [--protocol P] [--compact-min M] [--out DIR]

A run of ``python -m experiments.run`` at this version records which memory slots every evaluation world
ran (``evaluations.moec.world_experts``) and its report pairs each head with the base controller on those
worlds (``experiments.report.expert_attribution``).  This command gives runs made before that, and runs
pooled over seeds, the same table: it loads each run's adapted memory from its checkpoints, plays the
frozen evaluation of the base controller (empty memory) and of MoEC on the run's evaluation worlds under
``--protocol`` (the same keys the run used), checks world by world that both reproduce the run's committed
``world_success`` (``reproduced``: XLA's CPU floats can differ across processors), and pairs every live
slot with the base on the worlds that ran it.  Pooled over the runs: per subgoal tag (``logs``,
``iron_ore``, ...), the worlds that ran any expert of that tag.

Writes ``DIR/expert_attribution.json`` and ``.md`` (atomically; default DIR: the first run's parent).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np




def subgoal_pairs(moec, base) -> dict:
    """The first expert subgoal of every world that ran an expert (``moec``: an ``adapt.SubgoalFrom`` that
    found the starts; ``base``: one that followed them in the base controller's episode), paired: per
    world ``rows`` (slot, both outcomes and steps), per slot the counts (:func:`subgoal_counts`) and how
    many worlds agree at t0 (the base's pointer there equals MoEC's: both episodes are the same up to
    t0)."""
    w = np.nonzero(moec.t0 >= 0)[0]
    rows = [{"world": int(i), "slot": int(moec.slot[i]), "ok": bool(moec.ok[i]), "ref_ok": bool(base.ok[i]),
             "steps": int(moec.steps[i]), "ref_steps": int(base.steps[i])} for i in w]
    by_slot = {}
    for r in rows:
        by_slot.setdefault(r["slot"], []).append(r)
    return {"rows": rows, "agree": [int(np.sum(base.seen[w] == moec.p0[w])), int(w.size)],
            "by_slot": {k: subgoal_counts({f: [x[f] for x in v] for f in v[0]}) for k, v in sorted(by_slot.items())}}


def subgoal_counts(c: dict) -> dict:
    """Paired counts of first expert subgoals (``c``: lists ``ok``, ``ref_ok``, ``steps``, ``ref_steps``):
    completed with the memory / without, wins, losses, McNemar p, and the median steps of each where both
    completed it."""
    from experiments import report
    out = report._paired_counts(c["ok"], c["ref_ok"])
    both = [i for i, (a, b) in enumerate(zip(c["ok"], c["ref_ok"])) if a and b]
    out["median_steps_both"] = ([float(np.median([c["steps"][i] for i in both])),
                                 float(np.median([c["ref_steps"][i] for i in both]))] if both else None)
    return out


def attribute_run(ap, run_dir: str, protocol: str, compact_min: int) -> dict:
    """One run's reproduction check and per-slot attribution (see the module docstring)."""
    import json

    from envs import content
    from experiments import report, run
    from experiments.rundir import load_adapted_run
    from moec_jax import adapt

    def check(cfg):
        if compact_min and compact_min < cfg.adapt.max_routes:
            return f"--compact-min {compact_min} must be 0 or >= the run's adapt.max_routes={cfg.adapt.max_routes}"
        if protocol not in cfg.protocols:
            return f"--protocol {protocol!r}: {run_dir!r} evaluated {list(cfg.protocols)}"
        return None

    results_path = Path(run_dir) / "results.json"
    if not results_path.is_file():
        ap.error(f"{run_dir!r} has no results.json: finish the run first")
    saved = json.loads(results_path.read_text())
    t0 = time.perf_counter()
    cfg, worlds, pipe, st = load_adapted_run(ap, run_dir, check)
    key = adapt.protocol_key(protocol, cfg.seed)
    # MoEC first: its first expert step per world is where the base's episode of the same world is followed.
    sub_m = adapt.SubgoalFrom(worlds.n)
    evals = {"moec": adapt.evaluate_frozen(pipe, worlds, cfg.trials, st.memory, cfg.seed, key=key,
                                           compact_min=compact_min, on_trace=sub_m.feed)}
    sub_b = adapt.SubgoalFrom(worlds.n, (sub_m.t0, sub_m.p0))
    evals["base"] = adapt.evaluate_frozen(pipe, worlds, cfg.trials, pipe.empty_memory(), cfg.seed, key=key,
                                          compact_min=compact_min, on_trace=sub_b.feed)
    sub_m.finish(evals["moec"]["world_success"])
    sub_b.finish(evals["base"]["world_success"])
    sub = subgoal_pairs(sub_m, sub_b)
    old = run.protocol_evals(saved["evaluations"], protocol, cfg.protocol)
    reproduced = {}
    for name, e in evals.items():
        ref = old.get(name, {}).get("world_success")
        differ = None if ref is None or len(ref) != len(e["world_success"]) else int(
            sum(x != y for x, y in zip(ref, e["world_success"])))
        reproduced[name] = {"equal": differ == 0, "worlds_differing": differ, "successes": sum(e["world_success"]),
                            "run_successes": None if ref is None else sum(ref)}
    at = report.expert_attribution(evals)
    g = np.asarray(st.memory.g)
    rows = {r["slot"]: r for r in report.expert_rows(saved["adaptation"], evals["moec"], at) if r.get("slot") is not None
            and "eval_episodes" in r}
    experts = []
    for slot in sorted(int(k) for k in at["slots"]):
        r = rows.get(slot, {})
        experts.append({"slot": slot, "tag": content.TAG_NAMES[int(g[slot])], "subgoal": r.get("subgoal"),
                        "round": r.get("round"), "context": r.get("context"), "own_before": r.get("own_before"),
                        "own_after": r.get("own_after"), "eval_episodes": r.get("eval_episodes"),
                        "eval_successes": r.get("eval_successes"), **at["slots"][str(slot)]})
    slot_tag = {int(k): content.TAG_NAMES[int(g[k])] for k in np.nonzero(np.asarray(st.memory.valid))[0]}
    tw = report.tag_worlds(evals, slot_tag)
    return {"run_dir": str(run_dir), "seed": cfg.seed, "run_commit": saved.get("meta", {}).get("commit"),
            "worlds": int(worlds.n), "reproduced": reproduced, "none": at["none"], "experts": experts,
            "first_subgoal": {str(k): v for k, v in sub["by_slot"].items()},
            "first_subgoal_agree_at_t0": sub["agree"],
            "tag_worlds": tw["by_tag"], "none_worlds": tw["none"],
            "tag_subgoals": {t: {k: [x[k] for x in sub["rows"] if slot_tag[x["slot"]] == t] for k in sub["rows"][0]}
                             for t in sorted({slot_tag[x["slot"]] for x in sub["rows"]})} if sub["rows"] else {},
            "wall_s": round(time.perf_counter() - t0, 1)}


def to_markdown(out: dict) -> str:
    from experiments.report import _p

    def cell(a):
        return f"{a['worlds']} | {a['successes']} | {a['ref_successes']} | +{a['wins']} / -{a['losses']} | {_p(a['p_value'])}"

    lines = [f"# Experts against the base controller on their own evaluation worlds ({out['protocol']} protocol)", "",
             f"`{out['command']}` at commit `{out['commit'][:7] if out['commit'] else '?'}`, {out['wall_s']:.0f} s on "
             f"{out['machine'].get('cpu', '?')}.", "",
             "Worlds: the evaluation worlds that ran the expert (any step on its head). MoEC / base: how many of them "
             "each solved; the base controller plays the same worlds with the same resets and action noise, so it "
             "is what those worlds would have done without the expert. Exact McNemar p, uncorrected.", "",
             "## Pooled over runs, by subgoal tag", "", "| tag | worlds | MoEC | base | +/- | p |", "|---|---:|---:|---:|---|---:|"]
    for tag, a in sorted(out["pooled"]["by_tag"].items()):
        lines.append(f"| {tag} | {cell(a)} |")
    lines.append(f"| (no expert) | {cell(out['pooled']['none'])} |")
    fs = out["pooled"].get("first_subgoal_by_tag")
    if fs:
        agree = out["pooled"]["first_subgoal_agree_at_t0"]
        lines += ["", "## The first expert subgoal of each world, with the expert and with the base head", "",
                  "Each world that ran an expert, from the step its first expert took over (t0): was that subgoal "
                  "completed (the plan pointer moved past it; at the episode's end, the task solved), with the memory "
                  "(MoEC) and without it (the base controller's episode of the same world, followed from the same step "
                  f"and subgoal; in {agree[0]} of {agree[1]} worlds its pointer at t0 is the same, as it should be: "
                  "both episodes are the same up to t0). Median steps to completion where both completed it.", "",
                  "| tag of the first expert | worlds | MoEC completed | base completed | +/- | p | median steps MoEC / base |",
                  "|---|---:|---:|---:|---|---:|---|"]
        for tag, a in fs.items():
            ms = a["median_steps_both"]
            lines.append(f"| {tag} | {cell(a)} | {'-' if ms is None else f'{ms[0]:.0f} / {ms[1]:.0f}'} |")
    lines += ["", "## Per run and expert", "",
              "| run | seed | reproduced (base, MoEC) | slot | tag | subgoal | own: base -> expert | worlds | MoEC | base "
              "| +/- | p | alone: worlds, MoEC vs base | first subgoal: worlds, MoEC vs base |",
              "|---|---:|---|---:|---|---|---|---:|---:|---:|---|---:|---|---|"]
    f = lambda x: "-" if x is None else f"{100 * x:.0f}"  # noqa: E731

    def first(r, slot):
        a = r.get("first_subgoal", {}).get(str(slot))
        return "-" if not a else f"{a['worlds']}: {a['successes']} vs {a['ref_successes']}"

    for name, r in out["runs"].items():
        rep = ", ".join("yes" if r["reproduced"][v]["equal"] else f"{r['reproduced'][v]['worlds_differing']} differ"
                        for v in ("base", "moec"))
        for e in r["experts"]:
            al = e["alone"]
            lines.append(f"| {name} | {r['seed']} | {rep} | {e['slot']} | {e['tag']} | {e['subgoal'] or '-'} | "
                         f"{f(e['own_before'])} -> {f(e['own_after'])} | {cell(e)} | "
                         f"{al['worlds']}: {al['successes']} vs {al['ref_successes']} | {first(r, e['slot'])} |")
        n = r["none"]
        lines.append(f"| {name} | {r['seed']} | {rep} | - | (no expert) | - | - | {cell(n)} | - | - |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    import os
    import platform
    import shlex

    from experiments import run
    from experiments.seeds import pooled_counts
    from moec_jax import adapt
    from moec_jax.infra.io import Progress, cpu_model, write_atomic, write_json
    ap = argparse.ArgumentParser(prog="python -m experiments.expert_attribution", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", help="run directories with their adaptation checkpoints (adapt/round_*)")
    ap.add_argument("--protocol", default="held_out", choices=adapt.PROTOCOLS)
    ap.add_argument("--compact-min", type=int, default=64,
                    help="the evaluations' batch compaction (adapt.compact_min; 0: off; the same results)")
    ap.add_argument("--out", default=None, help="output directory (default: the first run's parent)")
    a = ap.parse_args(argv)
    names = [Path(d).name for d in a.run_dirs]
    if len(set(names)) != len(names):
        ap.error(f"run directories need distinct names, got {names}")
    for d in a.run_dirs:  # every path checked before the first compile
        if not (Path(d) / "results.json").is_file():
            ap.error(f"{d!r} has no results.json: finish the run first")
    out_dir = Path(a.out) if a.out else Path(a.run_dirs[0]).resolve().parent
    t0 = time.perf_counter()
    runs = {}
    with Progress(len(a.run_dirs), "expert attribution", unit="run") as bar:
        for name, d in zip(names, a.run_dirs):
            runs[name] = attribute_run(ap, d, a.protocol, a.compact_min)
            bar.update(1)
    tags = sorted({t for r in runs.values() for t in r["tag_worlds"]})
    pooled = {"by_tag": {t: pooled_counts([r["tag_worlds"][t] for r in runs.values() if t in r["tag_worlds"]])
                         for t in tags},
              "none": pooled_counts([r["none_worlds"] for r in runs.values()])}
    stags = sorted({t for r in runs.values() for t in r["tag_subgoals"]})
    pooled["first_subgoal_by_tag"] = {
        t: subgoal_counts({f: [x for r in runs.values() if t in r["tag_subgoals"] for x in r["tag_subgoals"][t][f]]
                           for f in ("ok", "ref_ok", "steps", "ref_steps")}) for t in stags}
    pooled["first_subgoal_agree_at_t0"] = [sum(r["first_subgoal_agree_at_t0"][i] for r in runs.values()) for i in (0, 1)]
    for r in runs.values():  # the per-world lists served the pooling; the counts stay
        r.pop("tag_worlds"), r.pop("none_worlds"), r.pop("tag_subgoals")
    out = {"command": "python -m experiments.expert_attribution " + shlex.join(argv if argv is not None else sys.argv[1:]),
           "protocol": a.protocol, "compact_min": a.compact_min, "commit": run.git_commit(), "runs": runs,
           "pooled": pooled, "wall_s": round(time.perf_counter() - t0, 1),
           "machine": {"platform": platform.platform(), "cpu": cpu_model(), "cpu_count": os.cpu_count()}}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "expert_attribution.json", out)
    write_atomic(out_dir / "expert_attribution.md", to_markdown(out))
    print(f"wrote {out_dir / 'expert_attribution.json'} and .md", file=sys.stderr)
    return out


if __name__ == "__main__":
    main()
