"""Host-side I/O: atomic writes (a result is never half-written), JSON-safe conversion and a
progress bar."""
from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

from tqdm.auto import tqdm


def git_commit() -> str | None:
    """The commit of the checkout this package was imported from (wherever the caller's working
    directory is); None when the package is not in a git checkout (an installed wheel) or git is missing."""
    import subprocess
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return (out.stdout.strip() or None) if out.returncode == 0 else None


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


def json_safe(obj):
    """``obj`` as plain JSON types (NumPy / JAX scalars via ``.item()``, anything else as ``str``)."""
    return json.loads(json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


class Progress:
    """A progress bar on stderr with rate and ETA (``tqdm``; in a non-terminal it prints a line at
    most every few seconds instead of redrawing, and nested bars stay on line 0 there, so a log file
    gets no cursor-movement escapes): ``with Progress(total, "eval") as p: p.update(n)``.
    ``disable=True`` keeps it silent; ``unit`` names what ``update`` counts (steps, updates)."""

    def __init__(self, total: int, desc: str = "", stream=None, disable: bool = False, unit: str = "step"):
        self.total, self.desc, self.unit = max(1, int(total)), desc, unit
        self.stream = stream if stream is not None else sys.stderr
        self.disable = disable
        self._bar = None

    @property
    def n(self) -> int:
        return self._bar.n if self._bar is not None else 0

    def update(self, n: int = 1) -> None:
        if self._bar is None:
            self.__enter__()
        n = max(0, min(int(n), self.total - self._bar.n))  # never past the total
        self._bar.update(n)

    def __enter__(self):
        if self._bar is None:
            tty = hasattr(self.stream, "isatty") and self.stream.isatty()
            self._bar = tqdm(total=self.total, desc=self.desc, file=self.stream, disable=self.disable,
                             dynamic_ncols=tty, mininterval=0.2 if tty else 5.0, leave=True, unit=self.unit,
                             unit_scale=True, position=None if tty else 0)
        return self

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.close()


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()`` or the machine type: runs and
    benchmarks record it, since XLA's CPU floats differ across processors."""
    import platform
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16", "avx512_fp16",
              "amx_tile", "asimd", "sve")


def cpu_kind(cpuinfo: str | None = None) -> dict:
    """What sets XLA's CPU code beyond the model name (``/proc/cpuinfo``): ``family``, ``model`` (ints, or None)
    and the vector extensions among ``SIMD_FLAGS`` it has (``simd``, sorted).  Two machines that both call
    themselves "AMD EPYC" gave different MoEC episodes from the same code; XLA compiles for the host's vector
    width, so these say which runs can be expected to agree bit for bit.  ``{}`` where there is no cpuinfo.
    cpuinfo: the text to read instead of ``/proc/cpuinfo`` (its first processor's block is used)."""
    try:
        text = Path("/proc/cpuinfo").read_text() if cpuinfo is None else cpuinfo
    except OSError:
        return {}
    first = text.split("\n\n", 1)[0]
    fields = dict((k.strip(), v.strip()) for k, _, v in (ln.partition(":") for ln in first.splitlines()) if _)
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    num = lambda k: int(fields[k]) if fields.get(k, "").isdigit() else None  # noqa: E731
    return {"family": num("cpu family"), "model": num("model"), "simd": sorted(flags & set(SIMD_FLAGS))}
