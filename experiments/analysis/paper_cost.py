"""Where a run's wall time goes, and what it would be at another trial count:
``python -m experiments.analysis.paper_cost RUN_DIR [--trials 10] [--out benchmarks/results/paper_cost.json]``.

Reads a finished run's ``results.json`` (its per-phase wall times: each adaptation round's ``episode``,
``subgoal_starts``, ``ppo``, ``own_context`` and ``mono`` (full fine-tuning's PPO); each frozen evaluation's ``wall_s``; each study's; the process
total ``meta.wall_s``) and writes one row per phase with the time measured and the time extrapolated to
``--trials`` trials per task.  The model, stated so it can be checked against a full run:

* **scales with the trial count** (linear in worlds): the adaptation rounds' episodes and every frozen evaluation.
  Their worlds are ``tasks x trials``; with finished worlds dropped (``compact_min``) their cost is close to the
  world-steps played, which grow with the worlds.  Compilation inside them is counted too, so this overstates
  them a little.
* **fixed**: a round's subgoal-start generation, PPO and own-context check (their sizes are the new heads, at most
  ``adapt.max_new_experts`` per round, the start bank and the check's copies, none of them set by the trials;
  ``new_heads`` per round is recorded, since a round with fewer failures trains fewer heads), the studies (their
  own sizes) and the rest of the process (start, loading, figures and the report: ``meta.wall_s`` minus the
  phases).

Evaluations that share another's episodes (``same_episode_as``) or a batch's wall are counted once.  The
headline protocol (``--headline``: base, MoEC and full fine-tuning under ``held_out`` and ``rerun``, and the
rounds) is summed apart from the additions (other ablations, studies), as issue #46 asks for them.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

from moec_jax.adapt.variants import is_main
from moec_jax.infra import checks
from moec_jax.infra.io import write_json

ROUND_PHASES = {"episode": "trials", "subgoal_starts": "fixed", "ppo": "fixed", "own_context": "fixed", "mono": "fixed"}


def phases(results: dict) -> list[dict]:
    """Rows ``{phase, group, wall_s, scales}`` (group: ``adaptation`` / ``headline`` / ``addition`` / ``rest``)
    of a run's results, in the order they ran."""
    rows = []
    for r in results.get("adaptation", {}).get("rounds", []):
        walls = r.get("wall_s", {})
        unknown = set(walls) - set(ROUND_PHASES)
        if unknown:
            raise ValueError(f"round {r.get('round')}: wall phases {sorted(unknown)} not in {sorted(ROUND_PHASES)}")
        for k, scale in ROUND_PHASES.items():
            if k in walls:
                rows.append({"phase": f"round {r['round']}: {k}", "group": "adaptation", "wall_s": float(walls[k]),
                             "scales": scale, "new_heads": len(r.get("trained") or [])})
    seen_batches = set()
    for name, ev in results.get("evaluations", {}).items():
        if "same_episode_as" in ev or "skipped" in ev:  # no episodes of its own (``skipped_evaluations`` lists why)
            continue
        batch = ev.get("batch")
        if batch:  # one batch's wall shared evenly by its variants: count the batch once
            key = tuple(batch["variants"])
            if key in seen_batches:
                continue
            seen_batches.add(key)
            wall, label = float(batch["wall_s"]), "eval " + " + ".join(batch["variants"])
            head = all(is_main(v) for v in batch["variants"])
        else:
            wall, label, head = float(ev.get("wall_s", 0.0)), f"eval {name}", is_main(name)
        rows.append({"phase": label, "group": "headline" if head else "addition", "wall_s": wall, "scales": "trials"})
    for name, st in (results.get("studies") or {}).items():
        if isinstance(st, dict) and "wall_s" in st:
            rows.append({"phase": f"study {name}", "group": "addition", "wall_s": float(st["wall_s"]), "scales": "fixed"})
    total = float(results["meta"]["wall_s"])
    adds = results["meta"].get("additions") or {}
    if not adds:  # one run did everything: the rest is its own
        rest = total - sum(r["wall_s"] for r in rows)
        rows.append({"phase": "rest of the process (start, loading, report, figures)", "group": "rest",
                     "wall_s": max(rest, 0.0), "scales": "fixed"})
        return rows
    # meta.wall_s is the run's own (the headline protocol); each addition's process is timed apart (run.RunClock)
    own = total - sum(r["wall_s"] for r in rows if r["group"] != "addition")
    more = sum(float(a["wall_s"]) for a in adds.values()) - sum(r["wall_s"] for r in rows if r["group"] == "addition")
    rows.append({"phase": "rest of the process (start, loading, report, figures)", "group": "rest",
                 "wall_s": max(own, 0.0), "scales": "fixed"})
    rows.append({"phase": "rest of the additions (their processes' start, loading, the no-merge arm's own rounds, "
                          "reports)", "group": "addition", "wall_s": max(more, 0.0), "scales": "fixed"})
    return rows


