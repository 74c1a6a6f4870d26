"""Where the experts' PPO spends its time: one update of B new heads in one vmapped program.

    python -m benchmarks.expert_ppo [--preset default] [--repeats 3] [--out FILE]

Builds the run's pipeline (shipped base controller, ``--preset``'s sizes: ``max_new_experts`` heads x
``ppo_envs`` worlds x H = ``rollout_len`` steps), starts every head from a fresh world of a task of the
preset (the base head's weights) and times, compile excluded (``benchmarks.common.timed``), under the same
``vmap`` over heads as ``Pipeline.train_heads``:

* ``update_s``: one PPO update (rollout + GAE + epochs of minibatches);
* ``rollout_s``: its rollout alone (policy, env, truncation bootstrap);
* ``env_s``: the SubgoalEnv steps alone for H steps, random valid actions.

``--real N`` (N < B; N = B or 0: no padding) makes the last B - N rows padding, as a round with N new experts has them
(``Pipeline.expert_runners``), and also times the update with the padding rows capped at 1 step, as they
were before ``PAD_EPISODE_CAP`` (``update_pad_cap1_s``; they truncated on every step and so ran the
truncation bootstrap for every row on every step), side by side in this process.  ``steps_per_s``
counts the steps of all B rows, padding included.

Prints one JSON line (machine and versions included); ``--out`` appends it to a JSONL file.
"""
from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import emit, machine_info, timed
from moec_jax.infra import checks
from moec_jax.infra import prng


def main(argv=None) -> dict:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    from experiments import config as cfg_lib, run
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default", help=f"one of {list(cfg_lib.PRESETS)}")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="append the JSON line to this file")
    ap.add_argument("--real", type=int, default=0, help="real heads of the B (the rest padding; 0: all B)")
    a = ap.parse_args(argv)
    checks.outputs(ap, files={"--out": a.out})
    if a.repeats < 1:
        ap.error(f"--repeats {a.repeats} must be >= 1")
    try:
        cfg = cfg_lib.preset(a.preset)
    except ValueError as e:
        ap.error(str(e).strip('"'))
    if cfg.agent != "moec":
        ap.error(f"--preset {a.preset!r} runs the {cfg.agent!r} agent, which trains no experts")
    if not 0 <= a.real <= cfg.adapt.max_new_experts:
        ap.error(f"--real {a.real} must be in [1, {cfg.adapt.max_new_experts}] (the preset's "
                 "adapt.max_new_experts) or 0 (all)")
    worlds = run.run_worlds(cfg)
    pipe = run.build_pipeline(cfg, worlds.n)
    B, E = pipe.cfg.max_new_experts, pipe.cfg.ppo_envs
    n = a.real or B
    pick = np.arange(B) % worlds.n
    params = jax.tree.map(lambda x: x[pick], worlds.params)
    states = pipe.reset_worlds(jax.random.split(jax.random.PRNGKey(5), B), params)[0]
    rows = np.asarray(worlds.plans)[pick, 0]
    heads = jax.tree.map(lambda x: jnp.stack([x] * B), pipe.base_params["head"])
    runners, _ = pipe.expert_runners(jax.random.split(jax.random.PRNGKey(6), B), heads, states, params, rows, n)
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

    row = {"bench": "expert_ppo", "preset": a.preset, "heads": B, "real_heads": n, "worlds_per_head": E,
           "rollout_len": H}
    update = jax.jit(jax.vmap(ppo.update))
    timings = [("update", update, (runners,))]
    if n < B:
        cap1 = runners.replace(env=runners.env.replace(limit=runners.env.limit.at[n:].set(1)))
        timings.append(("update_pad_cap1", update, (cap1,)))
    for name, fn, args in (*timings,
                           ("rollout", jax.jit(jax.vmap(ppo.rollout)), (runners, keys)),
                           ("env", jax.jit(jax.vmap(env_only)), (runners, keys))):
        first, med, _ = timed(fn, *args, repeats=a.repeats)
        row[f"{name}_s"] = med
        if name != "update_pad_cap1":  # the update's program, compiled already: no compile to report
            row[f"{name}_compile_s"] = first - med
    row["steps_per_s"] = B * E * H / row["update_s"]
    if n < B:
        row["pad_cap1_over_now"] = row["update_pad_cap1_s"] / row["update_s"]
    row["machine"] = machine_info()
    emit(row, a.out)
    return row


if __name__ == "__main__":
    main()
