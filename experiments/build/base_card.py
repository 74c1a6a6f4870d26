"""The base controller's card: what the base can do, per task and per motor subgoal in context,
next to the scripted teacher in the same worlds (issue #16).

    python -m experiments.build.base_card [--ckpt moec_jax/checkpoints/backbone] [--trials 10] [--seed 0]
        [--tasks all|GROUP|NAME ...] [--out benchmarks/results/base_card]

Both controllers run the graph planner's plan of every task (``trials`` seeded worlds per task,
the same reset keys for both) at Table 5's step limits (1500 short, 12000 long), frozen, in the one
evaluation loop (:mod:`moec_jax.rl.rollout`: a death is a failure).  The base is the learned head on
motor subgoals with the macro executor on the rest (:func:`moec_jax.scripted.dagger.plan_policy`,
actions sampled); the teacher is :mod:`moec_jax.scripted.teacher`.

1. **Per task** and per group (mean over the group's tasks), base vs teacher.
2. **Per motor subgoal in context**: every motor segment of those episodes (a run of steps on
   one plan row) is an attempt of its subgoal (verb + target, counts pooled), in the context it
   started in: the world's biome, day or night, surface or underground (the feet 3 or more cells
   below sea level; the ground of every biome is at or above it).  Success: the plan pointer moved past it (or the task was won on it).
   Steps when solved, and the base's mean policy entropy (nats) over its steps.  Base and teacher
   reach different subgoals (a base stuck on ``mine iron_ore`` never attempts ``mine diamond``), so
   each cell says how many attempts each had.

Writes ``OUT.json`` and ``OUT.md``; the README quotes the group table.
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

from envs import content
from envs.contexts import get_context
from envs import tasks as task_lib
from envs.types import AGENT_FEATURES, BIOMES
from moec_jax.infra import checks
from moec_jax.infra.io import Progress, cpu_model, git_commit, write_atomic, write_json
from moec_jax.nets.pretrained import DEFAULT_BACKBONE, load_pretrained
from moec_jax.rl import rollout as rollout_lib
from moec_jax.scripted import dagger
from moec_jax.infra import prng

CARD_STREAM = 21
DEFAULT_OUT = "benchmarks/results/base_card"
# The paper's base controller under the same planner (Table 2, "w/o memory"), lower ends.
PAPER_BARS = {"Wooden": 0.85, "Stone": 0.85, "Iron": 0.33, "Redstone": 0.22, "Armor": 0.20, "Golden": 0.04,
              "Diamond": 0.05}
UNDERGROUND_CELLS = 3
_DAY, _HEIGHT = AGENT_FEATURES.index("is_day"), AGENT_FEATURES.index("height")


def params_sha256(params) -> str:
    """A fingerprint of a checkpoint's parameters (every leaf's bytes in tree order), so a card can be
    matched to the checkpoint it measured wherever that is copied."""
    import hashlib
    h = hashlib.sha256()
    for x in jax.tree.leaves(params):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def subgoal_name(row) -> str:
    return f"{task_lib.VERBS[int(row[0])]} {content.TAG_NAMES[int(row[1])]}"


def _trace(c, a, ps, live):
    return {"ptr": ps.teacher.ptr, "row": ps.row, "live": live, "turn": ps.learner_turn, "ent": ps.entropy,
            "day": c.obs.agent[:, _DAY] > 0.5, "depth": c.obs.agent[:, _HEIGHT], "biome": c.state.biome}


def world_segments(ptr, row, turn, ent, day, depth, won: bool, height: int, sea_level: int) -> list[dict]:
    """Motor segments of one world's live steps (arrays ``[T]``: plan pointer, subgoal row ``[T, 3]``,
    head in charge, entropy, is_day, the feet's height as a fraction of ``height``): one dict
    per maximal run of one pointer value on a motor row the head acted on, with its subgoal, the
    light and depth at its start, solved (the pointer moved on, or ``won`` on the last segment),
    steps and the mean entropy over the head's steps."""
    out = []
    if len(ptr) == 0:
        return out
    cut = np.flatnonzero(np.diff(ptr) != 0) + 1
    for s, e in zip(np.r_[0, cut], np.r_[cut, len(ptr)]):
        r, t = row[s], turn[s:e]
        if not (0 <= r[0] <= task_lib.VERB["kill"]) or not t.any():
            continue  # not a motor segment (or only the macro executor's pick-up)
        last = e == len(ptr)
        out.append({"subgoal": subgoal_name(r), "light": "day" if day[s] else "night",
                    "depth": "underground" if depth[s] * height <= sea_level - UNDERGROUND_CELLS else "surface",
                    "solved": bool(won) if last else bool(ptr[e] > ptr[s]), "steps": int(e - s),
                    "entropy": float(np.mean(ent[s:e][t]))})
    return out


