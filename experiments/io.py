"""Host-side helpers for experiments: atomic writes and a text progress bar."""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path


def write_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and ``os.replace`` (never half-written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, 0o644)  # mkstemp makes it 0600; results are meant to be shared
    os.replace(tmp, path)


def write_json(path: str | Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


class Progress:
    """Minimal progress bar on stderr (no dependency): ``with Progress(total, "eval") as p: p.update(n)``."""

    def __init__(self, total: int, desc: str = "", width: int = 30, stream=sys.stderr):
        self.total, self.desc, self.width, self.stream = max(1, total), desc, width, stream
        self.n, self.t0 = 0, time.perf_counter()

    def update(self, n: int = 1) -> None:
        self.n = min(self.total, self.n + n)
        frac = self.n / self.total
        el = time.perf_counter() - self.t0
        eta = el / frac - el if frac > 0 else 0.0
        bar = "#" * int(frac * self.width)
        self.stream.write(f"\r{self.desc} [{bar:<{self.width}}] {self.n}/{self.total} {el:.0f}s<{eta:.0f}s")
        self.stream.flush()

    def __enter__(self):
        self.update(0)
        return self

    def __exit__(self, *exc):
        self.stream.write("\n")
        self.stream.flush()
