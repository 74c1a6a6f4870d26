"""Why two experts did or did not merge: the same-subgoal pairs of a finished run's adapted memory.

``python -m experiments.analysis.merge_keys RUN_DIR [RUN_DIR ...] [--round N] [--out DIR]``

Reads the newest (or ``--round N``) adaptation checkpoint of each run (``RUN_DIR/adapt/round_NNN``, kept by
``experiments.run``; committed run directories leave it out) and prints, for every pair of live experts
of one subgoal, what Eq. 23 compares and what moves it:

* ``cos_key``: cosine of the routing keys z_k (fixed at insertion; the novelty gate, Eq. 22, admitted the
  younger one below 1 - delta_novel to the older);
* ``cos_zbar``: cosine of the mean keys z_bar (``memory.z_mean``), the merge gate's left side;
* ``z_count``: contexts folded into each z_bar (1 = only the creation key) and ``usage``: routing decisions
  the expert got during adaptation;
* ``success``: the rolling success rates s_hat of the gate's right side, and whether each test passes.

Writes ``DIR/merge_keys.json`` and ``DIR/merge_keys.md`` with ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np

from envs import content
from experiments.config import load_run_config
from moec_jax.adapt.state import latest_round, round_path
from moec_jax.core import consolidation
from moec_jax.core.memory import l2_normalize
from moec_jax.infra.checkpoint import CheckpointError, restore_leaves
from moec_jax.infra.io import write_atomic, write_json
from moec_jax.infra import checks


def pairs_of(leaves: dict, delta_merge: float, gamma_merge: float) -> list[dict]:
    """Same-subgoal pairs of live slots (lower slot first), closest z_bar first: the run's own
    ``consolidation.merge_gates`` (the cosines and both tests as the consolidation pass computes them),
    with the key cosine, ``z_count`` and ``usage`` of each pair added.

    Args: ``leaves``: the memory tree as ``restore_leaves`` returns it (``.g`` int32[K], ``.z`` /
    ``.z_mean`` float32[K, D], ``.z_count`` / ``.stats.usage`` int32[K], ``.stats.success_rate``
    float32[K], ``.valid`` bool[K]).  Returns one dict per pair (see the module docstring)."""
    g = np.asarray(leaves[".g"])
    mem = SimpleNamespace(z_mean=jnp.asarray(leaves[".z_mean"]), g=jnp.asarray(g), valid=jnp.asarray(leaves[".valid"]),
                          capacity=int(g.shape[0]),
                          stats=SimpleNamespace(success_rate=jnp.asarray(leaves[".stats.success_rate"])))
    gates = consolidation.merge_gates(mem, SimpleNamespace(delta_merge=delta_merge, gamma_merge=gamma_merge),
                                      limit=g.shape[0] ** 2)
    z = np.asarray(l2_normalize(jnp.asarray(leaves[".z"])))
    n, use = np.asarray(leaves[".z_count"]), np.asarray(leaves[".stats.usage"])
    out = []
    for x in gates:
        i, j = x["slots"]
        out.append({"subgoal": content.TAG_NAMES[x["g"]], "slots": [i, j], "cos_key": round(float(z[i] @ z[j]), 4),
                    "cos_zbar": x["cos"], "z_count": [int(n[i]), int(n[j])], "usage": [int(use[i]), int(use[j])],
                    "success": x["success"], "close": x["close"], "reliable": x["reliable"]})
    return out


def read_run(run_dir: Path, rnd: int | None = None) -> dict:
    """The pairs of one run's adapted memory and the gates it ran with; errors name the run."""
    cfg = load_run_config(run_dir)
    m = cfg.moec_config()
    adapt = run_dir / "adapt"
    ck = latest_round(adapt) if rnd is None else round_path(adapt, rnd)
    if ck is None or not ck.is_dir():
        have = sorted(p.name for p in adapt.glob("round_[0-9][0-9][0-9]")) if adapt.is_dir() else []
        raise ValueError(f"{str(run_dir)!r} has no adaptation checkpoint {'round_%03d' % rnd if rnd is not None else ''}"
                         f" (it has {have or 'none'}; committed run directories leave adapt/ out)")
    leaves = restore_leaves(ck, "memory")
    pairs = pairs_of(leaves, m.delta_merge, m.gamma_merge)
    live = np.asarray(leaves[".valid"], bool)
    return {"run": str(run_dir), "checkpoint": ck.name, "delta_merge": m.delta_merge, "gamma_merge": m.gamma_merge,
            "live_experts": int(live.sum()), "z_count": [int(c) for c in np.asarray(leaves[".z_count"])[live]],
            "usage": [int(c) for c in np.asarray(leaves[".stats.usage"])[live]],
            "pairs": pairs}


def markdown(runs: list[dict]) -> str:
    lines = ["# Same-subgoal expert pairs: what Eq. 23 compares", "",
             "cos_key: routing keys z_k; cos_zbar: mean keys z_bar (the merge gate); z_count: contexts folded into "
             "each z_bar (1: the creation key only); usage: routing decisions in adaptation.", ""]
    for r in runs:
        lines += [f"## {r['run']} ({r['checkpoint']}; delta_merge {r['delta_merge']:.3f}, gamma {r['gamma_merge']})", "",
                  f"Live experts: {r['live_experts']}; z_count per expert: {r['z_count']}; usage: {r['usage']}.", "",
                  "| subgoal | slots | cos_key | cos_zbar | z_count | usage | success | close | reliable |",
                  "|---|---|---:|---:|---|---|---|---|---|"]
        for p in r["pairs"]:
            lines.append(f"| {p['subgoal']} | {p['slots'][0]}, {p['slots'][1]} | {p['cos_key']:.3f} | {p['cos_zbar']:.3f} | "
                         f"{p['z_count'][0]} / {p['z_count'][1]} | {p['usage'][0]} / {p['usage'][1]} | "
                         f"{p['success'][0]:.2f} / {p['success'][1]:.2f} | {'yes' if p['close'] else 'no'} | "
                         f"{'yes' if p['reliable'] else 'no'} |")
        if not r["pairs"]:
            lines.append("| (no two live experts share a subgoal) | | | | | | | | |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="finished run directories with adapt/ checkpoints")
    ap.add_argument("--round", type=int, default=None, help="the round checkpoint to read (default: the newest)")
    ap.add_argument("--out", type=Path, default=None, help="directory for merge_keys.json / merge_keys.md")
    a = ap.parse_args(argv)
    checks.outputs(ap, dirs={"--out": a.out})
    if a.round is not None and a.round < 0:
        ap.error(f"--round must be >= 0, got {a.round}")
    if a.out is not None and a.out.exists() and not a.out.is_dir():
        ap.error(f"--out {str(a.out)!r} is a file; it must be a directory (or not exist yet)")
    try:
        runs = [read_run(r, a.round) for r in a.runs]
    except (ValueError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = markdown(runs)
    print(text)
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        write_json(a.out / "merge_keys.json", {"runs": runs})
        write_atomic(a.out / "merge_keys.md", text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
