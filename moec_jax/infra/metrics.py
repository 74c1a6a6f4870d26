"""Scalar metrics to JSONL and TensorBoard, host-side, between jitted chunks.

Usage (every training command takes ``--log-dir DIR`` and does this)::

    from moec_jax.infra.metrics import MetricsLogger
    with MetricsLogger("runs/logs/pretrain") as ml:          # backends=("jsonl", "tensorboard")
        for chunk in range(n):
            params, out = jitted_chunk(params, ...)           # the hot path stays in jit
            ml.scalars(step, {"loss": out.loss.mean(), "acc": acc}, prefix="bc")   # -> bc/loss, bc/acc

    tensorboard --logdir runs/logs                            # (tensorboard is not a dependency)

What is written to ``log_dir``:

* ``metrics.jsonl``: one JSON object per :meth:`MetricsLogger.scalars` call,
  ``{"step": int, "wall_time": float (unix s), "scalars": {tag: float | null}}``
  (non-finite values are ``null``), appended and flushed on every call, so a crashed
  run keeps every row written before the crash. :func:`read_jsonl` reads it back.
* ``events.out.tfevents.*``: TensorBoard event files written by ``tensorboardX``
  (simple-value scalars with the same tags, steps and wall times).
  :func:`read_tensorboard` reads them back without TensorFlow or TensorBoard.

Tags are ``prefix/name`` (``prefix`` may itself contain ``/``); names already
containing ``/`` are kept. The tags the project logs:
``bc/loss``, ``bc/acc``, ``bc/heldout_loss``, ``bc/heldout_acc``, ``ppo/<UpdateMetrics field>``
(``ppo/mean_return``, ``ppo/success_rate``, ``ppo/entropy``, ``ppo/approx_kl``, ``ppo/sps`` ...),
``eval/success/<subgoal>/<biome>``, ``encoder/loss``, ``encoder/acc``, ``encoder/temperature``,
and for MoEC adaptation ``adapt/return``, ``adapt/success``, ``memory/experts``,
``judge/planning``, ``judge/control``, ``sps``.

Values may be Python numbers, NumPy or JAX scalars (a JAX value is fetched to the host:
call this between jitted chunks, never from inside jit or per environment step).
Anything with more than one element raises ``ValueError`` naming the tag.
"""
from __future__ import annotations

import json
import math
import os
import struct
import time
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

BACKENDS = ("jsonl", "tensorboard")
JSONL_NAME = "metrics.jsonl"


def _tag(prefix: str, name: str) -> str:
    name = str(name)
    if not name:
        raise ValueError("empty metric name")
    prefix = prefix.strip("/")
    return f"{prefix}/{name}" if prefix else name


def _scalar(tag: str, value) -> float:
    arr = np.asarray(value)
    if arr.size != 1:
        raise ValueError(f"metric {tag!r}: expected a scalar, got an array of shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise ValueError(f"metric {tag!r}: expected a number, got {value!r}")
    return float(arr.reshape(()))


def _step(step) -> int:
    arr = np.asarray(step)
    if isinstance(step, bool) or arr.shape != () or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"step must be an integer scalar, got {step!r}")
    return int(arr)


