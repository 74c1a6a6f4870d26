"""What a step cap on long tasks cuts off: ``python -m experiments.analysis.step_limits RUN_DIR [--cap 3000]``.

Reads a run's frozen evaluations (``RUN_DIR/evals/<variant>.json``: every world's steps and success) made at
Table 5's limits (e.g. ``python -m experiments.run --name limits_12000 --set step_limit_long=12000 adapt_rounds=0
trials=12``: the base controller alone, the default preset's tasks) and says, per long task, how many of its
successes came within ``--cap`` steps (the default preset's ``step_limit_long``) and how many only after it:
what the cap costs the benchmark (issue #43: the deep-ore tasks, where the experts can matter, are long).
Prints Markdown and JSON (``--out`` writes the JSON).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

from envs import tasks as task_lib
from moec_jax.infra import checks
from moec_jax.infra.io import write_json


def cut_off(evaluation: dict, cap: int, task_order: list[str]) -> dict:
    """Per long task of ``evaluation`` (a frozen evaluation's JSON; its worlds task-major in the run's
    ``task_order``, ``RunConfig.task_names``): worlds, successes within its limit, within ``cap`` steps, and the
    limit it ran under; plus the totals."""
    steps, ok = evaluation["world_steps"], evaluation["world_success"]
    out, i = {}, 0
    for name in task_order:
        t = evaluation["tasks"][name]
        n = t["trials"]
        s, w = steps[i:i + n], ok[i:i + n]
        i += n
        if task_lib.get_task(name).horizon != "long":
            continue
        out[name] = {"worlds": n, "max_steps": t["max_steps"], "solved": int(sum(w)),
                     "solved_within_cap": int(sum(o and st <= cap for o, st in zip(w, s)))}
    tot = {k: sum(r[k] for r in out.values()) for k in ("worlds", "solved", "solved_within_cap")}
    return {"cap": cap, "tasks": out, "total": tot}


def markdown(res: dict, variant: str) -> str:
    f = lambda a, n: f"{a}/{n} ({100 * a / n:.0f} %)" if n else "-"  # noqa: E731
    lines = [f"Long tasks, `{variant}`: successes within the run's limit and within {res['cap']} steps.", "",
             "| task | limit | solved | solved within the cap | cut off by the cap |", "|---|---:|---:|---:|---:|"]
    for name, r in res["tasks"].items():
        lines.append(f"| {name} | {r['max_steps']} | {f(r['solved'], r['worlds'])} | "
                     f"{f(r['solved_within_cap'], r['worlds'])} | {r['solved'] - r['solved_within_cap']} |")
    t = res["total"]
    lines.append(f"| **all** | | {f(t['solved'], t['worlds'])} | {f(t['solved_within_cap'], t['worlds'])} | "
                 f"{t['solved'] - t['solved_within_cap']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("run_dir", help="a run made at Table 5's limits (its evals/<variant>.json)")
    ap.add_argument("--cap", type=int, default=3000, help="the step cap to measure (the default preset's long limit)")
    ap.add_argument("--variant", default="base", help="which evaluation to read (default: base)")
    ap.add_argument("--out", default="", help="write the JSON here")
    a = ap.parse_args(argv)
    if a.cap < 1:
        ap.error(f"--cap={a.cap} must be >= 1")
    if a.out:
        checks.outputs(ap, files={"--out": (a.out, ".json")})
    path = pathlib.Path(a.run_dir) / "evals" / f"{a.variant}.json"
    if not path.is_file():
        ap.error(f"{path} does not exist: give a run directory with evals/{a.variant}.json")
    from experiments import config as cfg_lib
    ev = json.loads(path.read_text())
    order = cfg_lib.load_run_config(a.run_dir).task_names()
    res = cut_off(ev, a.cap, order) | {"run": str(a.run_dir), "variant": a.variant}
    print(markdown(res, a.variant))
    print(json.dumps(res))
    if a.out:
        write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
