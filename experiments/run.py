"""The front door: ``python -m experiments.run [--preset NAME] [--tasks ...] [--trials N] [--seed S]
[--name NAME] [--set key=value ...] [--resume runs/NAME] [--compile-cache DIR|off]``.

With the ``moec`` agent (every preset but ``random``) it loads the shipped base controller
(``moec_jax/checkpoints/backbone``) and context encoder (``moec_jax/checkpoints/encoder``), runs the adaptation
rounds of :mod:`moec_jax.adapt` (checkpointed after every round), then the frozen
evaluation protocol for the base controller, MoEC and the configured baselines and
ablations, and writes ``runs/<name>/``: ``config.json``, ``results.json``, ``report.md``,
PNG figures, per-variant ``evals/*.json`` and the ``adapt/`` checkpoints.

``--resume runs/<name>`` continues an interrupted run with the configuration saved in it:
finished rounds and evaluations are loaded, not repeated; every key derives from the seed,
so the results equal an uninterrupted run's.  ``--resume runs/<name> --set ablations=groups`` adds
evaluations to a finished run (only ``RESUME_KEYS`` may change).  Bad arguments fail before any work starts.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

import jax
import numpy as np

from envs import tasks as task_lib
from envs.types import StaticEnvParams
from experiments import config as cfg_lib, report
from experiments.analysis import first_expert
from moec_jax import adapt
from moec_jax.infra import checks, checkpoint as ckpt_lib
from moec_jax.infra.io import Progress, cpu_kind, cpu_model, git_commit, json_safe, write_atomic, write_json
from moec_jax.infra import prng


# Compiles are most of a short run on CPU; programs with the judge's host callback are not cached by JAX.
DEFAULT_COMPILE_CACHE = "~/.cache/moec_jax/xla"


# Keys a resumed run may change (``--resume RUN --set ...``): more (or fewer) evaluations and studies, and how
# they are batched; the adaptation a run has checkpointed does not depend on them, and finished
# evaluations are reused.
RESUME_KEYS = ("ablations", "ablation_episodes", "studies", "eval_copies", "route_gammas", "adapt.compact_min",
               "adapt.own_compact_min")


def parse(argv=None) -> tuple[cfg_lib.RunConfig, bool]:
    """-> (config, resuming).  Exits with a message naming the bad value on bad input."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default=None, help=f"one of {list(cfg_lib.PRESETS)} (default: default)")
    ap.add_argument("--tasks", nargs="+", help="'all', group names or task names")
    ap.add_argument("--trials", type=int)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--name", help="run directory name under runs/")
    ap.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                    help="override any config key, dotted for nested ones (trials=3, adapt.moec.tau=0.2, "
                         "adapt.failure.budget=mine:800); repeat --set for several; a key given twice is an error")
    ap.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR with its saved config")
    ap.add_argument("--compile-cache", metavar="DIR", default=None,
                    help="JAX's persistent compilation cache: compiled programs are kept in DIR and a later run "
                         "loads them instead of compiling (results are unchanged); 'off' disables it. Default "
                         f"from the command line: $JAX_COMPILATION_CACHE_DIR or {DEFAULT_COMPILE_CACHE}/<cpu model>")
    a = ap.parse_args(argv)
    cache_dir = a.compile_cache
    if cache_dir is None and argv is None:  # the command line, not main([...]) from Python (tests)
        # one folder per processor model: XLA compiles for the host CPU's features
        cpu = re.sub(r"[^A-Za-z0-9]+", "-", cpu_model()).strip("-") or "cpu"
        cache_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(Path(DEFAULT_COMPILE_CACHE).expanduser() / cpu)
    if cache_dir and cache_dir != "off":
        d = Path(cache_dir).expanduser().absolute()
        there = next(p for p in (d, *d.parents) if p.exists())  # JAX creates the rest on its first write
        if not there.is_dir() or not os.access(there, os.W_OK):
            ap.error(f"--compile-cache {cache_dir!r}: {str(there)!r} is not a writable directory; give another "
                     "directory or 'off'")
        jax.config.update("jax_compilation_cache_dir", str(d))
    if a.resume:
        if a.preset or a.tasks or a.trials or a.seed is not None or a.name:
            ap.error("--resume takes the run's saved configuration; do not combine it with other options "
                     f"(--set may add evaluations: {', '.join(RESUME_KEYS)})")
        bad = [kv for kv in a.set if kv.split("=", 1)[0].strip() not in RESUME_KEYS]
        if bad:
            ap.error(f"--resume with --set {' '.join(bad)}: a resumed run keeps its configuration; --set may only "
                     f"change {', '.join(RESUME_KEYS)} (what is evaluated or how fast, not what was adapted)")
        try:
            cfg = cfg_lib.load_run_config(a.resume)
        except ValueError as e:
            ap.error(f"--resume {a.resume!r}: {e}")
        cfg, notes = cfg_lib.relocate_shipped(cfg)
        for n in notes:
            print(f"[run] --resume {a.resume}: {n}", file=sys.stderr)
        try:
            cfg = cfg_lib.apply_overrides(cfg, a.set)
        except (KeyError, ValueError, OverflowError) as e:
            ap.error(str(e).strip('"'))
        validate(cfg, ap)
        from moec_jax.infra import checkpoint as ckpt
        for sub in ("adapt", "adapt_no_merge"):  # the rounds it will load, checked before any compile
            last = adapt.latest_round(Path(a.resume) / sub)
            if last is None:
                continue
            try:
                rs = ckpt.load_manifest(last).get("run_state", {})
            except ckpt.CheckpointError as e:
                ap.error(f"--resume {a.resume!r}: {e}")
            bc = last.parent / f"{last.name}.bc_store.npz"
            if rs.get("bc_slots") and not bc.exists():
                ap.error(f"--resume {a.resume!r}: round checkpoint {str(last)!r} lists BC samples but {str(bc)!r} "
                         "is missing; delete that round to resume from the one before")
        return cfg, True
    try:
        cfg = cfg_lib.preset(a.preset or "default")
        over = {k: v for k, v in (("tasks", tuple(a.tasks) if a.tasks else None), ("trials", a.trials),
                                  ("seed", a.seed), ("name", a.name)) if v is not None}
        cfg = dataclasses.replace(cfg, **over)
        cfg = cfg_lib.apply_overrides(cfg, a.set)
        # A run stores absolute checkpoint paths, so its directory works from any folder.
        cfg = dataclasses.replace(cfg, backbone=str(Path(cfg.backbone).absolute()),
                                  encoder_ckpt=str(Path(cfg.encoder_ckpt).absolute()))
    except (KeyError, ValueError, OverflowError) as e:
        ap.error(str(e).strip('"'))
    validate(cfg, ap)
    return cfg, False


