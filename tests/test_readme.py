"""The README is for users: short, its Python examples run, its status table is the committed pooled JSON."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"^```python\n(.*?)^```", README, re.S | re.M)
SHIFT = "benchmarks/results/runs/shift/pooled/results.json"
POOLED = {  # README row -> (pooled results, the other variant, protocol)
    "default, MoEC vs the frozen base controller": (
        "benchmarks/results/runs/headline/pooled/results.json", "base", "held_out"),
    "default (earlier learner), MoEC vs the frozen base controller": (
        "benchmarks/results/runs/updates_32_d88559a/pooled_18/results.json", "base", "held_out"),
    "default (earlier learner), MoEC vs full fine-tuning": (
        "benchmarks/results/runs/updates_32_d88559a/full_ft/pooled/results.json", "full_ft", "held_out"),
    "shift, target contexts: MoEC vs the frozen base": (SHIFT, "base", "held_out"),
    "shift, target contexts: MoEC vs full fine-tuning": (SHIFT, "full_ft", "held_out"),
    "shift, source contexts: MoEC vs the frozen base": (SHIFT, "base", "source"),
}


def test_readme_is_short_and_for_users():
    assert len(README.encode()) <= 15_000, f"README.md is {len(README.encode())} bytes (at most 15,000)"
    assert len(BLOCKS) >= 3
    # No research log: commit hashes, dates and issue numbers belong on the docs site.
    assert not re.findall(r"`[0-9a-f]{7,40}`|\b[0-9a-f]{7}\b(?=[ ,.;)])", README), "commit hashes in README.md"
    assert not re.findall(r"\b20\d\d-\d\d-\d\d\b", README), "dates in README.md"
    assert not re.findall(r"(?<![\w/])#\d+\b", README), "issue numbers in README.md"
    for rel in re.findall(r"\]\(((?:docs|benchmarks|moec_jax|envs|experiments|tests)/[^)#\s]+)", README):
        assert (ROOT / rel).exists(), f"README.md links to {rel}, which does not exist"


def _row(label: str) -> list[str]:
    line = next(ln for ln in README.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}".replace("-", "−")


@pytest.mark.parametrize("label", list(POOLED))
def test_status_table_is_the_committed_pooled_results(label):
    path, other, protocol = POOLED[label]
    res = json.loads((ROOT / path).read_text())
    assert path in README, f"the status table's source {path} is not named in README.md"
    held = res["protocols"][protocol]
    pr = held["paired"][f"moec_vs_{other}"]
    lo, hi = pr["diff_ci95_seeds"]
    p = pr["p_value"]
    want = [label, str(len(res["seeds"])), str(pr["worlds"]), f"{100 * held['mean'][other]:.1f}",
            f"{100 * held['mean']['moec']:.1f}", _pct(pr["diff"]), f"[{_pct(lo)}, {_pct(hi)}]",
            "< 0.001" if p < 0.001 else f"{p:.2f}"]
    assert _row(label) == want


PAPER = "benchmarks/results/runs/paper/paper_table.json"


def test_paper_scale_table_is_the_committed_paper_run():
    """The README's paper-scale rows: our base, full fine-tuning and MoEC (held out) per group, and the paper's MoEC,
    as ``experiments.analysis.paper_table`` wrote them from the committed paper run."""
    from experiments.analysis.paper_table import PAPER_TABLE1
    tab = json.loads((ROOT / PAPER).read_text())
    assert PAPER in README
    order = [ln.split("|")[1].strip() for ln in README.splitlines()
             if ln.startswith("| ") and ln.split("|")[1].strip() in PAPER_TABLE1]
    assert order == list(PAPER_TABLE1)  # the paper's group order
    for group, row in tab["table1"].items():
        ours = row["ours"]
        want = [group, str(ours["moec"]["tasks"])] + [f"{ours[n]['mean']:.1f}" for n in ("base", "full_ft", "moec")] \
            + [f"{row['paper']['moec']['mean']:.1f}"]
        assert _row(group) == want


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_python_example_runs(i, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # as a user would, from a folder of their own (nothing written into the checkout)
    exec(compile(BLOCKS[i], f"README.md python block {i}", "exec"), {"__name__": "__readme__"})
