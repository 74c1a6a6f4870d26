"""Demonstrations for backbone pretraining: ``python -m experiments.build.make_demos``.

    python -m experiments.build.make_demos [--out demos/demos.npz] [--episodes N] [--worlds W]
                                     [--steps T] [--seed S] [--mix default|uniform]
                                     [--subgoals NAME ...] [--biomes BIOME ...] [--keep-failed]

Each episode is one motor subgoal (mine / collect / kill) executed by the scripted
teacher (:mod:`moec_jax.scripted.teacher`) in a fresh world of one biome; ``W`` episodes run
vmapped per batch of ``T`` steps.  Only steps of the teacher's motor behaviour are
recorded (observation, action, subgoal row, episode start, biome) and, unless
``--keep-failed``, only episodes that reached their subgoal (filtered behaviour
cloning).  The format is :mod:`experiments.build.demos` (compressed npz).

The ``default`` mix is deliberately uneven (see ``BIOME_MIX`` / ``NIGHT_FRACTION``):
desert and mountains are thin and nights are rare, so a controller cloned from it
has the context weaknesses the paper measures for its base controller (Fig. 1);
``uniform`` spreads episodes evenly over subgoals, biomes and day/night.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from collections import Counter
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, tasks as task_lib
from envs.types import BIOMES, StaticEnvParams
from experiments.build.demos import save_demos
from moec_jax.infra import checks
from moec_jax.infra.io import Progress
from moec_jax.scripted import planner, teacher
from moec_jax.infra import prng


@dataclass(frozen=True)
class DemoSubgoal:
    """A motor subgoal to demonstrate, with the inventory and mobs its episode starts with."""

    name: str
    verb: str
    target: str
    count: int = 1
    inventory: tuple = ()
    mobs: tuple = ()
    weight: float = 1.0

    def row(self) -> np.ndarray:
        return task_lib.subgoal_row(self.verb, self.target, self.count)


SUBGOALS = (
    DemoSubgoal("log", "mine", "logs", weight=3.0),
    DemoSubgoal("dirt", "mine", "dirt", weight=2.0),
    DemoSubgoal("seeds", "collect", "wheat_seeds", weight=2.0),
    DemoSubgoal("flower", "collect", "small_flowers", weight=2.0),
    DemoSubgoal("sand", "mine", "sand", weight=0.5),
    DemoSubgoal("cobblestone", "mine", "cobblestone", 3, (("wooden_pickaxe", 1),), weight=2.0),
    DemoSubgoal("coal", "mine", "coal", 1, (("wooden_pickaxe", 1),), weight=1.0),
    DemoSubgoal("iron_ore", "mine", "iron_ore", 1, (("stone_pickaxe", 1),), weight=1.5),
    DemoSubgoal("diamond", "mine", "diamond", 1, (("iron_pickaxe", 1),), weight=0.5),
    DemoSubgoal("beef", "kill", "beef", 1, (("iron_sword", 1),), (("cow", 4),), weight=1.0),
    DemoSubgoal("mutton", "kill", "mutton", 1, (("iron_sword", 1),), (("sheep", 4),), weight=1.0),
    DemoSubgoal("porkchop", "kill", "porkchop", 1, (("iron_sword", 1),), (("pig", 4),), weight=0.5),
    DemoSubgoal("chicken", "kill", "chicken", 1, (("iron_sword", 1),), (("chicken", 4),), weight=0.5),
)
SUBGOAL = {s.name: s for s in SUBGOALS}
# Biome weights of the default mix: desert and mountains are thin on purpose.
BIOME_MIX = {"plains": 0.3, "forest": 0.3, "flower_forest": 0.15, "taiga": 0.15, "desert": 0.05, "mountains": 0.05}
NIGHT_FRACTION = 0.1  # share of episodes that start at night in the default mix


def sample_episodes(n: int, mix: str, rng: np.random.Generator, subgoals=None, biomes=None):
    """``n`` (DemoSubgoal, biome, night) triples drawn from the mix.

    ``subgoals`` / ``biomes`` (names) restrict the mix; the weights of the rest are kept.
    """
    for name in subgoals or ():
        if name not in SUBGOAL:
            raise content.unknown_name_error("demo subgoal", name, SUBGOAL)
    for b in biomes or ():
        if b not in BIOMES:
            raise content.unknown_name_error("biome", b, BIOMES)
    if mix == "uniform":
        sub_w = np.ones(len(SUBGOALS))
        biome_w = np.ones(len(BIOMES))
        night = 0.5
    else:
        sub_w = np.array([s.weight for s in SUBGOALS])
        biome_w = np.array([BIOME_MIX[b] for b in BIOMES])
        night = NIGHT_FRACTION
    if subgoals:
        sub_w = sub_w * np.array([s.name in subgoals for s in SUBGOALS])
    if biomes:
        biome_w = biome_w * np.array([b in biomes for b in BIOMES])
    subs = rng.choice(len(SUBGOALS), n, p=sub_w / sub_w.sum())
    biomes = rng.choice(len(BIOMES), n, p=biome_w / biome_w.sum())
    nights = rng.random(n) < night
    return [(SUBGOALS[s], BIOMES[b], bool(nt)) for s, b, nt in zip(subs, biomes, nights)]


def episode_params(sub: DemoSubgoal, biome: str, night: bool, steps: int):
    """EnvParams whose task is the subgoal (the episode ends when it is reached)."""
    base = task_lib.task_params("dirt", biome=biome)
    mobs = np.zeros((content.NUM_MOB_TYPES,), np.int32)
    for m, c in sub.mobs:
        mobs[content.mob_id(m)] = c
    row = sub.row()
    day_len = int(base.day_length)
    return base.replace(
        init_inventory=jnp.asarray(task_lib.inventory_vector(dict(sub.inventory))),
        target_tag=jnp.int32(row[1]), target_count=jnp.int32(row[2]), max_steps=jnp.int32(steps),
        task_mobs=jnp.asarray(mobs), start_time=jnp.int32(int(0.7 * day_len) if night else 0))


@functools.lru_cache(maxsize=8)
def jitted_rollout(sp: StaticEnvParams, steps: int, max_searches: int, record: bool):
    """Compiled ``(key, carry, params) -> (carry, trace)`` teacher rollout, shared per shape."""
    return jax.jit(lambda k, c, p: teacher.rollout(k, c, p, sp, steps, max_searches, record=record))


def collect(episodes, sp: StaticEnvParams, steps: int, worlds: int, seed: int, max_searches: int = 16,
            keep_failed: bool = False, desc: str = "demos"):
    """Run the teacher on ``episodes`` ((DemoSubgoal, biome, night) triples), ``worlds`` at a time.

    Returns (parts, stats): per kept episode a tuple (obs, action, subgoal, episode_start,
    biome) of numpy arrays over its recorded steps, and a Counter of
    ``(subgoal, biome, "episodes"|"solved")``.
    """
    W = min(worlds, len(episodes))
    init = jax.jit(lambda k, p, r, n: teacher.init_rollout(k, p, r, n, sp))
    roll = jitted_rollout(sp, steps, max_searches, True)
    parts, stats = [], Counter()
    with Progress(len(episodes), desc) as bar:
        for b0 in range(0, len(episodes), W):
            batch = episodes[b0:b0 + W]
            batch = batch + [batch[-1]] * (W - len(batch))  # pad the last batch (static shapes)
            params = task_lib.stack_params([episode_params(s, bi, nt, steps) for s, bi, nt in batch])
            rows = np.stack([planner.plan_array([planner.Subgoal(s.verb, s.target, s.count)])[0] for s, _, _ in batch])
            keys = jax.random.split(jax.random.PRNGKey(seed * 100003 + b0), W)
            carry = init(keys, params, jnp.asarray(rows), jnp.ones((W,), jnp.int32))
            carry, (obs, act, sub, live) = roll(jax.random.PRNGKey(seed * 7919 + b0), carry, params)
            obs, act, sub, live = jax.device_get((obs, act, sub, live))
            success = np.asarray(carry.success)
            motor = (sub[..., 0] >= 0) & (sub[..., 0] <= task_lib.VERB["kill"])
            n_real = min(W, len(episodes) - b0)
            for w in range(n_real):
                s, bi, nt = batch[w]
                stats[(s.name, bi, "episodes")] += 1
                stats[(s.name, bi, "solved")] += int(success[w])
                if not (success[w] or keep_failed):
                    continue
                m = live[:, w] & motor[:, w]
                if not m.any():
                    continue
                idx = np.flatnonzero(m)
                start = np.zeros(len(idx), bool)
                start[0] = True
                parts.append((jax.tree.map(lambda x: x[idx, w], obs), act[idx, w], sub[idx, w], start,
                              np.full(len(idx), BIOMES.index(bi), np.int32)))
            bar.update(n_real)
    return parts, stats


def assemble(parts, stats):
    """Concatenate collected episodes: (obs, action, subgoal, episode_start, biome, success table)."""
    obs = jax.tree.map(lambda *xs: np.concatenate(xs), *[p[0] for p in parts])
    action, subgoal, start, biome = (np.concatenate([p[i] for p in parts]) for i in range(1, 5))
    table = {}
    for (name, bi, what), v in stats.items():
        table.setdefault(name, {}).setdefault(bi, {"episodes": 0, "solved": 0})[what] = v
    return obs, action, subgoal, start, biome, table


def main(argv=None) -> int:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="demos/demos.npz")
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--worlds", type=int, default=64, help="episodes run in parallel per batch")
    ap.add_argument("--steps", type=int, default=400, help="step limit of a demonstration episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mix", choices=("default", "uniform"), default="default")
    ap.add_argument("--subgoals", nargs="+", metavar="NAME", help=f"restrict to these of {list(SUBGOAL)}")
    ap.add_argument("--biomes", nargs="+", metavar="BIOME", help=f"restrict to these of {list(BIOMES)}")
    ap.add_argument("--keep-failed", action="store_true", help="also keep episodes that missed the subgoal")
    ap.add_argument("--max-searches", type=int, default=16)
    a = ap.parse_args(argv)
    for name, v, lo in (("--episodes", a.episodes, 1), ("--worlds", a.worlds, 1), ("--steps", a.steps, 10),
                        ("--max-searches", a.max_searches, 1)):
        if v < lo:
            ap.error(f"{name}={v} must be >= {lo}")
    try:
        checks.writable_file(a.out, "--out", suffix=".npz")
        checks.seed(a.seed)
    except ValueError as e:
        ap.error(str(e))
    sp = StaticEnvParams()
    rng = np.random.default_rng(a.seed)
    try:
        episodes = sample_episodes(a.episodes, a.mix, rng, a.subgoals, a.biomes)
    except KeyError as e:
        ap.error(str(e).strip('"'))
    t0 = time.time()
    parts, stats = collect(episodes, sp, a.steps, a.worlds, a.seed, a.max_searches, a.keep_failed,
                           desc=f"demos ({a.mix} mix)")
    kept = len(parts)
    if not parts:
        print("[make_demos] no episode reached its subgoal; nothing written", file=sys.stderr)
        return 1
    obs, action, subgoal, start, biome, table = assemble(parts, stats)
    meta = {"mix": a.mix, "subgoal_filter": a.subgoals, "biome_filter": a.biomes, "biome_mix": BIOME_MIX if a.mix == "default" else "uniform",
            "night_fraction": NIGHT_FRACTION if a.mix == "default" else 0.5, "seed": a.seed,
            "episodes": a.episodes, "kept_episodes": kept, "transitions": int(len(action)), "steps": a.steps,
            "static_env_params": dataclasses.asdict(sp),
            "subgoals": {s.name: {"row": s.row().tolist(), "inventory": dict(s.inventory), "mobs": dict(s.mobs),
                                  "weight": s.weight} for s in SUBGOALS},
            "teacher_success": table, "wall_s": time.time() - t0, "keep_failed": a.keep_failed}
    save_demos(a.out, obs, action, subgoal, start, biome, meta)
    print(f"[make_demos] {kept}/{a.episodes} episodes, {len(action)} transitions -> {a.out} "
          f"({time.time() - t0:.0f} s)", file=sys.stderr)
    for name, by in sorted(table.items()):
        cells = ", ".join(f"{b} {v['solved']}/{v['episodes']}" for b, v in sorted(by.items()))
        print(f"  {name}: {cells}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