def cost_table(results: dict, trials: int) -> dict:
    """``{measured_trials, target_trials, rows, totals}``: every phase measured and at ``trials`` trials, and the
    totals for the headline protocol (rounds, headline evaluations, the rest) and the additions."""
    measured = int(results["meta"]["config"]["trials"])
    if trials < 1:
        raise ValueError(f"trials={trials} must be >= 1")
    f = trials / measured
    rows = [r | {"at_target_s": r["wall_s"] * (f if r["scales"] == "trials" else 1.0)} for r in phases(results)]
    def tot(groups):
        sel = [r for r in rows if r["group"] in groups]
        return {"measured_s": sum(r["wall_s"] for r in sel), "at_target_s": sum(r["at_target_s"] for r in sel)}
    return {"measured_trials": measured, "target_trials": trials, "tasks": len(results.get("evaluations", {}).get("base", {}).get("tasks", {})),
            "rows": rows, "skipped_evaluations": {k: v["skipped"] for k, v in results.get("evaluations", {}).items()
                                                  if "skipped" in v}, "totals": {"headline": tot({"adaptation", "headline", "rest"}), "additions": tot({"addition"}),
                                     "all": tot({"adaptation", "headline", "addition", "rest"})},
            "meta_wall_s": float(results["meta"]["wall_s"]), "commit": results["meta"].get("commit"),
            "processor": results["meta"].get("processor"), "cpu_kind": results["meta"].get("cpu_kind")}


def markdown(res: dict) -> str:
    m, t = res["measured_trials"], res["target_trials"]
    lines = [f"| phase | group | scales with | measured s ({m} trials) | at {t} trials s |", "|---|---|---|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['phase']} | {r['group']} | {r['scales']} | {r['wall_s']:.0f} | {r['at_target_s']:.0f} |")
    for k, v in res["totals"].items():
        lines.append(f"| **{k}** | | | **{v['measured_s']:.0f}** | **{v['at_target_s']:.0f}** |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("run_dir", help="a finished run (its results.json)")
    ap.add_argument("--trials", type=int, default=10, help="the trial count to extrapolate to (the paper's 10)")
    ap.add_argument("--out", default="", help="write the JSON here (e.g. benchmarks/results/paper_cost.json)")
    a = ap.parse_args(argv)
    if a.trials < 1:
        ap.error(f"--trials={a.trials} must be >= 1")
    if a.out:
        checks.outputs(ap, files={"--out": (a.out, ".json")})
    path = pathlib.Path(a.run_dir) / "results.json"
    if not path.is_file():
        ap.error(f"{path} does not exist: give a finished run's directory")
    try:
        res = cost_table(json.loads(path.read_text()), a.trials) | {"run": str(a.run_dir)}
    except (ValueError, KeyError, TypeError) as e:  # a broken or foreign results.json (JSONDecodeError is a ValueError)
        ap.error(f"{path}: not a run's results ({type(e).__name__}: {e})")
    print(markdown(res))
    print(json.dumps(res))
    if a.out:
        write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
