"""Calibrate the context encoders against MoEC's thresholds (Eq. 22-23, App. A.3 / A.4).

``python -m experiments.build.calibrate_encoder [--ckpt moec_jax/checkpoints/encoder] [--clips N] [--seed S]
[--out benchmarks/results/encoder_calibration]``

On a fresh generated set (a seed the encoder never saw), for both encoders
("clip" and "symbolic"): the distribution of cosine distances ``1 - cos`` for clip
pairs from the same context (same biome, depth band, light, subgoal) and from
different ones (also split by how many of the four factors differ), the distance
threshold that best separates them (max balanced accuracy), and whether the
paper's novelty gate ``delta = 0.25`` (Eq. 22: distance > delta means a new
context) and merge gate ``delta_merge = 0.85`` (Eq. 23: cosine of the mean keys of
two experts > 0.85) hold.  For the merge gate the clips of each context are split
into two halves whose mean keys play two experts of the same context; mean keys
of different contexts are the negatives.  Writes ``<out>.json`` and ``<out>.png``
(histograms); ``moec_jax.core.config.MoECConfig`` defaults are not changed here -- the
measured recommendation is in the JSON.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import render
from envs.types import StaticEnvParams
from moec_jax.infra import checks
from moec_jax.infra import checkpoint as ckpt
from moec_jax.nets.pretrained import DEFAULT_ENCODER
from moec_jax.infra.io import write_json
from experiments.build.pretrain_encoder import generate
from moec_jax.nets import encoder as enc
from moec_jax.nets import pretrained
from moec_jax.core.config import MoECConfig

FACTORS = ("biome", "depth", "light", "subgoal")


def best_threshold(same: np.ndarray, diff: np.ndarray) -> tuple[float, float]:
    """(threshold, balanced accuracy) of the rule ``distance > threshold -> different``."""
    cand = np.unique(np.concatenate([same, diff]))
    if cand.size > 2000:
        cand = np.quantile(cand, np.linspace(0, 1, 2001))
    tpr = (diff[None] > cand[:, None]).mean(1)
    tnr = (same[None] <= cand[:, None]).mean(1)
    bal = 0.5 * (tpr + tnr)
    i = int(np.argmax(bal))
    return float(cand[i]), float(bal[i])


def rule_stats(same: np.ndarray, diff: np.ndarray, thr: float) -> dict:
    return {"same_below": float((same <= thr).mean()), "diff_above": float((diff > thr).mean()),
            "balanced_accuracy": float(0.5 * ((same <= thr).mean() + (diff > thr).mean()))}


def quantiles(x: np.ndarray) -> dict:
    q = np.quantile(x, [0.05, 0.25, 0.5, 0.75, 0.95]) if x.size else [float("nan")] * 5
    return {"n": int(x.size), "mean": float(x.mean()) if x.size else float("nan"),
            **{f"p{p}": float(v) for p, v in zip((5, 25, 50, 75, 95), q)}}


def pair_distances(z: np.ndarray, ctx: np.ndarray):
    """Upper-triangle pair distances, same-context mask and number of differing factors."""
    cos = z @ z.T
    iu = np.triu_indices(len(z), 1)
    d = 1.0 - cos[iu]
    nd = (ctx[iu[0]] != ctx[iu[1]]).sum(1)
    return d, nd


def merge_keys(z: np.ndarray, ctx: np.ndarray, min_per_half: int = 2):
    """Mean keys of two halves of each context's clips -> (same cos [G], diff cos [pairs])."""
    keys, groups = [], []
    labels = [tuple(r) for r in ctx.tolist()]
    for g in sorted(set(labels)):
        idx = np.array([i for i, lab in enumerate(labels) if lab == g])
        if len(idx) < 2 * min_per_half:
            continue
        a, b = idx[: len(idx) // 2], idx[len(idx) // 2:]
        ka, kb = z[a].mean(0), z[b].mean(0)
        keys.append((ka / np.linalg.norm(ka), kb / np.linalg.norm(kb)))
        groups.append(g)
    if len(keys) < 2:
        return np.zeros(0), np.zeros(0), 0
    same = np.array([float(ka @ kb) for ka, kb in keys])
    first = np.stack([ka for ka, _ in keys])
    second = np.stack([kb for _, kb in keys])
    cross = first @ second.T
    diff = cross[~np.eye(len(keys), dtype=bool)]
    return same, diff, len(keys)


def analyse(z: np.ndarray, ctx: np.ndarray, cfg: MoECConfig) -> dict:
    d, nd = pair_distances(z, ctx)
    same, diff = d[nd == 0], d[nd > 0]
    thr, bal = best_threshold(same, diff)
    m_same, m_diff, groups = merge_keys(z, ctx)
    out = {
        "same": quantiles(same), "diff": quantiles(diff),
        "diff_by_factors_differing": {str(k): quantiles(d[nd == k]) for k in range(1, 5) if (nd == k).any()},
        "diff_one_factor": {},
        "best_threshold": thr, "best_balanced_accuracy": bal,
        "paper_delta": {"value": cfg.delta_novel, **rule_stats(same, diff, cfg.delta_novel)},
        "paper_similar_below_0.1": float((same < 0.1).mean()), "paper_unrelated_above_0.3": float((diff > 0.3).mean()),
    }
    iu = np.triu_indices(len(z), 1)
    neq = ctx[iu[0]] != ctx[iu[1]]
    for fi, f in enumerate(FACTORS):
        only = (nd == 1) & neq[:, fi]
        if only.any():
            out["diff_one_factor"][f] = quantiles(d[only])
    if groups:
        mthr, mbal = best_threshold(1 - m_same, 1 - m_diff)
        out["merge"] = {
            "groups": groups, "same_cos": quantiles(m_same), "diff_cos": quantiles(m_diff),
            "best_cos_threshold": 1 - mthr, "best_balanced_accuracy": mbal,
            "paper_delta_merge": {"value": cfg.delta_merge, "same_above": float((m_same > cfg.delta_merge).mean()),
                                  "diff_below": float((m_diff <= cfg.delta_merge).mean())},
        }
    # Recommendation: novelty delta at the best separating distance (max balanced
    # accuracy). Merging is irreversible, so its threshold is conservative: the 95th
    # percentile of different-context mean-key cosines (<= 5% of unrelated expert
    # pairs would merge), kept above 1 - delta (no grow/merge oscillation, App. A.4).
    rec_delta = thr
    rec_merge = out["merge"]["diff_cos"]["p95"] if "merge" in out else 1 - thr
    rec_merge = float(max(rec_merge, 1 - rec_delta + 0.05))
    if "merge" in out:
        out["merge"]["recommended_same_above"] = float((m_same > rec_merge).mean())
        out["merge"]["recommended_diff_below"] = float((m_diff <= rec_merge).mean())
    paper_ok = (out["paper_delta"]["balanced_accuracy"] >= bal - 0.05) and (
        "merge" in out and out["merge"]["paper_delta_merge"]["same_above"] >= 0.5
        and out["merge"]["paper_delta_merge"]["diff_below"] >= 0.9)
    out["paper_values_hold"] = bool(paper_ok)
    out["paper_values_hold_rule"] = ("delta: balanced accuracy within 0.05 of the best threshold's; delta_merge: "
                                     ">= 50% of same-context mean-key pairs above it and >= 90% of different ones below")
    out["recommended"] = {"delta_novel": round(rec_delta, 3), "delta_merge": round(min(rec_merge, 0.999), 3)}
    return out, (same, diff, m_same, m_diff)


def plot(path: Path, results: dict, raw: dict, cfg: MoECConfig) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(raw)
    fig, axes = plt.subplots(2, len(names), figsize=(5.5 * len(names), 7), squeeze=False)
    for j, name in enumerate(names):
        same, diff, m_same, m_diff = raw[name]
        ax = axes[0, j]
        bins = np.linspace(0, max(1.0, float(np.max(np.concatenate([same, diff])))), 60)
        ax.hist(same, bins, alpha=0.6, density=True, label=f"same context (n={same.size})")
        ax.hist(diff, bins, alpha=0.6, density=True, label=f"different (n={diff.size})")
        ax.axvline(cfg.delta_novel, color="k", ls="--", label=f"paper delta={cfg.delta_novel}")
        ax.axvline(results[name]["best_threshold"], color="r", ls=":",
                   label=f"best={results[name]['best_threshold']:.3f}")
        ax.set_title(f"{name}: clip-pair cosine distance")
        ax.set_xlabel("1 - cos(z_i, z_j)")
        ax.legend(fontsize=8)
        ax = axes[1, j]
        if m_same.size:
            bins = np.linspace(min(-0.2, float(m_diff.min())), 1.0, 60)
            ax.hist(m_same, bins, alpha=0.6, density=True, label="same context (two halves)")
            ax.hist(m_diff, bins, alpha=0.6, density=True, label="different contexts")
            ax.axvline(cfg.delta_merge, color="k", ls="--", label=f"paper delta_merge={cfg.delta_merge}")
        ax.set_title(f"{name}: cosine of mean keys (merge gate)")
        ax.set_xlabel("cos(mean z, mean z')")
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", default=DEFAULT_ENCODER)
    ap.add_argument("--clips", type=int, default=768)
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--seed", type=int, default=12345, help="data seed (the encoder was trained on seed 0)")
    ap.add_argument("--out", default="benchmarks/results/encoder_calibration", help="path stem for .json and .png")
    a = ap.parse_args(argv)
    if a.clips < 16:
        ap.error(f"--clips={a.clips} must be >= 16")
    if a.worlds < 1:
        ap.error(f"--worlds={a.worlds} must be >= 1")
    try:
        checks.seed(a.seed)
        checks.writable_file(a.out + ".json", "--out")
        kind = ckpt.load_manifest(a.ckpt).get("config", {}).get("kind", "backbone")
    except ValueError as e:  # CheckpointError is a ValueError: names the path
        ap.error(str(e))
    if kind != "encoder":
        ap.error(f"--ckpt {a.ckpt!r} holds a {kind} checkpoint, not a context encoder "
                 "(train one with python -m experiments.build.pretrain_encoder)")
    return a


def main(argv=None) -> int:
    a = parse(argv)
    t0 = time.time()
    params, ecfg, card = pretrained.load_encoder(a.ckpt)
    sp = StaticEnvParams(**card.get("world", {}))
    r = card.get("render", {})
    rp = render.RenderParams(**r) if r else render.RenderParams(width=ecfg.frame_width, height=ecfg.frame_height)
    data = generate(a.clips, a.seed, sp, rp, a.worlds, "calibration clips")
    f_clip = jax.jit(lambda p, x: enc.encode("clip", p, x, ecfg))
    f_sym = jax.jit(lambda p, x: enc.encode("symbolic", p, x))
    z_clip = np.concatenate([np.asarray(f_clip(params["clip"], jnp.asarray(data["frames"][i:i + 128])))
                             for i in range(0, a.clips, 128)])
    z_sym = np.asarray(f_sym(params["symbolic"], jnp.asarray(data["feats"])))
    mcfg = MoECConfig()
    results, raw = {}, {}
    for name, z in (("clip", z_clip), ("symbolic", z_sym)):
        results[name], raw[name] = analyse(z.astype(np.float64), data["context"], mcfg)
    out = Path(a.out)
    report = {
        "command": "python -m experiments.build.calibrate_encoder " + " ".join(argv if argv is not None else sys.argv[1:]),
        "checkpoint": a.ckpt, "seed": a.seed, "clips": a.clips,
        "contexts": int(len({tuple(c) for c in data["context"].tolist()})),
        "paper": {"delta_novel": mcfg.delta_novel, "delta_merge": mcfg.delta_merge,
                  "claim": "similar contexts < 0.1, unrelated > 0.3 (App. A.3)"},
        "encoders": results, "wall_s": round(time.time() - t0, 1),
        "note": "MoECConfig defaults are not changed by this script; see 'recommended' per encoder.",
    }
    write_json(out.with_suffix(".json"), report)
    plot(out.with_suffix(".png"), results, raw, mcfg)
    for name, res in results.items():
        s, d = res["same"], res["diff"]
        print(f"[calibrate] {name:8s} same-context distance median {s['p50']:.3f} (p95 {s['p95']:.3f}); "
              f"different median {d['p50']:.3f} (p5 {d['p5']:.3f}); best threshold {res['best_threshold']:.3f} "
              f"(balanced acc {res['best_balanced_accuracy']:.3f}); paper delta={mcfg.delta_novel}: "
              f"balanced acc {res['paper_delta']['balanced_accuracy']:.3f}")
        if "merge" in res:
            m = res["merge"]
            print(f"[calibrate] {name:8s} merge: same-context mean-key cos median {m['same_cos']['p50']:.3f}, "
                  f"different median {m['diff_cos']['p50']:.3f} (p95 {m['diff_cos']['p95']:.3f}); "
                  f"paper delta_merge={mcfg.delta_merge}: same above {m['paper_delta_merge']['same_above']:.2f}, "
                  f"different below {m['paper_delta_merge']['diff_below']:.2f}")
        print(f"[calibrate] {name:8s} paper values hold: {res['paper_values_hold']}; recommended {res['recommended']}"
              + (f" (merge: same-context above {res['merge']['recommended_same_above']:.2f}, different below "
                 f"{res['merge']['recommended_diff_below']:.2f})" if "merge" in res else ""))
    print(f"[calibrate] wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
