"""Environment throughput: random actions in one jitted ``lax.scan`` over vmapped worlds.

    python -m benchmarks.env_throughput --num-envs 256 1024 --steps 200 [--compare craftax] [--devices N]

Prints one JSON line per (env, num_envs) with ``sps`` (env steps per second, compile
excluded, median of repeats), ``compile_s``, ``reset_ms_per_world`` (batched world
generation), ``devices``, versions and machine.  The worlds (states and per-world params) are
split over a ``--devices``-device mesh (``moec_jax.infra.sharding``; default all devices, one on a
plain CPU: a one-device mesh is the same code); for more CPU devices start the process with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (``benchmarks.scaling`` does).  With ``--compare craftax`` the same harness and
the same optimistic-reset policy run Craftax-Classic-Symbolic-v1 in the same process
and each VoxelCraft row gets ``ratio_vs_craftax``.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from benchmarks.common import emit, machine_info, timed
from moec_jax.infra import sharding
from moec_jax.infra import prng


def _voxelcraft(num_envs: int, task: str):
    """State = (EnvState [N], EnvParams [N]): the per-world params travel with the state so that
    they are sharded with it (a closed-over batch would be a replicated constant)."""
    from envs import VecEnv, batch_params, task_params
    from envs.actions import NUM_ACTIONS

    vec = VecEnv(num_envs)
    params = batch_params(task_params(task), num_envs)
    reset = lambda k: (vec.reset(k, params)[0], params)
    step = lambda k, s, a: (vec.step(k, s[0], a, s[1])[0], s[1])
    return reset, step, NUM_ACTIONS, vec.resets_per_step


def _craftax(num_envs: int, resets_per_step: int):
    """Craftax-Classic-Symbolic with the same optimistic resets as our VecEnv."""
    from craftax.craftax_env import make_craftax_env_from_name

    env = make_craftax_env_from_name("Craftax-Classic-Symbolic-v1", auto_reset=False)
    p = env.default_params
    N, R = num_envs, resets_per_step
    vreset = jax.vmap(env.reset_env, (0, None))

    def reset(k):
        return vreset(jax.random.split(k, N), p)[1]

    def step(k, s, a):
        ks, kr = jax.random.split(k)
        _, s, _, done, _ = jax.vmap(env.step_env, (0, 0, 0, None))(jax.random.split(ks, N), s, a, p)

        def do_reset():
            idx = jnp.nonzero(done, size=R, fill_value=N)[0]
            fresh = vreset(jax.random.split(kr, R), p)[1]
            return jax.tree.map(lambda x, f: x.at[idx].set(f, mode="drop"), s, fresh)

        return jax.lax.cond(done.any(), do_reset, lambda: s)

    return reset, step, env.action_space(p).n


def run_one(name, reset, step, num_actions, num_envs, steps, seed=0, mesh=None):
    """Time ``reset`` (jitted; output worlds sharded over ``mesh``) and a ``steps``-step random-action
    rollout scan (state sharded in and out, keys replicated)."""
    def rollout(state, key):
        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (num_envs,), 0, num_actions)
            return step(ks, s, a), None
        s, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return s

    mesh = mesh or sharding.make_mesh(1)
    sharding.check_divisible(num_envs, mesh)
    ws, rs = sharding.world_sharding(mesh), sharding.replicated(mesh)
    state_sh = jax.tree.map(lambda _: ws, jax.eval_shape(reset, jax.random.PRNGKey(0)))
    reset = jax.jit(reset, in_shardings=rs, out_shardings=state_sh)
    roll = jax.jit(rollout, in_shardings=(state_sh, rs), out_shardings=state_sh)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(key))
    reset_first = time.perf_counter() - t0
    _, reset_s, _ = timed(reset, jax.random.PRNGKey(seed + 1), repeats=2)
    compile_s, run_s, _ = timed(roll, state, jax.random.PRNGKey(seed + 2), repeats=2)
    return {
        "env": name, "num_envs": num_envs, "steps": steps, "devices": sharding.num_world_shards(mesh),
        "sps": num_envs * steps / run_s, "compile_s": compile_s - run_s,
        "reset_ms_per_world": 1000 * reset_s / num_envs, "reset_compile_s": reset_first - reset_s,
    }


def main(argv=None):
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--task", default="wooden_pickaxe")
    ap.add_argument("--compare", choices=["craftax"], default=None)
    ap.add_argument("--out", default=None, help="append JSON lines to this file")
    sharding.add_cli_args(ap)
    a = ap.parse_args(argv)
    if any(n < 1 for n in a.num_envs) or a.steps < 1:
        ap.error(f"--num-envs {a.num_envs} and --steps {a.steps} must be positive")
    try:
        mesh = sharding.mesh_from_args(a)
        for n in a.num_envs:
            sharding.check_divisible(n, mesh)
    except ValueError as e:
        ap.error(str(e))
    if a.compare == "craftax":
        try:
            import craftax  # noqa: F401
        except ImportError:
            ap.error("--compare craftax needs the craftax package: pip install -e '.[bench]'")
    from envs import get_task
    from moec_jax.infra import checks
    try:
        get_task(a.task)  # fail fast on a bad name
        if a.out:
            checks.writable_file(a.out, "--out")
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    info = machine_info()
    for n in a.num_envs:
        reset, step, na, R = _voxelcraft(n, a.task)
        row = run_one("voxelcraft", reset, step, na, n, a.steps, mesh=mesh)
        row["resets_per_step"] = R
        if a.compare == "craftax":
            c_reset, c_step, c_na = _craftax(n, R)
            crow = run_one("craftax-classic-symbolic", c_reset, c_step, c_na, n, a.steps, mesh=mesh)
            crow.update(resets_per_step=R, machine=info)
            emit(crow, a.out)
            row["ratio_vs_craftax"] = row["sps"] / crow["sps"]
        row["machine"] = info
        emit(row, a.out)


if __name__ == "__main__":
    main()
