"""Where the experts' PPO spends its time: one update of B new heads in one vmapped program.

    python -m benchmarks.expert_ppo [--preset default] [--repeats 3] [--out FILE]

Builds the run's pipeline (shipped base controller, ``--preset``'s sizes: ``max_new_experts`` heads x
``ppo_envs`` worlds x H = ``rollout_len`` steps), starts every head from a fresh world of a task of the
preset (the base head's weights) and times, compile excluded (``benchmarks.common.timed``), under the same
``vmap`` over heads as ``Pipeline.train_heads``:

* ``update_s``: one PPO update (rollout + GAE + epochs of minibatches);
* ``rollout_s``: its rollout alone (policy, env, truncation bootstrap);
* ``env_s``: the SubgoalEnv steps alone for H steps, random valid actions.

Prints one JSON line (machine and versions included); ``--out`` appends it to a JSONL file.
"""
from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import emit, machine_info, timed


def main(argv=None) -> dict:
    from experiments import config as cfg_lib, run
    from moec_jax import adapt
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default", help=f"one of {list(cfg_lib.PRESETS)}")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="append the JSON line to this file")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error(f"--repeats {a.repeats} must be >= 1")
    try:
        cfg = cfg_lib.preset(a.preset)
    except ValueError as e:
        ap.error(str(e).strip('"'))
    if cfg.agent != "moec":
        ap.error(f"--preset {a.preset!r} runs the {cfg.agent!r} agent, which trains no experts")
    worlds = adapt.make_worlds(cfg.task_names(), cfg.trials, cfg.step_limit_short, cfg.step_limit_long)
    pipe = run.build_pipeline(cfg, worlds.n)
    B, E = pipe.cfg.max_new_experts, pipe.cfg.ppo_envs
    pick = np.arange(B) % worlds.n
    params = jax.tree.map(lambda x: x[pick], worlds.params)
    states = pipe.reset_worlds(jax.random.split(jax.random.PRNGKey(5), B), params)[0]
    rows = np.asarray(worlds.plans)[pick, 0]
    heads = jax.tree.map(lambda x: jnp.stack([x] * B), pipe.base_params["head"])
    runners, _ = pipe.expert_runners(jax.random.split(jax.random.PRNGKey(6), B), heads, states, params, rows, B)
    ppo = dataclasses.replace(pipe.trainer("head_only")[0], mesh=None)
    H = ppo.cfg.rollout_len
    keys = jax.random.split(jax.random.PRNGKey(0), B)

    def env_only(r, k):  # uniformly random valid actions, as the env benchmark
        def body(c, k):
            carry, obs = c
            action = jax.random.categorical(k, jnp.where(obs.action_mask, 0.0, -1e9)).astype(jnp.int32)
            carry, obs, out = ppo.env.step(k, carry, action)
            return (carry, obs), out.reward
        return jax.lax.scan(body, (r.env, r.obs), jax.random.split(k, H))[0]

    row = {"bench": "expert_ppo", "preset": a.preset, "heads": B, "worlds_per_head": E, "rollout_len": H}
    for name, fn, args in (("update", jax.jit(jax.vmap(ppo.update)), (runners,)),
                           ("rollout", jax.jit(jax.vmap(ppo.rollout)), (runners, keys)),
                           ("env", jax.jit(jax.vmap(env_only)), (runners, keys))):
        first, med, _ = timed(fn, *args, repeats=a.repeats)
        row[f"{name}_s"], row[f"{name}_compile_s"] = med, first - med
    row["steps_per_s"] = B * E * H / row["update_s"]
    row["machine"] = machine_info()
    emit(row, a.out)
    return row


if __name__ == "__main__":
    main()
