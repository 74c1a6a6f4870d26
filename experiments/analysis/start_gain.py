"""Trained heads' gain at their subgoal's start, by subgoal target: ``python -m experiments.analysis.start_gain RUN_DIR
[RUN_DIR ...] [--tags diamond redstone gold_ore]``.

Reads each run's ``results.json`` (``summary.experts``: one row per trained head with ``start_before`` /
``start_after``, the base head's and the head's success on held-out worlds started at the failing subgoal's start)
and prints, per run and pooled over the runs' heads, how many heads mine one of ``--tags`` and their mean gain in
points (after minus before), beside all heads' (issue #43's selection criterion,
``benchmarks/results/runs/headline_v2/prereg.json``).  JSON on stdout.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

DEEP_ORE = ("diamond", "redstone", "gold_ore")


def head_rows(results: dict) -> list[dict]:
    """The trained heads of a run that carry the subgoal-start check (``start_before`` / ``start_after``)."""
    return [r for r in results["summary"]["experts"] if r.get("start_before") is not None and r.get("start_after") is not None]


def _targets(subgoal: str, tags) -> bool:
    """Whether ``subgoal`` (``"mine diamond x3"``) mines one of ``tags``."""
    parts = subgoal.split()
    return len(parts) >= 2 and parts[0] == "mine" and parts[1] in tags


def gains(rows: list[dict], tags=DEEP_ORE) -> dict:
    """``{tagged_heads, tagged_gain_points, all_heads, all_gain_points}`` (gains None where there is no head)."""
    mean = lambda rs: (sum(100 * (r["start_after"] - r["start_before"]) for r in rs) / len(rs)) if rs else None  # noqa: E731
    tagged = [r for r in rows if _targets(r["subgoal"], tags)]
    return {"tagged_heads": len(tagged), "tagged_gain_points": mean(tagged), "all_heads": len(rows),
            "all_gain_points": mean(rows)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="finished run directories (results.json)")
    ap.add_argument("--tags", nargs="+", default=list(DEEP_ORE), help="subgoal targets to pool (default: %(default)s)")
    a = ap.parse_args(argv)
    per, every = {}, []
    for d in a.runs:
        path = pathlib.Path(d) / "results.json"
        try:
            rows = head_rows(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            ap.error(f"{str(path)!r} is not a finished run's results.json ({type(e).__name__}: {e})")
        per[d] = gains(rows, a.tags)
        every += rows
    print(json.dumps({"tags": a.tags, "runs": per, "pooled": gains(every, a.tags)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
