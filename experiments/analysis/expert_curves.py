"""How many PPO updates a new expert needs: learning curves on real failure contexts (issue #17).

``python -m experiments.analysis.expert_curves [--preset default] [--set key=value ...] [--points 8]
[--seed 0] [--out benchmarks/results/expert_curves.json]``

One adaptation episode of the run's worlds with an empty memory (the base controller, round 0 of
``experiments.run``), then the control failures that pass the growth gates, deduplicated as a round
does (``adapt.growth_candidates``), give up to ``max_new_experts`` contexts.  Their heads start from the
base head and are trained together (``Pipeline.expert_runners`` / ``advance_experts``, the vmapped
head-only PPO of a round), ``adapt.ppo_updates`` updates at a time, ``--points`` times.  Before training
and after every stride each head is measured on its own context (``Pipeline.own_context``: the
``report`` copies of C_fail under held-out keys and the ``fresh`` worlds of the context, within the
subgoal's failure budget), against the base head on the same copies.

Writes the JSON (per expert: subgoal, context, PPO success per update, own-context success at every
checkpoint; the mean over experts; the failure-context calibration of delta_novel / delta_merge,
``failure_thresholds``) and a PNG of the mean curves beside it.  Bad arguments fail
before any work starts.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import config as cfg_lib
from moec_jax import adapt
from envs import tasks as task_lib
from moec_jax.adapt.rounds import context_words
from moec_jax.core.config import PAPER_DELTA_MERGE, PAPER_DELTA_NOVEL
from moec_jax.infra.io import Progress, cpu_model, write_json
from moec_jax.scripted.plans import row_text
from moec_jax.infra import checks
from moec_jax.infra import prng

DEFAULT_OUT = Path("benchmarks/results/expert_curves.json")
MOTOR = [task_lib.VERB[v] for v in task_lib.MOTOR_VERBS]


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default", help=f"one of {list(cfg_lib.PRESETS)}")
    ap.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                    help="run-config overrides (adapt.ppo_updates is the stride between measurements)")
    ap.add_argument("--points", type=int, default=8, help="measurements after training (stride adapt.ppo_updates)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--calibrate-only", action="store_true",
                    help="stop after the failure-context calibration of delta_novel / delta_merge")
    a = ap.parse_args(argv)
    checks.outputs(ap, files={"--out": (a.out, ".json")})
    try:
        cfg = cfg_lib.apply_overrides(dataclasses.replace(cfg_lib.preset(a.preset), seed=a.seed), a.set)
    except (KeyError, ValueError) as e:
        ap.error(str(e))
    if cfg.agent != "moec":
        ap.error(f"--preset {a.preset!r} runs agent={cfg.agent!r}; expert curves need the moec agent")
    if not 1 <= a.points <= 64:
        ap.error(f"--points={a.points} must be in [1, 64]")
    if a.out.suffix != ".json":
        ap.error(f"--out {str(a.out)!r} must end in .json")
    return cfg, a


# The paper's margin between its gates (App. B.1): novel below cosine 1 - 0.25 = 0.75, merged above 0.85.
PAPER_GAP = PAPER_DELTA_MERGE - (1.0 - PAPER_DELTA_NOVEL)


def failure_thresholds(rows: np.ndarray, z: np.ndarray) -> dict:
    """delta_novel / delta_merge calibrated on failure contexts (issue #17).

    rows i32 [F, 3] and z f32 [F, D]: the control failures of one episode on motor subgoals.  Over
    every pair of failures on the same subgoal, the cosine of their context keys: ``delta_novel`` =
    1 - its median (half of the repeated failures of a subgoal count as a new context, Eq. 22), and
    ``delta_merge`` = 1 - delta_novel + the paper's margin between its two gates (0.10): experts admitted
    as novel merge once their mean keys (Eq. 23) have moved that much closer."""
    zn = z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
    cos = zn @ zn.T
    same = (rows[:, None, 0] == rows[None, :, 0]) & (rows[:, None, 1] == rows[None, :, 1])
    iu = np.triu_indices(len(rows), 1)
    c = cos[iu][same[iu]]
    if c.size == 0:
        return {"pairs": 0}
    novel = float(np.clip(1.0 - np.median(c), 0.01, 0.99))
    merge = float(min(0.99, 1.0 - novel + PAPER_GAP))
    return {"pairs": int(c.size), "cos_quantiles": {q: round(float(np.quantile(c, float(q))), 4)
                                                    for q in ("0.05", "0.25", "0.5", "0.75", "0.95")},
            "delta_novel": round(novel, 3), "delta_merge": round(merge, 3)}


def main(argv=None) -> dict:
    cfg, a = parse(argv)
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    from experiments.run import build_pipeline, run_worlds
    t0 = time.perf_counter()
    worlds = run_worlds(cfg)
    pipe = build_pipeline(cfg, worlds.n)
    memory = pipe.empty_memory()
    horizon = int(np.max(np.asarray(worlds.params.max_steps)))
    with Progress(horizon, "base episode") as bar:
        res = pipe.episode(adapt.stream_key(cfg.seed, adapt.ADAPT_STREAM, 0), worlds, memory, progress=bar.update)
    carry = res.carry
    n_fail, cand, chosen = adapt.growth_candidates(pipe, memory, carry)
    motor = [i for i in range(n_fail) if np.asarray(carry.fail_row)[i, 0] in MOTOR]
    calib = failure_thresholds(np.asarray(carry.fail_row)[motor], np.asarray(carry.fail_z)[motor])
    print(f"[curves] failure-context gates over {calib['pairs']} same-subgoal pairs: {calib}", file=sys.stderr)
    if a.calibrate_only:
        out = {"command": "python -m experiments.analysis.expert_curves " + " ".join(argv if argv is not None else sys.argv[1:]),
               "encoder": cfg.encoder, "seed": cfg.seed, "control_failures": n_fail, "failure_thresholds": calib}
        write_json(a.out, out)
        return out
    if not chosen:
        print("[curves] no control failure passed the growth gates; nothing to train", file=sys.stderr)
        return {}
    B, n = pipe.cfg.max_new_experts, len(chosen)
    idx = np.asarray(chosen + [chosen[0]] * (B - n))
    rows = np.asarray(carry.fail_row)[idx]
    fail_world = np.asarray(carry.fail_world)[idx]
    states = jax.tree.map(lambda x: x[idx], carry.fail_state)
    params = jax.tree.map(lambda x: x[fail_world], worlds.params)
    base = pipe.base_params["head"]
    heads = jax.tree.map(lambda x: jnp.stack([x] * B), base)  # init_from='base' (Sec. 3.3)
    keys = jnp.stack([adapt.stream_key(cfg.seed, adapt.PPO_STREAM, 0, j) for j in range(B)])
    runners, limits = pipe.expert_runners(keys, heads, states, params, rows, n)
    take = lambda t, j: jax.tree.map(lambda x: x[j], t)  # noqa: E731
    sets = ("report", "fresh")  # the decide copies are the insertion decision's, not needed here

    def measure(hs, label):
        own = pipe.own_contexts(jnp.stack([adapt.stream_key(cfg.seed, adapt.OWN_STREAM, 0, j) for j in range(B)]),
                                {label: hs}, states, params, rows, n)
        return [{s: o[s][label] for s in sets} for o in own]

    stride = pipe.cfg.ppo_updates
    experts = [{"subgoal": row_text(rows[j]), "task": worlds.names[int(fail_world[j])], "episode_cap": int(limits[j]),
                "context": context_words(take(states, j)), "updates": [0], "own": {s: [] for s in sets},
                "ppo_success": [], "ppo_episodes": []} for j in range(n)]
    with Progress(a.points + 2, "measure") as bar:
        for j, b in enumerate(measure(heads, "base")):
            experts[j]["base"] = b
        bar.update(1)
        for j, e in enumerate(measure(heads, "expert")):
            for s in sets:
                experts[j]["own"][s].append(e[s])
        bar.update(1)
        for p in range(a.points):
            runners, m = pipe.advance_experts(runners)
            m = jax.device_get(m)
            for j, e in enumerate(measure(runners.params["head"], "expert")):
                x = experts[j]
                x["updates"].append((p + 1) * stride)
                for s in sets:
                    x["own"][s].append(e[s])
                x["ppo_success"] += [round(float(v), 4) for v in np.asarray(m.success_rate)[j]]
                x["ppo_episodes"] += [int(v) for v in np.asarray(m.episodes)[j]]
            bar.update(1)
    mean = {s: [float(np.mean([x["own"][s][i] for x in experts])) for i in range(a.points + 1)] for s in sets}
    base_mean = {s: float(np.mean([x["base"][s] for x in experts])) for s in sets}
    out = {"command": "python -m experiments.analysis.expert_curves " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": {"cpu": cpu_model(), "jax": jax.__version__}, "preset": a.preset, "seed": cfg.seed,
           "ppo_envs": pipe.cfg.ppo_envs, "ppo_fresh_starts": pipe.cfg.ppo_fresh_starts, "stride": stride,
           "rollout_len": pipe.cfg.moec.rollout_len, "control_failures": n_fail, "candidates": len(cand),
           "encoder": cfg.encoder, "failure_thresholds": calib,
           "updates": experts[0]["updates"], "mean": mean, "base_mean": base_mean, "experts": experts,
           "wall_s": round(time.perf_counter() - t0, 1)}
    write_json(a.out, out)
    _plot(out, a.out.with_suffix(".png"))
    print(f"[curves] {n} experts; own context (report copies) base {100 * base_mean['report']:.1f} %, expert by "
          f"updates {[(u, round(100 * v, 1)) for u, v in zip(out['updates'], mean['report'])]}; fresh worlds base "
          f"{100 * base_mean['fresh']:.1f} %, expert {[round(100 * v, 1) for v in mean['fresh']]}; "
          f"{out['wall_s']} s -> {a.out}")
    return out


def _plot(out: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for s, c in (("report", "C0"), ("fresh", "C1")):
        ax.plot(out["updates"], [100 * v for v in out["mean"][s]], "o-", color=c, label=f"expert, {s}")
        ax.axhline(100 * out["base_mean"][s], color=c, ls="--", label=f"base head, {s}")
    ax.set_xlabel("PPO updates (H = 128 steps x ppo_envs worlds each)")
    ax.set_ylabel("own-context success %")
    ax.set_title(f"{len(out['experts'])} new experts, mean")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
