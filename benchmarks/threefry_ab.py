"""The Threefry lowering, rolled (JAX's CPU default) against unrolled (``moec_jax.infra.prng``), in one process.

    python -m benchmarks.threefry_ab [--modes head_only full] [--num-envs 64] [--repeats 5] [--out FILE]

The registration of the unrolled lowering cannot be undone, so every program is compiled first with JAX's
rolled lowering, then :func:`moec_jax.infra.prng.unroll_threefry_on_cpu` is called and the same programs are
compiled again as new functions; the two are then timed side by side (``benchmarks.common.timed_side_by_side``).
Per PPO mode: the update (``ppo_throughput``'s VoxelCraft update: 64 worlds x 128 steps) and its replay of the
recorded timesteps (``benchmarks.ppo_replay``, the limit), each both ways, with ``ratio_vs_limit`` both ways;
and the bare world's step (random valid actions, ``--num-envs`` worlds, 100 steps).  The outputs of the two
lowerings are checked equal leaf for leaf before any timing.  One JSON line per row (``emit``).
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import ppo_throughput as PT
from benchmarks.common import emit, machine_info, timed_side_by_side
from moec_jax.infra import checks, prng
from moec_jax.nets.networks import NetworkConfig
from moec_jax.rl.ppo import PPOConfig


def _same(a, b) -> bool:
    return bool(jax.tree.all(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), a, b)))


def _world_steps(n: int, steps: int):
    from envs import env as env_lib, tasks
    from envs.types import StaticEnvParams
    from moec_jax.rl.rollout import random_policy
    sp = StaticEnvParams()
    params = tasks.stack_params([tasks.task_params("oak_log", biome=("plains", "forest")[i % 2]) for i in range(n)])
    state, ts = jax.jit(jax.vmap(lambda k, p: env_lib.reset(k, p, sp)))(jax.random.split(jax.random.PRNGKey(0), n), params)

    def make():
        def run(key, state, obs):
            def body(c, k):
                s, o = c
                ka, ks = jax.random.split(k)
                a, _ = random_policy(None, ka, None, s, o, None)
                s, t = jax.vmap(lambda kk, ss, aa, pp: env_lib.step(kk, ss, aa, pp, sp))(jax.random.split(ks, n), s, a, params)
                return (s, t.observation), None
            return jax.lax.scan(body, (state, obs), jax.random.split(key, steps))[0]
        return jax.jit(run)
    return make, (jax.random.PRNGKey(1), state, ts.observation)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", nargs="+", choices=["head_only", "full"], default=["head_only", "full"])
    ap.add_argument("--num-envs", type=int, default=256, help="worlds of the bare-world row")
    ap.add_argument("--steps", type=int, default=100, help="steps of the bare-world row")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="append the JSON lines to this file (default: print only)")
    a = ap.parse_args(argv)
    if min(a.num_envs, a.steps, a.repeats) < 1:
        ap.error("--num-envs, --steps and --repeats must be >= 1")
    if a.out:
        try:
            checks.writable_file(a.out, "--out")
        except ValueError as e:
            ap.error(str(e))
    if prng.is_unrolled():
        ap.error("the unrolled lowering is already registered in this process; run this benchmark on its own")
    net, key = NetworkConfig(), jax.random.PRNGKey(0)
    built = {}
    for mode in a.modes:
        cfg = PPOConfig(num_envs=64, rollout_len=128, updates_per_chunk=1, mode=mode)
        ppo, runner, params = PT.voxelcraft(cfg, net, key)
        replay, r_runner = PT.replay_of(ppo, runner, params)
        built[mode] = (ppo, runner, replay, r_runner)
    make_world, world_args = _world_steps(a.num_envs, a.steps)

    def programs():  # new functions each time: lowered with the lowering registered at this moment
        out = {}
        for mode, (ppo, runner, replay, r_runner) in built.items():
            out[f"{mode}/update"] = (jax.jit(lambda r, p=ppo: p.update_chunk(r)), (runner,))
            out[f"{mode}/limit"] = (jax.jit(lambda r, p=replay: p.update_chunk(r)), (r_runner,))
        out["world"] = (make_world(), world_args)
        return out

    def first_calls(progs):  # -> ({name: output}, {name: seconds of the first call, compile included})
        outs, secs = {}, {}
        for k, (f, args) in progs.items():
            t0 = time.perf_counter()
            outs[k] = jax.block_until_ready(f(*args))
            secs[k] = time.perf_counter() - t0
        return outs, secs

    rolled = programs()
    first, compile_rolled = first_calls(rolled)
    prng.unroll_threefry_on_cpu()
    unrolled = programs()
    again, compile_unrolled = first_calls(unrolled)
    for k in unrolled:
        if not _same(first[k], again[k]):
            raise SystemExit(f"threefry_ab: {k} differs between the two lowerings")
    calls = {f"rolled/{k}": v for k, v in rolled.items()} | {f"unrolled/{k}": v for k, v in unrolled.items()}
    res = timed_side_by_side(calls, a.repeats)
    med = {k: float(np.median(v[1])) for k, v in res.items()}
    info = machine_info() | {"threefry": "both (rolled compiled first)"}
    for mode in built:
        row = {"bench": "threefry_ab", "mode": mode, "num_envs": 64, "rollout_len": 128, "repeats": a.repeats}
        for low in ("rolled", "unrolled"):
            u, lim = res[f"{low}/{mode}/update"][1], res[f"{low}/{mode}/limit"][1]
            row[f"{low}_update_s"] = med[f"{low}/{mode}/update"]
            row[f"{low}_limit_s"] = med[f"{low}/{mode}/limit"]
            row[f"{low}_ratio_vs_limit"] = float(np.median([tl / tu for tu, tl in zip(u, lim)]))
            row[f"{low}_first_call_s"] = (compile_rolled if low == "rolled" else compile_unrolled)[f"{mode}/update"]
        row["update_speedup"] = row["rolled_update_s"] / row["unrolled_update_s"]
        emit(row | {"machine": info}, a.out)
    w = {"bench": "threefry_ab", "mode": "world", "num_envs": a.num_envs, "steps": a.steps, "repeats": a.repeats,
         "rolled_sps": a.num_envs * a.steps / med["rolled/world"], "unrolled_sps": a.num_envs * a.steps / med["unrolled/world"]}
    w["speedup"] = w["unrolled_sps"] / w["rolled_sps"]
    w["rolled_first_call_s"], w["unrolled_first_call_s"] = compile_rolled["world"], compile_unrolled["world"]
    emit(w | {"machine": info}, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
