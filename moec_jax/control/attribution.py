"""Judge attribution over training stages (paper Sec. 4.4 / Fig. 4, App. B.2 / Table 6).

The paper tracks, per training stage, the share of failures the judge labels
planning (psi = 0) vs control (psi = 1) (Eq. 8 / Eq. 20).  Stages are defined by
expert-memory size: 0-30 %, 30-70 %, 70-100 % of the final size (Sec. 4.4), and a
fixed number of failures is sampled uniformly per stage (50 in Sec. 4.4, 100 in
App. B.2).

:class:`AttributionLog` is a host-side accumulator of verdicts; it is fed by
:class:`moec_jax.control.judge.JudgeCallback` (``log=``) or by hand, and reports shares per
stage as a dict or a Markdown table.  Stages are either labels set while logging
(``stage=``) or derived afterwards from the logged memory size
(:meth:`AttributionLog.stage_by_memory`).
"""
from __future__ import annotations

import dataclasses
import json
import os
from collections import Counter
from typing import Any, Sequence

import numpy as np

from moec_jax.control.judge import CODE, PSI_CONTROL, PSI_PLANNING, SUMMARY_CODES

PAPER_STAGE_EDGES = (0.3, 0.7)  # Sec. 4.4: 0-30 %, 30-70 %, 70-100 % of the final memory size
PAPER_STAGE_LABELS = ("Early", "Mid", "Late")  # Table 6


@dataclasses.dataclass(frozen=True)
class Entry:
    psi: int
    code: str
    step: int | None = None
    stage: Any = None
    memory_size: int | None = None
    world: int | None = None
    source: str = "rule"  # where the verdict came from: rule | llm | llm-cache | fallback
    reason: str = ""  # a fallback's cause


class AttributionLog:
    """Verdicts ``(psi, code)`` with step / stage / memory size; shares per stage."""

    def __init__(self):
        self.entries: list[Entry] = []

    def __len__(self) -> int:
        return len(self.entries)

    def add(self, psi: int, code: str | int, *, step=None, stage=None, memory_size=None, world=None,
            source: str = "rule", reason: str = "") -> None:
        """Record one verdict (``code`` a name or an index into ``SUMMARY_CODES``)."""
        psi = int(psi)
        if psi not in (PSI_PLANNING, PSI_CONTROL):
            raise ValueError(f"psi must be 0 (planning) or 1 (control), got {psi}")
        if not isinstance(code, str):
            code = SUMMARY_CODES[int(code)]
        if code not in CODE:
            raise ValueError(f"unknown summary code {code!r}; valid: {SUMMARY_CODES}")
        self.entries.append(Entry(psi, code, None if step is None else int(step), stage,
                                  None if memory_size is None else int(memory_size),
                                  None if world is None else int(world), str(source), str(reason)))

    def add_batch(self, psi, code, *, step=None, stage=None, memory_size=None) -> None:
        """Record the judged worlds of a ``JudgeOutput`` (``psi`` ``[N]``, -1 = not judged)."""
        psi, code = np.asarray(psi), np.asarray(code)
        steps = None if step is None else np.broadcast_to(np.asarray(step), psi.shape)
        for w in np.flatnonzero(psi >= 0):
            self.add(int(psi[w]), int(code[w]), step=None if steps is None else int(steps[w]), stage=stage,
                     memory_size=memory_size, world=int(w))

    def stage_by_memory(self, edges: Sequence[float] = PAPER_STAGE_EDGES,
                        labels: Sequence[str] = PAPER_STAGE_LABELS, final_size: int | None = None) -> "AttributionLog":
        """A copy whose stages are bins of ``memory_size / final_size`` (default: the largest logged).

        ``edges`` are the inner bin edges in (0, 1); a fraction equal to an edge goes to
        the later stage.  Entries without a memory size are dropped.
        """
        if len(labels) != len(edges) + 1:
            raise ValueError(f"{len(labels)} labels for {len(edges) + 1} stages")
        if any(not 0.0 < e < 1.0 for e in edges) or list(edges) != sorted(edges):
            raise ValueError(f"stage edges {edges} must be increasing and inside (0, 1)")
        sized = [e for e in self.entries if e.memory_size is not None]
        final = final_size if final_size is not None else max((e.memory_size for e in sized), default=0)
        out = AttributionLog()
        for e in sized:
            frac = e.memory_size / final if final > 0 else 0.0
            out.entries.append(dataclasses.replace(e, stage=labels[int(np.searchsorted(edges, frac, side="right"))]))
        return out

    def sample(self, per_stage: int, seed: int = 0) -> "AttributionLog":
        """A copy with at most ``per_stage`` entries per stage, drawn uniformly (seeded)."""
        rng = np.random.default_rng(seed)
        out = AttributionLog()
        for stage in self.stages():
            idx = [i for i, e in enumerate(self.entries) if e.stage == stage]
            keep = sorted(rng.choice(idx, size=min(per_stage, len(idx)), replace=False)) if idx else []
            out.entries += [self.entries[i] for i in keep]
        return out

    def sources(self, start: int = 0, stage: Any = None) -> dict:
        """Where the verdicts from entry ``start`` on (of ``stage`` only, if given) came from: ``{"counts":
        {source: n}, "fallback_reasons": {reason: n}}`` (an LLM judge that fell back is visible here, not
        only in the logs)."""
        counts, reasons = {}, {}
        for e in self.entries[start:]:
            if stage is not None and e.stage != stage:
                continue
            counts[e.source] = counts.get(e.source, 0) + 1
            if e.source == "fallback":
                r = e.reason.split(":", 1)[0] if e.reason else "unknown"
                reasons[r] = reasons.get(r, 0) + 1
        return {"counts": counts, "fallback_reasons": reasons}

    def stages(self) -> list:
        """Stage labels in first-seen order."""
        seen = []
        for e in self.entries:
            if e.stage not in seen:
                seen.append(e.stage)
        return seen

    def shares(self) -> dict:
        """``{stage: {"n", "planning", "control", "codes": {code: count}}}`` (shares in [0, 1])."""
        out = {}
        for stage in self.stages():
            es = [e for e in self.entries if e.stage == stage]
            n = len(es)
            plan = sum(e.psi == PSI_PLANNING for e in es)
            out[stage] = {"n": n, "planning": plan / n, "control": (n - plan) / n,
                          "codes": dict(Counter(e.code for e in es))}
        return out

    def to_markdown(self) -> str:
        """Table 6 layout: one column per stage, rows Planner / Control (%) and n."""
        sh = self.shares()
        cols = [str(s) for s in sh]
        lines = ["| | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
        lines.append("| Planner | " + " | ".join(f"{100 * v['planning']:.0f}%" for v in sh.values()) + " |")
        lines.append("| Control | " + " | ".join(f"{100 * v['control']:.0f}%" for v in sh.values()) + " |")
        lines.append("| failures | " + " | ".join(str(v["n"]) for v in sh.values()) + " |")
        return "\n".join(lines)

    def save(self, path: str | os.PathLike) -> None:
        """JSON lines, one entry each (written to a temporary file, then renamed)."""
        tmp = os.fspath(path) + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            for e in self.entries:
                f.write(json.dumps(dataclasses.asdict(e), default=str) + "\n")
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "AttributionLog":
        out = cls()
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    out.entries.append(Entry(**json.loads(line)))
        return out
