"""Controller throughput: the full MoEC controller step vs the bare world, in one process.

    python -m benchmarks.controller_throughput --num-envs 64 256 1024 --encoder symbolic clip \
        [--clip-render every_step routed] [--out FILE]

For each world count and context encoder it times, compile excluded, a jitted ``lax.scan`` of
``--steps`` steps of

* the **controller** (:func:`moec_jax.control.controller.run`): plan pointers, the context clip, routing
  at subgoal starts over a memory of ``--experts`` experts (keys from real contexts, heads the base
  head plus noise), the routed heads on the frozen backbone, the macro executor, failure detection and
  the rule judge as an ``io_callback`` on failure steps; the worlds are the default preset's ten tasks
  cycled, with the shipped base controller and encoder;
* the **bare world** (:func:`envs.env.step` under uniformly random valid actions) on the same worlds.

Both are timed from the state after a first, untimed call of ``--steps`` steps (compilation and the
episode start, where every world routes its first subgoal at once), i.e. in steady state.

One JSON line per (encoder, worlds): ``encoder``, ``num_envs``, ``sps`` (controller env steps / s),
``env_sps``, ``ratio_vs_env`` (the limit is 1.0: the median over ``--repeats`` rounds, each timing the
controller and the bare world in turn, of the bare world's time over the controller's; ``ratio_rounds``
each round's), ``compile_s``, ``judge_calls`` and the machine and versions.  Nothing is written unless
``--out`` names a file (JSON lines are appended).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import emit, machine_info, timed_side_by_side
from envs import content, env as env_lib
from experiments.config import DEFAULT_TASKS
from moec_jax import adapt
from moec_jax.control import controller as C
from moec_jax.control import judge as judge_lib
from moec_jax.core import memory as mem_lib
from moec_jax.core.config import CALIBRATED_THRESHOLDS
from moec_jax.infra import checks
from moec_jax.nets.encoder import ENCODERS
from moec_jax.nets.pretrained import DEFAULT_BACKBONE, DEFAULT_ENCODER, load_encoder, load_pretrained
from moec_jax.rl.rollout import random_policy
from moec_jax.infra import prng


def make_worlds(n: int) -> adapt.Worlds:
    per = -(-n // len(DEFAULT_TASKS))
    w = adapt.make_worlds(DEFAULT_TASKS, per, 1500, 3000)
    idx = np.arange(n)
    return adapt.Worlds([w.names[i] for i in idx], jax.tree.map(lambda x: x[idx], w.params), w.plans[idx],
                        w.plan_lens[idx])


def make_memory(spec: C.ControllerSpec, base_head, k: int, key) -> mem_lib.ExpertMemory:
    """A memory with ``k`` experts over the plans' motor subgoals (keys random unit vectors, heads the
    base head plus small noise), so routing and the per-world head gather do real work."""
    m = spec.moec
    mem = mem_lib.create_memory(m.capacity, base_head, m.embed_dim, m.history_len)
    tags = np.array([content.tag_id(t) for t in ("logs", "cobblestone", "iron_ore", "diamond")], np.int32)
    for i in range(k):
        kz, kh, key = jax.random.split(key, 3)
        z = jax.random.normal(kz, (m.embed_dim,))
        head = jax.tree.map(lambda x: x + 0.01 * jax.random.normal(kh, x.shape, x.dtype)
                            if jnp.issubdtype(x.dtype, jnp.floating) else x, base_head)
        mem, _ = mem_lib.insert(mem, jnp.int32(tags[i % len(tags)]), mem_lib.l2_normalize(z), head, jnp.int32(0))
    return mem


def bench(n: int, encoder: str, steps: int, repeats: int, experts: int, backbone: str, encoder_ckpt: str,
          clip_render: str = "every_step") -> dict:
    policy, params = load_pretrained(backbone)
    enc_params, enc_cfg, _ = load_encoder(encoder_ckpt)
    novel, merge = CALIBRATED_THRESHOLDS[encoder]
    pc = adapt.PipelineConfig(encoder=encoder, clip_render=clip_render)
    pc = dataclasses.replace(pc, moec=pc.moec.replace(delta_novel=novel, delta_merge=merge))
    spec = adapt.controller_spec(policy, enc_cfg, pc)
    cp = C.ControllerParams(backbone=params["backbone"], base_head=params["head"], encoder=enc_params[encoder])
    worlds = make_worlds(n)
    memory = make_memory(spec, params["head"], experts, jax.random.PRNGKey(7))
    cb = judge_lib.JudgeCallback(judge_lib.make_judge("rule"), policy.sp)
    init = jax.jit(lambda keys, p, plans, lens: C.init_carry(keys, p, plans, lens, spec, pc.moec.embed_dim))
    carry0 = init(jax.random.split(jax.random.PRNGKey(0), n), worlds.params, worlds.plans, worlds.plan_lens)
    run = jax.jit(lambda k, c: C.run(k, c, worlds.params, cp, memory, spec, steps, judge=cb)[0])
    # The first call compiles and runs the episode start, where every world starts its first subgoal at
    # once (a burst of routing decisions); the timed calls continue from there (steady state).
    t0 = time.perf_counter()
    warm = jax.block_until_ready(run(jax.random.PRNGKey(0), carry0))
    first_s = time.perf_counter() - t0

    sp = policy.sp

    def bare(key, state, obs):
        def body(c, k):
            s, o = c
            ka, ks = jax.random.split(k)
            a, _ = random_policy(None, ka, None, s, o, None)
            s, ts = jax.vmap(lambda kk, ss, aa, pp: env_lib.step(kk, ss, aa, pp, sp))(
                jax.random.split(ks, n), s, a, worlds.params)
            return (s, ts.observation), None
        return jax.lax.scan(body, (state, obs), jax.random.split(key, steps))[0]

    # The controller and the bare world timed in turn, round by round, and the ratio taken per round: on a
    # shared host whose speed drifts, two blocks of calls timed one after the other gave ratios 0.38-0.50 for
    # one commit.
    got = timed_side_by_side({"controller": (run, (jax.random.PRNGKey(1), warm)),
                              "world": (jax.jit(bare), (jax.random.PRNGKey(2), warm.state, warm.obs))}, repeats)
    ctl_t, env_t = np.array(got["controller"][1]), np.array(got["world"][1])
    run_s, env_s = float(np.median(ctl_t)), float(np.median(env_t))
    compile_s, env_compile_s = first_s, got["world"][0]
    rounds = env_t / ctl_t
    sps, env_sps = n * steps / run_s, n * steps / env_s
    return {"bench": "controller_throughput", "encoder": encoder, "num_envs": n,
            "clip_render": clip_render if encoder == "clip" else None, "max_routes": spec.max_routes, "steps": steps, "experts": experts,
            "sps": sps, "env_sps": env_sps, "ratio_vs_env": float(np.median(rounds)),
            "ratio_rounds": [round(float(r), 4) for r in rounds], "repeats": repeats, "compile_s": compile_s - run_s, "timed_from_step": steps,
            "env_compile_s": env_compile_s - env_s, "judge_calls": cb.calls, "machine": machine_info(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def main(argv=None) -> int:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--encoder", nargs="+", default=list(ENCODERS), choices=ENCODERS)
    ap.add_argument("--clip-render", nargs="+", default=["every_step", "routed"], choices=C.CLIP_RENDERS,
                    help="how the clip encoder's frames are made (ControllerSpec.clip_render); one row each")
    ap.add_argument("--steps", type=int, default=100, help="controller steps per timed call")
    ap.add_argument("--repeats", type=int, default=5, help="rounds of (controller, bare world) timed in turn")
    ap.add_argument("--experts", type=int, default=32, help="experts in the memory routed over")
    ap.add_argument("--backbone", default=DEFAULT_BACKBONE)
    ap.add_argument("--encoder-ckpt", default=DEFAULT_ENCODER)
    ap.add_argument("--out", default=None, help="append the JSON lines to this file (default: print only)")
    a = ap.parse_args(argv)
    if min(a.num_envs) < 1 or a.steps < 1 or a.repeats < 1 or not 0 <= a.experts <= 256:
        ap.error("--num-envs, --steps and --repeats must be >= 1 and --experts in [0, 256]")
    try:
        if a.out:
            checks.writable_file(a.out, "--out")
    except ValueError as e:
        ap.error(str(e))
    for enc in a.encoder:
        for cr in (a.clip_render if enc == "clip" else ["every_step"]):
            for n in a.num_envs:
                emit(bench(n, enc, a.steps, a.repeats, a.experts, a.backbone, a.encoder_ckpt, cr), a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
