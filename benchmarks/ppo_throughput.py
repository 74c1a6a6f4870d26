"""PPO training throughput: env steps per second of rollout + update, compile excluded.

    python -m benchmarks.ppo_throughput [--num-envs 64] [--modes head_only full] [--compare craftax] [--breakdown] [--devices N]

One jitted ``PPO.update_chunk`` (``--updates`` updates of ``num_envs x rollout_len`` steps) from
``moec_jax.rl.ppo``; the first call compiles, then ``--repeats`` calls are timed and the median kept.  With
``--compare craftax`` the two envs' calls alternate (``benchmarks.common.timed_side_by_side``: A B, then
B A, ...) and ``ratio_vs_craftax`` is the median of the per-round ratios (``ratio_rounds``), so a machine
whose speed drifts during the run moves the ratio less than it moves either SPS.  VoxelCraft: ``networks.Policy`` (default NetworkConfig) on the subgoal ``log`` in
plains/forest worlds of the default StaticEnvParams, fresh optimistic resets.  With ``--compare craftax``
the *same* PPO code, config and head run Craftax-Classic-Symbolic-v1 in the same process: the backbone
is an MLP of the same widths on Craftax's flat symbolic observation (Dense(torso) -> relu ->
Dense(torso) -> relu), the subgoal embedding is a constant zero vector, all actions valid, and the
same optimistic reset policy (N/64 fresh worlds per step) as ``benchmarks.env_throughput``.
Prints one JSON line per (env, mode); VoxelCraft rows carry ``ratio_vs_craftax``; ``--breakdown`` adds
each row's rollout and minibatch-gradient times (``breakdown``).  ``--limit`` also times, side by side, the same
update with the environment replaced by a replay of its own recorded timesteps (``benchmarks.ppo_replay``: no
world work): ``ratio_vs_limit`` is our SPS over that one (the median of the per-round ratios), ``limit_sps`` the
replay update's SPS, and ``replay_share`` what the replay's own H steps cost over the replay update's time (a slow
replay would flatter the ratio; one device only).
The runner's worlds are split over a ``--devices``-device mesh (default all devices; params and
optimiser state replicated, ``moec_jax.infra.sharding.jit_update_chunk``); one device is the same code
on a one-device mesh.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from benchmarks.common import emit, machine_info, timed, timed_side_by_side
from moec_jax.infra import sharding
from moec_jax.nets.networks import Head, NetworkConfig, param_report
from moec_jax.rl.ppo import PPO, PPOConfig, make_train
from moec_jax.rl.subgoal_env import StepOut
from moec_jax.infra import prng

RESULTS = Path(__file__).parent / "results" / "ppo_throughput.json"


# --------------------------------------------------------------------------- Craftax adapter
class FlatBackbone(nn.Module):
    cfg: NetworkConfig

    @nn.compact
    def __call__(self, obs):
        x = nn.relu(nn.Dense(self.cfg.torso, name="torso_0")(obs.astype(jnp.float32)))
        return nn.relu(nn.Dense(self.cfg.torso, name="torso_1")(x))


@dataclass(frozen=True)
class FlatPolicy:
    """Same widths and the same Head as ``networks.Policy``, on a flat observation vector."""

    cfg: NetworkConfig
    obs_dim: int

    def init(self, key):
        kb, kh = jax.random.split(key)
        bb = FlatBackbone(self.cfg).init(kb, jnp.zeros((self.obs_dim,)))["params"]
        head = Head(self.cfg).init(kh, jnp.zeros((self.cfg.torso,)), jnp.zeros((self.cfg.goal_dim,)),
                                   jnp.ones((self.cfg.num_actions,), bool))["params"]
        return {"backbone": bb, "head": head}

    def features(self, bb, obs, cond):
        z_o = FlatBackbone(self.cfg).apply({"params": bb}, obs)
        return z_o, jnp.zeros(z_o.shape[:-1] + (self.cfg.goal_dim,), jnp.float32)

    def head_from_features(self, head, feats, obs):
        mask = jnp.ones(obs.shape[:-1] + (self.cfg.num_actions,), bool)
        return Head(self.cfg).apply({"params": head}, feats[0], feats[1], mask)


@struct.dataclass
class CraftaxCarry:
    state: object


@dataclass(frozen=True)
class CraftaxEnv:
    """Craftax-Classic-Symbolic as a PPO env adapter (done = terminated; no truncation inside 128 steps)."""

    num_envs: int
    resets_per_step: int

    @property
    def env(self):
        from craftax.craftax_env import make_craftax_env_from_name
        return make_craftax_env_from_name("Craftax-Classic-Symbolic-v1", auto_reset=False)

    def init(self, key):
        e = self.env
        obs, state = jax.vmap(e.reset_env, (0, None))(jax.random.split(key, self.num_envs), e.default_params)
        return CraftaxCarry(state), obs

    def condition(self, carry):
        return jnp.zeros((self.num_envs, 3), jnp.int32)

    def step(self, key, carry, action):
        e, N, R = self.env, self.num_envs, self.resets_per_step
        p = e.default_params
        ks, kr = jax.random.split(key)
        obs, s, reward, done, _ = jax.vmap(e.step_env, (0, 0, 0, None))(jax.random.split(ks, N), carry.state, action, p)

        def do_reset():
            idx = jnp.nonzero(done, size=R, fill_value=N)[0]
            f_obs, fresh = jax.vmap(e.reset_env, (0, None))(jax.random.split(kr, R), p)
            put = lambda x, f: x.at[idx].set(f, mode="drop")
            return jax.tree.map(put, s, fresh), put(obs, f_obs)

        s2, obs2 = jax.lax.cond(done.any(), do_reset, lambda: (s, obs))
        out = StepOut(reward.astype(jnp.float32), done, jnp.zeros_like(done), done, obs)
        return CraftaxCarry(s2), obs2, out


# --------------------------------------------------------------------------- runs
def voxelcraft(cfg: PPOConfig, net: NetworkConfig, key):
    """(PPO, runner, params) of the VoxelCraft rows: ``networks.Policy`` on the subgoal ``log`` in plains / forest
    worlds of the default StaticEnvParams (fresh optimistic resets)."""
    from envs import tasks
    from envs.types import StaticEnvParams
    sp = StaticEnvParams()
    ppo = make_train(cfg, sp, net)
    params = jax.jit(ppo.policy.init)(key)
    n = cfg.num_envs
    env_params = tasks.stack_params([tasks.task_params("oak_log", biome=("plains", "forest")[i % 2]) for i in range(n)])
    runner = jax.jit(ppo.init)(key, params, env_params, jnp.asarray(tasks.SUBGOALS["log"]))
    return ppo, runner, params


def _craftax(cfg: PPOConfig, net: NetworkConfig, key, resets_per_step: int):
    env = CraftaxEnv(cfg.num_envs, resets_per_step)
    e = env.env
    obs_dim = int(e.observation_space(e.default_params).shape[0])
    pol = FlatPolicy(NetworkConfig(**{**asdict(net), "num_actions": int(e.action_space(e.default_params).n)}), obs_dim)
    ppo = PPO(cfg, pol, env)
    params = jax.jit(pol.init)(key)
    runner = jax.jit(ppo.init)(key, params)
    return ppo, runner, params


def breakdown(ppo, runner, params, repeats) -> dict:
    """Where one update's time goes (one device, compile excluded): ``rollout_s`` (H steps of policy and
    env), ``minibatch_grad_s`` (one minibatch's loss gradient, in the update's mode) and ``grads_s`` (that
    times epochs x minibatches); the rest of an update is GAE, the minibatch gathers and the optimiser."""
    c = ppo.cfg
    _, rollout_s, (_, traj, _) = timed(jax.jit(ppo.rollout), runner, jax.random.PRNGKey(1), repeats=repeats)
    flat = jax.tree.map(lambda x: x.reshape((c.batch_size,) + x.shape[2:]), traj)
    mb = jax.tree.map(lambda x: x[:c.minibatch_size], flat)
    zeros = jnp.zeros((c.minibatch_size,), jnp.float32)
    grad = jax.jit(jax.value_and_grad(ppo._minibatch_loss, has_aux=True))
    _, grad_s, _ = timed(grad, ppo.trainable(params), params, mb, zeros, zeros, repeats=max(repeats, 3))
    return {"rollout_s": rollout_s, "minibatch_grad_s": grad_s, "grads_s": grad_s * c.epochs * c.num_minibatches}


def prepare(name, ppo, runner, params, mesh=None):
    """(jitted update chunk, its sharded runner, the row's fixed fields) of one (env, mode)."""
    mesh = mesh or sharding.make_mesh(1)
    sharded = sharding.shard_runner(runner, mesh)
    chunk = sharding.jit_update_chunk(ppo, sharded, mesh)
    rep = param_report(params)
    row = {"env": name, "mode": ppo.cfg.mode, "num_envs": ppo.cfg.num_envs, "rollout_len": ppo.cfg.rollout_len,
           "updates_per_call": ppo.cfg.updates_per_chunk, "env_steps_per_call": ppo.cfg.updates_per_chunk * ppo.cfg.batch_size,
           "params": rep["total"]["params"], "head_params": rep["head"]["params"],
           "devices": sharding.num_world_shards(mesh)}
    return chunk, sharded, row


def finish(row: dict, ppo, first: float, times: list, metrics) -> dict:
    """The row with its timings: ``sps`` and ``seconds_per_update`` from the median of ``times``."""
    med = float(np.median(times))
    return row | {"sps": row["env_steps_per_call"] / med, "seconds_per_update": med / ppo.cfg.updates_per_chunk,
                  "compile_s": first - med, "call_s": [round(t, 4) for t in times],
                  "finite": bool(jnp.all(metrics.finite == 1.0))}


def replay_of(ppo, runner, params):
    """(replay PPO, its runner): ``ppo`` on ``benchmarks.ppo_replay.ReplayEnv`` of the timesteps ``runner``'s first
    update would see (the same keys, optimiser state and parameters)."""
    from benchmarks import ppo_replay
    rec = jax.jit(lambda r, k: ppo_replay.record(ppo, r, k))(runner, ppo_replay.rollout_key(runner))
    replay = PPO(ppo.cfg, ppo.policy, ppo_replay.ReplayEnv(ppo.cfg.num_envs))
    r_runner = replay.init(jax.random.PRNGKey(0), params, rec).replace(key=runner.key, opt_state=runner.opt_state)
    return replay, r_runner


def replay_steps_s(replay, r_runner, repeats: int) -> float:
    """Seconds of the replay's own ``rollout_len`` steps (no policy): what the limit update spends on its env."""
    env, H = replay.env, replay.cfg.rollout_len
    act = jnp.zeros((replay.cfg.num_envs,), jnp.int32)

    def steps(carry):
        return jax.lax.scan(lambda c, k: env.step(k, c, act)[::2], carry, jax.random.split(jax.random.PRNGKey(0), H))

    return timed(jax.jit(steps), r_runner.env, repeats=max(repeats, 3))[1]


def add_limit(row: dict, ppo, res_real, res_limit, replay, r_runner, repeats) -> dict:
    """``ratio_vs_limit``, ``limit_sps`` and ``replay_share`` of a VoxelCraft row (``--limit``)."""
    ratios = [tl / tr for tr, tl in zip(res_real[1], res_limit[1])]  # equal steps per call: our SPS / the limit's
    limit_s = float(np.median(res_limit[1])) / ppo.cfg.updates_per_chunk
    return row | {"ratio_vs_limit": float(np.median(ratios)), "limit_rounds": [round(x, 3) for x in ratios],
                  "limit_sps": ppo.cfg.batch_size / limit_s,
                  "replay_share": replay_steps_s(replay, r_runner, repeats) / limit_s}


def run_one(name, ppo, runner, params, repeats, mesh=None, parts: bool = False, limit: bool = False):
    """One (env, mode) row timed alone (compile, then the median of ``repeats`` calls); with ``limit``, side by
    side with its replay (``add_limit``)."""
    chunk, sharded, row = prepare(name, ppo, runner, params, mesh)
    calls = {name: (chunk, (sharded,))}
    if limit:
        replay, r_runner = replay_of(ppo, runner, params)
        calls["limit"] = (jax.jit(replay.update_chunk), (r_runner,))
    res = timed_side_by_side(calls, repeats)
    first, times, (_, m) = res[name]
    row = finish(row, ppo, first, times, m)
    if limit:
        row = add_limit(row, ppo, res[name], res["limit"], replay, r_runner, repeats)
    if parts:
        row.update(breakdown(ppo, runner, params, repeats))
    return row


def run_pair(built: dict, repeats, mesh=None, parts: bool = False, limit: bool = False) -> dict:
    """VoxelCraft and Craftax rows of one mode timed side by side (``common.timed_side_by_side``: their calls
    alternate, A B then B A), so ``ratio_vs_craftax`` is the median of the per-round ratios and
    ``ratio_rounds`` keeps each round's.  built: ``{name: (ppo, runner, params)}``, VoxelCraft first."""
    prep = {k: prepare(k, *v, mesh) for k, v in built.items()}
    calls = {k: (c, (r,)) for k, (c, r, _) in prep.items()}
    vox, cra = list(built)
    if limit:
        replay, r_runner = replay_of(*built[vox])
        calls["limit"] = (jax.jit(replay.update_chunk), (r_runner,))
    res = timed_side_by_side(calls, repeats)
    rows = {}
    for k in built:
        first, times, (_, m) = res[k]
        rows[k] = finish(prep[k][2], built[k][0], first, times, m)
        if parts:
            rows[k].update(breakdown(built[k][0], built[k][1], built[k][2], repeats))
    if limit:
        rows[vox] = add_limit(rows[vox], built[vox][0], res[vox], res["limit"], replay, r_runner, repeats)
    ratios = [tc / tv for tv, tc in zip(res[vox][1], res[cra][1])]  # equal steps per call: time ratio = SPS ratio
    rows[vox].update(ratio_vs_craftax=float(np.median(ratios)), ratio_rounds=[round(x, 3) for x in ratios])
    return rows


def main(argv=None):
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--rollout-len", type=int, default=128)
    ap.add_argument("--updates", type=int, default=2, help="updates per timed call")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--modes", nargs="+", choices=["head_only", "full"], default=["head_only", "full"])
    ap.add_argument("--compare", choices=["craftax"], default=None)
    ap.add_argument("--breakdown", action="store_true",
                    help="also time each row's rollout and one minibatch gradient (rollout_s, minibatch_grad_s, grads_s)")
    ap.add_argument("--limit", action="store_true",
                    help="also time the update on a replay of its recorded timesteps (ratio_vs_limit, replay_share)")
    ap.add_argument("--out", default=None, help=f"write all rows as JSON here (e.g. {RESULTS}); default: print only")
    sharding.add_cli_args(ap)
    a = ap.parse_args(argv)
    if min(a.num_envs, a.rollout_len, a.updates, a.repeats) < 1:
        ap.error("--num-envs, --rollout-len, --updates and --repeats must be >= 1")
    try:
        mesh = sharding.mesh_from_args(a)
        sharding.check_divisible(a.num_envs, mesh)
    except ValueError as e:
        ap.error(str(e))
    if a.limit and sharding.num_world_shards(mesh) > 1:
        ap.error(f"--limit runs on one device (the replay's recorded timesteps are not split); got --devices "
                 f"{sharding.num_world_shards(mesh)}")
    if a.compare == "craftax":
        try:
            import craftax  # noqa: F401
        except ImportError:
            ap.error("--compare craftax needs the craftax package: pip install -e '.[bench]'")
    from moec_jax.infra import checks
    try:
        cfgs = {mode: PPOConfig(num_envs=a.num_envs, rollout_len=a.rollout_len, updates_per_chunk=a.updates, mode=mode)
                for mode in a.modes}  # e.g. minibatch divisibility, before any compile
        if a.out:
            checks.writable_file(a.out, "--out")
    except ValueError as e:
        ap.error(str(e))
    net = NetworkConfig()
    key = jax.random.PRNGKey(0)
    rows = []
    for mode in a.modes:
        cfg = cfgs[mode]
        if a.compare == "craftax":
            R = max(1, a.num_envs // 64)
            pair = run_pair({"voxelcraft": voxelcraft(cfg, net, key),
                             "craftax-classic-symbolic": _craftax(cfg, net, key, R)}, a.repeats, mesh, a.breakdown,
                            a.limit)
            for row in (pair["craftax-classic-symbolic"], pair["voxelcraft"]):
                emit(row)
                rows.append(row)
        else:
            row = run_one("voxelcraft", *voxelcraft(cfg, net, key), a.repeats, mesh, a.breakdown, a.limit)
            emit(row)
            rows.append(row)
    if a.out:
        result = {"command": "python -m benchmarks.ppo_throughput " + " ".join(argv or __import__("sys").argv[1:]),
                  "network": asdict(net), "ppo": asdict(PPOConfig(num_envs=a.num_envs, rollout_len=a.rollout_len)),
                  "rows": rows, "machine": machine_info()}
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(result, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
