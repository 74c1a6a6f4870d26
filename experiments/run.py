"""The front door: ``python -m experiments.run [--preset NAME] [--tasks ...] [--trials N] [--seed S]
[--name NAME] [--set key=value ...] [--resume runs/NAME]``.

With the ``moec`` agent (every preset but ``random``) it loads the shipped base controller
(``checkpoints/backbone``) and context encoder (``checkpoints/encoder``), runs the adaptation
rounds of :mod:`experiments.adapt` (checkpointed after every round), then the frozen
evaluation protocol for the base controller, MoEC and the configured baselines and
ablations, and writes ``runs/<name>/``: ``config.json``, ``results.json``, ``report.md``,
PNG figures, per-variant ``evals/*.json`` and the ``adapt/`` checkpoints.

``--resume runs/<name>`` continues an interrupted run with the configuration saved in it:
finished rounds and evaluations are loaded, not repeated; every key derives from the seed,
so the results equal an uninterrupted run's.  Bad arguments fail before any work starts.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shutil
import sys
import time
from pathlib import Path

import jax

from experiments import adapt, config as cfg_lib, report
from experiments.io import Progress, write_atomic, write_json


def parse(argv=None) -> tuple[cfg_lib.RunConfig, bool]:
    """-> (config, resuming).  Exits with a message naming the bad value on bad input."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default=None, help=f"one of {list(cfg_lib.PRESETS)} (default: default)")
    ap.add_argument("--tasks", nargs="+", help="'all', group names or task names")
    ap.add_argument("--trials", type=int)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--name", help="run directory name under runs/")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override any RunConfig field (moec.KEY=VALUE for MoECConfig)")
    ap.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR with its saved config")
    a = ap.parse_args(argv)
    if a.resume:
        if a.preset or a.tasks or a.trials or a.seed is not None or a.name or a.set:
            ap.error("--resume takes the run's saved configuration; do not combine it with other options")
        path = Path(a.resume) / "config.json"
        if not path.exists():
            ap.error(f"--resume {a.resume!r}: no config.json there (not a run directory)")
        try:
            saved = json.loads(path.read_text())
            saved = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}
            saved["out_root"] = str(Path(a.resume).parent)
            saved["name"] = Path(a.resume).name
            return cfg_lib.RunConfig(**saved), True
        except (TypeError, ValueError, KeyError) as e:
            ap.error(f"--resume {a.resume!r}: config.json is not a valid RunConfig ({e})")
    try:
        cfg = cfg_lib.preset(a.preset or "default")
        over = {k: v for k, v in (("tasks", tuple(a.tasks) if a.tasks else None), ("trials", a.trials),
                                  ("seed", a.seed), ("name", a.name)) if v is not None}
        cfg = dataclasses.replace(cfg, **over)
        cfg = cfg_lib.apply_overrides(cfg, a.set)
    except (KeyError, ValueError) as e:
        ap.error(str(e).strip('"'))
    if cfg.agent == "moec":
        for f in ("backbone", "encoder_ckpt"):
            p = Path(getattr(cfg, f))
            if not (p / "card.json").exists() and not (p / "manifest.json").exists():
                ap.error(f"{f}={str(p)!r}: no checkpoint there")
    return cfg, False