class MetricsLogger:
    """Scalars to ``log_dir`` through the chosen backends (see the module docstring).

    ``log_dir`` is created if missing; an existing ``metrics.jsonl`` is appended to
    (a resumed run continues its file), and TensorBoard gets a new event file per logger.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, log_dir: str | os.PathLike, backends: Iterable[str] = BACKENDS, flush_secs: int = 10):
        backends = tuple(backends)
        bad = [b for b in backends if b not in BACKENDS]
        if bad or not backends:
            raise ValueError(f"MetricsLogger backends={backends!r}: choose one or more of {BACKENDS}")
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.backends = backends
        self.rows = 0
        self._closed = False
        self._jsonl = open(self.log_dir / JSONL_NAME, "a", encoding="utf-8") if "jsonl" in backends else None
        self._tb = None
        if "tensorboard" in backends:
            try:
                from tensorboardX import SummaryWriter
            except ImportError as e:  # pragma: no cover - a declared dependency
                raise ImportError("the tensorboard backend needs tensorboardX (pip install 'tensorboardX>=2.6'); "
                                  "or pass backends=('jsonl',)") from e
            self._tb = SummaryWriter(logdir=str(self.log_dir), flush_secs=flush_secs)

    # ------------------------------------------------------------------ API
    def scalars(self, step: int, values: Mapping[str, object], prefix: str = "") -> dict[str, float]:
        """Log ``values`` (``{name: scalar}``) at integer ``step`` as ``prefix/name`` tags.

        Returns the ``{tag: float}`` that was written. Host-side only.
        """
        if self._closed:
            raise RuntimeError(f"MetricsLogger({str(self.log_dir)!r}) is closed")
        step = _step(step)
        out = {_tag(prefix, k): _scalar(_tag(prefix, k), v) for k, v in values.items()}
        now = time.time()
        if self._jsonl is not None:
            row = {"step": step, "wall_time": now,
                   "scalars": {k: (v if math.isfinite(v) else None) for k, v in out.items()}}
            self._jsonl.write(json.dumps(row, sort_keys=True) + "\n")
            self._jsonl.flush()
        if self._tb is not None:
            for k, v in out.items():
                self._tb.add_scalar(k, v, global_step=step, walltime=now)
        self.rows += 1
        return out

    def text(self, tag: str, text: str, step: int = 0) -> None:
        """A text note (e.g. the command line or config) to TensorBoard and ``notes.jsonl``."""
        if self._tb is not None:
            self._tb.add_text(tag, str(text), global_step=int(step))
        with open(self.log_dir / "notes.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps({"step": int(step), "wall_time": time.time(), "tag": tag, "text": str(text)}) + "\n")

    def flush(self) -> None:
        if self._jsonl is not None:
            self._jsonl.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._closed:
            return
        if self._jsonl is not None:
            self._jsonl.close()
        if self._tb is not None:
            self._tb.close()
        self._closed = True

    def __enter__(self) -> "MetricsLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NullLogger:
    """The same API doing nothing (``open_logger(None)``)."""

    log_dir = None
    rows = 0

    def scalars(self, step, values, prefix=""):
        return {}

    def text(self, tag, text, step=0):
        pass

    def flush(self):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


def open_logger(log_dir: str | os.PathLike | None, backends: Iterable[str] = BACKENDS):
    """A :class:`MetricsLogger` for ``log_dir``, or a :class:`NullLogger` when it is ``None``."""
    return NullLogger() if log_dir is None else MetricsLogger(log_dir, backends)


def log_ppo_row(logger, row: Mapping[str, object], prefix: str = "ppo") -> dict[str, float]:
    """Log one row of ``moec_jax.rl.ppo.train``'s ``log`` callback at step ``row["update"]``
    (numeric fields only; ``update`` itself and flags such as ``compiled_in_chunk`` are skipped)."""
    skip = {"update", "compiled_in_chunk"}
    vals = {k: v for k, v in row.items() if k not in skip and isinstance(v, (int, float, np.number))
            and not isinstance(v, bool)}
    return logger.scalars(int(row.get("update", 0)), vals, prefix=prefix)


# ---------------------------------------------------------------------- readers
def read_jsonl(log_dir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` from ``log_dir/metrics.jsonl`` (``null`` -> nan)."""
    out: dict[str, list[tuple[int, float]]] = {}
    path = Path(log_dir) / JSONL_NAME
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            row = json.loads(line)
            for k, v in row["scalars"].items():
                out.setdefault(k, []).append((int(row["step"]), float("nan") if v is None else float(v)))
    return out


def _records(path: Path):
    from tensorboardX.record_writer import masked_crc32c

    with open(path, "rb") as f:
        data = f.read()
    i = 0
    while i + 12 <= len(data):
        header = data[i:i + 8]
        (n,) = struct.unpack("Q", header)
        (hcrc,) = struct.unpack("I", data[i + 8:i + 12])
        if hcrc != masked_crc32c(header):
            raise ValueError(f"{path}: corrupt record header at byte {i}")
        body = data[i + 12:i + 12 + n]
        if len(body) < n or i + 16 + n > len(data):
            break  # a record still being written
        (dcrc,) = struct.unpack("I", data[i + 12 + n:i + 16 + n])
        if dcrc != masked_crc32c(body):
            raise ValueError(f"{path}: corrupt record body at byte {i}")
        yield body
        i += 16 + n


def read_tensorboard(log_dir: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(step, value), ...]}`` of the simple-value scalars in every
    ``events.out.tfevents.*`` file under ``log_dir`` (no TensorFlow needed)."""
    from tensorboardX.proto import event_pb2

    out: dict[str, list[tuple[int, float]]] = {}
    files = sorted(Path(log_dir).rglob("events.out.tfevents.*"))
    if not files:
        raise FileNotFoundError(f"no TensorBoard event files under {str(log_dir)!r}")
    for path in files:
        for rec in _records(path):
            ev = event_pb2.Event.FromString(rec)
            if not ev.HasField("summary"):
                continue
            for v in ev.summary.value:
                if v.WhichOneof("value") == "simple_value":
                    out.setdefault(v.tag, []).append((int(ev.step), float(v.simple_value)))
    return out
