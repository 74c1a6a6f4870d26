"""Pretrain the base controller: backbone phi + base head pi_base (Sec. 3.1; STEVE-1's role in the paper).

    python -m experiments.pretrain [--demos PATH] [--out moec_jax/checkpoints/backbone] [--bc-steps N]
        [--ppo-updates N] [--eval-worlds N] [--eval-steps N] [--seed S] [--log-dir DIR] [--set key=value ...]

1. Goal-conditioned behaviour cloning of backbone + head on the teacher's demonstrations
   (``experiments.demos`` format): cross-entropy of the masked logits (``moec_jax.core.bc.bc_loss``) on the
   teacher's action given (observation, subgoal row); Adam, random minibatches, 5% held out.
2. Optionally (``--ppo-updates N > 0``) multi-subgoal PPO with full fine-tuning (``moec_jax.rl.ppo``,
   mode ``full``) on the PPO mix: world i is conditioned on subgoal ``PPO_SUBGOALS[i % 4]`` in biome
   ``PPO_BIOMES[(i // 4) % 2]`` -- plains and forest only.  Desert, taiga, mountains and flower_forest
   get no RL on purpose (the paper's base controller is weak in some contexts, Fig. 1); their only
   training signal is whatever the demo mix holds (see the card's ``demos.mix``).
3. Evaluation: every subgoal of ``tasks.SUBGOALS`` in every biome of ``envs.types.BIOMES``,
   ``--eval-worlds`` fresh worlds each, up to ``--eval-steps`` steps, actions sampled from the policy;
   success = ``tasks.subgoal_done`` held at some step.

Writes an orbax checkpoint (``moec_jax.infra.checkpoint``; tree ``params`` = {"backbone", "head"}; config holds
the NetworkConfig and StaticEnvParams) and ``<out>/card.json`` (data, steps, wall time, per-subgoal success
by biome).  :func:`load_pretrained` reads it back.  ``--set`` takes PretrainConfig fields, ``net.<field>``
(NetworkConfig) and ``ppo.<field>`` (PPOConfig).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import tasks
from envs.types import BIOMES, StaticEnvParams
from experiments.demos import DemoSet, load_demos
from moec_jax.infra.io import write_json
from moec_jax.nets.pretrained import DEFAULT_BACKBONE, load_pretrained, read_card, save_pretrained  # noqa: F401
from moec_jax.core.bc import bc_loss
from moec_jax.infra import checks, config as config_lib
from moec_jax.infra.metrics import NullLogger, log_ppo_row, open_logger
from moec_jax.nets.networks import NetworkConfig, Policy, param_report
from moec_jax.rl import rollout as rollout_lib
from moec_jax.rl.ppo import PPOConfig, make_train, train

SUBGOAL_TASK = {"seeds": "wheat_seeds", "dirt": "dirt", "flower": "flower", "log": "oak_log"}
PPO_SUBGOALS = tuple(tasks.SUBGOALS)  # seeds, dirt, flower, log
PPO_BIOMES = ("plains", "forest")  # the other four biomes are left thin on purpose
DEFAULT_OUT = DEFAULT_BACKBONE


@dataclass(frozen=True)
class PretrainConfig:
    """bc_*: behaviour cloning (steps, minibatch, Adam lr, held-out fraction); ppo_updates: multi-subgoal
    PPO updates after BC (0 = none); eval_worlds / eval_steps: evaluation per (subgoal, biome); seed;
    log_every: BC steps per jitted chunk (one log line each); net: the network; ppo: the optional
    multi-subgoal PPO after BC."""

    bc_steps: int = 3000
    bc_batch: int = 256
    bc_lr: float = 1e-3
    holdout: float = 0.05
    ppo_updates: int = 0
    eval_worlds: int = 4
    eval_steps: int = 1500
    eval_chunk: int = 250
    seed: int = 0
    log_every: int = 250
    net: NetworkConfig = NetworkConfig()
    ppo: PPOConfig = PPOConfig()

    def __post_init__(self):
        for f in ("bc_steps", "ppo_updates", "eval_steps"):
            if getattr(self, f) < 0:
                raise ValueError(f"PretrainConfig.{f}={getattr(self, f)} must be >= 0")
        for f in ("bc_batch", "eval_worlds", "eval_chunk", "log_every"):
            if getattr(self, f) < 1:
                raise ValueError(f"PretrainConfig.{f}={getattr(self, f)} must be >= 1")
        if not 0.0 <= self.holdout < 0.5:
            raise ValueError(f"PretrainConfig.holdout={self.holdout} must be in [0, 0.5)")
        if not self.bc_lr > 0:
            raise ValueError(f"PretrainConfig.bc_lr={self.bc_lr} must be > 0")


def apply_overrides(cfg: PretrainConfig, items: list[str]) -> PretrainConfig:
    """Dotted ``key=value`` strings (``bc_lr=0.01``, ``net.torso=64``, ``ppo.num_envs=8``) onto ``cfg``."""
    return config_lib.apply_overrides(cfg, items, where="pretrain config")


def static_params_for(demos: DemoSet) -> StaticEnvParams:
    """The demos' StaticEnvParams (from ``meta``), checked against the stored observation shapes."""
    meta = demos.meta
    d = meta.get("static_env_params") or meta.get("static_params") or meta.get("sp")
    sp = StaticEnvParams(**d) if isinstance(d, dict) else None
    wx, wy, _ = demos.obs.blocks.shape[1:]
    m = demos.obs.mob_kind.shape[1]
    if sp is None:
        sp = StaticEnvParams(obs_radius=(wx - 1) // 2, obs_half_height=(wy - 1) // 2, mob_capacity=m)
    if sp.window != tuple(demos.obs.blocks.shape[1:]) or sp.mob_capacity != m:
        raise ValueError(f"demos: static params give window {sp.window} / {sp.mob_capacity} mobs but the stored "
                         f"observations are {tuple(demos.obs.blocks.shape[1:])} / {m}")
    return sp


def demo_mix(demos: DemoSet) -> dict:
    """Transitions per subgoal name and biome (the documented data mix)."""
    names = {tuple(int(x) for x in row): n for n, row in tasks.SUBGOALS.items()}
    out: dict = {}
    for row, b in zip(map(tuple, demos.subgoal.tolist()), demos.biome.tolist()):
        n = names.get(row, f"verb{row[0]}_tag{row[1]}_x{row[2]}")
        out.setdefault(n, {}).setdefault(BIOMES[b] if 0 <= b < len(BIOMES) else str(b), 0)
        out[n][BIOMES[b] if 0 <= b < len(BIOMES) else str(b)] += 1
    return out


# --------------------------------------------------------------------------- behaviour cloning
def make_bc(policy: Policy, lr, batch: int, steps_per_chunk: int, smoothing: float = 0.0):
    """-> (opt, chunk(params, opt_state, key, data) -> (params, opt_state, (loss [S], acc [S])), evaluate).
    ``lr``: a float or an optax schedule; ``smoothing``: label smoothing of ``bc_loss``."""
    opt = optax.adam(lr)

    def apply_fn(p, o):
        return policy.apply(p, o[0], o[1])

    def loss_fn(p, obs, g, a):
        logits = apply_fn(p, (obs, g))[0]
        loss = bc_loss(apply_fn, p, (obs, g), a, obs.action_mask, jnp.ones(a.shape, jnp.float32), smoothing)
        return loss, jnp.mean((jnp.argmax(logits, -1) == a).astype(jnp.float32))

    def chunk(params, opt_state, key, data):
        obs, g, a = data
        n = a.shape[0]

        def step(carry, k):
            p, s = carry
            idx = jax.random.randint(k, (batch,), 0, n)
            take = lambda x: jnp.take(x, idx, axis=0)
            (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                p, jax.tree.map(take, obs), take(g), take(a))
            upd, s = opt.update(grads, s, p)
            return (optax.apply_updates(p, upd), s), (loss, acc)

        (params, opt_state), out = jax.lax.scan(step, (params, opt_state), jax.random.split(key, steps_per_chunk))
        return params, opt_state, out

    def evaluate(params, data):
        obs, g, a = data
        return loss_fn(params, obs, g, a)

    return opt, chunk, evaluate


def _to_device(demos: DemoSet, idx: np.ndarray):
    obs = demos.as_jax()
    take = lambda x: jnp.asarray(np.asarray(x)[idx])
    return (jax.tree.map(take, obs), jnp.asarray(demos.subgoal[idx], jnp.int32), jnp.asarray(demos.action[idx], jnp.int32))


def behaviour_cloning(policy: Policy, params: dict, demos: DemoSet, cfg: PretrainConfig, key, log=print,
                      metrics=None, smoothing: float = 0.0) -> tuple:
    """BC of backbone + head.  Returns (params, info dict).  ``metrics``: a ``moec_jax.infra.metrics`` logger
    (``bc/loss``, ``bc/acc`` per chunk, ``bc/heldout_loss``, ``bc/heldout_acc`` at the end);
    ``smoothing``: label smoothing over the legal actions (``moec_jax.core.bc.bc_loss``)."""
    metrics = metrics or NullLogger()
    n = len(demos)
    rng = np.random.default_rng(cfg.seed)
    perm = rng.permutation(n)
    n_hold = int(round(cfg.holdout * n)) if n >= 20 else 0
    hold, tr = perm[:n_hold], perm[n_hold:]
    train_data = _to_device(demos, np.sort(tr))
    chunk_len = min(cfg.log_every, max(cfg.bc_steps, 1))
    opt, chunk, evaluate = make_bc(policy, cfg.bc_lr, cfg.bc_batch, chunk_len, smoothing)
    chunk, evaluate = jax.jit(chunk), jax.jit(evaluate)
    opt_state = opt.init(params)
    done, hist, t0 = 0, [], time.perf_counter()
    while done < cfg.bc_steps:
        key, k = jax.random.split(key)
        params, opt_state, (loss, acc) = chunk(params, opt_state, k, train_data)
        done += chunk_len
        hist.append({"step": done, "loss": float(loss.mean()), "acc": float(acc.mean())})
        if not np.isfinite(hist[-1]["loss"]):
            raise FloatingPointError(f"behaviour cloning: non-finite loss at step {done}")
        metrics.scalars(done, {"loss": hist[-1]["loss"], "acc": hist[-1]["acc"]}, prefix="bc")
        log(f"bc step {done}/{cfg.bc_steps}: loss {hist[-1]['loss']:.4f} acc {hist[-1]['acc']:.3f} "
            f"({time.perf_counter() - t0:.0f}s)")
    info = {"steps": done, "batch": cfg.bc_batch, "lr": cfg.bc_lr, "train_transitions": int(tr.size),
            "heldout_transitions": int(hold.size), "history": hist, "wall_s": time.perf_counter() - t0}
    if n_hold:
        hl, ha = evaluate(params, _to_device(demos, np.sort(hold)))
        info.update(heldout_loss=float(hl), heldout_acc=float(ha))
        metrics.scalars(done, {"heldout_loss": info["heldout_loss"], "heldout_acc": info["heldout_acc"]}, prefix="bc")
    return params, info


# --------------------------------------------------------------------------- PPO and evaluation
def subgoal_batch(names: list[str], biomes: list[str]):
    """(EnvParams [N], subgoal rows [N, 3]) for world i: subgoal names[i] in biome biomes[i]."""
    ps = [tasks.task_params(SUBGOAL_TASK[s], biome=b) for s, b in zip(names, biomes)]
    return tasks.stack_params(ps), jnp.asarray(np.stack([tasks.SUBGOALS[s] for s in names]))


def multi_subgoal_ppo(policy: Policy, params: dict, sp: StaticEnvParams, ppo_cfg: PPOConfig, updates: int, key,
                      log=print, metrics=None):
    """Full fine-tuning PPO on the PPO mix (module docstring).  Returns (params, info dict).
    ``metrics``: a ``moec_jax.infra.metrics`` logger (``ppo/<UpdateMetrics field>`` and ``ppo/sps`` per update)."""
    metrics = metrics or NullLogger()
    ppo_cfg = ppo_cfg.replace(mode="full")
    n = ppo_cfg.num_envs
    names = [PPO_SUBGOALS[i % len(PPO_SUBGOALS)] for i in range(n)]
    biomes = [PPO_BIOMES[(i // len(PPO_SUBGOALS)) % len(PPO_BIOMES)] for i in range(n)]
    env_params, rows = subgoal_batch(names, biomes)
    ppo = make_train(ppo_cfg, sp, policy=policy)
    runner = ppo.init(key, params, env_params, rows)
    t0 = time.perf_counter()

    def show(r):
        log(f"ppo update {r['update']}: success {r['success_rate']:.3f} over {r['episodes']:.0f} episodes, "
            f"entropy {r['entropy']:.3f}, kl {r['approx_kl']:.4f}, sps {r['sps']:.0f}")
        log_ppo_row(metrics, r)

    runner, hist = train(ppo, runner, num_updates=updates, log=show)
    info = {"updates": len(hist), "config": asdict(ppo_cfg), "subgoals": list(PPO_SUBGOALS),
            "biomes": list(PPO_BIOMES), "history": hist, "wall_s": time.perf_counter() - t0,
            "env_steps": len(hist) * ppo_cfg.batch_size}
    return runner.params, info


def evaluate_card(policy: Policy, params: dict, sp: StaticEnvParams, cfg: PretrainConfig, key, log=print) -> dict:
    """Success per subgoal by biome (subgoal episodes of :mod:`moec_jax.rl.rollout`: a death is a
    failure): ``{"success": {subgoal: {biome: rate}}, "mean_steps_to_success": ..., ...}``."""
    names = [s for s in tasks.SUBGOALS for b in BIOMES for _ in range(cfg.eval_worlds)]
    biomes = [b for s in tasks.SUBGOALS for b in BIOMES for _ in range(cfg.eval_worlds)]
    env_params, rows = subgoal_batch(names, biomes)
    chunk = min(cfg.eval_chunk, max(cfg.eval_steps, 1))
    act = rollout_lib.network_policy(policy)
    k0, key = jax.random.split(key)
    init = jax.jit(lambda k, p, r: rollout_lib.reset_init(jax.random.split(k, r.shape[0]), p, sp, rows=r))
    run = jax.jit(lambda prm, k, c, p, r: rollout_lib.rollout(act, prm, k, c, p, sp, chunk, rows=r)[0])
    carry = init(k0, env_params, rows)
    t0, done = time.perf_counter(), 0
    while done < cfg.eval_steps:
        key, k = jax.random.split(key)
        carry = run(params, k, carry, env_params, rows)
        done += chunk
        log(f"eval step {done}/{cfg.eval_steps}: solved {int(carry.success.sum())}/{len(names)} "
            f"({time.perf_counter() - t0:.0f}s)")
    solved, first, died = np.asarray(carry.success), np.asarray(carry.first), np.asarray(carry.died_at) >= 0
    succ, steps = {}, {}
    for s in tasks.SUBGOALS:
        succ[s], steps[s] = {}, {}
        for b in BIOMES:
            m = np.array([(n == s) and (bb == b) for n, bb in zip(names, biomes)])
            succ[s][b] = float(solved[m].mean())
            steps[s][b] = float(first[m & solved].mean()) if (m & solved).any() else None
    return {"success": succ, "mean_steps_to_success": steps, "worlds_per_cell": cfg.eval_worlds,
            "max_steps": done, "died": int(died.sum()), "policy": "sampled from the masked logits",
            "loop": "moec_jax.rl.rollout (subgoal episodes; a death is a failure)",
            "wall_s": time.perf_counter() - t0}


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except Exception:  # noqa: BLE001
        return None


def pretrain(demos_path: str | None, out: str, cfg: PretrainConfig, sp: StaticEnvParams | None = None, log=print,
             metrics=None) -> dict:
    """The whole command; returns the card.  ``metrics``: a ``moec_jax.infra.metrics`` logger or None
    (tags ``bc/*``, ``ppo/*``, ``eval/success/<subgoal>/<biome>``, ``eval/success_mean``)."""
    metrics = metrics or NullLogger()
    t_start = time.perf_counter()
    key = jax.random.PRNGKey(cfg.seed)
    demos = load_demos(demos_path) if demos_path else None
    if demos is None and cfg.bc_steps:
        raise ValueError("--bc-steps > 0 needs --demos PATH (make one with `python -m experiments.make_demos`)")
    sp = sp or (static_params_for(demos) if demos is not None else StaticEnvParams())
    net, ppo_cfg = cfg.net, cfg.ppo
    policy = Policy(net, sp)
    k_init, k_bc, k_ppo, k_eval = jax.random.split(key, 4)
    params = jax.jit(policy.init)(k_init)
    card = {"command": " ".join(sys.argv), "git_commit": _git_commit(), "config": config_lib.to_dict(cfg),
            "network": asdict(net), "params": param_report(params), "static_env_params": asdict(sp)}
    if demos is not None:
        card["demos"] = {"path": str(demos_path), "transitions": len(demos),
                         "episodes": int(np.asarray(demos.episode_start).sum()), "mix": demo_mix(demos),
                         "meta": demos.meta}
    if cfg.bc_steps:
        params, card["bc"] = behaviour_cloning(policy, params, demos, cfg, k_bc, log, metrics)
    if cfg.ppo_updates:
        params, card["ppo"] = multi_subgoal_ppo(policy, params, sp, ppo_cfg, cfg.ppo_updates, k_ppo, log, metrics)
    if cfg.eval_steps:
        card["eval"] = evaluate_card(policy, params, sp, cfg, k_eval, log)
        succ = card["eval"]["success"]
        cells = {f"success/{s}/{b}": r for s, row in succ.items() for b, r in row.items()}
        metrics.scalars(card.get("bc", {}).get("steps", 0), {**cells, "success_mean": float(np.mean(list(cells.values())))},
                        prefix="eval")
    card["wall_s"] = time.perf_counter() - t_start
    run_state = {"bc_steps": card.get("bc", {}).get("steps", 0), "ppo_updates": card.get("ppo", {}).get("updates", 0)}
    path = save_pretrained(out, params, policy, run_state, card)
    log(f"wrote {path} and {path / 'card.json'}")
    return card


def remeasure_card(path: str | Path, cfg: PretrainConfig, log=print) -> dict:
    """Re-run the card's evaluation of the checkpoint at ``path`` (same worlds per cell, steps and
    seed as ``cfg``) and write it into ``path/card.json`` (``eval``), atomically."""
    policy, params = load_pretrained(path)
    card = read_card(path)
    k_eval = jax.random.split(jax.random.PRNGKey(cfg.seed), 4)[3]  # the key pretrain() evaluates with
    card["eval"] = evaluate_card(policy, params, policy.sp, cfg, k_eval, log)
    card["eval"]["remeasured"] = {"command": " ".join(sys.argv), "git_commit": _git_commit(),
                                  "date": time.strftime("%Y-%m-%d")}
    write_json(Path(path) / "card.json", card)
    return card


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", default=None, help="demo dataset (.npz, experiments.demos format)")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--bc-steps", type=int, default=None)
    ap.add_argument("--ppo-updates", type=int, default=None)
    ap.add_argument("--eval-worlds", type=int, default=None)
    ap.add_argument("--eval-steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--log-dir", default=None, help="write scalars (bc/*, ppo/*, eval/*) as JSONL + TensorBoard "
                    "events here (moec_jax.infra.metrics)")
    ap.add_argument("--remeasure", default=None, metavar="CKPT",
                    help="only re-measure the card's evaluation of the checkpoint CKPT with the current "
                         "evaluation loop (rewrites CKPT/card.json's 'eval'; nothing is trained)")
    ap.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                    help="PretrainConfig field, net.<NetworkConfig field> or ppo.<PPOConfig field>")
    a = ap.parse_args(argv)
    try:
        cfg = apply_overrides(PretrainConfig(), a.set)
        flags = {"bc_steps": a.bc_steps, "ppo_updates": a.ppo_updates, "eval_worlds": a.eval_worlds,
                 "eval_steps": a.eval_steps, "seed": a.seed}
        cfg = dataclasses.replace(cfg, **{k: v for k, v in flags.items() if v is not None})
        if a.remeasure is not None and not (Path(a.remeasure) / "manifest.json").exists():
            raise ValueError(f"--remeasure {a.remeasure!r}: no checkpoint there (no manifest.json)")
        if a.demos is None and cfg.bc_steps and a.remeasure is None:
            raise ValueError("--bc-steps > 0 needs --demos PATH (make one with `python -m experiments.make_demos`)"
                             "; or pass --bc-steps 0")
        if a.demos is not None and not Path(a.demos).is_file():
            raise ValueError(f"--demos {a.demos!r} is not a file (a .npz written by experiments.make_demos)"
                             if Path(a.demos).exists() else f"--demos {a.demos!r} does not exist")
        checks.seed(cfg.seed, "seed")
        if a.remeasure is None:
            checks.writable_dir(a.out, "--out")
        if a.log_dir:
            checks.writable_dir(a.log_dir, "--log-dir")
    except (ValueError, OverflowError) as e:
        ap.error(str(e))
    if a.remeasure is not None:
        card = remeasure_card(a.remeasure, cfg)
        print(json.dumps(card["eval"]["success"], sort_keys=True))
        return
    with open_logger(a.log_dir) as metrics:
        metrics.text("command", " ".join(sys.argv))
        card = pretrain(a.demos, a.out, cfg, metrics=metrics)
    if "eval" in card:
        print(json.dumps(card["eval"]["success"], sort_keys=True))


if __name__ == "__main__":
    main()
