"""Each expert against the base controller on the worlds it was routed in, for finished runs (issue #17).

    python -m experiments.analysis.expert_attribution RUN_DIR [RUN_DIR ...] [--protocol P] [--compact-min M] [--out DIR]

Loads each run's adapted memory from its checkpoints and plays the frozen evaluation of MoEC and of the base
controller (the empty memory) on the run's evaluation worlds under ``--protocol`` (the keys the run used),
checking world by world that both reproduce the run's ``world_success`` (``reproduced``: XLA's CPU floats
can differ across processors).  The base plays the same resets and per-world action noise, so the two
episodes of a world are the same up to the first step an expert runs there (t0), and the base is the
counterfactual "this world without any expert" from t0 on.  Per world with an expert (``adapt.SubgoalFrom``
over both traces; worlds whose base episode does not reach t0 on the same subgoal are left out and
counted):

* the first expert's subgoal: completed with the memory and without it, and the steps it took;
* the task: solved with the memory and without it.

Both are grouped by the world's *first* expert (slot, and its subgoal tag pooled over the runs), which is
fixed before the episodes part; what happens after t0 includes every later routing decision, so a
world's outcome is the memory's doing, not one head's.  Also, descriptively, per slot the worlds that ran
it at any point (``report.expert_attribution``, what a run's own report shows) -- a set that depends on
what earlier experts did, and worlds with several experts count in each.

Also: whether MoEC's extra deaths follow the depth its experts left the agent at
(``first_expert.deaths_by_depth``).  A run made today has the first-expert tables in its own ``report.md``
(``experiments.analysis.first_expert``); this command makes them for runs from before, and pools several runs.

Writes ``DIR/expert_attribution.json`` and ``.md`` (atomically; default DIR: the first run's parent).
``--repool FILE.json --out DIR`` pools a saved attribution's per-world rows again without re-playing.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from experiments.analysis import first_expert
from experiments.analysis.first_expert import first_expert_counts, pool_first
from moec_jax.infra import checks
from moec_jax.infra.io import git_commit


def read_results(ap, run_dir: str) -> dict:
    """A finished run's ``results.json`` with the parts this command reads; ``ap.error`` names what is
    missing or broken."""
    import json
    path = Path(run_dir) / "results.json"
    if not path.is_file():
        ap.error(f"{run_dir!r} has no results.json: finish the run first")
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        ap.error(f"{str(path)!r} is not readable JSON ({e})")
    missing = [k for k in ("evaluations", "adaptation") if not isinstance(saved, dict) or k not in saved]
    if missing:
        ap.error(f"{str(path)!r} lacks {missing}: not a finished MoEC run's results")
    return saved


def attribute_run(ap, run_dir: str, saved: dict, protocol: str, compact_min: int) -> dict:
    """One run's reproduction check and per-slot attribution (see the module docstring); ``saved``: its
    ``results.json`` (:func:`read_results`)."""
    from experiments import report, run
    from experiments.rundir import load_adapted_run
    from moec_jax import adapt

    def check(cfg):
        if compact_min and compact_min < cfg.adapt.max_routes:
            return f"--compact-min {compact_min} must be 0 or >= the run's adapt.max_routes={cfg.adapt.max_routes}"
        if protocol not in cfg.protocols:
            return f"--protocol {protocol!r}: {run_dir!r} evaluated {list(cfg.protocols)}"
        return None

    t0 = time.perf_counter()
    cfg, worlds, pipe, st = load_adapted_run(ap, run_dir, check)
    key = adapt.protocol_key(protocol, cfg.seed)
    worlds = run.protocol_worlds(cfg, worlds)[protocol]
    # MoEC first: its first expert step per world is where the base's episode of the same world is followed.
    sub_m = adapt.SubgoalFrom(worlds.n)
    evals = {"moec": adapt.evaluate_frozen(pipe, worlds, cfg.trials, st.memory, cfg.seed, key=key,
                                           compact_min=compact_min, on_trace=sub_m.feed)}
    sub_b = adapt.SubgoalFrom(worlds.n, (sub_m.t0, sub_m.p0))
    evals["base"] = adapt.evaluate_frozen(pipe, worlds, cfg.trials, pipe.empty_memory(), cfg.seed, key=key,
                                          compact_min=compact_min, on_trace=sub_b.feed)
    sub_m.finish(evals["moec"]["world_success"])
    sub_b.finish(evals["base"]["world_success"])
    old = report.protocol_evals(saved["evaluations"], protocol, cfg.protocol)
    reproduced = {}
    for name, e in evals.items():
        ref = old.get(name, {}).get("world_success")
        differ = None if ref is None or len(ref) != len(e["world_success"]) else int(
            sum(x != y for x, y in zip(ref, e["world_success"])))
        reproduced[name] = {"equal": differ == 0, "worlds_differing": differ, "successes": sum(e["world_success"]),
                            "run_successes": None if ref is None else sum(ref)}
    at = report.expert_attribution(evals)
    slot_tag = report.slot_tags(adapt.memory_summary(st.memory))
    rows = {r["slot"]: r for r in report.expert_rows(saved["adaptation"], evals["moec"], at) if r.get("slot") is not None
            and "eval_episodes" in r}
    experts = []
    for slot in sorted(int(k) for k in at["slots"]):
        r = rows.get(slot, {})
        experts.append({"slot": slot, "tag": slot_tag[slot], "subgoal": r.get("subgoal"),
                        "round": r.get("round"), "context": r.get("context"), "own_before": r.get("own_before"),
                        "own_after": r.get("own_after"), "eval_episodes": r.get("eval_episodes"),
                        "eval_successes": r.get("eval_successes"), **at["slots"][str(slot)]})
    tw = report.tag_worlds(evals, slot_tag)
    for name, sub in (("moec", sub_m), ("base", sub_b)):  # the records a run made today keeps, read the same way
        evals[name]["first_expert"] = first_expert.record(sub)
    first, agree = first_expert.from_evals(evals, slot_tag)
    for e in experts:
        e["first"] = first_expert_counts([x for x in first if x["slot"] == e["slot"]])
    return {"run_dir": str(run_dir), "seed": cfg.seed, "run_commit": saved.get("meta", {}).get("commit"),
            "worlds": int(worlds.n), "reproduced": reproduced, "none": at["none"], "experts": experts,
            "first_agree": agree, "first_rows": first, "tag_worlds": tw["by_tag"], "none_worlds": tw["none"],
            "wall_s": round(time.perf_counter() - t0, 1)}


def to_markdown(out: dict) -> str:
    from experiments.stats import fmt_p as _p

    def cell(a):
        return f"{a['worlds']} | {a['successes']} | {a['ref_successes']} | +{a['wins']} / -{a['losses']} | {_p(a['p_value'])}"

    def short(a):
        return f"{a['successes']} vs {a['ref_successes']} (+{a['wins']}/-{a['losses']}, p = {_p(a['p_value'])})"

    pooled = out["pooled"]
    lines = [f"# Experts against the base controller on their own evaluation worlds ({out['protocol']} protocol)", "",
             f"`{out['command']}` at commit `{out['commit'][:7] if out['commit'] else '?'}`, {out['wall_s']:.0f} s on "
             f"{out['machine'].get('cpu', '?')}." + (
                 f" Pooled again from its per-world rows by `{out['repooled']['command']}` at "
                 f"`{(out['repooled']['commit'] or '?')[:7]}`." if "repooled" in out else ""), "",
             "The base controller plays the same worlds with the same resets and action noise, so a world's two "
             "episodes are the same until its first expert takes over (t0); from there the base's episode is that "
             "world without any expert.", "",
             *first_expert.markdown(pooled, "## Each world's first expert (pooled over runs, by its subgoal tag)")]
    lines += ["", "## Worlds that ran each tag's experts at any point (descriptive)", "",
              "A world counts under every tag it ran, and whether a later expert runs depends on what the earlier "
              "ones did, so these rows overlap and are not a counterfactual of one tag. The last row: worlds that ran "
              "no expert, where the two evaluations should play the same episode (+0 / -0 is consistent with that).", "",
              "| tag | worlds | MoEC | base | +/- | p |", "|---|---:|---:|---:|---|---:|"]
    for tag, a in sorted(pooled["by_tag"].items()):
        lines.append(f"| {tag} | {cell(a)} |")
    lines.append(f"| (no expert) | {cell(pooled['none'])} |")
    lines += ["", "## Per run and expert", "",
              "Any use: the worlds that ran the slot at any point, solved by MoEC vs the base. As first expert: the "
              "worlds where it was the first expert, its subgoal completed and the task solved, MoEC vs base.", "",
              "| run | seed | reproduced (base, MoEC) | slot | tag | subgoal | own: base -> expert | any use: worlds "
              "| MoEC vs base | as first expert: worlds | subgoal | task |", "|---|---:|---|---:|---|---|---|---:|---|---:|---|---|"]
    f = lambda x: "-" if x is None else f"{100 * x:.0f}"  # noqa: E731

    def rep(r, v):
        x = r["reproduced"][v]
        if x["worlds_differing"] is None:
            return "not in the run"
        return "yes" if x["equal"] else f"{x['worlds_differing']} worlds differ"

    for name, r in out["runs"].items():
        rp = f"{rep(r, 'base')}, {rep(r, 'moec')}"
        for e in r["experts"]:
            fe = e["first"]
            lines.append(f"| {name} | {r['seed']} | {rp} | {e['slot']} | {e['tag']} | {e['subgoal'] or '-'} | "
                         f"{f(e['own_before'])} -> {f(e['own_after'])} | {e['worlds']} | {short(e)} | "
                         f"{fe['task']['worlds']} | {short(fe['subgoal']) if fe['task']['worlds'] else '-'} | "
                         f"{short(fe['task']) if fe['task']['worlds'] else '-'} |")
        n = r["none"]
        lines.append(f"| {name} | {r['seed']} | {rp} | - | (no expert) | - | - | {n['worlds']} | {short(n)} | - | - | - |")
    return "\n".join(lines) + "\n"


def repool(ap, a, argv) -> dict:
    """``--repool``: a saved attribution's pooled first-expert part made again from its per-world rows."""
    import json
    import shlex

    from moec_jax.infra.io import write_atomic, write_json
    if len(a.run_dirs) != 1 or a.out is None:
        ap.error("--repool takes one expert_attribution.json and --out DIR")
    path = Path(a.run_dirs[0])
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        ap.error(f"{str(path)!r} is not a readable expert_attribution.json ({e})")
    top = ("runs", "pooled", "command", "commit", "protocol", "machine", "wall_s")
    per_run = ("first_rows", "first_agree", "experts", "none", "reproduced", "seed")
    if (not isinstance(out, dict) or not all(k in out for k in top) or not isinstance(out["runs"], dict)
            or not all(isinstance(r, dict) and all(k in r for k in per_run) for r in out["runs"].values())):
        ap.error(f"{str(path)!r} is not an expert_attribution.json: it needs {list(top)} and, per run, {list(per_run)}")
    out["pooled"] |= pool_first(out["runs"])
    out["repooled"] = {"command": "python -m experiments.analysis.expert_attribution " + shlex.join(
        argv if argv is not None else sys.argv[1:]), "commit": git_commit()}
    out_dir = Path(a.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "expert_attribution.json", out)
    write_atomic(out_dir / "expert_attribution.md", to_markdown(out))
    print(f"wrote {out_dir / 'expert_attribution.json'} and .md", file=sys.stderr)
    return out