def validate(cfg: cfg_lib.RunConfig, ap: argparse.ArgumentParser) -> None:
    """Checks that need the machine or the file system (devices, divisibility, checkpoints)."""
    if cfg.devices > jax.device_count():
        ap.error(f"devices={cfg.devices} but JAX sees {jax.device_count()} device(s); on CPU set "
                 f"XLA_FLAGS=--xla_force_host_platform_device_count={cfg.devices}")
    n = len(cfg.task_names()) * cfg.trials
    for what, k in (("tasks x trials", n), ("adapt.ppo_envs", cfg.adapt.ppo_envs)):
        if k % cfg.devices:
            ap.error(f"{what} = {k} cannot be split evenly over devices={cfg.devices}")
    if "llm" in (cfg.planner, cfg.adapt.judge):
        from moec_jax.infra.llm_client import LLMConfig
        try:
            LLMConfig.from_env()
        except (KeyError, ValueError) as e:
            ap.error(f"planner / adapt.judge = 'llm' needs an endpoint (MOEC_LLM_BASE_URL ...): {e}")
    sp = cfg.static_params()
    if cfg.agent == "moec":
        from moec_jax.infra import checkpoint as ckpt
        for f, kind in (("backbone", "backbone"), ("encoder_ckpt", "encoder")):
            p = Path(getattr(cfg, f))
            if not (p / ckpt.MANIFEST).exists():
                ap.error(f"{f}={str(p)!r}: no checkpoint there (no {ckpt.MANIFEST})")
            try:
                manifest = ckpt.load_manifest(p)
            except ckpt.CheckpointError as e:
                ap.error(f"{f}={str(p)!r}: {e}")
            got = manifest.get("config", {}).get("kind", "backbone")
            if got != kind:
                what = {"backbone": "base-controller (backbone)", "encoder": "context-encoder"}
                ap.error(f"{f}={str(p)!r} holds a {what.get(got, got)} checkpoint; {f} needs a {what[kind]} one")
            if kind == "backbone":
                sp = StaticEnvParams(**manifest["config"]["static_env_params"])
    try:
        checks.world_batch(n, bytes_per_world(sp))
        copies = min(cfg.eval_copies, max_batch(cfg))
        if copies > 1:
            checks.world_batch(n * copies, bytes_per_world(sp),
                               what=f"tasks x trials x {copies} batched variants (eval_copies={cfg.eval_copies})",
                               hint="use a smaller eval_copies, or fewer trials or tasks")
        checks.writable_dir(Path(cfg.out_root) / cfg.name, "out_root / name")
    except ValueError as e:
        ap.error(str(e))


def bytes_per_world(sp: StaticEnvParams) -> int:
    """A rough upper estimate of one world's memory in a run: the uint8 voxel grid dominates, and a
    controller episode holds about eight copies of it (state, C_fail, scan buffers, the reset)."""
    return 8 * int(np.prod(sp.shape))


def meta(cfg, wall: float, out: Path | None = None) -> dict:
    m = {"config": cfg.to_dict(), "wall_s": wall, "date": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": git_commit(),
         "machine": platform.platform(), "processor": cpu_model(), "cpu_kind": cpu_kind(),
         "cpus": os.cpu_count(), "backend": jax.default_backend(), "jax": jax.__version__,
         "compile_cache": jax.config.jax_compilation_cache_dir or None,
         "threefry": "unrolled" if prng.is_unrolled() else "rolled"}
    if out is not None and (out / RELOCATED).exists():
        m["relocated"] = json.loads((out / RELOCATED).read_text())
    return m


RELOCATED = "relocated.json"  # a resumed run's checkpoint paths that moved (relocate_shipped), kept across resumes


