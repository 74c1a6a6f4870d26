"""The ``route_radius`` ablation (Sec. 3.2's fallback threshold gamma) pooled over adaptation seeds.

``python -m experiments.analysis.route_radius RUN_DIR [RUN_DIR ...] --out DIR [--confirm SEED ...]``

Each ``RUN_DIR`` is a finished ``experiments.run`` directory (read from its ``config.json`` and ``evals/*.json``,
so a run committed without its large results.json pools too) that evaluated ``--set ablations=route_radius``
(one ``moec_route_<gamma>`` evaluation per value of ``route_gammas``, on the headline protocol's worlds), one
run per seed, all with the same configuration but ``seed`` and ``name``.  For MoEC (the runs' own gamma) and
every gamma: mean success over the seeds; against the base controller and against MoEC on the pooled worlds,
wins, losses, the exact McNemar p and a bootstrap 95 % interval of the difference over worlds; the per-seed
differences and a Student-t interval over seeds (a seed's worlds share its adapted memory); and the share of
steps the experts acted.  Where every run also evaluated ``--set ablations=eq18_routing`` (``moec_eq18``, App.
A.1's Eq. 18 routing at the runs' own gamma), it is one more row.

``--confirm``: the seeds held back for a confirmation.  gamma* is then chosen on the other seeds among
``--candidates`` (default: every evaluated gamma but the runs' own; the largest pooled difference against the
base; ties: the smaller gamma) and tested on the confirmation seeds against MoEC
(the primary test of ``benchmarks/results/runs/updates_32_d88559a/route_radius/PREREGISTRATION.md``) and
against the base.  Writes ``DIR/results.json`` and ``DIR/report.md``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments import report, stats
from experiments.pooling import SAME_EXCEPT, normalised_config, paired, per_task, save, world_tasks
from moec_jax.adapt.variants import route_variant
from moec_jax.infra import checks


# What a resume may add to a finished run without changing its adaptation (experiments.run.RESUME_KEYS' evaluations).
ADDED_ON_RESUME = ("ablations", "studies", "route_gammas")


def load(run_dir: Path) -> tuple[dict, dict]:
    """(config.json, {"evaluations": every ``evals/<variant>.json``}) of a run: the files each evaluation writes,
    so a run committed without its (large) results.json pools too.  A clear error when either is missing."""
    try:
        cfg = json.loads((run_dir / "config.json").read_text())
        files = sorted((run_dir / "evals").glob("*.json"))
        evals = {f.stem: json.loads(f.read_text()) for f in files}
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{str(run_dir)!r} is not a finished run directory ({e})") from e
    for need in ("base", "moec"):
        if need not in evals:
            raise ValueError(f"{str(run_dir)!r} is not a finished run directory (no evals/{need}.json)")
    return cfg, {"evaluations": evals}


def _runs_by_seed(runs: list[tuple[dict, dict]]) -> dict[int, tuple[dict, dict]]:
    """The runs keyed by seed; refuses a repeated seed, differing configurations and runs without the ablation."""
    out, ref = {}, None
    for cfg, res in runs:
        seed, name = cfg.get("seed"), cfg.get("name")
        if not isinstance(seed, int) or seed in out:
            raise ValueError(f"run {name!r}: seed {seed!r} is missing or given twice; give one run per seed")
        if not report.route_variants(res.get("evaluations", {})):
            raise ValueError(f"run {name!r} has no moec_route_* evaluation: resume it with "
                             "--set ablations=route_radius")
        norm = {k: v for k, v in normalised_config(cfg).items() if k not in SAME_EXCEPT + ADDED_ON_RESUME}
        if ref is None:
            ref = (name, norm)
        elif norm != ref[1]:
            diff = sorted(k for k in set(norm) | set(ref[1]) if norm.get(k) != ref[1].get(k))
            raise ValueError(f"runs {ref[0]!r} and {name!r} differ in {', '.join(diff)}; pool runs of one configuration")
        out[seed] = (cfg, res)
    return out


def _gamma(cfg: dict) -> float:
    """The fallback threshold a run adapted with (``adapt.moec.gamma_route``, its default where unsaved)."""
    return float(normalised_config(cfg)["adapt"]["moec"]["gamma_route"])


def _compare(evals_by_seed: dict[int, dict], name: str, ref: str) -> dict:
    """``name`` against ``ref`` over the pooled worlds of the seeds, with per-seed differences."""
    a, b, per = [], [], []
    for ev in evals_by_seed.values():
        x, y = ev[name]["world_success"], ev[ref]["world_success"]
        a += list(x)
        b += list(y)
        per.append(float(100 * (np.mean(x) - np.mean(y))))
    c = paired(a, b, per)  # experiments.pooling's comparison; its world-level difference in points here
    return {**c, "diff": 100 * c["diff"], "diff_ci95": [100 * x for x in c["diff_ci95"]]}


def pool(runs: dict[int, tuple[dict, dict]]) -> dict:
    """Every gamma of the runs (those all of them evaluated) against the base and MoEC, pooled over seeds."""
    seeds = sorted(runs)
    evals = {s: runs[s][1]["evaluations"] for s in seeds}
    gammas = sorted(set.intersection(*[{g for g, _ in report.route_variants(ev)} for ev in evals.values()]))
    if not gammas:
        raise ValueError("the runs share no moec_route_* gamma: resume them with the same --set route_gammas=...")
    own = sorted({_gamma(runs[s][0]) for s in seeds})
    rows = []
    extra = [(own[0], "moec_eq18")] if all("moec_eq18" in ev for ev in evals.values()) else []  # App. A.1's routing
    for g, name in [(own[0], "moec")] + [(g, route_variant(g)) for g in gammas] + extra:
        shares = [report.expert_share(ev[name]) for ev in evals.values()]
        rows.append({"variant": name, "gamma_route": g, "seeds": seeds,
                     "success": float(100 * np.mean([np.mean(ev[name]["world_success"]) for ev in evals.values()])),
                     "expert_steps": int(sum(e for e, _ in shares)), "steps": int(sum(t for _, t in shares)),
                     "died": int(sum(sum(d is not None for d in ev[name].get("world_death", [])) for ev in evals.values())),
                     "vs_base": _compare(evals, name, "base"),
                     "vs_moec": None if name == "moec" else _compare(evals, name, "moec")})
    base = float(100 * np.mean([np.mean(ev["base"]["world_success"]) for ev in evals.values()]))
    # Per task (descriptive, one McNemar per task, uncorrected): each variant against the base.
    names = [world_tasks(runs[s][0], evals[s]["base"]) for s in seeds]
    tasks = None
    if all(n is not None for n in names):
        flat = [t for n in names for t in n]
        tasks = {r["variant"]: per_task(flat, [x for ev in evals.values() for x in ev[r["variant"]]["world_success"]],
                                        [x for ev in evals.values() for x in ev["base"]["world_success"]]) for r in rows}
    per_seed = {str(s): {"base": float(100 * np.mean(evals[s]["base"]["world_success"])),
                         **{r["variant"]: float(100 * np.mean(evals[s][r["variant"]]["world_success"])) for r in rows}}
                for s in seeds}
    return {"seeds": seeds, "gamma_route_adapted": own, "protocol": normalised_config(runs[seeds[0]][0])["protocols"][0],
            "base": base, "rows": rows, "tasks": tasks, "per_seed": per_seed}


def select_and_confirm(runs: dict[int, tuple[dict, dict]], confirm: list[int],
                       candidates: list[float] | None = None) -> dict:
    """gamma* among ``candidates`` (None: every evaluated gamma but the runs' own) on the seeds not in ``confirm``
    (largest pooled difference against the base, ties to the smaller gamma), then gamma* on the ``confirm`` seeds
    against MoEC (the primary test) and against the base."""
    missing = [s for s in confirm if s not in runs]
    if missing:
        raise ValueError(f"--confirm seeds {missing} are not among the runs' seeds {sorted(runs)}")
    select = {s: r for s, r in runs.items() if s not in confirm}
    if not select:
        raise ValueError("--confirm holds back every seed; leave at least one to select gamma on")
    sel = pool(select)
    own = sel["gamma_route_adapted"]
    radius = [r for r in sel["rows"] if r["variant"].startswith("moec_route_")]
    have = [r["gamma_route"] for r in radius]
    if candidates is not None:
        missing = [g for g in candidates if not any(abs(g - h) < 1e-9 for h in have)]
        if missing:
            raise ValueError(f"--candidates {missing} were not evaluated in every run (evaluated: {have})")
    keep = (lambda g: any(abs(g - c) < 1e-9 for c in candidates)) if candidates is not None else (lambda g: g not in own)
    cands = [r for r in radius if keep(r["gamma_route"])]
    if not cands:
        raise ValueError(f"no moec_route_* gamma but the runs' own {own}: nothing to select")
    best = max(cands, key=lambda r: (round(r["vs_base"]["diff"], 9), -r["gamma_route"]))
    moec_sel = next(r for r in sel["rows"] if r["variant"] == "moec")
    conf = pool({s: runs[s] for s in confirm})
    row = next(r for r in conf["rows"] if r["variant"] == best["variant"])
    moec = next(r for r in conf["rows"] if r["variant"] == "moec")
    primary = row["vs_moec"]
    return {"selection_seeds": sorted(select), "confirmation_seeds": sorted(confirm),
            "candidates": [r["gamma_route"] for r in cands],
            "gamma_star": best["gamma_route"], "variant": best["variant"], "selection": sel,
            "selection_beats_moec": bool(best["vs_base"]["diff"] > moec_sel["vs_base"]["diff"]),
            "confirmation": conf, "primary": primary,
            "better": bool(primary["p_value"] < 0.05 and primary["diff"] > 0),
            "confirmation_moec_vs_base": moec["vs_base"], "confirmation_gamma_star_vs_base": row["vs_base"]}


def _cmp(c: dict | None) -> str:
    if c is None:
        return "-"
    lo, hi = c["diff_ci95"]
    seeds = c.get("diff_ci95_seeds")
    over = "-" if seeds is None else f"[{seeds[0]:+.1f}, {seeds[1]:+.1f}]"
    return f"+{c['wins']} / -{c['losses']} | {stats.fmt_p(c['p_value'])} | {c['diff']:+.1f} | [{lo:+.1f}, {hi:+.1f}] | {over}"


def table(pooled: dict) -> str:
    lines = ["| gamma | variant | success % | steps on experts | died | vs base: +/- | p | difference | 95 %, worlds "
             "| 95 %, seeds | vs MoEC: +/- | p | difference | 95 %, worlds | 95 %, seeds |",
             "|---:|---|---:|---:|---:|---|---:|---:|---|---|---|---:|---:|---|---|"]
    for r in pooled["rows"]:
        share = f"{100 * r['expert_steps'] / r['steps']:.0f} %" if r["steps"] else "-"
        vm = _cmp(r["vs_moec"]) if r["vs_moec"] else "- | - | - | - | -"
        lines.append(f"| {r['gamma_route']:.2f} | {r['variant']} | {r['success']:.1f} | {share} | {r['died']} | "
                     f"{_cmp(r['vs_base'])} | {vm} |")
    return "\n".join(lines)


def task_table(pooled: dict) -> str:
    """Per task, each variant's wins / losses against the base (descriptive)."""
    tasks = pooled.get("tasks")
    if not tasks:
        return "(the runs' world layout could not be rebuilt: no per-task table)"
    cols = [r["variant"] for r in pooled["rows"]]
    first = tasks[cols[0]]
    lines = ["| task | trials | base % | " + " | ".join(f"{c} % (+/-)" for c in cols) + " |",
             "|---|---:|---:|" + "---|" * len(cols)]
    for t, r in first.items():
        cells = [f"{100 * tasks[c][t]['a']:.1f} (+{tasks[c][t]['wins']} / -{tasks[c][t]['losses']})" for c in cols]
        lines.append(f"| {t} | {r['trials']} | {100 * r['b']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seed_table(pooled: dict) -> str:
    """Per seed, the success % of the base and of every variant."""
    cols = ["base"] + [r["variant"] for r in pooled["rows"]]
    lines = ["| seed | " + " | ".join(cols) + " |", "|---:|" + "---:|" * len(cols)]
    for s, row in pooled["per_seed"].items():
        lines.append(f"| {s} | " + " | ".join(f"{row[c]:.1f}" for c in cols) + " |")
    return "\n".join(lines)


def markdown(res: dict) -> str:
    p = res["all"]
    md = ["# Routing radius: Sec. 3.2's fallback threshold gamma over adaptation seeds", "",
          f"Seeds {', '.join(map(str, p['seeds']))}; each seed's adapted memory, frozen, evaluated on the worlds of "
          f"its headline protocol (`{p['protocol']}`) with MoEC's gamma "
          f"({', '.join(f'{g:.2f}' for g in p['gamma_route_adapted'])}, the one it adapted with) and each of "
          f"`route_gammas`. Base controller {p['base']:.1f} %. Paired on the same worlds: wins / "
          "losses, exact McNemar p, the difference in points with a bootstrap 95 % interval over worlds and a "
          "t interval over seeds.", "", "## All seeds", "", table(p), "",
          "Per task, against the base on the same worlds (descriptive: one test per task, uncorrected):", "",
          task_table(p), "", "Per seed (success %):", "", seed_table(p), ""]
    sc = res.get("select_confirm")
    if sc:
        pr = sc["primary"]
        md += [f"## Selection (seeds {', '.join(map(str, sc['selection_seeds']))})", "", table(sc["selection"]), "",
               f"gamma* = {sc['gamma_star']:.2f} (`{sc['variant']}`): the largest difference against the base of the "
               f"candidates {', '.join(f'{g:.2f}' for g in sc['candidates'])}; " + ("above" if sc["selection_beats_moec"] else "**not** above")
               + " MoEC's own difference on these seeds.", "",
               f"## Confirmation (seeds {', '.join(map(str, sc['confirmation_seeds']))})", "",
               table(sc["confirmation"]), "",
               f"Primary test, `{sc['variant']}` against MoEC on the confirmation seeds: +{pr['wins']} / -{pr['losses']}, "
               f"p = {stats.fmt_p(pr['p_value'])}, {pr['diff']:+.1f} points: "
               + ("**better** (p < 0.05, positive)." if sc["better"] else "**not better** (the rule needs p < 0.05 and a "
                                                                          "positive difference)."), ""]
    md.append(f"Command: `{res.get('command', '')}`")
    return "\n".join(md) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="finished runs with the route_radius ablation, one per seed")
    ap.add_argument("--out", type=Path, required=True, help="directory for results.json and report.md")
    ap.add_argument("--confirm", type=int, nargs="+", default=[], metavar="SEED",
                    help="seeds held back: gamma* is chosen on the others and tested on these")
    ap.add_argument("--candidates", type=float, nargs="+", default=None, metavar="GAMMA",
                    help="the gammas gamma* is chosen from (default: every evaluated one but the runs' own)")
    a = ap.parse_args(argv)
    try:
        checks.writable_dir(a.out)
        if any(a.out.resolve() == r.resolve() for r in a.runs):
            raise ValueError(f"--out {str(a.out)!r} is one of the runs: it would overwrite its results.json")
        runs = _runs_by_seed([load(r) for r in a.runs])
        res = {"all": pool(runs)}
        if a.candidates is not None and not a.confirm:
            raise ValueError("--candidates needs --confirm (they are what gamma* is selected from)")
        if a.confirm:
            res["select_confirm"] = select_and_confirm(runs, a.confirm, a.candidates)
    except ValueError as e:
        ap.error(str(e))
    res["command"] = "python -m experiments.analysis.route_radius " + " ".join(argv if argv is not None else sys.argv[1:])
    save(a.out, res, markdown(res), "experiments.analysis.route_radius", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
