"""Two arms of one experiment compared on the same worlds: runs that differ in a setting (e.g. ``--set
adapt.ppo_death_penalty=1.0`` against the default), one run per adaptation seed in each arm.

``python -m experiments.analysis.arms --a RUN_DIR [RUN_DIR ...] --b RUN_DIR [RUN_DIR ...] --out DIR [--variant moec]``

The runs of each arm are matched by seed (every seed must be in both arms, once).  A seed's two runs play the
same evaluation worlds only if their configs agree on everything that lays the worlds out (tasks, trials,
seed, protocols); this is checked, and their base evaluations, which the setting does not touch, must have the
same ``world_success`` in every world (on this CPU they do; a mismatch means the runs are not comparable and
is refused).  For each protocol: ``variant`` of arm B against ``variant`` of arm A over all worlds of all seeds
(each world one pair): wins, losses, the exact McNemar p, a bootstrap 95 % interval of the difference over
worlds, the per-seed differences and a Student-t interval over seeds (the seed is the independent unit: its
worlds share one adapted memory); each arm against the base the same way; and, where the runs record them
(``world_death``), each arm's deaths by cause and the two arms' deaths paired world by world per cause.  Writes ``DIR/results.json`` and ``DIR/report.md``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from envs.env import DAMAGE_SOURCES
from experiments import report, stats
from experiments.pooling import SAME_EXCEPT, load, normalised_config, paired, save, sum_counts
from moec_jax.infra import checks

WORLD_KEYS = ("tasks", "trials", "protocols", "world_size", "world_height", "step_limit_long",
              "step_limit_short")  # what lays out (and bounds) a seed's evaluation worlds


def config_diff(a: dict, b: dict) -> list[str]:
    """Top-level and dotted keys where two (normalised) run configs differ, ``SAME_EXCEPT`` left out."""
    out = []
    for k in sorted(set(a) | set(b)):
        if k in SAME_EXCEPT:
            continue
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += [f"{k}.{d}" for d in config_diff(x, y)]
        elif x != y:
            out.append(k)
    return out


def _dig(cfg: dict, dotted: str):
    for part in dotted.split("."):
        cfg = cfg.get(part) if isinstance(cfg, dict) else None
    return cfg


def _by_seed(runs: list[tuple[dict, dict]], arm: str) -> dict[int, tuple[dict, dict]]:
    out = {}
    for cfg, res in runs:
        if not isinstance(cfg.get("seed"), int):
            raise ValueError(f"arm {arm}: run {cfg.get('name')!r} has no integer 'seed' in its config "
                             f"(got {cfg.get('seed')!r})")
        s = cfg["seed"]
        if s in out:
            raise ValueError(f"arm {arm} has seed {s} twice; give one run per seed")
        out[s] = (cfg, res)
    return out


def deaths_paired(da: list, db: list) -> dict:
    """Per world of both arms (``world_death`` rows, None where the episode did not die): for any death and
    for each cause, in how many worlds only B's episode died of it (``only_b``), only A's (``only_a``), both,
    and the exact McNemar p of only_b against only_a."""
    out = {}
    for c in ("died",) + tuple(DAMAGE_SOURCES):
        hit = lambda d: d is not None and (c == "died" or d["cause"] == c)  # noqa: E731
        k = stats.paired_counts([hit(d) for d in db], [hit(d) for d in da])
        out[c] = {"only_b": k["wins"], "only_a": k["losses"], "both": int(sum(hit(x) and hit(y) for x, y in zip(da, db))),
                  "p_value": k["p_value"]}
    return out


def machine_kind(res: dict) -> str:
    """A run's CPU in one line: model name plus ``meta.cpu_kind`` (family, model, vector extensions), or
    "cpu kind not recorded" for runs made before it was."""
    m = res.get("meta", {})
    k = m.get("cpu_kind")
    kind = ("family {family} model {model}, " + "/".join(k.get("simd", []))).format(**k) if k else "cpu kind not recorded"
    return f"{m.get('processor', '?')} ({kind})"


def compare(arm_a: list[tuple[dict, dict]], arm_b: list[tuple[dict, dict]], variant: str = "moec") -> dict:
    """The comparison of the module docstring; ValueError naming what does not match."""
    a, b = _by_seed([(normalised_config(c), r) for c, r in arm_a], "A"), _by_seed([(normalised_config(c), r) for c, r in arm_b], "B")
    if set(a) != set(b):
        raise ValueError(f"the arms' seeds differ: A has {sorted(a)}, B has {sorted(b)}; each seed must be in both")
    seeds = sorted(a)
    diffs = {s: config_diff(a[s][0], b[s][0]) for s in seeds}
    for s, d in diffs.items():
        bad = [k for k in d if k.split(".")[0] in WORLD_KEYS]
        if bad:
            raise ValueError(f"seed {s}: the arms' runs differ in {bad}, which lay out the evaluation worlds")
    protocols = a[seeds[0]][0].get("protocols") or [a[seeds[0]][1]["summary"].get("protocol", "held_out")]
    keys = sorted({k for d in diffs.values() for k in d})
    out = {"seeds": seeds, "variant": variant, "runs_a": [a[s][0]["name"] for s in seeds],
           "runs_b": [b[s][0]["name"] for s in seeds], "config_diff": keys,
           "config_values": {k: {"a": sorted({repr(_dig(a[s][0], k)) for s in seeds}),
                                 "b": sorted({repr(_dig(b[s][0], k)) for s in seeds})} for k in keys},
           "protocols": {}}
    out["machines"] = {arm: sorted({machine_kind(d[s][1]) for s in seeds}) for arm, d in (("a", a), ("b", b))}
    for p in protocols:
        ea = {s: report.protocol_evals(a[s][1]["evaluations"], p, protocols[0]) for s in seeds}
        eb = {s: report.protocol_evals(b[s][1]["evaluations"], p, protocols[0]) for s in seeds}
        for s in seeds:
            for arm, e in (("A", ea[s]), ("B", eb[s])):
                if "base" not in e or variant not in e:
                    raise ValueError(f"seed {s}, protocol {p}: arm {arm} lacks the 'base' or {variant!r} evaluation "
                                     f"(it has {sorted(e)})")
            if ea[s]["base"]["world_success"] != eb[s]["base"]["world_success"]:
                raise ValueError(f"seed {s}, protocol {p}: the arms' base evaluations differ world by world, so their "
                                 "runs did not play the same worlds")
            n = len(ea[s]["base"]["world_success"])
            for arm, e in (("A", ea[s]), ("B", eb[s])):
                for field in ("world_success", "world_death"):
                    if field in e[variant] and len(e[variant][field]) != n:
                        raise ValueError(f"seed {s}, protocol {p}: arm {arm}'s {variant!r} {field} has "
                                         f"{len(e[variant][field])} worlds, its base {n}")
        pool = lambda e, v: [ok for s in seeds for ok in e[s][v]["world_success"]]  # noqa: E731
        rate = lambda e, v, s: float(np.mean(e[s][v]["world_success"]))  # noqa: E731
        base, va, vb = pool(ea, "base"), pool(ea, variant), pool(eb, variant)
        entry = {"worlds": len(base), "rates": {"base": float(np.mean(base)), "a": float(np.mean(va)),
                                                 "b": float(np.mean(vb))},
                 "per_seed": {"base": [rate(ea, "base", s) for s in seeds], "a": [rate(ea, variant, s) for s in seeds],
                              "b": [rate(eb, variant, s) for s in seeds]}}
        ps = entry["per_seed"]
        entry["b_vs_a"] = paired(vb, va, [y - x for x, y in zip(ps["a"], ps["b"])])
        entry["a_vs_base"] = paired(va, base, [y - x for x, y in zip(ps["base"], ps["a"])])
        entry["b_vs_base"] = paired(vb, base, [y - x for x, y in zip(ps["base"], ps["b"])])
        if all("world_death" in e[s][variant] for e in (ea, eb) for s in seeds):
            entry["deaths_paired"] = deaths_paired([d for s in seeds for d in ea[s][variant]["world_death"]],
                                                    [d for s in seeds for d in eb[s][variant]["world_death"]])
        for arm, e in (("a", ea), ("b", eb)):
            dead = [report.death_table_counts(e[s], ("base", variant)) for s in seeds]
            if all(variant in d for d in dead):
                entry[f"deaths_{arm}"] = {v: sum_counts([d[v] for d in dead]) for v in dead[0] if all(v in d for d in dead)}
        out["protocols"][p] = entry
    return out


def markdown(res: dict) -> str:
    """``report.md`` of :func:`compare`."""
    f = lambda x: f"{100 * x:+.1f}"  # noqa: E731
    ci = lambda c: "-" if c is None else f"[{f(c[0])}, {f(c[1])}]"  # noqa: E731
    v = res["variant"]
    lines = [f"# Arm B against arm A: `{v}` on the same worlds", "",
             f"- Seeds: {res['seeds']}; arm A: {', '.join(res['runs_a'])}; arm B: {', '.join(res['runs_b'])}",
             "- The arms' configs differ in: " + (", ".join(
                 f"`{k}` (A {' / '.join(res['config_values'][k]['a'])}, B {' / '.join(res['config_values'][k]['b'])})"
                 if k in res.get("config_values", {}) else f"`{k}`" for k in res["config_diff"]) or "nothing"),
             "- Each arm's base evaluation equals the other's in every world (checked), so every world is one pair.",
             f"- Machines: A {'; '.join(res['machines']['a'])}; B {'; '.join(res['machines']['b'])}. "
             "MoEC's episodes differ between machines whose XLA code differs, with no change of code or config; "
             "compare arms made on one kind.",
             "- p: exact McNemar over the pooled worlds (uncorrected); CI: bootstrap over worlds; seeds CI: Student-t "
             "over the per-seed differences. The p and the worlds CI treat worlds as independent, but the worlds of "
             "one seed share its adapted memory: the seeds CI is the one that treats the seed as the unit.", ""]
    for p, e in res["protocols"].items():
        r = e["rates"]
        lines += [f"## Protocol `{p}` ({e['worlds']} worlds)", "",
                  f"Success: base {100 * r['base']:.1f} %, A {v} {100 * r['a']:.1f} %, B {v} {100 * r['b']:.1f} %.", "",
                  "| comparison | diff (points) | +/- | p | 95 % CI (worlds) | per seed | 95 % CI (seeds) |",
                  "|---|---:|---|---:|---|---|---|"]
        for k, name in (("b_vs_a", f"B {v} vs A {v}"), ("a_vs_base", f"A {v} vs base"), ("b_vs_base", f"B {v} vs base")):
            c = e[k]
            lines.append(f"| {name} | {f(c['diff'])} | +{c['wins']} / -{c['losses']} | {stats.fmt_p(c['p_value'])} | "
                         f"{ci(c['diff_ci95'])} | {', '.join(f(d) for d in c['diff_per_seed'])} | "
                         f"{ci(c['diff_ci95_seeds'])} |")
        if "deaths_paired" in e:
            lines += ["", f"Deaths of `{v}` paired world by world (a world where the arms died of different causes "
                      "counts as only A under one cause and only B under the other):", "", "| died of | only A | only B | both | p |", "|---|---:|---:|---:|---:|"]
            lines += [f"| {c} | {k['only_a']} | {k['only_b']} | {k['both']} | {stats.fmt_p(k['p_value'])} |"
                      for c, k in e["deaths_paired"].items()]
        for arm in ("a", "b"):
            if f"deaths_{arm}" in e:
                lines += ["", f"Deaths, arm {arm.upper()} (all seeds):", "", report.death_table(e[f"deaths_{arm}"])]
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", nargs="+", type=Path, required=True, help="arm A: finished run directories, one per seed")
    ap.add_argument("--b", nargs="+", type=Path, required=True, help="arm B: the same seeds, the other setting")
    ap.add_argument("--out", type=Path, required=True, help="directory for results.json and report.md")
    ap.add_argument("--variant", default="moec", help="the evaluation compared across the arms (default: moec)")
    args = ap.parse_args(argv)
    try:
        checks.writable_dir(args.out)
        res = compare([load(r) for r in args.a], [load(r) for r in args.b], args.variant)
    except ValueError as e:
        ap.error(str(e))
    save(args.out, res, markdown(res), "experiments.analysis.arms", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
