"""Why the base controller dies: ``python -m experiments.analysis.base_deaths [--ckpt PATH] [--trials 2]``.

Runs the base (learned head + macro executor under the graph plan, :func:`moec_jax.scripted.dagger.plan_policy`)
on every long task (``trials`` worlds each, Table 5's 12000 steps) and, for every death, looks at the
30 steps before it: ``lava`` if the agent stood in lava, else ``hostile`` if a hostile mob was within 2
cells, else ``other``.  Prints one line per death and a JSON summary (``--out`` writes it).
"""
from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, crafting, tasks as task_lib
from envs.types import AGENT_FEATURES
from moec_jax.infra import checks
from moec_jax.infra.io import write_json
from moec_jax.nets.pretrained import DEFAULT_BACKBONE, load_pretrained
from moec_jax.rl import rollout as rollout_lib
from moec_jax.scripted import dagger

LOOKBACK = 30


def death_causes(ckpt: str, trials: int, seed: int, chunk: int = 500) -> dict:
    policy, params = load_pretrained(ckpt)
    sp = policy.sp
    names = [t.name for t in task_lib.tasks_in("all") if t.horizon == "long"]
    world, ep, rows, lens = dagger.task_worlds(trials, 10 ** 9, names)
    n = len(world)
    act = dagger.plan_policy(policy, sp)
    lava_i, day_i = AGENT_FEATURES.index("in_lava"), AGENT_FEATURES.index("is_day")
    hostile = jnp.asarray(crafting.T["mob_hostile"])

    def rec(c, a, ps, live):
        m = c.state.mobs
        h = hostile[m.kind] & (m.kind > 0)
        d = jnp.where(h, jnp.abs(m.pos - c.state.pos[:, None]).sum(-1), 99).min(-1)
        return {"lava": c.obs.agent[:, lava_i] > 0, "day": c.obs.agent[:, day_i] > 0.5, "hostile_dist": d,
                "live": live, "y": c.state.pos[:, 1], "tag": ps.row[:, 1]}

    carry = jax.jit(lambda k: dagger.init_rollout(jax.random.split(k, n), ep, rows, lens, sp))(jax.random.PRNGKey(seed))
    run = jax.jit(lambda prm, k, c: rollout_lib.rollout(act, prm, k, c, ep, sp, chunk, record=rec))
    parts = []
    for i in range(-(-task_lib.LONG_STEPS // chunk)):
        carry, tr = run(params, jax.random.fold_in(jax.random.PRNGKey(seed + 1), i), carry)
        parts.append(jax.device_get(tr))
        if bool(np.asarray(carry.done).all()):
            break
    tr = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    died_at = np.asarray(carry.died_at)
    deaths, causes = [], {"lava": 0, "hostile": 0, "other": 0}
    for w in np.flatnonzero(died_at >= 0):
        t = np.flatnonzero(tr["live"][:, w])[-1]
        lo = max(0, t - LOOKBACK)
        cause = ("lava" if tr["lava"][lo:t + 1, w].any() else
                 "hostile" if tr["hostile_dist"][lo:t + 1, w].min() <= 2 else "other")
        causes[cause] += 1
        deaths.append({"task": world[w], "step": int(died_at[w]), "cause": cause,
                       "light": "day" if tr["day"][t, w] else "night", "y": int(tr["y"][t, w]),
                       "subgoal_tag": content.TAG_NAMES[int(tr["tag"][t, w])]})
    return {"worlds": n, "died": len(deaths), "success": int(np.asarray(carry.success).sum()), "causes": causes,
            "deaths": deaths, "meta": {"ckpt": str(ckpt), "trials": trials, "seed": seed, "lookback": LOOKBACK}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", default=str(DEFAULT_BACKBONE))
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the JSON here")
    a = ap.parse_args(argv)
    try:
        if a.trials < 1:
            raise ValueError(f"--trials={a.trials} must be >= 1")
        checks.seed(a.seed)
        from pathlib import Path
        if not (Path(a.ckpt) / "manifest.json").exists():
            raise ValueError(f"--ckpt {a.ckpt!r}: no checkpoint there (no manifest.json)")
        if a.out:
            checks.writable_file(a.out, "--out", suffix=".json")
    except ValueError as e:
        ap.error(str(e))
    res = death_causes(a.ckpt, a.trials, a.seed)
    for d in res["deaths"]:
        print(f"{d['task']}: died at step {d['step']} ({d['cause']}, {d['light']}, y {d['y']}, on {d['subgoal_tag']})",
              file=sys.stderr)
    print(json.dumps({k: res[k] for k in ("worlds", "died", "success", "causes")}))
    if a.out:
        write_json(a.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