def record_relocation(out: Path, cfg) -> None:
    """Append to ``out/relocated.json`` every checkpoint path of the saved ``config.json`` that ``cfg`` (the
    resumed config) replaced: ``{"field", "from", "to", "commit"}``, so ``meta.relocated`` keeps the path the run
    was made with after ``config.json`` names the new one."""
    try:
        saved = json.loads((out / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return
    moved = [{"field": f, "from": saved.get(f), "to": getattr(cfg, f), "commit": git_commit()}
             for f in ("backbone", "encoder_ckpt") if saved.get(f) not in (None, getattr(cfg, f))]
    if moved:
        old = json.loads((out / RELOCATED).read_text()) if (out / RELOCATED).exists() else []
        write_json(out / RELOCATED, old + moved)


def run_random(cfg, out: Path, clock: RunClock | None = None) -> dict:
    from moec_jax.rl.rollout import evaluate_tasks
    t0 = time.time()
    horizon = max(task_lib.get_task(n).max_steps for n in cfg.task_names())
    with Progress(horizon, "random agent") as bar:
        res = evaluate_tasks(cfg.task_names(), cfg.trials, cfg.seed, cfg.static_params(), chunk=cfg.adapt.chunk,
                             progress=bar.update)
    res["meta"] = meta(cfg, time.time() - t0) | (clock.meta() if clock else {}) | {
        "note": "random agent (uniform over valid actions)"}
    write_json(out / "results.json", res)
    write_atomic(out / "report.md", report.random_report(res, cfg))
    return res


def build_pipeline(cfg: cfg_lib.RunConfig, n: int, cache: dict | None = None, log=print,
                   planner=None) -> adapt.Pipeline:
    """The compiled MoEC pieces for ``n`` worlds; ``cache`` (a dict the caller owns) shares them
    between runs in one process (tests), keyed by everything they depend on.  ``planner``: an
    ``LLMPlanner`` for the judge's replanning (None: the graph planner)."""
    from moec_jax.nets.pretrained import load_pretrained
    from moec_jax.nets.pretrained import load_encoder
    pc = cfg.pipeline_config()
    send_states = "llm_judge" in cfg.ablations or cfg.adapt.judge == "llm"  # the LLM judge reads the state text
    key = (cfg.backbone, cfg.encoder_ckpt, pc, n, cfg.devices, cfg.planner, send_states)
    if cache is not None and key in cache:
        pipe = cache[key]
        pipe.reset_attribution()
        return pipe
    policy, params = load_pretrained(cfg.backbone)
    enc_params, enc_cfg, _ = load_encoder(cfg.encoder_ckpt)
    from moec_jax.infra import sharding
    from moec_jax.control import judge as judge_lib
    pipe = adapt.Pipeline(policy, params, enc_params[cfg.encoder], enc_cfg, pc, n, log=log,
                          mesh=sharding.make_mesh(cfg.devices),
                          replan=judge_lib.llm_replanner(planner) if planner is not None else None,
                          send_states=send_states)
    if cache is not None:
        cache[key] = pipe
    return pipe


def run_adaptation(pipe, cfg, worlds, out: Path, *, consolidate: bool, monolithic: bool, label: str,
                   log=print, metrics=None, clock=None, pin_merge_free: bool = False) -> adapt.AdaptState:
    """Rounds ``0 .. adapt_rounds - 1``, resuming after the last checkpointed one in ``out``.
    pin_merge_free: keep the checkpoint after the last round before the first merge (``run_no_merge``
    starts there) besides the newest two."""
    mono = dict(pipe.base_params) if monolithic else None
    st = adapt.AdaptState(memory=pipe.empty_memory(), mono=mono)
    for junk in adapt.clean_partial_rounds(out):  # a kill during a checkpoint write leaves these
        log(f"[run] {label}: removed the unfinished checkpoint {junk}")
    last = adapt.latest_round(out)
    if last is not None:
        st = adapt.load_state(last, st, adapt.sample_template(pipe))
        log(f"[run] {label}: resumed after round {st.round} from {last}")
    if st.round >= cfg.adapt_rounds:
        return st
    horizon = int(max(cfg.step_limit_short, cfg.step_limit_long))
    with Progress((cfg.adapt_rounds - st.round) * horizon, f"{label}") as bar:
        while st.round < cfg.adapt_rounds:
            t0, steps0 = time.perf_counter(), st.env_steps
            st = adapt.adapt_round(pipe, st, worlds, cfg.seed, monolithic=monolithic, consolidate=consolidate,
                                   progress=lambda k: bar.update(k),
                                   bars=lambda desc, total, unit: Progress(total, f"{label} {desc}", unit=unit))
            adapt.save_round(out, st, keep=2, pin=adapt.merge_free_rounds(st.history) if pin_merge_free else None)
            if clock is not None:
                clock.tick()
            h = st.history[-1]
            if metrics is not None:
                log_round(metrics, h, st, (st.env_steps - steps0) / (time.perf_counter() - t0), label)
            log(f"\n[run] {label} round {h['round']}: success {h['success_rate']:.2f}, control failures "
                f"{h['control']}, trained {len(h['trained'])}, inserted {len(h['inserted'])}, merges "
                f"{len(h['merges'])}, experts {h['experts']}, env steps {h['env_steps']}")
    return st


def run_no_merge(pipe, cfg, worlds, main: adapt.AdaptState, out: Path, *, monolithic: bool, log=print,
                 metrics=None, clock=None) -> adapt.AdaptState:
    """Fig. 6's arm without consolidation, sharing the rounds of the main adaptation (``main``, checkpointed
    in ``out / "adapt"``) that came before its first merge.  Until a pass merges something, the two arms are
    one adaptation: a pass without a merge leaves the memory as it was, and every round draws its keys from
    the seed and the round alone.  So the arm continues from the main arm's checkpoint after its last
    merge-free round (kept by ``run_adaptation(pin_merge_free=True)``) with that prefix's count curve as a run
    without consolidation records it (``growth_curve``), and when nothing merged at all it is the main
    adaptation with that curve, and nothing more runs.  monolithic: whether the main arm carries the full
    fine-tuning baseline (the checkpoint's layout).  Resumes its own ``out / "adapt_no_merge"`` as before."""
    own = out / "adapt_no_merge"
    label = "adapt (no merging)"
    f = adapt.merge_free_rounds(main.history)
    if adapt.latest_round(own) is None and f >= cfg.adapt_rounds:
        log(f"[run] {label}: no merge in the main adaptation's {f} rounds, so it is this arm's adaptation too")
        return dataclasses.replace(main, mono=None, count_curve=adapt.growth_curve(main.history))
    src = adapt.round_path(out / "adapt", f)
    if adapt.latest_round(own) is None and f > 0 and (src / ckpt_lib.MANIFEST).exists():
        template = adapt.AdaptState(memory=pipe.empty_memory(), mono=dict(pipe.base_params) if monolithic else None)
        st = adapt.load_state(src, template, adapt.sample_template(pipe))
        st = dataclasses.replace(st, mono=None, count_curve=adapt.growth_curve(st.history))
        adapt.save_round(own, st)
        log(f"[run] {label}: rounds 0-{f - 1} are the main adaptation's (no merge before round {f}); "
            f"continuing from {src}")
    return run_adaptation(pipe, cfg, worlds, own, consolidate=False, monolithic=False, label=label, log=log,
                          metrics=metrics, clock=clock)


def log_round(metrics, h: dict, st, sps: float, label: str) -> None:
    """Scalars of one adaptation round (host-side, between jitted calls), at step = env steps."""
    prefix = "adapt" if label == "adapt" else "adapt_no_merge"
    metrics.scalars(st.env_steps, {"success": h["success_rate"], "return": h["mean_return"],
                                   "expert_episode_success": h["expert_episode_success"] or 0.0,
                                   "trained": len(h["trained"]), "inserted": len(h["inserted"]),
                                   "merges": len(h["merges"])}, prefix=prefix)
    metrics.scalars(st.env_steps, {"memory/experts": h["experts"], "judge/planning": h["planning"],
                                   "judge/control": h["control"], "sps": sps}, prefix="" if label == "adapt" else prefix)
    for j, t in enumerate(h["trained"]):  # one tag per expert: they are logged at the same step
        tag = f"r{h['round']}_{j}_" + t["subgoal"].replace(" ", "_")
        metrics.scalars(st.env_steps, {k: v for k, v in t["ppo"].items() if k != "curve"}, prefix=f"{prefix}/ppo/{tag}")
        curve = t["ppo"].get("curve") or {}
        for u in range(len(curve.get("success_rate", []))):  # its learning curve, step = PPO update
            metrics.scalars(u + 1, {k: v[u] for k, v in curve.items()}, prefix=f"{prefix}/ppo_curve/{tag}")
    if h.get("mono"):
        metrics.scalars(st.env_steps, {k: v for k, v in h["mono"].items() if k != "curve"}, prefix=f"{prefix}/mono")


def variants(cfg, st: adapt.AdaptState | None = None) -> list[tuple[str, dict]]:
    """(name, how) of every evaluation the run config asks for, in report order (``adapt.variants``)."""
    return adapt.variants(cfg.protocols, cfg.baselines, cfg.ablations, cfg.route_gammas)


def max_batch(cfg) -> int:
    """The most variants one batched evaluation episode can hold: the maskable variants of one protocol."""
    return adapt.max_batch(variants(cfg), cfg.protocols)


class FirstExpertCopies:
    """``adapt.SubgoalFrom`` readers of a batched evaluation episode's copies: the MoEC copy's (finds the
    starts) and the base copy's (follows them).  Each chunk feeds MoEC's rows first; the copies play in
    lockstep, so a start is known before the base's rows of its step are read.  Without a MoEC copy in the
    batch, the base copy follows ``starts`` (MoEC's, from its saved evaluation)."""

    def __init__(self, moec: int | None, base: int | None, n: int, starts=None):
        self.n, self.subs, self.moec = n, {}, None
        if moec is not None:
            self.moec = self.subs[moec] = adapt.SubgoalFrom(n)
        if base is not None:
            self.subs[base] = adapt.SubgoalFrom(n, starts if moec is None else (np.full(n, -1), np.full(n, -1)))
        self.order = ([] if moec is None else [moec]) + ([] if base is None else [base])

    def feed(self, trace: dict) -> None:
        for v in self.order:
            sub = self.subs[v]
            if self.moec is not None and sub is not self.moec:
                sub.add_starts(self.moec.t0, self.moec.p0)
            sub.feed({k: np.asarray(trace[k])[:, v * self.n:(v + 1) * self.n] for k in adapt.SubgoalFrom.KEYS})


def first_expert_copies(hows: list[dict], n: int, starts=None) -> FirstExpertCopies | None:
    """The first-expert readers of a batch of maskable variants (``starts``: MoEC's of this protocol, where
    its evaluation is already done), or None when there is nothing to read."""
    moec = next((i for i, h in enumerate(hows) if adapt.is_plain(h, "all")), None)
    base = next((i for i, h in enumerate(hows) if adapt.is_plain(h, "empty")), None)
    if moec is None and (base is None or starts is None):
        return None
    return FirstExpertCopies(moec, base, n, starts)


def run_worlds(cfg, plan_fn=None, contexts=None) -> adapt.Worlds:
    """The run's worlds: its tasks and trials at its step limits, in ``contexts`` (default ``cfg.contexts``: the
    adaptation's and the ``held_out`` / ``rerun`` evaluations'; empty, each task's own world)."""
    contexts = cfg.contexts if contexts is None else contexts
    return adapt.make_worlds(cfg.task_names(), cfg.trials, cfg.step_limit_short, cfg.step_limit_long, plan_fn=plan_fn,
                             contexts=contexts or None)


def protocol_worlds(cfg, worlds, plan_fn=None) -> dict:
    """protocol -> its evaluation worlds: the run's own (``held_out``, ``rerun``: the adaptation's tasks and
    contexts) and, for ``source``, the same tasks and trials in ``cfg.source_contexts`` (the same count of
    worlds, so one compiled pipeline plays every protocol)."""
    out = {p: worlds for p in cfg.protocols if p != "source"}
    if "source" in cfg.protocols:
        out["source"] = run_worlds(cfg, plan_fn, contexts=cfg.source_contexts)
    return out


def run_evaluations(pipe, cfg, worlds, st, out: Path, log=print, metrics=None, clock=None,
                    no_merge: adapt.AdaptState | None = None, pipe_for=None, worlds_of: dict | None = None) -> dict:
    """Every variant of ``variants``, resuming from the ``evals/*.json`` already written.  Variants that
    differ only in their memory mask and share a protocol run as copies of one episode, up to
    ``cfg.eval_copies`` at a time (``adapt.evaluate_variants``: each plays its separate evaluation's episode).
    A variant with the live slots and protocol of an earlier one (``same_episodes``) gets that evaluation's
    result, marked ``same_episode_as``, with ``wall_s`` 0 and without its first-expert records.
    no_merge: the adaptation without merging (``run_no_merge``), whose memory the ``moec_no_merge`` variants
    play; where the main adaptation merged nothing it is the main memory, so they copy MoEC's evaluation.
    pipe_for: routing overrides (``routing_of``) -> the pipeline of ``cfg.with_routing(**overrides)`` (the
    ``route_radius`` and ``eq18_routing`` variants; routing is compiled in, so each is its own pipeline).
    worlds_of: protocol -> its worlds (``protocol_worlds``; None: ``worlds`` for every protocol).
    With ``cfg.ablation_episodes="shared"`` an ablation variant that would play episodes of its own is left out
    of the result (``deferred``: the names of ``variants`` it lacks): the no-merge arm's too when the main
    adaptation merged (whether or not ``no_merge`` is given); when nothing merged it is MoEC's, copied."""
    import jax.numpy as jnp
    from moec_jax.control import controller as C, judge as judge_lib
    from moec_jax.infra.llm_client import LLMConfig
    evals = {}
    # MoEC's plain evaluation of each protocol first: the base's follows its first experts (first_expert).
    todo = sorted(variants(cfg, st), key=lambda nh: not adapt.is_plain(nh[1], "all"))
    starts = {}  # protocol -> MoEC's first-expert starts (t0, p0) per world
    horizon = int(max(cfg.step_limit_short, cfg.step_limit_long))
    path = lambda name: out / "evals" / f"{name}.json"  # noqa: E731
    proto = lambda how: adapt.protocol_of(how, cfg.protocol)  # noqa: E731
    worlds_of = worlds_of or {}
    world_set = lambda how: worlds_of.get(proto(how), worlds)  # noqa: E731
    same_as = adapt.same_episodes(todo, st.memory, cfg.seed, proto)
    merged = adapt.merge_free_rounds(st.history) < len(st.history)
    # an ablation that needs episodes of its own waits for an addition (--set ablation_episodes=all)
    own_episodes = lambda name: cfg.ablation_episodes == "shared" and not adapt.is_main(name)  # noqa: E731
    for name, how in todo:
        if how["memory"] == "no_merge":
            if no_merge is None and not own_episodes(name):
                raise ValueError(f"evaluation {name} needs the adaptation without merging (run_no_merge)")
            if not merged:  # nothing merged: the two arms are one adaptation, one memory
                same_as[name] = "moec" if proto(how) == cfg.protocol else f"moec@{proto(how)}"

    def record(name, res, wall):
        res["wall_s"] = wall
        evals[name] = res
        write_json(path(name), res)
        if clock is not None:
            clock.tick()
        if metrics is not None:
            metrics.scalars(st.env_steps, {"success": sum(t["success_rate"] for t in res["tasks"].values())
                                           / len(res["tasks"]), "wall_s": wall}, prefix=f"eval/{name}")

    with Progress(len(todo) * horizon, "evaluate") as bar:
        for i, (name, how) in enumerate(todo):
            if name in evals:
                continue
            if path(name).exists():
                evals[name] = json.loads(path(name).read_text())
                for k, v in adapt.routing_of(how).items():
                    # (files of b79359a and before do not record gamma_route: their name is their gamma, two decimals)
                    if evals[name].get(k, v) != v:
                        raise ValueError(f"{path(name)} was evaluated with {k}={evals[name].get(k)!r}, not {v!r}; "
                                         "delete it to re-play")
                fx = evals[name].get("first_expert")
                if adapt.is_plain(how, "all") and fx is not None:
                    starts[proto(how)] = (np.asarray(fx["t0"]), np.asarray(fx["p0"]))
                elif adapt.is_plain(how, "all"):
                    log(f"[run] {name}: loaded without first_expert records (made before them), so the base "
                        "evaluation is not paired with its first experts; python -m experiments.analysis.expert_attribution does it")
                bar.update(horizon)
                continue
            if name in same_as and same_as[name] in evals and "skipped" not in evals[same_as[name]]:
                # The same live slots under the same protocol: the same episode, world for world (the
                # frozen memory's routing reads only live slots), so its result is copied, not re-played.
                src = same_as[name]
                res = {k: v for k, v in evals[src].items() if k not in ("first_expert", "batch", "wall_s")}
                record(name, res | {"same_episode_as": src}, 0.0)
                bar.update(horizon)
                continue
            if own_episodes(name):
                log(f"[run] {name}: deferred, it needs episodes of its own (ablation_episodes=shared)")
                bar.update(horizon)
                continue
            if cfg.eval_copies > 1 and adapt.is_maskable(how):
                batch = [(n2, h2) for n2, h2 in todo[i:] if n2 not in evals and not path(n2).exists()
                         and n2 not in same_as and not own_episodes(n2) and adapt.is_maskable(h2)
                         and proto(h2) == proto(how)][:cfg.eval_copies]
                if len(batch) > 1:
                    t0 = time.time()
                    names = [n2 for n2, _ in batch]
                    masks = np.stack([adapt.variant_mask(h2, st.memory, cfg.seed) for _, h2 in batch])
                    subs = first_expert_copies([h2 for _, h2 in batch], worlds.n, starts.get(proto(how)))
                    results = adapt.evaluate_variants(pipe, world_set(how), cfg.trials, st.memory, masks, cfg.seed, names,
                                                      progress=lambda k, v=len(batch): bar.update(k * v),
                                                      key=adapt.protocol_key(proto(how), cfg.seed),
                                                      on_trace=None if subs is None else subs.feed)
                    wall = time.time() - t0
                    for v, (n2, res) in enumerate(zip(names, results)):  # the batch's wall time, shared evenly
                        if subs is not None and v in subs.subs:
                            subs.subs[v].finish(res["world_success"])
                            res["first_expert"] = first_expert.record(subs.subs[v])
                        res["batch"] = {"variants": names, "wall_s": wall}
                        record(n2, res, wall / len(batch))
                    if subs is not None and subs.moec is not None:
                        starts[proto(how)] = (subs.moec.t0, subs.moec.p0)
                    continue
            memory, cp = st.memory, pipe.cp
            if how["memory"] == "empty":
                memory = pipe.empty_memory()
            elif how["memory"] == "no_merge":
                memory = no_merge.memory
            elif how["memory"] in ("groups", "fraction"):
                memory = adapt.restrict_memory(memory, adapt.variant_mask(how, memory, cfg.seed))
            if how.get("params") == "mono":
                cp = C.ControllerParams(backbone=st.mono["backbone"], base_head=st.mono["head"], encoder=pipe.cp.encoder)
            judge = None
            if how.get("judge") == "llm":
                try:
                    judge = judge_lib.make_judge("llm", config=LLMConfig.from_env())
                except (ValueError, KeyError) as e:
                    log(f"[run] {name}: skipped, no LLM endpoint configured ({e})")
                    evals[name] = {"skipped": f"no LLM endpoint configured: {e}"}
                    write_json(path(name), evals[name])
                    bar.update(horizon)
                    continue
            t0 = time.time()
            w, p = world_set(how), pipe
            if adapt.routing_of(how):
                if pipe_for is None:
                    raise ValueError(f"evaluation {name} needs a pipeline for its routing (pipe_for)")
                p = pipe_for(adapt.routing_of(how))
                t0 = time.time()  # its evaluation's time, not its pipeline's build
            if how.get("plans") == "errors":  # the same tasks and seeds, plans corrupted on purpose
                plan_fn = adapt.injected_plans(cfg.plan_errors)
                w = run_worlds(cfg, plan_fn)
            # Each world's first expert (MoEC) and the base's episode of it from the same step (first_expert).
            sub = None
            if adapt.is_plain(how, "all"):
                sub = adapt.SubgoalFrom(w.n)
            elif adapt.is_plain(how, "empty") and proto(how) in starts:
                sub = adapt.SubgoalFrom(w.n, starts[proto(how)])
            res = adapt.evaluate_frozen(p, w, cfg.trials, memory, cfg.seed, cp=cp, judge=judge,
                                        progress=lambda k: bar.update(k), desc=name,
                                        key=adapt.protocol_key(proto(how), cfg.seed),
                                        on_trace=None if sub is None else sub.feed)
            if sub is not None:
                sub.finish(res["world_success"])
                res["first_expert"] = first_expert.record(sub)
                if sub.discover:
                    starts[proto(how)] = (sub.t0, sub.p0)
            if how.get("plans") == "errors":
                res["injected"] = [[e.kind for e in errs] for _, errs in plan_fn.injector.history]
            res["experts_live"] = int(jnp.sum(memory.valid))
            res.update(adapt.routing_of(how))
            record(name, res, time.time() - t0)
    return evals


def run_studies(cfg, out: Path, log=print) -> dict:
    """The monolithic-control studies of :mod:`experiments.studies` (Table 3, Fig. 5, Fig. 1) on the
    shipped base controller; each writes ``studies/<study>.json`` and a PNG, and is skipped on
    resume when its JSON exists."""
    if not cfg.studies:
        return {}
    from experiments import studies
    from moec_jax.nets.pretrained import load_pretrained
    policy, params = load_pretrained(cfg.backbone)
    scfg = dataclasses.replace(cfg.study, seed=cfg.seed)
    d = out / "studies"
    fns = {"sequential": (studies.sequential_finetune, "sequential.json"),
           "head_vs_full": (studies.head_vs_full, "head_vs_full.json"),
           "spread": (studies.outcome_spread, "spread.json")}
    done = {}
    for name in cfg.studies:
        fn, fname = fns[name]
        path = d / fname
        if not path.exists():
            log(f"[run] study {name}")
            res = fn(policy, params, policy.sp, scfg, adapt.stream_key(cfg.seed, 10 + len(done)), out_dir=d)
            if not path.exists():
                write_json(path, json_safe(res))
        done[name] = json.loads(path.read_text())
    return done


def run_moec(cfg, out: Path, cache=None, log=print, clock: RunClock | None = None) -> dict:
    t0 = time.time()
    llm = None
    if cfg.planner == "llm":
        from moec_jax.infra.llm_client import ChatClient, LLMConfig
        from moec_jax.scripted.plan_errors import LLMPlanner
        llm = LLMPlanner(ChatClient(LLMConfig.from_env()))
    plan_fn = adapt.llm_plans(llm) if llm is not None else None
    worlds = run_worlds(cfg, plan_fn)
    pipe = build_pipeline(cfg, worlds.n, cache, log=log, planner=llm)
    from moec_jax.infra.metrics import MetricsLogger
    with MetricsLogger(cfg.log_dir or out / "logs") as metrics:
        st = run_adaptation(pipe, cfg, worlds, out / "adapt", consolidate=cfg.adapt.consolidate,
                            monolithic="full_ft" in cfg.baselines, label="adapt", log=log, metrics=metrics, clock=clock,
                            pin_merge_free="no_merge" in cfg.ablations)
        no_merge = None
        if "no_merge" in cfg.ablations and cfg.ablation_episodes == "shared" and adapt.merge_free_rounds(st.history) < len(st.history):
            log("[run] adapt (no merging): deferred, the main adaptation merged, so the arm needs rounds of its own "
                "(ablation_episodes=shared)")
        elif "no_merge" in cfg.ablations:
            no_merge = run_no_merge(pipe, cfg, worlds, st, out, monolithic="full_ft" in cfg.baselines, log=log,
                                    metrics=metrics, clock=clock)
        pipe_for = lambda r: build_pipeline(cfg.with_routing(**r), worlds.n, cache, log=log, planner=llm)  # noqa: E731
        evals = run_evaluations(pipe, cfg, worlds, st, out, log=log, metrics=metrics, clock=clock, no_merge=no_merge,
                                pipe_for=pipe_for, worlds_of=protocol_worlds(cfg, worlds, plan_fn))
    studies = run_studies(cfg, out, log=log)
    results = {
        "summary": report.summary(evals, {"rounds": json_safe(st.history)}, protocol=cfg.protocol),
        "summaries": {p: report.summary(report.protocol_evals(evals, p, cfg.protocol), {"rounds": json_safe(st.history)},
                                        protocol=p) for p in cfg.protocols},
        "evaluations": evals,
        "adaptation": {"rounds": json_safe(st.history), "count_curve": st.count_curve,
                       "count_curve_no_merge": no_merge.count_curve if no_merge else None,
                       "env_steps": st.env_steps, "attribution": st.attribution,
                       "memory": adapt.memory_summary(st.memory)},
        "studies": studies,
        # the variants an addition (--resume RUN --set ablation_episodes=all) would still play
        "deferred": [n for n, _ in variants(cfg, st) if n not in evals],
        "meta": meta(cfg, time.time() - t0, out) | (clock.meta() if clock else {}) | {
            "protocol": ("adaptation rollouts (seed stream 1) are never evaluated; evaluation (seed stream 2) "
                         "runs with frozen memory and no learning") if cfg.protocol == "held_out" else
                        ("rerun (Sec. 4.1): the worlds of adaptation round 0 (seed stream 1) reset and re-run with "
                         "frozen memory and no learning")},
    }
    write_json(out / "results.json", json_safe(results))
    write_atomic(out / "report.md", report.moec_report(results, cfg, out))
    return results


# JAX's monitoring events -> the names RunClock records them under.  The backend compile event covers a
# compile-cache load too (it wraps ``compile_or_get_cached``), so ``compile_s`` is all the time XLA
# spent producing executables; ``cache_load_s`` and ``cache_saved_s`` tell how much of it the cache answered.
COMPILE_EVENTS = {"/jax/core/compile/backend_compile_duration": "compile_s",
                  "/jax/core/compile/jaxpr_trace_duration": "trace_s",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
                  "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s",
                  "/jax/compilation_cache/compile_time_saved_sec": "cache_saved_s"}
COMPILE_COUNTS = {"/jax/core/compile/backend_compile_duration": "compiles",
                  "/jax/compilation_cache/cache_hits": "cache_hits"}


def compile_totals(parts: list[dict]) -> dict:
    """The sum of ``parts`` (``RunClock`` compile records, one per process) field by field."""
    keys = [*COMPILE_EVENTS.values(), *COMPILE_COUNTS.values()]
    return {k: sum(p.get(k, 0) for p in parts) for k in keys}


class RunClock:
    """Wall time of a run over all its processes: ``out/wall.json`` holds one entry per process (a
    killed one keeps the time up to its last finished round or evaluation); ``meta()`` sums them.

    A process that resumes a finished run to add to it (``--resume RUN --set ablation_episodes=all``:
    ``addition`` names it, ``addition_name``) keeps its time apart, under ``additions[addition]`` in
    ``wall.json`` and ``meta()["additions"]``, with its commit and date: ``meta()["wall_s"]`` stays the time of
    the run that made the results first (issue #46's headline protocol), and ``headline`` (that run's
    ``meta`` fields: commit, date, machine) is returned in place of this process's.

    It also listens to JAX's compile events (``jax.monitoring``) while it is open, so a run can tell
    its compile time from its run time and see what the persistent compile cache saved
    (``meta()["compile"]``).  ``close()`` removes the listeners; ``main`` closes it when the run ends."""

    HEADLINE_META = ("commit", "date", "machine", "processor", "cpu_kind", "cpus", "backend", "jax")

    def __init__(self, out: Path, addition: str | None = None, headline: dict | None = None):
        self.path, self.t0, self.addition = out / "wall.json", time.time(), addition
        self.headline = {k: headline[k] for k in self.HEADLINE_META if k in (headline or {})}
        try:
            saved = json.loads(self.path.read_text())
            self.before = [float(x) for x in saved["processes"]]
            self.compile_before = [dict(c) for c in saved.get("compile", [])]
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            saved, self.before, self.compile_before = {}, [], []
        try:
            self.additions = {str(k): dict(v) for k, v in saved.get("additions", {}).items()}
        except (ValueError, TypeError, AttributeError):
            self.additions = {}
        if addition is not None and "wall_s_processes" in (headline or {}):
            # the finished run's own time is what its results.json says (wall.json's last tick may be older)
            self.before = [float(x) for x in headline["wall_s_processes"]]
            self.compile_before = [dict(c) for c in headline.get("compile_processes", [])]
        if addition is not None:
            rec = self.additions.setdefault(addition, {"processes": [], "compile": [], "commits": [], "dates": []})
            rec["commits"] = [*rec.get("commits", []), git_commit()]
            rec["dates"] = [*rec.get("dates", []), time.strftime("%Y-%m-%d %H:%M:%S")]
        self.compile = dict.fromkeys([*COMPILE_EVENTS.values(), *COMPILE_COUNTS.values()], 0)
        self.tick()  # first: if wall.json cannot be written, no listener is left behind
        jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        jax.monitoring.register_event_listener(self._on_event)

    def _on_duration(self, event: str, secs: float, **_) -> None:
        if event in COMPILE_EVENTS:
            self.compile[COMPILE_EVENTS[event]] += float(secs)
        if event in COMPILE_COUNTS:
            self.compile[COMPILE_COUNTS[event]] += 1

    def _on_event(self, event: str, **_) -> None:
        if event in COMPILE_COUNTS:
            self.compile[COMPILE_COUNTS[event]] += 1

    def close(self) -> None:
        jax.monitoring.unregister_event_duration_listener(self._on_duration)
        jax.monitoring.unregister_event_listener(self._on_event)

    def own(self) -> float:
        return time.time() - self.t0

    def _records(self) -> tuple[list[float], list[dict], dict]:
        """(headline processes, their compile records, additions) with this process's time where it belongs."""
        now, comp = self.own(), dict(self.compile)
        if self.addition is None:
            return self.before + [now], self.compile_before + [comp], self.additions
        adds = dict(self.additions)
        rec = adds[self.addition]
        adds[self.addition] = {**rec, "processes": rec["processes"] + [now], "compile": rec["compile"] + [comp]}
        return self.before, self.compile_before, adds

    def tick(self) -> None:
        self._write(*self._records())

    def _write(self, procs, comp, adds) -> None:
        write_json(self.path, {"processes": procs, "compile": comp, **({"additions": adds} if adds else {})})

    def processes(self) -> list[float]:
        return self._records()[0]

    def meta(self) -> dict:
        """``wall_s`` (all processes of the run itself) and ``wall_s_processes`` from one reading of the clock,
        ``compile`` (summed over the processes that recorded it) with ``compile_processes``, and
        ``additions``: per addition its ``wall_s``, ``wall_s_processes``, ``compile``, ``commits`` and ``dates``."""
        procs, comp, adds = self._records()
        self._write(procs, comp, adds)  # the same reading in wall.json, so an addition finds the wall_s results.json has
        out = {"wall_s": sum(procs), "wall_s_processes": procs, "compile": compile_totals(comp),
               "compile_processes": comp}
        if adds:
            out["additions"] = {k: {"wall_s": sum(v["processes"]), "wall_s_processes": v["processes"],
                                    "compile": compile_totals(v["compile"]), "commits": v.get("commits", []),
                                    "dates": v.get("dates", [])} for k, v in adds.items()}
        return self.headline | out


def addition_name(out: Path, cfg) -> str | None:
    """What a resumed process adds to a finished run (``out/results.json`` exists): the ``RESUME_KEYS`` its
    config changes from the one the results were made with, as ``key=value`` (``ablation_episodes=all``), or
    ``"resume"`` when it changes none; None when the run has not finished (the process continues it)."""
    try:
        done = json.loads((out / "results.json").read_text())["meta"]
        old = cfg_lib.normalised(done["config"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    new = json.loads(json.dumps(cfg.to_dict()))

    def get(d, key):
        for part in key.split("."):
            d = d.get(part) if isinstance(d, dict) else None
        return d

    fmt = lambda v: ",".join(map(str, v)) if isinstance(v, list) else str(v)  # noqa: E731
    changed = [f"{k}={fmt(get(new, k))}" for k in RESUME_KEYS if get(old, k) != get(new, k)]
    return " ".join(changed) or "resume"


def has_finished_work(out: Path) -> bool:
    """Whether a run directory holds anything a rerun would lose: results, an evaluation, a round."""
    return ((out / "results.json").exists() or any((out / "evals").glob("*.json"))
            or adapt.latest_round(out / "adapt") is not None or adapt.latest_round(out / "adapt_no_merge") is not None)


def main(argv=None, cache: dict | None = None) -> int:
    cfg, resuming = parse(argv)
    prng.unroll_threefry_on_cpu()  # the same random bits, no loop per random call on the CPU (moec_jax.infra.prng)
    out = Path(cfg.out_root) / cfg.name
    if not resuming and (out / "config.json").exists():
        try:
            saved = cfg_lib.normalised(json.loads((out / "config.json").read_text()))
        except (json.JSONDecodeError, ValueError, TypeError):
            saved = None
        if saved != json.loads(json.dumps(cfg.to_dict())):
            if has_finished_work(out):
                print(f"run.py: error: {out} holds a run with another configuration: use --resume {out}, "
                      "another --name, or delete it", file=sys.stderr)
                return 2
            print(f"[run] {out} holds no finished work (a run that stopped before its first round); "
                  "starting it again with this configuration", file=sys.stderr)
            (out / "wall.json").unlink(missing_ok=True)  # the abandoned attempt's time is not this run's
        else:
            print(f"[run] {out} already holds this configuration: finished rounds and evaluations are reused",
                  file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    if resuming:
        record_relocation(out, cfg)
    write_json(out / "config.json", cfg.to_dict())
    print(f"[run] {cfg.name}: agent={cfg.agent}, {len(cfg.task_names())} tasks x {cfg.trials} trials, "
          f"seed {cfg.seed} -> {out}", file=sys.stderr)
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    # a finished run (results.json) run again, resumed or not, is timed apart from it; the random agent replays all
    addition = addition_name(out, cfg) if cfg.agent != "random" else None
    headline = None
    if addition is not None:
        headline = json.loads((out / "results.json").read_text())["meta"]
        print(f"[run] {out} is finished: this process is an addition ({addition}); its time is recorded under "
              "meta.additions, apart from the run's own", file=sys.stderr)
    clock = RunClock(out, addition=addition, headline=headline)
    try:
        res = run_random(cfg, out, clock) if cfg.agent == "random" else run_moec(cfg, out, cache, log=log, clock=clock)
    finally:
        clock.close()
    print((out / "report.md").read_text())
    return 0 if res else 1


if __name__ == "__main__":
    sys.exit(main())
