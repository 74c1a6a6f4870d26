"""Sharding over the world axis (issue #9): sharded == single-device for the same seed, the world
batch is really split, and a two-process ``jax.distributed`` run on localhost.

The device count of a process is fixed when JAX starts, so the checks run in subprocesses with
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (``JAX_PLATFORMS=cpu``).  Each worker
compiles the plain single-device program (``jax.jit``, no mesh) and the sharded one (2-device mesh)
in two threads, runs both from the same inputs and prints a JSON summary the test asserts on.
Default: the PPO update (about 100 s on the 2 shared CPU cores: one world-generation compile and
two PPO compiles).  ``-m slow``: the controller scan and a fresh-reset ``VecEnv`` rollout (about
230 s).
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from moec_jax.infra import sharding

ROOT = Path(__file__).resolve().parents[2]
N = 4  # worlds: two per device


def _env(devices: int | None = 2, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOEC_")}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""), **extra)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def _run_worker(case: str, timeout: int = 600) -> dict:
    code = f"from tests.moec_jax.test_sharding import _worker; _worker({case!r})"
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                       timeout=timeout)
    lines = [l for l in p.stdout.splitlines() if l.startswith("RESULT ")]
    assert p.returncode == 0 and lines, f"worker {case} failed (rc {p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    out = json.loads(lines[-1][len("RESULT "):])
    print(f"worker {case}: seconds {out['seconds']}")  # shown with pytest -s
    return out


# --------------------------------------------------------------------------- in-process (1 device)
def test_mesh_helpers_validate_and_place_on_one_device():
    import jax
    mesh = sharding.make_mesh(1)
    assert mesh.axis_names == (sharding.WORLDS,) and sharding.num_world_shards(mesh) == 1
    tree = {"a": np.zeros((3, 2)), "b": (np.arange(3), None)}
    out = sharding.shard_worlds(tree, mesh)
    assert out["b"][1] is None and out["a"].sharding == sharding.world_sharding(mesh)
    with pytest.raises(ValueError, match=r"leaf \['b'\]\[0\] has leading axis 4, expected 3"):
        sharding.shard_worlds({"a": np.zeros((3,)), "b": (np.arange(4),)}, mesh)
    with pytest.raises(ValueError, match="scalar"):
        sharding.shard_worlds({"a": np.float32(1.0)}, mesh)
    with pytest.raises(ValueError, match=r"num_devices=\d+ must be in \[1, \d+\]"):
        sharding.make_mesh(len(jax.devices()) + 1)
    assert sharding.replicate({"w": np.ones(2)}, mesh)["w"].sharding == sharding.replicated(mesh)


def test_initialize_distributed_reads_flags_and_env_and_names_what_is_missing():
    assert sharding.initialize_distributed(env={}) is False
    assert sharding.initialize_distributed(env={"MOEC_NUM_PROCESSES": "1"}) is False
    with pytest.raises(ValueError, match="missing: num_processes / MOEC_NUM_PROCESSES, process_id / MOEC_PROCESS_ID"):
        sharding.initialize_distributed(env={"MOEC_COORDINATOR": "localhost:1234"})
    with pytest.raises(ValueError, match=r"process_id=2 must be in \[0, num_processes=2\)"):
        sharding.initialize_distributed("localhost:1234", 2, 2, env={})
    with pytest.raises(ValueError, match="MOEC_PROCESS_ID='x' must be an integer"):
        sharding.initialize_distributed(env={"MOEC_COORDINATOR": "h:1", "MOEC_NUM_PROCESSES": "2", "MOEC_PROCESS_ID": "x"})


def test_shard_worlds_rejects_a_world_count_the_devices_do_not_divide():
    code = ("import numpy as np; from moec_jax.infra import sharding as s; m = s.make_mesh(2)\n"
            "try:\n    s.shard_worlds(np.zeros((3, 2)), m)\nexcept ValueError as e:\n    print('ERR', e)")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
    assert "ERR 3 worlds cannot be split evenly over 2 devices" in p.stdout, p.stdout + p.stderr


# --------------------------------------------------------------------------- 2 devices, one process
def test_sharded_ppo_update_matches_single_device_and_splits_the_worlds():
    r = _run_worker("ppo")
    ppo = r["ppo"]
    # The world batch is split: each of the 2 devices holds N/2 rows of every per-world leaf ...
    assert ppo["ep_return_shards"] == [[N // 2]] * 2 and ppo["env_leaves_split"], ppo
    # ... and parameters / optimiser state are whole on each device.
    assert ppo["params_replicated"] and ppo["out_params_replicated"], ppo
    # Same seed, same results (float tolerance: the gradient all-reduce changes summation order).
    assert ppo["rollout_equal"], ppo
    assert ppo["param_max_abs_diff"] < 1e-5 and ppo["metric_max_abs_diff"] < 1e-4, ppo
    assert ppo["collectives"]["all-reduce"] > 0, ppo  # gradients are averaged across devices


@pytest.mark.slow
def test_sharded_controller_run_and_env_rollout_match_single_device():
    """The controller scan (symbolic encoder, routed heads, rule judge through ``io_callback``) and a
    ``VecEnv`` rollout with optimistic fresh-world resets (world generation inside the scan, the env
    benchmark's program).  Slow: four more large compiles."""
    r = _run_worker("slow")
    ctl, env = r["controller"], r["env"]
    assert ctl["carry_shards"] == [[N // 2]] * 2 and ctl["carry_leaves_split"], ctl
    assert ctl["trace_equal"] and ctl["carry_max_abs_diff"] < 1e-5, ctl
    assert ctl["judge_calls"][0] == ctl["judge_calls"][1] > 0, ctl  # the host callback ran, sharded too
    assert env["state_shards"] == [[N // 2]] * 2 and env["leaves_split"], env
    assert env["resets"] > 0 and env["states_equal"] and env["reward_equal"], env


# --------------------------------------------------------------------------- 2 processes
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


DIST_PROBE = """
import json, jax, numpy as np
from moec_jax.infra import sharding
mesh = sharding.make_mesh()
x = sharding.shard_worlds(np.arange(8, dtype=np.float32), mesh)
total = jax.jit(lambda v: (v * 2).sum(), out_shardings=sharding.replicated(mesh))(x)
print("RESULT " + json.dumps({"process": jax.process_index(), "count": jax.process_count(),
      "devices": len(jax.devices()), "local": [list(s.data.shape) for s in x.addressable_shards],
      "rows": [np.asarray(s.data).tolist() for s in x.addressable_shards], "total": float(total)}))
"""


def test_two_processes_on_localhost_share_one_sharded_array(tmp_path):
    (tmp_path / "dist_probe.py").write_text(DIST_PROBE)
    port = _free_port()
    procs = []
    for pid in range(2):
        env = _env(devices=None, MOEC_COORDINATOR=f"127.0.0.1:{port}", MOEC_NUM_PROCESSES="2",
                   MOEC_PROCESS_ID=str(pid))
        env["PYTHONPATH"] = str(tmp_path) + os.pathsep + env["PYTHONPATH"]
        procs.append(subprocess.Popen([sys.executable, "-m", "experiments.launch", "-m", "dist_probe"], cwd=ROOT,
                                      env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        lines = [l for l in out.splitlines() if l.startswith("RESULT ")]
        assert p.returncode == 0 and lines, f"rc {p.returncode}\n{out[-2000:]}\n{err[-2000:]}"
        outs.append(json.loads(lines[-1][len("RESULT "):]))
    assert sorted(o["process"] for o in outs) == [0, 1]
    for o in outs:
        assert o["count"] == 2 and o["devices"] == 2 and o["local"] == [[4]]  # one device each, 4 of 8 rows
        assert o["total"] == 56.0  # cross-process all-reduce
    assert sorted(r for o in outs for r in o["rows"]) == [[0, 1, 2, 3], [4, 5, 6, 7]]


# --------------------------------------------------------------------------- worker (subprocess)
def _compile_pair(f_single, args_single, f_sharded, args_sharded):
    """Compile both programs in two threads (XLA compiles release the GIL), return the executables."""
    with ThreadPoolExecutor(2) as ex:
        a = ex.submit(lambda: f_single.lower(*args_single).compile())
        b = ex.submit(lambda: f_sharded.lower(*args_sharded).compile())
        return a.result(), b.result()


def _max_diff(a, b) -> float:
    import jax
    diffs = [float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)) if np.size(x)]
    return max(diffs) if diffs else 0.0


def _tree_equal(a, b) -> bool:
    import jax
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _split(tree, n: int) -> bool:
    import jax
    return all([s.data.shape[0] for s in x.addressable_shards] == [n // 2, n // 2] for x in jax.tree.leaves(tree))


def _whole(tree) -> bool:
    import jax
    return all(s.data.shape == x.shape for x in jax.tree.leaves(tree) for s in x.addressable_shards)


NAMES = ("dirt", "dirt", "wheat_seeds", "stick")  # one task per world, plains


def _worlds():
    """``N`` generated worlds (one compiled reset shared by both cases): (states, obs, params)."""
    import jax
    import jax.numpy as jnp
    from envs import env as env_lib, tasks
    from tests.conftest import TINY

    params = tasks.stack_params([tasks.task_params(n, biome="plains").replace(hostile_spawn_rate=jnp.float32(0.0))
                                 for n in NAMES])
    states, ts = jax.jit(jax.vmap(lambda k, p: env_lib.reset(k, p, TINY)))(jax.random.split(jax.random.PRNGKey(2), N), params)
    return states, ts.observation, params


def _ppo_case(mesh, worlds) -> dict:
    import re
    import jax
    import jax.numpy as jnp
    from envs import tasks
    from moec_jax.rl.ppo import PPOConfig, make_train, train
    from tests.conftest import TINY

    # Head-only PPO on "mine dirt", episodes restarting from the saved worlds (no world generation
    # inside the program: it keeps the compile small).
    states, _, env_params = worlds
    cfg = PPOConfig(num_envs=N, rollout_len=8, num_minibatches=2, epochs=2, updates_per_chunk=1, total_updates=1,
                    mode="head_only", episode_steps=6, reset_to="initial", lr=1e-3)
    ppo = make_train(cfg, TINY)
    params = ppo.policy.init(jax.random.PRNGKey(0))
    runner = jax.jit(ppo.init)(jax.random.PRNGKey(1), params, env_params, jnp.asarray(tasks.SUBGOALS["dirt"]),
                               initial_states=states)
    placed = sharding.shard_runner(runner, mesh)
    single, sharded = _compile_pair(jax.jit(ppo.update_chunk), (runner,),
                                    sharding.jit_update_chunk(ppo, placed, mesh), (placed,))
    r1, h1 = train(ppo, runner, chunk_fn=single)
    r2, h2 = train(ppo, runner, chunk_fn=sharded, mesh=mesh)  # train places the runner itself
    hlo = sharded.as_text()
    keys = [k for k in h1[0] if k not in ("sps", "compiled_in_chunk")]
    return {
        "ep_return_shards": [list(s.data.shape) for s in r2.ep_return.addressable_shards],
        "env_leaves_split": _split(r2.env, N) and _split(placed.env, N) and _split(r2.obs, N),
        "params_replicated": _whole(placed.params) and _whole(placed.opt_state),
        "out_params_replicated": _whole(r2.params) and _whole(r2.opt_state),
        "rollout_equal": _tree_equal(r1.env.state, r2.env.state) and _tree_equal(r1.obs, r2.obs),
        "param_max_abs_diff": _max_diff(r1.params, r2.params),
        "metric_max_abs_diff": max(abs(h1[0][k] - h2[0][k]) for k in keys),
        "collectives": {k: len(re.findall(k + r"[-.(]", hlo)) for k in ("all-reduce", "all-gather", "all-to-all")},
    }


def _controller_case(mesh, worlds) -> dict:
    import jax
    import jax.numpy as jnp
    from envs import tasks
    from moec_jax.control import controller as C, failure, judge as judge_lib
    from moec_jax.nets import encoder as enc_lib
    from moec_jax.core import memory as mem_lib
    from moec_jax.scripted import planner
    from moec_jax.core.config import MoECConfig
    from moec_jax.nets.networks import Policy
    from tests.conftest import TINY

    K, D, steps = 4, 512, 12
    net = Policy(sp=TINY)
    p = net.init(jax.random.PRNGKey(0))
    # A short no-progress window so that some worlds fail within the run and the judge is called.
    spec = C.ControllerSpec(sp=TINY, net=net, encoder="symbolic", policy="heads", max_routes=2,
                            failure=failure.FailureConfig.uniform(6, 4), moec=MoECConfig(capacity=K))
    cp = C.ControllerParams(backbone=p["backbone"], base_head=p["head"], encoder=enc_lib.init_symbolic(jax.random.PRNGKey(1), D))
    states, obs, params = worlds
    plans = [planner.plan_task(n) for n in NAMES]
    rows = jnp.asarray(np.stack([planner.plan_array(pl)[0] for pl in plans]))
    lens = jnp.asarray([len(pl) for pl in plans], jnp.int32)
    carry = jax.jit(lambda s, o, pr: C.carry_from_states(s, o, pr, rows, lens, spec, D))(states, obs, params)
    mem = mem_lib.create_memory(K, p["head"], D, 20)
    # One expert keyed by world 0's starting context, so routing serves a memory slot.
    z0 = enc_lib.encode("symbolic", cp.encoder, C.context_clip(carry, spec)[0])
    mem = mem_lib.insert(mem, jnp.int32(tasks.SUBGOALS["dirt"][1]), z0, cp.base_head, jnp.int32(0))[0]
    judges = [judge_lib.JudgeCallback(judge_lib.make_judge("rule"), TINY) for _ in range(2)]
    fns = [jax.jit(lambda k, c, pr, cp_, m, j=j: C.run(k, c, pr, cp_, m, spec, steps, judge=j)) for j in judges]
    key = jax.random.PRNGKey(3)
    s_carry, s_params = sharding.shard_controller_inputs(carry, params, mesh)
    s_cp, s_mem = sharding.replicate((cp, mem), mesh)
    single, sharded = _compile_pair(fns[0], (key, carry, params, cp, mem), fns[1], (key, s_carry, s_params, s_cp, s_mem))
    out1, tr1 = single(key, carry, params, cp, mem)
    out2, tr2 = sharded(key, s_carry, s_params, s_cp, s_mem)
    return {
        "carry_shards": [list(s.data.shape[:1]) for s in out2.ptr.addressable_shards],
        "carry_leaves_split": _split(s_carry, N) and _split(s_params, N) and _whole(s_mem) and _whole(s_cp),
        "trace_equal": _tree_equal(tr1, tr2),
        "carry_max_abs_diff": _max_diff(out1, out2),
        "judge_calls": [judges[0].calls, judges[1].calls],
    }


def _env_case(mesh, worlds) -> dict:
    import jax
    import jax.numpy as jnp
    from envs import VecEnv
    from tests.conftest import TINY

    states, _, params = worlds
    params = params.replace(max_steps=jnp.full((N,), 3, jnp.int32))  # episodes end, fresh worlds come in
    vec = VecEnv(N, TINY, num_resets=1)

    def rollout(s, p, key):
        def body(s, k):
            ka, ks = jax.random.split(k)
            s, ts = vec.step(ks, s, jax.random.randint(ka, (N,), 0, 10), p)
            return s, (ts.reward, ts.done)
        return jax.lax.scan(body, s, jax.random.split(key, 7))

    key = jax.random.PRNGKey(5)
    s_states, s_params = sharding.shard_worlds((states, params), mesh)
    ws = sharding.world_sharding(mesh)
    sharded_fn = jax.jit(rollout, out_shardings=(jax.tree.map(lambda _: ws, states), sharding.replicated(mesh)))
    single, sharded = _compile_pair(jax.jit(rollout), (states, params, key), sharded_fn, (s_states, s_params, key))
    (o1, (r1, d1)), (o2, (r2, d2)) = single(states, params, key), sharded(s_states, s_params, key)
    return {"state_shards": [list(s.data.shape[:1]) for s in o2.pos.addressable_shards],
            "leaves_split": _split(o2, N) and _split(s_params, N), "resets": int(np.asarray(d1).sum()),
            "states_equal": _tree_equal(o1, o2), "reward_equal": _tree_equal((r1, d1), (r2, d2))}


def _worker(case: str) -> None:
    import jax
    assert len(jax.devices()) == 2, jax.devices()
    mesh = sharding.make_mesh(2)
    import time
    cases = {"ppo": ("ppo",), "slow": ("controller", "env"), "controller": ("controller",), "env": ("env",)}[case]
    out, seconds = {}, {}
    t0 = time.perf_counter()
    worlds = _worlds()
    seconds["reset"] = round(time.perf_counter() - t0, 1)
    for name in cases:
        t0 = time.perf_counter()
        out[name] = {"ppo": _ppo_case, "controller": _controller_case, "env": _env_case}[name](mesh, worlds)
        seconds[name] = round(time.perf_counter() - t0, 1)
    out["seconds"] = seconds
    print("RESULT " + json.dumps(out), flush=True)
