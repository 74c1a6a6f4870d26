"""A run's Table 1 and Table 2 beside the paper's: ``python -m experiments.analysis.paper_table RUN_DIR [--out DIR]``.

Reads a finished run (``RUN_DIR/results.json``, e.g. ``python -m experiments.run --preset paper``) and prints,
per task group, the mean ± std across the group's tasks of our base controller (the paper's *w/o memory*), full
fine-tuning and MoEC under each protocol the run evaluated, beside the paper's Table 1 (MoEC, JARVIS-1 and
Optimus-1, the AVG rows); then Table 2's fourteen tasks, *w/o memory* and MoEC, ours beside the paper's.
``--out`` writes ``paper_table.json`` and ``paper_table.md``.

The paper's numbers are copied from its Tables 1 and 2 (``../shared/paper/moec_paper.txt``): success in percent
over its randomized trials in Minecraft with STEVE-1 and GPT-4o; ours are VoxelCraft with our base controller and
the rule judge, so the columns compare protocols and trends, not agents on one world.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

from envs import tasks as task_lib
from experiments import config as cfg_lib, report
from moec_jax.infra import checks
from moec_jax.infra.io import write_atomic, write_json

# Table 1's AVG rows (mean, std across the group's tasks, %): MoEC and the two strongest baselines.
PAPER_TABLE1 = {
    "Wooden": {"moec": (96.08, 3.53), "jarvis1": (88.84, 16.82), "optimus1": (98.67, 1.95)},
    "Stone": {"moec": (92.91, 6.15), "jarvis1": (88.69, 4.87), "optimus1": (92.61, 4.02)},
    "Iron": {"moec": (46.28, 9.78), "jarvis1": (34.63, 10.61), "optimus1": (48.29, 7.69)},
    "Redstone": {"moec": (25.24, 6.06), "jarvis1": (17.51, 9.34), "optimus1": (25.12, 8.69)},
    "Golden": {"moec": (8.75, 4.53), "jarvis1": (6.85, 4.71), "optimus1": (8.51, 5.69)},
    "Diamond": {"moec": (10.04, 2.58), "jarvis1": (8.99, 2.68), "optimus1": (11.61, 5.75)},
    "Armor": {"moec": (23.79, 25.78), "jarvis1": (13.44, 14.62), "optimus1": (23.12, 22.46)},
    "Decoration": {"moec": (56.48, 16.56), "jarvis1": (46.67, 23.39), "optimus1": None},
    "Food": {"moec": (50.75, 6.09), "jarvis1": (46.75, 11.16), "optimus1": None},
}
# Table 2 (a fraction in the paper, % here): per task, w/o memory, the expert groups enabled cumulatively (log,
# stone, iron, redstone, gold, diamond; None where the paper prints "-": the task does not involve the group), MoEC.
TABLE2_COLUMNS = ("base", "log", "stone", "iron", "redstone", "gold", "diamond", "moec")
_ = None
PAPER_TABLE2 = {
    "composter": (82.98, 89.36, _, _, _, _, _, 89.36), "bowl": (93.62, 95.74, _, _, _, _, _, 95.74),
    "stone_shovel": (86.49, 89.19, 94.59, _, _, _, _, 94.59), "stone": (84.13, 84.13, 87.30, _, _, _, _, 87.30),
    "chain": (33.90, 37.29, 47.46, 45.76, _, _, _, 45.76), "shears": (32.81, 32.81, 57.81, 57.81, _, _, _, 57.81),
    "shield": (42.42, 40.91, 43.94, 53.03, _, _, _, 53.03),
    "golden_helmet": (6.67, 6.67, 8.00, 8.00, _, 10.67, _, 10.67),
    "piston": (25.32, 26.58, 25.32, 27.85, 30.38, _, _, 30.38),
    "redstone_torch": (22.47, 24.72, 24.72, 26.97, 28.09, _, _, 28.09),
    "golden_hoe": (2.90, 1.45, 4.35, 5.80, _, 5.80, _, 5.80),
    "golden_shovel": (5.48, 5.48, 5.48, 6.85, _, 8.82, _, 8.82),
    "diamond_pickaxe": (6.65, 6.79, 6.65, 7.80, _, _, 8.82, 8.82),
    "diamond_axe": (4.23, 4.23, 2.82, 5.63, _, _, 8.45, 8.45),
}
VARIANTS = ("base", "full_ft", "moec")


def _group_worlds(evaluation: dict, order: list[str], group: str) -> list[bool]:
    """The world successes of ``group``'s tasks in a frozen evaluation (worlds task-major in the run's task
    ``order``, each task ``trials`` worlds)."""
    out, i, ws = [], 0, evaluation["world_success"]
    if sum(evaluation["tasks"][t]["trials"] for t in order) != len(ws):
        raise ValueError(f"the run's {len(ws)} worlds are not its tasks' trials in this task order")
    for t in order:
        n = evaluation["tasks"][t]["trials"]
        if abs(sum(ws[i:i + n]) / n - evaluation["tasks"][t]["success_rate"]) > 1e-9:  # the order is the run's
            raise ValueError(f"worlds {i}-{i + n - 1} are not task {t}'s (its success rate differs): the task order "
                             "is not the one the run was made with")
        if task_lib.get_task(t).group == group:
            out += list(ws[i:i + n])
        i += n
    return out


def _stats(rates: list[float]) -> dict:
    m = math.fsum(rates) / len(rates)
    sd = math.sqrt(math.fsum((r - m) ** 2 for r in rates) / len(rates)) if len(rates) > 1 else 0.0
    return {"mean": 100 * m, "std": 100 * sd, "tasks": len(rates)}


def tables(results: dict) -> dict:
    """``{"table1": {group: {"ours": {variant: {mean, std, tasks}}, "paper": PAPER_TABLE1[group]}},
    "table2": {task: {"ours": {"base", "moec"}, "paper": {"base", "moec"}}}, "protocols", "trials"}`` from a
    run's ``results.json``; ``ours`` keys are ``<variant>`` for the headline protocol and ``<variant>@<protocol>``
    for the others (the run's own names).  ValueError if the run has no MoEC evaluation."""
    ev = results.get("evaluations", {})
    if "moec" not in ev or "tasks" not in ev["moec"]:
        raise ValueError("the run has no MoEC evaluation (evaluations.moec with its tasks)")
    names = [n for n in ev if n.split("@")[0] in VARIANTS and "tasks" in ev[n]]
    order = cfg_lib.RunConfig(**{"tasks": tuple(results["meta"]["config"]["tasks"])}).task_names()
    t1 = {}
    for group in PAPER_TABLE1:
        ours, vs_base = {}, {}
        for n in names:
            rates = [r["success_rate"] for t, r in ev[n]["tasks"].items() if task_lib.get_task(t).group == group]
            if rates:
                ours[n] = _stats(rates)
        for n in [n for n in names if n.split("@")[0] == "moec"]:
            base = n.replace("moec", "base", 1)
            pr = report.paired({v: {"world_success": _group_worlds(ev[v], order, group)} for v in (n, base) if v in ev},
                               n, base)
            if pr is not None and pr["worlds"]:
                vs_base[n] = {k: pr[k] for k in ("wins", "losses", "worlds", "p_value")}
        t1[group] = {"ours": ours, "moec_vs_base": vs_base,
                     "paper": {k: (None if v is None else {"mean": v[0], "std": v[1]}) for k, v in PAPER_TABLE1[group].items()}}
    t2 = {}
    for task, paper in PAPER_TABLE2.items():
        ours = {}
        for c in TABLE2_COLUMNS:
            n = c if c in ("base", "moec") else f"moec_w_{c}"
            if n in ev and "tasks" in ev[n] and task in ev[n]["tasks"]:
                ours[c] = 100 * ev[n]["tasks"][task]["success_rate"]
        t2[task] = {"group": task_lib.get_task(task).group, "ours": ours,
                    "paper": {c: v for c, v in zip(TABLE2_COLUMNS, paper) if v is not None}}
    trials = sorted({r["trials"] for r in ev["moec"]["tasks"].values()})
    return {"table1": t1, "table2": t2, "variants": names, "trials": trials,
            "tasks": len(ev["moec"]["tasks"])}


def _cell(r) -> str:
    return "-" if r is None else f"{r['mean']:.1f} ± {r['std']:.1f}"


def markdown(tab: dict) -> str:
    """Table 1 once per protocol the run evaluated (the headline's first), then Table 2."""
    names = tab["variants"]
    protocols = [""] + sorted({"@" + n.split("@", 1)[1] for n in names if "@" in n})
    lines = []
    for p in protocols:
        cols = [n for n in names if n.split("@", 1)[0] in VARIANTS and n[len(n.split("@", 1)[0]):] == p]
        moec = f"moec{p}"
        title = "held-out worlds (the headline protocol)" if not p else f"protocol `{p[1:]}`"
        lines += [f"Table 1, {title}: success % per group, mean ± std across its tasks", "",
                  "| group | tasks | " + " | ".join(f"ours: {n.split('@')[0]}" for n in cols)
                  + " | MoEC vs base: +/-, p | paper: MoEC | paper: JARVIS-1 | paper: Optimus-1 |",
                  "|---|---:|" + "---:|" * (len(cols) + 4)]
        for g, row in tab["table1"].items():
            k = max((r["tasks"] for r in row["ours"].values()), default=0)
            pv = row["moec_vs_base"].get(moec)
            lines.append(f"| {g} | {k} | " + " | ".join(_cell(row["ours"].get(n)) for n in cols)
                         + (" | -" if pv is None else f" | +{pv['wins']} / -{pv['losses']}, {pv['p_value']:.2g}")
                         + " | " + " | ".join(_cell(row["paper"][q]) for q in ("moec", "jarvis1", "optimus1")) + " |")
        lines.append("")
    lines += ["Table 2's tasks, success % held out, ours / the paper's (`w/ <group>`: the expert groups up to it "
              "enabled; the paper's \"-\": the task does not involve that group)", "",
              "| task | group | " + " | ".join("w/o memory" if c == "base" else "MoEC" if c == "moec" else f"w/ {c}"
                                             for c in TABLE2_COLUMNS) + " |",
              "|---|---|" + "---:|" * len(TABLE2_COLUMNS)]
    for t, row in tab["table2"].items():
        o, p = row["ours"], row["paper"]
        cell = lambda c: f"{o[c]:.1f}" if c in o else "·"  # noqa: E731
        lines.append(f"| {t} | {row['group']} | " + " | ".join(f"{cell(c)} / {p[c]:.1f}" if c in p else f"{cell(c)} / -"
                                                                 for c in TABLE2_COLUMNS) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", help="a finished run's directory (results.json)")
    ap.add_argument("--out", help="directory for paper_table.json and paper_table.md")
    a = ap.parse_args(argv)
    checks.outputs(ap, dirs={"--out": a.out})
    path = pathlib.Path(a.run_dir) / "results.json"
    try:
        tab = tables(json.loads(path.read_text()))
    except (OSError, json.JSONDecodeError, ValueError, KeyError, TypeError) as e:
        ap.error(f"{str(path)!r} is not a finished run's results.json ({type(e).__name__}: {e})")
    md = markdown(tab)
    print(md)
    if a.out:
        out = pathlib.Path(a.out)
        write_json(out / "paper_table.json", tab)
        write_atomic(out / "paper_table.md", md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