def main(argv=None) -> dict:
    import os
    import platform
    import shlex

    from experiments.seeds import pooled_counts
    from moec_jax import adapt
    from moec_jax.infra.io import Progress, cpu_model, write_atomic, write_json
    ap = argparse.ArgumentParser(prog="python -m experiments.analysis.expert_attribution", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", help="run directories with their adaptation checkpoints (adapt/round_*)")
    ap.add_argument("--protocol", default=None, choices=adapt.PROTOCOLS, help="default: held_out")
    ap.add_argument("--compact-min", type=int, default=None,
                    help="the evaluations' batch compaction (adapt.compact_min; 0: off; the same results; default 64)")
    ap.add_argument("--out", default=None, help="output directory (default: the first run's parent)")
    ap.add_argument("--repool", action="store_true",
                    help="RUN_DIR is an expert_attribution.json: pool its per-world rows again (e.g. after this "
                         "command gained a table) and write the .json / .md to --out, without re-playing anything")
    a = ap.parse_args(argv)
    checks.outputs(ap, dirs={"--out": a.out})
    if a.repool:
        if a.protocol is not None or a.compact_min is not None:
            ap.error("--repool re-pools saved rows: --protocol and --compact-min do not apply")
        return repool(ap, a, argv)
    a.protocol = a.protocol or "held_out"
    a.compact_min = 64 if a.compact_min is None else a.compact_min
    names = [Path(d).name for d in a.run_dirs]
    if len(set(names)) != len(names):
        ap.error(f"run directories need distinct names, got {names}")
    saved = [read_results(ap, d) for d in a.run_dirs]  # every run's results checked before the first compile
    out_dir = Path(a.out) if a.out else Path(a.run_dirs[0]).resolve().parent
    if a.out is None:  # a given --out was probed before any work
        checks.outputs(ap, dirs={"--out (default: the first run's parent)": out_dir})
    t0 = time.perf_counter()
    runs = {}
    with Progress(len(a.run_dirs), "expert attribution", unit="run") as bar:
        for name, d, res in zip(names, a.run_dirs, saved):
            runs[name] = attribute_run(ap, d, res, a.protocol, a.compact_min)
            bar.update(1)
    tags = sorted({t for r in runs.values() for t in r["tag_worlds"]})
    pooled = {"by_tag": {t: pooled_counts([r["tag_worlds"][t] for r in runs.values() if t in r["tag_worlds"]])
                         for t in tags},
              "none": pooled_counts([r["none_worlds"] for r in runs.values()])}
    pooled |= pool_first(runs)
    for r in runs.values():  # the per-world lists served the pooling; the counts stay (first_rows is small)
        r.pop("tag_worlds"), r.pop("none_worlds")
    out = {"command": "python -m experiments.analysis.expert_attribution " + shlex.join(argv if argv is not None else sys.argv[1:]),
           "protocol": a.protocol, "compact_min": a.compact_min, "commit": git_commit(), "runs": runs,
           "pooled": pooled, "wall_s": round(time.perf_counter() - t0, 1),
           "machine": {"platform": platform.platform(), "cpu": cpu_model(), "cpu_count": os.cpu_count()}}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "expert_attribution.json", out)
    write_atomic(out_dir / "expert_attribution.md", to_markdown(out))
    print(f"wrote {out_dir / 'expert_attribution.json'} and .md", file=sys.stderr)
    return out


if __name__ == "__main__":
    main()