def meta(cfg, wall: float) -> dict:
    return {"config": dataclasses.asdict(cfg), "wall_s": wall, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "machine": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": __import__("os").cpu_count(), "backend": jax.default_backend(), "jax": jax.__version__}


def run_random(cfg, out: Path) -> dict:
    from experiments.evaluate import evaluate
    t0 = time.time()
    res = evaluate(cfg.task_names(), cfg.trials, cfg.seed, cfg.static_params(), chunk=cfg.chunk,
                   desc="random agent")
    res["meta"] = meta(cfg, time.time() - t0) | {"note": "random agent (uniform over valid actions)"}
    write_json(out / "results.json", res)
    write_atomic(out / "report.md", report.random_report(res, cfg))
    return res


def build_pipeline(cfg: cfg_lib.RunConfig, n: int, cache: dict | None = None, log=print) -> adapt.Pipeline:
    """The compiled MoEC pieces for ``n`` worlds; ``cache`` (a dict the caller owns) shares them
    between runs in one process (tests), keyed by everything they depend on."""
    from experiments.pretrain import load_pretrained
    from moec_jax.encoder import load_encoder
    pc = adapt.PipelineConfig(moec=cfg.moec_config(), encoder=cfg.encoder, chunk=cfg.chunk, ppo_envs=cfg.ppo_envs,
                              ppo_updates=cfg.ppo_updates, ppo_episode_steps=cfg.step_limit_short,
                              max_new_experts=cfg.max_new_experts, judge=cfg.judge)
    key = (cfg.backbone, cfg.encoder_ckpt, pc, n)
    if cache is not None and key in cache:
        pipe = cache[key]
        pipe.attribution.entries.clear()
        return pipe
    policy, params = load_pretrained(cfg.backbone)
    enc_params, enc_cfg, _ = load_encoder(cfg.encoder_ckpt)
    pipe = adapt.Pipeline(policy, params, enc_params[cfg.encoder], enc_cfg, pc, n, log=log)
    if cache is not None:
        cache[key] = pipe
    return pipe


def _latest_round(d: Path) -> Path | None:
    done = sorted(p for p in d.glob("round_*") if (p / "manifest.json").exists())
    return done[-1] if done else None


def run_adaptation(pipe, cfg, worlds, out: Path, *, consolidate: bool, monolithic: bool, label: str,
                   log=print) -> adapt.AdaptState:
    """Rounds ``0 .. adapt_rounds - 1``, resuming after the last checkpointed one in ``out``."""
    mono = dict(pipe.base_params) if monolithic else None
    st = adapt.AdaptState(memory=pipe.empty_memory(), mono=mono)
    last = _latest_round(out)
    if last is not None:
        st = adapt.load_state(last, st, adapt.sample_template(pipe))
        log(f"[run] {label}: resumed after round {st.round} from {last}")
    if st.round >= cfg.adapt_rounds:
        return st
    pipe_cfg = pipe.cfg
    if pipe_cfg.consolidate != consolidate:
        pipe.cfg = dataclasses.replace(pipe_cfg, consolidate=consolidate)
    horizon = int(max(cfg.step_limit_short, cfg.step_limit_long))
    try:
        with Progress((cfg.adapt_rounds - st.round) * horizon, f"{label}") as bar:
            while st.round < cfg.adapt_rounds:
                st = adapt.adapt_round(pipe, st, worlds, cfg.seed, monolithic=monolithic,
                                       progress=lambda k: bar.update(k))
                path = out / f"round_{st.round:03d}"
                adapt.save_state(path, st)
                for old in sorted(out.glob("round_*"))[:-2]:  # keep the last two
                    shutil.rmtree(old, ignore_errors=True)
                h = st.history[-1]
                log(f"\n[run] {label} round {h['round']}: success {h['success_rate']:.2f}, control failures "
                    f"{h['control']}, trained {len(h['trained'])}, inserted {len(h['inserted'])}, merges "
                    f"{len(h['merges'])}, experts {h['experts']}, env steps {h['env_steps']}")
    finally:
        pipe.cfg = pipe_cfg
    return st


def variants(cfg, st: adapt.AdaptState) -> list[tuple[str, dict]]:
    """(name, how) of every evaluation the config asks for, in report order."""
    out = [("base", {"memory": "empty"})]
    if "full_ft" in cfg.baselines:
        out.append(("full_ft", {"memory": "empty", "params": "mono"}))
    out.append(("moec", {"memory": "all"}))
    if "groups" in cfg.ablations:
        for i, g in enumerate(adapt.EXPERT_GROUPS):
            out.append((f"moec_w_{g}", {"memory": "groups", "groups": tuple(list(adapt.EXPERT_GROUPS)[:i + 1])}))
    if "memory_size" in cfg.ablations:
        for f in cfg_lib.MEMORY_FRACTIONS:
            out.append((f"moec_mem_{int(round(100 * f))}", {"memory": "fraction", "fraction": f}))
    if "llm_judge" in cfg.ablations:
        out.append(("moec_llm_judge", {"memory": "all", "judge": "llm"}))
    return out


def run_evaluations(pipe, cfg, worlds, st, out: Path, log=print) -> dict:
    import jax.numpy as jnp
    from moec_jax import controller as C, judge as judge_lib
    from moec_jax.llm_client import LLMConfig
    evals = {}
    todo = variants(cfg, st)
    horizon = int(max(cfg.step_limit_short, cfg.step_limit_long))
    with Progress(len(todo) * horizon, "evaluate") as bar:
        for name, how in todo:
            path = out / "evals" / f"{name}.json"
            if path.exists():
                evals[name] = json.loads(path.read_text())
                bar.update(horizon)
                continue
            memory, cp = st.memory, pipe.cp
            if how["memory"] == "empty":
                memory = pipe.empty_memory()
            elif how["memory"] == "groups":
                memory = adapt.restrict_memory(memory, adapt.group_mask(memory, how["groups"]))
            elif how["memory"] == "fraction":
                memory = adapt.restrict_memory(memory, adapt.size_mask(memory, how["fraction"], cfg.seed))
            if how.get("params") == "mono":
                cp = C.ControllerParams(backbone=st.mono["backbone"], base_head=st.mono["head"], encoder=pipe.cp.encoder)
            judge = pipe.judge.judge
            if how.get("judge") == "llm":
                try:
                    pipe.judge.judge = judge_lib.make_judge("llm", config=LLMConfig.from_env())
                except (ValueError, KeyError) as e:
                    log(f"[run] {name}: skipped, no LLM endpoint configured ({e})")
                    evals[name] = {"skipped": f"no LLM endpoint configured: {e}"}
                    write_json(path, evals[name])
                    bar.update(horizon)
                    continue
            t0 = time.time()
            try:
                res = adapt.evaluate(pipe, worlds, cfg.trials, memory, cfg.seed, cp=cp,
                                     progress=lambda k: bar.update(k), desc=name)
            finally:
                pipe.judge.judge = judge
            res["wall_s"] = time.time() - t0
            res["experts_live"] = int(jnp.sum(memory.valid))
            evals[name] = res
            write_json(path, res)
    return evals


def run_studies(cfg, out: Path, log=print) -> dict:
    if not cfg.studies:
        return {}
    from experiments import studies
    return studies.run_for(cfg, out / "studies", log=log)


def run_moec(cfg, out: Path, cache=None, log=print) -> dict:
    t0 = time.time()
    names = cfg.task_names()
    worlds = adapt.make_worlds(names, cfg.trials, cfg.step_limit_short, cfg.step_limit_long)
    pipe = build_pipeline(cfg, worlds.n, cache, log=log)
    st = run_adaptation(pipe, cfg, worlds, out / "adapt", consolidate=True, monolithic="full_ft" in cfg.baselines,
                        label="adapt")
    no_merge = None
    if "no_merge" in cfg.ablations:
        no_merge = run_adaptation(pipe, cfg, worlds, out / "adapt_no_merge", consolidate=False, monolithic=False,
                                  label="adapt (no merging)")
    evals = run_evaluations(pipe, cfg, worlds, st, out, log=log)
    studies = run_studies(cfg, out, log=log)
    results = {
        "evaluations": evals,
        "adaptation": {"rounds": adapt.json_safe(st.history), "count_curve": st.count_curve,
                       "count_curve_no_merge": no_merge.count_curve if no_merge else None,
                       "env_steps": st.env_steps, "attribution": st.attribution,
                       "memory": adapt.memory_summary(st.memory)},
        "studies": studies,
        "meta": meta(cfg, time.time() - t0) | {
            "protocol": "adaptation rollouts (seed stream 1) are never evaluated; evaluation (seed stream 2) "
                        "runs with frozen memory and no learning"},
    }
    write_json(out / "results.json", adapt.json_safe(results))
    write_atomic(out / "report.md", report.moec_report(results, cfg, out))
    return results


def main(argv=None, cache: dict | None = None) -> int:
    cfg, resuming = parse(argv)
    out = Path(cfg.out_root) / cfg.name
    if not resuming and (out / "config.json").exists():
        saved = json.loads((out / "config.json").read_text())
        if saved != json.loads(json.dumps(dataclasses.asdict(cfg))):
            print(f"[run] {out} holds a run with another configuration: use --resume {out}, another --name, "
                  "or delete it", file=sys.stderr)
            return 2
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", dataclasses.asdict(cfg))
    print(f"[run] {cfg.name}: agent={cfg.agent}, {len(cfg.task_names())} tasks x {cfg.trials} trials, "
          f"seed {cfg.seed} -> {out}", file=sys.stderr)
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    res = run_random(cfg, out) if cfg.agent == "random" else run_moec(cfg, out, cache, log=log)
    print((out / "report.md").read_text())
    return 0 if res else 1


if __name__ == "__main__":
    sys.exit(main())
