"""Solvability table: the scripted teacher on every task, ``python -m experiments.build.teacher_eval``.

    python -m experiments.build.teacher_eval [--tasks all|GROUP|NAME ...] [--trials N] [--seed S]
                                       [--out DIR] [--max-searches K] [--chunk C]

For each task the graph planner (:mod:`moec_jax.scripted.planner`) makes a plan from the
task's initial inventory; the teacher (:mod:`moec_jax.scripted.teacher`) executes it in
``N`` seeded worlds per task, all tasks of a horizon (short 1500 / long 12000 steps,
Table 5) vmapped together.  Success is the task's target obtained (and equipped for
Armor) within the step limit, as in the evaluation protocol.  Writes
``DIR/solvability.json`` and ``DIR/solvability.md`` (a per-group table like the
paper's Table 1: mean and std of success across tasks, and steps used).
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import tasks as task_lib
from envs.contexts import get_context
from envs.types import StaticEnvParams
from moec_jax.infra import checks
from moec_jax.rl.rollout import group_table, task_table
from moec_jax.infra.io import Progress, write_atomic, write_json
from moec_jax.scripted import planner, teacher
from moec_jax.infra import prng


def resolve_tasks(selectors) -> list[task_lib.Task]:
    out, seen = [], set()
    for s in selectors:
        for t in task_lib.tasks_in(s):
            if t.name not in seen:
                seen.add(t.name)
                out.append(t)
    return out


def run_teacher(task_list, trials: int, seed: int, sp: StaticEnvParams, max_searches: int = 8,
                chunk: int = 250, desc: str = "teacher", context: str | None = None):
    """Run the teacher on ``trials`` worlds per task (in ``context``, an ``envs.contexts`` name; None: each
    task's own world); returns per-world arrays and plans."""
    plans = {t.name: planner.plan_task(t) for t in task_list}
    worlds = [t for t in task_list for _ in range(trials)]
    rows = np.stack([planner.plan_array(plans[t.name])[0] for t in worlds])
    lens = np.array([len(plans[t.name]) for t in worlds], np.int32)
    params = task_lib.stack_params([task_lib.task_params(t, context=context) for t in worlds])
    keys = jax.random.split(jax.random.PRNGKey(seed), len(worlds))
    carry = jax.jit(lambda k, p, r, n: teacher.init_rollout(k, p, r, n, sp))(keys, params, jnp.asarray(rows),
                                                                            jnp.asarray(lens))
    step = jax.jit(lambda k, c, p: teacher.rollout(k, c, p, sp, chunk, max_searches)[0])
    horizon = max(t.max_steps for t in task_list)
    key = jax.random.PRNGKey(seed + 1)
    t0 = time.perf_counter()
    with Progress(horizon, desc) as bar:
        for i in range(0, horizon, chunk):
            carry = step(jax.random.fold_in(key, i), carry, params)
            bar.update(chunk)
            if bool(carry.done.all()):
                break
    wall = time.perf_counter() - t0
    return plans, carry, wall


def summarise(task_list, trials, plans, carry) -> dict:
    succ = np.asarray(carry.success).reshape(len(task_list), trials)
    base = task_table([t.name for t in task_list], trials, carry.success, carry.steps,
                      np.repeat([t.max_steps for t in task_list], trials))
    ptr = np.asarray(carry.policy.ptr).reshape(len(task_list), trials)
    failed = np.asarray(carry.policy.failed).reshape(len(task_list), trials)
    health = np.asarray(carry.state.health).reshape(len(task_list), trials)
    per_task = {}
    for t, s, p, f, h in zip(task_list, succ, ptr, failed, health):
        plan = plans[t.name]
        stalled = [str(plan[min(int(x), len(plan) - 1)]) for x, ok in zip(p, s) if not ok]
        per_task[t.name] = {
            **base[t.name], "plan": planner.format_plan(plan), "plan_length": len(plan),
            "failures": {"died": int(((h <= 0) & ~s).sum()), "macro_infeasible": int((f & ~s).sum()),
                         "timed_out": int(((h > 0) & ~f & ~s).sum())},
            "stalled_at": sorted(set(stalled)),
        }
    return per_task


def markdown(res: dict) -> str:
    m = res["meta"]
    where = f", context `{m['context']}`" if m.get("context") else ""
    lines = [f"# Solvability: scripted teacher, {m['trials']} worlds per task (seed {m['seed']}){where}", "",
             f"World {m['world']}; {m['date']}; {m['machine']}; wall time {m['wall_s']:.0f} s.", "",
             "| group | tasks | success % (mean ± std across tasks) | tasks with success > 0 | mean steps when solved |",
             "|---|---:|---:|---:|---:|"]
    for g, r in res["groups"].items():
        ts = [v for v in res["tasks"].values() if v["group"] == g]
        solved = sum(v["successes"] > 0 for v in ts)
        st = [v["mean_steps_when_solved"] for v in ts if v["mean_steps_when_solved"] is not None]
        lines.append(f"| {g} | {r['tasks']} | {100 * r['mean']:.1f} ± {100 * r['std']:.1f} | {solved}/{len(ts)} | "
                     f"{np.mean(st):.0f} |" if st else f"| {g} | {r['tasks']} | {100 * r['mean']:.1f} ± "
                     f"{100 * r['std']:.1f} | {solved}/{len(ts)} | - |")
    lines += ["", "| task | group | success % | steps when solved (limit) | failures (died / infeasible / timed out) "
              "| stalled at |", "|---|---|---:|---:|---|---|"]
    for name, r in res["tasks"].items():
        ms = f"{r['mean_steps_when_solved']:.0f}" if r["mean_steps_when_solved"] is not None else "-"
        f = r["failures"]
        lines.append(f"| {name} | {r['group']} | {100 * r['success_rate']:.0f} | {ms} ({r['max_steps']}) | "
                     f"{f['died']} / {f['macro_infeasible']} / {f['timed_out']} | {'; '.join(r['stalled_at'])} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["all"], help="'all', group names or task names")
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/solvability")
    ap.add_argument("--max-searches", type=int, default=16, help="grid searches per step across the batch")
    ap.add_argument("--chunk", type=int, default=250, help="steps per jitted call (progress granularity)")
    ap.add_argument("--contexts", nargs="+", default=None, metavar="CONTEXT",
                    help="envs.contexts names: the table once per context (default: each task's own world)")
    a = ap.parse_args(argv)
    try:
        task_list = resolve_tasks(a.tasks)
    except KeyError as e:
        ap.error(str(e).strip('"'))
    for name, v, lo in (("--trials", a.trials, 1), ("--max-searches", a.max_searches, 1), ("--chunk", a.chunk, 1)):
        if v < lo:
            ap.error(f"{name}={v} must be >= {lo}")
    try:
        for c in a.contexts or ():
            get_context(c)
        checks.seed(a.seed)
        checks.writable_dir(a.out, "--out")
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    sp = StaticEnvParams()
    t0 = time.time()
    by_context = {}
    for context in (a.contexts or [None]):
        per_task = {}
        for horizon in ("short", "long"):
            group = [t for t in task_list if t.horizon == horizon]
            if not group:
                continue
            where = f", {context}" if context else ""
            plans, carry, _ = run_teacher(group, a.trials, a.seed, sp, a.max_searches, a.chunk,
                                          desc=f"teacher ({horizon}, {len(group)} tasks x {a.trials}{where})",
                                          context=context)
            per_task.update(summarise(group, a.trials, plans, carry))
        order = [t.name for t in task_list]
        by_context[context] = {n: per_task[n] for n in order}
    meta = {"trials": a.trials, "seed": a.seed, "world": f"{sp.size}x{sp.size}x{sp.height}", "wall_s": time.time() - t0,
            "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": platform.platform(), "backend": jax.default_backend(),
            "command": "python -m experiments.build.teacher_eval " + " ".join(argv if argv is not None else sys.argv[1:])}
    if a.contexts is None:
        per_task = by_context[None]
        res = {"tasks": per_task, "groups": group_table(per_task), "meta": meta}
        md = markdown(res)
    else:
        res = {"contexts": {c: {"tasks": t, "groups": group_table(t)} for c, t in by_context.items()}, "meta": meta}
        md = "\n".join(markdown({**r, "meta": {**meta, "context": c}}) for c, r in res["contexts"].items())
    out = Path(a.out)
    write_json(out / "solvability.json", res)
    write_atomic(out / "solvability.md", md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
