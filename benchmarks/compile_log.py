"""XLA compile time from a log written with ``JAX_LOG_COMPILES=1`` (JAX's "Finished XLA compilation
of NAME in T sec" lines): the total, the number of programs and every program over a second, as JSON.

    JAX_LOG_COMPILES=1 python -m experiments.run ... > run.log 2>&1
    python -m benchmarks.compile_log run.log [more.log.gz ...]     # gzipped logs are read as they are

Runs since ``958badd`` record the same totals themselves (``results.json`` ``meta.compile``, from
``jax.monitoring``); this reads the logs of runs made before it.  A compile-cache load is logged as a
compilation too (JAX times ``compile_or_get_cached``), so a warm run's total includes its loads.
"""
from __future__ import annotations

import argparse
import gzip
import json
import re
import sys
from pathlib import Path

LINE = re.compile(r"Finished XLA compilation of (\S+) in ([0-9.]+) sec")


def compile_times(text: str, over_s: float = 1.0) -> dict:
    """-> {"compile_s": float, "programs": int, "over": [[name, seconds], ...] (those over ``over_s``, in log order)}."""
    hits = [(m.group(1), float(m.group(2))) for m in LINE.finditer(text)]
    return {"compile_s": round(sum(t for _, t in hits), 3), "programs": len(hits),
            "over": [[n, round(t, 3)] for n, t in hits if t > over_s]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="+", type=Path)
    a = ap.parse_args(argv)
    missing = [str(p) for p in a.logs if not p.is_file()]
    if missing:
        ap.error(f"no such log file: {', '.join(missing)}")
    read = lambda p: (gzip.open(p, "rt", errors="replace").read() if p.suffix == ".gz"  # noqa: E731
                      else p.read_text(errors="replace"))
    out = {str(p): compile_times(read(p)) for p in a.logs}
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