def run_policy(act, params, names, env_params, rows, lens, key, chunk: int, desc: str, sp, height: int,
               min_batch: int = 32, reset_keys=None):
    """One task episode per world under ``act`` -> (success [N], steps [N], died [N], segments list).

    Worlds that are done keep stepping in a vmapped batch (static shapes), so once at most a quarter of
    the batch is still running, the running worlds are gathered into a batch a quarter the size (at
    least ``min_batch``; one more compile per size).  The step keys are split per slot, so a world's
    trajectory after a compaction is another sample of the same episode distribution, not a replay."""
    n = len(names)
    init = jax.jit(lambda k, p, r, ln: dagger.init_rollout(k, p, r, ln, sp))
    run = jax.jit(lambda prm, k, c, p: rollout_lib.rollout(act, prm, k, c, p, sp, chunk, record=_trace))
    carry = init(jax.random.split(key, n) if reset_keys is None else reset_keys, env_params, rows, lens)
    horizon = int(np.max(np.asarray(env_params.max_steps)))
    slots = np.arange(n)  # world id of each batch slot (-1: padding, already done)
    p_cur = env_params
    per_world = [[] for _ in range(n)]
    success, steps, died = np.zeros(n, bool), np.zeros(n, np.int32), np.zeros(n, bool)

    def harvest(c, sl):
        real = sl >= 0
        success[sl[real]] = np.asarray(c.success)[real]
        steps[sl[real]] = np.asarray(c.steps)[real]
        died[sl[real]] = (np.asarray(c.died_at) >= 0)[real]

    with Progress(horizon, desc) as bar:
        for i in range(-(-horizon // chunk)):
            carry, tr = run(params, jax.random.fold_in(jax.random.fold_in(key, 1), i), carry, p_cur)
            tr = jax.device_get(tr)
            for j in np.flatnonzero(slots >= 0):
                if tr["live"][:, j].any():
                    per_world[slots[j]].append({k: v[:, j] for k, v in tr.items()})
            bar.update(chunk)
            done = np.asarray(carry.done) | (slots < 0)
            if done.all():
                break
            size = len(slots)
            if (~done).sum() <= size // 4 and size // 4 >= min_batch:
                harvest(carry, slots)
                keep = np.flatnonzero(~done)
                new = size // 4
                pick = np.r_[keep, np.flatnonzero(done)[: new - len(keep)]]
                sel = jnp.asarray(pick)
                carry, p_cur = (jax.tree.map(lambda x, sel=sel: x[sel], t) for t in (carry, p_cur))
                slots = np.where(np.arange(new) < len(keep), slots[pick], -1)
    harvest(carry, slots)
    segs = []
    for w in range(n):
        if not per_world[w]:
            continue
        t = {k: np.concatenate([c[k] for c in per_world[w]]) for k in per_world[w][0]}
        m = t["live"]
        for sg in world_segments(t["ptr"][m], t["row"][m], t["turn"][m], t["ent"][m], t["day"][m], t["depth"][m],
                                 bool(success[w]), height, sp.sea_level):
            segs.append({"world": w, "biome": BIOMES[int(t["biome"][0])], **sg})
    return success, steps, died, segs


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def subgoal_table(base_segs, teacher_segs) -> list[dict]:
    cells = {}
    for who, segs in (("base", base_segs), ("teacher", teacher_segs)):
        for s in segs:
            k = (s["subgoal"], s["biome"], s["light"], s["depth"])
            cells.setdefault(k, {"base": [], "teacher": []})[who].append(s)
    out = []
    for (g, b, light, depth), v in sorted(cells.items()):
        row = {"subgoal": g, "context": {"biome": b, "light": light, "depth": depth}}
        for who in ("base", "teacher"):
            ss = v[who]
            row[who] = float(np.mean([s["solved"] for s in ss])) if ss else None
            row[f"{who}_attempts"] = len(ss)
            row[f"{who}_steps_when_solved"] = _mean([s["steps"] for s in ss if s["solved"]])
        row["entropy"] = _mean([s["entropy"] for s in v["base"]])
        out.append(row)
    return out


def subgoal_summary(base_segs, teacher_segs) -> dict:
    """Per subgoal over all contexts: attempts, success and the base's entropy on solved / failed
    attempts (where it fails is where experts start from)."""
    out = {}
    for g in sorted({s["subgoal"] for s in base_segs + teacher_segs}):
        b = [s for s in base_segs if s["subgoal"] == g]
        t = [s for s in teacher_segs if s["subgoal"] == g]
        out[g] = {"base": float(np.mean([s["solved"] for s in b])) if b else None, "base_attempts": len(b),
                  "teacher": float(np.mean([s["solved"] for s in t])) if t else None, "teacher_attempts": len(t),
                  "entropy": _mean([s["entropy"] for s in b]),
                  "entropy_failed": _mean([s["entropy"] for s in b if not s["solved"]]),
                  "entropy_solved": _mean([s["entropy"] for s in b if s["solved"]])}
    return out


def controller_base(pipe, worlds, key, desc: str):
    """The base controller as MoEC runs it (``moec_jax.adapt.Pipeline`` with an empty memory: the
    base head on motor subgoals, the macro executor, failure detection and the rule judge, which
    replans planning errors) -> (success [N], steps [N], died [N], segments list)."""
    sp = pipe.sp
    per_world = [[] for _ in range(worlds.n)]
    keys = ("ptr", "row", "live", "entropy", "day", "height", "expert")

    def on_trace(tr):
        live = np.asarray(tr["live"])
        for w in np.flatnonzero(live.any(0)):
            per_world[w].append({k: np.asarray(tr[k])[:, w] for k in keys})

    with Progress(int(np.max(np.asarray(worlds.params.max_steps))), desc) as bar:
        res = pipe.episode(key, worlds, pipe.empty_memory(), progress=bar.update, on_trace=on_trace)
    success, steps = res.success, res.steps
    # The controller carry has no death time; an episode that ended before its step limit without
    # success ended by death (TimeStep.done is death, success or the limit).
    died = ~success & (steps < np.asarray(worlds.params.max_steps))
    biome = np.asarray(res.carry.state.biome)
    segs = []
    for w in range(worlds.n):
        if not per_world[w]:
            continue
        t = {k: np.concatenate([c[k] for c in per_world[w]]) for k in keys}
        m = t["live"] & (t["ptr"] >= 0)
        turn = t["expert"][m] != -2  # controller.MACRO: the macro executor's steps
        for sg in world_segments(t["ptr"][m], t["row"][m], turn, t["entropy"][m], t["day"][m],
                                 t["height"][m] / sp.height, bool(success[w]), sp.height, sp.sea_level):
            segs.append({"world": w, "biome": BIOMES[int(biome[w])], **sg})
    return success, steps, died, segs, res


def base_card(ckpt: str, trials: int, seed: int, selectors=("all",), chunk: int = 250, log=print,
              encoder_ckpt: str | None = None, context: str | None = None) -> dict:
    """The card (module docstring); ``context``: play every world in this ``envs.contexts`` context (None: each
    task's own world)."""
    from moec_jax.adapt import Pipeline, PipelineConfig, make_worlds
    from moec_jax.nets.pretrained import DEFAULT_ENCODER, load_encoder
    t0 = time.perf_counter()
    policy, params = load_pretrained(ckpt)
    sp = policy.sp
    enc_params, enc_cfg, _ = load_encoder(encoder_ckpt or DEFAULT_ENCODER)
    names_all = []
    for s in selectors:
        names_all += [t.name for t in task_lib.tasks_in(s) if t.name not in names_all]
    segs = {"base": [], "teacher": []}
    per_task, judge, worlds_ok = {}, {}, {}
    for h, horizon in enumerate(("short", "long")):
        names = [n for n in names_all if task_lib.get_task(n).horizon == horizon]
        if not names:
            continue
        worlds = make_worlds(names, trials, task_lib.SHORT_STEPS, task_lib.LONG_STEPS,
                             contexts=None if context is None else [context])
        pipe = Pipeline(policy, params, enc_params["symbolic"], enc_cfg, PipelineConfig(encoder="symbolic", chunk=chunk),
                        worlds.n, log=log)
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), CARD_STREAM), h)
        succ_b, steps_b, died_b, sg_b, res = controller_base(pipe, worlds, key, f"base {horizon} tasks")
        judge[horizon] = {"failures": int(res.failures.sum()), "planning": int(res.planning.sum()),
                          "control": int(res.control.sum())}
        # The teacher in the same worlds: the reset keys Pipeline.episode derives from ``key``.
        reset_keys = jax.random.split(jax.random.split(key)[0], worlds.n)
        succ_t, steps_t, died_t, sg_t = run_policy(dagger.teacher_plan_policy(sp), params, worlds.names, worlds.params,
                                                   worlds.plans, worlds.plan_lens, key, chunk,
                                                   f"teacher {horizon} tasks", sp, sp.height, reset_keys=reset_keys)
        for who, succ, steps, died, sg in (("base", succ_b, steps_b, died_b, sg_b),
                                           ("teacher", succ_t, steps_t, died_t, sg_t)):
            worlds_ok.setdefault(who, []).extend(bool(x) for x in succ)  # task-major, short then long
            for s in sg:
                s["task"] = worlds.names[s["world"]]
            segs[who] += sg
            table = rollout_lib.task_table(names, trials, succ, steps, np.asarray(worlds.params.max_steps))
            d = np.asarray(died).reshape(len(names), trials)
            for i, n in enumerate(names):
                per_task.setdefault(n, {"group": table[n]["group"], "trials": trials, "max_steps": table[n]["max_steps"]})
                per_task[n][who] = table[n]["success_rate"]
                per_task[n][f"{who}_steps_when_solved"] = table[n]["mean_steps_when_solved"]
                per_task[n][f"{who}_died"] = int(d[i].sum())
    groups = {}
    for g in task_lib.GROUPS:
        ts = [v for v in per_task.values() if v["group"] == g]
        if ts:
            groups[g] = {"base": float(np.mean([v["base"] for v in ts])),
                         "teacher": float(np.mean([v["teacher"] for v in ts])), "tasks": len(ts),
                         "bar": PAPER_BARS.get(g)}
            if g in PAPER_BARS:
                groups[g]["meets_bar"] = groups[g]["base"] >= PAPER_BARS[g]
    died = {w: sum(v[f"{w}_died"] for v in per_task.values()) for w in ("base", "teacher")}
    card = {"groups": groups, "tasks": per_task, "world_success": worlds_ok, "subgoals": subgoal_table(segs["base"], segs["teacher"]),
            "subgoal_summary": subgoal_summary(segs["base"], segs["teacher"]),
            "meta": {"command": " ".join(["python -m experiments.build.base_card"] + sys.argv[1:]), "ckpt": str(ckpt),
                     "params_sha256": params_sha256(params),
                     "git_commit": git_commit(), "machine": cpu_model(), "platform": platform.platform(),
                     "jax": jax.__version__, "date": time.strftime("%Y-%m-%d %H:%M"), "trials": trials,
                     "seed": seed, "step_limits": {"short": task_lib.SHORT_STEPS, "long": task_lib.LONG_STEPS},
                     "context": context,
                     "policy": ("base: the MoEC controller with an empty memory (base head on motor subgoals, "
                                "actions sampled; macro executor; failure detection; rule judge, which replans "
                                "planning errors); teacher: the scripted teacher on the same reset worlds"),
                     "loop": "task episodes; a death is a failure", "judge": judge, "died": died,
                     "underground_cells": UNDERGROUND_CELLS, "paper_bars": PAPER_BARS,
                     "wall_s": time.perf_counter() - t0}}
    return card


