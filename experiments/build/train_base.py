"""Train the base controller from nothing: teacher demonstrations on the 77 task plans, behaviour
cloning, DAgger, then its card (issue #16; STEVE-1's role in the paper, Sec. 3.1).

    python -m experiments.build.train_base [--out moec_jax/checkpoints/backbone] [--set key=value ...]
        [--log-dir DIR] [--no-card] [--card-trials N]

1. **Demonstrations.** The scripted teacher executes the graph planner's plan of every benchmark
   task (77 tasks, ``demo_trials`` seeded worlds each, the task's own biome, mobs and start
   inventory, nights and caves included) for at most ``demo_steps`` steps; every step on which a
   motor subgoal is in charge is kept (observation, the teacher's action, the subgoal row).
2. **Behaviour cloning** of backbone + head (``experiments.build.recipe.make_bc``; Adam, label
   smoothing ``smoothing`` over the legal actions so that the policy keeps some entropy where the
   teacher's choice is not predictable from the local view).
3. **DAgger** (:mod:`moec_jax.scripted.dagger`): ``dagger_iters`` rounds; in round i the learner
   runs the same task plans in fresh worlds (``dagger_trials`` per task, ``dagger_steps`` steps),
   the teacher's action is executed with probability ``beta_i = beta * beta_decay ** i``, and the
   teacher labels every state the head was in charge of; the labels are aggregated with all
   earlier data and the network is trained further (warm start).  Rounds with ``beta_i = 0`` measure
   the learner's own task success on worlds it has never been trained on (reported per round).
4. **Card**: ``experiments.build.base_card`` on the result (``--no-card`` skips it).

Thin contexts stay thin on purpose: the data is what the 77 plans need in the tasks' own biomes
(plains / forest / flower_forest mostly; desert, taiga, mountains only through the biome
preferences of the tasks that name them), so the card shows where the base is weak.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, crafting
from envs.types import StaticEnvParams
from experiments.build.demos import OBS_FIELDS, DemoSet
from experiments.build.recipe import (
    DEFAULT_OUT,
    PretrainConfig,
    behaviour_cloning,
    demo_mix,
)
from moec_jax.infra import checks
from moec_jax.infra import config as config_lib
from moec_jax.infra.io import Progress, cpu_model, git_commit
from moec_jax.infra.metrics import NullLogger, open_logger
from moec_jax.nets.networks import NetworkConfig, Policy, param_report
from moec_jax.nets.pretrained import save_pretrained
from moec_jax.rl import rollout as rollout_lib
from moec_jax.scripted import dagger
from moec_jax.infra import prng

DEMO_STREAM, DAGGER_STREAM = 11, 12  # seeds of training worlds (the card evaluates on other streams)


@dataclass(frozen=True)
class BaseConfig:
    """demo_trials / demo_steps: teacher episodes per task and their step cap; dagger_iters,
    dagger_trials, dagger_steps: DAgger rounds, learner episodes per task per round and their cap;
    beta / beta_decay: the teacher's share of executed actions in round i is beta * beta_decay**i
    (0 once it falls below beta_min); batch_worlds: worlds vmapped per rollout call; bc_steps_first /
    bc_steps_round: Adam steps on the first data set / after each round; bc_batch, bc_lr,
    smoothing: minibatch, learning rate and label smoothing; danger_repeat: transitions with a hostile
    mob within 3 cells or lava within 2 are repeated this often in the BC data (they are rare, and
    the base's deaths come from them); teacher_radius: the labelling teacher
    searches only blocks within this horizontal distance (0: the whole grid; the local teacher closes
    part of the imitation gap); keep_best: measure the final network on fresh worlds too and ship
    the one of the learner-only (beta = 0) measurements with the highest task success (DAgger is
    stopped where held-out success stops rising); max_searches: teacher grid searches per step; chunk: steps per jitted rollout call; net: the network."""

    demo_trials: int = 24
    demo_steps: int = 600
    dagger_iters: int = 5
    dagger_trials: int = 4
    dagger_steps: int = 2000
    beta: float = 0.5
    beta_decay: float = 0.5
    beta_min: float = 0.1
    batch_worlds: int = 308
    bc_steps_first: int = 6000
    bc_steps_round: int = 3000
    bc_batch: int = 512
    bc_lr: float = 1e-3
    smoothing: float = 0.02
    danger_repeat: int = 4
    teacher_radius: int = 0
    keep_best: bool = True
    max_searches: int = 16
    chunk: int = 250
    seed: int = 0
    net: NetworkConfig = NetworkConfig()

    def __post_init__(self):
        for f in ("danger_repeat", "demo_trials", "demo_steps", "batch_worlds", "bc_batch", "max_searches", "chunk", "dagger_trials",
                  "dagger_steps"):
            if getattr(self, f) < 1:
                raise ValueError(f"BaseConfig.{f}={getattr(self, f)} must be >= 1")
        for f in ("dagger_iters", "bc_steps_first", "bc_steps_round", "teacher_radius"):
            if getattr(self, f) < 0:
                raise ValueError(f"BaseConfig.{f}={getattr(self, f)} must be >= 0")
        if not 0.0 <= self.beta <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError(f"BaseConfig.beta={self.beta} and beta_decay={self.beta_decay} must be in [0, 1]")
        if not 0.0 <= self.smoothing < 1.0:
            raise ValueError(f"BaseConfig.smoothing={self.smoothing} must be in [0, 1)")
        if not self.bc_lr > 0:
            raise ValueError(f"BaseConfig.bc_lr={self.bc_lr} must be > 0")

    def beta_at(self, i: int) -> float:
        b = self.beta * self.beta_decay ** i
        return b if b >= self.beta_min else 0.0


def _compact(obs) -> dict:
    out = {}
    for name in OBS_FIELDS:
        x = np.asarray(getattr(obs, name))
        out[name] = x.astype(np.int16) if name in ("inventory", "equipped") else (
            x.astype(np.int8) if name == "mob_kind" else (x.astype(np.float16) if x.dtype == np.float32 and name
                                                           in ("mob_rel", "mob_health") else x))
    return out


class Collector:
    """Compiled DAgger rollouts for ``batch`` worlds at a time (one compile for every round)."""

    def __init__(self, policy: Policy, sp: StaticEnvParams, cfg: BaseConfig):
        self.policy, self.sp, self.cfg = policy, sp, cfg
        self._init = jax.jit(lambda k, p, r, n: dagger.init_rollout(k, p, r, n, sp))
        self._runs = {}

    def _run(self, beta: float):
        if beta not in self._runs:
            act = dagger.dagger_policy(self.policy, self.sp, beta=beta, max_searches=self.cfg.max_searches,
                                       radius=self.cfg.teacher_radius or None)
            self._runs[beta] = jax.jit(lambda prm, k, c, p: rollout_lib.rollout(
                act, prm, k, c, p, self.sp, self.cfg.chunk, record=dagger.record))
        return self._runs[beta]

    def collect(self, params, beta: float, trials: int, steps: int, key, desc: str):
        """Roll ``trials`` worlds per task with mixing ``beta``; -> (data dict of numpy arrays, stats)."""
        cfg = self.cfg
        names, env_params, rows, lens = dagger.task_worlds(trials, steps)
        n_all, B = len(names), min(cfg.batch_worlds, len(names))
        run = self._run(beta)
        parts, success, died = [], np.zeros(n_all, bool), np.zeros(n_all, bool)
        t0 = time.perf_counter()
        with Progress(n_all, desc) as bar:
            for b0 in range(0, n_all, B):
                idx = np.arange(b0, b0 + B) % n_all  # the last batch wraps around (static shapes)
                sel = jnp.asarray(idx)
                p, r, ln = jax.tree.map(lambda x, sel=sel: x[sel], env_params), rows[sel], lens[sel]
                kb = jax.random.fold_in(key, b0)
                carry = self._init(jax.random.split(jax.random.fold_in(kb, 0), B), p, r, ln)
                for c in range(-(-steps // cfg.chunk)):
                    carry, tr = run(params, jax.random.fold_in(kb, c + 1), carry, p)
                    tr = jax.device_get(tr)
                    real = (idx >= b0)[None, :] & (np.arange(B) < n_all - b0)[None, :]
                    keep = tr["keep"] & real
                    if keep.any():
                        parts.append({"obs": _compact(jax.tree.map(lambda x, keep=keep: x[keep], tr["obs"])),
                                      "action": tr["label"][keep], "subgoal": tr["row"][keep],
                                      "biome": np.broadcast_to(np.asarray(carry.state.biome)[None], keep.shape)[keep],
                                      "entropy": tr["entropy"][keep]})
                    if bool(np.asarray(carry.done).all()):
                        break
                m = np.arange(B) < n_all - b0
                success[idx[m]] = np.asarray(carry.success)[m]
                died[idx[m]] = (np.asarray(carry.died_at) >= 0)[m]
                bar.update(int(m.sum()))
        data = {k: np.concatenate([p[k] for p in parts]) for k in ("action", "subgoal", "biome", "entropy")}
        data["obs"] = {f: np.concatenate([p["obs"][f] for p in parts]) for f in OBS_FIELDS}
        per_task = rollout_lib.task_table(sorted(set(names), key=names.index), trials, success,
                                          np.zeros(n_all, np.int32), np.asarray(env_params.max_steps))
        groups = {g: v["mean"] for g, v in rollout_lib.group_table(per_task).items()}
        stats = {"beta": beta, "worlds": n_all, "steps_cap": steps, "transitions": len(data["action"]),
                 "success": float(success.mean()), "died": int(died.sum()), "groups": groups,
                 "learner_entropy": float(data["entropy"].mean()), "wall_s": time.perf_counter() - t0}
        return data, stats


def danger_mask(obs: dict, sp: StaticEnvParams) -> np.ndarray:
    """``[M]`` bool: a hostile mob within 3 cells (L1, egocentric offsets) or lava within 2 cells
    (Chebyshev) of the feet, from stored observations (dict of ``[M, ...]`` arrays)."""
    kind = obs["mob_kind"].astype(np.int64)
    near = np.abs(obs["mob_rel"].astype(np.float32)).sum(-1) <= 3
    hostile = (np.asarray(crafting.T["mob_hostile"])[kind] & (kind > 0) & near).any(-1)
    r, h = sp.obs_radius, sp.obs_half_height
    box = obs["blocks"][:, r - 2:r + 3, max(h - 2, 0):h + 3, r - 2:r + 3]
    lava = (box == content.BLOCK["lava"]).reshape(len(box), -1).any(-1)
    return hostile | lava


def as_demoset(chunks: list[dict], meta: dict, sp: StaticEnvParams | None = None, danger_repeat: int = 1) -> DemoSet:
    """Aggregate collected data sets into one :class:`experiments.build.demos.DemoSet`; with ``sp`` and
    ``danger_repeat > 1`` the :func:`danger_mask` transitions appear ``danger_repeat`` times."""
    from envs.types import Observation
    obs = {f: np.concatenate([c["obs"][f] for c in chunks]) for f in OBS_FIELDS}
    action = np.concatenate([c["action"] for c in chunks])
    subgoal = np.concatenate([c["subgoal"] for c in chunks])
    biome = np.concatenate([c["biome"] for c in chunks])
    if sp is not None and danger_repeat > 1:
        d = np.flatnonzero(danger_mask(obs, sp))
        idx = np.r_[np.arange(len(action)), np.repeat(d, danger_repeat - 1)]
        obs = {f: x[idx] for f, x in obs.items()}
        action, subgoal, biome = action[idx], subgoal[idx], biome[idx]
        meta = {**meta, "danger_transitions": int(d.size)}
    return DemoSet(obs=Observation(**obs), action=action, subgoal=subgoal, episode_start=np.zeros(len(action), bool),
                   biome=biome, meta=meta)


def train_base(out: str, cfg: BaseConfig, log=print, metrics=None) -> dict:
    """The whole pipeline (module docstring) up to the checkpoint; returns its training card."""
    metrics = metrics or NullLogger()
    t_start = time.perf_counter()
    sp = StaticEnvParams()
    policy = Policy(cfg.net, sp)
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_bc = jax.random.split(key)
    params = jax.jit(policy.init)(k_init)
    col = Collector(policy, sp, cfg)
    card = {"command": " ".join(sys.argv), "git_commit": git_commit(), "config": config_lib.to_dict(cfg),
            "network": dataclasses.asdict(cfg.net), "params": param_report(params),
            "static_env_params": dataclasses.asdict(sp), "machine": cpu_model(), "rounds": []}
    log(f"[train_base] teacher demonstrations: {cfg.demo_trials} worlds x 77 tasks, <= {cfg.demo_steps} steps")
    demo, st = col.collect(params, 1.0, cfg.demo_trials, cfg.demo_steps,
                           jax.random.fold_in(jax.random.PRNGKey(cfg.seed), DEMO_STREAM), "teacher demos")
    card["demos"] = {**st, "mix": None}
    log(f"[train_base] {st['transitions']} teacher transitions in {st['wall_s']:.0f} s "
        f"(teacher success {st['success']:.3f})")
    chunks = [demo]
    bc_cfg = lambda steps: PretrainConfig(bc_steps=steps, bc_batch=cfg.bc_batch, bc_lr=cfg.bc_lr, holdout=0.02,
                                          seed=cfg.seed, log_every=500)
    ds = as_demoset(chunks, {}, sp, cfg.danger_repeat)
    card["demos"]["mix"] = demo_mix(as_demoset(chunks, {}))
    card["demos"]["danger_transitions"] = ds.meta.get("danger_transitions", 0)
    params, info = behaviour_cloning(policy, params, ds, bc_cfg(cfg.bc_steps_first), k_bc, log, metrics,
                                     smoothing=cfg.smoothing)
    card["bc"] = {k: v for k, v in info.items() if k != "history"}
    best = None  # (held-out success, round whose measurement it is, params)
    for i in range(cfg.dagger_iters + int(cfg.keep_best)):
        final = i == cfg.dagger_iters  # the last pass only measures the final network
        beta = 0.0 if final else cfg.beta_at(i)
        kd = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), DAGGER_STREAM), i)
        data, st = col.collect(params, beta, cfg.dagger_trials, cfg.dagger_steps, kd,
                               "final measurement" if final else f"dagger {i + 1} (beta {beta:.2f})")
        if beta == 0.0 and (best is None or st["success"] > best[0]):
            best = (st["success"], i, params, len(ds))
        log(f"[train_base] {'final measurement' if final else f'dagger round {i + 1}'}: beta {beta:.2f}, task success "
            f"{st['success']:.3f} on fresh worlds ({json.dumps({g: round(v, 2) for g, v in st['groups'].items()})}), "
            f"learner entropy {st['learner_entropy']:.3f}")
        metrics.scalars(i + 1, {"success": st["success"], "entropy": st["learner_entropy"],
                                **{f"group/{g}": v for g, v in st["groups"].items()}}, prefix="dagger")
        if final:
            card["final_measurement"] = st
            break
        chunks.append(data)
        ds = as_demoset(chunks, {}, sp, cfg.danger_repeat)
        log(f"[train_base] {st['transitions']} new labels, {len(ds)} in all ({ds.meta.get('danger_transitions', 0)} "
            f"with danger, repeated {cfg.danger_repeat}x)")
        params, info = behaviour_cloning(policy, params, ds, bc_cfg(cfg.bc_steps_round), jax.random.fold_in(k_bc, i + 1),
                                         log, metrics, smoothing=cfg.smoothing)
        card["rounds"].append({**st, "aggregated": len(ds), "bc": {k: v for k, v in info.items() if k != "history"}})
    if cfg.keep_best and best is not None:
        card["shipped"] = {"measured_in": "final measurement" if best[1] == cfg.dagger_iters else f"round {best[1] + 1}",
                           "success": best[0], "after_rounds": best[1], "trained_on_transitions": best[3]}
        params = best[2]
        log(f"[train_base] shipping the network measured in {card['shipped']['measured_in']} "
            f"(task success {best[0]:.3f}, trained on {best[1]} DAgger rounds)")
    card["transitions"] = len(ds)
    card["wall_s"] = time.perf_counter() - t_start
    path = save_pretrained(out, params, policy, {"dagger_rounds": cfg.dagger_iters}, card)
    log(f"[train_base] wrote {path} ({card['wall_s']:.0f} s)")
    return card


def main(argv=None) -> int:
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    ap.add_argument("--log-dir", default=None)
    ap.add_argument("--no-card", action="store_true", help="skip experiments.build.base_card at the end")
    ap.add_argument("--card-trials", type=int, default=10)
    ap.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                    help="BaseConfig field or net.<NetworkConfig field>")
    a = ap.parse_args(argv)
    try:
        cfg = config_lib.apply_overrides(BaseConfig(), a.set, where="base config")
        checks.seed(cfg.seed, "seed")
        checks.writable_dir(a.out, "--out")
        if a.log_dir:
            checks.writable_dir(a.log_dir, "--log-dir")
        if a.card_trials < 1:
            raise ValueError(f"--card-trials={a.card_trials} must be >= 1")
    except (ValueError, OverflowError, config_lib.ConfigError) as e:
        ap.error(str(e))
    with open_logger(a.log_dir) as metrics:
        metrics.text("command", " ".join(sys.argv))
        train_base(a.out, cfg, metrics=metrics)
    if not a.no_card:
        from experiments.build import base_card
        base_card.main(["--ckpt", a.out, "--trials", str(a.card_trials)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