def _pct(x):
    return "-" if x is None else f"{100 * x:.0f}"


def markdown(card: dict) -> str:
    m = card["meta"]
    lines = [f"# Base controller card ({m['trials']} worlds per task, seed {m['seed']})", "",
             (f"`{m['command']}`; checkpoint `{m['ckpt']}`; commit {m['git_commit']}; {m['machine']}; {m['date']}; "
              f"{m['wall_s']:.0f} s.  {m['policy']}.  Step limits {m['step_limits']}; deaths are failures."), "",
             "| group | tasks | base % | teacher % | paper w/o memory (bar) | meets bar |", "|---|---:|---:|---:|---:|---|"]
    for g, v in card["groups"].items():
        bar = "-" if v["bar"] is None else f"{100 * v['bar']:.0f}"
        ok = "-" if v["bar"] is None else ("yes" if v["meets_bar"] else "no")
        lines.append(f"| {g} | {v['tasks']} | {_pct(v['base'])} | {_pct(v['teacher'])} | {bar} | {ok} |")
    lines += ["", "## Motor subgoals (all contexts pooled)", "",
              "| subgoal | base % (attempts) | teacher % (attempts) | base entropy (failed / solved) |",
              "|---|---:|---:|---:|"]
    for g, v in card["subgoal_summary"].items():
        ef = "-" if v["entropy_failed"] is None else f"{v['entropy_failed']:.2f}"
        es = "-" if v["entropy_solved"] is None else f"{v['entropy_solved']:.2f}"
        lines.append(f"| {g} | {_pct(v['base'])} ({v['base_attempts']}) | {_pct(v['teacher'])} "
                     f"({v['teacher_attempts']}) | {ef} / {es} |")
    lines += ["", "## Motor subgoals per context", "",
              "| subgoal | biome | light | depth | base % (n) | teacher % (n) | base steps | teacher steps | entropy |",
              "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for r in card["subgoals"]:
        c = r["context"]
        f = lambda x: "-" if x is None else f"{x:.0f}"
        e = "-" if r["entropy"] is None else f"{r['entropy']:.2f}"
        lines.append(f"| {r['subgoal']} | {c['biome']} | {c['light']} | {c['depth']} | {_pct(r['base'])} "
                     f"({r['base_attempts']}) | {_pct(r['teacher'])} ({r['teacher_attempts']}) | "
                     f"{f(r['base_steps_when_solved'])} | {f(r['teacher_steps_when_solved'])} | {e} |")
    lines += ["", "## Tasks", "", "| task | group | base % | teacher % | base died | limit |", "|---|---|---:|---:|---:|---:|"]
    for n, v in card["tasks"].items():
        lines.append(f"| {n} | {v['group']} | {_pct(v['base'])} | {_pct(v['teacher'])} | {v['base_died']}/{v['trials']} "
                     f"| {v['max_steps']} |")
    return "\n".join(lines) + "\n"


def context_cards(ckpt: str, trials: int, seed: int, contexts, selectors=("all",), chunk: int = 250,
                  log=print) -> dict:
    """The card in each of ``contexts`` (``envs.contexts`` names), on the same seeds: base and teacher per
    task and context, and per context the teacher's lead (teacher minus base, points) that a context-shift
    target needs (at least 25) and the tasks the teacher solves there (every one above 0)."""
    cards = {c: base_card(ckpt, trials, seed, selectors, chunk, log, context=c) for c in contexts}
    summary = {}
    for c, card in cards.items():
        base = float(np.mean([v["base"] for v in card["tasks"].values()]))
        teacher = float(np.mean([v["teacher"] for v in card["tasks"].values()]))
        summary[c] = {"base": base, "teacher": teacher, "teacher_lead": 100 * (teacher - base),
                      "solvable": all(v["teacher"] > 0 for v in card["tasks"].values()),
                      "tasks": {n: {"base": v["base"], "teacher": v["teacher"]} for n, v in card["tasks"].items()}}
    first = next(iter(cards.values()))["meta"]
    return {"contexts": summary, "cards": cards,
            "meta": {k: first[k] for k in ("ckpt", "params_sha256", "git_commit", "machine", "platform", "jax", "date",
                                           "trials", "seed", "step_limits", "policy")}
            | {"command": " ".join(["python -m experiments.build.base_card"] + sys.argv[1:]),
               "wall_s": sum(c["meta"]["wall_s"] for c in cards.values())}}


def context_markdown(res: dict) -> str:
    """The context cards as one task x context table of base / teacher success %."""
    m, ctx = res["meta"], res["contexts"]
    tasks = list(next(iter(ctx.values()))["tasks"])
    lines = [f"# Base controller and teacher by context ({m['trials']} worlds per task and context, seed {m['seed']})",
             "", f"`{m['command']}`; checkpoint `{m['ckpt']}`; {m['machine']}; {m['date']}.", "",
             "| context | " + " | ".join(tasks) + " | mean base | mean teacher | teacher lead (points) | teacher solves every task |",
             "|---|" + "---:|" * (len(tasks) + 3) + "---|"]
    for c, v in ctx.items():
        cells = [f"{_pct(v['tasks'][t]['base'])} / {_pct(v['tasks'][t]['teacher'])}" for t in tasks]
        lines.append(f"| `{c}` | " + " | ".join(cells) + f" | {_pct(v['base'])} | {_pct(v['teacher'])} | "
                     f"{v['teacher_lead']:+.1f} | {'yes' if v['solvable'] else 'no'} |")
    lines += ["", "Cells: base % / teacher % on the same reset worlds."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", default=str(DEFAULT_BACKBONE))
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", nargs="+", default=["all"])
    ap.add_argument("--out", default=DEFAULT_OUT, help="path prefix: writes OUT.json and OUT.md")
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--contexts", nargs="+", default=None, metavar="CONTEXT",
                    help="play the card in each of these envs.contexts contexts (base and teacher per task and context)")
    a = ap.parse_args(argv)
    try:
        if a.trials < 1:
            raise ValueError(f"--trials={a.trials} must be >= 1")
        if a.chunk < 1:
            raise ValueError(f"--chunk={a.chunk} must be >= 1")
        checks.seed(a.seed)
        if not (Path(a.ckpt) / "manifest.json").exists():
            raise ValueError(f"--ckpt {a.ckpt!r}: no checkpoint there (no manifest.json)")
        for s in a.tasks:
            task_lib.tasks_in(s)
        for c in a.contexts or ():
            get_context(c)
        checks.writable_file(a.out + ".json", "--out", suffix=".json")
    except KeyError as e:
        ap.error(str(e).strip('"'))
    except ValueError as e:
        ap.error(str(e))
    if a.contexts:
        res = context_cards(a.ckpt, a.trials, a.seed, a.contexts, a.tasks, a.chunk)
        write_json(a.out + ".json", res)
        write_atomic(a.out + ".md", md := context_markdown(res))
        print(md)
        return 0
    card = base_card(a.ckpt, a.trials, a.seed, a.tasks, a.chunk)
    write_json(a.out + ".json", card)
    write_atomic(a.out + ".md", markdown(card))
    for g, v in card["groups"].items():
        print(f"{g}: base {_pct(v['base'])} % teacher {_pct(v['teacher'])} %", file=sys.stderr)
    print(f"wrote {a.out}.json and {a.out}.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
